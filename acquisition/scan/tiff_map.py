"""Uncompressed TIFF frames memory-mapped instead of decoded (issue 20).

:func:`map_tiff` checks the header and maps the pixels; :func:`acquisition.scan.imageio.read_image`
(``mapped=True``) and so :meth:`acquisition.scan.Scan.read` use it, and read any other file the
ordinary way.
"""

from __future__ import annotations

import contextlib
import mmap
import os
from pathlib import Path

import numpy as np

from ..errors import ImageFileError
from .png_check import size_problem

__all__ = ["map_tiff"]

_COMPRESSION_NONE = 1


def map_tiff(path: str | os.PathLike) -> np.ndarray | None:
    """An uncompressed grayscale TIFF's pixels as a copy-on-write memory map (no decoding).

    Only the header (the first image file directory) is parsed, by tifffile; the file
    is mapped when it holds one page of 8- or 16-bit grayscale samples, uncompressed,
    no predictor, in one contiguous run of exactly ``height × width`` samples (one strip,
    or strips that follow each other, as :func:`write_tiff` writes them), in either byte
    order (big-endian samples are copied into native order: no map).  Writing into the
    result changes only this process's pages, never the file.  The file must not shrink while
    the map is alive (as for any memory map, reading past a truncated end stops the process):
    a scan's frames are written once, atomically, and never rewritten in place.

    Returns
    -------
    ndarray (a view of an ``mmap``), shape (H, W), or None
        None when the file is not such a TIFF (another kind, compressed, tiled, several
        pages, colour...): :func:`read_image` then reads it the ordinary way, with its
        own checks.

    Raises
    ------
    ImageFileError
        Missing or unreadable file; a corrupt header; pixel data that run past the end of
        the file (a truncated frame) or do not match the header's size; too many pixels.
    """
    import tifffile

    from .imageio import _one_line, _open_error, image_kind  # (imageio imports this module)

    path = Path(path)
    try:
        with open(path, "rb") as f:
            if image_kind(f.read(8)) != "tiff":
                return None
            size = os.fstat(f.fileno()).st_size
            f.seek(0)
            try:
                with tifffile.TiffFile(f) as tf:
                    if len(tf.pages) != 1:
                        return None
                    page = tf.pages[0]
                    byteorder = tf.byteorder
                    layout = (
                        int(page.compression),
                        int(page.predictor),
                        page.is_tiled,
                        int(page.samplesperpixel),
                        int(page.planarconfig),
                        int(page.fillorder),
                        page.dtype,
                        int(page.imagelength),
                        int(page.imagewidth),
                        tuple(int(o) for o in page.dataoffsets),
                        tuple(int(c) for c in page.databytecounts),
                    )
            except Exception as exc:  # tifffile raises several types for damaged headers
                raise ImageFileError(path, f"corrupt TIFF header ({_one_line(exc)})") from None
            (
                compression,
                predictor,
                tiled,
                samples,
                planar,
                fillorder,
                dtype,
                height,
                width,
                offsets,
                counts,
            ) = layout
            if (
                compression != _COMPRESSION_NONE
                or predictor != 1
                or tiled
                or samples != 1
                or fillorder != 1
                or dtype not in (np.uint8, np.uint16)
                or not offsets
                or len(offsets) != len(counts)
            ):
                return None
            problem = size_problem(width, height)
            if problem:
                raise ImageFileError(path, problem)
            dtype = np.dtype(dtype).newbyteorder(byteorder)
            need = height * width * dtype.itemsize
            start = offsets[0]
            for k in range(1, len(offsets)):  # strips one after the other: one run
                if offsets[k] != offsets[k - 1] + counts[k - 1]:
                    return None
            if sum(counts) != need:
                raise ImageFileError(
                    path,
                    f"corrupt TIFF (the strips hold {sum(counts)} bytes; "
                    f"{width}x{height} {dtype.itemsize * 8}-bit samples "
                    f"need {need})",
                )
            if start + need > size:
                raise ImageFileError(
                    path,
                    f"truncated TIFF (pixel data end at byte "
                    f"{start + need}, the file has {size} bytes)",
                )
            if not dtype.isnative:
                return None
            mm = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_COPY)
    except OSError as exc:
        raise _open_error(path, exc) from None
    with contextlib.suppress(AttributeError, OSError):  # Linux: start reading it in now
        mm.madvise(mmap.MADV_WILLNEED, (start // mmap.PAGESIZE) * mmap.PAGESIZE)
    return np.frombuffer(mm, dtype=dtype, count=height * width, offset=start).reshape(height, width)
