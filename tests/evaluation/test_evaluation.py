"""``reliefscan evaluate``: the paper's accuracy metrics, checked against analytic truth and
against the figures the pipeline tests compute on their own."""

import json
from pathlib import Path

import numpy as np
import pytest
import tifffile

from acquisition.evaluation.figures import (
    angular_error_deg,
    fit_sphere_center,
    sphere_deviation,
    wedge_depth,
)
from acquisition.evaluation.metrics import evaluate
from acquisition.export.outputs import read_maps
from acquisition.scan.imageio import read_image
from acquisition.simulator.targets import Wedge, pixel_grid
from scripts.cli import main
from tests.diligent import DATA, needs_data

SAME = dict(rel=1e-9, abs=1e-12)  # the report and the test compute the same numbers


def _sphere(H, W, pitch, R, cx, cy, top):
    x, y = pixel_grid(H, W, pitch)
    r2 = (x - cx) ** 2 + (y - cy) ** 2
    return x, y, np.where(r2 < R * R, top - R + np.sqrt(np.clip(R * R - r2, 0, None)), 0.0)


def test_sphere_fit_recovers_an_offset_sphere_and_its_noise():
    R, pitch = 5.0, 0.05
    x, y, h = _sphere(240, 260, pitch, R, cx=0.31, cy=-0.17, top=2 * R + 0.04)
    assert fit_sphere_center(h, x, y, R) == pytest.approx((0.31, -0.17, R + 0.04), abs=1e-6)
    rng = np.random.default_rng(3)
    noise = rng.normal(0, 0.003, h.shape)
    d = sphere_deviation(h + noise, x, y, R, pitch)
    # the top is matched to the noisy top: the offset it leaves is the apex mean of the noise
    assert d["fit"]["center_x_mm"] == pytest.approx(0.31, abs=2e-4)
    sel = d["_sel"]
    r = np.hypot(x - 0.31, y + 0.17)
    apex = r <= max(0.25, 2 * pitch)
    expect = noise[sel] - noise[apex].mean()
    assert d["deviation"]["mean_abs_mm"] == pytest.approx(np.abs(expect).mean(), rel=0.02)
    assert d["deviation"]["std_mm"] == pytest.approx(expect.std(), rel=0.02)
    assert d["deviation"]["within_0.2mm"] == 1.0
    # the top half is the visible disk less its rim pixel
    assert sel.sum() == pytest.approx(np.pi * (R - pitch) ** 2 / pitch**2, rel=0.01)


def test_sphere_deviation_ignores_a_height_offset_and_counts_holes():
    R, pitch = 4.0, 0.1
    x, y, h = _sphere(100, 100, pitch, R, 0.0, 0.0, 2 * R)
    h = h + 0.5  # a sphere resting 0.5 mm higher: the paper's top matching removes it
    h[50, 30:40] = np.nan
    d = sphere_deviation(h, x, y, R, pitch)
    assert d["deviation"]["mean_abs_mm"] < 1e-9
    assert d["hole_fraction"] == pytest.approx(10 / (d["_sel"].sum() + 10), rel=1e-9)


def test_wedge_depth_on_a_tilted_curved_base_is_the_cut():
    pitch = 0.02
    H, W = 200, 260
    x, y = pixel_grid(H, W, pitch)
    base = 3.0 + 0.3 * x - 0.2 * y + 0.05 * x * x - 0.04 * x * y + 0.06 * y * y  # quadratic: exact
    w = {"x": -1.0, "y": 0.3, "angle": -0.4, "length": 1.6, "width": 0.9, "depth": 0.3}
    cut = Wedge(**w).depth_at(x, y)
    h = base - cut
    all_cut = cut > 0
    core = cut >= 0.9 * 0.3
    assert wedge_depth(h, x, y, w, pitch, all_cut) == pytest.approx(np.median(cut[core]), abs=1e-9)
    # a groove 20 µm too shallow is reported 20 µm shallow
    assert wedge_depth(base - cut + 0.02 * (cut > 0), x, y, w, pitch, all_cut) == pytest.approx(
        np.median(cut[core]) - 0.02, abs=1e-9
    )


@pytest.mark.slow
def test_evaluate_reproduces_the_mouseball_figures_of_the_pipeline_tests(sims, tmp_path):
    scan, out = sims.scan("mouseball", 0.1), sims.out("mouseball", 0.1)
    rep = evaluate(out, scan / "truth", report_dir=tmp_path / "ev")
    # the fusion test's own computation (tests/reconstruction/test_fusion_pipeline.py)
    h = tifffile.imread(out / "height.tif").astype(np.float64)
    truth = tifffile.imread(scan / "truth" / "height.tif").astype(np.float64)
    obj = read_image(scan / "truth" / "object_mask.png") > 0
    # (over the object pixels the final measures: the fusion's rim test may leave some out)
    has = obj & np.isfinite(h)
    d = (h - truth)[has]
    o = rep["heights"]["height.tif"]["object"]
    assert rep["heights"]["height.tif"]["hole_fraction_object"] == pytest.approx(
        1 - has.sum() / obj.sum(), **SAME
    )
    assert o["mean_abs_mm"] == pytest.approx(np.abs(d).mean(), **SAME)
    assert o["std_mm"] == pytest.approx(d.std(), **SAME)
    H, W = h.shape
    yy, xx = np.mgrid[0:H, 0:W]
    in95 = np.hypot(xx + 0.5 - W / 2, yy + 0.5 - H / 2) * 0.1 < 0.95 * 22.7 / 2
    e = angular_error_deg(read_maps(out).normals, read_maps(scan / "truth").normals)[in95]
    r95 = rep["regions"]["sphere_r95"]["normals_deg"]
    assert r95["mean"] == pytest.approx(e.mean(), rel=1e-6) and r95["std"] == pytest.approx(
        e.std(), rel=1e-5
    )
    # the paper's comparison on the same maps: at least as good as the paper's hardware
    sph = rep["sphere"]
    for key, (mean_max, std_max) in {
        "structured_light": (0.067, 0.085),
        "final": (0.059, 0.076),
    }.items():
        dev = sph[key]["deviation"]
        assert dev["mean_abs_mm"] <= mean_max and dev["std_mm"] <= std_max, (key, dev)
        assert dev["within_0.2mm"] >= 0.98 and dev["p98_abs_mm"] <= 0.2
        assert sph[key]["fit"]["center_offset_mm"] < 0.01  # the true centre is (0, 0)
    n = sph["normals_top_half"]["normals_deg"]
    assert n["mean"] <= 3.3 and n["std"] <= 4.8 and n["median"] <= n["mean"]
    # files: the report and a histogram an image viewer opens
    files = rep["files"]
    img = read_image(files["histogram"])
    assert img.ndim == 3 and img.shape[2] == 3 and img.dtype == np.uint8 and img.std() > 0
    on_disk = json.loads(Path(files["report"]).read_text())
    assert on_disk["sphere"]["final"]["deviation"]["mean_abs_mm"] == pytest.approx(
        sph["final"]["deviation"]["mean_abs_mm"]
    )


@pytest.mark.slow
def test_evaluate_flat_block_and_tablet(sims):
    out = sims.out("flat", 0.05)
    rep = evaluate(out, sims.scan("flat", 0.05), report_dir=None)
    h = tifffile.imread(out / "height.tif").astype(np.float64)
    H, W = h.shape
    c = 20  # ±1 mm at 0.05 mm, as tests/reconstruction/test_fusion_pipeline.py
    b = rep["block"]["final"]
    assert b["region_mm"] == [2.0, 2.0] and b["std_mm"] == pytest.approx(
        h[H // 2 - c : H // 2 + c, W // 2 - c : W // 2 + c].std(), **SAME
    )
    assert b["std_detrended_mm"] <= b["std_mm"] and b["true_mm"] == 1.0
    assert rep["block"]["structured_light"]["std_mm"] <= 0.009  # the paper's structured light: 9 µm

    scan, out = sims.scan("tablet", 0.05), sims.out("tablet", 0.05)
    rep = evaluate(out, scan, report_dir=None)
    h = tifffile.imread(out / "height.tif").astype(np.float64)
    truth = tifffile.imread(scan / "truth" / "height.tif").astype(np.float64)
    obj = read_image(scan / "truth" / "object_mask.png") > 0
    tab = rep["tablet"]
    assert tab["rms_mm"]["final"] == pytest.approx(np.sqrt(np.mean((h - truth)[obj] ** 2)), **SAME)
    n_wedges = len(json.loads((scan / "truth" / "result.json").read_text())["object"]["wedges"])
    assert len(tab["wedges"]) == n_wedges
    s = tab["wedge_summary"]
    assert s["final_minus_sl_mm"]["count"] >= 0.9 * n_wedges
    assert s["final_minus_sl_mm"]["max_abs"] <= 0.05  # the paper: within ~50 µm of the SL depth
    # on the truth itself the operator finds about the cut's core depth (0.9–1 of the nominal;
    # the quartic pillow is only locally quadratic, and neighbouring wedges overlap)
    ratio = np.array([w["true_depth_mm"] / w["nominal_depth_mm"] for w in tab["wedges"]])
    ratio = ratio[np.isfinite(ratio)]
    assert 0.85 <= np.median(ratio) <= 1.0 and ratio.min() >= 0.5 and ratio.max() <= 1.3, ratio


@needs_data
def test_evaluate_cli_reproduces_the_diligent_baseline_file(capsys, tmp_path):
    pytest.importorskip("scipy.io")
    est = DATA / "estNormalNonLambert" / "ballPNG_Normal_l2.mat"
    assert (
        main(["evaluate", str(est), str(DATA / "ballPNG"), "--json", "--report", str(tmp_path)])
        == 0
    )
    rep = json.loads(capsys.readouterr().out)
    assert rep["mean_deg"] == pytest.approx(4.10, abs=0.01)
    assert rep["valid_fraction"] == 1.0 and rep["mask_pixels"] > 15000
    assert (tmp_path / "normal_error_histogram.png").is_file()


@pytest.mark.slow
def test_evaluate_cli_errors_name_the_file(tmp_path, capsys, sims):
    assert main(["evaluate", str(tmp_path / "none"), str(tmp_path / "nowhere")]) == 2
    assert "nowhere" in capsys.readouterr().err
    out = sims.out("flat", 0.05)
    assert (
        main(["evaluate", str(tmp_path / "none"), str(sims.scan("flat", 0.05)), "--no-report"]) == 2
    )
    assert "none" in capsys.readouterr().err
    if DATA.is_dir():
        pytest.importorskip("scipy.io")
        # a simulated output against DiLiGenT: sizes differ
        assert main(["evaluate", str(out), str(DATA / "ballPNG"), "--no-report"]) == 2
        assert "differ in size" in capsys.readouterr().err


@pytest.mark.slow
@needs_data
def test_evaluate_a_photometric_output_folder_against_normal_gt(tmp_path, capsys):
    scipy_io = pytest.importorskip("scipy.io")
    obj = DATA / "ballPNG"
    assert main(["photometric", str(obj), str(tmp_path / "o"), "--model", "lambertian", "-q"]) == 0
    assert main(["evaluate", str(tmp_path / "o"), str(obj), "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    gt = scipy_io.loadmat(str(obj / "Normal_gt.mat"))["Normal_gt"]
    m = read_image(obj / "mask.png").max(axis=-1) > 0
    maps = read_maps(tmp_path / "o")
    err = np.where(maps.mask, angular_error_deg(maps.normals, gt), 90.0)[m]
    assert rep["mean_deg"] == pytest.approx(err.mean(), rel=1e-9)
    assert rep["mean_deg"] < 4.10  # shadow-aware least squares beats the plain baseline
    assert (tmp_path / "o" / "evaluation" / "normal_error_histogram.png").is_file()
