"""The before/after comparison of two reconstructions (scripts/bench/e2e_compare.py): equal
outputs pass, a changed number or map fails, timings never count; and a converted scan holds
the same samples in the other layout."""

import json

import numpy as np

from acquisition.scan import Camera, Geometry, ScanWriter, load_scan
from acquisition.scan.imageio import write_png, write_tiff_float32
from scripts.bench.e2e_compare import compare, convert


def _out(folder, height, value, seconds):
    folder.mkdir()
    (folder / "result.json").write_text(
        json.dumps(
            {
                "structured_light": {"rms_um": value, "ok": True, "per_azimuth": [1.0, 2.0]},
                "timings_s": {"total": seconds},
                "timeline": {"stages": [["x", 0, seconds]]},
            }
        )
    )
    write_tiff_float32(folder / "height.tif", height, fsync=False)
    write_png(folder / "mask.png", (height > 0).astype(np.uint8) * 255, fsync=False)
    return folder


def test_equal_outputs_agree_and_changed_ones_do_not(tmp_path):
    h = np.random.default_rng(0).random((9, 11)).astype(np.float32)
    h[2, 3] = np.nan
    a = _out(tmp_path / "a", h, 1.25, 3.0)
    b = _out(tmp_path / "b", h * np.float32(1 + 1e-7), 1.25 * (1 + 1e-7), 9.0)
    assert compare(a, b) == []  # float rounding and different timings: the same
    c = _out(tmp_path / "c", h + np.float32(0.01), 1.3, 3.0)
    diffs = compare(a, c)
    assert any(d.startswith("structured_light.rms_um") for d in diffs)
    assert any(d.startswith("height.tif: ") for d in diffs)


def test_converted_scan_holds_the_same_samples(tmp_path):
    geo = Geometry(
        pixel_pitch_mm=0.05,
        height=6,
        width=7,
        polar_angle_deg=35.0,
        azimuths_deg=(0.0, 120.0, 240.0),
    )
    cam = Camera(16)
    rng = np.random.default_rng(1)
    with ScanWriter(tmp_path / "s", geometry=geo, camera=cam, fsync=False) as w:
        for a in geo.azimuths_deg:
            for role in ("white", "background_white"):
                w.add_frame(rng.integers(0, 65535, (6, 7)).astype(np.uint16), role, azimuth_deg=a)
    png = load_scan(convert(tmp_path / "s", tmp_path / "p", "png"))
    tif = load_scan(tmp_path / "s")
    assert all(f.file.endswith(".png") for f in png.frames)
    for f, g in zip(tif.frames, png.frames):
        np.testing.assert_array_equal(tif.read(f), png.read(g))
