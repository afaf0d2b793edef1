"""Phase-error compensation from the reference plane (issue 13): the phase error of a
known-step or Carré estimator under a nonlinear projector, and the ripple of the fringe mean,
as functions of the wrapped phase, estimated on the flat reference plane and removed from the
object's phase (and fringe mean) of the same (azimuth, period).

Why it works: with a projector response g, a frame is ``I_k = a(x) + b(x) w(Phi + delta_k)``
where the fringe profile ``w`` (a distorted sinusoid) is the same at every pixel of every
surface lit by that pattern; any estimator's output then depends on the pixel's phase alone,
``Phi_est = Phi + e(Phi)``, and so does the fringe mean's relative error ``m(Phi)``.  The
reference plane is flat, so its true phase is locally linear: a local linear fit over a
window of about two fringe periods gives the true phase, the residual is ``e`` (plus noise),
and a Fourier series in the phase (``HarmonicCurve``) summarizes it.  Removing it from a
phase map inverts ``Phi_est = Phi + e(Phi)`` by Newton's method through a lookup table
(:class:`CompensationKernel`).  With four frames the error sits at 4x the fringe
frequency (harmonics 3 and 5); nothing per pixel can see it, the plane does.

Estimation is host-side numpy on a sample of windows (at most ``max_samples`` pixels); the
correction is a Taichi kernel through a lookup table, with a numpy reference.

References
----------
.. [1] S. Zhang, P. S. Huang, "Phase error compensation for a 3-D shape measurement system
   based on the phase-shifting method", Optical Engineering 46 (2007) 063601 (a phase-error
   lookup table measured on a flat board).
.. [2] B. Pan, Q. Kemao, L. Huang, A. Asundi, "Phase error analysis and compensation for
   nonsinusoidal waveforms in phase-shifting digital fringe projection profilometry",
   Optics Letters 34 (2009) 416-418 (the error as a Fourier series in the phase).
"""

# No ``from __future__ import annotations``: Taichi reads the kernels' annotations as objects.
import math

import numpy as np
import taichi as ti

from kernels._checks import _check_integer, _shape_str
from kernels._tifuncs import is_finite, lane_span, store_run

from ._common import LANES, TWO_PI, nan_where, per_pixel_driver, wrap, wrap_np
from .ripple import HarmonicCurve, _check_phase_map

COMPENSATION_ITERATIONS = 3
"""Newton steps of the inversion of Phi_est = Phi + e(Phi) after the first guess Phi_est -
e(Phi_est) for a large curve (:func:`newton_steps`; a 0.3 rad ripple at m = 3, the 3-step
estimator's, is inverted to ~1e-4 rad)."""
MIN_SLOPE = 0.1
"""Lower bound of 1 + e'(Phi) in the Newton steps (the estimate is monotone in the phase)."""


# ----------------------------------------------------------------------------------------------
# Correction (Taichi kernel through a lookup table, numpy reference)
# ----------------------------------------------------------------------------------------------


@ti.func
def _lut_at(lut: ti.template(), t, size):
    """Linear interpolation of lut (size + 1 entries over [-pi, pi]) at wrapped t."""
    x = (t + math.pi) * (size / TWO_PI)
    x = ti.min(ti.max(x, 0.0), size - 1e-3)
    i0 = ti.cast(x, ti.i32)  # x >= 0: truncation is the floor
    f = x - ti.cast(i0, ti.f32)
    return lut[i0] + f * (lut[i0 + 1] - lut[i0])


@ti.func
def _lut_value_slope(lut: ti.template(), t, size):
    """(value, derivative d/dt) of the interpolated table at wrapped t."""
    x = (t + math.pi) * (size / TWO_PI)
    x = ti.min(ti.max(x, 0.0), size - 1e-3)
    i0 = ti.cast(x, ti.i32)
    f = x - ti.cast(i0, ti.f32)
    d = lut[i0 + 1] - lut[i0]
    return lut[i0] + f * d, d * (size / TWO_PI)


@ti.func
def _invert(v, lut: ti.template(), size, iterations: ti.template()):
    """Phi with Phi + e(Phi) = v (mod 2 pi): Phi = v - e(v), then Newton steps
    Phi <- Phi - wrap(Phi + e(Phi) - v) / (1 + e'(Phi)) (1 + e' > 0: the estimate is monotone
    in the true phase)."""
    ok = is_finite(v)
    v = wrap(ti.select(ok, v, 0.0))
    t = wrap(v - _lut_at(lut, v, size))
    for _ in ti.static(range(iterations)):
        e, de = _lut_value_slope(lut, t, size)
        t = wrap(t - wrap(t + e - v) / ti.max(1.0 + de, MIN_SLOPE))
    return nan_where(not ok, t)


@ti.func
def _divide(a, t, lut: ti.template(), size):
    """a / (1 + m(t)), NaN where t is not finite."""
    ok = is_finite(t)
    m = _lut_at(lut, wrap(ti.select(ok, t, 0.0)), size)
    return nan_where(not ok, a / (1.0 + m))


@ti.kernel
def _compensate_phase_kernel(
    phase: ti.types.ndarray(dtype=ti.f32, ndim=2),
    lut: ti.types.ndarray(dtype=ti.f32, ndim=1),
    out: ti.types.ndarray(dtype=ti.f32, ndim=2),
    iterations: ti.template(),
    per_pixel: ti.template(),
):
    size = lut.shape[0] - 1
    width = phase.shape[1]
    if ti.static(per_pixel):
        for i, j in ti.ndrange(phase.shape[0], width):
            out[i, j] = _invert(phase[i, j], lut, size, iterations)
    else:
        # runs of LANES pixels, results in a local array, then one store loop (vectorizes)
        for i, s in ti.ndrange(phase.shape[0], (width + LANES - 1) // LANES):
            j0, m = lane_span(s, LANES, width)
            r = ti.Vector([0.0] * LANES, dt=ti.f32)
            for u in range(m):
                r[u] = _invert(phase[i, j0 + u], lut, size, iterations)
            store_run(out, i, j0, m, r)


@ti.kernel
def _correct_mean_kernel(
    mean: ti.types.ndarray(dtype=ti.f32, ndim=2),
    phase: ti.types.ndarray(dtype=ti.f32, ndim=2),
    lut: ti.types.ndarray(dtype=ti.f32, ndim=1),
    out: ti.types.ndarray(dtype=ti.f32, ndim=2),
    per_pixel: ti.template(),
):
    size = lut.shape[0] - 1
    width = mean.shape[1]
    if ti.static(per_pixel):
        for i, j in ti.ndrange(mean.shape[0], width):
            out[i, j] = _divide(mean[i, j], phase[i, j], lut, size)
    else:
        for i, s in ti.ndrange(mean.shape[0], (width + LANES - 1) // LANES):
            j0, m = lane_span(s, LANES, width)
            r = ti.Vector([0.0] * LANES, dt=ti.f32)
            for u in range(m):
                r[u] = _divide(mean[i, j0 + u], phase[i, j0 + u], lut, size)
            store_run(out, i, j0, m, r)


class CompensationKernel:
    """Removes a phase-error curve from wrapped phase maps (and a ripple from fringe means),
    prepared once per curve, launched per map.

    Parameters
    ----------
    curve : HarmonicCurve
        The phase error e (radians) of :func:`estimate_phase_error`.
    mean_curve : HarmonicCurve, optional
        The fringe mean's relative ripple m of :func:`estimate_mean_ripple`.
    iterations : int, optional
        Newton steps of the phase inversion (default :func:`newton_steps` of the curve).
    per_pixel : bool, optional
        Force the driver (default by backend: a thread per pixel on GPUs, runs of 32 pixels
        on CPUs).

    Attributes
    ----------
    lut, mean_lut : (LUT_SIZE + 1,) float32
        The curves sampled over one period.
    """

    def __init__(
        self,
        curve: "HarmonicCurve | None",
        mean_curve: "HarmonicCurve | None" = None,
        *,
        iterations: "int | None" = None,
        per_pixel=None,
    ):
        self.curve = curve
        self.per_pixel = per_pixel
        if iterations is None:
            iterations = newton_steps(curve)
        self.mean_curve = mean_curve
        self.lut = None if curve is None else np.ascontiguousarray(curve.lut(), np.float32)
        self.mean_lut = (
            None if mean_curve is None else np.ascontiguousarray(mean_curve.lut(), np.float32)
        )
        self.iterations = _check_integer(iterations, "iterations", 1)

    def phase(self, phase, out=None) -> np.ndarray:
        """The compensated (H, W) float32 phase Phi with Phi + e(Phi) = ``phase`` (wrapped);
        ``phase`` itself (as float32) when there is no curve.  ``out`` may be ``phase``."""
        phase = np.ascontiguousarray(_check_phase_map(phase))
        if self.lut is None:
            return phase
        out = np.empty_like(phase) if out is None else out
        per_pixel = per_pixel_driver(self.per_pixel)
        if phase.size:
            _compensate_phase_kernel(phase, self.lut, out, self.iterations, per_pixel)
        return out

    def mean(self, mean, phase, out=None) -> np.ndarray:
        """The corrected (H, W) float32 fringe mean A / (1 + m(Phi)) (``phase``: the
        compensated phase); ``mean`` itself when there is no mean curve; NaN where ``phase``
        is not finite."""
        mean = np.ascontiguousarray(_check_phase_map(mean, "mean"))
        phase = np.ascontiguousarray(_check_phase_map(phase))
        if mean.shape != phase.shape:
            raise ValueError(
                f"mean {_shape_str(mean)} and phase {_shape_str(phase)} must have the same shape"
            )
        if self.mean_lut is None:
            return mean
        out = np.empty_like(mean) if out is None else out
        per_pixel = per_pixel_driver(self.per_pixel)
        if mean.size:
            _correct_mean_kernel(mean, phase, self.mean_lut, out, per_pixel)
        return out


def newton_steps(curve: "HarmonicCurve | None") -> int:
    """Newton steps that invert Phi + e(Phi) to well below 1e-4 rad: the first guess
    Phi_est - e(Phi_est) is off by at most max|e'| max|e|, each Newton step squares that (times
    ~max|e''|); one step for the 4-step estimator's ripple of ~0.01 rad, up to
    :data:`COMPENSATION_ITERATIONS` for large ones."""
    if curve is None:
        return 1
    m = np.asarray(curve.orders, np.float64)
    amp = np.hypot(curve.coefficients[:, 0], curve.coefficients[:, 1])
    e_max, d1, d2 = float(amp.sum()), float((m * amp).sum()), float((m * m * amp).sum())
    err = d1 * e_max
    steps = 1
    while steps < COMPENSATION_ITERATIONS:
        err = d2 * err * err
        if err < 1e-5:
            break
        steps += 1
    return steps


def compensate_phase(phase, curve: "HarmonicCurve | None", *, iterations=None) -> np.ndarray:
    """``phase`` with the phase error ``curve`` removed (Taichi; see :class:`CompensationKernel`).

    Parameters
    ----------
    phase : (H, W) array_like
        Wrapped phase of the same (azimuth, period) as the curve's reference plane (object or
        reference itself).
    curve : HarmonicCurve or None
        From :func:`estimate_phase_error`; None returns ``phase`` unchanged (float32).

    Returns
    -------
    (H, W) float32
        Phi in (-pi, pi] with Phi + e(Phi) = phase (mod 2 pi): the first guess phase -
        e(phase), then ``iterations`` Newton steps (default :func:`newton_steps`), through a
        lookup table of :data:`LUT_SIZE` entries; NaN where ``phase`` is not finite.
    """
    return CompensationKernel(curve, iterations=iterations).phase(phase)


def compensate_phase_reference(
    phase, curve: "HarmonicCurve | None", *, iterations=None
) -> np.ndarray:
    """Plain numpy reference for :func:`compensate_phase` (the curve and its derivative
    themselves, no table)."""
    phase = _check_phase_map(phase)
    if curve is None:
        return phase.copy()
    v = np.where(np.isfinite(phase), phase, 0.0).astype(np.float64)
    t = _wrap64(v - curve(v))
    for _ in range(int(newton_steps(curve) if iterations is None else iterations)):
        t = _wrap64(
            t - _wrap64(t + curve(t) - v) / np.maximum(1.0 + curve.derivative(t), MIN_SLOPE)
        )
    return np.where(np.isfinite(phase), wrap_np(t.astype(np.float32)), np.nan).astype(np.float32)


def _wrap64(x):
    return np.angle(np.exp(1j * x))


def correct_mean_reference(mean, phase, curve: "HarmonicCurve | None") -> np.ndarray:
    """Plain numpy reference for :meth:`CompensationKernel.mean`."""
    mean = _check_phase_map(mean, "mean")
    phase = _check_phase_map(phase)
    if curve is None:
        return mean.copy()
    with np.errstate(invalid="ignore"):
        m = curve(np.where(np.isfinite(phase), phase, 0.0))
        return np.where(np.isfinite(phase), mean / (1.0 + m), np.nan).astype(np.float32)
