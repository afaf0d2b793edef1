"""Scan format v1: the writer, dataclasses, responses, schema, and atomic image files.

Tiny scans (8 x 10 pixels, 3 azimuths) in tmp_path; no Taichi.
"""

from __future__ import annotations

import json
from pathlib import Path

import jsonschema
import numpy as np
import pytest

from acquisition.errors import ImageFileError, ScanFormatError
from acquisition.scan import (
    FRINGE_ROLES,
    PER_AZIMUTH_ROLES,
    ROLES,
    Camera,
    Response,
    ScanWriter,
    load_scan,
    manifest_problems,
    schema,
)
from acquisition.scan.imageio import (
    atomic_write,
    read_header,
    read_image,
    write_json_atomic,
    write_png,
    write_tiff,
    write_tiff_float32,
)

from ._scanformat_helpers import AZ, H, W, _geometry, _image, _index, _label, _manifest, _write_scan

# ----------------------------------------------------------------------------- writer


def test_writer_rejects_bad_frames(tmp_path):
    camera = Camera(12)
    w = ScanWriter(tmp_path / "s", geometry=_geometry(), camera=camera)
    img = _image(camera, 0)
    w.add_frame(img, "white", azimuth_deg=0)
    with pytest.raises(ValueError, match="duplicate frame: role 'white' at azimuth 0"):
        w.add_frame(img, "white", azimuth_deg=360 - 1e-9)
    with pytest.raises(ValueError, match="dtype uint8, expected uint16"):
        w.add_frame(img.astype(np.uint8), "white", azimuth_deg=120)
    with pytest.raises(ValueError, match=r"shape \(10, 8\), expected \(8, 10\)"):
        w.add_frame(img.T.copy(), "white", azimuth_deg=120)
    with pytest.raises(ValueError, match="exceeds the 12-bit full scale"):
        w.add_frame(np.full((H, W), 4096, np.uint16), "white", azimuth_deg=120)
    with pytest.raises(ValueError, match="not one of the geometry azimuths"):
        w.add_frame(img, "white", azimuth_deg=60)
    with pytest.raises(ValueError, match="needs period_mm, step_index, nominal_step_deg"):
        w.add_frame(img, "fringe", azimuth_deg=0)
    with pytest.raises(ValueError, match="does not take azimuth_deg"):
        w.add_frame(img, "dark", azimuth_deg=0)
    with pytest.raises(ValueError, match="step_index 32"):
        w.add_frame(img, "fringe", azimuth_deg=0, period_mm=1, step_index=32, nominal_step_deg=90)
    with pytest.raises(ValueError, match="step_index -1"):
        w.add_frame(img, "fringe", azimuth_deg=0, period_mm=1, step_index=-1, nominal_step_deg=90)
    with pytest.raises(ValueError, match="unknown role"):
        w.add_frame(img, "ultraviolet", azimuth_deg=0)
    # incomplete: close() refuses, names what is missing, keeps the journal
    with pytest.raises(ScanFormatError) as info:
        w.close()
    assert info.value.problems[0].startswith("white: no frame at azimuth(s) 120, 240")
    assert not (tmp_path / "s" / "scan.json").exists()
    assert (tmp_path / "s" / "scan.json.partial").exists()
    with pytest.raises(FileExistsError):
        ScanWriter(tmp_path / "s", geometry=_geometry(), camera=camera)


def test_partial_journal_after_exception_in_writer(tmp_path):
    folder = tmp_path / "s"
    camera = Camera(16)
    with pytest.raises(RuntimeError, match="stage jammed"):
        with ScanWriter(folder, geometry=_geometry(), camera=camera) as w:
            w.add_frame(_image(camera, 0), "dark")
            w.add_frame(_image(camera, 1), "white", azimuth_deg=0)
            raise RuntimeError("stage jammed")
    assert not (folder / "scan.json").exists()
    journal = json.loads((folder / "scan.json.partial").read_text())
    assert [f["file"] for f in journal["frames"]] == [
        "frames/dark_000.tif",  # the default
        "frames/a000_white.tif",
    ]
    assert all((folder / f["file"]).is_file() for f in journal["frames"])
    # the journal is a valid-but-incomplete manifest: renamed, it reports only what is missing
    problems = manifest_problems(journal, folder)
    assert problems and all(p.startswith(("white:", "background_white:")) for p in problems)
    leftovers = [p.name for p in folder.rglob("*") if ".tmp-" in p.name]
    assert leftovers == []
    with pytest.raises(ScanFormatError, match="did not finish"):
        load_scan(folder)


def test_writer_journals_every_frame(tmp_path):
    folder = tmp_path / "s"
    camera = Camera(8)
    w = ScanWriter(folder, geometry=_geometry(), camera=camera)
    for k, a in enumerate(AZ):
        w.add_frame(_image(camera, k), "white", azimuth_deg=a)
        assert len(json.loads((folder / "scan.json.partial").read_text())["frames"]) == k + 1
    for a in AZ:
        w.add_frame(_image(camera, 9), "background_white", azimuth_deg=a)
    path = w.close()
    assert path == folder / "scan.json" and not (folder / "scan.json.partial").exists()
    assert w.close() == path
    with pytest.raises(RuntimeError, match="closed"):
        w.add_frame(_image(camera, 0), "dark")
    assert load_scan(folder).camera.dtype == np.uint8


# ----------------------------------------------------------------------------- dataclasses


def test_dataclasses_validate():
    with pytest.raises(ValueError, match="polar_angle_deg"):
        _geometry(polar_angle_deg=90)
    with pytest.raises(ValueError, match="at least 3"):
        _geometry(azimuths_deg=(0, 90))
    with pytest.raises(ValueError, match="same azimuth"):
        _geometry(azimuths_deg=(0, 90, 360 - 1e-8))
    with pytest.raises(ValueError, match="bit_depth"):
        Camera(9)
    with pytest.raises(ValueError, match="non-decreasing"):
        Response("lut", None, (0, 1, 0.5))
    with pytest.raises(ValueError, match="gamma"):
        Response("gamma")
    assert Camera(10).full_scale == 1023 and Camera(8).dtype == np.uint8
    assert Camera(14).dtype == np.uint16


# ----------------------------------------------------------------------------- responses


def test_response_gamma():
    r = Response("gamma", 2.2)
    v = np.linspace(0, 1, 101, dtype=np.float32)
    lin = r.linearize(v)
    assert lin.dtype == np.float32
    np.testing.assert_allclose(lin, v.astype(np.float64) ** 2.2, rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(r.encode(lin), v, atol=2e-6)
    np.testing.assert_allclose(r.linearize(r.encode(v)), v, atol=2e-6)
    # dark-subtracted values slightly below zero stay finite and odd
    assert r.linearize(np.float32(-0.25)) == pytest.approx(-(0.25**2.2), rel=1e-5)
    assert r.encode(np.array([-0.1, 1.3])).tolist() == [0.0, 1.0]  # the camera saturates


def test_response_lut():
    table = (0.0, 0.1, 0.1, 0.5, 1.0)  # a flat segment between stored values 0.25 and 0.5
    r = Response("lut", None, table)
    v = np.linspace(0, 1, 5, dtype=np.float32)
    np.testing.assert_allclose(r.linearize(v), table, atol=1e-7)
    np.testing.assert_allclose(r.linearize(np.float32(0.875)), 0.75, atol=1e-6)
    lin = np.linspace(0, 1, 201)
    np.testing.assert_allclose(r.linearize(r.encode(lin)), lin, atol=1e-6)
    v = np.array([0.1, 0.6, 0.7, 0.99], np.float32)  # outside the flat segment: exact inverse
    np.testing.assert_allclose(r.encode(r.linearize(v)), v, atol=1e-6)
    # beyond 1 the last segment (slope 2) is extended
    assert r.linearize(np.float32(1.25)) == pytest.approx(1.5, abs=1e-6)


def test_response_linear():
    r = Response()
    v = np.array([0.0, 0.3, 1.0], np.float32)
    out = r.linearize(v)
    np.testing.assert_array_equal(out, v)
    assert out is not v
    np.testing.assert_array_equal(r.encode(v), v)


# ----------------------------------------------------------------------------- schema


def test_schema_validates_good_and_rejects_bad(scan_dir):
    s = schema()
    jsonschema.Draft202012Validator.check_schema(s)
    v = jsonschema.Draft202012Validator(s)
    good = _manifest(scan_dir)
    assert list(v.iter_errors(good)) == []

    def bad(edit):
        m = json.loads(json.dumps(good))
        edit(m)
        return m

    bads = [
        bad(lambda m: m.pop("geometry")),
        bad(lambda m: m.__setitem__("format_version", 2)),
        bad(lambda m: m["geometry"].__setitem__("polar_angle_deg", 90)),
        bad(lambda m: m["geometry"].__setitem__("image_width", 10.5)),
        bad(lambda m: m["geometry"].__setitem__("azimuths_deg", [0, 360, 10])),
        bad(lambda m: m["camera"].__setitem__("bit_depth", 11)),
        bad(lambda m: m["camera"].__setitem__("response", {"type": "gamma"})),
        bad(lambda m: m["frames"][0].__setitem__("role", "whte")),
        bad(lambda m: m["frames"][0].__setitem__("exposures", 2)),
        bad(lambda m: m["frames"][3].pop("azimuth_deg")),
        bad(lambda m: m["frames"][-1].__setitem__("nominal_step_deg", 180)),
        bad(lambda m: m.pop("fringes")),
        bad(lambda m: m.__setitem__("extra", 1)),
    ]
    for m in bads:
        assert list(v.iter_errors(m)), m
    # metadata is free
    assert list(v.iter_errors(bad(lambda m: m["metadata"].__setitem__("x", {"y": [1]})))) == []


def test_schema_shipped_with_package():
    from pathlib import Path

    import acquisition.scan as sf  # the schema ships inside the scan package

    path = Path(sf.__file__).parent / "schema" / "scan-v1.schema.json"
    assert json.loads(path.read_text("utf-8")) == schema()
    assert schema()["$schema"] == "https://json-schema.org/draft/2020-12/schema"
    assert set(schema()["properties"]["frames"]["items"]["properties"]["role"]["enum"]) == set(
        ROLES
    )
    assert set(PER_AZIMUTH_ROLES) | set(FRINGE_ROLES) | {"dark"} == set(ROLES)


# ----------------------------------------------------------------------------- imageio


def test_atomic_writes_leave_no_temp_files(tmp_path):
    target = tmp_path / "a.png"
    write_png(target, np.arange(80, dtype=np.uint16).reshape(H, W))
    write_json_atomic(tmp_path / "m.json", {"a": 1})
    write_tiff(tmp_path / "t.tif", np.zeros((H, W), np.uint8))
    write_tiff_float32(
        tmp_path / "f.tif", np.ones((H, W, 3)), pixel_pitch_mm=0.0268, description="normals"
    )
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.png", "f.tif", "m.json", "t.tif"]
    np.testing.assert_array_equal(read_image(tmp_path / "f.tif"), np.ones((H, W, 3), np.float32))
    # a failure inside the block leaves the old file and no temporary behind
    before = target.read_bytes()
    with pytest.raises(RuntimeError):
        with atomic_write(target) as tmp:
            tmp.write_bytes(b"half")
            raise RuntimeError("disk full")
    assert target.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.png", "f.tif", "m.json", "t.tif"]
    with pytest.raises(ValueError):
        write_json_atomic(tmp_path / "n.json", {"x": float("nan")})
    assert not (tmp_path / "n.json").exists()


def test_image_headers_and_color_order(tmp_path):
    rgb = np.zeros((H, W, 3), np.uint8)
    rgb[..., 0] = 200  # red
    write_png(tmp_path / "c.png", rgb)
    np.testing.assert_array_equal(read_image(tmp_path / "c.png"), rgb)
    w, h, depth, channels, kind = read_header(tmp_path / "c.png")
    assert (w, h, depth, channels, kind) == (W, H, 8, 3, "png")
    write_tiff(tmp_path / "g.tif", np.zeros((H, W), np.uint16))
    hdr = read_header(tmp_path / "g.tif")
    assert tuple(hdr) == (W, H, 16, 1, "tiff") and hdr.dtype == "uint16" and hdr.color == "gray"
    with pytest.raises(ImageFileError, match="file not found"):
        read_header(tmp_path / "none.png")
    p = tmp_path / "corrupt.png"
    write_png(p, np.zeros((H, W), np.uint16))
    data = bytearray(p.read_bytes())
    data[20] ^= 0xFF  # inside IHDR: its CRC no longer matches
    p.write_bytes(bytes(data))
    with pytest.raises(ImageFileError, match="IHDR checksum"):
        read_header(p)


def test_truncated_tiff_frame_found_by_verify(tmp_path):
    folder, _ = _write_scan(tmp_path / "s", fringes=False, frame_format="tiff")
    m = _manifest(folder)
    i = _index(m, "white", 120)
    p = folder / m["frames"][i]["file"]
    assert p.suffix == ".tif"
    p.write_bytes(p.read_bytes()[:-40])  # the pixel data end early; the directory is intact
    scan = load_scan(folder)
    with pytest.raises(ScanFormatError) as info:
        scan.verify()
    (problem,) = info.value.problems
    # an uncompressed frame is mapped, not decoded: its header says where the pixels end
    size = p.stat().st_size
    assert problem == (
        f"{_label(m, i)}: truncated TIFF (pixel data end at byte {size + 40}, "
        f"the file has {size} bytes)"
    )
    assert "\n" not in str(info.value)


def test_writer_overwrite_replaces_a_finished_scan(tmp_path):
    folder, _ = _write_scan(tmp_path / "s", fringes=False)
    camera = Camera(16)
    w = ScanWriter(folder, geometry=_geometry(), camera=camera, overwrite=True)
    assert not (folder / "scan.json").exists()  # the old manifest no longer describes the frames
    for a in AZ:
        for r in ("white", "background_white"):
            w.add_frame(_image(camera, 1), r, azimuth_deg=a)
    w.close()
    assert len(load_scan(folder).frames) == 6


def _png_of(ihdr: bytes, stream: bytes, palette: bool) -> bytes:
    import struct
    import zlib

    def chunk(ctype: bytes, body: bytes) -> bytes:
        return (
            struct.pack(">I", len(body))
            + ctype
            + body
            + struct.pack(">I", zlib.crc32(ctype + body) & 0xFFFFFFFF)
        )

    return (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", ihdr)
        + (chunk(b"PLTE", bytes(range(48))) if palette else b"")
        + chunk(b"IDAT", stream)
        + chunk(b"IEND", b"")
    )


def test_png_data_size_agrees_with_libpng_for_every_type_depth_and_interlace(capfd):
    """The size the IDAT check expects, against libpng itself (OpenCV's decoder): a stream of
    exactly that many bytes decodes silently, one byte fewer is refused by the check."""
    import struct
    import zlib

    import cv2

    from acquisition.scan.png_check import check_png_chunks, png_data_size

    depths = {0: (1, 2, 4, 8, 16), 2: (8, 16), 3: (1, 2, 4, 8), 4: (8, 16), 6: (8, 16)}
    for color_type, ds in depths.items():
        for depth in ds:
            for width, height in ((1, 1), (3, 5), (9, 9), (17, 4)):
                for interlace in (0, 1):
                    n = png_data_size(width, height, depth, color_type, interlace)
                    ihdr = struct.pack(
                        ">IIBBBBB", width, height, depth, color_type, 0, 0, interlace
                    )
                    good = _png_of(ihdr, zlib.compress(b"\0" * n), color_type == 3)
                    assert check_png_chunks(Path("x.png"), good) == (width, height)
                    img = cv2.imdecode(np.frombuffer(good, np.uint8), cv2.IMREAD_UNCHANGED)
                    assert img is not None and img.shape[:2] == (height, width)
                    short = _png_of(ihdr, zlib.compress(b"\0" * (n - 1)), color_type == 3)
                    with pytest.raises(ImageFileError, match=f"needs {n}"):
                        check_png_chunks(Path("x.png"), short)
    assert "libpng" not in capfd.readouterr().err


def test_a_png_claiming_too_many_pixels_is_refused_by_its_size_not_its_data(tmp_path):
    """A 60000 x 60000 IHDR over a few bytes of data: the size is the error named (and nothing
    is inflated), not the data's length."""
    import struct
    import zlib

    from acquisition.scan.png_check import check_png_chunks

    ihdr = struct.pack(">IIBBBBB", 60000, 60000, 16, 0, 0, 0, 0)
    data = _png_of(ihdr, zlib.compress(b"\0" * 100), False)
    with pytest.raises(ImageFileError, match="60000 x 60000 pixels .* exceeds"):
        check_png_chunks(Path("big.png"), data)
    (tmp_path / "big.png").write_bytes(data)
    with pytest.raises(ImageFileError, match="60000 x 60000 pixels .* exceeds"):
        read_image(tmp_path / "big.png")
