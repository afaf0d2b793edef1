"""The reconstruction output layout: a contract that scripts and other tools read.

``OUT/``
    ``normals.png``  16-bit RGB, n ↦ (n + 1)/2 · 65535, frame of kernels/CONVENTIONS.md
                     (R = x = image right, G = y = image up, B = z = toward camera);
                     invalid pixels are 0.
    ``albedo.png``   16-bit gray, albedo · 65535 (clipped to [0, 1]).
    ``mask.png``     8-bit gray, 255 = valid.
    ``result.json``  fitted values, statistics, timings, software version,
                     resolved configuration.
    ``confidence.png``, ``rejected.png``  photographs only (``reliefscan photometric``):
                     the robust fit's kept share and rejected count per pixel.
    ``.reliefscan-output.json``  the marker of :mod:`acquisition.safety` (kind
                     "reconstruction"): ``--overwrite`` replaces only marked folders.

The simulator writes the truth of a simulated scan in the same layout under
``SCAN/truth/`` (plus ``height.tif``, ``object_mask.png`` and ``color.png``).
All files are written atomically (temporary name, then rename).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InputValueError, ReliefscanError
from ..scan.imageio import read_image, write_json_atomic, write_png, write_tiff_float32

NORMALS_FILE = "normals.png"
ALBEDO_FILE = "albedo.png"
MASK_FILE = "mask.png"
RESULT_FILE = "result.json"
SL_HEIGHT_FILE = "sl_height.tif"
SL_AGREEMENT_FILE = "sl_agreement.png"
SL_UNCERTAINTY_FILE = "sl_uncertainty.tif"
HEIGHT_FILE = "height.tif"
NORMALS_PHOTOMETRIC_FILE = "normals_photometric.png"
COLOR_FILE = "color.png"
MESH_FILE = "surface.ply"
CONFIDENCE_FILE = "confidence.png"
"""Photographs: 8-bit share of each pixel's usable observations the robust fit kept (255 = all;
0 = no usable observation, a fallback normal)."""
REJECTED_FILE = "rejected.png"
"""Photographs, robust fit: 16-bit count of each pixel's rejected observations."""


def encode_normals(normals: np.ndarray, valid: np.ndarray | None = None) -> np.ndarray:
    """(H, W, 3) unit normals → uint16 RGB image (n + 1)/2, 0 where invalid."""
    img = np.round((np.clip(normals, -1.0, 1.0) + 1.0) * 0.5 * 65535.0).astype(np.uint16)
    if valid is not None:
        img[~valid] = 0
    return img


def decode_normals(img: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """uint16 RGB normal image → ((H, W, 3) float32 unit normals, (H, W) valid)."""
    if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint16:
        raise InputValueError(f"a normal map must be 16-bit RGB, got {img.dtype} {img.shape}")
    valid = np.any(img != 0, axis=-1)
    n = img.astype(np.float32) / 65535.0 * 2.0 - 1.0
    norm = np.linalg.norm(n, axis=-1, keepdims=True)
    n = np.where(norm > 0, n / np.maximum(norm, 1e-12), 0.0).astype(np.float32)
    return n, valid


def encode_unit(values: np.ndarray) -> np.ndarray:
    """Values in [0, 1] → uint16 (clipped)."""
    return np.round(np.clip(np.nan_to_num(values), 0.0, 1.0) * 65535.0).astype(np.uint16)


@dataclass(frozen=True)
class Maps:
    """A reconstruction (or a truth) as read back from an output folder."""

    normals: np.ndarray  # (H, W, 3) float32
    albedo: np.ndarray  # (H, W) float32
    mask: np.ndarray  # (H, W) bool
    result: dict


def json_safe(obj):
    """A copy of ``obj`` with numpy scalars as Python numbers and NaN/inf as None (JSON has neither)."""
    if isinstance(obj, dict):
        return {str(k): json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    if isinstance(obj, (np.floating, float)):
        v = float(obj)
        return v if np.isfinite(v) else None
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    return obj


def flat_metadata(metadata: dict | None) -> dict:
    """Scan metadata as one-line strings (for PLY header comments); empty values dropped."""
    return {str(k): " ".join(str(v).split()) for k, v in (metadata or {}).items() if str(v).strip()}


def map_jobs(folder: Path, normals: np.ndarray, albedo: np.ndarray, mask: np.ndarray) -> list:
    """The writes of normals.png, albedo.png and mask.png into an existing folder, as three
    independent callables (to run in any order or on threads: zlib releases the GIL)."""
    folder = Path(folder)
    return [
        lambda: write_png(folder / NORMALS_FILE, encode_normals(normals, mask)),
        lambda: write_png(folder / ALBEDO_FILE, encode_unit(np.where(mask, albedo, 0.0))),
        lambda: write_png(folder / MASK_FILE, np.where(mask, 255, 0).astype(np.uint8)),
    ]


def write_maps(
    folder: Path, normals: np.ndarray, albedo: np.ndarray, mask: np.ndarray, result: dict
) -> None:
    """Write normals.png, albedo.png, mask.png and result.json into an existing folder."""
    for job in map_jobs(folder, normals, albedo, mask):
        job()
    write_json_atomic(Path(folder) / RESULT_FILE, json_safe(result))


def write_height(folder: Path, name: str, height_mm: np.ndarray, pixel_pitch_mm: float) -> None:
    """float32 TIFF in mm (NaN in holes), with the pitch for ImageJ's calibration."""
    write_tiff_float32(
        Path(folder) / name,
        height_mm.astype(np.float32),
        metadata={"unit": "mm", "pixel_pitch_mm": pixel_pitch_mm},
        pixel_pitch_mm=pixel_pitch_mm,
    )


def read_maps(folder: Path) -> Maps:
    """Read normals, albedo, mask and result.json from an output (or truth) folder."""
    folder = Path(folder)
    normals, nvalid = decode_normals(read_image(folder / NORMALS_FILE))
    albedo = read_image(folder / ALBEDO_FILE).astype(np.float32) / 65535.0
    mask = read_image(folder / MASK_FILE) > 0
    result = json.loads((folder / RESULT_FILE).read_text())
    return Maps(normals, albedo, mask & nvalid, result)


def read_height(folder: str | Path) -> tuple[np.ndarray, float, dict]:
    """A reconstruction folder's (or a simulated scan's ``truth/``) height map, pixel pitch and
    result.json: ``(height (H, W) float32 mm, pitch mm, result)``.

    The pitch is ``result["scan"]["pixel_pitch_mm"]`` (a reconstruction) or
    ``result["simulation"]["optics"]["pixel_pitch_mm"]`` (a truth folder).  A missing height
    map, an unreadable result.json, no pitch or a height map that is not 2-D is a
    ReliefscanError naming the file.
    """
    import tifffile

    folder = Path(folder)
    hp = folder / HEIGHT_FILE
    if not hp.is_file():
        raise ReliefscanError(
            f"{folder}: no {HEIGHT_FILE} (reconstruct a scan with structured-light frames first)"
        )
    rp = folder / RESULT_FILE
    try:
        result = json.loads(rp.read_text())
    except (OSError, ValueError) as e:
        raise ReliefscanError(f"{rp}: cannot read ({e})") from None
    pitch = None
    for keys in (("scan", "pixel_pitch_mm"), ("simulation", "optics", "pixel_pitch_mm")):
        d = result
        try:
            for k in keys:
                d = d[k]
            pitch = float(d)
            break
        except (KeyError, TypeError, ValueError):
            continue
    if pitch is None:
        raise ReliefscanError(f"{rp}: no pixel pitch (scan.pixel_pitch_mm) in {RESULT_FILE}")
    height = tifffile.imread(hp).astype(np.float32)
    if height.ndim != 2:
        raise ReliefscanError(f"{hp}: expected a 2-D float height map, got shape {height.shape}")
    return height, pitch, result
