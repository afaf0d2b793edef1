"""Separable correlation passes (Taichi; the TV iteration's blur and its adjoint too) and
:func:`filter_stack`, which applies a
:class:`~kernels.deconvolution.psf.SeparableFilter` with them; :func:`filter_stack_reference` is
its numpy version."""

# No ``from __future__ import annotations``: Taichi reads the kernels' annotations as objects.
import numpy as np
import taichi as ti

from kernels._tifuncs import lane_span

from ._common import _as_stack, _fill_missing, _lanes
from .psf import SeparableFilter

# ----------------------------------------------------------------------------------------------
# Taichi kernel: the 1-D passes of the filters and of the TV iteration (``lanes``: see _common)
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
def _tap_pass(
    src: ti.types.ndarray(dtype=ti.f32, ndim=3),
    taps: ti.types.ndarray(dtype=ti.f32, ndim=1),
    dst: ti.types.ndarray(dtype=ti.f32, ndim=3),
    g: ti.types.ndarray(dtype=ti.f32, ndim=3),
    m: ti.types.ndarray(dtype=ti.f32, ndim=3),
    along_rows: ti.template(),
    edge: ti.template(),
    store: ti.template(),
    lanes: ti.template(),
):
    """One 1-D pass of ``taps`` over every pixel of ``dst`` (K, H, W): acc = sum_t taps[t] src
    at offset t along the rows (``along_rows``) or the columns, then ``dst`` = acc
    (``store`` "set"), ``dst`` += acc ("add", the terms of a SeparableFilter accumulate) or
    ``dst`` = m (acc - g) ("residual": m is 1 where observed, 0 where missing).

    ``edge``: "mirror", correlation centred on the pixel, src (same shape) mirrored about its
    edge pixels; "valid", src[x + t], src extended by 2R along the pass; "adjoint", the full
    convolution src[x - t], src 2R smaller along the pass, 0 outside it (the valid
    correlation's adjoint for symmetric taps).
    """
    n_img, height, width = dst.shape[0], dst.shape[1], dst.shape[2]
    r = (taps.shape[0] - 1) // 2
    for k, i, run in ti.ndrange(n_img, height, (width + lanes - 1) // lanes):
        j0, n = lane_span(run, lanes, width)
        acc = ti.Vector.zero(ti.f32, lanes)
        for t in range(taps.shape[0]):
            w = taps[t]
            if ti.static(along_rows and edge == "adjoint"):
                s = i - t
                if 0 <= s < src.shape[1]:
                    for q in range(n):
                        acc[q] += w * src[k, s, j0 + q]
            elif ti.static(along_rows):
                ii = i + t
                if ti.static(edge == "mirror"):
                    ii = _mirror(i + t - r, height)
                for q in range(n):
                    acc[q] += w * src[k, ii, j0 + q]
            elif ti.static(edge == "adjoint"):
                for q in range(n):
                    s = j0 + q - t
                    inside = (s >= 0) & (s < src.shape[2])
                    acc[q] += ti.select(
                        inside, w * src[k, i, ti.min(ti.max(s, 0), src.shape[2] - 1)], 0.0
                    )
            elif ti.static(edge == "mirror"):
                for q in range(n):
                    acc[q] += w * src[k, i, _mirror(j0 + q + t - r, width)]
            else:
                for q in range(n):
                    acc[q] += w * src[k, i, j0 + q + t]
        for q in range(n):
            if ti.static(store == "residual"):
                dst[k, i, j0 + q] = m[k, i, j0 + q] * (acc[q] - g[k, i, j0 + q])
            elif ti.static(store == "add"):
                dst[k, i, j0 + q] += acc[q]
            else:
                dst[k, i, j0 + q] = acc[q]


_UNUSED = np.zeros((1, 1, 1), np.float32)
"""_tap_pass's ``g`` and ``m`` where ``store`` is not "residual" (not read)."""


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
        b32, a32 = np.ascontiguousarray(b, np.float32), np.ascontiguousarray(a, np.float32)
        _tap_pass(stack, b32, tmp, _UNUSED, _UNUSED, False, "mirror", "set", lanes)
        _tap_pass(tmp, a32, out, _UNUSED, _UNUSED, True, "mirror", "add", lanes)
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
