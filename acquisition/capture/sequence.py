"""The scan sequence: a plan, the frames it captures in order, and a resumable run.

A :class:`Plan` says what to capture (azimuths, colors, fringe periods, phase
steps, exposures, averaging); :func:`build_sequence` turns it into the ordered
list of :class:`Capture` steps; :func:`run_scan` drives a rig
(:mod:`acquisition.rig`) through them and writes a scan folder (format v1).

Order (the paper's, and ``reliefscan simulate``'s)::

    dark frames                                  (projector black; lens capped if asked)
    per azimuth: white, red, green, blue, fringes coarse → fine × N steps      [object]
    calibration session:
      per azimuth: background white, background colors, reference fringes    [background]
                   calibration-plate fringes                                 [calibration]

Each step names the *scene* under the camera (``lens_capped``, ``object``,
``background``, ``calibration``).  Where it changes, a real rig asks the
operator (the ``operator`` callback) to swap what lies under the camera; the
simulated rig swaps it itself.  ``calibration_order = "scene"`` (the default
for real rigs) scans the background at every azimuth before the calibration
plate, so the operator swaps twice; ``"azimuth"`` alternates them at each
azimuth as ``simulate`` does.

Nothing is lost.  :class:`~acquisition.scanformat.ScanWriter` writes each
frame atomically as it is captured and journals the manifest in
``scan.json.partial`` after each one.  After an interruption (Ctrl-C, a device
fault, a power cut, ``kill -9``) ``run_scan(..., resume=True)`` reads the
journal, checks that it belongs to the same rig settings and plan, keeps the
longest run of journaled frames that still decode, and captures the rest in
plan order, so the result equals an uninterrupted scan: no frame lost, none
duplicated.  See ACQUISITION.md.
"""

from __future__ import annotations

import contextlib
import dataclasses
import difflib
import json
import math
import os
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np

from .. import __version__
from ..devices.base import Pattern, angle_difference
from ..devices.errors import DeviceError
from ..errors import ImageFileError, ReliefscanError
from ..scan.imageio import read_image
from ..scan.model import (FRINGE_ROLES, MANIFEST_NAME, MAX_PHASE_STEPS, MIN_PHASE_STEPS,
                          PARTIAL_NAME, PERIOD_TOL_MM, Camera, Frame, Geometry)
from ..scan.writer import ScanWriter

__all__ = ["Plan", "Capture", "ScanResult", "PlanError", "ResumeError", "ScanInterrupted",
           "SCENE_PROMPTS", "LOG_NAME", "build_sequence", "resolve_plan", "run_scan",
           "console_operator", "load_plan"]

LOG_NAME = "acquisition.log"
LOCK_NAME = ".reliefscan.lock"
LIGHTS = ("dark", "white", "red", "green", "blue", "fringe")
CALIBRATION_ORDERS = ("scene", "azimuth")

#: What the operator is asked to do when the scene changes.
SCENE_PROMPTS = {
    "lens_capped": "Cap the camera lens (dark frames).",
    "object": "Place the object on the white background under the camera (lens uncapped).",
    "background": "Remove the object: only the flat white background under the camera.",
    "calibration": "Place the flat calibration object on the background under the camera.",
}

ProgressFn = Callable[[int, int, "Capture"], None]
OperatorFn = Callable[[str, str], None]


class PlanError(ReliefscanError):
    """A plan (file or arguments) is invalid."""


class ResumeError(ReliefscanError):
    """An interrupted scan cannot be continued with this rig or plan (or needs ``resume``)."""


class ScanInterrupted(ReliefscanError):
    """A device fault stopped a scan; the frames captured so far are kept.

    Attributes
    ----------
    folder : Path
    frames_kept : int
        Frames on disk and in the journal.
    total : int
        Frames of the complete scan.
    cause : ReliefscanError
        The device error (also ``__cause__``).
    """

    def __init__(self, folder, frames_kept: int, total: int, capture: "Capture | None",
                 cause: BaseException):
        self.folder = Path(folder)
        self.frames_kept = frames_kept
        self.total = total
        self.capture = capture
        self.cause = cause
        super().__init__(str(folder), frames_kept, total, str(cause))

    def __str__(self) -> str:
        at = f" at {self.capture.label}" if self.capture is not None else ""
        return (f"scan stopped{at}: {self.cause}; {self.frames_kept} of {self.total} frames "
                f"are kept in {self.folder}; continue with resume (reliefscan scan ... --resume)")

    def __reduce__(self):
        return (ReliefscanError, (str(self),))


# ----------------------------------------------------------------------------- the plan

_GROUPS = {"azimuths": ("azimuths_deg", "n_azimuths"),
           "periods": ("periods_mm", "finest_period_mm", "n_periods")}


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
                problems.append(f"unknown key {k!r}" + (f" (did you mean {near[0]!r}?)"
                                                        if near else ""))
                continue
            kw[k] = v
        if problems:
            raise PlanError(f"{where}: " + "; ".join(problems)
                            + f" (known keys: {', '.join(names)})")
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
        for name in ("finest_period_mm", "nominal_step_deg", "phase_step_deg", "gain",
                     "elevation_mm"):
            conv(name, _float)
        for name in ("colors", "calibration_plate", "cap_lens_for_darks", "home_stage"):
            conv(name, _bool)
        conv("exposure_ms", lambda v: {str(k): float(x) for k, x in dict(v).items()})
        conv("metadata", dict)
        conv("projector_calibration", lambda v: str(v) if isinstance(v, (str, os.PathLike))
             else _bad(v))
        problems = []
        if self.azimuths_deg is not None and self.n_azimuths is not None:
            problems.append("give azimuths_deg or n_azimuths, not both")
        if self.periods_mm is not None and (self.finest_period_mm is not None
                                            or self.n_periods is not None):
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
            problems.append(f"steps {self.steps}: expected {MIN_PHASE_STEPS} to "
                            f"{MAX_PHASE_STEPS} phase steps per period")
        for name in ("nominal_step_deg", "phase_step_deg"):
            v = getattr(self, name)
            if v is not None and not (0 < v < 180):
                problems.append(f"{name} {v:g}: expected 0 < step < 180")
        if self.averaging is not None and self.averaging < 1:
            problems.append(f"averaging {self.averaging}: expected >= 1")
        if self.exposure_ms is not None:
            for k, v in self.exposure_ms.items():
                if k not in LIGHTS + ("default",):
                    problems.append(f"exposure_ms: unknown light {k!r} (expected "
                                    f"{', '.join(LIGHTS + ('default',))})")
                elif not v > 0:
                    problems.append(f"exposure_ms.{k} {v:g}: expected > 0")
        if self.gain is not None and not self.gain > 0:
            problems.append(f"gain {self.gain:g}: expected > 0")
        if self.calibration_order is not None and self.calibration_order not in \
                CALIBRATION_ORDERS:
            problems.append(f"calibration_order {self.calibration_order!r}: expected "
                            f"{' or '.join(map(repr, CALIBRATION_ORDERS))}")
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
            out[f.name] = list(v) if isinstance(v, tuple) else (dict(v) if isinstance(v, Mapping)
                                                                 else v)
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
BUILTIN_PLAN = Plan(n_dark=16, colors=True, finest_period_mm=0.6, n_periods=4, steps=4,
                    nominal_step_deg=90.0, averaging=1, exposure_ms={}, calibration_plate=True,
                    calibration_order="scene", cap_lens_for_darks=False, home_stage=True,
                    metadata={})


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
    p = (plan or Plan()).merged(default, Plan(azimuths_deg=tuple(rig.azimuths_deg))
                                if getattr(rig, "azimuths_deg", None) else None, BUILTIN_PLAN)
    az = p.azimuths_deg
    if az is None:
        az = tuple(round(360.0 * k / p.n_azimuths, 6) for k in range(p.n_azimuths))
    periods = p.periods_mm
    if periods is None:
        periods = tuple(round(p.finest_period_mm * 2 ** k, 6) for k in range(p.n_periods))[::-1]
    nominal = p.nominal_step_deg
    for q in (plan, default):       # the nominal step comes with the steps that set N
        if q is not None and (q.steps is not None or q.nominal_step_deg is not None):
            if q.nominal_step_deg is None:
                nominal = round(360.0 / q.steps, 9)     # N steps over one period
            break
    out = dataclasses.replace(p, azimuths_deg=tuple(az), n_azimuths=None,
                              periods_mm=tuple(periods), finest_period_mm=None, n_periods=None,
                              nominal_step_deg=nominal,
                              phase_step_deg=p.phase_step_deg if p.phase_step_deg is not None
                              else nominal)
    try:
        Geometry(1.0, 1, 1, 45.0, out.azimuths_deg)
    except ValueError as exc:
        raise PlanError(f"plan: {str(exc).replace('Geometry: ', '')}") from None
    if out.calibration_plate and out.periods_mm and getattr(rig, "calibration_height_mm",
                                                            None) is None:
        raise PlanError("plan: calibration_plate needs the height of the calibration object; "
                        "set calibration_object.height_mm in the rig file, or "
                        "calibration_plate = false")
    return out


# ----------------------------------------------------------------------------- the sequence

@dataclass(frozen=True)
class Capture:
    """One frame of the sequence: what lies under the camera, what the projector shows, and
    the frame's identity in the scan."""

    index: int
    """Position in the sequence (0-based); equals the frame's index in the manifest."""
    role: str
    scene: str
    pattern: Pattern
    azimuth_deg: float | None = None
    period_mm: float | None = None
    step_index: int | None = None
    nominal_step_deg: float | None = None
    dark_index: int | None = None

    @property
    def light(self) -> str:
        """The light setting: dark, white, red, green, blue or fringe."""
        return "dark" if self.pattern.kind == "black" else self.pattern.kind

    @property
    def key(self) -> tuple:
        """``(role, azimuth_deg, period_mm, step_index, n)``: the simulator's frame key."""
        return (self.role, self.azimuth_deg, self.period_mm, self.step_index,
                self.dark_index if self.role == "dark" else 0)

    @property
    def label(self) -> str:
        if self.role == "dark":
            return f"dark {self.dark_index}"
        text = f"{self.role} at {self.azimuth_deg:g}°"
        if self.period_mm is not None:
            text += f", period {self.period_mm:g} mm, step {self.step_index}"
        return text

    def writer_args(self) -> dict:
        return {"azimuth_deg": self.azimuth_deg, "period_mm": self.period_mm,
                "step_index": self.step_index, "nominal_step_deg": self.nominal_step_deg}


def build_sequence(plan: Plan) -> list[Capture]:
    """The ordered captures of a resolved plan (see the module docstring for the order)."""
    if plan.azimuths_deg is None or plan.periods_mm is None or plan.phase_step_deg is None:
        raise ValueError("build_sequence needs a resolved plan (resolve_plan)")
    steps = np.radians(plan.phase_step_deg)
    out: list[Capture] = []

    def add(role, scene, pattern, a=None, p=None, k=None, dark=None):
        out.append(Capture(len(out), role, scene, pattern, a, p, k,
                           plan.nominal_step_deg if k is not None else None, dark))

    def fringes(role, scene, a):
        for p in plan.periods_mm:
            for k in range(plan.steps):
                add(role, scene, Pattern("fringe", p, k * steps, a), a, p, k)

    dark_scene = "lens_capped" if plan.cap_lens_for_darks else "object"
    for i in range(plan.n_dark):
        add("dark", dark_scene, Pattern("black"), dark=i)
    colors = ("red", "green", "blue") if plan.colors else ()
    for a in plan.azimuths_deg:
        add("white", "object", Pattern("white"), a)
        for c in colors:
            add(c, "object", Pattern(c), a)
        fringes("fringe", "object", a)
    plate = plan.calibration_plate and bool(plan.periods_mm)
    for a in plan.azimuths_deg:
        add("background_white", "background", Pattern("white"), a)
        for c in colors:
            add("background_" + c, "background", Pattern(c), a)
        fringes("reference_fringe", "background", a)
        if plate and plan.calibration_order == "azimuth":
            fringes("calibration_fringe", "calibration", a)
    if plate and plan.calibration_order == "scene":
        for a in plan.azimuths_deg:
            fringes("calibration_fringe", "calibration", a)
    return out


# ----------------------------------------------------------------------------- writing

class _ResumingWriter(ScanWriter):
    """A ScanWriter that can take over the frames of an interrupted scan.

    ``adopt`` lists journaled frame entries whose files were verified; they are
    recorded as if ``add_frame`` had written them, without rewriting the files.
    The journal is not rewritten until they all are, so an interruption here
    cannot shorten it.  (This reaches into ScanWriter's bookkeeping; the
    result is checked against the journal, so a change there fails loudly.)
    """

    def __init__(self, folder, *, adopt: list[dict] = (), **kwargs):
        self._adopting = True
        try:
            super().__init__(folder, **kwargs)
            for entry in adopt:
                self._adopt(entry)
        finally:
            self._adopting = False
        if [f.to_manifest() for f in self._frames] != list(adopt):
            raise RuntimeError("resuming: the restored frame list differs from the journal "
                               "(ScanWriter's bookkeeping changed?)")
        self._journal()

    def _journal(self) -> None:
        if getattr(self, "_adopting", False):
            return
        super()._journal()

    def _adopt(self, entry: dict) -> None:
        role = entry["role"]
        az_idx = az = period = step = nominal = None
        if role != "dark":
            az_idx = self.geometry.azimuth_index(entry["azimuth_deg"])
            az = self.geometry.azimuths_deg[az_idx]
        if role in FRINGE_ROLES:
            p = float(entry["period_mm"])
            period = next((q for q in self._periods if abs(q - p) <= PERIOD_TOL_MM), None)
            if period is None:
                period = p
                self._periods.append(period)
            step, nominal = int(entry["step_index"]), float(entry["nominal_step_deg"])
        frame = Frame(index=len(self._frames), role=role, file=entry["file"],
                      path=self.folder / entry["file"], azimuth_deg=az, period_mm=period,
                      step_index=step, nominal_step_deg=nominal, azimuth_index=az_idx)
        self._frames.append(frame)
        self._names.add(entry["file"])
        if role == "dark":
            self._n_dark += 1
        else:
            self._keys[(role, az_idx, period, step)] = frame


@dataclass(frozen=True)
class ScanResult:
    """What :func:`run_scan` did."""

    path: Path
    """The scan folder (with scan.json when complete)."""
    total: int
    """Frames of the complete scan."""
    restored: int
    """Frames kept from an interrupted run."""
    captured: int
    """Frames captured by this run."""
    seconds: float
    already_complete: bool = False
    """The folder held a complete scan already (resume had nothing to do)."""


def console_operator(scene: str, message: str) -> None:
    """Ask at the terminal and wait for Enter (the default operator on a terminal)."""
    try:
        input(f"\n[reliefscan] {message}\n            Press Enter when ready (Ctrl-C aborts). ")
    except EOFError:
        raise ReliefscanError(f"the scan needs the operator ({message}) but standard input "
                              "is closed") from None


class _Log:
    """Append-only JSON lines next to the scan: start, resume, scene changes, faults, end."""

    def __init__(self, folder: Path):
        self.path = folder / LOG_NAME

    def __call__(self, event: str, **fields) -> None:
        rec = {"time": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "event": event, **fields}
        try:
            with open(self.path, "a", encoding="utf-8") as f:
                f.write(json.dumps(rec, default=str) + "\n")
        except OSError:
            pass  # the log is a courtesy; never fail a scan for it


@contextlib.contextmanager
def _folder_lock(folder: Path):
    """One writer per scan folder (released by the OS if the process dies)."""
    try:
        import fcntl
    except ImportError:  # pragma: no cover - Windows
        yield
        return
    path = folder / LOCK_NAME
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            raise ResumeError(f"{folder}: another scan is writing to this folder") from None
        yield
    finally:
        os.close(fd)


def _clean_temporaries(folder: Path) -> int:
    """Remove hidden temporary files left by an atomic write that was killed mid-way."""
    n = 0
    for d in (folder, folder / "frames"):
        if d.is_dir():
            for p in d.glob(".*.tmp-*"):
                with contextlib.suppress(OSError):
                    p.unlink()
                    n += 1
    return n


def _read_journal(path: Path) -> dict:
    try:
        journal = json.loads(path.read_text("utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ResumeError(f"{path}: the journal cannot be read ({exc}); the frames are still "
                          "in frames/, but this scan cannot be resumed automatically") from None
    if not isinstance(journal, dict) or not isinstance(journal.get("frames"), list):
        raise ResumeError(f"{path}: not a scan journal (no frames list)")
    return journal


def _same(a, b, tol=1e-6) -> bool:
    if a is None or b is None:
        return a is None and b is None
    return abs(float(a) - float(b)) <= tol


def _matches(entry: Any, cap: Capture) -> bool:
    if not isinstance(entry, dict) or entry.get("role") != cap.role:
        return False
    if cap.azimuth_deg is None:
        return "azimuth_deg" not in entry
    return (isinstance(entry.get("azimuth_deg"), (int, float))
            and angle_difference(entry["azimuth_deg"], cap.azimuth_deg) <= 1e-6
            and _same(entry.get("period_mm"), cap.period_mm)
            and entry.get("step_index") == cap.step_index
            and _same(entry.get("nominal_step_deg"), cap.nominal_step_deg))


def _frame_ok(folder: Path, entry: dict, camera: Camera, shape, verify: str) -> str | None:
    """None if the journaled frame's file is intact, else what is wrong."""
    file = entry.get("file")
    if not isinstance(file, str) or file.startswith("/") or ".." in Path(file).parts:
        return f"bad file name {file!r}"
    path = folder / file
    try:
        if verify == "header":
            from ..scan.imageio import read_header

            h = read_header(path)
            if (h.height, h.width) != tuple(shape):
                return f"{file}: size {h.width}x{h.height}"
            return None
        img = read_image(path)
    except ImageFileError as exc:
        return f"{file}: {exc.reason}"
    if img.shape != tuple(shape) or img.dtype != camera.dtype:
        return f"{file}: decodes to {img.dtype} {img.shape}"
    if camera.bit_depth not in (8, 16) and img.size and int(img.max()) > camera.full_scale:
        return f"{file}: values above the {camera.bit_depth}-bit full scale"
    return None


def _restorable(journal: dict, captures: list[Capture], folder: Path, camera: Camera, shape,
                verify: str) -> tuple[list[dict], str | None]:
    """The journaled frames to keep (the longest intact prefix) and why the rest is not kept."""
    entries = journal["frames"]
    if len(entries) > len(captures):
        raise ResumeError(f"{folder}: the journal lists {len(entries)} frames but the plan has "
                          f"only {len(captures)}; it was started with another plan")
    for i, (entry, cap) in enumerate(zip(entries, captures)):
        if not _matches(entry, cap):
            name = entry.get("file") if isinstance(entry, dict) else repr(entry)
            raise ResumeError(f"{folder}: journaled frame {i} ({name}) is not the plan's "
                              f"frame {i} ({cap.label}); the scan was started "
                              "with another plan (pass the same plan, or none to use the "
                              "journal's)")
    with ThreadPoolExecutor(max_workers=min(8, (os.cpu_count() or 2))) as pool:
        problems = list(pool.map(lambda e: _frame_ok(folder, e, camera, shape, verify), entries))
    for i, p in enumerate(problems):
        if p is not None:
            return entries[:i], f"frame {i}: {p}"
    return list(entries), None


def _manifest_sections(geometry: Geometry, camera: Camera, background: float,
                       phase_increases, calibration_height, projector=None) -> dict:
    m = {"geometry": geometry.to_manifest(), "camera": camera.to_manifest(),
         "background": {"reflectance": background}}
    if phase_increases is not None:
        m["fringes"] = {"phase_increases": phase_increases}
    if calibration_height is not None:
        m["calibration_object"] = {"height_mm": calibration_height}
    if projector is not None:
        from ..scan import projector_section
        m["projector"] = projector_section(projector)
    return json.loads(json.dumps(m))


def _compare_journal(journal: dict, expected: dict, plan_dict: dict, folder: Path) -> None:
    problems = []
    for k, v in expected.items():
        got = journal.get(k)
        if json.loads(json.dumps(got)) != v and not _close(got, v):
            problems.append(f"{k} {json.dumps(got)} (the rig now gives {json.dumps(v)})")
    for k in ("fringes", "calibration_object", "projector"):
        if k in journal and k not in expected:
            problems.append(f"{k} {json.dumps(journal[k])} (the plan now has none)")
    old = (journal.get("metadata") or {}).get("acquisition", {}).get("plan")
    if isinstance(old, dict):
        skip = {"home_stage", "elevation_mm"}
        diff = sorted(k for k in set(old) | set(plan_dict)
                      if k not in skip and old.get(k) != plan_dict.get(k))
        if diff:
            problems.append("plan " + ", ".join(f"{k}: {old.get(k)!r} → {plan_dict.get(k)!r}"
                                                for k in diff))
    if problems:
        raise ResumeError(f"{folder}: cannot resume: the interrupted scan was taken with other "
                          "settings: " + "; ".join(problems))


def _close(a, b) -> bool:
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_close(a[k], b[k]) for k in a)
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(_close(x, y) for x, y in zip(a, b))
    if isinstance(a, (int, float)) and isinstance(b, (int, float)) and \
            not isinstance(a, bool) and not isinstance(b, bool):
        return abs(a - b) <= 1e-9 * max(1.0, abs(a), abs(b))
    return a == b


_SCAN_ENTRIES = (MANIFEST_NAME, PARTIAL_NAME, LOG_NAME, "frames")
"""What ``overwrite`` removes from a scan folder (nothing else in it is touched)."""


def rig_inputs(rig_source) -> list:
    """What a scan reads besides its devices, for :mod:`acquisition.safety`: the rig file,
    and the folder of a camera that replays an image sequence (``device = "dir/img_%03d.png"``)."""
    from ..safety import Input
    if rig_source is None or isinstance(rig_source, Mapping):
        return []
    text = os.fspath(rig_source)
    if text.startswith("sim:"):
        return []
    out = [Input(Path(text), "rig file")]
    try:
        from .rig import load_rig_file
        device = (load_rig_file(text).get("camera") or {}).get("device")
    except Exception:  # noqa: BLE001 - open_rig reports a bad rig file
        device = None
    if isinstance(device, str) and not device.startswith("/dev/") and os.sep in device:
        folder = Path(device).parent
        if not folder.is_absolute():
            folder = Path(text).parent / folder
        if folder.is_dir():
            out.append(Input(folder, "camera image-sequence folder", whole=True))
    return out


def check_scan_folder(folder, inputs=(), *, overwrite: bool = False) -> None:
    """Output safety of a scan folder (:mod:`acquisition.safety`), before any device moves:
    the folder must not be, contain or lie inside an input; ``overwrite`` replaces only a scan
    reliefscan wrote (marker kind "scan", or a legacy reliefscan scan), and removes only the
    scan's own entries (scan.json, its journal, the log, frames/)."""
    from .. import safety
    folder = Path(folder)
    safety.check_output(folder, inputs, kinds=("scan",), overwrite=False, partial=False,
                        allow_nonempty=True)
    if overwrite and os.path.isdir(folder) and any(
            os.path.lexists(folder / n) for n in _SCAN_ENTRIES):
        kind, _ = safety.folder_kind(folder)
        if kind != "scan":
            what = f"a reliefscan {kind} folder" if kind else "not a scan reliefscan wrote"
            raise safety.OutputSafetyError(
                folder, f"is {what} (no {safety.MARKER_NAME} of kind scan); --overwrite only "
                        "replaces a scan captured by reliefscan scan: remove it yourself or "
                        "choose another folder")


def _prepare_folder(folder: Path, overwrite: bool) -> None:
    if overwrite:
        import shutil

        for name in (MANIFEST_NAME, PARTIAL_NAME, LOG_NAME):
            with contextlib.suppress(FileNotFoundError):
                (folder / name).unlink()
        if (folder / "frames").is_dir():
            shutil.rmtree(folder / "frames")
        return
    frames = folder / "frames"
    if frames.is_dir() and any(frames.iterdir()):
        raise ResumeError(f"{folder}: holds frames/ but no scan journal; refusing to mix scans "
                          "(choose another folder, or overwrite)")


def run_scan(rig, plan: Plan | None, folder: str | os.PathLike, *, resume: bool = False,
             overwrite: bool = False, progress: ProgressFn | None = None,
             operator: OperatorFn | None = None, metadata: Mapping[str, Any] | None = None,
             fsync: bool = True, verify: str = "decode") -> ScanResult:
    """Scan with ``rig`` into ``folder`` (format v1), or continue an interrupted scan.

    Parameters
    ----------
    rig : acquisition.rig.Rig
        An open rig (:func:`acquisition.rig.open_rig`).
    plan : Plan or None
        What to capture; unset fields come from the rig's default plan and the
        built-in one.  On resume, None means the plan the scan was started with.
    folder : path
        The scan folder (created if needed).
    resume : bool
        Continue the interrupted scan in ``folder`` (its ``scan.json.partial``);
        start one if there is none; do nothing if the scan is complete.
    overwrite : bool
        Replace a scan (complete or not) in ``folder``.
    progress : callable, optional
        ``progress(done, total, capture)`` after each frame (``done`` counts
        kept frames too).
    operator : callable, optional
        ``operator(scene, message)``, called where a real rig needs the scene
        changed (return when done; raise to abort).  Default: ask on the
        terminal if there is one.  The simulated rig changes scenes itself.
    metadata : dict, optional
        Manifest metadata (over the rig's and the plan's).  On resume the
        journal's metadata is kept.
    fsync : bool
        Flush every frame to disk before it counts as captured.
    verify : {"decode", "header"}
        How resume checks the journaled frames: decode every one, or read headers only.

    Returns
    -------
    ScanResult

    Raises
    ------
    ScanInterrupted
        A device error stopped the scan; the captured frames are kept (resume).
    ResumeError
        ``folder`` holds an interrupted scan and ``resume`` is false, or the
        interrupted scan cannot be continued with this rig and plan.
    PlanError, RigConfigError
        Invalid plan, or a plan the rig cannot carry out.
    KeyboardInterrupt
        Ctrl-C: frames captured so far are kept (resume).
    """
    t0 = time.perf_counter()
    if verify not in ("decode", "header"):
        raise ValueError(f"verify {verify!r}; expected 'decode' or 'header'")
    folder = Path(folder)
    check_scan_folder(folder, rig_inputs(getattr(rig, "source", None)), overwrite=overwrite)
    manifest_path, partial_path = folder / MANIFEST_NAME, folder / PARTIAL_NAME
    journal = None
    if not overwrite:
        if manifest_path.exists():
            if resume:
                from ..scan import load_scan

                scan = load_scan(folder)
                return ScanResult(folder, len(scan.frames), len(scan.frames), 0,
                                  time.perf_counter() - t0, already_complete=True)
            raise ResumeError(f"{folder}: holds a complete scan (scan.json); choose another "
                              "folder or overwrite it")
        if partial_path.exists():
            if not resume:
                n = _journal_count(partial_path)
                raise ResumeError(f"{folder}: holds an interrupted scan ({PARTIAL_NAME}, {n} "
                                  "frames); continue it with resume (--resume) or start over "
                                  "with overwrite (--overwrite)")
            journal = _read_journal(partial_path)
    if journal is not None and plan is None:
        old = (journal.get("metadata") or {}).get("acquisition", {}).get("plan")
        if isinstance(old, dict):
            plan = Plan.from_dict(old, where=f"{partial_path}: metadata.acquisition.plan")
    resolved = resolve_plan(plan, rig)
    captures = build_sequence(resolved)
    plan_dict = json.loads(json.dumps(resolved.to_dict()))

    if getattr(rig, "needs_operator", False) and operator is None:
        if sys.stdin is not None and sys.stdin.isatty():
            operator = console_operator
        else:
            raise ReliefscanError("this rig needs an operator to change what lies under the "
                                  "camera (object, background, calibration plate); pass an "
                                  "operator callback, or run on a terminal")

    camera = rig.camera
    shape = tuple(camera.shape)
    geometry = Geometry(pixel_pitch_mm=rig.pixel_pitch_mm, height=shape[0], width=shape[1],
                        polar_angle_deg=rig.polar_angle_deg, azimuths_deg=resolved.azimuths_deg)
    cam = Camera(bit_depth=camera.bit_depth, response=camera.response,
                 exposures_averaged=resolved.averaging)
    periods = bool(resolved.periods_mm)
    phase_increases = rig.phase_increases if periods else None
    cal_height = rig.calibration_height_mm if (periods and resolved.calibration_plate) else None
    background = float(rig.background_reflectance)

    if resolved.projector_calibration is not None and resolved.projector_calibration != "ramp":
        projector = _projector_section(resolved, rig, journal, operator, None)
    elif resolved.projector_calibration == "ramp" and journal is not None:
        projector = journal.get("projector")
        if not isinstance(projector, dict):
            raise ResumeError(f"{folder}: the plan measures the projector response at the "
                              "start, but the interrupted scan's journal records none")
    else:
        projector = None  # none, or the ramp still to be measured (under the folder lock)
    if journal is not None:
        _compare_journal(journal, _manifest_sections(geometry, cam, background, phase_increases,
                                                     cal_height, projector), plan_dict, folder)
        meta = dict(journal.get("metadata") or {})
    else:
        meta = {"object": "", "collection_number": "", "operator": "",
                "date": time.strftime("%Y-%m-%d"), "notes": ""}
        meta.update(getattr(rig, "metadata", None) or {})
        meta.update(resolved.metadata or {})
        meta.update(metadata or {})
        meta["acquisition"] = {"software": f"reliefscan {__version__}", "rig": rig.describe(),
                               "plan": plan_dict}

    folder.mkdir(parents=True, exist_ok=True)
    log = _Log(folder)
    with _folder_lock(folder):
        adopt: list[dict] = []
        if journal is not None:
            _clean_temporaries(folder)
            adopt, why = _restorable(journal, captures, folder, cam, shape, verify)
            log("resume", kept=len(adopt), journaled=len(journal["frames"]), total=len(captures),
                dropped=why)
        else:
            _prepare_folder(folder, overwrite)
            from ..safety import write_marker
            write_marker(folder, "scan")
            log("start", total=len(captures), rig=getattr(rig, "source", None))
        if resolved.projector_calibration == "ramp" and projector is None:
            projector = _projector_section(resolved, rig, None, operator, log)
        if projector is not None:  # the fringes are pre-compensated from the first frame on
            from ..scan.projector_response import ProjectorResponse
            rig.projector.precompensate(ProjectorResponse.from_manifest(projector["response"]))
            if journal is None:  # record the driver's state with its pre-compensation
                meta.setdefault("acquisition", {})["rig"] = rig.describe()
        writer = _ResumingWriter(folder, adopt=adopt, geometry=geometry, camera=cam,
                                 background_reflectance=background,
                                 phase_increases=phase_increases,
                                 calibration_height_mm=cal_height, metadata=meta,
                                 overwrite=True, fsync=fsync, projector=projector)
        done = len(adopt)
        if progress and done:
            progress(done, len(captures), captures[done - 1])
        current = None
        try:
            with writer:
                runner = _Runner(rig, resolved, operator, log, resumed=journal is not None)
                for cap in captures[done:]:
                    current = cap
                    image = runner.capture(cap)
                    writer.add_frame(image, cap.role, **cap.writer_args())
                    done += 1
                    if progress:
                        progress(done, len(captures), cap)
                current = None
        except ReliefscanError as exc:
            log("interrupted", kept=done, error=str(exc))
            if current is None:
                raise  # validation at close: not a device fault
            raise ScanInterrupted(folder, done, len(captures), current, exc) from exc
        except BaseException as exc:
            log("interrupted", kept=done, error=f"{type(exc).__name__}: {exc}")
            raise
        log("complete", frames=done)
    with contextlib.suppress(OSError):
        (folder / LOCK_NAME).unlink()
    return ScanResult(folder, len(captures), len(adopt), len(captures) - len(adopt),
                      time.perf_counter() - t0)


# ----------------------------------------------------------------------------- projector response

def measure_projector_response(rig, *, levels: int = 17, kind: str = "gamma",
                               azimuth_deg: float | None = None, n_dark: int = 8,
                               averaging: int = 1, repeats: int = 4,
                               operator: OperatorFn | None = None,
                               progress: Callable[[int, int, str], None] | None = None):
    """Measure the projector's intensity response with a gray ramp on the white background.

    ``levels`` (>= 17) uniform gray drive levels from 0 to 1 (8-bit values) at
    ``azimuth_deg`` (default the rig's first), shown as they are (any pre-compensation is
    suspended), on the background alone, ``repeats`` frames each (the projector's
    frame-to-frame flicker averages down), at an exposure lowered until white does not
    saturate (restored afterwards); then dark frames with the lens capped at that exposure.
    The linear camera signal
    (the camera response undone, dark subtracted) is averaged over the pixels that are well
    lit and unsaturated at white, and :func:`~acquisition.projector.fit_projector_response`
    fits ``kind`` (``gamma``: γ and black level; ``lut``: a monotone table).

    Returns
    -------
    acquisition.calibration.ProjectorCalibration

    Raises
    ------
    ReliefscanError
        Too few usable pixels (nothing lit, or everything saturated), or a device error.
    """
    from ..calibration import ProjectorCalibration
    from ..scan.projector_response import fit_projector_response, ramp_levels

    v = ramp_levels(levels)
    cam, proj = rig.camera, rig.projector
    if getattr(rig, "needs_operator", False) and operator is None:
        if sys.stdin is not None and sys.stdin.isatty():
            operator = console_operator
        else:
            raise ReliefscanError("the projector calibration needs an operator (cap the lens, "
                                  "then show the bare background); run on a terminal")
    az = float(azimuth_deg if azimuth_deg is not None else rig.azimuths_deg[0])
    total = n_dark + len(v) * repeats
    saved, proj.compensation = getattr(proj, "compensation", None), None
    exposure = cam.exposure_ms
    fs = 2 ** cam.bit_depth - 1
    try:
        if getattr(rig, "needs_operator", False):
            operator("background", SCENE_PROMPTS["background"])
        rig.set_scene("background")
        rig.stage.move_to(az)
        # an exposure at which the bare white background does not saturate: the levels near
        # white would read low (clipped noise) and bend the fitted response
        proj.show(Pattern("gray", level=1.0))
        for _ in range(8):
            probe = cam.capture(averaging, key=("projector_ramp", az, None, len(v), 99))
            if float(np.percentile(probe, 99.5)) < 0.85 * fs or cam.exposure_ms is None:
                break
            cam.exposure_ms = cam.exposure_ms * 0.6
        frames = []
        for i, level in enumerate(v):
            proj.show(Pattern("gray", level=float(level)))
            raws = [cam.capture(averaging, key=("projector_ramp", az, None, i, n))
                    for n in range(max(1, repeats))]
            frames.append((np.max(raws, axis=0),
                           np.mean([cam.response.linearize(r / fs) for r in raws], axis=0)))
            if progress:
                progress((i + 1) * repeats, total, f"gray {level:.3f}")
        if getattr(rig, "needs_operator", False):
            operator("lens_capped", SCENE_PROMPTS["lens_capped"])
        rig.set_scene("lens_capped")
        proj.show(Pattern("black"))
        dark = np.mean([cam.capture(averaging, key=("projector_dark", None, None, None, i))
                        .astype(np.float64) for i in range(max(1, n_dark))], axis=0)
        if progress:
            progress(total, total, "dark")
    finally:
        proj.compensation = saved
        if exposure is not None and cam.exposure_ms != exposure:
            cam.exposure_ms = exposure
    lin_dark = cam.response.linearize(dark / fs).astype(np.float64)
    frames = [(raw, lin - lin_dark) for raw, lin in frames]
    white_raw, white = frames[-1]
    use = (white_raw < 0.98 * fs) & (white > 0.2 * float(np.percentile(white, 99)))
    for raw, _ in frames:
        use &= raw < 0.98 * fs
    if use.sum() < 16:
        raise ReliefscanError(f"projector calibration: only {int(use.sum())} pixels are lit and "
                              "unsaturated at white; check the exposure and the background")
    signal = np.array([float(np.mean(f[use])) for _, f in frames])
    try:
        response, rms = fit_projector_response(v, signal, kind)
    except ValueError as e:
        raise ReliefscanError(f"projector calibration: {e}") from None
    return ProjectorCalibration(response=response, residual_rms=rms, levels=tuple(map(float, v)),
                                signal=tuple(float(x / signal[-1]) for x in signal),
                                azimuth_deg=az, pixels=int(use.sum()),
                                rig=str(getattr(rig, "source", "")),
                                date=time.strftime("%Y-%m-%d"))


def _projector_section(plan: Plan, rig, journal: dict | None, operator, log) -> dict | None:
    """The manifest's ``projector`` section the plan asks for (None: none), measuring the
    response first for ``"ramp"`` (on resume: the journal's)."""
    what = plan.projector_calibration
    if what is None:
        return None
    if what == "ramp":
        if journal is not None and isinstance(journal.get("projector"), dict):
            return journal["projector"]
        cal = measure_projector_response(rig, operator=operator)
        log("projector calibration", response=cal.response.to_manifest(),
            residual_rms=cal.residual_rms)
        return {"response": cal.response.to_manifest(), "precompensated": True,
                "source": "ramp at the start of the scan"}
    from ..calibration import CalibrationError, load_projector_response
    try:
        response = load_projector_response(what)
    except CalibrationError as exc:
        raise PlanError(f"plan: projector_calibration: {exc}") from None
    return {"response": response.to_manifest(), "precompensated": True, "source": str(what)}


def _journal_count(path: Path) -> int | str:
    try:
        return len(json.loads(path.read_text("utf-8"))["frames"])
    except Exception:
        return "?"


class _Runner:
    """Drives the devices for each capture, changing only what differs from the last one."""

    def __init__(self, rig, plan: Plan, operator: OperatorFn | None, log: _Log, resumed: bool):
        self.rig, self.plan, self.operator, self.log = rig, plan, operator, log
        self.resumed = resumed
        self.scene: str | None = None
        self.azimuth: float | None = None
        self.exposure: float | None = None
        self.started = False

    def _start(self) -> None:
        rig, plan = self.rig, self.plan
        if plan.home_stage:
            rig.stage.home()
        if plan.elevation_mm is not None:
            if getattr(rig, "elevation", None) is None:
                from ..devices.errors import RigConfigError

                raise RigConfigError("plan: elevation_mm needs an elevation stage in the rig file")
            rig.elevation.move_to(plan.elevation_mm)
        if plan.gain is not None:
            rig.camera.gain = plan.gain
        self.started = True

    def capture(self, cap: Capture) -> np.ndarray:
        rig, plan = self.rig, self.plan
        if not self.started:
            self._start()
        if cap.scene != self.scene:
            if getattr(rig, "needs_operator", False):
                message = SCENE_PROMPTS[cap.scene]
                if self.scene is None and self.resumed:
                    message = f"Resuming the scan. {message}"
                self.operator(cap.scene, message)
            rig.set_scene(cap.scene)
            self.log("scene", scene=cap.scene, frame=cap.index)
            self.scene = cap.scene
        if cap.azimuth_deg is not None and (self.azimuth is None or
                                            angle_difference(self.azimuth, cap.azimuth_deg) > 1e-9):
            self.azimuth = None
            rig.stage.move_to(cap.azimuth_deg)
            pos = rig.stage.position_deg()
            if angle_difference(pos, cap.azimuth_deg) > rig.stage.tolerance:
                raise DeviceError(rig.stage.name, f"at {pos:g}° after the move to "
                                                  f"{cap.azimuth_deg:g}°",
                                  port=getattr(rig.stage, "port", None))
            self.azimuth = cap.azimuth_deg
        exp = plan.exposure_ms or {}
        want = exp.get(cap.light, exp.get("default"))
        if want is not None and want != self.exposure:
            rig.camera.exposure_ms = want
            self.exposure = want
        rig.projector.show(cap.pattern)
        return rig.camera.capture(plan.averaging, key=cap.key)
