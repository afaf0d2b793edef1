"""Tiny Taichi functions shared by the kernel modules (``ti.func``: inlined into the kernels).

Private to :mod:`kernels`: the kernel modules import them, nothing else does.

Taichi compiles with fast math, under which LLVM may fold ``v != v`` (the usual NaN test) to
False; the finite tests here look at the exponent bits instead, which no optimization removes.
"""

import taichi as ti

EXP_MASK = 0x7F800000
"""Exponent bits of an IEEE float32: all set for inf and NaN."""


@ti.func
def is_finite(v):
    """True where the float32 ``v`` is finite (neither inf nor NaN), by its exponent bits."""
    return (ti.bit_cast(v, ti.i32) & EXP_MASK) != EXP_MASK


@ti.func
def finite_or_zero(v):
    """``v`` where finite, else 0.0."""
    return ti.select(is_finite(v), v, 0.0)


@ti.func
def lane_span(t, lanes, width, pad=0):
    """Run t of a row of ``width`` pixels in runs of ``lanes``: (first column, pixel count),
    columns offset by ``pad`` (a padded array's halo)."""
    j0 = t * lanes + pad
    return j0, ti.min(lanes, width + pad - j0)


@ti.func
def store_run(out: ti.template(), i, j0, n, vals):
    """out[i, j0 + u] = vals[u] for u < n: a run of a row written from its lane array, in a
    loop of its own (which LLVM vectorizes; a store beside the math would keep it scalar)."""
    for u in range(n):
        out[i, j0 + u] = vals[u]


@ti.func
def exp_nonpositive(x):
    """exp(x) for x <= 0 (about 1 ulp), in plain arithmetic so that LLVM vectorizes the loops
    around it (a libm call would keep them scalar).

    Cephes expf: x = n ln2 + r, |r| <= ln2 / 2, a degree-7 polynomial for e^r, and 2^n put into
    the exponent bits.  Returns 0 for x <= -87.
    """
    xc = ti.max(x, -87.0)
    n = ti.floor(xc * 1.4426950408889634 + 0.5)
    r = xc - n * 0.693359375 + n * 2.12194440e-4
    z = r * r
    y = (
        (
            (
                (
                    ((1.9875691500e-4 * r + 1.3981999507e-3) * r + 8.3334519073e-3) * r
                    + 4.1665795894e-2
                )
                * r
                + 1.6666665459e-1
            )
            * r
            + 5.0000001201e-1
        )
        * z
        + r
        + 1.0
    )
    scale = ti.bit_cast((ti.cast(n, ti.i32) + 127) << 23, ti.f32)
    return ti.select(x > -87.0, y * scale, 0.0)


@ti.func
def sym3_cofactors(m00, m01, m02, m11, m12, m22):
    """Cofactors and determinant of the symmetric 3x3 matrix M (upper triangle given).

    Returns ``(c00, c01, c02, c11, c12, c22, det)`` as a ti.Vector: adj(M) is symmetric with
    these entries, so M^-1 x = adj(M) x / det(M) (the 3x3 solves of the Lambertian and Ward
    kernels, by cofactors).
    """
    c00 = m11 * m22 - m12 * m12
    c01 = m02 * m12 - m01 * m22
    c02 = m01 * m12 - m02 * m11
    c11 = m00 * m22 - m02 * m02
    c12 = m01 * m02 - m00 * m12
    c22 = m00 * m11 - m01 * m01
    det = m00 * c00 + m01 * c01 + m02 * c02
    return ti.Vector([c00, c01, c02, c11, c12, c22, det])
