"""Fusion of photometric normals and structured-light height (paper Section 3C, Eq. 9-15).

Public functions take and return numpy arrays; the Taichi kernels, their device buffers and the
launch helpers are private.

Frame (DESIGN.md): arrays are ``[row, col]``; x = +col, y = -row (up in the image), z toward the
camera, heights increase toward the camera.  Maps are ``(H, W)``, normals ``(H, W, 3)``.

Conventions fixed here (the paper's Eq. 12 and 14 are written for a frame whose signs we do not
share; the derivation is in :func:`fusion_energy` and :func:`fusion_sweep`):

* Photometric slopes (Eq. 15): ``S_P = (-n_x / n_z, -n_y / n_z) = (dh/dx, dh/dy)``.
* Surface slopes (Eq. 14, denominator 2 chi): ``S_x[r, c] = (h[r, c+1] - h[r, c-1]) / (2 chi)``,
  ``S_y[r, c] = (h[r-1, c] - h[r+1, c]) / (2 chi)`` (dh/dy with y up).  Both S and S_P are
  +grad h, so dS = S - S_P (Eq. 13) is the slope error of the current surface.
* Eq. 12 in this frame: ``dh_P = (chi/4) [dS_x[r, c+1] - dS_x[r, c-1] + dS_y[r-1, c] -
  dS_y[r+1, c]]`` = (chi^2 / 2) x central-difference divergence of dS (x+1 -> col+1,
  y+1 -> row-1).  The paper's bracket, ``dS_x(x-1) - dS_x(x+1) + dS_y(y-1) - dS_y(y+1)``, is
  this rule when S and S_P are both -grad h, as its Eq. 14 is (dS changes sign); with both
  +grad h, as here, the literal bracket would climb the slope error instead of descending it.
  ``tests/test_fusion.py`` checks that a sweep lowers the energy of :func:`fusion_energy`.
* Slope terms exist only where the central difference lies inside the map and the pixel's normal
  is usable (zero-flux, i.e. natural Neumann, border: no replicate padding, which would halve the
  border slopes and bias the fixed point).
"""

# No ``from __future__ import annotations``: Taichi reads the kernels' annotations as objects.
import math
import time
import warnings
from dataclasses import dataclass

import numpy as np
import taichi as ti

from kernels import runtime
from kernels._checks import _as_real_array, _shape_str

__all__ = [
    "DEFAULT_OMEGA",
    "FusionResult",
    "METHODS",
    "MIN_NORMAL_Z",
    "SweepResult",
    "fried_block_start",
    "fried_block_start_reference",
    "fuse_height",
    "fusion_energy",
    "fusion_sweep",
    "fusion_sweep_reference",
    "median_filter_sl",
    "median_filter_sl_reference",
    "photometric_slopes",
]

METHODS = ("paper", "sor")
"""``paper``: the paper's Jacobi sweep (Eq. 9).  ``sor``: red-black nonlinear SOR on the same
energy (same fixed point, see :func:`fuse_height`)."""

MIN_NORMAL_Z = 0.05
"""Normals with n_z <= this (steeper than ~87 deg, slope > 20) give no slope constraint."""

DEFAULT_OMEGA = 1.6
"""Over-relaxation factor of ``method="sor"``.  Measured: the fewest sweeps to a tight tolerance
at 1.6-1.7 on the benchmark scene (2448 x 2048) and the test sphere (256 x 256); 1.5-1.8 cost
at most ~1.5x more sweeps.  The structured-light term keeps the problem well conditioned, so the
classical near-2 optimum of a bare Poisson problem does not apply."""

_PAD = 2
"""Halo of the device buffers: the sweep's stencil reaches two pixels (h[r, c+-2], h[r+-2, c])."""

# Bits of the per-pixel flag byte.  A "link" is a slope term of a neighbour that involves this
# pixel: the x slope at (r, c+1) couples h[r, c] and h[r, c+2], and so on.
_LINK_E = 1      # x slope term at (r, c+1) exists
_LINK_W = 2      # x slope term at (r, c-1) exists
_LINK_N = 4      # y slope term at (r-1, c) exists
_LINK_S = 8      # y slope term at (r+1, c) exists
_HAS_SL = 16     # structured-light height present (not a hole)
_OWN_X = 32      # x slope term at this pixel exists (energy)
_OWN_Y = 64      # y slope term at this pixel exists (energy)
_ACTIVE = _LINK_E | _LINK_W | _LINK_N | _LINK_S | _HAS_SL

_LANES = 32
"""Pixels per thread on CPU backends: a run of a row computed into a local array first, then
stored by a separate loop, which LLVM vectorizes (a loop that loads and stores the ndarrays
directly stays scalar, ~5x slower)."""

_GPU_BACKENDS = ("cuda", "vulkan", "metal", "opengl", "gles", "amdgpu", "dx11", "dx12")

_LN2_MINUS_1 = math.log(2.0) - 1.0


# ----------------------------------------------------------------------------------------------
# Results
# ----------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class SweepResult:
    """One sweep of :func:`fusion_sweep` / :func:`fusion_sweep_reference`."""

    height: np.ndarray
    """(H, W) float32 h_{n+1}."""
    mean_adjustment_mm: float
    """Mean |h_{n+1} - h_n| over the active pixels (those with a slope link or a structured-light
    height), mm."""


@dataclass(frozen=True)
class FusionResult:
    """Output of :func:`fuse_height`.  Maps are ``(H, W)`` float32, mm."""

    height: np.ndarray
    """Fused height h_n after the last sweep."""
    h0: np.ndarray
    """Initial guess: block Fried integration (:func:`fried_block_start`)."""
    h_sl_filtered: np.ndarray
    """Median-filtered structured-light height (NaN in holes), the h_SL of Eq. 10."""
    sweeps: int
    """Number of sweeps performed (a sor sweep = one red and one black half-sweep)."""
    history: tuple
    """One dict per sweep n = 1..sweeps: ``{"sweep": n, "mean_adjustment_mm": mean |h_n -
    h_(n-1)|, "energy": E(h_n)}`` (E of :func:`fusion_energy`; None for sweeps skipped by
    ``energy_every``)."""
    converged: bool
    """The stop rule (mean adjustment < tol after >= min_sweeps) was met within max_sweeps."""
    method: str
    """``paper`` or ``sor``."""
    seconds: float
    """Wall time of the sweeps (device set-up and h0 excluded; see ``seconds_total``)."""
    seconds_total: float
    """Wall time of the whole call (median filter, h0, set-up, sweeps, read-back)."""
    tol_mm: float
    """Stop threshold on the mean adjustment, mm."""
    energy_start: float
    """E(h0)."""
    omega: float | None
    """Over-relaxation factor (sor), else None."""


# ----------------------------------------------------------------------------------------------
# Taichi kernels
# ----------------------------------------------------------------------------------------------

@ti.func
def _is_finite(v):
    # Bit test, not ``v != v``: Taichi compiles with fast math, which folds NaN tests away.
    return (ti.bit_cast(v, ti.i32) & 0x7F800000) != 0x7F800000


@ti.func
def _links(f):
    """Slope-link weights (E, W, N, S) of a flag byte, as 0.0 / 1.0."""
    return (ti.cast(f & _LINK_E, ti.f32), ti.cast((f >> 1) & 1, ti.f32),
            ti.cast((f >> 2) & 1, ti.f32), ti.cast((f >> 3) & 1, ti.f32))


@ti.func
def _dh_p(h: ti.template(), b: ti.template(), f, i, j):
    """Eq. 12 at padded pixel (i, j): the slope-error correction dh_P.

    With dS = w (S - S_P) and S from Eq. 14, Eq. 12 (in our frame) expands to a weighted wide
    Laplacian plus a constant: dh_P = (1/8) sum_k w_k (h_k - h) + b, h_k = h at (i, j+-2),
    (i-+2, j), b = -(chi/4) div(w S_P) (precomputed).
    """
    we, ww, wn, ws = _links(f)
    c = h[i, j]
    lap = (we * (h[i, j + 2] - c) + ww * (h[i, j - 2] - c)
           + wn * (h[i - 2, j] - c) + ws * (h[i + 2, j] - c))
    return 0.125 * lap + b[i, j], we + ww + wn + ws


@ti.func
def _paper_step(h: ti.template(), b: ti.template(), hsl: ti.template(), flags: ti.template(),
                i, j, inv_chi2):
    """Eq. 9-11: (1 - lambda) dh_P + lambda dh_SL at padded pixel (i, j)."""
    f = ti.cast(flags[i, j], ti.i32)
    dp, nl = _dh_p(h, b, f, i, j)
    d = hsl[i, j] - h[i, j]                                   # Eq. 10
    has_sl = ti.cast((f >> 4) & 1, ti.f32)
    lam = has_sl * ti.min(0.5 * d * d * inv_chi2, 0.5)        # Eq. 11; 0 in holes
    return (1.0 - lam) * dp + lam * d


@ti.func
def _kappa(q):
    """Phi''(e) at q = (e / chi)^2: the curvature of the structured-light term of the scaled
    energy (chi^2 / 4) E, (6 q - q^2) / (2 - q)^2 below q = 1 (rising from 0 to 5), 1 beyond."""
    qc = ti.min(q, 1.0)
    return ti.select(q < 1.0, (6.0 * qc - qc * qc) / ((2.0 - qc) * (2.0 - qc)), 1.0)


@ti.func
def _sor_step(h: ti.template(), b: ti.template(), hsl: ti.template(), flags: ti.template(),
              i, j, inv_chi2, omega, color):
    """Over-relaxed, curvature-safeguarded Newton step on the fusion energy at padded pixel
    (i, j); 0 unless the pixel has the colour being updated.  See :func:`fusion_sweep`."""
    f = ti.cast(flags[i, j], ti.i32)
    dp, nl = _dh_p(h, b, f, i, j)
    d = hsl[i, j] - h[i, j]
    has_sl = ti.cast((f >> 4) & 1, ti.f32)
    q = d * d * inv_chi2                                      # (dh_SL / chi)^2
    lam = has_sl * ti.min(0.5 * q, 0.5)
    grad = dp + (lam / (1.0 - lam)) * d                       # -(chi^2/4) dE/dh
    k_slope = 0.125 * nl
    curv = k_slope + has_sl * _kappa(q)                       # (chi^2/4) d2E/dh2 at h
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
    tail = 2.0 * t * t2 * (1.0 / 3.0 + t2 * (0.2 + t2 * (1.0 / 7.0 + t2 * (1.0 / 9.0 + t2 * (
        1.0 / 11.0 + t2 * (1.0 / 13.0 + t2 * (1.0 / 15.0)))))))
    return ti.select(x < 0.5, xl * xl * inv + tail, _LN2_MINUS_1 + x)


@ti.func
def _energy_px(h: ti.template(), sx: ti.template(), sy: ti.template(), hsl: ti.template(),
               flags: ti.template(), i, j, inv_2chi, inv_chi2):
    """Energy terms of padded pixel (i, j): (slope part, structured-light part)."""
    f = ti.cast(flags[i, j], ti.i32)
    wx = ti.cast((f >> 5) & 1, ti.f32)
    wy = ti.cast((f >> 6) & 1, ti.f32)
    dsx = wx * ((h[i, j + 1] - h[i, j - 1]) * inv_2chi - sx[i, j])
    dsy = wy * ((h[i - 1, j] - h[i + 1, j]) * inv_2chi - sy[i, j])
    d = hsl[i, j] - h[i, j]
    has_sl = ti.cast((f >> 4) & 1, ti.f32)
    return dsx * dsx + dsy * dsy, has_sl * 4.0 * _phi_scaled(0.5 * d * d * inv_chi2)


@ti.kernel
def _sweep_kernel(h: ti.types.ndarray(dtype=ti.f32, ndim=2),
                  b: ti.types.ndarray(dtype=ti.f32, ndim=2),
                  hsl: ti.types.ndarray(dtype=ti.f32, ndim=2),
                  flags: ti.types.ndarray(dtype=ti.u8, ndim=2),
                  sx: ti.types.ndarray(dtype=ti.f32, ndim=2),
                  sy: ti.types.ndarray(dtype=ti.f32, ndim=2),
                  out: ti.types.ndarray(dtype=ti.f32, ndim=2),
                  inv_chi2: ti.f32, inv_2chi: ti.f32, omega: ti.f32, color: ti.i32,
                  sor: ti.template(), with_energy: ti.template(),
                  per_pixel: ti.template()) -> ti.types.vector(3, ti.f64):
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
            i = r + _PAD
            j0 = t * _LANES + _PAD
            n = ti.min(_LANES, width + _PAD - j0)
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
                acc_s = 0.0
                acc_l = 0.0
                for u in range(n):
                    es, el = _energy_px(h, sx, sy, hsl, flags, i, j0 + u, inv_2chi, inv_chi2)
                    acc_s += es
                    acc_l += el
                e_slope += acc_s
                e_sl += acc_l
    return ti.Vector([total, e_slope, e_sl], dt=ti.f64)


@ti.kernel
def _energy_kernel(h: ti.types.ndarray(dtype=ti.f32, ndim=2),
                   hsl: ti.types.ndarray(dtype=ti.f32, ndim=2),
                   flags: ti.types.ndarray(dtype=ti.u8, ndim=2),
                   sx: ti.types.ndarray(dtype=ti.f32, ndim=2),
                   sy: ti.types.ndarray(dtype=ti.f32, ndim=2),
                   inv_2chi: ti.f32, inv_chi2: ti.f32,
                   per_pixel: ti.template()) -> ti.types.vector(2, ti.f64):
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
            i = r + _PAD
            j0 = t * _LANES + _PAD
            n = ti.min(_LANES, width + _PAD - j0)
            acc_s = 0.0
            acc_l = 0.0
            for u in range(n):
                es, el = _energy_px(h, sx, sy, hsl, flags, i, j0 + u, inv_2chi, inv_chi2)
                acc_s += es
                acc_l += el
            e_slope += acc_s
            e_sl += acc_l
    return ti.Vector([e_slope, e_sl], dt=ti.f64)


_MEDIAN_MAX_SIZE = 9

_BIG = 3.0e38
"""Stands for a missing value in the median's sorting network (finite: fast math may assume
that no infinities occur)."""


def _sorting_network(m: int) -> tuple:
    """Comparators (a, b), a < b, that sort m values: Batcher's odd-even merge sort on the next
    power of two, less the comparators that touch the padding (which holds the largest values
    and never moves)."""
    n = 1
    while n < m:
        n *= 2
    pairs = []
    p = 1
    while p < n:
        k = p
        while k >= 1:
            for j in range(k % p, n - k, 2 * k):
                for i in range(min(k, n - j - k)):
                    if (i + j) // (2 * p) == (i + j + k) // (2 * p) and i + j + k < m:
                        pairs.append((i + j, i + j + k))
            k //= 2
        p *= 2
    return tuple(pairs)


_NETWORKS = {size: _sorting_network(size * size) for size in range(3, _MEDIAN_MAX_SIZE + 1, 2)}


@ti.kernel
def _median_kernel(src: ti.types.ndarray(dtype=ti.f32, ndim=2),
                   out: ti.types.ndarray(dtype=ti.f32, ndim=2), size: ti.template(),
                   network: ti.template()):
    """Median of the finite values of each size x size window; ``src`` is the map padded by
    size // 2 with NaN (so that windows are truncated at the edges), ``out`` is (H, W).

    Branch-free: the window's values (missing ones as _BIG) go through a sorting network and
    the median is picked by rank, so the loop over a run of pixels vectorizes.  Non-finite
    centres are copied through (a hole stays a hole).
    """
    height, width = out.shape[0], out.shape[1]
    half = size // 2
    for r, t in ti.ndrange(height, (width + _LANES - 1) // _LANES):
        j0 = t * _LANES
        n = ti.min(_LANES, width - j0)
        res = ti.Vector([0.0] * _LANES, dt=ti.f32)
        for u in range(n):
            v = ti.Vector([0.0] * (size * size), dt=ti.f32)
            count = 0
            for k in ti.static(range(size * size)):
                w = src[r + k // size, j0 + u + k % size]
                fin = _is_finite(w)
                v[k] = ti.select(fin, w, _BIG)
                count += ti.select(fin, 1, 0)
            for a, b in ti.static(network):
                lo = ti.min(v[a], v[b])
                v[b] = ti.max(v[a], v[b])
                v[a] = lo
            m = count // 2
            upper = v[0]
            lower = v[0]
            for k in ti.static(range(1, size * size)):
                upper = ti.select(k == m, v[k], upper)
                lower = ti.select(k == m - 1, v[k], lower)
            med = ti.select(count % 2 == 1, upper, 0.5 * (lower + upper))
            centre = src[r + half, j0 + u + half]
            res[u] = ti.select(_is_finite(centre), med, centre)
        for u in range(n):
            out[r, j0 + u] = res[u]


@ti.kernel
def _fried_kernel(slopes: ti.types.ndarray(dtype=ti.f32, ndim=3),
                  usable: ti.types.ndarray(dtype=ti.u8, ndim=2),
                  hsl: ti.types.ndarray(dtype=ti.f32, ndim=2),
                  rows: ti.types.ndarray(dtype=ti.i32, ndim=1),
                  cols: ti.types.ndarray(dtype=ti.i32, ndim=1),
                  owner_r: ti.types.ndarray(dtype=ti.i32, ndim=1),
                  owner_c: ti.types.ndarray(dtype=ti.i32, ndim=1),
                  solve: ti.types.ndarray(dtype=ti.f32, ndim=2), chi: ti.f32,
                  shape_px: ti.types.ndarray(dtype=ti.f32, ndim=2),
                  stats: ti.types.ndarray(dtype=ti.f64, ndim=3),
                  bh: ti.template(), bw: ti.template()):
    """One thread per block: the Fried solve (see :func:`_fried_matrix` for the layout of the
    slope vector), the block's zero-mean shape into the pixels it owns, and its statistics."""
    for a, b in ti.ndrange(rows.shape[0], cols.shape[0]):
        r0, c0 = rows[a], cols[b]
        s = ti.Vector([0.0] * (2 * bh * bw), dt=ti.f32)       # (S_Px, S_Py) per pixel
        u = ti.Vector([0.0] * (bh * bw), dt=ti.f32)
        for k in ti.static(range(bh * bw)):
            w = ti.cast(usable[r0 + k // bw, c0 + k % bw] != 0, ti.f32)
            u[k] = w
            s[2 * k] = w * slopes[r0 + k // bw, c0 + k % bw, 0]
            s[2 * k + 1] = w * slopes[r0 + k // bw, c0 + k % bw, 1]
        n_c = ti.static((bh - 1) * (bw - 1))
        n_g = ti.static(2 * n_c + bh * (bw - 1) + (bh - 1) * bw)
        g = ti.Vector([0.0] * n_g, dt=ti.f32)
        for k in ti.static(range(n_c)):
            p00 = (k // (bw - 1)) * bw + k % (bw - 1)
            cu = ti.max(u[p00] + u[p00 + 1] + u[p00 + bw] + u[p00 + bw + 1], 1.0)
            g[k] = (s[2 * p00] + s[2 * p00 + 2] + s[2 * p00 + 2 * bw]
                    + s[2 * p00 + 2 * bw + 2]) * chi / cu
            g[n_c + k] = (s[2 * p00 + 1] + s[2 * p00 + 3] + s[2 * p00 + 2 * bw + 1]
                          + s[2 * p00 + 2 * bw + 3]) * chi / cu
        for k in ti.static(range(bh * (bw - 1))):
            p = (k // (bw - 1)) * bw + k % (bw - 1)
            g[2 * n_c + k] = (s[2 * p] + s[2 * p + 2]) * chi / ti.max(u[p] + u[p + 1], 1.0)
        for k in ti.static(range((bh - 1) * bw)):
            g[2 * n_c + bh * (bw - 1) + k] = (s[2 * k + 1] + s[2 * k + 2 * bw + 1]) * chi / \
                ti.max(u[k] + u[k + bw], 1.0)
        shape = ti.Vector([0.0] * (bh * bw), dt=ti.f32)
        for k in ti.static(range(bh * bw)):
            acc = 0.0
            for m in ti.static(range(n_g)):
                acc += solve[k, m] * g[m]
            shape[k] = acc
        mean = shape.sum() / (bh * bw)
        cnt, res = ti.f64(0.0), ti.f64(0.0)
        sum_x, sum_y, n_used = ti.f64(0.0), ti.f64(0.0), ti.f64(0.0)
        for k in ti.static(range(bh * bw)):
            r, c = r0 + k // bw, c0 + k % bw
            v = shape[k] - mean
            z = hsl[r, c]
            fin = _is_finite(z)
            cnt += ti.select(fin, 1.0, 0.0)
            res += ti.select(fin, ti.cast(z, ti.f64) - ti.cast(v, ti.f64), 0.0)
            sum_x += s[2 * k]
            sum_y += s[2 * k + 1]
            n_used += u[k]
            if owner_r[r] == a and owner_c[c] == b:
                shape_px[r, c] = v
        stats[a, b, 0] = cnt
        stats[a, b, 1] = res
        stats[a, b, 2] = sum_x
        stats[a, b, 3] = sum_y
        stats[a, b, 4] = n_used


# ----------------------------------------------------------------------------------------------
# Argument checks
# ----------------------------------------------------------------------------------------------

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
    if size % 2 == 0 or size > _MEDIAN_MAX_SIZE:
        raise ValueError(f"median_size must be odd and <= {_MEDIAN_MAX_SIZE}, got {size}")
    return size


# ----------------------------------------------------------------------------------------------
# Step 1: median-filtered structured light
# ----------------------------------------------------------------------------------------------

def median_filter_sl(h_sl, size=5) -> np.ndarray:
    """Median filter of a structured-light height map that neither spreads nor fills holes (Taichi).

    Parameters
    ----------
    h_sl : (H, W) array_like
        Structured-light height, mm; NaN (any non-finite value) marks a hole.
    size : int, optional
        Odd window side, 1 <= size <= 9.  Default 5.  ``size=1`` returns a float32 copy.

    Returns
    -------
    (H, W) float32
        At a finite pixel, the median of the finite values in the size x size window around it
        (the window truncated at the map's edges; an even count gives the mean of the two middle
        values).  Holes stay holes (their value is copied through).

    Raises
    ------
    ValueError
        If ``h_sl`` is not a non-empty (H, W) real map or ``size`` is not odd in [1, 9].

    Notes
    -----
    A sorting network over each window (missing values sorted to the end), the median picked
    by the count of finite values; branch-free, so runs of a row vectorize on CPUs.
    :func:`median_filter_sl_reference` is the numpy version.

    References
    ----------
    .. [1] Hahn, Baldwin & Duncan, Applied Optics 46 (2007), Section 3C ("median filtered
       structured light height map").
    """
    src = _check_map(h_sl, "h_sl")
    size = _check_median_size(size)
    if size == 1:
        return src.copy()
    runtime.ensure_initialized()
    half = size // 2
    padded = np.pad(src, half, constant_values=np.float32(np.nan))
    out = np.empty_like(src)
    with warnings.catch_warnings():
        # The sorting network is unrolled on purpose (140 comparators for 5 x 5).
        warnings.filterwarnings("ignore", message=".*unrolling", category=SyntaxWarning)
        _median_kernel(padded, out, size, _NETWORKS[size])
    return out


def median_filter_sl_reference(h_sl, size=5) -> np.ndarray:
    """numpy reference of :func:`median_filter_sl` (sliding windows and ``np.nanmedian``).

    Same parameters, result and errors.  Memory: size^2 float32 values per pixel; for tests.
    """
    src = _check_map(h_sl, "h_sl")
    size = _check_median_size(size)
    if size == 1:
        return src.copy()
    half = size // 2
    finite = np.isfinite(src)
    padded = np.pad(np.where(finite, src, np.nan), half, constant_values=np.nan)
    windows = np.lib.stride_tricks.sliding_window_view(padded, (size, size))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)   # all-NaN windows (only at holes)
        med = np.nanmedian(windows.reshape(src.shape + (size * size,)), axis=-1)
    return np.where(finite, med, src).astype(np.float32)


# ----------------------------------------------------------------------------------------------
# Photometric slopes (Eq. 15)
# ----------------------------------------------------------------------------------------------

def photometric_slopes(normals, valid=None):
    """Slopes S_P = (-n_x / n_z, -n_y / n_z) of Eq. 15 and where they are usable.

    Parameters
    ----------
    normals : (H, W, 3) array_like
        Normals in the DESIGN.md frame (need not be unit length).
    valid : (H, W) array_like of bool, optional
        Pixels whose normal may be used.  Default: all.

    Returns
    -------
    slopes : (H, W, 2) float32
        (dh/dx, dh/dy) with x = +col and y = -row; 0 where not usable.
    usable : (H, W) bool
        ``valid`` and finite normal and n_z > :data:`MIN_NORMAL_Z`.

    Raises
    ------
    ValueError
        If ``normals`` is not (H, W, 3) or ``valid`` is not (H, W).
    """
    n = _check_normals(normals)
    v = _check_valid(valid, n.shape[:2])
    usable = np.all(np.isfinite(n), axis=2) & (n[..., 2] > MIN_NORMAL_Z)
    if v is not None:
        usable &= v
    nz = np.where(usable, n[..., 2], np.float32(1))
    slopes = np.zeros(n.shape[:2] + (2,), np.float32)
    slopes[..., 0] = np.where(usable, -n[..., 0] / nz, 0)
    slopes[..., 1] = np.where(usable, -n[..., 1] / nz, 0)
    return slopes, usable


# ----------------------------------------------------------------------------------------------
# Step 2: Fried block start
# ----------------------------------------------------------------------------------------------

_FRIED_CACHE: dict = {}


def _fried_matrix(bh: int, bw: int) -> np.ndarray:
    """Block solve matrix M (bh*bw, n_f + n_s): block heights = M @ [g_f; g_s] (zero mean).

    g_f: the Fried cell slopes times chi, x then y, cells (r, c) row-major; cell (r, c) spans
    pixels (r..r+1, c..c+1) and, with y up = -row, models
    g_x = [(h[r, c+1] - h[r, c]) + (h[r+1, c+1] - h[r+1, c])] / 2 and
    g_y = [(h[r, c] - h[r+1, c]) + (h[r, c+1] - h[r+1, c+1])] / 2.
    g_s: Southwell edge differences, h[r, c+1] - h[r, c] (row-major over (bh, bw-1)) then
    h[r, c] - h[r+1, c] (over (bh-1, bw)).  They only fix the Fried model's waffle mode
    (-1)^(r+c), which no Fried cell sees: M = [(I - w u^T A_s) P, w u^T] with P = pinv(A_f),
    w the waffle mode without its mean and u = A_s w / |A_s w|^2 (the Fried least-squares
    solution closest to the edge differences).  Blocks one pixel thin use the edge differences
    alone.
    """
    key = (bh, bw)
    if key in _FRIED_CACHE:
        return _FRIED_CACHE[key]
    npx = bh * bw
    nc = (bh - 1) * (bw - 1)
    a_f = np.zeros((2 * nc, npx))
    k = 0
    for r in range(bh - 1):
        for c in range(bw - 1):
            p00, p01 = r * bw + c, r * bw + c + 1
            p10, p11 = (r + 1) * bw + c, (r + 1) * bw + c + 1
            a_f[k, [p01, p11]] = 0.5
            a_f[k, [p00, p10]] = -0.5
            a_f[nc + k, [p00, p01]] = 0.5
            a_f[nc + k, [p10, p11]] = -0.5
            k += 1
    n_h, n_v = bh * (bw - 1), (bh - 1) * bw
    a_s = np.zeros((n_h + n_v, npx))
    k = 0
    for r in range(bh):
        for c in range(bw - 1):
            a_s[k, r * bw + c + 1], a_s[k, r * bw + c] = 1.0, -1.0
            k += 1
    for r in range(bh - 1):
        for c in range(bw):
            a_s[k, r * bw + c], a_s[k, (r + 1) * bw + c] = 1.0, -1.0
            k += 1
    if nc:
        p_f = np.linalg.pinv(a_f)
        rr, cc = np.divmod(np.arange(npx), bw)
        w = (-1.0) ** (rr + cc)
        w -= w.mean()
        aw = a_s @ w
        u = aw / (aw @ aw)
        m = np.concatenate([(np.eye(npx) - np.outer(w, u @ a_s)) @ p_f, np.outer(w, u)], axis=1)
    else:
        m = np.concatenate([np.zeros((npx, 0)),
                            np.linalg.pinv(a_s) if len(a_s) else np.zeros((npx, 0))], axis=1)
    _FRIED_CACHE[key] = m
    return m


def _block_origins(n: int, b: int) -> np.ndarray:
    """Block starts along one axis: 0, b, 2b, ...; a last partial block is shifted back to end at
    the edge (it overlaps its neighbour, which it overwrites)."""
    starts = list(range(0, n - b + 1, b))
    if starts[-1] + b < n:
        starts.append(n - b)
    return np.asarray(starts)


def _fill_block_means(means: np.ndarray, slope_x: np.ndarray, slope_y: np.ndarray,
                      centre_x: np.ndarray, centre_y: np.ndarray) -> np.ndarray:
    """Give empty (NaN) blocks a mean height from their finite 8-neighbours, repeated until all
    are filled (a hole of blocks fills from its rim inward).

    Each neighbour A predicts mean_A + the mean of the two blocks' mean slopes times the step
    between their centres (the normals carry the height across the hole); the block takes the
    average of the predictions.  ``means``, ``slope_*`` are (nbr, nbc); ``centre_x`` (nbc,) and
    ``centre_y`` (nbr,) are the block centres in mm (y up).
    """
    m = means.copy()
    nbr, nbc = m.shape
    cx = np.broadcast_to(centre_x[None, :], m.shape)
    cy = np.broadcast_to(centre_y[:, None], m.shape)

    def shifted(a, di, dj, fill):
        return np.pad(a, 1, constant_values=fill)[1 + di:1 + di + nbr, 1 + dj:1 + dj + nbc]

    while np.isnan(m).any():
        total = np.zeros_like(m)
        count = np.zeros_like(m)
        for di in (-1, 0, 1):
            for dj in (-1, 0, 1):
                if di == 0 and dj == 0:
                    continue
                nb = shifted(m, di, dj, np.nan)
                ok = np.isfinite(nb)
                gx = 0.5 * (slope_x + shifted(slope_x, di, dj, 0.0))
                gy = 0.5 * (slope_y + shifted(slope_y, di, dj, 0.0))
                step = gx * (cx - shifted(cx, di, dj, 0.0)) + gy * (cy - shifted(cy, di, dj, 0.0))
                total += np.where(ok, nb + step, 0)
                count += ok
        fill = np.isnan(m) & (count > 0)
        m[fill] = total[fill] / count[fill]
    return m


def fried_block_start(normals, h_sl_filtered, pitch_mm, block=4, *, valid=None) -> np.ndarray:
    """Initial guess h0: block-wise Fried integration of the normals, centred on structured light.

    Parameters
    ----------
    normals : (H, W, 3) array_like
        Photometric normals (DESIGN.md frame).
    h_sl_filtered : (H, W) array_like
        Median-filtered structured-light height, mm, NaN in holes.
    pitch_mm : float
        Lateral sampling chi, mm.
    block : int, optional
        Block side, >= 2.  Default 4 (the paper's).
    valid : (H, W) array_like of bool, optional
        Pixels whose normal may be used (see :func:`photometric_slopes`).

    Returns
    -------
    (H, W) float32
        h0, mm.

    Raises
    ------
    ValueError
        Bad shapes, ``pitch_mm`` not positive, ``block`` < 2, or no finite structured light.

    Notes
    -----
    Discretization (Fried 1977): heights live on the pixels, the slopes of Eq. 15 at the pixels
    too.  Each 2x2 cell (r..r+1, c..c+1) gets the slope g = mean of S_P over its usable corners
    (0 if none), and the Fried model g_x = [h(r, c+1) - h(r, c) + h(r+1, c+1) - h(r+1, c)] /
    (2 chi), g_y = [h(r, c) - h(r+1, c) + h(r, c+1) - h(r+1, c+1)] / (2 chi) (y up).  Per block
    of block x block pixels the heights are the least-squares solution of the Fried model (a
    fixed matrix for all blocks).  The model does not see piston or the waffle mode (-1)^(r+c);
    piston is set so that the block's mean over its pixels with structured light equals the mean
    of ``h_sl_filtered`` there (the block's mean is its structured-light mean when the block has
    no hole), and the waffle amplitude is the one that best fits the Southwell edge
    differences h(r, c+1) - h(r, c) = chi (S_Px(r, c) + S_Px(r, c+1)) / 2 (and likewise in y).
    Blocks without structured light take the means of their neighbours carried over by the
    blocks' mean slopes, propagated inward.  Blocks tile from the top-left; a partial last block
    row/column is shifted back to end at the edge and owns the overlap with its neighbour.
    Exact (to rounding) for any quadratic surface with exact slopes and exact structured light,
    holes included: the corner average is then the exact cell-centre slope, the edge average
    the exact difference quotient, and the mean slopes of two blocks carry the exact difference
    of their means.

    One Taichi thread per block solves it (float32, sums in float64); the block-mean
    propagation runs on the host over the small block grid.
    :func:`fried_block_start_reference` is the numpy version (float64).

    References
    ----------
    .. [1] D. L. Fried, "Least-square fitting a wave-front distortion estimate to an array of
       phase-difference measurements", JOSA 67(3) (1977) 370-375.
    .. [2] Hahn, Baldwin & Duncan, Applied Optics 46 (2007), Section 3C.
    """
    return _fried_start(_fried_prepare(normals, h_sl_filtered, pitch_mm, block, valid))


def _fried_start(prep: "_FriedPrep") -> np.ndarray:
    """The Taichi path of :func:`fried_block_start` on checked inputs."""
    if prep.bh < 2 or prep.bw < 2:           # a map one pixel thin: no Fried cells
        return _fried_start_reference(prep)
    runtime.ensure_initialized()
    nbr, nbc = len(prep.rows), len(prep.cols)
    shape_px = np.zeros(prep.hsl.shape, np.float32)
    stats = np.zeros((nbr, nbc, 5), np.float64)
    with warnings.catch_warnings():
        # The per-block solve is unrolled on purpose (a fixed 16 x 42 matrix for 4 x 4 blocks).
        warnings.filterwarnings("ignore", message=".*unrolling", category=SyntaxWarning)
        _fried_kernel(prep.slopes, prep.usable.view(np.uint8), prep.hsl,
                      prep.rows.astype(np.int32), prep.cols.astype(np.int32),
                      prep.owner_r.astype(np.int32), prep.owner_c.astype(np.int32),
                      _fried_matrix(prep.bh, prep.bw).astype(np.float32), prep.chi, shape_px,
                      stats, prep.bh, prep.bw)
    return _finish_h0(prep, shape_px, stats)


def fried_block_start_reference(normals, h_sl_filtered, pitch_mm, block=4, *,
                                valid=None) -> np.ndarray:
    """numpy reference of :func:`fried_block_start` (float64; same parameters, result, errors)."""
    return _fried_start_reference(_fried_prepare(normals, h_sl_filtered, pitch_mm, block, valid))


def _fried_start_reference(prep: "_FriedPrep") -> np.ndarray:
    chi, bh, bw, rows, cols = prep.chi, prep.bh, prep.bw, prep.rows, prep.cols
    nbr, nbc = len(rows), len(cols)
    # Cell slopes: mean over the usable corners; edge slopes: mean over the usable ends.
    s = np.where(prep.usable[..., None], prep.slopes.astype(np.float64), 0.0)
    u = prep.usable.astype(np.float64)
    cs = s[:-1, :-1] + s[:-1, 1:] + s[1:, :-1] + s[1:, 1:]
    cu = u[:-1, :-1] + u[:-1, 1:] + u[1:, :-1] + u[1:, 1:]
    cell = cs / np.maximum(cu, 1.0)[..., None] * chi            # (H-1, W-1, 2), mm
    edge_h = (s[:, :-1, 0] + s[:, 1:, 0]) / np.maximum(u[:, :-1] + u[:, 1:], 1.0) * chi
    edge_v = (s[:-1, :, 1] + s[1:, :, 1]) / np.maximum(u[:-1, :] + u[1:, :], 1.0) * chi

    def gather(a, nr, nc):
        """(nbr, nbc, nr * nc): the nr x nc sub-array of ``a`` at every block's origin."""
        ri = rows[:, None, None, None] + np.arange(nr)[None, None, :, None]
        ci = cols[None, :, None, None] + np.arange(nc)[None, None, None, :]
        return a[ri, ci].reshape(nbr, nbc, nr * nc)

    parts = []
    if bh > 1 and bw > 1:
        parts += [gather(cell[..., 0], bh - 1, bw - 1), gather(cell[..., 1], bh - 1, bw - 1)]
    if bw > 1:
        parts.append(gather(edge_h, bh, bw - 1))
    if bh > 1:
        parts.append(gather(edge_v, bh - 1, bw))
    if parts:
        shape = np.concatenate(parts, axis=2) @ _fried_matrix(bh, bw).T   # (nbr, nbc, bh*bw)
    else:
        shape = np.zeros((nbr, nbc, 1))
    shape -= shape.mean(axis=2, keepdims=True)

    finite = np.isfinite(prep.hsl)
    ok = gather(finite, bh, bw)
    vals = gather(np.where(finite, prep.hsl.astype(np.float64), 0.0), bh, bw)
    stats = np.stack([ok.sum(axis=2), np.where(ok, vals - shape, 0.0).sum(axis=2),
                      gather(s[..., 0], bh, bw).sum(axis=2), gather(s[..., 1], bh, bw).sum(axis=2),
                      gather(u, bh, bw).sum(axis=2)], axis=2)

    # Assemble in order, so that a shifted last block overwrites (owns) the overlap.
    blocks = shape.reshape(nbr, nbc, bh, bw)
    shape_px = np.empty(prep.hsl.shape, np.float64)
    last_c = nbc - 1
    col_idx = cols[:last_c, None] + np.arange(bw)[None, :]         # (last_c, bw), disjoint
    for a, r0 in enumerate(rows):
        shape_px[r0:r0 + bh, col_idx] = blocks[a, :last_c].transpose(1, 0, 2)
        c0 = cols[last_c]
        shape_px[r0:r0 + bh, c0:c0 + bw] = blocks[a, last_c]
    return _finish_h0(prep, shape_px, stats)


@dataclass(frozen=True)
class _FriedPrep:
    slopes: np.ndarray      # (H, W, 2) float32, 0 where not usable
    usable: np.ndarray      # (H, W) bool
    hsl: np.ndarray         # (H, W) float32, NaN in holes
    chi: float
    bh: int                 # block shape (block, clipped to the map)
    bw: int
    rows: np.ndarray        # block origins
    cols: np.ndarray
    owner_r: np.ndarray     # (H,) block row owning each pixel row
    owner_c: np.ndarray     # (W,)


def _fried_prepare(normals, h_sl_filtered, pitch_mm, block, valid, slopes=None,
                   usable=None) -> _FriedPrep:
    """Checked inputs of the Fried start (``slopes, usable`` of :func:`photometric_slopes` may
    be passed in when already known)."""
    n = _check_normals(normals)
    height, width = n.shape[:2]
    hsl = _check_map(h_sl_filtered, "h_sl_filtered", (height, width))
    chi = _check_pitch(pitch_mm)
    block = _check_int(block, "block", 2)
    if slopes is None:
        slopes, usable = photometric_slopes(n, valid)
    finite = np.isfinite(hsl)
    if not finite.any():
        raise ValueError("h_sl_filtered has no finite value: the block means need structured "
                         "light somewhere")
    bh, bw = min(block, height), min(block, width)
    rows, cols = _block_origins(height, bh), _block_origins(width, bw)
    return _FriedPrep(
        slopes=slopes, usable=usable, hsl=np.where(finite, hsl, np.float32(np.nan)), chi=chi,
        bh=bh, bw=bw, rows=rows, cols=cols,
        owner_r=np.searchsorted(rows, np.arange(height), side="right") - 1,
        owner_c=np.searchsorted(cols, np.arange(width), side="right") - 1)


def _finish_h0(prep: _FriedPrep, shape_px: np.ndarray, stats: np.ndarray) -> np.ndarray:
    """h0 = block shape + block offset.  ``stats`` (nbr, nbc, 5): count of finite structured
    light, sum of (h_SL - shape) over it, sums of S_Px and S_Py and count of usable normals."""
    cnt, res, sum_x, sum_y, n_used = np.moveaxis(stats, 2, 0)
    with np.errstate(invalid="ignore", divide="ignore"):
        means = np.where(cnt > 0, res / cnt, np.nan)
    n_used = np.maximum(n_used, 1)
    means = _fill_block_means(means, sum_x / n_used, sum_y / n_used,
                              (prep.cols + (prep.bw - 1) / 2) * prep.chi,
                              -(prep.rows + (prep.bh - 1) / 2) * prep.chi)
    h0 = shape_px + means[prep.owner_r[:, None], prep.owner_c[None, :]]
    return h0.astype(np.float32)


# ----------------------------------------------------------------------------------------------
# Steps 3-4: the energy, the sweeps and their numpy references
# ----------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class _Problem:
    """Checked inputs of a sweep, float32, C-contiguous."""

    slopes: np.ndarray     # (H, W, 2) S_P, 0 where not usable
    usable: np.ndarray     # (H, W) bool
    h_sl: np.ndarray       # (H, W) float32, NaN in holes
    chi: float


def _problem(normals, h_sl, pitch_mm, valid) -> _Problem:
    n = _check_normals(normals)
    hsl = _check_map(h_sl, "h_sl", n.shape[:2])
    chi = _check_pitch(pitch_mm)
    slopes, usable = photometric_slopes(n, valid)
    hsl = np.where(np.isfinite(hsl), hsl, np.float32(np.nan)).astype(np.float32)
    return _Problem(slopes=slopes, usable=usable, h_sl=hsl, chi=chi)


def _slope_weights(usable: np.ndarray):
    """Where the x and y slope terms exist: usable normal and the central difference inside."""
    wx = usable.copy()
    wx[:, 0] = wx[:, -1] = False
    wy = usable.copy()
    wy[0, :] = wy[-1, :] = False
    return wx, wy


def _links_np(wx: np.ndarray, wy: np.ndarray):
    """Link weights (E, W, N, S) per pixel, float64 (see the flag bits)."""
    px = np.pad(wx.astype(np.float64), 1)
    py = np.pad(wy.astype(np.float64), 1)
    return px[1:-1, 2:], px[1:-1, :-2], py[:-2, 1:-1], py[2:, 1:-1]


def _phi_scaled_np(x: np.ndarray) -> np.ndarray:
    """float64 twin of :func:`_phi_scaled`."""
    xl = np.minimum(x, 0.5)
    return np.where(x < 0.5, -np.log1p(-xl) - xl, _LN2_MINUS_1 + x)


def fusion_energy(height, normals, h_sl, pitch_mm, valid=None) -> float:
    """The energy whose stationary point is the fixed point of the paper's update (numpy, float64).

    ``E(h) = sum_x w_x (S_x - S_Px)^2 + sum_y w_y (S_y - S_Py)^2
    + (4 / chi^2) sum_{h_SL finite} Phi(h - h_SL)``, dimensionless, with S from Eq. 14, S_P from
    Eq. 15, the weights w of the slope terms as in the module notes, and
    ``Phi(e) = chi^2 [-ln(1 - x) - x]``, x = e^2 / (2 chi^2), for |e| < chi;
    ``Phi(e) = chi^2 (ln 2 - 1/2) + (e^2 - chi^2) / 2`` beyond.

    Parameters
    ----------
    height : (H, W) array_like
        The surface h, mm.
    normals : (H, W, 3) array_like
        Photometric normals.
    h_sl : (H, W) array_like
        (Median-filtered) structured-light height, mm, NaN in holes.
    pitch_mm : float
        chi, mm.
    valid : (H, W) array_like of bool, optional
        Usable normals (see :func:`photometric_slopes`).

    Returns
    -------
    float

    Raises
    ------
    ValueError
        Bad shapes or pitch.

    Notes
    -----
    Why this energy: the slope part's gradient is dE_S/dh = -(4 / chi^2) dh_P with dh_P of Eq. 12
    (in our frame), and Phi was built so that (4 / chi^2) Phi'(e) = (4 / chi^2) lambda /
    (1 - lambda) e with lambda of Eq. 11.  Then the paper's update (Eq. 9) is exactly
    ``h_(n+1) - h_n = -(1 - lambda) (chi^2 / 4) dE/dh``, a diagonally preconditioned gradient
    step on E: it descends E, and its fixed points are the stationary points of E.  E is convex
    (Phi'' >= 0).  Phi is quartic near 0 (Phi ~ e^4 / (8 chi^2)) and quadratic beyond chi: the
    structured light pulls hard on gross errors and barely at all within a pixel pitch, where
    the normals decide.
    """
    p = _problem(normals, h_sl, pitch_mm, valid)
    h = _check_map(height, "height", p.usable.shape).astype(np.float64)
    chi = p.chi
    wx, wy = _slope_weights(p.usable)
    sx = np.zeros_like(h)
    sy = np.zeros_like(h)
    sx[:, 1:-1] = (h[:, 2:] - h[:, :-2]) / (2 * chi)
    sy[1:-1, :] = (h[:-2, :] - h[2:, :]) / (2 * chi)
    dsx = np.where(wx, sx - p.slopes[..., 0], 0.0)
    dsy = np.where(wy, sy - p.slopes[..., 1], 0.0)
    has = np.isfinite(p.h_sl)
    e = np.where(has, h - p.h_sl, 0.0)
    x = e * e / (2 * chi * chi)
    return float(np.sum(dsx ** 2) + np.sum(dsy ** 2) + 4.0 * np.sum(np.where(has,
                                                                             _phi_scaled_np(x), 0)))


def _kappa_np(q: np.ndarray) -> np.ndarray:
    """float64 twin of :func:`_kappa`."""
    qc = np.minimum(q, 1.0)
    return np.where(q < 1, (6 * qc - qc * qc) / (2 - qc) ** 2, 1.0)


def _reference_terms(h: np.ndarray, p: _Problem):
    """dh_P (Eq. 12-14), the number of links, dh_SL and the has-SL mask, float64."""
    chi = p.chi
    wx, wy = _slope_weights(p.usable)
    sx = np.zeros_like(h)
    sy = np.zeros_like(h)
    sx[:, 1:-1] = (h[:, 2:] - h[:, :-2]) / (2 * chi)                  # Eq. 14, x = +col
    sy[1:-1, :] = (h[:-2, :] - h[2:, :]) / (2 * chi)                  # Eq. 14, y = -row
    dsx = np.pad(np.where(wx, sx - p.slopes[..., 0], 0.0), 1)        # Eq. 13, 0 outside
    dsy = np.pad(np.where(wy, sy - p.slopes[..., 1], 0.0), 1)
    # Eq. 12 in our frame: x+1 -> col+1, y+1 -> row-1.
    dh_p = (chi / 4) * (dsx[1:-1, 2:] - dsx[1:-1, :-2] + dsy[:-2, 1:-1] - dsy[2:, 1:-1])
    n_links = sum(_links_np(wx, wy))
    has = np.isfinite(p.h_sl)
    d_sl = np.where(has, p.h_sl - h, 0.0)                             # Eq. 10
    return dh_p, n_links, d_sl, has


def fusion_sweep_reference(height, normals, h_sl, pitch_mm, valid=None, *, method="paper",
                           omega=DEFAULT_OMEGA) -> SweepResult:
    """numpy reference of one sweep, written from Eq. 9-15 directly (float64 inside).

    Same parameters and result as :func:`fusion_sweep`.
    """
    method = _check_method(method)
    omega = _check_omega(omega)
    p = _problem(normals, h_sl, pitch_mm, valid)
    h = _check_map(height, "height", p.usable.shape).astype(np.float64)
    chi = p.chi
    _, n_links, _, has = _reference_terms(h, p)
    active = (n_links > 0) | has
    h_in = h.copy()
    if method == "paper":
        dh_p, _, d_sl, has = _reference_terms(h, p)
        lam = np.where(has, np.minimum((d_sl / chi) ** 2 / 2, 0.5), 0.0)   # Eq. 11
        h = h + (1 - lam) * dh_p + lam * d_sl                              # Eq. 9
    else:
        rows, cols = np.indices(h.shape)
        colour = ((rows // 2) + (cols // 2)) % 2
        for c in (0, 1):
            dh_p, n_links, d_sl, has = _reference_terms(h, p)
            q = (d_sl / chi) ** 2
            lam = np.where(has, np.minimum(q / 2, 0.5), 0.0)
            grad = dh_p + lam / (1 - lam) * d_sl
            k_slope = n_links / 8
            curv = k_slope + np.where(has, _kappa_np(q), 0.0)
            trial = omega * grad / np.maximum(curv, 1e-30)
            d2 = d_sl - trial
            q2 = (d2 / chi) ** 2
            q_hi = np.maximum(q, q2)
            q_lo = np.where(d_sl * d2 < 0, 0.0, np.minimum(q, q2))
            k_max = np.where(q_hi < 1, _kappa_np(q_hi), np.where(q_lo < 1, 5.0, 1.0))
            bound = k_slope + np.where(has, k_max, 0.0)
            ok = (colour == c) & (curv > 1e-20)
            h = h + np.where(ok, omega * grad / np.where(ok, bound, 1.0), 0.0)
    n_active = int(active.sum())
    mean = float(np.abs(h - h_in)[active].sum() / n_active) if n_active else 0.0
    return SweepResult(height=h.astype(np.float32), mean_adjustment_mm=mean)


class _Solver:
    """Device buffers of one fusion problem, allocated once; :meth:`sweep` launches kernels.

    All buffers are padded by ``_PAD`` pixels (halo zero, never written), so the stencils need
    no border tests: absent links have weight 0.
    """

    def __init__(self, h_start: np.ndarray, p: _Problem, per_pixel: bool | None = None):
        info = runtime.ensure_initialized()
        # One thread per pixel on GPU backends, runs of _LANES pixels on CPU backends (the tests
        # run both on the CPU).
        self.per_pixel = info.backend in _GPU_BACKENDS if per_pixel is None else bool(per_pixel)
        self.shape = h_start.shape
        height, width = self.shape
        chi = p.chi
        self.inv_chi2 = float(1.0 / (chi * chi))
        self.inv_2chi = float(0.5 / chi)

        wx, wy = _slope_weights(p.usable)
        le, lw, ln, ls = _links_np(wx, wy)
        has = np.isfinite(p.h_sl)
        flags = (le * _LINK_E + lw * _LINK_W + ln * _LINK_N + ls * _LINK_S).astype(np.uint8)
        flags |= np.where(has, _HAS_SL, 0).astype(np.uint8)
        flags |= np.where(wx, _OWN_X, 0).astype(np.uint8)
        flags |= np.where(wy, _OWN_Y, 0).astype(np.uint8)
        self.n_active = int(np.count_nonzero(flags & _ACTIVE))
        # b = -(chi/4) div(w S_P): the constant part of dh_P (see _dh_p).
        spx = np.pad(np.where(wx, p.slopes[..., 0].astype(np.float64), 0.0), 1)
        spy = np.pad(np.where(wy, p.slopes[..., 1].astype(np.float64), 0.0), 1)
        b = (chi / 4) * (-spx[1:-1, 2:] + spx[1:-1, :-2] - spy[:-2, 1:-1] + spy[2:, 1:-1])

        def dev(a, dtype, ti_dtype):
            padded = np.zeros((height + 2 * _PAD, width + 2 * _PAD), dtype)
            padded[_PAD:-_PAD, _PAD:-_PAD] = a
            arr = ti.ndarray(dtype=ti_dtype, shape=padded.shape)
            arr.from_numpy(padded)
            return arr

        self.flags = dev(flags, np.uint8, ti.u8)
        self.b = dev(b, np.float32, ti.f32)
        self.hsl = dev(np.where(has, p.h_sl, 0), np.float32, ti.f32)
        self.sx = dev(spx[1:-1, 1:-1], np.float32, ti.f32)
        self.sy = dev(spy[1:-1, 1:-1], np.float32, ti.f32)
        self.h = dev(h_start, np.float32, ti.f32)
        self.h_next = dev(h_start, np.float32, ti.f32)

    def _launch(self, src, dst, sor: bool, omega: float, colour: int, with_energy: bool):
        return _sweep_kernel(src, self.b, self.hsl, self.flags, self.sx, self.sy, dst,
                             self.inv_chi2, self.inv_2chi, omega, colour, sor, with_energy,
                             self.per_pixel)

    def sweep(self, method: str, omega: float = DEFAULT_OMEGA, with_energy: bool = False):
        """One sweep.  Returns (sum |adjustment| in mm, E of the input or None)."""
        if method == "paper":
            out = self._launch(self.h, self.h_next, False, 0.0, 0, with_energy)
            self.h, self.h_next = self.h_next, self.h
            total = float(out[0])
        else:
            # Red into h_next (black copied), then black back into h: no buffer is read and
            # written by the same launch.
            out = self._launch(self.h, self.h_next, True, omega, 0, with_energy)
            out2 = self._launch(self.h_next, self.h, True, omega, 1, False)
            total = float(out[0]) + float(out2[0])
        energy = float(out[1] + out[2]) if with_energy else None
        return total, energy

    def energy(self) -> float:
        out = _energy_kernel(self.h, self.hsl, self.flags, self.sx, self.sy, self.inv_2chi,
                             self.inv_chi2, self.per_pixel)
        return float(out[0] + out[1])

    def height(self) -> np.ndarray:
        return np.ascontiguousarray(self.h.to_numpy()[_PAD:-_PAD, _PAD:-_PAD])


def fusion_sweep(height, normals, h_sl, pitch_mm, valid=None, *, method="paper",
                 omega=DEFAULT_OMEGA) -> SweepResult:
    """One fusion sweep h_n -> h_(n+1) (Taichi kernel).

    Parameters
    ----------
    height : (H, W) array_like
        h_n, mm.
    normals : (H, W, 3) array_like
        Photometric normals (DESIGN.md frame), giving S_P of Eq. 15.
    h_sl : (H, W) array_like
        Structured-light height h_SL of Eq. 10 (already median filtered), mm, NaN in holes.
    pitch_mm : float
        chi, mm.
    valid : (H, W) array_like of bool, optional
        Usable normals (see :func:`photometric_slopes`).
    method : {"paper", "sor"}
        ``paper``: Eq. 9 at every pixel from h_n (Jacobi).  ``sor``: one red and one black
        half-sweep of nonlinear SOR (see Notes).
    omega : float
        Over-relaxation factor of ``sor``, in (0, 2).

    Returns
    -------
    SweepResult

    Raises
    ------
    ValueError
        Bad shapes, pitch, method or omega.

    Notes
    -----
    ``paper``: with dh_SL = h_SL - h_n (Eq. 10), lambda = min((dh_SL / chi)^2 / 2, 1/2), 0 in
    holes (Eq. 11, with |dh_SL|), dh_P of Eq. 12 in our frame (module notes),
    h_(n+1) = h_n + (1 - lambda) dh_P + lambda dh_SL (Eq. 9), all pixels from h_n.  Only the
    slope terms inside the map count (zero-flux border).

    ``sor``: pixels are coloured (r // 2 + c // 2) mod 2; the stencil of Eq. 12-14 couples a
    pixel only to (r, c +- 2) and (r +- 2, c), always of the other colour, so a colour is
    updated in parallel as a Gauss-Seidel step (red from h_n, then black from the new red).
    Each pixel takes an over-relaxed Newton step on the energy E of :func:`fusion_energy` in
    its own height, h += omega G / K, with

    * G = dh_P + lambda / (1 - lambda) dh_SL = -(chi^2 / 4) dE/dh (G = 0 exactly where the
      paper's step (1 - lambda) G is 0, so both methods have the same fixed points);
    * K = n_links / 8 + max kappa, the largest curvature (chi^2 / 4) d2E/dh2 between h and the
      plain step h + omega G / K_0 (K_0 the curvature at h), with the structured-light part
      kappa(q) = (6 q - q^2) / (2 - q)^2 for q = (dh_SL / chi)^2 < 1, 1 beyond, 0 in holes.

    K majorizes the curvature along the step, so each update lowers E for any omega in (0, 2)
    and the sweep is monotone in E like the paper's; without the safeguard, steps that push
    |dh_SL| up toward chi (where kappa reaches 5) overshoot, and omega > ~1.8 oscillates.
    """
    method = _check_method(method)
    omega = _check_omega(omega)
    p = _problem(normals, h_sl, pitch_mm, valid)
    h = _check_map(height, "height", p.usable.shape)
    solver = _Solver(h, p)
    total, _ = solver.sweep(method, omega)
    mean = total / solver.n_active if solver.n_active else 0.0
    return SweepResult(height=solver.height(), mean_adjustment_mm=mean)


# ----------------------------------------------------------------------------------------------
# The whole fusion
# ----------------------------------------------------------------------------------------------

def fuse_height(normals, h_sl, pitch_mm, valid=None, *, method="paper", min_sweeps=10,
                max_sweeps=2000, tol=None, median_size=5, block=4, omega=DEFAULT_OMEGA,
                energy_every=1) -> FusionResult:
    """Fuse photometric normals and structured-light height into one surface (Eq. 9-15).

    Parameters
    ----------
    normals : (H, W, 3) array_like
        Photometric normals (DESIGN.md frame: x = +col, y = -row, z toward the camera).
    h_sl : (H, W) array_like
        Structured-light height, mm, NaN in holes.
    pitch_mm : float
        chi, the lateral sampling on the object, mm.
    valid : (H, W) array_like of bool, optional
        Pixels whose normal may be used (also needs n_z > :data:`MIN_NORMAL_Z`).  Default: all.
    method : {"paper", "sor"}
        The paper's Jacobi sweep, or red-black nonlinear SOR on the same energy (faster).
    min_sweeps : int
        Sweeps before the stop rule may end the loop (paper: 10).
    max_sweeps : int
        Cap on the sweeps, >= max(min_sweeps, 1).
    tol : float, optional
        Stop when the mean |adjustment| of a sweep is below this, mm.  Default chi / 100 (the
        paper's).  Float32 heights put a floor near 1e-7 |h| under the adjustments.
    median_size : int
        Window of the structured-light median filter (:func:`median_filter_sl`); 1 = none.
    block : int
        Block side of the Fried start (:func:`fried_block_start`).
    omega : float
        Over-relaxation factor of ``sor``.
    energy_every : int
        Record E(h_n) in the history every this many sweeps (and after the last); 0: only after
        the last.  Computing it costs about half a paper sweep on a CPU.

    Returns
    -------
    FusionResult

    Raises
    ------
    ValueError
        Bad shapes or options, or ``h_sl`` without a finite value.

    Notes
    -----
    The paper's method is a preconditioned gradient descent on the convex energy E of
    :func:`fusion_energy`; ``sor`` is a nonlinear Gauss-Seidel on E with over-relaxation
    (:func:`fusion_sweep`).  "The same surface" is the minimizer of E, which both approach; the
    stop rule (mean adjustment < tol after ``min_sweeps``) is the same for both.  A Jacobi
    sweep's adjustment is small when the error is smooth, so the paper's rule stops it farther
    from the minimizer than SOR, which converges in far fewer sweeps.  Pixels with neither a
    slope link nor structured light keep h0 and do not count in the mean adjustment.

    Measured on the 256 x 256 test sphere (chi = 0.1 mm): with the paper's rule both stop after
    10 sweeps, the paper's at 9.4 um RMS from the truth (structured light: 31 um), SOR's at
    8.8 um, which is the minimizer's error (paper: 2.6 um RMS from the minimizer, SOR: 0.16 um);
    to come within 0.01 um of the minimizer the paper's sweep needs ~350 sweeps, SOR 19.  ``scripts/bench_fusion.py`` measures the 2448 x 2048 case.

    References
    ----------
    .. [1] Hahn, Baldwin & Duncan, Applied Optics 46 (2007), Section 3C, Eq. 9-15.
    """
    t_all = time.perf_counter()
    method = _check_method(method)
    omega = _check_omega(omega)
    min_sweeps = _check_int(min_sweeps, "min_sweeps", 0)
    max_sweeps = _check_int(max_sweeps, "max_sweeps", max(min_sweeps, 1))
    median_size = _check_median_size(median_size)
    block = _check_int(block, "block", 2)
    energy_every = _check_int(energy_every, "energy_every", 0)
    p = _problem(normals, h_sl, pitch_mm, valid)
    chi = p.chi
    if tol is None:
        tol = chi / 100
    tol = float(tol)
    if not (np.isfinite(tol) and tol > 0):
        raise ValueError(f"tol must be positive and finite, got {tol}")
    if not np.isfinite(p.h_sl).any():
        raise ValueError("h_sl has no finite value")

    h_sl_f = median_filter_sl(p.h_sl, median_size)
    h0 = _fried_start(_fried_prepare(normals, h_sl_f, chi, block, valid, p.slopes, p.usable))
    pf = _Problem(slopes=p.slopes, usable=p.usable, h_sl=h_sl_f, chi=chi)
    solver = _Solver(h0, pf)
    n_active = max(solver.n_active, 1)

    def wants_energy(n):            # record E(h_n)?
        return energy_every > 0 and n % energy_every == 0

    history = []
    energy_start = None if wants_energy(0) else solver.energy()   # else from the first sweep
    converged = False
    runtime.sync()
    t0 = time.perf_counter()
    for n in range(1, max_sweeps + 1):
        total, e_prev = solver.sweep(method, omega, with_energy=wants_energy(n - 1))
        if e_prev is not None:                     # E(h_(n-1)), computed by this sweep
            if n == 1:
                energy_start = e_prev
            else:
                history[-1]["energy"] = e_prev
        mean = total / n_active
        history.append({"sweep": n, "mean_adjustment_mm": mean, "energy": None})
        if n >= min_sweeps and mean < tol:
            converged = True
            break
    history[-1]["energy"] = solver.energy()
    runtime.sync()
    seconds = time.perf_counter() - t0
    height = solver.height()
    return FusionResult(
        height=height, h0=h0, h_sl_filtered=h_sl_f, sweeps=len(history), history=tuple(history),
        converged=converged, method=method, seconds=seconds,
        seconds_total=time.perf_counter() - t_all, tol_mm=tol, energy_start=energy_start,
        omega=omega if method == "sor" else None)
