"""Scan format v1: writer/loader round trip and every validation error of the loader.

Tiny scans (8 x 10 pixels, 3 azimuths) in tmp_path; no Taichi.  The writer, responses, schema
and image-file tests are in test_scan_writer_io.py.
"""

from __future__ import annotations

import pickle
import shutil

import numpy as np
import pytest

from acquisition.errors import ReliefscanError, ScanFormatError
from acquisition.scan import (
    ROLES,
    Camera,
    Frame,
    Response,
    load_scan,
    manifest_problems,
)
from acquisition.scan.imageio import (
    write_png,
    write_tiff_float32,
)

from ._scanformat_helpers import (
    AZ,
    PERIODS,
    H,
    W,
    _geometry,
    _index,
    _label,
    _manifest,
    _problems,
    _save,
    _write_scan,
)

# ----------------------------------------------------------------------------- round trip


# the quick run keeps one PNG and one TIFF depth; the others are slow (CI runs them)
@pytest.mark.parametrize(
    "bit_depth, frame_format",
    [
        (8, "png"),
        (16, "tiff"),
        *[
            pytest.param(b, f, marks=pytest.mark.slow)
            for b, f in ((16, "png"), (12, "png"), (10, "tiff"))
        ],
    ],
)
def test_round_trip(tmp_path, bit_depth, frame_format):
    camera = Camera(bit_depth, Response("lut", None, (0.0, 0.2, 0.7, 1.0)), exposures_averaged=3)
    folder, images = _write_scan(
        tmp_path / "s", camera=camera, color=True, frame_format=frame_format
    )
    scan = load_scan(folder)
    assert scan.geometry == _geometry()
    assert scan.camera == camera
    assert scan.background_reflectance == 0.95
    assert scan.phase_increases == "toward_light"
    assert scan.calibration_height_mm == 1.5
    assert scan.metadata == {"object": "test tablet", "operator": "pytest", "custom": [1, 2]}
    assert len(scan.frames) == len(images) == 2 + 3 * (8 + 3 * 2 * 4)
    for f in scan.frames:
        raw = scan.read(f)
        assert raw.dtype == camera.dtype and raw.shape == (H, W)
        np.testing.assert_array_equal(raw, images[f.index])
    f = scan.frames[5]
    np.testing.assert_allclose(
        scan.read_normalized(f), images[5].astype(np.float64) / camera.full_scale, rtol=1e-6
    )
    assert scan.read_normalized(f).dtype == np.float32
    scan.verify()
    assert scan.periods() == PERIODS
    assert scan.periods("calibration_fringe") == PERIODS
    assert all(scan.has(r) for r in ROLES)
    assert scan.read_stack(scan.select("dark")).shape == (2, H, W)
    # loading by the manifest path works too
    assert len(load_scan(folder / "scan.json").frames) == len(images)


def test_select_order_and_matching(scan_dir):
    scan = load_scan(scan_dir)
    fr = scan.select("fringe")
    assert len(fr) == 3 * 2 * 4
    keys = [(f.azimuth_index, -f.period_mm, f.step_index) for f in fr]
    assert keys == sorted(keys)
    assert [f.azimuth_deg for f in scan.select("white")] == list(AZ)
    # azimuth within tolerance and modulo 360; period within tolerance
    at = scan.select("fringe", azimuth_deg=359.9999999999 + 1e-7, period_mm=0.6 + 1e-9)
    assert [f.step_index for f in at] == [0, 1, 2, 3]
    assert {f.azimuth_deg for f in at} == {0.0}
    assert scan.select("red") == [] and not scan.has("red")
    assert len(scan.select("dark")) == 2
    with pytest.raises(ValueError, match="not one of the geometry azimuths"):
        scan.select("white", azimuth_deg=45)
    with pytest.raises(ValueError, match="unknown role"):
        scan.select("whte")
    f = scan.select("white", azimuth_deg=120)[0]
    assert isinstance(f, Frame) and f.azimuth_index == 1 and f.path.is_file()
    np.testing.assert_array_equal(scan.read(f.index), scan.read(f))


def test_light_directions_follow_design_frame():
    g = _geometry(azimuths_deg=(0, 90, 180, 270), polar_angle_deg=30)
    L = g.light_directions()
    s, c = np.sin(np.radians(30)), np.cos(np.radians(30))
    np.testing.assert_allclose(L, [[s, 0, c], [0, s, c], [-s, 0, c], [0, -s, c]], atol=1e-15)
    np.testing.assert_allclose(np.linalg.norm(L, axis=1), 1.0)
    assert L.dtype == np.float64 and L.shape == (4, 3)


def test_writer_manifest_is_hand_readable(scan_dir):
    m = _manifest(scan_dir)
    assert m["format"] == "reliefscan-scan" and m["format_version"] == 1
    assert m["geometry"]["azimuths_deg"] == [0, 120, 240]
    f = m["frames"][_index(m, "fringe", 120, 0.6, 2)]
    assert f == {
        "file": "frames/a120_fringe_p0.600_s2.png",
        "role": "fringe",
        "azimuth_deg": 120,
        "period_mm": 0.6,
        "step_index": 2,
        "nominal_step_deg": 90,
    }
    assert m["frames"][0] == {"file": "frames/dark_000.png", "role": "dark"}
    assert not (scan_dir / "scan.json.partial").exists()
    assert manifest_problems(m, scan_dir) == []
    assert manifest_problems(m, None) == []


# ----------------------------------------------------------------------------- validation errors


def test_missing_frame_file(scan_dir):
    m = _manifest(scan_dir)
    i = _index(m, "white", 120)
    (scan_dir / m["frames"][i]["file"]).unlink()
    assert _problems(scan_dir) == [f"{_label(m, i)}: file not found in the scan folder"]


def test_truncated_png_is_found_at_read_and_verify(scan_dir):
    m = _manifest(scan_dir)
    i = _index(m, "white", 0)
    p = scan_dir / m["frames"][i]["file"]
    p.write_bytes(p.read_bytes()[: p.stat().st_size // 2])
    scan = load_scan(scan_dir)  # the header is intact: load stays fast and succeeds
    with pytest.raises(ScanFormatError) as info:
        scan.read(scan.frames[i])
    assert m["frames"][i]["file"] in str(info.value)
    # found by the chunk walk before libpng sees the file (which would print to stderr)
    expected = f"{_label(m, i)}: truncated PNG: chunk IDAT at byte 33 needs "
    assert len(info.value.problems) == 1 and info.value.problems[0].startswith(expected)
    with pytest.raises(ScanFormatError) as info:
        scan.verify()
    assert len(info.value.problems) == 1 and info.value.problems[0].startswith(expected)
    with pytest.raises(ReliefscanError):
        scan.read_normalized(i)


def test_header_truncated_png_fails_at_load(scan_dir):
    m = _manifest(scan_dir)
    i = _index(m, "background_white", 240)
    p = scan_dir / m["frames"][i]["file"]
    p.write_bytes(p.read_bytes()[:20])
    assert _problems(scan_dir) == [f"{_label(m, i)}: truncated PNG (no complete IHDR chunk)"]


def test_eight_bit_png_in_sixteen_bit_scan(scan_dir):
    m = _manifest(scan_dir)
    i = _index(m, "white", 0)
    write_png(scan_dir / m["frames"][i]["file"], np.zeros((H, W), np.uint8))
    (problem,) = _problems(scan_dir)
    assert problem.startswith(_label(m, i)) and "8-bit PNG" in problem
    assert "expected 16-bit" in problem and "camera.bit_depth 16" in problem


def test_wrong_size(scan_dir):
    m = _manifest(scan_dir)
    i = _index(m, "reference_fringe", 120, 1.2, 3)
    write_png(scan_dir / m["frames"][i]["file"], np.zeros((4, 5), np.uint16))
    assert _problems(scan_dir) == [
        f"{_label(m, i)}: size 5x4 (width x height), expected 10x8 from geometry"
    ]


def test_color_png_and_other_kinds_rejected(scan_dir):
    m = _manifest(scan_dir)
    i, j, k = _index(m, "white", 0), _index(m, "white", 120), _index(m, "white", 240)
    write_png(scan_dir / m["frames"][i]["file"], np.zeros((H, W, 3), np.uint16))
    (scan_dir / m["frames"][j]["file"]).write_bytes(b"GIF89a" + bytes(100))
    write_tiff_float32(scan_dir / m["frames"][k]["file"], np.zeros((H, W)))  # a TIFF named .png
    problems = _problems(scan_dir)
    assert f"{_label(m, i)}: rgb PNG (3 channel(s)); expected grayscale" in problems
    assert f"{_label(m, j)}: not a PNG or TIFF file (unrecognized signature)" in problems
    assert any(p.startswith(_label(m, k)) and "32-bit float32 TIFF" in p for p in problems)


def test_value_above_bit_depth_found_at_read(tmp_path):
    folder, _ = _write_scan(tmp_path / "s", camera=Camera(12), fringes=False)
    m = _manifest(folder)
    i = _index(m, "white", 240)
    img = np.full((H, W), 4095, np.uint16)
    img[2, 3] = 5000
    write_png(folder / m["frames"][i]["file"], img)
    scan = load_scan(folder)
    with pytest.raises(ScanFormatError, match="value 5000 exceeds the 12-bit full scale 4095") as e:
        scan.read(i)
    assert m["frames"][i]["file"] in str(e.value)


def test_manifest_without_polar_angle(scan_dir):
    m = _manifest(scan_dir)
    del m["geometry"]["polar_angle_deg"]
    _save(scan_dir, m)
    assert _problems(scan_dir) == [
        "geometry.polar_angle_deg: missing (expected the light's "
        "polar angle in degrees, 0 < θ < 90)"
    ]


def test_unknown_role(scan_dir):
    m = _manifest(scan_dir)
    i = _index(m, "white", 120)
    m["frames"][i]["role"] = "whte"
    _save(scan_dir, m)
    problems = _problems(scan_dir)
    assert problems[0].startswith(
        f"{_label(m, i)}: unknown role 'whte'; expected one of dark, white, background_white"
    )
    # the white frame it should have been is now missing at that azimuth
    assert any(p.startswith("white: no frame at azimuth(s) 120") for p in problems)


def test_unknown_keys_are_errors_except_in_metadata(scan_dir):
    m = _manifest(scan_dir)
    m["frames"][3]["azimuth"] = 0
    m["geometery"] = {}
    m["metadata"]["anything"] = {"goes": True}
    _save(scan_dir, m)
    problems = _problems(scan_dir)
    assert any(
        p.startswith(f"{_label(m, 3)}: unknown key 'azimuth'; did you mean 'azimuth_deg'?")
        for p in problems
    )
    assert any(
        p.startswith("unknown top-level key 'geometery'; did you mean 'geometry'?")
        for p in problems
    )
    assert len(problems) == 2


def test_role_parameters(scan_dir):
    m = _manifest(scan_dir)
    i, j, k = _index(m, "dark"), _index(m, "white", 0), _index(m, "fringe", 0, 1.2, 0)
    m["frames"][i]["azimuth_deg"] = 0
    m["frames"][j]["period_mm"] = 0.6
    del m["frames"][k]["nominal_step_deg"]
    m["frames"][k]["step_index"] = -1
    _save(scan_dir, m)
    problems = _problems(scan_dir)
    assert f"{_label(m, i)}: key 'azimuth_deg' is not used by role 'dark'" in problems
    assert f"{_label(m, j)}: key 'period_mm' is not used by role 'white'" in problems
    assert any(
        p.startswith(f"{_label(m, k)}: nominal_step_deg: missing (expected") for p in problems
    )
    assert any(p.startswith(f"{_label(m, k)}: step_index: found -1") for p in problems)


def test_duplicate_frame_and_duplicate_file(scan_dir):
    m = _manifest(scan_dir)
    i = _index(m, "fringe", 240, 0.6, 1)
    dup = dict(m["frames"][i], file="frames/copy.png")
    shutil.copy(scan_dir / m["frames"][i]["file"], scan_dir / "frames/copy.png")
    m["frames"].append(dup)
    m["frames"].append(dict(m["frames"][0]))  # the same dark file twice
    _save(scan_dir, m)
    n = len(m["frames"])
    assert _problems(scan_dir) == [
        f"frames[{n - 2}] (frames/copy.png): duplicate of {_label(m, i)}: both are role "
        "'fringe' at azimuth 240, period 0.6 mm, step_index 1",
        f"frames[{n - 1}] (frames/dark_000.png): same file as frames[0] (frames/dark_000.png)",
    ]


def test_inconsistent_azimuth_sets(tmp_path):
    folder, _ = _write_scan(tmp_path / "s", color=True, fringes=False)
    m = _manifest(folder)
    drop = {_index(m, "red", 240), _index(m, "white", 120), _index(m, "background_white", 0)}
    m["frames"] = [f for i, f in enumerate(m["frames"]) if i not in drop]
    m["frames"] = [f for f in m["frames"] if f["role"] not in ("blue", "background_green")]
    _save(folder, m)
    problems = _problems(folder)
    assert problems == [
        "white: no frame at azimuth(s) 120; every geometry azimuth needs a white frame "
        "(photometric stereo)",
        "background_white: no frame at azimuth(s) 0; every azimuth needs one for the flat-field "
        "of its white frame",
        "red: no frame at azimuth(s) 240; a role captured at one azimuth must be captured at "
        "every azimuth",
        "color frames: found red, green but not blue; red, green and blue come together",
        "background_green: missing; the green frames need the background under green light at "
        "every azimuth (color correction)",
        "background_blue: present but the scan has no blue frames",
    ]


def test_fringe_step_set_mismatch(scan_dir):
    m = _manifest(scan_dir)
    i = _index(m, "fringe", 120, 0.6, 3)
    del m["frames"][i]
    _save(scan_dir, m)
    assert _problems(scan_dir) == [
        "fringe frames: different numbers of phase steps per period "
        "(3 in fringe; 4 in calibration_fringe, fringe, "
        "reference_fringe); every fringe role uses the same N steps "
        "at every azimuth and period"
    ]


@pytest.mark.parametrize("n_steps", [3, 6, 12])
def test_n_step_scans_load(tmp_path, n_steps):
    folder, _ = _write_scan(tmp_path / "scan", n_steps=n_steps)
    scan = load_scan(folder)
    assert scan.phase_steps("fringe") == n_steps == scan.phase_steps("reference_fringe")
    assert scan.nominal_step_deg() == pytest.approx(360.0 / n_steps)
    group = scan.select("fringe", azimuth_deg=120, period_mm=0.6)
    assert [f.step_index for f in group] == list(range(n_steps))
    assert manifest_problems(_manifest(folder), folder) == []


def test_fringe_step_indices_must_be_0_to_n_minus_1(scan_dir):
    m = _manifest(scan_dir)
    i = _index(m, "fringe", 120, 0.6, 2)
    del m["frames"][i]
    _save(scan_dir, m)
    problems = _problems(scan_dir)
    assert (
        "fringe at azimuth 120, period 0.6 mm: step indices 0, 1, 3; expected 0 .. N-1 for "
        "N = 3 to 32 equal phase steps, each once (the paper's patterns: 0, 1, 2, 3)" in problems
    )


def test_fringe_period_sets(scan_dir):
    m = _manifest(scan_dir)
    # the reference plane was scanned without the fine period
    m["frames"] = [
        f for f in m["frames"] if not (f["role"] == "reference_fringe" and f["period_mm"] == 0.6)
    ]
    # and one azimuth of the calibration object lacks the coarse one
    m["frames"] = [
        f
        for f in m["frames"]
        if not (
            f["role"] == "calibration_fringe" and f["period_mm"] == 1.2 and f["azimuth_deg"] == 0
        )
    ]
    _save(scan_dir, m)
    assert _problems(scan_dir) == [
        "calibration_fringe at azimuth 0: no frames for period(s) 1.2 mm (the role's periods "
        "are 1.2, 0.6 mm; every azimuth needs them all)",
        "reference_fringe: periods 1.2 mm differ from the fringe periods 1.2, 0.6 mm; each "
        "fringe frame needs a reference_fringe frame with the same azimuth, period and step",
    ]


def test_fringe_frames_need_reference_and_conventions(scan_dir):
    m = _manifest(scan_dir)
    m["frames"] = [f for f in m["frames"] if f["role"] != "reference_fringe"]
    del m["fringes"], m["calibration_object"]
    _save(scan_dir, m)
    problems = _problems(scan_dir)
    assert problems[0].startswith("fringes: missing (expected the fringe convention")
    assert problems[1].startswith("calibration_object: missing (expected the flat calibration")
    assert problems[2].startswith("reference_fringe: missing; every fringe frame needs")
    assert len(problems) == 3


def test_azimuths_validated(scan_dir):
    m = _manifest(scan_dir)
    m["frames"][_index(m, "white", 120)]["azimuth_deg"] = 45
    _save(scan_dir, m)
    problems = _problems(scan_dir)
    assert problems[0] == (
        f"{_label(m, _index(m, 'white', 45))}: azimuth_deg 45 is not one of "
        "geometry.azimuths_deg (0, 120, 240)"
    )
    m["geometry"]["azimuths_deg"] = [0, 120, 120.0000000001]
    _save(scan_dir, m)
    assert any("are the same azimuth" in p for p in _problems(scan_dir))
    m["geometry"]["azimuths_deg"] = [0, 120]
    _save(scan_dir, m)
    assert _problems(scan_dir)[0].startswith("geometry.azimuths_deg: found 2 entries (expected")


def test_file_paths_must_stay_inside_the_folder(scan_dir):
    m = _manifest(scan_dir)
    m["frames"] += [
        {"file": "/etc/hostname", "role": "dark"},
        {"file": "../outside.png", "role": "dark"},
        {"file": "frames\\dark_001.png", "role": "dark"},
    ]
    _save(scan_dir, m)
    n = len(m["frames"])
    assert _problems(scan_dir) == [
        f"frames[{n - 3}] (/etc/hostname): file is an absolute path; expected a path relative "
        "to the scan folder",
        f"frames[{n - 2}] (../outside.png): file leaves the scan folder ('..'); frames must lie "
        "inside it",
        f"frames[{n - 1}] (frames\\dark_001.png): file uses '\\'; write paths with '/' separators",
    ]


def test_all_problems_reported_at_once(scan_dir):
    m = _manifest(scan_dir)
    del m["geometry"]["polar_angle_deg"]
    m["camera"]["bit_depth"] = 11
    m["background"]["reflectance"] = 1.5
    m["frames"][4]["role"] = "whte"
    (scan_dir / m["frames"][7]["file"]).unlink()
    _save(scan_dir, m)
    with pytest.raises(ScanFormatError) as info:
        load_scan(scan_dir)
    problems = info.value.problems
    assert len(problems) >= 5
    for needle in (
        "geometry.polar_angle_deg: missing",
        "camera.bit_depth: found 11",
        "background.reflectance: found 1.5",
        "unknown role 'whte'",
        f"{_label(m, 7)}: file not found",
    ):
        assert any(needle in p for p in problems), needle
    text = str(info.value)
    assert text.startswith(f"{scan_dir}: {len(problems)} problems: ") and "... and" in text


def test_format_version(scan_dir):
    m = _manifest(scan_dir)
    m["format_version"] = 2
    _save(scan_dir, m)
    assert _problems(scan_dir) == ["format_version: expected 1, found 2"]
    m["format_version"] = "1"
    _save(scan_dir, m)
    assert _problems(scan_dir) == ["format_version: expected 1, found '1'"]


def test_response_table_checked(scan_dir):
    m = _manifest(scan_dir)
    m["camera"]["response"] = {"type": "lut", "table": [0, 0.5, 0.4, 1], "gamma": 2}
    _save(scan_dir, m)
    assert _problems(scan_dir) == [
        "camera.response: key 'gamma' is not used by response type 'lut'"
    ]
    del m["camera"]["response"]["gamma"]
    _save(scan_dir, m)
    assert _problems(scan_dir) == [
        "camera.response.table: must be non-decreasing, but [2] = 0.4 < [1] = 0.5"
    ]


def test_bad_json_syntax(scan_dir):
    text = (scan_dir / "scan.json").read_text().splitlines()
    assert text[2].strip() == '"format_version": 1,'
    text[2] = text[2].rstrip(",")  # drop the comma ending line 3
    (scan_dir / "scan.json").write_text("\n".join(text))
    assert _problems(scan_dir) == [
        "scan.json: invalid JSON at line 4, column 3: Expecting ',' delimiter"
    ]
    (scan_dir / "scan.json").write_text('{"format": NaN}')
    assert "NaN is not a JSON number" in _problems(scan_dir)[0]
    (scan_dir / "scan.json").write_text("[1, 2]")
    assert _problems(scan_dir) == [
        "scan.json: expected a JSON object at the top level, found a list of 2"
    ]


def test_duplicate_json_keys(scan_dir):
    text = (scan_dir / "scan.json").read_text()
    text = text.replace('"role": "dark"', '"role": "dark", "role": "white"', 1)
    (scan_dir / "scan.json").write_text(text)
    problems = _problems(scan_dir)
    assert problems[0] == (
        "scan.json: key 'role' appears twice in one object (the entry with "
        "file 'frames/dark_000.png'); JSON keeps only the last"
    )


def test_missing_folder_and_manifest(tmp_path):
    with pytest.raises(ScanFormatError, match="scan folder not found"):
        load_scan(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ScanFormatError, match="scan.json: not found"):
        load_scan(tmp_path / "empty")
    (tmp_path / "empty" / "scan.json.partial").write_text("{}")
    with pytest.raises(ScanFormatError, match="did not finish"):
        load_scan(tmp_path / "empty")


def test_scan_format_error_summary_and_pickle():
    err = ScanFormatError("/x/scan", ["a", "b", "c", "d", "e"])
    assert str(err) == "/x/scan: 5 problems: a; b; c; ... and 2 more (see .problems)"
    assert str(ScanFormatError("/x", ["only"])) == "/x: 1 problem: only"
    back = pickle.loads(pickle.dumps(err))
    assert back.problems == err.problems and str(back) == str(err)
    assert isinstance(err, ReliefscanError)
