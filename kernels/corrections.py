"""Frame corrections as one Taichi pass per frame: response (and saturation) through a table,
dark subtraction, flat-field (paper Section 2; issue 20).

For a raw frame R (integer counts), the dark frame D, the flat-field G and a table T of one
float32 per count::

    out = (T[R] − D) · G

The table holds the linearized, normalized value of every count, ``linearize(c /
full_scale)``, and NaN for the counts at or above the saturation level, so a saturated pixel
comes out NaN without a test.  Because the table is the same float32 computation applied to
every possible count, the result equals the per-pixel numpy computation
(:func:`correct_frame_reference`) exactly, whatever the response (linear, gamma, LUT).

One kernel variant per raw dtype (uint8, uint16); frame sizes do not recompile.  No I/O: the
caller reads (or maps) the raw frame.
"""

import numpy as np
import taichi as ti

from .runtime import ensure_initialized

__all__ = ["CorrectFrame", "count_table", "correct_frame_reference"]


def count_table(full_scale: int, linearize, saturated_count: int) -> np.ndarray:
    """T[c] = ``linearize(float32(c) / float32(full_scale))`` for c = 0 .. full_scale, NaN for
    c >= ``saturated_count`` and above full scale (float32; 256 entries for an 8-bit camera,
    65536 otherwise, so that every count a uint8 / uint16 frame can hold indexes it)."""
    n = 256 if full_scale <= 255 else 1 << 16
    v = np.divide(np.arange(full_scale + 1), np.float32(full_scale), dtype=np.float32)
    t = np.full(n, np.nan, np.float32)
    t[: full_scale + 1] = np.asarray(linearize(v), dtype=np.float32)
    t[min(saturated_count, full_scale + 1) :] = np.nan
    return t


def correct_frame_reference(
    raw: np.ndarray,
    full_scale: int,
    linearize,
    saturated_count: int,
    dark: np.ndarray,
    flat: np.ndarray,
) -> np.ndarray:
    """The numpy computation (per pixel, no table) that :class:`CorrectFrame` reproduces."""
    out = np.divide(raw, np.float32(full_scale), dtype=np.float32)
    out = np.asarray(linearize(out), dtype=np.float32)
    out = (out - dark) * flat
    out[raw >= saturated_count] = np.nan
    return out


@ti.kernel
def _correct_u16(
    raw: ti.types.ndarray(dtype=ti.u16, ndim=2),
    table: ti.types.ndarray(dtype=ti.f32, ndim=1),
    dark: ti.types.ndarray(dtype=ti.f32, ndim=2),
    flat: ti.types.ndarray(dtype=ti.f32, ndim=2),
    out: ti.types.ndarray(dtype=ti.f32, ndim=2),
):
    for i in range(raw.shape[0]):  # a row per thread: LLVM vectorizes the row on the CPU
        for j in range(raw.shape[1]):
            out[i, j] = (table[ti.cast(raw[i, j], ti.i32)] - dark[i, j]) * flat[i, j]


@ti.kernel
def _correct_u8(
    raw: ti.types.ndarray(dtype=ti.u8, ndim=2),
    table: ti.types.ndarray(dtype=ti.f32, ndim=1),
    dark: ti.types.ndarray(dtype=ti.f32, ndim=2),
    flat: ti.types.ndarray(dtype=ti.f32, ndim=2),
    out: ti.types.ndarray(dtype=ti.f32, ndim=2),
):
    for i in range(raw.shape[0]):
        for j in range(raw.shape[1]):
            out[i, j] = (table[ti.cast(raw[i, j], ti.i32)] - dark[i, j]) * flat[i, j]


class CorrectFrame:
    """Prepare once per scan (table, dark), launch per frame.

    Parameters
    ----------
    table : (full_scale + 1,) float32
        :func:`count_table`.
    dark : (H, W) float32
        The mean dark frame, linearized.

    Examples
    --------
    >>> k = CorrectFrame(count_table(65535, lambda v: v, 65405), dark)   # doctest: +SKIP
    >>> k.launch(raw, flat, out)                                        # doctest: +SKIP
    """

    def __init__(self, table: np.ndarray, dark: np.ndarray):
        ensure_initialized()
        self.table = np.ascontiguousarray(table, dtype=np.float32)
        self.dark = np.ascontiguousarray(dark, dtype=np.float32)
        if self.table.ndim != 1 or self.table.size not in (256, 1 << 16):
            raise ValueError(
                f"table: shape {self.table.shape}, expected (256,) or (65536,) (count_table)"
            )
        if self.dark.ndim != 2:
            raise ValueError(f"dark: shape {self.dark.shape}, expected (H, W)")

    def _checked(self, raw: np.ndarray, flat: np.ndarray, out: np.ndarray):
        shape = self.dark.shape
        if raw.shape != shape or flat.shape != shape or out.shape != shape:
            raise ValueError(
                f"raw {raw.shape}, flat {flat.shape}, out {out.shape}: expected "
                f"{shape}, the dark frame's"
            )
        if out.dtype != np.float32 or not out.flags.c_contiguous:
            raise ValueError("out must be C-contiguous float32")
        if not (raw.dtype == np.uint8 or (raw.dtype == np.uint16 and self.table.size == 1 << 16)):
            raise ValueError(
                f"raw: dtype {raw.dtype}, expected uint8 (or uint16 with a 65536-entry table)"
            )
        return np.ascontiguousarray(raw), np.ascontiguousarray(flat, dtype=np.float32)

    def launch(self, raw: np.ndarray, flat: np.ndarray, out: np.ndarray) -> np.ndarray:
        """``out[...] = (table[raw] − dark) · flat``; returns ``out``.

        ``raw`` (H, W) uint8 or uint16 (a memory map is fine: it is read in place); every
        count it can hold indexes the table (counts above full scale read NaN).
        ``flat`` (H, W) float32, ``out`` (H, W) float32 C-contiguous (e.g. one plane of a
        stack)."""
        raw, flat = self._checked(raw, flat, out)
        if raw.dtype == np.uint16:
            _correct_u16(raw, self.table, self.dark, flat, out)
        else:
            _correct_u8(raw, self.table, self.dark, flat, out)
        return out

    def apply_on_host(self, raw: np.ndarray, flat: np.ndarray, out: np.ndarray) -> np.ndarray:
        """:meth:`launch` in numpy (a table gather, a subtraction, a product: the same float32
        operations, so the same values), on the calling thread with the GIL released — for a
        reader thread, where the kernel would take both cores from the stages' kernels."""
        raw, flat = self._checked(raw, flat, out)
        np.take(self.table, raw, out=out)
        np.subtract(out, self.dark, out=out)
        np.multiply(out, flat, out=out)
        return out
