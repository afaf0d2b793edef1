"""Taichi kernels of the paper's fusion sweep (Section 3C, Eq. 9-15) and their flag bits.

The driver (:class:`kernels.fusion.paper.SweepSolver`, :func:`kernels.fusion.paper.fusion_sweep`,
:func:`kernels.fusion.paper.fuse_height`) builds the inputs and launches these; the frame, the
slope conventions and the update rule are documented in :mod:`kernels.fusion.paper`.
"""

# No ``from __future__ import annotations``: Taichi reads the kernels' annotations as objects.
import math

import taichi as ti

from kernels._tifuncs import lane_span

from ._common import _LANES

_PAD = 2
"""Halo of the device buffers: the sweep's stencil reaches two pixels (h[r, c+-2], h[r+-2, c])."""

# Bits of the per-pixel flag byte.  A "link" is a slope term of a neighbour that involves this
# pixel: the x slope at (r, c+1) couples h[r, c] and h[r, c+2], and so on.
_LINK_E = 1  # x slope term at (r, c+1) exists
_LINK_W = 2  # x slope term at (r, c-1) exists
_LINK_N = 4  # y slope term at (r-1, c) exists
_LINK_S = 8  # y slope term at (r+1, c) exists
_HAS_SL = 16  # structured-light height present (not a hole)
_OWN_X = 32  # x slope term at this pixel exists (energy)
_OWN_Y = 64  # y slope term at this pixel exists (energy)
_ACTIVE = _LINK_E | _LINK_W | _LINK_N | _LINK_S | _HAS_SL


_LN2_MINUS_1 = math.log(2.0) - 1.0


# ----------------------------------------------------------------------------------------------
# Taichi kernels
# ----------------------------------------------------------------------------------------------
@ti.func
def _links(f):
    """Slope-link weights (E, W, N, S) of a flag byte, as 0.0 / 1.0."""
    return (
        ti.cast(f & _LINK_E, ti.f32),
        ti.cast((f >> 1) & 1, ti.f32),
        ti.cast((f >> 2) & 1, ti.f32),
        ti.cast((f >> 3) & 1, ti.f32),
    )


@ti.func
def _dh_p(h: ti.template(), b: ti.template(), f, i, j):
    """Eq. 12 at padded pixel (i, j): the slope-error correction dh_P.

    With dS = w (S - S_P) and S from Eq. 14, Eq. 12 (in our frame) expands to a weighted wide
    Laplacian plus a constant: dh_P = (1/8) sum_k w_k (h_k - h) + b, h_k = h at (i, j+-2),
    (i-+2, j), b = -(chi/4) div(w S_P) (precomputed).
    """
    we, ww, wn, ws = _links(f)
    c = h[i, j]
    lap = (
        we * (h[i, j + 2] - c)
        + ww * (h[i, j - 2] - c)
        + wn * (h[i - 2, j] - c)
        + ws * (h[i + 2, j] - c)
    )
    return 0.125 * lap + b[i, j], we + ww + wn + ws


@ti.func
def _paper_step(
    h: ti.template(), b: ti.template(), hsl: ti.template(), flags: ti.template(), i, j, inv_chi2
):
    """Eq. 9-11: (1 - lambda) dh_P + lambda dh_SL at padded pixel (i, j)."""
    f = ti.cast(flags[i, j], ti.i32)
    dp, nl = _dh_p(h, b, f, i, j)
    d = hsl[i, j] - h[i, j]  # Eq. 10
    has_sl = ti.cast((f >> 4) & 1, ti.f32)
    lam = has_sl * ti.min(0.5 * d * d * inv_chi2, 0.5)  # Eq. 11; 0 in holes
    return (1.0 - lam) * dp + lam * d


@ti.func
def _kappa(q):
    """Phi''(e) at q = (e / chi)^2: the curvature of the structured-light term of the scaled
    energy (chi^2 / 4) E, (6 q - q^2) / (2 - q)^2 below q = 1 (rising from 0 to 5), 1 beyond."""
    qc = ti.min(q, 1.0)
    return ti.select(q < 1.0, (6.0 * qc - qc * qc) / ((2.0 - qc) * (2.0 - qc)), 1.0)


@ti.func
def _sor_step(
    h: ti.template(),
    b: ti.template(),
    hsl: ti.template(),
    flags: ti.template(),
    i,
    j,
    inv_chi2,
    omega,
    color,
):
    """Over-relaxed, curvature-safeguarded Newton step on the fusion energy at padded pixel
    (i, j); 0 unless the pixel has the colour being updated.  See :func:`fusion_sweep`."""
    f = ti.cast(flags[i, j], ti.i32)
    dp, nl = _dh_p(h, b, f, i, j)
    d = hsl[i, j] - h[i, j]
    has_sl = ti.cast((f >> 4) & 1, ti.f32)
    q = d * d * inv_chi2  # (dh_SL / chi)^2
    lam = has_sl * ti.min(0.5 * q, 0.5)
    grad = dp + (lam / (1.0 - lam)) * d  # -(chi^2/4) dE/dh
    k_slope = 0.125 * nl
    curv = k_slope + has_sl * _kappa(q)  # (chi^2/4) d2E/dh2 at h
    trial = omega * grad / ti.max(curv, 1e-30)
    # Largest structured-light curvature between h and h + trial (kappa rises with |e| up to
    # chi, then drops to 1): a majorizer, so the step below lowers the energy for omega < 2.
    d2 = d - trial
    q2 = d2 * d2 * inv_chi2
    q_hi = ti.max(q, q2)
    q_lo = ti.select(d * d2 < 0.0, 0.0, ti.min(q, q2))
    k_max = ti.select(q_hi < 1.0, _kappa(q_hi), ti.select(q_lo < 1.0, 5.0, 1.0))
    bound = k_slope + has_sl * k_max
    mine = (((i >> 1) + (j >> 1)) & 1) == color
    ok = mine & (curv > 1e-20)
    return ti.select(ok, omega * grad / ti.select(ok, bound, 1.0), 0.0)


@ti.func
def _phi_scaled(x):
    """Phi / chi^2 as a function of x = dh^2 / (2 chi^2): F(x) = -ln(1 - x) - x for x < 1/2,
    else ln 2 - 1 + x.

    No log (a libm call would keep the loop scalar) and no cancellation: with t = x / (2 - x),
    -ln(1 - x) = 2 artanh(t) and 2 t - x = x^2 / (2 - x), so F = x^2 / (2 - x) + 2 (t^3 / 3 +
    t^5 / 5 + ...); t <= 1/3, and the series to t^15 is exact to float32.
    """
    xl = ti.min(x, 0.5)
    inv = 1.0 / (2.0 - xl)
    t = xl * inv
    t2 = t * t
    tail = (
        2.0
        * t
        * t2
        * (
            1.0 / 3.0
            + t2
            * (
                0.2
                + t2
                * (
                    1.0 / 7.0
                    + t2 * (1.0 / 9.0 + t2 * (1.0 / 11.0 + t2 * (1.0 / 13.0 + t2 * (1.0 / 15.0))))
                )
            )
        )
    )
    return ti.select(x < 0.5, xl * xl * inv + tail, _LN2_MINUS_1 + x)


@ti.func
def _energy_px(
    h: ti.template(),
    sx: ti.template(),
    sy: ti.template(),
    hsl: ti.template(),
    flags: ti.template(),
    i,
    j,
    inv_2chi,
    inv_chi2,
):
    """Energy terms of padded pixel (i, j): (slope part, structured-light part)."""
    f = ti.cast(flags[i, j], ti.i32)
    wx = ti.cast((f >> 5) & 1, ti.f32)
    wy = ti.cast((f >> 6) & 1, ti.f32)
    dsx = wx * ((h[i, j + 1] - h[i, j - 1]) * inv_2chi - sx[i, j])
    dsy = wy * ((h[i - 1, j] - h[i + 1, j]) * inv_2chi - sy[i, j])
    d = hsl[i, j] - h[i, j]
    has_sl = ti.cast((f >> 4) & 1, ti.f32)
    return dsx * dsx + dsy * dsy, has_sl * 4.0 * _phi_scaled(0.5 * d * d * inv_chi2)


@ti.func
def _energy_run(
    h: ti.template(),
    sx: ti.template(),
    sy: ti.template(),
    hsl: ti.template(),
    flags: ti.template(),
    i,
    j0,
    n,
    inv_2chi,
    inv_chi2,
):
    """_energy_px summed over the n pixels (i, j0 + u) of a run: (slope, structured light)."""
    acc_s = 0.0
    acc_l = 0.0
    for u in range(n):
        es, el = _energy_px(h, sx, sy, hsl, flags, i, j0 + u, inv_2chi, inv_chi2)
        acc_s += es
        acc_l += el
    return acc_s, acc_l


@ti.func
def _pad_run(r, t, width):
    """Run t of interior row r in the padded buffers: (row i, first column j0, pixel count)."""
    j0, n = lane_span(t, _LANES, width, _PAD)
    return r + _PAD, j0, n


@ti.kernel
def _sweep_kernel(
    h: ti.types.ndarray(dtype=ti.f32, ndim=2),
    b: ti.types.ndarray(dtype=ti.f32, ndim=2),
    hsl: ti.types.ndarray(dtype=ti.f32, ndim=2),
    flags: ti.types.ndarray(dtype=ti.u8, ndim=2),
    sx: ti.types.ndarray(dtype=ti.f32, ndim=2),
    sy: ti.types.ndarray(dtype=ti.f32, ndim=2),
    out: ti.types.ndarray(dtype=ti.f32, ndim=2),
    inv_chi2: ti.f32,
    inv_2chi: ti.f32,
    omega: ti.f32,
    color: ti.i32,
    sor: ti.template(),
    with_energy: ti.template(),
    per_pixel: ti.template(),
) -> ti.types.vector(3, ti.f64):
    """One Jacobi sweep (``sor`` False) or one SOR half-sweep of ``color`` (``sor`` True), from
    ``h`` into ``out`` (padded (H+4, W+4) buffers; the halo is never written).

    Returns (sum |step|, slope energy of h, structured-light energy of h); the energies are 0
    unless ``with_energy``.
    """
    height = h.shape[0] - 2 * _PAD
    width = h.shape[1] - 2 * _PAD
    total = ti.f64(0.0)
    e_slope = ti.f64(0.0)
    e_sl = ti.f64(0.0)
    if ti.static(per_pixel):
        for r, c in ti.ndrange(height, width):
            i, j = r + _PAD, c + _PAD
            step = 0.0
            if ti.static(sor):
                step = _sor_step(h, b, hsl, flags, i, j, inv_chi2, omega, color)
            else:
                step = _paper_step(h, b, hsl, flags, i, j, inv_chi2)
            out[i, j] = h[i, j] + step
            total += ti.abs(step)
            if ti.static(with_energy):
                es, el = _energy_px(h, sx, sy, hsl, flags, i, j, inv_2chi, inv_chi2)
                e_slope += es
                e_sl += el
    else:
        for r, t in ti.ndrange(height, (width + _LANES - 1) // _LANES):
            i, j0, n = _pad_run(r, t, width)
            step = ti.Vector([0.0] * _LANES, dt=ti.f32)
            for u in range(n):
                if ti.static(sor):
                    step[u] = _sor_step(h, b, hsl, flags, i, j0 + u, inv_chi2, omega, color)
                else:
                    step[u] = _paper_step(h, b, hsl, flags, i, j0 + u, inv_chi2)
            acc = 0.0
            for u in range(n):
                acc += ti.abs(step[u])
            for u in range(n):
                out[i, j0 + u] = h[i, j0 + u] + step[u]
            total += acc
            if ti.static(with_energy):
                acc_s, acc_l = _energy_run(h, sx, sy, hsl, flags, i, j0, n, inv_2chi, inv_chi2)
                e_slope += acc_s
                e_sl += acc_l
    return ti.Vector([total, e_slope, e_sl], dt=ti.f64)


@ti.kernel
def _energy_kernel(
    h: ti.types.ndarray(dtype=ti.f32, ndim=2),
    hsl: ti.types.ndarray(dtype=ti.f32, ndim=2),
    flags: ti.types.ndarray(dtype=ti.u8, ndim=2),
    sx: ti.types.ndarray(dtype=ti.f32, ndim=2),
    sy: ti.types.ndarray(dtype=ti.f32, ndim=2),
    inv_2chi: ti.f32,
    inv_chi2: ti.f32,
    per_pixel: ti.template(),
) -> ti.types.vector(2, ti.f64):
    """(slope energy, structured-light energy) of the padded height ``h``."""
    height = h.shape[0] - 2 * _PAD
    width = h.shape[1] - 2 * _PAD
    e_slope = ti.f64(0.0)
    e_sl = ti.f64(0.0)
    if ti.static(per_pixel):
        for r, c in ti.ndrange(height, width):
            es, el = _energy_px(h, sx, sy, hsl, flags, r + _PAD, c + _PAD, inv_2chi, inv_chi2)
            e_slope += es
            e_sl += el
    else:
        for r, t in ti.ndrange(height, (width + _LANES - 1) // _LANES):
            i, j0, n = _pad_run(r, t, width)
            acc_s, acc_l = _energy_run(h, sx, sy, hsl, flags, i, j0, n, inv_2chi, inv_chi2)
            e_slope += acc_s
            e_sl += acc_l
    return ti.Vector([e_slope, e_sl], dt=ti.f64)
