"""Carré's phase for four frames with an equal but unknown step (paper Eq. 6-8), Taichi kernel
and numpy reference, with the four-frame step and fringe-mean arithmetic it needs.

Frames k = 0..3 (the paper's I1..I4): ``I_k = A + B cos(Phi + k delta)``.  Carré's formula
returns the phase at the centre of the four steps, ``psi = Phi + 3 delta / 2``; the functions
here return ``Phi``, the phase of frame 0, like every estimator of the package.
"""

# No ``from __future__ import annotations``: Taichi reads the kernels' annotations as objects.
import math
from dataclasses import dataclass, replace

import numpy as np
import taichi as ti

from kernels import runtime
from kernels._checks import _as_real_array, _check_saturation, _shape_str
from kernels._tifuncs import is_finite, lane_span

from ._common import LANES, PI32, RUN, atan2, nan_where, per_pixel_driver

CARRE_FRAMES = 4
"""Carré's formula takes exactly four frames."""


@dataclass(frozen=True)
class PhaseResult:
    """Wrapped phase and data quality of the N frames of one (azimuth, period).  All (H, W)."""

    phase: np.ndarray
    """float32 phase Phi of frame 0 (I_k = A + B cos(Phi + k delta), k = 0..N-1), radians in
    (-pi, pi]; NaN where any frame is not finite."""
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
    pixels keep their (biased) phase; drop them downstream.

    ``modulation``, ``mean``, ``ratio`` and ``saturated`` are None when a kernel was asked not
    to compute them (``outputs`` of :class:`kernels.structured_light.LsqKernel`)."""
    step_rad: float
    """The phase step delta used (given, or estimated from the frames)."""
    estimator: str = "carre"
    """The estimator that produced it (:data:`kernels.structured_light.ESTIMATORS`)."""


CarreResult = PhaseResult
"""The name :func:`carre_phase` has always returned; the same type as :class:`PhaseResult`."""


PHASE_OUTPUTS = ("phase", "modulation", "mean", "ratio", "saturated")
"""The fields of a :class:`PhaseResult` a kernel can compute (``phase`` always)."""


def reference_saturated(frames: np.ndarray, saturation) -> tuple:
    """The numpy references' masks of (N, H, W) float32 frames: (every frame finite,
    ``PhaseResult.saturated``: a frame not finite or >= ``saturation`` when given)."""
    finite = np.isfinite(frames).all(axis=0)
    saturated = ~finite
    if saturation is not None:
        with np.errstate(invalid="ignore"):
            saturated |= (frames >= np.float32(saturation)).any(axis=0)
    return finite, saturated


def reference_result(finite, saturated, phase, modulation, mean, step_rad, estimator):
    """The numpy references' PhaseResult from float32 maps: phase wrapped into (-pi, pi],
    ratio B / A (0 where A <= 0), NaN where a frame is not finite."""
    pi32 = np.float32(np.pi)
    phase = np.where(phase <= -pi32, phase + 2 * pi32, phase)
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(mean > 0, modulation / mean, np.float32(0))
    nan = np.float32(np.nan)
    return PhaseResult(
        phase=np.where(finite, phase, nan).astype(np.float32),
        modulation=np.where(finite, modulation, nan).astype(np.float32),
        mean=np.where(finite, mean, nan).astype(np.float32),
        ratio=np.where(finite, ratio, nan).astype(np.float32),
        saturated=saturated,
        step_rad=step_rad,
        estimator=estimator,
    )


def empty_result(
    height: int, width: int, step: float, estimator: str, outputs=PHASE_OUTPUTS
) -> PhaseResult:
    """Uninitialized (H, W) outputs for a phase kernel to fill (None where not in outputs)."""

    def make(name, dtype):
        return np.empty((height, width), dtype) if name in outputs else None

    return PhaseResult(
        phase=make("phase", np.float32),
        modulation=make("modulation", np.float32),
        mean=make("mean", np.float32),
        ratio=make("ratio", np.float32),
        saturated=make("saturated", bool),
        step_rad=float(step),
        estimator=estimator,
    )


# ----------------------------------------------------------------------------------------------
# Four-frame step and fringe mean (numpy)
# ----------------------------------------------------------------------------------------------


def carre_step(frames: np.ndarray, valid: np.ndarray | None = None) -> float:
    """Global Carré phase step delta (radians) of four phase-shifted frames (numpy).

    Parameters
    ----------
    frames : (4, H, W) float array
        The four frames k = 0..3 in step order (NaN where unusable).
    valid : (H, W) bool, optional
        Pixels to use; default: all finite pixels.

    Returns
    -------
    float
        delta in (0, pi), from the least-squares fit of (I_0 - I_3) - (I_1 - I_2) =
        2 cos(delta) (I_1 - I_2) over the pixels (Carré's (I_0 - I_3) / (I_1 - I_2) =
        1 + 2 cos(delta); well-modulated pixels dominate the fit), cos clipped to +-0.999.

    Raises
    ------
    ValueError
        Wrong shape, or no modulation to fit.

    Notes
    -----
    A projector's second harmonic biases this estimate (on real frames with B2/B1 ~ 0.2 it
    drifts to 93-99 degrees for a true 90); :func:`kernels.structured_light.estimate_phase_steps`
    does not have that bias.
    """
    f = np.asarray(frames, dtype=np.float64)
    if f.ndim != 3 or f.shape[0] != CARRE_FRAMES:
        raise ValueError(f"frames must be (4, H, W), got {f.shape}")
    d03 = f[0] - f[3]
    d12 = f[1] - f[2]
    ok = np.isfinite(d03) & np.isfinite(d12)
    if valid is not None:
        ok &= valid
    den = 2.0 * np.sum(d12[ok] ** 2)
    if not ok.any() or den <= 0:
        raise ValueError("no fringe modulation to estimate the phase step from")
    cos_a = float(np.sum((d03[ok] - d12[ok]) * d12[ok]) / den)
    return float(np.arccos(np.clip(cos_a, -0.999, 0.999)))


def fringe_mean_coefficients(step_rad: float) -> tuple[float, float, float]:
    """Weights (w03, w12, variance factor) of the four-frame fringe mean for a step delta.

    A = w03 (I_0 + I_3) + w12 (I_1 + I_2), exact for any delta in (0, pi); for 90 degrees both
    weights are 1/4.  The variance factor is var(A) / sigma^2 for independent frame noise sigma.
    """
    c1, c3 = np.cos(step_rad / 2.0), np.cos(1.5 * step_rad)
    den = 2.0 * (c1 - c3)
    w03, w12 = c1 / den, -c3 / den
    return float(w03), float(w12), float(2.0 * (w03**2 + w12**2))


def fringe_mean(frames: np.ndarray, step_rad: float = np.pi / 2) -> np.ndarray:
    """Per-pixel fringe mean A of four frames with step delta (numpy).

    Parameters
    ----------
    frames : (4, H, W) float array
    step_rad : float
        The phase step delta, e.g. from :func:`carre_step`.

    Returns
    -------
    (H, W) float32
        A = [cos(delta/2)(I_0 + I_3) - cos(3 delta/2)(I_1 + I_2)] /
        (2 (cos(delta/2) - cos(3 delta/2))).
    """
    f = np.asarray(frames, dtype=np.float32)
    if f.ndim != 3 or f.shape[0] != CARRE_FRAMES:
        raise ValueError(f"frames must be (4, H, W), got {f.shape}")
    w03, w12, _ = fringe_mean_coefficients(step_rad)
    return (w03 * (f[0] + f[3]) + w12 * (f[1] + f[2])).astype(np.float32)


# ----------------------------------------------------------------------------------------------
# Taichi: Carré phase and the step reduction
# ----------------------------------------------------------------------------------------------


@ti.func
def _carre_math(
    frames: ti.template(), i, j, has_saturation, saturation, offset, inv_scale, w03, w12
):
    """(Phi, B, A, B / A, flag) of pixel (i, j)'s frames; flag 0 ok, 1 saturated, 2 not finite."""
    v0, v1, v2, v3 = frames[0, i, j], frames[1, i, j], frames[2, i, j], frames[3, i, j]
    ok = is_finite(v0) & is_finite(v1) & is_finite(v2) & is_finite(v3)
    # Zero the non-finite values so that no NaN or inf enters the arithmetic of any lane.
    v0 = ti.select(ok, v0, 0.0)
    v1 = ti.select(ok, v1, 0.0)
    v2 = ti.select(ok, v2, 0.0)
    v3 = ti.select(ok, v3, 0.0)
    sat = (has_saturation != 0) & (
        (v0 >= saturation) | (v1 >= saturation) | (v2 >= saturation) | (v3 >= saturation)
    )
    d03 = v0 - v3  # I_0 - I_3 = 2B sin(psi) sin(3 delta / 2)
    d12 = v1 - v2  # I_1 - I_2 = 2B sin(psi) sin(delta / 2)   (Eq. 7)
    # Eq. 6 numerator; negative only through noise: clamp to 0.  Its root is
    # 8B |sin psi| sin^2(delta/2) cos(delta/2), signed like I_1 - I_2 (Eq. 7).
    root = ti.sqrt(ti.max((d03 + d12) * (3.0 * d12 - d03), 0.0))
    sin_part = ti.select(d12 < 0.0, -root, root)
    cos_part = (v1 + v2) - (v0 + v3)  # Eq. 8: 8B cos(psi) sin^2(delta/2) cos(delta/2)
    phi = atan2(sin_part, cos_part) - offset  # psi - 3 delta / 2 = Phi
    phi = ti.select(phi <= -PI32, phi + 2.0 * PI32, phi)
    b = ti.sqrt(sin_part * sin_part + cos_part * cos_part) * inv_scale
    a = w03 * (v0 + v3) + w12 * (v1 + v2)
    q = ti.select(a > 0.0, b / ti.select(a > 0.0, a, 1.0), 0.0)
    flag = ti.select(ok, ti.select(sat, 1.0, 0.0), 2.0)
    return phi, b, a, q, flag


@ti.func
def store_phase(
    phase: ti.template(),
    modulation: ti.template(),
    mean: ti.template(),
    ratio: ti.template(),
    saturated: ti.template(),
    i,
    j,
    phi,
    b,
    a,
    q,
    flag,
):
    """One pixel's outputs (flag 0 ok, 1 saturated, 2 not finite: NaN outputs)."""
    bad = flag > 1.5
    phase[i, j] = nan_where(bad, phi)
    modulation[i, j] = nan_where(bad, b)
    mean[i, j] = nan_where(bad, a)
    ratio[i, j] = nan_where(bad, q)
    saturated[i, j] = ti.cast(ti.select(flag > 0.5, 1, 0), ti.u8)


@ti.kernel
def _carre_kernel(
    frames: ti.types.ndarray(dtype=ti.f32, ndim=3),
    has_saturation: ti.i32,
    saturation: ti.f32,
    offset: ti.f32,
    inv_scale: ti.f32,
    w03: ti.f32,
    w12: ti.f32,
    phase: ti.types.ndarray(dtype=ti.f32, ndim=2),
    modulation: ti.types.ndarray(dtype=ti.f32, ndim=2),
    mean: ti.types.ndarray(dtype=ti.f32, ndim=2),
    ratio: ti.types.ndarray(dtype=ti.f32, ndim=2),
    saturated: ti.types.ndarray(dtype=ti.u8, ndim=2),
    per_pixel: ti.template(),
):
    height = frames.shape[1]
    width = frames.shape[2]
    if ti.static(per_pixel):
        for i, j in ti.ndrange(height, width):
            phi, b, a, q, flag = _carre_math(
                frames, i, j, has_saturation, saturation, offset, inv_scale, w03, w12
            )
            store_phase(phase, modulation, mean, ratio, saturated, i, j, phi, b, a, q, flag)
    else:
        # A run of LANES pixels per thread: the math loop only loads from ndarrays and writes
        # local arrays, so LLVM hoists the ndarray metadata and vectorizes it; a store to an
        # ndarray inside it would alias that metadata and keep the loop scalar (4-5x slower).
        for i, t in ti.ndrange(height, (width + LANES - 1) // LANES):
            j0, n = lane_span(t, LANES, width)
            zero = ti.Vector([0.0] * LANES, dt=ti.f32)
            phi, b, a, q, flag = zero, zero, zero, zero, zero
            for u in range(n):
                phi[u], b[u], a[u], q[u], flag[u] = _carre_math(
                    frames, i, j0 + u, has_saturation, saturation, offset, inv_scale, w03, w12
                )
            for u in range(n):
                store_phase(
                    phase,
                    modulation,
                    mean,
                    ratio,
                    saturated,
                    i,
                    j0 + u,
                    phi[u],
                    b[u],
                    a[u],
                    q[u],
                    flag[u],
                )


@ti.kernel
def _step_sums_kernel(
    frames: ti.types.ndarray(dtype=ti.f32, ndim=3),
    has_saturation: ti.i32,
    saturation: ti.f32,
    sums: ti.types.ndarray(dtype=ti.f64, ndim=1),
):
    """sums[0] += sum (d03 - d12) d12, sums[1] += sum d12^2 over usable pixels (carre_step)."""
    height = frames.shape[1]
    width = frames.shape[2]
    for i, t in ti.ndrange(height, (width + RUN - 1) // RUN):
        num = 0.0
        den = 0.0
        for j in range(t * RUN, ti.min(t * RUN + RUN, width)):
            v0 = frames[0, i, j]
            v1 = frames[1, i, j]
            v2 = frames[2, i, j]
            v3 = frames[3, i, j]
            ok = is_finite(v0) & is_finite(v1) & is_finite(v2) & is_finite(v3)
            ok = ok & (
                (has_saturation == 0)
                | ((v0 < saturation) & (v1 < saturation) & (v2 < saturation) & (v3 < saturation))
            )
            d03 = ti.select(ok, v0 - v3, 0.0)
            d12 = ti.select(ok, v1 - v2, 0.0)
            num += (d03 - d12) * d12
            den += d12 * d12
        sums[0] += ti.cast(num, ti.f64)
        sums[1] += ti.cast(den, ti.f64)


def check_carre_step(step_rad) -> float:
    step = float(step_rad)
    if not (np.isfinite(step) and 0.0 < step < math.pi):
        raise ValueError(
            f"step_rad must be in (0, pi) (Carré's formula needs cos(step/2) > 0), got {step_rad!r}"
        )
    return step


def _step_from_sums(num: float, den: float) -> float:
    """carre_step's rule: cos(delta) = sum (d03 - d12) d12 / (2 sum d12^2)."""
    if not den > 0.0:
        raise ValueError("no fringe modulation to estimate the phase step from")
    return float(np.arccos(np.clip(num / (2.0 * den), -0.999, 0.999)))


def carre_constants(step: float):
    """(offset 3 delta / 2, 1 / (8 sin^2(delta/2) cos(delta/2)), w03, w12) for a step delta."""
    w03, w12, _ = fringe_mean_coefficients(step)
    scale = 8.0 * math.sin(step / 2.0) ** 2 * math.cos(step / 2.0)
    return 1.5 * step, 1.0 / scale, w03, w12


def _check_frames(frames) -> np.ndarray:
    frames = _as_real_array(frames, "frames")
    if frames.ndim != 3 or frames.shape[0] != CARRE_FRAMES:
        raise ValueError(
            f"frames must be (4, H, W) (the four steps of one azimuth and period), "
            f"got {_shape_str(frames)}"
        )
    return np.ascontiguousarray(frames, dtype=np.float32)


class CarreKernel:
    """Carré's phase of four frames, prepared once and launched into preallocated outputs.

    Parameters
    ----------
    frames : (4, H, W) array_like
        The frames k = 0..3, converted once to contiguous float32 (kept as ``self.frames``).
    step_rad : float, optional
        The step delta in (0, pi); None: estimated by each :meth:`launch` (a reduction pass).
    saturation : float, optional
        Level at or above which a frame counts as saturated.
    per_pixel : bool, optional
        Force the driver: a thread per pixel (GPU style) or runs of 32 pixels (CPU style).
        Default: by backend.

    Attributes
    ----------
    out : PhaseResult
        The outputs the launches write (allocated once; ``step_rad`` of the latest launch).

    Examples
    --------
    >>> import numpy as np
    >>> k = np.arange(4).reshape(4, 1, 1)
    >>> kern = CarreKernel(0.5 + 0.3 * np.cos(0.7 + k * np.radians(80.0) + np.zeros((2, 3))))
    >>> res = kern.launch()
    >>> round(float(np.degrees(res.step_rad)), 3), round(float(res.phase[0, 0]), 5)
    (80.0, 0.7)
    """

    def __init__(self, frames, *, step_rad=None, saturation=None, per_pixel=None):
        self.frames = _check_frames(frames)
        self.step_rad = None if step_rad is None else check_carre_step(step_rad)
        self.saturation = _check_saturation(saturation)
        self.per_pixel = per_pixel
        _, h, w = self.frames.shape
        self.out = empty_result(
            h, w, math.pi / 2 if self.step_rad is None else self.step_rad, "carre"
        )

    def estimate_step(self) -> float:
        """The global Carré step of the frames (Taichi reduction, carre_step's rule)."""
        runtime.ensure_initialized()
        sums = np.zeros(2, np.float64)
        if self.frames.shape[1] * self.frames.shape[2] > 0:
            _step_sums_kernel(
                self.frames,
                int(self.saturation is not None),
                0.0 if self.saturation is None else self.saturation,
                sums,
            )
        return _step_from_sums(float(sums[0]), float(sums[1]))

    def launch(self) -> PhaseResult:
        """Run the kernel (estimating the step first when none was given); returns ``out``."""
        step = self.step_rad if self.step_rad is not None else self.estimate_step()
        if step != self.out.step_rad:
            self.out = replace(self.out, step_rad=float(step))
        per_pixel = per_pixel_driver(self.per_pixel)
        if self.frames.shape[1] * self.frames.shape[2] == 0:
            return self.out
        offset, inv_scale, w03, w12 = carre_constants(step)
        o = self.out
        _carre_kernel(
            self.frames,
            int(self.saturation is not None),
            0.0 if self.saturation is None else self.saturation,
            offset,
            inv_scale,
            w03,
            w12,
            o.phase,
            o.modulation,
            o.mean,
            o.ratio,
            o.saturated.view(np.uint8),
            bool(per_pixel),
        )
        return self.out


def estimate_carre_step(frames, *, saturation=None) -> float:
    """Global Carré phase step delta (radians) of four frames (Taichi reduction).

    The rule of :func:`carre_step` (least squares of (I_0 - I_3) - (I_1 - I_2) =
    2 cos(delta) (I_1 - I_2) over the pixels, cos clipped to +-0.999), over the pixels whose
    four frames are finite and below ``saturation``.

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
    return CarreKernel(frames, saturation=saturation).estimate_step()


def carre_phase(frames, *, step_rad=None, saturation=None) -> PhaseResult:
    """Carré phase (Eq. 6-8) and data quality of four frames of one (azimuth, period) (Taichi).

    Parameters
    ----------
    frames : (4, H, W) array_like
        Corrected linear frames k = 0..3 (the paper's I1..I4), I_k = A + B cos(Phi + k delta).
        Converted to contiguous float32.
    step_rad : float, optional
        The phase step delta in (0, pi).  Default None: estimated from these frames by
        :func:`estimate_carre_step` (one global value).  Pass the reference plane's estimate
        (``PhaseResult.step_rad``) to the object's call so that both share one delta.
    saturation : float, optional
        Level at or above which a frame counts as saturated.  Default None (only non-finite
        values are flagged).

    Returns
    -------
    PhaseResult
        ``phase`` = Phi of frame 0 in (-pi, pi], ``modulation`` B, ``mean`` A, ``ratio`` B / A,
        ``saturated`` flag, all (H, W); ``step_rad`` the delta used; ``estimator`` "carre".

    Raises
    ------
    ValueError
        ``frames`` not (4, H, W) real, ``step_rad`` outside (0, pi), ``saturation`` not finite,
        or (step estimated) no modulation to estimate it from.

    Notes
    -----
    Carré's ratio (Eq. 6) is independent of delta: with c = cos(delta/2), s = sin(delta/2),
    sqrt[(I_0 - I_3 + I_1 - I_2)(3(I_1 - I_2) - (I_0 - I_3))] = 8B |sin psi| s^2 c and
    I_1 + I_2 - I_0 - I_3 = 8B cos psi s^2 c, where psi = Phi + 3 delta / 2 is the phase at the
    centre of the four steps.  The sign of I_1 - I_2 = 2B sin psi s gives the quadrant
    (Eq. 7-8), so psi = atan2(sign(I_1 - I_2) sqrt(max(..., 0)), I_1 + I_2 - I_0 - I_3) for any
    delta.

    Going from psi to the phase of frame 0, Phi = psi - 3 delta / 2, needs delta, and so do B
    (the length of the vector above over 8 s^2 c) and A (:func:`fringe_mean`).  A global delta
    is used, not Carré's per-pixel step formula: delta is observed only through the sin psi
    terms, so a per-pixel estimate has noise ~ sigma / (B |sin psi|) and explodes on the
    fringes' extrema.  A wrong delta shifts Phi by the constant 3 (delta_true - delta) / 2,
    which cancels in object minus reference when both use the same delta.

    Carré tolerates an unknown step but not a projector's harmonics: the square root's argument
    goes negative once B2/B1 exceeds ~0.18, and on real frames (B2/B1 ~ 0.2) its phase error
    is 20-30x the known-step estimators' (README, "Phase estimators on real frames").

    Non-finite frames give NaN outputs and ``saturated``; finite frames at or above
    ``saturation`` give computed (biased) values and ``saturated``.  CPU backends run a
    thread per run of 32 pixels of a row, with a branch-free atan2 (max error 4e-7 rad);
    GPU backends a thread per pixel (:class:`CarreKernel`).  :func:`carre_phase_reference`
    implements the same rule in numpy.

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
    return CarreKernel(frames, step_rad=step_rad, saturation=saturation).launch()


def carre_phase_reference(frames, *, step_rad=None, saturation=None) -> PhaseResult:
    """Plain numpy reference for :func:`carre_phase` (same rule, float32, ``np.arctan2``).

    The step, when not given, comes from :func:`carre_step` over the unsaturated pixels
    (float64 sums).  Parameters, returns and errors as :func:`carre_phase`.
    """
    f = _check_frames(frames)
    step = None if step_rad is None else check_carre_step(step_rad)
    sat_level = _check_saturation(saturation)
    finite, saturated = reference_saturated(f, sat_level)
    if step is None:
        step = carre_step(f, valid=~saturated)
    offset, inv_scale, w03, w12 = (np.float32(v) for v in carre_constants(step))
    i0, i1, i2, i3 = np.where(finite, f, np.float32(0))
    d03, d12 = i0 - i3, i1 - i2
    root = np.sqrt(np.maximum((d03 + d12) * (np.float32(3) * d12 - d03), np.float32(0)))
    sin_part = np.where(d12 < 0, -root, root)  # Eq. 6-7
    cos_part = (i1 + i2) - (i0 + i3)  # Eq. 8
    phase = np.arctan2(sin_part, cos_part) - offset
    modulation = np.hypot(sin_part, cos_part) * inv_scale
    mean = w03 * (i0 + i3) + w12 * (i1 + i2)
    return reference_result(finite, saturated, phase, modulation, mean, float(step), "carre")
