"""Argument-checking helpers shared by the kernel modules (plain numpy, no Taichi)."""

import numpy as np


def _shape_str(a: np.ndarray) -> str:
    """``a.shape`` as a tuple of plain ints, for error messages."""
    return str(tuple(int(n) for n in a.shape))


def _as_real_array(x, name: str) -> np.ndarray:
    """``np.asarray(x)``, raising ValueError unless its dtype is real numeric (not bool)."""
    a = np.asarray(x)
    if a.dtype == bool or not (np.issubdtype(a.dtype, np.floating)
                               or np.issubdtype(a.dtype, np.integer)):
        raise ValueError(f"{name} must be a real numeric array, got dtype {a.dtype}")
    return a


def _check_light_matrix(lights, n_obs: int) -> np.ndarray:
    """(K, 3) finite light directions with K = ``n_obs``, else ValueError; returned as an array."""
    lights = _as_real_array(lights, "lights")
    if lights.ndim != 2 or lights.shape[1] != 3:
        raise ValueError(f"lights must be (K, 3), got {_shape_str(lights)}")
    if lights.shape[0] != n_obs:
        raise ValueError(f"lights must be (K, 3) with K = images.shape[0] = {n_obs}, "
                         f"got {_shape_str(lights)}")
    if not np.all(np.isfinite(lights)):
        raise ValueError("lights must be finite")
    return lights
