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
