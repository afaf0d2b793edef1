"""Ward photometric stereo over simulated scans and real photographs: the issue's figures."""

import json

import numpy as np
import pytest

from acquisition.evaluation.figures import angular_error_deg
from acquisition.export.outputs import read_maps
from acquisition.reconstruction.pipeline import (
    PhotometricConfig,
    ReconstructConfig,
    reconstruct,
    reconstruct_photos,
)
from acquisition.scan.imageio import read_image
from acquisition.simulator import quick_config, simulate
from scripts.cli import main
from tests.diligent import DATA, needs_data

PARAM_REL = 0.05  # fitted ρ_L, ρ_s, β within 5 % of the truth
BALLBEARING_TILT60_MAX_DEG = 1.0
LAMBERTIAN_RATIO_MIN = 5.0
DILIGENT_MAX_DEG = {"ballPNG": 2.0, "catPNG": 5.1}  # measured 1.90, 5.02 (README)


def _photometric_errors(scan, out):
    tru = read_maps(scan / "truth")
    obj = read_image(scan / "truth" / "object_mask.png") > 0
    tilt = np.degrees(np.arccos(np.clip(tru.normals[..., 2], -1, 1)))
    n = (
        read_maps(out).normals
        if not (out / "normals_photometric.png").is_file()
        else read_maps_photometric(out)
    )
    return angular_error_deg(n, tru.normals), obj, tilt


def read_maps_photometric(out):
    from acquisition.export.outputs import decode_normals

    return decode_normals(read_image(out / "normals_photometric.png"))[0]


@pytest.fixture(scope="module")
def ballbearing(tmp_path_factory):
    base = tmp_path_factory.mktemp("bb")
    return simulate(base / "scan", quick_config("ballbearing", 0.05, color=False))


@pytest.mark.slow
def test_ballbearing_global_ward_fit_restores_the_sphere(ballbearing, tmp_path):
    out_l, out_w = tmp_path / "lam", tmp_path / "ward"
    assert main(["reconstruct", str(ballbearing), str(out_l), "--model", "lambertian", "-q"]) == 0
    assert main(["reconstruct", str(ballbearing), str(out_w), "--ward-mode", "global", "-q"]) == 0
    e_l, obj, tilt = _photometric_errors(ballbearing, out_l)
    e_w, _, _ = _photometric_errors(ballbearing, out_w)
    sel = obj & (tilt <= 60)
    assert e_w[sel].mean() <= BALLBEARING_TILT60_MAX_DEG, e_w[sel].mean()
    assert e_l[sel].mean() >= LAMBERTIAN_RATIO_MIN * e_w[sel].mean(), (
        e_l[sel].mean(),
        e_w[sel].mean(),
    )
    w = json.loads((out_w / "result.json").read_text())["photometric"]["ward"]
    assert w["lobe_observed"]
    for k, true in (("rho_L", 0.22), ("rho_s", 0.15), ("beta", 0.25)):
        assert abs(w["params"][k] / true - 1) <= PARAM_REL, (k, w["params"][k])
    assert len(w["history"]) == w["iterations"] and all("psi" in h for h in w["history"])


@pytest.mark.slow
def test_mouseball_reports_no_lobe_and_keeps_lambertian_normals(tmp_path):
    scan = simulate(tmp_path / "scan", quick_config("mouseball", 0.25, color=False))
    lam = reconstruct(
        scan, None, ReconstructConfig(photometric=PhotometricConfig(model="lambertian"))
    )
    for mode in ("global", "per_pixel"):
        rec = reconstruct(
            scan, None, ReconstructConfig(photometric=PhotometricConfig(ward_mode=mode))
        )
        w = rec.result["photometric"]["ward"]
        assert not w["lobe_observed"] or w["params"]["rho_s"] < 0.01, w["params"]
        tru = read_maps(scan / "truth").normals
        obj = read_image(scan / "truth" / "object_mask.png") > 0
        err_w = angular_error_deg(rec.normals_photometric, tru)[obj].mean()
        err_l = angular_error_deg(lam.normals_photometric, tru)[obj].mean()
        assert err_w <= err_l + 1e-3, (mode, err_w, err_l)


@needs_data
@pytest.mark.slow
@pytest.mark.parametrize("obj", ["ballPNG", "catPNG"])
def test_diligent_ward_beats_the_published_baseline(obj):
    scipy_io = pytest.importorskip("scipy.io")
    gt = scipy_io.loadmat(str(DATA / obj / "Normal_gt.mat"))["Normal_gt"]
    m = np.linalg.norm(gt, axis=-1) > 0
    rec = reconstruct_photos(DATA / obj, None)
    n = np.where(rec.mask[..., None], rec.normals, 0.0)  # invalid pixels count as wrong (90°)
    n[~rec.mask] = (1.0, 0.0, 0.0)
    err = angular_error_deg(n, gt)[m].mean()
    assert err <= DILIGENT_MAX_DEG[obj], err
