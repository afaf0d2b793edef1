"""Phase-to-height calibration of a rig, stored as JSON and reused across scans.

``reliefscan calibrate SCAN CALIB.json`` measures, per azimuth, the constant c
of h = c · Δφ (mm per radian of the finest period's unwrapped phase difference)
from the scan's flat calibration object of known height, beside the geometric
value −p/(2π tan θ) (sign from ``fringes.phase_increases``) as a check.
``reliefscan reconstruct --calibration CALIB.json`` uses it for later scans on
the same rig (which then need no calibration frames of their own).

A calibration may also carry the rig's *maps* (:class:`RigMaps`, written by
:func:`acquisition.reconstruction.rig_maps.save_rig_maps`): per azimuth and period the
reference-plane phase and step (and the estimator that measured them), and per
background role and azimuth the flat-field.  They depend on the rig alone (projector, lens,
background), so a lab measures them once; a reconstruction with them reads neither the scan's
reference-plane nor its background frames.  The maps are ``.npy`` files in a folder
beside the JSON, named in its ``maps`` entry.

The projector's intensity response (``reliefscan calibrate-projector``, a gray ramp on the
white background) is stored as a :class:`ProjectorCalibration` file
(``reliefscan-projector-calibration``); a rig calibration carries it too, as its optional
``projector`` entry, when the scan it was measured from records one
(:func:`load_projector_response` reads either file).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from ..errors import ReliefscanError
from ..scan.imageio import write_json_atomic
from ..scan.projector_response import ProjectorResponse

CALIBRATION_FORMAT = "reliefscan-calibration"
PROJECTOR_CALIBRATION_FORMAT = "reliefscan-projector-calibration"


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
    maps: "RigMaps | None" = field(default=None, compare=False)
    """The rig's reference phases and flat-fields, when saved with the calibration."""
    projector: ProjectorResponse | None = None
    """The projector's measured response, when the calibration scan's manifest records one."""

    def constant(self, azimuth_deg: float) -> float:
        for a in self.azimuths:
            if abs((a.azimuth_deg - azimuth_deg + 180.0) % 360.0 - 180.0) < 1e-6:
                return a.height_per_radian_mm
        raise CalibrationError(
            f"calibration has no azimuth {azimuth_deg}° "
            f"(it has {', '.join(f'{a.azimuth_deg:g}' for a in self.azimuths)})"
        )

    def check_fits(
        self, geometry, finest_period_mm: float, phase_increases: str, where: str
    ) -> None:
        """Raise CalibrationError if the scan's rig differs from the calibrated one."""
        problems = []
        if abs(geometry.polar_angle_deg - self.polar_angle_deg) > 1e-6:
            problems.append(
                f"polar angle {geometry.polar_angle_deg}° vs calibrated {self.polar_angle_deg}°"
            )
        if abs(finest_period_mm - self.finest_period_mm) > 1e-9:
            problems.append(
                f"finest period {finest_period_mm} mm vs calibrated {self.finest_period_mm} mm"
            )
        if phase_increases != self.phase_increases:
            problems.append(
                f"phase_increases {phase_increases} vs calibrated {self.phase_increases}"
            )
        for a in geometry.azimuths_deg:
            try:
                self.constant(a)
            except CalibrationError as e:
                problems.append(str(e))
        if problems:
            raise CalibrationError(
                f"{where}: calibration does not fit this scan: " + "; ".join(problems)
            )

    def to_json(self) -> dict:
        d = {k: v for k, v in asdict(self).items() if k not in ("maps", "projector")}
        d["azimuths"] = [asdict(a) for a in self.azimuths]
        if self.maps is not None:
            d["maps"] = self.maps.to_json()
        if self.projector is not None:
            d["projector"] = {"response": self.projector.to_manifest()}
        return {"format": CALIBRATION_FORMAT, "format_version": 1, **d}

    def save(self, path: str | Path) -> Path:
        return write_json_atomic(Path(path), self.to_json())


def load_calibration(path: str | Path) -> Calibration:
    path = Path(path)
    d = read_document(path, fmt=CALIBRATION_FORMAT)
    try:
        az = tuple(AzimuthCalibration(**a) for a in d["azimuths"])
        maps = RigMaps.from_json(d["maps"], path) if d.get("maps") is not None else None
        projector = (
            ProjectorResponse.from_manifest(d["projector"]["response"], "projector.response")
            if d.get("projector") is not None
            else None
        )
        return Calibration(
            polar_angle_deg=float(d["polar_angle_deg"]),
            pixel_pitch_mm=float(d["pixel_pitch_mm"]),
            finest_period_mm=float(d["finest_period_mm"]),
            phase_increases=str(d["phase_increases"]),
            known_height_mm=float(d["known_height_mm"]),
            azimuths=az,
            source_scan=str(d.get("source_scan", "")),
            maps=maps,
            projector=projector,
        )
    except (KeyError, TypeError, ValueError) as e:
        raise CalibrationError(f"{path}: malformed calibration ({type(e).__name__}: {e})") from None


@dataclass(frozen=True)
class ProjectorCalibration:
    """A projector's response measured from a gray ramp on the white background.

    ``levels`` are the drive levels shown, ``signal`` the linear camera signal there
    (dark-subtracted, relative to the white level); ``response`` is the fit of
    :func:`~acquisition.scan.projector_response.fit_projector_response`, ``residual_rms`` its RMS residual.
    """

    response: ProjectorResponse
    residual_rms: float
    levels: tuple[float, ...]
    signal: tuple[float, ...]
    azimuth_deg: float
    pixels: int
    rig: str = ""
    date: str = ""

    def to_json(self) -> dict:
        return {
            "format": PROJECTOR_CALIBRATION_FORMAT,
            "format_version": 1,
            "response": self.response.to_manifest(),
            "residual_rms": self.residual_rms,
            "ramp": {
                "levels": list(self.levels),
                "signal": list(self.signal),
                "azimuth_deg": self.azimuth_deg,
                "pixels": self.pixels,
            },
            "rig": self.rig,
            "date": self.date,
        }

    def save(self, path: str | Path) -> Path:
        return write_json_atomic(Path(path), self.to_json())


def load_projector_calibration(path: str | Path) -> ProjectorCalibration:
    """Read a ``reliefscan calibrate-projector`` file."""
    path = Path(path)
    d = read_document(path, fmt=PROJECTOR_CALIBRATION_FORMAT)
    try:
        ramp = d["ramp"]
        return ProjectorCalibration(
            response=ProjectorResponse.from_manifest(d["response"], "response"),
            residual_rms=float(d["residual_rms"]),
            levels=tuple(map(float, ramp["levels"])),
            signal=tuple(map(float, ramp["signal"])),
            azimuth_deg=float(ramp["azimuth_deg"]),
            pixels=int(ramp["pixels"]),
            rig=str(d.get("rig", "")),
            date=str(d.get("date", "")),
        )
    except (KeyError, TypeError, ValueError) as e:
        raise CalibrationError(
            f"{path}: malformed projector calibration ({type(e).__name__}: {e})"
        ) from None


def load_projector_response(path: str | Path) -> ProjectorResponse:
    """The projector response in a projector calibration, or in a rig calibration's
    ``projector`` entry."""
    path = Path(path)
    d = read_document(path)
    fmt = d.get("format") if isinstance(d, dict) else None
    if fmt == PROJECTOR_CALIBRATION_FORMAT:
        return load_projector_calibration(path).response
    if fmt == CALIBRATION_FORMAT:
        cal = load_calibration(path)
        if cal.projector is None:
            raise CalibrationError(
                f"{path}: this rig calibration has no projector response "
                "(run reliefscan calibrate-projector)"
            )
        return cal.projector
    raise CalibrationError(
        f"{path}: format: expected {PROJECTOR_CALIBRATION_FORMAT!r} or {CALIBRATION_FORMAT!r}"
    )


def read_document(
    path: Path, what: str = "calibration", fmt: str | None = None, error: type = CalibrationError
):
    """The parsed JSON of one of reliefscan's documents (a rig, projector or camera
    calibration), with the checks every loader makes: the file exists and is JSON, and (with
    ``fmt``) its ``format`` is ``fmt`` and its ``format_version`` 1.  ``what`` names the
    document in the ``error`` raised."""
    try:
        d = json.loads(path.read_text())
    except FileNotFoundError:
        raise error(f"{path}: {what} file not found") from None
    except json.JSONDecodeError as e:
        raise error(f"{path}: not JSON (line {e.lineno}, column {e.colno}: {e.msg})") from None
    except (OSError, UnicodeDecodeError) as e:
        raise error(f"{path}: cannot read the {what} ({e})") from None
    if fmt is not None:
        if not isinstance(d, dict) or d.get("format") != fmt:
            raise error(f"{path}: format: expected {fmt!r}")
        if d.get("format_version") != 1:
            raise error(f"{path}: format_version: expected 1, found {d.get('format_version')!r}")
    return d


def _same_azimuth(a: float, b: float) -> bool:
    return abs((a - b + 180.0) % 360.0 - 180.0) < 1e-6


@dataclass(frozen=True)
class RigMaps:
    """Reference-plane phases (with their steps and estimator) and flat-fields of a rig, on disk.

    ``reference[k][i]`` is (step_rad, file) of azimuth ``azimuths_deg[k]`` and period
    ``periods_mm[i]`` (coarsest first); ``flats[k]`` maps a background role to its file.
    Arrays are (H, W) float32 ``.npy`` files in ``folder``, read memory-mapped.
    """

    folder: Path
    shape: tuple[int, int]
    azimuths_deg: tuple[float, ...]
    periods_mm: tuple[float, ...]
    reference: tuple[tuple[tuple[float, str], ...], ...]
    flats: tuple[dict, ...]
    estimator: str = "carre"
    """The phase estimator that measured the reference phases (maps saved before estimators
    were selectable were Carré's).  Object phases must come from a compatible one: a phase's
    constant offset depends on the estimator (Carré's on its estimated step)."""

    def _index(self, azimuth_deg: float) -> int:
        for k, a in enumerate(self.azimuths_deg):
            if _same_azimuth(a, azimuth_deg):
                return k
        raise CalibrationError(f"{self.folder}: rig maps have no azimuth {azimuth_deg}°")

    def _load(self, name: str) -> np.ndarray:
        path = self.folder / name
        try:
            a = np.load(path, mmap_mode="r")
        except FileNotFoundError:
            raise CalibrationError(f"{path}: rig map not found") from None
        except ValueError as e:
            raise CalibrationError(f"{path}: not a .npy array ({e})") from None
        if a.shape != self.shape or a.dtype != np.float32:
            raise CalibrationError(f"{path}: {a.dtype} {a.shape}, expected float32 {self.shape}")
        return a

    def reference_phases(self, azimuth_deg: float) -> tuple[list[np.ndarray], list[float]]:
        """Wrapped reference phases (coarsest period first) and their steps at an azimuth."""
        entries = self.reference[self._index(azimuth_deg)]
        return (
            [np.ascontiguousarray(self._load(f)) for _, f in entries],
            [float(s) for s, _ in entries],
        )

    def flat(self, role: str, azimuth_deg: float) -> np.ndarray | None:
        """The flat-field of a background role at an azimuth, or None if not saved."""
        name = self.flats[self._index(azimuth_deg)].get(role)
        return None if name is None else np.ascontiguousarray(self._load(name))

    def check_fits(self, geometry, periods_mm, where: str) -> None:
        problems = []
        if tuple(self.shape) != tuple(geometry.shape):
            problems.append(f"maps.shape {list(self.shape)} vs the scan's {list(geometry.shape)}")
        if len(periods_mm) != len(self.periods_mm) or any(
            abs(a - b) > 1e-9 for a, b in zip(periods_mm, self.periods_mm)
        ):
            problems.append(
                f"maps.periods_mm {list(self.periods_mm)} vs the scan's fringe "
                f"periods {list(periods_mm)}"
            )
        for a in geometry.azimuths_deg:
            if not any(_same_azimuth(a, b) for b in self.azimuths_deg):
                problems.append(f"maps have no azimuth {a}°")
        if problems:
            raise CalibrationError(
                f"{where}: rig maps in {self.folder} do not fit this scan: " + "; ".join(problems)
            )

    def to_json(self) -> dict:
        return {
            "folder": self.folder.name,
            "shape": list(self.shape),
            "periods_mm": list(self.periods_mm),
            "estimator": self.estimator,
            "azimuths": [
                {
                    "azimuth_deg": a,
                    "reference": [
                        {"period_mm": p, "step_rad": s, "file": f}
                        for p, (s, f) in zip(self.periods_mm, ref)
                    ],
                    "flats": dict(fl),
                }
                for a, ref, fl in zip(self.azimuths_deg, self.reference, self.flats)
            ],
        }

    @staticmethod
    def from_json(d: dict, calibration_path: Path) -> "RigMaps":
        periods = tuple(float(p) for p in d["periods_mm"])
        az, ref, flats = [], [], []
        for e in d["azimuths"]:
            az.append(float(e["azimuth_deg"]))
            entries = tuple((float(r["step_rad"]), str(r["file"])) for r in e["reference"])
            if len(entries) != len(periods):
                raise ValueError(
                    f"maps: azimuth {e['azimuth_deg']}: {len(entries)} reference "
                    f"phases for {len(periods)} periods"
                )
            ref.append(entries)
            flats.append({str(k): str(v) for k, v in e["flats"].items()})
        folder = Path(d["folder"])
        if folder.is_absolute() or ".." in folder.parts:
            raise ValueError(f"maps.folder {d['folder']!r}: expected a folder name beside the file")
        return RigMaps(
            folder=calibration_path.parent / folder,
            shape=tuple(int(v) for v in d["shape"]),
            azimuths_deg=tuple(az),
            periods_mm=periods,
            reference=tuple(ref),
            flats=tuple(flats),
            estimator=str(d.get("estimator", "carre")),
        )
