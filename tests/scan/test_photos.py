"""Photographs with known lights: the DiLiGenT layout, RTI .lp files, and the real data."""

from pathlib import Path

import numpy as np
import pytest

from acquisition.evaluation.figures import angular_error_deg
from acquisition.reconstruction.corrections import CorrectionConfig
from acquisition.reconstruction.pipeline import (
    PhotometricConfig,
    ReconstructConfig,
    reconstruct_photos,
)
from acquisition.scan.photos import PhotoSetError, load_photo_set
from scripts.cli import main
from tests.diligent import DATA, needs_data
from tests.photo_sets import LIGHTS, write_photo_set

# The benchmark's own least-squares baseline (Shi et al. 2016): every observation used,
# no shadow handling.  Our least squares with shadow_fraction = 0 is the same estimator
# up to preprocessing the paper does not pin down (gray = mean of the intensity-corrected
# channels here; observations <= 0 are always dropped): measured ball 4.28°, cat 8.41°.
BASELINE_DEG = {"ballPNG": 4.10, "catPNG": 8.41}
BASELINE_TOL_DEG = 0.3


def _truth(obj):
    scipy_io = pytest.importorskip("scipy.io")
    gt = scipy_io.loadmat(str(DATA / obj / "Normal_gt.mat"))["Normal_gt"]
    return gt, np.linalg.norm(gt, axis=-1) > 0


def _sphere_photos(folder: Path, lights, lp: bool, bits=16, color=True):
    """Render a Lambertian sphere under the given lights into a photo folder."""
    return write_photo_set(folder, lights, lp=lp, bits=bits, color=color, size=48)


@pytest.mark.parametrize("lp", [False, True])
@pytest.mark.parametrize("bits", [8, 16])
def test_synthetic_photo_folder_round_trip(tmp_path, lp, bits):
    n, inside = _sphere_photos(tmp_path / "p", LIGHTS, lp=lp, bits=bits)
    ps = load_photo_set(tmp_path / "p")
    assert ps.layout == ("lp" if lp else "diligent")
    assert ps.images.shape == (6, 48, 48) and np.array_equal(ps.mask, inside)
    np.testing.assert_allclose(np.linalg.norm(ps.lights, axis=1), 1.0)
    rec = reconstruct_photos(
        tmp_path / "p",
        None,
        ReconstructConfig(photometric=PhotometricConfig(shadow_fraction=0.0, model="lambertian")),
    )
    lit = inside & (np.sum((n @ ps.lights.T) > 0.05, axis=-1) == 6)
    err = angular_error_deg(rec.normals, n)[lit]
    assert err.max() < (0.5 if bits == 8 else 0.05)


def test_photo_folder_errors(tmp_path):
    _sphere_photos(tmp_path / "p", LIGHTS, lp=False)
    (tmp_path / "p" / "light_directions.txt").write_text("0 0 1\n0.1 0 1\n")
    with pytest.raises(PhotoSetError, match="6 images but 2 light directions"):
        load_photo_set(tmp_path / "p")
    (tmp_path / "p" / "light_directions.txt").write_text("0 0 1\n" * 5 + "0 x 1\n")
    with pytest.raises(PhotoSetError, match=r"light_directions.txt:6: not a number"):
        load_photo_set(tmp_path / "p")
    _sphere_photos(tmp_path / "q", LIGHTS, lp=True)
    (tmp_path / "q" / "lights.lp").write_text("7\nimg_000.png 0 0 1\n")
    with pytest.raises(PhotoSetError, match="header says 7 images"):
        load_photo_set(tmp_path / "q")
    with pytest.raises(PhotoSetError, match="no such file"):
        load_photo_set(tmp_path / "missing")


def test_photometric_command_writes_the_layout(tmp_path, capsys):
    _sphere_photos(tmp_path / "p", LIGHTS, lp=True)
    assert main(["photometric", str(tmp_path / "p"), str(tmp_path / "o"), "-q"]) == 0
    assert {p.name for p in (tmp_path / "o").iterdir()} == {
        "normals.png",
        "albedo.png",
        "mask.png",
        "result.json",
        "confidence.png",
        ".reliefscan-output.json",
    }
    assert main(["photometric", str(tmp_path / "nope"), str(tmp_path / "o2"), "-q"]) == 2
    assert "no such file" in capsys.readouterr().err
    assert not (tmp_path / "o2").exists()


@needs_data
def test_evaluator_reproduces_the_published_baseline_file():
    scipy_io = pytest.importorskip("scipy.io")
    gt, m = _truth("ballPNG")
    l2 = scipy_io.loadmat(str(DATA / "estNormalNonLambert" / "ballPNG_Normal_l2.mat"))["Normal_L2"]
    assert angular_error_deg(l2, gt)[m].mean() == pytest.approx(4.10, abs=0.01)


@pytest.mark.slow
@needs_data
@pytest.mark.parametrize("obj", ["ballPNG", "catPNG"])
def test_plain_least_squares_on_diligent_matches_the_published_baseline(obj):
    gt, m = _truth(obj)
    # every observation, clipped ones included: the baseline's estimator
    cfg = ReconstructConfig(
        corrections=CorrectionConfig(saturation=1.0),
        photometric=PhotometricConfig(shadow_fraction=0.0, model="lambertian", robust=False),
    )
    rec = reconstruct_photos(DATA / obj, None, cfg)
    assert rec.mask[m].all()
    err = angular_error_deg(rec.normals, gt)[m].mean()
    assert err == pytest.approx(BASELINE_DEG[obj], abs=BASELINE_TOL_DEG)
