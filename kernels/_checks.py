"""Argument-checking helpers shared by the kernel modules (plain numpy, no Taichi).

The photometric kernels (Lambertian and Ward) take the same image stack, light matrix, pixel
mask and drop rule (shadow fraction, saturation); the structured-light kernels the same
saturation level and integer options.  Their checks live here once, so that all raise the same
errors for the same mistakes.  Private to :mod:`kernels`.
"""

import numpy as np


def _shape_str(a) -> str:
    """``np.shape(a)`` as a tuple of plain ints, for error messages."""
    return str(tuple(int(n) for n in np.shape(a)))


def _as_real_array(x, name: str) -> np.ndarray:
    """``np.asarray(x)``, raising ValueError unless its dtype is real numeric (not bool)."""
    a = np.asarray(x)
    if a.dtype == bool or not (
        np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer)
    ):
        raise ValueError(f"{name} must be a real numeric array, got dtype {a.dtype}")
    return a


def _check_light_matrix(lights, n_obs: int) -> np.ndarray:
    """(K, 3) finite light directions with K = ``n_obs``, else ValueError; returned as an array."""
    lights = _as_real_array(lights, "lights")
    if lights.ndim != 2 or lights.shape[1] != 3:
        raise ValueError(f"lights must be (K, 3), got {_shape_str(lights)}")
    if lights.shape[0] != n_obs:
        raise ValueError(
            f"lights must be (K, 3) with K = images.shape[0] = {n_obs}, got {_shape_str(lights)}"
        )
    if not np.all(np.isfinite(lights)):
        raise ValueError("lights must be finite")
    return lights


def _check_image_stack(images, contiguous: bool = True) -> np.ndarray:
    """(K, H, W) real images with K >= 3, as float32 (C-contiguous unless ``contiguous=False``,
    which converts without copying a float32 view)."""
    images = _as_real_array(images, "images")
    if images.ndim != 3 or images.shape[0] < 3:
        raise ValueError(f"images must be (K, H, W) with K >= 3, got {_shape_str(images)}")
    if contiguous:
        return np.ascontiguousarray(images, dtype=np.float32)
    return images.astype(np.float32, copy=False)


def _check_pixel_mask(mask, height: int, width: int, name: str) -> np.ndarray:
    """(H, W) pixel mask as a C-contiguous bool array; ValueError naming ``name`` otherwise."""
    mask = np.asarray(mask)
    if mask.shape != (height, width):
        raise ValueError(f"{name} must be (H, W) = ({height}, {width}), got {_shape_str(mask)}")
    return np.ascontiguousarray(mask, dtype=bool)


def _check_saturation(saturation) -> "float | None":
    """A saturation level as a float exactly representable in float32, or None (no test);
    ValueError unless finite."""
    if saturation is None:
        return None
    value = float(saturation)
    if not np.isfinite(value):
        raise ValueError(f"saturation must be finite or None, got {value}")
    return float(np.float32(value))


def _check_drop_rule(shadow_fraction, saturation):
    """The photometric drop rule's options: (shadow_fraction, saturation) as floats exactly
    representable in float32 (saturation may be None), else ValueError."""
    shadow_fraction = float(shadow_fraction)
    if not 0.0 <= shadow_fraction <= 1.0:
        raise ValueError(f"shadow_fraction must be in [0, 1], got {shadow_fraction}")
    return float(np.float32(shadow_fraction)), _check_saturation(saturation)


def _check_integer(value, name: str, minimum: int) -> int:
    """``value`` as an int, ValueError naming ``name`` unless it is a scalar integer (not a
    bool) >= ``minimum``."""
    if (
        isinstance(value, bool)
        or np.ndim(value) != 0
        or int(value) != value
        or int(value) < minimum
    ):
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")
    return int(value)


def _check_output(out, result_type, shape, layout) -> None:
    """A caller's preallocated result for a launch object's ``run(out=...)``: an instance of
    ``result_type`` whose arrays ``layout`` = [(field, trailing shape, dtype)] are C-contiguous
    with shape ``shape + trailing`` and that dtype; ValueError naming the field otherwise."""
    if not isinstance(out, result_type):
        raise ValueError(
            f"out must be a {result_type.__name__} (from new_output()), got {type(out).__name__}"
        )
    for name, tail, dtype in layout:
        a = getattr(out, name)
        if (
            not isinstance(a, np.ndarray)
            or a.shape != tuple(shape) + tail
            or a.dtype != dtype
            or not a.flags.c_contiguous
        ):
            raise ValueError(
                f"out.{name} must be a C-contiguous {np.dtype(dtype).name} array "
                f"of shape {tuple(shape) + tail}"
            )
