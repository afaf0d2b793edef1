"""Separable correlation passes (Taichi) and :func:`filter_stack`, which applies a
:class:`~kernels.deconvolution.psf.SeparableFilter` with them; :func:`filter_stack_reference` is
its numpy version."""

# No ``from __future__ import annotations``: Taichi reads the kernels' annotations as objects.
import numpy as np
import taichi as ti

from ._common import _as_stack, _fill_missing, _lanes
from .psf import SeparableFilter

# ----------------------------------------------------------------------------------------------
# Taichi kernels: separable correlation passes (``lanes``: see _common)
# ----------------------------------------------------------------------------------------------


@ti.func
def _mirror(i, n):
    """Index i reflected into [0, n) (edge pixel repeated: d c b a | a b c d), |overhang| <= n."""
    j = i
    if j < 0:
        j = -j - 1
    if j >= n:
        j = 2 * n - j - 1
    return j


@ti.kernel
def _pass_cols_mirror(
    src: ti.types.ndarray(dtype=ti.f32, ndim=3),
    taps: ti.types.ndarray(dtype=ti.f32, ndim=1),
    dst: ti.types.ndarray(dtype=ti.f32, ndim=3),
    lanes: ti.template(),
):
    n_img, height, width = src.shape[0], src.shape[1], src.shape[2]
    r = (taps.shape[0] - 1) // 2
    for k, i, run in ti.ndrange(n_img, height, (width + lanes - 1) // lanes):
        j0 = run * lanes
        n = ti.min(lanes, width - j0)
        acc = ti.Vector.zero(ti.f32, lanes)
        for t in range(taps.shape[0]):
            w = taps[t]
            for q in range(n):
                acc[q] += w * src[k, i, _mirror(j0 + q + t - r, width)]
        for q in range(n):
            dst[k, i, j0 + q] = acc[q]


@ti.kernel
def _pass_rows_mirror(
    src: ti.types.ndarray(dtype=ti.f32, ndim=3),
    taps: ti.types.ndarray(dtype=ti.f32, ndim=1),
    dst: ti.types.ndarray(dtype=ti.f32, ndim=3),
    lanes: ti.template(),
):
    """dst += the pass along the rows (the terms of a SeparableFilter accumulate)."""
    n_img, height, width = src.shape[0], src.shape[1], src.shape[2]
    r = (taps.shape[0] - 1) // 2
    for k, i, run in ti.ndrange(n_img, height, (width + lanes - 1) // lanes):
        j0 = run * lanes
        n = ti.min(lanes, width - j0)
        acc = ti.Vector.zero(ti.f32, lanes)
        for t in range(taps.shape[0]):
            w = taps[t]
            ii = _mirror(i + t - r, height)
            for q in range(n):
                acc[q] += w * src[k, ii, j0 + q]
        for q in range(n):
            dst[k, i, j0 + q] += acc[q]


def _check_filter(filt: SeparableFilter, height: int, width: int) -> None:
    if not isinstance(filt, SeparableFilter):
        raise ValueError(f"filt must be a SeparableFilter, got {type(filt).__name__}")
    if filt.radius >= min(height, width):
        raise ValueError(
            f"filter radius {filt.radius} must be below the image size ({height} x {width})"
        )


def filter_stack(images, filt: SeparableFilter, *, per_pixel: bool | None = None) -> np.ndarray:
    """Apply a :class:`SeparableFilter` to an image or a stack (Taichi kernels).

    Parameters
    ----------
    images : (H, W) or (K, H, W) array_like
        Real images (converted to float32).  Non-finite pixels are filled from the nearest
        finite pixel before filtering and are NaN in the result.
    filt : SeparableFilter
        E.g. :func:`~kernels.deconvolution.wiener_filter`.  Its radius must be below H and W.
    per_pixel : bool, optional
        One thread per pixel (default on GPU backends) or runs of pixels per thread (default
        on CPU backends); the tests run both.

    Returns
    -------
    float32 array of the input's shape.  Borders: the image mirrored about its edge pixels.

    Raises
    ------
    ValueError
        Bad shape or filter.
    """
    stack, two_d = _as_stack(images)
    _, height, width = stack.shape
    _check_filter(filt, height, width)
    lanes = _lanes(per_pixel)
    bad = _fill_missing(stack)
    tmp = np.empty_like(stack)
    out = np.zeros_like(stack)
    for a, b in zip(filt.rows, filt.cols):
        _pass_cols_mirror(stack, np.ascontiguousarray(b, np.float32), tmp, lanes)
        _pass_rows_mirror(tmp, np.ascontiguousarray(a, np.float32), out, lanes)
    if bad is not None:
        out[bad] = np.nan
    return out[0] if two_d else out


def filter_stack_reference(images, filt: SeparableFilter) -> np.ndarray:
    """Plain numpy version of :func:`filter_stack` (float64 arithmetic, float32 result): the
    full 2-D kernel ``filt.kernel`` correlated with the mirrored image, pixel by pixel offset."""
    stack, two_d = _as_stack(images)
    _, height, width = stack.shape
    _check_filter(filt, height, width)
    bad = _fill_missing(stack)
    k = filt.kernel
    R = filt.radius
    padded = np.pad(stack.astype(np.float64), ((0, 0), (R, R), (R, R)), mode="symmetric")
    out = np.zeros(stack.shape, np.float64)
    for di in range(2 * R + 1):
        for dj in range(2 * R + 1):
            out += k[di, dj] * padded[:, di : di + height, dj : dj + width]
    out = out.astype(np.float32)
    if bad is not None:
        out[bad] = np.nan
    return out[0] if two_d else out
