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
frame must be the one of kernels/CONVENTIONS.md (x = image right, y = image up, z toward
the camera), which is the convention of both formats.

Images may be 8- or 16-bit, gray or colour; colour is reduced to gray as the
mean of the (intensity-corrected) channels.  Intensities are scaled to
[0, 1] by the bit depth of the file.
"""

from __future__ import annotations

import re
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import ReliefscanError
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
    numbers: tuple[int, ...] = ()  # 1-based numbers of the images used, in the listing
    response: str = "linear"  # the response applied: "linear", "srgb" or "mixed"


class PhotoSetError(ReliefscanError):
    """A photo folder or light file is malformed (the message names the file and line)."""


RESPONSES = ("auto", "linear", "srgb")
"""Photograph responses: "linear" (values proportional to the light: raw or 16-bit scientific
images, DiLiGenT), "srgb" (the sRGB transfer curve of camera JPEGs, undone before the
solve), "auto" (sRGB for JPEG files, linear for PNG and TIFF)."""


def _read_text(path: Path) -> str:
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise PhotoSetError(f"{path}: file not found") from None
    except IsADirectoryError:
        raise PhotoSetError(f"{path}: is a folder, expected a text file") from None
    except OSError as exc:
        raise PhotoSetError(f"{path}: cannot be read ({exc.strerror or exc})") from None
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise PhotoSetError(
            f"{path}: not UTF-8 text (invalid byte at offset {exc.start})"
        ) from None


def _read_rows(path: Path, ncols: int, what: str) -> np.ndarray:
    rows = []
    for i, line in enumerate(_read_text(path).splitlines(), 1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        parts = line.split()
        if len(parts) != ncols:
            raise PhotoSetError(
                f"{path}:{i}: expected {ncols} numbers ({what}), found {len(parts)}"
            )
        try:
            row = [float(p) for p in parts]
        except ValueError:
            raise PhotoSetError(f"{path}:{i}: not a number in {line.strip()!r}") from None
        if not all(np.isfinite(row)):
            raise PhotoSetError(f"{path}:{i}: {line.strip()!r}: every value must be finite")
        rows.append(row)
    return np.asarray(rows, dtype=np.float64).reshape(-1, ncols)


def parse_image_selection(
    text: str | None, count: int, where: str = "--images"
) -> list[int] | None:
    """``"21-96"``, ``"1,3,5-9"`` (1-based, inclusive, as DiLiGenT numbers its images) → sorted
    0-based indices into ``count`` images; None/"" → None (all)."""
    if text is None or not str(text).strip():
        return None
    chosen: set[int] = set()
    for item in str(text).split(","):
        item = item.strip()
        m = re.fullmatch(r"(\d+)(?:\s*-\s*(\d+))?", item)
        if not m:
            raise PhotoSetError(
                f"{where} {text!r}: {item!r} is not an image number or a range FIRST-LAST (1-based)"
            )
        a = int(m.group(1))
        b = int(m.group(2)) if m.group(2) is not None else a
        if a < 1 or b < a:
            raise PhotoSetError(f"{where} {text!r}: {item!r}: expected 1 <= FIRST <= LAST")
        if b > count:
            raise PhotoSetError(
                f"{where} {text!r}: {item!r}: the photo set has {count} images (numbered from 1)"
            )
        chosen.update(range(a - 1, b))
    if len(chosen) < 3:
        raise PhotoSetError(
            f"{where} {text!r}: {len(chosen)} image(s); photometric stereo needs at least 3"
        )
    return sorted(chosen)


def _unit_lights(lights: np.ndarray, where: str) -> np.ndarray:
    if len(lights) == 0:
        raise PhotoSetError(f"{where}: no light directions")
    norm = np.linalg.norm(lights, axis=1)
    bad = np.flatnonzero(~np.isfinite(norm) | (norm < 1e-6))
    if bad.size:
        raise PhotoSetError(f"{where}: light {bad[0] + 1} has no direction")
    if np.any(lights[:, 2] <= 0):
        k = int(np.flatnonzero(lights[:, 2] <= 0)[0]) + 1
        raise PhotoSetError(
            f"{where}: light {k} has z <= 0 (expected lights above the object, z toward the camera)"
        )
    return lights / norm[:, None]


def srgb_to_linear(v: np.ndarray) -> np.ndarray:
    """The sRGB transfer curve undone (IEC 61966-2-1), values in [0, 1]."""
    v = np.asarray(v, np.float32)
    return np.where(
        v <= 0.04045,
        v / np.float32(12.92),
        ((v + np.float32(0.055)) / np.float32(1.055)) ** np.float32(2.4),
    ).astype(np.float32)


def _to_gray(
    img: np.ndarray,
    scale: np.ndarray | None,
    path: Path,
    saturation: float | None,
    srgb: bool = False,
) -> np.ndarray:
    if img.dtype == np.uint8:
        full = 255.0
    elif img.dtype == np.uint16:
        full = 65535.0
    else:
        raise PhotoSetError(f"{path}: {img.dtype} image; expected 8- or 16-bit")
    if img.ndim == 3 and img.shape[2] == 2:  # gray + alpha
        img = img[..., 0]
    elif img.ndim == 3 and img.shape[2] not in (3, 4):
        raise PhotoSetError(f"{path}: {img.shape[2]} channels; expected gray or RGB(A)")
    elif img.ndim not in (2, 3):
        raise PhotoSetError(f"{path}: decoded to shape {img.shape}; expected one image")
    if not srgb and img.ndim == 3:  # linear RGB: one weighted sum (the mean of c / scale_c)
        import cv2  # its transform is ~8x numpy's (H, W, 3) @ (3,) and releases the GIL

        rgb = img[..., :3]
        w = np.ones(3, np.float64) if scale is None else 1.0 / scale.astype(np.float64)[:3]
        v = cv2.transform(
            np.ascontiguousarray(rgb, np.float32),
            (w / (3.0 * full)).astype(np.float32).reshape(1, 3),
        )
        if saturation is not None:
            # The smallest raw value x with x / full >= saturation (in float32, as the
            # other branch compares), so that integer comparisons find the same pixels.
            x = np.arange(max(int(saturation * full) - 2, 0), int(full) + 1)
            hit = x[x.astype(np.float32) / np.float32(full) >= saturation]
            if hit.size:
                t = img.dtype.type(hit[0])
                v[(rgb[..., 0] >= t) | (rgb[..., 1] >= t) | (rgb[..., 2] >= t)] = np.nan
        return v
    v = img.astype(np.float32) / full
    if v.ndim == 3:
        v = v[..., :3]
    sat = np.inf if saturation is None else saturation
    saturated = (v >= sat) if v.ndim == 2 else np.any(v >= sat, axis=2)
    if srgb:
        v = srgb_to_linear(v)
    if v.ndim == 3:
        if scale is not None:
            v = v / scale.astype(np.float32)[: v.shape[2]]
        v = v.mean(axis=2)
    elif scale is not None:
        v = v / float(np.mean(scale))
    v[saturated] = np.nan  # clipped at the sensor: dropped by every later stage
    return v


def _is_jpeg(path: Path) -> bool:
    from .imageio import image_kind

    try:
        with open(path, "rb") as f:
            return image_kind(f.read(8)) == "jpeg"
    except OSError:
        return False


def _load_images(
    files: list[Path],
    scales: np.ndarray | None,
    saturation: float | None,
    response: str = "auto",
    used: list | None = None,
) -> np.ndarray:
    """Decode and convert the images on two threads (the PNG/JPEG decoder and numpy release
    the GIL); the first error in file order propagates."""
    if not files:
        raise PhotoSetError("no images to load")
    for f in files:
        if not f.is_file():
            raise PhotoSetError(f"{f}: image listed but not found")

    def one(k):
        f = files[k]
        img = read_image(f, allow_jpeg=True)
        srgb = response == "srgb" or (response == "auto" and _is_jpeg(f))
        return srgb, _to_gray(img, None if scales is None else scales[k], f, saturation, srgb)

    first, g = one(0)
    out = np.empty((len(files), *g.shape), np.float32)
    out[0] = g
    kinds = [first]
    with ThreadPoolExecutor(max_workers=2) as pool:
        for k, (srgb, g) in enumerate(pool.map(one, range(1, len(files))), start=1):
            if g.shape != out.shape[1:]:
                raise PhotoSetError(
                    f"{files[k]}: size {g.shape[1]}x{g.shape[0]}, expected "
                    f"{out.shape[2]}x{out.shape[1]} like {files[0].name}"
                )
            out[k] = g
            kinds.append(srgb)
    if used is not None:
        used.extend("srgb" if s else "linear" for s in kinds)
    return out


def _load_mask(path: Path, shape) -> np.ndarray:
    if not path.is_file():
        return np.ones(shape, bool)
    m = read_image(path)
    m = m.max(axis=2) if m.ndim == 3 else m
    if m.shape != tuple(shape):
        raise PhotoSetError(
            f"{path}: size {m.shape[1]}x{m.shape[0]}, expected {shape[1]}x{shape[0]}"
        )
    return m > 0


@dataclass(frozen=True)
class _Listing:
    """What a photo folder or .lp file says, before any image is decoded."""

    files: tuple[Path, ...]
    names: tuple[str, ...]
    lights: np.ndarray  # (K, 3) as written
    scales: np.ndarray | None  # (K, 3)
    mask: Path
    source: Path
    layout: str
    lights_file: Path


def _listing(path: Path) -> _Listing:
    if not path.exists():
        raise PhotoSetError(f"{path}: no such file or folder")
    if path.is_dir() and (path / "light_directions.txt").is_file():
        names_file = path / "filenames.txt"
        lights = _read_rows(path / "light_directions.txt", 3, "light direction x y z")
        if names_file.is_file():
            names = [n.strip() for n in _read_text(names_file).splitlines() if n.strip()]
        else:
            names = sorted(
                p.name
                for p in path.iterdir()
                if p.suffix.lower() in (".png", ".tif", ".tiff", ".jpg", ".jpeg")
                and p.name != "mask.png"
                and not p.name.startswith("Normal")
            )
        if len(names) != len(lights):
            raise PhotoSetError(f"{path}: {len(names)} images but {len(lights)} light directions")
        scales = None
        if (path / "light_intensities.txt").is_file():
            scales = _read_rows(path / "light_intensities.txt", 3, "light intensity r g b")
            if len(scales) != len(lights):
                raise PhotoSetError(
                    f"{path / 'light_intensities.txt'}: {len(scales)} lines, expected {len(lights)}"
                )
            if np.any(scales <= 0):
                k = int(np.flatnonzero(np.any(scales <= 0, axis=1))[0]) + 1
                raise PhotoSetError(
                    f"{path / 'light_intensities.txt'}:{k}: intensities must be "
                    "> 0 (each image's channels are divided by them)"
                )
        return _Listing(
            tuple(path / n for n in names),
            tuple(names),
            lights,
            scales,
            path / "mask.png",
            path,
            "diligent",
            path / "light_directions.txt",
        )
    lp = path
    if path.is_dir():
        found = sorted(path.glob("*.lp"))
        if len(found) != 1:
            raise PhotoSetError(
                f"{path}: expected light_directions.txt (DiLiGenT) or one .lp file, "
                f"found {len(found)} .lp files"
            )
        lp = found[0]
    numbered = [(i, ln) for i, ln in enumerate(_read_text(lp).splitlines(), 1) if ln.strip()]
    try:
        count = int(numbered[0][1].split()[0])
    except (IndexError, ValueError):
        raise PhotoSetError(f"{lp}:1: expected the number of images") from None
    if len(numbered) - 1 != count:
        raise PhotoSetError(f"{lp}: header says {count} images, found {len(numbered) - 1} lines")
    files, rows = [], []
    for i, ln in numbered[1:]:
        parts = ln.split()
        if len(parts) < 4:
            raise PhotoSetError(f"{lp}:{i}: expected 'filename x y z'")
        try:
            row = [float(v) for v in parts[-3:]]
        except ValueError:
            raise PhotoSetError(f"{lp}:{i}: not a number in {ln.strip()!r}") from None
        if not all(np.isfinite(row)):
            raise PhotoSetError(f"{lp}:{i}: {ln.strip()!r}: every value must be finite")
        rows.append(row)
        files.append(" ".join(parts[:-3]))
    return _Listing(
        tuple(lp.parent / f for f in files),
        tuple(files),
        np.asarray(rows, np.float64).reshape(-1, 3),
        None,
        lp.parent / "mask.png",
        lp.parent,
        "lp",
        lp,
    )


def photo_inputs(path: str | Path) -> list:
    """What :func:`load_photo_set` reads, for :mod:`acquisition.safety`: the photo folder
    (whole), or a ``.lp`` file, the photographs it lists and the mask beside it."""
    from ..safety import Input

    path = Path(path)
    out = (
        [Input(path, "photo folder", whole=True)] if path.is_dir() else [Input(path, "light file")]
    )
    try:
        listing = _listing(path)
    except ReliefscanError:
        return out  # the loader reports what is wrong, before anything is written
    out += [Input(f, "photograph") for f in listing.files]
    if listing.mask.exists():
        out.append(Input(listing.mask, "mask"))
    return out


def photo_geometry(path: str | Path, images: str | None = None) -> tuple[int, int, int] | None:
    """(images, height, width) a photo set will load, from its listing and the first image's
    header (nothing decoded), or None if that cannot be told without loading."""
    from ..errors import ImageFileError
    from .imageio import image_size
    from .png_check import size_problem

    try:
        listing = _listing(Path(path))
    except ReliefscanError:
        return None  # the loader names what is wrong with the listing
    sel = parse_image_selection(images, len(listing.files))  # a bad --images: refused now
    files = [listing.files[k] for k in (range(len(listing.files)) if sel is None else sel)]
    size = None
    for f in files:  # every header (a few bytes each), before anything is decoded
        try:
            w, h = image_size(f)
        except ReliefscanError:
            continue  # the loader names what is wrong with it
        problem = size_problem(w, h)
        if problem:  # refused from the header, naming the file, before anything is allocated
            raise ImageFileError(f, problem)
        size = size or (w, h)
    if size is None:
        return None
    return len(files), size[1], size[0]


def photo_lights(path: str | Path, images: str | None = None) -> np.ndarray | None:
    """The unit light directions (K, 3) :func:`load_photo_set` will return, from the listing
    alone (nothing decoded), or None where the listing is malformed (the loader says why)."""
    try:
        listing = _listing(Path(path))
        sel = parse_image_selection(images, len(listing.files))
        keep = list(range(len(listing.files))) if sel is None else sel
        return _unit_lights(listing.lights[keep], str(listing.lights_file))
    except Exception:  # noqa: BLE001 - a look-ahead only: load_photo_set reports the fault
        return None


def load_photo_set(
    path: str | Path,
    saturation: float | None = SATURATION,
    *,
    images: str | None = None,
    response: str = "auto",
) -> PhotoSet:
    """Load a DiLiGenT folder, a folder holding one ``.lp`` file, or a ``.lp`` file.

    Parameters
    ----------
    saturation : float or None
        A raw channel at or above this fraction of full scale makes the observation NaN
        (None keeps clipped values).
    images : str, optional
        The images to use, 1-based as DiLiGenT numbers them: ``"21-96"``, ``"1,3,5-9"``
        (:func:`parse_image_selection`); default all.
    response : {"auto", "linear", "srgb"}
        How pixel values relate to light (:data:`RESPONSES`); "auto": sRGB for JPEG
        photographs (8-bit camera output), linear for PNG and TIFF.

    Raises
    ------
    PhotoSetError, ImageFileError
        Naming the file (and line) at fault.
    """
    if response not in RESPONSES:
        raise PhotoSetError(f"response {response!r}: expected one of {', '.join(RESPONSES)}")
    listing = _listing(Path(path))
    sel = parse_image_selection(images, len(listing.files))
    keep = list(range(len(listing.files))) if sel is None else sel
    lights = _unit_lights(listing.lights[keep], str(listing.lights_file))
    scales = listing.scales[keep] if listing.scales is not None else None
    used: list = []
    stack = _load_images([listing.files[k] for k in keep], scales, saturation, response, used)
    return PhotoSet(
        stack,
        lights,
        _load_mask(listing.mask, stack.shape[1:]),
        tuple(listing.names[k] for k in keep),
        listing.source,
        listing.layout,
        tuple(k + 1 for k in keep),
        used[0] if len(set(used)) == 1 else "mixed",
    )
