"""Shared helpers of the hostile-input tests (issue 14): running the CLI in process, the
sha256 snapshot of a folder, the photo folders, a reconstruction folder of the sphere, and the
helpers that break a copy of a scan."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from pathlib import Path

import numpy as np

from acquisition.scan.imageio import write_png
from scripts.cli import main
from tests.photo_sets import LIGHTS, sphere_normals, write_photo_set


def digest(root: Path) -> dict:
    """sha256 of every file under ``root`` (or of ``root`` itself), symlinks as their target
    text: the snapshot a case compares before and after."""
    root = Path(root)
    if root.is_file():
        return {".": hashlib.sha256(root.read_bytes()).hexdigest()}
    out = {}
    for dirpath, dirnames, filenames in os.walk(root):
        for name in dirnames + filenames:
            p = Path(dirpath) / name
            rel = str(p.relative_to(root))
            if p.is_symlink():
                out[rel] = "link:" + os.readlink(p)
            elif p.is_file():
                out[rel] = hashlib.sha256(p.read_bytes()).hexdigest()
            elif name in dirnames:
                out[rel] = "dir"
    return out


def run(capsys, *argv) -> tuple[int, str]:
    """``reliefscan ARGV`` in process: (exit status, stderr)."""
    code = main([str(a) for a in argv])
    return code, capsys.readouterr().err


def refused(capsys, names: str | Path | list, *argv, code: int = 2) -> str:
    """Run, and assert the exit status and that the one-line message names every path given."""
    rc, err = run(capsys, *argv)
    assert rc == code, err
    assert err.startswith("reliefscan: error:"), err
    assert err.count("\n") == 1, err
    for name in names if isinstance(names, list) else [names]:
        assert str(name) in err, (name, err)
    return err


def make_photos(folder: Path, lp: bool = False, bits: int = 16, ext: str = ".png") -> Path:
    """A DiLiGenT-layout folder (or one with a .lp file) of a Lambertian sphere."""
    write_photo_set(folder, LIGHTS, lp=lp, bits=bits, ext=ext)
    return folder


SIM_RIG = "sim:flat,pitch=1.0,no_color,periods=1,azimuths=4,dark=1"


def write_sphere_maps(folder: Path, **result) -> Path:
    """The maps of the 32 x 32 sphere (:func:`~tests.photo_sets.sphere_normals`, albedo 0.5)
    into the existing ``folder``, with a ``result.json`` of kind ``reconstruction`` holding
    ``result``'s entries too."""
    from acquisition.export.outputs import write_maps

    n, inside = sphere_normals()
    write_maps(
        folder,
        n.astype(np.float32),
        np.full(inside.shape, 0.5, np.float32),
        inside,
        {"kind": "reconstruction", "software": {"name": "reliefscan"}, **result},
    )
    return folder


def manifest(scan: Path) -> dict:
    return json.loads((scan / "scan.json").read_text())


def frames_of(scan: Path, role: str, azimuth=None, period=None) -> list[Path]:
    return [
        scan / f["file"]
        for f in manifest(scan)["frames"]
        if f["role"] == role
        and (azimuth is None or abs(f.get("azimuth_deg", -1) - azimuth) < 1e-6)
        and (period is None or abs(f.get("period_mm", -1) - period) < 1e-9)
    ]


def periods_of(scan: Path, role: str = "fringe") -> list[float]:
    return sorted(
        {f["period_mm"] for f in manifest(scan)["frames"] if f["role"] == role}, reverse=True
    )


def overwrite_frames(paths, value=None, like: Path | None = None):
    """Replace frame files by a constant 16-bit image or by a copy of another frame."""
    import cv2

    for p in paths:
        if like is not None:
            shutil.copyfile(like, p)
        else:
            img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
            write_png(p, np.full_like(img, value))


def png_with_header(path: Path, width: int, height: int, bit_depth=16, color_type=0):
    """A valid tiny PNG whose IHDR claims ``width`` x ``height`` (a few hundred bytes)."""
    import struct
    import zlib

    ihdr = struct.pack(">IIBBBBB", width, height, bit_depth, color_type, 0, 0, 0)
    idat = zlib.compress(b"\0" * 64)

    def chunk(t, d):
        return struct.pack(">I", len(d)) + t + d + struct.pack(">I", zlib.crc32(t + d))

    path.write_bytes(
        b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", idat) + chunk(b"IEND", b"")
    )
