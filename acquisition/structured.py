"""Structured-light stage (paper Section 3B) over a scan, streamed per azimuth and period.

Per azimuth: for each period, coarsest first, Carré phase of the four reference-plane frames
(the step δ estimated there) and of the four object frames with the same δ; their wrapped
difference; hierarchical unwrapping over the periods (order errors → NaN); height =
c · Δφ_finest with c from the calibration object (or a stored calibration, or the geometry
as a fallback).  Then one height per pixel by the robust multi-azimuth rule of
:func:`kernels.structured_light.select_height`.

Only the four frames of one (azimuth, period) and the L phase differences of one azimuth
are in memory at a time.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from kernels.structured_light import (calibrate_height_per_radian, carre_phase,
                                      geometric_height_per_radian, phase_difference,
                                      select_height, unwrap_phase)

from .calibration import AzimuthCalibration, Calibration, CalibrationError
from .corrections import Corrector, release_freed_memory
from .errors import ReliefscanError
from .preflight import check_fringes
from .scanformat import Scan

ProgressFn = Callable[[str, int, int], None]


@dataclass(frozen=True)
class StructuredLightConfig:
    """Structured light: thresholds of the per-azimuth heights and of their selection."""

    enabled: bool = True
    """Run the stage when the scan has fringe and reference-plane frames."""
    min_modulation: float = 0.04
    """Finest-period fringe amplitude B (corrected units; a white Lambertian facing the light
    has mean 1) below which an azimuth's height is not used (cast shadows, grazing walls)."""
    min_relative_modulation: float = 0.15
    """…or below this fraction of the pixel's best azimuth."""
    order_tolerance_rad: float = math.pi / 2
    """Disagreement between a level and the coarser one's prediction that flags an order error."""
    min_agree: int = 3
    """Fewer agreeing azimuths than this → a hole."""
    tolerance_mm: float = 0.05
    """Azimuth heights farther than this from the weighted median are outliers."""


@dataclass(frozen=True)
class StructuredLightResult:
    height: np.ndarray  # (H, W) float32 mm, NaN in holes
    n_agree: np.ndarray  # (H, W) int32
    uncertainty: np.ndarray  # (H, W) float32 mm
    per_azimuth: list  # dicts of statistics
    calibration: Calibration | None
    calibration_source: str  # "scan" | "file" | "file+maps" | "geometry"
    reference_directions: tuple = ()  # AzimuthEstimate per azimuth (acquisition.geometry)


def _azimuth_phase(scan: Scan, corrector: Corrector, role: str, azimuth: float, periods,
                   steps: list | None, means: list | None = None):
    """Wrapped phases of one role at one azimuth for every period (coarsest first).

    ``steps``: the phase step per period (None: estimate from these frames).  ``means``:
    a list that receives (period, fringe mean, step) per period.
    """
    phases, mods, used_steps = [], [], []
    for i, p in enumerate(periods):
        frames = scan.select(role, azimuth_deg=azimuth, period_mm=p)
        if len(frames) != 4:
            raise ReliefscanError(f"{scan.path}: {role} at azimuth {azimuth}°, period {p} mm: "
                                  f"expected 4 frames, found {len(frames)}")
        stack = corrector.corrected_stack(frames)
        check_fringes(stack, frames, role, azimuth, p, StructuredLightConfig.min_modulation)
        res = carre_phase(stack, step_rad=None if steps is None else steps[i])
        phases.append(res.phase)
        mods.append(res.modulation)
        used_steps.append(res.step_rad)
        if means is not None:
            means.append((float(p), res.mean, float(res.step_rad)))
    return phases, mods, used_steps


def frame_groups(scan: Scan, self_calibrate: bool | None = None,
                 calibrate_only: bool = False, reference: bool = True) -> list:
    """The frame groups (four steps of one role, azimuth and period) in the order
    :func:`structured_light` (or, ``calibrate_only``, :func:`calibrate`) reads them, for
    :meth:`Corrector.prefetch`.  ``self_calibrate`` None: when the scan has calibration
    frames; ``reference=False``: the reference phases come from saved rig maps)."""
    if self_calibrate is None:
        self_calibrate = scan.has("calibration_fringe")
    if calibrate_only:
        periods = scan.periods("calibration_fringe")
        roles = ("reference_fringe", "calibration_fringe")
    else:
        periods = scan.periods("fringe")
        roles = ((("reference_fringe",) if reference else ()) + ("fringe",)
                 + (("calibration_fringe",) if self_calibrate else ()))
    groups = []
    for a in scan.geometry.azimuths_deg:
        for role in roles:
            for p in periods:
                groups.append((tuple(scan.select(role, azimuth_deg=a, period_mm=p)),
                               "background_white"))
    return groups


def _dphi_levels(obj_phases, ref_phases):
    return np.stack([phase_difference(o, r) for o, r in zip(obj_phases, ref_phases)])


def _calibration_scan_ok(scan: Scan) -> None:
    if not scan.has("calibration_fringe") or scan.calibration_height_mm is None:
        raise CalibrationError(f"{scan.path}: no calibration_fringe frames (or no "
                               "calibration_object.height_mm) to calibrate from")


def _azimuth_calibration(scan: Scan, corrector: Corrector, config: StructuredLightConfig,
                         azimuth: float, periods, ref, steps) -> AzimuthCalibration:
    """c of one azimuth from its calibration frames, given the reference phases and steps."""
    g = scan.geometry
    cal, mods, _ = _azimuth_phase(scan, corrector, "calibration_fringe", azimuth, periods, steps)
    un = unwrap_phase(_dphi_levels(cal, ref), periods, tolerance_rad=config.order_tolerance_rad)
    ok = np.isfinite(un.unwrapped) & (mods[-1] >= config.min_modulation)
    c, spread = calibrate_height_per_radian(un.unwrapped, scan.calibration_height_mm, ok)
    geo = geometric_height_per_radian(periods[-1], g.polar_angle_deg, scan.phase_increases)
    return AzimuthCalibration(azimuth_deg=float(azimuth), height_per_radian_mm=float(c),
                              geometric_height_per_radian_mm=float(geo),
                              relative_difference=float((c - geo) / geo),
                              spread_mm_per_radian=float(spread), pixels=int(ok.sum()))


def _calibration(scan: Scan, periods, azimuths) -> Calibration:
    g = scan.geometry
    return Calibration(polar_angle_deg=g.polar_angle_deg, pixel_pitch_mm=g.pixel_pitch_mm,
                       finest_period_mm=float(periods[-1]), phase_increases=scan.phase_increases,
                       known_height_mm=float(scan.calibration_height_mm), azimuths=tuple(azimuths),
                       source_scan=str(scan.path), projector=scan.projector_response)


def calibrate(scan: Scan, corrector: Corrector, config: StructuredLightConfig = StructuredLightConfig(),
              progress: ProgressFn | None = None) -> Calibration:
    """Phase-to-height constants per azimuth from the scan's calibration object frames."""
    _calibration_scan_ok(scan)
    periods = scan.periods("calibration_fringe")
    azimuths = scan.geometry.azimuths_deg
    corrector.prefetch(frame_groups(scan, calibrate_only=True))
    out = []
    for k, a in enumerate(azimuths):
        ref, _, steps = _azimuth_phase(scan, corrector, "reference_fringe", a, periods, None)
        out.append(_azimuth_calibration(scan, corrector, config, a, periods, ref, steps))
        if progress:
            progress("calibration", k + 1, len(azimuths))
    return _calibration(scan, periods, out)


def structured_light(scan: Scan, corrector: Corrector,
                     config: StructuredLightConfig = StructuredLightConfig(),
                     calibration: Calibration | None = None,
                     progress: ProgressFn | None = None,
                     on_azimuth: Callable[[int, list], None] | None = None,
                     light_geometry=None) -> StructuredLightResult:
    """Per-azimuth heights and the selected structured-light height of a scan.

    ``on_azimuth(k, means)`` receives, after azimuth k, its object frames' fringe means
    as (period, mean (H, W), step) — the photometric stage averages them in.
    ``light_geometry`` (a :class:`~acquisition.geometry.LightGeometryConfig`, optional):
    measure each azimuth's true φ and fringe period from its reference-plane phase
    (``reference_directions``); the geometric phase-to-height fallback then uses the
    measured period.
    """
    from .geometry import measure_azimuth
    directions = []
    g = scan.geometry
    periods = scan.periods("fringe")
    if not scan.has("reference_fringe"):
        raise ReliefscanError(f"{scan.path}: fringe frames without reference_fringe frames")
    # a scan with its own calibration object is calibrated in the same pass over the
    # azimuths, from the reference phases computed for the object anyway (read once)
    self_calibrate = calibration is None and scan.has("calibration_fringe")
    if self_calibrate:
        _calibration_scan_ok(scan)
        source = "scan"
    elif calibration is not None:
        calibration.check_fits(g, periods[-1], scan.phase_increases, str(scan.path))
        source = "file"
        if calibration.maps is not None:
            calibration.maps.check_fits(g, periods, str(scan.path))
            source = "file+maps"
    else:
        source = "geometry"
    own: list[AzimuthCalibration] = []
    A, H, W = len(g.azimuths_deg), g.height, g.width
    heights = np.full((A, H, W), np.nan, np.float32)
    weights = np.zeros((A, H, W), np.float32)
    stats = []
    for k, a in enumerate(g.azimuths_deg):
        t = time.perf_counter()
        if source == "file+maps":  # the rig's saved reference phases: no frames read
            ref, steps = calibration.maps.reference_phases(a)
        else:
            ref, _, steps = _azimuth_phase(scan, corrector, "reference_fringe", a, periods, None)
        if light_geometry is not None and light_geometry.measure:
            directions.append(measure_azimuth(ref, periods, g.pixel_pitch_mm,
                                              scan.phase_increases, a, light_geometry.stride,
                                              light_geometry.max_samples))
        means: list | None = [] if on_azimuth is not None else None
        obj, mods, _ = _azimuth_phase(scan, corrector, "fringe", a, periods, steps, means)
        if on_azimuth is not None:
            on_azimuth(k, means)
            del means
        un = unwrap_phase(_dphi_levels(obj, ref), periods, tolerance_rad=config.order_tolerance_rad)
        if self_calibrate:
            own.append(_azimuth_calibration(scan, corrector, config, a, periods, ref, steps))
            c = own[-1].height_per_radian_mm
        elif calibration is not None:
            c = calibration.constant(a)
        else:  # the nominal θ, and the finest period as measured on the reference plane
            d = directions[-1] if directions else None
            p_fine = periods[-1] * d.period_scale if d is not None else periods[-1]
            c = geometric_height_per_radian(p_fine, g.polar_angle_deg, scan.phase_increases)
        mod = np.nan_to_num(mods[-1], nan=0.0)
        lit = mod >= config.min_modulation
        h = np.where(lit, c * un.unwrapped, np.nan).astype(np.float32)
        heights[k] = h
        weights[k] = np.where(np.isfinite(h), mod, 0.0)
        stats.append({"azimuth_deg": float(a), "height_per_radian_mm": float(c),
                      "phase_steps_deg": [float(np.degrees(s)) for s in steps],
                      "modulated_fraction": float(lit.mean()),
                      "order_error_fraction_of_modulated": float(un.order_error[lit].mean())
                      if lit.any() else 0.0,
                      "valid_fraction": float(np.isfinite(h).mean()),
                      "seconds": time.perf_counter() - t})
        release_freed_memory()  # this azimuth's temporaries, some freed on reader threads
        if progress:
            progress("structured light", k + 1, A)
    if self_calibrate:
        calibration = _calibration(scan, periods, own)
    sel = select_height(heights, weights, min_agree=config.min_agree,
                        tolerance_mm=config.tolerance_mm,
                        min_relative_modulation=config.min_relative_modulation)
    return StructuredLightResult(sel.height, sel.n_agree, sel.uncertainty, stats, calibration, source,
                                 tuple(directions) if all(directions) else ())


def save_rig_maps(scan: Scan, corrector: Corrector, calibration: Calibration, path,
                  progress: ProgressFn | None = None) -> Calibration:
    """Save ``calibration`` at ``path`` with the rig's maps measured on ``scan``.

    The maps (see :class:`acquisition.calibration.RigMaps`): per azimuth and fringe period
    the reference-plane phase and Carré step, exactly as :func:`structured_light` computes
    them from the reference frames, and the flat-field of every background role.  They go
    to ``<path stem>.maps/`` beside the JSON (written under a temporary name, then renamed).

    Returns the calibration with its maps.
    """
    import shutil
    from pathlib import Path

    from .calibration import RigMaps

    path = Path(path)
    g = scan.geometry
    periods = scan.periods("fringe")
    if not scan.has("reference_fringe"):
        raise ReliefscanError(f"{scan.path}: no reference_fringe frames to measure rig maps from")
    from . import safety
    folder = path.parent / f"{path.stem}.maps"
    inputs = safety.scan_inputs(scan)
    safety.check_file_output(path, inputs, what="calibration file")
    # an existing maps folder is replaced only if reliefscan wrote it (kind rig-maps)
    safety.check_output(folder, inputs, kinds=("rig-maps",), overwrite=True)
    tmp = safety.prepare_partial(folder, "rig-maps")
    backgrounds = [r for r in ("background_white", "background_red", "background_green",
                               "background_blue") if scan.has(r)]
    corrector.prefetch(grp for grp in frame_groups(scan, False)
                       if grp[0][0].role == "reference_fringe")
    reference, flats = [], []
    try:
        for k, a in enumerate(g.azimuths_deg):
            fl = {}
            for role in backgrounds:
                name = f"flat_{role}_az{k:02d}.npy"
                np.save(tmp / name, corrector.flat(role, a))
                fl[role] = name
            flats.append(fl)
            ref, _, steps = _azimuth_phase(scan, corrector, "reference_fringe", a, periods, None)
            entries = []
            for i, (phase, step) in enumerate(zip(ref, steps)):
                name = f"reference_phase_az{k:02d}_p{i}.npy"
                np.save(tmp / name, np.ascontiguousarray(phase, np.float32))
                entries.append((float(step), name))
            reference.append(tuple(entries))
            if progress:
                progress("rig maps", k + 1, len(g.azimuths_deg))
        safety.replace_folder(tmp, folder, ("rig-maps",))
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    maps = RigMaps(folder=folder, shape=g.shape, azimuths_deg=tuple(float(a) for a in g.azimuths_deg),
                   periods_mm=tuple(float(p) for p in periods), reference=tuple(reference),
                   flats=tuple(flats))
    from dataclasses import replace
    cal = replace(calibration, maps=maps)
    cal.save(path)
    return cal
