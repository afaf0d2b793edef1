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
from kernels.shadows import cast_shadows

from ..scan.projector_response import ProjectorResponse
from .targets import Surface, pixel_grid

# projector primaries' irradiance relative to white (white = the full lamp)
PRIMARY_IRRADIANCE = {"red": 0.45, "green": 0.55, "blue": 0.35}
CHANNEL = {"red": 0, "green": 1, "blue": 2}
SCENES = ("object", "background", "calibration")
"""What lies under the camera; each is a separate visit of the stage at every azimuth."""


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
    """Projector black level b relative to white (limits fringe contrast).  The linear
    projector (no ``projector_gamma``/``projector_lut``) has it on the fringes only; with a
    projector response it is the response's R(0), on every pattern."""
    # --- rig fidelity (issue 13): every effect off by default; see RIG_PROFILES in scan.py
    projector_gamma: float | None = None
    """Projector intensity response R(v) = b + (1 − b)·v^γ (unitless γ; real projectors
    1.8–2.6; b = ``fringe_black``) from the 8-bit drive level v ∈ [0, 1] to irradiance,
    applied to every projected pattern: fringes, gray, white, and the dark channels of the
    colours.  None (with no ``projector_lut``): the linear projector."""
    projector_lut: tuple[float, ...] | None = None
    """A measured projector response instead: relative irradiance at drive levels evenly
    spaced over [0, 1], non-decreasing, normalized to white = 1; its first entry is the black
    level (``fringe_black`` is then unused)."""
    psf: str = "gaussian"
    """Camera optics' point spread: ``"gaussian"``, or ``"airy"`` (a diffraction-limited lens,
    sized by the σ of its best-fitting Gaussian, σ ≈ 0.42 λN)."""
    psf_sigma_px: float = 0.0
    """σ of the camera optics' point spread in camera pixels (0 = sharp; real lenses 0.3–1 px),
    applied to the irradiance image before noise."""
    stage_zero_offset_deg: float = 0.0
    """Stage azimuth error common to every position (a mis-set zero), degrees."""
    stage_offset_sigma_deg: float = 0.0
    """Std of the stage's repeatable per-position azimuth error, degrees: drawn once per
    position (seeded by the scan seed and the nominal azimuth), the same at every visit."""
    stage_repeatability_deg: float = 0.0
    """Std of the stage's random azimuth error per visit, degrees: drawn anew for each scene
    (object, background, calibration plate) at each position."""
    polar_error_deg: float = 0.0
    """True polar angle minus the nominal ``polar_angle_deg`` (the manifest keeps the nominal),
    degrees."""
    lens_k1_per_mm2: float = 0.0
    """Radial distortion of the camera lens, mm⁻²: the object point at radius r (mm from the
    optical axis, on the reference plane) is imaged at radius r·(1 + k1·r²) (k1 > 0:
    pincushion, < 0: barrel).  5e-6 mm⁻² moves the corner of a 28 × 20 mm field (r = 17.2 mm)
    outward by 0.15 % (25 µm, half a pixel at 0.05 mm); 0 = none.  Applied to the irradiance
    before the PSF; the reconstruction does not model it (its heights and normals are where
    the camera saw them)."""
    interreflection_radius_mm: float = 0.0
    """One bounce of diffuse light between facing surfaces (a groove's walls), counted between
    points up to this distance apart, mm (``simulator/interreflection.py``: form factor
    cos θ cos θ' / (π r²) dA, no visibility test); 0 = off.  A wedge's walls are within ~1 mm."""
    plate_edge_target_mm: float = 0.0
    """Side (mm) of a dark square printed on the calibration plate, its edges 5° off the pixel
    axes (ISO 12233 slanted edges), for the camera PSF measured from the scan itself
    (``simulator/plate_target.py``; the manifest names its edge windows); 0 = a bare plate."""

    def __post_init__(self):
        problems = []
        if self.projector_gamma is not None and not (0.2 <= float(self.projector_gamma) <= 6.0):
            problems.append(f"projector_gamma {self.projector_gamma!r}: expected 0.2 <= γ <= 6")
        if self.projector_lut is not None:
            if self.projector_gamma is not None:
                problems.append("give projector_gamma or projector_lut, not both")
            try:
                lut = tuple(float(v) for v in self.projector_lut)
                object.__setattr__(self, "projector_lut", lut)
                self.projector_response()
            except (TypeError, ValueError) as e:
                problems.append(f"projector_lut: {e}")
        if self.psf not in ("gaussian", "airy"):
            problems.append(f"psf {self.psf!r}: expected 'gaussian' or 'airy'")
        if not (0.0 <= float(self.psf_sigma_px) <= 5.0):
            problems.append(f"psf_sigma_px {self.psf_sigma_px!r}: expected 0 <= σ <= 5 px")
        for name in ("stage_offset_sigma_deg", "stage_repeatability_deg"):
            if not float(getattr(self, name)) >= 0:
                problems.append(f"{name} {getattr(self, name)!r}: expected >= 0")
        if not (0 < self.polar_angle_deg + self.polar_error_deg < 90):
            problems.append(
                f"polar_error_deg {self.polar_error_deg!r}: the true polar angle "
                "must stay within (0°, 90°)"
            )
        if not abs(float(self.lens_k1_per_mm2)) <= 1e-3:
            problems.append(
                f"lens_k1_per_mm2 {self.lens_k1_per_mm2!r}: expected |k1| <= 1e-3 mm^-2"
            )
        if not 0 <= float(self.interreflection_radius_mm) <= 5.0:
            problems.append(
                f"interreflection_radius_mm {self.interreflection_radius_mm!r}: "
                "expected 0 <= r <= 5 mm"
            )
        if not float(self.plate_edge_target_mm) >= 0:
            problems.append(f"plate_edge_target_mm {self.plate_edge_target_mm!r}: expected >= 0")
        if problems:
            raise ValueError("Optics: " + "; ".join(problems))

    @property
    def has_projector_response(self) -> bool:
        return self.projector_gamma is not None or self.projector_lut is not None

    def projector_response(self) -> ProjectorResponse | None:
        """The projector's response model (None: the linear projector)."""
        if self.projector_lut is not None:
            n = len(self.projector_lut)
            return ProjectorResponse(
                "lut", levels=tuple(np.linspace(0.0, 1.0, n)), table=tuple(self.projector_lut)
            )
        if self.projector_gamma is not None:
            return ProjectorResponse("gamma", float(self.projector_gamma), float(self.fringe_black))
        return None

    @property
    def true_polar_angle_deg(self) -> float:
        return float(self.polar_angle_deg + self.polar_error_deg)

    @property
    def has_stage_error(self) -> bool:
        return bool(
            self.stage_zero_offset_deg
            or self.stage_offset_sigma_deg
            or self.stage_repeatability_deg
        )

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
    visit : {"object", "background", "calibration"}
        Which scene of the scan this is: the stage's random repeatability is drawn per
        visit (scene) and position.
    stage_seed : int, optional
        Seed of the stage's errors (default ``seed``); the scenes of one scan share it, so
        the repeatable per-position offsets are the same in all of them.
    """

    def __init__(
        self,
        scene: Surface,
        optics: Optics,
        seed: int = 0,
        gain: float | None = None,
        visit: str = "object",
        stage_seed: int | None = None,
    ):
        if visit not in SCENES:
            raise ValueError(f"visit {visit!r}: expected one of {', '.join(SCENES)}")
        self.scene = scene
        self.optics = optics
        self.seed = seed
        self.visit = visit
        self.stage_seed = seed if stage_seed is None else int(stage_seed)
        H, W = scene.height.shape
        self.shape = (H, W)
        self.x, self.y = pixel_grid(H, W, optics.pixel_pitch_mm)
        # the rig's true polar angle (the manifest records the nominal one)
        self.tan_theta = np.tan(np.radians(optics.true_polar_angle_deg))
        self.response = optics.projector_response()
        fp_rng = np.random.default_rng([seed, 991])
        self.dark = (
            optics.dark_level + optics.dark_fixed_pattern * fp_rng.standard_normal((H, W))
        ).astype(np.float32)
        self._cache_az: float | None = None
        self._cache: dict = {}
        self.sharp_print = None
        """A :class:`~.plate_target.PlateEdgeTarget` printed on this scene (its frames are
        rendered from the continuous scene around it), or None."""
        self.gain = gain if gain is not None else self.auto_gain()

    # --- geometry ------------------------------------------------------------------
    def stage_error_deg(self, azimuth_deg: float) -> float:
        """True minus nominal azimuth of this visit at a stage position, degrees.

        A common zero offset, plus a repeatable per-position offset (the same for every
        scene of the scan), plus this visit's random repeatability.
        """
        o = self.optics
        if not o.has_stage_error:
            return 0.0
        pos = int(round(float(azimuth_deg) * 1000.0)) % 360000
        err = float(o.stage_zero_offset_deg)
        if o.stage_offset_sigma_deg:
            err += o.stage_offset_sigma_deg * float(
                np.random.default_rng([self.stage_seed, 5107, pos]).standard_normal()
            )
        if o.stage_repeatability_deg:
            err += o.stage_repeatability_deg * float(
                np.random.default_rng(
                    [self.stage_seed, 5108, SCENES.index(self.visit), pos]
                ).standard_normal()
            )
        return err

    def true_azimuth_deg(self, azimuth_deg: float) -> float:
        """The azimuth the projector really has when the stage is sent to ``azimuth_deg``."""
        return float(azimuth_deg) + self.stage_error_deg(azimuth_deg)

    def _azimuth_terms(self, azimuth_deg: float) -> dict:
        """Per-azimuth shading, visibility, beam irradiance and fringe coordinate (cached).

        ``azimuth_deg`` is the nominal azimuth (the stage's target); the geometry is the
        true one (stage error, true polar angle).
        """
        if self._cache_az == azimuth_deg:
            return self._cache
        o, s = self.optics, self.scene
        nominal = azimuth_deg
        azimuth_deg = self.true_azimuth_deg(nominal)
        L = light_direction(o.true_polar_angle_deg, azimuth_deg)
        u = np.array([np.cos(np.radians(azimuth_deg)), np.sin(np.radians(azimuth_deg))])
        n = s.normals.astype(np.float64)
        vis = (
            cast_shadows(s.height, o.pixel_pitch_mm, L) if o.shadows else np.ones(self.shape, bool)
        )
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
        self._cache_az, self._cache = nominal, terms
        return terms

    def _beam_irradiance(self, bx, by, azimuth_deg):
        """Smooth radial falloff of the collimated beam about a centre offset from the axis."""
        o = self.optics
        if o.nonuniformity == 0:
            return np.ones(self.shape)
        # the beam centre rotates with the projector
        c = np.radians(azimuth_deg + 90.0)
        cx, cy = o.beam_offset_mm * np.cos(c), o.beam_offset_mm * np.sin(c)
        r2 = ((bx - cx) ** 2 + (by - cy) ** 2) / o.beam_radius_mm**2
        return 1.0 - o.nonuniformity * r2

    # --- light patterns ------------------------------------------------------------
    def _fringe_pattern(
        self, s: np.ndarray, period_mm: float, phase_rad: float, drive=None
    ) -> np.ndarray:
        """Projected 1-D sinusoid at fringe coordinate s: pixelated, quantized, blurred.

        ``drive`` (the projector driver's pre-compensation) maps the wanted pattern
        t ∈ [0, 1] to the drive level before quantization; with a projector response the
        drive levels then pass through it (per projector pixel, before the defocus).
        """
        o = self.optics
        lo, hi = float(s.min()), float(s.max())
        pad = 4 * o.projector_blur_mm + o.projector_pixel_mm + 1e-3
        step = min(
            period_mm / 64.0,
            (o.projector_pixel_mm or period_mm) / 8.0,
            (o.projector_blur_mm or period_mm) / 4.0,
        )
        grid = np.arange(lo - pad, hi + pad + step, step)
        sc = grid
        if o.projector_pixel_mm > 0:
            sc = (np.floor(grid / o.projector_pixel_mm) + 0.5) * o.projector_pixel_mm
        pat = 0.5 * (1.0 + np.cos(2 * np.pi * sc / period_mm + phase_rad))
        if drive is not None:
            pat = np.asarray(drive(pat), dtype=np.float64)
        if o.projector_levels:
            q = o.projector_levels - 1
            pat = np.round(pat * q) / q
        if self.response is not None:
            pat = self.response.irradiance(pat)
        if o.projector_blur_mm > 0:
            half = int(np.ceil(4 * o.projector_blur_mm / step))
            k = np.exp(-0.5 * (np.arange(-half, half + 1) * step / o.projector_blur_mm) ** 2)
            pat = np.convolve(np.pad(pat, half, mode="edge"), k / k.sum(), mode="valid")
        if self.response is None:
            pat = o.fringe_black + (1.0 - o.fringe_black) * pat
        return np.interp(s, grid, pat)

    def _drive_irradiance(self, level: float) -> float:
        """Relative irradiance of a uniform drive level (quantized to the projector's levels)."""
        o = self.optics
        v = float(np.clip(level, 0.0, 1.0))
        if o.projector_levels:
            v = round(v * (o.projector_levels - 1)) / (o.projector_levels - 1)
        if self.response is not None:
            return float(self.response.irradiance(v))
        return o.fringe_black + (1.0 - o.fringe_black) * v

    def irradiance(
        self,
        light: str,
        azimuth_deg: float | None = None,
        period_mm: float | None = None,
        phase_rad: float = 0.0,
        *,
        drive=None,
        level: float | None = None,
    ) -> np.ndarray:
        """Noise-free linear image (before gain and camera optics) for a projector setting.

        light: ``dark`` | ``white`` | ``red`` | ``green`` | ``blue`` | ``fringe`` | ``gray``
        (a uniform drive ``level`` in [0, 1]).  ``dark`` is no light at all (lens capped or
        lamp off).  ``drive``: the projector's pre-compensation of fringes (see
        :meth:`_fringe_pattern`).
        """
        if light == "dark":
            return np.zeros(self.shape)
        t = self._azimuth_terms(float(azimuth_deg))
        s = self.scene
        if light in CHANNEL:
            refl = s.albedo * s.tint[..., CHANNEL[light]]
            img = PRIMARY_IRRADIANCE[light] * t["beam"] * (refl * t["diffuse_cos"] + t["spec"])
            if self.response is not None:  # the other two primaries at their black level
                b = float(self.response.irradiance(0.0))
                for c, k in CHANNEL.items():
                    if c != light:
                        img = img + b * PRIMARY_IRRADIANCE[c] * t["beam"] * (
                            s.albedo * s.tint[..., k] * t["diffuse_cos"] + t["spec"]
                        )
            return img
        img = t["beam"] * (s.albedo * t["diffuse_cos"] + t["spec"])
        if light == "white":
            return img if self.response is None else img * float(self.response.irradiance(1.0))
        if light == "fringe":
            return img * self._fringe_pattern(t["s"], float(period_mm), phase_rad, drive)
        if light == "gray":
            if level is None:
                raise ValueError("gray light needs a drive level")
            return img * self._drive_irradiance(level)
        raise ValueError(f"unknown light setting {light!r}")

    def auto_gain(self, azimuths=None) -> float:
        """Exposure: the brightest white-light pixel over all azimuths at `exposure_target`."""
        o = self.optics
        if azimuths is None:
            azimuths = np.arange(0, 360, 30.0)
        peak = max(float(self.irradiance("white", a).max()) for a in azimuths)
        return (o.exposure_target - o.dark_level) / max(peak, 1e-6)

    # --- camera --------------------------------------------------------------------
    def camera_optics(self, linear: np.ndarray) -> np.ndarray:
        """The camera lens's point spread applied to an irradiance image (``psf_sigma_px``)."""
        o = self.optics
        if o.lens_k1_per_mm2:
            linear = self.distort(linear)
        if o.psf_sigma_px <= 0:
            return linear
        out = apply_psf(linear, o.psf, o.psf_sigma_px)
        if self.sharp_print is not None:
            from .plate_target import render_print

            out = render_print(
                linear, out, self.sharp_print, self._print_reflectance, o.psf, o.psf_sigma_px
            )
        return out

    def second_bounce(self, img: np.ndarray, light: str) -> np.ndarray:
        """``img`` plus one diffuse bounce between the scene's facing surfaces
        (``interreflection_radius_mm``; the operator is built once per scene, none for a flat
        one)."""
        from .interreflection import add_bounce, one_bounce_operator

        if not hasattr(self, "_bounce"):
            s = self.scene
            flat = float(np.ptp(s.height)) < 1e-9
            self._bounce = (
                None
                if flat
                else one_bounce_operator(
                    s.height,
                    s.normals,
                    self.optics.pixel_pitch_mm,
                    self.optics.interreflection_radius_mm,
                )
            )
        refl = self.scene.albedo
        if light in CHANNEL:
            refl = refl * self.scene.tint[..., CHANNEL[light]]
        return add_bounce(img, refl, self._bounce)

    def distort(self, img: np.ndarray) -> np.ndarray:
        """The image through the lens's radial distortion (:func:`.lens.radial_distortion`)."""
        from .lens import radial_distortion

        return radial_distortion(
            img, self.x, self.y, self.optics.lens_k1_per_mm2, self.optics.pixel_pitch_mm
        )

    def expose(self, linear: np.ndarray, frame_key) -> np.ndarray:
        """Camera: gain, flicker, offset, noise (averaged), response, quantization → uint."""
        o = self.optics
        rng = np.random.default_rng([self.seed, *_key_ints(frame_key)])
        flick = 1.0 + o.flicker * rng.standard_normal() if o.flicker else 1.0
        sig = self.gain * flick * linear + self.dark
        if o.noise_sigma > 0:
            sig = sig + (o.noise_sigma / np.sqrt(o.exposures_averaged)) * rng.standard_normal(
                self.shape
            )
        sig = np.clip(sig, 0.0, 1.0)
        if o.gamma:
            sig = sig ** (1.0 / o.gamma)
        fs = 2**o.bit_depth - 1
        counts = sig * fs
        if o.quantize:
            counts = np.round(counts)
        dtype = np.uint8 if o.bit_depth == 8 else np.uint16
        return counts.astype(dtype)

    def capture(
        self,
        light: str,
        azimuth_deg: float | None = None,
        period_mm: float | None = None,
        phase_rad: float = 0.0,
        frame_key=(),
        *,
        drive=None,
        level: float | None = None,
    ) -> np.ndarray:
        """One recorded frame for a projector setting (see :meth:`irradiance`): the irradiance
        through the camera optics, then the sensor (:meth:`expose`)."""
        img = self.irradiance(light, azimuth_deg, period_mm, phase_rad, drive=drive, level=level)
        if light != "dark":
            if self.optics.interreflection_radius_mm > 0:
                img = self.second_bounce(img, light)
            img = self.camera_optics(img)
        return self.expose(img, frame_key)

    def truth(self, azimuths) -> dict:
        """The rig's true geometry at ``azimuths`` (nominal, degrees), for truth/result.json."""
        return {
            "visit": self.visit,
            "azimuths_true_deg": [self.true_azimuth_deg(a) for a in azimuths],
            "polar_angle_true_deg": self.optics.true_polar_angle_deg,
        }


# --- camera optics ----------------------------------------------------------------------

AIRY_SIGMA_PER_LAMBDA_N = 0.42
"""σ of the Gaussian that best fits an Airy pattern, in units of λN (wavelength × f-number)."""


def _gaussian_taps(sigma_px: float) -> np.ndarray:
    """1-D Gaussian integrated over each pixel (exact flux: the taps sum to 1)."""
    from scipy.special import erf

    r = int(np.ceil(4.0 * sigma_px)) + 1
    edges = (np.arange(-r, r + 2) - 0.5) / (np.sqrt(2.0) * sigma_px)
    taps = 0.5 * np.diff(erf(edges))
    return taps / taps.sum()


def airy_intensity(r_px, sigma_px: float) -> np.ndarray:
    """Airy pattern [2 J1(v)/v]² (peak 1) at radius r (px), v = π r / (λN), λN = σ / 0.42."""
    from scipy.special import j1

    v = np.pi * np.asarray(r_px, dtype=np.float64) * AIRY_SIGMA_PER_LAMBDA_N / sigma_px
    with np.errstate(invalid="ignore", divide="ignore"):
        out = np.where(v > 1e-8, (2.0 * j1(v) / np.where(v > 1e-8, v, 1.0)) ** 2, 1.0)
    return out


def psf_kernel(kind: str, sigma_px: float, supersample: int = 9) -> np.ndarray:
    """The camera's point spread integrated over camera pixels: (2R+1, 2R+1), sum 1.

    ``gaussian``: the product of two pixel-integrated 1-D Gaussians.  ``airy``: the Airy
    pattern (sized so that its best-fitting Gaussian has ``sigma_px``) averaged over
    ``supersample``² points per pixel, out to its third dark ring, renormalized (the rings
    beyond hold ~2 % of the flux).
    """
    if kind == "gaussian":
        g = _gaussian_taps(sigma_px)
        return np.outer(g, g)
    if kind != "airy":
        raise ValueError(f"psf {kind!r}: expected 'gaussian' or 'airy'")
    lam_n = sigma_px / AIRY_SIGMA_PER_LAMBDA_N
    r = int(np.ceil(3.24 * lam_n)) + 1  # third zero of J1 at v = 10.17 → r = 3.24 λN
    sub = (np.arange(supersample) + 0.5) / supersample - 0.5
    c = np.arange(-r, r + 1)
    fine = (c[:, None] + sub[None, :]).reshape(-1)
    xx, yy = np.meshgrid(fine, fine)
    k = airy_intensity(np.hypot(xx, yy), sigma_px)
    k = k.reshape(2 * r + 1, supersample, 2 * r + 1, supersample).mean(axis=(1, 3))
    return k / k.sum()


def apply_psf(img: np.ndarray, kind: str, sigma_px: float) -> np.ndarray:
    """Convolve an (H, W) image with :func:`psf_kernel` (edges: nearest pixel repeated)."""
    from scipy import ndimage

    img = np.asarray(img, dtype=np.float64)
    if kind == "gaussian":
        g = _gaussian_taps(sigma_px)
        out = ndimage.correlate1d(img, g, axis=0, mode="nearest")
        return ndimage.correlate1d(out, g, axis=1, mode="nearest")
    return ndimage.convolve(img, psf_kernel(kind, sigma_px), mode="nearest")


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
