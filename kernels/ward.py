"""Ward BRDF photometric stereo (paper Eq. 4-5): BRDF fit, normal search and their alternation.

Public functions take and return numpy arrays; the Taichi kernels and their launch helpers are
private.

Stack layout: ``images`` is ``(K, H, W)`` (one corrected image per light), ``lights`` is ``(K, 3)``
unit vectors in the DESIGN.md world frame (x = +column, y = -row, z toward the camera), pointing
from the surface toward the source.  The camera is telecentric: V = (0, 0, 1) at every pixel.
Outputs are per pixel, ``(H, W)`` or ``(H, W, 3)``.

Intensities are the pipeline's corrected, reflectance-normalized intensities I = pi f max(0, n.L)
(a Lambertian of albedo rho facing the light reads rho), so the model of one observation is

    I = (rho_L + rho_s exp(-tan^2 d / beta^2) / (4 beta^2 sqrt(cos_i cos_r))) cos_i,

for cos_i = n.L > 0 (else 0); the lobe is 0 where n.H <= 0.  H = L + V (unnormalized),
tan^2 d = |H x n|^2 / (H.n)^2, cos_r = n_z; both cosines are clamped to >= MIN_COS (1e-3) inside
the square root.  This is :func:`kernels.brdf.ward_shading`.

Public functions:

* :func:`ward_photometric_stereo`: the alternation of the paper (BRDF fit with the normals
  fixed, normal search with the BRDF fixed), with a profiled fit and a start scan;
* :func:`fit_ward_brdf`: (rho_L, rho_s, beta) by bounded Levenberg-Marquardt (Taichi reduction,
  host LM in float64), with uncertainties and a lobe-detection verdict;
* :func:`ward_normal_search` (Taichi) and :func:`ward_normal_search_reference` (numpy): per-pixel
  normals by a hemisphere grid and LM in slope coordinates;
* :func:`ward_intensity`, :func:`hemisphere_grid`: the numpy model and the search grid.

``mode="global"`` is the paper's BRDF, constant over the object; ``mode="per_pixel"`` gives every
pixel its own diffuse coefficient (solved in closed form) with a global lobe.
"""

# No ``from __future__ import annotations``: Taichi reads the kernels' annotations as objects.
import math
from dataclasses import dataclass

import numpy as np
import taichi as ti

from kernels import runtime
from kernels._checks import _as_real_array, _check_light_matrix
from kernels.brdf import MIN_COS

__all__ = [
    "BETA_BOUNDS",
    "BETA_GRID",
    "FIT_MAX_PIXELS",
    "GN_STEPS",
    "GRID_MAX_TILT_DEG",
    "GRID_SIZE",
    "LOBE_MIN_IMPROVEMENT",
    "LOBE_SIGMAS",
    "MAX_TILT_DEG",
    "MIN_OBSERVATIONS",
    "MODES",
    "PROFILE_STEPS",
    "WardFit",
    "WardNormals",
    "WardResult",
    "fit_ward_brdf",
    "hemisphere_grid",
    "ward_intensity",
    "ward_normal_search",
    "ward_normal_search_reference",
    "ward_photometric_stereo",
]

MODES = ("global", "per_pixel")
"""``global``: rho_L, rho_s, beta constant over the object (the paper).  ``per_pixel``: the diffuse
coefficient is per pixel (solved in closed form), rho_s and beta global (beyond the paper)."""

GRID_SIZE = 640
"""Directions of the normal search's coarse grid (spherical Fibonacci points on the cap of polar
radius GRID_MAX_TILT_DEG, about 5 deg apart).  On the noise-free Ward sphere of the tests
(rho_s = 0.15, beta = 0.25, the paper's ring of 12 lights) 384 directions leave 2 of 2480
pixels in a wrong basin, 640 none."""
GRID_MAX_TILT_DEG = 80.0
"""Largest tilt of a grid direction (deg)."""
GN_STEPS = 8
"""Levenberg-Marquardt steps in slope coordinates after the grid."""
MAX_TILT_DEG = 88.0
"""The refinement keeps tilt <= this (deg): slopes are clipped to tan(MAX_TILT_DEG)."""
PROFILE_STEPS = 4
"""LM steps that re-optimize each pixel's normal for every trial BRDF in the alternation's fit
(0: normals fixed, the paper's plain alternation)."""
MIN_OBSERVATIONS = 3
"""Fewest usable observations for a pixel to be searched and fitted (as the Lambertian step)."""

BETA_GRID = tuple(float(b) for b in np.geomspace(0.05, 0.6, 16))
"""Lobe widths tried before the LM polish of the BRDF fit."""
BETA_BOUNDS = (0.01, 2.0)
"""Bounds of beta in the BRDF fit (the fit runs in log beta)."""
RHO_MAX = 10.0
"""Upper bound of rho_L and rho_s in the BRDF fit (the lower bound is 0)."""
FIT_MAX_PIXELS = 200_000
"""The BRDF fit uses at most this many valid pixels, evenly strided over the valid pixels in
row-major order (deterministic); the normal search always runs on every valid pixel."""
SCAN_BETAS = tuple(float(b) for b in np.geomspace(0.05, 0.6, 6))
SCAN_PEAK_RATIOS = (0.1, 0.3, 1.0, 3.0)
SCAN_DIFFUSE_FRACTIONS = (0.2, 0.35, 0.5, 0.7, 0.9)
SCAN_MAX_PIXELS = 1024
"""The alternation's start scan: BRDF candidates beta in SCAN_BETAS, rho_s = R 4 beta^2 Q (lobe
peak R times the median Lambertian albedo Q) for R in SCAN_PEAK_RATIOS, rho_L = F Q for F in
SCAN_DIFFUSE_FRACTIONS (global mode), and rho_s = 0, each scored by the normal search on at most
SCAN_MAX_PIXELS of the fit pixels (121 candidates in global mode, 25 per pixel)."""
COARSE_MAX_PIXELS = 4096
COARSE_MAX_ITERATIONS = 10
"""The alternation from the scan's BRDF on at most COARSE_MAX_PIXELS of the fit pixels, its fit
profiled over the whole normal search, before the alternation on all pixels."""
LOBE_SIGMAS = 3.0
LOBE_MIN_IMPROVEMENT = 0.01
"""The specular lobe counts as observed when rho_s > LOBE_SIGMAS * sigma(rho_s) and the Ward fit
lowers psi by more than LOBE_MIN_IMPROVEMENT (relative) below the best fit with rho_s = 0."""

# Levenberg-Marquardt schedule of the per-pixel refinement (kernel and reference alike).
_LM_LAMBDA0 = 1e-3
_LM_DOWN = 0.2
_LM_UP = 10.0
_LM_EPS = 1e-12         # added to the damped diagonal: keeps a zero column solvable
_BIG = 3.0e38           # "no candidate yet" (float32 max is 3.4e38)

# BRDF fit (host LM, float64).
_FIT_MAX_ITERATIONS = 100
_FIT_FTOL = 1e-9        # relative psi decrease that ends the fit
_FIT_XTOL = 1e-7        # relative parameter step that ends the fit
_FIT_RUNS = 16          # pixel runs per thread in the fit's reductions
_ACC_SIZE = 13          # psi, A00 A01 A02 A11 A12 A22, g0 g1 g2, n_obs, sum_a, n_pix
_LIGHT_UNIT_TOL = 1e-3

_K_BLOCK = 4
"""The search's observation axis is padded to a multiple of this (with unusable observations)."""
_CPU_LANES = 32
"""Pixels per thread of the normal search on CPU backends (one per thread on GPU backends)."""
_GPU_BACKENDS = ("cuda", "vulkan", "metal", "opengl", "gles", "amdgpu", "dx11", "dx12")


# ----------------------------------------------------------------------------------------------
# Results
# ----------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class WardFit:
    """The BRDF fit with normals fixed (:func:`fit_ward_brdf`)."""

    mode: str
    """``global`` or ``per_pixel``."""
    rho_L: float
    """Lambertian coefficient; in ``per_pixel`` mode the mean per-pixel diffuse coefficient over
    the fitted pixels."""
    rho_s: float
    """Specular coefficient."""
    beta: float
    """Lobe width (rad-like: tan of the lobe angle)."""
    sigma_rho_L: float
    """Standard error of rho_L from (J^T J)^-1 psi / (N - n_params); NaN in ``per_pixel`` mode."""
    sigma_rho_s: float
    sigma_beta: float
    """Standard error of beta (beta * sigma(log beta)); inf where beta is undetermined
    (rho_s = 0)."""
    psi: float
    """Sum of squared residuals over the fitted pixels' usable observations."""
    psi_lambertian: float
    """The same for the best fit with rho_s = 0 (rho_L global or per pixel as the mode says)."""
    n_pixels: int
    """Pixels fitted (at most ``max_pixels``)."""
    n_observations: int
    """Usable observations over those pixels (N)."""
    lobe_observed: bool
    """rho_s significantly above 0 (see LOBE_SIGMAS, LOBE_MIN_IMPROVEMENT)."""
    iterations: int
    """LM iterations of the polish."""
    converged: bool
    """The LM polish met its tolerance (else it ran out of iterations)."""

    def params(self) -> dict:
        """rho_L, rho_s, beta and their sigmas as a plain dict of floats."""
        return {"rho_L": self.rho_L, "rho_s": self.rho_s, "beta": self.beta,
                "sigma_rho_L": self.sigma_rho_L, "sigma_rho_s": self.sigma_rho_s,
                "sigma_beta": self.sigma_beta}


@dataclass(frozen=True)
class WardNormals:
    """Per-pixel output of the normal search (:func:`ward_normal_search`)."""

    normals: np.ndarray
    """(H, W, 3) float32 unit normals; (0, 0, 0) where invalid."""
    albedo: np.ndarray
    """(H, W) float32 diffuse coefficient: rho_L (``global``) or the pixel's closed-form value
    (``per_pixel``); 0 where invalid."""
    psi: np.ndarray
    """(H, W) float32 sum over the usable observations of (I - I_model)^2; 0 where invalid."""
    n_used: np.ndarray
    """(H, W) int32 usable observations (0 outside ``valid``)."""
    valid: np.ndarray
    """(H, W) bool: inside the input ``valid`` and n_used >= MIN_OBSERVATIONS."""


@dataclass(frozen=True)
class WardResult:
    """Output of :func:`ward_photometric_stereo`."""

    normals: np.ndarray
    """(H, W, 3) float32 unit normals; (0, 0, 0) where invalid.  The input normals when the lobe
    was not observed."""
    albedo: np.ndarray
    """(H, W) float32 diffuse coefficient (rho_L, or per pixel); 0 where invalid."""
    params: dict
    """Floats: rho_L, rho_s, beta, sigma_rho_L, sigma_rho_s, sigma_beta of the last BRDF fit (in
    per_pixel mode rho_L is the mean diffuse coefficient and sigma_rho_L NaN), psi and
    psi_lambertian of that fit, and scan_rho_s, scan_beta: the start BRDF found by the scan and
    the coarse alternation (0 and NaN when the scan chose no lobe or was off)."""
    lobe_observed: bool
    """False: the last fit found no significant specular lobe; normals are the input ones."""
    history: list
    """One dict per iteration: rho_L, rho_s, beta (the fit), psi (the fit's psi over its pixels),
    psi_normals (sum of the normal search's psi over all valid pixels, None when not run)."""
    iterations: int
    """Alternation iterations run (BRDF fits)."""
    converged: bool
    """All three parameters changed by less than ``tol`` (relative) in the last iteration."""
    valid: np.ndarray
    """(H, W) bool: input ``valid`` and n_used >= MIN_OBSERVATIONS."""


# ----------------------------------------------------------------------------------------------
# Taichi: the model
# ----------------------------------------------------------------------------------------------

@ti.func
def _finite_or_zero(v):
    """v, or 0 when not finite.  Bit test: Taichi's fast math folds ``v != v`` away."""
    bits = ti.bit_cast(v, ti.i32)
    return ti.select((bits & 0x7F800000) != 0x7F800000, v, 0.0)


@ti.func
def _exp_nonpositive(x):
    """exp(x) for x <= 0 (about 1 ulp), in plain arithmetic so that LLVM vectorizes the loops
    around it (a libm call would keep them scalar).  Cephes expf: x = n ln2 + r, |r| <= ln2 / 2,
    a degree-7 polynomial for e^r, and 2^n put into the exponent bits."""
    xc = ti.max(x, -87.0)
    n = ti.floor(xc * 1.4426950408889634 + 0.5)
    r = xc - n * 0.693359375 + n * 2.12194440e-4
    z = r * r
    y = (((((1.9875691500e-4 * r + 1.3981999507e-3) * r + 8.3334519073e-3) * r
           + 4.1665795894e-2) * r + 1.6666665459e-1) * r + 5.0000001201e-1) * z + r + 1.0
    scale = ti.bit_cast((ti.cast(n, ti.i32) + 127) << 23, ti.f32)
    return ti.select(x > -87.0, y * scale, 0.0)


@ti.func
def _ward_value(mx, my, mz, ib2, lx, ly, lz):
    """Eq. 4 pieces at the (not necessarily unit) normal m for the unit light L.

    Returns (D, S, tan^2 d): D = max(0, cos_i), S = the lobe times cos_i for rho_s = 1 (0 where
    cos_i <= 0 or m.H <= 0).  The model is I = rho_L D + rho_s S.
    """
    hx, hy, hz = lx, ly, lz + 1.0
    ir = 1.0 / ti.sqrt(mx * mx + my * my + mz * mz)
    ci = (mx * lx + my * ly + mz * lz) * ir
    cr = mz * ir
    mh = mx * hx + my * hy + mz * hz
    lit = ci > 0.0
    lobe = lit & (mh > 0.0)
    # tan^2 d = |H x m|^2 / (H.m)^2: scale free and without the cancellation of |H|^2 - (H.m)^2.
    cx = hy * mz - hz * my
    cy = hz * mx - hx * mz
    cz = hx * my - hy * mx
    imh = 1.0 / ti.select(lobe, mh, 1.0)
    tan2 = (cx * cx + cy * cy + cz * cz) * imh * imh
    spec = _exp_nonpositive(-tan2 * ib2) * (0.25 * ib2) / ti.sqrt(
        ti.max(ci, MIN_COS) * ti.max(cr, MIN_COS))
    return ti.Vector([ti.select(lit, ci, 0.0), ti.select(lobe, spec * ci, 0.0),
                      ti.select(lobe, tan2, 0.0)])


@ti.func
def _slope_model(p, q, a, rho_s, ib2, lx, ly, lz):
    """I = a D + rho_s S at n = (-p, -q, 1) / sqrt(1 + p^2 + q^2) and its slope derivatives.

    Returns (I, dI/dp, dI/dq, D, S, tan^2 d); dI/da = D, dI/d rho_s = S (0 outside the lobe).
    """
    hx, hy, hz = lx, ly, lz + 1.0
    ir2 = 1.0 / (1.0 + p * p + q * q)
    ir = ti.sqrt(ir2)
    ci = (lz - p * lx - q * ly) * ir
    cr = ir
    mh = hz - p * hx - q * hy
    lit = ci > 0.0
    lobe = lit & (mh > 0.0)
    cx = hy + hz * q            # H x m, m = (-p, -q, 1)
    cy = -hz * p - hx
    cz = hy * p - hx * q
    imh = 1.0 / ti.select(lobe, mh, 1.0)
    tan2 = (cx * cx + cy * cy + cz * cz) * imh * imh
    spec = _exp_nonpositive(-tan2 * ib2) * (0.25 * ib2) / ti.sqrt(
        ti.max(ci, MIN_COS) * ti.max(cr, MIN_COS))
    dci_p = -(lx + ci * p * ir) * ir
    dci_q = -(ly + ci * q * ir) * ir
    # d tan^2 / dp from dm/dp = (-1, 0, 0): d(H x m)/dp = (0, -Hz, Hy), d(H.m)/dp = -Hx.
    dt_p = 2.0 * imh * imh * (cz * hy - cy * hz) + 2.0 * tan2 * hx * imh
    dt_q = 2.0 * imh * imh * (cx * hz - cz * hx) + 2.0 * tan2 * hy * imh
    # d log(spec): the clamped cosines are constants.
    gi = ti.select(ci > MIN_COS, 0.5 / ti.select(ci > MIN_COS, ci, 1.0), 0.0)
    gr = ti.select(cr > MIN_COS, 0.5 * ir2, 0.0)
    dls_p = -ib2 * dt_p - gi * dci_p + gr * p
    dls_q = -ib2 * dt_q - gi * dci_q + gr * q
    s = spec * ci
    d = ti.select(lit, ci, 0.0)
    i_model = a * d + rho_s * ti.select(lobe, s, 0.0)
    di_p = a * ti.select(lit, dci_p, 0.0) + rho_s * ti.select(lobe, s * dls_p + spec * dci_p, 0.0)
    di_q = a * ti.select(lit, dci_q, 0.0) + rho_s * ti.select(lobe, s * dls_q + spec * dci_q, 0.0)
    return ti.Vector([i_model, di_p, di_q, d, ti.select(lobe, s, 0.0), ti.select(lobe, tan2, 0.0)])


@ti.kernel
def _model_kernel(normals: ti.types.ndarray(dtype=ti.f32, ndim=2),
                  lights: ti.types.ndarray(dtype=ti.f32, ndim=2), ib2: ti.f32,
                  out_d: ti.types.ndarray(dtype=ti.f32, ndim=2),
                  out_s: ti.types.ndarray(dtype=ti.f32, ndim=2),
                  out_t: ti.types.ndarray(dtype=ti.f32, ndim=2)):
    """D, S, tan^2 d of every (normal, light) pair, (N, K) each (the grid table, the tests)."""
    for u, k in ti.ndrange(normals.shape[0], lights.shape[0]):
        v = _ward_value(normals[u, 0], normals[u, 1], normals[u, 2], ib2,
                        lights[k, 0], lights[k, 1], lights[k, 2])
        out_d[u, k] = v[0]
        out_s[u, k] = v[1]
        out_t[u, k] = v[2]


# ----------------------------------------------------------------------------------------------
# Taichi: usable observations (the Lambertian step's drop rule)
# ----------------------------------------------------------------------------------------------

@ti.kernel
def _prepare_kernel(images: ti.types.ndarray(dtype=ti.f32, ndim=3),
                    valid_in: ti.types.ndarray(dtype=ti.u8, ndim=2),
                    shadow_fraction: ti.f32, has_saturation: ti.i32, saturation: ti.f32,
                    min_observations: ti.i32,
                    obs: ti.types.ndarray(dtype=ti.f32, ndim=3),
                    n_used: ti.types.ndarray(dtype=ti.i32, ndim=2),
                    valid: ti.types.ndarray(dtype=ti.u8, ndim=2)):
    """obs = I where usable else 0 (usable observations are > 0, so 0 marks the others).

    obs may be wider than images (padding for the search's pixel runs) and have more planes
    (padding to a multiple of _K_BLOCK): the padding is 0.
    """
    n_obs = images.shape[0]
    width = images.shape[2]
    for i, j in ti.ndrange(obs.shape[1], obs.shape[2] - width):
        for k in range(n_obs):
            obs[k, i, width + j] = 0.0
    for k, i, j in ti.ndrange((n_obs, obs.shape[0]), obs.shape[1], obs.shape[2]):
        obs[k, i, j] = 0.0
    for i, j in ti.ndrange(images.shape[1], width):
        brightest = 0.0
        for k in range(n_obs):
            brightest = ti.max(brightest, _finite_or_zero(images[k, i, j]))
        thr = shadow_fraction * brightest
        inside = valid_in[i, j] != 0
        count = 0
        for k in range(n_obs):
            v = _finite_or_zero(images[k, i, j])
            use = inside & (v > 0.0) & (v >= thr) & ((has_saturation == 0) | (v < saturation))
            obs[k, i, j] = ti.select(use, v, 0.0)
            count += ti.select(use, 1, 0)
        n_used[i, j] = count
        valid[i, j] = ti.cast(ti.select(count >= min_observations, 1, 0), ti.u8)


# ----------------------------------------------------------------------------------------------
# Taichi: the normal search
# ----------------------------------------------------------------------------------------------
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
def _lm_step(app, apq, aqq, apa, aqa, aaa, bp, bq, ba, lam):
    """Damped step (A + lam diag(A) + eps) d = b for the symmetric 3x3 A, by cofactors."""
    m00 = app * (1.0 + lam) + _LM_EPS
    m11 = aqq * (1.0 + lam) + _LM_EPS
    m22 = aaa * (1.0 + lam) + _LM_EPS
    m01, m02, m12 = apq, apa, aqa
    c00 = m11 * m22 - m12 * m12
    c01 = m02 * m12 - m01 * m22
    c02 = m01 * m12 - m02 * m11
    c11 = m00 * m22 - m02 * m02
    c12 = m01 * m02 - m00 * m12
    c22 = m00 * m11 - m01 * m01
    det = m00 * c00 + m01 * c01 + m02 * c02
    inv = ti.select(det > 0.0, 1.0 / ti.select(det > 0.0, det, 1.0), 0.0)
    return ti.Vector([(c00 * bp + c01 * bq + c02 * ba) * inv,
                      (c01 * bp + c11 * bq + c12 * ba) * inv,
                      (c02 * bp + c12 * bq + c22 * ba) * inv])


@ti.func
def _search_lanes(obs: ti.template(), valid: ti.template(), start: ti.template(),
                  lights: ti.template(), grid_pq: ti.template(), tab_a: ti.template(),
                  tab_b: ti.template(), n_grid, rho_L, rho_s, ib2, n_steps, max_slope,
                  normals: ti.template(), albedo: ti.template(), psi: ti.template(),
                  i, j0, n_lanes, per_pixel_diffuse: ti.template(), lanes: ti.template()):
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
            val = acc0[t]
            a = rho_L
            if ti.static(per_pixel_diffuse):
                cf = _closed_form(acc0[t], acc1[t], acc2[t])
                a = cf[0]
                val = cf[1]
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
        js = ti.min(j0 + t, start.shape[1] - 1)    # lanes past the row's end: any pixel
        nx = _finite_or_zero(start[i, js, 0])
        ny = _finite_or_zero(start[i, js, 1])
        nz = _finite_or_zero(start[i, js, 2])
        nn = ti.sqrt(nx * nx + ny * ny + nz * nz)
        ok = nz > MIN_COS * nn
        inz = 1.0 / ti.select(ok, nz, 1.0)
        p0 = -nx * inz
        q0 = -ny * inz
        s2 = p0 * p0 + q0 * q0
        sc = ti.select(s2 > max_slope * max_slope,
                       max_slope / ti.sqrt(ti.select(s2 > 0.0, s2, 1.0)), 1.0)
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
        val = acc0[t]
        a = rho_L
        if ti.static(per_pixel_diffuse):
            cf = _closed_form(acc0[t], acc1[t], acc2[t])
            a = cf[0]
            val = cf[1]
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
                d = _lm_step(c_app[t], c_apq[t], c_aqq[t], c_apa[t], c_aqa[t], c_aaa[t],
                             c_bp[t], c_bq[t], c_ba[t], lam[t])
                np_ = cp[t] + d[0]
                nq = cq[t] + d[1]
                s2 = np_ * np_ + nq * nq
                sc = ti.select(s2 > max_slope * max_slope,
                               max_slope / ti.sqrt(ti.select(s2 > 0.0, s2, 1.0)), 1.0)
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
def _search_kernel(obs: ti.types.ndarray(dtype=ti.f32, ndim=3),
                   valid: ti.types.ndarray(dtype=ti.u8, ndim=2),
                   start: ti.types.ndarray(dtype=ti.f32, ndim=3),
                   lights: ti.types.ndarray(dtype=ti.f32, ndim=2),
                   grid_pq: ti.types.ndarray(dtype=ti.f32, ndim=2),
                   tab_a: ti.types.ndarray(dtype=ti.f32, ndim=2),
                   tab_b: ti.types.ndarray(dtype=ti.f32, ndim=2),
                   n_grid: ti.i32, rho_L: ti.f32, rho_s: ti.f32, ib2: ti.f32, n_steps: ti.i32,
                   max_slope: ti.f32,
                   normals: ti.types.ndarray(dtype=ti.f32, ndim=3),
                   albedo: ti.types.ndarray(dtype=ti.f32, ndim=2),
                   psi: ti.types.ndarray(dtype=ti.f32, ndim=2),
                   per_pixel_diffuse: ti.template(), lanes: ti.template()):
    height = start.shape[0]
    width = start.shape[1]     # obs is padded to a multiple of lanes: (K, H, >= width)
    for i, c in ti.ndrange(height, (width + lanes - 1) // lanes):
        j0 = c * lanes
        _search_lanes(obs, valid, start, lights, grid_pq, tab_a, tab_b, n_grid, rho_L, rho_s,
                      ib2, n_steps, max_slope, normals, albedo, psi, i, j0,
                      ti.min(lanes, width - j0), per_pixel_diffuse, lanes)


# ----------------------------------------------------------------------------------------------
# Taichi: the BRDF fit's reductions
# ----------------------------------------------------------------------------------------------
# Both reduce over the fit pixels, stored compactly: obs (K, P) (0 = unusable), normals (3, P),
# P padded to a multiple of the pixel run with pixels that have no usable observation.  They
# return psi, J^T J (upper triangle) and J^T r for theta = (rho_L, rho_s, log beta), r = I -
# I_model, J = d I_model / d theta, plus counts, in ``acc`` (float64):
#   [psi, A00, A01, A02, A11, A12, A22, g0, g1, g2, n_observations, sum of a, n_pixels].
# Per pixel the K terms are summed in float32, then added to float64 per-thread sums, then
# atomically to ``acc``: 1e7 terms lose no more than the float32 rounding of 12-term sums.

@ti.kernel
def _fit_kernel(obs: ti.types.ndarray(dtype=ti.f32, ndim=2),
                normals: ti.types.ndarray(dtype=ti.f32, ndim=2),
                lights: ti.types.ndarray(dtype=ti.f32, ndim=2),
                rho_L: ti.f32, rho_s: ti.f32, ib2: ti.f32, runs_per_thread: ti.i32,
                acc: ti.types.ndarray(dtype=ti.f64, ndim=1),
                per_pixel_diffuse: ti.template(), lanes: ti.template()):
    """Normals fixed.  In per_pixel mode each pixel's diffuse coefficient a takes its
    closed-form value for theta (clamped >= 0) and the Jacobian is the projected one (variable
    projection: J_theta minus its projection on D), d/d rho_L = 0.

    A thread takes ``runs_per_thread`` runs of ``lanes`` pixels; loops over a run's pixels are
    innermost, so that LLVM vectorizes them.
    """
    n_obs = obs.shape[0]
    n_runs = obs.shape[1] // lanes
    for b in range((n_runs + runs_per_thread - 1) // runs_per_thread):
        tot = ti.Vector([0.0] * _ACC_SIZE, dt=ti.f64)
        for run in range(b * runs_per_thread, ti.min(n_runs, (b + 1) * runs_per_thread)):
            u0 = run * lanes
            zero = ti.Vector([0.0] * lanes, dt=ti.f32)
            la = ti.Vector([rho_L] * lanes, dt=ti.f32)
            cs = zero
            cu = zero
            if ti.static(per_pixel_diffuse):
                sdd, sdi, sds, sdu = zero, zero, zero, zero
                for k in range(n_obs):
                    lx, ly, lz = lights[k, 0], lights[k, 1], lights[k, 2]
                    for t in range(lanes):
                        o = obs[k, u0 + t]
                        w = ti.select(o > 0.0, 1.0, 0.0)
                        v = _ward_value(normals[0, u0 + t], normals[1, u0 + t],
                                        normals[2, u0 + t], ib2, lx, ly, lz)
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
                    o = obs[k, u0 + t]
                    w = ti.select(o > 0.0, 1.0, 0.0)
                    v = _ward_value(normals[0, u0 + t], normals[1, u0 + t], normals[2, u0 + t],
                                    ib2, lx, ly, lz)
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
                used = s_n[t] > 0.0
                tot += ti.Vector([s_psi[t], s00[t], s01[t], s02[t], s11[t], s12[t], s22[t],
                                  s_g0[t], s_g1[t], s_g2[t], s_n[t],
                                  ti.select(used, la[t], 0.0), ti.select(used, 1.0, 0.0)],
                                 dt=ti.f64)
        for e in ti.static(range(_ACC_SIZE)):
            acc[e] += tot[e]


@ti.func
def _sym3_inverse(m00, m01, m02, m11, m12, m22):
    """Inverse of a symmetric positive definite 3x3 matrix as a ti.Matrix (by cofactors)."""
    c00 = m11 * m22 - m12 * m12
    c01 = m02 * m12 - m01 * m22
    c02 = m01 * m12 - m02 * m11
    c11 = m00 * m22 - m02 * m02
    c12 = m01 * m02 - m00 * m12
    c22 = m00 * m11 - m01 * m01
    det = m00 * c00 + m01 * c01 + m02 * c02
    inv = ti.select(det > 0.0, 1.0 / ti.select(det > 0.0, det, 1.0), 0.0)
    return ti.Matrix([[c00, c01, c02], [c01, c11, c12], [c02, c12, c22]]) * inv


@ti.kernel
def _schur_kernel(obs: ti.types.ndarray(dtype=ti.f32, ndim=2),
                  normals: ti.types.ndarray(dtype=ti.f32, ndim=2),
                  diffuse: ti.types.ndarray(dtype=ti.f32, ndim=1),
                  lights: ti.types.ndarray(dtype=ti.f32, ndim=2),
                  rho_L: ti.f32, rho_s: ti.f32, ib2: ti.f32, runs_per_thread: ti.i32,
                  acc: ti.types.ndarray(dtype=ti.f64, ndim=1),
                  per_pixel_diffuse: ti.template(), lanes: ti.template()):
    """The reduced (Schur complement) normal equations of theta with each pixel's x = (p, q)
    (and a, per_pixel) eliminated to first order, at the given normals (and a = ``diffuse``),
    which should minimize the pixel's psi for theta (the normal search's output):

        A = J_t^T J_t - J_t^T J_x (J_x^T J_x)^-1 J_x^T J_t,
        g = J_t^T r - J_t^T J_x (J_x^T J_x)^-1 J_x^T r.

    This is Gauss-Newton on the profile psi*(theta) = sum_p min_x psi_p(x; theta) (variable
    projection).  In global mode a is rho_L (the x block's third row is the identity).  Pixel
    runs as in _fit_kernel.
    """
    n_obs = obs.shape[0]
    n_runs = obs.shape[1] // lanes
    for b in range((n_runs + runs_per_thread - 1) // runs_per_thread):
        tot = ti.Vector([0.0] * _ACC_SIZE, dt=ti.f64)
        for run in range(b * runs_per_thread, ti.min(n_runs, (b + 1) * runs_per_thread)):
            u0 = run * lanes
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
            c00, c01, c02, c10, c11, c12, c20, c21, c22 = (zero, zero, zero, zero, zero, zero,
                                                           zero, zero, zero)
            t00, t01, t02, t11, t12, t22 = zero, zero, zero, zero, zero, zero
            bx0, bx1, bx2, bt0, bt1, bt2, s_psi, s_n = (zero, zero, zero, zero, zero, zero,
                                                        zero, zero)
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
                xinv = _sym3_inverse(x00[t] + reg, x01[t], x02[t], x11[t] + reg, x12[t],
                                     a22 + reg)
                cross = ti.Matrix([[c00[t], c01[t], c02[t]], [c10[t], c11[t], c12[t]],
                                   [c20[t], c21[t], c22[t]]])
                att = ti.Matrix([[t00[t], t01[t], t02[t]], [t01[t], t11[t], t12[t]],
                                 [t02[t], t12[t], t22[t]]])
                red = att - cross.transpose() @ (xinv @ cross)
                gred = ti.Vector([bt0[t], bt1[t], bt2[t]]) - cross.transpose() @ (
                    xinv @ ti.Vector([bx0[t], bx1[t], bx2[t]]))
                used = s_n[t] > 0.0
                tot += ti.Vector([s_psi[t], red[0, 0], red[0, 1], red[0, 2], red[1, 1],
                                  red[1, 2], red[2, 2], gred[0], gred[1], gred[2], s_n[t],
                                  ti.select(used, ca[t], 0.0), ti.select(used, 1.0, 0.0)],
                                 dt=ti.f64)
        for e in ti.static(range(_ACC_SIZE)):
            acc[e] += tot[e]


# ----------------------------------------------------------------------------------------------
# Argument checks
# ----------------------------------------------------------------------------------------------

def _shape_str(a) -> str:
    return str(tuple(int(n) for n in np.shape(a)))


def _check_mode(mode) -> bool:
    if mode not in MODES:
        raise ValueError(f"mode must be one of {', '.join(MODES)}, got {mode!r}")
    return mode == "per_pixel"


def _check_lights(lights, n_obs) -> np.ndarray:
    lights = _check_light_matrix(lights, n_obs)
    norms = np.linalg.norm(lights.astype(np.float64), axis=1)
    if np.any(np.abs(norms - 1.0) > _LIGHT_UNIT_TOL):
        raise ValueError("lights must be unit vectors (the half vector L + V assumes |L| = 1), "
                         f"got lengths {np.round(norms, 4).tolist()}")
    return np.ascontiguousarray(lights, dtype=np.float32)


def _check_images(images) -> np.ndarray:
    images = _as_real_array(images, "images")
    if images.ndim != 3 or images.shape[0] < 3:
        raise ValueError(f"images must be (K, H, W) with K >= 3, got {_shape_str(images)}")
    return np.ascontiguousarray(images, dtype=np.float32)


def _check_valid(valid, height, width) -> np.ndarray:
    valid = np.asarray(valid)
    if valid.shape != (height, width):
        raise ValueError(f"valid must be (H, W) = ({height}, {width}), got {_shape_str(valid)}")
    return np.ascontiguousarray(valid, dtype=bool)


def _check_normals(normals, height, width, name) -> np.ndarray:
    normals = _as_real_array(normals, name)
    if normals.shape != (height, width, 3):
        raise ValueError(f"{name} must be (H, W, 3) = ({height}, {width}, 3), "
                         f"got {_shape_str(normals)}")
    return np.ascontiguousarray(normals, dtype=np.float32)


def _check_rule(shadow_fraction, saturation):
    shadow_fraction = float(shadow_fraction)
    if not 0.0 <= shadow_fraction <= 1.0:
        raise ValueError(f"shadow_fraction must be in [0, 1], got {shadow_fraction}")
    if saturation is not None:
        saturation = float(saturation)
        if not np.isfinite(saturation):
            raise ValueError(f"saturation must be finite or None, got {saturation}")
        saturation = float(np.float32(saturation))
    return float(np.float32(shadow_fraction)), saturation


def _check_brdf(rho_L, rho_s, beta, per_pixel):
    if not per_pixel:
        if rho_L is None or not np.isfinite(float(rho_L)) or float(rho_L) < 0:
            raise ValueError(f"rho_L must be a finite number >= 0 in global mode, got {rho_L!r}")
    rho_L = 0.0 if rho_L is None else float(rho_L)
    rho_s = float(rho_s)
    beta = float(beta)
    if not np.isfinite(rho_s) or rho_s < 0:
        raise ValueError(f"rho_s must be a finite number >= 0, got {rho_s}")
    if not np.isfinite(beta) or beta <= 0:
        raise ValueError(f"beta must be a finite number > 0, got {beta}")
    return rho_L, rho_s, beta


def _check_steps(steps, name="gn_steps") -> int:
    if isinstance(steps, bool) or np.ndim(steps) != 0 or int(steps) != steps or int(steps) < 0:
        raise ValueError(f"{name} must be an integer >= 0, got {steps!r}")
    return int(steps)


def _grid_directions(grid) -> np.ndarray:
    """(G, 3) float64 unit directions with n_z > 0, from an int (Fibonacci cap) or an array."""
    if np.ndim(grid) == 0:
        if isinstance(grid, bool) or int(grid) != grid or int(grid) < 1:
            raise ValueError(f"grid must be a positive integer or a (G, 3) array, got {grid!r}")
        return hemisphere_grid(int(grid))
    g = _as_real_array(grid, "grid").astype(np.float64)
    if g.ndim != 2 or g.shape[1] != 3 or g.shape[0] < 1:
        raise ValueError(f"grid must be a positive integer or a (G, 3) array, got {_shape_str(g)}")
    norms = np.linalg.norm(g, axis=1)
    if not np.all(np.isfinite(g)) or np.any(norms == 0):
        raise ValueError("grid directions must be finite and nonzero")
    g = g / norms[:, None]
    if np.any(g[:, 2] <= np.cos(np.deg2rad(MAX_TILT_DEG))):
        raise ValueError(f"grid directions must face the camera with tilt < {MAX_TILT_DEG} deg")
    return g


# ----------------------------------------------------------------------------------------------
# Launch helpers
# ----------------------------------------------------------------------------------------------

def _padded_k(n_obs: int) -> int:
    return -(-n_obs // _K_BLOCK) * _K_BLOCK


def _pad_columns(a, n):
    """(R, C) -> (R, n) with zero columns appended."""
    out = np.zeros((a.shape[0], n), np.float32)
    out[:, :a.shape[1]] = a
    return out


def _pad_lights(lights32):
    """(K, 3) -> (Kp, 3), padded with (0, 0, 1) (their observations are all unusable)."""
    out = np.zeros((_padded_k(lights32.shape[0]), 3), np.float32)
    out[:, 2] = 1.0
    out[:lights32.shape[0]] = lights32
    return out


_POLE = np.array([[0.0, 0.0, 1.0]])


def _max_slope() -> float:
    return float(np.float32(math.tan(math.radians(MAX_TILT_DEG))))


def _lanes() -> int:
    info = runtime.ensure_initialized()
    return 1 if info.backend in _GPU_BACKENDS else _CPU_LANES


def _prepare_obs(images32, valid, shadow_fraction, saturation):
    """(obs (K, H, Wp) f32 with 0 for unusable, n_used (H, W) i32, valid (H, W) bool).

    Wp is W rounded up to the search's pixel run (the padding is 0: no usable observation).
    """
    lanes = _lanes()
    n_obs, height, width = images32.shape
    obs = np.empty((_padded_k(n_obs), height, -(-width // lanes) * lanes), np.float32)
    n_used = np.empty((height, width), np.int32)
    valid_out = np.empty((height, width), np.uint8)
    if height * width:
        _prepare_kernel(images32, valid.view(np.uint8), shadow_fraction,
                        int(saturation is not None),
                        0.0 if saturation is None else saturation, MIN_OBSERVATIONS,
                        obs, n_used, valid_out)
    return obs, n_used, valid_out.view(bool)


def _model_tables(directions, lights32, rho_s, beta):
    """(D, S, tan^2) (N, K) float32 from the Taichi model at the given directions (N, 3)."""
    runtime.ensure_initialized()
    d32 = np.ascontiguousarray(directions, dtype=np.float32)
    n, k = d32.shape[0], lights32.shape[0]
    out = [np.empty((n, k), np.float32) for _ in range(3)]
    if n * k:
        _model_kernel(d32, lights32, np.float32(1.0 / (beta * beta)), *out)
    return out


@dataclass(frozen=True)
class _SearchPlan:
    """Everything the search kernel needs besides the pixels (built once per BRDF)."""

    grid_pq: np.ndarray      # (G, 2) float32 slopes of the grid directions
    tab_a: np.ndarray        # (G, K) float32: I_model (global) or D (per_pixel)
    tab_b: np.ndarray        # (G, K) float32: rho_s S (per_pixel; unused in global)
    lights: np.ndarray       # (K, 3) float32; K, tab_a and tab_b padded to a multiple of _K_BLOCK
    rho_L: float
    rho_s: float
    ib2: float
    per_pixel: bool
    n_steps: int


def _search_plan(directions, lights32, rho_L, rho_s, beta, per_pixel, n_steps) -> _SearchPlan:
    d, s, _ = _model_tables(directions, lights32, rho_s, beta)
    r32, s32 = np.float32(rho_L), np.float32(rho_s)
    if per_pixel:
        tab_a, tab_b = d, (s32 * s).astype(np.float32)
    else:
        tab_a, tab_b = (r32 * d + s32 * s).astype(np.float32), np.zeros((1, 1), np.float32)
    g32 = directions.astype(np.float32)
    grid_pq = np.ascontiguousarray(-g32[:, :2] / g32[:, 2:3], dtype=np.float32)
    kp = _padded_k(lights32.shape[0])
    return _SearchPlan(grid_pq, _pad_columns(tab_a, kp),
                       _pad_columns(tab_b, kp) if per_pixel else tab_b, _pad_lights(lights32),
                       float(r32), float(s32), float(np.float32(1.0 / (beta * beta))),
                       per_pixel, n_steps)


def _launch_search(obs, valid, start, plan: _SearchPlan, out: WardNormals,
                   lanes=None, use_grid=True) -> None:
    """Run the search kernel into the preallocated ``out`` (normals, albedo, psi).

    obs comes from _prepare_obs (padded), plan from _search_plan.  ``use_grid=False``: LM
    from the start normals only (the fit's profile).
    """
    runtime.ensure_initialized()
    if start.shape[0] * start.shape[1] == 0:
        return
    _search_kernel(obs, valid.view(np.uint8), start, plan.lights, plan.grid_pq, plan.tab_a,
                   plan.tab_b, plan.tab_a.shape[0] if use_grid else 0, plan.rho_L, plan.rho_s,
                   plan.ib2, plan.n_steps,
                   _max_slope(), out.normals, out.albedo, out.psi, bool(plan.per_pixel),
                   int(lanes if lanes is not None else _lanes()))


# ----------------------------------------------------------------------------------------------
# Numpy model and reference search
# ----------------------------------------------------------------------------------------------

def hemisphere_grid(n: int = GRID_SIZE, max_tilt_deg: float = GRID_MAX_TILT_DEG) -> np.ndarray:
    """``n`` unit directions spread evenly (spherical Fibonacci) on the cap tilt <= max_tilt_deg.

    Returns (n, 3) float64, ordered from the pole outward.
    """
    i = np.arange(n, dtype=np.float64)
    z = 1.0 - (i + 0.5) / n * (1.0 - np.cos(np.deg2rad(max_tilt_deg)))
    phi = i * np.pi * (3.0 - np.sqrt(5.0))
    s = np.sqrt(1.0 - z * z)
    return np.stack([s * np.cos(phi), s * np.sin(phi), z], axis=1)


def _np_value(m, lights, ib2):
    """numpy float64 twin of _ward_value: m (..., 3), lights (K, 3) -> D, S, tan^2, (K, ...)."""
    m = np.asarray(m, np.float64)
    L = np.asarray(lights, np.float64)
    H = L + np.array([0.0, 0.0, 1.0])
    ir = 1.0 / np.linalg.norm(m, axis=-1)
    ci = np.einsum("kc,...c->k...", L, m) * ir
    cr = m[..., 2] * ir
    mh = np.einsum("kc,...c->k...", H, m)
    lit = ci > 0
    lobe = lit & (mh > 0)
    cross = np.cross(H.reshape((L.shape[0],) + (1,) * (m.ndim - 1) + (3,)), m)
    mh_safe = np.where(lobe, mh, 1.0)
    tan2 = np.sum(cross ** 2, axis=-1) / mh_safe ** 2
    spec = np.exp(-tan2 * ib2) * (0.25 * ib2) / np.sqrt(
        np.maximum(ci, MIN_COS) * np.maximum(cr, MIN_COS))
    return np.where(lit, ci, 0.0), np.where(lobe, spec * ci, 0.0), np.where(lobe, tan2, 0.0)


def _np_slope_model(p, q, a, rho_s, ib2, lights):
    """numpy float64 twin of _slope_model: p, q, a (P,) -> I, dI/dp, dI/dq, D, each (K, P)."""
    L = np.asarray(lights, np.float64)
    lx, ly, lz = (L[:, c, None] for c in range(3))
    hx, hy, hz = lx, ly, lz + 1.0
    ir2 = 1.0 / (1.0 + p * p + q * q)
    ir = np.sqrt(ir2)
    ci = (lz - p * lx - q * ly) * ir
    cr = ir
    mh = hz - p * hx - q * hy
    lit = ci > 0
    lobe = lit & (mh > 0)
    cx = hy + hz * q
    cy = -hz * p - hx
    cz = hy * p - hx * q
    imh = 1.0 / np.where(lobe, mh, 1.0)
    tan2 = (cx * cx + cy * cy + cz * cz) * imh * imh
    spec = np.exp(-tan2 * ib2) * (0.25 * ib2) / np.sqrt(
        np.maximum(ci, MIN_COS) * np.maximum(cr, MIN_COS))
    dci_p = -(lx + ci * p * ir) * ir
    dci_q = -(ly + ci * q * ir) * ir
    dt_p = 2.0 * imh * imh * (cz * hy - cy * hz) + 2.0 * tan2 * hx * imh
    dt_q = 2.0 * imh * imh * (cx * hz - cz * hx) + 2.0 * tan2 * hy * imh
    gi = np.where(ci > MIN_COS, 0.5 / np.where(ci > MIN_COS, ci, 1.0), 0.0)
    gr = np.where(cr > MIN_COS, 0.5 * ir2, 0.0)
    dls_p = -ib2 * dt_p - gi * dci_p + gr * p
    dls_q = -ib2 * dt_q - gi * dci_q + gr * q
    s = spec * ci
    d = np.where(lit, ci, 0.0)
    i_model = a * d + rho_s * np.where(lobe, s, 0.0)
    di_p = a * np.where(lit, dci_p, 0.0) + rho_s * np.where(lobe, s * dls_p + spec * dci_p, 0.0)
    di_q = a * np.where(lit, dci_q, 0.0) + rho_s * np.where(lobe, s * dls_q + spec * dci_q, 0.0)
    return i_model, di_p, di_q, d


def ward_intensity(normals, lights, rho_L, rho_s, beta) -> np.ndarray:
    """The model I = (rho_L + rho_s lobe) max(0, n.L) of Eq. 4 (numpy, float64).

    Parameters
    ----------
    normals : (..., 3) array_like
        Normals (need not be unit length; only their direction is used).
    lights : (K, 3) array_like
        Unit light directions (surface toward source).
    rho_L : float or (...) array_like
        Diffuse coefficient, global or per normal.
    rho_s, beta : float
        Specular coefficient and lobe width (beta > 0).

    Returns
    -------
    (K, ...) float64
        Reflectance-normalized intensities, as :func:`kernels.brdf.ward_shading` per light.

    Notes
    -----
    tan^2 d = |H x n|^2 / (H.n)^2 with H = L + V, which equals the (|H|^2 - (H.n)^2)/(H.n)^2 of
    kernels.brdf for unit n without its cancellation.
    """
    if not float(beta) > 0:
        raise ValueError(f"beta must be > 0, got {beta}")
    d, s, _ = _np_value(normals, lights, 1.0 / float(beta) ** 2)
    return np.asarray(rho_L, np.float64) * d + float(rho_s) * s


def _usable_reference(images32, valid, shadow_fraction, saturation):
    """The drop rule in numpy (float32 like the kernel): obs with 0 for unusable, n_used."""
    finite = np.isfinite(images32)
    intensity = np.where(finite, images32, np.float32(0))
    brightest = np.maximum(intensity.max(axis=0), np.float32(0))
    thr = np.float32(shadow_fraction) * brightest
    used = finite & (intensity > 0) & (intensity >= thr[None]) & valid[None]
    if saturation is not None:
        used &= intensity < np.float32(saturation)
    return np.where(used, intensity, np.float32(0)), used.sum(axis=0).astype(np.int32)


def _reference_search(obs, start, lights, directions, rho_L, rho_s, beta, per_pixel, n_steps):
    """The search of _search_lanes in numpy float64 over P pixels: obs (K, P), start (P, 3).

    Returns normals (P, 3), a (P,), psi (P,).
    """
    obs = obs.astype(np.float64)
    w = (obs > 0).astype(np.float64)
    ib2 = 1.0 / (beta * beta)
    max_slope = math.tan(math.radians(MAX_TILT_DEG))
    n_pix = obs.shape[1]
    ii = np.sum(obs * obs, axis=0)

    def closed_form(sdd, sde, see):
        ok = (sdd > 0) & (sde > 0)
        a = np.where(ok, sde / np.where(ok, sdd, 1.0), 0.0)
        return a, np.maximum(see - a * (2 * sde - a * sdd), 0.0)

    # 1. Grid (sums expanded into matrix products; the kernel sums directly).
    dg, sg, _ = _np_value(directions, lights, ib2)            # (K, G)
    dg, sg = dg.T, rho_s * sg.T                                # (G, K)
    if per_pixel:
        a_grid, psi_grid = closed_form((dg * dg) @ w, dg @ obs - (dg * sg) @ w,
                                       ii - 2 * sg @ obs + (sg * sg) @ w)
    else:
        tg = rho_L * dg + sg
        psi_grid = ii - 2 * tg @ obs + (tg * tg) @ w
        a_grid = np.full_like(psi_grid, rho_L)
    g_best = np.argmin(psi_grid, axis=0)
    cols = np.arange(n_pix)
    best, best_a = psi_grid[g_best, cols], a_grid[g_best, cols]
    gp = -directions[g_best, 0] / directions[g_best, 2]
    gq = -directions[g_best, 1] / directions[g_best, 2]

    # 2. Start candidate.
    s = np.where(np.isfinite(start), start, 0.0).astype(np.float64)
    nn = np.linalg.norm(s, axis=1)
    s_ok = s[:, 2] > MIN_COS * nn
    inz = 1.0 / np.where(s_ok, s[:, 2], 1.0)
    p0, q0 = -s[:, 0] * inz, -s[:, 1] * inz
    s2 = p0 * p0 + q0 * q0
    sc = np.where(s2 > max_slope ** 2, max_slope / np.sqrt(np.where(s2 > 0, s2, 1.0)), 1.0)
    p0, q0 = np.where(s_ok, p0 * sc, 0.0), np.where(s_ok, q0 * sc, 0.0)
    d0, sv0, _ = _np_value(np.stack([-p0, -q0, np.ones_like(p0)], axis=1), lights, ib2)
    if per_pixel:
        e = obs - w * (rho_s * sv0)
        a0, psi0 = closed_form(np.sum(w * d0 * d0, 0), np.sum(e * d0, 0), np.sum(e * e, 0))
    else:
        r = obs - w * (rho_L * d0 + rho_s * sv0)
        a0, psi0 = np.full(n_pix, rho_L), np.sum(r * r, 0)
    use = s_ok & (psi0 < best)
    cp, cq, ca = np.where(use, p0, gp), np.where(use, q0, gq), np.where(use, a0, best_a)

    # 3. LM.
    cur_psi = np.full(n_pix, np.inf)
    lam = np.full(n_pix, _LM_LAMBDA0)
    c_a = np.zeros((n_pix, 3, 3))
    c_b = np.zeros((n_pix, 3))
    for step in range(n_steps + 1):
        if step == 0:
            tp, tq, ta = cp, cq, ca
        else:
            m = c_a.copy()
            idx = np.arange(3)
            m[:, idx, idx] = c_a[:, idx, idx] * (1 + lam[:, None]) + _LM_EPS
            det = np.linalg.det(m)
            d = np.zeros((n_pix, 3))
            good = det > 0
            d[good] = np.linalg.solve(m[good], c_b[good][:, :, None])[:, :, 0]
            np_, nq = cp + d[:, 0], cq + d[:, 1]
            s2 = np_ * np_ + nq * nq
            sc = np.where(s2 > max_slope ** 2, max_slope / np.sqrt(np.where(s2 > 0, s2, 1.0)),
                          1.0)
            tp, tq, ta = np_ * sc, nq * sc, np.maximum(ca + d[:, 2], 0.0)
        i_m, di_p, di_q, dd = _np_slope_model(tp, tq, ta, rho_s, ib2, lights)
        r = w * (obs - i_m)
        jac = np.stack([w * di_p, w * di_q, w * dd if per_pixel else np.zeros_like(dd)], axis=-1)
        s_psi = np.sum(r * r, axis=0)
        s_a = np.einsum("kpi,kpj->pij", jac, jac)
        s_b = np.einsum("kpi,kp->pi", jac, r)
        if not per_pixel:
            s_a[:, 2, 2] = 1.0
        acc = s_psi < cur_psi
        cur_psi = np.where(acc, s_psi, cur_psi)
        cp, cq, ca = np.where(acc, tp, cp), np.where(acc, tq, cq), np.where(acc, ta, ca)
        c_a = np.where(acc[:, None, None], s_a, c_a)
        c_b = np.where(acc[:, None], s_b, c_b)
        if step > 0:
            lam = np.where(acc, lam * _LM_DOWN, lam * _LM_UP)
    ir = 1.0 / np.sqrt(1 + cp * cp + cq * cq)
    return np.stack([-cp * ir, -cq * ir, ir], axis=1), ca, cur_psi


# ----------------------------------------------------------------------------------------------
# Public API: normal search
# ----------------------------------------------------------------------------------------------

def _search_args(images, lights, init_normals, valid, rho_L, rho_s, beta, mode, shadow_fraction,
                 saturation, grid, gn_steps):
    per_pixel = _check_mode(mode)
    images32 = _check_images(images)
    n_obs, height, width = images32.shape
    lights32 = _check_lights(lights, n_obs)
    start = _check_normals(init_normals, height, width, "init_normals")
    valid = _check_valid(valid, height, width)
    rho_L, rho_s, beta = _check_brdf(rho_L, rho_s, beta, per_pixel)
    shadow_fraction, saturation = _check_rule(shadow_fraction, saturation)
    directions = _grid_directions(grid)
    n_steps = _check_steps(gn_steps)
    return (per_pixel, images32, lights32, start, valid, rho_L, rho_s, beta, shadow_fraction,
            saturation, directions, n_steps)


def _empty_normals(height, width, n_used, valid) -> WardNormals:
    return WardNormals(normals=np.empty((height, width, 3), np.float32),
                       albedo=np.empty((height, width), np.float32),
                       psi=np.empty((height, width), np.float32),
                       n_used=n_used, valid=valid)


def ward_normal_search(images, lights, init_normals, valid, rho_L, rho_s, beta, *,
                       mode="global", shadow_fraction=0.1, saturation=None, grid=GRID_SIZE,
                       gn_steps=GN_STEPS) -> WardNormals:
    """Per-pixel normal that minimizes psi_p = sum_k (I_k - I_model(n, L_k))^2, BRDF fixed (Taichi).

    The "Ward normal search" of the paper (Section 3A): a coarse grid over the upper hemisphere,
    the start normal as one more candidate, then Levenberg-Marquardt steps in slope coordinates
    (p, q) = (-n_x/n_z, -n_y/n_z) from the best candidate, keeping a step only when it lowers
    psi.

    Parameters
    ----------
    images : (K, H, W) array_like
        Corrected reflectance-normalized intensities, K >= 3.  Non-finite values are ignored.
    lights : (K, 3) array_like
        Unit light directions (surface toward source), DESIGN.md frame.  Any directions.
    init_normals : (H, W, 3) array_like
        Start normals (e.g. the Lambertian step's); used as a candidate where finite with
        n_z > 1e-3 |n|, ignored elsewhere.
    valid : (H, W) array_like of bool
        Pixels to search.
    rho_L : float or None
        Lambertian coefficient (``global`` mode); ignored in ``per_pixel`` mode.
    rho_s, beta : float
        Specular coefficient (>= 0) and lobe width (> 0).
    mode : {"global", "per_pixel"}
        ``per_pixel``: the diffuse coefficient a >= 0 is a per-pixel unknown, solved in closed
        form for every grid candidate and refined jointly with (p, q).
    shadow_fraction, saturation :
        The Lambertian step's drop rule (:func:`kernels.lambertian.lambertian_stereo`):
        observation k is unusable when not finite, I_k <= 0, I_k < shadow_fraction * max_k I_k,
        or I_k >= saturation.
    grid : int or (G, 3) array_like
        Number of Fibonacci directions on the cap tilt <= GRID_MAX_TILT_DEG
        (:func:`hemisphere_grid`), or explicit directions (n_z > 0).  Default GRID_SIZE.
    gn_steps : int
        LM steps after the grid.  Default GN_STEPS.

    Returns
    -------
    WardNormals
        ``normals`` (H, W, 3) f32, ``albedo`` (H, W) f32 (rho_L or the per-pixel a), ``psi``
        (H, W) f32, ``n_used`` (H, W) i32, ``valid`` (H, W) bool.  Invalid pixels are zero.

    Raises
    ------
    ValueError
        Bad shapes (images not (K, H, W) with K >= 3, lights not unit (K, 3), init_normals not
        (H, W, 3), valid not (H, W)), an unknown mode, or an option out of range.

    Notes
    -----
    Usable observations are fixed by the measurement (the drop rule), never by the candidate:
    an observation the candidate predicts in attached shadow (n.L <= 0) but that is lit stays in
    psi with residual I_k.  Dropping it would let psi fall by turning the normal away from the
    light, a degenerate objective.  Shadowed observations (dropped by the rule) add nothing,
    whatever the candidate predicts.

    The grid costs G * K multiply-adds per pixel against a (G, K) table of the model that does
    not depend on the pixel (``global``); in ``per_pixel`` mode the tables are D = max(0, n.L)
    and rho_s S and each candidate's a is max(0, sum w D (I - rho_s S) / sum w D^2).  Slopes
    are kept within tan(MAX_TILT_DEG).  The LM damping starts at 1e-3 (Marquardt, relative to
    diag(J^T J)), x0.2 after a kept step, x10 after a rejected one.  On CPU backends a thread
    takes 32 adjacent pixels of a row, so that LLVM vectorizes every pass across pixels (one
    pixel per thread on GPU backends).  :func:`ward_normal_search_reference` is the same
    search in numpy float64.

    A pixel whose psi has several minima can be left in a wrong one when the grid misses the
    right one's basin: GRID_SIZE = 640 leaves none on the tests' noise-free Ward sphere; a
    narrower lobe needs a finer grid (``grid``).

    References
    ----------
    .. [1] E. Hahn, J. Baldwin, P. Duncan, Applied Optics 46 (2007), Section 3A, Eq. 4-5.
    .. [2] D. B. Goldman et al., "Shape and spatially-varying BRDFs from photometric stereo",
       ICCV 2005.
    """
    (per_pixel, images32, lights32, start, valid, rho_L, rho_s, beta, shadow_fraction,
     saturation, directions, n_steps) = _search_args(images, lights, init_normals, valid, rho_L,
                                                     rho_s, beta, mode, shadow_fraction,
                                                     saturation, grid, gn_steps)
    runtime.ensure_initialized()
    obs, n_used, valid_out = _prepare_obs(images32, valid, shadow_fraction, saturation)
    plan = _search_plan(directions, lights32, rho_L, rho_s, beta, per_pixel, n_steps)
    out = _empty_normals(images32.shape[1], images32.shape[2], n_used, valid_out)
    _launch_search(obs, valid_out, start, plan, out)
    return out


def ward_normal_search_reference(images, lights, init_normals, valid, rho_L, rho_s, beta, *,
                                 mode="global", shadow_fraction=0.1, saturation=None,
                                 grid=GRID_SIZE, gn_steps=GN_STEPS) -> WardNormals:
    """Plain numpy (float64) reference for :func:`ward_normal_search`: same rule, grid, steps.

    Vectorized over pixels with (G, P) arrays: meant for tests on small patches.  Parameters,
    returns and errors as :func:`ward_normal_search`.
    """
    (per_pixel, images32, lights32, start, valid, rho_L, rho_s, beta, shadow_fraction,
     saturation, directions, n_steps) = _search_args(images, lights, init_normals, valid, rho_L,
                                                     rho_s, beta, mode, shadow_fraction,
                                                     saturation, grid, gn_steps)
    n_obs, height, width = images32.shape
    obs, n_used = _usable_reference(images32, valid, shadow_fraction, saturation)
    ok = valid & (n_used >= MIN_OBSERVATIONS)
    normals = np.zeros((height, width, 3))
    albedo = np.zeros((height, width))
    psi = np.zeros((height, width))
    if ok.any():
        # The kernel's parameters are float32: use the same values.
        rho_L32, rho_s32 = float(np.float32(rho_L)), float(np.float32(rho_s))
        beta32 = 1.0 / math.sqrt(float(np.float32(1.0 / beta ** 2)))
        n, a, p = _reference_search(obs[:, ok], start[ok], lights32.astype(np.float64),
                                    directions.astype(np.float32).astype(np.float64),
                                    rho_L32, rho_s32, beta32, per_pixel, n_steps)
        normals[ok], albedo[ok], psi[ok] = n, a, p
    return WardNormals(normals=normals.astype(np.float32), albedo=albedo.astype(np.float32),
                       psi=psi.astype(np.float32), n_used=np.where(valid, n_used, 0),
                       valid=ok)


# ----------------------------------------------------------------------------------------------
# Public API: BRDF fit
# ----------------------------------------------------------------------------------------------

def _fit_subsample(valid, max_pixels):
    """Flat (row-major) indices of the fitted pixels: every valid pixel, or max_pixels of them
    evenly strided in row-major order."""
    idx = np.flatnonzero(valid)
    if idx.size > max_pixels:
        pick = np.round(np.linspace(0, idx.size - 1, max_pixels)).astype(np.int64)
        idx = idx[pick]
    return idx


def _gather_obs(obs, idx, n_obs, width):
    """(K, P) observations of the pixels with flat indices idx from the padded obs."""
    return np.ascontiguousarray(obs[:n_obs, idx // width, idx % width])


def _compact(obs_c, normals_c):
    """Pixels as a one-row image for the search kernel: obs (Kp, 1, Pp), start (1, Pp, 3),
    valid (1, Pp), padded like _prepare_obs (padding: no usable observation, normal +z)."""
    lanes = _lanes()
    n_obs, n_pix = obs_c.shape
    n_pad = max(-(-n_pix // lanes), 1) * lanes
    obs = np.zeros((_padded_k(n_obs), 1, n_pad), np.float32)
    obs[:n_obs, 0, :n_pix] = obs_c
    start = np.zeros((1, n_pad, 3), np.float32)
    start[..., 2] = 1.0
    start[0, :n_pix] = normals_c
    valid = np.zeros((1, n_pad), bool)
    valid[0, :n_pix] = True
    return obs, start, valid


class _FitProblem:
    """The fit's reductions bound to the fitted pixels.

    Stores them compactly: obs (Kp, 1, Pp) (0 = unusable; a one-row image for the search
    kernel), normals (1, Pp, 3) and (3, Pp), Pp padded to a multiple of the pixel run with
    pixels that have no usable observation, Kp padded like the search's obs.
    """

    def __init__(self, obs_c, normals_c, lights32, per_pixel, profile_steps=0,
                 profile_grid=None):
        self.obs, self.start, self.valid = _compact(obs_c, normals_c)
        n_pix = obs_c.shape[1]
        self.obs2 = self.obs[:, 0, :]
        self.normals_t = np.ascontiguousarray(self.start[0].T)
        self.lights32 = lights32
        self.lights = _pad_lights(lights32)
        self.per_pixel = per_pixel
        self.profile_steps = profile_steps
        self.profile_grid = profile_grid     # (G, 3) directions: the profile searches the grid
        self.n_pix = n_pix
        self.evaluations = 0
        self._work = None

    def evaluate(self, theta, profile=True):
        """theta = (rho_L, rho_s, log beta) -> psi, A (3, 3), g (3,), n_obs, mean a, n_pix.

        Normals fixed (_fit_kernel), or with profile_steps > 0 (and ``profile``) the profile:
        each pixel's normal (and a) re-optimized for theta by profile_steps LM steps of the
        normal search from the stored normals (after the grid too, with ``profile_grid``),
        then the reduced normal equations (_schur_kernel).
        """
        acc = np.zeros(_ACC_SIZE, np.float64)
        ib2 = float(np.float32(math.exp(-2.0 * theta[2])))
        if self.n_pix and profile and self.profile_steps > 0:
            beta = math.exp(theta[2])
            grid = _POLE if self.profile_grid is None else self.profile_grid
            plan = _search_plan(grid, self.lights32, theta[0], theta[1], beta, self.per_pixel,
                                self.profile_steps)
            if self._work is None:
                self._work = _empty_normals(1, self.obs.shape[2], None, None)
            _launch_search(self.obs, self.valid, self.start, plan, self._work,
                           use_grid=self.profile_grid is not None)
            normals_t = np.ascontiguousarray(self._work.normals[0].T)
            _schur_kernel(self.obs2, normals_t, self._work.albedo[0], self.lights,
                          plan.rho_L, plan.rho_s, plan.ib2, _FIT_RUNS, acc,
                          bool(self.per_pixel), _lanes())
        elif self.n_pix:
            _fit_kernel(self.obs2, self.normals_t, self.lights, float(theta[0]),
                        float(theta[1]), ib2, _FIT_RUNS, acc, bool(self.per_pixel), _lanes())
        self.evaluations += 1
        a = np.array([[acc[1], acc[2], acc[3]], [acc[2], acc[4], acc[5]],
                      [acc[3], acc[5], acc[6]]])
        mean_a = acc[11] / acc[12] if acc[12] > 0 else 0.0
        return float(acc[0]), a, acc[7:10].copy(), int(round(acc[10])), mean_a, \
            int(round(acc[12]))


def _nnls2(gram, b):
    """min x^T G x - 2 b^T x over x >= 0 for a 2x2 (or 1x1) G: enumerate the active sets."""
    n = len(b)
    best_x, best_v = np.zeros(n), 0.0
    for mask in range(1, 1 << n):
        free = [i for i in range(n) if mask >> i & 1]
        g = gram[np.ix_(free, free)]
        if abs(np.linalg.det(g)) <= 1e-300:
            continue
        xf = np.linalg.solve(g, b[free])
        if np.any(xf < 0):
            continue
        x = np.zeros(n)
        x[free] = xf
        v = float(x @ gram @ x - 2 * b @ x)
        if v < best_v:
            best_x, best_v = x, v
    return best_x, best_v


def _lm_fit(problem, theta0, free, lower, upper):
    """Bounded LM on theta (float64, host).  Returns theta, psi, A, g, iterations, converged."""
    theta = np.clip(np.asarray(theta0, np.float64), lower, upper)
    psi, a, g, *_ = problem.evaluate(theta)
    lam = 1e-3
    converged = False
    it = 0
    for it in range(1, _FIT_MAX_ITERATIONS + 1):
        # Active bounds: a parameter on a bound whose GN step leaves the box stays there.
        f = free.copy()
        for _ in range(3):
            idx = np.flatnonzero(f)
            if idx.size == 0:
                break
            m = a[np.ix_(idx, idx)].copy()
            diag = np.diag(m).copy()
            floor = 1e-12 * max(float(diag.max()), 1e-300)
            m[np.diag_indices_from(m)] = diag + lam * np.maximum(diag, floor)
            try:
                step_f = np.linalg.solve(m, g[idx])
            except np.linalg.LinAlgError:
                step_f = np.zeros(idx.size)
            step = np.zeros(3)
            step[idx] = step_f
            out = ((theta <= lower) & (step < 0)) | ((theta >= upper) & (step > 0))
            if not np.any(out & f):
                break
            f &= ~out
        trial = np.clip(theta + step, lower, upper)
        if np.all(np.abs(trial - theta) <= _FIT_XTOL * np.maximum(np.abs(theta), 1.0)):
            converged = True
            break
        psi_t, a_t, g_t, *_ = problem.evaluate(trial)
        if psi_t < psi:
            decrease = (psi - psi_t) / max(psi, 1e-300)
            theta, psi, a, g = trial, psi_t, a_t, g_t
            lam = max(lam * 0.1, 1e-12)
            if decrease < _FIT_FTOL:
                converged = True
                break
        else:
            lam *= 10.0
            if lam > 1e12:
                converged = True
                break
    return theta, psi, a, g, it, converged


def _sigmas(a, psi, n_obs, n_params, free):
    """Standard errors sqrt(diag((J^T J)^-1) psi / (N - n_params)) over the free parameters."""
    sig = np.full(3, np.nan)
    dof = n_obs - n_params
    if dof <= 0:
        return sig
    s2 = psi / dof
    idx = [i for i in np.flatnonzero(free)]
    tr = max(float(np.trace(a)), 1e-300)
    # A parameter with a (numerically) zero column (beta when rho_s = 0) is undetermined.
    zero = [i for i in idx if a[i, i] <= 1e-14 * tr]
    for i in zero:
        sig[i] = np.inf
    idx = [i for i in idx if i not in zero]
    if idx:
        try:
            cov = np.linalg.inv(a[np.ix_(idx, idx)]) * s2
            sig[idx] = np.sqrt(np.maximum(np.diag(cov), 0.0))
        except np.linalg.LinAlgError:
            sig[idx] = np.inf
    return sig


def _fit(problem: _FitProblem, betas, initial) -> WardFit:
    per_pixel = problem.per_pixel
    free = np.array([not per_pixel, True, True])
    lower = np.array([0.0, 0.0, math.log(BETA_BOUNDS[0])])
    upper = np.array([RHO_MAX, RHO_MAX, math.log(BETA_BOUNDS[1])])

    # beta grid: for fixed beta the model is linear in (rho_L, rho_s) (in rho_s alone, per pixel
    # mode, after projecting out each pixel's diffuse coefficient): evaluated at rho = 0, the
    # reduction's J^T J and J^T r are that linear problem's Gram matrix and right-hand side.
    starts = []
    psi_lambertian = None
    rho_lambertian = 0.0
    for beta in betas:
        psi0, a, g, *_ = problem.evaluate(np.array([0.0, 0.0, math.log(beta)]), profile=False)
        if per_pixel:
            x, v = _nnls2(a[1:2, 1:2], g[1:2])
            rho = np.array([0.0, x[0]])
            lam_psi = psi0                       # = sum |P_perp I|^2: the per-pixel Lambertian
        else:
            x, v = _nnls2(a[:2, :2], g[:2])
            rho = x
            lam_psi = psi0 - (g[0] ** 2 / a[0, 0] if a[0, 0] > 0 else 0.0)
            rho_lambertian = g[0] / a[0, 0] if a[0, 0] > 0 else 0.0
        psi_lambertian = lam_psi if psi_lambertian is None else min(psi_lambertian, lam_psi)
        starts.append((psi0 + v, np.array([rho[0], rho[1], math.log(beta)])))
    psi_start, theta0 = min(starts, key=lambda s: s[0])
    if problem.profile_steps > 0:
        # Profiled objectives: the grid's start and the Lambertian reference re-evaluated with
        # the normals free.
        psi_start = problem.evaluate(theta0)[0]
        psi_lambertian = min(psi_lambertian, problem.evaluate(
            np.array([min(max(rho_lambertian, 0.0), RHO_MAX), 0.0, theta0[2]]))[0])
    if initial is not None:
        th_i = np.clip(np.array([initial[0], initial[1], math.log(initial[2])]), lower, upper)
        psi_i = problem.evaluate(th_i)[0]
        if psi_i < psi_start:
            theta0 = th_i

    theta, psi, a, g, iterations, converged = _lm_fit(problem, theta0, free, lower, upper)
    _, _, _, n_obs, mean_a, n_pix = problem.evaluate(theta)
    # Per-pixel unknowns count against the degrees of freedom: a (per_pixel), and the
    # normal's two slopes when the fit is profiled.
    n_params = (2 + n_pix) if per_pixel else 3
    if problem.profile_steps > 0:
        n_params += 2 * n_pix
    sig = _sigmas(a, psi, n_obs, n_params, free)
    beta = math.exp(theta[2])
    rho_s = float(theta[1])
    psi_lambertian = max(float(psi_lambertian), 0.0)
    lobe = bool(rho_s > LOBE_SIGMAS * sig[1]
                and psi_lambertian - psi > LOBE_MIN_IMPROVEMENT * psi_lambertian)
    return WardFit(
        mode="per_pixel" if per_pixel else "global",
        rho_L=float(mean_a if per_pixel else theta[0]), rho_s=rho_s, beta=beta,
        sigma_rho_L=float(sig[0]), sigma_rho_s=float(sig[1]), sigma_beta=float(beta * sig[2]),
        psi=float(psi), psi_lambertian=psi_lambertian, n_pixels=n_pix, n_observations=n_obs,
        lobe_observed=lobe, iterations=iterations, converged=converged)


def _check_fit_options(max_pixels, betas, initial):
    if isinstance(max_pixels, bool) or int(max_pixels) != max_pixels or int(max_pixels) < 1:
        raise ValueError(f"max_pixels must be a positive integer, got {max_pixels!r}")
    betas = np.atleast_1d(np.asarray(betas, np.float64))
    if betas.ndim != 1 or betas.size == 0 or not np.all(np.isfinite(betas)) or np.any(betas <= 0):
        raise ValueError("betas must be a non-empty 1-D sequence of positive numbers")
    if initial is not None:
        initial = np.asarray(initial, np.float64)
        if initial.shape != (3,) or not np.all(np.isfinite(initial)) or initial[2] <= 0:
            raise ValueError("initial must be (rho_L, rho_s, beta) with beta > 0, "
                             f"got {initial!r}")
    return int(max_pixels), [float(b) for b in betas], initial


def fit_ward_brdf(images, lights, normals, valid, *, mode="global", shadow_fraction=0.1,
                  saturation=None, max_pixels=FIT_MAX_PIXELS, betas=BETA_GRID,
                  initial=None, profile_steps=0) -> WardFit:
    """Fit the Ward parameters (rho_L, rho_s, beta) with the normals fixed (Eq. 4-5).

    Minimizes psi = sum over pixels p and usable observations k of (I_pk - I_model)^2 by
    Levenberg-Marquardt in (rho_L, rho_s, log beta), bounded (rho in [0, RHO_MAX], beta in
    BETA_BOUNDS), started from the best of a beta grid with (rho_L, rho_s) by non-negative
    least squares.

    Parameters
    ----------
    images : (K, H, W) array_like
        Corrected reflectance-normalized intensities, K >= 3.
    lights : (K, 3) array_like
        Unit light directions.
    normals : (H, W, 3) array_like
        Fixed normals (unit, n_z > 0 expected).
    valid : (H, W) array_like of bool
        Pixels that may be fitted.
    mode : {"global", "per_pixel"}
        ``per_pixel``: each pixel's diffuse coefficient is solved in closed form (clamped >= 0)
        for every (rho_s, beta) and only (rho_s, beta) are fitted (variable projection).
    shadow_fraction, saturation :
        The drop rule of :func:`ward_normal_search`.
    max_pixels : int
        Fit on at most this many valid pixels (evenly strided, deterministic).  Default
        FIT_MAX_PIXELS.
    betas : sequence of float
        The beta grid.  Default BETA_GRID (0.05 ... 0.6, 16 values, log spaced).
    initial : (rho_L, rho_s, beta), optional
        One more start (e.g. the previous iteration's fit), used when its psi is lower.
    profile_steps : int
        0 (default): normals fixed.  > 0: the profile, each pixel's normal (and diffuse
        coefficient) re-optimized for every trial BRDF by this many LM steps of the normal
        search from ``normals``; the LM step uses the reduced (Schur complement) normal
        equations, the normals eliminated to first order (variable projection).  What the
        alternation uses (PROFILE_STEPS).

    Returns
    -------
    WardFit

    Raises
    ------
    ValueError
        Bad shapes, an unknown mode, or an option out of range.

    Notes
    -----
    psi, J^T J and J^T r come from one Taichi reduction over the fitted pixels (float32 per
    pixel, float64 per-thread and global sums: 1e7 terms lose no more than the float32
    rounding of a pixel's K-term sums); the bounded LM step runs on the host in float64
    (active bounds held fixed, up to 100 iterations, relative psi decrease < 1e-9 or step
    < 1e-7 ends it).  The beta grid's starts need no LM: for fixed beta the model is linear
    in (rho_L, rho_s), and the reduction evaluated at rho = 0 returns that problem's Gram
    matrix and right-hand side; non-negative least squares by enumerating the active sets.

    Standard errors are sqrt(diag((J^T J)^-1) psi / (N - n_params)) at the optimum, N the
    usable observations, n_params = 3 (global) or 2 + pixels (per_pixel), plus 2 per pixel
    when profiled (J^T J then the reduced matrix: the normals' uncertainty included);
    sigma_beta = beta sigma(log beta) and is inf when rho_s = 0 (beta undetermined).  With
    subsampling they are those of the fitted subsample.  ``lobe_observed`` is
    rho_s > LOBE_SIGMAS sigma(rho_s) and psi below psi_lambertian (the best fit with
    rho_s = 0) by more than LOBE_MIN_IMPROVEMENT of it.

    References
    ----------
    .. [1] E. Hahn, J. Baldwin, P. Duncan, Applied Optics 46 (2007), Section 3A, Eq. 4-5.
    .. [2] G. J. Ward, "Measuring and modeling anisotropic reflection", SIGGRAPH 1992.
    """
    per_pixel = _check_mode(mode)
    images32 = _check_images(images)
    n_obs, height, width = images32.shape
    lights32 = _check_lights(lights, n_obs)
    normals32 = _check_normals(normals, height, width, "normals")
    valid = _check_valid(valid, height, width)
    shadow_fraction, saturation = _check_rule(shadow_fraction, saturation)
    max_pixels, betas, initial = _check_fit_options(max_pixels, betas, initial)
    runtime.ensure_initialized()
    obs, _, valid_out = _prepare_obs(images32, valid, shadow_fraction, saturation)
    valid_out = valid_out & _usable_normals(normals32)
    idx = _fit_subsample(valid_out, max_pixels)
    problem = _FitProblem(_gather_obs(obs, idx, n_obs, width), normals32.reshape(-1, 3)[idx],
                          lights32, per_pixel, _check_steps(profile_steps, "profile_steps"))
    return _fit(problem, betas, initial)


def _usable_normals(normals32) -> np.ndarray:
    """Finite normals facing the camera (n_z > MIN_COS |n|)."""
    with np.errstate(invalid="ignore"):
        finite = np.all(np.isfinite(normals32), axis=-1)
        nn = np.linalg.norm(np.where(finite[..., None], normals32, 0), axis=-1)
        return finite & (normals32[..., 2] > MIN_COS * nn)


# ----------------------------------------------------------------------------------------------
# Public API: the alternation
# ----------------------------------------------------------------------------------------------

def _brdf_scan(obs_c, normals_c, lights32, directions, n_steps, per_pixel):
    """Pick a start BRDF for the alternation by scoring a coarse BRDF grid with the normal
    search.

    From Lambertian normals the alternation can miss a strong lobe, or settle in a wrong
    minimum: the Lambertian normals tilt toward the highlights and absorb the lobe (on a relief
    of small tilts a fit from them returns rho_s = 0 at a psi 200x that of the true BRDF).  So
    BRDF candidates are scored by sum psi after the full normal search (grid and LM) on the
    given pixels (at most SCAN_MAX_PIXELS of the fit pixels): beta in SCAN_BETAS, rho_s =
    R 4 beta^2 Q (the lobe's peak R times the median Lambertian albedo Q) for R in
    SCAN_PEAK_RATIOS, rho_L = F Q for F in SCAN_DIFFUSE_FRACTIONS (global mode; per_pixel mode
    searches with the per-pixel diffuse coefficient instead), and the Lambertian candidate
    rho_s = 0.

    Returns (rho_L, rho_s, beta) of the best candidate (per_pixel: rho_L the median of its
    per-pixel coefficients), or None when the Lambertian candidate is within
    LOBE_MIN_IMPROVEMENT of the best.
    """
    n_obs, n_pix = obs_c.shape
    if n_pix == 0:
        return None
    d = np.maximum(normals_c.astype(np.float64) @ lights32.T.astype(np.float64), 0).T  # (K, P)
    w = obs_c > 0
    sdd = np.sum(w * d * d, axis=0)
    q = np.median(np.sum(d * obs_c, axis=0)[sdd > 0] / sdd[sdd > 0]) if np.any(sdd > 0) else 0
    if not q > 0:
        return None
    obs, start, valid = _compact(obs_c, normals_c)
    work = _empty_normals(1, obs.shape[2], None, None)
    fractions = (1.0,) if per_pixel else SCAN_DIFFUSE_FRACTIONS
    candidates = [(q, 0.0, BETA_GRID[0])] + [
        (f * q, r * 4 * b * b * q, b) for b in SCAN_BETAS for r in SCAN_PEAK_RATIOS
        for f in fractions]
    scores = []
    for rho_L, rho_s, beta in candidates:
        plan = _search_plan(directions, lights32, rho_L, rho_s, beta, per_pixel, n_steps)
        _launch_search(obs, valid, start, plan, work)
        scores.append((float(np.sum(work.psi[0, :n_pix], dtype=np.float64)),
                       float(np.median(work.albedo[0, :n_pix]))))
    best = int(np.argmin([sc[0] for sc in scores]))
    if best == 0 or scores[best][0] > (1 - LOBE_MIN_IMPROVEMENT) * scores[0][0]:
        return None
    rho_L = scores[best][1] if per_pixel else candidates[best][0]
    return rho_L, candidates[best][1], candidates[best][2]


def _coarse_alternation(obs_c, normals_c, lights32, directions, n_steps, per_pixel,
                        profile_steps, theta, tol):
    """The alternation on the scan's pixels from the scan's BRDF: normal search, then a fit
    whose profile searches the whole grid (basin changes happen inside the fit, affordable on
    SCAN_MAX_PIXELS pixels), until the parameters change by less than ``tol``.

    Returns (rho_L, rho_s, beta), or None when a fit finds no lobe.
    """
    obs, start, valid = _compact(obs_c, normals_c)
    n_pix = obs_c.shape[1]
    work = _empty_normals(1, obs.shape[2], None, None)
    for _ in range(COARSE_MAX_ITERATIONS):
        plan = _search_plan(directions, lights32, theta[0], theta[1], theta[2], per_pixel,
                            n_steps)
        _launch_search(obs, valid, start, plan, work)
        problem = _FitProblem(obs_c, work.normals[0, :n_pix], lights32, per_pixel,
                              max(profile_steps, 1), profile_grid=directions)
        fit = _fit(problem, BETA_GRID, theta)
        if not fit.lobe_observed:
            return None
        new = (fit.rho_L, fit.rho_s, fit.beta)
        done = np.all(np.abs(np.subtract(new, theta)) <= tol * np.abs(theta))
        theta = new
        if done:
            break
    return theta


def _lambertian_albedo(obs, normals32, lights32, valid, per_pixel, rho_L):
    """Diffuse coefficient for the Lambertian result: rho_L, or per pixel sum wDI / sum wD^2."""
    if not per_pixel:
        return np.where(valid, np.float32(rho_L), np.float32(0)).astype(np.float32)
    obs = obs[:lights32.shape[0], :, :normals32.shape[1]]
    d = np.maximum(np.einsum("kc,hwc->khw", lights32, normals32), 0)
    w = obs > 0
    sdd = np.sum(w * d * d, axis=0)
    sdi = np.sum(d * obs, axis=0)
    a = np.where(sdd > 0, sdi / np.where(sdd > 0, sdd, 1), 0)
    return np.where(valid, a, 0).astype(np.float32)


WARM_SEARCH_MAX_CHANGE = 0.05
"""Largest relative change of rho_L, rho_s and beta between two searches of the alternation for
which the later one starts from the earlier one's normals without the grid (``warm_search``)."""


def ward_photometric_stereo(images, lights, init_normals, valid, *, mode="global",
                            shadow_fraction=0.1, saturation=None, tol=1e-3, max_iterations=10,
                            grid=GRID_SIZE, gn_steps=GN_STEPS,
                            max_fit_pixels=FIT_MAX_PIXELS,
                            profile_steps=PROFILE_STEPS, scan=True, warm_search=True) -> WardResult:
    """Ward photometric stereo (paper Section 3A): alternate BRDF fit and normal search.

    Each iteration fits the BRDF (:func:`fit_ward_brdf`), then searches every valid pixel's
    normal with the BRDF fixed (:func:`ward_normal_search`), until rho_L, rho_s and beta all
    change by less than ``tol`` (relative) from one fit to the next, or ``max_iterations``
    fits.

    Parameters
    ----------
    images : (K, H, W) array_like
        Corrected reflectance-normalized intensities, K >= 3.
    lights : (K, 3) array_like
        Unit light directions (any directions).
    init_normals : (H, W, 3) array_like
        Start normals (the Lambertian step's).
    valid : (H, W) array_like of bool
        Pixels to reconstruct (e.g. the Lambertian step's ``valid``).
    mode : {"global", "per_pixel"}
        ``global``: rho_L, rho_s, beta constant over the object (the paper).  ``per_pixel``:
        per-pixel diffuse coefficient, global (rho_s, beta) (beyond the paper).
    shadow_fraction, saturation :
        The drop rule of :func:`ward_normal_search` (the Lambertian step's).
    tol : float
        Relative change of every parameter that ends the alternation (paper: 0.1%).
    max_iterations : int
        Most BRDF fits on all pixels.
    grid, gn_steps :
        Of the normal search.
    max_fit_pixels : int
        Of the BRDF fit (subsampling).
    profile_steps : int
        LM steps re-optimizing each pixel's normal for every trial BRDF inside the fit
        (default PROFILE_STEPS); 0 keeps the normals fixed in the fit, as the paper.
    scan : bool
        Choose the start BRDF by a coarse scan scored with the normal search, and run the
        alternation on a few thousand pixels first (default).  False starts from the fit on
        the input normals, as the paper.
    warm_search : bool
        A search whose BRDF differs from the previous full-frame search's by at most
        ``WARM_SEARCH_MAX_CHANGE`` (relative, every parameter) runs only the LM steps from the
        previous normals, without the grid (default): the normals then move little, and the
        grid is most of the search's cost.  False searches the grid every time.

    Returns
    -------
    WardResult
        ``params`` also holds ``psi`` and ``psi_lambertian`` of the last fit and the start
        BRDF of the scan and coarse alternation, ``scan_rho_s`` (0 when the scan chose no
        lobe or was off) and ``scan_beta``.

    Raises
    ------
    ValueError
        Bad shapes, an unknown mode, or an option out of range.

    Notes
    -----
    Two departures from the paper's plain alternation, both measured on rendered Ward scenes
    (the tests):

    * The fit profiles the normals (``profile_steps``): for every trial BRDF each fitted
      pixel's normal (and diffuse coefficient) is re-optimized by a few LM steps of the normal
      search, and the LM step uses the reduced normal equations with the normals eliminated
      (variable projection).  Alternating with the normals fixed converges linearly in a
      narrow valley: on the tests' Ward sphere 37 iterations to reach the truth, 10 leave
      rho_s 77 % off; profiled, 2-4.
    * The start (``scan``): from Lambertian normals, which tilt toward the highlights and
      absorb much of the lobe, the fit can find no lobe at all (a relief of small tilts:
      rho_s = 0 at 200x the true BRDF's psi) or settle in a wrong minimum.  So BRDF
      candidates (121 in global mode, 25 per pixel; see _brdf_scan) are scored by the full
      normal search on SCAN_MAX_PIXELS pixels, and the alternation first runs from the best
      on COARSE_MAX_PIXELS pixels with fits profiled over the whole search, where basin
      changes are cheap.  Its result seeds a full normal search, then the alternation on
      all pixels starts.

    When a fit finds no significant lobe (``WardFit.lobe_observed`` False), the alternation
    stops and returns the input normals with the Lambertian diffuse coefficient (global rho_L
    of the rho_s = 0 fit, or per pixel sum w D I / sum w D^2) and ``lobe_observed`` False: the
    caller keeps the Lambertian result.  ``params`` still reports that Ward fit (the evidence).
    In ``per_pixel`` mode rho_L is the mean per-pixel diffuse coefficient of the fit pixels.
    The usable observations are computed once and shared by all fits and searches.  Each fit
    also tries the previous fit (or the scan's BRDF) as a start.

    Limits (measured): the grid must resolve the lobe: with beta = 0.1 (narrower than the
    ~9 deg between the half vectors of the paper's ring) even the true BRDF's search errs by
    ~4 deg on a relief and rho_s comes out half its value.  ``per_pixel`` mode needs a range
    of tilts: on a relief of small tilts (median ~10 deg) the diffuse coefficient and the
    lobe trade off (the per-pixel search with the true BRDF errs by ~10 deg there); on a
    sphere it recovers albedo and lobe.

    References
    ----------
    .. [1] E. Hahn, J. Baldwin, P. Duncan, Applied Optics 46 (2007), Section 3A, Eq. 4-5.
    .. [2] G. H. Golub, V. Pereyra, "Separable nonlinear least squares: the variable
       projection method and its applications", Inverse Problems 19 (2003) R1-R26.
    """
    per_pixel = _check_mode(mode)
    images32 = _check_images(images)
    n_obs, height, width = images32.shape
    lights32 = _check_lights(lights, n_obs)
    start = _check_normals(init_normals, height, width, "init_normals")
    valid = _check_valid(valid, height, width)
    shadow_fraction, saturation = _check_rule(shadow_fraction, saturation)
    directions = _grid_directions(grid)
    n_steps = _check_steps(gn_steps)
    profile_steps = _check_steps(profile_steps, "profile_steps")
    tol = float(tol)
    if not tol > 0:
        raise ValueError(f"tol must be > 0, got {tol}")
    if isinstance(max_iterations, bool) or int(max_iterations) != max_iterations \
            or int(max_iterations) < 1:
        raise ValueError(f"max_iterations must be an integer >= 1, got {max_iterations!r}")
    max_fit_pixels, _, _ = _check_fit_options(max_fit_pixels, BETA_GRID, None)

    runtime.ensure_initialized()
    obs, n_used, valid_out = _prepare_obs(images32, valid, shadow_fraction, saturation)
    fit_valid = valid_out & _usable_normals(start)
    idx = _fit_subsample(fit_valid, max_fit_pixels)
    obs_c = _gather_obs(obs, idx, n_obs, width)

    normals = start
    scanned = None
    searched_with = None  # the BRDF of the last full-frame search (None: none yet)
    if scan:
        sub = idx[_fit_subsample(np.ones(idx.size, bool), SCAN_MAX_PIXELS)]
        scanned = _brdf_scan(_gather_obs(obs, sub, n_obs, width), start.reshape(-1, 3)[sub],
                             lights32, directions, n_steps, per_pixel)
        if scanned is not None:
            sub = idx[_fit_subsample(np.ones(idx.size, bool), COARSE_MAX_PIXELS)]
            scanned = _coarse_alternation(_gather_obs(obs, sub, n_obs, width),
                                          start.reshape(-1, 3)[sub], lights32, directions,
                                          n_steps, per_pixel, profile_steps, scanned, tol)
    if scanned is not None:
        # The scan's BRDF found a lobe: start the alternation from its normal map.
        plan = _search_plan(directions, lights32, scanned[0], scanned[1], scanned[2],
                            per_pixel, n_steps)
        search0 = _empty_normals(height, width, n_used, valid_out)
        _launch_search(obs, valid_out, start, plan, search0)
        normals = search0.normals
        searched_with = np.array(scanned[:3], dtype=np.float64)
    history = []
    previous = None
    converged = False
    fit = None
    search = None
    iterations = 0
    for iterations in range(1, int(max_iterations) + 1):
        problem = _FitProblem(obs_c, normals.reshape(-1, 3)[idx], lights32, per_pixel,
                              profile_steps)
        initial = scanned if previous is None else (previous.rho_L if not per_pixel else 0.0,
                                                    previous.rho_s, previous.beta)
        fit = _fit(problem, BETA_GRID, initial)
        entry = {"rho_L": fit.rho_L, "rho_s": fit.rho_s, "beta": fit.beta, "psi": fit.psi,
                 "psi_normals": None}
        history.append(entry)
        if not fit.lobe_observed:
            search = None
            break
        plan = _search_plan(directions, lights32, fit.rho_L, fit.rho_s, fit.beta, per_pixel,
                            n_steps)
        search = _empty_normals(height, width, n_used, valid_out)
        brdf = np.array([fit.rho_L, fit.rho_s, fit.beta])
        used = slice(1, 3) if per_pixel else slice(0, 3)  # per pixel, the search solves rho_L
        warm = warm_search and searched_with is not None and bool(np.all(
            np.abs(brdf - searched_with)[used] <= WARM_SEARCH_MAX_CHANGE * np.abs(searched_with)[used]))
        _launch_search(obs, valid_out, normals, plan, search, use_grid=not warm)
        searched_with = brdf
        normals = search.normals
        entry["psi_normals"] = float(np.sum(search.psi[valid_out], dtype=np.float64))
        if previous is not None:
            old = np.array([previous.rho_L, previous.rho_s, previous.beta])
            new = np.array([fit.rho_L, fit.rho_s, fit.beta])
            if np.all(np.abs(new - old) <= tol * np.abs(old)):
                converged = True
                break
        previous = fit

    params = dict(fit.params(), psi=fit.psi, psi_lambertian=fit.psi_lambertian,
                  scan_rho_s=0.0 if scanned is None else float(scanned[1]),
                  scan_beta=float("nan") if scanned is None else float(scanned[2]))
    if search is None:      # no lobe: the Lambertian result stands
        lam_rho = _lambertian_rho(obs_c, start.reshape(-1, 3)[idx], lights32) if not per_pixel \
            else 0.0
        out_normals = np.where(valid_out[..., None], start, 0).astype(np.float32)
        albedo = _lambertian_albedo(obs, start, lights32, valid_out, per_pixel, lam_rho)
        return WardResult(normals=out_normals, albedo=albedo, params=params, lobe_observed=False,
                          history=history, iterations=iterations, converged=converged,
                          valid=valid_out)
    return WardResult(normals=search.normals, albedo=search.albedo, params=params,
                      lobe_observed=True, history=history, iterations=iterations,
                      converged=converged, valid=valid_out)


def _lambertian_rho(obs_c, normals_c, lights32) -> float:
    """Global rho_L of the rho_s = 0 fit: sum w D I / sum w D^2 over the fit pixels."""
    d = np.maximum(normals_c.astype(np.float64) @ lights32.T.astype(np.float64), 0).T  # (K, P)
    w = obs_c > 0
    sdd = float(np.sum(w * d * d))
    return float(np.sum(d * obs_c) / sdd) if sdd > 0 else 0.0
