"""Helpers shared by the structured-light kernels: a NaN store on the bits, a vectorizable
atan2, phase wrapping, the driver choice and the kernels' constants.  Private to the package.

The finite-value bit test is :func:`kernels._tifuncs.is_finite` and the saturation check
:func:`kernels._checks._check_saturation`, the ones every kernel module shares.
"""

# No ``from __future__ import annotations``: Taichi reads the kernels' annotations as objects.
import math

import numpy as np
import taichi as ti

from kernels import runtime

TWO_PI = 2.0 * math.pi
PI32 = float(np.float32(math.pi))
QNAN_BITS = 0x7FC00000

RUN = 64
"""Pixels of one row per thread of the reductions (a straight run that LLVM vectorizes)."""
LANES = 32
"""Pixels of one row per thread of the per-pixel kernels on CPU backends (per-pixel results
and state in local arrays, so that the loops over the run vectorize)."""


def per_pixel_driver(per_pixel: bool | None) -> bool:
    """The driver to launch: a thread per pixel on GPU backends, runs of pixels on CPU ones
    (``per_pixel`` forces one).  Initializes Taichi."""
    info = runtime.ensure_initialized()
    if per_pixel is None:
        return info.on_gpu
    return bool(per_pixel)


@ti.func
def nan_where(bad, v):
    """v, or a quiet NaN where bad (chosen on the bits, out of fast math's reach)."""
    return ti.bit_cast(ti.select(bad, QNAN_BITS, ti.bit_cast(v, ti.i32)), ti.f32)


@ti.func
def atan2(y, x):
    """atan2(y, x) in (-pi, pi], branch free so that LLVM vectorizes it (max error 4e-7 rad).

    Octant reduction to a = min/max in [0, 1] and an odd minimax polynomial for atan(a) there
    (the library's atan2f is a scalar call that keeps the pixel loop from vectorizing).
    atan2(+-0, x < 0) = pi, atan2(0, 0) = 0.
    """
    ax = ti.abs(x)
    ay = ti.abs(y)
    hi = ti.max(ax, ay)
    a = ti.min(ax, ay) / ti.select(hi > 0.0, hi, 1.0)
    s = a * a
    r = (
        (
            (
                (
                    (((-0.0040540580 * s + 0.0218612288) * s - 0.0559098861) * s + 0.0964200441) * s
                    - 0.1390853351
                )
                * s
                + 0.1994653599
            )
            * s
            - 0.3332985605
        )
        * s
        + 0.9999993329
    ) * a
    r = ti.select(ay > ax, 1.5707963267948966 - r, r)
    r = ti.select(x < 0.0, 3.141592653589793 - r, r)
    return ti.select(y < 0.0, -r, r)


@ti.func
def wrap(x):
    """x - 2 pi ceil((x - pi) / 2 pi): wrapped to (-pi, pi]."""
    return x - TWO_PI * ti.ceil((x - math.pi) * (1.0 / TWO_PI))


def wrap_np(x: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """x - 2 pi ceil((x - pi) / 2 pi): wrapped to (-pi, pi], float32; ``out`` (float32, x's
    shape; may be x itself) receives it, in place, with one temporary."""
    x = np.asarray(x, dtype=np.float32)
    two_pi = np.float32(TWO_PI)
    if out is None:
        out = np.empty(x.shape, np.float32)
    t = np.subtract(x, np.float32(math.pi))
    np.divide(t, two_pi, out=t)
    np.ceil(t, out=t)
    np.multiply(t, two_pi, out=t)
    return np.subtract(x, t, out=out)
