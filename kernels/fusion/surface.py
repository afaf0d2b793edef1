"""Normals of a fused surface that has discontinuities (Taichi kernel and numpy reference).

The final surface's normal at a pixel is its height map's slope there, by central differences
like :func:`kernels.relight.normals_from_height`, except across the edges the fusion found to
be discontinuous (a crease between two planes, a step the structured light sees, the
silhouette of the object on the background): there the difference on the other side is used,
so a pixel takes the slope of the face it belongs to instead of a slope across the gap.  Where
both sides of a pixel are cut along an axis (an isolated sample between two discontinuities)
the surface has no derivative along that axis; the photometric slope, which the fused surface
was fitted to, is used there (0 without one).
"""

# No ``from __future__ import annotations``: Taichi reads the kernels' annotations as objects.
import numpy as np
import taichi as ti

from kernels import runtime
from kernels._tifuncs import lane_span

from ._common import _GPU_BACKENDS, _LANES, _check_map, _check_pitch, _is_finite

__all__ = ["surface_normals", "surface_normals_reference"]

F32 = ti.types.ndarray(dtype=ti.f32, ndim=2)
U8 = ti.types.ndarray(dtype=ti.u8, ndim=2)


@ti.func
def _derivative(h: ti.template(), cut: ti.template(), r, c, dr, dc, n):
    """dh per pixel step along (dr, dc) at (r, c): central, one-sided or none; returns
    (value, ok).  cut[r, c] flags the edge from (r, c) to (r + dr, c + dc); n = map size
    along the axis."""
    k = r * dr + c * dc
    centre = h[r, c]
    fwd_ok = k + 1 < n
    bwd_ok = k > 0
    fwd = 0.0
    bwd = 0.0
    if fwd_ok:
        v = h[r + dr, c + dc]
        fwd_ok = _is_finite(v) & (cut[r, c] == 0)
        fwd = v - centre
    if bwd_ok:
        v = h[r - dr, c - dc]
        bwd_ok = _is_finite(v) & (cut[r - dr, c - dc] == 0)
        bwd = centre - v
    val = 0.0
    ok = True
    if fwd_ok & bwd_ok:
        val = 0.5 * (fwd + bwd)
    elif fwd_ok:
        val = fwd
    elif bwd_ok:
        val = bwd
    else:
        ok = False
    return val, ok


@ti.func
def _normal(
    h: ti.template(),
    cut_x: ti.template(),
    cut_y: ti.template(),
    fallback: ti.template(),
    inv_chi,
    r,
    c,
):
    height, width = h.shape[0], h.shape[1]
    nxo, nyo, nzo = 0.0, 0.0, 0.0
    if _is_finite(h[r, c]):
        ddc, okx = _derivative(h, cut_x, r, c, 0, 1, width)
        ddr, oky = _derivative(h, cut_y, r, c, 1, 0, height)
        nx, ny, nz = fallback[r, c, 0], fallback[r, c, 1], fallback[r, c, 2]
        has_fb = _is_finite(nx) & _is_finite(ny) & _is_finite(nz) & (nz > 1e-6)
        gx = ti.select(okx, ddc * inv_chi, ti.select(has_fb, -nx / ti.max(nz, 1e-6), 0.0))
        # y = -row: -dh/dy = (h[r+1] - h[r]) / chi
        gy = ti.select(oky, ddr * inv_chi, ti.select(has_fb, ny / ti.max(nz, 1e-6), 0.0))
        inv = 1.0 / ti.sqrt(gx * gx + gy * gy + 1.0)
        nxo, nyo, nzo = -gx * inv, gy * inv, inv
    return nxo, nyo, nzo


@ti.kernel
def _normals_kernel(
    h: F32,
    cut_x: U8,
    cut_y: U8,
    fallback: ti.types.ndarray(dtype=ti.f32, ndim=3),
    inv_chi: ti.f32,
    out: ti.types.ndarray(dtype=ti.f32, ndim=3),
    lanes: ti.template(),
):
    height, width = h.shape[0], h.shape[1]
    for r, t in ti.ndrange(height, (width + lanes - 1) // lanes):
        c0, m = lane_span(t, lanes, width)
        zero = ti.Vector([0.0] * lanes, dt=ti.f32)
        a, b, z = zero, zero, zero
        for u in range(m):
            a[u], b[u], z[u] = _normal(h, cut_x, cut_y, fallback, inv_chi, r, c0 + u)
        for u in range(m):
            out[r, c0 + u, 0] = a[u]
            out[r, c0 + u, 1] = b[u]
            out[r, c0 + u, 2] = z[u]


def _check_inputs(height, pitch_mm, cut_x, cut_y, fallback):
    h = _check_map(height, "height")
    chi = _check_pitch(pitch_mm)
    shape = h.shape

    def cut(a, name):
        if a is None:
            return np.zeros(shape, np.uint8)
        a = np.asarray(a)
        if a.shape != shape:
            raise ValueError(f"{name} must be (H, W) = {shape}, got {a.shape}")
        return np.ascontiguousarray(a.astype(bool).view(np.uint8))

    fb = (
        np.full(shape + (3,), np.nan, np.float32)
        if fallback is None
        else np.ascontiguousarray(fallback, np.float32)
    )
    if fb.shape != shape + (3,):
        raise ValueError(f"fallback must be (H, W, 3) = {shape + (3,)}, got {fb.shape}")
    return h, chi, cut(cut_x, "cut_x"), cut(cut_y, "cut_y"), fb


def surface_normals(height, pitch_mm, cut_x=None, cut_y=None, fallback=None) -> np.ndarray:
    """Unit normals of a height map with discontinuities (Taichi), CONVENTIONS.md frame.

    Parameters
    ----------
    height : (H, W) array_like
        Height, mm; NaN in holes.
    pitch_mm : float
        chi, mm.
    cut_x, cut_y : (H, W) array_like of bool, optional
        ``cut_x[r, c]``: the edge between (r, c) and (r, c+1) is a discontinuity;
        ``cut_y[r, c]``: between (r, c) and (r+1, c).  Default: none (then the result equals
        :func:`kernels.relight.normals_from_height`).
    fallback : (H, W, 3) array_like, optional
        Normals whose slope is used along an axis where a pixel has no usable neighbour
        (default: slope 0, as :func:`~kernels.relight.normals_from_height`).

    Returns
    -------
    (H, W, 3) float32
        n = (-dh/dx, -dh/dy, 1) / |.|, x = +col, y = -row; (0, 0, 0) in holes.

    Raises
    ------
    ValueError
        Bad shapes or pitch.
    """
    h, chi, cx, cy, fb = _check_inputs(height, pitch_mm, cut_x, cut_y, fallback)
    info = runtime.ensure_initialized()
    out = np.empty(h.shape + (3,), np.float32)
    _normals_kernel(h, cx, cy, fb, 1.0 / chi, out, 1 if info.backend in _GPU_BACKENDS else _LANES)
    return out


def surface_normals_reference(
    height, pitch_mm, cut_x=None, cut_y=None, fallback=None
) -> np.ndarray:
    """numpy reference of :func:`surface_normals` (float64 inside; same parameters)."""
    h, chi, cx, cy, fb = _check_inputs(height, pitch_mm, cut_x, cut_y, fallback)
    h = h.astype(np.float64)

    def deriv(hh, cut):  # along axis 1
        fwd = np.full(hh.shape, np.nan)
        bwd = np.full(hh.shape, np.nan)
        d = np.where(cut[:, :-1] != 0, np.nan, hh[:, 1:] - hh[:, :-1])
        fwd[:, :-1] = d
        bwd[:, 1:] = d
        ff, fbk = np.isfinite(fwd), np.isfinite(bwd)
        val = np.where(
            ff & fbk,
            0.5 * (np.nan_to_num(fwd) + np.nan_to_num(bwd)),
            np.where(ff, fwd, np.where(fbk, bwd, np.nan)),
        )
        return val

    ddc = deriv(h, cx)
    ddr = deriv(h.T, cy.T).T
    fbn = fb.astype(np.float64)
    has_fb = np.all(np.isfinite(fbn), axis=-1) & (fbn[..., 2] > 1e-6)
    nz = np.where(has_fb, fbn[..., 2], 1.0)
    gx = np.where(np.isfinite(ddc), ddc / chi, np.where(has_fb, -fbn[..., 0] / nz, 0.0))
    gy = np.where(np.isfinite(ddr), ddr / chi, np.where(has_fb, fbn[..., 1] / nz, 0.0))
    n = np.stack([-gx, gy, np.ones_like(gx)], axis=-1)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    n[~np.isfinite(h)] = 0.0
    return n.astype(np.float32)
