"""The phase error e(Phi) and the fringe-mean ripple m(Phi) of a flat reference plane, as
Fourier series in the wrapped phase (numpy; see :mod:`.compensation` for why, and for the
kernels that remove them)."""

import functools
import math
from dataclasses import dataclass

import numpy as np

from kernels._checks import _as_real_array, _shape_str

from ._common import TWO_PI

DEFAULT_HARMONICS = 8
"""Fourier orders 1..M of a fitted curve when the estimator does not say which
(:func:`ripple_orders`)."""
DEFAULT_MAX_SAMPLES = 1 << 18
"""Pixels (in windows) used for a fit at most."""
DEFAULT_WINDOW_PERIODS = 2.0
"""Side of a local-fit window, in fringe periods."""
REFINE_ABOVE_RAD = 0.02
"""A fitted phase-error curve larger than this (RMS) is refined on the compensated phase."""
REFINE_PASSES = 2
"""Refinement passes at most."""
LUT_SIZE = 1024
"""Entries over one period of the correction's lookup table (linear interpolation)."""
MIN_PERIODS_ACROSS = 4.0
"""A phase map with fewer fringe periods across its shorter side is not estimated (its error
does not average out in any window)."""


def ripple_orders(estimator: str, n_steps: int, max_order: int = 16) -> tuple:
    """The Fourier orders at which an estimator's phase error lives under a distorted (but
    equal-step) fringe profile.

    N-step least squares (and the 4-step formula) cancels the profile's harmonics 2 .. N - 2;
    harmonics kN - 1 and kN + 1 alias into an error at kN times the fringe frequency, so the
    orders are N, 2N, ... <= ``max_order``.  Carré's error has no such structure: orders
    1..:data:`DEFAULT_HARMONICS`.  Fitting only the orders that can carry the error keeps the
    fit blind to what the plane's local-linear model leaves at low orders (its curvature).
    """
    if estimator == "carre":
        return tuple(range(1, DEFAULT_HARMONICS + 1))
    n = int(n_steps)
    if n < 3:
        raise ValueError(f"n_steps must be >= 3, got {n_steps!r}")
    return tuple(range(n, max(n, int(max_order)) + 1, n))


def _check_orders(harmonics) -> tuple:
    if isinstance(harmonics, (int, np.integer)) and not isinstance(harmonics, bool):
        if not 1 <= harmonics <= 32:
            raise ValueError(f"harmonics must be in [1, 32], got {harmonics!r}")
        return tuple(range(1, int(harmonics) + 1))
    orders = tuple(int(m) for m in harmonics)
    if not orders or any(m < 1 or m > 64 for m in orders) or len(set(orders)) != len(orders):
        raise ValueError(
            f"harmonics must be an order count or distinct orders in [1, 64], got {harmonics!r}"
        )
    return tuple(sorted(orders))


@dataclass(frozen=True)
class HarmonicCurve:
    """A periodic function of the wrapped phase, ``f(t) = sum_m a_m cos(m t) + b_m sin(m t)``
    over the orders m in ``orders``, with how it was measured."""

    orders: tuple
    """The Fourier orders m (ascending)."""
    coefficients: np.ndarray
    """(len(orders), 2) float64: (a_m, b_m) per order."""
    samples: int
    """Pixels of the fit."""
    period_px: float
    """Fringe period on the image (pixels, along the phase gradient), measured."""
    residual_rms: float
    """RMS of the samples about the curve (noise and whatever is not a function of phase)."""
    validated_rms: "float | None" = None
    """RMS of the curve that remains in half the samples (odd windows) once a curve fitted on
    the other half is removed: the ripple a compensation by such a curve leaves (estimation
    error included); None where not measured."""

    @property
    def rms(self) -> float:
        """RMS of the curve over a period, sqrt(sum (a^2 + b^2) / 2)."""
        return float(math.sqrt(0.5 * float(np.sum(self.coefficients**2))))

    def __call__(self, t) -> np.ndarray:
        t = np.asarray(t, dtype=np.float64)
        m = np.asarray(self.orders, dtype=np.float64)
        mt = t[..., None] * m
        return np.cos(mt) @ self.coefficients[:, 0] + np.sin(mt) @ self.coefficients[:, 1]

    def derivative(self, t) -> np.ndarray:
        """f'(t)."""
        t = np.asarray(t, dtype=np.float64)
        m = np.asarray(self.orders, dtype=np.float64)
        mt = t[..., None] * m
        return np.cos(mt) @ (m * self.coefficients[:, 1]) - np.sin(mt) @ (
            m * self.coefficients[:, 0]
        )

    def min_slope(self, samples: int = 4096) -> float:
        """min over the period of 1 + f'(t): where <= 0, Phi + f(Phi) folds over and cannot be
        inverted (Carré's error under a strong second harmonic does)."""
        t = np.linspace(-math.pi, math.pi, samples, endpoint=False)
        return float(np.min(1.0 + self.derivative(t)))

    def lut(self, size: int = LUT_SIZE) -> np.ndarray:
        """(size + 1,) float32 samples of the curve at t = -pi + 2 pi i / size (last = first)."""
        t = -math.pi + TWO_PI * np.arange(size + 1) / size
        v = self(t)
        v[-1] = v[0]
        return v.astype(np.float32)

    def to_json(self) -> dict:
        return {
            "orders": [int(m) for m in self.orders],
            "cos_sin": [[float(a), float(b)] for a, b in self.coefficients],
            "rms": self.rms,
            "samples": int(self.samples),
            "period_px": float(self.period_px),
            "residual_rms": float(self.residual_rms),
            "validated_rms": None if self.validated_rms is None else float(self.validated_rms),
        }


# ----------------------------------------------------------------------------------------------
# Estimation (numpy, on a sample of windows)
# ----------------------------------------------------------------------------------------------


def _check_phase_map(phase, name: str = "phase") -> np.ndarray:
    phase = _as_real_array(phase, name)
    if phase.ndim != 2:
        raise ValueError(f"{name} must be (H, W), got {_shape_str(phase)}")
    return np.asarray(phase, dtype=np.float32)


def _check_valid(phase: np.ndarray, valid) -> "np.ndarray | None":
    """``valid`` as an (H, W) bool array (None stays None: every finite pixel)."""
    if valid is None:
        return None
    valid = np.asarray(valid)
    if valid.shape != phase.shape:
        raise ValueError(f"valid must be (H, W) = {phase.shape}, got {_shape_str(valid)}")
    return valid.astype(bool, copy=False)


def _usable(phase_values: np.ndarray, valid_values) -> np.ndarray:
    ok = np.isfinite(phase_values)
    return ok if valid_values is None else ok & valid_values


def fringe_period_px(phase, valid=None, *, max_rows: int = 32, max_cols: int = 4096) -> float:
    """Fringe period (pixels) of a wrapped phase map: 2 pi / median |grad Phi| over a sample of
    pixel pairs on a few rows; inf where the phase does not vary."""
    phase = _check_phase_map(phase)
    valid = _check_valid(phase, valid)
    h, w = phase.shape
    if h < 2 or w < 2:
        return math.inf
    rows = np.unique(np.linspace(0, h - 2, min(max_rows, h - 1)).astype(int))
    cols = np.unique(np.linspace(0, w - 2, min(max_cols, w - 1)).astype(int))
    p = phase[np.ix_(rows, cols)].astype(np.float64)
    gx = np.angle(np.exp(1j * (phase[np.ix_(rows, cols + 1)] - p)))
    gy = np.angle(np.exp(1j * (phase[np.ix_(rows + 1, cols)] - p)))
    both = np.isfinite(gx) & np.isfinite(gy)
    if valid is not None:
        both &= (
            valid[np.ix_(rows, cols)]
            & valid[np.ix_(rows, cols + 1)]
            & valid[np.ix_(rows + 1, cols)]
        )
    if not both.any():
        return math.inf
    g = float(np.median(np.hypot(gx[both], gy[both])))
    return TWO_PI / g if g > 0 else math.inf


@dataclass(frozen=True)
class _Windows:
    t: np.ndarray  # (S,) float64 local-linear (true) phase of each sampled pixel
    r: np.ndarray  # (S,) float64 residual phase (estimate minus true)
    values: np.ndarray  # (S,) float64 relative residual of the optional values map
    window: np.ndarray  # (S,) int window index of each sample (for cross-validation)
    period_px: float


def _window_samples(
    phase: np.ndarray, valid, values, max_samples: int, window_periods: float
) -> "_Windows | None":
    """Local linear fits of the phase over windows of ~window_periods periods (module doc)."""
    h, w = phase.shape
    period = fringe_period_px(phase, valid)
    if not math.isfinite(period) or period * MIN_PERIODS_ACROSS > min(h, w):
        return None
    side = int(max(5, math.ceil(window_periods * period)))
    side = min(side, min(h, w))
    n_win = max(2, int(max_samples // (side * side)))
    # a grid of window corners spread over the image
    ny = max(1, int(round(math.sqrt(n_win * h / w))))
    nx = max(1, n_win // ny)
    r0 = np.linspace(0, h - side, ny).round().astype(np.int64)
    c0 = np.linspace(0, w - side, nx).round().astype(np.int64)
    r0, c0 = (a.reshape(-1) for a in np.meshgrid(r0, c0, indexing="ij"))
    u = np.arange(side)
    rows = r0[:, None, None] + u[None, :, None]
    cols = c0[:, None, None] + u[None, None, :]
    ph = phase[rows, cols].astype(np.float64)  # (n, side, side)
    good = _usable(ph, None if valid is None else valid[rows, cols])
    ph = np.where(good, ph, 0.0)
    # local gradient: mean wrapped differences between valid neighbours
    dx = np.angle(np.exp(1j * (ph[:, :, 1:] - ph[:, :, :-1])))
    mx = good[:, :, 1:] & good[:, :, :-1]
    dy = np.angle(np.exp(1j * (ph[:, 1:, :] - ph[:, :-1, :])))
    my = good[:, 1:, :] & good[:, :-1, :]
    with np.errstate(invalid="ignore", divide="ignore"):
        gx = np.where(mx, dx, 0.0).sum(axis=(1, 2)) / mx.sum(axis=(1, 2))
        gy = np.where(my, dy, 0.0).sum(axis=(1, 2)) / my.sum(axis=(1, 2))
    uu = (u - 0.5 * (side - 1)).astype(np.float64)
    carrier = gy[:, None, None] * uu[None, :, None] + gx[:, None, None] * uu[None, None, :]
    z = np.where(good, np.exp(1j * (ph - carrier)), 0.0).sum(axis=(1, 2))
    centre = np.angle(z)
    model = centre[:, None, None] + carrier  # the true phase under the linear fit
    use = good & (good.reshape(len(r0), -1).mean(axis=1) >= 0.5)[:, None, None]
    use &= np.isfinite(gx)[:, None, None] & np.isfinite(gy)[:, None, None]
    t = np.angle(np.exp(1j * model[use]))
    r = np.angle(np.exp(1j * (ph[use] - model[use])))
    window = np.broadcast_to(np.arange(len(r0))[:, None, None], use.shape)[use]
    vals = np.zeros(0)
    if values is not None:
        v = values[rows, cols].astype(np.float64)
        vuse = use & np.isfinite(v)
        with np.errstate(invalid="ignore", divide="ignore"):
            level = np.where(vuse, v, 0.0).sum(axis=(1, 2)) / vuse.sum(axis=(1, 2))
            rel = v / level[:, None, None] - 1.0
        vals = np.where(vuse, rel, np.nan)[use]
    return _Windows(t, r, vals, window, float(period))


def _design(t: np.ndarray, orders: tuple) -> np.ndarray:
    m = np.asarray(orders, dtype=np.float64)
    mt = t[:, None] * m
    return np.concatenate([np.cos(mt), np.sin(mt)], axis=1)


MAX_ORDER_CONDITION = 100.0
"""An order joins a fit only while the samples keep its (constant, cos, sin) design matrix
better conditioned than this (well-spread phases: ~2)."""


def _identifiable_orders(t: np.ndarray, orders: tuple) -> tuple:
    """The orders the samples' phases can tell apart, in ascending order.

    A flat plane's phase can be sampled on a lattice: fringes aligned with the pixel grid and
    a period of a whole number P of pixels give P distinct phases, on which orders m and P - m
    (and P itself, a constant) coincide.  Such an order cannot be estimated: it is left out
    (the curve then holds what the lattice shows of it in the lower order)."""
    if t.size == 0:
        return ()
    # a random subset, not a stride: a stride can alias with a lattice of phases
    rng = np.random.default_rng(0)
    sample = t if t.size <= 4096 else t[rng.integers(0, t.size, 4096)]
    kept: list = []
    for m in orders:
        cand = kept + [m]
        d = np.concatenate([np.ones((sample.size, 1)), _design(sample, tuple(cand))], axis=1)
        g = d.T @ d / sample.size
        if np.linalg.cond(g) < MAX_ORDER_CONDITION:
            kept = cand
    return tuple(kept)


def _solve(design: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Least squares through the normal equations (the design is well conditioned: its
    columns are near-orthogonal over many fringes)."""
    return np.linalg.solve(design.T @ design + 1e-12 * np.eye(design.shape[1]), design.T @ r)


def _fit_curve(
    t: np.ndarray,
    r: np.ndarray,
    orders: tuple,
    period_px: float,
    clip: float,
    groups: "np.ndarray | None" = None,
) -> "HarmonicCurve | None":
    """Robust least squares of r by the Fourier series in t; ``groups`` (e.g. the window of
    each sample) splits the samples in two halves for the cross-validated residual."""
    keep = np.isfinite(t) & np.isfinite(r)
    t, r = t[keep], r[keep]
    orders = _identifiable_orders(t, orders)
    harmonics = len(orders)
    if harmonics == 0 or t.size < 8 * harmonics:
        return None
    design = _design(t, orders)
    r = r - np.median(r)
    inl = np.abs(r) <= clip
    coef = None
    for _ in range(2):  # fit, drop outliers (5 robust sigmas), refit
        if inl.sum() < 8 * harmonics:
            return None
        coef = _solve(design[inl], r[inl] - r[inl].mean())
        res = r - design @ coef
        res = res - np.median(res[inl])
        sigma = 1.4826 * float(np.median(np.abs(res[inl])))
        inl = np.abs(res) <= max(5.0 * sigma, 1e-12)
    res = (r - design @ coef)[inl]
    validated = None
    if groups is not None:
        half = (groups[keep] % 2 == 0) & inl
        other = ~(groups[keep] % 2 == 0) & inl
        if half.sum() >= 8 * harmonics and other.sum() >= 8 * harmonics:
            ca = _solve(design[half], r[half] - r[half].mean())
            rb = r[other] - design[other] @ ca
            cb = _solve(design[other], rb - rb.mean())
            validated = float(math.sqrt(0.5 * float(np.sum(cb**2))))
    coefficients = np.stack([coef[:harmonics], coef[harmonics:]], axis=1)
    return HarmonicCurve(
        orders=tuple(orders),
        coefficients=coefficients,
        samples=int(inl.sum()),
        period_px=period_px,
        residual_rms=float(np.sqrt(np.mean((res - res.mean()) ** 2))),
        validated_rms=validated,
    )


def estimate_phase_error(
    phase,
    valid=None,
    *,
    harmonics=DEFAULT_HARMONICS,
    max_samples=DEFAULT_MAX_SAMPLES,
    window_periods=DEFAULT_WINDOW_PERIODS,
) -> "HarmonicCurve | None":
    """The phase error e(Phi) of a flat reference plane's wrapped phase map (numpy).

    Parameters
    ----------
    phase : (H, W) array_like
        Wrapped phase of a flat plane (e.g. the reference plane's ``PhaseResult.phase``).
    valid : (H, W) bool array_like, optional
        Pixels to use (e.g. well modulated and unsaturated); non-finite phases never are.
    harmonics : int or sequence of int
        The Fourier orders of the fitted curve: M for 1..M (default
        :data:`DEFAULT_HARMONICS`), or the orders themselves, e.g. :func:`ripple_orders` of the
        estimator that produced ``phase`` (the better choice: fewer orders, no low-order bias).
    max_samples : int
        Pixels used at most (in whole windows).
    window_periods : float
        Side of the local-fit windows in fringe periods (>= 1; default 2).

    Returns
    -------
    HarmonicCurve or None
        e as a Fourier series in the true wrapped phase (radians); None when the map has fewer
        than :data:`MIN_PERIODS_ACROSS` periods across or too few valid pixels.

    Raises
    ------
    ValueError
        ``phase`` not (H, W) real, ``valid`` of another shape, bad options.

    Notes
    -----
    In each window the phase is modelled as linear: its gradient is the mean wrapped
    difference between neighbours, its centre value the angle of the demodulated mean of
    exp(i Phi).  A ripple at m times the fringe frequency averages out of both over a window of
    whole periods (to ~1/(pi m) of a period's remainder).  The residual of every valid pixel,
    against the window's linear phase at that pixel, is fitted by least squares in
    cos(m t), sin(m t), twice, dropping 5-sigma outliers.  The curve's constant term is not
    kept (a constant phase cancels against the reference).
    """
    phase = _check_phase_map(phase)
    valid = _check_valid(phase, valid)
    orders = _check_fit_options(harmonics, max_samples, window_periods)
    win = _window_samples(phase, valid, None, int(max_samples), float(window_periods))
    if win is None:
        return None
    curve = _fit_curve(win.t, win.r, orders, win.period_px, clip=0.5, groups=win.window)
    for _ in range(REFINE_PASSES):
        # a large ripple biases the windows' linear fits a little: fit again what remains
        # after removing the curve (the same windows' pixels, compensated), and add it
        if curve is None or curve.rms < REFINE_ABOVE_RAD:
            break
        from .compensation import compensate_phase_reference  # its numpy reference

        fixed = compensate_phase_reference(phase, curve)
        again = _window_samples(fixed, valid, None, int(max_samples), float(window_periods))
        if again is None:
            break
        extra = _fit_curve(
            again.t, again.r, curve.orders, again.period_px, clip=0.5, groups=again.window
        )
        if extra is None or extra.orders != curve.orders:
            break
        curve = HarmonicCurve(
            orders=curve.orders,
            coefficients=curve.coefficients + extra.coefficients,
            samples=extra.samples,
            period_px=curve.period_px,
            residual_rms=extra.residual_rms,
            validated_rms=extra.validated_rms,
        )
    return curve


def estimate_mean_ripple(
    mean,
    phase,
    valid=None,
    *,
    harmonics=DEFAULT_HARMONICS,
    max_samples=DEFAULT_MAX_SAMPLES,
    window_periods=DEFAULT_WINDOW_PERIODS,
) -> "HarmonicCurve | None":
    """The relative ripple m(Phi) of a flat plane's fringe mean, A = A_true (1 + m(Phi)) (numpy).

    ``mean`` is the plane's fringe mean (``PhaseResult.mean``, flat-fielded so that it is
    locally constant); ``phase`` its (compensated) wrapped phase, which fixes the windows and
    gives each pixel's true phase as in :func:`estimate_phase_error`.  A / (window mean of A)
    - 1 is fitted by its Fourier series in that phase.  Returns None like
    :func:`estimate_phase_error`.
    """
    phase = _check_phase_map(phase)
    mean = _check_phase_map(mean, "mean")
    if mean.shape != phase.shape:
        raise ValueError(
            f"mean {_shape_str(mean)} and phase {_shape_str(phase)} must have the same shape"
        )
    valid = _check_valid(phase, valid)
    ok = np.isfinite(mean) & (np.nan_to_num(mean) > 0)
    ok = ok if valid is None else ok & valid
    orders = _check_fit_options(harmonics, max_samples, window_periods)
    win = _window_samples(phase, ok, mean, int(max_samples), float(window_periods))
    if win is None:
        return None
    return _fit_curve(win.t, win.values, orders, win.period_px, clip=0.5, groups=win.window)


def estimate_ratio_ripple(
    ratio,
    phase,
    valid=None,
    *,
    harmonics=DEFAULT_HARMONICS,
    max_samples=DEFAULT_MAX_SAMPLES,
    denominator=None,
) -> "HarmonicCurve | None":
    """The relative ripple m(Phi) of a ratio that should be constant, q = q0 (1 + m(Phi)) (numpy).

    For a fringe mean against the white frame of the same light (``ratio`` = A / white, the
    pattern's mean level q0 at every pixel of any surface): no window is needed, each pixel is
    its own reference.  ``phase`` is the pixels' (compensated) wrapped phase; ``valid`` the
    pixels to use (lit, well modulated).  ``ratio / median(ratio) - 1`` of an even sample of
    at most ``max_samples`` pixels is fitted by its Fourier series (orders as
    :func:`estimate_phase_error`).  ``denominator`` (an (H, W) map, optional): ``ratio`` is
    then the numerator, divided by it on the sampled pixels only (the same values as passing
    the whole quotient, without computing it everywhere).  None with too few pixels.
    """
    phase = _check_phase_map(phase)
    ratio = _check_phase_map(ratio, "ratio")
    if ratio.shape != phase.shape:
        raise ValueError(
            f"ratio {_shape_str(ratio)} and phase {_shape_str(phase)} must have the same shape"
        )
    if denominator is not None:
        denominator = _check_phase_map(denominator, "denominator")
        if denominator.shape != phase.shape:
            raise ValueError(
                f"denominator {_shape_str(denominator)} and phase {_shape_str(phase)} must "
                "have the same shape"
            )
    valid = _check_valid(phase, valid)
    orders = _check_fit_options(harmonics, max_samples, 1.0)
    # a random sample of the pixels first (a stride could alias with a lattice of phases),
    # the validity tests on the sample only
    idx = _random_sample(phase.size, 4 * int(max_samples))
    t = phase.ravel()[idx].astype(np.float64)
    q = ratio.ravel()[idx]
    if denominator is not None:
        with np.errstate(invalid="ignore", divide="ignore"):
            q = q / denominator.ravel()[idx]  # float32, as the quotient of the whole maps
    q = q.astype(np.float64)
    ok = np.isfinite(t) & np.isfinite(q)
    if valid is not None:
        ok &= valid.ravel()[idx]
    idx_ok = np.flatnonzero(ok)[: int(max_samples)]
    if idx_ok.size == 0:
        return None
    t, q = t[idx_ok], q[idx_ok]
    level = float(np.median(q))
    if not level > 0:
        return None
    return _fit_curve(
        t, q / level - 1.0, orders, math.nan, clip=0.5, groups=np.arange(t.size) // 64
    )


@functools.lru_cache(maxsize=8)
def _random_sample(size: int, n: int) -> np.ndarray:
    """Sorted random indices (seed 0) of n of ``size`` pixels, or all of them when n >= size;
    kept per (size, n): every azimuth and period of a scan draws the same sample (read-only)."""
    if n >= size:
        idx = np.arange(size)
    else:
        idx = np.sort(np.random.default_rng(0).integers(0, size, n))
    idx.setflags(write=False)
    return idx


def _check_fit_options(harmonics, max_samples, window_periods) -> tuple:
    orders = _check_orders(harmonics)
    if int(max_samples) < 1024:
        raise ValueError(f"max_samples must be >= 1024, got {max_samples!r}")
    if not (np.isfinite(window_periods) and window_periods >= 1.0):
        raise ValueError(f"window_periods must be >= 1, got {window_periods!r}")
    return orders


MIN_INVERTIBLE_SLOPE = 0.2
"""A phase-error curve is removed only where 1 + e' stays above this everywhere."""
REPRODUCIBLE = 0.5
"""...and where what a curve fitted on half the plane leaves in the other half is below this
fraction of it (else it is noise, not ripple)."""


def compensable(curve: "HarmonicCurve | None") -> tuple:
    """(True, "") when a fitted phase-error curve may be removed, else (False, why): it must
    be reproducible across the two halves of the plane (:data:`REPRODUCIBLE`) and invertible
    (1 + e' >= :data:`MIN_INVERTIBLE_SLOPE`)."""
    if curve is None:
        return False, "too few fringes or valid pixels on the reference plane"
    if curve.validated_rms is None or not curve.validated_rms < REPRODUCIBLE * curve.rms:
        return False, "no reproducible phase error"
    if curve.min_slope() < MIN_INVERTIBLE_SLOPE:
        return False, (
            f"the phase error folds the phase over (1 + e' down to "
            f"{curve.min_slope():.2f}): it cannot be inverted"
        )
    return True, ""
