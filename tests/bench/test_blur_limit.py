"""scripts.bench.blur_limit's figures against a scan whose maps are known exactly."""

import json

import cv2
import numpy as np
import pytest
import tifffile
from scipy import ndimage

from kernels.deconvolution import gaussian_psf_taps
from scripts.bench.blur_limit import blur_limit, main


def _write_case(tmp_path, sigma=0.7):
    """A ridge-and-step height field; SL = its blur by the PSF, final = the truth + 1 µm."""
    yy, xx = np.mgrid[0:48, 0:56]
    h = 0.2 * np.maximum(0.0, 1.0 - np.abs(xx - 28) / 6.0) + 0.05 * (yy > 24)
    obj = np.zeros(h.shape, bool)
    obj[4:44, 4:52] = True
    taps = gaussian_psf_taps(sigma)
    g = ndimage.correlate1d(h, taps, axis=0, mode="nearest")
    g = ndimage.correlate1d(g, taps, axis=1, mode="nearest")
    scan, out = tmp_path / "scan", tmp_path / "out"
    (scan / "truth").mkdir(parents=True)
    out.mkdir()
    tifffile.imwrite(scan / "truth" / "height.tif", h.astype(np.float32))
    cv2.imwrite(str(scan / "truth" / "object_mask.png"), obj.astype(np.uint8) * 255)
    rig = {"camera_psf": {"kind": "gaussian", "sigma_px": sigma}}
    (scan / "truth" / "result.json").write_text(json.dumps({"rig": rig}))
    sl = g.astype(np.float32)
    sl[10, 10] = np.nan  # one hole on the object
    tifffile.imwrite(out / "sl_height.tif", sl)
    tifffile.imwrite(out / "height.tif", (h + 0.001).astype(np.float32))
    return scan, out, h, g, obj


def test_blurred_truth_is_what_an_exact_measurement_of_the_blur_gives(tmp_path):
    scan, out, h, g, obj = _write_case(tmp_path)
    res = blur_limit(scan, out, erode=3, tv_weights=(), wiener=())
    assert res["psf_sigma_px"] == 0.7  # from truth/result.json
    keep = obj.copy()
    keep[10, 10] = False
    expect = np.sqrt(np.mean((g - h)[keep] ** 2)) * 1000
    assert res["structured_light"]["object"]["rms_um"] == pytest.approx(expect, rel=1e-5)
    assert res["structured_light"]["object"]["holes"] == pytest.approx(1 / obj.sum())
    full = np.sqrt(np.mean((g - h)[obj] ** 2)) * 1000
    assert res["blurred_truth"]["object"]["rms_um"] == pytest.approx(full, rel=1e-5)
    assert res["blurred_truth"]["object"]["rms_um"] > 1.0  # the ridge's apex and the step
    assert res["final"]["object"]["rms_um"] == pytest.approx(1.0, rel=1e-3)
    inner = ndimage.binary_erosion(obj, iterations=3)
    assert res["pixels"] == {"object": int(obj.sum()), "interior": int(inner.sum())}


def test_a_scan_without_a_psf_needs_psf_sigma(tmp_path, capsys):
    scan, out, *_ = _write_case(tmp_path)
    (scan / "truth" / "result.json").write_text(json.dumps({"rig": {"camera_psf": None}}))
    with pytest.raises(SystemExit, match="without a camera PSF; pass --psf-sigma"):
        main([str(scan), str(out), "--tv-weights", "", "--wiener", ""])
    res = blur_limit(scan, out, psf_sigma=0.5, tv_weights=(), wiener=())
    assert res["psf_sigma_px"] == 0.5
