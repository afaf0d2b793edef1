"""The choice of one height per pixel over the azimuths (paper Section 3B, "statistical
analysis"), Taichi kernels and numpy reference."""

# No ``from __future__ import annotations``: Taichi reads the kernels' annotations as objects.
from dataclasses import dataclass

import numpy as np
import taichi as ti

from kernels import runtime
from kernels._checks import _as_real_array, _check_integer, _shape_str
from kernels._tifuncs import is_finite

from ._common import nan_where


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


@ti.func
def _pixel_tolerance(tol_map: ti.template(), use_tol_map, tolerance, i, j):
    """The agreement tolerance at (i, j): the map's value, or the scalar one."""
    tol = tolerance
    if use_tol_map != 0:
        tol = tol_map[i, j]
    return tol


@ti.func
def _store_selection(
    height: ti.template(),
    n_agree: ti.template(),
    n_valid: ti.template(),
    uncertainty: ti.template(),
    i,
    j,
    n,
    count,
    sw,
    mean_h,
    ss,
    min_agree,
):
    """The outputs at (i, j) from the n agreeing azimuths' weight sum sw, weighted mean
    mean_h and sum of weighted squared deviations ss, and the count of valid ones."""
    hole = (n < min_agree) | (n == 0)
    unc = ti.sqrt(ss / (ti.select(sw > 0.0, sw, 1.0) * ti.cast(ti.max(n - 1, 1), ti.f32)))
    height[i, j] = nan_where(hole, mean_h)
    uncertainty[i, j] = nan_where(hole | (n < 2), unc)
    n_agree[i, j] = n
    n_valid[i, j] = count


@ti.func
def _select_pixel(
    heights: ti.template(),
    weights: ti.template(),
    tol_map: ti.template(),
    use_tol_map,
    tolerance,
    min_agree,
    min_weight,
    min_rel_weight,
    height: ti.template(),
    n_agree: ti.template(),
    n_valid: ti.template(),
    uncertainty: ti.template(),
    i,
    j,
):
    n_az = heights.shape[0]
    # Validity: finite height and weight, weight > 0, >= min_weight and >= min_rel * best.
    best = 0.0
    for a in range(n_az):
        h = heights[a, i, j]
        w = weights[a, i, j]
        ok = is_finite(h) & is_finite(w) & (w > 0.0)
        best = ti.max(best, ti.select(ok, w, 0.0))
    thr = ti.max(min_weight, min_rel_weight * best)
    total = 0.0
    count = 0
    for a in range(n_az):
        h = heights[a, i, j]
        w = weights[a, i, j]
        ok = is_finite(h) & is_finite(w) & (w > 0.0) & (w >= thr)
        total += ti.select(ok, w, 0.0)
        count += ti.select(ok, 1, 0)
    # Weighted median: mean of the lower one (smallest h_a with 2 W(h <= h_a) >= W) and the upper
    # one (largest h_a with 2 W(h >= h_a) >= W), by counting (no sort).
    lower = 3.0e38
    upper = -3.0e38
    for a in range(n_az):
        ha = heights[a, i, j]
        wa = weights[a, i, j]
        if is_finite(ha) & is_finite(wa) & (wa > 0.0) & (wa >= thr):
            le = 0.0
            ge = 0.0
            for b in range(n_az):
                hb = heights[b, i, j]
                wb = weights[b, i, j]
                okb = is_finite(hb) & is_finite(wb) & (wb > 0.0) & (wb >= thr)
                wb = ti.select(okb, wb, 0.0)
                hb = ti.select(okb, hb, 0.0)
                le += ti.select(hb <= ha, wb, 0.0)
                ge += ti.select(hb >= ha, wb, 0.0)
            if 2.0 * le >= total:
                lower = ti.min(lower, ha)
            if 2.0 * ge >= total:
                upper = ti.max(upper, ha)
    median = 0.5 * (lower + upper)
    tol = _pixel_tolerance(tol_map, use_tol_map, tolerance, i, j)
    n = 0
    sw = 0.0
    swh = 0.0
    for a in range(n_az):
        h = heights[a, i, j]
        w = weights[a, i, j]
        ok = is_finite(h) & is_finite(w) & (w > 0.0) & (w >= thr)
        if ok & (ti.abs(h - median) <= tol):
            n += 1
            sw += w
            swh += w * h
    mean_h = swh / ti.select(sw > 0.0, sw, 1.0)
    ss = 0.0
    for a in range(n_az):
        h = heights[a, i, j]
        w = weights[a, i, j]
        ok = is_finite(h) & is_finite(w) & (w > 0.0) & (w >= thr)
        if ok & (ti.abs(h - median) <= tol):
            ss += w * (h - mean_h) * (h - mean_h)
    _store_selection(
        height, n_agree, n_valid, uncertainty, i, j, n, count, sw, mean_h, ss, min_agree
    )


# Up to this many azimuths the selection is compiled for the exact count (one kernel per count):
# each pixel's heights and weights are loaded once into registers, and the weighted median's
# O(A^2) counting is unrolled into straight-line, vectorizable code (~10x faster than the
# generic _select_pixel above on the CPU for A = 12).  Beyond it the generic code runs.
SELECT_UNROLL_MAX_AZIMUTHS = 16


@ti.kernel
def _select_kernel(
    heights: ti.types.ndarray(dtype=ti.f32, ndim=3),
    weights: ti.types.ndarray(dtype=ti.f32, ndim=3),
    tol_map: ti.types.ndarray(dtype=ti.f32, ndim=2),
    use_tol_map: ti.i32,
    tolerance: ti.f32,
    min_agree: ti.i32,
    min_weight: ti.f32,
    min_rel_weight: ti.f32,
    height: ti.types.ndarray(dtype=ti.f32, ndim=2),
    n_agree: ti.types.ndarray(dtype=ti.i32, ndim=2),
    n_valid: ti.types.ndarray(dtype=ti.i32, ndim=2),
    uncertainty: ti.types.ndarray(dtype=ti.f32, ndim=2),
    n_az: ti.template(),
):
    """``n_az``: the azimuth count the kernel is unrolled for, or 0: the generic kernel, any
    count (_select_pixel)."""
    for i, j in ti.ndrange(heights.shape[1], heights.shape[2]):
        if ti.static(n_az == 0):
            _select_pixel(
                heights,
                weights,
                tol_map,
                use_tol_map,
                tolerance,
                min_agree,
                min_weight,
                min_rel_weight,
                height,
                n_agree,
                n_valid,
                uncertainty,
                i,
                j,
            )
        else:
            h = ti.Vector.zero(ti.f32, n_az)
            w = ti.Vector.zero(ti.f32, n_az)
            best = 0.0
            for a in ti.static(range(n_az)):
                ha = heights[a, i, j]
                wa = weights[a, i, j]
                ok = is_finite(ha) & is_finite(wa) & (wa > 0.0)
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
            tol = _pixel_tolerance(tol_map, use_tol_map, tolerance, i, j)
            n = 0
            sw = 0.0
            swh = 0.0
            for a in ti.static(range(n_az)):
                agree = (w[a] > 0.0) & (ti.abs(h[a] - median) <= tol)
                n += ti.select(agree, 1, 0)
                sw += ti.select(agree, w[a], 0.0)
                swh += ti.select(agree, w[a] * h[a], 0.0)
            mean_h = swh / ti.select(sw > 0.0, sw, 1.0)
            ss = 0.0
            for a in ti.static(range(n_az)):
                agree = (w[a] > 0.0) & (ti.abs(h[a] - median) <= tol)
                ss += ti.select(agree, w[a] * (h[a] - mean_h) * (h[a] - mean_h), 0.0)
            _store_selection(
                height, n_agree, n_valid, uncertainty, i, j, n, count, sw, mean_h, ss, min_agree
            )


_NO_MAP = np.zeros((1, 1), np.float32)


class SelectKernel:
    """The selection of :func:`select_height`, prepared once, launched into preallocated outputs.

    Parameters
    ----------
    heights, modulation, min_agree, tolerance_mm, min_modulation, min_relative_modulation
        As :func:`select_height` (checked here once; arrays converted to contiguous float32:
        ``self.heights``, ``self.weights``).
    generic : bool
        Run the generic kernel even for A <= :data:`SELECT_UNROLL_MAX_AZIMUTHS` (the unrolled
        one is compiled per azimuth count; both give the same result).

    Attributes
    ----------
    tolerance : float or None
        The scalar tolerance (float32 exact), or None with ``tol_map`` (H, W) float32.
    out : HeightSelection
        The outputs every :meth:`launch` writes (allocated once).
    """

    def __init__(
        self,
        heights,
        modulation,
        *,
        min_agree=3,
        tolerance_mm=0.1,
        min_modulation=0.0,
        min_relative_modulation=0.1,
        generic=False,
    ):
        heights = _as_real_array(heights, "heights")
        if heights.ndim != 3 or heights.shape[0] < 1:
            raise ValueError(
                f"heights must be (A, H, W), one height map per azimuth, got {_shape_str(heights)}"
            )
        modulation = _as_real_array(modulation, "modulation")
        if modulation.shape != heights.shape:
            raise ValueError(
                f"modulation must have the shape of heights {_shape_str(heights)}, "
                f"got {_shape_str(modulation)}"
            )
        min_agree = _check_integer(min_agree, "min_agree", 1)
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
                raise ValueError(
                    f"tolerance_mm must be a scalar or (H, W) = {heights.shape[1:]}, "
                    f"got {_shape_str(tol)}"
                )
            if not (np.all(np.isfinite(tol)) and np.all(tol >= 0)):
                raise ValueError("tolerance_mm map must be finite and >= 0")
            tol_map = np.ascontiguousarray(tol, dtype=np.float32)
        min_weight = float(min_modulation)
        if not (np.isfinite(min_weight) and min_weight >= 0):
            raise ValueError(f"min_modulation must be finite and >= 0, got {min_modulation!r}")
        rel = float(min_relative_modulation)
        if not (np.isfinite(rel) and 0.0 <= rel <= 1.0):
            raise ValueError(
                f"min_relative_modulation must be in [0, 1], got {min_relative_modulation!r}"
            )
        self.heights = np.ascontiguousarray(heights, dtype=np.float32)
        self.weights = np.ascontiguousarray(modulation, dtype=np.float32)
        self.tolerance = tolerance
        self.tol_map = tol_map
        self.min_agree = min_agree
        self.min_weight = float(np.float32(min_weight))
        self.min_rel_weight = float(np.float32(rel))
        self.generic = bool(generic)
        _, hh, ww = self.heights.shape
        self.out = HeightSelection(
            height=np.empty((hh, ww), np.float32),
            n_agree=np.empty((hh, ww), np.int32),
            n_valid=np.empty((hh, ww), np.int32),
            uncertainty=np.empty((hh, ww), np.float32),
        )

    def launch(self) -> HeightSelection:
        """Run the kernel into ``out`` and return it."""
        runtime.ensure_initialized()
        n_az, hh, ww = self.heights.shape
        if hh * ww == 0:
            return self.out
        o = self.out
        args = (
            self.heights,
            self.weights,
            _NO_MAP if self.tol_map is None else self.tol_map,
            int(self.tol_map is not None),
            0.0 if self.tolerance is None else self.tolerance,
            self.min_agree,
            self.min_weight,
            self.min_rel_weight,
            o.height,
            o.n_agree,
            o.n_valid,
            o.uncertainty,
        )
        unrolled = n_az <= SELECT_UNROLL_MAX_AZIMUTHS and not self.generic
        _select_kernel(*args, n_az if unrolled else 0)
        return self.out


def select_height(
    heights,
    modulation,
    *,
    min_agree=3,
    tolerance_mm=0.1,
    min_modulation=0.0,
    min_relative_modulation=0.1,
) -> HeightSelection:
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
        Weights, e.g. ``PhaseResult.modulation`` (or ``ratio``) of the finest period; NaN or <= 0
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
    A <= ``SELECT_UNROLL_MAX_AZIMUTHS``), the reference by sorting.  Weights are used as given:
    pass B^2 for inverse-variance weighting (phase noise ~ sigma / B).  :class:`SelectKernel` is
    the prepared form.

    References
    ----------
    .. [1] Hahn, Baldwin & Duncan, Applied Optics 46 (2007), Section 3B ("statistical analysis to
       intelligently select an appropriate final value").
    """
    return SelectKernel(
        heights,
        modulation,
        min_agree=min_agree,
        tolerance_mm=tolerance_mm,
        min_modulation=min_modulation,
        min_relative_modulation=min_relative_modulation,
    ).launch()


def select_height_reference(
    heights,
    modulation,
    *,
    min_agree=3,
    tolerance_mm=0.1,
    min_modulation=0.0,
    min_relative_modulation=0.1,
) -> HeightSelection:
    """Plain numpy reference for :func:`select_height` (same rule, float64, by sorting).

    Parameters, returns and errors as :func:`select_height`.
    """
    p = SelectKernel(
        heights,
        modulation,
        min_agree=min_agree,
        tolerance_mm=tolerance_mm,
        min_modulation=min_modulation,
        min_relative_modulation=min_relative_modulation,
    )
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
    below = np.cumsum(ws, axis=0)  # W(h <= h_(k)), sorted order
    above = np.cumsum(ws[::-1], axis=0)[::-1]  # W(h >= h_(k))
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
    return HeightSelection(
        height=np.where(hole, np.nan, mean).astype(np.float32),
        n_agree=n,
        n_valid=n_valid,
        uncertainty=np.where(hole | (n < 2), np.nan, unc).astype(np.float32),
    )
