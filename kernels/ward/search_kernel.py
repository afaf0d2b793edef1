"""The Ward normal search kernel (Taichi): grid, start candidate and LM per pixel.

Private; :mod:`kernels.ward.search` prepares its inputs and launches it.  The numpy twin is
``_reference_search`` in :mod:`kernels.ward.reference`.
"""

# No ``from __future__ import annotations``: Taichi reads the kernels' annotations as objects.
import taichi as ti

from kernels._tifuncs import finite_or_zero, sym3_cofactors
from kernels.brdf import MIN_COS
from kernels.parallel import spread_item
from kernels.ward.constants import _BIG, _K_BLOCK, _LM_DOWN, _LM_EPS, _LM_LAMBDA0, _LM_UP
from kernels.ward.model import _slope_model, _ward_value

# A thread takes a run of `lanes` adjacent pixels of a row (32 on CPU backends, 1 on GPU
# backends).  Every loop over a run's pixels is innermost with the constant trip count `lanes`
# (obs is padded to a multiple of it), so that LLVM vectorizes it across pixels; the model's
# exp is a polynomial for the same reason.  Per pixel:
#   1. grid: psi of every grid direction from a precomputed (G, K) table of the model (in
#      per_pixel mode the tables D and rho_s S, the diffuse coefficient in closed form), the
#      observations taken _K_BLOCK at a time; n_grid = 0 skips it (the fit's profile);
#   2. the start normal (init_normals) as one more candidate;
#   3. LM in slope coordinates (p, q) (and the diffuse coefficient a in per_pixel mode) from the
#      best candidate, n_steps steps, a step kept only when it lowers psi.


@ti.func
def _closed_form(sdd, sde, see):
    """Best a >= 0 for sum w (e - a D)^2 from sdd = sum w D^2, sde = sum w D e, see = sum w e^2.

    Returns (a, psi(a)).
    """
    ok = (sdd > 0.0) & (sde > 0.0)
    a = ti.select(ok, sde / ti.select(ok, sdd, 1.0), 0.0)
    return ti.Vector([a, ti.max(see - a * (2.0 * sde - a * sdd), 0.0)])


@ti.func
def _candidate(acc0, acc1, acc2, rho_L, per_pixel_diffuse: ti.template()):
    """(psi, a) of a candidate normal from its sums: global mode psi = acc0 at a = rho_L; per
    pixel the closed form (_closed_form) of acc0, acc1, acc2 = sum w D^2, sum w D e, sum w e^2.
    """
    val = acc0
    a = rho_L
    if ti.static(per_pixel_diffuse):
        cf = _closed_form(acc0, acc1, acc2)
        a = cf[0]
        val = cf[1]
    return val, a


@ti.func
def _lm_step(app, apq, aqq, apa, aqa, aaa, bp, bq, ba, lam):
    """Damped step (A + lam diag(A) + eps) d = b for the symmetric 3x3 A, by cofactors."""
    m00 = app * (1.0 + lam) + _LM_EPS
    m11 = aqq * (1.0 + lam) + _LM_EPS
    m22 = aaa * (1.0 + lam) + _LM_EPS
    c = sym3_cofactors(m00, apq, apa, m11, aqa, m22)
    det = c[6]
    inv = ti.select(det > 0.0, 1.0 / ti.select(det > 0.0, det, 1.0), 0.0)
    return ti.Vector(
        [
            (c[0] * bp + c[1] * bq + c[2] * ba) * inv,
            (c[1] * bp + c[3] * bq + c[4] * ba) * inv,
            (c[2] * bp + c[4] * bq + c[5] * ba) * inv,
        ]
    )


@ti.func
def _search_lanes(
    obs: ti.template(),
    valid: ti.template(),
    start: ti.template(),
    lights: ti.template(),
    grid_pq: ti.template(),
    tab_a: ti.template(),
    tab_b: ti.template(),
    n_grid,
    rho_L,
    rho_s,
    ib2,
    n_steps,
    max_slope,
    normals: ti.template(),
    albedo: ti.template(),
    psi: ti.template(),
    i,
    j0,
    n_lanes,
    per_pixel_diffuse: ti.template(),
    lanes: ti.template(),
):
    n_obs = obs.shape[0]
    zero = ti.Vector([0.0] * lanes, dt=ti.f32)

    # 1. Grid.
    best = ti.Vector([_BIG] * lanes, dt=ti.f32)
    best_g = ti.Vector([0] * lanes, dt=ti.i32)
    best_a = zero
    acc0 = zero
    acc1 = zero
    acc2 = zero
    # Global mode scores two grid directions per pass (g and g2 = g + 1, into acc0 and acc1):
    # each observation loaded once for both.
    g_step = 1 if ti.static(per_pixel_diffuse) else 2
    for gb in range((n_grid + g_step - 1) // g_step):
        g = gb * g_step
        g2 = ti.min(g + 1, n_grid - 1)
        for t in range(lanes):
            acc0[t] = 0.0
            acc1[t] = 0.0
            acc2[t] = 0.0
        # Observations in blocks of _K_BLOCK (obs and the tables are padded with unusable
        # observations to a multiple of it): fewer passes over the lane accumulators.
        for kb in range(n_obs // _K_BLOCK):
            k0 = kb * _K_BLOCK
            if ti.static(per_pixel_diffuse):
                for t in range(lanes):
                    sdd, sde, see = 0.0, 0.0, 0.0
                    for u in ti.static(range(_K_BLOCK)):
                        dg = tab_a[g, k0 + u]
                        o = obs[k0 + u, i, j0 + t]
                        w = ti.select(o > 0.0, 1.0, 0.0)
                        e = o - w * tab_b[g, k0 + u]
                        sdd += w * (dg * dg)
                        sde += e * dg
                        see += e * e
                    acc0[t] += sdd
                    acc1[t] += sde
                    acc2[t] += see
            else:
                for t in range(lanes):
                    ssq = 0.0
                    ssq2 = 0.0
                    for u in ti.static(range(_K_BLOCK)):
                        o = obs[k0 + u, i, j0 + t]
                        lit = o > 0.0
                        r = o - ti.select(lit, tab_a[g, k0 + u], 0.0)
                        r2 = o - ti.select(lit, tab_a[g2, k0 + u], 0.0)
                        ssq += r * r
                        ssq2 += r2 * r2
                    acc0[t] += ssq
                    acc1[t] += ssq2
        for t in range(lanes):
            val, a = _candidate(acc0[t], acc1[t], acc2[t], rho_L, per_pixel_diffuse)
            better = val < best[t]
            best[t] = ti.select(better, val, best[t])
            best_g[t] = ti.select(better, g, best_g[t])
            best_a[t] = ti.select(better, a, best_a[t])
            if ti.static(not per_pixel_diffuse):
                better2 = acc1[t] < best[t]
                best[t] = ti.select(better2, acc1[t], best[t])
                best_g[t] = ti.select(better2, g2, best_g[t])

    # 2. The start normal as a candidate.
    cp = zero
    cq = zero
    ca = zero
    s_ok = ti.Vector([0] * lanes, dt=ti.i32)
    for t in range(lanes):
        js = ti.min(j0 + t, start.shape[1] - 1)  # lanes past the row's end: any pixel
        nx = finite_or_zero(start[i, js, 0])
        ny = finite_or_zero(start[i, js, 1])
        nz = finite_or_zero(start[i, js, 2])
        nn = ti.sqrt(nx * nx + ny * ny + nz * nz)
        ok = nz > MIN_COS * nn
        inz = 1.0 / ti.select(ok, nz, 1.0)
        p0 = -nx * inz
        q0 = -ny * inz
        s2 = p0 * p0 + q0 * q0
        sc = ti.select(
            s2 > max_slope * max_slope, max_slope / ti.sqrt(ti.select(s2 > 0.0, s2, 1.0)), 1.0
        )
        cp[t] = ti.select(ok, p0 * sc, 0.0)
        cq[t] = ti.select(ok, q0 * sc, 0.0)
        s_ok[t] = ti.select(ok, 1, 0)
        acc0[t] = 0.0
        acc1[t] = 0.0
        acc2[t] = 0.0
    for k in range(n_obs):
        lx, ly, lz = lights[k, 0], lights[k, 1], lights[k, 2]
        for t in range(lanes):
            o = obs[k, i, j0 + t]
            w = ti.select(o > 0.0, 1.0, 0.0)
            v = _ward_value(-cp[t], -cq[t], 1.0, ib2, lx, ly, lz)
            if ti.static(per_pixel_diffuse):
                e = o - w * (rho_s * v[1])
                acc0[t] += w * (v[0] * v[0])
                acc1[t] += e * v[0]
                acc2[t] += e * e
            else:
                r = o - w * (rho_L * v[0] + rho_s * v[1])
                acc0[t] += r * r
    for t in range(lanes):
        val, a = _candidate(acc0[t], acc1[t], acc2[t], rho_L, per_pixel_diffuse)
        use_start = (s_ok[t] != 0) & (val < best[t])
        g = best_g[t]
        cp[t] = ti.select(use_start, cp[t], grid_pq[g, 0])
        cq[t] = ti.select(use_start, cq[t], grid_pq[g, 1])
        ca[t] = ti.select(use_start, a, best_a[t])

    # 3. LM from the winner.  Step 0 evaluates the winner itself.
    cur_psi = ti.Vector([_BIG] * lanes, dt=ti.f32)
    lam = ti.Vector([_LM_LAMBDA0] * lanes, dt=ti.f32)
    c_app, c_apq, c_aqq, c_bp, c_bq = zero, zero, zero, zero, zero
    c_apa, c_aqa, c_aaa, c_ba = zero, zero, zero, zero
    tp, tq, ta = zero, zero, zero
    s_psi, s_app, s_apq, s_aqq, s_bp, s_bq = zero, zero, zero, zero, zero, zero
    s_apa, s_aqa, s_aaa, s_ba = zero, zero, zero, zero
    for step in range(n_steps + 1):
        for t in range(lanes):
            if step == 0:
                tp[t], tq[t], ta[t] = cp[t], cq[t], ca[t]
            else:
                d = _lm_step(
                    c_app[t],
                    c_apq[t],
                    c_aqq[t],
                    c_apa[t],
                    c_aqa[t],
                    c_aaa[t],
                    c_bp[t],
                    c_bq[t],
                    c_ba[t],
                    lam[t],
                )
                np_ = cp[t] + d[0]
                nq = cq[t] + d[1]
                s2 = np_ * np_ + nq * nq
                sc = ti.select(
                    s2 > max_slope * max_slope,
                    max_slope / ti.sqrt(ti.select(s2 > 0.0, s2, 1.0)),
                    1.0,
                )
                tp[t] = np_ * sc
                tq[t] = nq * sc
                ta[t] = ti.max(ca[t] + d[2], 0.0)
            s_psi[t], s_app[t], s_apq[t], s_aqq[t], s_bp[t], s_bq[t] = 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
            s_apa[t], s_aqa[t], s_aaa[t], s_ba[t] = 0.0, 0.0, 0.0, 0.0
        for k in range(n_obs):
            lx, ly, lz = lights[k, 0], lights[k, 1], lights[k, 2]
            for t in range(lanes):
                o = obs[k, i, j0 + t]
                w = ti.select(o > 0.0, 1.0, 0.0)
                m = _slope_model(tp[t], tq[t], ta[t], rho_s, ib2, lx, ly, lz)
                r = w * (o - m[0])
                jp = w * m[1]
                jq = w * m[2]
                s_psi[t] += r * r
                s_app[t] += jp * jp
                s_apq[t] += jp * jq
                s_aqq[t] += jq * jq
                s_bp[t] += jp * r
                s_bq[t] += jq * r
                if ti.static(per_pixel_diffuse):
                    ja = w * m[3]
                    s_apa[t] += jp * ja
                    s_aqa[t] += jq * ja
                    s_aaa[t] += ja * ja
                    s_ba[t] += ja * r
        for t in range(lanes):
            acc = s_psi[t] < cur_psi[t]
            if ti.static(not per_pixel_diffuse):
                # a is rho_L, fixed: the third row of the step is the identity.
                s_aaa[t] = 1.0
            cur_psi[t] = ti.select(acc, s_psi[t], cur_psi[t])
            cp[t] = ti.select(acc, tp[t], cp[t])
            cq[t] = ti.select(acc, tq[t], cq[t])
            ca[t] = ti.select(acc, ta[t], ca[t])
            c_app[t] = ti.select(acc, s_app[t], c_app[t])
            c_apq[t] = ti.select(acc, s_apq[t], c_apq[t])
            c_aqq[t] = ti.select(acc, s_aqq[t], c_aqq[t])
            c_bp[t] = ti.select(acc, s_bp[t], c_bp[t])
            c_bq[t] = ti.select(acc, s_bq[t], c_bq[t])
            c_apa[t] = ti.select(acc, s_apa[t], c_apa[t])
            c_aqa[t] = ti.select(acc, s_aqa[t], c_aqa[t])
            c_aaa[t] = ti.select(acc, s_aaa[t], c_aaa[t])
            c_ba[t] = ti.select(acc, s_ba[t], c_ba[t])
            if step > 0:
                lam[t] = ti.select(acc, lam[t] * _LM_DOWN, lam[t] * _LM_UP)

    for t in range(n_lanes):
        ir = 1.0 / ti.sqrt(1.0 + cp[t] * cp[t] + cq[t] * cq[t])
        ok = valid[i, j0 + t] != 0
        normals[i, j0 + t, 0] = ti.select(ok, -cp[t] * ir, 0.0)
        normals[i, j0 + t, 1] = ti.select(ok, -cq[t] * ir, 0.0)
        normals[i, j0 + t, 2] = ti.select(ok, ir, 0.0)
        albedo[i, j0 + t] = ti.select(ok, ca[t], 0.0)
        psi[i, j0 + t] = ti.select(ok, cur_psi[t], 0.0)


@ti.kernel
def _search_kernel(
    obs: ti.types.ndarray(dtype=ti.f32, ndim=3),
    valid: ti.types.ndarray(dtype=ti.u8, ndim=2),
    start: ti.types.ndarray(dtype=ti.f32, ndim=3),
    lights: ti.types.ndarray(dtype=ti.f32, ndim=2),
    grid_pq: ti.types.ndarray(dtype=ti.f32, ndim=2),
    tab_a: ti.types.ndarray(dtype=ti.f32, ndim=2),
    tab_b: ti.types.ndarray(dtype=ti.f32, ndim=2),
    n_grid: ti.i32,
    rho_L: ti.f32,
    rho_s: ti.f32,
    ib2: ti.f32,
    n_steps: ti.i32,
    max_slope: ti.f32,
    normals: ti.types.ndarray(dtype=ti.f32, ndim=3),
    albedo: ti.types.ndarray(dtype=ti.f32, ndim=2),
    psi: ti.types.ndarray(dtype=ti.f32, ndim=2),
    iterations: ti.i32,
    chunks: ti.i32,
    per_pixel_diffuse: ti.template(),
    lanes: ti.template(),
):
    """One work item per run of ``lanes`` pixels of a row, ``iterations`` and ``chunks`` from
    :func:`kernels.parallel.spread_plan` of the run count (so that both cores share a few
    hundred runs)."""
    height = start.shape[0]
    width = start.shape[1]  # obs is padded to a multiple of lanes: (K, H, >= width)
    n_runs = (width + lanes - 1) // lanes
    for it in range(iterations):
        item = spread_item(it, chunks)
        if item >= height * n_runs:
            continue
        i = item // n_runs
        j0 = (item % n_runs) * lanes
        _search_lanes(
            obs,
            valid,
            start,
            lights,
            grid_pq,
            tab_a,
            tab_b,
            n_grid,
            rho_L,
            rho_s,
            ib2,
            n_steps,
            max_slope,
            normals,
            albedo,
            psi,
            i,
            j0,
            ti.min(lanes, width - j0),
            per_pixel_diffuse,
            lanes,
        )
