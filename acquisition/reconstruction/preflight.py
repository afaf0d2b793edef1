"""Pre-flight checks of ``reconstruct`` and ``photometric``: refuse before the work what cannot work.

* **Memory.**  The peak resident memory of a reconstruction is estimated from the frame
  size, the number of azimuths and fringe periods (frames are streamed, so the number of
  frames matters only through them) and refused when it exceeds the memory available
  (``MemAvailable`` of ``/proc/meminfo``) or ``max_memory`` (``--max-memory 8G``).  The
  model's constants were measured (peak RSS of ``reliefscan reconstruct`` in a fresh
  process, see :data:`RECONSTRUCT_MODEL`); a photo set's images are all in memory at once
  (:data:`PHOTOMETRIC_MODEL`).  The models are of **host** memory only, measured on the CPU
  backend: on a GPU arch (``--arch cuda`` / ``vulkan``) the Taichi fields also take device
  memory, which is neither estimated nor checked here (no GPU measurement backs a figure);
  the host estimate stays an upper bound of the host side, and a device allocation failure is
  reported by Taichi before any output is written.
* **Signal** (:func:`check_lit`, :func:`check_modulated`): a white frame that is not lit, or
  fringe frames without modulation, are refused naming the azimuth, the frames and the
  measured figure, instead of producing normals fitted to noise.
* **Result** (:func:`check_valid_fraction`): a reconstruction valid on less than
  ``min_valid_fraction`` of the object is a failure unless partial results are allowed.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

import numpy as np

from ..errors import ReliefscanError

__all__ = [
    "PreflightError",
    "SignalError",
    "PartialResultError",
    "parse_bytes",
    "format_bytes",
    "available_memory_bytes",
    "reconstruct_memory_bytes",
    "photometric_memory_bytes",
    "check_memory",
    "RECONSTRUCT_MODEL",
    "PHOTOMETRIC_MODEL",
]


class PreflightError(ReliefscanError):
    """The work cannot be done with these inputs on this machine (refused before it starts)."""


class SignalError(ReliefscanError):
    """The frames hold no usable signal (a dark white frame, fringes without modulation)."""


class PartialResultError(ReliefscanError):
    """The reconstruction is valid on too small a part of the object (see ``--allow-partial``)."""


# --- sizes -------------------------------------------------------------------------------------

_UNITS = {"": 1, "k": 1 << 10, "m": 1 << 20, "g": 1 << 30, "t": 1 << 40}


def parse_bytes(text: str) -> int:
    """``"8G"``, ``"512M"``, ``"1.5GiB"``, ``"2000000000"`` → bytes (K, M, G, T are powers of 1024)."""
    m = re.fullmatch(r"\s*([0-9]*\.?[0-9]+)\s*([kKmMgGtT]?)(i?[bB])?\s*", str(text))
    if not m:
        raise ReliefscanError(f"--max-memory {text!r}: expected a size such as 8G, 512M or 1.5GiB")
    v = float(m.group(1)) * _UNITS[m.group(2).lower()]
    if not v > 0:
        raise ReliefscanError(f"--max-memory {text!r}: expected a size > 0")
    return int(v)


def format_bytes(n: float) -> str:
    return f"{n / (1 << 30):.2f} GiB" if n >= (1 << 30) * 0.1 else f"{n / (1 << 20):.0f} MiB"


def available_memory_bytes() -> int | None:
    """``MemAvailable`` of ``/proc/meminfo`` in bytes, or None where there is none."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


# --- the memory models -----------------------------------------------------------------------


@dataclass(frozen=True)
class MemoryModel:
    """peak RSS ≈ base + pixels · (per_pixel + per_azimuth · A + per_period · P + per_color · A_c).

    A: azimuths (photometric images; with fringes the per-azimuth heights and weights too),
    P: fringe periods (wrapped phases of one azimuth), A_c: azimuths with colour frames.
    """

    base: float
    per_pixel: float
    per_azimuth: float
    per_period: float = 0.0
    per_color_azimuth: float = 0.0
    per_image: float = 0.0
    margin: float = 1.1
    """The estimate is the model times this (measurements spread by a few per cent)."""

    def estimate(
        self,
        pixels: int,
        azimuths: int = 0,
        periods: int = 0,
        color_azimuths: int = 0,
        images: int = 0,
    ) -> int:
        per = (
            self.per_pixel
            + self.per_azimuth * azimuths
            + self.per_period * periods
            + self.per_color_azimuth * color_azimuths
            + self.per_image * images
        )
        return int(self.margin * (self.base + pixels * per))


RECONSTRUCT_MODEL = MemoryModel(base=175e6, per_pixel=288.0, per_azimuth=15.0, per_period=4.0)
"""Fitted to the peak RSS of ``reliefscan reconstruct`` (fresh process, CPU backend, default
configuration, measured with ``getrusage``): 0.175 GB on a 48 x 48 scan (the interpreter,
Taichi, OpenCV: ``base``); 0.523 GB at 1024 x 1024, 4 azimuths, 3 periods, no colour
(332 B/px above base); 0.629 GB at 1024 x 1024, 8 azimuths, 3 periods, colour (432 B/px);
2.56 GB at 2448 x 2048, 12 azimuths, 5 periods, colour (the README's end-to-end benchmark,
476 B/px).  The peak is the largest stage, not a sum, so a linear model is an envelope: it
gives 360, 420 and 488 B/px there, and ``margin`` adds 10 %."""

PHOTOMETRIC_MODEL = MemoryModel(base=175e6, per_pixel=16.0, per_azimuth=0.0, per_image=10.2)
"""``reliefscan photometric`` (Ward, the default; Lambertian needs less): every image
(K, H, W) float32 in memory plus the Ward stage's per-image temporaries.  Measured on
DiLiGenT's cat (612 x 512 px): 0.330 GB with images 1-48, 0.481 GB with all 96, i.e.
10.1 B per image and pixel plus 10 B per pixel above the base (Lambertian only, 96 images:
0.277 GB)."""


def reconstruct_memory_bytes(scan) -> int:
    """Estimated peak resident memory of
    :func:`acquisition.reconstruction.pipeline.reconstruct` on ``scan``."""
    g = scan.geometry
    A = len(g.azimuths_deg)
    P = len(scan.periods("fringe")) if scan.has("fringe") else 0
    color = A if scan.has("red") else 0
    return RECONSTRUCT_MODEL.estimate(g.height * g.width, A, P, color)


def photometric_memory_bytes(images: int, height: int, width: int) -> int:
    """Estimated peak resident memory of :func:`acquisition.reconstruction.pipeline.reconstruct_photos`."""
    return PHOTOMETRIC_MODEL.estimate(height * width, images=images)


def check_reconstruct_memory(scan, max_memory: int | None = None) -> int:
    """:func:`check_memory` of a scan's reconstruction; returns the estimate in bytes."""
    g = scan.geometry
    periods = len(scan.periods("fringe")) if scan.has("fringe") else 0
    need = reconstruct_memory_bytes(scan)
    check_memory(
        need,
        f"reconstructing {scan.path} ({g.width} x {g.height} px, "
        f"{len(g.azimuths_deg)} azimuths, {periods} fringe periods)",
        max_memory,
    )
    return need


def check_photometric_memory(
    photos, images: str | None = None, max_memory: int | None = None
) -> int | None:
    """:func:`check_memory` of photometric stereo on a photo set (sized from its listing and
    the first image's header; None when that cannot be told before loading)."""
    from ..scan.photos import photo_geometry

    geo = photo_geometry(photos, images)
    if geo is None:
        return None
    k, h, w = geo
    need = photometric_memory_bytes(k, h, w)
    check_memory(need, f"photometric stereo on {photos} ({k} images of {w} x {h} px)", max_memory)
    return need


def check_memory(
    need: int, what: str, max_memory: int | None = None, available: int | None = None
) -> None:
    """Refuse (:class:`PreflightError`) when ``need`` bytes exceed ``max_memory`` (when given)
    or else the memory available now.  ``what`` says what was estimated."""
    if max_memory is not None:
        if need > max_memory:
            raise PreflightError(
                f"{what} needs about {format_bytes(need)} of memory, more than "
                f"--max-memory {format_bytes(max_memory)}"
            )
        return
    avail = available_memory_bytes() if available is None else available
    if avail is not None and need > avail:
        raise PreflightError(
            f"{what} needs about {format_bytes(need)} of memory, more than "
            f"the {format_bytes(avail)} available (MemAvailable); free "
            "memory, use a larger machine, or set --max-memory to run anyway"
        )


# --- signal checks -----------------------------------------------------------------------------


@dataclass(frozen=True)
class ChecksConfig:
    """Thresholds of the signal and result checks (saved in result.json with the rest)."""

    min_lit_fraction: float = 0.02
    """A white frame whose mean, dark-subtracted, is below this fraction of the white
    background's at the same azimuth is not lit: refused, naming the azimuth and frame."""
    min_snr: float = 3.0
    """…or whose mean dark-subtracted signal is below this many times the dark frames'
    noise (the standard deviation of the mean dark frame; checked when the scan has darks)."""
    min_modulated_fraction: float = 0.01
    """Four fringe frames whose amplitude reaches the structured-light stage's
    ``min_modulation`` on less than this fraction of their usable pixels show no fringes:
    refused, naming the role, azimuth, period and frames."""
    min_valid_fraction: float = 0.5
    """A reconstruction valid on less than this fraction of the object (a scan with
    structured light: where its height exceeds ``photometric.object_min_height_mm``; a
    photometric-only scan: the frame; a photo set: its mask) is refused (exit status 2, no
    output written) unless partial results are allowed (``--allow-partial``)."""


SAMPLE_PIXELS = 262144
"""The checks look at about this many pixels (an even stride): the figures they compare are
means and fractions, and a 5 Mpx frame group must not cost more than a few milliseconds."""


def _sample(a: np.ndarray) -> np.ndarray:
    """An even-stride sample of the last two axes, flattened: (..., n)."""
    flat = a.reshape(a.shape[:-2] + (-1,))
    step = max(1, flat.shape[-1] // SAMPLE_PIXELS)
    return flat[..., ::step]


def _grid_sample(a: np.ndarray) -> np.ndarray:
    """An even row-and-column stride sample of the last two axes, flattened: (..., n).  Unlike
    :func:`_sample` it reads only the sampled rows (a few of a 5 Mpx frame's cache lines)."""
    h, w = a.shape[-2:]
    step = max(1, int(math.sqrt(h * w / SAMPLE_PIXELS)))
    return np.ascontiguousarray(a[..., ::step, ::step]).reshape(a.shape[:-2] + (-1,))


def _pct(v: float) -> str:
    return f"{100 * v:.2g} %" if v < 0.1 else f"{100 * v:.1f} %"


def check_lit(
    white: np.ndarray,
    frame,
    azimuth_deg: float,
    scan,
    corrector,
    config: ChecksConfig = ChecksConfig(),
) -> dict:
    """Refuse (:class:`SignalError`) an azimuth whose corrected white frame is not lit.

    ``white`` is the corrected frame ``(F − D) · ρ cos θ / smooth(B − D)``; its mean over the
    usable pixels, over ρ cos θ, is the white frame's mean as a fraction of the background's
    at the same azimuth.  A dim frame (below 5 × the threshold) is also judged against the
    dark frames' noise (signal mean(F − D) over the standard deviation of the mean dark
    frame); only then is the flat-field consulted, so a healthy scan pays a strided mean.
    Returns the figures (for result.json).
    """
    where = f"azimuth {azimuth_deg:g}°: white frame {frame.label}"
    ws = _sample(white)
    usable = np.isfinite(ws)
    scale = scan.background_reflectance * corrector.cos_theta
    fraction = float(np.mean(ws[usable])) / scale if usable.any() else None
    stats = {
        "azimuth_deg": float(azimuth_deg),
        "white_mean_of_background": fraction,
        "usable_fraction": float(usable.mean()),
    }
    if fraction is not None and fraction >= 5 * config.min_lit_fraction:
        return stats
    fs = _sample(corrector.flat("background_white", azimuth_deg))
    lit_bg = np.isfinite(fs)
    if not lit_bg.any():
        bg = scan.select("background_white", azimuth_deg=azimuth_deg)
        raise SignalError(
            f"azimuth {azimuth_deg:g}°: the white background frame "
            f"{bg[0].label if bg else '(none)'} is not lit anywhere (below "
            f"{_pct(corrector.config.min_background)} of full scale after the dark "
            "frame): nothing can be flat-fielded"
        )
    usable &= lit_bg
    if not usable.any():
        raise SignalError(
            f"{where}: saturated wherever the background is lit (raw values at "
            f"{_pct(corrector.config.saturation)} of full scale or more): lower the "
            "exposure"
        )
    signal = float(np.mean(ws[usable] / fs[usable]))  # mean(F − D), in units of full scale
    noise = float(np.std(_sample(corrector.dark))) if corrector.n_dark else 0.0
    snr = signal / noise if noise > 0 else None
    stats["snr_over_dark"] = snr
    if fraction < config.min_lit_fraction or (snr is not None and snr < config.min_snr):
        snr_text = (
            ""
            if snr is None
            else (f", {snr:.2g} times the dark frames' noise (at least {config.min_snr:g})")
        )
        raise SignalError(
            f"{where}: mean {_pct(max(fraction, 0.0))} of the background (at least "
            f"{_pct(config.min_lit_fraction)}){snr_text}: the object was not lit "
            "(projector off or blocked, shutter closed, wrong exposure?)"
        )
    return stats


def check_fringes(
    stack: np.ndarray,
    frames,
    role: str,
    azimuth_deg: float,
    period_mm: float,
    min_modulation: float,
    config: ChecksConfig = ChecksConfig(),
) -> None:
    """Refuse (:class:`SignalError`) N corrected fringe frames that show no fringes.

    The amplitude ``B = (2/N) |Σ_k I_k exp(−2πik/N)|`` (for four frames
    ``½ √((I₁ − I₃)² + (I₂ − I₄)²)``; exact for N equal steps of 360°/N, proportional to the
    fringe amplitude for other steps) must reach ``min_modulation`` on at least
    ``config.min_modulated_fraction`` of the pixels usable in all N frames.
    """
    s = _grid_sample(np.asarray(stack, dtype=np.float32))
    ok = np.all(np.isfinite(s), axis=0)
    names = ", ".join(f.file for f in frames)
    where = f"{role} frames at azimuth {azimuth_deg:g}°, period {period_mm:g} mm ({names})"
    if ok.mean() < 1e-3:
        raise SignalError(
            f"{where}: no pixel is usable in all its frames (saturated, or the "
            "background unlit): nothing to measure a phase from"
        )
    n = s.shape[0]
    angle = 2 * np.pi * np.arange(n) / n
    # the two sums over the steps as float32 matrix-vector products: a 5 Mpx group costs a
    # few milliseconds (NaN columns give NaN amplitudes, dropped by ``ok``)
    with np.errstate(invalid="ignore"):
        cos_sum = np.cos(angle).astype(np.float32) @ s
        sin_sum = np.sin(angle).astype(np.float32) @ s
        amp = ((2.0 / n) * np.hypot(cos_sum, sin_sum))[ok]
        level = float(np.mean(s.mean(axis=0)[ok]))
    frac = float(np.mean(amp >= min_modulation))
    if frac < config.min_modulated_fraction:
        cause = (
            "the frames are dark"
            if level < config.min_lit_fraction
            else "the frames are uniform (no fringe pattern was projected, or it is out of focus)"
        )
        raise SignalError(
            f"{where}: fringe amplitude reaches {min_modulation:g} on "
            f"{_pct(frac)} of the usable pixels (at least "
            f"{_pct(config.min_modulated_fraction)}; median amplitude "
            f"{float(np.median(amp)):.3g}, mean level {level:.3g}): {cause}"
        )


def check_structured_height(height: np.ndarray, per_azimuth, min_agree: int, where: str) -> None:
    """Refuse a structured-light height with no finite value, naming why per azimuth
    (``per_azimuth``: the stage's :class:`~.structured_light_report.AzimuthReport` items)."""
    if np.isfinite(height).any():
        return
    figures = "; ".join(
        f"{a.azimuth_deg:g}°: modulated {_pct(a.modulated_fraction)}, "
        f"order errors {_pct(a.order_error_fraction_of_modulated)}, valid "
        f"{_pct(a.valid_fraction)}"
        for a in per_azimuth
    )
    if all(a.valid_fraction == 0 for a in per_azimuth):
        cause = "no azimuth has a height anywhere: " + (
            "the fringes are unmodulated"
            if all(a.modulated_fraction < 1e-3 for a in per_azimuth)
            else "unwrapping failed everywhere (order errors: is the coarsest period "
            "longer than the field of view?)"
        )
    else:
        cause = f"fewer than {min_agree} azimuths agree on a height at any pixel"
    raise SignalError(
        f"{where}: structured light found no height at any pixel ({cause}; per azimuth {figures})"
    )


def check_valid_fraction(
    valid: np.ndarray,
    region: np.ndarray,
    what: str,
    where: str,
    config: ChecksConfig,
    allow_partial: bool,
) -> dict:
    """The fraction of ``region`` (the object) that is valid; refused below the threshold."""
    n = int(region.sum())
    frac = float((valid & region).sum() / n) if n else 0.0
    report = {
        "valid_fraction_of_object": frac,
        "object": what,
        "object_pixels": n,
        "min_valid_fraction": config.min_valid_fraction,
        "allow_partial": bool(allow_partial),
        "partial": frac < config.min_valid_fraction,
    }
    if frac < config.min_valid_fraction and not allow_partial:
        raise PartialResultError(
            f"{where}: the reconstruction is valid on {_pct(frac)} of the "
            f"{what} ({n} px; at least {_pct(config.min_valid_fraction)} "
            "required): nothing written; pass --allow-partial to keep a "
            "partial result"
        )
    return report
