"""Cast shadows of a height field under a collimated light (Taichi kernel and numpy reference).

:func:`cast_shadows` (Taichi; its numpy twin :func:`cast_shadows_reference` beside it) says
which points of a height field see a collimated light.  The simulator uses it to make frames in
which the object shadows itself and the background, as the paper's rig does at every azimuth;
the relit views (:mod:`kernels.relight`) to shade their renderings.  Frame and units:
kernels/CONVENTIONS.md.
"""

# No ``from __future__ import annotations``: Taichi reads the kernels' annotations as objects.
import numpy as np
import taichi as ti

from kernels import runtime

__all__ = ["cast_shadows", "cast_shadows_reference"]

_STEP_PX = 0.5
"""The ray is marched in steps of this many pixels (horizontally)."""


@ti.func
def _bilinear(h: ti.template(), r: ti.f32, c: ti.f32) -> ti.f32:
    H = h.shape[0]
    W = h.shape[1]
    r = ti.min(ti.max(r, 0.0), H - 1.0)
    c = ti.min(ti.max(c, 0.0), W - 1.0)
    r0 = ti.min(ti.cast(ti.floor(r), ti.i32), H - 2)
    c0 = ti.min(ti.cast(ti.floor(c), ti.i32), W - 2)
    r0 = ti.max(r0, 0)
    c0 = ti.max(c0, 0)
    fr = r - r0
    fc = c - c0
    top = h[r0, c0] * (1.0 - fc) + h[r0, c0 + 1] * fc
    bot = h[r0 + 1, c0] * (1.0 - fc) + h[r0 + 1, c0 + 1] * fc
    return top * (1.0 - fr) + bot * fr


@ti.kernel
def _cast_shadow_kernel(
    h: ti.types.ndarray(dtype=ti.f32, ndim=2),
    lit: ti.types.ndarray(dtype=ti.u8, ndim=2),
    dcol: ti.f32,
    drow: ti.f32,
    rise_per_step: ti.f32,
    h_max: ti.f32,
    tol: ti.f32,
    max_steps: ti.i32,
):
    for r, c in lit:
        h0 = h[r, c]
        visible = 1
        # march toward the light in half-pixel steps; the ray rises by
        # rise_per_step each step; stop once it is above the highest point
        s = 2  # start one pixel away: the pixel's own slope is handled by n.L
        while s <= max_steps and visible == 1:
            ray = h0 + s * rise_per_step
            if ray > h_max:
                break
            hs = _bilinear(h, r + s * drow, c + s * dcol)
            if hs > ray + tol:
                visible = 0
            s += 1
        lit[r, c] = ti.cast(visible, ti.u8)


def cast_shadows(height: np.ndarray, pixel_pitch_mm: float, light: np.ndarray) -> np.ndarray:
    """Visibility of a collimated light over a height field.

    Parameters
    ----------
    height : (H, W) array
        Height in mm (z toward the camera, CONVENTIONS.md frame).
    pixel_pitch_mm : float
        Lateral sampling χ in mm.
    light : (3,) array
        Unit direction from the surface toward the source (z > 0).

    Returns
    -------
    (H, W) bool
        True where the ray from the point toward the light leaves the height
        field without hitting it (the point is not in cast shadow).  Attached
        shadow (n·L ≤ 0) is not decided here; the shading's max(0, n·L) does it.

    Notes
    -----
    The ray is marched in half-pixel steps with bilinear height samples; a
    tolerance of a quarter pixel's worth of rise avoids self-shadowing on lit
    slopes from interpolation error.
    """
    march = _march(height, pixel_pitch_mm, light)
    if march is None:
        return np.ones(np.shape(height), dtype=bool)  # light straight overhead: no cast shadows
    h, dcol, drow, rise, h_max, max_steps = march
    lit = np.ones(h.shape, dtype=np.uint8)
    runtime.ensure_initialized()
    _cast_shadow_kernel(h, lit, dcol, drow, rise, h_max, 0.5 * rise, max_steps)
    return lit.astype(bool)


def _march(height, pixel_pitch_mm, light):
    """Checked inputs and the march's steps: (h float32, dcol, drow, rise, h_max, max_steps),
    or None when the light is straight overhead."""
    h = np.ascontiguousarray(height, dtype=np.float32)
    if h.ndim != 2 or min(h.shape) < 2:
        raise ValueError(f"height must be (H, W) with H, W >= 2, got {np.shape(height)}")
    L = np.asarray(light, dtype=np.float64).reshape(-1)
    if L.shape != (3,) or L[2] <= 0:
        raise ValueError(f"light must be a (3,) direction with z > 0, got {light}")
    L = L / np.linalg.norm(L)
    horiz = np.hypot(L[0], L[1])
    if horiz < 1e-9:
        return None
    # x = +col, y = -row
    dcol = float(L[0] / horiz * _STEP_PX)
    drow = float(-L[1] / horiz * _STEP_PX)
    rise = float(_STEP_PX * pixel_pitch_mm * L[2] / horiz)
    h_max = float(np.nanmax(h))
    max_steps = int(np.ceil(np.hypot(*h.shape) / _STEP_PX)) + 2
    return h, dcol, drow, rise, h_max, max_steps


def cast_shadows_reference(
    height: np.ndarray, pixel_pitch_mm: float, light: np.ndarray
) -> np.ndarray:
    """numpy (float64) twin of :func:`cast_shadows`: the same march, all pixels at once.

    Parameters, result and errors as :func:`cast_shadows`.  Where a sampled height ties with
    the ray within rounding the two may disagree; elsewhere they agree exactly.
    """
    march = _march(height, pixel_pitch_mm, light)
    if march is None:
        return np.ones(np.shape(height), dtype=bool)
    h32, dcol, drow, rise, h_max, max_steps = march
    h = h32.astype(np.float64)
    n_rows, n_cols = h.shape
    rows, cols = np.indices(h.shape, dtype=np.float64)
    h0 = h.copy()
    tol = 0.5 * rise
    visible = np.ones(h.shape, dtype=bool)
    for s in range(2, max_steps + 1):  # from one pixel away, as the kernel
        ray = h0 + s * rise
        with np.errstate(invalid="ignore"):
            active = visible & ~(ray > h_max)
        if not active.any():
            break
        r = np.clip(rows + s * drow, 0.0, n_rows - 1.0)
        c = np.clip(cols + s * dcol, 0.0, n_cols - 1.0)
        r0 = np.clip(np.floor(r).astype(np.int64), 0, n_rows - 2)
        c0 = np.clip(np.floor(c).astype(np.int64), 0, n_cols - 2)
        fr, fc = r - r0, c - c0
        top = h[r0, c0] * (1.0 - fc) + h[r0, c0 + 1] * fc
        bot = h[r0 + 1, c0] * (1.0 - fc) + h[r0 + 1, c0 + 1] * fc
        with np.errstate(invalid="ignore"):
            hit = (top * (1.0 - fr) + bot * fr) > ray + tol
        visible &= ~(active & hit)
    return visible
