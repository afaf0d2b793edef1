"""Fused surface and deliverables over simulated scans: the fusion issue's figures."""

import json

import numpy as np
import pytest
import tifffile

from acquisition.evaluation import angular_error_deg
from acquisition.imageio import read_image
from acquisition.mesh import read_ply_comments
from acquisition.outputs import read_maps
from scripts.cli import main

BALL_MEAN_ABS_MAX_MM = 0.020
BALL_STD_MAX_MM = 0.025
BALL_NORMALS_MEAN_MAX_DEG = 1.0
BALL_NORMALS_STD_MAX_DEG = 1.5
FLAT_STD_MAX_MM = 0.001
TABLET_RMS_MAX_MM = 0.010
COLOR_REL_MAX = 0.03
EXTENT_REL = 0.01


@pytest.fixture(scope="module")
def ball(sims):
    return sims.scan("mouseball", 0.1), sims.out("mouseball", 0.1)


@pytest.fixture(scope="module")
def tablet(sims):
    return sims.scan("tablet", 0.05), sims.out("tablet", 0.05)


def test_mouseball_final_surface(ball):
    scan, out = ball
    h = tifffile.imread(out / "height.tif")
    truth = tifffile.imread(scan / "truth" / "height.tif")
    obj = read_image(scan / "truth" / "object_mask.png") > 0
    d = (h - truth)[obj]
    assert np.isfinite(d).all()
    assert np.abs(d).mean() <= BALL_MEAN_ABS_MAX_MM and d.std() <= BALL_STD_MAX_MM, (d.mean(), d.std())
    H, W = h.shape
    yy, xx = np.mgrid[0:H, 0:W]
    in95 = np.hypot(xx + 0.5 - W / 2, yy + 0.5 - H / 2) * 0.1 < 0.95 * 22.7 / 2
    e = angular_error_deg(read_maps(out).normals, read_maps(scan / "truth").normals)[in95]
    assert e.mean() <= BALL_NORMALS_MEAN_MAX_DEG and e.std() <= BALL_NORMALS_STD_MAX_DEG
    f = json.loads((out / "result.json").read_text())["fusion"]
    assert f["sweeps"] >= 10 and len(f["history"]) == f["sweeps"]
    assert f["history"][-1]["mean_adjustment_mm"] < 0.1 / 100  # χ/100


def test_flat_block_final_std(sims):
    out = sims.out("flat", 0.05)
    h = tifffile.imread(out / "height.tif")
    H, W = h.shape
    c = 20  # ±1 mm at 0.05 mm
    assert h[H // 2 - c:H // 2 + c, W // 2 - c:W // 2 + c].std() <= FLAT_STD_MAX_MM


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
