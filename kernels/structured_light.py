"""Structured light (paper Eq. 6-8, Section 3B): Carré phase, temporal unwrapping, phase to
height, and the choice of one height per pixel over the azimuths.

Public functions take and return numpy arrays (or small frozen dataclasses of them); the Taichi
kernels and their launch helpers are private.  Every kernel has a plain numpy reference beside it
(``*_reference``), which the tests compare with and the benchmark times.

The stages stream: :func:`carre_phase` takes the four frames of one (azimuth, period);
:func:`unwrap_phase` the L wrapped phase differences of one azimuth; :func:`select_height` the
A per-azimuth heights of a scan.  Images are ``(H, W)``, stacks ``(N, H, W)`` (plane, row,
column), all float32 unless stated.

Conventions (acquisition/SCAN_FORMAT.md section 6)
---------------------------------------------------
Frame k = 0..3 of period p at azimuth phi is ``I_k = A + B cos(Phi + k delta)`` with
``Phi = 2 pi s / p`` and, for ``phase_increases = "toward_light"``, ``s = x cos(phi) + y sin(phi)
- h tan(theta)`` on the object (x = +column, y = -row, mm).  The object minus reference phase
difference is therefore ``dphi = -2 pi h tan(theta) / p`` (``+`` for ``"away_from_light"``) and
``h = c dphi`` with ``c = -p / (2 pi tan(theta))`` (``+p / ...`` for ``"away_from_light"``).

Carré's formula (Eq. 6) returns the phase at the centre of the four steps: with the paper's
I1..I4 = our k = 0..3, ``I_k = A + B cos(psi + (k - 3/2) delta)``, so Carré's
``psi = Phi + 3 delta / 2``.  :func:`carre_phase` returns ``Phi`` (the phase of frame 0), i.e.
``psi - 3 delta / 2`` wrapped to (-pi, pi].
"""

# No ``from __future__ import annotations``: Taichi reads the kernels' annotations as objects.
import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import taichi as ti

from kernels import runtime
from kernels._checks import _as_real_array, _shape_str
from kernels.phase_shift import carre_step, fringe_mean_coefficients

__all__ = [
    "CarreResult",
    "DEFAULT_ORDER_TOLERANCE_RAD",
    "HeightCalibration",
    "HeightSelection",
    "PHASE_INCREASES",
    "UnwrapResult",
    "calibrate_height_per_radian",
    "carre_phase",
    "carre_phase_reference",
    "estimate_carre_step",
    "geometric_height_per_radian",
    "phase_difference",
    "phase_to_height",
    "select_height",
    "select_height_reference",
    "unwrap_phase",
    "unwrap_phase_reference",
]

PHASE_INCREASES = {"toward_light": 1.0, "away_from_light": -1.0}
"""The scan format's ``phase_increases`` values and their sign s (SCAN_FORMAT.md section 6)."""

DEFAULT_ORDER_TOLERANCE_RAD = math.pi / 2
"""Default fringe-order tolerance of :func:`unwrap_phase`: a pixel is flagged when, at any level,
|ratio * Phi_coarser - Phi_fine| > pi/2.  Rounding picks the right order while the true
disagreement e (the noise of ratio * Phi_coarser - phi_fine) stays within pi; an excursion
|e| in (pi, 3pi/2) gives a wrong order and a measured disagreement 2 pi - |e| > pi/2, so it is
caught.  The price: pixels with |e| in (pi/2, pi] are flagged although their order was right, a
fraction erfc(pi / (2 sqrt(2) sigma_e)) per level (5e-7 at sigma_e = 0.32 rad, 8% at 0.89 rad)."""

_TWO_PI = 2.0 * math.pi
_PI32 = float(np.float32(math.pi))
_QNAN_BITS = 0x7FC00000
_EXP_MASK = 0x7F800000
_GPU_BACKENDS = ("cuda", "vulkan", "metal", "opengl", "gles", "amdgpu", "dx11", "dx12")

_RUN = 64
"""Pixels of one row per thread of the step reduction (a straight run that LLVM vectorizes)."""
_LANES = 32
"""Pixels of one row per thread of the Carré and unwrapping kernels on CPU backends (per-pixel
results and state in local arrays, so that the loops over the run vectorize)."""


# ----------------------------------------------------------------------------------------------
# Result types
# ----------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class CarreResult:
    """Carré phase and data quality of the four frames of one (azimuth, period).  All (H, W)."""

    phase: np.ndarray
    """float32 phase Phi of frame 0 (I_k = A + B cos(Phi + k delta)), radians in (-pi, pi];
    NaN where any frame is not finite."""
    modulation: np.ndarray
    """float32 fringe amplitude B (same units as the frames); NaN where any frame is not
    finite."""
    mean: np.ndarray
    """float32 fringe mean A (the image of a uniform pattern of the same average level); NaN
    where any frame is not finite."""
    ratio: np.ndarray
    """float32 modulation / mean, B / A; 0 where A <= 0, NaN where any frame is not finite."""
    saturated: np.ndarray
    """bool: any frame not finite, or >= ``saturation`` when one was given.  Finite saturated
    pixels keep their (biased) phase; drop them downstream."""
    step_rad: float
    """The phase step delta used (given, or estimated from the frames)."""


@dataclass(frozen=True)
class UnwrapResult:
    """Hierarchical temporal unwrapping of one azimuth.  All (H, W)."""

    unwrapped: np.ndarray
    """float32 unwrapped phase difference of the finest level (radians); NaN where any level's
    input is not finite or where ``order_error``."""
    order_error: np.ndarray
    """bool: at some level |ratio * Phi_coarser - Phi_fine| > tolerance, or the coarsest
    |Phi_0| > ``coarsest_limit_rad`` (fringe order unreliable).  False where an input is not
    finite."""
    max_disagreement: np.ndarray
    """float32 max over levels 1..L-1 of |ratio * Phi_coarser - Phi_fine| (radians, <= pi);
    0 for a single level; NaN where an input is not finite."""
    first_error_level: np.ndarray
    """int32 index (into the coarsest-first stack) of the first level whose disagreement exceeded
    the tolerance (0: the coarsest beyond its limit); -1 where none did."""


@dataclass(frozen=True)
class HeightSelection:
    """One height per pixel chosen over the azimuths.  All (H, W)."""

    height: np.ndarray
    """float32 height (mm): modulation-weighted mean of the agreeing azimuths; NaN in holes."""
    n_agree: np.ndarray
    """int32 number of azimuths within the tolerance of the weighted median (also in holes)."""
    n_valid: np.ndarray
    """int32 number of azimuths that passed the validity and modulation tests."""
    uncertainty: np.ndarray
    """float32 standard error of ``height`` (mm), sqrt(sum w (h - mean)^2 / (sum w (n - 1)));
    NaN in holes and where n_agree < 2."""


class HeightCalibration(NamedTuple):
    """Phase-to-height constant measured on a flat object of known height."""

    height_per_radian: float
    """c = h_cal / median(dphi_cal) (mm per radian)."""
    uncertainty: float
    """Standard error of c (mm per radian): 1.2533 * 1.4826 MAD of the per-pixel constants
    h_cal / dphi_cal, over sqrt(n) (the standard error of a median of Gaussian samples)."""


# ----------------------------------------------------------------------------------------------
# Shared Taichi helpers
# ----------------------------------------------------------------------------------------------

@ti.func
def _is_finite(v):
    # Bit test, not ``v != v``: Taichi compiles with fast math, which folds NaN tests away.
    return (ti.bit_cast(v, ti.i32) & _EXP_MASK) != _EXP_MASK


@ti.func
def _nan_where(bad, v):
    """v, or a quiet NaN where bad (chosen on the bits, out of fast math's reach)."""
    return ti.bit_cast(ti.select(bad, _QNAN_BITS, ti.bit_cast(v, ti.i32)), ti.f32)


@ti.func
def _atan2(y, x):
    """atan2(y, x) in (-pi, pi], branch free so that LLVM vectorizes it (max error 4e-7 rad).

    Octant reduction to a = min/max in [0, 1] and an odd minimax polynomial for atan(a) there
    (the library's atan2f is a scalar call that keeps the pixel loop from vectorizing).
    atan2(+-0, x < 0) = pi, atan2(0, 0) = 0.
    """
    ax = ti.abs(x)
    ay = ti.abs(y)
    hi = ti.max(ax, ay)
    a = ti.min(ax, ay) / ti.select(hi > 0.0, hi, 1.0)
    s = a * a
    r = (((((((-0.0040540580 * s + 0.0218612288) * s - 0.0559098861) * s + 0.0964200441) * s
            - 0.1390853351) * s + 0.1994653599) * s - 0.3332985605) * s + 0.9999993329) * a
    r = ti.select(ay > ax, 1.5707963267948966 - r, r)
    r = ti.select(x < 0.0, 3.141592653589793 - r, r)
    return ti.select(y < 0.0, -r, r)


# ----------------------------------------------------------------------------------------------
# 1. Carré phase (Eq. 6-8)
# ----------------------------------------------------------------------------------------------

@ti.func
def _carre_math(v0, v1, v2, v3, has_saturation, saturation, offset, inv_scale, w14, w23):
    """(Phi, B, A, B / A, flag) of one pixel's frames; flag 0 ok, 1 saturated, 2 not finite."""
    ok = _is_finite(v0) & _is_finite(v1) & _is_finite(v2) & _is_finite(v3)
    # Zero the non-finite values so that no NaN or inf enters the arithmetic of any lane.
    v0 = ti.select(ok, v0, 0.0)
    v1 = ti.select(ok, v1, 0.0)
    v2 = ti.select(ok, v2, 0.0)
    v3 = ti.select(ok, v3, 0.0)
    sat = (has_saturation != 0) & ((v0 >= saturation) | (v1 >= saturation)
                                   | (v2 >= saturation) | (v3 >= saturation))
    d14 = v0 - v3                      # I1 - I4 = 2B sin(psi) sin(3 delta / 2)
    d23 = v1 - v2                      # I2 - I3 = 2B sin(psi) sin(delta / 2)   (Eq. 7)
    # Eq. 6 numerator; negative only through noise: clamp to 0.  Its root is
    # 8B |sin psi| sin^2(delta/2) cos(delta/2), signed like I2 - I3 (Eq. 7).
    root = ti.sqrt(ti.max((d14 + d23) * (3.0 * d23 - d14), 0.0))
    sin_part = ti.select(d23 < 0.0, -root, root)
    cos_part = (v1 + v2) - (v0 + v3)   # Eq. 8: 8B cos(psi) sin^2(delta/2) cos(delta/2)
    phi = _atan2(sin_part, cos_part) - offset     # psi - 3 delta / 2 = Phi
    phi = ti.select(phi <= -_PI32, phi + 2.0 * _PI32, phi)
    b = ti.sqrt(sin_part * sin_part + cos_part * cos_part) * inv_scale
    a = w14 * (v0 + v3) + w23 * (v1 + v2)
    q = ti.select(a > 0.0, b / ti.select(a > 0.0, a, 1.0), 0.0)
    flag = ti.select(ok, ti.select(sat, 1.0, 0.0), 2.0)
    return phi, b, a, q, flag


@ti.func
def _carre_store(phase: ti.template(), modulation: ti.template(), mean: ti.template(),
                 ratio: ti.template(), saturated: ti.template(), i, j, phi, b, a, q, flag):
    bad = flag > 1.5
    phase[i, j] = _nan_where(bad, phi)
    modulation[i, j] = _nan_where(bad, b)
    mean[i, j] = _nan_where(bad, a)
    ratio[i, j] = _nan_where(bad, q)
    saturated[i, j] = ti.cast(ti.select(flag > 0.5, 1, 0), ti.u8)


@ti.kernel
def _carre_kernel(frames: ti.types.ndarray(dtype=ti.f32, ndim=3), has_saturation: ti.i32,
                  saturation: ti.f32, offset: ti.f32, inv_scale: ti.f32, w14: ti.f32, w23: ti.f32,
                  phase: ti.types.ndarray(dtype=ti.f32, ndim=2),
                  modulation: ti.types.ndarray(dtype=ti.f32, ndim=2),
                  mean: ti.types.ndarray(dtype=ti.f32, ndim=2),
                  ratio: ti.types.ndarray(dtype=ti.f32, ndim=2),
                  saturated: ti.types.ndarray(dtype=ti.u8, ndim=2),
                  per_pixel: ti.template()):
    height = frames.shape[1]
    width = frames.shape[2]
    if ti.static(per_pixel):
        for i, j in ti.ndrange(height, width):
            phi, b, a, q, flag = _carre_math(frames[0, i, j], frames[1, i, j], frames[2, i, j],
                                             frames[3, i, j], has_saturation, saturation, offset,
                                             inv_scale, w14, w23)
            _carre_store(phase, modulation, mean, ratio, saturated, i, j, phi, b, a, q, flag)
    else:
        # A run of _LANES pixels per thread: the math loop only loads from ndarrays and writes
        # local arrays, so LLVM hoists the ndarray metadata and vectorizes it; a store to an
        # ndarray inside it would alias that metadata and keep the loop scalar (4-5x slower).
        for i, t in ti.ndrange(height, (width + _LANES - 1) // _LANES):
            j0 = t * _LANES
            n = ti.min(_LANES, width - j0)
            phi = ti.Vector([0.0] * _LANES, dt=ti.f32)
            b = ti.Vector([0.0] * _LANES, dt=ti.f32)
            a = ti.Vector([0.0] * _LANES, dt=ti.f32)
            q = ti.Vector([0.0] * _LANES, dt=ti.f32)
            flag = ti.Vector([0.0] * _LANES, dt=ti.f32)
            for u in range(n):
                j = j0 + u
                phi[u], b[u], a[u], q[u], flag[u] = _carre_math(
                    frames[0, i, j], frames[1, i, j], frames[2, i, j], frames[3, i, j],
                    has_saturation, saturation, offset, inv_scale, w14, w23)
            for u in range(n):
                _carre_store(phase, modulation, mean, ratio, saturated, i, j0 + u,
                             phi[u], b[u], a[u], q[u], flag[u])


@ti.kernel
def _step_sums_kernel(frames: ti.types.ndarray(dtype=ti.f32, ndim=3), has_saturation: ti.i32,
                      saturation: ti.f32, sums: ti.types.ndarray(dtype=ti.f64, ndim=1)):
    """sums[0] += sum (d14 - d23) d23, sums[1] += sum d23^2 over usable pixels (carre_step)."""
    height = frames.shape[1]
    width = frames.shape[2]
    for i, t in ti.ndrange(height, (width + _RUN - 1) // _RUN):
        num = 0.0
        den = 0.0
        for j in range(t * _RUN, ti.min(t * _RUN + _RUN, width)):
            v0 = frames[0, i, j]
            v1 = frames[1, i, j]
            v2 = frames[2, i, j]
            v3 = frames[3, i, j]
            ok = _is_finite(v0) & _is_finite(v1) & _is_finite(v2) & _is_finite(v3)
            ok = ok & ((has_saturation == 0) | ((v0 < saturation) & (v1 < saturation)
                                                & (v2 < saturation) & (v3 < saturation)))
            d14 = ti.select(ok, v0 - v3, 0.0)
            d23 = ti.select(ok, v1 - v2, 0.0)
            num += (d14 - d23) * d23
            den += d23 * d23
        sums[0] += ti.cast(num, ti.f64)
        sums[1] += ti.cast(den, ti.f64)


@dataclass(frozen=True)
class _CarrePrepared:
    frames: np.ndarray          # (4, H, W) float32, C-contiguous
    saturation: float | None    # exactly representable in float32, or None
    step_rad: float | None      # given step, or None (estimate)


def _check_step(step_rad) -> float:
    step = float(step_rad)
    if not (np.isfinite(step) and 0.0 < step < math.pi):
        raise ValueError(f"step_rad must be in (0, pi) (Carré's formula needs cos(step/2) > 0), "
                         f"got {step_rad!r}")
    return step


def _carre_prepare(frames, step_rad, saturation) -> _CarrePrepared:
    frames = _as_real_array(frames, "frames")
    if frames.ndim != 3 or frames.shape[0] != 4:
        raise ValueError(f"frames must be (4, H, W) (the four steps of one azimuth and period), "
                         f"got {_shape_str(frames)}")
    if step_rad is not None:
        step_rad = _check_step(step_rad)
    if saturation is not None:
        saturation = float(saturation)
        if not np.isfinite(saturation):
            raise ValueError(f"saturation must be finite or None, got {saturation}")
        saturation = float(np.float32(saturation))
    return _CarrePrepared(np.ascontiguousarray(frames, dtype=np.float32), saturation, step_rad)


def _step_from_sums(num: float, den: float) -> float:
    """phase_shift.carre_step's rule: cos(delta) = sum (d14 - d23) d23 / (2 sum d23^2)."""
    if not den > 0.0:
        raise ValueError("no fringe modulation to estimate the phase step from")
    return float(np.arccos(np.clip(num / (2.0 * den), -0.999, 0.999)))


def _launch_step(p: _CarrePrepared) -> float:
    runtime.ensure_initialized()
    sums = np.zeros(2, np.float64)
    if p.frames.shape[1] * p.frames.shape[2] > 0:
        _step_sums_kernel(p.frames, int(p.saturation is not None),
                          0.0 if p.saturation is None else p.saturation, sums)
    return _step_from_sums(float(sums[0]), float(sums[1]))


def _carre_constants(step: float):
    """(offset 3 delta / 2, 1 / (8 sin^2(delta/2) cos(delta/2)), w14, w23) for a step delta."""
    w14, w23, _ = fringe_mean_coefficients(step)
    scale = 8.0 * math.sin(step / 2.0) ** 2 * math.cos(step / 2.0)
    return 1.5 * step, 1.0 / scale, w14, w23


def _carre_empty(height: int, width: int, step: float) -> CarreResult:
    return CarreResult(phase=np.empty((height, width), np.float32),
                       modulation=np.empty((height, width), np.float32),
                       mean=np.empty((height, width), np.float32),
                       ratio=np.empty((height, width), np.float32),
                       saturated=np.empty((height, width), bool), step_rad=float(step))


def _launch_carre(p: _CarrePrepared, out: CarreResult, per_pixel: bool | None = None) -> None:
    """Run the Carré kernel with step ``out.step_rad`` into preallocated ``out`` (no allocation).

    Private; the benchmark uses it to time the bare kernel.  ``per_pixel`` picks the driver
    (default: a thread per pixel on GPU backends, runs of pixels on CPU backends).
    """
    info = runtime.ensure_initialized()
    if p.frames.shape[1] * p.frames.shape[2] == 0:
        return
    if per_pixel is None:
        per_pixel = info.backend in _GPU_BACKENDS
    offset, inv_scale, w14, w23 = _carre_constants(out.step_rad)
    _carre_kernel(p.frames, int(p.saturation is not None),
                  0.0 if p.saturation is None else p.saturation, offset, inv_scale, w14, w23,
                  out.phase, out.modulation, out.mean, out.ratio, out.saturated.view(np.uint8),
                  bool(per_pixel))


def estimate_carre_step(frames, *, saturation=None) -> float:
    """Global Carré phase step delta (radians) of four frames (Taichi reduction).

    The rule of :func:`kernels.phase_shift.carre_step` (least squares of
    (I1 - I4) - (I2 - I3) = 2 cos(delta) (I2 - I3) over the pixels, cos clipped to +-0.999),
    over the pixels whose four frames are finite and below ``saturation``.

    Parameters
    ----------
    frames : (4, H, W) array_like
        The four frames of one (azimuth, period), in step order.
    saturation : float, optional
        Pixels with any frame >= saturation are left out.

    Returns
    -------
    float
        delta in (0, pi).

    Raises
    ------
    ValueError
        ``frames`` not (4, H, W), or no modulation to fit.
    """
    return _launch_step(_carre_prepare(frames, None, saturation))


def carre_phase(frames, *, step_rad=None, saturation=None) -> CarreResult:
    """Carré phase (Eq. 6-8) and data quality of four frames of one (azimuth, period) (Taichi).

    Parameters
    ----------
    frames : (4, H, W) array_like
        Corrected linear frames k = 0..3 (the paper's I1..I4), I_k = A + B cos(Phi + k delta).
        Converted to contiguous float32.
    step_rad : float, optional
        The phase step delta in (0, pi).  Default None: estimated from these frames by
        :func:`estimate_carre_step` (one global value).  Pass the reference plane's estimate
        (``CarreResult.step_rad``) to the object's call so that both share one delta.
    saturation : float, optional
        Level at or above which a frame counts as saturated.  Default None (only non-finite
        values are flagged).

    Returns
    -------
    CarreResult
        ``phase`` = Phi of frame 0 in (-pi, pi], ``modulation`` B, ``mean`` A, ``ratio`` B / A,
        ``saturated`` flag, all (H, W); ``step_rad`` the delta used.

    Raises
    ------
    ValueError
        ``frames`` not (4, H, W) real, ``step_rad`` outside (0, pi), ``saturation`` not finite,
        or (step estimated) no modulation to estimate it from.

    Notes
    -----
    Carré's ratio (Eq. 6) is independent of delta: with c = cos(delta/2), s = sin(delta/2),
    sqrt[(I1 - I4 + I2 - I3)(3(I2 - I3) - (I1 - I4))] = 8B |sin psi| s^2 c and
    I2 + I3 - I1 - I4 = 8B cos psi s^2 c, where psi = Phi + 3 delta / 2 is the phase at the centre
    of the four steps.  The sign of I2 - I3 = 2B sin psi s gives the quadrant (Eq. 7-8), so
    psi = atan2(sign(I2 - I3) sqrt(max(..., 0)), I2 + I3 - I1 - I4) for any delta.

    Going from psi to the phase of frame 0, Phi = psi - 3 delta / 2, needs delta, and so do B
    (the length of the vector above over 8 s^2 c) and A (:func:`kernels.phase_shift.fringe_mean`).
    A global delta is used, not Carré's per-pixel step formula
    (I1 - I4)/(I2 - I3) = 1 + 2 cos delta: delta is observed only through the sin psi terms, so a
    per-pixel estimate has noise ~ sigma / (B |sin psi|) and explodes on the fringes' extrema.
    A wrong delta shifts Phi by the constant 3 (delta_true - delta) / 2, which cancels in
    object minus reference when both use the same delta, and leaves psi, hence the fringe
    positions, exact; B and A are then slightly off (exact for the true delta).

    Non-finite frames give NaN outputs and ``saturated``; finite frames at or above
    ``saturation`` give computed (biased) values and ``saturated``.

    CPU backends run a thread per run of 32 pixels of a row, with a branch-free atan2
    (max error 4e-7 rad), so that LLVM vectorizes the run; GPU backends a thread per pixel.
    :func:`carre_phase_reference` implements the same rule in numpy.

    References
    ----------
    .. [1] Hahn, Baldwin & Duncan, Applied Optics 46 (2007), Section 3B, Eq. 6-8.
    .. [2] P. Carré, "Installation et utilisation du comparateur photoélectrique et
       interférentiel du Bureau International des Poids et Mesures", Metrologia 2 (1966) 13-23.

    Examples
    --------
    >>> import numpy as np
    >>> phi = np.linspace(-3, 3, 12, dtype=np.float32).reshape(3, 4)
    >>> k = np.arange(4).reshape(4, 1, 1)
    >>> frames = 0.5 + 0.3 * np.cos(phi + k * np.radians(75.0))
    >>> res = carre_phase(frames)
    >>> round(float(np.degrees(res.step_rad)), 3), bool(np.allclose(res.phase, phi, atol=1e-5))
    (75.0, True)
    >>> bool(np.allclose(res.modulation, 0.3, atol=1e-5) and np.allclose(res.mean, 0.5, atol=1e-5))
    True
    """
    p = _carre_prepare(frames, step_rad, saturation)
    step = p.step_rad if p.step_rad is not None else _launch_step(p)
    out = _carre_empty(p.frames.shape[1], p.frames.shape[2], step)
    _launch_carre(p, out)
    return out


def carre_phase_reference(frames, *, step_rad=None, saturation=None) -> CarreResult:
    """Plain numpy reference for :func:`carre_phase` (same rule, float32, ``np.arctan2``).

    The step, when not given, comes from :func:`kernels.phase_shift.carre_step` over the
    unsaturated pixels (float64 sums).  Parameters, returns and errors as :func:`carre_phase`.
    """
    p = _carre_prepare(frames, step_rad, saturation)
    f = p.frames
    finite = np.isfinite(f).all(axis=0)
    saturated = ~finite
    if p.saturation is not None:
        with np.errstate(invalid="ignore"):
            saturated |= (f >= np.float32(p.saturation)).any(axis=0)
    step = p.step_rad
    if step is None:
        step = carre_step(f, valid=~saturated)
    offset, inv_scale, w14, w23 = (np.float32(v) for v in _carre_constants(step))
    i1, i2, i3, i4 = np.where(finite, f, np.float32(0))          # the paper's I1..I4
    d14, d23 = i1 - i4, i2 - i3
    root = np.sqrt(np.maximum((d14 + d23) * (np.float32(3) * d23 - d14), np.float32(0)))
    sin_part = np.where(d23 < 0, -root, root)                    # Eq. 6-7
    cos_part = (i2 + i3) - (i1 + i4)                             # Eq. 8
    phase = np.arctan2(sin_part, cos_part) - offset
    pi32 = np.float32(np.pi)
    phase = np.where(phase <= -pi32, phase + 2 * pi32, phase)
    modulation = np.hypot(sin_part, cos_part) * inv_scale
    mean = w14 * (i1 + i4) + w23 * (i2 + i3)
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(mean > 0, modulation / mean, np.float32(0))
    nan = np.float32(np.nan)
    return CarreResult(phase=np.where(finite, phase, nan).astype(np.float32),
                       modulation=np.where(finite, modulation, nan).astype(np.float32),
                       mean=np.where(finite, mean, nan).astype(np.float32),
                       ratio=np.where(finite, ratio, nan).astype(np.float32),
                       saturated=saturated, step_rad=float(step))


def phase_difference(object_phase, reference_phase) -> np.ndarray:
    """Object minus reference phase, wrapped to (-pi, pi], float32 (NaN propagates).

    Parameters
    ----------
    object_phase, reference_phase : (..., H, W) array_like
        Wrapped phases of the same (azimuth, period), e.g. ``CarreResult.phase``.

    Returns
    -------
    float32 array of the same shape.

    Raises
    ------
    ValueError
        Shapes that do not match.
    """
    a = np.asarray(object_phase, dtype=np.float32)
    b = np.asarray(reference_phase, dtype=np.float32)
    if a.shape != b.shape:
        raise ValueError(f"object_phase {_shape_str(a)} and reference_phase {_shape_str(b)} "
                         "must have the same shape")
    return _wrap_np(a - b)


def _wrap_np(x: np.ndarray) -> np.ndarray:
    """x - 2 pi ceil((x - pi) / 2 pi): wrapped to (-pi, pi], float32."""
    x = np.asarray(x, dtype=np.float32)
    two_pi = np.float32(_TWO_PI)
    return (x - two_pi * np.ceil((x - np.float32(math.pi)) / two_pi)).astype(np.float32)


# ----------------------------------------------------------------------------------------------
# 2. Hierarchical temporal unwrapping
# ----------------------------------------------------------------------------------------------

@ti.func
def _wrap(x):
    """x - 2 pi ceil((x - pi) / 2 pi): wrapped to (-pi, pi]."""
    return x - _TWO_PI * ti.ceil((x - math.pi) * (1.0 / _TWO_PI))


@ti.func
def _unwrap_run(phase: ti.template(), ratios: ti.template(), tolerance, coarsest_limit,
                unwrapped: ti.template(), order_error: ti.template(),
                max_disagreement: ti.template(), first_error_level: ti.template(),
                i, j0, n):
    """Pixels (i, j0) .. (i, j0 + n - 1), n <= _LANES: levels outer, pixels inner.

    Per-pixel state lives in small local arrays so that each pass over a level is a straight loop
    over contiguous pixels, which LLVM vectorizes (a loop over the levels innermost would not be).
    """
    levels = phase.shape[0]
    prev = ti.Vector([0.0] * _LANES, dt=ti.f32)
    worst = ti.Vector([0.0] * _LANES, dt=ti.f32)
    first = ti.Vector([-1] * _LANES, dt=ti.i32)
    bad = ti.Vector([0] * _LANES, dt=ti.i32)
    for t in range(n):
        v = phase[0, i, j0 + t]
        ok = _is_finite(v)
        bad[t] = ti.select(ok, 0, 1)
        coarse = _wrap(ti.select(ok, v, 0.0))       # the coarsest is taken as unwrapped ...
        prev[t] = coarse
        first[t] = ti.select(ti.abs(coarse) > coarsest_limit, 0, -1)   # ... within its range
    for level in range(1, levels):
        r = ratios[level]
        for t in range(n):
            v = phase[level, i, j0 + t]
            ok = _is_finite(v)
            v = ti.select(ok, v, 0.0)
            predicted = r * prev[t]
            m = ti.floor((predicted - v) * (1.0 / _TWO_PI) + 0.5)   # fringe order
            u = v + _TWO_PI * m
            d = ti.abs(predicted - u)
            worst[t] = ti.max(worst[t], d)
            first[t] = ti.select((first[t] < 0) & (d > tolerance), level, first[t])
            bad[t] = bad[t] | ti.select(ok, 0, 1)
            prev[t] = u
    for t in range(n):
        nonfinite = bad[t] != 0
        err = (first[t] >= 0) & (bad[t] == 0)
        unwrapped[i, j0 + t] = _nan_where(nonfinite | err, prev[t])
        order_error[i, j0 + t] = ti.cast(ti.select(err, 1, 0), ti.u8)
        max_disagreement[i, j0 + t] = _nan_where(nonfinite, worst[t])
        first_error_level[i, j0 + t] = ti.select(err, first[t], -1)


@ti.func
def _unwrap_pixel(phase: ti.template(), ratios: ti.template(), tolerance, coarsest_limit,
                  unwrapped: ti.template(), order_error: ti.template(),
                  max_disagreement: ti.template(), first_error_level: ti.template(), i, j):
    """One pixel, scalar code (GPU driver).  Same rule as _unwrap_run."""
    levels = phase.shape[0]
    v0 = phase[0, i, j]
    ok0 = _is_finite(v0)
    bad = ti.select(ok0, 0, 1)
    prev = _wrap(ti.select(ok0, v0, 0.0))
    worst = 0.0
    first = ti.select(ti.abs(prev) > coarsest_limit, 0, -1)
    for level in range(1, levels):
        v = phase[level, i, j]
        ok = _is_finite(v)
        v = ti.select(ok, v, 0.0)
        predicted = ratios[level] * prev
        m = ti.floor((predicted - v) * (1.0 / _TWO_PI) + 0.5)
        u = v + _TWO_PI * m
        d = ti.abs(predicted - u)
        worst = ti.max(worst, d)
        first = ti.select((first < 0) & (d > tolerance), level, first)
        bad = bad | ti.select(ok, 0, 1)
        prev = u
    nonfinite = bad != 0
    err = (first >= 0) & (bad == 0)
    unwrapped[i, j] = _nan_where(nonfinite | err, prev)
    order_error[i, j] = ti.cast(ti.select(err, 1, 0), ti.u8)
    max_disagreement[i, j] = _nan_where(nonfinite, worst)
    first_error_level[i, j] = ti.select(err, first, -1)


@ti.kernel
def _unwrap_kernel(phase: ti.types.ndarray(dtype=ti.f32, ndim=3),
                   ratios: ti.types.ndarray(dtype=ti.f32, ndim=1), tolerance: ti.f32,
                   coarsest_limit: ti.f32,
                   unwrapped: ti.types.ndarray(dtype=ti.f32, ndim=2),
                   order_error: ti.types.ndarray(dtype=ti.u8, ndim=2),
                   max_disagreement: ti.types.ndarray(dtype=ti.f32, ndim=2),
                   first_error_level: ti.types.ndarray(dtype=ti.i32, ndim=2),
                   per_pixel: ti.template()):
    height = phase.shape[1]
    width = phase.shape[2]
    if ti.static(per_pixel):
        for i, j in ti.ndrange(height, width):
            _unwrap_pixel(phase, ratios, tolerance, coarsest_limit, unwrapped, order_error,
                          max_disagreement, first_error_level, i, j)
    else:
        for i, t in ti.ndrange(height, (width + _LANES - 1) // _LANES):
            j0 = t * _LANES
            _unwrap_run(phase, ratios, tolerance, coarsest_limit, unwrapped, order_error,
                        max_disagreement, first_error_level, i, j0, ti.min(_LANES, width - j0))


@dataclass(frozen=True)
class _UnwrapPrepared:
    phase: np.ndarray       # (L, H, W) float32, C-contiguous, coarsest first
    ratios: np.ndarray      # (L,) float32: ratios[l] = p_{l-1} / p_l, ratios[0] = 1
    tolerance: float        # exactly representable in float32
    coarsest_limit: float   # exactly representable in float32


def _unwrap_prepare(wrapped, periods_mm, tolerance_rad, coarsest_limit_rad) -> _UnwrapPrepared:
    wrapped = _as_real_array(wrapped, "wrapped")
    if wrapped.ndim != 3 or wrapped.shape[0] < 1:
        raise ValueError("wrapped must be (L, H, W): one wrapped phase difference per period, "
                         f"coarsest first, got {_shape_str(wrapped)}")
    periods = _as_real_array(periods_mm, "periods_mm").astype(np.float64)
    if periods.shape != (wrapped.shape[0],):
        raise ValueError(f"periods_mm must be (L,) with L = wrapped.shape[0] = "
                         f"{wrapped.shape[0]}, got {_shape_str(periods)}")
    if not (np.all(np.isfinite(periods)) and np.all(periods > 0)):
        raise ValueError(f"periods_mm must be finite and positive, got {periods.tolist()}")
    if np.any(np.diff(periods) >= 0):
        raise ValueError("periods_mm must decrease strictly (coarsest first), "
                         f"got {periods.tolist()}")
    tolerance = float(tolerance_rad)
    if not (np.isfinite(tolerance) and 0.0 < tolerance <= math.pi):
        raise ValueError(f"tolerance_rad must be in (0, pi], got {tolerance_rad!r}")
    limit = float(coarsest_limit_rad)
    if not (np.isfinite(limit) and 0.0 < limit <= math.pi):
        raise ValueError(f"coarsest_limit_rad must be in (0, pi], got {coarsest_limit_rad!r}")
    ratios = np.ones(periods.shape, np.float64)
    ratios[1:] = periods[:-1] / periods[1:]
    return _UnwrapPrepared(np.ascontiguousarray(wrapped, dtype=np.float32),
                           np.ascontiguousarray(ratios, dtype=np.float32),
                           float(np.float32(tolerance)), float(np.float32(limit)))


def _unwrap_empty(height: int, width: int) -> UnwrapResult:
    return UnwrapResult(unwrapped=np.empty((height, width), np.float32),
                        order_error=np.empty((height, width), bool),
                        max_disagreement=np.empty((height, width), np.float32),
                        first_error_level=np.empty((height, width), np.int32))


def _launch_unwrap(p: _UnwrapPrepared, out: UnwrapResult, per_pixel: bool | None = None) -> None:
    """Run the unwrapping kernel into preallocated ``out`` (private; used by the benchmark)."""
    info = runtime.ensure_initialized()
    if p.phase.shape[1] * p.phase.shape[2] == 0:
        return
    if per_pixel is None:
        per_pixel = info.backend in _GPU_BACKENDS
    _unwrap_kernel(p.phase, p.ratios, p.tolerance, p.coarsest_limit, out.unwrapped,
                   out.order_error.view(np.uint8), out.max_disagreement, out.first_error_level,
                   bool(per_pixel))


def unwrap_phase(wrapped, periods_mm, *, tolerance_rad=DEFAULT_ORDER_TOLERANCE_RAD,
                 coarsest_limit_rad=math.pi) -> UnwrapResult:
    """Hierarchical temporal unwrapping over the doubled frequencies, coarsest first (Taichi).

    Parameters
    ----------
    wrapped : (L, H, W) array_like
        Object minus reference phase difference of one azimuth for each period, coarsest first
        (e.g. :func:`phase_difference` of two ``CarreResult.phase``).  Any multiple of 2 pi in a
        value is irrelevant (the coarsest is wrapped to (-pi, pi], the finer ones get their
        order).  NaN marks unusable pixels.
    periods_mm : (L,) array_like
        The periods p_0 > p_1 > ... (mm on the reference plane).  Nominally p_{l+1} = p_l / 2;
        the actual ratios p_{l-1} / p_l are used.
    tolerance_rad : float, optional
        Fringe-order tolerance in (0, pi]; default :data:`DEFAULT_ORDER_TOLERANCE_RAD` (pi/2).
    coarsest_limit_rad : float, optional
        Largest |Phi_0| the depth range allows, in (0, pi]: a coarsest value beyond it (out of
        range, or wrapped by noise) is an order error at level 0.  E.g.
        2 pi h_max tan(theta) / p_0 plus a few noise sigmas.  Default pi (no test).

    Returns
    -------
    UnwrapResult
        ``unwrapped`` finest-level phase difference (NaN where flagged or not finite),
        ``order_error``, ``max_disagreement``, ``first_error_level``, all (H, W).

    Raises
    ------
    ValueError
        ``wrapped`` not (L, H, W), ``periods_mm`` not (L,) finite, positive and strictly
        decreasing, or ``tolerance_rad`` or ``coarsest_limit_rad`` outside (0, pi].

    Notes
    -----
    Phi_0 = wrap(phi_0): the coarsest period must exceed 2 |h|max tan(theta), with a margin for
    its noise, so that its phase difference never wraps; where |Phi_0| > ``coarsest_limit_rad``
    the pixel is an order error at level 0.  For l >= 1, with r_l = p_{l-1} / p_l:
    m = floor((r_l Phi_{l-1} - phi_l) / 2 pi + 1/2), Phi_l = phi_l + 2 pi m, and the
    disagreement d_l = |r_l Phi_{l-1} - Phi_l| (<= pi by construction).  A pixel is an order
    error when d_l > ``tolerance_rad`` at any level; its ``unwrapped`` is NaN, not silently kept.
    An order error of exactly a multiple of 2 pi / r in a coarser level (e.g. a wrapped coarsest
    level) cannot be seen by this test; a corrupted coarse value in general can.

    CPU backends run a thread per run of 32 pixels of a row, levels outer, so that LLVM vectorizes
    across pixels; GPU backends a thread per pixel.  :func:`unwrap_phase_reference` implements
    the same rule in numpy.

    References
    ----------
    .. [1] Hahn, Baldwin & Duncan, Applied Optics 46 (2007), Section 3B.
    .. [2] J. M. Huntley, H. Saldner, "Temporal phase-unwrapping algorithm for automated
       interferogram analysis", Applied Optics 32 (1993) 3047-3052.

    Examples
    --------
    >>> import numpy as np
    >>> periods = np.array([8.0, 4.0, 2.0, 1.0])
    >>> true = np.linspace(-20, 20, 30, dtype=np.float32).reshape(1, 5, 6)   # finest level, rad
    >>> wrapped = (true * periods[-1] / periods[:, None, None]).astype(np.float32)
    >>> wrapped = np.angle(np.exp(1j * wrapped)).astype(np.float32)
    >>> res = unwrap_phase(wrapped, periods)
    >>> bool(np.allclose(res.unwrapped, true[0], atol=1e-4)), bool(res.order_error.any())
    (True, False)
    """
    p = _unwrap_prepare(wrapped, periods_mm, tolerance_rad, coarsest_limit_rad)
    out = _unwrap_empty(p.phase.shape[1], p.phase.shape[2])
    _launch_unwrap(p, out)
    return out


def unwrap_phase_reference(wrapped, periods_mm, *, tolerance_rad=DEFAULT_ORDER_TOLERANCE_RAD,
                           coarsest_limit_rad=math.pi) -> UnwrapResult:
    """Plain numpy reference for :func:`unwrap_phase` (same rule, float32, a loop over levels).

    Parameters, returns and errors as :func:`unwrap_phase`.
    """
    p = _unwrap_prepare(wrapped, periods_mm, tolerance_rad, coarsest_limit_rad)
    phase = p.phase
    finite = np.isfinite(phase).all(axis=0)
    x = np.where(np.isfinite(phase), phase, np.float32(0))
    two_pi = np.float32(_TWO_PI)
    prev = _wrap_np(x[0])
    worst = np.zeros(prev.shape, np.float32)
    first = np.where(np.abs(prev) > np.float32(p.coarsest_limit), np.int32(0), np.int32(-1))
    for level in range(1, phase.shape[0]):
        predicted = p.ratios[level] * prev
        m = np.floor((predicted - x[level]) * np.float32(1.0 / _TWO_PI) + np.float32(0.5))
        u = x[level] + two_pi * m
        d = np.abs(predicted - u)
        worst = np.maximum(worst, d)
        first = np.where((first < 0) & (d > np.float32(p.tolerance)), np.int32(level), first)
        prev = u
    err = (first >= 0) & finite
    nan = np.float32(np.nan)
    return UnwrapResult(unwrapped=np.where(finite & ~err, prev, nan).astype(np.float32),
                        order_error=err,
                        max_disagreement=np.where(finite, worst, nan).astype(np.float32),
                        first_error_level=np.where(err, first, -1).astype(np.int32))


# ----------------------------------------------------------------------------------------------
# 3. Phase to height
# ----------------------------------------------------------------------------------------------

def geometric_height_per_radian(period_mm, polar_deg, phase_increases) -> float:
    """Geometric phase-to-height constant c (mm per radian) of collimated fringes.

    h = c * dphi with dphi = Phi_object - Phi_reference of period ``period_mm`` and
    c = -s p / (2 pi tan(theta)), s = +1 for ``"toward_light"``, -1 for ``"away_from_light"``
    (SCAN_FORMAT.md section 6: a point raised by h is lit by the ray that met the plane
    h tan(theta) farther from the light).  The check on :func:`calibrate_height_per_radian`.

    Parameters
    ----------
    period_mm : float
        Fringe period on the reference plane (the finest, for the unwrapped finest phase).
    polar_deg : float
        Projector polar angle theta in (0, 90) degrees.
    phase_increases : {"toward_light", "away_from_light"}
        The scan's ``phase_increases``.

    Returns
    -------
    float

    Raises
    ------
    ValueError
        Non-positive period, polar angle outside (0, 90), unknown ``phase_increases``.

    Examples
    --------
    >>> round(geometric_height_per_radian(0.6, 35.8, "toward_light"), 6)
    -0.132404
    """
    if phase_increases not in PHASE_INCREASES:
        raise ValueError(f"phase_increases must be one of {', '.join(PHASE_INCREASES)}, "
                         f"got {phase_increases!r}")
    p = float(period_mm)
    if not (np.isfinite(p) and p > 0):
        raise ValueError(f"period_mm must be finite and positive, got {period_mm!r}")
    theta = float(polar_deg)
    if not (np.isfinite(theta) and 0.0 < theta < 90.0):
        raise ValueError(f"polar_deg must be in (0, 90), got {polar_deg!r}")
    return -PHASE_INCREASES[phase_increases] * p / (_TWO_PI * math.tan(math.radians(theta)))


def calibrate_height_per_radian(dphi_cal, known_height_mm, valid=None) -> HeightCalibration:
    """Phase-to-height constant from a flat calibration object of known height.

    c = h_cal / median(dphi_cal over the usable pixels): the paper's calibration, which wins over
    :func:`geometric_height_per_radian` (the check; the caller reports their relative difference).

    Parameters
    ----------
    dphi_cal : (H, W) array_like
        Unwrapped object minus reference phase difference of the calibration plate (finest
        period, ``UnwrapResult.unwrapped``).
    known_height_mm : float
        The plate's height, non-zero.
    valid : (H, W) array_like of bool, optional
        Pixels to use (e.g. well modulated, unsaturated, no order error).  Non-finite
        ``dphi_cal`` is always left out.

    Returns
    -------
    HeightCalibration
        ``(height_per_radian, uncertainty)``.

    Raises
    ------
    ValueError
        Wrong shapes, zero or non-finite height, no usable pixel, or a median phase of 0.
    """
    d = _as_real_array(dphi_cal, "dphi_cal").astype(np.float64)
    if d.ndim != 2:
        raise ValueError(f"dphi_cal must be (H, W), got {_shape_str(d)}")
    h = float(known_height_mm)
    if not (np.isfinite(h) and h != 0.0):
        raise ValueError(f"known_height_mm must be finite and non-zero, got {known_height_mm!r}")
    use = np.isfinite(d)
    if valid is not None:
        valid = np.asarray(valid)
        if valid.shape != d.shape:
            raise ValueError(f"valid must be (H, W) = {d.shape}, got {_shape_str(valid)}")
        use &= valid.astype(bool)
    if not use.any():
        raise ValueError("no usable calibration pixel (valid and finite dphi_cal)")
    values = d[use]
    med = float(np.median(values))
    if med == 0.0:
        raise ValueError("median calibration phase difference is 0: no height signal")
    c = h / med
    per_pixel = h / values[values != 0]
    mad = float(np.median(np.abs(per_pixel - c))) if per_pixel.size else 0.0
    uncertainty = 1.2533 * 1.4826 * mad / math.sqrt(max(per_pixel.size, 1))
    return HeightCalibration(float(c), float(uncertainty))


def phase_to_height(dphi, height_per_radian) -> np.ndarray:
    """h = c * dphi (mm), float32; NaN propagates.

    Parameters
    ----------
    dphi : array_like
        Unwrapped phase difference (radians), e.g. ``UnwrapResult.unwrapped``.
    height_per_radian : float
        c, calibrated or geometric (mm per radian), finite.

    Raises
    ------
    ValueError
        Non-finite constant.
    """
    c = float(height_per_radian)
    if not np.isfinite(c):
        raise ValueError(f"height_per_radian must be finite, got {height_per_radian!r}")
    return (np.asarray(dphi, dtype=np.float32) * np.float32(c)).astype(np.float32)


# ----------------------------------------------------------------------------------------------
# 4. Multi-azimuth selection
# ----------------------------------------------------------------------------------------------

@ti.func
def _select_pixel(heights: ti.template(), weights: ti.template(), tol_map: ti.template(),
                  use_tol_map, tolerance, min_agree, min_weight, min_rel_weight,
                  height: ti.template(), n_agree: ti.template(), n_valid: ti.template(),
                  uncertainty: ti.template(), i, j):
    n_az = heights.shape[0]
    # Validity: finite height and weight, weight > 0, >= min_weight and >= min_rel * best.
    best = 0.0
    for a in range(n_az):
        h = heights[a, i, j]
        w = weights[a, i, j]
        ok = _is_finite(h) & _is_finite(w) & (w > 0.0)
        best = ti.max(best, ti.select(ok, w, 0.0))
    thr = ti.max(min_weight, min_rel_weight * best)
    total = 0.0
    count = 0
    for a in range(n_az):
        h = heights[a, i, j]
        w = weights[a, i, j]
        ok = _is_finite(h) & _is_finite(w) & (w > 0.0) & (w >= thr)
        total += ti.select(ok, w, 0.0)
        count += ti.select(ok, 1, 0)
    # Weighted median: mean of the lower one (smallest h_a with 2 W(h <= h_a) >= W) and the upper
    # one (largest h_a with 2 W(h >= h_a) >= W), by counting (no sort).
    lower = 3.0e38
    upper = -3.0e38
    for a in range(n_az):
        ha = heights[a, i, j]
        wa = weights[a, i, j]
        if _is_finite(ha) & _is_finite(wa) & (wa > 0.0) & (wa >= thr):
            le = 0.0
            ge = 0.0
            for b in range(n_az):
                hb = heights[b, i, j]
                wb = weights[b, i, j]
                okb = _is_finite(hb) & _is_finite(wb) & (wb > 0.0) & (wb >= thr)
                wb = ti.select(okb, wb, 0.0)
                hb = ti.select(okb, hb, 0.0)
                le += ti.select(hb <= ha, wb, 0.0)
                ge += ti.select(hb >= ha, wb, 0.0)
            if 2.0 * le >= total:
                lower = ti.min(lower, ha)
            if 2.0 * ge >= total:
                upper = ti.max(upper, ha)
    median = 0.5 * (lower + upper)
    tol = tolerance
    if use_tol_map != 0:
        tol = tol_map[i, j]
    n = 0
    sw = 0.0
    swh = 0.0
    for a in range(n_az):
        h = heights[a, i, j]
        w = weights[a, i, j]
        ok = _is_finite(h) & _is_finite(w) & (w > 0.0) & (w >= thr)
        if ok & (ti.abs(h - median) <= tol):
            n += 1
            sw += w
            swh += w * h
    hole = (n < min_agree) | (n == 0)
    mean_h = swh / ti.select(sw > 0.0, sw, 1.0)
    ss = 0.0
    for a in range(n_az):
        h = heights[a, i, j]
        w = weights[a, i, j]
        ok = _is_finite(h) & _is_finite(w) & (w > 0.0) & (w >= thr)
        if ok & (ti.abs(h - median) <= tol):
            ss += w * (h - mean_h) * (h - mean_h)
    unc = ti.sqrt(ss / (ti.select(sw > 0.0, sw, 1.0) * ti.cast(ti.max(n - 1, 1), ti.f32)))
    height[i, j] = _nan_where(hole, mean_h)
    uncertainty[i, j] = _nan_where(hole | (n < 2), unc)
    n_agree[i, j] = n
    n_valid[i, j] = count


@ti.kernel
def _select_kernel(heights: ti.types.ndarray(dtype=ti.f32, ndim=3),
                   weights: ti.types.ndarray(dtype=ti.f32, ndim=3),
                   tol_map: ti.types.ndarray(dtype=ti.f32, ndim=2), use_tol_map: ti.i32,
                   tolerance: ti.f32, min_agree: ti.i32, min_weight: ti.f32,
                   min_rel_weight: ti.f32,
                   height: ti.types.ndarray(dtype=ti.f32, ndim=2),
                   n_agree: ti.types.ndarray(dtype=ti.i32, ndim=2),
                   n_valid: ti.types.ndarray(dtype=ti.i32, ndim=2),
                   uncertainty: ti.types.ndarray(dtype=ti.f32, ndim=2)):
    for i, j in ti.ndrange(heights.shape[1], heights.shape[2]):
        _select_pixel(heights, weights, tol_map, use_tol_map, tolerance, min_agree, min_weight,
                      min_rel_weight, height, n_agree, n_valid, uncertainty, i, j)


# Up to this many azimuths the selection is compiled for the exact count (one kernel per count):
# each pixel's heights and weights are loaded once into registers, and the weighted median's
# O(A^2) counting is unrolled into straight-line, vectorizable code (~10x faster than the
# generic kernel above on the CPU for A = 12).  Beyond it the generic kernel runs.
SELECT_UNROLL_MAX_AZIMUTHS = 16


@ti.kernel
def _select_kernel_unrolled(heights: ti.types.ndarray(dtype=ti.f32, ndim=3),
                            weights: ti.types.ndarray(dtype=ti.f32, ndim=3),
                            tol_map: ti.types.ndarray(dtype=ti.f32, ndim=2), use_tol_map: ti.i32,
                            tolerance: ti.f32, min_agree: ti.i32, min_weight: ti.f32,
                            min_rel_weight: ti.f32,
                            height: ti.types.ndarray(dtype=ti.f32, ndim=2),
                            n_agree: ti.types.ndarray(dtype=ti.i32, ndim=2),
                            n_valid: ti.types.ndarray(dtype=ti.i32, ndim=2),
                            uncertainty: ti.types.ndarray(dtype=ti.f32, ndim=2),
                            n_az: ti.template()):
    for i, j in ti.ndrange(heights.shape[1], heights.shape[2]):
        h = ti.Vector.zero(ti.f32, n_az)
        w = ti.Vector.zero(ti.f32, n_az)
        best = 0.0
        for a in ti.static(range(n_az)):
            ha = heights[a, i, j]
            wa = weights[a, i, j]
            ok = _is_finite(ha) & _is_finite(wa) & (wa > 0.0)
            h[a] = ti.select(ok, ha, 0.0)
            w[a] = ti.select(ok, wa, 0.0)  # 0 marks an unusable azimuth from here on
            best = ti.max(best, w[a])
        thr = ti.max(min_weight, min_rel_weight * best)
        total = 0.0
        count = 0
        for a in ti.static(range(n_az)):
            w[a] = ti.select((w[a] > 0.0) & (w[a] >= thr), w[a], 0.0)
            total += w[a]
            count += ti.select(w[a] > 0.0, 1, 0)
        lower = 3.0e38
        upper = -3.0e38
        for a in ti.static(range(n_az)):
            le = 0.0
            ge = 0.0
            for b in ti.static(range(n_az)):
                le += ti.select(h[b] <= h[a], w[b], 0.0)
                ge += ti.select(h[b] >= h[a], w[b], 0.0)
            valid = w[a] > 0.0
            lower = ti.select(valid & (2.0 * le >= total), ti.min(lower, h[a]), lower)
            upper = ti.select(valid & (2.0 * ge >= total), ti.max(upper, h[a]), upper)
        median = 0.5 * (lower + upper)
        tol = tolerance
        if use_tol_map != 0:
            tol = tol_map[i, j]
        n = 0
        sw = 0.0
        swh = 0.0
        for a in ti.static(range(n_az)):
            agree = (w[a] > 0.0) & (ti.abs(h[a] - median) <= tol)
            n += ti.select(agree, 1, 0)
            sw += ti.select(agree, w[a], 0.0)
            swh += ti.select(agree, w[a] * h[a], 0.0)
        hole = (n < min_agree) | (n == 0)
        mean_h = swh / ti.select(sw > 0.0, sw, 1.0)
        ss = 0.0
        for a in ti.static(range(n_az)):
            agree = (w[a] > 0.0) & (ti.abs(h[a] - median) <= tol)
            ss += ti.select(agree, w[a] * (h[a] - mean_h) * (h[a] - mean_h), 0.0)
        unc = ti.sqrt(ss / (ti.select(sw > 0.0, sw, 1.0) * ti.cast(ti.max(n - 1, 1), ti.f32)))
        height[i, j] = _nan_where(hole, mean_h)
        uncertainty[i, j] = _nan_where(hole | (n < 2), unc)
        n_agree[i, j] = n
        n_valid[i, j] = count


@dataclass(frozen=True)
class _SelectPrepared:
    heights: np.ndarray             # (A, H, W) float32
    weights: np.ndarray             # (A, H, W) float32
    tolerance: float | None         # scalar tolerance (float32 exact), or None
    tol_map: np.ndarray | None      # (H, W) float32, or None
    min_agree: int
    min_weight: float
    min_rel_weight: float


_NO_MAP = np.zeros((1, 1), np.float32)


def _select_prepare(heights, modulation, min_agree, tolerance_mm, min_modulation,
                    min_relative_modulation) -> _SelectPrepared:
    heights = _as_real_array(heights, "heights")
    if heights.ndim != 3 or heights.shape[0] < 1:
        raise ValueError(f"heights must be (A, H, W), one height map per azimuth, "
                         f"got {_shape_str(heights)}")
    modulation = _as_real_array(modulation, "modulation")
    if modulation.shape != heights.shape:
        raise ValueError(f"modulation must have the shape of heights {_shape_str(heights)}, "
                         f"got {_shape_str(modulation)}")
    if isinstance(min_agree, bool) or int(min_agree) != min_agree or int(min_agree) < 1:
        raise ValueError(f"min_agree must be an integer >= 1, got {min_agree!r}")
    min_agree = int(min_agree)
    tol_map = None
    tolerance = None
    tol = np.asarray(tolerance_mm, dtype=np.float64)
    if tol.ndim == 0:
        tolerance = float(tol)
        if not (np.isfinite(tolerance) and tolerance >= 0):
            raise ValueError(f"tolerance_mm must be finite and >= 0, got {tolerance_mm!r}")
        tolerance = float(np.float32(tolerance))
    else:
        if tol.shape != heights.shape[1:]:
            raise ValueError(f"tolerance_mm must be a scalar or (H, W) = {heights.shape[1:]}, "
                             f"got {_shape_str(tol)}")
        if not (np.all(np.isfinite(tol)) and np.all(tol >= 0)):
            raise ValueError("tolerance_mm map must be finite and >= 0")
        tol_map = np.ascontiguousarray(tol, dtype=np.float32)
    min_weight = float(min_modulation)
    if not (np.isfinite(min_weight) and min_weight >= 0):
        raise ValueError(f"min_modulation must be finite and >= 0, got {min_modulation!r}")
    rel = float(min_relative_modulation)
    if not (np.isfinite(rel) and 0.0 <= rel <= 1.0):
        raise ValueError(f"min_relative_modulation must be in [0, 1], "
                         f"got {min_relative_modulation!r}")
    return _SelectPrepared(np.ascontiguousarray(heights, dtype=np.float32),
                           np.ascontiguousarray(modulation, dtype=np.float32),
                           tolerance, tol_map, min_agree, float(np.float32(min_weight)),
                           float(np.float32(rel)))


def select_height(heights, modulation, *, min_agree=3, tolerance_mm=0.1, min_modulation=0.0,
                  min_relative_modulation=0.1) -> HeightSelection:
    """One height per pixel from the per-azimuth heights, or a hole (Taichi).

    The rule, per pixel, over the A azimuths:

    1. Azimuth a is *valid* when its height and weight w_a (``modulation``) are finite, w_a > 0,
       w_a >= ``min_modulation`` and w_a >= ``min_relative_modulation`` * max w over the
       azimuths with finite height and positive finite weight.
    2. m = weighted median of the valid heights with weights w: the mean of the lower weighted
       median (smallest h_a with sum of w over h <= h_a at least half the total) and the upper
       one (largest h_a with sum of w over h >= h_a at least half); with equal weights, the
       ordinary median.
    3. Azimuth a *agrees* when valid and |h_a - m| <= tol (``tolerance_mm``, scalar or per pixel).
    4. n = number agreeing.  Where n < ``min_agree``: a hole (height NaN).  Else height =
       sum w h / sum w over the agreeing azimuths, and uncertainty =
       sqrt(sum w (h - height)^2 / (sum w (n - 1))) (the standard error of the mean for equal
       weights; NaN where n < 2).

    Parameters
    ----------
    heights : (A, H, W) array_like
        Heights (mm) of each azimuth, NaN where invalid or flagged (order error, saturation...).
    modulation : (A, H, W) array_like
        Weights, e.g. ``CarreResult.modulation`` (or ``ratio``) of the finest period; NaN or <= 0
        excludes the azimuth.
    min_agree : int, optional
        Fewest agreeing azimuths for a value, >= 1.  Default 3.
    tolerance_mm : float or (H, W) array_like, optional
        Agreement tolerance (mm), >= 0; e.g. a multiple of a per-pixel noise estimate.
        Default 0.1.
    min_modulation : float, optional
        Absolute weight threshold, >= 0.  Default 0.
    min_relative_modulation : float, optional
        Weight threshold relative to the pixel's best azimuth, in [0, 1].  Default 0.1.

    Returns
    -------
    HeightSelection
        ``height`` (NaN in holes), ``n_agree``, ``n_valid``, ``uncertainty``, all (H, W).

    Raises
    ------
    ValueError
        Shapes that do not match, or options out of range.

    Notes
    -----
    A thread per pixel; the weighted median is found by counting (O(A^2), no sort, unrolled for
    A <= ``SELECT_UNROLL_MAX_AZIMUTHS``), the reference by sorting.  Weights are used as given: pass B^2 for inverse-variance weighting
    (phase noise ~ sigma / B).

    References
    ----------
    .. [1] Hahn, Baldwin & Duncan, Applied Optics 46 (2007), Section 3B ("statistical analysis to
       intelligently select an appropriate final value").
    """
    p = _select_prepare(heights, modulation, min_agree, tolerance_mm, min_modulation,
                        min_relative_modulation)
    _, hh, ww = p.heights.shape
    out = HeightSelection(height=np.empty((hh, ww), np.float32),
                          n_agree=np.empty((hh, ww), np.int32),
                          n_valid=np.empty((hh, ww), np.int32),
                          uncertainty=np.empty((hh, ww), np.float32))
    runtime.ensure_initialized()
    if hh * ww > 0:
        args = (p.heights, p.weights, _NO_MAP if p.tol_map is None else p.tol_map,
                int(p.tol_map is not None), 0.0 if p.tolerance is None else p.tolerance,
                p.min_agree, p.min_weight, p.min_rel_weight,
                out.height, out.n_agree, out.n_valid, out.uncertainty)
        n_az = p.heights.shape[0]
        if n_az <= SELECT_UNROLL_MAX_AZIMUTHS and not _force_generic_select:
            _select_kernel_unrolled(*args, n_az)
        else:
            _select_kernel(*args)
    return out


_force_generic_select = False  # tests set it to check the generic kernel against the reference


def select_height_reference(heights, modulation, *, min_agree=3, tolerance_mm=0.1,
                            min_modulation=0.0, min_relative_modulation=0.1) -> HeightSelection:
    """Plain numpy reference for :func:`select_height` (same rule, float64, by sorting).

    Parameters, returns and errors as :func:`select_height`.
    """
    p = _select_prepare(heights, modulation, min_agree, tolerance_mm, min_modulation,
                        min_relative_modulation)
    h = p.heights.astype(np.float64)
    w = p.weights.astype(np.float64)
    ok = np.isfinite(h) & np.isfinite(w) & (np.where(np.isfinite(w), w, 0) > 0)
    best = np.max(np.where(ok, w, 0.0), axis=0)
    thr = np.maximum(p.min_weight, p.min_rel_weight * best)
    valid = ok & (np.where(ok, w, 0.0) >= thr[None])
    n_valid = valid.sum(axis=0).astype(np.int32)

    # Weighted median by sorting the valid heights (invalid ones sort last with weight 0).
    order = np.argsort(np.where(valid, h, np.inf), axis=0, kind="stable")
    hs = np.take_along_axis(np.where(valid, h, np.inf), order, axis=0)
    ws = np.take_along_axis(np.where(valid, w, 0.0), order, axis=0)
    vs = np.take_along_axis(valid, order, axis=0)
    total = ws.sum(axis=0)
    below = np.cumsum(ws, axis=0)                       # W(h <= h_(k)), sorted order
    above = np.cumsum(ws[::-1], axis=0)[::-1]           # W(h >= h_(k))
    lower_ok = vs & (2 * below >= total[None])
    upper_ok = vs & (2 * above >= total[None])
    lower = np.min(np.where(lower_ok, hs, np.inf), axis=0)
    upper = np.max(np.where(upper_ok, hs, -np.inf), axis=0)
    with np.errstate(invalid="ignore"):
        median = 0.5 * (lower + upper)

    tol = p.tolerance if p.tol_map is None else p.tol_map.astype(np.float64)
    with np.errstate(invalid="ignore"):
        agree = valid & (np.abs(np.where(valid, h, 0.0) - median[None]) <= tol)
    n = agree.sum(axis=0).astype(np.int32)
    wa = np.where(agree, w, 0.0)
    sw = wa.sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = (wa * np.where(agree, h, 0.0)).sum(axis=0) / sw
        ss = (wa * (np.where(agree, h, 0.0) - mean[None]) ** 2).sum(axis=0)
        unc = np.sqrt(ss / (sw * np.maximum(n - 1, 1)))
    hole = (n < p.min_agree) | (n == 0)
    return HeightSelection(height=np.where(hole, np.nan, mean).astype(np.float32),
                           n_agree=n, n_valid=n_valid,
                           uncertainty=np.where(hole | (n < 2), np.nan, unc).astype(np.float32))
