"""Structured-light stage (paper Section 3B) over a scan, streamed per azimuth and period.

Per azimuth: for each period, coarsest first, the phase of the N reference-plane frames (the
chosen estimator; the steps actually projected measured on the same frames and reported) and of
the N object frames with the same step; at the finest period the phase error that the reference
plane shows as a function of the wrapped phase is estimated and removed from the reference's,
the object's and the calibration plate's phases (issue 13, ``compensation``); their wrapped
difference; hierarchical unwrapping over the periods (order errors → NaN); height =
c · Δφ_finest with c from the calibration object (or a stored calibration, or the geometry as
a fallback).  Then one height per pixel by the robust multi-azimuth rule of
:func:`kernels.structured_light.select_height`.

Only the N frames of one (azimuth, period) and the L phase differences of one azimuth are in
memory at a time.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace
from typing import Callable

import numpy as np

from kernels.structured_light import (
    DEFAULT_ESTIMATOR,
    ESTIMATORS,
    calibrate_height_per_radian,
    geometric_height_per_radian,
    select_height,
    unwrap_phase,
)

from ..errors import ReliefscanError
from ..scan import Scan
from .calibration import AzimuthCalibration, Calibration, CalibrationError
from .corrections import Corrector, release_freed_memory
from .fringe_phases import _dphi_levels, _maps_reference, _reference, _role_phases, _RolePhases
from .preflight import ChecksConfig
from .structured_light_report import AzimuthReport, step_report

ProgressFn = Callable[[str, int, int], None]


@dataclass(frozen=True)
class StructuredLightConfig:
    """Structured light: the phase estimator, the compensation of the phase error, and the
    thresholds of the per-azimuth heights and of their selection."""

    enabled: bool = True
    """Run the stage when the scan has fringe and reference-plane frames."""
    estimator: str = DEFAULT_ESTIMATOR
    """Phase estimator: "lsq" (N-step least squares with the nominal step: for four 90° frames
    the textbook 4-step formula; the most accurate on the real board and on the simulator),
    "four_step" (that formula; four 90° frames only) or "carre" (the paper's Eq. 6, for an
    unknown step; 20-30x the phase error on real frames with a projector's second harmonic)."""
    compensation: bool = True
    """Estimate the finest period's phase error as a function of the wrapped phase on the
    reference plane, per azimuth, and remove it from the reference, object and calibration
    phases before unwrapping (a nonlinear projector's harmonic ripple)."""
    step_tolerance_deg: float = 2.0
    """A phase step measured on the reference-plane frames farther than this from the nominal
    step (or a frame that far from its nominal phase) is reported in result.json
    (``structured_light.step_warnings``)."""
    fringe_mean_max_ripple: float = 0.003
    """The fringe frames' means join the photometric images only where their relative ripple
    against the white frame, as a function of the phase (after its correction), is at most
    this RMS."""
    min_modulation: float = 0.04
    """Finest-period fringe amplitude B (corrected units; a white Lambertian facing the light
    has mean 1) below which an azimuth's height is not used (cast shadows, grazing walls)."""
    min_relative_modulation: float = 0.15
    """…or below this fraction of the pixel's best azimuth."""
    order_tolerance_rad: float = math.pi / 2
    """Disagreement between a level and the coarser one's prediction that flags an order error."""
    coarse_fallback_levels: int = 2
    """Where an azimuth's finest period is unmodulated (under ``min_modulation``) but a
    coarser one, at most this many periods coarser, is modulated and unwrapped, take that
    azimuth's height from the finest such period (2^d times the noise d periods down,
    weighted as its modulation over the period ratio) instead of leaving it out: a camera's
    blur flattens the finest fringes first, on steep flanks where they are compressed.  Only
    at pixels where some azimuth's finest period gave a height (not a silhouette's outermost
    pixels, mixed with the background).  0: off (the finest period or nothing)."""
    min_agree: int = 3
    """Fewer agreeing azimuths than this → a hole."""
    tolerance_mm: float = 0.05
    """Azimuth heights farther than this from the weighted median are outliers."""

    def check(self) -> None:
        if self.estimator not in ESTIMATORS:
            raise ReliefscanError(
                f"structured.estimator {self.estimator!r}: expected one of {', '.join(ESTIMATORS)}"
            )
        if not (math.isfinite(self.step_tolerance_deg) and self.step_tolerance_deg > 0):
            raise ReliefscanError(
                f"structured.step_tolerance_deg {self.step_tolerance_deg!r}: expected > 0"
            )
        if not (isinstance(self.coarse_fallback_levels, int) and self.coarse_fallback_levels >= 0):
            raise ReliefscanError(
                f"structured.coarse_fallback_levels {self.coarse_fallback_levels!r}: expected "
                "an integer >= 0"
            )
        if not (math.isfinite(self.fringe_mean_max_ripple) and self.fringe_mean_max_ripple >= 0):
            raise ReliefscanError(
                f"structured.fringe_mean_max_ripple {self.fringe_mean_max_ripple!r}: expected >= 0"
            )


@dataclass(frozen=True)
class StructuredLightResult:
    height: np.ndarray  # (H, W) float32 mm, NaN in holes
    n_agree: np.ndarray  # (H, W) int32
    uncertainty: np.ndarray  # (H, W) float32 mm
    per_azimuth: tuple  # AzimuthReport per azimuth (structured_light_report)
    calibration: Calibration | None
    calibration_source: str  # "scan" | "file" | "file+maps" | "geometry"
    step_warnings: list = field(default_factory=list)
    estimator: str = DEFAULT_ESTIMATOR
    reference_directions: tuple = ()  # AzimuthEstimate per azimuth (acquisition.reconstruction.geometry)


def frame_groups(
    scan: Scan,
    self_calibrate: bool | None = None,
    calibrate_only: bool = False,
    reference: bool = True,
) -> list:
    """The frame groups (the N steps of one role, azimuth and period) in the order
    :func:`structured_light` (or, ``calibrate_only``,
    :func:`~acquisition.reconstruction.rig_maps.calibrate`) reads them, for
    :meth:`Corrector.prefetch`.  ``self_calibrate`` None: when the scan has calibration
    frames; ``reference=False``: the reference phases come from saved rig maps)."""
    if self_calibrate is None:
        self_calibrate = scan.has("calibration_fringe")
    if calibrate_only:
        periods = scan.periods("calibration_fringe")
        roles = ("reference_fringe", "calibration_fringe")
    else:
        periods = scan.periods("fringe")
        roles = (
            (("reference_fringe",) if reference else ())
            + ("fringe",)
            + (("calibration_fringe",) if self_calibrate else ())
        )
    groups = []
    for a in scan.geometry.azimuths_deg:
        for role in roles:
            for p in periods:
                groups.append(
                    (tuple(scan.select(role, azimuth_deg=a, period_mm=p)), "background_white")
                )
    return groups


def _calibration_scan_ok(scan: Scan) -> None:
    if not scan.has("calibration_fringe") or scan.calibration_height_mm is None:
        raise CalibrationError(
            f"{scan.path}: no calibration_fringe frames (or no "
            "calibration_object.height_mm) to calibrate from"
        )


def _azimuth_calibration(
    scan: Scan,
    corrector: Corrector,
    config: StructuredLightConfig,
    azimuth: float,
    periods,
    ref: _RolePhases,
    comps,
    checks: ChecksConfig | None = None,
) -> AzimuthCalibration:
    """c of one azimuth from its calibration frames, given the reference phases and steps."""
    g = scan.geometry
    cal = _role_phases(
        scan,
        corrector,
        config,
        "calibration_fringe",
        azimuth,
        periods,
        steps=ref.steps,
        comps=comps,
        checks=checks,
    )
    un = unwrap_phase(
        _dphi_levels(cal.phases, ref.phases), periods, tolerance_rad=config.order_tolerance_rad
    )
    ok = np.isfinite(un.unwrapped) & (np.nan_to_num(cal.modulation[-1]) >= config.min_modulation)
    c, spread = calibrate_height_per_radian(un.unwrapped, scan.calibration_height_mm, ok)
    geo = geometric_height_per_radian(periods[-1], g.polar_angle_deg, scan.phase_increases)
    return AzimuthCalibration(
        azimuth_deg=float(azimuth),
        height_per_radian_mm=float(c),
        geometric_height_per_radian_mm=float(geo),
        relative_difference=float((c - geo) / geo),
        spread_mm_per_radian=float(spread),
        pixels=int(ok.sum()),
    )


def _calibration(scan: Scan, periods, azimuths) -> Calibration:
    g = scan.geometry
    return Calibration(
        polar_angle_deg=g.polar_angle_deg,
        pixel_pitch_mm=g.pixel_pitch_mm,
        finest_period_mm=float(periods[-1]),
        phase_increases=scan.phase_increases,
        known_height_mm=float(scan.calibration_height_mm),
        azimuths=tuple(azimuths),
        source_scan=str(scan.path),
        projector=scan.projector_response,
    )


def structured_light(
    scan: Scan,
    corrector: Corrector,
    config: StructuredLightConfig = StructuredLightConfig(),
    calibration: Calibration | None = None,
    progress: ProgressFn | None = None,
    on_azimuth: Callable[[int, list], None] | None = None,
    recorder=None,
    light_geometry=None,
    checks: ChecksConfig | None = None,
) -> StructuredLightResult:
    """Per-azimuth heights and the selected structured-light height of a scan.

    ``on_azimuth(k, means)`` receives, after azimuth k, its object frames' fringe means as
    :class:`FringeMean` per period — the photometric stage averages them in.  ``recorder``
    (:mod:`acquisition.export.recording`, default off: nothing is converted) gets, per azimuth and
    period, the wrapped object and reference phases and their difference, and per azimuth the
    unwrapped phase difference, the finest modulation, the order errors, the height, the
    period each height came from (``height_source``, the coarse fallback) and the phase-error
    curve.  ``light_geometry``
    (a :class:`~acquisition.reconstruction.geometry.LightGeometryConfig`, optional): measure
    each azimuth's true φ and fringe period from its reference-plane phase
    (``reference_directions``); the geometric phase-to-height fallback then uses the measured
    period.  ``checks`` (:class:`~acquisition.reconstruction.preflight.ChecksConfig`, the run's; default
    thresholds when None): every group of fringe frames read must reach ``config.min_modulation``
    on ``checks.min_modulated_fraction`` of its pixels, or the run is refused naming it.
    """
    from ..export.recording import OFF
    from .geometry import measure_azimuth

    directions = []
    rr = recorder if recorder is not None else OFF
    config.check()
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
    warnings: list = []
    n_fine = np.zeros((H, W), np.uint8)  # azimuths whose finest period gave a height
    for k, a in enumerate(g.azimuths_deg):
        t = time.perf_counter()
        if source == "file+maps":  # the rig's saved reference phases: no frames read
            ref, comps, comp_report, curve = _maps_reference(scan, config, calibration, a, periods)
        else:
            ref, comps, comp_report, curve = _reference(
                scan, corrector, config, a, periods, checks=checks
            )
        if light_geometry is not None and light_geometry.measure:
            directions.append(
                measure_azimuth(
                    ref.phases,
                    periods,
                    g.pixel_pitch_mm,
                    scan.phase_increases,
                    a,
                    light_geometry.stride,
                    light_geometry.max_samples,
                )
            )
        obj = _role_phases(
            scan,
            corrector,
            config,
            "fringe",
            a,
            periods,
            steps=ref.steps,
            comps=comps,
            measure_steps=source == "file+maps",
            want_means=on_azimuth is not None,
            all_modulations=rr.enabled,
            coarse_modulations=config.coarse_fallback_levels,
            checks=checks,
        )
        if on_azimuth is not None:
            on_azimuth(k, [m for m in obj.means if m is not None])
        dphi = _dphi_levels(obj.phases, ref.phases)
        un = unwrap_phase(dphi, periods, tolerance_rad=config.order_tolerance_rad)
        if self_calibrate:
            own.append(
                _azimuth_calibration(scan, corrector, config, a, periods, ref, comps, checks)
            )
            c = own[-1].height_per_radian_mm
        elif calibration is not None:
            c = calibration.constant(a)
        else:  # the nominal θ, and the finest period as measured on the reference plane
            d = directions[-1] if directions else None
            p_fine = periods[-1] * d.period_scale if d is not None else periods[-1]
            c = geometric_height_per_radian(p_fine, g.polar_angle_deg, scan.phase_increases)
        mod = np.nan_to_num(obj.modulation[-1], nan=0.0)
        lit = mod >= config.min_modulation
        h = np.where(lit, c * un.unwrapped, np.nan).astype(np.float32)
        w = np.where(np.isfinite(h), mod, 0.0).astype(np.float32)
        coarse = None
        if config.coarse_fallback_levels > 0 and len(periods) >= 2:
            n_fine += np.isfinite(h)
            coarse = _coarse_fallback(h, w, lit, dphi, obj.modulation, periods, c, config)
        heights[k] = h
        weights[k] = w
        if rr.enabled:
            _record_azimuth(rr, a, periods, ref, obj, dphi, un, mod, h, curve, coarse)
        stats.append(
            AzimuthReport(
                azimuth_deg=float(a),
                height_per_radian_mm=float(c),
                estimator=config.estimator,
                phase_steps_deg=[float(np.degrees(s)) for s in ref.steps],
                steps=step_report(a, periods, ref, obj, scan, config, warnings),
                phase_compensation=comp_report,
                modulated_fraction=float(lit.mean()),
                order_error_fraction_of_modulated=float(un.order_error[lit].mean())
                if lit.any()
                else 0.0,
                valid_fraction=float(np.isfinite(h).mean()),
                coarse_fallback_fraction=None if coarse is None else float((coarse > 0).mean()),
                seconds=time.perf_counter() - t,
            )
        )
        del ref, obj, dphi, un
        release_freed_memory()  # this azimuth's temporaries, some freed on reader threads
        if progress:
            progress("structured light", k + 1, A)
    if config.coarse_fallback_levels > 0:
        # a pixel no azimuth measured at the finest period (a silhouette's outermost pixel,
        # mixed with the background far below) gets no coarse height either
        unanchored = n_fine == 0
        heights[:, unanchored] = np.nan
        weights[:, unanchored] = 0.0
    if self_calibrate:
        calibration = _calibration(scan, periods, own)
    if (
        light_geometry is not None
        and light_geometry.object_visit
        and directions
        and all(directions)
    ):  # the stage's repeatability between the two visits
        from .geometry import correct_object_visit

        directions, visit = correct_object_visit(
            heights,
            directions,
            [st.height_per_radian_mm for st in stats],
            periods[-1],
            g.pixel_pitch_mm,
            scan.phase_increases,
            light_geometry.visit_max_samples,
        )
        for i, v in enumerate(visit or ()):
            stats[i] = replace(stats[i], object_visit=v)
    sel = select_height(
        heights,
        weights,
        min_agree=config.min_agree,
        tolerance_mm=config.tolerance_mm,
        min_relative_modulation=config.min_relative_modulation,
    )
    return StructuredLightResult(
        sel.height,
        sel.n_agree,
        sel.uncertainty,
        tuple(stats),
        calibration,
        source,
        warnings,
        config.estimator,
        tuple(directions) if all(directions) else (),
    )


def _coarse_fallback(h, w, lit, dphi, modulations, periods, c, config) -> np.ndarray:
    """In place: where the finest period is unmodulated (``~lit``), the height of the finest
    coarser period that is modulated (at least ``min_modulation``) and unwrapped without an
    order error — its unwrapped phase difference times the period ratio to the finest, times
    c — down to ``config.coarse_fallback_levels`` periods coarser; its weight in ``w`` is its
    modulation over that ratio (the height's noise grows with it).  Pixels whose finest
    period is modulated but in order error are left out (a wrong order there is more likely
    than blur).  Returns the number of levels down each pixel's height came from (0: the
    finest or none)."""
    down = np.zeros(h.shape, np.uint8)
    todo = ~lit
    n = len(periods)
    for d in range(1, min(int(config.coarse_fallback_levels), n - 1) + 1):
        i = n - 1 - d  # the level (coarsest first) d periods coarser than the finest
        if not todo.any():
            break
        mod = np.nan_to_num(modulations[i], nan=0.0)
        modulated = mod >= config.min_modulation
        idx = np.flatnonzero(todo & modulated)
        if idx.size:  # unwrap those pixels only: levels 0..i, as an (i + 1, 1, n) stack
            sub = dphi[: i + 1].reshape(i + 1, -1)[:, idx][:, None, :]
            level = unwrap_phase(
                sub, periods[: i + 1], tolerance_rad=config.order_tolerance_rad
            ).unwrapped[0]
            ok = np.isfinite(level)
            idx, level = idx[ok], level[ok]
            ratio = float(periods[i]) / float(periods[-1])
            h.reshape(-1)[idx] = (c * ratio) * level
            w.reshape(-1)[idx] = mod.reshape(-1)[idx] / ratio
            down.reshape(-1)[idx] = d
        todo &= ~modulated  # filled, or a modulated level in order error: stop there
    return down


def _record_azimuth(
    rr, azimuth, periods, ref, obj, dphi, un, mod, height, curve, coarse=None
) -> None:
    """Per azimuth and period: the wrapped object and reference phases, their difference, its
    unwrapped value at that level and the object's modulation; per azimuth the finest
    unwrapped difference, the order errors, the height and the phase-error curve."""
    base = f"structured_light/az_{round(azimuth):03d}"
    ratios = [1.0] + [periods[i - 1] / periods[i] for i in range(1, len(periods))]
    prev = None
    for i, p in enumerate(periods):
        lvl = f"{base}/p{p:.3f}"
        rr.image(f"{lvl}/object_phase", obj.phases[i])
        rr.image(f"{lvl}/reference_phase", ref.phases[i])
        rr.image(f"{lvl}/wrapped_difference", dphi[i])
        # the hierarchical unwrapping's value at this level (the kernel keeps only the finest)
        if prev is None:
            level = np.angle(np.exp(1j * dphi[i])).astype(np.float32)
        else:
            order = np.round((ratios[i] * prev - dphi[i]) / (2 * np.pi))
            level = (dphi[i] + 2 * np.pi * order).astype(np.float32)
        rr.image(f"{lvl}/unwrapped_difference", level)
        prev = level
        if obj.modulation[i] is not None:
            rr.image(f"{lvl}/modulation", obj.modulation[i])
    rr.image(f"{base}/unwrapped", un.unwrapped)
    rr.image(f"{base}/modulation", mod)
    rr.segmentation(f"{base}/order_error", un.order_error)
    rr.depth(f"{base}/height", height)
    if coarse is not None:  # 0: the finest period's height (or none), d: d periods coarser
        rr.segmentation(f"{base}/height_source", coarse)
    if curve is not None:
        t = np.linspace(-math.pi, math.pi, 257)
        rr.curve(f"{base}/phase_error_curve", t, curve(t))
