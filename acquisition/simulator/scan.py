"""Simulate a complete scan (format v1) with its ground truth."""

from __future__ import annotations

import shutil
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Callable

import numpy as np

from .. import __version__, safety
from ..capture.plan import Plan
from ..capture.sequence import build_sequence
from ..errors import ReliefscanError
from ..export.outputs import encode_unit, write_height, write_maps
from ..scan import Camera, Geometry, Response, ScanWriter
from ..scan.imageio import write_png
from .plate_target import PlateEdgeTarget
from .renderer import Optics, SimulatedRig
from .targets import TARGETS, background_plane, make_target, plate

ProgressFn = Callable[[int, int, str], None]

RIG_PROFILES: dict[str, dict] = {
    "ideal": {},
    "realistic": {
        "projector_gamma": 2.2,  # a typical uncorrected digital projector
        "fringe_black": 0.02,  # 2 % black level, on every pattern with the response on
        "psf": "gaussian",
        "psf_sigma_px": 0.7,  # a good lens at f/8 or so on a few-µm pixel
        "stage_offset_sigma_deg": 0.2,  # repeatable per-position error of a small stage
        "stage_repeatability_deg": 0.02,  # random per visit
        "polar_error_deg": 0.5,  # the projector mounted half a degree off its nominal θ
        "plate_edge_target_mm": 5.0,  # a slanted-edge square printed on the plate (PSF)
    },
}
"""Rig profiles: Optics settings on top of the defaults.  ``ideal`` is the paper's rig as
the simulator has always rendered it; ``realistic`` adds what real rigs add (issue 13):
a projector response, camera optics, stage error and a polar angle off the nominal, and a
calibration plate carrying a printed slanted edge to measure the camera's blur on."""


@dataclass(frozen=True)
class SimulationConfig:
    """What to simulate.  Defaults reproduce the paper's rig."""

    target: str = "mouseball"
    """Built-in target: mouseball | ballbearing | flat | tablet."""
    n_azimuths: int = 12
    """Projector azimuths, evenly spaced from 0° (the paper: 12, 30° apart)."""
    finest_period_mm: float = 0.6
    """Finest fringe period on the reference plane (the paper: about 0.6 mm)."""
    n_periods: int | None = None
    """Number of doubled periods; None = enough that the coarsest never wraps over the depth range."""
    nominal_step_deg: float = 90.0
    """Nominal phase step between the four fringe frames."""
    true_step_deg: float | None = None
    """Actual projected step (None = nominal); a wrong step exercises Carré's step independence."""
    n_dark: int = 16
    """Dark frames (averaged; their noise is common to every corrected frame, so take many)."""
    background_reflectance: float = 1.0
    """Reflectance of the white background (object rests on it; flat-field reference)."""
    calibration_height_mm: float = 2.0
    """Height of the flat phase-to-height calibration plate."""
    calibration_albedo: float = 0.7
    """Reflectance of the calibration plate."""
    color: bool = True
    """Render red, green, blue frames (and their backgrounds)."""
    fringes: bool = True
    """Render object, reference-plane and calibration fringe frames."""
    seed: int = 0
    """Seed of noise, flicker and the tablet's wedges."""
    image_shape: tuple[int, int] | None = None
    """Camera (rows, columns), centred on the target; None = the target's own field (target
    plus a 2 mm margin).  E.g. (2048, 2448) for a 5 Mpx camera."""
    tablet_size_mm: tuple[float, float] | None = None
    """Tablet (width along x, height along y) in mm; None = 24 × 16 (tablet target only)."""
    optics: Optics = field(default_factory=Optics)
    """Rig and camera effects."""
    rig_profile: str = "ideal"
    """The profile (``RIG_PROFILES``) the optics were built from: a record (``quick_config``
    and ``--rig-profile`` apply it; the optics fields say what was rendered)."""

    def __post_init__(self):
        if self.rig_profile not in RIG_PROFILES:
            raise ValueError(
                f"rig_profile {self.rig_profile!r}: expected one of {', '.join(RIG_PROFILES)}"
            )

    def to_dict(self) -> dict:
        return asdict(self)


def fringe_periods(cfg: SimulationConfig, max_height_mm: float, polar_deg: float) -> list[float]:
    """Doubled periods, finest first, until the coarsest phase difference cannot wrap.

    The phase difference against the reference plane is 2π h tanθ / p, so the
    coarsest period must exceed 2 h_max tanθ (with 20% margin) to stay in (−π, π].
    """
    if cfg.n_periods is not None:
        n = cfg.n_periods
    else:
        need = 2.0 * max_height_mm * np.tan(np.radians(polar_deg)) * 1.2
        n = 1
        while cfg.finest_period_mm * 2 ** (n - 1) < need:
            n += 1
    return [round(cfg.finest_period_mm * 2**k, 6) for k in range(n)]


def config_target(cfg: SimulationConfig):
    """The built-in target of a simulation config, at its pixel pitch and camera frame.

    Parameters
    ----------
    cfg : SimulationConfig
        Its target, optics' pixel pitch, background reflectance, seed, camera frame
        (``image_shape``) and tablet size.

    Returns
    -------
    Surface

    Raises
    ------
    ValueError
        An unknown target or a tablet size it does not take.
    """
    return make_target(
        cfg.target,
        cfg.optics.pixel_pitch_mm,
        cfg.background_reflectance,
        seed=cfg.seed + 7,
        shape=cfg.image_shape,
        tablet_size_mm=cfg.tablet_size_mm,
    )


def simulate(
    scan_dir: str | Path,
    cfg: SimulationConfig = SimulationConfig(),
    *,
    overwrite: bool = False,
    progress: ProgressFn | None = None,
    surface=None,
    truth_extra: Callable[[Path], None] | None = None,
    frame_format: str = "tiff",
) -> Path:
    """Render a scan of a built-in target into ``scan_dir`` (format v1) with ``truth/``.

    ``frame_format``: ``"tiff"`` (uncompressed, the default: mapped, not decoded, when read)
    or ``"png"``; the frames' values are the same either way.

    ``surface``: a :class:`~.targets.Surface` to render instead of ``cfg.target`` (e.g. a
    posed solid, :func:`.solid.posed_surface`); ``truth_extra(truth_folder)`` writes more
    truth files before the scan is renamed into place.

    The scan is assembled in a temporary sibling folder and renamed into place
    at the end, so an interrupted simulation never leaves a half scan under
    ``scan_dir``.

    Returns
    -------
    Path of the scan folder.

    Raises
    ------
    ReliefscanError
        Unknown target, or ``scan_dir`` exists and is not empty (without overwrite; with
        it, unless it is a simulated scan reliefscan wrote: :mod:`acquisition.safety`).
    """
    if surface is None and cfg.target not in TARGETS:
        raise ReliefscanError(
            f"unknown target {cfg.target!r}; expected one of {', '.join(TARGETS)}"
        )
    scan_dir = Path(scan_dir)
    # before any work; overwrite replaces only a simulated scan reliefscan wrote
    safety.check_output(scan_dir, kinds=("simulated-scan",), overwrite=overwrite)
    t0 = time.perf_counter()
    o = cfg.optics
    try:
        if surface is None:
            surface = config_target(cfg)
    except ValueError as e:
        raise ReliefscanError(f"simulation config: {e}") from None
    H, W = surface.height.shape
    azimuths = [round(360.0 * k / cfg.n_azimuths, 6) for k in range(cfg.n_azimuths)]
    rig, bg, cal = make_scenes(cfg, surface, azimuths)
    max_h = max(float(surface.height.max()), cfg.calibration_height_mm)
    periods = fringe_periods(cfg, max_h, o.polar_angle_deg)[::-1] if cfg.fringes else []

    geometry = Geometry(
        pixel_pitch_mm=o.pixel_pitch_mm,
        height=H,
        width=W,
        polar_angle_deg=o.polar_angle_deg,
        azimuths_deg=tuple(azimuths),
    )
    # the frames in the order of every scan (capture.sequence.build_sequence): four steps
    # (Carré's), darks under the object's light; the projected phase increases toward the
    # light: phase = 2π s / p with s along (cos φ, sin φ)
    plan = simulation_plan(cfg, azimuths, periods)
    captures = build_sequence(
        replace(
            plan,
            steps=4,
            cap_lens_for_darks=False,
            phase_step_deg=plan.nominal_step_deg
            if plan.phase_step_deg is None
            else plan.phase_step_deg,
        )
    )
    scenes = {"object": rig, "lens_capped": rig, "background": bg, "calibration": cal}
    response = (
        Response("gamma", float(o.gamma), None) if o.gamma else Response("linear", None, None)
    )
    camera = Camera(
        bit_depth=o.bit_depth, response=response, exposures_averaged=o.exposures_averaged
    )
    metadata = {
        "object": f"simulated {cfg.target}",
        "collection_number": "",
        "operator": "reliefscan simulator",
        "date": time.strftime("%Y-%m-%d"),
        "notes": f"reliefscan {__version__} simulate; settings in truth/result.json",
    }

    tmp = safety.prepare_partial(scan_dir, "simulated-scan")  # the marker is its first file
    try:
        writer = ScanWriter(
            tmp,
            geometry=geometry,
            camera=camera,
            background_reflectance=cfg.background_reflectance,
            phase_increases="toward_light" if periods else None,
            calibration_height_mm=cfg.calibration_height_mm if periods else None,
            calibration_edge_regions=(
                cal.sharp_print.regions() if periods and cal.sharp_print is not None else None
            ),
            metadata=metadata,
            frame_format=frame_format,
            # a simulation is rebuilt, not recovered: skip per-frame fsync
            fsync=False,
            journal_interval_s=5.0,
        )
        # one writer thread encodes frame i (PNG compression and file writes release the GIL) while frame
        # i + 1 renders; frames are added in plan order, so the scan is the same either way
        with writer, ThreadPoolExecutor(max_workers=1) as encoder:
            pending = None
            for i, cap in enumerate(captures):
                img = scenes[cap.scene].capture(
                    cap.light,
                    cap.azimuth_deg,
                    cap.period_mm,
                    cap.pattern.phase_rad,
                    frame_key=cap.key,
                )
                if pending is not None:
                    pending.result()
                pending = encoder.submit(writer.add_frame, img, cap.role, **cap.writer_args())
                if progress:
                    progress(i + 1, len(captures), cap.role)
            if pending is not None:
                pending.result()
        _write_truth(tmp / "truth", surface, cfg, (rig, bg, cal), periods, time.perf_counter() - t0)
        if truth_extra is not None:
            truth_extra(tmp / "truth")
        safety.replace_folder(tmp, scan_dir, ("simulated-scan",))
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return scan_dir


def simulation_plan(cfg: SimulationConfig, azimuths, periods) -> Plan:
    """The plan of a simulated scan: what ``simulate`` captures, and the default plan of the
    simulated rig (``reliefscan scan --rig sim:TARGET``), so that both take the same frames.

    ``azimuths`` and ``periods`` (coarse to fine) are the scan's.  The number of steps is left
    unset (four unless a user's plan on the simulated rig sets it), and so is the true phase
    step unless ``cfg.true_step_deg`` sets it (the nominal one).
    """
    return Plan(
        azimuths_deg=tuple(azimuths),
        n_dark=cfg.n_dark,
        colors=cfg.color,
        periods_mm=tuple(periods),
        nominal_step_deg=cfg.nominal_step_deg,
        phase_step_deg=cfg.true_step_deg,
        averaging=cfg.optics.exposures_averaged,
        calibration_plate=True,
        calibration_order="azimuth",
    )


def make_scenes(cfg: SimulationConfig, surface, azimuths) -> tuple[SimulatedRig, ...]:
    """The object, background and calibration-plate rigs of a scan, one exposure, one stage."""
    o = cfg.optics
    H, W = surface.height.shape
    rig = SimulatedRig(surface, o, seed=cfg.seed, visit="object", stage_seed=cfg.seed)
    rig.gain = rig.auto_gain(azimuths)
    rig.azimuths_used = list(azimuths)
    bg = SimulatedRig(
        background_plane((H, W), cfg.background_reflectance),
        o,
        seed=cfg.seed + 1,
        gain=rig.gain,
        visit="background",
        stage_seed=cfg.seed,
    )
    cal_plate = plate((H, W), cfg.calibration_height_mm, cfg.calibration_albedo)
    target, skipped = None, None
    if o.plate_edge_target_mm > 0:  # a slanted-edge square printed on the plate
        try:
            target = PlateEdgeTarget((H, W), o.pixel_pitch_mm, o.plate_edge_target_mm)
        except ValueError as e:  # a field too small (or too coarse) for it: a bare plate
            skipped = str(e)
    if target is not None:
        print_reflectance = target.pixel_reflectance()
        cal_plate = replace(
            cal_plate, albedo=(cal_plate.albedo * print_reflectance).astype(np.float32)
        )
    cal = SimulatedRig(
        cal_plate, o, seed=cfg.seed + 2, gain=rig.gain, visit="calibration", stage_seed=cfg.seed
    )
    if target is not None:
        cal.sharp_print, cal._print_reflectance = target, print_reflectance
    cal.print_skipped = skipped
    return rig, bg, cal


def rig_truth(cfg: SimulationConfig, scenes, azimuths) -> dict:
    """The true rig behind a simulated scan: what the manifest's nominal geometry misses."""
    o = cfg.optics
    resp = o.projector_response()
    per_visit = {r.visit: r.truth(azimuths)["azimuths_true_deg"] for r in scenes}
    return {
        "profile": cfg.rig_profile,
        "polar_angle_nominal_deg": o.polar_angle_deg,
        "polar_angle_true_deg": o.true_polar_angle_deg,
        "azimuths_nominal_deg": list(azimuths),
        "azimuths_true_deg": per_visit,
        "note": (
            "azimuths_true_deg per visit of the stage (object session, background with "
            "the reference plane, calibration plate); the manifest keeps the nominal "
            "geometry"
        ),
        "projector_response": resp.to_manifest()
        if resp is not None
        else {"type": "linear", "black_level_fringes_only": o.fringe_black},
        "projector_harmonic_ratio": {
            "B2/B1": resp.harmonic_ratio(2),
            "B3/B1": resp.harmonic_ratio(3),
        }
        if resp is not None
        else None,
        "camera_psf": {"kind": o.psf, "sigma_px": o.psf_sigma_px} if o.psf_sigma_px > 0 else None,
        "plate_edge_target": scenes[2].sharp_print.to_json()
        if scenes[2].sharp_print is not None
        else {"skipped": scenes[2].print_skipped}
        if getattr(scenes[2], "print_skipped", None)
        else None,
    }


def _write_truth(folder: Path, s, cfg: SimulationConfig, scenes, periods, seconds):
    folder.mkdir(parents=True, exist_ok=True)
    rig = scenes[0]
    mask = np.ones(s.height.shape, bool)
    result = {
        "kind": "truth",
        "software": {"name": "reliefscan", "version": __version__},
        "target": s.name,
        "brdf": {
            "model": "ward",
            "rho_L_object_mean": float(s.albedo[s.object_mask].mean())
            if s.object_mask.any()
            else None,
            "rho_s_object": float(s.rho_s[s.object_mask].max()) if s.object_mask.any() else 0.0,
            "beta": s.beta,
            "rho_L_map": "albedo.png",
            "note": "rho_L per pixel in albedo.png; rho_s and beta are the object's",
        },
        "object": s.info,
        "exposure_gain": rig.gain,
        "fringe_periods_mm": periods,
        "rig": rig_truth(cfg, scenes, rig.azimuths_used),
        "simulation": cfg.to_dict(),
        "timings_s": {"simulate": seconds},
    }
    write_maps(folder, s.normals, s.albedo, mask, result)
    write_height(folder, "height.tif", s.height, cfg.optics.pixel_pitch_mm)
    write_png(folder / "object_mask.png", np.where(s.object_mask, 255, 0).astype(np.uint8))
    # how many azimuths light each point (not in cast or attached shadow): where fewer
    # than three do, structured light cannot vote and photometric stereo is underdetermined
    lit = sum(
        (rig._azimuth_terms(a)["diffuse_cos"] > 0).astype(np.uint8) for a in rig.azimuths_used
    )
    write_png(folder / "lit_count.png", lit.astype(np.uint8))
    write_png(folder / "color.png", encode_unit(s.albedo[..., None] * s.tint))


def profile_optics(profile: str = "ideal", **overrides) -> Optics:
    """The Optics of a rig profile (``RIG_PROFILES``) with field overrides on top."""
    if profile not in RIG_PROFILES:
        raise ValueError(f"rig profile {profile!r}: expected one of {', '.join(RIG_PROFILES)}")
    return Optics(**{**RIG_PROFILES[profile], **overrides})


def quick_config(
    target: str, pitch_mm: float | None = None, *, profile: str = "ideal", **overrides
) -> SimulationConfig:
    """A config for a target with an optional pitch, a rig profile (``RIG_PROFILES``) and
    overrides of SimulationConfig/Optics fields (applied over the profile)."""
    optics_fields = set(Optics.__dataclass_fields__)
    o_over = {k: v for k, v in overrides.items() if k in optics_fields}
    c_over = {k: v for k, v in overrides.items() if k not in optics_fields}
    if pitch_mm is not None:
        o_over["pixel_pitch_mm"] = pitch_mm
    return replace(
        SimulationConfig(target=target, rig_profile=profile, **c_over),
        optics=profile_optics(profile, **o_over),
    )
