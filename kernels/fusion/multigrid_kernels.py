"""Taichi kernels of the multigrid-preconditioned conjugate gradients of :mod:`.multigrid`.

Arrays are padded (h+2, w+2) with a zero halo; interior i in [1, h], j in [1, w].  On CPU
backends a thread takes a run of ``lanes`` pixels of a row (vectorized loops), on GPU backends
one pixel (``lanes`` = 1).
"""

# No ``from __future__ import annotations``: Taichi reads the kernels' annotations as objects.
import taichi as ti

from kernels._tifuncs import lane_span, store_run

F32 = ti.types.ndarray(dtype=ti.f32, ndim=2)

DIRECT_MAX = 64
"""Largest level (pixels) :func:`_direct_kernel` solves: multigrid coarsens down to it, and
the smooth modes that only the position terms hold, the map's piston above all, are solved
exactly there."""


# ----------------------------------------------------------------------------------------------
# Kernels (padded (h+2, w+2) arrays; interior i in [1, h], j in [1, w])
# ----------------------------------------------------------------------------------------------


@ti.func
def _neighbours(x: ti.template(), wx: ti.template(), wy: ti.template(), i, j):
    """sum_q w_pq x_q over the 4 neighbours of (i, j)."""
    return (
        wx[i, j] * x[i, j + 1]
        + wx[i, j - 1] * x[i, j - 1]
        + wy[i, j] * x[i + 1, j]
        + wy[i - 1, j] * x[i - 1, j]
    )


@ti.func
def _diagonal(mu: ti.template(), wx: ti.template(), wy: ti.template(), i, j):
    """The operator's diagonal at (i, j): mu plus the weights of the 4 incident edges."""
    return mu[i, j] + wx[i, j] + wx[i, j - 1] + wy[i, j] + wy[i - 1, j]


@ti.func
def _lane_run(r, t, w, lanes):
    """Run t of interior row r: (its padded row i, first padded column j0, pixel count)."""
    j0, n = lane_span(t, lanes, w, 1)
    return r + 1, j0, n


@ti.kernel
def _diag_kernel(wx: F32, wy: F32, mu: F32, dinv: F32):
    """dinv = 1 / (mu + sum of incident weights), 0 where that is 0."""
    for i, j in ti.ndrange((1, mu.shape[0] - 1), (1, mu.shape[1] - 1)):
        d = _diagonal(mu, wx, wy, i, j)
        dinv[i, j] = ti.select(d > 0.0, 1.0 / ti.max(d, 1e-30), 0.0)


@ti.func
def _terms_residual(
    x: ti.template(),
    t: ti.template(),
    dx: ti.template(),
    dy: ti.template(),
    wx: ti.template(),
    wy: ti.template(),
    mu: ti.template(),
    i,
    j,
):
    """(b - A x) at (i, j) for the energy sum w (x_q - x_p - d)^2 + sum mu (x - t)^2, formed
    from the terms' own residuals (mu (t - x) and w (x_q - x_p - d)).  x edge d: x[r, c+1] -
    x[r, c]; y edge d: x[r, c] - x[r+1, c]."""
    c = x[i, j]
    a = mu[i, j] * (t[i, j] - c)
    a += wx[i, j] * ((x[i, j + 1] - c) - dx[i, j])  # edge to the right
    a -= wx[i, j - 1] * ((c - x[i, j - 1]) - dx[i, j - 1])  # edge from the left
    a -= wy[i, j] * ((c - x[i + 1, j]) - dy[i, j])  # edge downward
    a += wy[i - 1, j] * ((x[i - 1, j] - c) - dy[i - 1, j])  # edge from above
    return a


@ti.kernel
def _residual_kernel(
    x: F32,
    b: F32,
    t: F32,
    dx: F32,
    dy: F32,
    wx: F32,
    wy: F32,
    mu: F32,
    out: F32,
    from_terms: ti.template(),
    lanes: ti.template(),
) -> ti.f64:
    """out = b - A x; returns |out|^2.  ``from_terms``: formed from the energy's terms
    (_terms_residual; ``b`` unread), not as b - A x (``t``, ``dx``, ``dy`` unread): heights
    are differenced before the large weights multiply them, so no float32 cancellation swamps
    the small position terms."""
    h, w = x.shape[0] - 2, x.shape[1] - 2
    total = ti.f64(0.0)
    for r, tt in ti.ndrange(h, (w + lanes - 1) // lanes):
        i, j0, n = _lane_run(r, tt, w, lanes)
        v = ti.Vector([0.0] * lanes, dt=ti.f32)
        acc = 0.0
        for u in range(n):
            j = j0 + u
            a = (
                _terms_residual(x, t, dx, dy, wx, wy, mu, i, j)
                if ti.static(from_terms)
                else b[i, j] - _diagonal(mu, wx, wy, i, j) * x[i, j] + _neighbours(x, wx, wy, i, j)
            )
            v[u] = a
            acc += a * a
        store_run(out, i, j0, n, v)
        total += acc
    return total


@ti.kernel
def _gs_kernel(
    x: F32,
    f: F32,
    wx: F32,
    wy: F32,
    dinv: F32,
    colour: ti.template(),
    from_zero: ti.template(),
    lanes: ti.template(),
):
    """Red-black Gauss-Seidel half-sweep in place: pixels with (i + j) % 2 == colour get
    x = (f + sum w x_q) / diag.  ``from_zero``: the first half-sweep from x = 0 (x of the
    other colour is set to 0 and no neighbour is read)."""
    h, w = x.shape[0] - 2, x.shape[1] - 2
    for r, t in ti.ndrange(h, (w + lanes - 1) // lanes):
        i, j0, n = _lane_run(r, t, w, lanes)
        v = ti.Vector([0.0] * lanes, dt=ti.f32)
        for u in range(n):
            j = j0 + u
            mine = ((i + j) & 1) == colour
            if ti.static(from_zero):
                v[u] = ti.select(mine, f[i, j] * dinv[i, j], 0.0)
            else:
                new = (f[i, j] + _neighbours(x, wx, wy, i, j)) * dinv[i, j]
                v[u] = ti.select(mine, new, x[i, j])
        store_run(x, i, j0, n, v)


@ti.kernel
def _coarsest_kernel(x: F32, f: F32, wx: F32, wy: F32, dinv: F32, sweeps: ti.i32):
    """Symmetric red-black Gauss-Seidel sweeps from x = 0 on a small level, in one serial
    thread: ``sweeps`` times red, black, then the same number black, red."""
    h, w = x.shape[0] - 2, x.shape[1] - 2
    ti.loop_config(serialize=True)
    for k in range(4 * sweeps + 1):
        if k == 0:
            for i, j in ti.ndrange((1, h + 1), (1, w + 1)):
                x[i, j] = 0.0
        else:
            m = k - 1
            colour = (m & 1) if m < 2 * sweeps else 1 - (m & 1)
            for i, j in ti.ndrange((1, h + 1), (1, w + 1)):
                if ((i + j) & 1) == colour:
                    x[i, j] = (f[i, j] + _neighbours(x, wx, wy, i, j)) * dinv[i, j]


@ti.func
def _red_from_zero(f: ti.template(), dinv: ti.template(), i, j):
    """x of a red pixel after the first half-sweep from x = 0."""
    return f[i, j] * dinv[i, j]


@ti.func
def _black_after_red(
    f: ti.template(), dinv: ti.template(), wx: ti.template(), wy: ti.template(), i, j
):
    """x of a black pixel after the pre-smoothing (red from 0, then black).  (i, j) may be
    a halo pixel (its weights are 0, its value is never used): the indices are clamped so
    that no read leaves the array."""
    i_lo, i_hi = ti.max(i - 1, 0), ti.min(i + 1, f.shape[0] - 1)
    j_lo, j_hi = ti.max(j - 1, 0), ti.min(j + 1, f.shape[1] - 1)
    ii, jj = ti.min(ti.max(i, 0), f.shape[0] - 1), ti.min(ti.max(j, 0), f.shape[1] - 1)
    jw = ti.max(jj - 1, 0)
    iw = ti.max(ii - 1, 0)
    nb = (
        wx[ii, jj] * _red_from_zero(f, dinv, ii, j_hi)
        + wx[ii, jw] * _red_from_zero(f, dinv, ii, j_lo)
        + wy[ii, jj] * _red_from_zero(f, dinv, i_hi, jj)
        + wy[iw, jj] * _red_from_zero(f, dinv, i_lo, jj)
    )
    return (f[ii, jj] + nb) * dinv[ii, jj]


@ti.kernel
def _direct_kernel(
    x: F32, f: F32, wx: F32, wy: F32, mu: F32, a: ti.types.ndarray(dtype=ti.f64, ndim=2)
):
    """Exact solve of a small level (h w <= DIRECT_MAX pixels) in one serial thread: the
    dense matrix with the right-hand side as its last column, Gaussian elimination in
    float64 (symmetric positive definite; a pixel without any weight gets x = 0)."""
    h, w = x.shape[0] - 2, x.shape[1] - 2
    m = h * w
    ti.loop_config(serialize=True)
    for step in range(1):
        for k in range(m):
            for l in range(m + 1):
                a[k, l] = 0.0
        for k in range(m):
            i, j = k // w + 1, k % w + 1
            d = ti.cast(_diagonal(mu, wx, wy, i, j), ti.f64)
            a[k, k] = ti.select(d > 0.0, d, 1.0)
            a[k, m] = ti.select(d > 0.0, ti.cast(f[i, j], ti.f64), 0.0)
            if j < w:
                a[k, k + 1] = -ti.cast(wx[i, j], ti.f64)
            if j > 1:
                a[k, k - 1] = -ti.cast(wx[i, j - 1], ti.f64)
            if i < h:
                a[k, k + w] = -ti.cast(wy[i, j], ti.f64)
            if i > 1:
                a[k, k - w] = -ti.cast(wy[i - 1, j], ti.f64)
        for p in range(m):  # forward elimination
            piv = a[p, p]
            for q in range(p + 1, m):
                g = a[q, p] / piv
                if g != 0.0:
                    for l in range(p, m + 1):
                        a[q, l] -= g * a[p, l]
        for pp in range(m):  # back substitution
            p = m - 1 - pp
            acc = a[p, m]
            for l in range(p + 1, m):
                acc -= a[p, l] * a[l, m]
            a[p, m] = acc / a[p, p]
        for k in range(m):
            x[k // w + 1, k % w + 1] = ti.cast(a[k, m], ti.f32)


@ti.kernel
def _presmooth_restrict_kernel(
    f: F32, dinv: F32, wx: F32, wy: F32, coarse: F32, lanes: ti.template()
):
    """Pre-smoothing from x = 0 (red, then black half-sweep) and the restriction of its
    residual, in one pass that stores no fine x: coarse[I, J] = sum over block (I, J) of
    f - A x.  After the black half-sweep only the block's two red pixels have a residual,
    sum_q w_pq x_q (plus f_p where the pixel has no weight at all).  Levels have even
    interiors (see :class:`_Level`), so every block is whole."""
    h, w = coarse.shape[0] - 2, coarse.shape[1] - 2
    for r, t in ti.ndrange(h, (w + lanes - 1) // lanes):
        a, b0, n = _lane_run(r, t, w, lanes)
        v = ti.Vector([0.0] * lanes, dt=ti.f32)
        for u in range(n):
            acc = 0.0
            for di in ti.static(range(2)):
                i, j = 2 * a - 1 + di, 2 * (b0 + u) - 1 + di  # the red pixels
                res = (
                    wx[i, j] * _black_after_red(f, dinv, wx, wy, i, j + 1)
                    + wx[i, j - 1] * _black_after_red(f, dinv, wx, wy, i, j - 1)
                    + wy[i, j] * _black_after_red(f, dinv, wx, wy, i + 1, j)
                    + wy[i - 1, j] * _black_after_red(f, dinv, wx, wy, i - 1, j)
                )
                acc += res + ti.select(dinv[i, j] == 0.0, f[i, j], 0.0)
            v[u] = acc
        store_run(coarse, a, b0, n, v)


@ti.kernel
def _prolong_black_kernel(
    x: F32, f: F32, dinv: F32, wx: F32, wy: F32, coarse: F32, scale: ti.f32, lanes: ti.template()
):
    """The coarse correction and the first post-smoothing half-sweep (black) in one pass:
    black x = (f + sum_q w_q (x_q + scale e_c(q))) / diag with the red x_q of the
    pre-smoothing (formed on the fly) and e_c(q) the coarse value of q's block.  Red pixels
    get 0: the next (red) half-sweep recomputes them from their black neighbours alone."""
    h, w = x.shape[0] - 2, x.shape[1] - 2
    for r, t in ti.ndrange(h, (w + lanes - 1) // lanes):
        i, j0, n = _lane_run(r, t, w, lanes)
        v = ti.Vector([0.0] * lanes, dt=ti.f32)
        for u in range(n):
            j = j0 + u
            black = ((i + j) & 1) == 1
            nb = (
                wx[i, j]
                * (_red_from_zero(f, dinv, i, j + 1) + scale * coarse[(i + 1) // 2, (j + 2) // 2])
                + wx[i, j - 1]
                * (_red_from_zero(f, dinv, i, j - 1) + scale * coarse[(i + 1) // 2, j // 2])
                + wy[i, j]
                * (_red_from_zero(f, dinv, i + 1, j) + scale * coarse[(i + 2) // 2, (j + 1) // 2])
                + wy[i - 1, j]
                * (_red_from_zero(f, dinv, i - 1, j) + scale * coarse[i // 2, (j + 1) // 2])
            )
            v[u] = ti.select(black, (f[i, j] + nb) * dinv[i, j], 0.0)
        store_run(x, i, j0, n, v)


@ti.kernel
def _red_kernel(x: F32, f: F32, wx: F32, wy: F32, dinv: F32, lanes: ti.template()) -> ti.f64:
    """The last half-sweep (red) of a V-cycle: red x = (f + sum w x_black) / diag, black x
    kept; returns f . x (r . z for conjugate gradients)."""
    h, w = x.shape[0] - 2, x.shape[1] - 2
    total = ti.f64(0.0)
    for r, t in ti.ndrange(h, (w + lanes - 1) // lanes):
        i, j0, n = _lane_run(r, t, w, lanes)
        v = ti.Vector([0.0] * lanes, dt=ti.f32)
        acc = 0.0
        for u in range(n):
            j = j0 + u
            red = ((i + j) & 1) == 0
            fv = f[i, j]
            new = (fv + _neighbours(x, wx, wy, i, j)) * dinv[i, j]
            val = ti.select(red, new, x[i, j])
            v[u] = val
            acc += fv * val
        store_run(x, i, j0, n, v)
        total += acc
    return total


@ti.kernel
def _coarse_weights_kernel(wx: F32, wy: F32, mu: F32, cwx: F32, cwy: F32, cmu: F32):
    """Galerkin coarse operator of piecewise-constant prolongation over 2 x 2 blocks."""
    for a, b in ti.ndrange((1, cmu.shape[0] - 1), (1, cmu.shape[1] - 1)):
        i, j = 2 * a - 1, 2 * b - 1
        cmu[a, b] = mu[i, j] + mu[i, j + 1] + mu[i + 1, j] + mu[i + 1, j + 1]
        # edges leaving the block to the right (fine column j+1 -> j+2) and downward
        cwx[a, b] = wx[i, j + 1] + wx[i + 1, j + 1]
        cwy[a, b] = wy[i + 1, j] + wy[i + 1, j + 1]


@ti.kernel
def _cg_update_kernel(
    x: F32, r: F32, p: F32, q: F32, alpha: ti.f32, lanes: ti.template()
) -> ti.types.vector(2, ti.f64):
    """x += alpha p, r -= alpha q; returns (|r|^2, |alpha p|^2)."""
    h, w = x.shape[0] - 2, x.shape[1] - 2
    total = ti.f64(0.0)
    step = ti.f64(0.0)
    for rr, t in ti.ndrange(h, (w + lanes - 1) // lanes):
        i, j0, n = _lane_run(rr, t, w, lanes)
        vx = ti.Vector([0.0] * lanes, dt=ti.f32)
        vr = ti.Vector([0.0] * lanes, dt=ti.f32)
        acc = 0.0
        acc2 = 0.0
        for u in range(n):
            j = j0 + u
            dxv = alpha * p[i, j]
            vx[u] = x[i, j] + dxv
            a = r[i, j] - alpha * q[i, j]
            vr[u] = a
            acc += a * a
            acc2 += dxv * dxv
        for u in range(n):
            x[i, j0 + u] = vx[u]
            r[i, j0 + u] = vr[u]
        total += acc
        step += acc2
    return ti.Vector([total, step], dt=ti.f64)


@ti.kernel
def _dot_kernel(a: F32, b: F32, lanes: ti.template()) -> ti.f64:
    h, w = a.shape[0] - 2, a.shape[1] - 2
    total = ti.f64(0.0)
    for r, t in ti.ndrange(h, (w + lanes - 1) // lanes):
        i, j0, n = _lane_run(r, t, w, lanes)
        acc = 0.0
        for u in range(n):
            acc += a[i, j0 + u] * b[i, j0 + u]
        total += acc
    return total


@ti.kernel
def _direction_apply_kernel(
    z: F32,
    p_old: F32,
    beta: ti.f32,
    wx: F32,
    wy: F32,
    mu: F32,
    p: F32,
    q: F32,
    lanes: ti.template(),
) -> ti.f64:
    """p = z + beta p_old and q = A p in one pass (p_old and p are different buffers, so
    neighbours' p are formed on the fly); returns p . q."""
    h, w = p.shape[0] - 2, p.shape[1] - 2
    total = ti.f64(0.0)
    for r, t in ti.ndrange(h, (w + lanes - 1) // lanes):
        i, j0, n = _lane_run(r, t, w, lanes)
        vp = ti.Vector([0.0] * lanes, dt=ti.f32)
        vq = ti.Vector([0.0] * lanes, dt=ti.f32)
        acc = 0.0
        for u in range(n):
            j = j0 + u
            c = z[i, j] + beta * p_old[i, j]
            e = z[i, j + 1] + beta * p_old[i, j + 1]
            ww = z[i, j - 1] + beta * p_old[i, j - 1]
            s_ = z[i + 1, j] + beta * p_old[i + 1, j]
            nn = z[i - 1, j] + beta * p_old[i - 1, j]
            d = _diagonal(mu, wx, wy, i, j)
            a = d * c - (wx[i, j] * e + wx[i, j - 1] * ww + wy[i, j] * s_ + wy[i - 1, j] * nn)
            vp[u] = c
            vq[u] = a
            acc += a * c
        for u in range(n):
            p[i, j0 + u] = vp[u]
            q[i, j0 + u] = vq[u]
        total += acc
    return total


@ti.kernel
def _fill_kernel(a: F32, value: ti.f32):
    for i, j in a:
        a[i, j] = value
