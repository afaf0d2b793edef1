"""Colour stage: the colour map from the red, green and blue frames (paper Eq. 16-17).

It runs when the scan has colour frames and :class:`ColourConfig` enables it (:func:`frames`
lists the frames :func:`colour` reads).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from kernels.color import color_map

from ..errors import ReliefscanError
from ..scan import Scan
from .corrections import Corrector


@dataclass(frozen=True)
class ColourConfig:
    """Colour: whether the colour map is made."""

    enabled: bool = True
    """Make the colour map (``color.png``) when the scan has red, green and blue frames."""

    def check(self) -> None:
        if not isinstance(self.enabled, bool):
            raise ReliefscanError(f"colour.enabled {self.enabled!r}: expected true or false")


def _background(scan: Scan, channel: str) -> str:
    return f"background_{channel}" if scan.has(f"background_{channel}") else "background_white"


def frames(scan: Scan, config: ColourConfig = ColourConfig()) -> list:
    """The frame groups :func:`colour` reads, in its order (for :meth:`Corrector.prefetch`)."""
    if not (config.enabled and scan.has("red")):
        return []
    return [
        ((scan.select(c, azimuth_deg=a)[0],), _background(scan, c))
        for a in scan.geometry.azimuths_deg
        for c in CHANNELS
    ]


CHANNELS = ("red", "green", "blue")


def colour(
    scan: Scan,
    corrector: Corrector,
    albedo: np.ndarray,
    valid: np.ndarray,
    config: ColourConfig = ColourConfig(),
) -> tuple[np.ndarray | None, float | None]:
    """The colour map (H, W, 3) float32 and its seconds, or (None, None) without colour
    frames (or with ``config.enabled`` False)."""
    if not (config.enabled and scan.has("red")):
        return None, None
    from .corrections import release_freed_memory

    t = time.perf_counter()
    color = _color(scan, corrector, albedo, valid)
    seconds = time.perf_counter() - t
    release_freed_memory()
    return color, seconds


def _color(scan: Scan, corrector: Corrector, albedo: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Eq. 16–17: albedo × normalized sum over azimuths of the background-corrected R, G, B."""
    H, W = scan.geometry.height, scan.geometry.width
    sums = np.zeros((3, H, W), np.float64)
    for a in scan.geometry.azimuths_deg:
        chans = []
        for c in CHANNELS:
            chans.append(
                corrector.corrected(
                    scan.select(c, azimuth_deg=a)[0], background_role=_background(scan, c)
                )
            )
        ok = np.all(np.isfinite(chans), axis=0)  # an azimuth counts only with all three channels
        for i in range(3):
            sums[i] += np.where(ok, chans[i], 0.0)
    return color_map(
        albedo,
        sums[0].astype(np.float32),
        sums[1].astype(np.float32),
        sums[2].astype(np.float32),
        valid,
    )
