"""Relit renderings of a reconstructed surface (the paper's Fig. 11b view).

A Lambertian image of the height field under one collimated light, with cast shadows, times the
color map (or the albedo).  The camera is the scanner's: orthographic, looking down -z, so the
rendering is registered pixel for pixel with the maps.  The shading is elementwise numpy; the cast
shadows come from the Taichi kernel in :mod:`kernels.shadows`.

Light
-----
Azimuth φ in the CONVENTIONS.md frame (from +x = image right toward +y = image up) and
elevation E above the horizontal plane, so the polar angle is θ = 90° − E and
``L = (sin θ cos φ, sin θ sin φ, cos θ) = (cos E cos φ, cos E sin φ, sin E)``
(:func:`kernels.frames.light_direction`).

Shading
-------
``I = ρ · (a + (1 − a) · vis · max(0, n·L))`` per channel, with ρ the color (or albedo), ``a`` the
ambient fraction and ``vis`` the cast-shadow visibility (1 lit, 0 shadowed).  A surface facing the
light head-on renders as ρ; one in shadow (cast or attached) as ``a·ρ``.  With ``ambient=0`` the
value is exactly ``ρ · max(0, n·L)`` where lit.

Raking light
------------
:data:`RAKING_ELEVATION_DEG` = 12°: a wedge of depth d throws a shadow of d·cot 12° ≈ 4.7 d, so a
50 µm deep cuneiform wedge casts a shadow of about 9 pixels at the paper's 26.8 µm pitch, while
the flat parts of the tablet stay at n·L ≈ sin 12° ≈ 0.21 of full brightness (legible, not black).
"""

# No ``from __future__ import annotations``: kernels.shadows holds Taichi kernels, and this module
# follows the same rule so that it can hold one later.
import numpy as np

from kernels.frames import light_direction
from kernels.shadows import cast_shadows

__all__ = [
    "RAKING_ELEVATION_DEG",
    "DEFAULT_AMBIENT",
    "normals_from_height",
    "render_relit",
    "render_raking",
    "to_png8",
    "to_png16",
]

RAKING_ELEVATION_DEG = 12.0
"""Elevation of the raking-light preset, degrees above the horizontal (see module notes)."""

DEFAULT_AMBIENT = 0.1
"""Ambient fraction: shadowed surface renders at this fraction of its color."""


def _raking_light(azimuth_deg: float, elevation_deg: float) -> np.ndarray:
    """L of a light at azimuth φ and elevation E above the horizontal (θ = 90° − E).

    Raises
    ------
    ValueError
        Elevation outside (0, 90] degrees (a light at or below the horizon lights nothing).
    """
    el = float(elevation_deg)
    if not 0.0 < el <= 90.0:
        raise ValueError(f"elevation must be in (0, 90] degrees above the horizontal, got {el}")
    return light_direction(90.0 - el, float(azimuth_deg))


def _derivative(h: np.ndarray, axis: int) -> np.ndarray:
    """d h / d index along ``axis``: central where both neighbours are finite, else one-sided,
    else 0."""
    h = np.moveaxis(h, axis, 0)
    fwd = np.full(h.shape, np.nan)
    bwd = np.full(h.shape, np.nan)
    d = h[1:] - h[:-1]
    fwd[:-1] = d  # h[i+1] - h[i]
    bwd[1:] = d  # h[i] - h[i-1]
    ff, fb = np.isfinite(fwd), np.isfinite(bwd)
    out = np.where(
        ff & fb,
        0.5 * (np.where(ff, fwd, 0.0) + np.where(fb, bwd, 0.0)),
        np.where(ff, fwd, np.where(fb, bwd, 0.0)),
    )
    return np.moveaxis(out, 0, axis)


def normals_from_height(height: np.ndarray, pixel_pitch_mm: float) -> np.ndarray:
    """Unit normals of a height field from central differences, CONVENTIONS.md frame.

    Parameters
    ----------
    height : (H, W) array
        Height in mm; NaN marks holes.
    pixel_pitch_mm : float
        χ in mm.

    Returns
    -------
    (H, W, 3) float32
        ``n = (−∂h/∂x, −∂h/∂y, 1) / |·|`` with ∂/∂x = ∂/∂col / χ and ∂/∂y = −∂/∂row / χ.
        Next to a hole or the border the difference is one-sided; (0, 0, 0) in holes.
    """
    h = np.asarray(height, dtype=np.float64)
    if h.ndim != 2 or min(h.shape) < 2:
        raise ValueError(f"height must be (H, W) with H, W >= 2, got shape {h.shape}")
    if not pixel_pitch_mm > 0:
        raise ValueError(f"pixel_pitch_mm must be > 0, got {pixel_pitch_mm}")
    hx = _derivative(h, 1) / pixel_pitch_mm
    hy = -_derivative(h, 0) / pixel_pitch_mm  # y = -row
    n = np.stack([-hx, -hy, np.ones_like(hx)], axis=-1)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    n[~np.isfinite(h)] = 0.0
    return n.astype(np.float32)


def _color(albedo_or_rgb, shape_hw) -> np.ndarray:
    c = np.asarray(albedo_or_rgb, dtype=np.float64)
    if c.ndim == 0:
        return np.broadcast_to(c, shape_hw + (3,))
    if c.shape == shape_hw:
        return np.repeat(c[..., None], 3, axis=-1)
    if c.shape == shape_hw + (3,):
        return c
    raise ValueError(
        f"albedo_or_rgb must be a scalar, {shape_hw} or {shape_hw + (3,)}, got shape {c.shape}"
    )


def render_relit(
    height: np.ndarray,
    pixel_pitch_mm: float,
    albedo_or_rgb,
    azimuth_deg: float,
    elevation_deg: float,
    *,
    shadows: bool = True,
    ambient: float = DEFAULT_AMBIENT,
    normals: np.ndarray | None = None,
) -> np.ndarray:
    """Lambertian rendering of a height field under a collimated light, with cast shadows.

    Parameters
    ----------
    height : (H, W) array
        Height in mm (z toward the camera); NaN marks holes (rendered black; they cast no shadow).
    pixel_pitch_mm : float
        χ in mm.
    albedo_or_rgb : float, (H, W) or (H, W, 3) array
        Linear reflectance: the color map (Eq. 16), or the albedo Q for a grey rendering.
    azimuth_deg, elevation_deg : float
        Light azimuth φ (CONVENTIONS.md frame: 0 = from image right, 90 = from image top) and
        elevation E above the horizontal, in (0, 90].
    shadows : bool
        Cast shadows from :func:`kernels.shadows.cast_shadows`.  Attached shadow (n·L ≤ 0) is
        always applied.
    ambient : float
        Ambient fraction ``a`` in [0, 1] (see the module notes).
    normals : (H, W, 3) array, optional
        Normals to shade with (e.g. the fused or photometric-stereo normals, which hold finer
        detail than the height's differences).  Default: :func:`normals_from_height`.  Shadows
        always come from ``height``.

    Returns
    -------
    (H, W, 3) float32
        Linear RGB, ``ρ · (a + (1 − a) · vis · max(0, n·L))``; 0 in holes.

    Raises
    ------
    ValueError
        Bad shapes, pitch ≤ 0, elevation outside (0, 90], ambient outside [0, 1].
    """
    h = np.asarray(height, dtype=np.float32)
    if h.ndim != 2 or min(h.shape) < 2:
        raise ValueError(f"height must be (H, W) with H, W >= 2, got shape {h.shape}")
    if not pixel_pitch_mm > 0:
        raise ValueError(f"pixel_pitch_mm must be > 0, got {pixel_pitch_mm}")
    if not 0.0 <= ambient <= 1.0:
        raise ValueError(f"ambient must be in [0, 1], got {ambient}")
    L = _raking_light(azimuth_deg, elevation_deg)
    rho = _color(albedo_or_rgb, h.shape)
    if normals is None:
        n = normals_from_height(h, pixel_pitch_mm).astype(np.float64)
    else:
        n = np.asarray(normals, dtype=np.float64)
        if n.shape != h.shape + (3,):
            raise ValueError(f"normals must be {h.shape + (3,)}, got shape {n.shape}")
        norm = np.linalg.norm(n, axis=-1, keepdims=True)
        n = np.where(norm > 0, n / np.where(norm > 0, norm, 1.0), 0.0)
    finite = np.isfinite(h) & np.all(np.isfinite(n), axis=-1) & np.any(n != 0, axis=-1)
    ndotl = np.clip(np.nan_to_num(n) @ L, 0.0, None)
    if shadows and finite.any():
        vis = cast_shadows(h, pixel_pitch_mm, L).astype(np.float64)
    else:
        vis = 1.0
    shade = ambient + (1.0 - ambient) * vis * ndotl
    out = np.nan_to_num(rho) * shade[..., None]
    out[~finite] = 0.0
    return out.astype(np.float32)


def render_raking(
    height: np.ndarray, pixel_pitch_mm: float, albedo_or_rgb, azimuth_deg: float = 0.0, **kwargs
) -> np.ndarray:
    """:func:`render_relit` at the raking-light preset elevation :data:`RAKING_ELEVATION_DEG`.

    The default azimuth 0 lights from the image right, as in the paper's Fig. 11(b).
    """
    return render_relit(
        height, pixel_pitch_mm, albedo_or_rgb, azimuth_deg, RAKING_ELEVATION_DEG, **kwargs
    )


def _srgb(x: np.ndarray) -> np.ndarray:
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1.0 / 2.4) - 0.055)


def _to_unit(image: np.ndarray, srgb: bool) -> np.ndarray:
    a = np.nan_to_num(np.asarray(image, dtype=np.float64), nan=0.0, posinf=1.0, neginf=0.0)
    a = np.clip(a, 0.0, 1.0)
    return _srgb(a) if srgb else a


def to_png8(image: np.ndarray, *, srgb: bool = True) -> np.ndarray:
    """Linear image in [0, 1] -> uint8 for viewing (sRGB transfer curve by default).

    A rendering is for people to look at; the sRGB curve makes the dark half of the linear range
    visible, as a photograph would.  ``srgb=False`` keeps the values linear.
    """
    return np.round(_to_unit(image, srgb) * 255.0).astype(np.uint8)


def to_png16(image: np.ndarray, *, srgb: bool = False) -> np.ndarray:
    """Linear image in [0, 1] -> uint16 (linear by default: a 16-bit file is for measurement)."""
    return np.round(_to_unit(image, srgb) * 65535.0).astype(np.uint16)
