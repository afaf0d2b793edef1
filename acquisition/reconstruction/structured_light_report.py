"""The structured-light stage's report (``result.json``'s ``structured_light``): typed, frozen
per-azimuth figures (:class:`AzimuthReport`) and the stage's summary
(:class:`StructuredLightReport`), each with ``to_json()`` giving the file's keys."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from ..scan import Scan
from .fringe_phases import STEP_CHECK_MIN_PERIODS, _RolePhases
from .report_json import fields_json

if TYPE_CHECKING:
    from .structured_light import StructuredLightConfig, StructuredLightResult

__all__ = ["AzimuthReport", "StructuredLightReport", "structured_light_report"]


@dataclass(frozen=True)
class AzimuthReport:
    """One azimuth's figures (an item of ``structured_light.per_azimuth``)."""

    azimuth_deg: float
    height_per_radian_mm: float
    """c of this azimuth (height = c · unwrapped finest phase difference)."""
    estimator: str
    phase_steps_deg: list
    """Per period, coarsest first: the step the estimator used."""
    steps: list
    """Per period: nominal, used and measured step (:func:`step_report`'s rows)."""
    phase_compensation: dict
    """The finest period's phase-error compensation (estimated or why not, RMS before/after)."""
    modulated_fraction: float
    order_error_fraction_of_modulated: float
    valid_fraction: float
    seconds: float
    coarse_fallback_fraction: float | None = None
    """Fraction of the frame whose height came from a coarser period (the finest unmodulated
    there: ``structured.coarse_fallback_levels``), before the pixels no azimuth measured at
    the finest period are dropped; None when off."""
    object_visit: dict | None = None
    """The object visit's tilt and azimuth offset (only when it was measured)."""

    def to_json(self) -> dict:
        return fields_json(self, optional=("object_visit", "coarse_fallback_fraction"))


@dataclass(frozen=True)
class StructuredLightReport:
    """The stage's figures (``result.json``'s ``structured_light``)."""

    estimator: str
    step_warnings: list
    """The measured phase steps farther than ``step_tolerance_deg`` from the nominal."""
    azimuths_compensated: int
    ripple_before_rms_max: float | None
    ripple_after_rms_max: float | None
    calibration_source: str
    calibration: dict | None
    hole_fraction: float
    height_min_mm: float | None
    height_max_mm: float | None
    agreeing_azimuths_histogram: list
    uncertainty_mm_median: float | None
    per_azimuth: tuple
    """:class:`AzimuthReport` per azimuth."""
    light_geometry: dict | None = None
    """The light directions measured from the scan (only when measured)."""

    def to_json(self) -> dict:
        d = {
            "estimator": self.estimator,
            "step_warnings": self.step_warnings,
            "phase_ripple_rad": {
                "what": "finest period, reference plane: RMS of the phase error as a function "
                "of the wrapped phase before compensation, and what remains after it "
                "(cross-validated on half the windows); per azimuth in per_azimuth",
                "azimuths_compensated": self.azimuths_compensated,
                "before_rms_max": self.ripple_before_rms_max,
                "after_rms_max": self.ripple_after_rms_max,
            },
            "calibration_source": self.calibration_source,
            "calibration": self.calibration,
            "hole_fraction": self.hole_fraction,
            "height_mm": {"min": self.height_min_mm, "max": self.height_max_mm},
            "agreeing_azimuths_histogram": self.agreeing_azimuths_histogram,
            "uncertainty_mm_median": self.uncertainty_mm_median,
            "per_azimuth": [a.to_json() for a in self.per_azimuth],
        }
        if self.light_geometry is not None:
            d["light_geometry"] = self.light_geometry
        return d


def _summary(sl: StructuredLightResult, light_geometry: dict | None) -> StructuredLightReport:
    h = sl.height
    finite = np.isfinite(h)
    cal = sl.calibration
    est = [a.phase_compensation for a in sl.per_azimuth if a.phase_compensation.get("estimated")]
    return StructuredLightReport(
        estimator=sl.estimator,
        step_warnings=sl.step_warnings,
        azimuths_compensated=len(est),
        ripple_before_rms_max=max((c["before_rms_rad"] for c in est), default=None),
        ripple_after_rms_max=max(
            (c["after_rms_rad"] for c in est if c.get("after_rms_rad") is not None), default=None
        ),
        calibration_source=sl.calibration_source,
        calibration=cal.to_json() if cal is not None else None,
        hole_fraction=float(1.0 - finite.mean()),
        height_min_mm=float(np.nanmin(h)) if finite.any() else None,
        height_max_mm=float(np.nanmax(h)) if finite.any() else None,
        agreeing_azimuths_histogram=np.bincount(sl.n_agree.reshape(-1)).tolist(),
        uncertainty_mm_median=float(np.nanmedian(sl.uncertainty))
        if np.isfinite(sl.uncertainty).any()
        else None,
        per_azimuth=tuple(sl.per_azimuth),
        light_geometry=light_geometry,
    )


def structured_light_report(
    sl: StructuredLightResult, scan: Scan, lgc
) -> tuple[StructuredLightReport, object, list]:
    """The stage's report, the light directions measured from the scan (None unless
    ``lgc.use_measured`` and the stage measured them) and the warnings."""
    from .geometry import light_geometry

    geo_json, lights, warnings = None, None, []
    if sl.reference_directions:  # the true light directions, from the scan itself
        geo = light_geometry(
            list(sl.reference_directions),
            scan.geometry.polar_angle_deg,
            sl.calibration,
            sl.calibration_source,
            scan.phase_increases,
            lgc,
        )
        geo_json = geo.to_json()
        warnings += list(geo.warnings)
        if lgc.use_measured:
            lights = geo.light_directions()
    return _summary(sl, geo_json), lights, warnings


def step_report(
    azimuth: float,
    periods,
    ref: _RolePhases,
    obj: _RolePhases | None,
    scan: Scan,
    config: StructuredLightConfig,
    warnings: list,
) -> list:
    """Per period: the nominal step, the step the estimator used, the step measured on the
    reference frames (or, without them, on the object's); far ones go to ``warnings``."""
    rows = []
    tol = math.radians(config.step_tolerance_deg)
    for i, p in enumerate(periods):
        m = ref.measured[i] or (obj.measured[i] if obj is not None else None)
        frames = scan.select("fringe", azimuth_deg=azimuth, period_mm=p)
        nominal = math.radians(frames[0].nominal_step_deg)
        row = {
            "period_mm": float(p),
            "nominal_step_deg": math.degrees(nominal),
            "estimator_step_deg": math.degrees(ref.steps[i]),
        }
        g = scan.geometry
        across = max(g.height, g.width) * g.pixel_pitch_mm / float(p)
        if m is None:
            row["far_from_nominal"] = None
            row["step_check"] = (
                f"not measured: {across:.1f} fringe periods across the field "
                f"(< {STEP_CHECK_MIN_PERIODS})"
                if across < STEP_CHECK_MIN_PERIODS
                else "not measured: no fringe modulation"
            )
        else:
            row.update(
                {
                    "measured_step_deg": math.degrees(m.step_rad),
                    "measured_on": "reference_fringe" if ref.measured[i] else "fringe",
                    "frame_steps_deg": [math.degrees(s) for s in m.steps_rad],
                    "max_frame_deviation_deg": math.degrees(m.max_deviation_rad),
                }
            )
            far = abs(m.step_rad - nominal) > tol or m.max_deviation_rad > tol
            row["far_from_nominal"] = bool(far)
            if far:
                warnings.append({"azimuth_deg": float(azimuth), **row})
        rows.append(row)
    return rows
