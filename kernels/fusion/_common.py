"""Shared pieces of the fusion kernels: argument checks, backend lanes, a NaN test (private)."""

import numpy as np
import taichi as ti

from kernels._checks import _as_real_array, _shape_str

MEDIAN_MAX_SIZE = 9
"""Largest window of the structured-light median filter."""

METHODS = ("paper", "sor")
"""``paper``: the paper's Jacobi sweep (Eq. 9).  ``sor``: red-black nonlinear SOR on the same
energy (same fixed point, see :func:`~kernels.fusion.fuse_height`)."""

_LANES = 32
"""Pixels per thread on CPU backends: a run of a row computed into a local array first, then
stored by a separate loop, which LLVM vectorizes (a loop that loads and stores the ndarrays
directly stays scalar, ~5x slower)."""

_GPU_BACKENDS = ("cuda", "vulkan", "metal", "opengl", "gles", "amdgpu", "dx11", "dx12")


@ti.func
def _is_finite(v):
    # Bit test, not ``v != v``: Taichi compiles with fast math, which folds NaN tests away.
    return (ti.bit_cast(v, ti.i32) & 0x7F800000) != 0x7F800000


def _check_map(x, name: str, shape=None) -> np.ndarray:
    a = _as_real_array(x, name)
    if a.ndim != 2 or 0 in a.shape:
        raise ValueError(f"{name} must be a non-empty (H, W) map, got {_shape_str(a)}")
    if shape is not None and a.shape != tuple(shape):
        raise ValueError(f"{name} must be (H, W) = {tuple(shape)}, got {_shape_str(a)}")
    return np.ascontiguousarray(a, dtype=np.float32)


def _check_normals(normals) -> np.ndarray:
    n = _as_real_array(normals, "normals")
    if n.ndim != 3 or n.shape[2] != 3 or 0 in n.shape:
        raise ValueError(f"normals must be (H, W, 3), got {_shape_str(n)}")
    return np.ascontiguousarray(n, dtype=np.float32)


def _check_pitch(pitch_mm) -> float:
    try:
        chi = float(pitch_mm)
    except (TypeError, ValueError):
        raise ValueError(f"pitch_mm must be a positive number, got {pitch_mm!r}") from None
    if not (np.isfinite(chi) and chi > 0):
        raise ValueError(f"pitch_mm must be positive and finite, got {pitch_mm!r}")
    return chi


def _check_valid(valid, shape) -> np.ndarray | None:
    if valid is None:
        return None
    v = np.asarray(valid)
    if v.shape != tuple(shape):
        raise ValueError(f"valid must be (H, W) = {tuple(shape)}, got {_shape_str(v)}")
    return np.ascontiguousarray(v, dtype=bool)


def _check_int(x, name: str, low: int) -> int:
    if isinstance(x, bool) or not isinstance(x, (int, np.integer)):
        raise ValueError(f"{name} must be an integer, got {x!r}")
    if x < low:
        raise ValueError(f"{name} must be >= {low}, got {x}")
    return int(x)


def _check_omega(omega) -> float:
    omega = float(omega)
    if not 0.0 < omega < 2.0:
        raise ValueError(f"omega must be in (0, 2), got {omega}")
    return omega


def _check_method(method) -> str:
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; expected one of {', '.join(METHODS)}")
    return method


def _check_median_size(size) -> int:
    size = _check_int(size, "median_size", 1)
    if size % 2 == 0 or size > MEDIAN_MAX_SIZE:
        raise ValueError(f"median_size must be odd and <= {MEDIAN_MAX_SIZE}, got {size}")
    return size
