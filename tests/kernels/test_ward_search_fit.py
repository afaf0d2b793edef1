"""Tests for kernels.ward: normal search kernel vs reference, BRDF fit, alternation."""

import numpy as np
import pytest

from kernels import lambertian, ward
from kernels.ward import (
    WardFit,
    WardFitProblem,
    WardNormals,
    WardResult,
    WardSearch,
    fit_ward_brdf,
    ward_normal_search,
    ward_normal_search_reference,
    ward_photometric_stereo,
)

from ._ward_helpers import (
    ALBEDO_MEDIAN_RTOL,
    ALBEDO_P95_RTOL,
    BALLBEARING,
    CLEAN_MEAN_ANGLE_DEG,
    CLEAN_PARAM_RTOL,
    DRIVERS_ANGLE_TOL,
    EVAL_MAX_TILT_DEG,
    GRADIENT_RTOL,
    IMPROVEMENT_FACTOR,
    LAMBERTIAN_ALBEDO_RTOL,
    MOUSEBALL_ALBEDO,
    NOISE,
    NOISY_MEAN_ANGLE_DEG,
    PARAM_RTOL,
    PER_PIXEL_MEAN_ANGLE_DEG,
    REDUCTION_RTOL,
    SEARCH_ALBEDO_ATOL,
    SEARCH_ANGLE_TOL,
    SEARCH_PSI_ATOL,
    SEARCH_PSI_RTOL,
    SHAPE,
    angle_deg,
    lambertian_start,
    render,
    ring_lights,
    sphere_normals,
    tilt_deg,
    ward_sphere,
)

# ----------------------------------------------------------------------------------------------
# Normal search
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "mode, grid", [("global", ward.GRID_SIZE), ("global", 201), ("per_pixel", ward.GRID_SIZE)]
)
def test_search_matches_reference(mode, grid):
    images, lights, _, lam, valid = ward_sphere(NOISE)
    patch = (slice(None), slice(8, 28), slice(20, 44))  # limb to centre, 20 x 24
    args = (images[patch], lights, lam.normals[patch[1:]], valid[patch[1:]], *BALLBEARING)
    got = ward_normal_search(*args, mode=mode, grid=grid)
    ref = ward_normal_search_reference(*args, mode=mode, grid=grid)
    assert isinstance(got, WardNormals)
    np.testing.assert_array_equal(got.valid, ref.valid)
    np.testing.assert_array_equal(got.n_used, ref.n_used)
    ok = got.valid
    assert ok.sum() > 300
    assert np.radians(angle_deg(got.normals[ok], ref.normals[ok])).max() < SEARCH_ANGLE_TOL
    np.testing.assert_allclose(got.psi[ok], ref.psi[ok], rtol=SEARCH_PSI_RTOL, atol=SEARCH_PSI_ATOL)
    np.testing.assert_allclose(got.albedo[ok], ref.albedo[ok], rtol=0, atol=SEARCH_ALBEDO_ATOL)
    assert np.all(got.normals[~ok] == 0) and np.all(got.psi[~ok] == 0)
    np.testing.assert_allclose(np.linalg.norm(got.normals[ok], axis=-1), 1.0, atol=1e-6)


@pytest.mark.parametrize("mode", ["global", "per_pixel"])
def test_search_drivers_agree(mode):
    """The pixel-run driver (CPU) and one pixel per thread (GPU), both on this backend."""
    images, lights, _, lam, valid = ward_sphere(NOISE)
    search = WardSearch(images, lights, valid, mode=mode).set_brdf(*BALLBEARING)
    v = search.valid
    outs = [
        search.run(lam.normals, lanes=lanes, out=search.new_output())
        for lanes in (ward.CPU_LANES, 1)
    ]
    diff = np.radians(angle_deg(outs[0].normals[v], outs[1].normals[v]))
    # Rounding differs (vectorized vs scalar code, FMA contraction); where it flips an LM
    # step's acceptance the two stop at slightly different points of the same minimum.
    assert diff.max() < SEARCH_ANGLE_TOL
    assert np.median(diff) < DRIVERS_ANGLE_TOL
    np.testing.assert_allclose(outs[0].psi, outs[1].psi, rtol=SEARCH_PSI_RTOL, atol=SEARCH_PSI_ATOL)


def test_search_with_true_brdf_recovers_the_sphere():
    images, lights, normals, lam, valid = ward_sphere(0.0)
    res = ward_normal_search(images, lights, lam.normals, valid, *BALLBEARING)
    err = angle_deg(res.normals, normals)[res.valid]
    assert err.max() < 1e-3
    assert res.psi[res.valid].max() < 1e-9
    # A local search from the Lambertian start alone (grid of one direction, the pole) does not.
    local = ward_normal_search(
        images, lights, lam.normals, valid, *BALLBEARING, grid=[[0.0, 0.0, 1.0]]
    )
    assert angle_deg(local.normals, normals)[local.valid].mean() > 10 * err.mean() + 0.1


def test_usable_observations_follow_the_lambertian_rule():
    rng = np.random.default_rng(3)
    lights = ring_lights()
    normals, inside = sphere_normals(rim=1.0)
    images = render(normals, inside, lights, *BALLBEARING, noise=0.002).astype(np.float64)
    u = rng.uniform(size=images.shape)
    images[u < 0.05] = np.nan
    images[(u >= 0.05) & (u < 0.07)] = np.inf
    images[(u >= 0.07) & (u < 0.12)] *= 0.01  # cast shadows
    images[(u >= 0.12) & (u < 0.15)] = 1.5  # saturated
    images = images.astype(np.float32)
    mask = inside & (rng.uniform(size=SHAPE) < 0.9)
    for sat in (None, 1.0):
        lam = lambertian.lambertian_stereo(images, lights, mask=mask, saturation=sat)
        res = ward_normal_search(
            images, lights, lam.normals, mask, *BALLBEARING, saturation=sat, gn_steps=0, grid=16
        )
        np.testing.assert_array_equal(res.n_used, lam.n_used)
        np.testing.assert_array_equal(res.valid, mask & (lam.n_used >= ward.MIN_OBSERVATIONS))
        assert np.all(np.isfinite(res.normals)) and np.all(np.isfinite(res.psi))


# ----------------------------------------------------------------------------------------------
# BRDF fit
# ----------------------------------------------------------------------------------------------


def _numpy_reduction(obs, normals, lights, theta, per_pixel):
    """psi, J^T J, J^T r of the fixed-normal fit in numpy float64 (the reduction restated)."""
    rho_L, rho_s, beta = theta[0], theta[1], np.exp(theta[2])
    ib2 = 1 / beta**2
    d, s, t = ward.ward_terms_reference(normals, lights, beta)  # (K, P)
    w = (obs > 0).astype(np.float64)
    su = s * (2 * t * ib2 - 2)
    if per_pixel:
        sdd = np.sum(w * d * d, 0)
        a_free = np.sum(w * d * (obs - rho_s * s), 0) / np.where(sdd > 0, sdd, 1)
        interior = (sdd > 0) & (a_free > 0)
        a = np.where(interior, a_free, 0)
        cs = np.where(interior, np.sum(w * d * s, 0) / np.where(sdd > 0, sdd, 1), 0)
        cu = np.where(interior, np.sum(w * d * su, 0) / np.where(sdd > 0, sdd, 1), 0)
        jac = np.stack([0 * d, w * (s - cs * d), w * rho_s * (su - cu * d)], -1)
    else:
        a = rho_L
        jac = np.stack([w * d, w * s, w * rho_s * su], -1)
    r = w * (obs - a * d - rho_s * s)
    return np.sum(r * r), np.einsum("kpi,kpj->ij", jac, jac), np.einsum("kpi,kp->i", jac, r)


@pytest.mark.parametrize("per_pixel", [False, True])
def test_fit_reduction_matches_numpy_and_gradient(per_pixel):
    images, lights, normals, _, valid = ward_sphere(NOISE)
    obs, _, v = ward.usable_observations(images, valid)
    obs_c = obs[:, v]  # (K, P), row-major pixels
    n_c = normals[v].astype(np.float32)
    problem = WardFitProblem(obs_c, n_c, lights, mode="per_pixel" if per_pixel else "global")
    theta = np.array([0.25, 0.18, np.log(0.3)])
    psi, a, g, n_obs, _, n_pix = problem.evaluate(theta)
    psi_r, a_r, g_r = _numpy_reduction(
        obs_c.astype(np.float64), n_c.astype(np.float64), lights, theta, per_pixel
    )
    assert n_pix == v.sum() and n_obs == int(np.sum(obs_c > 0))
    np.testing.assert_allclose(psi, psi_r, rtol=REDUCTION_RTOL)
    np.testing.assert_allclose(a, a_r, rtol=REDUCTION_RTOL, atol=REDUCTION_RTOL * abs(a_r).max())
    np.testing.assert_allclose(g, g_r, rtol=REDUCTION_RTOL, atol=REDUCTION_RTOL * abs(g_r).max())
    # J^T r = -1/2 d psi / d theta (per_pixel: the envelope theorem, a at its optimum).
    for i in range(3) if not per_pixel else (1, 2):
        h = 1e-3 * max(abs(theta[i]), 0.1)
        up, dn = theta.copy(), theta.copy()
        up[i] += h
        dn[i] -= h
        fd = -(problem.evaluate(up)[0] - problem.evaluate(dn)[0]) / (4 * h)
        np.testing.assert_allclose(g[i], fd, rtol=GRADIENT_RTOL)


@pytest.mark.parametrize("mode", ["global", "per_pixel"])
def test_fit_with_true_normals(mode):
    images, lights, normals, _, valid = ward_sphere(0.0)
    fit = fit_ward_brdf(images, lights, normals, valid, mode=mode)
    assert isinstance(fit, WardFit) and fit.lobe_observed and fit.converged
    truth = np.array(BALLBEARING)
    got = np.array([fit.rho_L, fit.rho_s, fit.beta])
    np.testing.assert_allclose(got, truth, rtol=CLEAN_PARAM_RTOL)
    assert fit.psi < 1e-6 * fit.psi_lambertian
    # Noisy: the estimate agrees with the truth within a few of its standard errors.
    images = render(normals, valid, lights, *BALLBEARING, noise=NOISE, seed=5)
    fit = fit_ward_brdf(images, lights, normals, valid, mode=mode)
    sig = np.array([fit.sigma_rho_L, fit.sigma_rho_s, fit.sigma_beta])
    got = np.array([fit.rho_L, fit.rho_s, fit.beta])
    free = slice(0, 3) if mode == "global" else slice(1, 3)
    assert np.all(np.isfinite(sig[free])) and np.all(sig[free] > 0)
    assert np.all(np.abs(got - truth)[free] < 5 * sig[free] + 1e-4 * truth[free])
    assert fit.params()["rho_s"] == fit.rho_s


def test_fit_subsampling_is_deterministic():
    images, lights, normals, _, valid = ward_sphere(NOISE)
    a = fit_ward_brdf(images, lights, normals, valid, max_pixels=500)
    b = fit_ward_brdf(images, lights, normals, valid, max_pixels=500)
    assert a == b and a.n_pixels == 500
    full = fit_ward_brdf(images, lights, normals, valid)
    assert full.n_pixels == valid.sum() > 500
    np.testing.assert_allclose(
        [a.rho_L, a.rho_s, a.beta], [full.rho_L, full.rho_s, full.beta], rtol=PARAM_RTOL
    )


# ----------------------------------------------------------------------------------------------
# The alternation
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("noise", [0.0, pytest.param(NOISE, marks=pytest.mark.slow)])
def test_alternation_recovers_ward_sphere(noise):
    images, lights, normals, lam, valid = ward_sphere(noise)
    res = ward_photometric_stereo(images, lights, lam.normals, valid)
    assert isinstance(res, WardResult)
    assert res.lobe_observed and res.converged and 2 <= res.iterations <= 10
    assert len(res.history) == res.iterations
    assert set(res.history[0]) == {"rho_L", "rho_s", "beta", "psi", "psi_normals"}
    got = np.array([res.params["rho_L"], res.params["rho_s"], res.params["beta"]])
    rtol = PARAM_RTOL if noise else CLEAN_PARAM_RTOL
    np.testing.assert_allclose(got, BALLBEARING, rtol=rtol)
    sel = res.valid & (tilt_deg(normals) <= EVAL_MAX_TILT_DEG)
    err = angle_deg(res.normals, normals)[sel].mean()
    err_lam = angle_deg(lam.normals, normals)[sel].mean()
    assert err <= (NOISY_MEAN_ANGLE_DEG if noise else CLEAN_MEAN_ANGLE_DEG)
    assert err * IMPROVEMENT_FACTOR <= err_lam
    np.testing.assert_allclose(res.albedo[res.valid], res.params["rho_L"], rtol=1e-6)
    assert res.normals.dtype == np.float32 and res.albedo.dtype == np.float32
    assert np.all(res.normals[~res.valid] == 0)
    for key in ("sigma_rho_L", "sigma_rho_s", "sigma_beta"):
        assert 0 <= res.params[key] < 0.01


def test_plain_alternation_decreases_psi():
    """profile_steps=0, scan=False is the paper's alternation (normals fixed in the fit, from
    the Lambertian start): slower, and psi never increases."""
    images, lights, _, lam, valid = ward_sphere(NOISE)
    res = ward_photometric_stereo(
        images, lights, lam.normals, valid, profile_steps=0, scan=False, max_iterations=4
    )
    psi = [h["psi"] for h in res.history]
    psi_n = [h["psi_normals"] for h in res.history]
    assert res.iterations == 4 and not res.converged
    for i in range(3):
        assert psi_n[i] <= psi[i] * (1 + 1e-6)  # the search lowers psi ...
        assert psi[i + 1] <= psi_n[i] * (1 + 1e-6)  # ... and so does the next fit
    # The profiled fit gets much further in the same number of fits.
    fast = ward_photometric_stereo(images, lights, lam.normals, valid, scan=False, max_iterations=4)
    assert fast.history[-1]["psi"] < 0.2 * psi[-1]


def relief(shape=SHAPE, seed=0):
    """Normals of a dome with bumps: tilts mostly below 20 deg, where the lobe dominates."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0 : shape[0], 0 : shape[1]].astype(np.float64) / shape[0]
    h = 0.35 * np.sqrt(np.clip(1.2 - (x - 0.5) ** 2 - (y - 0.5) ** 2, 0, None))
    for _ in range(12):
        cx, cy = rng.uniform(0, 1, 2)
        s = rng.uniform(0.04, 0.12)
        h += rng.uniform(-1, 1) * 0.6 * s * np.exp(-((x - cx) ** 2 + (y - cy) ** 2) / (2 * s * s))
    d_row, d_col = np.gradient(h, 1.0 / shape[0])
    n = np.stack([-d_col, d_row, np.ones_like(h)], axis=-1)  # y = -row
    return n / np.linalg.norm(n, axis=-1, keepdims=True)


def test_scan_finds_the_lobe_the_lambertian_start_hides():
    """On a relief of small tilts the Lambertian normals tilt toward the highlights and absorb
    the lobe: a fit from them finds rho_s = 0.  The start scan (the default) finds it."""
    lights = ring_lights()
    normals = relief(seed=1)
    everywhere = np.ones(SHAPE, bool)
    images = render(normals, everywhere, lights, *BALLBEARING, noise=NOISE)
    lam, valid = lambertian_start(images, lights, everywhere)
    plain = ward_photometric_stereo(images, lights, lam.normals, valid, scan=False)
    assert not plain.lobe_observed
    res = ward_photometric_stereo(images, lights, lam.normals, valid)
    assert res.lobe_observed and res.converged and res.params["scan_rho_s"] > 0
    np.testing.assert_allclose(
        [res.params[k] for k in ("rho_L", "rho_s", "beta")], BALLBEARING, rtol=PARAM_RTOL
    )
    err = angle_deg(res.normals, normals)[res.valid].mean()
    assert err <= NOISY_MEAN_ANGLE_DEG
    assert err * IMPROVEMENT_FACTOR <= angle_deg(lam.normals, normals)[res.valid].mean()


# each mode once in the quick run (with noise, without); the other two cases are slow
@pytest.mark.parametrize(
    "noise, mode",
    [
        (NOISE, "global"),
        (0.0, "per_pixel"),
        pytest.param(0.0, "global", marks=pytest.mark.slow),
        pytest.param(NOISE, "per_pixel", marks=pytest.mark.slow),
    ],
)
def test_lambertian_sphere_has_no_lobe(mode, noise):
    lights = ring_lights()
    normals, inside = sphere_normals()
    images = render(normals, inside, lights, MOUSEBALL_ALBEDO, 0.0, 0.2, noise)
    lam, valid = lambertian_start(images, lights, inside)
    res = ward_photometric_stereo(images, lights, lam.normals, valid, mode=mode)
    assert not res.lobe_observed and res.iterations == 1
    np.testing.assert_array_equal(res.normals[res.valid], lam.normals[res.valid])
    sel = res.valid & (tilt_deg(normals) <= EVAL_MAX_TILT_DEG)
    assert (
        angle_deg(res.normals, normals)[sel].mean() <= angle_deg(lam.normals, normals)[sel].mean()
    )
    np.testing.assert_allclose(
        np.median(res.albedo[res.valid]), MOUSEBALL_ALBEDO, rtol=LAMBERTIAN_ALBEDO_RTOL
    )
    fit = fit_ward_brdf(images, lights, lam.normals, valid, mode=mode)
    assert not fit.lobe_observed
    assert (
        fit.rho_s < ward.LOBE_SIGMAS * fit.sigma_rho_s
        or fit.psi_lambertian - fit.psi <= ward.LOBE_MIN_IMPROVEMENT * fit.psi_lambertian
    )


def test_per_pixel_mode_recovers_albedo_map_and_lobe():
    lights = ring_lights()
    normals, inside = sphere_normals()
    rows, cols = np.mgrid[0 : SHAPE[0], 0 : SHAPE[1]]
    albedo = 0.3 + 0.15 * np.sin(cols / 6.0) * np.cos(rows / 9.0)  # 0.15 ... 0.45
    images = render(normals, inside, lights, albedo, BALLBEARING[1], BALLBEARING[2], NOISE)
    lam, valid = lambertian_start(images, lights, inside)
    res = ward_photometric_stereo(images, lights, lam.normals, valid, mode="per_pixel")
    assert res.lobe_observed and res.converged
    np.testing.assert_allclose(
        [res.params["rho_s"], res.params["beta"]], BALLBEARING[1:], rtol=PARAM_RTOL
    )
    sel = res.valid & (tilt_deg(normals) <= EVAL_MAX_TILT_DEG)
    rel = np.abs(res.albedo - albedo)[sel] / albedo[sel]
    assert np.median(rel) <= ALBEDO_MEDIAN_RTOL
    assert np.percentile(rel, 95) <= ALBEDO_P95_RTOL
    err = angle_deg(res.normals, normals)[sel].mean()
    assert err <= PER_PIXEL_MEAN_ANGLE_DEG
    assert err * IMPROVEMENT_FACTOR <= angle_deg(lam.normals, normals)[sel].mean()
    # The paper's global model cannot explain the varying albedo.
    glob = ward_photometric_stereo(images, lights, lam.normals, valid, mode="global")
    assert angle_deg(glob.normals, normals)[sel].mean() > 3 * err


def test_no_valid_pixels():
    images, lights, _, lam, _ = ward_sphere(0.0)
    res = ward_photometric_stereo(images, lights, lam.normals, np.zeros(SHAPE, bool))
    assert not res.lobe_observed and not res.valid.any()
    assert np.all(res.normals == 0) and np.all(res.albedo == 0)
