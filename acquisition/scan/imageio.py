"""Lossless image files: fast header reads, full reads and atomic writes.

Frames are 16-bit (or 8-bit) grayscale PNG or TIFF; result maps are float32
TIFF that ImageJ / Fiji open with their physical pixel size.  Every writer here
is atomic: the data go to a hidden temporary file in the destination folder,
which is flushed to disk and then renamed over the final name with
:func:`os.replace`, so a crash or a full disk never leaves a half-written file
under the final name.

Color images are ``(H, W, 3)`` (or ``(H, W, 4)``) in RGB(A) order everywhere in
this module; the BGR order OpenCV uses stays inside it.
"""

from __future__ import annotations

import contextlib
import io
import json
import logging
import os
import secrets
import struct
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from ..errors import ImageFileError
from .png_check import _PNG_COLOR, _PNG_DEPTHS, PNG_SIGNATURE, check_png_chunks, size_problem
from .tiff_map import map_tiff

# tifffile logs what it finds wrong in a damaged file (and then raises, which is reported as
# one ImageFileError); without a handler, Python would print those records on stderr
logging.getLogger("tifffile").addHandler(logging.NullHandler())

__all__ = [
    "ImageHeader",
    "image_kind",
    "read_header",
    "read_image",
    "map_tiff",
    "write_png",
    "write_tiff",
    "write_tiff_float32",
    "atomic_write",
    "write_bytes_atomic",
    "write_json_atomic",
]

TIFF_SIGNATURES = (b"II*\x00", b"MM\x00*", b"II+\x00", b"MM\x00+")  # classic and BigTIFF
JPEG_SIGNATURE = b"\xff\xd8\xff"


@dataclass(frozen=True)
class ImageHeader:
    """What a file's header says about its image, read without decoding pixels.

    Unpacks as the 5-tuple ``(width, height, bit_depth, channels, kind)``;
    the remaining fields are attributes only.
    """

    width: int
    """Columns."""
    height: int
    """Rows."""
    bit_depth: int
    """Bits per sample as stored (PNG IHDR bit depth, TIFF BitsPerSample)."""
    channels: int
    """Samples per pixel of the decoded image (a palette PNG decodes to 3)."""
    kind: str
    """``"png"`` or ``"tiff"`` (from the file signature, not the extension)."""
    dtype: str
    """numpy dtype name of the decoded samples, e.g. ``"uint16"``; ``"unknown"`` if none fits."""
    color: str
    """``"gray"``, ``"gray+alpha"``, ``"rgb"``, ``"rgba"``, ``"palette"``, or for TIFF the
    photometric interpretation in lower case (``"miniswhite"``, ``"separated"``, ...)."""
    pages: int = 1
    """Images in the file (TIFF may hold several; a frame must hold one)."""

    def __iter__(self) -> Iterator[Any]:
        return iter((self.width, self.height, self.bit_depth, self.channels, self.kind))


def image_kind(signature: bytes) -> str | None:
    """``"png"``, ``"tiff"``, ``"jpeg"`` or None, from a file's first 8 bytes."""
    if signature.startswith(PNG_SIGNATURE):
        return "png"
    if signature[:4] in TIFF_SIGNATURES:
        return "tiff"
    if signature.startswith(JPEG_SIGNATURE):
        return "jpeg"
    return None


def _imdecode(path: Path, data: bytes, what: str) -> np.ndarray:
    import cv2

    try:
        image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    except cv2.error as exc:  # OpenCV's size and format assertions
        msg = " ".join(str(exc).split())
        raise ImageFileError(path, f"cannot decode {what} ({msg.split('error: ')[-1]})") from None
    if image is None:
        raise ImageFileError(path, f"cannot decode {what} (truncated or corrupt file)")
    return image


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__


def _open_error(path: Path, exc: OSError) -> ImageFileError:
    if isinstance(exc, FileNotFoundError):
        return ImageFileError(path, "file not found")
    if isinstance(exc, IsADirectoryError):
        return ImageFileError(path, "is a folder, not an image file")
    return ImageFileError(path, f"cannot be read ({exc.strerror or exc})")


def read_header(path: str | os.PathLike) -> ImageHeader:
    """Read width, height, bit depth and channels of a PNG or TIFF file.

    PNG: parses (and CRC-checks) the IHDR chunk, reading 33 bytes.  TIFF: reads
    the first image file directory with tifffile.  Pixel data are not decoded,
    so this is fast enough to check hundreds of frames when a scan is loaded;
    truncated pixel data are found only by :func:`read_image`.

    Parameters
    ----------
    path : path
        The image file.

    Returns
    -------
    ImageHeader
        Unpacks as ``(width, height, bit_depth, channels, kind)``.

    Raises
    ------
    ImageFileError
        Missing or unreadable file, unknown signature, or a corrupt header.
    """
    path = Path(path)
    try:
        with open(path, "rb") as f:
            head = f.read(33)
    except OSError as exc:
        raise _open_error(path, exc) from None
    kind = image_kind(head[:8])
    if kind == "png":
        return _png_header(path, head)
    if kind == "tiff":
        return _tiff_header(path)
    if kind == "jpeg":
        raise ImageFileError(path, "a JPEG file; a scan's frames must be lossless (PNG or TIFF)")
    raise ImageFileError(path, "not a PNG or TIFF file (unrecognized signature)")


def _png_header(path: Path, head: bytes) -> ImageHeader:
    if len(head) < 33:
        raise ImageFileError(path, "truncated PNG (no complete IHDR chunk)")
    length, ctype = struct.unpack(">I4s", head[8:16])
    if ctype != b"IHDR" or length != 13:
        raise ImageFileError(path, "corrupt PNG (first chunk is not a 13-byte IHDR)")
    ihdr = head[16:29]
    (crc,) = struct.unpack(">I", head[29:33])
    if zlib.crc32(b"IHDR" + ihdr) & 0xFFFFFFFF != crc:
        raise ImageFileError(path, "corrupt PNG (IHDR checksum mismatch)")
    width, height, depth, color_type = struct.unpack(">IIBB", ihdr[:10])
    if (
        color_type not in _PNG_COLOR
        or depth not in _PNG_DEPTHS[color_type]
        or not width
        or not height
    ):
        raise ImageFileError(
            path,
            f"corrupt PNG (invalid IHDR: {width}x{height}, bit depth "
            f"{depth}, color type {color_type})",
        )
    color, channels = _PNG_COLOR[color_type]
    dtype = "uint16" if depth == 16 else "uint8"
    return ImageHeader(width, height, depth, channels, "png", dtype, color)


def _tiff_header(path: Path) -> ImageHeader:
    import tifffile

    try:
        with tifffile.TiffFile(path) as tf:
            pages = len(tf.pages)
            page = tf.pages[0]
            photometric = getattr(page.photometric, "name", str(page.photometric)).lower()
            channels = int(page.samplesperpixel)
            if photometric == "minisblack":
                color = {1: "gray", 2: "gray+alpha"}.get(channels, f"{channels}-channel")
            elif photometric == "rgb":
                color = "rgb" if channels == 3 else "rgba"
            else:  # miniswhite (inverted gray), palette, separated (CMYK), ...
                color = photometric
            dtype = str(page.dtype) if page.dtype is not None else "unknown"
            return ImageHeader(
                int(page.imagewidth),
                int(page.imagelength),
                int(page.bitspersample),
                channels,
                "tiff",
                dtype,
                color,
                pages,
            )
    except ImageFileError:
        raise
    except Exception as exc:  # tifffile raises several types for damaged files
        raise ImageFileError(path, f"corrupt TIFF header ({_one_line(exc)})") from None


def jpeg_size(path: Path, data: bytes) -> tuple[int, int]:
    """(width, height) from a JPEG's start-of-frame marker, without decoding."""
    pos, n = 2, len(data)
    while pos + 4 <= n:
        if data[pos] != 0xFF:
            raise ImageFileError(path, f"corrupt JPEG (no marker at byte {pos})")
        marker = data[pos + 1]
        if marker == 0xFF:  # fill byte
            pos += 1
            continue
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
            pos += 2
            continue
        (length,) = struct.unpack_from(">H", data, pos + 2)
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
            if pos + 9 > n:
                break
            height, width = struct.unpack_from(">HH", data, pos + 5)
            return width, height
        pos += 2 + length
    raise ImageFileError(path, "truncated or corrupt JPEG (no frame header)")


def image_size(path: str | os.PathLike) -> tuple[int, int]:
    """(width, height) of a PNG, TIFF or JPEG file from its header (nothing decoded)."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            head = f.read(1 << 16)
    except OSError as exc:
        raise _open_error(path, exc) from None
    if image_kind(head[:8]) == "jpeg":
        return jpeg_size(path, head)
    h = read_header(path)
    return h.width, h.height


def read_image(
    path: str | os.PathLike, *, allow_jpeg: bool = False, mapped: bool = False
) -> np.ndarray:
    """Decode a PNG or TIFF image completely.

    Parameters
    ----------
    path : path
        The image file; its kind is taken from its signature, not its name.
    allow_jpeg : bool
        Also decode (8-bit, lossy) JPEG files: photographs, never a scan's frames.
    mapped : bool
        Memory-map an uncompressed single-image TIFF whose samples lie in one contiguous
        run (what :func:`write_tiff` writes) instead of reading it: :func:`map_tiff`, a
        copy-on-write map, no decoding.  Any other file is read as without it.

    Returns
    -------
    ndarray
        ``(H, W)`` grayscale or ``(H, W, C)`` color in RGB(A) order, C-contiguous.
        PNG gives uint8 or uint16; TIFF gives its stored dtype (a frame is
        uint8/uint16, a result map float32).  A multi-page TIFF gives its first
        series, ``(pages, H, W)``, except a ``CYX`` ImageJ stack (as written by
        :func:`write_tiff_float32`), which comes back as ``(H, W, C)``.

    Raises
    ------
    ImageFileError
        Missing file, unknown signature, truncated or corrupt data, or more pixels than
        :data:`MAX_IMAGE_PIXELS` (refused from the header, before anything is allocated).
        Nothing is printed: a damaged PNG is found by :func:`check_png_chunks` before
        libpng (which would print its own error line) sees it.
    """
    path = Path(path)
    if mapped:
        image = map_tiff(path)
        if image is not None:
            return image
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise _open_error(path, exc) from None
    kind = image_kind(data[:8])
    if kind == "png" or (kind == "jpeg" and allow_jpeg):
        import cv2

        if kind == "png":
            size = check_png_chunks(path, data)
            problem = size_problem(*size)
            if problem:
                raise ImageFileError(path, problem)
        image = _imdecode(path, data, kind.upper())
        if image.ndim == 3 and image.shape[2] == 3:
            image = cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
        elif image.ndim == 3 and image.shape[2] == 4:
            image = cv2.cvtColor(image, cv2.COLOR_BGRA2RGBA)
        return np.ascontiguousarray(image)
    if kind == "tiff":
        return _read_tiff(path, data)
    if kind == "jpeg":
        raise ImageFileError(path, "a JPEG file; expected a lossless PNG or TIFF")
    raise ImageFileError(
        path,
        "not a PNG or TIFF file (unrecognized signature)" + (" nor JPEG" if allow_jpeg else ""),
    )


def _tiff_width_height(shape) -> tuple[int, int]:
    """(width, height) of a TIFF page or series shape (the two largest axes; planes and
    samples are few), without decoding anything."""
    dims = sorted((int(d) for d in shape), reverse=True)[:2] + [1, 1]
    return dims[1], dims[0]


def _read_tiff(path: Path, data: bytes) -> np.ndarray:
    import tifffile

    try:
        with tifffile.TiffFile(io.BytesIO(data)) as tf:
            shape = tf.series[0].shape if len(tf.pages) > 1 else tf.pages[0].shape
            problem = size_problem(*_tiff_width_height(shape))
            if problem:
                raise ImageFileError(path, problem)
            if len(tf.pages) == 1:
                page = tf.pages[0]
                image = page.asarray()
                if image.ndim == 3 and int(page.planarconfig) == 2:  # separate planes (S, H, W)
                    image = np.moveaxis(image, 0, -1)
            else:  # a stack; channels written by write_tiff_float32 come back last
                series = tf.series[0]
                image = series.asarray()
                if series.axes == "CYX":
                    image = np.moveaxis(image, 0, -1)
    except ImageFileError:
        raise
    except Exception as exc:
        raise ImageFileError(
            path, f"cannot decode TIFF (truncated or corrupt file: {_one_line(exc)})"
        ) from None
    return np.ascontiguousarray(image)


# ----------------------------------------------------------------------------- atomic writes


def _fsync_dir(folder: Path) -> None:
    if os.name != "posix":
        return  # Windows cannot open a directory for fsync; os.replace is still atomic
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


@contextlib.contextmanager
def atomic_write(path: str | os.PathLike, *, fsync: bool = True) -> Iterator[Path]:
    """Context manager giving a temporary path that replaces ``path`` on success.

    The temporary file is hidden (``.<stem>.tmp-<random><suffix>``), lives in
    the destination folder (so the final :func:`os.replace` is an atomic rename
    on one file system) and keeps the destination's suffix (so writers that
    pick the format from the name, like ``cv2.imwrite``, still work).  If the
    block raises, the temporary file is removed and ``path`` is untouched.

    Parameters
    ----------
    path : path
        Final file name; its folder must exist.
    fsync : bool
        Flush the file (and the folder entry) to disk before and after the
        rename, so the new file survives a power cut.

    Yields
    ------
    Path
        Where to write.

    Examples
    --------
    >>> with atomic_write(folder / "notes.txt") as tmp:   # doctest: +SKIP
    ...     tmp.write_text("hello")
    """
    path = Path(path)
    tmp = path.with_name(f".{path.stem}.tmp-{secrets.token_hex(6)}{path.suffix}")
    try:
        yield tmp
        if not tmp.exists():
            raise FileNotFoundError(f"atomic_write: nothing was written to {tmp}")
        if fsync:
            with open(tmp, "rb+") as f:
                os.fsync(f.fileno())
        os.replace(tmp, path)
        if fsync:
            _fsync_dir(path.parent)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise


def write_bytes_atomic(path: str | os.PathLike, data: bytes, *, fsync: bool = True) -> Path:
    """Write ``data`` to ``path`` atomically (see :func:`atomic_write`)."""
    path = Path(path)
    with atomic_write(path, fsync=False) as tmp:
        with open(tmp, "wb") as f:
            f.write(data)
            if fsync:
                f.flush()
                os.fsync(f.fileno())
    if fsync:
        _fsync_dir(path.parent)
    return path


def write_json_atomic(
    path: str | os.PathLike, obj: Any, *, indent: int = 2, fsync: bool = True
) -> Path:
    """Write ``obj`` as UTF-8 JSON atomically; NaN and infinity are refused (not JSON)."""
    text = json.dumps(obj, indent=indent, ensure_ascii=False, allow_nan=False) + "\n"
    return write_bytes_atomic(path, text.encode("utf-8"), fsync=fsync)


def _check_integer_image(image: np.ndarray, what: str) -> np.ndarray:
    image = np.asarray(image)
    if image.dtype not in (np.uint8, np.uint16):
        raise ValueError(f"{what}: dtype {image.dtype}, expected uint8 or uint16")
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[:, :, 0]
    if not (image.ndim == 2 or (image.ndim == 3 and image.shape[2] in (3, 4))):
        raise ValueError(f"{what}: shape {image.shape}, expected (H, W), (H, W, 3) or (H, W, 4)")
    if image.shape[0] == 0 or image.shape[1] == 0:
        raise ValueError(f"{what}: empty image of shape {image.shape}")
    return np.ascontiguousarray(image)


def write_png(
    path: str | os.PathLike, image: np.ndarray, *, compression: int = 3, fsync: bool = True
) -> Path:
    """Write a lossless PNG atomically.

    Parameters
    ----------
    path : path
        Destination file.
    image : ndarray
        uint8 or uint16; ``(H, W)`` grayscale, ``(H, W, 3)`` RGB or ``(H, W, 4)`` RGBA.
    compression : int
        zlib level 0-9 (0 fastest, 9 smallest); all levels are lossless.
    fsync : bool
        See :func:`atomic_write`.

    Returns
    -------
    Path
        ``path``.

    Raises
    ------
    ValueError
        Unsupported dtype or shape.
    """
    import cv2

    image = _check_integer_image(image, "write_png")
    if image.ndim == 3:
        code = cv2.COLOR_RGB2BGR if image.shape[2] == 3 else cv2.COLOR_RGBA2BGRA
        image = cv2.cvtColor(image, code)
    ok, buf = cv2.imencode(".png", image, [cv2.IMWRITE_PNG_COMPRESSION, int(compression)])
    if not ok:
        raise ValueError(f"write_png: OpenCV could not encode an image of shape {image.shape}")
    return write_bytes_atomic(path, buf.tobytes(), fsync=fsync)


def write_tiff(path: str | os.PathLike, image: np.ndarray, *, fsync: bool = True) -> Path:
    """Write an uncompressed uint8/uint16 TIFF (gray or RGB) atomically."""
    import tifffile

    image = _check_integer_image(image, "write_tiff")
    photometric = "minisblack" if image.ndim == 2 else "rgb"
    with atomic_write(path, fsync=fsync) as tmp:
        tifffile.imwrite(tmp, image, photometric=photometric)
    return Path(path)


def write_tiff_float32(
    path: str | os.PathLike,
    image: np.ndarray,
    *,
    description: str | None = None,
    metadata: dict[str, str | int | float | bool] | None = None,
    pixel_pitch_mm: float | None = None,
    fsync: bool = True,
) -> Path:
    """Write a float32 map as an ImageJ-compatible TIFF atomically.

    Parameters
    ----------
    path : path
        Destination file.
    image : ndarray
        ``(H, W)`` map, or ``(H, W, C)`` (e.g. normals), stored as C channels
        (ImageJ axes ``CYX``; ``tifffile.imread`` then returns ``(C, H, W)``).
        Converted to float32.
    description : str, optional
        Free text, stored as ImageJ's "Info" property (Image > Show Info).
    metadata : dict, optional
        Extra ImageJ properties (simple values only).
    pixel_pitch_mm : float, optional
        χ; stored as the TIFF resolution with unit mm, so ImageJ measures in mm.
    fsync : bool
        See :func:`atomic_write`.

    Returns
    -------
    Path
        ``path``.
    """
    import tifffile

    data = np.asarray(image, dtype=np.float32)
    ij: dict[str, Any] = dict(metadata or {})
    if data.ndim == 3:
        data = np.ascontiguousarray(np.moveaxis(data, -1, 0))
        ij["axes"] = "CYX"
    elif data.ndim != 2:
        raise ValueError(f"write_tiff_float32: shape {data.shape}, expected (H, W) or (H, W, C)")
    if description is not None:
        ij["Info"] = description
    kwargs: dict[str, Any] = {}
    if pixel_pitch_mm is not None:
        if not pixel_pitch_mm > 0:
            raise ValueError(f"write_tiff_float32: pixel_pitch_mm {pixel_pitch_mm}, expected > 0")
        kwargs["resolution"] = (1.0 / pixel_pitch_mm, 1.0 / pixel_pitch_mm)
        ij.setdefault("unit", "mm")
    with atomic_write(path, fsync=fsync) as tmp:
        tifffile.imwrite(tmp, data, imagej=True, metadata=ij, **kwargs)
    return Path(path)
