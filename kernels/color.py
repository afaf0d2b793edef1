"""Color map (paper Section 3D, Eq. 16-17): albedo Q times a normalized RGB map.

A Taichi kernel (one thread per pixel: the sum over azimuths, then the division) with the
plain numpy version beside it (``color_map_reference``), which the tests compare it with.

Stack layout: ``red``, ``green``, ``blue`` are ``(A, H, W)``, one background-corrected
(dark-subtracted, linearized, flat-fielded) image per azimuth, in the order of acquisition.
``albedo`` is the photometric-stereo Q, ``(H, W)``.  The result is ``(H, W, 3)`` RGB.

Normalization
-------------
Eq. 16 divides the summed channels ``C = [C_R, C_G, C_B]`` by a scalar "norm" of themselves so that
only the chromaticity is kept, and multiplies by Q.  The paper does not say which norm.  Here the
default is the **channel mean**::

    C_bar = Q * C / ((C_R + C_G + C_B) / 3)

so that ``mean(C_bar) = Q`` at every pixel.  A neutral (grey) surface of albedo Q gives exactly
(Q, Q, Q), and a coloured surface whose white-light albedo is the mean of its red, green and blue
reflectances (white light = an equal mix of the primaries, after flat-fielding) gets its RGB
reflectance back exactly.  ``normalization="norm"`` gives ``Q * sqrt(3) * C / |C|`` instead
(``|C_bar| = sqrt(3) Q``), which also maps grey to (Q, Q, Q) but inflates saturated colours.

Why the sum works: for a Lambertian pixel, each corrected image is ``r_X * E(phi)`` with the same
geometric factor ``E(phi) = vis(phi) max(0, n.L(phi))`` in all three channels, so ``C_X = r_X
sum_phi E(phi)`` and the ratio keeps ``r_X`` up to one scale, which Q fixes.  An observation
(azimuth, pixel) is therefore summed only where all three channels are finite: dropping one
channel's observation alone would bias the chromaticity.
"""

import numpy as np
import taichi as ti

from kernels import runtime
from kernels._tifuncs import is_finite

__all__ = ["NORMALIZATIONS", "MIN_COLOR_SUM", "color_map", "color_map_reference", "encode_color16"]

NORMALIZATIONS = ("mean", "norm")
"""How Eq. 16's denominator is taken: channel mean (default) or Euclidean norm / sqrt(3)."""

MIN_COLOR_SUM = 1e-6
"""A pixel whose summed channels ``C_R + C_G + C_B`` are at or below this (in corrected-intensity
units, summed over azimuths) has no measurable colour: it was dark in every frame (e.g. shadowed at
every azimuth) and is left at 0."""


def _stack(name: str, stack, shape_hw) -> np.ndarray:
    a = np.asarray(stack)  # no copy: the sum below converts one azimuth at a time
    if a.ndim == 2:
        a = a[None]
    if a.ndim != 3 or a.shape[0] < 1:
        raise ValueError(f"{name} must be an (A, H, W) stack, got shape {np.shape(stack)}")
    if a.shape[1:] != shape_hw:
        raise ValueError(
            f"{name} has images of shape {a.shape[1:]}, expected {shape_hw} (the albedo's shape)"
        )
    return a


def color_map(
    albedo: np.ndarray,
    red_stack: np.ndarray,
    green_stack: np.ndarray,
    blue_stack: np.ndarray,
    valid: np.ndarray | None = None,
    *,
    normalization: str = "mean",
) -> np.ndarray:
    """Color map C_bar = Q x normalized [C_R, C_G, C_B] (Eq. 16-17), Taichi kernel.

    Parameters
    ----------
    albedo : (H, W) array
        Photometric-stereo albedo Q (white light).
    red_stack, green_stack, blue_stack : (A, H, W) arrays
        Background-corrected red, green and blue images, one per azimuth (A >= 1; a single
        ``(H, W)`` image counts as A = 1).  All three must have the same A.  NaN marks a dropped
        observation; the azimuth is then skipped for that pixel in all three channels.
    valid : (H, W) bool array, optional
        Pixels to color (e.g. the photometric-stereo mask).  Default: every pixel.
    normalization : {"mean", "norm"}
        Denominator of Eq. 16 (see the module notes): ``"mean"`` -> ``Q C / mean(C)``,
        ``"norm"`` -> ``sqrt(3) Q C / |C|``.  Both give (Q, Q, Q) on a neutral surface.

    Returns
    -------
    (H, W, 3) float32
        RGB color map in linear units of reflectance.  0 where ``valid`` is False, where Q is not
        finite, or where ``C_R + C_G + C_B <= MIN_COLOR_SUM``.

    Raises
    ------
    ValueError
        Shapes that do not match, stacks of different lengths, an unknown normalization.

    Notes
    -----
    Sums that come out slightly negative from noise (corrected images near black) are clipped to 0
    per channel before normalizing.

    References
    ----------
    Hahn, Baldwin & Duncan, Applied Optics 46 (2007), Section 3D, Eq. 16-17.

    Examples
    --------
    >>> Q = np.full((2, 2), 0.5)
    >>> grey = np.full((12, 2, 2), 0.3)
    >>> color_map(Q, grey, grey, grey)[0, 0].round(6)  # float32 sums: 0.49999997
    array([0.5, 0.5, 0.5], dtype=float32)
    """
    Q, R, G, B, ok_px = _prepare(albedo, red_stack, green_stack, blue_stack, valid, normalization)
    out = np.empty(Q.shape + (3,), np.float32)
    runtime.ensure_initialized()
    if Q.size:
        _color_kernel(
            np.ascontiguousarray(Q, dtype=np.float32),
            _as_f32(R),
            _as_f32(G),
            _as_f32(B),
            np.ascontiguousarray(ok_px, dtype=np.uint8),
            int(normalization == "norm"),
            float(MIN_COLOR_SUM),
            out,
        )
    return out


def _as_f32(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.float32)


@ti.kernel
def _color_kernel(
    Q: ti.types.ndarray(dtype=ti.f32, ndim=2),
    R: ti.types.ndarray(dtype=ti.f32, ndim=3),
    G: ti.types.ndarray(dtype=ti.f32, ndim=3),
    B: ti.types.ndarray(dtype=ti.f32, ndim=3),
    valid: ti.types.ndarray(dtype=ti.u8, ndim=2),
    use_norm: ti.i32,
    min_sum: ti.f32,
    out: ti.types.ndarray(dtype=ti.f32, ndim=3),
):
    for i, j in ti.ndrange(Q.shape[0], Q.shape[1]):
        cr = 0.0
        cg = 0.0
        cb = 0.0
        for a in range(R.shape[0]):
            r = R[a, i, j]
            g = G[a, i, j]
            b = B[a, i, j]
            obs = is_finite(r) & is_finite(g) & is_finite(b)
            cr += ti.select(obs, r, 0.0)
            cg += ti.select(obs, g, 0.0)
            cb += ti.select(obs, b, 0.0)
        cr = ti.max(cr, 0.0)
        cg = ti.max(cg, 0.0)
        cb = ti.max(cb, 0.0)
        total = cr + cg + cb
        q = Q[i, j]
        ok = (valid[i, j] != 0) & is_finite(q) & (total > min_sum)
        denom = total / 3.0
        if use_norm != 0:
            denom = ti.sqrt(cr * cr + cg * cg + cb * cb) / ti.sqrt(3.0)
        scale = ti.select(ok, q / ti.select(denom > 0.0, denom, 1.0), 0.0)
        out[i, j, 0] = scale * cr
        out[i, j, 1] = scale * cg
        out[i, j, 2] = scale * cb


def _prepare(albedo, red_stack, green_stack, blue_stack, valid, normalization):
    """Checked inputs of :func:`color_map`: Q (H, W), the three (A, H, W) stacks, valid (H, W) bool."""
    if normalization not in NORMALIZATIONS:
        raise ValueError(
            f"unknown normalization {normalization!r}; expected one of {', '.join(NORMALIZATIONS)}"
        )
    Q = np.asarray(albedo)
    if Q.ndim != 2:
        raise ValueError(f"albedo must be (H, W), got shape {Q.shape}")
    hw = Q.shape
    R = _stack("red_stack", red_stack, hw)
    G = _stack("green_stack", green_stack, hw)
    B = _stack("blue_stack", blue_stack, hw)
    if not (R.shape[0] == G.shape[0] == B.shape[0]):
        raise ValueError(
            f"the color stacks hold different numbers of azimuths: red {R.shape[0]}, "
            f"green {G.shape[0]}, blue {B.shape[0]}"
        )
    if valid is None:
        ok_px = np.ones(hw, dtype=bool)
    else:
        ok_px = np.asarray(valid)
        if ok_px.shape != hw:
            raise ValueError(f"valid has shape {ok_px.shape}, expected {hw}")
        ok_px = ok_px.astype(bool)
    return Q, R, G, B, ok_px


def color_map_reference(
    albedo: np.ndarray,
    red_stack: np.ndarray,
    green_stack: np.ndarray,
    blue_stack: np.ndarray,
    valid: np.ndarray | None = None,
    *,
    normalization: str = "mean",
) -> np.ndarray:
    """Plain numpy (float64) version of :func:`color_map`; same parameters and result."""
    Q, R, G, B, ok_px = _prepare(albedo, red_stack, green_stack, blue_stack, valid, normalization)
    Q = Q.astype(np.float64)
    hw = Q.shape
    # Eq. 17: sum over azimuths, only where the observation exists in all three channels.
    # One azimuth at a time keeps the memory at a few (H, W) float64 maps for a full-size scan.
    C = np.zeros(hw + (3,), dtype=np.float64)
    for a in range(R.shape[0]):
        r, g, b = (np.asarray(X[a], dtype=np.float64) for X in (R, G, B))
        obs = np.isfinite(r) & np.isfinite(g) & np.isfinite(b)
        for ch, X in enumerate((r, g, b)):
            C[..., ch] += np.where(obs, X, 0.0)
    C = np.clip(C, 0.0, None)
    total = C.sum(axis=-1)
    ok_px &= np.isfinite(Q) & (total > MIN_COLOR_SUM)

    if normalization == "mean":
        denom = total / 3.0
    else:
        denom = np.linalg.norm(C, axis=-1) / np.sqrt(3.0)
    denom = np.where(ok_px, denom, 1.0)
    out = np.where(ok_px[..., None], np.nan_to_num(Q)[..., None] * C / denom[..., None], 0.0)
    return out.astype(np.float32)


def encode_color16(rgb: np.ndarray) -> np.ndarray:
    """(H, W, 3) linear RGB in [0, 1] -> uint16 RGB image (clipped, NaN -> 0).

    The values stay linear (no sRGB curve): ``color.png`` is data, like ``albedo.png``.
    """
    a = np.asarray(rgb)
    if a.ndim != 3 or a.shape[2] != 3:
        raise ValueError(f"rgb must be (H, W, 3), got shape {a.shape}")
    a = np.nan_to_num(a.astype(np.float64), nan=0.0, posinf=1.0, neginf=0.0)
    return np.round(np.clip(a, 0.0, 1.0) * 65535.0).astype(np.uint16)
