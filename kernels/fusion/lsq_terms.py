"""Terms of the least-squares fusion (:mod:`.lsq`): Taichi kernels and their thin wrappers.

Edges: ``x`` edge (r, c) joins pixels (r, c) and (r, c+1) (its constraint
h[r, c+1] - h[r, c] = dx[r, c]); ``y`` edge (r, c) joins (r, c) and (r+1, c) (constraint
h[r, c] - h[r+1, c] = dy[r, c], y up).  Edge maps are (H, W); the last column of x edges and
the last row of y edges do not exist (0, no flags).  The kernels take numpy arrays (zero-copy
on CPU backends; they run once or twice per fusion) and write the solver's padded device
buffers directly.  numpy twins of every step are in :mod:`.lsq_reference`.
"""

# No ``from __future__ import annotations``: Taichi reads the kernels' annotations as objects.
import numpy as np
import taichi as ti

from kernels._tifuncs import lane_span, store_run

from ._common import _is_finite

F32 = ti.types.ndarray(dtype=ti.f32, ndim=2)
U8 = ti.types.ndarray(dtype=ti.u8, ndim=2)
N3 = ti.types.ndarray(dtype=ti.f32, ndim=3)

# Flag bits per pixel (edge bits refer to the pixel's x edge and y edge).
LINK_X = 1  # the x edge carries a normal constraint
LINK_Y = 2
CUT_X = 4  # the x edge crosses a discontinuity (crease or step)
CUT_Y = 8
HAS_SL = 16  # structured-light height present
USABLE = 32  # the pixel's normal is usable
CREASE_X = 64  # the x edge's normals differ by more than the crease angle
CREASE_Y = 128


@ti.func
def _slope_var(nx, ny, nz):
    """(S_x, S_y, var factor x, var factor y): photometric slopes (Eq. 15) and their variance
    per unit isotropic angular variance of the normal (rad^2):
    var(S_x) = (n_x^2 + n_z^2) / (2 n_z^4), likewise y."""
    inv = 1.0 / nz
    inv2 = inv * inv
    return (
        -nx * inv,
        -ny * inv,
        0.5 * (nx * nx + nz * nz) * inv2 * inv2,
        0.5 * (ny * ny + nz * nz) * inv2 * inv2,
    )


@ti.func
def _usable(n: ti.template(), valid: ti.template(), r, c, min_nz):
    nx, ny, nz = n[r, c, 0], n[r, c, 1], n[r, c, 2]
    ok = (valid[r, c] != 0) & _is_finite(nx) & _is_finite(ny) & _is_finite(nz) & (nz > min_nz)
    return ok, ti.select(ok, nx, 0.0), ti.select(ok, ny, 0.0), ti.select(ok, nz, 1.0)


@ti.func
def _pixel_terms(
    n: ti.template(),
    valid: ti.template(),
    hsl: ti.template(),
    unc: ti.template(),
    r,
    c,
    chi,
    min_nz,
    cos_crease,
    step_k2,
    step_var_angle,
):
    """Targets, variance factors and flags of the x and y edges of pixel (r, c)."""
    height, width = hsl.shape[0], hsl.shape[1]
    ok, nx, ny, nz = _usable(n, valid, r, c, min_nz)
    sx, sy, vx, vy = _slope_var(nx, ny, nz)
    z = hsl[r, c]
    has = _is_finite(z)
    u = unc[r, c]
    f = ti.select(has, HAS_SL, 0) | ti.select(ok, USABLE, 0)
    t = ti.Vector([0.0, 0.0])
    e = ti.Vector([0.0, 0.0])
    for axis in ti.static(range(2)):
        r2, c2 = ti.min(r + axis, height - 1), ti.min(c + 1 - axis, width - 1)
        inside = (r + axis < height) & (c + 1 - axis < width)
        ok2, nx2, ny2, nz2 = _usable(n, valid, r2, c2, min_nz)
        sx2, sy2, vx2, vy2 = _slope_var(nx2, ny2, nz2)
        both = ok & ok2 & inside
        d = 0.0
        ev = 0.0
        dsl = 0.0
        z2 = hsl[r2, c2]
        if ti.static(axis == 0):
            d = 0.5 * chi * (sx + sx2)
            ev = 0.25 * chi * chi * (vx + vx2)
            dsl = z2 - z
        else:
            d = 0.5 * chi * (sy + sy2)
            ev = 0.25 * chi * chi * (vy + vy2)
            dsl = z - z2
        d = ti.select(both, d, 0.0)
        ev = ti.select(both, ev, 0.0)
        cosang = nx * nx2 + ny * ny2 + nz * nz2
        norm2 = (nx * nx + ny * ny + nz * nz) * (nx2 * nx2 + ny2 * ny2 + nz2 * nz2)
        crease = both & (cosang < cos_crease * ti.sqrt(norm2))
        u2 = unc[r2, c2]
        err = dsl - d
        step = (
            inside
            & has
            & _is_finite(z2)
            & (err * err > step_k2 * (u * u + u2 * u2 + step_var_angle * ev))
        )
        link = both & (not crease) & (not step)
        cut = crease | step
        fx = ti.select(link, LINK_X, 0) | ti.select(cut, CUT_X, 0) | ti.select(crease, CREASE_X, 0)
        f |= fx << axis
        t[axis] = d
        e[axis] = ev
    return t[0], t[1], e[0], e[1], f


@ti.kernel
def _terms_kernel(
    n: N3,
    valid: U8,
    hsl: F32,
    unc: F32,
    dx: F32,
    dy: F32,
    evx: F32,
    evy: F32,
    flags: U8,
    chi: ti.f32,
    min_nz: ti.f32,
    cos_crease: ti.f32,
    step_k2: ti.f32,
    step_var_angle: ti.f32,
    lanes: ti.template(),
):
    """Per pixel: its x and y edges' targets (mm), variance factors (mm^2 / rad^2), flags.

    Link: both normals usable, their angle below the crease angle, and no step: with
    structured light at both ends, |dh_SL - d| <= k sqrt(u_p^2 + u_q^2 + s^2 ev) (d = ev = 0
    where a normal is missing), k^2 = ``step_k2``, s^2 = ``step_var_angle``.
    """
    height, width = hsl.shape[0], hsl.shape[1]
    for r, t in ti.ndrange(height, (width + lanes - 1) // lanes):
        c0, m = lane_span(t, lanes, width)
        zero = ti.Vector([0.0] * lanes, dt=ti.f32)
        a, b, ea, eb = zero, zero, zero, zero
        fl = ti.Vector([0] * lanes, dt=ti.i32)
        for u in range(m):
            a[u], b[u], ea[u], eb[u], fl[u] = _pixel_terms(
                n, valid, hsl, unc, r, c0 + u, chi, min_nz, cos_crease, step_k2, step_var_angle
            )
        for u in range(m):
            dx[r, c0 + u] = a[u]
            dy[r, c0 + u] = b[u]
            evx[r, c0 + u] = ea[u]
            evy[r, c0 + u] = eb[u]
            flags[r, c0 + u] = ti.cast(fl[u], ti.u8)


@ti.kernel
def _curl_kernel(dx: F32, dy: F32, evx: F32, evy: F32, flags: U8, out: F32, stride: ti.i32):
    """Normalized curl of the edge targets around the 2 x 2 plaquettes of every ``stride``-th
    row (out row k: plaquette row k stride) whose four edges are linked (else NaN):
    (dx[r] - dy[r, c+1] - dx[r+1] + dy[r, c]) / sqrt(sum of ev)."""
    for k, c in ti.ndrange(out.shape[0], out.shape[1]):
        r = k * stride
        ok = (
            ((flags[r, c] & LINK_X) != 0)
            & ((flags[r + 1, c] & LINK_X) != 0)
            & ((flags[r, c] & LINK_Y) != 0)
            & ((flags[r, c + 1] & LINK_Y) != 0)
        )
        curl = dx[r, c] - dy[r, c + 1] - dx[r + 1, c] + dy[r, c]
        var = evx[r, c] + evx[r + 1, c] + evy[r, c] + evy[r, c + 1]
        out[k, c] = ti.select(ok & (var > 0.0), curl / ti.sqrt(ti.max(var, 1e-30)), ti.math.nan)


@ti.kernel
def _bias_residual_kernel(
    dx: F32, dy: F32, hsl: F32, flags: U8, rx: F32, okx: F32, ry: F32, oky: F32
):
    """Edge residuals dh_SL - d where the edge is linked and both ends have structured light
    (else 0), and those indicators (the inputs of the bias correction)."""
    height, width = hsl.shape[0], hsl.shape[1]
    for r, c in ti.ndrange(height, width):
        f = ti.cast(flags[r, c], ti.i32)
        z = hsl[r, c]
        zx = hsl[r, ti.min(c + 1, width - 1)]
        zy = hsl[ti.min(r + 1, height - 1), c]
        ox = ((f & LINK_X) != 0) & _is_finite(z) & _is_finite(zx)
        oy = ((f & LINK_Y) != 0) & _is_finite(z) & _is_finite(zy)
        rx[r, c] = ti.select(ox, zx - z - dx[r, c], 0.0)
        ry[r, c] = ti.select(oy, z - zy - dy[r, c], 0.0)
        okx[r, c] = ti.select(ox, 1.0, 0.0)
        oky[r, c] = ti.select(oy, 1.0, 0.0)


@ti.kernel
def _bias_apply_kernel(d: F32, num: F32, den: F32, flags: U8, bit: ti.i32) -> ti.f64:
    """d += num / den on the edges with the link ``bit`` (den > 0); returns the sum of the
    squared corrections."""
    total = ti.f64(0.0)
    for r, c in d:
        corr = ti.select(
            ((ti.cast(flags[r, c], ti.i32) & bit) != 0) & (den[r, c] > 1e-6),
            num[r, c] / ti.max(den[r, c], 1e-6),
            0.0,
        )
        d[r, c] += corr
        total += corr * corr
    return total


@ti.func
def _edge_weight(
    flags: ti.template(), ev: ti.template(), wp: ti.template(), r, c, r2, c2, bit, inv_var_angle
):
    """Weight of the edge of pixel (r, c) to (r2, c2) with link ``bit``: robust weight (the
    smaller of the two pixels') / (s^2 ev); 0 without a link."""
    link = (ti.cast(flags[r, c], ti.i32) & bit) != 0
    rw = ti.min(wp[r, c], wp[r2, c2])
    return ti.select(link, rw * inv_var_angle / ti.max(ev[r, c], 1e-30), 0.0)


@ti.func
def _system_px(
    flags: ti.template(),
    evx: ti.template(),
    evy: ti.template(),
    wp: ti.template(),
    unc: ti.template(),
    hsl: ti.template(),
    fill: ti.template(),
    pinned: ti.template(),
    r,
    c,
    inv_var_angle,
    sl_scale,
    fill_mu,
    pin_mu,
):
    """(wx, wy, mu, t, 1 / diag) of pixel (r, c) (see :func:`_system_kernel`)."""
    height, width = hsl.shape[0], hsl.shape[1]
    cr = ti.min(c + 1, width - 1)
    rd = ti.min(r + 1, height - 1)
    cl = ti.max(c - 1, 0)
    ru = ti.max(r - 1, 0)
    f = ti.cast(flags[r, c], ti.i32)
    has = (f & HAS_SL) != 0
    u = unc[r, c]
    mu = ti.select(has, sl_scale / ti.max(u * u, 1e-30), fill_mu)
    mu = ti.select(pinned[r, c] != 0, pin_mu, mu)
    t = ti.select(has, hsl[r, c], fill[r, c])
    wx = _edge_weight(flags, evx, wp, r, c, r, cr, LINK_X, inv_var_angle)
    wy = _edge_weight(flags, evy, wp, r, c, rd, c, LINK_Y, inv_var_angle)
    wl = ti.select(c > 0, _edge_weight(flags, evx, wp, r, cl, r, c, LINK_X, inv_var_angle), 0.0)
    wu = ti.select(r > 0, _edge_weight(flags, evy, wp, ru, c, r, c, LINK_Y, inv_var_angle), 0.0)
    d = mu + wx + wy + wl + wu
    return wx, wy, mu, t, ti.select(d > 0.0, 1.0 / ti.max(d, 1e-30), 0.0)


@ti.kernel
def _system_kernel(
    flags: U8,
    evx: F32,
    evy: F32,
    wp: F32,
    unc: F32,
    hsl: F32,
    fill: F32,
    pinned: U8,
    dx: F32,
    dy: F32,
    inv_var_angle: ti.f32,
    sl_scale: ti.f32,
    fill_mu: ti.f32,
    pin_mu: ti.f32,
    set_start: ti.i32,
    wxp: ti.types.ndarray(dtype=ti.f32, ndim=2),
    wyp: ti.types.ndarray(dtype=ti.f32, ndim=2),
    mup: ti.types.ndarray(dtype=ti.f32, ndim=2),
    tp: ti.types.ndarray(dtype=ti.f32, ndim=2),
    dxp: ti.types.ndarray(dtype=ti.f32, ndim=2),
    dyp: ti.types.ndarray(dtype=ti.f32, ndim=2),
    dinvp: ti.types.ndarray(dtype=ti.f32, ndim=2),
    xp: ti.types.ndarray(dtype=ti.f32, ndim=2),
    lanes: ti.template(),
):
    """The energy into the solver's padded buffers (pixel (r, c) at [r+1, c+1]): edge weights,
    mu = scale / u^2 (``fill_mu`` in holes, ``pin_mu`` where pinned), the target t (h_SL, or
    the fill in holes), the edge targets, 1 / diag of the normal matrix, and, with
    ``set_start``, the start x = t."""
    height, width = hsl.shape[0], hsl.shape[1]
    for r, tt in ti.ndrange(height, (width + lanes - 1) // lanes):
        c0, m = lane_span(tt, lanes, width)
        zero = ti.Vector([0.0] * lanes, dt=ti.f32)
        vwx, vwy, vmu, vt, vd = zero, zero, zero, zero, zero
        for u in range(m):
            vwx[u], vwy[u], vmu[u], vt[u], vd[u] = _system_px(
                flags,
                evx,
                evy,
                wp,
                unc,
                hsl,
                fill,
                pinned,
                r,
                c0 + u,
                inv_var_angle,
                sl_scale,
                fill_mu,
                pin_mu,
            )
        for u in range(m):
            c = c0 + u
            wxp[r + 1, c + 1] = vwx[u]
            wyp[r + 1, c + 1] = vwy[u]
            mup[r + 1, c + 1] = vmu[u]
            tp[r + 1, c + 1] = vt[u]
            dxp[r + 1, c + 1] = dx[r, c]
            dyp[r + 1, c + 1] = dy[r, c]
            dinvp[r + 1, c + 1] = vd[u]
            if set_start != 0:
                xp[r + 1, c + 1] = vt[u]


@ti.kernel
def _slope_residual_kernel(h: F32, n: N3, flags: U8, chi: ti.f32, inv_var_angle: ti.f32, rho2: F32):
    """rho^2 per pixel: the squared difference between the surface's slope at the pixel (mean
    of its linked forward differences, per axis) and the photometric slope, over its variance
    (NaN where the normal is not usable)."""
    height, width = h.shape[0], h.shape[1]
    for r, c in ti.ndrange(height, width):
        f = ti.cast(flags[r, c], ti.i32)
        val = ti.math.nan
        if (f & USABLE) != 0:
            sx, sy, vx, vy = _slope_var(n[r, c, 0], n[r, c, 1], n[r, c, 2])
            gx, cx, gy, cy = 0.0, 0.0, 0.0, 0.0
            if (f & LINK_X) != 0:
                gx += h[r, c + 1] - h[r, c]
                cx += 1.0
            if c > 0:
                if (ti.cast(flags[r, c - 1], ti.i32) & LINK_X) != 0:
                    gx += h[r, c] - h[r, c - 1]
                    cx += 1.0
            if (f & LINK_Y) != 0:
                gy += h[r, c] - h[r + 1, c]
                cy += 1.0
            if r > 0:
                if (ti.cast(flags[r - 1, c], ti.i32) & LINK_Y) != 0:
                    gy += h[r - 1, c] - h[r, c]
                    cy += 1.0
            ex = ti.select(cx > 0.0, gx / (ti.max(cx, 1.0) * chi) - sx, 0.0)
            ey = ti.select(cy > 0.0, gy / (ti.max(cy, 1.0) * chi) - sy, 0.0)
            val = (ex * ex / vx + ey * ey / vy) * inv_var_angle
        rho2[r, c] = val


@ti.kernel
def _robust_weights_kernel(rho2: F32, inv_c2: ti.f32, wp: F32) -> ti.i32:
    """Cauchy weights 1 / (1 + rho^2 / c^2) (1 where rho^2 is NaN); returns the count below
    1/2."""
    low = 0
    for r, c in rho2:
        q = rho2[r, c]
        w = ti.select(_is_finite(q), 1.0 / (1.0 + q * inv_c2), 1.0)
        if w < 0.5:
            low += 1
        wp[r, c] = w
    return low


@ti.func
def _band_px(
    h: ti.template(),
    hsl: ti.template(),
    unc: ti.template(),
    box_res: ti.template(),
    box_has: ti.template(),
    r,
    c,
):
    height, width = h.shape[0], h.shape[1]
    z = hsl[r, c]
    val = ti.math.nan
    if _is_finite(z):
        s3, n3 = 0.0, 0.0
        for di, dj in ti.static(ti.ndrange((-1, 2), (-1, 2))):
            rr, cc = ti.min(ti.max(r + di, 0), height - 1), ti.min(ti.max(c + dj, 0), width - 1)
            inside = (r + di >= 0) & (r + di < height) & (c + dj >= 0) & (c + dj < width)
            zz = hsl[rr, cc]
            ok = inside & _is_finite(zz)
            s3 += ti.select(ok, zz - h[rr, cc], 0.0)
            n3 += ti.select(ok, 1.0, 0.0)
        n9 = ti.max(box_has[r, c], 1.0)
        band = s3 / ti.max(n3, 1.0) - box_res[r, c] / n9
        u = unc[r, c]
        expected = u * u * ti.max(1.0 / ti.max(n3, 1.0) - 1.0 / n9, 1e-6)
        val = band * band / expected
    return val


@ti.kernel
def _band_kernel(
    h: F32, hsl: F32, unc: F32, box_res: F32, box_has: F32, out: F32, lanes: ti.template()
):
    """Structured-light residual t - h in the 3-9 px band, squared, over its prediction for
    white noise of the pixel's variance u^2: (m3 - m9)^2 / (u^2 (1/n3 - 1/n9)), m_k the mean
    residual over the k x k box (``box_res`` / ``box_has``: the 9 x 9 sums), NaN in holes."""
    height, width = h.shape[0], h.shape[1]
    for r, t in ti.ndrange(height, (width + lanes - 1) // lanes):
        c0, m = lane_span(t, lanes, width)
        v = ti.Vector([0.0] * lanes, dt=ti.f32)
        for u in range(m):
            v[u] = _band_px(h, hsl, unc, box_res, box_has, r, c0 + u)
        store_run(out, r, c0, m, v)


@ti.kernel
def _sl_residual_kernel(h: F32, hsl: F32, res: F32, has: F32):
    for r, c in h:
        z = hsl[r, c]
        ok = _is_finite(z)
        res[r, c] = ti.select(ok, z - h[r, c], 0.0)
        has[r, c] = ti.select(ok, 1.0, 0.0)


@ti.kernel
def _box_rows_kernel(src: F32, out: F32, half: ti.i32):
    """out[r, c] = sum of src[r, c - half .. c + half] (zero outside), a running sum per row."""
    height, width = src.shape[0], src.shape[1]
    for r in range(height):
        acc = 0.0
        for c in range(ti.min(half, width)):
            acc += src[r, c]
        for c in range(width):
            if c + half < width:
                acc += src[r, c + half]
            if c - half - 1 >= 0:
                acc -= src[r, c - half - 1]
            out[r, c] = acc


@ti.kernel
def _box_cols_kernel(src: F32, out: F32, half: ti.i32, lanes: ti.template()):
    """out[r, c] = sum of src[r - half .. r + half, c] (zero outside): 2 half + 1 loads per
    pixel from cache, a run of ``lanes`` adjacent columns per thread (vectorized)."""
    height, width = src.shape[0], src.shape[1]
    for r, t in ti.ndrange(height, (width + lanes - 1) // lanes):
        c0, m = lane_span(t, lanes, width)
        acc = ti.Vector([0.0] * lanes, dt=ti.f32)
        for k in range(ti.max(r - half, 0), ti.min(r + half + 1, height)):
            for u in range(m):
                acc[u] += src[k, c0 + u]
        store_run(out, r, c0, m, acc)


def box_sum(a: np.ndarray, size: int, lanes: int = 32) -> np.ndarray:
    """size x size box sum (zero outside the map), float32 (Taichi; size odd)."""
    a = np.ascontiguousarray(a, np.float32)
    tmp = np.empty_like(a)
    out = np.empty_like(a)
    _box_rows_kernel(a, tmp, size // 2)
    _box_cols_kernel(tmp, out, size // 2, lanes)
    return out


@ti.kernel
def _blur_uncertainty_kernel(h: F32, u: F32, half_s2: ti.f32, out: F32):
    """out = sqrt(u^2 + (s^2 / 2 lap h)^2): the structured light's uncertainty with the bias a
    Gaussian camera blur of sigma s (pixels) puts into a surface of h's curvature; lap the
    sum over the two axes of the second difference h[-1] + h[+1] - 2 h (mm per pixel^2), an
    axis counting only where both its neighbours are in the map and finite."""
    height, width = h.shape[0], h.shape[1]
    for r, c in h:
        z = h[r, c]
        lap = 0.0
        if _is_finite(z):
            for axis in ti.static(range(2)):
                ra, ca = r - ti.static(1 - axis), c - ti.static(axis)
                rb, cb = r + ti.static(1 - axis), c + ti.static(axis)
                if ra >= 0 and ca >= 0 and rb < height and cb < width:
                    za, zb = h[ra, ca], h[rb, cb]
                    if _is_finite(za) and _is_finite(zb):
                        lap += za + zb - 2.0 * z
        b = half_s2 * lap
        out[r, c] = ti.sqrt(u[r, c] * u[r, c] + b * b)
