"""Hierarchical temporal unwrapping over the doubled frequencies (paper Section 3B), Taichi
kernel and numpy reference, and the wrapped phase difference it starts from."""

# No ``from __future__ import annotations``: Taichi reads the kernels' annotations as objects.
import math
from dataclasses import dataclass

import numpy as np
import taichi as ti

from kernels._checks import _as_real_array, _shape_str
from kernels._tifuncs import is_finite

from ._common import LANES, TWO_PI, nan_where, per_pixel_driver, wrap, wrap_np

DEFAULT_ORDER_TOLERANCE_RAD = math.pi / 2
"""Default fringe-order tolerance of :func:`unwrap_phase`: a pixel is flagged when, at any level,
|ratio * Phi_coarser - Phi_fine| > pi/2.  Rounding picks the right order while the true
disagreement e (the noise of ratio * Phi_coarser - phi_fine) stays within pi; an excursion
|e| in (pi, 3pi/2) gives a wrong order and a measured disagreement 2 pi - |e| > pi/2, so it is
caught.  The price: pixels with |e| in (pi/2, pi] are flagged although their order was right, a
fraction erfc(pi / (2 sqrt(2) sigma_e)) per level (5e-7 at sigma_e = 0.32 rad, 8% at 0.89 rad)."""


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


def phase_difference(object_phase, reference_phase, out=None) -> np.ndarray:
    """Object minus reference phase, wrapped to (-pi, pi], float32 (NaN propagates; an
    infinite input gives NaN); numpy in place (faster here than a Taichi pass: ``ceil``).

    Parameters
    ----------
    object_phase, reference_phase : (..., H, W) array_like
        Wrapped phases of the same (azimuth, period), e.g. ``PhaseResult.phase``.
    out : float32 C-contiguous array of the same shape, optional
        Where to write the difference (e.g. one level of an (L, H, W) stack).

    Returns
    -------
    float32 array of the same shape (``out`` when given).

    Raises
    ------
    ValueError
        Shapes that do not match, or an ``out`` that cannot hold the result.
    """
    a = np.ascontiguousarray(object_phase, dtype=np.float32)
    b = np.ascontiguousarray(reference_phase, dtype=np.float32)
    if a.shape != b.shape:
        raise ValueError(
            f"object_phase {_shape_str(a)} and reference_phase {_shape_str(b)} "
            "must have the same shape"
        )
    if out is None:
        out = np.empty(a.shape, np.float32)
    elif not (
        isinstance(out, np.ndarray)
        and out.shape == a.shape
        and out.dtype == np.float32
        and out.flags.c_contiguous
        and out.flags.writeable
    ):
        raise ValueError(
            f"out must be a writeable C-contiguous float32 array of shape {a.shape}, got "
            f"{_shape_str(np.asarray(out))} {getattr(out, 'dtype', type(out).__name__)}"
        )
    np.subtract(a, b, out=out)
    return wrap_np(out, out=out)


@ti.func
def _coarsest(v, coarsest_limit):
    """The coarsest level's phase v, taken as unwrapped (an order error outside
    +-coarsest_limit): (bad, unwrapped, first error level)."""
    ok = is_finite(v)
    coarse = wrap(ti.select(ok, v, 0.0))
    return ti.select(ok, 0, 1), coarse, ti.select(ti.abs(coarse) > coarsest_limit, 0, -1)


@ti.func
def _next_level(v, r, prev, worst, first, bad, level, tolerance):
    """Level ``level``'s wrapped phase v unwrapped by the prediction r x the coarser level's
    ``prev``: the updated (unwrapped, worst disagreement, first error level, bad)."""
    ok = is_finite(v)
    v = ti.select(ok, v, 0.0)
    predicted = r * prev
    m = ti.floor((predicted - v) * (1.0 / TWO_PI) + 0.5)  # fringe order
    u = v + TWO_PI * m
    d = ti.abs(predicted - u)
    first = ti.select((first < 0) & (d > tolerance), level, first)
    return u, ti.max(worst, d), first, bad | ti.select(ok, 0, 1)


@ti.func
def _store_unwrap(
    unwrapped: ti.template(),
    order_error: ti.template(),
    max_disagreement: ti.template(),
    first_error_level: ti.template(),
    i,
    j,
    prev,
    worst,
    first,
    bad,
):
    """The outputs at (i, j) from the finest level's state."""
    nonfinite = bad != 0
    err = (first >= 0) & (bad == 0)
    unwrapped[i, j] = nan_where(nonfinite | err, prev)
    order_error[i, j] = ti.cast(ti.select(err, 1, 0), ti.u8)
    max_disagreement[i, j] = nan_where(nonfinite, worst)
    first_error_level[i, j] = ti.select(err, first, -1)


@ti.func
def _unwrap(
    phase: ti.template(),
    ratios: ti.template(),
    tolerance,
    coarsest_limit,
    unwrapped: ti.template(),
    order_error: ti.template(),
    max_disagreement: ti.template(),
    first_error_level: ti.template(),
    i,
    j0,
    n,
    lanes: ti.template(),
):
    """Pixels (i, j0) .. (i, j0 + n - 1), n <= ``lanes``.

    ``lanes`` 1 (GPU driver): one pixel, scalar code.  Else (CPU driver) levels outer, pixels
    inner, per-pixel state in small local arrays, so that each pass over a level is a straight
    loop over contiguous pixels, which LLVM vectorizes (a loop over the levels innermost would
    not be).
    """
    if ti.static(lanes == 1):
        bad, prev, first = _coarsest(phase[0, i, j0], coarsest_limit)
        worst = 0.0
        for level in range(1, phase.shape[0]):
            prev, worst, first, bad = _next_level(
                phase[level, i, j0], ratios[level], prev, worst, first, bad, level, tolerance
            )
        _store_unwrap(
            unwrapped,
            order_error,
            max_disagreement,
            first_error_level,
            i,
            j0,
            prev,
            worst,
            first,
            bad,
        )
    else:
        prev = ti.Vector([0.0] * lanes, dt=ti.f32)
        worst = ti.Vector([0.0] * lanes, dt=ti.f32)
        first = ti.Vector([-1] * lanes, dt=ti.i32)
        bad = ti.Vector([0] * lanes, dt=ti.i32)
        for t in range(n):
            bad[t], prev[t], first[t] = _coarsest(phase[0, i, j0 + t], coarsest_limit)
        for level in range(1, phase.shape[0]):
            r = ratios[level]
            for t in range(n):
                prev[t], worst[t], first[t], bad[t] = _next_level(
                    phase[level, i, j0 + t],
                    r,
                    prev[t],
                    worst[t],
                    first[t],
                    bad[t],
                    level,
                    tolerance,
                )
        for t in range(n):
            _store_unwrap(
                unwrapped,
                order_error,
                max_disagreement,
                first_error_level,
                i,
                j0 + t,
                prev[t],
                worst[t],
                first[t],
                bad[t],
            )


@ti.kernel
def _unwrap_kernel(
    phase: ti.types.ndarray(dtype=ti.f32, ndim=3),
    ratios: ti.types.ndarray(dtype=ti.f32, ndim=1),
    tolerance: ti.f32,
    coarsest_limit: ti.f32,
    unwrapped: ti.types.ndarray(dtype=ti.f32, ndim=2),
    order_error: ti.types.ndarray(dtype=ti.u8, ndim=2),
    max_disagreement: ti.types.ndarray(dtype=ti.f32, ndim=2),
    first_error_level: ti.types.ndarray(dtype=ti.i32, ndim=2),
    lanes: ti.template(),
):
    """A thread per run of ``lanes`` pixels of a row (1: a thread per pixel)."""
    width = phase.shape[2]
    for i, t in ti.ndrange(phase.shape[1], (width + lanes - 1) // lanes):
        j0 = t * lanes
        _unwrap(
            phase,
            ratios,
            tolerance,
            coarsest_limit,
            unwrapped,
            order_error,
            max_disagreement,
            first_error_level,
            i,
            j0,
            ti.min(lanes, width - j0),
            lanes,
        )


class UnwrapKernel:
    """Hierarchical unwrapping of one azimuth, prepared once, launched into preallocated outputs.

    Parameters
    ----------
    wrapped, periods_mm, tolerance_rad, coarsest_limit_rad
        As :func:`unwrap_phase` (checked here once; ``wrapped`` converted to contiguous
        float32 and kept as ``self.phase``).
    per_pixel : bool, optional
        Force the driver: a thread per pixel (GPU style) or runs of 32 pixels (CPU style).
        Default: by backend.

    Attributes
    ----------
    phase : (L, H, W) float32
    ratios : (L,) float32
        ratios[l] = p_{l-1} / p_l, ratios[0] = 1.
    tolerance, coarsest_limit : float
        Exactly representable in float32.
    out : UnwrapResult
        The outputs every :meth:`launch` writes (allocated once).
    """

    def __init__(
        self,
        wrapped,
        periods_mm,
        *,
        tolerance_rad=DEFAULT_ORDER_TOLERANCE_RAD,
        coarsest_limit_rad=math.pi,
        per_pixel=None,
    ):
        wrapped = _as_real_array(wrapped, "wrapped")
        if wrapped.ndim != 3 or wrapped.shape[0] < 1:
            raise ValueError(
                "wrapped must be (L, H, W): one wrapped phase difference per "
                f"period, coarsest first, got {_shape_str(wrapped)}"
            )
        periods = _as_real_array(periods_mm, "periods_mm").astype(np.float64)
        if periods.shape != (wrapped.shape[0],):
            raise ValueError(
                f"periods_mm must be (L,) with L = wrapped.shape[0] = "
                f"{wrapped.shape[0]}, got {_shape_str(periods)}"
            )
        if not (np.all(np.isfinite(periods)) and np.all(periods > 0)):
            raise ValueError(f"periods_mm must be finite and positive, got {periods.tolist()}")
        if np.any(np.diff(periods) >= 0):
            raise ValueError(
                f"periods_mm must decrease strictly (coarsest first), got {periods.tolist()}"
            )
        tolerance = float(tolerance_rad)
        if not (np.isfinite(tolerance) and 0.0 < tolerance <= math.pi):
            raise ValueError(f"tolerance_rad must be in (0, pi], got {tolerance_rad!r}")
        limit = float(coarsest_limit_rad)
        if not (np.isfinite(limit) and 0.0 < limit <= math.pi):
            raise ValueError(f"coarsest_limit_rad must be in (0, pi], got {coarsest_limit_rad!r}")
        ratios = np.ones(periods.shape, np.float64)
        ratios[1:] = periods[:-1] / periods[1:]
        self.phase = np.ascontiguousarray(wrapped, dtype=np.float32)
        self.ratios = np.ascontiguousarray(ratios, dtype=np.float32)
        self.tolerance = float(np.float32(tolerance))
        self.coarsest_limit = float(np.float32(limit))
        self.per_pixel = per_pixel
        _, h, w = self.phase.shape
        self.out = UnwrapResult(
            unwrapped=np.empty((h, w), np.float32),
            order_error=np.empty((h, w), bool),
            max_disagreement=np.empty((h, w), np.float32),
            first_error_level=np.empty((h, w), np.int32),
        )

    def launch(self) -> UnwrapResult:
        """Run the kernel into ``out`` and return it."""
        per_pixel = per_pixel_driver(self.per_pixel)
        if self.phase.shape[1] * self.phase.shape[2] == 0:
            return self.out
        o = self.out
        _unwrap_kernel(
            self.phase,
            self.ratios,
            self.tolerance,
            self.coarsest_limit,
            o.unwrapped,
            o.order_error.view(np.uint8),
            o.max_disagreement,
            o.first_error_level,
            1 if per_pixel else LANES,
        )
        return self.out


def unwrap_phase(
    wrapped, periods_mm, *, tolerance_rad=DEFAULT_ORDER_TOLERANCE_RAD, coarsest_limit_rad=math.pi
) -> UnwrapResult:
    """Hierarchical temporal unwrapping over the doubled frequencies, coarsest first (Taichi).

    Parameters
    ----------
    wrapped : (L, H, W) array_like
        Object minus reference phase difference of one azimuth for each period, coarsest first
        (e.g. :func:`phase_difference` of two ``PhaseResult.phase``).  Any multiple of 2 pi in a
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
    return UnwrapKernel(
        wrapped, periods_mm, tolerance_rad=tolerance_rad, coarsest_limit_rad=coarsest_limit_rad
    ).launch()


def unwrap_phase_reference(
    wrapped, periods_mm, *, tolerance_rad=DEFAULT_ORDER_TOLERANCE_RAD, coarsest_limit_rad=math.pi
) -> UnwrapResult:
    """Plain numpy reference for :func:`unwrap_phase` (same rule, float32, a loop over levels).

    Parameters, returns and errors as :func:`unwrap_phase`.
    """
    p = UnwrapKernel(
        wrapped, periods_mm, tolerance_rad=tolerance_rad, coarsest_limit_rad=coarsest_limit_rad
    )
    phase = p.phase
    finite = np.isfinite(phase).all(axis=0)
    x = np.where(np.isfinite(phase), phase, np.float32(0))
    two_pi = np.float32(TWO_PI)
    prev = wrap_np(x[0])
    worst = np.zeros(prev.shape, np.float32)
    first = np.where(np.abs(prev) > np.float32(p.coarsest_limit), np.int32(0), np.int32(-1))
    for level in range(1, phase.shape[0]):
        predicted = p.ratios[level] * prev
        m = np.floor((predicted - x[level]) * np.float32(1.0 / TWO_PI) + np.float32(0.5))
        u = x[level] + two_pi * m
        d = np.abs(predicted - u)
        worst = np.maximum(worst, d)
        first = np.where((first < 0) & (d > np.float32(p.tolerance)), np.int32(level), first)
        prev = u
    err = (first >= 0) & finite
    nan = np.float32(np.nan)
    return UnwrapResult(
        unwrapped=np.where(finite & ~err, prev, nan).astype(np.float32),
        order_error=err,
        max_disagreement=np.where(finite, worst, nan).astype(np.float32),
        first_error_level=np.where(err, first, -1).astype(np.int32),
    )
