"""Hostile but fair inputs (issue 14): broken scans: pre-flight, signal checks, manifests and frames.

Every case exits with its documented status, names the file or field at fault, and leaves every
input byte as it was (sha256 before and after).

Exit status contract (README): 0 success, 2 bad input or usage, 1 internal error.
The scans here are tiny (48 x 48 px, 4 azimuths) and built once for the package (tests/cli/conftest.py).
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from acquisition.scan.imageio import write_png
from scripts.cli import main

from ._hostile_helpers import (
    digest,
    frames_of,
    manifest,
    overwrite_frames,
    periods_of,
    png_with_header,
    refused,
    run,
)

# ------------------------------------------------------------ 2. pre-flight: memory, huge frames


def test_max_memory_refuses_before_any_work_with_the_figure(work, no_work, capsys):
    err = refused(
        capsys, work / "S", "reconstruct", work / "S", work / "o", "--max-memory", "10M", "-q"
    )
    assert "needs about" in err and "--max-memory" in err and "MiB" in err
    err = refused(
        capsys, work / "P", "photometric", work / "P", work / "o", "--max-memory", "1M", "-q"
    )
    assert "6 images of 32 x 32 px" in err and not (work / "o").exists()


def test_memory_above_what_is_available_is_refused(work, no_work, capsys, monkeypatch):
    monkeypatch.setattr(
        "acquisition.reconstruction.preflight.available_memory_bytes", lambda: 50 << 20
    )
    err = refused(capsys, work / "S", "reconstruct", work / "S", work / "o", "-q")
    assert "MemAvailable" in err and "50 MiB" in err
    # --max-memory replaces the limit (to run anyway on a machine with swap): the command gets
    # past the check and starts working (which the no_work fixture turns into an error)
    rc, err = run(capsys, "reconstruct", work / "S", work / "o", "-q", "--max-memory", "64G")
    assert rc == 1 and "started working" in err


def test_manifest_claiming_60000_square_frames_is_refused_naming_the_field(work, no_work, capsys):
    s = work / "S"
    m = manifest(s)
    m["geometry"]["image_width"] = m["geometry"]["image_height"] = 60000
    (s / "scan.json").write_text(json.dumps(m))
    for f in frames_of(s, "dark")[:1]:  # one frame that really claims the size
        png_with_header(f, 60000, 60000)
    before = digest(work)
    for argv in (["validate", s, "--deep"], ["reconstruct", s, work / "o", "-q"]):
        err = refused(capsys, "geometry.image_width x geometry.image_height", *argv)
        assert "60000 x 60000" in err
    assert digest(work) == before and not (work / "o").exists()


def test_frames_too_large_for_this_machine_are_refused_before_allocating(work, no_work, capsys):
    from acquisition.reconstruction import preflight

    s = work / "SP"
    m = manifest(s)
    m["geometry"]["image_width"] = m["geometry"]["image_height"] = 30000
    (s / "scan.json").write_text(json.dumps(m))
    for f in m["frames"]:
        png_with_header(s / f["file"], 30000, 30000)
    avail = preflight.available_memory_bytes()
    if avail is None or avail > 200 << 30:
        pytest.skip("this machine could hold a 30000 x 30000 reconstruction")
    err = refused(capsys, s, "reconstruct", s, work / "o", "-q")
    assert "30000 x 30000 px" in err and "MemAvailable" in err


def test_a_photograph_claiming_60000_square_pixels_is_refused_naming_it(work, no_work, capsys):
    png_with_header(work / "P" / "img_002.png", 60000, 60000)
    before = digest(work)
    err = refused(capsys, work / "P" / "img_002.png", "photometric", work / "P", work / "o", "-q")
    assert "60000 x 60000" in err
    png_with_header(work / "P" / "img_000.png", 60000, 60000)  # the first: sized pre-flight
    before = digest(work)
    refused(capsys, work / "P" / "img_000.png", "photometric", work / "P", work / "o", "-q")
    assert digest(work) == before and not (work / "o").exists()


def rewrite_idat(data: bytes, change) -> bytes:
    """The PNG ``data`` with its image data replaced by ``change(zlib stream)`` in one IDAT
    chunk, every chunk's CRC right: damage that only the zlib stream shows."""
    import struct
    import zlib

    pos, chunks = 8, []
    while pos < len(data):
        length, ctype = struct.unpack_from(">I4s", data, pos)
        chunks.append((ctype, data[pos + 8 : pos + 8 + length]))
        pos += 12 + length
    stream = change(b"".join(body for ctype, body in chunks if ctype == b"IDAT"))
    out, done = bytearray(data[:8]), False
    for ctype, body in chunks:
        if ctype == b"IDAT":
            if done:
                continue
            body, done = stream, True
        out += struct.pack(">I", len(body)) + ctype + body
        out += struct.pack(">I", zlib.crc32(ctype + body) & 0xFFFFFFFF)
    return bytes(out)


def _corrupt_deflate(z: bytes) -> bytes:
    b = bytearray(z)
    b[len(b) // 2 : len(b) // 2 + 16] = b"\x13" * 16
    return bytes(b)


_IDAT_DAMAGE = {  # each makes libpng print its own line ("libpng error: ..." or a warning)
    "zlib": _corrupt_deflate,  # IDAT: invalid ...
    "adler": lambda z: z[:-1] + bytes([z[-1] ^ 0xFF]),  # incorrect data check
    "short": lambda z: __import__("zlib").compress(
        __import__("zlib").decompress(z)[:-7]
    ),  # Not enough image data
    "long": lambda z: __import__("zlib").compress(
        __import__("zlib").decompress(z) + b"\0" * 99
    ),  # Too much image data
    "extra": lambda z: z + b"\x00\x01",  # Extra compressed data
    "cut": lambda z: z[:-9],  # Not enough image data
}


@pytest.mark.parametrize("damage", ["crc", "truncate", "no_iend", "garbage", *_IDAT_DAMAGE])
def test_a_damaged_png_frame_is_one_line_naming_it_without_libpng_noise(work, capfd, damage):
    """libpng prints "libpng error: IDAT: CRC error" to fd 2 from C; the frames are checked
    first, so the one line of reliefscan is all that is printed (on worker threads too).
    The IDAT cases keep every chunk CRC right and damage only the zlib stream (or its
    length): the check inflates the image data and compares their size with IHDR's."""
    s = work / "SP"
    f = frames_of(s, "white")[1]
    data = bytearray(f.read_bytes())
    if damage in _IDAT_DAMAGE:
        data = bytearray(rewrite_idat(bytes(data), _IDAT_DAMAGE[damage]))
    elif damage == "crc":
        data[len(data) // 2] ^= 0x55
    elif damage == "truncate":
        data = data[: len(data) * 2 // 3]
    elif damage == "no_iend":
        data = data[:-12]
    else:
        data[60:80] = b"\xff" * 20
    f.write_bytes(bytes(data))
    before = digest(work)
    for argv in (["validate", s, "--deep"], ["reconstruct", s, work / "o", "-q"]):
        code = main([str(a) for a in argv])
        out = capfd.readouterr()
        assert code == 2, out.err
        assert "libpng" not in out.err and out.err.count("\n") == 1, out.err
        assert f.name in out.err and "PNG" in out.err, out.err
    assert digest(work) == before and not (work / "o").exists()


# --------------------------------------------------------------------- 3. signal-level checks


def test_a_scan_whose_white_frames_are_dark_is_refused_naming_azimuth_and_figure(work, capsys):
    """Today: exit 0, "valid 49.5 %, median albedo 0.004", normals fitted to noise."""
    s = work / "SP"
    overwrite_frames(frames_of(s, "white"), like=frames_of(s, "dark")[0])
    before = digest(work)
    err = refused(capsys, "azimuth 0°", "reconstruct", s, work / "o", "-q")
    assert frames_of(s, "white", 0.0)[0].name in err
    assert "of the background" in err and "dark frames' noise" in err and "not lit" in err
    assert digest(work) == before and not (work / "o").exists()


def test_one_dark_azimuth_is_named(work, capsys):
    s = work / "SP"
    az = manifest(s)["geometry"]["azimuths_deg"][2]
    overwrite_frames(frames_of(s, "white", az), like=frames_of(s, "dark")[0])
    err = refused(capsys, f"azimuth {az:g}°", "reconstruct", s, work / "o", "-q")
    assert "white frame" in err


@pytest.mark.parametrize(
    "how, cause", [("black", "dark"), ("saturated", "saturated"), ("uniform", "uniform")]
)
def test_fringe_frames_without_fringes_are_refused_naming_the_frames(work, capsys, how, cause):
    """Today: "no fringe modulation to estimate the phase step from" (no frame, no cause), or
    a height from noise."""
    s = work / "S"
    az = manifest(s)["geometry"]["azimuths_deg"][1]
    p = periods_of(s)[-1]
    group = frames_of(s, "fringe", az, p)
    if how == "black":
        overwrite_frames(group, like=frames_of(s, "dark")[0])
    elif how == "saturated":
        overwrite_frames(group, value=65535)
    else:
        overwrite_frames(group, like=frames_of(s, "white", az)[0])
    before = digest(work)
    err = refused(
        capsys,
        [f"azimuth {az:g}°", f"period {p:g} mm", group[0].name],
        "reconstruct",
        s,
        work / "o",
        "-q",
    )
    assert cause in err
    assert digest(work) == before and not (work / "o").exists()


@pytest.mark.parametrize("structured", [True, False])
def test_the_fringe_check_uses_the_runs_configured_thresholds(scan_fringes, tmp_path, structured):
    """The fringe frames' check takes the run's ``structured.min_modulation`` and
    ``checks.min_modulated_fraction``, in the structured-light stage and where only the
    photometric stage reads the fringes (for their means).  Before: the defaults (0.04, 1 %),
    whatever the configuration said, so these healthy frames passed."""
    from acquisition.reconstruction.pipeline import ReconstructConfig, reconstruct
    from acquisition.reconstruction.preflight import ChecksConfig, SignalError
    from acquisition.reconstruction.structured_light import StructuredLightConfig

    before = digest(scan_fringes)
    strict = ReconstructConfig(
        structured=StructuredLightConfig(enabled=structured, min_modulation=0.9)
    )
    with pytest.raises(SignalError, match=r"fringe amplitude reaches 0\.9 on 0 %") as e:
        reconstruct(scan_fringes, tmp_path / "o", strict)
    assert "fringe frames at azimuth 0°" in str(e.value) and ".png" in str(e.value)
    every_pixel = ReconstructConfig(
        structured=StructuredLightConfig(enabled=structured),
        checks=ChecksConfig(min_modulated_fraction=1.0),
    )
    with pytest.raises(SignalError, match=r"\(at least 100\.0 %"):
        reconstruct(scan_fringes, tmp_path / "o", every_pixel)  # the background is unmodulated
    assert not (tmp_path / "o").exists() and digest(scan_fringes) == before


def test_no_structured_light_height_names_the_cause_per_azimuth(scan_fringes, tmp_path):
    """Today: ValueError "h_sl has no finite value" from the fusion kernel."""
    from acquisition.errors import ReliefscanError
    from acquisition.reconstruction.pipeline import ReconstructConfig, reconstruct
    from acquisition.reconstruction.structured_light import StructuredLightConfig

    cfg = ReconstructConfig(structured=StructuredLightConfig(min_agree=9))  # 4 azimuths
    with pytest.raises(ReliefscanError) as e:
        reconstruct(scan_fringes, tmp_path / "o", cfg)
    msg = str(e.value)
    assert "structured light found no height" in msg and "fewer than 9 azimuths agree" in msg
    assert "0°: modulated" in msg and not (tmp_path / "o").exists()


def test_a_mostly_invalid_photo_set_fails_unless_allow_partial(work, capsys):
    """The mask says the whole frame is the object, but the upper 60 % of every image is
    black: the result is valid on ~30 % of the object.  Today: exit 0."""
    import cv2

    p = work / "P"
    for name in (p / "filenames.txt").read_text().split():
        img = cv2.imread(str(p / name), cv2.IMREAD_UNCHANGED)
        img[: int(0.6 * img.shape[0])] = 0
        write_png(p / name, img[..., ::-1])
    write_png(p / "mask.png", np.full((32, 32), 255, np.uint8))
    err = refused(capsys, p, "photometric", p, work / "o", "-q")
    assert "valid on" in err and "--allow-partial" in err and not (work / "o").exists()
    rc, err = run(capsys, "photometric", p, work / "o", "-q", "--allow-partial")
    assert rc == 0, err
    checks = json.loads((work / "o" / "result.json").read_text())["checks"]
    assert (
        checks["partial"] and checks["allow_partial"] and checks["valid_fraction_of_object"] < 0.5
    )


def test_a_mostly_dark_scan_fails_unless_allow_partial(work, capsys):
    """``reconstruct`` itself (not only ``photometric``): the upper 60 % of every white frame
    black, the frames still lit on average, so the result is valid on ~25 % of the frame (a
    photometric-only scan's object).  Exit 2 and nothing written; ``--allow-partial`` keeps
    it, flagged in result.json."""
    import cv2

    s = work / "SP"
    for f in frames_of(s, "white"):
        img = cv2.imread(str(f), cv2.IMREAD_UNCHANGED)
        img[: int(0.6 * img.shape[0])] = 0
        write_png(f, img)
    before = digest(work)
    err = refused(capsys, s, "reconstruct", s, work / "o", "-q")
    assert "valid on" in err and "of the frame" in err and "--allow-partial" in err
    assert not (work / "o").exists() and digest(work) == before
    rc, err = run(capsys, "reconstruct", s, work / "o", "-q", "--allow-partial")
    assert rc == 0, err
    checks = json.loads((work / "o" / "result.json").read_text())["checks"]
    assert (
        checks["partial"] and checks["allow_partial"] and checks["valid_fraction_of_object"] < 0.5
    )
    assert digest(s) == {k[3:]: v for k, v in before.items() if k.startswith("SP/")}


def test_valid_fraction_threshold_is_a_config_field(scan_ps, tmp_path):
    from acquisition.reconstruction.pipeline import ReconstructConfig, reconstruct
    from acquisition.reconstruction.preflight import ChecksConfig, PartialResultError

    cfg = ReconstructConfig(checks=ChecksConfig(min_valid_fraction=1.01))
    with pytest.raises(PartialResultError, match="valid on"):
        reconstruct(scan_ps, tmp_path / "o", cfg)
    assert not (tmp_path / "o").exists()
    rec = reconstruct(scan_ps, None, cfg, allow_partial=True)
    assert (
        rec.result["checks"]["partial"]
        and rec.result["config"]["checks"]["min_valid_fraction"] == 1.01
    )
