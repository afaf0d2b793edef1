"""Phase-to-height calibration of a rig, stored as JSON and reused across scans.

``reliefscan calibrate SCAN CALIB.json`` measures, per azimuth, the constant c
of h = c · Δφ (mm per radian of the finest period's unwrapped phase difference)
from the scan's flat calibration object of known height, beside the geometric
value −p/(2π tan θ) (sign from ``fringes.phase_increases``) as a check.
``reliefscan reconstruct --calibration CALIB.json`` uses it for later scans on
the same rig (which then need no calibration frames of their own).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

from .errors import ReliefscanError
from .imageio import write_json_atomic

CALIBRATION_FORMAT = "reliefscan-calibration"


class CalibrationError(ReliefscanError):
    """A calibration file is missing, malformed, or does not fit the scan."""


@dataclass(frozen=True)
class AzimuthCalibration:
    azimuth_deg: float
    height_per_radian_mm: float
    """Calibrated c: height (mm) per radian of the finest period's phase difference."""
    geometric_height_per_radian_mm: float
    """−p/(2π tan θ) · sign, from the nominal geometry."""
    relative_difference: float
    """(calibrated − geometric)/geometric: the check."""
    spread_mm_per_radian: float
    """Robust spread of the per-pixel ratios (an uncertainty of c)."""
    pixels: int


@dataclass(frozen=True)
class Calibration:
    polar_angle_deg: float
    pixel_pitch_mm: float
    finest_period_mm: float
    phase_increases: str
    known_height_mm: float
    azimuths: tuple[AzimuthCalibration, ...]
    source_scan: str = ""

    def constant(self, azimuth_deg: float) -> float:
        for a in self.azimuths:
            if abs((a.azimuth_deg - azimuth_deg + 180.0) % 360.0 - 180.0) < 1e-6:
                return a.height_per_radian_mm
        raise CalibrationError(f"calibration has no azimuth {azimuth_deg}° "
                               f"(it has {', '.join(f'{a.azimuth_deg:g}' for a in self.azimuths)})")

    def check_fits(self, geometry, finest_period_mm: float, phase_increases: str, where: str) -> None:
        """Raise CalibrationError if the scan's rig differs from the calibrated one."""
        problems = []
        if abs(geometry.polar_angle_deg - self.polar_angle_deg) > 1e-6:
            problems.append(f"polar angle {geometry.polar_angle_deg}° vs calibrated {self.polar_angle_deg}°")
        if abs(finest_period_mm - self.finest_period_mm) > 1e-9:
            problems.append(f"finest period {finest_period_mm} mm vs calibrated {self.finest_period_mm} mm")
        if phase_increases != self.phase_increases:
            problems.append(f"phase_increases {phase_increases} vs calibrated {self.phase_increases}")
        for a in geometry.azimuths_deg:
            try:
                self.constant(a)
            except CalibrationError as e:
                problems.append(str(e))
        if problems:
            raise CalibrationError(f"{where}: calibration does not fit this scan: " + "; ".join(problems))

    def to_json(self) -> dict:
        d = asdict(self)
        d["azimuths"] = [asdict(a) for a in self.azimuths]
        return {"format": CALIBRATION_FORMAT, "format_version": 1, **d}

    def save(self, path: str | Path) -> Path:
        return write_json_atomic(Path(path), self.to_json())


def load_calibration(path: str | Path) -> Calibration:
    path = Path(path)
    try:
        d = json.loads(path.read_text())
    except FileNotFoundError:
        raise CalibrationError(f"{path}: calibration file not found") from None
    except json.JSONDecodeError as e:
        raise CalibrationError(f"{path}: not JSON (line {e.lineno}, column {e.colno}: {e.msg})") from None
    if not isinstance(d, dict) or d.get("format") != CALIBRATION_FORMAT:
        raise CalibrationError(f"{path}: format: expected {CALIBRATION_FORMAT!r}")
    if d.get("format_version") != 1:
        raise CalibrationError(f"{path}: format_version: expected 1, found {d.get('format_version')!r}")
    try:
        az = tuple(AzimuthCalibration(**a) for a in d["azimuths"])
        return Calibration(polar_angle_deg=float(d["polar_angle_deg"]),
                           pixel_pitch_mm=float(d["pixel_pitch_mm"]),
                           finest_period_mm=float(d["finest_period_mm"]),
                           phase_increases=str(d["phase_increases"]),
                           known_height_mm=float(d["known_height_mm"]), azimuths=az,
                           source_scan=str(d.get("source_scan", "")))
    except (KeyError, TypeError, ValueError) as e:
        raise CalibrationError(f"{path}: malformed calibration ({type(e).__name__}: {e})") from None
