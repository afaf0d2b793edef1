"""Property-based fuzzing (hypothesis) of the loaders a user feeds files to (issue 14).

Random mutations of a valid scan manifest, of its frame files, and of photo folders (DiLiGenT
layout and RTI .lp) must never raise anything but the named errors: ScanFormatError from
``load_scan`` / ``Scan.verify``, and PhotoSetError / ImageFileError (ReliefscanErrors) from
the photo loaders.  Anything else is a crash a user would see as "internal error".

2250 examples in all (manifests 1000, PNG frames 400, TIFF frames 200, photo sets 650; each
test asserts that they ran), about 25 s on a free 2-core machine.  The inputs are tiny
(8 x 10 px frames, 3 azimuths) and what an example changed is restored from bytes in memory.
Examples are derandomized (the same in CI on every run);
``RELIEFSCAN_FUZZ_EXAMPLES=N`` scales the counts and ``RELIEFSCAN_FUZZ_RANDOM=1`` draws new
examples, for a longer local hunt.
"""

from __future__ import annotations

import copy
import json
import math
import os
import struct
import zlib
from pathlib import Path

import numpy as np
import pytest

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from acquisition.errors import ReliefscanError, ScanFormatError  # noqa: E402
from acquisition.scan import Camera, Geometry, Response, ScanWriter, load_scan  # noqa: E402
from acquisition.scan.imageio import write_png  # noqa: E402

# the examples cost ~45 s of CPU in all (manifests 22, PNG frames 8, TIFF frames 10, photo
# sets 6): the quick run (-m "not slow") leaves the fuzzing to CI
pytestmark = pytest.mark.slow

SCALE = float(os.environ.get("RELIEFSCAN_FUZZ_EXAMPLES", "1"))
RANDOM = os.environ.get("RELIEFSCAN_FUZZ_RANDOM") == "1"


def examples(n: int) -> int:
    return max(1, int(n * SCALE))


def fuzz_settings(n: int):
    """Explicit settings: a fixed number of examples, no deadline (a loaded CI machine must
    not turn a slow example into a failure), derandomized unless asked, no example database
    (nothing written into the checkout), shrinking kept short."""
    return settings(
        max_examples=examples(n),
        deadline=None,
        derandomize=not RANDOM,
        database=None,
        print_blob=True,
        suppress_health_check=[
            HealthCheck.function_scoped_fixture,
            HealthCheck.too_slow,
            HealthCheck.data_too_large,
            HealthCheck.filter_too_much,
        ],
    )


# ------------------------------------------------------------------------------- pristine inputs

H, W = 8, 10
AZ = (0.0, 120.0, 240.0)


def _scan_bytes(folder: Path, frame_format: str) -> dict[str, bytes]:
    """A complete valid scan (dark, white, background, fringes with calibration); its files."""
    rng = np.random.default_rng(1)
    cam = Camera(16, Response("gamma", 2.2), exposures_averaged=2)
    geo = Geometry(pixel_pitch_mm=0.05, height=H, width=W, polar_angle_deg=35.8, azimuths_deg=AZ)
    with ScanWriter(
        folder,
        geometry=geo,
        camera=cam,
        phase_increases="toward_light",
        calibration_height_mm=1.0,
        frame_format=frame_format,
        fsync=False,
    ) as w:
        w.add_frame(rng.integers(0, 2000, (H, W)).astype(np.uint16), "dark")
        for a in AZ:
            for r in ("white", "background_white"):
                w.add_frame(rng.integers(20000, 60000, (H, W)).astype(np.uint16), r, azimuth_deg=a)
            for r in ("fringe", "reference_fringe", "calibration_fringe"):
                for k in range(4):
                    w.add_frame(
                        rng.integers(0, 65535, (H, W)).astype(np.uint16),
                        r,
                        azimuth_deg=a,
                        period_mm=1.0,
                        step_index=k,
                        nominal_step_deg=90,
                    )
    return {str(p.relative_to(folder)): p.read_bytes() for p in folder.rglob("*") if p.is_file()}


@pytest.fixture(scope="module")
def pristine(tmp_path_factory):
    base = tmp_path_factory.mktemp("fuzz")
    return {fmt: _scan_bytes(base / fmt, fmt) for fmt in ("png", "tiff")}


class Workspace:
    """A folder rebuilt from pristine bytes; only what an example changed is restored."""

    def __init__(self, folder: Path, files: dict[str, bytes]):
        self.folder, self.files = folder, files
        self.dirty: set[str] = set()
        for rel, data in files.items():
            p = folder / rel
            p.parent.mkdir(parents=True, exist_ok=True)
            p.write_bytes(data)

    def path(self, rel: str) -> Path:
        self.dirty.add(rel)
        return self.folder / rel

    def reset(self) -> None:
        for rel in self.dirty:
            p = self.folder / rel
            if p.is_dir() and not p.is_symlink():
                p.rmdir()
            if rel in self.files:
                p.write_bytes(self.files[rel])
        self.dirty.clear()


# ------------------------------------------------------------------------------- strategies

FLOATS = st.sampled_from(
    [
        0.0,
        -0.0,
        1e-300,
        -1.0,
        1e308,
        math.nan,
        math.inf,
        -math.inf,
        0.5,
        35.8,
        89.999,
        90.0,
        360.0,
        -360.0,
        1e-9,
    ]
)
SCALARS = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-(2**70), 2**70),
    st.integers(-3, 70000),
    FLOATS,
    st.floats(allow_nan=True),
    st.text(max_size=12),
    st.sampled_from(
        [
            "",
            "white",
            "fringe",
            "dark",
            "../scan.json",
            "/etc/passwd",
            "frames",
            "frames/",
            "gamma",
            "lut",
            "linear",
            "toward_light",
            "reliefscan-scan",
            "scan.json",
            "frames/../../x.png",
        ]
    ),
)
JSON = st.recursive(
    SCALARS,
    lambda inner: st.one_of(
        st.lists(inner, max_size=4), st.dictionaries(st.text(max_size=8), inner, max_size=4)
    ),
    max_leaves=8,
)


def _walk(doc, path_picks: list[int]):
    """Follow ``path_picks`` (indices into dict keys / list items) down ``doc``; return the
    (container, key) pairs visited."""
    trail = []
    node = doc
    for pick in path_picks:
        if isinstance(node, dict) and node:
            key = sorted(node)[pick % len(node)]
        elif isinstance(node, list) and node:
            key = pick % len(node)
        else:
            break
        trail.append((node, key))
        node = node[key]
    return trail


@st.composite
def manifest_mutations(draw):
    ops = draw(
        st.lists(
            st.tuples(
                st.sampled_from(["set", "delete", "duplicate", "swap", "rename"]),
                st.lists(st.integers(0, 1000), min_size=1, max_size=5),
                JSON,
            ),
            min_size=1,
            max_size=3,
        )
    )
    text_op = draw(st.sampled_from([None, None, None, "truncate", "flip", "insert", "dupkey"]))
    pos = draw(st.integers(0, 10**6))
    blob = draw(st.binary(min_size=1, max_size=6))
    return ops, text_op, pos, blob


def _mutate_manifest(doc: dict, ops) -> dict:
    doc = copy.deepcopy(doc)
    for op, picks, value in ops:
        trail = _walk(doc, picks)
        if not trail:
            continue
        parent, key = trail[-1]
        if op == "set":
            parent[key] = value
        elif op == "delete":
            del parent[key]
        elif op == "duplicate" and isinstance(parent, list):
            parent.insert(key, copy.deepcopy(parent[key]))
        elif op == "swap" and len(trail) >= 2:
            (p1, k1), (p2, k2) = trail[0], trail[-1]
            if p1 is not p2:
                a, b = p1[k1], p2[k2]
                if a is not p2:
                    p1[k1], p2[k2] = copy.deepcopy(b), copy.deepcopy(a)
        elif op == "rename" and isinstance(parent, dict):
            parent[str(value)[:10]] = parent.pop(key)
    return doc


def _mutate_text(text: bytes, text_op, pos: int, blob: bytes) -> bytes:
    if text_op is None or not text:
        return text
    i = pos % len(text)
    if text_op == "truncate":
        return text[:i]
    if text_op == "flip":
        return text[:i] + bytes([text[i] ^ blob[0] or 1]) + text[i + 1 :]
    if text_op == "insert":
        return text[:i] + blob + text[i:]
    # a duplicate key at the top level
    return text.replace(b"{", b'{"format_version": 1, ', 1)


# ------------------------------------------------------------------------------- the scan loader


def _check_scan(folder: Path, deep: bool = True) -> None:
    """load_scan, then decoding (every frame when ``deep``, else the first and last three)."""
    try:
        scan = load_scan(folder)
    except ScanFormatError as exc:
        assert str(exc) and "\n" not in str(exc)
        return
    if deep:
        try:
            scan.verify(workers=1)
        except ScanFormatError:
            pass
    for f in scan.frames[:3] + scan.frames[-3:]:
        try:
            scan.read(f)
        except ScanFormatError:
            pass


@pytest.mark.parametrize("fmt", ["png"])
def test_fuzzed_manifests_give_only_scan_format_errors(pristine, tmp_path, fmt):
    ws = Workspace(tmp_path / "scan", pristine[fmt])
    doc = json.loads(pristine[fmt]["scan.json"])

    calls = []

    @fuzz_settings(1000)
    @given(manifest_mutations())
    def run(mutation):
        calls.append(1)
        ops, text_op, pos, blob = mutation
        ws.reset()
        text = json.dumps(_mutate_manifest(doc, ops), allow_nan=True).encode()
        ws.path("scan.json").write_bytes(_mutate_text(text, text_op, pos, blob))
        _check_scan(ws.folder, deep=False)  # the frames are intact: a few decoded suffice

    run()
    assert len(calls) >= examples(1000)  # the examples really ran


@st.composite
def file_mutations(draw):
    return (
        draw(st.integers(0, 10**6)),  # which frame
        draw(
            st.sampled_from(
                [
                    "flip",
                    "truncate",
                    "append",
                    "zero",
                    "random",
                    "ihdr",
                    "empty",
                    "swap_kind",
                    "delete",
                    "directory",
                    "idat",
                ]
            )
        ),
        draw(st.lists(st.integers(0, 10**7), min_size=1, max_size=4)),
        draw(st.binary(min_size=1, max_size=32)),
        draw(
            st.tuples(
                st.integers(0, 2**32 - 1),
                st.integers(0, 2**32 - 1),
                st.sampled_from([1, 2, 4, 8, 16, 3, 0, 255]),
                st.sampled_from([0, 2, 3, 4, 6, 1, 7]),
            )
        ),
    )


def _mutate_idat(data: bytes, positions, blob: bytes) -> bytes:
    """Flip bytes of the PNG's zlib stream (or cut it, or append to it) and rewrite every
    chunk with a right CRC: damage that only inflating the image data finds."""
    pos, chunks = 8, []
    while pos + 8 <= len(data):
        length, ctype = struct.unpack_from(">I4s", data, pos)
        chunks.append((ctype, data[pos + 8 : pos + 8 + length]))
        pos += 12 + length
    z = bytearray(b"".join(body for ctype, body in chunks if ctype == b"IDAT"))
    if not z:
        return data
    mode = positions[0] % 3
    if mode == 0:
        for p in positions:
            z[p % len(z)] ^= blob[0] or 0xFF
    elif mode == 1:
        z = z[: positions[-1] % len(z)]
    else:
        z += blob
    out, done = bytearray(data[:8]), False
    for ctype, body in chunks:
        if ctype == b"IDAT":
            if done:
                continue
            body, done = bytes(z), True
        out += struct.pack(">I", len(body)) + ctype + body
        out += struct.pack(">I", zlib.crc32(ctype + body) & 0xFFFFFFFF)
    return bytes(out)


def _mutate_file(data: bytes, how: str, positions, blob: bytes, ihdr) -> bytes | None:
    n = len(data)
    if how == "flip":
        b = bytearray(data)
        for p in positions:
            b[p % n] ^= blob[0] or 0xFF
        return bytes(b)
    if how == "truncate":
        return data[: positions[0] % n]
    if how == "append":
        return data + blob
    if how == "zero":
        i = positions[0] % n
        return data[:i] + b"\0" * min(len(blob) * 8, n - i) + data[i + len(blob) * 8 :]
    if how == "random":
        return blob * (1 + positions[0] % 64)
    if how == "ihdr" and data.startswith(b"\x89PNG"):
        body = b"IHDR" + struct.pack(">IIBBBBB", ihdr[0], ihdr[1], ihdr[2], ihdr[3], 0, 0, 0)
        return data[:12] + body + struct.pack(">I", zlib.crc32(body)) + data[33:]
    if how == "idat" and data.startswith(b"\x89PNG"):
        return _mutate_idat(data, positions, blob)
    if how == "empty":
        return b""
    if how == "swap_kind":
        return (
            b"II*\x00" + data[4:]
            if data.startswith(b"\x89PNG")
            else b"\x89PNG\r\n\x1a\n" + data[8:]
        )
    if how in ("delete", "directory"):
        return None  # handled by the caller
    return data  # "ihdr" of a file that is not a PNG


@pytest.mark.parametrize("fmt, n", [("png", 400), ("tiff", 200)])
def test_fuzzed_frame_files_give_only_scan_format_errors(pristine, tmp_path, fmt, n, capfd):
    files = pristine[fmt]
    ws = Workspace(tmp_path / "scan", files)
    names = sorted(k for k in files if k.startswith("frames/"))

    calls = []

    @fuzz_settings(n)
    @given(file_mutations())
    def run(mutation):
        calls.append(1)
        which, how, positions, blob, ihdr = mutation
        ws.reset()
        rel = names[which % len(names)]
        target = ws.path(rel)
        data = _mutate_file(files[rel], how, positions, blob, ihdr)
        if how == "delete":
            target.unlink()
        elif how == "directory":
            target.unlink()
            target.mkdir()
        else:
            target.write_bytes(data)
        _check_scan(ws.folder)

    run()
    assert len(calls) >= examples(n)  # the examples really ran
    err = capfd.readouterr().err  # libpng and tifffile print nothing of their own
    assert "libpng" not in err and "tifffile" not in err.lower(), err[:2000]


# ------------------------------------------------------------------------------- the photo loaders


def _photo_bytes(folder: Path) -> dict[str, bytes]:
    rng = np.random.default_rng(2)
    folder.mkdir(parents=True)
    lights = [(0.3, 0.1, 0.9), (-0.3, 0.2, 0.9), (0.05, -0.4, 0.9), (0.4, -0.3, 0.85)]
    names = []
    for k in range(len(lights)):
        write_png(
            folder / f"{k:03d}.png",
            rng.integers(0, 65535, (H, W, 3)).astype(np.uint16),
            fsync=False,
        )
        names.append(f"{k:03d}.png")
    write_png(folder / "mask.png", (rng.random((H, W)) > 0.3).astype(np.uint8) * 255, fsync=False)
    (folder / "filenames.txt").write_text("\n".join(names) + "\n")
    (folder / "light_directions.txt").write_text("\n".join(" ".join(map(str, L)) for L in lights))
    (folder / "light_intensities.txt").write_text("\n".join("1.0 0.9 1.1" for _ in lights))
    lp = folder / "lp"
    lp.mkdir()
    for k in range(3):
        write_png(lp / f"i{k}.png", rng.integers(0, 255, (H, W)).astype(np.uint8), fsync=False)
    (lp / "lights.lp").write_text(
        "3\n" + "\n".join(f"i{k}.png {L[0]} {L[1]} {L[2]}" for k, L in enumerate(lights[:3])) + "\n"
    )
    return {str(p.relative_to(folder)): p.read_bytes() for p in folder.rglob("*") if p.is_file()}


TEXT_EDITS = st.sampled_from(
    [
        "nan",
        "inf",
        "-inf",
        "1e400",
        "-0",
        "0",
        "0 0 0",
        "x",
        "",
        "\n",
        "1 2",
        "1 2 3 4",
        "#",
        "\x00",
        "\xff\xfe",
        "999999999999999999999",
        "../001.png",
        "/dev/null",
        "lp",
        "mask.png",
        "  ",
        "1,2,3",
        "-1",
    ]
)


@st.composite
def photo_mutations(draw):
    return (
        draw(st.integers(0, 10**6)),
        draw(st.sampled_from(["text", "text", "text", "bytes", "delete"])),
        draw(st.lists(st.tuples(st.integers(0, 10**6), TEXT_EDITS), min_size=1, max_size=3)),
        draw(file_mutations()),
        draw(
            st.one_of(
                st.none(),
                st.sampled_from(
                    ["1-3", "2-4", "1,3,4", "0-2", "3-1", "1-9", "a", "1-2", "4", ",", "1-3,2"]
                ),
            )
        ),
        draw(st.sampled_from(["", "lp", "lp/lights.lp"])),
        draw(st.sampled_from(["auto", "linear", "srgb"])),
    )


def test_fuzzed_photo_sets_give_only_named_errors(tmp_path):
    from acquisition.scan.photos import load_photo_set, photo_geometry, photo_inputs

    folder = tmp_path / "photos"
    files = _photo_bytes(folder)
    ws = Workspace(folder, files)
    names = sorted(files)

    calls = []

    @fuzz_settings(650)
    @given(photo_mutations())
    def run(mutation):
        calls.append(1)
        which, kind, edits, filemut, images, entry, response = mutation
        ws.reset()
        rel = names[which % len(names)]
        target = ws.path(rel)
        if kind == "delete":
            target.unlink()
        elif kind == "bytes" or not rel.endswith((".txt", ".lp")):
            _, how, positions, blob, ihdr = filemut
            data = _mutate_file(files[rel], how, positions, blob, ihdr)
            if data is None:
                target.unlink()
            else:
                target.write_bytes(data)
        else:
            lines = files[rel].decode().split("\n")
            for pos, edit in edits:
                i = pos % max(1, len(lines))
                words = lines[i].split() if lines else []
                if words and pos % 3:
                    words[pos % len(words)] = edit
                    lines[i] = " ".join(words)
                else:
                    lines.insert(i, edit)
            target.write_bytes("\n".join(lines).encode("utf-8", "surrogateescape"))
        where = folder / entry if entry else folder
        for fn in (
            lambda: photo_inputs(where),
            lambda: photo_geometry(where, images),
            lambda: load_photo_set(where, images=images, response=response),
        ):
            try:
                fn()
            except ReliefscanError as exc:
                assert str(exc) and "\n" not in str(exc).strip()

    run()
    assert len(calls) >= examples(650)  # the examples really ran
