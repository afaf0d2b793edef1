"""Structured light over simulated scans: the figures of the structured-light issue."""

import json

import numpy as np
import pytest
import tifffile

from acquisition import reconstruct
from acquisition.scan.imageio import read_image
from acquisition.simulator import quick_config, simulate
from scripts.cli import main

FLAT_MEAN_TOL_MM = 0.002  # block of 1.000 mm: mean within 2 µm
FLAT_STD_MAX_MM = 0.005  # std over the central 2 × 2 mm
BALL_MEAN_ABS_MAX_MM = 0.025
BALL_WITHIN_0P1_MIN = 0.98
ORDER_ERROR_MAX = 1e-4  # fraction of modulated pixels, per azimuth
GAMMA_RATIO_MAX = 1.5


def _sl(out):
    return tifffile.imread(out / "sl_height.tif")


@pytest.mark.slow
def test_flat_block_height(flat):
    scan, out = flat
    h = _sl(out)
    H, W = h.shape
    c = int(round(1.0 / 0.05))  # ±1 mm around the centre
    centre = h[H // 2 - c : H // 2 + c, W // 2 - c : W // 2 + c]
    assert np.isfinite(centre).all()
    assert abs(centre.mean() - 1.0) <= FLAT_MEAN_TOL_MM, centre.mean()
    assert centre.std() <= FLAT_STD_MAX_MM, centre.std()
    r = json.loads((out / "result.json").read_text())["structured_light"]
    assert r["calibration_source"] == "scan"
    for a in r["calibration"]["azimuths"]:  # calibration agrees with the geometry (the check)
        assert abs(a["relative_difference"]) < 1e-3


@pytest.mark.slow
def test_mouseball_height_holes_and_order_errors(ball):
    scan, out = ball
    h = _sl(out)
    truth = tifffile.imread(scan / "truth" / "height.tif")
    obj = read_image(scan / "truth" / "object_mask.png") > 0
    dev = np.abs(h - truth)[obj & np.isfinite(h)]
    assert dev.mean() <= BALL_MEAN_ABS_MAX_MM, dev.mean()
    assert (dev <= 0.1).mean() >= BALL_WITHIN_0P1_MIN
    # no holes on the visible disk within 95 % of its radius
    H, W = h.shape
    yy, xx = np.mgrid[0:H, 0:W]
    r = np.hypot(xx + 0.5 - W / 2, yy + 0.5 - H / 2) * 0.1
    assert np.isfinite(h[r < 0.95 * 22.7 / 2]).all()
    # holes only where fewer than three azimuths light the point or modulation is too low
    lit = read_image(scan / "truth" / "lit_count.png")
    assert np.isnan(h[lit < 3]).all()
    res = json.loads((out / "result.json").read_text())["structured_light"]
    for az in res["per_azimuth"]:
        assert az["order_error_fraction_of_modulated"] < ORDER_ERROR_MAX, az
    agree = read_image(out / "sl_agreement.png")
    assert agree.dtype == np.uint8 and agree[np.isfinite(h)].min() >= 3


@pytest.mark.slow
def test_gamma_scan_heights_match_the_linear_scan(tmp_path):
    errs = {}
    for name, gamma in (("linear", None), ("gamma", 2.2)):
        scan = simulate(tmp_path / name, quick_config("flat", 0.1, color=False, gamma=gamma))
        rec = reconstruct(scan, None)
        truth = tifffile.imread(scan / "truth" / "height.tif")
        errs[name] = float(np.sqrt(np.nanmean((rec.structured.height - truth) ** 2)))
    assert errs["gamma"] <= GAMMA_RATIO_MAX * errs["linear"], errs


@pytest.mark.slow
def test_stored_calibration_is_reused(flat, tmp_path):
    scan, _ = flat
    cal = tmp_path / "cal.json"
    assert main(["calibrate", str(scan), str(cal), "-q"]) == 0
    assert (
        main(["reconstruct", str(scan), str(tmp_path / "o"), "--calibration", str(cal), "-q"]) == 0
    )
    r = json.loads((tmp_path / "o" / "result.json").read_text())["structured_light"]
    assert r["calibration_source"] == "file"
    assert main(["calibrate", str(scan), str(cal), "-q"]) == 2  # refuses to overwrite
    cal.write_text("{}")
    assert (
        main(["reconstruct", str(scan), str(tmp_path / "o2"), "--calibration", str(cal), "-q"]) == 2
    )
    assert not (tmp_path / "o2").exists()


@pytest.mark.slow
def test_saved_rig_maps_reproduce_the_scan_calibration(tmp_path):
    """Constants + rig maps (reference phases, flat-fields) saved from a scan give that scan's
    reconstruction exactly, without reading its reference-plane or background frames."""
    from dataclasses import replace

    from acquisition.reconstruction.calibration import CalibrationError, load_calibration
    from acquisition.reconstruction.corrections import Corrector
    from acquisition.reconstruction.rig_maps import calibrate, save_rig_maps
    from acquisition.scan import load_scan

    scan = load_scan(simulate(tmp_path / "s", quick_config("tablet", 0.4, n_azimuths=4, n_dark=2)))
    with Corrector(scan) as c:
        save_rig_maps(scan, c, calibrate(scan, c), tmp_path / "rig.json")
    cal = load_calibration(tmp_path / "rig.json")
    assert cal.maps is not None and cal.maps.shape == scan.geometry.shape
    own = reconstruct(scan, None)
    saved = reconstruct(scan, None, calibration=cal)
    assert saved.result["structured_light"]["calibration_source"] == "file+maps"
    for name in ("height", "normals", "albedo", "color"):
        np.testing.assert_array_equal(getattr(saved, name), getattr(own, name))
    # maps of another rig geometry are refused, naming the field
    other = replace(cal, maps=replace(cal.maps, periods_mm=cal.maps.periods_mm[1:]))
    with pytest.raises(CalibrationError, match="periods_mm"):
        reconstruct(scan, None, calibration=other)
    (cal.maps.folder / cal.maps.reference[0][0][1]).unlink()
    with pytest.raises(CalibrationError, match="rig map not found"):
        reconstruct(scan, None, calibration=load_calibration(tmp_path / "rig.json"))
