"""A slanted-edge target printed on the simulated calibration plate (the camera PSF from the scan).

Real labs measure a camera's point spread from a slanted edge (ISO 12233).  A scan needs no
extra frame for it if its calibration plate carries one: this rig design prints a dark square
on the plate, its sides 5° off the pixel columns and rows (``Optics.plate_edge_target_mm``; the
realistic profile turns it on).  The plate is flat and uniformly lit in its fringe frames' mean,
so every scan's calibration frames show four straight edges blurred by the camera alone (the
projector's defocus blurs the fringes, not their mean).  The manifest names the pixel windows
that each hold one of them (``calibration_object.edge_regions_px``, SCAN_FORMAT.md 3).

Rendering: the rest of a scene is sampled at the pixel centres and blurred by the
pixel-integrated PSF taps, which is the camera seeing a scene smooth within a pixel.  The print
is not smooth, so the frames around it are rendered from the continuous scene instead
(:func:`render_print`): the smooth irradiance interpolated onto a grid ``supersample`` times
finer than the pixels, times the print's reflectance there, blurred by the continuous PSF and
integrated over each pixel.  Its edge-spread function is then the one a real camera with that
lens records.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

PLATE_EDGE_ANGLE_DEG = 5.0
"""The square's rotation from the pixel axes (ISO 12233 recommends about 5°)."""
PLATE_EDGE_PRINT_REFLECTANCE = 0.25
"""Reflectance of the printed square relative to the plate's (a mid-grey on a white plate)."""
REGION_HALF_WIDTH_PX = 12
"""Half width, across the edge, of each window the manifest names."""
SUPERSAMPLE = 8
"""Points per pixel side of the fine grid the print's frames are rendered on."""


@dataclass(frozen=True)
class PlateEdgeTarget:
    """A dark square of side ``side_mm`` at the field's centre, rotated ``angle_deg``.

    Pixel (i, j) covers rows [i − ½, i + ½) and columns [j − ½, j + ½); the square's centre is
    the field's centre ((H − 1)/2, (W − 1)/2).
    """

    shape: tuple[int, int]
    pitch_mm: float
    side_mm: float
    angle_deg: float = PLATE_EDGE_ANGLE_DEG
    relative_reflectance: float = PLATE_EDGE_PRINT_REFLECTANCE

    def __post_init__(self):
        H, W = self.shape
        need = self.side_px + 2 * REGION_HALF_WIDTH_PX + 4
        if not (self.side_mm > 0 and need <= min(H, W)):
            raise ValueError(
                f"plate edge target of {self.side_mm} mm ({self.side_px:.0f} px) "
                f"does not fit a {H} x {W} frame with its margins"
            )
        if 0.6 * self.side_px < 16:
            raise ValueError(
                f"plate edge target of {self.side_mm} mm is {self.side_px:.1f} px "
                "at this pitch: its edges need at least 27 px (16 rows measured)"
            )

    @property
    def side_px(self) -> float:
        return self.side_mm / self.pitch_mm

    @property
    def centre(self) -> tuple[float, float]:
        return (self.shape[0] - 1) / 2.0, (self.shape[1] - 1) / 2.0

    def reflectance_at(self, r: np.ndarray, c: np.ndarray) -> np.ndarray:
        """Relative reflectance (1 on the plate, ``relative_reflectance`` on the print) at
        continuous pixel coordinates (row, column)."""
        cr, cc = self.centre
        a = math.radians(self.angle_deg)
        dr, dc = r - cr, c - cc
        u = dc * math.cos(a) + dr * math.sin(a)
        v = -dc * math.sin(a) + dr * math.cos(a)
        inside = (np.abs(u) < self.side_px / 2) & (np.abs(v) < self.side_px / 2)
        return np.where(inside, self.relative_reflectance, 1.0)

    def bbox(self, pad: int = 0) -> tuple[int, int, int, int]:
        """(row0, row1, col0, col1), half-open, around the rotated square plus ``pad``."""
        cr, cc = self.centre
        a = math.radians(self.angle_deg)
        half = 0.5 * self.side_px * (abs(math.cos(a)) + abs(math.sin(a))) + 1
        H, W = self.shape
        return (
            max(0, int(math.floor(cr - half)) - pad),
            min(H, int(math.ceil(cr + half)) + pad + 1),
            max(0, int(math.floor(cc - half)) - pad),
            min(W, int(math.ceil(cc + half)) + pad + 1),
        )

    def fine(self, box: tuple[int, int, int, int], s: int = SUPERSAMPLE) -> np.ndarray:
        """The relative reflectance at s × s points per pixel of ``box``: (rows·s, cols·s)."""
        r0, r1, c0, c1 = box
        q = (np.arange(s) + 0.5) / s - 0.5
        rr = (np.arange(r0, r1)[:, None] + q[None, :]).ravel()
        cc = (np.arange(c0, c1)[:, None] + q[None, :]).ravel()
        return self.reflectance_at(rr[:, None], cc[None, :])

    def pixel_reflectance(self) -> np.ndarray:
        """(H, W) relative reflectance averaged over each pixel (what a sharp camera sees)."""
        out = np.ones(self.shape)
        r0, r1, c0, c1 = box = self.bbox(1)
        s = SUPERSAMPLE
        out[r0:r1, c0:c1] = self.fine(box, s).reshape(r1 - r0, s, c1 - c0, s).mean(axis=(1, 3))
        return out

    def regions(self) -> list[list[int]]:
        """The pixel windows [row0, row1, col0, col1] (half-open) that each hold one edge:
        the middle 60 % of each side, ±``REGION_HALF_WIDTH_PX`` across it."""
        cr, cc = self.centre
        a = math.radians(self.angle_deg)
        half_len = 0.3 * self.side_px
        w = REGION_HALF_WIDTH_PX
        out = []
        for su, sv in ((1, 0), (-1, 0), (0, 1), (0, -1)):  # right, left, bottom, top sides
            # the side's midpoint: u = ±L/2 (near-vertical sides) or v = ±L/2
            u, v = 0.5 * self.side_px * su, 0.5 * self.side_px * sv
            mr = cr + u * math.sin(a) + v * math.cos(a)
            mc = cc + u * math.cos(a) - v * math.sin(a)
            if su:  # near-vertical side: long along the rows
                box = (mr - half_len, mr + half_len, mc - w, mc + w)
            else:
                box = (mr - w, mr + w, mc - half_len, mc + half_len)
            out.append(
                [int(round(box[0])), int(round(box[1])), int(round(box[2])), int(round(box[3]))]
            )
        return out

    def to_json(self) -> dict:
        return {
            "kind": "printed dark square (slanted edges, ISO 12233 style)",
            "side_mm": self.side_mm,
            "angle_deg": self.angle_deg,
            "relative_reflectance": self.relative_reflectance,
            "centre_px": list(self.centre),
            "regions_px": self.regions(),
        }


def continuous_blur(fine: np.ndarray, kind: str, sigma_px: float, s: int) -> np.ndarray:
    """The camera lens's continuous PSF (σ camera pixels) on a grid of s points per pixel."""
    from scipy import ndimage

    from .renderer import AIRY_SIGMA_PER_LAMBDA_N, airy_intensity

    if sigma_px <= 0:
        return fine
    if kind == "gaussian":
        return ndimage.gaussian_filter(fine, sigma_px * s, mode="nearest", truncate=5.0)
    lam_n = sigma_px / AIRY_SIGMA_PER_LAMBDA_N
    r = int(math.ceil(3.24 * lam_n * s)) + 1
    c = np.arange(-r, r + 1) / s
    k = airy_intensity(np.hypot(*np.meshgrid(c, c)), sigma_px)
    return ndimage.convolve(fine, k / k.sum(), mode="nearest")


def render_print(
    linear: np.ndarray,
    blurred: np.ndarray,
    target: PlateEdgeTarget,
    pixel_reflectance: np.ndarray,
    kind: str,
    sigma_px: float,
    s: int = SUPERSAMPLE,
) -> np.ndarray:
    """Replace the print's neighbourhood of ``blurred`` (the pixel-sampled blur of ``linear``)
    by the continuous scene's blur integrated over each pixel.

    ``linear`` is the irradiance with the print's pixel-averaged reflectance in it; divided by
    ``pixel_reflectance`` it is the smooth irradiance of the bare plate, which is interpolated
    onto the fine grid (bilinear), multiplied by the print there and blurred.  The window
    rendered reaches two PSF radii beyond the print; the inner one is written back.
    """
    from scipy import ndimage

    pad = int(math.ceil(5.0 * sigma_px)) + 2
    H, W = linear.shape
    r0, r1, c0, c1 = target.bbox(2 * pad)
    smooth = linear[r0:r1, c0:c1] / pixel_reflectance[r0:r1, c0:c1]
    q = (np.arange(s) + 0.5) / s - 0.5
    rr = np.clip((np.arange(r1 - r0)[:, None] + q[None, :]).ravel(), 0, r1 - r0 - 1)
    cc = np.clip((np.arange(c1 - c0)[:, None] + q[None, :]).ravel(), 0, c1 - c0 - 1)
    fine = ndimage.map_coordinates(smooth, np.meshgrid(rr, cc, indexing="ij"), order=1)
    fine *= target.fine((r0, r1, c0, c1), s)
    fine = continuous_blur(fine, kind, sigma_px, s)
    pix = fine.reshape(r1 - r0, s, c1 - c0, s).mean(axis=(1, 3))
    out = np.array(blurred, dtype=np.float64, copy=True)
    ir0, ir1, ic0, ic1 = target.bbox(pad)
    out[ir0:ir1, ic0:ic1] = pix[ir0 - r0 : ir1 - r0, ic0 - c0 : ic1 - c0]
    return out
