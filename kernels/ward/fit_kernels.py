"""The BRDF fit's reductions (Taichi): psi, J^T J and J^T r over the fitted pixels.

Private; :class:`kernels.ward.fit.WardFitProblem` launches them (one kernel,
``_reduce_kernel``).  The numpy twin of the fixed-normal reduction is
:class:`kernels.ward.reference.WardFitProblemReference`.
"""

# No ``from __future__ import annotations``: Taichi reads the kernels' annotations as objects.
import taichi as ti

from kernels._tifuncs import sym3_cofactors
from kernels.brdf import MIN_COS
from kernels.parallel import spread_item
from kernels.ward.constants import _ACC_SIZE
from kernels.ward.model import _slope_model, _ward_value

# Both (_fit_run, _schur_run) reduce over the fit pixels, stored compactly: obs (K, P)
# (0 = unusable), normals (3, P), P padded to a multiple of the pixel run with pixels that have
# no usable observation.  They return psi, J^T J (upper triangle) and J^T r for theta =
# (rho_L, rho_s, log beta), r = I - I_model, J = d I_model / d theta, plus counts, in ``acc``
# (float64):
#   [psi, A00, A01, A02, A11, A12, A22, g0, g1, g2, n_observations, sum of a, n_pixels].
# Per pixel the K terms are summed in float32, then added to float64 per-thread sums, then
# atomically to ``acc``: 1e7 terms lose no more than the float32 rounding of 12-term sums.


@ti.func
def _block_runs(it, chunks, runs_per_thread, n_runs):
    """Iteration ``it``'s work item, a block of ``runs_per_thread`` runs
    (:func:`kernels.parallel.spread_item`): (whether it is one, its first run, its end)."""
    b = spread_item(it, chunks)
    n_blocks = (n_runs + runs_per_thread - 1) // runs_per_thread
    return b < n_blocks, b * runs_per_thread, ti.min(n_runs, (b + 1) * runs_per_thread)


@ti.func
def _fixed_normal_obs(obs: ti.template(), normals: ti.template(), k, u, ib2, lx, ly, lz):
    """Observation k of fit pixel u (0: unusable), its weight (1 or 0) and the model's pieces
    (:func:`kernels.ward.model._ward_value`) at the pixel's normal."""
    o = obs[k, u]
    v = _ward_value(normals[0, u], normals[1, u], normals[2, u], ib2, lx, ly, lz)
    return o, ti.select(o > 0.0, 1.0, 0.0), v


@ti.func
def _add_pixel(tot, psi, a, g, n, diffuse):
    """``tot`` plus one pixel's terms in ``acc``'s layout: psi, A's upper triangle ``a`` (6), g
    (3), the count n of usable observations, and the pixel's a and 1 where n > 0."""
    used = n > 0.0
    return tot + ti.Vector(
        [
            psi,
            a[0],
            a[1],
            a[2],
            a[3],
            a[4],
            a[5],
            g[0],
            g[1],
            g[2],
            n,
            ti.select(used, diffuse, 0.0),
            ti.select(used, 1.0, 0.0),
        ],
        dt=ti.f64,
    )


@ti.func
def _fit_run(
    tot,
    obs: ti.template(),
    normals: ti.template(),
    lights: ti.template(),
    rho_L,
    rho_s,
    ib2,
    u0,
    per_pixel_diffuse: ti.template(),
    lanes: ti.template(),
):
    """``tot`` plus the terms of the run of ``lanes`` fit pixels from ``u0``, normals fixed.

    In per_pixel mode each pixel's diffuse coefficient a takes its closed-form value for theta
    (clamped >= 0) and the Jacobian is the projected one (variable projection: J_theta minus
    its projection on D), d/d rho_L = 0.
    """
    n_obs = obs.shape[0]
    zero = ti.Vector([0.0] * lanes, dt=ti.f32)
    la = ti.Vector([rho_L] * lanes, dt=ti.f32)
    cs = zero
    cu = zero
    if ti.static(per_pixel_diffuse):
        sdd, sdi, sds, sdu = zero, zero, zero, zero
        for k in range(n_obs):
            lx, ly, lz = lights[k, 0], lights[k, 1], lights[k, 2]
            for t in range(lanes):
                o, w, v = _fixed_normal_obs(obs, normals, k, u0 + t, ib2, lx, ly, lz)
                wd = w * v[0]
                sdd[t] += wd * v[0]
                sdi[t] += wd * o
                sds[t] += wd * v[1]
                sdu[t] += wd * (v[1] * (2.0 * v[2] * ib2 - 2.0))
        for t in range(lanes):
            ok = sdd[t] > 0.0
            isdd = 1.0 / ti.select(ok, sdd[t], 1.0)
            a_free = (sdi[t] - rho_s * sds[t]) * isdd
            interior = ok & (a_free > 0.0)
            la[t] = ti.select(interior, a_free, 0.0)
            cs[t] = ti.select(interior, sds[t] * isdd, 0.0)
            cu[t] = ti.select(interior, sdu[t] * isdd, 0.0)
    s_psi, s00, s01, s02, s11, s12, s22 = zero, zero, zero, zero, zero, zero, zero
    s_g0, s_g1, s_g2, s_n = zero, zero, zero, zero
    for k in range(n_obs):
        lx, ly, lz = lights[k, 0], lights[k, 1], lights[k, 2]
        for t in range(lanes):
            o, w, v = _fixed_normal_obs(obs, normals, k, u0 + t, ib2, lx, ly, lz)
            su = v[1] * (2.0 * v[2] * ib2 - 2.0)
            r = w * (o - la[t] * v[0] - rho_s * v[1])
            j0 = 0.0
            if ti.static(not per_pixel_diffuse):
                j0 = w * v[0]
            j1 = w * (v[1] - cs[t] * v[0])
            j2 = w * rho_s * (su - cu[t] * v[0])
            s_psi[t] += r * r
            s00[t] += j0 * j0
            s01[t] += j0 * j1
            s02[t] += j0 * j2
            s11[t] += j1 * j1
            s12[t] += j1 * j2
            s22[t] += j2 * j2
            s_g0[t] += j0 * r
            s_g1[t] += j1 * r
            s_g2[t] += j2 * r
            s_n[t] += w
    for t in range(lanes):
        a = ti.Vector([s00[t], s01[t], s02[t], s11[t], s12[t], s22[t]])
        g = ti.Vector([s_g0[t], s_g1[t], s_g2[t]])
        tot = _add_pixel(tot, s_psi[t], a, g, s_n[t], la[t])
    return tot


@ti.func
def _sym3_inverse(m00, m01, m02, m11, m12, m22):
    """Inverse of a symmetric positive definite 3x3 matrix as a ti.Matrix (by cofactors)."""
    c = sym3_cofactors(m00, m01, m02, m11, m12, m22)
    det = c[6]
    inv = ti.select(det > 0.0, 1.0 / ti.select(det > 0.0, det, 1.0), 0.0)
    return ti.Matrix([[c[0], c[1], c[2]], [c[1], c[3], c[4]], [c[2], c[4], c[5]]]) * inv


@ti.func
def _schur_run(
    tot,
    obs: ti.template(),
    normals: ti.template(),
    diffuse: ti.template(),
    lights: ti.template(),
    rho_L,
    rho_s,
    ib2,
    u0,
    per_pixel_diffuse: ti.template(),
    lanes: ti.template(),
):
    """``tot`` plus the run's terms (as _fit_run) of the reduced (Schur complement) normal
    equations of theta with each pixel's x = (p, q) (and a, per_pixel) eliminated to first
    order, at the given normals (and a = ``diffuse``), which should minimize the pixel's psi
    for theta (the normal search's output):

        A = J_t^T J_t - J_t^T J_x (J_x^T J_x)^-1 J_x^T J_t,
        g = J_t^T r - J_t^T J_x (J_x^T J_x)^-1 J_x^T r.

    This is Gauss-Newton on the profile psi*(theta) = sum_p min_x psi_p(x; theta) (variable
    projection).  In global mode a is rho_L (the x block's third row is the identity).
    """
    n_obs = obs.shape[0]
    zero = ti.Vector([0.0] * lanes, dt=ti.f32)
    cp, cq, ca = zero, zero, zero
    for t in range(lanes):
        nz = ti.max(normals[2, u0 + t], MIN_COS)
        cp[t] = -normals[0, u0 + t] / nz
        cq[t] = -normals[1, u0 + t] / nz
        ca[t] = rho_L
        if ti.static(per_pixel_diffuse):
            ca[t] = diffuse[u0 + t]
    # x = (p, q, a), theta = (rho_L, rho_s, log beta): the blocks of [J_x J_t]^T [J_x J_t].
    x00, x01, x02, x11, x12, x22 = zero, zero, zero, zero, zero, zero
    c00, c01, c02, c10, c11, c12 = zero, zero, zero, zero, zero, zero
    c20, c21, c22 = zero, zero, zero
    t00, t01, t02, t11, t12, t22 = zero, zero, zero, zero, zero, zero
    bx0, bx1, bx2, bt0, bt1, bt2 = zero, zero, zero, zero, zero, zero
    s_psi, s_n = zero, zero
    for k in range(n_obs):
        lx, ly, lz = lights[k, 0], lights[k, 1], lights[k, 2]
        for t in range(lanes):
            o = obs[k, u0 + t]
            w = ti.select(o > 0.0, 1.0, 0.0)
            m = _slope_model(cp[t], cq[t], ca[t], rho_s, ib2, lx, ly, lz)
            r = w * (o - m[0])
            jp = w * m[1]
            jq = w * m[2]
            ja = 0.0
            jl = w * m[3]
            if ti.static(per_pixel_diffuse):
                ja = w * m[3]
                jl = 0.0
            js = w * m[4]
            ju = w * rho_s * m[4] * (2.0 * m[5] * ib2 - 2.0)
            x00[t] += jp * jp
            x01[t] += jp * jq
            x02[t] += jp * ja
            x11[t] += jq * jq
            x12[t] += jq * ja
            x22[t] += ja * ja
            c00[t] += jp * jl
            c01[t] += jp * js
            c02[t] += jp * ju
            c10[t] += jq * jl
            c11[t] += jq * js
            c12[t] += jq * ju
            c20[t] += ja * jl
            c21[t] += ja * js
            c22[t] += ja * ju
            t00[t] += jl * jl
            t01[t] += jl * js
            t02[t] += jl * ju
            t11[t] += js * js
            t12[t] += js * ju
            t22[t] += ju * ju
            bx0[t] += jp * r
            bx1[t] += jq * r
            bx2[t] += ja * r
            bt0[t] += jl * r
            bt1[t] += js * r
            bt2[t] += ju * r
            s_psi[t] += r * r
            s_n[t] += w
    for t in range(lanes):
        a22 = x22[t]
        if ti.static(not per_pixel_diffuse):
            a22 = 1.0
        reg = 1e-6 * (x00[t] + x11[t] + a22) + 1e-20
        xinv = _sym3_inverse(x00[t] + reg, x01[t], x02[t], x11[t] + reg, x12[t], a22 + reg)
        cross = ti.Matrix(
            [
                [c00[t], c01[t], c02[t]],
                [c10[t], c11[t], c12[t]],
                [c20[t], c21[t], c22[t]],
            ]
        )
        att = ti.Matrix(
            [
                [t00[t], t01[t], t02[t]],
                [t01[t], t11[t], t12[t]],
                [t02[t], t12[t], t22[t]],
            ]
        )
        red = att - cross.transpose() @ (xinv @ cross)
        gred = ti.Vector([bt0[t], bt1[t], bt2[t]]) - cross.transpose() @ (
            xinv @ ti.Vector([bx0[t], bx1[t], bx2[t]])
        )
        a = ti.Vector([red[0, 0], red[0, 1], red[0, 2], red[1, 1], red[1, 2], red[2, 2]])
        tot = _add_pixel(tot, s_psi[t], a, gred, s_n[t], ca[t])
    return tot


@ti.kernel
def _reduce_kernel(
    obs: ti.types.ndarray(dtype=ti.f32, ndim=2),
    normals: ti.types.ndarray(dtype=ti.f32, ndim=2),
    diffuse: ti.types.ndarray(dtype=ti.f32, ndim=1),
    lights: ti.types.ndarray(dtype=ti.f32, ndim=2),
    rho_L: ti.f32,
    rho_s: ti.f32,
    ib2: ti.f32,
    runs_per_thread: ti.i32,
    iterations: ti.i32,
    chunks: ti.i32,
    acc: ti.types.ndarray(dtype=ti.f64, ndim=1),
    per_pixel_diffuse: ti.template(),
    schur: ti.template(),
    lanes: ti.template(),
):
    """The fit's reduction into ``acc``: normals fixed (_fit_run; ``diffuse`` unread) or, with
    ``schur``, the reduced normal equations at the profiled normals and ``diffuse`` (_schur_run).

    A work item is a block of ``runs_per_thread`` runs of ``lanes`` pixels, spread over the
    threads by ``iterations`` and ``chunks`` (:func:`kernels.parallel.spread_plan` of the block
    count); loops over a run's pixels are innermost, so that LLVM vectorizes them.
    """
    n_runs = obs.shape[1] // lanes
    for it in range(iterations):
        is_block, lo, hi = _block_runs(it, chunks, runs_per_thread, n_runs)
        if is_block:
            tot = ti.Vector([0.0] * _ACC_SIZE, dt=ti.f64)
            for run in range(lo, hi):
                u0 = run * lanes
                if ti.static(schur):
                    tot = _schur_run(
                        tot,
                        obs,
                        normals,
                        diffuse,
                        lights,
                        rho_L,
                        rho_s,
                        ib2,
                        u0,
                        per_pixel_diffuse,
                        lanes,
                    )
                else:
                    tot = _fit_run(
                        tot, obs, normals, lights, rho_L, rho_s, ib2, u0, per_pixel_diffuse, lanes
                    )
            for e in ti.static(range(_ACC_SIZE)):
                acc[e] += tot[e]
