"""Tests for kernels.ward: the model, errors, and the prepare/launch objects (the search and fit
tests are in test_ward_search_fit.py)."""

import dataclasses

import numpy as np
import pytest

from kernels import ward
from kernels.brdf import ward_shading
from kernels.ward import (
    FitReduction,
    WardFitProblem,
    WardFitProblemReference,
    WardNormals,
    WardSearch,
    fit_ward_brdf,
    hemisphere_grid,
    ward_intensity,
    ward_normal_search,
    ward_normal_search_reference,
    ward_photometric_stereo,
)

from ._ward_helpers import (
    BALLBEARING,
    DERIV_ATOL_F32,
    DERIV_ATOL_FD,
    DERIV_RTOL_FD,
    DRIVERS_ANGLE_TOL,
    MODEL_ATOL,
    MODEL_RTOL,
    NOISE,
    NUMPY_MODEL_ATOL,
    NUMPY_MODEL_RTOL,
    PARAM_RTOL,
    REDUCTION_RTOL,
    SEARCH_ANGLE_TOL,
    SEARCH_PSI_ATOL,
    SEARCH_PSI_RTOL,
    SHAPE,
    angle_deg,
    ring_lights,
    tilt_deg,
    ward_sphere,
)

# ----------------------------------------------------------------------------------------------
# The model
# ----------------------------------------------------------------------------------------------


def _random_unit(rng, n):
    v = rng.normal(size=(n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def test_taichi_model_matches_ward_shading():
    rng = np.random.default_rng(0)
    lights = _random_unit(rng, 9)
    lights[:, 2] = np.abs(lights[:, 2])
    normals = _random_unit(rng, 4000)  # every direction, back-facing included
    # Singular cases: grazing view (n_z ~ 0), grazing light (n.L ~ 0), n.H <= 0, the pole.
    grazing = np.array([[1.0, 0.0, 1e-5], [0.0, -1.0, 0.0], [0.6, 0.8, 0.0]])
    along = lights[:3] + 1e-6 * rng.normal(size=(3, 3))
    h = lights[0] + [0, 0, 1]
    anti_h = -h / np.linalg.norm(h)
    perp = np.cross(lights[1], [0.0, 0.0, 1.0])
    normals = np.concatenate(
        [normals, grazing, along, [anti_h], [perp / np.linalg.norm(perp)], [[0.0, 0.0, 1.0]]]
    )
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    for rho_L, rho_s, beta in [BALLBEARING, (0.85, 0.0, 0.2), (0.1, 0.6, 0.05), (0.3, 0.2, 0.9)]:
        d, s, _ = ward.ward_terms(normals, lights, beta)
        got = rho_L * d.astype(np.float64) + rho_s * s.astype(np.float64)  # (N, K)
        want = np.stack(
            [ward_shading(normals, lights[k], rho_L, rho_s, beta) for k in range(len(lights))],
            axis=1,
        )
        np.testing.assert_allclose(got, want, rtol=MODEL_RTOL, atol=MODEL_ATOL)
        np.testing.assert_allclose(
            ward_intensity(normals, lights, rho_L, rho_s, beta).T,
            want,
            rtol=NUMPY_MODEL_RTOL,
            atol=NUMPY_MODEL_ATOL,
        )
        assert np.all(np.isfinite(got))


def test_slope_model_derivatives():
    rng = np.random.default_rng(1)
    lights = ring_lights()
    rho_s, beta = 0.15, 0.25
    n = 600
    tilt = np.deg2rad(rng.uniform(0, 70, n))
    az = rng.uniform(0, 2 * np.pi, n)
    p, q = -np.tan(tilt) * np.cos(az), -np.tan(tilt) * np.sin(az)
    a = rng.uniform(0.1, 0.9, n)
    i_m, di_p, di_q, d = ward.slope_model_reference(p, q, a, rho_s, beta, lights)
    # Taichi == numpy (value, both derivatives, D)
    out = ward.slope_model_terms(p, q, a, rho_s, beta, lights)
    assert out.shape == (n, len(lights), 6) and out.dtype == np.float32
    for c, ref in enumerate([i_m, di_p, di_q, d]):
        np.testing.assert_allclose(out[:, :, c], ref.T, rtol=0, atol=DERIV_ATOL_F32)
    # The value is the model at n = (-p, -q, 1) / r
    m = np.stack([-p, -q, np.ones(n)], 1)
    np.testing.assert_allclose(i_m, ward_intensity(m, lights, a, rho_s, beta), atol=1e-12)
    # numpy derivatives == central differences, away from the kinks (n.L = 0, the clamps)
    h = 1e-6
    fd_p = (
        ward.slope_model_reference(p + h, q, a, rho_s, beta, lights)[0]
        - ward.slope_model_reference(p - h, q, a, rho_s, beta, lights)[0]
    ) / (2 * h)
    fd_q = (
        ward.slope_model_reference(p, q + h, a, rho_s, beta, lights)[0]
        - ward.slope_model_reference(p, q - h, a, rho_s, beta, lights)[0]
    ) / (2 * h)
    ci = ward_intensity(m, lights, 1.0, 0.0, beta)
    smooth = ci > 0.01
    assert smooth.mean() > 0.5
    np.testing.assert_allclose(di_p[smooth], fd_p[smooth], rtol=DERIV_RTOL_FD, atol=DERIV_ATOL_FD)
    np.testing.assert_allclose(di_q[smooth], fd_q[smooth], rtol=DERIV_RTOL_FD, atol=DERIV_ATOL_FD)


def test_hemisphere_grid():
    g = hemisphere_grid(300, 80.0)
    assert g.shape == (300, 3)
    np.testing.assert_allclose(np.linalg.norm(g, axis=1), 1.0, atol=1e-12)
    assert tilt_deg(g).max() <= 80.0 and g[:, 2].min() > 0
    # Evenly spread: every direction of a fine test set is within ~1.3 spacings of the grid.
    spacing = np.sqrt(2 * np.pi * (1 - np.cos(np.deg2rad(80))) / 300)
    test = hemisphere_grid(5000, 79.0)
    nearest = np.arccos(np.clip((test @ g.T).max(axis=1), -1, 1))
    assert nearest.max() < 1.3 * spacing


# ----------------------------------------------------------------------------------------------
# Errors
# ----------------------------------------------------------------------------------------------

_IMAGES = np.ones((4, 5, 6), np.float32)
_LIGHTS = ring_lights(n=4)
_NORMALS = np.tile([0.0, 0.0, 1.0], (5, 6, 1))
_VALID = np.ones((5, 6), bool)


def _search(**kw):
    args = dict(
        images=_IMAGES,
        lights=_LIGHTS,
        init_normals=_NORMALS,
        valid=_VALID,
        rho_L=0.2,
        rho_s=0.1,
        beta=0.2,
    )
    args.update(kw)
    return ward_normal_search(**args)


def _alternation(**kw):
    args = dict(images=_IMAGES, lights=_LIGHTS, init_normals=_NORMALS, valid=_VALID)
    args.update(kw)
    return ward_photometric_stereo(**args)


def _fit(**kw):
    args = dict(images=_IMAGES, lights=_LIGHTS, normals=_NORMALS, valid=_VALID)
    args.update(kw)
    return fit_ward_brdf(**args)


@pytest.mark.parametrize(
    "fn, kwargs, match",
    [
        (_search, dict(images=np.ones((2, 5, 6))), r"K >= 3"),
        (_search, dict(images=np.ones((5, 6))), r"\(K, H, W\)"),
        (_search, dict(images=np.ones((4, 5, 6), bool)), r"real numeric"),
        (_search, dict(lights=_LIGHTS[:3]), r"K = images.shape\[0\] = 4"),
        (_search, dict(lights=np.ones((4, 2))), r"lights must be \(K, 3\)"),
        (_search, dict(lights=2 * _LIGHTS), r"unit vectors"),
        (_search, dict(lights=np.full((4, 3), np.nan)), r"finite"),
        (_search, dict(init_normals=np.ones((5, 6))), r"init_normals must be \(H, W, 3\)"),
        (_search, dict(valid=np.ones((6, 5), bool)), r"valid must be \(H, W\)"),
        (_search, dict(mode="local"), r"mode must be one of global, per_pixel"),
        (_search, dict(rho_L=None), r"rho_L"),
        (_search, dict(rho_s=-0.1), r"rho_s"),
        (_search, dict(beta=0.0), r"beta"),
        (_search, dict(shadow_fraction=1.5), r"shadow_fraction"),
        (_search, dict(saturation=np.inf), r"saturation"),
        (_search, dict(grid=0), r"grid must be"),
        (_search, dict(grid=np.ones((3, 2))), r"grid must be"),
        (_search, dict(grid=[[1.0, 0.0, 0.0]]), r"face the camera"),
        (_search, dict(gn_steps=-1), r"gn_steps"),
        (_search, dict(gn_steps=1.5), r"gn_steps"),
        (_fit, dict(mode="both"), r"mode must be one of"),
        (_fit, dict(normals=np.ones((5, 6, 2))), r"normals must be \(H, W, 3\)"),
        (_fit, dict(max_pixels=0), r"max_pixels"),
        (_fit, dict(betas=[0.1, -0.2]), r"betas"),
        (_fit, dict(initial=(0.2, 0.1)), r"initial"),
        (_fit, dict(profile_steps=-2), r"profile_steps"),
        (_alternation, dict(images=np.ones((2, 5, 6))), r"K >= 3"),
        (_alternation, dict(mode="pixel"), r"mode must be one of"),
        (_alternation, dict(tol=0.0), r"tol"),
        (_alternation, dict(max_iterations=0), r"max_iterations"),
        (_alternation, dict(init_normals=np.ones((5, 6, 4))), r"init_normals"),
    ],
)
def test_errors(fn, kwargs, match):
    with pytest.raises(ValueError, match=match):
        fn(**kwargs)


def test_reference_errors_like_kernel():
    with pytest.raises(ValueError, match=r"K >= 3"):
        ward_normal_search_reference(
            np.ones((2, 5, 6)), _LIGHTS[:2], _NORMALS, _VALID, 0.2, 0.1, 0.2
        )
    with pytest.raises(ValueError, match=r"beta must be > 0"):
        ward_intensity(_NORMALS, _LIGHTS, 0.2, 0.1, 0.0)


@pytest.mark.parametrize("mode", ["global", "per_pixel"])
def test_warm_searches_give_the_gridded_result(mode):
    """Searches whose BRDF barely moved skip the grid (warm_search): same BRDF, same normals."""
    images, lights, truth, lam, valid = ward_sphere(NOISE)
    warm = ward_photometric_stereo(images, lights, lam.normals, valid, mode=mode)
    cold = ward_photometric_stereo(images, lights, lam.normals, valid, mode=mode, warm_search=False)
    for key in ("rho_s", "beta") + (("rho_L",) if mode == "global" else ()):
        assert warm.params[key] == pytest.approx(cold.params[key], rel=1e-3), key
    m = valid & (tilt_deg(truth) <= 60)
    e_warm = angle_deg(warm.normals, truth)[m].mean()
    e_cold = angle_deg(cold.normals, truth)[m].mean()
    assert e_warm <= e_cold + 0.02, (e_warm, e_cold)
    assert np.percentile(angle_deg(warm.normals, cold.normals)[m], 99) < 0.1


# ----------------------------------------------------------------------------------------------
# The prepare/launch objects and the public model and rule
# ----------------------------------------------------------------------------------------------


def assert_same_fit(a, b):
    """Every field equal (NaN equal to NaN: sigma_rho_L in per_pixel mode)."""
    np.testing.assert_equal(dataclasses.asdict(a), dataclasses.asdict(b))


def _assert_same(a, b, fields):
    for name in fields:
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype and x.shape == y.shape, name
        np.testing.assert_array_equal(x, y, err_msg=name)


@pytest.mark.parametrize("mode", ["global", "per_pixel"])
def test_search_object_is_the_one_call_version(mode):
    """WardSearch.run gives ward_normal_search's result bit for bit; runs reuse one output,
    new_output() gives independent ones; set_brdf switches the BRDF without re-preparing."""
    images, lights, truth, lam, valid = ward_sphere(NOISE)
    want = ward_normal_search(images, lights, lam.normals, valid, *BALLBEARING, mode=mode)
    search = WardSearch(images, lights, valid, mode=mode)
    assert search.shape == SHAPE and search.mode == mode and search.brdf is None
    np.testing.assert_array_equal(search.valid, want.valid)
    np.testing.assert_array_equal(search.n_used, want.n_used)
    got = search.set_brdf(*BALLBEARING).run(lam.normals)
    assert got is search.output and search.brdf == BALLBEARING
    _assert_same(got, want, WardNormals.__dataclass_fields__)
    other = search.set_brdf(0.3, 0.05, 0.4).run(lam.normals, out=search.new_output())
    assert other.normals is not got.normals
    assert not np.array_equal(other.normals[got.valid], got.normals[got.valid])
    again = search.set_brdf(*BALLBEARING).run(lam.normals)
    assert again is got
    _assert_same(again, want, ("normals", "albedo", "psi"))
    # Starting from its own output (the alternation's next search) reads a copy of it.
    chained = search.run(got.normals, out=search.new_output())
    np.testing.assert_array_equal(search.run(got.normals).normals, chained.normals)
    # LM from the start normals only (no grid): started at the search's minima it stays there
    # (per pixel, a few pixels slide along the valley where albedo and lobe trade off; psi does
    # not rise).
    warm = search.run(want.normals, use_grid=False, out=search.new_output())
    moved = np.radians(angle_deg(warm.normals, want.normals)[want.valid])
    assert np.median(moved) < DRIVERS_ANGLE_TOL
    if mode == "global":
        assert moved.max() < SEARCH_ANGLE_TOL
    assert np.all(
        warm.psi[want.valid] <= want.psi[want.valid] * (1 + SEARCH_PSI_RTOL) + SEARCH_PSI_ATOL
    )


def test_search_object_errors():
    search = WardSearch(_IMAGES, _LIGHTS, _VALID)
    with pytest.raises(RuntimeError, match="set_brdf"):
        search.run(_NORMALS)
    with pytest.raises(ValueError, match="beta"):
        search.set_brdf(0.2, 0.1, 0.0)
    search.set_brdf(0.2, 0.1, 0.2)
    with pytest.raises(ValueError, match=r"init_normals must be \(H, W, 3\)"):
        search.run(np.ones((5, 6)))
    with pytest.raises(ValueError, match="lanes"):
        search.run(_NORMALS, lanes=0)
    with pytest.raises(ValueError, match="out must be a WardNormals"):
        search.run(_NORMALS, out=np.zeros((5, 6, 3), np.float32))
    small = WardSearch(_IMAGES[:, :2, :2], _LIGHTS, _VALID[:2, :2]).new_output()
    with pytest.raises(ValueError, match=r"out.normals must be .* shape \(5, 6, 3\)"):
        search.run(_NORMALS, out=small)
    for kwargs, match in (
        (dict(images=np.ones((2, 5, 6))), "K >= 3"),
        (dict(valid=np.ones((6, 5), bool)), r"valid must be \(H, W\)"),
        (dict(lights=2 * _LIGHTS), "unit vectors"),
        (dict(mode="both"), "mode must be one of"),
    ):
        args = dict(images=_IMAGES, lights=_LIGHTS, valid=_VALID) | kwargs
        with pytest.raises(ValueError, match=match):
            WardSearch(**args)


@pytest.mark.parametrize("mode", ["global", "per_pixel"])
def test_fit_problem_is_the_one_call_version(mode):
    """WardFitProblem.from_images(...).fit() is fit_ward_brdf exactly; the problem built from
    its observations and normals gives the same fit."""
    images, lights, _, lam, valid = ward_sphere(NOISE)
    want = fit_ward_brdf(images, lights, lam.normals, valid, mode=mode, max_pixels=900)
    problem = WardFitProblem.from_images(
        images, lights, lam.normals, valid, mode=mode, max_pixels=900
    )
    assert problem.n_pixels == 900 == problem.pixel_indices.size
    assert problem.observations.shape == (len(lights), 900)
    np.testing.assert_array_equal(
        problem.normals, lam.normals.reshape(-1, 3)[problem.pixel_indices]
    )
    assert_same_fit(problem.fit(), want)
    evaluations = problem.evaluations
    assert evaluations > len(ward.BETA_GRID)
    again = WardFitProblem(problem.observations, problem.normals, lights, mode=mode)
    assert_same_fit(again.fit(), want)
    assert again.evaluations == evaluations
    red = again.evaluate(np.array([0.2, 0.1, np.log(0.3)]))
    assert isinstance(red, FitReduction) and red.jtj.shape == (3, 3) and red.jtr.shape == (3,)
    assert red.n_pixels == 900 and red.n_observations == int(np.sum(problem.observations > 0))


def test_fit_problem_matches_numpy_reference():
    """The Taichi reduction and the numpy one under the same LM: the same fit (global mode,
    normals fixed), within the reduction's float32 rounding."""
    images, lights, normals, _, valid = ward_sphere(NOISE)
    problem = WardFitProblem.from_images(images, lights, normals, valid)
    ref = WardFitProblemReference(problem.observations, problem.normals, lights)
    theta = np.array([0.25, 0.18, np.log(0.3)])
    got, want = problem.evaluate(theta), ref.evaluate(theta)
    np.testing.assert_allclose(got.psi, want.psi, rtol=REDUCTION_RTOL)
    np.testing.assert_allclose(
        got.jtj, want.jtj, rtol=REDUCTION_RTOL, atol=REDUCTION_RTOL * abs(want.jtj).max()
    )
    np.testing.assert_allclose(
        got.jtr, want.jtr, rtol=REDUCTION_RTOL, atol=REDUCTION_RTOL * abs(want.jtr).max()
    )
    assert (got.n_observations, got.n_pixels) == (want.n_observations, want.n_pixels)
    a, b = problem.fit(), ref.fit()
    np.testing.assert_allclose([a.rho_L, a.rho_s, a.beta], [b.rho_L, b.rho_s, b.beta], rtol=1e-4)
    np.testing.assert_allclose([b.rho_L, b.rho_s, b.beta], BALLBEARING, rtol=PARAM_RTOL)


def test_fit_problem_errors():
    obs = np.full((4, 7), 0.5)
    n = np.tile([0.0, 0.0, 1.0], (7, 1))
    for args, kwargs, match in (
        ((np.ones(7), n, _LIGHTS), {}, r"observations must be \(K, P\)"),
        ((-obs, n, _LIGHTS), {}, "finite and >= 0"),
        ((np.where(obs > 0, np.nan, obs), n, _LIGHTS), {}, "finite and >= 0"),
        ((obs, n[:5], _LIGHTS), {}, r"normals must be \(P, 3\) = \(7, 3\)"),
        ((obs, n, _LIGHTS[:3]), {}, r"K = images.shape\[0\] = 4"),
        ((obs, n, 2 * _LIGHTS), {}, "unit vectors"),
        ((obs, n, _LIGHTS), dict(mode="local"), "mode must be one of"),
        ((obs, n, _LIGHTS), dict(profile_steps=-1), "profile_steps"),
    ):
        with pytest.raises(ValueError, match=match):
            WardFitProblem(*args, **kwargs)
    with pytest.raises(ValueError, match=r"observations must be \(K, P\)"):
        WardFitProblemReference(np.ones(7), n, _LIGHTS)
    with pytest.raises(ValueError, match="betas"):
        WardFitProblem(obs, n, _LIGHTS).fit(betas=[])
    with pytest.raises(ValueError, match="max_pixels"):
        WardFitProblem.from_images(_IMAGES, _LIGHTS, _NORMALS, _VALID, max_pixels=0)


def test_usable_observations_kernel_matches_reference():
    rng = np.random.default_rng(9)
    images = rng.uniform(-0.1, 1.2, (6, 7, 45)).astype(np.float32)
    images[rng.uniform(size=images.shape) < 0.05] = np.nan
    images[rng.uniform(size=images.shape) < 0.02] = np.inf
    valid = rng.uniform(size=images.shape[1:]) < 0.8
    for sat in (None, 1.0):
        obs, n_used, v = ward.usable_observations(
            images, valid, shadow_fraction=0.3, saturation=sat
        )
        ref, n_ref = ward.usable_observations_reference(
            images, valid, shadow_fraction=0.3, saturation=sat
        )
        assert obs.shape == images.shape and obs.dtype == np.float32
        np.testing.assert_array_equal(obs, ref)
        np.testing.assert_array_equal(n_used, n_ref)
        np.testing.assert_array_equal(v, valid & (n_ref >= ward.MIN_OBSERVATIONS))
        assert np.all(obs[:, ~valid] == 0) and np.all(np.isfinite(obs))
        assert 0 < v.sum() < v.size
    with pytest.raises(ValueError, match=r"valid must be \(H, W\)"):
        ward.usable_observations(images, valid.T)
    with pytest.raises(ValueError, match="shadow_fraction"):
        ward.usable_observations_reference(images, valid, shadow_fraction=-1)


def test_model_terms_shapes_and_errors():
    normals = hemisphere_grid(20)
    lights = ring_lights(n=5)
    d, s, t = ward.ward_terms(normals, lights, 0.3)
    assert d.shape == s.shape == t.shape == (20, 5) and d.dtype == np.float32
    dr, sr, tr = ward.ward_terms_reference(normals, lights, 0.3)
    assert dr.shape == (5, 20)
    np.testing.assert_allclose(d, dr.T, atol=MODEL_ATOL)
    np.testing.assert_allclose(s, sr.T, rtol=MODEL_RTOL, atol=MODEL_ATOL)
    np.testing.assert_allclose(t, tr.T, rtol=MODEL_RTOL, atol=MODEL_ATOL)
    with pytest.raises(ValueError, match=r"normals must be \(N, 3\)"):
        ward.ward_terms(normals[:, :2], lights, 0.3)
    with pytest.raises(ValueError, match="unit vectors"):
        ward.ward_terms(normals, 2 * lights, 0.3)
    with pytest.raises(ValueError, match="beta"):
        ward.ward_terms_reference(normals, lights, -1.0)
    with pytest.raises(ValueError, match="one length"):
        ward.slope_model_terms(np.zeros(3), np.zeros(4), np.zeros(3), 0.1, 0.3, lights)
    assert ward.slope_model_terms(
        np.zeros(0), np.zeros(0), np.zeros(0), 0.1, 0.3, lights
    ).shape == (0, 5, 6)
