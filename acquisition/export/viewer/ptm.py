"""Export a reconstruction as a Polynomial Texture Map (PTM, LRGB) for existing RTI viewers.

``reliefscan export OUT FILE.ptm`` writes a PTM 1.2 file in the LRGB layout of Malzbender,
Gelb & Wolters, "Polynomial Texture Maps" (SIGGRAPH 2001) and HP Labs' "PTM File Format"
1.2, which RTIViewer (Cultural Heritage Imaging / ISTI-CNR) and other PTM readers open.

What is fitted
--------------
The reconstruction is rendered, with the model of ``reliefscan render`` (and the viewer's
colour mode: :func:`kernels.relight.render_relit`, ``ρ · (a + (1 − a) · max(0, n·L))`` with
the final surface's normals and the colour map, or the albedo as grey) and optionally the
fitted Ward lobe (the viewer's Ward mode, ``+ (1 − a) · max(0, n·L) · ward_specular``), at
:data:`FIT_LIGHTS` light directions over the hemisphere, without cast shadows (a biquadratic
cannot hold a shadow edge; RTIViewer draws none either).  The renderings are sRGB encoded as
the 8-bit PNG ``reliefscan render`` writes (RTI files hold display values, like the camera
JPEGs they are usually fitted to).  Per pixel, ``rgb`` is the sRGB colour of ρ and the
luminance ``ℓ(L)`` the least-squares factor with ``rendering ≈ ℓ(L) · rgb`` at each light;
the six coefficients of

    ℓ(lu, lv) = a0 lu² + a1 lv² + a2 lu lv + a3 lu + a4 lv + a5

(``lu``, ``lv``: the x and y components of the unit light vector in the CONVENTIONS.md frame,
x = image right, y = image up -- PTM's u and v, its rows being stored bottom to top) are the
least-squares fit of ``ℓ`` over the lights (one 6 × N pseudo-inverse for every pixel).

File layout (PTM 1.2, ``PTM_FORMAT_LRGB``)
------------------------------------------
Text lines: ``PTM_1.2``, ``PTM_FORMAT_LRGB``, the width, the height, six scales, six biases
(integers); then binary: the six coefficient bytes of every pixel, rows from the bottom of the
image to the top, left to right; then the three R, G, B bytes of every pixel in the same
order.  A reader recovers ``a_i = (byte_i − bias_i) · scale_i`` and shows
``rgb · ℓ(lu, lv) / 255`` (bytes), so ℓ is stored in units of 1/255 of full brightness.  Per
coefficient, ``scale_i`` spreads the range of that coefficient over the image (0 included) on
0..255 and ``bias_i`` is the byte of 0.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from kernels.frames import light_direction

from ...errors import ReliefscanError

__all__ = [
    "PTM_VERSION",
    "PTM_FORMAT",
    "FIT_LIGHTS",
    "PtmFit",
    "fit_lights",
    "fit_ptm",
    "ptm_bytes",
    "export_ptm",
    "evaluate_luminance",
]

PTM_VERSION = "PTM_1.2"
PTM_FORMAT = "PTM_FORMAT_LRGB"
FIT_LIGHTS = 75
"""Light directions the default fit uses (:func:`fit_lights`)."""
FIT_ELEVATIONS_DEG = (15.0, 25.0, 35.0, 45.0, 55.0, 65.0, 75.0, 90.0)
"""Rings of the fitting lights, degrees above the horizontal (an RTI dome's range)."""


def fit_lights(elevations_deg=FIT_ELEVATIONS_DEG, per_ring: int = 16) -> np.ndarray:
    """(N, 2) (azimuth, elevation) in degrees: rings of constant elevation with about
    ``per_ring · cos E`` lights each (one at the zenith), every ring rotated by half a step
    from the previous so the azimuths interleave.  The default gives :data:`FIT_LIGHTS`."""
    out = []
    for k, el in enumerate(elevations_deg):
        n = max(1, int(round(per_ring * math.cos(math.radians(el)))))
        offset = (k % 2) * 180.0 / n
        out += [((offset + 360.0 * j / n) % 360.0, float(el)) for j in range(n)]
    return np.asarray(out, dtype=np.float64)


def _uv(az_el: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """PTM's (lu, lv): the x and y of the light direction (elevation E is polar 90 - E)."""
    L = light_direction(90.0 - az_el[:, 1], az_el[:, 0])
    return L[:, 0], L[:, 1]


def _basis(lu, lv) -> np.ndarray:
    lu, lv = np.asarray(lu, np.float64), np.asarray(lv, np.float64)
    return np.stack([lu * lu, lv * lv, lu * lv, lu, lv, np.ones_like(lu)], axis=-1)


def evaluate_luminance(coefficients: np.ndarray, lu: float, lv: float) -> np.ndarray:
    """ℓ(lu, lv) of (..., 6) coefficients (the PTM biquadratic)."""
    return np.asarray(coefficients, np.float64) @ _basis(lu, lv)


def _srgb_unit(x: np.ndarray) -> np.ndarray:
    """Linear [0, 1] → the sRGB value ``reliefscan render``'s 8-bit PNG holds, in [0, 1]."""
    from kernels.relight import to_png8

    return to_png8(np.ascontiguousarray(x, dtype=np.float32)).astype(np.float32) / 255.0


def _byte_thresholds() -> np.ndarray:
    """t[k−1] = the smallest float32 x with ``to_png8(x) ≥ k`` (k = 1..255), so that
    ``searchsorted(t, x, 'right')`` is ``to_png8(x)`` exactly (to_png8 is monotone) at a
    fraction of the cost of the sRGB power."""
    from kernels.relight import to_png8

    lo = np.zeros(255, np.int64)
    hi = np.full(255, 0x3F800000, np.int64)  # bit pattern of 1.0f
    k = np.arange(1, 256)
    while np.any(hi - lo > 1):
        mid = (lo + hi) // 2
        x = mid.astype(np.uint32).view(np.float32)
        ok = to_png8(x[None, :])[0] >= k
        hi = np.where(ok, mid, hi)
        lo = np.where(ok, lo, mid)
    return hi.astype(np.uint32).view(np.float32)


@dataclass
class PtmFit:
    """A fitted PTM: float coefficients (ℓ in units of 1/255), colour bytes, fit figures."""

    coefficients: np.ndarray
    """(H, W, 6) float32, a0..a5 of ℓ (255 = full brightness)."""
    rgb: np.ndarray
    """(H, W, 3) uint8, the sRGB colour."""
    lights: np.ndarray
    """(N, 2) (azimuth, elevation) degrees of the fitting lights."""
    rms: float
    """RMS of (PTM − rendering), full scale 1, over the fitting lights, the channels and the
    valid pixels (all of them up to :data:`ERROR_SAMPLE` pixels, else an even-stride sample of
    that many), with the coefficients decoded from their bytes as a reader does."""
    max_abs: float
    """Largest |PTM − rendering| over the same."""
    ward: bool
    """Whether the renderings held the fitted Ward lobe."""


ERROR_SAMPLE = 65536
"""Pixels the reported fit error is computed on (all of a smaller image)."""


def _blocks(height: int, rows: int) -> list[tuple[int, int]]:
    edges = list(range(0, height, rows)) + [height]
    return list(zip(edges[:-1], edges[1:]))


class _Renderer:
    """Renderings at one light of a set of pixels, display-encoded: the model of
    :func:`kernels.relight.render_relit` without cast shadows, ``ρ · (a + (1 − a) · max(0,
    n·L))`` in float64 as it computes it, cast to float32 and encoded as
    :func:`kernels.relight.to_png8` does (bytes / 255), plus the Ward lobe when given."""

    CELLS = 1 << 16
    """Cells of the byte look-up table on [0, 1]: narrower than any byte step of the sRGB
    curve (the steepest, 12.92 · 255 bytes per unit at 0, puts 0.05 byte in a cell), so a cell
    holds at most one threshold."""

    def __init__(self, ambient: float, lobe: dict | None):
        from kernels.relight import to_png8

        self.ambient = ambient
        self.lobe = lobe
        self.thresholds = np.append(_byte_thresholds(), np.float32(np.inf))
        grid = (np.arange(self.CELLS + 1, dtype=np.float64) / self.CELLS).astype(np.float32)
        self.lut = to_png8(grid[None, :])[0].astype(np.int32)  # the byte at each cell's start

    def encode(self, lin: np.ndarray) -> np.ndarray:
        """:func:`kernels.relight.to_png8` of float32 values in [0, 1], / 255 (exact: the
        cell's byte, plus one where the value reaches the next byte's threshold)."""
        b = self.lut[(lin * np.float32(self.CELLS)).astype(np.int32)]
        b += lin >= self.thresholds[b]
        return b.astype(np.float32) / np.float32(255.0)

    def __call__(
        self, n: np.ndarray, rho: np.ndarray, valid: np.ndarray, az: float, el: float
    ) -> np.ndarray:
        from kernels.frames import light_direction

        L = light_direction(90.0 - el, az)
        ndl = np.clip(n @ L, 0.0, None)
        lin = rho * (self.ambient + (1.0 - self.ambient) * ndl)[..., None]
        if self.lobe is not None:
            from kernels.brdf import ward_specular

            spec = ward_specular(n, L, self.lobe["rho_s"], self.lobe["beta"])
            lin = lin + ((1.0 - self.ambient) * ndl * spec)[..., None]
        lin = np.where(valid[..., None], lin, 0.0).astype(np.float32)
        np.clip(lin, 0.0, 1.0, out=lin)
        return self.encode(lin)


def _unit_normals(n: np.ndarray) -> np.ndarray:
    n = np.asarray(n, np.float64)
    norm = np.linalg.norm(n, axis=-1, keepdims=True)
    return np.where(norm > 0, n / np.where(norm > 0, norm, 1.0), 0.0)


def _quantize(coefficients: np.ndarray) -> tuple[np.ndarray, list[float], list[int]]:
    """Bytes, scales and biases: a_i ≈ (byte − bias_i) · scale_i over each coefficient's
    range (0 included, so the bias is a byte and exact zeros stay exact)."""
    flat = coefficients.reshape(-1, 6).astype(np.float64)
    lo = np.minimum(flat.min(axis=0), 0.0) if flat.size else np.zeros(6)
    hi = np.maximum(flat.max(axis=0), 0.0) if flat.size else np.zeros(6)
    scales, biases = [], []
    for i in range(6):
        span = hi[i] - lo[i]
        scale = span / 255.0 if span > 0 else 1.0
        scales.append(float(f"{scale:.9g}"))  # exactly what the header will say
        biases.append(int(np.clip(round(-lo[i] / scales[-1]), 0, 255)))
    s = np.asarray(scales)
    b = np.asarray(biases)
    raw = np.clip(np.rint(flat / s + b), 0, 255).astype(np.uint8)
    return raw.reshape(coefficients.shape), scales, biases


def _decoded(raw: np.ndarray, scales, biases) -> np.ndarray:
    return (raw.astype(np.float64) - np.asarray(biases)) * np.asarray(scales)


ROWS_PER_BLOCK_PIXELS = 1 << 18
"""Pixels fitted at a time: the block holds N lights' luminance, float32 (75 MB at 75 lights)."""


def fit_ptm(
    maps, *, lights: np.ndarray | None = None, ambient: float | None = None, ward: bool = False
) -> tuple[PtmFit, np.ndarray, list[float], list[int]]:
    """Fit the PTM of :class:`~acquisition.export.viewer.build.ViewerMaps` (see the module notes).

    Returns the fit and the file's coefficient bytes (H, W, 6), scales and biases.
    """
    from kernels.relight import DEFAULT_AMBIENT

    ambient = DEFAULT_AMBIENT if ambient is None else float(ambient)
    if not 0.0 <= ambient <= 1.0:
        raise ReliefscanError(f"--ambient {ambient}: expected a fraction in [0, 1]")
    lights = fit_lights() if lights is None else np.asarray(lights, np.float64)
    if lights.ndim != 2 or lights.shape[1] != 2 or len(lights) < 6:
        raise ReliefscanError("a PTM fit needs at least 6 light directions")
    lobe = None
    if ward:
        from .build import _ward

        lobe = _ward(maps.result)
        if lobe is None:
            raise ReliefscanError(
                "--ward: the reconstruction has no fitted Ward lobe "
                "(result.json photometric.ward, lobe observed)"
            )
    render = _Renderer(ambient, lobe)
    H, W = maps.valid.shape
    pinv = np.linalg.pinv(_basis(*_uv(lights)))  # (6, N)
    rgb = np.rint(_srgb_unit(np.where(maps.valid[..., None], maps.rgb, 0.0)) * 255.0).astype(
        np.uint8
    )
    coefficients = np.zeros((H, W, 6), np.float32)
    rows = max(1, ROWS_PER_BLOCK_PIXELS // max(W, 1))
    for r0, r1 in _blocks(H, rows):
        valid = maps.valid[r0:r1]
        if not valid.any():
            continue
        n = _unit_normals(maps.normals[r0:r1][valid])  # (P, 3), the valid pixels only
        rho = np.asarray(maps.rgb[r0:r1][valid], np.float64)
        c = rgb[r0:r1][valid].astype(np.float32) / 255.0
        n2 = np.sum(c * c, axis=-1)
        lum = np.empty((len(lights), len(n)), np.float32)
        for k, (az, el) in enumerate(lights):
            target = render(n, rho, np.ones(len(n), bool), az, el)
            lum[k] = np.where(n2 > 0, np.sum(c * target, axis=-1) / np.where(n2 > 0, n2, 1.0), 0.0)
        coefficients[r0:r1][valid] = (255.0 * (pinv.astype(np.float32) @ lum)).T
    raw, scales, biases = _quantize(coefficients)
    rms, worst = _fit_error(maps, render, lights, raw, scales, biases, rgb)
    return (PtmFit(coefficients, rgb, lights, rms, worst, lobe is not None), raw, scales, biases)


def _fit_error(maps, render, lights, raw, scales, biases, rgb) -> tuple[float, float]:
    """RMS and largest |PTM − rendering| over the fitting lights (see :attr:`PtmFit.rms`)."""
    where = np.flatnonzero(maps.valid.reshape(-1))
    if where.size == 0:
        return 0.0, 0.0
    where = where[:: max(1, where.size // ERROR_SAMPLE)]
    n = _unit_normals(maps.normals.reshape(-1, 3)[where])
    rho = np.asarray(maps.rgb.reshape(-1, 3)[where], np.float64)
    c = rgb.reshape(-1, 3)[where].astype(np.float64) / 255.0
    a = _decoded(raw.reshape(-1, 6)[where], scales, biases)
    uu, vv = _uv(lights)
    sq, worst = 0.0, 0.0
    for k, (az, el) in enumerate(lights):
        d = c * (evaluate_luminance(a, uu[k], vv[k]) / 255.0)[:, None] - render(
            n, rho, np.ones(len(n), bool), az, el
        )
        sq += float(np.sum(d * d))
        worst = max(worst, float(np.max(np.abs(d))))
    return math.sqrt(sq / (len(lights) * d.size)), worst


def ptm_bytes(raw: np.ndarray, rgb: np.ndarray, scales, biases) -> bytes:
    """The PTM 1.2 LRGB file of coefficient bytes (H, W, 6) and colour bytes (H, W, 3), rows
    top first as in every array here (the file stores them bottom first)."""
    H, W = raw.shape[:2]
    if raw.shape != (H, W, 6) or rgb.shape != (H, W, 3):
        raise ValueError(
            f"ptm_bytes: shapes {raw.shape} and {rgb.shape}, expected (H, W, 6) and (H, W, 3)"
        )
    header = (
        "\n".join(
            [
                PTM_VERSION,
                PTM_FORMAT,
                str(W),
                str(H),
                " ".join(f"{s:.9g}" for s in scales),
                " ".join(str(int(b)) for b in biases),
            ]
        )
        + "\n"
    )
    return (
        header.encode("ascii")
        + np.ascontiguousarray(raw[::-1], np.uint8).tobytes()
        + np.ascontiguousarray(rgb[::-1], np.uint8).tobytes()
    )


def export_ptm(
    out: str | os.PathLike,
    path: str | os.PathLike,
    *,
    ambient: float | None = None,
    ward: bool = False,
    lights: np.ndarray | None = None,
) -> tuple[Path, PtmFit]:
    """Fit and write OUT's PTM to ``path`` atomically (checked before any work).

    Parameters
    ----------
    out : path
        A reconstruction (or photometric) output folder (``normals.png``, ``color.png`` or
        ``albedo.png``, ``result.json``; ``height.tif`` when there is one).
    path : path
        The ``.ptm`` file to write; it may not be one of OUT's maps.
    ambient : float, optional
        Ambient fraction of the renderings (default that of ``reliefscan render``, 0.1).
    ward : bool
        Add the fitted Ward lobe (the viewer's "Ward" mode).
    lights : (N, 2) array, optional
        (azimuth, elevation) degrees of the fitting lights (default :func:`fit_lights`).

    Returns
    -------
    (Path, PtmFit)
    """
    from ... import safety
    from ...scan.imageio import write_bytes_atomic
    from .build import load_maps, viewer_inputs

    path = Path(path)
    safety.check_file_output(path, viewer_inputs(out), what="PTM file")  # before any work
    maps = load_maps(out)
    fit, raw, scales, biases = fit_ptm(maps, lights=lights, ambient=ambient, ward=ward)
    write_bytes_atomic(path, ptm_bytes(raw, fit.rgb, scales, biases))
    return path, fit
