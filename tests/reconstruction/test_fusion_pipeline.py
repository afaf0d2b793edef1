"""Fused surface and deliverables over simulated scans: the fusion issue's figures."""

import json

import numpy as np
import pytest
import tifffile

from acquisition.evaluation.figures import angular_error_deg
from acquisition.evaluation.metrics import evaluate
from acquisition.export.mesh import read_ply_comments
from acquisition.export.outputs import read_maps
from acquisition.scan.imageio import read_image
from scripts.cli import main

# every test here reads the session's fine-pitch scans (mouseball 0.1 mm, flat, ballbearing and
# tablet 0.05 mm): simulating and reconstructing them is most of the suite's time
pytestmark = pytest.mark.slow

BALL_MEAN_ABS_MAX_MM = 0.020
BALL_STD_MAX_MM = 0.025
BALL_NORMALS_MEAN_MAX_DEG = 1.0
BALL_NORMALS_STD_MAX_DEG = 1.5
FLAT_STD_MAX_MM = 0.001
TABLET_RMS_MAX_MM = 0.010
COLOR_REL_MAX = 0.03
EXTENT_REL = 0.01
# The fusion issue's bars (done-when), on the default reconstruction of each simulated target:
NORMALS_RATIO_MAX = 1.25  # final-surface normals' mean error <= this x the photometric
WEDGE_MARGIN_MM = 0.002  # worst final wedge-depth error <= the SL's worst + this
RIM_TRIM_MAX = 0.01  # object fraction the final may leave out of the SL's pixels
# (heights: final RMS and mean |dev| <= the structured light's on the same scan, no margin)


TARGETS = [("mouseball", 0.1), ("flat", 0.05), ("ballbearing", 0.05), ("tablet", 0.05)]


@pytest.mark.parametrize("target,pitch", TARGETS)
def test_fused_surface_beats_both_inputs(sims, target, pitch):
    """The issue's done-when figures, measured by `reliefscan evaluate` (acquisition.evaluation)."""
    scan, out = sims.scan(target, pitch), sims.out(target, pitch)
    rep = evaluate(out, scan / "truth")
    hs = rep["heights"]
    sl, fin = hs["sl_height.tif"]["object"], hs["height.tif"]["object"]
    assert fin["rms_mm"] <= sl["rms_mm"], (fin["rms_mm"], sl["rms_mm"])
    assert fin["mean_abs_mm"] <= sl["mean_abs_mm"], (fin["mean_abs_mm"], sl["mean_abs_mm"])
    # the same bars over the pixels both maps measure (evaluate's honest comparison)
    c = hs["common"]
    assert c["final"]["rms_mm"] <= c["structured_light"]["rms_mm"]
    assert c["final"]["mean_abs_mm"] <= c["structured_light"]["mean_abs_mm"]
    # the final height covers nearly all the structured light covers: the rim test
    # (kernels.fusion.rim) leaves out rim pixels no normal link ties to a trusted surface
    cov = c["coverage_object"]
    assert cov["final"] >= cov["structured_light"] - RIM_TRIM_MAX, cov
    n_fin = rep["regions"]["object"]["normals_deg"]["mean"]
    n_ps = rep["regions_photometric"]["object"]["normals_deg"]["mean"]
    assert n_fin <= NORMALS_RATIO_MAX * n_ps, (n_fin, n_ps)
    if "sphere" in rep:  # the paper's comparison (top set equal), mean |dev|
        d_sl = rep["sphere"]["structured_light"]["deviation"]["mean_abs_mm"]
        d_fin = rep["sphere"]["final"]["deviation"]["mean_abs_mm"]
        assert d_fin <= d_sl, (d_fin, d_sl)
    if "tablet" in rep:
        w = rep["tablet"]["wedge_summary"]
        assert (
            w["final_error_mm"]["max_abs"]
            <= w["structured_light_error_mm"]["max_abs"] + WEDGE_MARGIN_MM
        ), w
    if "block" in rep:
        assert rep["block"]["final"]["std_mm"] <= rep["block"]["structured_light"]["std_mm"]


def test_result_json_reports_the_frequency_split_and_the_solver(ball):
    scan, out = ball
    f = json.loads((out / "result.json").read_text())["fusion"]
    assert f["method"] == "lsq" and f["converged"]
    assert len(f["history"]) == f["iterations"] == sum(s["iterations"] for s in f["solves"])
    assert all(np.isfinite(h["residual"]) and h["rms_update_mm"] >= 0 for h in f["history"])
    # every solve stopped on its rule: the last update below the tolerance
    tol = 0.1 * f["sl_sigma_median_mm"]
    ends = np.cumsum([s["iterations"] for s in f["solves"]])
    assert all(f["history"][k - 1]["rms_update_mm"] < tol for k in ends)
    bands = f["frequency_bands"]["bands"]
    assert bands[0]["wavelength_px"] == [1.0, 4.0]
    # the split: the final departs from the structured light most at the short scales (its
    # noise removed) and from the integrated normals most at the long ones (their drift
    # removed); at the long scales the positions own the surface
    short, long_ = bands[0], bands[-2]
    assert short["final_minus_sl_rms_mm"] > 3 * long_["final_minus_sl_rms_mm"]
    assert long_["final_minus_normals_rms_mm"] > 3 * short["final_minus_normals_rms_mm"]
    assert long_["final_minus_sl_rms_mm"] < 0.1 * long_["final_minus_normals_rms_mm"]
    total = f["frequency_bands"]["total_rms_mm"]["final_minus_sl"]
    assert np.sum([b["final_minus_sl_rms_mm"] ** 2 for b in bands]) == pytest.approx(
        total**2, rel=1e-6
    )


def test_mouseball_final_surface(ball):
    scan, out = ball
    h = tifffile.imread(out / "height.tif")
    truth = tifffile.imread(scan / "truth" / "height.tif")
    obj = read_image(scan / "truth" / "object_mask.png") > 0
    d = (h - truth)[obj]
    assert np.isfinite(d).mean() >= 1 - RIM_TRIM_MAX  # the rim test leaves out a few rim pixels
    d = d[np.isfinite(d)]
    assert np.abs(d).mean() <= BALL_MEAN_ABS_MAX_MM and d.std() <= BALL_STD_MAX_MM, (
        d.mean(),
        d.std(),
    )
    H, W = h.shape
    yy, xx = np.mgrid[0:H, 0:W]
    in95 = np.hypot(xx + 0.5 - W / 2, yy + 0.5 - H / 2) * 0.1 < 0.95 * 22.7 / 2
    e = angular_error_deg(read_maps(out).normals, read_maps(scan / "truth").normals)[in95]
    assert e.mean() <= BALL_NORMALS_MEAN_MAX_DEG and e.std() <= BALL_NORMALS_STD_MAX_DEG


def test_paper_fusion_stays_selectable(sims, tmp_path):
    """--fusion paper: the paper's sweep with its stop rule, the same output files."""
    out = tmp_path / "paper"
    assert (
        main(["reconstruct", str(sims.scan("flat", 0.05)), str(out), "--fusion", "paper", "-q"])
        == 0
    )
    f = json.loads((out / "result.json").read_text())["fusion"]
    assert f["method"] == "paper"
    assert f["sweeps"] >= 10 and len(f["history"]) == f["sweeps"]
    assert f["history"][-1]["mean_adjustment_mm"] < 0.05 / 100  # χ/100
    assert "frequency_bands" in f
    default = sims.out("flat", 0.05)
    for name in ("height.tif", "normals.png", "normals_photometric.png", "surface.ply"):
        assert (out / name).is_file() and (default / name).is_file()


def test_flat_block_final_std(sims):
    out = sims.out("flat", 0.05)
    h = tifffile.imread(out / "height.tif")
    H, W = h.shape
    c = 20  # ±1 mm at 0.05 mm
    assert h[H // 2 - c : H // 2 + c, W // 2 - c : W // 2 + c].std() <= FLAT_STD_MAX_MM


def test_tablet_height_colour_and_mesh(tablet):
    scan, out = tablet
    h = tifffile.imread(out / "height.tif")
    truth = tifffile.imread(scan / "truth" / "height.tif")
    obj = read_image(scan / "truth" / "object_mask.png") > 0
    rms = float(np.sqrt(np.mean((h - truth)[obj] ** 2)))
    assert rms <= TABLET_RMS_MAX_MM, rms
    col = read_image(out / "color.png").astype(np.float64) / 65535
    tcol = read_image(scan / "truth" / "color.png").astype(np.float64) / 65535
    rel = np.abs(col[obj].mean(0) / tcol[obj].mean(0) - 1)
    assert rel.max() <= COLOR_REL_MAX, rel
    trimesh = pytest.importorskip("trimesh")
    mesh = trimesh.load(out / "surface.ply", process=False)
    H, W = h.shape
    expect = np.array([(W - 1) * 0.05, (H - 1) * 0.05, np.ptp(truth)])
    np.testing.assert_allclose(mesh.extents, expect, rtol=EXTENT_REL)
    comments = " ".join(read_ply_comments(out / "surface.ply"))
    assert "units mm" in comments and "pixel_pitch_mm 0.05" in comments and "object" in comments


def test_render_and_export_commands(tablet, tmp_path):
    scan, out = tablet
    png = tmp_path / "raking.png"
    assert main(["render", str(out), "--raking", "--azimuth", "0", "-o", str(png), "-q"]) == 0
    img = read_image(png)
    assert img.shape[:2] == tifffile.imread(out / "height.tif").shape and img.dtype == np.uint8
    for suffix in (".obj", ".stl"):
        assert main(["export", str(out), str(tmp_path / f"m{suffix}"), "--step", "2", "-q"]) == 0
        assert (tmp_path / f"m{suffix}").stat().st_size > 0
    assert main(["export", str(out), str(tmp_path / "m.xyz"), "-q"]) == 2
