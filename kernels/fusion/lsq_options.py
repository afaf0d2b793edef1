"""The least-squares fusion's options, their defaults and checks, and its result type
(:func:`.lsq.fuse_lsq`); the structured light's noise estimated from itself."""

import math
from dataclasses import dataclass, field

import numpy as np

__all__ = ["LSQ_DEFAULTS", "LsqResult", "estimate_sl_sigma"]


LSQ_DEFAULTS = dict(
    max_slope_deg=87.0,
    crease_deg=10.0,
    step_sigmas=8.0,
    step_normal_sigma_deg=0.3,
    uncertainty_floor=0.25,
    sl_weight=1.0,
    normal_sigma_deg=None,
    bias_window_px=0,
    robust_iterations=2,
    robust_c=2.0,
    sl_noise_ratio=4.0,
    fill_weight=1e-6,
    sl_blur_px=0.0,
    tol_sl_fraction=0.1,
    max_iterations=100,
    levels=None,
    rim_test=True,
    rim_grow_px=2,
    rim_zone_px=2,
    fill_sigma_ratio=2.0,
)
"""Defaults of :func:`fuse_lsq`'s options (see its docstring); measured on the simulated
targets, see README (Fusion)."""

NORMAL_SIGMA_FLOOR_DEG = 0.01
"""The normals' noise estimate is at least this (exact normals have no curl at all)."""

NORMAL_SIGMA_FALLBACK_DEG = 0.5
"""The normals' noise when the map has too few linked plaquettes to estimate it."""

_SAMPLE = 1 << 18
"""Robust statistics (medians) use at most about this many values (an even stride)."""


@dataclass(frozen=True)
class LsqResult:
    """Output of :func:`fuse_lsq`.  Maps are (H, W); edges as in :mod:`.lsq_terms`."""

    height: np.ndarray
    """Fused height, float32 mm; NaN where unmeasured (no structured light, no link to it)."""
    normals: np.ndarray
    """(H, W, 3) float32 normals of the fused surface (:func:`~kernels.fusion.surface_normals`
    with the cuts); (0, 0, 0) where unmeasured."""
    link_x: np.ndarray
    """bool: the x edge (r, c)-(r, c+1) carries a normal constraint."""
    link_y: np.ndarray
    """bool: the y edge (r, c)-(r+1, c) carries a normal constraint."""
    cut_x: np.ndarray
    """bool: the x edge is a discontinuity (crease or step)."""
    cut_y: np.ndarray
    """bool: the y edge is a discontinuity."""
    normal_sigma_deg: float
    """Angular noise of the normals used in the weights (estimated from the curl unless
    given)."""
    sl_sigma_median_mm: float
    """Median structured-light standard deviation used in the weights (after the floor)."""
    sl_noise_ratio: float | None
    """Band residual of the structured light over its prediction (None: not checked)."""
    sl_weight_scale: float
    """Scale applied to the position weights after the check (1 unless the ratio exceeded
    ``sl_noise_ratio``)."""
    crossover_px: float
    """2 pi sqrt(median w / median mu): the wavelength (pixels) below which the normals own
    the surface."""
    solves: tuple
    """One dict per linear solve: iterations, converged, seconds, residuals (|b - A h| at the
    start and after each iteration), rms_update_mm (per iteration)."""
    counts: dict
    """Pixels / edges: usable normals, links, creases, steps, unmeasured, down-weighted."""
    bias_rms_mm: float | None
    """RMS of the bias correction over the linked edges (None: off)."""
    seconds: float
    """Wall time of the whole call."""
    timings: dict = field(default_factory=dict)
    """Seconds per phase (terms, weights, solves, normals)."""
    sl_blur_rms_mm: float | None = None
    """RMS over the structured-light pixels of the blur term added to its uncertainty (None:
    ``sl_blur_px`` 0)."""


def _sample(a: np.ndarray) -> np.ndarray:
    a = a.ravel()
    return a[:: max(1, a.size // _SAMPLE)]


def estimate_sl_sigma(h_sl: np.ndarray) -> float:
    """Noise of a structured-light height from itself: 1.4826 MAD of h minus the mean of its
    4 neighbours, over sqrt(1 + 1/4) (white noise; curvature adds a little)."""
    h = np.asarray(h_sl, np.float64)
    c = h[1:-1, 1:-1]
    d = c - 0.25 * (h[:-2, 1:-1] + h[2:, 1:-1] + h[1:-1, :-2] + h[1:-1, 2:])
    d = _sample(d[np.isfinite(d)])
    if d.size == 0:
        return float("nan")
    return float(1.4826 * np.median(np.abs(d - np.median(d))) / math.sqrt(1.25))


def _check_options(opts: dict) -> dict:
    unknown = set(opts) - set(LSQ_DEFAULTS)
    if unknown:
        raise ValueError(
            f"unknown lsq option(s) {sorted(unknown)}; expected {sorted(LSQ_DEFAULTS)}"
        )
    o = {**LSQ_DEFAULTS, **opts}
    for name in ("max_slope_deg", "crease_deg"):
        if not 0.0 < float(o[name]) < 90.0:
            raise ValueError(f"{name} must be in (0, 90) degrees, got {o[name]}")
    for name in ("step_sigmas", "sl_weight", "robust_c", "tol_sl_fraction", "sl_noise_ratio"):
        if not (np.isfinite(float(o[name])) and float(o[name]) > 0):
            raise ValueError(f"{name} must be positive, got {o[name]}")
    for name in (
        "step_normal_sigma_deg",
        "uncertainty_floor",
        "fill_weight",
        "sl_blur_px",
        "fill_sigma_ratio",
    ):
        if not (np.isfinite(float(o[name])) and float(o[name]) >= 0):
            raise ValueError(f"{name} must be >= 0, got {o[name]}")
    if o["normal_sigma_deg"] is not None and not float(o["normal_sigma_deg"]) > 0:
        raise ValueError(f"normal_sigma_deg must be positive or None, got {o['normal_sigma_deg']}")
    if not isinstance(o["rim_test"], (bool, np.bool_)):
        raise ValueError(f"rim_test must be True or False, got {o['rim_test']!r}")
    for name, low in (
        ("bias_window_px", 0),
        ("robust_iterations", 0),
        ("max_iterations", 1),
        ("rim_grow_px", 0),
        ("rim_zone_px", 1),
    ):
        v = o[name]
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < low:
            raise ValueError(f"{name} must be an integer >= {low}, got {v!r}")
    if o["bias_window_px"] and o["bias_window_px"] % 2 == 0:
        raise ValueError(f"bias_window_px must be odd (or 0), got {o['bias_window_px']}")
    return o
