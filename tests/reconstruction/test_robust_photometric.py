"""The robust per-pixel refinement (kernels.ward.robust) against analytic truth, and on DiLiGenT."""

import numpy as np
import pytest

from acquisition.evaluation.figures import angular_error_deg
from kernels.lambertian import lambertian_stereo
from kernels.ward.robust import rejection_rule, robust_ward_refine
from tests.diligent import DATA, needs_data
from tests.photo_sets import sphere_frame

MAX_ERROR_DEG = 0.5  # the issue: normals within 0.5 deg of the truth
MAX_CLEAN_REJECTED = 0.05  # at most this share of the clean observations rejected


def _lights(n=40, seed=1):
    """n unit lights at elevations 35-80 deg, azimuths spread (a DiLiGenT-like dome)."""
    rng = np.random.default_rng(seed)
    az = np.linspace(0, 2 * np.pi, n, endpoint=False) + rng.uniform(0, 0.1, n)
    el = np.radians(rng.uniform(35, 80, n))
    return np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], -1)


def _corrupted_sphere(seed=2):
    """A Lambertian sphere (albedo 0.6, noise 0.002) with specular spikes (+0.5) on two
    observations and a cast shadow (x 0.5) on three observations of known pixels (lit ones:
    the shadowed values stay above the drop rule, so that only the robust fit can find
    them)."""
    rng = np.random.default_rng(seed)
    H = W = 40
    _, _, n, inside = sphere_frame(H, W, span=2.3, max_r2=0.8)  # tilts up to 63 deg
    L = _lights()
    clean = 0.6 * np.maximum(np.einsum("kc,hwc->khw", L, n), 0)
    img = clean + rng.normal(0, 0.002, clean.shape)
    injected = np.zeros(img.shape, bool)
    pix = np.flatnonzero(inside)
    chosen = rng.choice(pix, size=pix.size // 3, replace=False)
    for p in chosen:
        i, j = divmod(int(p), W)
        lit = np.flatnonzero(clean[:, i, j] > 0.3)
        pick = rng.choice(lit, size=5, replace=False)
        img[pick[:2], i, j] += 0.5  # specular spikes
        img[pick[2:], i, j] *= 0.5  # cast shadow
        injected[pick, i, j] = True
    return img.astype(np.float32), L, n, inside, injected


def test_rejection_map_finds_injected_spikes_and_shadows_and_normals_stay_true():
    img, L, n_true, inside, injected = _corrupted_sphere()
    lam = lambertian_stereo(img, L, shadow_fraction=0.1, mask=inside)
    err_start = angular_error_deg(lam.normals, n_true)[inside]
    assert err_start.max() > 5 * MAX_ERROR_DEG  # the corruption matters to least squares
    r = robust_ward_refine(img, L, lam.normals, lam.albedo, lam.valid, 0.6, 0.0, 1.0, refit=False)
    assert r.valid[inside].all()
    rej = r.rejected_observations
    assert rej[injected].all(), f"{(~rej[injected]).sum()} injected observations kept"
    clean_used = (~injected) & inside[None] & (img > 0.1 * img.max(axis=0))
    assert rej[clean_used].mean() < MAX_CLEAN_REJECTED, rej[clean_used].mean()
    counts = injected.sum(axis=0)
    assert np.all(r.rejected[counts > 0] >= counts[counts > 0])
    err = angular_error_deg(r.normals, n_true)[inside]
    assert err.max() < MAX_ERROR_DEG, err.max()
    np.testing.assert_allclose(r.albedo[inside], 0.6, atol=0.01)
    assert np.all(r.confidence[inside] <= 1) and r.confidence[counts > 0].max() < 1


def test_rejection_rule_keeps_half_and_the_scale_floor():
    L = _lights(24)
    n = np.array([[0.0, 0.0, 1.0]])
    model = 0.5 * np.maximum(L @ n.T, 0)
    use = model > 0
    # exact data: the MAD is 0, the floor (1 % of 0.5) keeps every observation
    assert not rejection_rule(model, model, use, n, L, np.array([0.5]), specular_cone_deg=0).any()
    # most observations off: rejecting them would leave fewer than half, so none is rejected
    wild = model.copy()
    wild[:18] += 1.0
    assert not rejection_rule(wild, model, use, n, L, np.array([0.5]), specular_cone_deg=0).any()
    # one spike: rejected
    one = model.copy()
    one[3] += 0.2
    assert np.flatnonzero(
        rejection_rule(one, model, use, n, L, np.array([0.5]), specular_cone_deg=0)
    ).tolist() == [3]


def test_robust_refine_rejects_bad_options():
    img, L, n, inside, _ = _corrupted_sphere()
    with pytest.raises(ValueError, match="rounds"):
        robust_ward_refine(img, L, n, np.ones(inside.shape), inside, 0.6, 0.0, 1.0, rounds=0)
    with pytest.raises(ValueError, match="albedo"):
        robust_ward_refine(img, L, n, np.ones(3), inside, 0.6, 0.0, 1.0)


@pytest.mark.slow  # real photographs (DiLiGenT's cat, 96 images)
@needs_data
def test_diligent_cat_every_pixel_valid_and_rejected_map_written(tmp_path):
    """The default command on real photographs: every object pixel valid, the maps written."""
    from acquisition.export.outputs import read_maps
    from acquisition.scan.imageio import read_image
    from scripts.cli import main

    scipy_io = pytest.importorskip("scipy.io")
    assert main(["photometric", str(DATA / "catPNG"), str(tmp_path / "o"), "-q"]) == 0
    maps = read_maps(tmp_path / "o")
    gt = scipy_io.loadmat(str(DATA / "catPNG" / "Normal_gt.mat"))["Normal_gt"]
    m = np.linalg.norm(gt, axis=-1) > 0
    assert maps.mask[m].all()
    rejected = read_image(tmp_path / "o" / "rejected.png")
    conf = read_image(tmp_path / "o" / "confidence.png")
    assert rejected.dtype == np.uint16 and rejected[m].mean() > 1 and rejected[~m].max() == 0
    assert conf[m].min() > 0 and conf[~m].max() == 0
    err = angular_error_deg(maps.normals, gt)[m].mean()
    assert err <= 5.1, err
    r = maps.result["photometric"]["robust"]
    assert r["rejected_observations"] == int(rejected.sum())
    assert len(r["per_light_rejected"]) == 96
