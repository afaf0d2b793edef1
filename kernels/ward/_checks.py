"""Argument checks of the Ward stage (the ones shared with the Lambertian step are in
:mod:`kernels._checks`)."""

import numpy as np

from kernels._checks import (
    _as_real_array,
    _check_drop_rule,
    _check_image_stack,
    _check_integer,
    _check_light_matrix,
    _check_pixel_mask,
    _shape_str,
)
from kernels.ward.constants import _LIGHT_UNIT_TOL, MODES


def _check_mode(mode) -> bool:
    if mode not in MODES:
        raise ValueError(f"mode must be one of {', '.join(MODES)}, got {mode!r}")
    return mode == "per_pixel"


def _check_lights(lights, n_obs) -> np.ndarray:
    lights = _check_light_matrix(lights, n_obs)
    norms = np.linalg.norm(lights.astype(np.float64), axis=1)
    if np.any(np.abs(norms - 1.0) > _LIGHT_UNIT_TOL):
        raise ValueError(
            "lights must be unit vectors (the half vector L + V assumes |L| = 1), "
            f"got lengths {np.round(norms, 4).tolist()}"
        )
    return np.ascontiguousarray(lights, dtype=np.float32)


def _check_unit_lights(lights) -> np.ndarray:
    """(K, 3) unit light directions of any K >= 1 (no image stack to match)."""
    n_obs = np.shape(lights)[0] if np.ndim(lights) == 2 else -1
    return _check_lights(lights, n_obs)


def _check_normals(normals, height, width, name) -> np.ndarray:
    normals = _as_real_array(normals, name)
    if normals.shape != (height, width, 3):
        raise ValueError(
            f"{name} must be (H, W, 3) = ({height}, {width}, 3), got {_shape_str(normals)}"
        )
    return np.ascontiguousarray(normals, dtype=np.float32)


def _check_observations(
    mode, images, lights, normals, valid, shadow_fraction, saturation, normals_name="normals"
):
    """The checks every Ward entry point makes, in order: the mode, the (K, H, W) image stack,
    K unit lights, (H, W, 3) normals, the (H, W) ``valid`` mask and the drop rule.  Returns
    (per_pixel, images32, lights32, normals32, valid, shadow_fraction, saturation)."""
    per_pixel = _check_mode(mode)
    images32 = _check_image_stack(images)
    n_obs, height, width = images32.shape
    lights32 = _check_lights(lights, n_obs)
    normals32 = _check_normals(normals, height, width, normals_name)
    valid = _check_pixel_mask(valid, height, width, "valid")
    shadow_fraction, saturation = _check_drop_rule(shadow_fraction, saturation)
    return per_pixel, images32, lights32, normals32, valid, shadow_fraction, saturation


def _check_brdf(rho_L, rho_s, beta, per_pixel):
    if not per_pixel:
        if rho_L is None or not np.isfinite(float(rho_L)) or float(rho_L) < 0:
            raise ValueError(f"rho_L must be a finite number >= 0 in global mode, got {rho_L!r}")
    rho_L = 0.0 if rho_L is None else float(rho_L)
    rho_s = float(rho_s)
    beta = float(beta)
    if not np.isfinite(rho_s) or rho_s < 0:
        raise ValueError(f"rho_s must be a finite number >= 0, got {rho_s}")
    if not np.isfinite(beta) or beta <= 0:
        raise ValueError(f"beta must be a finite number > 0, got {beta}")
    return rho_L, rho_s, beta


def _check_steps(steps, name="gn_steps") -> int:
    return _check_integer(steps, name, 0)


def _check_max_pixels(max_pixels) -> int:
    if isinstance(max_pixels, bool) or int(max_pixels) != max_pixels or int(max_pixels) < 1:
        raise ValueError(f"max_pixels must be a positive integer, got {max_pixels!r}")
    return int(max_pixels)


def _check_betas_initial(betas, initial):
    betas = np.atleast_1d(np.asarray(betas, np.float64))
    if betas.ndim != 1 or betas.size == 0 or not np.all(np.isfinite(betas)) or np.any(betas <= 0):
        raise ValueError("betas must be a non-empty 1-D sequence of positive numbers")
    if initial is not None:
        initial = np.asarray(initial, np.float64)
        if initial.shape != (3,) or not np.all(np.isfinite(initial)) or initial[2] <= 0:
            raise ValueError(f"initial must be (rho_L, rho_s, beta) with beta > 0, got {initial!r}")
    return [float(b) for b in betas], initial


def _check_fit_options(max_pixels, betas, initial):
    max_pixels = _check_max_pixels(max_pixels)
    return (max_pixels, *_check_betas_initial(betas, initial))
