"""GenICam pixel formats: the bytes of a camera buffer as a ``(height, width)`` image.

Pure decoding, no Aravis: the GenICam driver (:mod:`.genicam`) hands each buffer's bytes to
:func:`decode_pixels`.  Formats (values right-aligned, as the format defines them):
``Mono8``; ``Mono10`` … ``Mono16`` (little-endian uint16); GigE Vision ``Mono10Packed``,
``Mono12Packed`` (2 pixels in 3 bytes); PFNC ``Mono10p``, ``Mono12p`` (an LSB-first bit
stream).
"""

from __future__ import annotations

import numpy as np

__all__ = ["PIXEL_FORMATS", "decode_pixels"]

#: Supported pixel formats: name → (bits per pixel value, byte layout).
PIXEL_FORMATS: dict[str, tuple[int, str]] = {
    "Mono8": (8, "u8"),
    "Mono10": (10, "u16"),
    "Mono12": (12, "u16"),
    "Mono14": (14, "u16"),
    "Mono16": (16, "u16"),
    "Mono10Packed": (10, "gige"),
    "Mono12Packed": (12, "gige"),
    "Mono10p": (10, "pfnc"),
    "Mono12p": (12, "pfnc"),
}


def decode_pixels(
    data: bytes | memoryview, width: int, height: int, pixel_format: str, padding: int = 0
) -> np.ndarray:
    """The (height, width) image in a GenICam buffer, values right-aligned.

    Parameters
    ----------
    data : bytes
        The buffer's image data (at least ``height`` lines).
    width, height : int
    pixel_format : str
        A key of :data:`PIXEL_FORMATS`.
    padding : int
        Bytes after each line (GigE Vision ``padding_x``).

    Returns
    -------
    ndarray, (height, width)
        uint8 for Mono8, else uint16 with values < 2**bits.

    Raises
    ------
    ValueError
        Unknown format, or fewer bytes than the image needs.
    """
    if pixel_format not in PIXEL_FORMATS:
        raise ValueError(f"pixel format {pixel_format!r}; supported: {', '.join(PIXEL_FORMATS)}")
    bits, layout = PIXEL_FORMATS[pixel_format]
    line = {
        "u8": width,
        "u16": 2 * width,
        "gige": (3 * width + 1) // 2,
        "pfnc": (bits * width + 7) // 8,
    }[layout] + int(padding)
    raw = np.frombuffer(data, np.uint8)
    if raw.size < line * height:
        raise ValueError(
            f"{pixel_format} {width}x{height}: {raw.size} bytes, expected at least {line * height}"
        )
    rows = raw[: line * height].reshape(height, line)[:, : line - int(padding)]
    if layout == "u8":
        return rows.copy()
    if layout == "u16":
        img = rows.copy().view("<u2").astype(np.uint16, copy=False)
        return img & np.uint16(2**bits - 1)  # bits above the format's are not data
    if layout == "gige":
        return _unpack_gige(rows, width, bits)
    return _unpack_lsb(rows, width, bits)


def _unpack_gige(rows: np.ndarray, width: int, bits: int) -> np.ndarray:
    """GigE Vision MonoNPacked: pixels 2k, 2k+1 in bytes 3k..3k+2 = hi(P0), lo(P0) | lo(P1) << 4,
    hi(P1)."""
    h = rows.shape[0]
    n = (width + 1) // 2
    b = np.zeros((h, 3 * n), np.uint16)
    b[:, : rows.shape[1]] = rows
    b0, b1, b2 = b[:, 0::3], b[:, 1::3], b[:, 2::3]
    low = bits - 8  # 4 for Mono12Packed, 2 for Mono10Packed
    mask = (1 << low) - 1
    out = np.empty((h, 2 * n), np.uint16)
    out[:, 0::2] = (b0 << low) | (b1 & mask)
    out[:, 1::2] = (b2 << low) | ((b1 >> 4) & mask)
    return out[:, :width]


def _unpack_lsb(rows: np.ndarray, width: int, bits: int) -> np.ndarray:
    """PFNC MonoNp: one little-endian bit stream, pixel i in bits [i·N, (i+1)·N)."""
    h = rows.shape[0]
    if bits == 12:  # 2 pixels in 3 bytes
        n = (width + 1) // 2
        b = np.zeros((h, 3 * n), np.uint16)
        b[:, : rows.shape[1]] = rows
        out = np.empty((h, 2 * n), np.uint16)
        out[:, 0::2] = b[:, 0::3] | ((b[:, 1::3] & 0x0F) << 8)
        out[:, 1::2] = (b[:, 1::3] >> 4) | (b[:, 2::3] << 4)
        return out[:, :width]
    if bits == 10:  # 4 pixels in 5 bytes
        n = (width + 3) // 4
        b = np.zeros((h, 5 * n), np.uint16)
        b[:, : rows.shape[1]] = rows
        g = [b[:, k::5] for k in range(5)]
        out = np.empty((h, 4 * n), np.uint16)
        out[:, 0::4] = g[0] | ((g[1] & 0x03) << 8)
        out[:, 1::4] = (g[1] >> 2) | ((g[2] & 0x0F) << 6)
        out[:, 2::4] = (g[2] >> 4) | ((g[3] & 0x3F) << 4)
        out[:, 3::4] = (g[3] >> 6) | (g[4] << 2)
        return out[:, :width]
    raise ValueError(f"no LSB-packed layout for {bits} bits")  # pragma: no cover
