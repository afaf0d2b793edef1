"""Helpers shared by the deconvolution kernels: the driver choice, the stack layout, the
filling of missing pixels.  Private to the package."""

import numpy as np

from kernels import runtime
from kernels._checks import _as_real_array, _shape_str

# Every kernel of the package takes ``lanes`` (a template): a thread handles ``lanes`` adjacent
# pixels of one row, and each pass over the taps ends in a loop over those pixels, which LLVM
# vectorizes with contiguous loads on CPU backends (_CPU_LANES); GPU backends take one pixel per
# thread (lanes = 1).

_CPU_LANES = 64
"""Pixels per thread on CPU backends."""


def _lanes(per_pixel: bool | None = None) -> int:
    """Pixels per thread: 1 on GPU backends (or ``per_pixel=True``), _CPU_LANES otherwise.
    Initializes Taichi."""
    info = runtime.ensure_initialized()
    if per_pixel is None:
        per_pixel = info.on_gpu
    return 1 if per_pixel else _CPU_LANES


def _as_stack(images, name: str = "images"):
    """(H, W) or (K, H, W) real → (float32 (K, H, W) C-contiguous copy, was 2-D)."""
    a = _as_real_array(images, name)
    if a.ndim not in (2, 3):
        raise ValueError(f"{name} must be (H, W) or (K, H, W), got {_shape_str(a)}")
    two_d = a.ndim == 2
    a = np.array(a[None] if two_d else a, dtype=np.float32, order="C", copy=True)
    if a.shape[1] < 1 or a.shape[2] < 1:
        raise ValueError(f"{name} must not be empty, got {_shape_str(images)}")
    return a, two_d


def _fill_missing(stack: np.ndarray) -> np.ndarray | None:
    """Replace non-finite pixels by their nearest finite pixel of the same image, in place;
    returns the missing mask (None when every pixel is finite)."""
    bad = ~np.isfinite(stack)
    if not bad.any():
        return None
    from scipy import ndimage

    for k in range(stack.shape[0]):
        if bad[k].all():
            stack[k] = 0.0
        elif bad[k].any():
            idx = ndimage.distance_transform_edt(
                bad[k], return_distances=False, return_indices=True
            )
            stack[k] = stack[k][idx[0], idx[1]]
    return bad
