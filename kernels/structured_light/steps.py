"""The phase steps actually projected, measured on the frames (Taichi reduction, numpy
reference): the frame-wise half of Wang & Han's advanced iterative algorithm, which the
projector's harmonics do not bias (Carré's step estimate, :func:`estimate_carre_step`, they do).
The pipeline reports a scan whose steps are far from the nominal one."""

# No ``from __future__ import annotations``: Taichi reads the kernels' annotations as objects.
from dataclasses import dataclass

import numpy as np
import taichi as ti

from kernels import runtime
from kernels._checks import _check_integer, _check_saturation
from kernels._tifuncs import is_finite

from ._common import RUN, TWO_PI
from .phase import _check_frames, _load_weights, lsq_weights


@ti.kernel
def _step_moments_kernel(
    frames: ti.types.ndarray(dtype=ti.f32, ndim=3),
    weights: ti.types.ndarray(dtype=ti.f32, ndim=2),
    has_saturation: ti.i32,
    saturation: ti.f32,
    row_stride: ti.i32,
    sums: ti.types.ndarray(dtype=ti.f64, ndim=1),
    n: ti.template(),
):
    """The sums of the frame-wise regression I_k = a_k + p_k cos Phi + q_k sin Phi over the
    usable pixels, with cos Phi, sin Phi = (C, S) / |(C, S)| of the least-squares estimate:
    sums[0..5] the Gram matrix of (1, c, s) (11, 1c, 1s, cc, cs, ss), sums[6 + 3k ..] the
    right-hand sides (I_k, I_k c, I_k s); the last entry the pixel count."""
    height = frames.shape[1]
    width = frames.shape[2]
    for r, t in ti.ndrange((height + row_stride - 1) // row_stride, (width + RUN - 1) // RUN):
        i = r * row_stride
        wa, wc, ws = _load_weights(weights, n)
        g = ti.Vector.zero(ti.f32, 6)
        rhs = ti.Vector.zero(ti.f32, 3 * n)
        for j in range(t * RUN, ti.min(t * RUN + RUN, width)):
            v = ti.Vector.zero(ti.f32, n)
            ok = True
            c = 0.0
            s = 0.0
            for k in ti.static(range(n)):
                x = frames[k, i, j]
                fin = is_finite(x)
                ok = ok & fin & ((has_saturation == 0) | (x < saturation))
                v[k] = ti.select(fin, x, 0.0)
                c += wc[k] * v[k]
                s += ws[k] * v[k]
            mag = ti.sqrt(c * c + s * s)
            ok = ok & (mag > 0.0)
            inv = ti.select(ok, 1.0 / ti.select(mag > 0.0, mag, 1.0), 0.0)
            c *= inv
            s *= inv
            one = ti.select(ok, 1.0, 0.0)
            g += ti.Vector([one, c, s, c * c, c * s, s * s])
            for k in ti.static(range(n)):
                x = v[k] * one
                rhs[3 * k] += x
                rhs[3 * k + 1] += x * c
                rhs[3 * k + 2] += x * s
        for q in ti.static(range(6)):
            sums[q] += ti.cast(g[q], ti.f64)
        for q in ti.static(range(3 * n)):
            sums[6 + q] += ti.cast(rhs[q], ti.f64)


@dataclass(frozen=True)
class PhaseSteps:
    """The phase steps of N frames as measured on the frames themselves."""

    steps_rad: tuple
    """delta_k - delta_0 per frame (radians; 0 for frame 0), unwrapped near k * nominal."""
    step_rad: float
    """The equal step that fits them best (least-squares slope over k)."""
    nominal_rad: float
    """The step they were measured against."""
    max_deviation_rad: float
    """max over k of |delta_k - delta_0 - k * nominal|."""
    pixels: int
    """Pixels used (finite, unsaturated)."""


def _steps_from_moments(sums: np.ndarray, n: int, nominal: float) -> PhaseSteps:
    """Solve the frame-wise regressions of :func:`_step_moments_kernel`'s sums."""
    g11, g1c, g1s, gcc, gcs, gss = sums[:6]
    pixels = int(round(g11))
    gram = np.array([[g11, g1c, g1s], [g1c, gcc, gcs], [g1s, gcs, gss]])
    if pixels < 3 or not np.all(np.isfinite(sums)) or np.linalg.cond(gram) > 1e8:
        raise ValueError("no fringe modulation to estimate the phase steps from")
    coef = np.linalg.solve(gram, sums[6 : 6 + 3 * n].reshape(n, 3).T)  # (3, n): a, p, q
    delta = np.arctan2(-coef[2], coef[1])  # p = b cos(delta), q = -b sin(delta)
    k = np.arange(n, dtype=np.float64)
    rel = delta - delta[0]
    rel = k * nominal + np.angle(np.exp(1j * (rel - k * nominal)))  # unwrapped near nominal
    slope = float(np.polyfit(k, rel, 1)[0])
    return PhaseSteps(
        steps_rad=tuple(float(v) for v in rel),
        step_rad=slope,
        nominal_rad=float(nominal),
        max_deviation_rad=float(np.max(np.abs(rel - k * nominal))),
        pixels=pixels,
    )


def estimate_phase_steps(
    frames, *, nominal_step_rad=None, saturation=None, row_stride=1, iterations=4
) -> PhaseSteps:
    """The phase step of each frame, measured on the frames (Taichi reduction).

    The advanced iterative algorithm of Wang & Han: the pixels' phase Phi by least squares with
    the current steps (nominal at first), then per frame the regression over the pixels
    I_k = a_k + p_k cos Phi + q_k sin Phi, whose p_k = b cos(delta_k), q_k = -b sin(delta_k)
    give the step delta_k; ``iterations`` times.

    Unlike Carré's step (:func:`estimate_carre_step`), harmonics of the fringe profile do not
    bias it: a harmonic m of the frame correlates with cos(m Phi), which averages out against
    cos Phi and sin Phi over the many fringes of a field.

    Parameters
    ----------
    frames : (N, H, W) array_like
        3 <= N <= :data:`MAX_FRAMES` frames of one (azimuth, period).
    nominal_step_rad : float, optional
        The intended equal step (default 2 pi / N).
    saturation : float, optional
        Pixels with any frame at or above it are left out (as are non-finite ones).
    row_stride : int
        Use every ``row_stride``-th row (a flat field needs few rows).  Default 1.
    iterations : int
        Passes, >= 1.  Default 4 (a 6-degree step error is then within ~0.1 degree).

    Returns
    -------
    PhaseSteps

    Raises
    ------
    ValueError
        Frames as for :func:`estimate_phase`, bad options, or no modulation.

    References
    ----------
    .. [1] Z. Wang, B. Han, "Advanced iterative algorithm for phase extraction of randomly
       phase-shifted interferograms", Optics Letters 29 (2004) 1671-1673.
    """
    f = _check_frames(frames)
    n = f.shape[0]
    nominal = TWO_PI / n if nominal_step_rad is None else float(nominal_step_rad)
    sat = _check_saturation(saturation)
    stride = _check_integer(row_stride, "row_stride", 1)
    its = _check_integer(iterations, "iterations", 1)
    runtime.ensure_initialized()
    deltas = None
    result = None
    for _ in range(its):
        w = lsq_weights(n, nominal if deltas is None else None, deltas)
        sums = np.zeros(6 + 3 * n, np.float64)
        if f.shape[1] * f.shape[2] > 0:
            _step_moments_kernel(
                f,
                np.ascontiguousarray(w, np.float32),
                int(sat is not None),
                0.0 if sat is None else sat,
                stride,
                sums,
                n,
            )
        result = _steps_from_moments(sums, n, nominal)
        deltas = np.asarray(result.steps_rad)
    return result


def estimate_phase_steps_reference(
    frames, *, nominal_step_rad=None, saturation=None, row_stride=1, iterations=4
) -> PhaseSteps:
    """Plain numpy reference for :func:`estimate_phase_steps` (float64 sums)."""
    f = _check_frames(frames)[:, :: int(row_stride)].astype(np.float64)
    n = f.shape[0]
    nominal = TWO_PI / n if nominal_step_rad is None else float(nominal_step_rad)
    sat = _check_saturation(saturation)
    ok = np.isfinite(f).all(axis=0)
    if sat is not None:
        with np.errstate(invalid="ignore"):
            ok &= (np.where(np.isfinite(f), f, 0) < sat).all(axis=0)
    x = f[:, ok]
    deltas = None
    result = None
    for _ in range(int(iterations)):
        w = lsq_weights(n, nominal if deltas is None else None, deltas)
        _, c, s = w @ x
        mag = np.hypot(c, s)
        use = mag > 0
        c, s, xx = c[use] / mag[use], s[use] / mag[use], x[:, use]
        basis = np.stack([np.ones_like(c), c, s])  # (3, P)
        gram = basis @ basis.T
        sums = np.concatenate(
            [
                [gram[0, 0], gram[0, 1], gram[0, 2], gram[1, 1], gram[1, 2], gram[2, 2]],
                (xx @ basis.T).reshape(-1),
            ]
        )
        result = _steps_from_moments(sums, n, nominal)
        deltas = np.asarray(result.steps_rad)
    return result
