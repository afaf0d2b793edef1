"""The diffuse falloff (kernels.ward.falloff) in the robust rounds, against analytic truth."""

import numpy as np
import pytest

from acquisition.evaluation.figures import angular_error_deg
from kernels.lambertian import lambertian_stereo
from kernels.ward.falloff import FALLOFF_CANDIDATES, falloff
from kernels.ward.robust import robust_ward_refine
from tests.photo_sets import sphere_frame

MAX_ERROR_DEG = 0.5


def _lights(n=48, seed=3):
    """n unit lights 5-45 deg off the view axis (DiLiGenT's range), azimuths spread."""
    rng = np.random.default_rng(seed)
    az = np.linspace(0, 2 * np.pi, n, endpoint=False) + rng.uniform(0, 0.1, n)
    polar = np.radians(rng.uniform(5, 45, n))
    return np.stack([np.sin(polar) * np.cos(az), np.sin(polar) * np.sin(az), np.cos(polar)], -1)


def _sphere(a, b, noise=0.001, seed=4):
    """A sphere (tilts up to 63 deg, albedo varying 0.4-0.8) rendered with
    I = albedo f(cos_i) cos_i, f = 1 - a (1 - cos_i)^b, plus Gaussian noise."""
    rng = np.random.default_rng(seed)
    x, y, n, inside = sphere_frame(36, 36, span=2.3, max_r2=0.8)
    albedo = 0.6 + 0.2 * np.sin(3 * x) * np.cos(2 * y)
    lights = _lights()
    c = np.maximum(np.einsum("kc,hwc->khw", lights, n), 0)
    img = albedo * c * falloff(c, a, b) + rng.normal(0, noise, c.shape)
    return img.astype(np.float32), lights, n, inside, albedo


def test_falloff_function():
    c = np.array([0.0, 0.25, 0.5, 1.0], np.float32)
    np.testing.assert_allclose(falloff(c, 0.3, 2.0), 1 - 0.3 * (1 - c) ** 2, rtol=1e-6)
    assert falloff(np.float32(1.0), 0.5, 4.0) == 1.0
    np.testing.assert_array_equal(falloff(c, 0.0, 1.0), 1.0)
    assert FALLOFF_CANDIDATES[0] == (0.0, 1.0)  # the plain model is always a candidate


@pytest.mark.parametrize("a, b", [(0.3, 2.0), (0.2, 1.0)])
def test_robust_rounds_recover_the_falloff_and_unbiased_normals(a, b):
    img, lights, n_true, inside, albedo = _sphere(a, b)
    lam = lambertian_stereo(img, lights, shadow_fraction=0.1, mask=inside)
    plain = robust_ward_refine(
        img,
        lights,
        lam.normals,
        lam.albedo,
        lam.valid,
        0.6,
        0.0,
        1.0,
        refit=False,
        diffuse_falloff=False,
    )
    err_plain = angular_error_deg(plain.normals, n_true)[inside]
    assert err_plain.mean() > 1.0  # the falloff biases the Lambertian model's normals
    r = robust_ward_refine(
        img, lights, lam.normals, lam.albedo, lam.valid, 0.6, 0.0, 1.0, refit=False
    )
    assert (r.params["falloff_a"], r.params["falloff_b"]) == (a, b)
    err = angular_error_deg(r.normals, n_true)[inside]
    assert err.max() < MAX_ERROR_DEG, err.max()
    np.testing.assert_allclose(r.albedo[inside], albedo[inside], rtol=0.01)


def test_no_falloff_chosen_on_a_lambertian_sphere():
    img, lights, n_true, inside, _ = _sphere(0.0, 1.0)
    lam = lambertian_stereo(img, lights, shadow_fraction=0.1, mask=inside)
    r = robust_ward_refine(
        img, lights, lam.normals, lam.albedo, lam.valid, 0.6, 0.0, 1.0, refit=False
    )
    assert r.params["falloff_a"] == 0.0
    assert angular_error_deg(r.normals, n_true)[inside].max() < MAX_ERROR_DEG
