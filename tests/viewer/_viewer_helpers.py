"""Shared helpers of the viewer tests: a tiny reconstruction folder, the maps it holds, and
the decoding of the viewer's packed arrays."""

import base64
import json
import re
import zlib
from pathlib import Path

import numpy as np

from acquisition.export.outputs import encode_normals, encode_unit, write_height
from acquisition.scan.imageio import write_json_atomic, write_png


def _maps(out):
    from acquisition.export.render import _load

    height, pitch, color, result = _load(out)
    return height, pitch, color, result


def _normals(out, height, pitch):
    """The normals reliefscan render and the page shade with (normals.png, else the height's)."""
    from acquisition.export.render import output_normals

    return output_normals(out, height, pitch)


def _unpack(text, dtype):
    raw = zlib.decompress(base64.b64decode(text))
    size = np.dtype(dtype).itemsize
    b = np.frombuffer(raw, np.uint8).reshape(size, -1).T.copy()  # undo the byte shuffle
    return b.view(np.dtype(dtype).newbyteorder("<")).reshape(-1)


def _tiny_out(folder: Path, shape=(24, 36), pitch=0.1, holes=True) -> Path:
    """A reconstruction folder written by hand (no simulation): a tilted plane and a bump."""
    from acquisition import safety
    from kernels.relight import normals_from_height

    folder.mkdir(parents=True)
    r, c = np.mgrid[0 : shape[0], 0 : shape[1]]
    h = (0.01 * c + 0.3 * np.exp(-((r - 12) ** 2 + (c - 18) ** 2) / 20.0)).astype(np.float32)
    if holes:
        h[3, 4] = np.nan
    n = normals_from_height(h, pitch)
    valid = np.isfinite(h)
    write_png(folder / "normals.png", encode_normals(n, valid))
    write_png(folder / "albedo.png", encode_unit(np.where(valid, 0.6, 0.0)))
    write_png(folder / "mask.png", np.where(valid, 255, 0).astype(np.uint8))
    write_height(folder, "height.tif", h, pitch)
    write_json_atomic(
        folder / "result.json",
        {
            "kind": "reconstruction",
            "software": {"name": "reliefscan"},
            "scan": {"pixel_pitch_mm": pitch, "metadata": {}},
        },
    )
    safety.write_marker(folder, "reconstruction")
    return folder


def _read_tile(out: Path, key: str) -> dict:
    text = (out / "viewer" / "data" / f"{key}.js").read_text()
    m = re.fullmatch(r'RSV_TILE\("([^"]+)",(.*)\);\s*', text, re.S)
    assert m and m.group(1) == key
    return json.loads(m.group(2))
