"""Median filter of the structured-light height (paper Section 3C), Taichi kernel and numpy reference."""

# No ``from __future__ import annotations``: Taichi reads the kernels' annotations as objects.
import warnings

import numpy as np
import taichi as ti

from kernels import runtime
from kernels._tifuncs import lane_span, store_run

from ._common import _LANES, MEDIAN_MAX_SIZE, _check_map, _check_median_size, _is_finite

__all__ = ["MEDIAN_MAX_SIZE", "MedianFilter", "median_filter_sl", "median_filter_sl_reference"]


_BIG = 3.0e38
"""Stands for a missing value in the median's sorting network (finite: fast math may assume
that no infinities occur)."""


def _sorting_network(m: int) -> tuple:
    """Comparators (a, b), a < b, that sort m values: Batcher's odd-even merge sort on the next
    power of two, less the comparators that touch the padding (which holds the largest values
    and never moves)."""
    n = 1
    while n < m:
        n *= 2
    pairs = []
    p = 1
    while p < n:
        k = p
        while k >= 1:
            for j in range(k % p, n - k, 2 * k):
                for i in range(min(k, n - j - k)):
                    if (i + j) // (2 * p) == (i + j + k) // (2 * p) and i + j + k < m:
                        pairs.append((i + j, i + j + k))
            k //= 2
        p *= 2
    return tuple(pairs)


_NETWORKS = {size: _sorting_network(size * size) for size in range(3, MEDIAN_MAX_SIZE + 1, 2)}


@ti.kernel
def _median_kernel(
    src: ti.types.ndarray(dtype=ti.f32, ndim=2),
    out: ti.types.ndarray(dtype=ti.f32, ndim=2),
    size: ti.template(),
    network: ti.template(),
):
    """Median of the finite values of each size x size window; ``src`` is the map padded by
    size // 2 with NaN (so that windows are truncated at the edges), ``out`` is (H, W).

    Branch-free: the window's values (missing ones as _BIG) go through a sorting network and
    the median is picked by rank, so the loop over a run of pixels vectorizes.  Non-finite
    centres are copied through (a hole stays a hole).
    """
    height, width = out.shape[0], out.shape[1]
    half = size // 2
    for r, t in ti.ndrange(height, (width + _LANES - 1) // _LANES):
        j0, n = lane_span(t, _LANES, width)
        res = ti.Vector([0.0] * _LANES, dt=ti.f32)
        for u in range(n):
            v = ti.Vector([0.0] * (size * size), dt=ti.f32)
            count = 0
            for k in ti.static(range(size * size)):
                w = src[r + k // size, j0 + u + k % size]
                fin = _is_finite(w)
                v[k] = ti.select(fin, w, _BIG)
                count += ti.select(fin, 1, 0)
            for a, b in ti.static(network):
                lo = ti.min(v[a], v[b])
                v[b] = ti.max(v[a], v[b])
                v[a] = lo
            m = count // 2
            upper = v[0]
            lower = v[0]
            for k in ti.static(range(1, size * size)):
                upper = ti.select(k == m, v[k], upper)
                lower = ti.select(k == m - 1, v[k], lower)
            med = ti.select(count % 2 == 1, upper, 0.5 * (lower + upper))
            centre = src[r + half, j0 + u + half]
            res[u] = ti.select(_is_finite(centre), med, centre)
        store_run(out, r, j0, n, res)


def median_filter_sl(h_sl, size=5) -> np.ndarray:
    """Median filter of a structured-light height map that neither spreads nor fills holes (Taichi).

    Parameters
    ----------
    h_sl : (H, W) array_like
        Structured-light height, mm; NaN (any non-finite value) marks a hole.
    size : int, optional
        Odd window side, 1 <= size <= 9.  Default 5.  ``size=1`` returns a float32 copy.

    Returns
    -------
    (H, W) float32
        At a finite pixel, the median of the finite values in the size x size window around it
        (the window truncated at the map's edges; an even count gives the mean of the two middle
        values).  Holes stay holes (their value is copied through).

    Raises
    ------
    ValueError
        If ``h_sl`` is not a non-empty (H, W) real map or ``size`` is not odd in [1, 9].

    Notes
    -----
    A sorting network over each window (missing values sorted to the end), the median picked
    by the count of finite values; branch-free, so runs of a row vectorize on CPUs.
    :func:`median_filter_sl_reference` is the numpy version.

    References
    ----------
    .. [1] Hahn, Baldwin & Duncan, Applied Optics 46 (2007), Section 3C ("median filtered
       structured light height map").
    """
    src = _check_map(h_sl, "h_sl")
    size = _check_median_size(size)
    if size == 1:
        return src.copy()
    return MedianFilter(src.shape, size).apply(src)


class MedianFilter:
    """Prepare/launch object of :func:`median_filter_sl` for maps of one ``shape`` (H, W):
    the padded input and the output are allocated once; :meth:`apply` runs the kernel.

    Example
    -------
    >>> med = MedianFilter(h_sl.shape, 3)
    >>> filtered = med.apply(h_sl)
    """

    def __init__(self, shape, size=5):
        self.size = _check_median_size(size)
        self.shape = tuple(int(n) for n in shape)
        half = self.size // 2
        self._padded = np.full(
            (self.shape[0] + 2 * half, self.shape[1] + 2 * half), np.nan, np.float32
        )
        self._out = np.empty(self.shape, np.float32)

    def apply(self, h_sl) -> np.ndarray:
        """The filtered map (H, W) float32 (a new array; see :func:`median_filter_sl`)."""
        src = _check_map(h_sl, "h_sl", self.shape)
        if self.size == 1:
            return src.copy()
        runtime.ensure_initialized()
        half = self.size // 2
        self._padded[half : half + self.shape[0], half : half + self.shape[1]] = src
        with warnings.catch_warnings():
            # The sorting network is unrolled on purpose (140 comparators for 5 x 5).
            warnings.filterwarnings("ignore", message=".*unrolling", category=SyntaxWarning)
            _median_kernel(self._padded, self._out, self.size, _NETWORKS[self.size])
        return self._out.copy()


def median_filter_sl_reference(h_sl, size=5) -> np.ndarray:
    """numpy reference of :func:`median_filter_sl` (sliding windows and ``np.nanmedian``).

    Same parameters, result and errors.  Memory: size^2 float32 values per pixel; for tests.
    """
    src = _check_map(h_sl, "h_sl")
    size = _check_median_size(size)
    if size == 1:
        return src.copy()
    half = size // 2
    finite = np.isfinite(src)
    padded = np.pad(np.where(finite, src, np.nan), half, constant_values=np.nan)
    windows = np.lib.stride_tricks.sliding_window_view(padded, (size, size))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN windows (only at holes)
        med = np.nanmedian(windows.reshape(src.shape + (size * size,)), axis=-1)
    return np.where(finite, med, src).astype(np.float32)
