"""Rendering kernels shared by the simulator and the relighting views.

Cast shadows of a height field under a collimated light.  The simulator uses
this to make frames in which the object shadows itself and the background, as
the paper's rig does at every azimuth.
"""


import numpy as np
import taichi as ti

from . import runtime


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
def _cast_shadow_kernel(h: ti.types.ndarray(dtype=ti.f32, ndim=2),
                        lit: ti.types.ndarray(dtype=ti.u8, ndim=2),
                        dcol: ti.f32, drow: ti.f32, rise_per_step: ti.f32,
                        h_max: ti.f32, tol: ti.f32, max_steps: ti.i32):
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
        Height in mm (z toward the camera, DESIGN.md frame).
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
    h = np.ascontiguousarray(height, dtype=np.float32)
    if h.ndim != 2 or min(h.shape) < 2:
        raise ValueError(f"height must be (H, W) with H, W >= 2, got {height.shape}")
    L = np.asarray(light, dtype=np.float64).reshape(-1)
    if L.shape != (3,) or L[2] <= 0:
        raise ValueError(f"light must be a (3,) direction with z > 0, got {light}")
    L = L / np.linalg.norm(L)
    horiz = np.hypot(L[0], L[1])
    lit = np.ones(h.shape, dtype=np.uint8)
    if horiz < 1e-9:
        return lit.astype(bool)  # light straight overhead: no cast shadows
    runtime.ensure_initialized()
    step_px = 0.5
    # x = +col, y = -row
    dcol = float(L[0] / horiz * step_px)
    drow = float(-L[1] / horiz * step_px)
    rise = float(step_px * pixel_pitch_mm * L[2] / horiz)
    h_max = float(np.nanmax(h))
    max_steps = int(np.ceil(np.hypot(*h.shape) / step_px)) + 2
    _cast_shadow_kernel(h, lit, dcol, drow, rise, h_max, 0.5 * rise, max_steps)
    return lit.astype(bool)
