"""Corrections upon acquisition (paper Section 2): dark, response, flat-field.

For a frame F of azimuth φ with the white background B of the same azimuth
and the mean dark frame D, all first linearized through the camera response:

    corrected = (F − D) / smooth(B − D) · ρ_bg · cos θ

ρ_bg is the background's reflectance (manifest ``background.reflectance``).
Because the background is a Lambertian plane lit at polar θ, this removes the
light's irradiance and its nonuniformity and leaves the reflectance-normalized
intensity π·f·max(0, n·L): a Lambertian surface of albedo ρ facing the light
reads ρ.  ``smooth`` is a small Gaussian blur: the illumination nonuniformity
is smooth, and blurring keeps the background's own noise out of every frame.

Saturated pixels (raw value at or above ``saturation`` × full scale) are
returned as NaN so that every later stage drops them.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .scanformat import Frame, Scan


@dataclass(frozen=True)
class CorrectionConfig:
    """How raw frames become linear, reflectance-normalized intensities."""

    flatfield_sigma_px: float = 2.0
    """Gaussian σ (pixels) applied to the dark-subtracted white background; 0 = none."""
    saturation: float = 0.998
    """Raw values at or above this fraction of full scale are saturated (→ NaN)."""
    min_background: float = 0.02
    """Background (linear, dark-subtracted) below this fraction of full scale → NaN (no light)."""


class Corrector:
    """Applies the corrections of one scan; caches the dark frame and flat-fields.

    Frames are read one at a time (never the whole scan in memory).
    """

    def __init__(self, scan: Scan, config: CorrectionConfig = CorrectionConfig()):
        self.scan = scan
        self.config = config
        self.cos_theta = float(np.cos(np.radians(scan.geometry.polar_angle_deg)))
        darks = scan.select("dark")
        H, W = scan.geometry.height, scan.geometry.width
        if darks:
            acc = np.zeros((H, W), np.float64)
            for f in darks:
                acc += self.linear(f)
            self.dark = (acc / len(darks)).astype(np.float32)
        else:
            self.dark = np.zeros((H, W), np.float32)
        self.n_dark = len(darks)
        self._flat: dict[tuple[str, float], np.ndarray] = {}

    def linear(self, frame: Frame) -> np.ndarray:
        """Raw frame → linear float32 in [0, 1] through the recorded response."""
        v = self.scan.read_normalized(frame)
        return self.scan.camera.response.linearize(v).astype(np.float32, copy=False)

    def flat(self, role: str, azimuth_deg: float) -> np.ndarray:
        """ρ_bg cos θ / smooth(B − D) for a background role at an azimuth (cached)."""
        key = (role, float(azimuth_deg))
        if key not in self._flat:
            frames = self.scan.select(role, azimuth_deg=azimuth_deg)
            if not frames:
                raise KeyError(f"no {role} frame at azimuth {azimuth_deg}")
            b = self.linear(frames[0]) - self.dark
            s = self.config.flatfield_sigma_px
            if s > 0:
                b = cv2.GaussianBlur(b, (0, 0), sigmaX=s, sigmaY=s, borderType=cv2.BORDER_REFLECT)
            with np.errstate(divide="ignore", invalid="ignore"):
                g = np.where(b > self.config.min_background,
                             self.scan.background_reflectance * self.cos_theta / b, np.nan)
            self._flat[key] = g.astype(np.float32)
        return self._flat[key]

    def corrected(self, frame: Frame, background_role: str = "background_white") -> np.ndarray:
        """Dark-subtracted, linearized, flat-fielded frame; NaN where saturated or unlit background."""
        raw = self.scan.read_normalized(frame)
        lin = self.scan.camera.response.linearize(raw).astype(np.float32, copy=False)
        out = (lin - self.dark) * self.flat(background_role, frame.azimuth_deg)
        out[raw >= self.config.saturation] = np.nan
        return out
