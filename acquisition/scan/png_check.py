"""PNG pre-check, in memory, before a PNG is decoded; and the image size limits.

:func:`check_png_chunks` walks a PNG's chunks (lengths, CRCs, IHDR first, IEND last) and
inflates its IDAT stream to the size IHDR implies (:func:`png_data_size`), so that a damaged
file is refused with one error naming it instead of libpng's line on standard error.
:func:`size_problem` is the limit every image reader of :mod:`acquisition.scan.imageio` applies.
"""

from __future__ import annotations

import struct
import zlib
from pathlib import Path

from ..errors import ImageFileError

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"

MAX_IMAGE_PIXELS = 1 << 30
"""Most pixels an image may have (OpenCV's decoder limit, ``CV_IO_MAX_IMAGE_PIXELS``): a
header claiming more is refused before anything is allocated."""
MAX_IMAGE_SIDE = 1 << 20
"""Most rows or columns an image may have (OpenCV's ``CV_IO_MAX_IMAGE_WIDTH``)."""

# PNG color type -> (name, channels of the decoded image)
_PNG_COLOR = {
    0: ("gray", 1),
    2: ("rgb", 3),
    3: ("palette", 3),
    4: ("gray+alpha", 2),
    6: ("rgba", 4),
}
_PNG_DEPTHS = {0: (1, 2, 4, 8, 16), 2: (8, 16), 3: (1, 2, 4, 8), 4: (8, 16), 6: (8, 16)}


def size_problem(width: int, height: int) -> str | None:
    """Why an image of ``width`` x ``height`` pixels cannot be decoded, or None."""
    if width > MAX_IMAGE_SIDE or height > MAX_IMAGE_SIDE or width * height > MAX_IMAGE_PIXELS:
        return (
            f"{width} x {height} pixels ({width * height / 1e6:.0f} Mpx) exceeds the "
            f"{MAX_IMAGE_PIXELS / 1e6:.0f} Mpx (and {MAX_IMAGE_SIDE} pixels a side) an "
            "image may have"
        )
    return None


def check_png_chunks(path: Path, data: bytes) -> tuple[int, int]:
    """Walk a PNG's chunks in memory: IHDR first, every length inside the file, every CRC
    right, at least one IDAT, IEND last, and the IDAT data a complete zlib stream that
    inflates to exactly the size IHDR implies.  Returns (width, height) from IHDR.

    libpng checks the same while decoding, but reports a failure by printing to the
    process's standard error ("libpng error: IDAT: CRC error") before OpenCV returns
    None; checked here first, a damaged file gets one error naming it and what is wrong,
    and nothing is printed.  ``zlib.crc32`` and inflating release the GIL, so this runs in
    parallel on the frame reader threads.
    """
    view = memoryview(data)
    n = len(data)
    pos = len(PNG_SIGNATURE)
    size = None
    seen_idat = False
    idat: list = []
    first = True
    while True:
        if pos + 8 > n:
            raise ImageFileError(
                path,
                f"truncated PNG: the file ends at byte {n} inside a chunk header (no IEND chunk)",
            )
        length, ctype = struct.unpack_from(">I4s", data, pos)
        end = pos + 12 + length
        name = ctype.decode("latin-1")
        if not ctype.isalpha():
            raise ImageFileError(path, f"corrupt PNG: invalid chunk type {ctype!r} at byte {pos}")
        if end > n:
            raise ImageFileError(
                path,
                f"truncated PNG: chunk {name} at byte {pos} needs "
                f"{length} bytes, the file ends at byte {n}",
            )
        (crc,) = struct.unpack_from(">I", data, pos + 8 + length)
        if zlib.crc32(view[pos + 4 : pos + 8 + length]) & 0xFFFFFFFF != crc:
            raise ImageFileError(
                path,
                f"corrupt PNG: chunk {name} at byte {pos} fails its "
                "CRC check (the file is damaged)",
            )
        if first:
            if ctype != b"IHDR" or length != 13:
                raise ImageFileError(path, "corrupt PNG (first chunk is not a 13-byte IHDR)")
            size = struct.unpack_from(">II", data, pos + 8)
            first = False
        elif ctype == b"IDAT":
            seen_idat = True
            idat.append(view[pos + 8 : pos + 8 + length])
        elif ctype == b"IEND":
            if not seen_idat:
                raise ImageFileError(path, "corrupt PNG: no IDAT (image data) chunk")
            _check_idat_stream(path, idat, data)
            return size
        pos = end


def _adam7_passes(width: int, height: int):
    """(columns, rows) of the seven reduced images of an Adam7-interlaced PNG (empty ones too)."""
    for x0, y0, dx, dy in (
        (0, 0, 8, 8),
        (4, 0, 8, 8),
        (0, 4, 4, 8),
        (2, 0, 4, 4),
        (0, 2, 2, 4),
        (1, 0, 2, 2),
        (0, 1, 1, 2),
    ):
        yield (width - x0 + dx - 1) // dx, (height - y0 + dy - 1) // dy


def png_data_size(width: int, height: int, bit_depth: int, color_type: int, interlace: int) -> int:
    """Bytes the IDAT stream of a PNG must inflate to: one filter byte plus the packed samples
    per row, ``height · (1 + ceil(width · samples · bit_depth / 8))``; for Adam7 the sum over
    the non-empty passes (PNG specification, sections 7.2 and 8.2)."""
    samples = {0: 1, 2: 3, 3: 1, 4: 2, 6: 4}[color_type]
    passes = _adam7_passes(width, height) if interlace == 1 else [(width, height)]
    return sum(h * (1 + (w * samples * bit_depth + 7) // 8) for w, h in passes if w and h)


_INFLATE_CHUNK = 1 << 20


def _check_idat_stream(path: Path, idat: list, data: bytes) -> None:
    """Inflate the concatenated IDAT data (output counted, not kept) and compare its length
    with what IHDR implies: a corrupt or short zlib stream whose chunk CRCs are intact (a
    file damaged before it was written, or crafted) is refused here, not by libpng's own
    "libpng error: ..." line on standard error.  zlib releases the GIL while inflating."""
    width, height, depth, color_type, _, _, interlace = struct.unpack_from(">IIBBBBB", data, 16)
    if color_type not in _PNG_COLOR or depth not in _PNG_DEPTHS[color_type] or interlace > 1:
        raise ImageFileError(
            path,
            f"corrupt PNG (invalid IHDR: bit depth {depth}, color type "
            f"{color_type}, interlace method {interlace})",
        )
    problem = size_problem(width, height)  # before inflating: the claim alone is refused
    if problem:
        raise ImageFileError(path, problem)
    expected = png_data_size(width, height, depth, color_type, interlace)
    inflater = zlib.decompressobj()
    produced = 0
    try:
        for k, part in enumerate(idat):
            chunk = inflater.decompress(part, _INFLATE_CHUNK)
            while True:
                produced += len(chunk)
                if produced > expected:
                    raise ImageFileError(
                        path,
                        f"corrupt PNG: the image data inflate to more "
                        f"than the {expected} bytes a {width} x {height} "
                        "image holds",
                    )
                if not inflater.unconsumed_tail:
                    break
                chunk = inflater.decompress(inflater.unconsumed_tail, _INFLATE_CHUNK)
            if inflater.eof:
                if inflater.unused_data or any(len(rest) for rest in idat[k + 1 :]):
                    raise ImageFileError(
                        path,
                        "corrupt PNG: data follow the end of the image data's zlib stream in IDAT",
                    )
                break
    except zlib.error as exc:
        raise ImageFileError(
            path, f"corrupt PNG: the image data (IDAT) are not a valid zlib stream ({exc})"
        ) from None
    if not inflater.eof:
        raise ImageFileError(
            path,
            f"corrupt PNG: the image data (IDAT) end before their zlib "
            f"stream does ({produced} of {expected} bytes)",
        )
    if produced != expected:
        raise ImageFileError(
            path,
            f"corrupt PNG: the image data inflate to {produced} bytes, "
            f"a {width} x {height} image of bit depth {depth} needs "
            f"{expected}",
        )
