"""numpy references of the Ward kernels: the normal search and the BRDF fit's reduction.

Plain, vectorized numpy in float64, beside the kernels they check (the model's twins are in
:mod:`kernels.ward.model`, the drop rule's in :mod:`kernels.ward.observations`).  Meant for tests
on small patches and for the benchmarks' baselines.
"""

import math

import numpy as np

from kernels.brdf import MIN_COS
from kernels.ward._checks import _check_betas_initial, _check_brdf, _check_lights
from kernels.ward.constants import (
    _LM_DOWN,
    _LM_EPS,
    _LM_LAMBDA0,
    _LM_UP,
    BETA_GRID,
    GN_STEPS,
    GRID_SIZE,
    MAX_TILT_DEG,
    MIN_OBSERVATIONS,
)
from kernels.ward.fit import FitReduction, _check_compact, _fit
from kernels.ward.model import _np_slope_model, _np_value
from kernels.ward.observations import _usable_reference
from kernels.ward.results import WardFit, WardNormals
from kernels.ward.search import _search_inputs

__all__ = ["WardFitProblemReference", "ward_normal_search_reference"]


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
    dg, sg, _ = _np_value(directions, lights, ib2)  # (K, G)
    dg, sg = dg.T, rho_s * sg.T  # (G, K)
    if per_pixel:
        a_grid, psi_grid = closed_form(
            (dg * dg) @ w, dg @ obs - (dg * sg) @ w, ii - 2 * sg @ obs + (sg * sg) @ w
        )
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
    sc = np.where(s2 > max_slope**2, max_slope / np.sqrt(np.where(s2 > 0, s2, 1.0)), 1.0)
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
            sc = np.where(s2 > max_slope**2, max_slope / np.sqrt(np.where(s2 > 0, s2, 1.0)), 1.0)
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


def ward_normal_search_reference(
    images,
    lights,
    init_normals,
    valid,
    rho_L,
    rho_s,
    beta,
    *,
    mode="global",
    shadow_fraction=0.1,
    saturation=None,
    grid=GRID_SIZE,
    gn_steps=GN_STEPS,
) -> WardNormals:
    """Plain numpy (float64) reference for :func:`ward_normal_search`: same rule, grid, steps.

    Vectorized over pixels with (G, P) arrays: meant for tests on small patches.  Parameters,
    returns and errors as :func:`ward_normal_search`.
    """
    inputs = _search_inputs(
        mode, images, lights, init_normals, valid, shadow_fraction, saturation, grid, gn_steps
    )
    rho_L, rho_s, beta = _check_brdf(rho_L, rho_s, beta, inputs.per_pixel)
    n_obs, height, width = inputs.images32.shape
    valid = inputs.valid
    obs, n_used = _usable_reference(
        inputs.images32, valid, inputs.shadow_fraction, inputs.saturation
    )
    ok = valid & (n_used >= MIN_OBSERVATIONS)
    normals = np.zeros((height, width, 3))
    albedo = np.zeros((height, width))
    psi = np.zeros((height, width))
    if ok.any():
        # The kernel's parameters are float32: use the same values.
        rho_L32, rho_s32 = float(np.float32(rho_L)), float(np.float32(rho_s))
        beta32 = 1.0 / math.sqrt(float(np.float32(1.0 / beta**2)))
        n, a, p = _reference_search(
            obs[:, ok],
            inputs.start[ok],
            inputs.lights32.astype(np.float64),
            inputs.directions.astype(np.float32).astype(np.float64),
            rho_L32,
            rho_s32,
            beta32,
            inputs.per_pixel,
            inputs.n_steps,
        )
        normals[ok], albedo[ok], psi[ok] = n, a, p
    return WardNormals(
        normals=normals.astype(np.float32),
        albedo=albedo.astype(np.float32),
        psi=psi.astype(np.float32),
        n_used=np.where(valid, n_used, 0),
        valid=ok,
    )


class WardFitProblemReference:
    """numpy float64 twin of :class:`kernels.ward.WardFitProblem`'s fixed-normal reduction
    (``global`` mode, ``profile_steps=0``).

    :meth:`fit` drives it with the same bounded LM as the Taichi problem (same beta grid, same
    steps), so that the two fits differ only in where psi, J^T J and J^T r are summed (the
    benchmark's baseline and agreement check).  The lights are rounded to float32 first, as the
    kernel gets them, and beta enters as the kernel's float32 1 / beta^2.

    Parameters
    ----------
    observations : (K, P) array_like
        The fitted pixels' observations, 0 where unusable (e.g.
        ``WardFitProblem.observations``).
    normals : (P, 3) array_like
        Their fixed normals.
    lights : (K, 3) array_like
        Unit light directions.

    Raises
    ------
    ValueError
        Shapes that do not match, lights not unit vectors.
    """

    per_pixel = False
    profile_steps = 0

    def __init__(self, observations, normals, lights):
        obs, normals = _check_compact(observations, normals)
        self.obs = np.asarray(obs, np.float64)
        self.normals = np.asarray(normals, np.float64)
        self.lights = np.asarray(_check_lights(lights, obs.shape[0]), np.float64)
        self.used = self.obs > 0
        self.n_obs = int(self.used.sum())
        self.n_pixels = self.obs.shape[1]
        self.evaluations = 0
        """Reductions evaluated so far."""

    def evaluate(self, theta, profile=True) -> FitReduction:
        """psi, J^T J, J^T r at theta = (rho_L, rho_s, log beta), as
        :meth:`kernels.ward.WardFitProblem.evaluate` (``profile`` is ignored: normals fixed)."""
        rho_L, rho_s = float(theta[0]), float(theta[1])
        ib2 = float(np.float32(math.exp(-2.0 * theta[2])))  # as the kernel gets it
        diffuse, lobe, tan2 = _np_value(self.normals, self.lights, ib2)  # (K, P) each
        w = self.used
        # I = rho_L D + rho_s S; dS / d(log beta) = S (2 tan^2 / beta^2 - 2).
        jac = np.stack(
            [
                np.where(w, diffuse, 0.0),
                np.where(w, lobe, 0.0),
                np.where(w, rho_s * lobe * (2.0 * tan2 * ib2 - 2.0), 0.0),
            ],
            axis=-1,
        )
        r = np.where(w, self.obs - rho_L * diffuse - rho_s * lobe, 0.0)
        self.evaluations += 1
        a = np.einsum("kpi,kpj->ij", jac, jac)
        g = np.einsum("kpi,kp->i", jac, r)
        return FitReduction(float(np.sum(r * r)), a, g, self.n_obs, rho_L, self.n_pixels)

    def fit(self, betas=BETA_GRID, initial=None) -> WardFit:
        """The BRDF fit on this problem: :meth:`kernels.ward.WardFitProblem.fit`'s LM."""
        return _fit(self, *_check_betas_initial(betas, initial))
