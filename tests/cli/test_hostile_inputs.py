"""Hostile but fair inputs (issue 14), the ordinary broken ones: manifests, frame files, scan
folders, calibration, rig and plan files (split from ``test_hostile_scans.py``; same contract:
documented exit status, the file or field named, every input byte unchanged)."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

from acquisition.scan.imageio import write_png

from ._hostile_helpers import (
    SIM_RIG,
    digest,
    frames_of,
    manifest,
    overwrite_frames,
    periods_of,
    refused,
)

# --------------------------------------- 8. the ordinary broken inputs (most were refused already)


def _set(path: list, value):
    def edit(m):
        node = m
        for k in path[:-1]:
            node = node[k]
        node[path[-1]] = value

    return edit


def _del(path: list):
    def edit(m):
        node = m
        for k in path[:-1]:
            node = node[k]
        del node[path[-1]]

    return edit


def _frame_index(m, role, k=0):
    return [i for i, f in enumerate(m["frames"]) if f["role"] == role][k]


def _edit_frames(fn):
    def edit(m):
        fn(m["frames"], m)

    return edit


MANIFEST_CASES = {
    # name: (edit of the parsed manifest, text the message must hold)
    "negative pitch": (_set(["geometry", "pixel_pitch_mm"], -0.5), "geometry.pixel_pitch_mm"),
    "pitch as text": (_set(["geometry", "pixel_pitch_mm"], "0.5"), "geometry.pixel_pitch_mm"),
    "zero width": (_set(["geometry", "image_width"], 0), "geometry.image_width"),
    "polar angle 95": (_set(["geometry", "polar_angle_deg"], 95), "geometry.polar_angle_deg"),
    "two azimuths": (_set(["geometry", "azimuths_deg"], [0, 180]), "azimuths_deg"),
    "duplicate azimuths": (_set(["geometry", "azimuths_deg"], [0, 90, 90, 270]), "azimuths_deg"),
    "no polar angle": (_del(["geometry", "polar_angle_deg"]), "polar_angle_deg"),
    "bit depth 7": (_set(["camera", "bit_depth"], 7), "camera.bit_depth"),
    "negative gamma": (
        _set(["camera", "response"], {"type": "gamma", "gamma": -2.2}),
        "camera.response",
    ),
    "unknown response": (_set(["camera", "response"], {"type": "log"}), "camera.response"),
    "no frames": (_del(["frames"]), "frames"),
    "frames not a list": (_set(["frames"], {"a": 1}), "frames"),
    "unknown role": (
        _edit_frames(lambda fr, m: fr[_frame_index(m, "white")].update(role="uv")),
        "uv",
    ),
    "duplicate frame": (
        _edit_frames(lambda fr, m: fr.append(dict(fr[_frame_index(m, "white")]))),
        "duplicate",
    ),
    "missing white entry": (
        _edit_frames(lambda fr, m: fr.pop(_frame_index(m, "white", 1))),
        "white",
    ),
    "frame outside the folder": (
        _edit_frames(lambda fr, m: fr[0].update(file="../notes.txt")),
        "../notes.txt",
    ),
    "absolute frame path": (
        _edit_frames(lambda fr, m: fr[0].update(file="/etc/hostname")),
        "/etc/hostname",
    ),
    "frame azimuth not in geometry": (
        _edit_frames(lambda fr, m: fr[_frame_index(m, "white")].update(azimuth_deg=45)),
        "45",
    ),
    "wrong format": (_set(["format"], "someone-else"), "format"),
    "format version 2": (_set(["format_version"], 2), "format_version"),
    "negative reflectance": (_set(["background", "reflectance"], -1), "background.reflectance"),
    "metadata not an object": (_set(["metadata"], [1, 2]), "metadata"),
}


@pytest.mark.parametrize("case", sorted(MANIFEST_CASES))
def test_broken_manifests_are_refused_naming_the_field(work, no_work, capsys, case):
    edit, expect = MANIFEST_CASES[case]
    s = work / "SP"
    m = manifest(s)
    edit(m)
    (s / "scan.json").write_text(json.dumps(m))
    before = digest(work)
    for argv in (["validate", s], ["reconstruct", s, work / "o", "-q"]):
        err = refused(capsys, [s, expect], *argv)
        assert "Traceback" not in err
    assert digest(work) == before and not (work / "o").exists()


TEXT_CASES = {
    "invalid JSON": (lambda t: t[: len(t) // 2], "invalid JSON at line"),
    "not UTF-8": (lambda t: b"\xff\xfe" + t, "not UTF-8"),
    "top-level list": (lambda t: b"[" + t + b"]", "JSON object"),
    "NaN pitch": (lambda t: t.replace(b'"pixel_pitch_mm": 0.5', b'"pixel_pitch_mm": NaN'), "NaN"),
    "Infinity": (
        lambda t: t.replace(b'"polar_angle_deg": 35.8', b'"polar_angle_deg": Infinity'),
        "Infinity",
    ),
    "duplicate key": (
        lambda t: t.replace(b'"format_version": 1', b'"format_version": 1, "format_version": 1'),
        "appears twice",
    ),
    "empty file": (lambda t: b"", "scan.json"),
}


@pytest.mark.parametrize("case", sorted(TEXT_CASES))
def test_unparsable_manifests_are_refused_naming_the_file(work, no_work, capsys, case):
    change, expect = TEXT_CASES[case]
    s = work / "SP"
    text = json.dumps(manifest(s), indent=1).encode()
    assert b'"pixel_pitch_mm": 0.5' in text
    (s / "scan.json").write_bytes(change(text))
    before = digest(work)
    refused(capsys, ["scan.json", expect], "reconstruct", s, work / "o", "-q")
    assert digest(work) == before and not (work / "o").exists()


def _rgb_frame(p):
    import cv2

    img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    write_png(p, np.stack([img] * 3, -1))


def _eight_bit(p):
    import cv2

    img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    write_png(p, (img >> 8).astype(np.uint8))


def _resized(p):
    import cv2

    img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    write_png(p, img[:-2])


def _jpeg(p):
    import cv2

    img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    p.write_bytes(cv2.imencode(".jpg", (img >> 8).astype(np.uint8))[1].tobytes())


def _corrupt_tiff(p):
    import cv2

    from acquisition.scan.imageio import write_tiff

    img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    write_tiff(p, img)
    data = p.read_bytes()
    p.write_bytes(data[: len(data) // 3])


def _dangling(p):
    p.unlink()
    p.symlink_to(p.parent / "nowhere.png")


def _folder(p):
    p.unlink()
    p.mkdir()


FILE_CASES = {
    # name: (damage to the first white frame, text the message must hold, decoded only by --deep)
    "missing file": (lambda p: p.unlink(), "file not found", False),
    "dangling symlink": (_dangling, "file not found", False),
    "a folder": (_folder, "not a regular file", False),
    "empty file": (lambda p: p.write_bytes(b""), "empty", False),
    "text file": (lambda p: p.write_text("hello"), "not a PNG or TIFF", False),
    "truncated header": (lambda p: p.write_bytes(p.read_bytes()[:20]), "truncated PNG", False),
    "truncated data": (
        lambda p: p.write_bytes(p.read_bytes()[: p.stat().st_size // 2]),
        "truncated PNG",
        True,
    ),
    "8-bit in a 16-bit scan": (_eight_bit, "8-bit", False),
    "RGB frame": (_rgb_frame, "grayscale", False),
    "wrong size": (_resized, "expected 48x48", False),
    "JPEG frame": (_jpeg, "JPEG", False),
    "corrupt TIFF": (_corrupt_tiff, "truncated TIFF", True),
}


@pytest.mark.parametrize("case", sorted(FILE_CASES))
def test_broken_frame_files_are_refused_naming_the_frame(work, capsys, case):
    damage, expect, deep = FILE_CASES[case]
    s = work / "SP"
    f = frames_of(s, "white")[0]
    damage(f)
    before = digest(work)
    argv = [["validate", s, "--deep"]] + ([] if deep else [["validate", s]])
    argv.append(["reconstruct", s, work / "o", "-q"])
    for a in argv:
        refused(capsys, [f.name, expect], *a)
    assert digest(work) == before and not (work / "o").exists()


def test_an_unreadable_frame_is_named(work, capsys):
    if os.geteuid() == 0:
        pytest.skip("root reads every file")
    f = frames_of(work / "SP", "white")[0]
    f.chmod(0)
    try:
        refused(capsys, [f.name, "cannot be read"], "validate", work / "SP")
    finally:
        f.chmod(0o644)


def test_scan_folder_problems_are_named(work, no_work, capsys):
    refused(capsys, [work / "nope", "not found"], "reconstruct", work / "nope", work / "o", "-q")
    refused(
        capsys,
        [work / "notes.txt", "not a folder"],
        "reconstruct",
        work / "notes.txt",
        work / "o",
        "-q",
    )
    (work / "SP" / "scan.json").rename(work / "SP" / "scan.json.partial")
    refused(capsys, ["did not finish"], "reconstruct", work / "SP", work / "o", "-q")


def test_fringe_frames_without_reference_frames_are_refused(work, no_work, capsys):
    s = work / "S"
    m = manifest(s)
    m["frames"] = [f for f in m["frames"] if f["role"] != "reference_fringe"]
    (s / "scan.json").write_text(json.dumps(m))
    refused(capsys, "reference_fringe", "reconstruct", s, work / "o", "-q")


def test_bad_step_index_is_named(work, no_work, capsys):
    s = work / "S"
    m = manifest(s)
    m["frames"][_frame_index(m, "fringe")]["step_index"] = 5
    (s / "scan.json").write_text(json.dumps(m))
    refused(capsys, "step_index", "reconstruct", s, work / "o", "-q")


def test_broken_calibration_files_are_named(work, no_work, capsys):
    s = work / "S"
    cal = work / "cal.json"
    refused(capsys, [cal, "not found"], "reconstruct", s, work / "o", "--calibration", cal, "-q")
    cal.write_text("{not json")
    refused(capsys, [cal, "not JSON"], "reconstruct", s, work / "o", "--calibration", cal, "-q")
    cal.write_text(json.dumps({"format": "reliefscan-calibration", "format_version": 1}))
    refused(capsys, [cal, "malformed"], "reconstruct", s, work / "o", "--calibration", cal, "-q")
    assert not (work / "o").exists()


def test_broken_rig_and_plan_files_are_named(work, no_work, capsys, tmp_path):
    refused(capsys, work / "rig.toml", "scan", "--rig", work / "rig.toml", tmp_path / "o", "-q")
    plan = work / "plan.toml"
    plan.write_text("azimuths_deg = [0, 90\n")
    refused(capsys, plan, "scan", "--rig", SIM_RIG, "--plan", plan, tmp_path / "o", "-q")
    assert not (tmp_path / "o").exists()


def test_dead_fringe_frames_read_only_for_their_mean_are_named_too(work, capsys):
    """Structured light off: the photometric stage still averages the fringe frames' means
    (the Carré step of each group); dark ones must be named, not a kernel's ValueError."""
    from acquisition.reconstruction.pipeline import ReconstructConfig, reconstruct
    from acquisition.reconstruction.preflight import SignalError
    from acquisition.reconstruction.structured_light import StructuredLightConfig

    s = work / "S"
    az = manifest(s)["geometry"]["azimuths_deg"][0]
    group = frames_of(s, "fringe", az, periods_of(s)[0])
    overwrite_frames(group, like=frames_of(s, "dark")[0])
    with pytest.raises(SignalError, match=group[0].name):
        reconstruct(s, None, ReconstructConfig(structured=StructuredLightConfig(enabled=False)))
