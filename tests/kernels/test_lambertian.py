"""Tests for kernels.lambertian: kernel vs numpy reference, analytic sphere, error paths."""

import numpy as np
import pytest

from kernels.lambertian import (
    MIN_RELATIVE_DETERMINANT,
    LambertianResult,
    LambertianSolve,
    lambertian_stereo,
    lambertian_stereo_reference,
)

# Kernel vs reference (float32 kernel with one refinement step vs float64 solve).
ATOL_NORMAL = 2e-5  # per normal component
RTOL_ALBEDO = 2e-5
ATOL_RESIDUAL = 2e-7  # residual RMS, absolute ...
RTOL_RESIDUAL = 1e-4  # ... plus relative
# The two drivers of the kernel (pixel runs on CPU, one pixel per thread on GPU), on the CPU.
ATOL_DRIVERS = 1e-6
# Analytic sphere, noise free (the brief's targets).
SPHERE_ANGLE_TOL = 1e-4  # rad
SPHERE_ALBEDO_RTOL = 1e-5
SPHERE_RESIDUAL_TOL = 1e-6
# Pixels whose light subset has 27 det / trace^3 within this factor of MIN_RELATIVE_DETERMINANT
# may legitimately be classified differently by float32 and float64.
CONDITION_TIE_FACTOR = 2.0

PAPER_POLAR_DEG = 35.8
SPHERE_ALBEDO = 0.85  # the paper's mouseball


# ----------------------------------------------------------------------------------------------
# Scene builders
# ----------------------------------------------------------------------------------------------


def ring_lights(polar_deg=PAPER_POLAR_DEG, n=12):
    """The paper's rig: fixed polar angle, azimuths 0, 30, ..., 330 deg (CONVENTIONS.md frame)."""
    th = np.deg2rad(polar_deg)
    ph = np.deg2rad(np.arange(n) * 360.0 / n)
    return np.stack(
        [np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.full(n, np.cos(th))], axis=1
    )


def random_lights(rng, k, polar_deg):
    """k unit lights, azimuths stratified (so every set of all k spans 3-D), random polar."""
    ph = 2 * np.pi * (np.arange(k) + rng.uniform(-0.3, 0.3, k)) / k
    th = np.deg2rad(rng.uniform(*polar_deg, k))
    return np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], axis=1)


def random_normals(rng, shape, max_polar_deg):
    """Unit normals uniform on the spherical cap of the given polar radius around +z."""
    z = rng.uniform(np.cos(np.deg2rad(max_polar_deg)), 1.0, shape)
    ph = rng.uniform(0, 2 * np.pi, shape)
    s = np.sqrt(1 - z * z)
    return np.stack([s * np.cos(ph), s * np.sin(ph), z], axis=-1)


def used_observations(images, shadow_fraction, saturation):
    """The drop rule restated (docstring of lambertian_stereo), to locate threshold ties."""
    finite = np.isfinite(images)
    intensity = np.where(finite, images, 0).astype(np.float32)
    thr = np.float32(shadow_fraction) * np.maximum(intensity.max(axis=0), 0)
    used = finite & (intensity > 0) & (intensity >= thr)
    if saturation is not None:
        used &= intensity < np.float32(saturation)
    return used


def relative_det(lights, used):
    """27 det(M) / trace(M)^3 per pixel in float64, M = sum of L L^T over the used lights."""
    a = lights.astype(np.float64)
    m = np.einsum("khw,ki,kj->hwij", used.astype(np.float64), a, a)
    tr = np.trace(m, axis1=2, axis2=3)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(tr > 0, 27 * np.linalg.det(m) / tr**3, 0.0)


def scene_all_used(rng, k, shape=(23, 75)):
    """Every observation usable: normals within 20 deg of +z, lights within 50 deg, so
    n.L >= cos 70 deg and the darkest observation is > 0.3 of the brightest."""
    lights = random_lights(rng, k, (15, 50))
    normals = random_normals(rng, shape, 20)
    albedo = rng.uniform(0.3, 0.9, shape)
    images = albedo[None] * np.einsum("hwc,kc->khw", normals, lights)
    images += rng.normal(0, 1e-3, images.shape)
    return images.astype(np.float32), lights


def scene_with_drops(rng, k, shape=(23, 75), shadow_fraction=0.1, saturation=0.95):
    """Attached and cast shadows, saturated and non-finite observations, with every value kept
    clear of the shadow and saturation thresholds (no ties between float32 evaluations)."""
    lights = random_lights(rng, k, (10, 75))
    normals = random_normals(rng, shape, 70)
    albedo = rng.uniform(0.3, 0.9, shape)
    images = albedo[None] * np.maximum(0, np.einsum("hwc,kc->khw", normals, lights))
    images += rng.normal(0, 1e-3, images.shape)  # below 0.905 < saturation
    u = rng.uniform(size=images.shape)
    images = np.where(u < 0.15, images * rng.uniform(0, 0.03, images.shape), images)  # cast
    images = np.where((u >= 0.15) & (u < 0.20), rng.uniform(0.97, 1.2, images.shape), images)
    images[(u >= 0.20) & (u < 0.23)] = np.nan
    images[(u >= 0.23) & (u < 0.24)] = np.inf
    images[(u >= 0.24) & (u < 0.25)] = -np.inf
    images = images.astype(np.float32)
    brightest = np.maximum(np.where(np.isfinite(images), images, 0).max(axis=0), 0)
    thr = np.float32(shadow_fraction) * brightest
    near = (images > 0.5 * thr) & (images < 2 * thr)  # never the brightest itself
    images = np.where(near, 0.25 * thr, images).astype(np.float32)
    return images, lights


def render_sphere(lights, shape=(96, 107), center=(47.3, 52.8), radius=40.0, albedo=SPHERE_ALBEDO):
    """Noise-free Lambertian sphere, I = Q max(0, n.L), in the CONVENTIONS.md frame.

    Returns images (K, H, W) float32, true normals (H, W, 3) float64 (zero off the sphere) and
    the on-sphere mask.
    """
    rows, cols = np.mgrid[0 : shape[0], 0 : shape[1]].astype(np.float64)
    x = cols - center[1]
    y = -(rows - center[0])  # y = -row: up in the image
    z2 = radius**2 - x**2 - y**2
    on = z2 > 0
    normals = np.zeros(shape + (3,))
    normals[on] = np.stack([x[on], y[on], np.sqrt(z2[on])], axis=1) / radius
    shading = np.maximum(0, np.einsum("hwc,kc->khw", normals, lights))
    return (albedo * shading).astype(np.float32), normals, on


def angle_between(a, b):
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    return np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), np.sum(a * b, axis=-1))


def assert_results_close(got, ref, compare):
    """Numerical fields agree on ``compare`` (pixels valid in both)."""
    np.testing.assert_allclose(got.normals[compare], ref.normals[compare], rtol=0, atol=ATOL_NORMAL)
    np.testing.assert_allclose(got.albedo[compare], ref.albedo[compare], rtol=RTOL_ALBEDO)
    np.testing.assert_allclose(
        got.residual_rms[compare], ref.residual_rms[compare], rtol=RTOL_RESIDUAL, atol=ATOL_RESIDUAL
    )


def assert_invalid_zero(res):
    bad = ~res.valid
    assert np.all(res.normals[bad] == 0)
    assert np.all(res.albedo[bad] == 0)
    assert np.all(res.residual_rms[bad] == 0)


# ----------------------------------------------------------------------------------------------
# Kernel vs reference
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("k", [3, 5, 12, 20])
def test_matches_reference_all_observations_used(k):
    rng = np.random.default_rng(100 + k)
    images, lights = scene_all_used(rng, k)
    got = lambertian_stereo(images, lights)
    ref = lambertian_stereo_reference(images, lights)
    assert np.all(got.n_used == k) and np.all(ref.n_used == k)
    assert got.valid.all() and ref.valid.all()
    assert_results_close(got, ref, got.valid)
    # The noise (1e-3) shows up in the residual once there are redundant observations.
    if k > 3:
        assert np.median(ref.residual_rms) > 2e-4


@pytest.mark.parametrize("k", [3, 5, 12, 20])
def test_matches_reference_with_dropped_observations(k):
    rng = np.random.default_rng(200 + k)
    images, lights = scene_with_drops(rng, k)
    kwargs = dict(shadow_fraction=0.1, saturation=0.95)
    got = lambertian_stereo(images, lights, **kwargs)
    ref = lambertian_stereo_reference(images, lights, **kwargs)

    used = used_observations(images, **kwargs)
    np.testing.assert_array_equal(got.n_used, used.sum(axis=0))
    np.testing.assert_array_equal(ref.n_used, used.sum(axis=0))
    assert got.n_used.min() < k  # the scene does drop observations

    rel = relative_det(lights, used) / MIN_RELATIVE_DETERMINANT
    tie = (rel > 1 / CONDITION_TIE_FACTOR) & (rel < CONDITION_TIE_FACTOR)
    assert tie.mean() < 0.1
    np.testing.assert_array_equal(got.valid[~tie], ref.valid[~tie])
    assert got.valid.any()
    if k >= 5:
        assert (~got.valid).any()  # some pixels keep fewer than 3 observations
    assert_results_close(got, ref, got.valid & ref.valid)
    assert_invalid_zero(got)
    assert_invalid_zero(ref)


def test_drivers_agree():
    """The per-pixel driver (used on GPUs) and the pixel-run driver (CPUs) give one answer."""
    rng = np.random.default_rng(7)
    images, lights = scene_with_drops(rng, 12, shape=(9, 70))
    solve = LambertianSolve(images, lights, saturation=0.95)
    runs = solve.run(per_pixel=False, out=solve.new_output())
    pixels = solve.run(per_pixel=True, out=solve.new_output())
    np.testing.assert_array_equal(runs.valid, pixels.valid)
    np.testing.assert_array_equal(runs.n_used, pixels.n_used)
    for name in ("normals", "albedo", "residual_rms"):
        np.testing.assert_allclose(
            getattr(runs, name), getattr(pixels, name), rtol=0, atol=ATOL_DRIVERS
        )


def test_min_observations_and_mask():
    rng = np.random.default_rng(3)
    images, lights = scene_with_drops(rng, 12)
    mask = rng.uniform(size=images.shape[1:]) < 0.7
    full = lambertian_stereo(images, lights, saturation=0.95)
    for fn in (lambertian_stereo, lambertian_stereo_reference):
        res = fn(images, lights, saturation=0.95, min_observations=6, mask=mask)
        assert not res.valid[~mask].any()
        assert np.all(res.n_used[~mask] == 0)
        np.testing.assert_array_equal(res.n_used[mask], full.n_used[mask])
        expect = full.valid & mask & (full.n_used >= 6)
        np.testing.assert_array_equal(res.valid, expect)
        assert_invalid_zero(res)
    masked = lambertian_stereo(images, lights, saturation=0.95, min_observations=6, mask=mask)
    np.testing.assert_array_equal(masked.normals[masked.valid], full.normals[masked.valid])


@pytest.mark.parametrize(
    "fn", [lambertian_stereo, lambertian_stereo_reference], ids=["kernel", "reference"]
)
def test_drop_rule_edges(fn):
    """Exact threshold values: I == shadow_fraction * max is kept, I == saturation is dropped,
    the brightest counts saturated values, non-finite values are ignored."""
    lights = ring_lights(n=8)
    pixel = np.array([1.0, 0.5, 0.5, 0.5, 0.25, np.nan, np.inf, -np.inf], np.float32)
    images = np.broadcast_to(pixel[:, None, None], (8, 1, 3))
    assert fn(images, lights, shadow_fraction=0.5).n_used[0, 0] == 4
    assert fn(images, lights, shadow_fraction=0.5, saturation=1.0).n_used[0, 0] == 3
    assert fn(images, lights, shadow_fraction=0.25).n_used[0, 0] == 5
    assert fn(images, lights, shadow_fraction=0.0, saturation=0.5).n_used[0, 0] == 1
    zero = np.zeros((8, 1, 3), np.float32)  # I <= 0 is always shadowed
    res = fn(zero, lights, shadow_fraction=0.0)
    assert np.all(res.n_used == 0) and not res.valid.any()


def test_coplanar_lights_are_invalid():
    """Three lights in one plane through the origin: A^T A is singular at every pixel."""
    th = np.deg2rad([0.0, 40.0, 80.0])
    lights = np.stack([np.sin(th), np.zeros(3), np.cos(th)], axis=1)  # all in the x-z plane
    images = np.full((3, 4, 40), 0.5, np.float32)
    for fn in (lambertian_stereo, lambertian_stereo_reference):
        res = fn(images, lights, shadow_fraction=0.0)
        assert np.all(res.n_used == 3)
        assert not res.valid.any()
        assert_invalid_zero(res)


def test_input_conversion_and_output_contract():
    rng = np.random.default_rng(11)
    images, lights = scene_all_used(rng, 5, shape=(6, 40))
    base = lambertian_stereo(images, lights)
    # float64, non-contiguous (a (H, W, K) stack viewed as (K, H, W)): same answer.
    hwk = np.ascontiguousarray(images.transpose(1, 2, 0)).astype(np.float64)
    other = lambertian_stereo(hwk.transpose(2, 0, 1), lights.tolist())
    np.testing.assert_array_equal(other.normals, base.normals)
    assert isinstance(base, LambertianResult)
    assert base.normals.shape == (6, 40, 3) and base.normals.dtype == np.float32
    assert base.albedo.shape == (6, 40) and base.albedo.dtype == np.float32
    assert base.n_used.dtype == np.int32 and base.valid.dtype == bool
    assert base.residual_rms.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(base.normals, axis=-1), 1, atol=1e-6)
    empty = lambertian_stereo(np.zeros((4, 0, 7), np.float32), lights[:4])
    assert empty.normals.shape == (0, 7, 3) and empty.valid.shape == (0, 7)


# ----------------------------------------------------------------------------------------------
# Analytic truth: a Lambertian sphere under the paper's ring of lights
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("shadow_fraction", [0.0, 0.1, 0.8])
@pytest.mark.parametrize(
    "fn", [lambertian_stereo, lambertian_stereo_reference], ids=["kernel", "reference"]
)
def test_sphere_analytic(fn, shadow_fraction):
    lights = ring_lights()
    images, normals, on = render_sphere(lights)
    res = fn(images, lights, shadow_fraction=shadow_fraction)

    lit = np.einsum("hwc,kc->khw", normals, lights) > 0
    used = used_observations(images, shadow_fraction, None)
    np.testing.assert_array_equal(res.n_used, used.sum(axis=0))
    assert np.all(res.n_used[~on] == 0)
    # Three lights of the ring 30 deg apart are the worst subset and still well conditioned,
    # so exactly the pixels with >= 3 used observations are valid ...
    np.testing.assert_array_equal(res.valid, res.n_used >= 3)
    # ... and pixels with fewer than 3 lit observations never are.
    assert not res.valid[lit.sum(axis=0) < 3].any()
    if shadow_fraction == 0.8:
        assert np.any(res.valid & (res.n_used == 3))  # the 3-observation case is exercised
    if shadow_fraction == 0.0:
        np.testing.assert_array_equal(res.valid, on & (lit.sum(axis=0) >= 3))

    v = res.valid
    assert v.sum() > 0.9 * on.sum() * (0.5 if shadow_fraction == 0.8 else 1.0)
    assert angle_between(res.normals[v], normals[v]).max() < SPHERE_ANGLE_TOL
    np.testing.assert_allclose(res.albedo[v], SPHERE_ALBEDO, rtol=SPHERE_ALBEDO_RTOL)
    assert res.residual_rms[v].max() < SPHERE_RESIDUAL_TOL
    assert_invalid_zero(res)


def test_sphere_frame():
    """CONVENTIONS.md frame: +x toward larger column, +y toward smaller row (up), +z to the camera."""
    lights = ring_lights()
    images, _, _ = render_sphere(lights, shape=(81, 81), center=(40.0, 40.0), radius=30.0)
    res = lambertian_stereo(images, lights)
    np.testing.assert_allclose(res.normals[40, 40], [0, 0, 1], atol=1e-5)
    np.testing.assert_allclose(res.normals[40, 55], [0.5, 0, np.sqrt(0.75)], atol=1e-5)
    np.testing.assert_allclose(res.normals[25, 40], [0, 0.5, np.sqrt(0.75)], atol=1e-5)


# ----------------------------------------------------------------------------------------------
# Error paths
# ----------------------------------------------------------------------------------------------

_IMAGES = np.ones((4, 5, 6), np.float32)
_LIGHTS = ring_lights(n=4)


@pytest.mark.parametrize(
    "fn", [lambertian_stereo, lambertian_stereo_reference], ids=["kernel", "reference"]
)
@pytest.mark.parametrize(
    "images, lights, kwargs, match",
    [
        (np.ones((5, 6)), _LIGHTS, {}, r"images must be \(K, H, W\) with K >= 3, got \(5, 6\)"),
        (np.ones((4, 5, 6, 1)), _LIGHTS, {}, r"images must be \(K, H, W\).*got \(4, 5, 6, 1\)"),
        (np.ones((2, 5, 6)), _LIGHTS[:2], {}, r"K >= 3, got \(2, 5, 6\)"),
        (_IMAGES, _LIGHTS[:, :2], {}, r"lights must be \(K, 3\), got \(4, 2\)"),
        (_IMAGES, _LIGHTS.ravel(), {}, r"lights must be \(K, 3\), got \(12,\)"),
        (_IMAGES, _LIGHTS[:3], {}, r"K = images.shape\[0\] = 4, got \(3, 3\)"),
        (_IMAGES, np.where(np.eye(4, 3) > 0, np.nan, _LIGHTS), {}, "lights must be finite"),
        (_IMAGES.astype(complex), _LIGHTS, {}, "images must be a real numeric array"),
        (_IMAGES, _LIGHTS, {"mask": np.ones((6, 5), bool)}, r"mask must be \(H, W\) = \(5, 6\)"),
        (_IMAGES, _LIGHTS, {"shadow_fraction": 1.5}, "shadow_fraction must be in"),
        (_IMAGES, _LIGHTS, {"saturation": np.inf}, "saturation must be finite"),
        (_IMAGES, _LIGHTS, {"min_observations": 2}, "min_observations must be >= 3"),
        (_IMAGES, _LIGHTS, {"min_observations": 3.5}, "min_observations must be an integer"),
    ],
)
def test_errors(fn, images, lights, kwargs, match):
    with pytest.raises(ValueError, match=match):
        fn(images, lights, **kwargs)


# ----------------------------------------------------------------------------------------------
# The prepare/launch object
# ----------------------------------------------------------------------------------------------


def _assert_same_result(a, b):
    for name in LambertianResult.__dataclass_fields__:
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype and x.shape == y.shape, name
        np.testing.assert_array_equal(x, y, err_msg=name)


def test_solve_object_is_the_one_call_version():
    """LambertianSolve.run gives lambertian_stereo's result bit for bit, into one preallocated
    output that every run reuses; new_output() gives independent ones."""
    rng = np.random.default_rng(5)
    images, lights = scene_with_drops(rng, 12, shape=(9, 70))
    mask = rng.uniform(size=images.shape[1:]) < 0.8
    want = lambertian_stereo(images, lights, saturation=0.95, mask=mask)
    solve = LambertianSolve(images, lights, saturation=0.95, mask=mask)
    assert solve.shape == (9, 70)
    first = solve.run()
    assert first is solve.output and isinstance(first, LambertianResult)
    _assert_same_result(first, want)
    first.normals[:] = np.nan  # the next run overwrites the same arrays
    assert solve.run() is first
    _assert_same_result(first, want)
    other = solve.run(out=solve.new_output())
    assert other is not first and other.normals is not first.normals
    _assert_same_result(other, want)
    # Against the numpy reference too (the kernel's tolerances).
    ref = lambertian_stereo_reference(images, lights, saturation=0.95, mask=mask)
    both = first.valid & ref.valid
    assert both.sum() > 0.5 * mask.sum()
    assert_results_close(first, ref, both)


def test_solve_object_errors():
    with pytest.raises(ValueError, match=r"K >= 3"):
        LambertianSolve(np.ones((2, 4, 5)), _LIGHTS[:2])
    with pytest.raises(ValueError, match=r"mask must be \(H, W\)"):
        LambertianSolve(_IMAGES, _LIGHTS, mask=np.ones((2, 2), bool))
    solve = LambertianSolve(_IMAGES, _LIGHTS)
    with pytest.raises(ValueError, match="out must be a LambertianResult"):
        solve.run(out=np.empty((5, 6, 3), np.float32))
    wrong = LambertianSolve(np.ones((4, 3, 3), np.float32), _LIGHTS).new_output()
    with pytest.raises(ValueError, match=r"out.normals must be .* shape \(5, 6, 3\)"):
        solve.run(out=wrong)
