"""The Taichi kernel of the Lambertian solve: the per-pixel math and its two drivers.

Private to :mod:`kernels.lambertian`: :mod:`kernels.lambertian.solve` launches it.  Inputs as
laid out by ``solve._prepare`` (float32 (K, H, W) stack, float32 (K, 3) lights, uint8 mask);
outputs written into preallocated arrays.
"""

# No ``from __future__ import annotations``: Taichi reads the kernels' annotations as objects.
import taichi as ti

from kernels._tifuncs import finite_or_zero, sym3_cofactors

# Two drivers (_solve) share the per-pixel math below.  GPU backends run one thread per pixel
# (lanes = 1).  On CPU backends a thread per pixel is scalar code behind an indirect call, so a
# thread takes a run of _LANES adjacent pixels of one row and every pass over the
# observations ends in a dynamic loop over those pixels, which LLVM vectorizes with contiguous
# loads (a loop over k innermost would be vectorized across k, with gathers).

_LANES = 32
"""Pixels per thread on CPU backends (a few SIMD vectors of float32)."""


@ti.func
def _observation(images: ti.template(), k, i, j):
    """I_k at pixel (i, j), or 0 (never usable) when not finite."""
    return finite_or_zero(images[k, i, j])


@ti.func
def _usable(v, thr, has_saturation, saturation):
    """1.0 when observation v is used: lit (v > 0 and v >= thr) and not saturated, else 0.0."""
    unsaturated = (has_saturation == 0) | (v < saturation)
    return ti.select((v > 0.0) & (v >= thr) & unsaturated, 1.0, 0.0)


@ti.func
def _inverse_det(m00, m01, m02, m11, m12, m22, count, inside, min_observations, min_rel_det):
    """1 / det(M) where the pixel can be solved, else 0 (the validity flag).

    Solvable: inside the mask, enough observations, and 27 det(M) / trace(M)^3 > min_rel_det,
    tested without a division so that no inf or NaN appears in any lane.
    """
    det = sym3_cofactors(m00, m01, m02, m11, m12, m22)[6]
    trace = m00 + m11 + m22
    ok = (
        (inside != 0)
        & (count >= min_observations)
        & (27.0 * det > min_rel_det * (trace * trace * trace))
    )
    return ti.select(ok, 1.0 / ti.select(ok, det, 1.0), 0.0)


@ti.func
def _solve3(m00, m01, m02, m11, m12, m22, x0, x1, x2, inv_det):
    """M^-1 x for the symmetric M, by cofactors (adj(M) x / det(M))."""
    c = sym3_cofactors(m00, m01, m02, m11, m12, m22)
    return ti.Vector(
        [
            (c[0] * x0 + c[1] * x1 + c[2] * x2) * inv_det,
            (c[1] * x0 + c[3] * x1 + c[4] * x2) * inv_det,
            (c[2] * x0 + c[4] * x1 + c[5] * x2) * inv_det,
        ]
    )


@ti.func
def _refined_rss(rss, d, e0, e1, e2, count):
    """Sum of squared residuals after the refinement step d, from the one before it."""
    # |r - A d|^2 = |r|^2 - d.(A^T r), because M d = A^T r.  Three observations fit exactly;
    # say so rather than return the rounding left by the subtraction.
    return ti.select(count > 3.0, ti.max(rss - (d[0] * e0 + d[1] * e1 + d[2] * e2), 0.0), 0.0)


@ti.func
def _finish(b, rss, count, inv_det):
    """Eq. 3: albedo Q = |b| and normal n = b / Q; zeros where invalid.

    Returns (n_x, n_y, n_z, Q, residual RMS, valid as 0.0 / 1.0).
    """
    q = b.norm()
    good = (inv_det != 0.0) & (q > 0.0)
    inv_q = 1.0 / ti.select(good, q, 1.0)
    rms = ti.sqrt(rss / ti.max(count, 1.0))
    return ti.Vector(
        [
            ti.select(good, b[0] * inv_q, 0.0),
            ti.select(good, b[1] * inv_q, 0.0),
            ti.select(good, b[2] * inv_q, 0.0),
            ti.select(good, q, 0.0),
            ti.select(good, rms, 0.0),
            ti.select(good, 1.0, 0.0),
        ]
    )


@ti.func
def _inside(mask: ti.template(), use_mask, i, j):
    inside = 1
    if use_mask != 0:
        inside = ti.select(mask[i, j] != 0, 1, 0)
    return inside


@ti.func
def _solve(
    images: ti.template(),
    lights: ti.template(),
    mask: ti.template(),
    use_mask,
    shadow_fraction,
    has_saturation,
    saturation,
    min_observations,
    min_rel_det,
    normals: ti.template(),
    albedo: ti.template(),
    n_used: ti.template(),
    valid: ti.template(),
    residual_rms: ti.template(),
    i,
    j0,
    n_lanes,
    lanes: ti.template(),
):
    """Pixels (i, j0) .. (i, j0 + n_lanes - 1), n_lanes <= ``lanes``.

    ``lanes`` 1 (GPU driver): one pixel, scalar code.  Else (CPU driver) the same passes with
    per-pixel state in small local arrays.
    """
    if ti.static(lanes == 1):
        j = j0
        n_obs = images.shape[0]
        brightest = 0.0
        for k in range(n_obs):
            brightest = ti.max(brightest, _observation(images, k, i, j))
        thr = shadow_fraction * brightest

        # Normal equations M = A^T A (6 entries) and g = A^T I over the used rows (Eq. 2).
        m00, m01, m02, m11, m12, m22 = 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
        g0, g1, g2, count = 0.0, 0.0, 0.0, 0.0
        for k in range(n_obs):
            lx, ly, lz = lights[k, 0], lights[k, 1], lights[k, 2]
            v = _observation(images, k, i, j)
            w = _usable(v, thr, has_saturation, saturation)
            m00 += w * (lx * lx)
            m01 += w * (lx * ly)
            m02 += w * (lx * lz)
            m11 += w * (ly * ly)
            m12 += w * (ly * lz)
            m22 += w * (lz * lz)
            g0 += w * v * lx
            g1 += w * v * ly
            g2 += w * v * lz
            count += w
        inside = _inside(mask, use_mask, i, j)
        inv_det = _inverse_det(
            m00, m01, m02, m11, m12, m22, count, inside, min_observations, min_rel_det
        )
        b = _solve3(m00, m01, m02, m11, m12, m22, g0, g1, g2, inv_det)

        # One step of iterative refinement, the residual taken against A itself: float32 normal
        # equations lose cond(A)^2 * eps, the refined solution only about cond(A) * eps.
        e0, e1, e2, rss = 0.0, 0.0, 0.0, 0.0
        for k in range(n_obs):
            lx, ly, lz = lights[k, 0], lights[k, 1], lights[k, 2]
            v = _observation(images, k, i, j)
            w = _usable(v, thr, has_saturation, saturation)
            r = w * (v - (b[0] * lx + b[1] * ly + b[2] * lz))
            e0 += r * lx
            e1 += r * ly
            e2 += r * lz
            rss += r * r
        d = _solve3(m00, m01, m02, m11, m12, m22, e0, e1, e2, inv_det)
        rss = _refined_rss(rss, d, e0, e1, e2, count)
        out = _finish(b + d, rss, count, inv_det)
        normals[i, j, 0] = out[0]
        normals[i, j, 1] = out[1]
        normals[i, j, 2] = out[2]
        albedo[i, j] = out[3]
        residual_rms[i, j] = out[4]
        valid[i, j] = ti.cast(out[5], ti.u8)
        n_used[i, j] = ti.select(inside != 0, ti.cast(count, ti.i32), 0)
    else:
        n_obs = images.shape[0]
        zero = ti.Vector([0.0] * lanes, dt=ti.f32)
        brightest = zero
        for k in range(n_obs):
            for t in range(n_lanes):
                brightest[t] = ti.max(brightest[t], _observation(images, k, i, j0 + t))

        m00, m01, m02, m11, m12, m22 = zero, zero, zero, zero, zero, zero
        g0, g1, g2, count = zero, zero, zero, zero
        for k in range(n_obs):
            lx, ly, lz = lights[k, 0], lights[k, 1], lights[k, 2]
            xx, xy, xz, yy, yz, zz = lx * lx, lx * ly, lx * lz, ly * ly, ly * lz, lz * lz
            for t in range(n_lanes):
                v = _observation(images, k, i, j0 + t)
                w = _usable(v, shadow_fraction * brightest[t], has_saturation, saturation)
                m00[t] += w * xx
                m01[t] += w * xy
                m02[t] += w * xz
                m11[t] += w * yy
                m12[t] += w * yz
                m22[t] += w * zz
                wv = w * v
                g0[t] += wv * lx
                g1[t] += wv * ly
                g2[t] += wv * lz
                count[t] += w

        # The mask test stays out of the loops below: a conditional load would keep LLVM from
        # vectorizing them.
        inside = ti.Vector([1] * lanes, dt=ti.i32)
        if use_mask != 0:
            for t in range(n_lanes):
                inside[t] = ti.select(mask[i, j0 + t] != 0, 1, 0)
        b0, b1, b2, inv_det = zero, zero, zero, zero
        for t in range(n_lanes):
            inv = _inverse_det(
                m00[t],
                m01[t],
                m02[t],
                m11[t],
                m12[t],
                m22[t],
                count[t],
                inside[t],
                min_observations,
                min_rel_det,
            )
            b = _solve3(m00[t], m01[t], m02[t], m11[t], m12[t], m22[t], g0[t], g1[t], g2[t], inv)
            b0[t], b1[t], b2[t], inv_det[t] = b[0], b[1], b[2], inv

        # Iterative refinement and residual, as for one pixel.
        e0, e1, e2, rss = zero, zero, zero, zero
        for k in range(n_obs):
            lx, ly, lz = lights[k, 0], lights[k, 1], lights[k, 2]
            for t in range(n_lanes):
                v = _observation(images, k, i, j0 + t)
                w = _usable(v, shadow_fraction * brightest[t], has_saturation, saturation)
                r = w * (v - (b0[t] * lx + b1[t] * ly + b2[t] * lz))
                e0[t] += r * lx
                e1[t] += r * ly
                e2[t] += r * lz
                rss[t] += r * r
        n_x, n_y, n_z, q, rms, good = zero, zero, zero, zero, zero, zero
        for t in range(n_lanes):
            d = _solve3(
                m00[t], m01[t], m02[t], m11[t], m12[t], m22[t], e0[t], e1[t], e2[t], inv_det[t]
            )
            rss_t = _refined_rss(rss[t], d, e0[t], e1[t], e2[t], count[t])
            out = _finish(ti.Vector([b0[t], b1[t], b2[t]]) + d, rss_t, count[t], inv_det[t])
            n_x[t], n_y[t], n_z[t], q[t], rms[t], good[t] = (
                out[0],
                out[1],
                out[2],
                out[3],
                out[4],
                out[5],
            )

        # One output array per loop: a loop storing to several arrays that may alias would need
        # more runtime overlap checks than LLVM allows, and stay scalar.
        for t in range(n_lanes):
            normals[i, j0 + t, 0] = n_x[t]
            normals[i, j0 + t, 1] = n_y[t]
            normals[i, j0 + t, 2] = n_z[t]
        for t in range(n_lanes):
            albedo[i, j0 + t] = q[t]
        for t in range(n_lanes):
            residual_rms[i, j0 + t] = rms[t]
        for t in range(n_lanes):
            valid[i, j0 + t] = ti.cast(good[t], ti.u8)
        for t in range(n_lanes):
            n_used[i, j0 + t] = ti.select(inside[t] != 0, ti.cast(count[t], ti.i32), 0)


@ti.kernel
def _lambertian_kernel(
    images: ti.types.ndarray(dtype=ti.f32, ndim=3),
    lights: ti.types.ndarray(dtype=ti.f32, ndim=2),
    mask: ti.types.ndarray(dtype=ti.u8, ndim=2),
    use_mask: ti.i32,
    shadow_fraction: ti.f32,
    has_saturation: ti.i32,
    saturation: ti.f32,
    min_observations: ti.i32,
    min_rel_det: ti.f32,
    normals: ti.types.ndarray(dtype=ti.f32, ndim=3),
    albedo: ti.types.ndarray(dtype=ti.f32, ndim=2),
    n_used: ti.types.ndarray(dtype=ti.i32, ndim=2),
    valid: ti.types.ndarray(dtype=ti.u8, ndim=2),
    residual_rms: ti.types.ndarray(dtype=ti.f32, ndim=2),
    lanes: ti.template(),
):
    """A thread per run of ``lanes`` pixels of a row (1: a thread per pixel)."""
    height = images.shape[1]
    width = images.shape[2]
    for i, t in ti.ndrange(height, (width + lanes - 1) // lanes):
        j0 = t * lanes
        _solve(
            images,
            lights,
            mask,
            use_mask,
            shadow_fraction,
            has_saturation,
            saturation,
            min_observations,
            min_rel_det,
            normals,
            albedo,
            n_used,
            valid,
            residual_rms,
            i,
            j0,
            ti.min(lanes, width - j0),
            lanes,
        )
