"""Photographs with known light directions: the DiLiGenT layout and RTI ``.lp`` files.

DiLiGenT (Shi et al., CVPR 2016) folder::

    filenames.txt          one image file name per line, in light order
    light_directions.txt   K lines ``x y z`` (unit, surface toward light; x right, y up, z to camera)
    light_intensities.txt  K lines ``r g b``: each image's channels are divided by them (optional)
    mask.png               foreground where any channel > 0 (optional: all pixels)

RTI light-position file (``*.lp``, as written by RTIBuilder and similar)::

    K
    image_001.jpg  x y z
    ...

with paths relative to the ``.lp`` file.  Directions are normalized; the
frame must be the one of DESIGN.md (x = image right, y = image up, z toward
the camera), which is the convention of both formats.

Images may be 8- or 16-bit, gray or colour; colour is reduced to gray as the
mean of the (intensity-corrected) channels.  Intensities are scaled to
[0, 1] by the bit depth of the file.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import ReliefscanError
from .imageio import read_image


SATURATION = 0.998
"""A raw channel at or above this fraction of full scale is clipped: the pixel's observation is NaN."""


@dataclass(frozen=True)
class PhotoSet:
    """Images under known lights.  ``images`` (K, H, W) float32, ``lights`` (K, 3)."""

    images: np.ndarray
    lights: np.ndarray
    mask: np.ndarray  # (H, W) bool
    files: tuple[str, ...]
    source: Path
    layout: str  # "diligent" | "lp"


class PhotoSetError(ReliefscanError):
    """A photo folder or light file is malformed (the message names the file and line)."""


def _read_rows(path: Path, ncols: int, what: str) -> np.ndarray:
    rows = []
    for i, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        parts = line.split()
        if len(parts) != ncols:
            raise PhotoSetError(f"{path}:{i}: expected {ncols} numbers ({what}), found {len(parts)}")
        try:
            rows.append([float(p) for p in parts])
        except ValueError:
            raise PhotoSetError(f"{path}:{i}: not a number in {line.strip()!r}") from None
    return np.asarray(rows, dtype=np.float64).reshape(-1, ncols)


def _unit_lights(lights: np.ndarray, where: str) -> np.ndarray:
    norm = np.linalg.norm(lights, axis=1)
    bad = np.flatnonzero(~np.isfinite(norm) | (norm < 1e-6))
    if bad.size:
        raise PhotoSetError(f"{where}: light {bad[0] + 1} has no direction")
    if np.any(lights[:, 2] <= 0):
        k = int(np.flatnonzero(lights[:, 2] <= 0)[0]) + 1
        raise PhotoSetError(f"{where}: light {k} has z <= 0 (expected lights above the object, "
                            "z toward the camera)")
    return lights / norm[:, None]


def _to_gray(img: np.ndarray, scale: np.ndarray | None, path: Path,
             saturation: float | None) -> np.ndarray:
    if img.dtype == np.uint8:
        full = 255.0
    elif img.dtype == np.uint16:
        full = 65535.0
    else:
        raise PhotoSetError(f"{path}: {img.dtype} image; expected 8- or 16-bit")
    v = img.astype(np.float32) / full
    if v.ndim == 3:
        v = v[..., :3]
    sat = np.inf if saturation is None else saturation
    saturated = (v >= sat) if v.ndim == 2 else np.any(v >= sat, axis=2)
    if v.ndim == 3:
        if scale is not None:
            v = v / scale.astype(np.float32)[: v.shape[2]]
        v = v.mean(axis=2)
    elif scale is not None:
        v = v / float(np.mean(scale))
    v[saturated] = np.nan  # clipped at the sensor: dropped by every later stage
    return v


def _load_images(files: list[Path], scales: np.ndarray | None, saturation: float | None) -> np.ndarray:
    first = None
    out = None
    for k, f in enumerate(files):
        if not f.is_file():
            raise PhotoSetError(f"{f}: image listed but not found")
        g = _to_gray(read_image(f), None if scales is None else scales[k], f, saturation)
        if out is None:
            first = f
            out = np.empty((len(files), *g.shape), np.float32)
        elif g.shape != out.shape[1:]:
            raise PhotoSetError(f"{f}: size {g.shape[1]}x{g.shape[0]}, expected "
                                f"{out.shape[2]}x{out.shape[1]} like {first.name}")
        out[k] = g
    return out


def _load_mask(path: Path, shape) -> np.ndarray:
    if not path.is_file():
        return np.ones(shape, bool)
    m = read_image(path)
    m = m.max(axis=2) if m.ndim == 3 else m
    if m.shape != tuple(shape):
        raise PhotoSetError(f"{path}: size {m.shape[1]}x{m.shape[0]}, expected {shape[1]}x{shape[0]}")
    return m > 0


def _listed_names(path: Path) -> list[str]:
    """Image names a DiLiGenT folder or a .lp file lists (best effort: [] if unreadable)."""
    try:
        if path.is_dir() and (path / "filenames.txt").is_file():
            return [n.strip() for n in (path / "filenames.txt").read_text().splitlines() if n.strip()]
        if path.is_file():
            lines = [ln for ln in path.read_text().splitlines() if ln.strip()][1:]
            return [" ".join(ln.split()[:-3]) for ln in lines if len(ln.split()) >= 4]
    except (OSError, ValueError):
        pass
    return []


def photo_inputs(path: str | Path) -> list:
    """What :func:`load_photo_set` reads, for :mod:`acquisition.safety`: the photo folder
    (whole), or a ``.lp`` file, the photographs it lists and the mask beside it."""
    from .safety import Input
    path = Path(path)
    if path.is_dir():
        out = [Input(path, "photo folder", whole=True)]
        lps = sorted(path.glob("*.lp"))
        listing = path if (path / "light_directions.txt").is_file() or len(lps) != 1 else lps[0]
        base = path if listing is path else lps[0].parent
        out += [Input(base / n, "photograph") for n in _listed_names(listing)]
        return out
    out = [Input(path, "light file")]
    out += [Input(path.parent / n, "photograph") for n in _listed_names(path)]
    if (path.parent / "mask.png").exists():
        out.append(Input(path.parent / "mask.png", "mask"))
    return out


def load_photo_set(path: str | Path, saturation: float | None = SATURATION) -> PhotoSet:
    """Load a DiLiGenT folder, a folder holding one ``.lp`` file, or a ``.lp`` file.

    ``saturation``: a raw channel at or above this fraction of full scale makes
    the observation NaN (None keeps clipped values).
    """
    path = Path(path)
    if not path.exists():
        raise PhotoSetError(f"{path}: no such file or folder")
    if path.is_dir() and (path / "light_directions.txt").is_file():
        names_file = path / "filenames.txt"
        lights = _read_rows(path / "light_directions.txt", 3, "light direction x y z")
        if names_file.is_file():
            names = [n.strip() for n in names_file.read_text().splitlines() if n.strip()]
        else:
            names = sorted(p.name for p in path.iterdir()
                           if p.suffix.lower() in (".png", ".tif", ".tiff") and p.name != "mask.png"
                           and not p.name.startswith("Normal"))
        if len(names) != len(lights):
            raise PhotoSetError(f"{path}: {len(names)} images but {len(lights)} light directions")
        scales = None
        if (path / "light_intensities.txt").is_file():
            scales = _read_rows(path / "light_intensities.txt", 3, "light intensity r g b")
            if len(scales) != len(lights):
                raise PhotoSetError(f"{path / 'light_intensities.txt'}: {len(scales)} lines, "
                                    f"expected {len(lights)}")
        lights = _unit_lights(lights, str(path / "light_directions.txt"))
        images = _load_images([path / n for n in names], scales, saturation)
        return PhotoSet(images, lights, _load_mask(path / "mask.png", images.shape[1:]),
                        tuple(names), path, "diligent")
    lp = path
    if path.is_dir():
        found = sorted(path.glob("*.lp"))
        if len(found) != 1:
            raise PhotoSetError(f"{path}: expected light_directions.txt (DiLiGenT) or one .lp file, "
                                f"found {len(found)} .lp files")
        lp = found[0]
    lines = [ln for ln in lp.read_text().splitlines() if ln.strip()]
    try:
        count = int(lines[0].split()[0])
    except (IndexError, ValueError):
        raise PhotoSetError(f"{lp}:1: expected the number of images") from None
    if len(lines) - 1 != count:
        raise PhotoSetError(f"{lp}: header says {count} images, found {len(lines) - 1} lines")
    files, rows = [], []
    for i, ln in enumerate(lines[1:], 2):
        parts = ln.split()
        if len(parts) < 4:
            raise PhotoSetError(f"{lp}:{i}: expected 'filename x y z'")
        try:
            rows.append([float(v) for v in parts[-3:]])
        except ValueError:
            raise PhotoSetError(f"{lp}:{i}: not a number in {ln.strip()!r}") from None
        files.append(" ".join(parts[:-3]))
    lights = _unit_lights(np.asarray(rows), str(lp))
    images = _load_images([(lp.parent / f) for f in files], None, saturation)
    return PhotoSet(images, lights, _load_mask(lp.parent / "mask.png", images.shape[1:]),
                    tuple(files), lp.parent, "lp")
