"""End to end: simulated scans through the real command line and the Python API."""

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from acquisition.evaluation.metrics import evaluate
from acquisition.export.outputs import read_maps
from scripts.cli import main

# Done-when figures of the foundation issue (mouseball at pitch 0.1 mm)
TILT50_MEAN_DEG = 0.3
DISK_MEAN_DEG = 1.5
ALBEDO_REL = 0.01


# White frames alone: least squares over 12 lights at σ = 0.5 % of full scale has a
# noise floor of ≈ 0.27° mean error (σ / (Q sinθ √(K/2)) per axis, Rayleigh mean);
# the simulator's flicker, dark noise and beam nonuniformity add to it.
WHITE_ONLY_TILT50_MEAN_DEG = 0.4


def _ps(rec):
    """The photometric normals (the fused surface's are in rec.normals when fused)."""
    return rec.normals_photometric if rec.normals_photometric is not None else rec.normals


@pytest.fixture(scope="module")
def mouseball(sims):
    """The done-when scan: ``reliefscan simulate mouseball S --pitch 0.1``, every default
    (noise, shadows, flicker, nonuniformity, fringes, colour)."""
    return sims.scan("mouseball", 0.1)


@pytest.fixture(scope="module")
def small_scan(tmp_path_factory):
    scan = tmp_path_factory.mktemp("small") / "scan"
    assert (
        main(["simulate", "flat", str(scan), "--pitch", "0.4", "--no-fringes", "--no-color", "-q"])
        == 0
    )
    return scan


@pytest.mark.slow
def test_mouseball_normals_and_albedo_meet_the_foundation_figures(mouseball, tmp_path):
    out = tmp_path / "out"
    assert main(["reconstruct", str(mouseball), str(out), "--model", "lambertian", "-q"]) == 0
    rep = evaluate(out, mouseball / "truth")
    # the Lambertian photometric normals (normals.png then holds the fused surface's)
    t50 = rep["regions_photometric"]["object_tilt50"]
    disk = rep["regions_photometric"]["object"]
    assert t50["valid_fraction"] == 1.0
    assert t50["normals_deg"]["mean"] <= TILT50_MEAN_DEG, t50
    assert disk["valid_fraction"] > 0.98, disk
    assert disk["normals_deg"]["mean"] <= DISK_MEAN_DEG, disk
    assert abs(rep["albedo"]["median"] / 0.85 - 1) <= ALBEDO_REL, rep["albedo"]
    # the layout
    for name, dtype, shape in (
        ("normals.png", np.uint16, 3),
        ("albedo.png", np.uint16, 2),
        ("mask.png", np.uint8, 2),
    ):
        from acquisition.scan.imageio import read_image

        img = read_image(out / name)
        assert img.dtype == dtype and img.ndim == shape, name
    result = json.loads((out / "result.json").read_text())
    assert result["software"]["name"] == "reliefscan"
    assert result["config"]["photometric"]["shadow_fraction"] == 0.1
    assert result["runtime"]["arch"] == os.environ.get("RELIEFSCAN_TEST_ARCH", "cpu")
    assert "lambertian" in result["timings_s"]
    # every azimuth averaged its fringe means in, with the nominal 90° step recovered
    fm = result["photometric"]["fringe_means"]
    assert result["photometric"]["fringe_means_used"] == 12 * len({f["period_mm"] for f in fm})
    assert all(abs(f["step_deg"] - 90.0) < 1.0 for f in fm)


@pytest.mark.slow
def test_white_frames_alone_stay_near_the_noise_floor(mouseball):
    from acquisition import ReconstructConfig, reconstruct
    from acquisition.export.outputs import Maps
    from acquisition.reconstruction.pipeline import PhotometricConfig

    rec = reconstruct(
        mouseball,
        None,
        ReconstructConfig(photometric=PhotometricConfig(fringe_mean=False, model="lambertian")),
    )
    assert rec.result["photometric"]["fringe_means_used"] == 0
    rep = evaluate(Maps(_ps(rec), rec.albedo, rec.mask, rec.result), mouseball / "truth")
    assert rep["regions"]["object_tilt50"]["normals_deg"]["mean"] <= WHITE_ONLY_TILT50_MEAN_DEG
    assert abs(rep["albedo"]["median"] / 0.85 - 1) <= ALBEDO_REL


@pytest.mark.slow
def test_background_reads_flat_white(mouseball, tmp_path):
    """Outside the ball the background plane must come out as n = z, albedo = 1."""
    from acquisition import reconstruct

    rec = reconstruct(mouseball, None)
    from acquisition.scan.imageio import read_image

    obj = read_image(mouseball / "truth" / "object_mask.png") > 0
    bg = rec.mask & ~obj
    assert bg.sum() >= 0.25 * (~obj).sum()  # the medians cover most of the background
    nz = _ps(rec)[..., 2][bg]
    assert np.median(nz) > 0.9999
    assert np.median(rec.albedo[bg]) == pytest.approx(1.0, abs=0.01)


def test_python_api_reconstruct_returns_the_written_maps(small_scan, tmp_path):
    from acquisition import reconstruct

    rec = reconstruct(small_scan, tmp_path / "o")
    back = read_maps(tmp_path / "o")
    np.testing.assert_array_equal(back.mask, rec.mask)
    from acquisition.evaluation.figures import angular_error_deg

    ang = angular_error_deg(back.normals, rec.normals)[rec.mask]
    assert ang.max() < 0.005  # 16-bit quantization only


def test_reconstruct_refuses_a_non_empty_out(small_scan, tmp_path, capsys):
    out = tmp_path / "o"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    assert main(["reconstruct", str(small_scan), str(out), "-q"]) == 2
    assert "not empty" in capsys.readouterr().err
    assert [p.name for p in out.iterdir()] == ["keep.txt"]


def _broken_copy(src: Path, dst: Path, how: str) -> Path:
    shutil.copytree(src, dst)
    manifest = json.loads((dst / "scan.json").read_text())
    white = next(f for f in manifest["frames"] if f["role"] == "white")
    if how == "missing_frame":
        (dst / white["file"]).unlink()
    elif how == "truncated_png":
        p = dst / white["file"]
        p.write_bytes(p.read_bytes()[: p.stat().st_size // 2])
    elif how == "wrong_bit_depth":
        import cv2

        img = cv2.imread(str(dst / white["file"]), cv2.IMREAD_UNCHANGED)
        cv2.imwrite(str(dst / white["file"]), (img >> 8).astype(np.uint8))
    elif how == "no_theta":
        del manifest["geometry"]["polar_angle_deg"]
    elif how == "unknown_role":
        white["role"] = "ultraviolet"
    (dst / "scan.json").write_text(json.dumps(manifest))
    return dst


@pytest.mark.parametrize(
    "how, expect",
    [
        ("missing_frame", "frames["),
        ("truncated_png", "frames/"),
        ("wrong_bit_depth", "bit"),
        ("no_theta", "polar_angle_deg"),
        ("unknown_role", "ultraviolet"),
    ],
)
def test_broken_scans_fail_cleanly_and_write_nothing(small_scan, tmp_path, capsys, how, expect):
    scan = _broken_copy(small_scan, tmp_path / "broken", how)
    out = tmp_path / "out"
    code = main(["reconstruct", str(scan), str(out), "-q"])
    err = capsys.readouterr().err
    assert code == 2
    assert err.startswith("reliefscan: error: ") and err.count("\n") == 1, err
    assert expect in err, err
    assert "Traceback" not in err
    assert not out.exists()
    assert not any(p.name.startswith(".out") for p in tmp_path.iterdir())


def test_validate_command(small_scan, capsys):
    assert main(["validate", str(small_scan), "--deep", "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["valid"] and rep["roles"]["white"] == 12


def test_unknown_target_is_a_usage_error(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        main(["simulate", "teapot", str(tmp_path / "s")])
    assert e.value.code == 2


@pytest.mark.slow
def test_gamma_scan_with_recorded_response_matches_the_linear_scan(tmp_path):
    """The response is linearized before anything else: a gamma-2.2 camera gives the same normals."""
    from acquisition import reconstruct
    from acquisition.export.outputs import Maps

    errs = {}
    for name, extra in (("linear", []), ("gamma", ["--gamma", "2.2"])):
        scan = tmp_path / name
        assert (
            main(
                ["simulate", "mouseball", str(scan), "--pitch", "0.25", "--no-color", "-q", *extra]
            )
            == 0
        )
        rec = reconstruct(scan, None)
        rep = evaluate(Maps(_ps(rec), rec.albedo, rec.mask, rec.result), scan / "truth")
        errs[name] = rep["regions"]["object_tilt50"]["normals_deg"]["mean"]
        assert abs(rep["albedo"]["median"] / 0.85 - 1) <= ALBEDO_REL
    assert json.loads((tmp_path / "gamma" / "scan.json").read_text())["camera"]["response"] == {
        "type": "gamma",
        "gamma": 2.2,
    }
    assert errs["gamma"] <= 1.3 * errs["linear"] + 0.05, errs
