"""The physics of the simulated rig, in one place.

A :class:`SimulatedRig` holds a scene (a :class:`~.targets.Surface` on the
background plane) and the optics of the paper's scanner: a collimated
projector at polar angle θ rotated in azimuth, a telecentric camera looking
straight down.  ``capture(...)`` returns what the camera records for one
projector setting — a uint16 frame with illumination nonuniformity, projector
flicker, cast and attached shadows, blurred pixelated fringes, dark offset,
Gaussian noise, camera response and quantization.  The acquisition layer
(device interfaces) calls the same method; so does the scan simulator.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from kernels.brdf import ward_shading
from kernels.frames import light_direction  # noqa: F401 (re-exported by the simulator)
from kernels.render import cast_shadows

from .targets import Surface, pixel_grid

# projector primaries' irradiance relative to white (white = the full lamp)
PRIMARY_IRRADIANCE = {"red": 0.45, "green": 0.55, "blue": 0.35}
CHANNEL = {"red": 0, "green": 1, "blue": 2}


@dataclass(frozen=True)
class Optics:
    """Rig and camera effects.  Every effect has a switch; defaults documented here."""

    polar_angle_deg: float = 35.8
    """Polar angle θ of the projector (the paper's 35.8°)."""
    pixel_pitch_mm: float = 0.0268
    """Lateral sampling χ on the object (the paper's 6.7 µm / 4×)."""
    bit_depth: int = 16
    """Camera bit depth."""
    gamma: float | None = None
    """Camera response: None = linear; else stored = linear^(1/gamma), recorded in the manifest."""
    noise_sigma: float = 0.005
    """Gaussian read/shot noise per exposure, as a fraction of full scale."""
    exposures_averaged: int = 1
    """Exposures averaged per frame (noise σ/√N)."""
    quantize: bool = True
    """Round to integer counts."""
    dark_level: float = 0.01
    """Camera offset, fraction of full scale."""
    dark_fixed_pattern: float = 0.0005
    """Per-pixel offset variation (fixed-pattern), fraction of full scale."""
    exposure_target: float = 0.9
    """Exposure set so that the brightest white-light pixel of the scene reads this fraction of full scale."""
    nonuniformity: float = 0.03
    """Projector beam falloff: relative drop at beam_radius_mm from the beam centre (0 = off)."""
    beam_radius_mm: float = 50.0
    """Radius at which the beam irradiance has dropped by `nonuniformity`."""
    beam_offset_mm: float = 2.0
    """Offset of the beam centre from the rotation axis (makes the nonuniformity azimuth-dependent)."""
    flicker: float = 0.002
    """Frame-to-frame relative std of the projector's intensity (0 = off)."""
    shadows: bool = True
    """Cast shadows from the height field at every azimuth."""
    projector_pixel_mm: float = 0.08
    """Projector pixel size on the reference plane, across the fringes (0 = ideal)."""
    projector_blur_mm: float = 0.06
    """Gaussian σ of the projector's defocus on the object (0 = sharp)."""
    projector_levels: int = 256
    """Projector intensity levels (8-bit); 0 = continuous."""
    fringe_black: float = 0.02
    """Projector black level relative to white (limits fringe contrast)."""

    def to_dict(self) -> dict:
        return asdict(self)


class SimulatedRig:
    """Renders frames of one scene under the projector settings of a scan.

    Parameters
    ----------
    scene : Surface
        What lies under the camera.
    optics : Optics
    seed : int
        Seed for noise and flicker; frames are reproducible per ``frame_key``.
    gain : float, optional
        Exposure gain (linear irradiance → fraction of full scale).  Pass the
        gain of the object scene to calibration scenes so that all frames of a
        scan share one exposure, as on the rig.
    """

    def __init__(self, scene: Surface, optics: Optics, seed: int = 0, gain: float | None = None):
        self.scene = scene
        self.optics = optics
        self.seed = seed
        H, W = scene.height.shape
        self.shape = (H, W)
        self.x, self.y = pixel_grid(H, W, optics.pixel_pitch_mm)
        self.tan_theta = np.tan(np.radians(optics.polar_angle_deg))
        fp_rng = np.random.default_rng([seed, 991])
        self.dark = (optics.dark_level
                     + optics.dark_fixed_pattern * fp_rng.standard_normal((H, W))).astype(np.float32)
        self._cache_az: float | None = None
        self._cache: dict = {}
        self.gain = gain if gain is not None else self.auto_gain()

    # --- geometry ------------------------------------------------------------------
    def _azimuth_terms(self, azimuth_deg: float) -> dict:
        """Per-azimuth shading, visibility, beam irradiance and fringe coordinate (cached)."""
        if self._cache_az == azimuth_deg:
            return self._cache
        o, s = self.optics, self.scene
        L = light_direction(o.polar_angle_deg, azimuth_deg)
        u = np.array([np.cos(np.radians(azimuth_deg)), np.sin(np.radians(azimuth_deg))])
        n = s.normals.astype(np.float64)
        vis = cast_shadows(s.height, o.pixel_pitch_mm, L) if o.shadows else np.ones(self.shape, bool)
        spec = ward_shading(n, L, 0.0, s.rho_s, s.beta) if np.any(s.rho_s > 0) else 0.0
        cos_i = np.clip(n @ L, 0.0, None)
        # the point (x, y, h) is lit by the beam ray that meets z = 0 at (x, y) - h tanθ u
        h = s.height.astype(np.float64)
        bx = self.x - h * self.tan_theta * u[0]
        by = self.y - h * self.tan_theta * u[1]
        beam = self._beam_irradiance(bx, by, azimuth_deg)
        terms = {
            "L": L,
            "vis": vis,
            "beam": beam,
            "diffuse_cos": cos_i * vis,  # multiply by a reflectance
            "spec": spec * vis if np.ndim(spec) else 0.0,
            # fringe coordinate along u on the reference plane, mm
            "s": bx * u[0] + by * u[1],
        }
        self._cache_az, self._cache = azimuth_deg, terms
        return terms

    def _beam_irradiance(self, bx, by, azimuth_deg):
        """Smooth radial falloff of the collimated beam about a centre offset from the axis."""
        o = self.optics
        if o.nonuniformity == 0:
            return np.ones(self.shape)
        # the beam centre rotates with the projector
        c = np.radians(azimuth_deg + 90.0)
        cx, cy = o.beam_offset_mm * np.cos(c), o.beam_offset_mm * np.sin(c)
        r2 = ((bx - cx) ** 2 + (by - cy) ** 2) / o.beam_radius_mm ** 2
        return 1.0 - o.nonuniformity * r2

    # --- light patterns ------------------------------------------------------------
    def _fringe_pattern(self, s: np.ndarray, period_mm: float, phase_rad: float) -> np.ndarray:
        """Projected 1-D sinusoid at fringe coordinate s: pixelated, quantized, blurred."""
        o = self.optics
        lo, hi = float(s.min()), float(s.max())
        pad = 4 * o.projector_blur_mm + o.projector_pixel_mm + 1e-3
        step = min(period_mm / 64.0, (o.projector_pixel_mm or period_mm) / 8.0,
                   (o.projector_blur_mm or period_mm) / 4.0)
        grid = np.arange(lo - pad, hi + pad + step, step)
        sc = grid
        if o.projector_pixel_mm > 0:
            sc = (np.floor(grid / o.projector_pixel_mm) + 0.5) * o.projector_pixel_mm
        pat = 0.5 * (1.0 + np.cos(2 * np.pi * sc / period_mm + phase_rad))
        if o.projector_levels:
            q = o.projector_levels - 1
            pat = np.round(pat * q) / q
        if o.projector_blur_mm > 0:
            half = int(np.ceil(4 * o.projector_blur_mm / step))
            k = np.exp(-0.5 * (np.arange(-half, half + 1) * step / o.projector_blur_mm) ** 2)
            pat = np.convolve(np.pad(pat, half, mode="edge"), k / k.sum(), mode="valid")
        pat = o.fringe_black + (1.0 - o.fringe_black) * pat
        return np.interp(s, grid, pat)

    def irradiance(self, light: str, azimuth_deg: float | None = None, period_mm: float | None = None,
                   phase_rad: float = 0.0) -> np.ndarray:
        """Noise-free linear image (before gain) for a projector setting.

        light: ``dark`` | ``white`` | ``red`` | ``green`` | ``blue`` | ``fringe``.
        """
        if light == "dark":
            return np.zeros(self.shape)
        t = self._azimuth_terms(float(azimuth_deg))
        s = self.scene
        if light in CHANNEL:
            refl = s.albedo * s.tint[..., CHANNEL[light]]
            img = PRIMARY_IRRADIANCE[light] * t["beam"] * (refl * t["diffuse_cos"] + t["spec"])
            return img
        img = t["beam"] * (s.albedo * t["diffuse_cos"] + t["spec"])
        if light == "white":
            return img
        if light == "fringe":
            return img * self._fringe_pattern(t["s"], float(period_mm), phase_rad)
        raise ValueError(f"unknown light setting {light!r}")

    def auto_gain(self, azimuths=None) -> float:
        """Exposure: the brightest white-light pixel over all azimuths at `exposure_target`."""
        o = self.optics
        if azimuths is None:
            azimuths = np.arange(0, 360, 30.0)
        peak = max(float(self.irradiance("white", a).max()) for a in azimuths)
        return (o.exposure_target - o.dark_level) / max(peak, 1e-6)

    # --- camera --------------------------------------------------------------------
    def expose(self, linear: np.ndarray, frame_key) -> np.ndarray:
        """Camera: gain, flicker, offset, noise (averaged), response, quantization → uint."""
        o = self.optics
        rng = np.random.default_rng([self.seed, *_key_ints(frame_key)])
        flick = 1.0 + o.flicker * rng.standard_normal() if o.flicker else 1.0
        sig = self.gain * flick * linear + self.dark
        if o.noise_sigma > 0:
            sig = sig + (o.noise_sigma / np.sqrt(o.exposures_averaged)) * rng.standard_normal(self.shape)
        sig = np.clip(sig, 0.0, 1.0)
        if o.gamma:
            sig = sig ** (1.0 / o.gamma)
        fs = 2 ** o.bit_depth - 1
        counts = sig * fs
        if o.quantize:
            counts = np.round(counts)
        dtype = np.uint8 if o.bit_depth == 8 else np.uint16
        return counts.astype(dtype)

    def capture(self, light: str, azimuth_deg: float | None = None, period_mm: float | None = None,
                phase_rad: float = 0.0, frame_key=()) -> np.ndarray:
        """One recorded frame for a projector setting (see :meth:`irradiance`)."""
        return self.expose(self.irradiance(light, azimuth_deg, period_mm, phase_rad), frame_key)


def _key_ints(key) -> list[int]:
    """Stable integers from a frame key (strings and floats) for seeding."""
    out = []
    for k in key:
        if isinstance(k, str):
            out.append(int.from_bytes(k.encode()[:8].ljust(8, b"\0"), "little") & 0x7FFFFFFF)
        elif k is None:
            out.append(0)
        else:
            out.append(int(round(float(k) * 1000)) & 0x7FFFFFFF)
    return out
