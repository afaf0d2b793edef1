"""Usable observations (the Lambertian step's drop rule) and the pixel layouts of the kernels.

The search and the fit see the observations as ``obs``: the intensity where usable, 0 where not
(usable observations are > 0, so 0 marks the others).  Frame layout ``(Kp, H, Wp)``: K padded
to a multiple of _K_BLOCK, W to a multiple of the pixel run (the padding is unusable).  The
fit's compact layout ``(K, P)`` holds only the fitted pixels; ``_compact`` turns it into a
one-row image for the search kernel.

Public: :func:`usable_observations` (Taichi) and :func:`usable_observations_reference` (numpy).
"""

# No ``from __future__ import annotations``: Taichi reads the kernels' annotations as objects.
import numpy as np
import taichi as ti

from kernels import runtime
from kernels._checks import _check_drop_rule, _check_image_stack, _check_pixel_mask
from kernels._drop_rule import _drop_rule_reference
from kernels._tifuncs import finite_or_zero
from kernels.brdf import MIN_COS
from kernels.ward.constants import _K_BLOCK, CPU_LANES, MIN_OBSERVATIONS

__all__ = ["usable_observations", "usable_observations_reference"]


@ti.kernel
def _prepare_kernel(
    images: ti.types.ndarray(dtype=ti.f32, ndim=3),
    valid_in: ti.types.ndarray(dtype=ti.u8, ndim=2),
    shadow_fraction: ti.f32,
    has_saturation: ti.i32,
    saturation: ti.f32,
    min_observations: ti.i32,
    obs: ti.types.ndarray(dtype=ti.f32, ndim=3),
    n_used: ti.types.ndarray(dtype=ti.i32, ndim=2),
    valid: ti.types.ndarray(dtype=ti.u8, ndim=2),
):
    """obs = I where usable else 0 (usable observations are > 0, so 0 marks the others).

    obs may be wider than images (padding for the search's pixel runs) and have more planes
    (padding to a multiple of _K_BLOCK): the padding is 0.
    """
    n_obs = images.shape[0]
    width = images.shape[2]
    for i, j in ti.ndrange(obs.shape[1], obs.shape[2] - width):
        for k in range(n_obs):
            obs[k, i, width + j] = 0.0
    for k, i, j in ti.ndrange((n_obs, obs.shape[0]), obs.shape[1], obs.shape[2]):
        obs[k, i, j] = 0.0
    for i, j in ti.ndrange(images.shape[1], width):
        brightest = 0.0
        for k in range(n_obs):
            brightest = ti.max(brightest, finite_or_zero(images[k, i, j]))
        thr = shadow_fraction * brightest
        inside = valid_in[i, j] != 0
        count = 0
        for k in range(n_obs):
            v = finite_or_zero(images[k, i, j])
            use = inside & (v > 0.0) & (v >= thr) & ((has_saturation == 0) | (v < saturation))
            obs[k, i, j] = ti.select(use, v, 0.0)
            count += ti.select(use, 1, 0)
        n_used[i, j] = count
        valid[i, j] = ti.cast(ti.select(count >= min_observations, 1, 0), ti.u8)


def _padded_k(n_obs: int) -> int:
    return -(-n_obs // _K_BLOCK) * _K_BLOCK


def _pad_columns(a, n):
    """(R, C) -> (R, n) with zero columns appended."""
    out = np.zeros((a.shape[0], n), np.float32)
    out[:, : a.shape[1]] = a
    return out


def _pad_lights(lights32):
    """(K, 3) -> (Kp, 3), padded with (0, 0, 1) (their observations are all unusable)."""
    out = np.zeros((_padded_k(lights32.shape[0]), 3), np.float32)
    out[:, 2] = 1.0
    out[: lights32.shape[0]] = lights32
    return out


def _lanes() -> int:
    info = runtime.ensure_initialized()
    return 1 if info.on_gpu else CPU_LANES


def _prepare_obs(images32, valid, shadow_fraction, saturation):
    """(obs (K, H, Wp) f32 with 0 for unusable, n_used (H, W) i32, valid (H, W) bool).

    Wp is W rounded up to the search's pixel run (the padding is 0: no usable observation).
    """
    lanes = _lanes()
    n_obs, height, width = images32.shape
    obs = np.empty((_padded_k(n_obs), height, -(-width // lanes) * lanes), np.float32)
    n_used = np.empty((height, width), np.int32)
    valid_out = np.empty((height, width), np.uint8)
    if height * width:
        _prepare_kernel(
            images32,
            valid.view(np.uint8),
            shadow_fraction,
            int(saturation is not None),
            0.0 if saturation is None else saturation,
            MIN_OBSERVATIONS,
            obs,
            n_used,
            valid_out,
        )
    return obs, n_used, valid_out.view(bool)


def _usable_reference(images32, valid, shadow_fraction, saturation):
    """The drop rule in numpy (float32 like the kernel): obs with 0 for unusable, n_used."""
    intensity, used = _drop_rule_reference(images32, shadow_fraction, saturation, valid)
    return np.where(used, intensity, np.float32(0)), used.sum(axis=0).astype(np.int32)


def _usable_normals(normals32) -> np.ndarray:
    """Finite normals facing the camera (n_z > MIN_COS |n|)."""
    with np.errstate(invalid="ignore"):
        finite = np.all(np.isfinite(normals32), axis=-1)
        nn = np.linalg.norm(np.where(finite[..., None], normals32, 0), axis=-1)
        return finite & (normals32[..., 2] > MIN_COS * nn)


def _fit_subsample(valid, max_pixels):
    """Flat (row-major) indices of the fitted pixels: every valid pixel, or max_pixels of them
    evenly strided in row-major order."""
    idx = np.flatnonzero(valid)
    if idx.size > max_pixels:
        pick = np.round(np.linspace(0, idx.size - 1, max_pixels)).astype(np.int64)
        idx = idx[pick]
    return idx


def _gather_obs(obs, idx, n_obs, width):
    """(K, P) observations of the pixels with flat indices idx from the padded obs."""
    return np.ascontiguousarray(obs[:n_obs, idx // width, idx % width])


def _compact(obs_c, normals_c):
    """Pixels as a one-row image for the search kernel: obs (Kp, 1, Pp), start (1, Pp, 3),
    valid (1, Pp), padded like _prepare_obs (padding: no usable observation, normal +z)."""
    lanes = _lanes()
    n_obs, n_pix = obs_c.shape
    n_pad = max(-(-n_pix // lanes), 1) * lanes
    obs = np.zeros((_padded_k(n_obs), 1, n_pad), np.float32)
    obs[:n_obs, 0, :n_pix] = obs_c
    start = np.zeros((1, n_pad, 3), np.float32)
    start[..., 2] = 1.0
    start[0, :n_pix] = normals_c
    valid = np.zeros((1, n_pad), bool)
    valid[0, :n_pix] = True
    return obs, start, valid


def usable_observations(images, valid, *, shadow_fraction=0.1, saturation=None):
    """The drop rule of the Ward kernels (Taichi): which observations a pixel may use.

    Observation k of pixel p is usable when it is finite, I_k > 0, I_k >= shadow_fraction *
    max_k I_k (the pixel's brightest finite observation) and, with ``saturation``,
    I_k < saturation: the rule of :func:`kernels.lambertian.lambertian_stereo`.

    Parameters
    ----------
    images : (K, H, W) array_like
        Corrected intensities, K >= 3.
    valid : (H, W) array_like of bool
        Pixels to consider; observations elsewhere are unusable.
    shadow_fraction : float
        In [0, 1].  Default 0.1.
    saturation : float, optional
        Default None (no saturation test).

    Returns
    -------
    obs : (K, H, W) float32
        I where usable, 0 elsewhere.
    n_used : (H, W) int32
        Usable observations per pixel (0 outside ``valid``).
    valid : (H, W) bool
        ``valid`` and n_used >= MIN_OBSERVATIONS.

    Raises
    ------
    ValueError
        ``images`` not (K, H, W) with K >= 3, ``valid`` not (H, W), an option out of range.
    """
    images32 = _check_image_stack(images)
    n_obs, height, width = images32.shape
    valid = _check_pixel_mask(valid, height, width, "valid")
    shadow_fraction, saturation = _check_drop_rule(shadow_fraction, saturation)
    runtime.ensure_initialized()
    obs, n_used, valid_out = _prepare_obs(images32, valid, shadow_fraction, saturation)
    return np.ascontiguousarray(obs[:n_obs, :, :width]), n_used, valid_out


def usable_observations_reference(images, valid, *, shadow_fraction=0.1, saturation=None):
    """numpy version of :func:`usable_observations` (the rule evaluated in float32 as there).

    Returns ``(obs (K, H, W) float32, n_used (H, W) int32)``; n_used counts the usable
    observations inside ``valid``.  Parameters and errors as :func:`usable_observations`;
    float32 input is used as it is (no copy).
    """
    images32 = _check_image_stack(images, contiguous=False)
    valid = _check_pixel_mask(valid, images32.shape[1], images32.shape[2], "valid")
    shadow_fraction, saturation = _check_drop_rule(shadow_fraction, saturation)
    return _usable_reference(images32, valid, shadow_fraction, saturation)
