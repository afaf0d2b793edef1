"""The scan plan: what a scan captures, read from a TOML file and resolved against a rig.

A :class:`Plan` says what to capture (azimuths, colors, fringe periods, phase steps,
exposures, averaging); fields left unset come from the rig's default plan, then from
:data:`BUILTIN_PLAN` (the paper's scan), in :func:`resolve_plan`.  The order of the frames a
resolved plan captures is :func:`acquisition.capture.sequence.build_sequence`'s.  The plan
file format is in ACQUISITION.md (section 4).
"""

from __future__ import annotations

import dataclasses
import difflib
import json
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

from ..errors import ReliefscanError
from ..scan.model import MAX_PHASE_STEPS, MIN_PHASE_STEPS, PERIOD_TOL_MM, Geometry

__all__ = [
    "Plan",
    "PlanError",
    "BUILTIN_PLAN",
    "LIGHTS",
    "CALIBRATION_ORDERS",
    "load_plan",
    "resolve_plan",
]

LIGHTS = ("dark", "white", "red", "green", "blue", "fringe")
CALIBRATION_ORDERS = ("scene", "azimuth")


class PlanError(ReliefscanError):
    """A plan (file or arguments) is invalid."""


# ----------------------------------------------------------------------------- the plan

_GROUPS = {
    "azimuths": ("azimuths_deg", "n_azimuths"),
    "periods": ("periods_mm", "finest_period_mm", "n_periods"),
}


@dataclass(frozen=True)
class Plan:
    """What a scan captures.  Fields left None take the rig's default plan, then the built-in one.

    Built-in defaults reproduce the paper: 16 darks, colors, periods 4.8, 2.4,
    1.2, 0.6 mm (four doublings of the finest 0.6 mm), four steps of 90°,
    the calibration plate, no averaging.  A plan (or rig plan) that sets ``steps`` N without
    ``nominal_step_deg`` gets N steps of 360°/N.
    """

    azimuths_deg: tuple[float, ...] | None = None
    """Light azimuths in degrees, in scan order (default: the rig's)."""
    n_azimuths: int | None = None
    """Alternative to azimuths_deg: this many, evenly spaced from 0°."""
    n_dark: int | None = None
    """Dark frames (averaged by the corrections; take many)."""
    colors: bool | None = None
    """Capture red, green and blue (and their backgrounds)."""
    periods_mm: tuple[float, ...] | None = None
    """Fringe periods on the reference plane in capture order (coarse → fine); () = none."""
    finest_period_mm: float | None = None
    """Alternative to periods_mm: the finest period, doubled n_periods − 1 times."""
    n_periods: int | None = None
    steps: int | None = None
    """Phase steps per period, N = 3 .. 32 (the paper: 4; N >= 5 equal steps of 360°/N cancel a
    projector's harmonics up to N - 2 with the least-squares estimator)."""
    nominal_step_deg: float | None = None
    """Nominal phase step recorded with each fringe frame."""
    phase_step_deg: float | None = None
    """Phase step actually projected (default: nominal)."""
    averaging: int | None = None
    """Exposures averaged into each frame."""
    exposure_ms: Mapping[str, float] | None = None
    """Exposure per light (dark, white, red, green, blue, fringe, or default); unset = the
    camera's.  Object and background frames of one light share it, as the flat-field needs."""
    gain: float | None = None
    """Camera gain set at the start (driver units)."""
    calibration_plate: bool | None = None
    """Capture the calibration plate's fringes (needs the rig's calibration_object.height_mm)."""
    calibration_order: str | None = None
    """``"scene"``: background at every azimuth, then the plate (two swaps); ``"azimuth"``:
    both at each azimuth (``simulate``'s order)."""
    cap_lens_for_darks: bool | None = None
    """Ask the operator to cap the lens for the dark frames."""
    home_stage: bool | None = None
    """Home the rotation stage at the start of every run (also on resume)."""
    elevation_mm: float | None = None
    """Move the elevation stage here at the start (None: leave it)."""
    projector_calibration: str | None = None
    """Pre-compensate the fringes with a measured projector response: the path of a
    ``reliefscan calibrate-projector`` file (or of a rig calibration carrying one), or
    ``"ramp"`` to measure it at the start of the scan (a gray ramp on the background).
    Recorded in the manifest's ``projector`` section.  None: patterns as computed."""
    metadata: Mapping[str, Any] | None = None
    """Manifest metadata (object, collection_number, operator, date, notes, ...)."""

    # -- construction
    @classmethod
    def from_dict(cls, d: Mapping[str, Any], where: str = "plan") -> "Plan":
        """A plan from a dict (a TOML table); unknown keys are errors."""
        if not isinstance(d, Mapping):
            raise PlanError(f"{where}: expected a table of plan settings, found {d!r}")
        names = [f.name for f in dataclasses.fields(cls)]
        kw: dict[str, Any] = {}
        problems = []
        for k, v in d.items():
            if k not in names:
                near = difflib.get_close_matches(k, names, n=1)
                problems.append(
                    f"unknown key {k!r}" + (f" (did you mean {near[0]!r}?)" if near else "")
                )
                continue
            kw[k] = v
        if problems:
            raise PlanError(
                f"{where}: " + "; ".join(problems) + f" (known keys: {', '.join(names)})"
            )
        try:
            return cls(**kw)
        except (TypeError, ValueError) as exc:
            raise PlanError(f"{where}: {exc}") from None

    def __post_init__(self):
        def conv(name, fn):
            v = getattr(self, name)
            if v is not None:
                try:
                    object.__setattr__(self, name, fn(v))
                except (TypeError, ValueError):
                    raise ValueError(f"{name}: {v!r} is not valid") from None

        conv("azimuths_deg", lambda v: tuple(float(a) for a in v))
        conv("periods_mm", lambda v: tuple(float(p) for p in v))
        for name in ("n_azimuths", "n_dark", "n_periods", "steps", "averaging"):
            conv(name, _int)
        for name in (
            "finest_period_mm",
            "nominal_step_deg",
            "phase_step_deg",
            "gain",
            "elevation_mm",
        ):
            conv(name, _float)
        for name in ("colors", "calibration_plate", "cap_lens_for_darks", "home_stage"):
            conv(name, _bool)
        conv("exposure_ms", lambda v: {str(k): float(x) for k, x in dict(v).items()})
        conv("metadata", dict)
        conv(
            "projector_calibration",
            lambda v: str(v) if isinstance(v, (str, os.PathLike)) else _bad(v),
        )
        problems = []
        if self.azimuths_deg is not None and self.n_azimuths is not None:
            problems.append("give azimuths_deg or n_azimuths, not both")
        if self.periods_mm is not None and (
            self.finest_period_mm is not None or self.n_periods is not None
        ):
            problems.append("give periods_mm or finest_period_mm with n_periods, not both")
        if self.azimuths_deg is not None:
            try:
                Geometry(1.0, 1, 1, 45.0, self.azimuths_deg)
            except ValueError as exc:
                problems.append(str(exc).replace("Geometry: ", ""))
        if self.n_azimuths is not None and self.n_azimuths < 3:
            problems.append(f"n_azimuths {self.n_azimuths}: photometric stereo needs at least 3")
        if self.periods_mm is not None:
            if any(not (p > 0) for p in self.periods_mm):
                problems.append(f"periods_mm {list(self.periods_mm)}: every period must be > 0")
            for i, p in enumerate(self.periods_mm):
                if any(abs(p - q) <= PERIOD_TOL_MM for q in self.periods_mm[:i]):
                    problems.append(f"periods_mm: {p:g} appears twice")
        for name in ("finest_period_mm",):
            v = getattr(self, name)
            if v is not None and not v > 0:
                problems.append(f"{name} {v:g}: expected > 0")
        if self.n_periods is not None and self.n_periods < 0:
            problems.append(f"n_periods {self.n_periods}: expected >= 0")
        if self.n_dark is not None and self.n_dark < 0:
            problems.append(f"n_dark {self.n_dark}: expected >= 0")
        if self.steps is not None and not MIN_PHASE_STEPS <= self.steps <= MAX_PHASE_STEPS:
            problems.append(
                f"steps {self.steps}: expected {MIN_PHASE_STEPS} to "
                f"{MAX_PHASE_STEPS} phase steps per period"
            )
        for name in ("nominal_step_deg", "phase_step_deg"):
            v = getattr(self, name)
            if v is not None and not (0 < v < 180):
                problems.append(f"{name} {v:g}: expected 0 < step < 180")
        if self.averaging is not None and self.averaging < 1:
            problems.append(f"averaging {self.averaging}: expected >= 1")
        if self.exposure_ms is not None:
            for k, v in self.exposure_ms.items():
                if k not in LIGHTS + ("default",):
                    problems.append(
                        f"exposure_ms: unknown light {k!r} (expected "
                        f"{', '.join(LIGHTS + ('default',))})"
                    )
                elif not v > 0:
                    problems.append(f"exposure_ms.{k} {v:g}: expected > 0")
        if self.gain is not None and not self.gain > 0:
            problems.append(f"gain {self.gain:g}: expected > 0")
        if self.calibration_order is not None and self.calibration_order not in CALIBRATION_ORDERS:
            problems.append(
                f"calibration_order {self.calibration_order!r}: expected "
                f"{' or '.join(map(repr, CALIBRATION_ORDERS))}"
            )
        if self.metadata is not None:
            try:
                json.dumps(self.metadata, allow_nan=False)
            except (TypeError, ValueError) as exc:
                problems.append(f"metadata is not JSON-serializable ({exc})")
        if problems:
            raise ValueError("; ".join(problems))

    def merged(self, *defaults: "Plan | None") -> "Plan":
        """This plan with its unset fields (and field groups) taken from ``defaults`` in order."""
        out = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        grouped = {n for g in _GROUPS.values() for n in g}
        for d in defaults:
            if d is None:
                continue
            for g in _GROUPS.values():
                if all(out[n] is None for n in g):
                    for n in g:
                        out[n] = getattr(d, n)
            for f in dataclasses.fields(d):
                if f.name not in grouped and out[f.name] is None:
                    out[f.name] = getattr(d, f.name)
        return Plan(**out)

    def to_dict(self) -> dict:
        """The plan as plain JSON/TOML data (unset fields left out)."""
        out = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if v is None or f.name == "metadata":
                continue
            out[f.name] = (
                list(v) if isinstance(v, tuple) else (dict(v) if isinstance(v, Mapping) else v)
            )
        return out


def _bad(v):
    raise ValueError(v)


def _int(v) -> int:
    if isinstance(v, bool) or not float(v).is_integer():
        raise ValueError(v)
    return int(v)


def _float(v) -> float:
    if isinstance(v, bool):
        raise ValueError(v)
    x = float(v)
    if not math.isfinite(x):
        raise ValueError(v)
    return x


def _bool(v) -> bool:
    if not isinstance(v, bool):
        raise ValueError(v)
    return v


#: The paper's scan.
BUILTIN_PLAN = Plan(
    n_dark=16,
    colors=True,
    finest_period_mm=0.6,
    n_periods=4,
    steps=4,
    nominal_step_deg=90.0,
    averaging=1,
    exposure_ms={},
    calibration_plate=True,
    calibration_order="scene",
    cap_lens_for_darks=False,
    home_stage=True,
    metadata={},
)


def _toml_load(path: Path) -> dict:
    try:
        import tomllib
    except ModuleNotFoundError:  # Python 3.10
        import tomli as tomllib
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except FileNotFoundError:
        raise PlanError(f"{path}: file not found") from None
    except OSError as exc:
        raise PlanError(f"{path}: cannot be read ({exc.strerror or exc})") from None
    except tomllib.TOMLDecodeError as exc:
        raise PlanError(f"{path}: invalid TOML: {exc}") from None


def load_plan(path: str | os.PathLike) -> Plan:
    """Read a plan TOML file: keys as the :class:`Plan` fields; tables exposure_ms, metadata."""
    path = Path(path)
    data = _toml_load(path)
    if "plan" in data and len(data) == 1 and isinstance(data["plan"], dict):
        data = data["plan"]  # a [plan] table alone is accepted too
    return Plan.from_dict(data, where=str(path))


def resolve_plan(plan: Plan | None, rig) -> Plan:
    """Every field concrete: the plan, then the rig's default plan, then :data:`BUILTIN_PLAN`.

    Azimuths come from the plan, else the rig's default plan, else the rig's
    geometry; periods from ``periods_mm`` or ``finest_period_mm`` × 2^k.

    Raises
    ------
    PlanError
    """
    default = getattr(rig, "default_plan", None)
    p = (plan or Plan()).merged(
        default,
        Plan(azimuths_deg=tuple(rig.azimuths_deg)) if getattr(rig, "azimuths_deg", None) else None,
        BUILTIN_PLAN,
    )
    az = p.azimuths_deg
    if az is None:
        az = tuple(round(360.0 * k / p.n_azimuths, 6) for k in range(p.n_azimuths))
    periods = p.periods_mm
    if periods is None:
        periods = tuple(round(p.finest_period_mm * 2**k, 6) for k in range(p.n_periods))[::-1]
    nominal = p.nominal_step_deg
    for q in (plan, default):  # the nominal step comes with the steps that set N
        if q is not None and (q.steps is not None or q.nominal_step_deg is not None):
            if q.nominal_step_deg is None:
                nominal = round(360.0 / q.steps, 9)  # N steps over one period
            break
    out = dataclasses.replace(
        p,
        azimuths_deg=tuple(az),
        n_azimuths=None,
        periods_mm=tuple(periods),
        finest_period_mm=None,
        n_periods=None,
        nominal_step_deg=nominal,
        phase_step_deg=p.phase_step_deg if p.phase_step_deg is not None else nominal,
    )
    try:
        Geometry(1.0, 1, 1, 45.0, out.azimuths_deg)
    except ValueError as exc:
        raise PlanError(f"plan: {str(exc).replace('Geometry: ', '')}") from None
    if (
        out.calibration_plate
        and out.periods_mm
        and getattr(rig, "calibration_height_mm", None) is None
    ):
        raise PlanError(
            "plan: calibration_plate needs the height of the calibration object; "
            "set calibration_object.height_mm in the rig file, or "
            "calibration_plate = false"
        )
    return out
