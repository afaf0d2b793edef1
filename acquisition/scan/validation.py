"""Scan format v1: a folder with a JSON manifest ``scan.json`` and lossless frames.

The specification a person can write a scan from is ``acquisition/SCAN_FORMAT.md``;
the structural truth is the JSON Schema ``acquisition/schema/scan-v1.schema.json``
(:func:`schema`).  This module adds what a schema cannot say: cross-field rules
(azimuth sets, fringe step sets), file checks, and frame header checks.

* :func:`load_scan` validates a scan folder completely (manifest, files and
  frame headers, without decoding pixels) and reports every problem at once in
  one :class:`~acquisition.errors.ScanFormatError`.
* :class:`Scan` gives typed access; :meth:`Scan.read` decodes one frame and
  checks it; :meth:`Scan.verify` decodes them all.
* :class:`ScanWriter` writes a scan atomically, frame by frame, journaling the
  manifest so an interrupted acquisition loses nothing it captured.

Conventions (DESIGN.md): images are ``(H, W)`` indexed ``[row, col]``; world x
is +column (image right), y is -row (image up), z toward the camera; the light
at polar θ and azimuth φ (φ from +x toward +y) has direction
``L = (sin θ cos φ, sin θ sin φ, cos θ)``.  Millimetres and degrees in files.
"""

from __future__ import annotations

import difflib
import json
import math
import os
import time
import re
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path, PurePosixPath
from typing import Any, Iterable, Sequence

import numpy as np

from kernels.frames import light_direction

from ..errors import ImageFileError, ScanFormatError
from .imageio import (read_header, read_image, size_problem, write_json_atomic, write_png,
                      write_tiff)
from .projector_response import ProjectorResponse

__all__ = [
    "FORMAT", "FORMAT_VERSION", "MANIFEST_NAME", "PARTIAL_NAME", "ROLES", "PER_AZIMUTH_ROLES",
    "FRINGE_ROLES", "COLOR_ROLES", "BACKGROUND_COLOR_ROLES", "BIT_DEPTHS", "CARRE_STEPS",
    "MIN_PHASE_STEPS", "MAX_PHASE_STEPS",
    "Geometry", "Response", "Camera", "Frame", "Scan", "ScanWriter",
    "load_scan", "manifest_problems", "schema", "projector_section",
]

FORMAT = "reliefscan-scan"
FORMAT_VERSION = 1
MANIFEST_NAME = "scan.json"
PARTIAL_NAME = "scan.json.partial"
FRAMES_DIR = "frames"

COLOR_ROLES = ("red", "green", "blue")
BACKGROUND_COLOR_ROLES = ("background_red", "background_green", "background_blue")
#: Roles with exactly one frame per azimuth (and no fringe parameters).
PER_AZIMUTH_ROLES = ("white", "background_white") + COLOR_ROLES + BACKGROUND_COLOR_ROLES
#: Roles with azimuth_deg, period_mm, step_index and nominal_step_deg.
FRINGE_ROLES = ("fringe", "reference_fringe", "calibration_fringe")
ROLES = ("dark",) + PER_AZIMUTH_ROLES + FRINGE_ROLES

BIT_DEPTHS = (8, 10, 12, 14, 16)
RESPONSE_TYPES = ("linear", "gamma", "lut")
PHASE_DIRECTIONS = ("toward_light", "away_from_light")
#: Carré's algorithm (Eq. 6) uses exactly four phase steps, indices 0..3 (the paper's patterns).
CARRE_STEPS = 4
#: Equal phase steps per (role, azimuth, period): N in [MIN_PHASE_STEPS, MAX_PHASE_STEPS],
#: step indices 0..N-1, the same N for every fringe role of a scan.
MIN_PHASE_STEPS = 3
MAX_PHASE_STEPS = 32
AZIMUTH_TOL_DEG = 1e-6
PERIOD_TOL_MM = 1e-6

_SECTION_ORDER = ("format", "format_version", "geometry", "camera", "background", "fringes",
                  "calibration_object", "projector", "metadata", "frames")
_SHOW_MAX = 6  # items listed in one message before "... and N more"


# ----------------------------------------------------------------------------- small helpers

def _is_number(x: Any) -> bool:
    return isinstance(x, (int, float, np.integer, np.floating)) and not isinstance(x, bool) \
        and math.isfinite(float(x))


def _is_int(x: Any) -> bool:
    if isinstance(x, bool):
        return False
    if isinstance(x, (int, np.integer)):
        return True
    return isinstance(x, (float, np.floating)) and math.isfinite(x) and float(x).is_integer()


def _num(x: float) -> int | float:
    """A number for the manifest: integral floats written as integers (30, not 30.0)."""
    x = float(x)
    return int(x) if x.is_integer() and abs(x) < 2 ** 53 else x


def _fmt(x: float) -> str:
    return str(_num(x)) if float(x).is_integer() else format(float(x), ".10g")


def _fmt_list(values: Iterable[float], unit: str = "") -> str:
    vals = [_fmt(v) for v in values]
    more = len(vals) - _SHOW_MAX
    text = ", ".join(vals[:_SHOW_MAX]) + (f", ... ({more} more)" if more > 0 else "")
    return text + unit


def _show(value: Any) -> str:
    if isinstance(value, str):
        text = repr(value)
    else:
        try:
            text = json.dumps(value, ensure_ascii=False)
        except (TypeError, ValueError):
            text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _angle_diff(a: float, b: float) -> float:
    d = abs(float(a) - float(b)) % 360.0
    return min(d, 360.0 - d)


@lru_cache(maxsize=None)
def _schema_text() -> str:
    try:
        from importlib.resources import files

        return (files(__package__) / "schema" / "scan-v1.schema.json").read_text("utf-8")
    except (ModuleNotFoundError, FileNotFoundError, TypeError):
        return (Path(__file__).parent / "schema" / "scan-v1.schema.json").read_text("utf-8")


def schema() -> dict:
    """The JSON Schema (draft 2020-12) of a v1 manifest, as a fresh dict."""
    return json.loads(_schema_text())


@lru_cache(maxsize=None)
def _schema_dict() -> dict:
    return schema()  # shared by the validator and the message builder; never modified


@lru_cache(maxsize=None)
def _validator():
    import jsonschema

    return jsonschema.Draft202012Validator(_schema_dict())


# ----------------------------------------------------------------------------- data classes

@dataclass(frozen=True)
class Geometry:
    """Rig geometry: lateral sampling, frame size and light directions.

    Raises ValueError on construction if a value is out of range.
    """

    pixel_pitch_mm: float
    """χ, the lateral sampling on the object, mm per pixel (> 0)."""
    height: int
    """Frame rows."""
    width: int
    """Frame columns."""
    polar_angle_deg: float
    """θ of the light, degrees from the camera axis, 0 < θ < 90."""
    azimuths_deg: tuple[float, ...]
    """The light azimuths φ in degrees, in [0, 360), from +x (image right) toward +y (image up);
    at least 3, unique.  Their order is the azimuth order everywhere (frames, light directions)."""

    def __post_init__(self):
        az = self.azimuths_deg
        if not isinstance(az, (list, tuple, np.ndarray)):
            raise ValueError(f"Geometry: azimuths_deg must be a sequence, got {az!r}")
        object.__setattr__(self, "azimuths_deg", tuple(float(a) for a in az))
        problems = []
        if not (_is_number(self.pixel_pitch_mm) and self.pixel_pitch_mm > 0):
            problems.append(f"pixel_pitch_mm {self.pixel_pitch_mm!r}: expected a number > 0")
        for name in ("height", "width"):
            v = getattr(self, name)
            if not (_is_int(v) and v >= 1):
                problems.append(f"{name} {v!r}: expected an integer >= 1")
        if not (_is_number(self.polar_angle_deg) and 0 < self.polar_angle_deg < 90):
            problems.append(f"polar_angle_deg {self.polar_angle_deg!r}: expected 0 < θ < 90")
        problems += _azimuth_problems(self.azimuths_deg, "azimuths_deg")
        if problems:
            raise ValueError("Geometry: " + "; ".join(problems))
        object.__setattr__(self, "pixel_pitch_mm", float(self.pixel_pitch_mm))
        object.__setattr__(self, "height", int(self.height))
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "polar_angle_deg", float(self.polar_angle_deg))

    @property
    def shape(self) -> tuple[int, int]:
        """``(height, width)``, the shape of every frame."""
        return (self.height, self.width)

    def light_directions(self) -> np.ndarray:
        """Unit light directions, one per azimuth in manifest order.

        Returns
        -------
        ndarray, float64, shape (A, 3)
            ``L = (sin θ cos φ, sin θ sin φ, cos θ)`` in the frame of
            ``kernels/CONVENTIONS.md`` (x image right, y image up, z toward
            the camera), pointing from the surface toward the light
            (:func:`kernels.frames.light_direction`).
        """
        return light_direction(self.polar_angle_deg,
                               np.asarray(self.azimuths_deg, dtype=np.float64))

    def find_azimuth(self, azimuth_deg: float) -> int | None:
        """Index of the geometry azimuth within 1e-6° of ``azimuth_deg`` (mod 360), or None."""
        if not _is_number(azimuth_deg):
            return None
        for i, a in enumerate(self.azimuths_deg):
            if _angle_diff(a, azimuth_deg) <= AZIMUTH_TOL_DEG:
                return i
        return None

    def azimuth_index(self, azimuth_deg: float) -> int:
        """Like :meth:`find_azimuth` but raises ValueError when there is no match."""
        i = self.find_azimuth(azimuth_deg)
        if i is None:
            raise ValueError(f"azimuth {azimuth_deg!r}° is not one of the geometry azimuths "
                             f"({_fmt_list(self.azimuths_deg)})")
        return i

    def to_manifest(self) -> dict:
        return {"pixel_pitch_mm": _num(self.pixel_pitch_mm), "image_height": self.height,
                "image_width": self.width, "polar_angle_deg": _num(self.polar_angle_deg),
                "azimuths_deg": [_num(a) for a in self.azimuths_deg]}


def _azimuth_problems(az: Sequence[float], where: str) -> list[str]:
    problems = []
    if len(az) < 3:
        problems.append(f"{where}: {len(az)} azimuth(s); photometric stereo needs at least 3")
    for i, a in enumerate(az):
        if not (_is_number(a) and 0 <= a < 360):
            problems.append(f"{where}[{i}]: {a!r} is not an angle 0 <= φ < 360")
    good = [(i, float(a)) for i, a in enumerate(az) if _is_number(a)]
    for k, (i, a) in enumerate(good):
        for j, b in good[:k]:
            if _angle_diff(a, b) <= AZIMUTH_TOL_DEG:
                problems.append(f"{where}: [{j}] = {_fmt(b)} and [{i}] = {_fmt(a)} are the same "
                                f"azimuth (within {AZIMUTH_TOL_DEG:g}°); azimuths must be unique")
                break
    return problems


@dataclass(frozen=True)
class Response:
    """Camera response: how stored values relate to linear intensity.

    ``kind`` is ``"linear"``; ``"gamma"`` (stored v = linear^(1/gamma), so
    linear = v^gamma); or ``"lut"`` (``table[i]`` is the linear intensity at the
    stored value ``i / (len(table) - 1)``, linear interpolation between entries).
    Stored values v are normalized, raw / full_scale, in [0, 1].
    """

    kind: str = "linear"
    gamma: float | None = None
    table: tuple[float, ...] | None = None

    def __post_init__(self):
        if self.kind not in RESPONSE_TYPES:
            raise ValueError(f"Response: unknown kind {self.kind!r}; expected one of "
                             f"{', '.join(RESPONSE_TYPES)}")
        if self.kind == "gamma":
            if not (_is_number(self.gamma) and self.gamma > 0):
                raise ValueError(f"Response: gamma {self.gamma!r}, expected a number > 0")
            object.__setattr__(self, "gamma", float(self.gamma))
        elif self.gamma is not None:
            raise ValueError(f"Response: gamma is only used by kind 'gamma', not {self.kind!r}")
        if self.kind == "lut":
            if self.table is None:
                raise ValueError("Response: kind 'lut' needs a table")
            table = tuple(float(t) for t in self.table)
            problems = _table_problems(table)
            if problems:
                raise ValueError("Response: table " + "; ".join(problems))
            object.__setattr__(self, "table", table)
        elif self.table is not None:
            raise ValueError(f"Response: table is only used by kind 'lut', not {self.kind!r}")

    def linearize(self, v: np.ndarray) -> np.ndarray:
        """Stored normalized values → linear intensity.

        Parameters
        ----------
        v : array_like
            Stored values, raw / full_scale, nominally in [0, 1] (any shape).
            Values outside (e.g. after a dark subtraction) are extended
            continuously: gamma as the odd function sign(v)·|v|^γ, a LUT
            linearly from its end segments.

        Returns
        -------
        ndarray, float32, same shape
            A new array.
        """
        v = np.asarray(v, dtype=np.float32)
        if self.kind == "linear":
            return v.copy()
        if self.kind == "gamma":
            g = np.float32(self.gamma)
            return (np.sign(v) * np.abs(v) ** g).astype(np.float32, copy=False)
        table = np.asarray(self.table, dtype=np.float32)
        n = table.size
        t = v * np.float32(n - 1)
        i = np.clip(np.nan_to_num(np.floor(t), nan=0.0), 0, n - 2).astype(np.intp)
        f = t - i.astype(np.float32)
        return (table[i] + f * (table[i + 1] - table[i])).astype(np.float32, copy=False)

    def encode(self, linear: np.ndarray) -> np.ndarray:
        """Linear intensity → stored normalized value in [0, 1] (the camera model).

        The inverse of :meth:`linearize` on [0, 1]; linear values beyond the
        response's range saturate (clip).  Where a LUT is flat, the lowest
        stored value with that intensity's segment end is returned.

        Returns
        -------
        ndarray, float32, same shape, values in [0, 1]
        """
        y = np.asarray(linear, dtype=np.float64)
        if self.kind == "linear":
            out = np.clip(y, 0.0, 1.0)
        elif self.kind == "gamma":
            out = np.clip(y, 0.0, 1.0) ** (1.0 / self.gamma)
        else:
            table = np.asarray(self.table, dtype=np.float64)
            n = table.size
            yc = np.clip(y, table[0], table[-1])
            j = np.clip(np.searchsorted(table, yc, side="right") - 1, 0, n - 2)
            y0, y1 = table[j], table[j + 1]
            d = y1 - y0
            with np.errstate(divide="ignore", invalid="ignore"):
                t = np.where(d > 0, (yc - y0) / np.where(d > 0, d, 1.0), 0.0)
            out = np.clip((j + t) / (n - 1), 0.0, 1.0)
        return np.asarray(out, dtype=np.float32)

    def to_manifest(self) -> dict:
        if self.kind == "gamma":
            return {"type": "gamma", "gamma": _num(self.gamma)}
        if self.kind == "lut":
            return {"type": "lut", "table": [_num(t) for t in self.table]}
        return {"type": "linear"}


def _table_problems(table: Sequence[float]) -> list[str]:
    if len(table) < 2:
        return [f"has {len(table)} entries; expected at least 2"]
    problems = [f"[{i}] = {t!r} is not a finite number" for i, t in enumerate(table)
                if not _is_number(t)]
    if problems:
        return problems
    for i in range(1, len(table)):
        if table[i] < table[i - 1]:
            problems.append(f"must be non-decreasing, but [{i}] = {_fmt(table[i])} < "
                            f"[{i - 1}] = {_fmt(table[i - 1])}")
            break
    if table[-1] <= table[0]:
        problems.append("must increase overall (last entry > first)")
    return problems


@dataclass(frozen=True)
class Camera:
    """The camera: bit depth, response and averaging."""

    bit_depth: int
    """One of 8, 10, 12, 14, 16.  8-bit frames are uint8, the others uint16 holding
    values 0 .. 2**bit_depth - 1 (right-aligned, not scaled to 16 bits)."""
    response: Response = field(default_factory=Response)
    exposures_averaged: int = 1
    """Exposures averaged into each frame (>= 1); noise falls as its square root."""

    def __post_init__(self):
        if not (_is_int(self.bit_depth) and int(self.bit_depth) in BIT_DEPTHS):
            raise ValueError(f"Camera: bit_depth {self.bit_depth!r}; expected one of "
                             f"{', '.join(map(str, BIT_DEPTHS))}")
        if not isinstance(self.response, Response):
            raise ValueError(f"Camera: response must be a Response, got {self.response!r}")
        if not (_is_int(self.exposures_averaged) and self.exposures_averaged >= 1):
            raise ValueError(f"Camera: exposures_averaged {self.exposures_averaged!r}; "
                             "expected an integer >= 1")
        object.__setattr__(self, "bit_depth", int(self.bit_depth))
        object.__setattr__(self, "exposures_averaged", int(self.exposures_averaged))

    @property
    def full_scale(self) -> int:
        """The largest stored value, ``2**bit_depth - 1``."""
        return 2 ** self.bit_depth - 1

    @property
    def dtype(self) -> np.dtype:
        """numpy dtype of the frames: uint8 for 8 bits, else uint16."""
        return np.dtype(np.uint8 if self.bit_depth == 8 else np.uint16)

    def to_manifest(self) -> dict:
        return {"bit_depth": self.bit_depth, "response": self.response.to_manifest(),
                "exposures_averaged": self.exposures_averaged}


@dataclass(frozen=True)
class Frame:
    """One frame entry of a scan.

    ``azimuth_deg`` and ``period_mm`` hold the canonical values (the matching
    ``geometry.azimuths_deg`` entry; one value per period across the scan), so
    they compare equal between frames of one azimuth or period.
    """

    index: int
    """Position in the manifest's frame list."""
    role: str
    file: str
    """Path as written in the manifest, relative to the scan folder."""
    path: Path
    """Absolute (or folder-joined) path of the file."""
    azimuth_deg: float | None = None
    period_mm: float | None = None
    step_index: int | None = None
    nominal_step_deg: float | None = None
    azimuth_index: int | None = None
    """Index into ``geometry.azimuths_deg`` / ``light_directions()``; None for dark frames."""

    @property
    def key(self) -> tuple:
        """``(role, azimuth_index, period_mm, step_index)``, unique within a scan (except dark)."""
        return (self.role, self.azimuth_index, self.period_mm, self.step_index)

    @property
    def label(self) -> str:
        """``frames[i] (file)``, how messages name the frame."""
        return f"frames[{self.index}] ({self.file})"

    def to_manifest(self) -> dict:
        entry: dict[str, Any] = {"file": self.file, "role": self.role}
        if self.azimuth_deg is not None:
            entry["azimuth_deg"] = _num(self.azimuth_deg)
        if self.period_mm is not None:
            entry["period_mm"] = _num(self.period_mm)
        if self.step_index is not None:
            entry["step_index"] = int(self.step_index)
        if self.nominal_step_deg is not None:
            entry["nominal_step_deg"] = _num(self.nominal_step_deg)
        return entry


def _describe_key(role: str, az: float | None, period: float | None, step: int | None) -> str:
    text = f"role {role!r}"
    if az is not None:
        text += f" at azimuth {_fmt(az)}"
    if period is not None:
        text += f", period {_fmt(period)} mm"
    if step is not None:
        text += f", step_index {step}"
    return text


# ----------------------------------------------------------------------------- validation

@dataclass
class _Checked:
    problems: list[str]
    geometry: Geometry | None = None
    camera: Camera | None = None
    frames: list[Frame] = field(default_factory=list)
    projector: "ProjectorResponse | None" = None


def _frame_label(manifest: Any, i: int) -> str:
    frames = manifest.get("frames") if isinstance(manifest, dict) else None
    entry = frames[i] if isinstance(frames, list) and i < len(frames) else None
    if isinstance(entry, dict) and isinstance(entry.get("file"), str) and entry["file"]:
        return f"frames[{i}] ({entry['file']})"
    return f"frames[{i}]"


def _label(manifest: Any, path: Sequence) -> str:
    """Dotted field name of a JSON path, frames named as ``frames[i] (file): key``."""
    if not path:
        return "scan.json"
    if path[0] == "frames" and len(path) >= 2 and isinstance(path[1], int):
        head = _frame_label(manifest, path[1])
        rest = _dotted(path[2:])
        return f"{head}: {rest}" if rest else head
    return _dotted(path)


def _dotted(path: Sequence) -> str:
    out = ""
    for p in path:
        out += f"[{p}]" if isinstance(p, int) else (f".{p}" if out else str(p))
    return out


def _subschema(path: Sequence) -> dict:
    node: Any = _schema_dict()
    for p in path:
        if not isinstance(node, dict):
            return {}
        if isinstance(p, int):
            node = node.get("items", {})
        else:
            node = node.get("properties", {}).get(p, {})
    return node if isinstance(node, dict) else {}


def _expected(path: Sequence) -> str:
    desc = _subschema(path).get("description")
    return f" (expected {desc})" if desc else ""


def _found(value: Any) -> str:
    if isinstance(value, str):
        return f"the string {_show(value)}" if value else "an empty string"
    if isinstance(value, bool) or value is None:
        return json.dumps(value)
    if isinstance(value, dict):
        return "an object"
    if isinstance(value, list):
        return f"a list of {len(value)}"
    return _show(value)


def _schema_problems(manifest: Any) -> tuple[list[str], set]:
    """Translate jsonschema errors; return (messages, set of bad paths as tuples)."""
    items: list[tuple[tuple, str, str]] = []  # (path, validator, message)
    for e in _validator().iter_errors(manifest):
        path = tuple(e.absolute_path)
        v = e.validator
        inst = e.instance
        if v == "required":
            for prop in e.validator_value:
                if isinstance(inst, dict) and prop not in inst:
                    p = path + (prop,)
                    items.append((p, "required", f"{_label(manifest, p)}: missing{_expected(p)}"))
            continue
        if v == "additionalProperties" and isinstance(inst, dict):
            allowed = list(e.schema.get("properties", {}))
            for k in inst:
                if k in allowed:
                    continue
                near = difflib.get_close_matches(str(k), allowed, n=1, cutoff=0.6)
                hint = f"; did you mean {near[0]!r}?" if near else ""
                if path:
                    msg = (f"{_label(manifest, path)}: unknown key {k!r}{hint} "
                           f"(allowed: {', '.join(allowed)})")
                else:
                    msg = (f"unknown top-level key {k!r}{hint} (allowed: {', '.join(allowed)}; "
                           "free information belongs in metadata)")
                items.append((path + (k,), v, msg))
            continue
        if v == "not" and isinstance(e.validator_value, dict) \
                and list(e.validator_value) == ["required"]:
            k = e.validator_value["required"][0]
            if path[:1] == ("frames",):
                why = f"is not used by role {inst.get('role')!r}" if isinstance(inst, dict) else ""
            elif path == ("camera", "response"):
                why = f"is not used by response type {inst.get('type')!r}" \
                    if isinstance(inst, dict) else ""
            else:
                why = "is not allowed here"
            items.append((path + (k,), v, f"{_label(manifest, path)}: key {k!r} {why}"))
            continue
        label = _label(manifest, path)
        if v == "const":
            msg = f"{label}: expected {_show(e.validator_value)}, found {_show(inst)}"
        elif v == "enum" and path[:1] == ("frames",) and path[-1:] == ("role",):
            head = _frame_label(manifest, path[1])
            msg = (f"{head}: unknown role {_show(inst)}; expected one of "
                   f"{', '.join(e.validator_value)}")
        elif v in ("type", "enum", "minimum", "maximum", "exclusiveMinimum",
                   "exclusiveMaximum", "minLength", "uniqueItems"):
            what = "duplicate entries" if v == "uniqueItems" else _found(inst)
            msg = f"{label}: found {what}{_expected(path)}"
        elif v == "minItems":
            msg = f"{label}: found {len(inst)} entr{'y' if len(inst) == 1 else 'ies'}" \
                  f"{_expected(path)}"
        else:
            msg = f"{label}: {e.message}"
        items.append((path, v, msg))

    typed = {p for p, v, _ in items if v == "type"}
    kept, seen = [], set()
    for p, v, msg in items:
        if v != "type" and p in typed:
            continue  # a type error says it all
        if msg not in seen:
            seen.add(msg)
            kept.append((p, msg))

    def order(item):
        p = item[0]
        head = _SECTION_ORDER.index(p[0]) if p and p[0] in _SECTION_ORDER else len(_SECTION_ORDER)
        return (head, [(0, x, "") if isinstance(x, int) else (1, 0, str(x)) for x in p[1:]])

    kept.sort(key=order)
    return [m for _, m in kept], {p for p, _ in kept}


def _clean(bad: set, prefix: tuple) -> bool:
    """True if no schema problem lies at or below ``prefix`` (or at a missing ``prefix``)."""
    n = len(prefix)
    return not any(p[:n] == prefix for p in bad)


def _check(manifest: Any, folder: Path | None, *, check_files: bool = True) -> _Checked:
    if not isinstance(manifest, dict):
        return _Checked([f"scan.json: expected a JSON object at the top level, found "
                         f"{_found(manifest)}"])
    version = manifest.get("format_version")
    if _is_int(version) and int(version) != FORMAT_VERSION:
        # Another version's manifest cannot be judged by v1 rules: say only that.
        problems = [f"format_version: expected {FORMAT_VERSION}, found {_show(version)}"]
        if manifest.get("format") != FORMAT:
            problems.insert(0, f"format: expected {_show(FORMAT)}, found "
                               f"{_show(manifest.get('format'))}")
        return _Checked(problems)

    problems, bad = _schema_problems(manifest)
    out = _Checked(problems)

    # geometry.  The frame checks need only the azimuths and the size, so they
    # run whenever those are valid, even if (say) the polar angle is missing.
    g = manifest.get("geometry")
    g = g if isinstance(g, dict) else {}
    azimuths = None
    if "azimuths_deg" in g and _clean(bad, ("geometry", "azimuths_deg")):
        az_problems = _azimuth_problems(g["azimuths_deg"], "geometry.azimuths_deg")
        problems += az_problems
        if not az_problems:
            azimuths = tuple(float(a) for a in g["azimuths_deg"])
    size = None
    if all(k in g and _clean(bad, ("geometry", k)) for k in ("image_width", "image_height")):
        size = (int(g["image_width"]), int(g["image_height"]))
        too_big = size_problem(*size)
        if too_big:  # refused here, before a frame is decoded or an array allocated
            problems.append(f"geometry.image_width x geometry.image_height: {too_big}")
            bad.add(("geometry",))
            size = None
    if azimuths is not None and size is not None and _clean(bad, ("geometry",)):
        out.geometry = Geometry(pixel_pitch_mm=g["pixel_pitch_mm"], height=size[1],
                                width=size[0], polar_angle_deg=g["polar_angle_deg"],
                                azimuths_deg=azimuths)
    # a stand-in carrying only the azimuths, for matching frames to them
    matcher = (Geometry(1.0, 1, 1, 45.0, azimuths) if azimuths is not None else None)

    # camera
    c = manifest.get("camera")
    bit_depth = None
    if isinstance(c, dict) and c.get("bit_depth") in BIT_DEPTHS \
            and _clean(bad, ("camera", "bit_depth")):
        bit_depth = int(c["bit_depth"])
    if isinstance(c, dict) and _clean(bad, ("camera",)):
        r = c["response"]
        response = None
        if r["type"] == "lut":
            tp = _table_problems(r["table"])
            problems += [f"camera.response.table: {p}" for p in tp]
            if not tp:
                response = Response("lut", None, tuple(r["table"]))
        else:
            response = Response(r["type"], r.get("gamma"), None)
        if response is not None:
            out.camera = Camera(int(c["bit_depth"]), response, int(c.get("exposures_averaged", 1)))

    # projector (optional): its response's rules beyond the schema (a LUT's order)
    pr = manifest.get("projector")
    if isinstance(pr, dict) and _clean(bad, ("projector",)):
        try:
            out.projector = ProjectorResponse.from_manifest(pr["response"])
        except ValueError as e:
            problems.append(str(e))

    frames = manifest.get("frames")
    if isinstance(frames, list):
        out.frames = _check_frames(manifest, frames, matcher, size, bit_depth, folder,
                                   problems, check_files)
        if matcher is not None:
            _check_sets(out.frames, matcher, problems)
    return out


_ABS_RE = re.compile(r"^(/|[A-Za-z]:)")


def _check_frames(manifest: dict, entries: list, geometry: Geometry | None,
                  size: tuple[int, int] | None, bit_depth: int | None, folder: Path | None,
                  problems: list[str], check_files: bool) -> list[Frame]:
    """Per-frame rules; returns the frames whose role and key fields are usable.

    ``geometry`` is used only for its azimuths; ``size`` is (width, height)."""
    frames: list[Frame] = []
    seen_files: dict[str, int] = {}
    seen_keys: dict[tuple, Frame] = {}
    periods: list[float] = []  # canonical fringe periods, first seen wins

    def canonical_period(p: float) -> float:
        for q in periods:
            if abs(q - p) <= PERIOD_TOL_MM:
                return q
        periods.append(p)
        return p

    for i, entry in enumerate(entries):
        if not isinstance(entry, dict):
            continue  # the schema reported it
        label = _frame_label(manifest, i)
        file = entry.get("file")
        path = None
        if isinstance(file, str) and file:
            parts = PurePosixPath(file).parts
            if "\\" in file:
                problems.append(f"{label}: file uses '\\'; write paths with '/' separators")
            elif _ABS_RE.match(file):
                problems.append(f"{label}: file is an absolute path; expected a path relative "
                                "to the scan folder")
            elif ".." in parts:
                problems.append(f"{label}: file leaves the scan folder ('..'); frames must lie "
                                "inside it")
            else:
                norm = str(PurePosixPath(file))
                if norm in seen_files:
                    first = _frame_label(manifest, seen_files[norm])
                    problems.append(f"{label}: same file as {first}")
                else:
                    seen_files[norm] = i
                path = (folder / norm) if folder is not None else Path(norm)
                if folder is not None and check_files:
                    problems += _file_problems(label, path, size, bit_depth)

        role = entry.get("role")
        if not (isinstance(role, str) and role in ROLES) or path is None:
            continue
        az_deg = az_idx = period = step = nominal = None
        if role != "dark":
            a = entry.get("azimuth_deg")
            if not (_is_number(a) and 0 <= a < 360) or geometry is None:
                continue
            az_idx = geometry.find_azimuth(a)
            if az_idx is None:
                problems.append(f"{label}: azimuth_deg {_fmt(a)} is not one of "
                                f"geometry.azimuths_deg ({_fmt_list(geometry.azimuths_deg)})")
                continue
            az_deg = geometry.azimuths_deg[az_idx]
        if role in FRINGE_ROLES:
            p, s, n = entry.get("period_mm"), entry.get("step_index"), entry.get("nominal_step_deg")
            if not (_is_number(p) and p > 0 and _is_int(s) and s >= 0 and _is_number(n)
                    and 0 < n < 180):
                continue
            period, step, nominal = canonical_period(float(p)), int(s), float(n)
        frame = Frame(index=i, role=role, file=file, path=path, azimuth_deg=az_deg,
                      period_mm=period, step_index=step, nominal_step_deg=nominal,
                      azimuth_index=az_idx)
        if role != "dark":
            other = seen_keys.get(frame.key)
            if other is not None:
                problems.append(f"{label}: duplicate of {other.label}: both are "
                                f"{_describe_key(role, az_deg, period, step)}")
                continue
            seen_keys[frame.key] = frame
        frames.append(frame)
    return frames


def _file_problems(label: str, path: Path, size: tuple[int, int] | None,
                   bit_depth: int | None) -> list[str]:
    try:
        st = path.stat()
    except FileNotFoundError:
        return [f"{label}: file not found in the scan folder"]
    except OSError as exc:
        return [f"{label}: file cannot be read ({exc.strerror or exc})"]
    if not path.is_file():
        return [f"{label}: is not a regular file"]
    if st.st_size == 0:
        return [f"{label}: file is empty"]
    try:
        h = read_header(path)
    except ImageFileError as exc:
        return [f"{label}: {exc.reason}"]
    kind = h.kind.upper()
    out = []
    if h.pages != 1:
        out.append(f"{label}: {kind} holds {h.pages} images; expected one")
    if h.color != "gray":
        out.append(f"{label}: {h.color} {kind} ({h.channels} channel(s)); expected grayscale")
    if size is not None and (h.width, h.height) != size:
        out.append(f"{label}: size {h.width}x{h.height} (width x height), expected "
                   f"{size[0]}x{size[1]} from geometry")
    if bit_depth is not None:
        want = "uint8" if bit_depth == 8 else "uint16"
        if h.dtype != want or h.bit_depth != (8 if bit_depth == 8 else 16):
            plain = h.dtype.startswith("uint") or h.dtype == "unknown"
            stored = f"{h.bit_depth}-bit" + ("" if plain else f" {h.dtype}")
            out.append(f"{label}: {stored} {kind}, expected {8 if bit_depth == 8 else 16}-bit "
                       f"unsigned integer samples for camera.bit_depth {bit_depth}")
    return out


def _check_sets(frames: list[Frame], geometry: Geometry, problems: list[str]) -> None:
    """Cross-frame rules: which roles exist at which azimuths, fringe step sets."""
    A = len(geometry.azimuths_deg)
    by_role: dict[str, list[Frame]] = {}
    for f in frames:
        by_role.setdefault(f.role, []).append(f)

    def azimuths_missing(role: str) -> list[float]:
        have = {f.azimuth_index for f in by_role.get(role, [])}
        return [geometry.azimuths_deg[i] for i in range(A) if i not in have]

    for role in ("white", "background_white"):
        missing = azimuths_missing(role)
        if missing:
            why = ("every geometry azimuth needs a white frame (photometric stereo)"
                   if role == "white" else
                   "every azimuth needs one for the flat-field of its white frame")
            problems.append(f"{role}: no frame at azimuth(s) {_fmt_list(missing)}; {why}")

    for role in COLOR_ROLES + BACKGROUND_COLOR_ROLES + FRINGE_ROLES:
        if role in by_role:
            missing = azimuths_missing(role)
            if missing:
                problems.append(f"{role}: no frame at azimuth(s) {_fmt_list(missing)}; a role "
                                "captured at one azimuth must be captured at every azimuth")

    colors = [r for r in COLOR_ROLES if r in by_role]
    if colors and len(colors) < 3:
        absent = [r for r in COLOR_ROLES if r not in by_role]
        problems.append(f"color frames: found {', '.join(colors)} but not {', '.join(absent)}; "
                        "red, green and blue come together")
    for c, bg in zip(COLOR_ROLES, BACKGROUND_COLOR_ROLES):
        if c in by_role and bg not in by_role:
            problems.append(f"{bg}: missing; the {c} frames need the background under {c} "
                            "light at every azimuth (color correction)")
        elif bg in by_role and c not in by_role:
            problems.append(f"{bg}: present but the scan has no {c} frames")

    consistent: dict[str, bool] = {}
    for role in FRINGE_ROLES:
        if role in by_role:
            consistent[role] = _check_fringe_role(role, by_role[role], geometry, problems)

    counts: dict[int, list[str]] = {}
    for role in FRINGE_ROLES:
        groups: dict[tuple, int] = {}
        for f in by_role.get(role, []):
            key = (f.azimuth_index, f.period_mm)
            groups[key] = groups.get(key, 0) + 1
        for n in set(groups.values()):
            counts.setdefault(n, []).append(role)
    if len(counts) > 1:
        found = "; ".join(f"{n} in {', '.join(sorted(set(r)))}" for n, r in sorted(counts.items()))
        problems.append(f"fringe frames: different numbers of phase steps per period ({found}); "
                        "every fringe role uses the same N steps at every azimuth and period")

    fr_periods = sorted({f.period_mm for f in by_role.get("fringe", [])}, reverse=True)
    for role in ("reference_fringe", "calibration_fringe"):
        if "fringe" not in by_role:
            if role in by_role:
                problems.append(f"{role}: present but the scan has no fringe frames")
            continue
        if role not in by_role:
            if role == "reference_fringe":
                problems.append("reference_fringe: missing; every fringe frame needs a "
                                "reference_fringe frame (the flat reference plane) with the same "
                                "azimuth, period_mm and step_index")
            continue
        if consistent.get("fringe") and consistent.get(role):
            # both are complete grids (azimuths x periods x steps 0..3): compare periods
            periods = sorted({f.period_mm for f in by_role[role]}, reverse=True)
            if periods != fr_periods:
                problems.append(f"{role}: periods {_fmt_list(periods, ' mm')} differ from the "
                                f"fringe periods {_fmt_list(fr_periods, ' mm')}; each fringe frame "
                                f"needs a {role} frame with the same azimuth, period and step")


def _check_fringe_role(role: str, frames: list[Frame], geometry: Geometry,
                       problems: list[str]) -> bool:
    """Per-role fringe rules; True when the role forms a complete grid."""
    n0 = len(problems)
    all_periods = sorted({f.period_mm for f in frames}, reverse=True)
    groups: dict[tuple[int, float], list[Frame]] = {}
    for f in frames:
        groups.setdefault((f.azimuth_index, f.period_mm), []).append(f)
    for ai, az in enumerate(geometry.azimuths_deg):
        have = {p for (a, p) in groups if a == ai}
        if not have:
            continue  # reported as a missing azimuth
        missing = [p for p in all_periods if p not in have]
        if missing:
            problems.append(f"{role} at azimuth {_fmt(az)}: no frames for period(s) "
                            f"{_fmt_list(missing, ' mm')} (the role's periods are "
                            f"{_fmt_list(all_periods, ' mm')}; every azimuth needs them all)")
    for (ai, p), group in sorted(groups.items(), key=lambda kv: (kv[0][0], -kv[0][1])):
        where = f"{role} at azimuth {_fmt(geometry.azimuths_deg[ai])}, period {_fmt(p)} mm"
        steps = sorted(f.step_index for f in group)
        if steps != list(range(len(steps))) or not (MIN_PHASE_STEPS <= len(steps)
                                                    <= MAX_PHASE_STEPS):
            problems.append(f"{where}: step indices {', '.join(map(str, steps))}; expected "
                            f"0 .. N-1 for N = {MIN_PHASE_STEPS} to {MAX_PHASE_STEPS} equal phase "
                            "steps, each once (the paper's patterns: 0, 1, 2, 3)")
        nominal = sorted({f.nominal_step_deg for f in group})
        if nominal[-1] - nominal[0] > 1e-6:
            problems.append(f"{where}: nominal_step_deg differs between steps "
                            f"({_fmt_list(nominal)}); the steps of a period share one nominal "
                            "step")
    complete = len(problems) == n0
    if complete:
        azimuths = {a for (a, _) in groups}
        complete = len(azimuths) == len(geometry.azimuths_deg)
    return complete


def manifest_problems(manifest: dict, folder: str | os.PathLike | None) -> list[str]:
    """Every problem of a manifest, without raising.

    Parameters
    ----------
    manifest : dict
        The parsed ``scan.json``.
    folder : path or None
        The scan folder the frame paths are relative to.  With None, files and
        frame headers are not checked (the manifest alone is judged).

    Returns
    -------
    list of str
        Empty when the scan is valid.  Each message names the field or frame
        (``frames[i] (file)``) and what was expected.
    """
    return _check(manifest, Path(folder) if folder is not None else None).problems


# ----------------------------------------------------------------------------- loading

class _BadConstant(ValueError):
    pass


def _reject_constant(name: str):
    raise _BadConstant(name)


def _read_manifest(manifest_path: Path, folder: Path) -> tuple[Any, list[str]]:
    """Parse scan.json; return (manifest, duplicate-key problems) or raise ScanFormatError."""
    name = manifest_path.name
    try:
        raw = manifest_path.read_bytes()
    except OSError as exc:
        raise ScanFormatError(folder, [f"{name}: cannot be read ({exc.strerror or exc})"]) from None
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise ScanFormatError(folder, [f"{name}: not UTF-8 text (invalid byte at offset "
                                       f"{exc.start})"]) from None
    duplicates: list[str] = []

    def hook(pairs):
        obj: dict = {}
        dup = []
        for k, v in pairs:
            if k in obj:
                dup.append(k)
            obj[k] = v
        for k in dup:
            ctx = (f" (the entry with file {obj['file']!r})"
                   if isinstance(obj.get("file"), str) else "")
            duplicates.append(f"{name}: key {k!r} appears twice in one object{ctx}; JSON keeps "
                              "only the last")
        return obj

    try:
        manifest = json.loads(text, object_pairs_hook=hook, parse_constant=_reject_constant)
    except json.JSONDecodeError as exc:
        raise ScanFormatError(folder, [f"{name}: invalid JSON at line {exc.lineno}, column "
                                       f"{exc.colno}: {exc.msg}"]) from None
    except _BadConstant as exc:
        raise ScanFormatError(folder, [f"{name}: invalid JSON: {exc} is not a JSON number "
                                       "(JSON has no NaN or infinity)"]) from None
    except RecursionError:
        raise ScanFormatError(folder, [f"{name}: invalid JSON: nested too deeply"]) from None
    return manifest, duplicates


def load_scan(path: str | os.PathLike) -> "Scan":
    """Load and validate a scan folder.

    Checks the manifest against the schema and the cross-field rules, that
    every frame file exists inside the folder, and every frame's header (kind,
    size, grayscale, bit depth) without decoding pixel data.  Pixel data are
    decoded, and checked, by :meth:`Scan.read` and :meth:`Scan.verify`.

    Parameters
    ----------
    path : path
        The scan folder, or its ``scan.json``.

    Returns
    -------
    Scan

    Raises
    ------
    ScanFormatError
        With every problem found in ``.problems``: a missing folder or
        manifest, invalid JSON (with line and column), schema violations,
        inconsistent frame sets, missing or wrong frame files.
    """
    path = Path(path)
    if path.suffix == ".json" and path.is_file():
        folder, manifest_path = path.parent, path
    else:
        folder, manifest_path = path, path / MANIFEST_NAME
    if not folder.exists():
        raise ScanFormatError(folder, ["scan folder not found"])
    if not folder.is_dir():
        raise ScanFormatError(folder, ["not a folder (a scan is a folder holding scan.json "
                                       "and its frames)"])
    if not manifest_path.is_file():
        msg = f"{MANIFEST_NAME}: not found in the scan folder"
        if (folder / PARTIAL_NAME).exists():
            msg += (f"; {PARTIAL_NAME} exists, so the acquisition did not finish (see "
                    "SCAN_FORMAT.md, 'Interrupted acquisitions')")
        raise ScanFormatError(folder, [msg])
    manifest, duplicates = _read_manifest(manifest_path, folder)
    checked = _check(manifest, folder)
    problems = duplicates + checked.problems
    if problems:
        raise ScanFormatError(folder, problems)
    return Scan(folder, manifest, checked.geometry, checked.camera, tuple(checked.frames),
                checked.projector)


class Scan:
    """A validated scan; returned by :func:`load_scan`.

    Attributes
    ----------
    path : Path
        The scan folder.
    manifest : dict
        The parsed manifest as loaded.
    geometry : Geometry
    camera : Camera
    background_reflectance : float
        Lambertian reflectance of the white background (default 1).
    phase_increases : {"toward_light", "away_from_light"} or None
        None when the scan has no fringe frames and no ``fringes`` section.
    calibration_height_mm : float or None
    projector_response : ProjectorResponse or None
        The projector's measured response (manifest ``projector``, optional).
    projector_precompensated : bool
        True when the fringes were pre-compensated with it.
    metadata : dict
    frames : tuple of Frame
        In manifest order.
    """

    def __init__(self, path: Path, manifest: dict, geometry: Geometry, camera: Camera,
                 frames: tuple[Frame, ...], projector: ProjectorResponse | None = None):
        self.path = Path(path)
        self.manifest = manifest
        self.geometry = geometry
        self.camera = camera
        self.background_reflectance = float(manifest.get("background", {}).get("reflectance", 1.0))
        self.phase_increases = manifest.get("fringes", {}).get("phase_increases")
        cal = manifest.get("calibration_object")
        self.calibration_height_mm = float(cal["height_mm"]) if cal is not None else None
        self.projector_response = projector
        self.projector_precompensated = bool(manifest.get("projector", {}).get("precompensated",
                                                                               False))
        self.metadata = dict(manifest.get("metadata", {}))
        self.frames = frames

    def __repr__(self) -> str:
        g = self.geometry
        return (f"Scan({str(self.path)!r}: {len(self.frames)} frames, {len(g.azimuths_deg)} "
                f"azimuths, {g.width}x{g.height}, {self.camera.bit_depth}-bit)")

    # -- selection
    def select(self, role: str, azimuth_deg: float | None = None,
               period_mm: float | None = None) -> list[Frame]:
        """Frames of one role, optionally at one azimuth and/or one period.

        Azimuth (mod 360) and period match within 1e-6.  Sorted by azimuth in
        geometry order, then period coarsest first, then step_index (dark
        frames: manifest order).

        Raises
        ------
        ValueError
            Unknown role, or an azimuth that is not a geometry azimuth.
        """
        if role not in ROLES:
            raise ValueError(f"unknown role {role!r}; expected one of {', '.join(ROLES)}")
        ai = self.geometry.azimuth_index(azimuth_deg) if azimuth_deg is not None else None
        out = [f for f in self.frames if f.role == role
               and (ai is None or f.azimuth_index == ai)
               and (period_mm is None or (f.period_mm is not None
                                          and abs(f.period_mm - period_mm) <= PERIOD_TOL_MM))]
        out.sort(key=lambda f: (-1 if f.azimuth_index is None else f.azimuth_index,
                                -(f.period_mm or 0.0), f.step_index or 0, f.index))
        return out

    def has(self, role: str) -> bool:
        """True if the scan has at least one frame of ``role``."""
        if role not in ROLES:
            raise ValueError(f"unknown role {role!r}; expected one of {', '.join(ROLES)}")
        return any(f.role == role for f in self.frames)

    def periods(self, role: str = "fringe") -> tuple[float, ...]:
        """The distinct fringe periods of a role in mm, coarsest first."""
        if role not in FRINGE_ROLES:
            raise ValueError(f"periods: {role!r} is not a fringe role ({', '.join(FRINGE_ROLES)})")
        return tuple(sorted({f.period_mm for f in self.frames if f.role == role}, reverse=True))

    def phase_steps(self, role: str = "fringe") -> int | None:
        """N, the phase steps per (azimuth, period) of a fringe role (the same for all its
        periods and azimuths in a valid scan); None without frames of the role."""
        if role not in FRINGE_ROLES:
            raise ValueError(f"phase_steps: {role!r} is not a fringe role "
                             f"({', '.join(FRINGE_ROLES)})")
        steps = {f.step_index for f in self.frames if f.role == role}
        return len(steps) if steps else None

    def nominal_step_deg(self, role: str = "fringe") -> float | None:
        """The nominal phase step of a fringe role (degrees; None without frames of the role).
        A valid scan has one per period; this is that of the finest period."""
        if role not in FRINGE_ROLES:
            raise ValueError(f"nominal_step_deg: {role!r} is not a fringe role "
                             f"({', '.join(FRINGE_ROLES)})")
        frames = [f for f in self.frames if f.role == role]
        if not frames:
            return None
        finest = min(f.period_mm for f in frames)
        return next(f.nominal_step_deg for f in frames if f.period_mm == finest)

    # -- pixel data
    def _frame(self, frame: Frame | int) -> Frame:
        if isinstance(frame, (int, np.integer)) and not isinstance(frame, bool):
            return self.frames[int(frame)]
        if not isinstance(frame, Frame):
            raise TypeError(f"expected a Frame or a frame index, got {type(frame).__name__}")
        return frame

    def _decode(self, frame: Frame) -> tuple[np.ndarray | None, list[str]]:
        try:
            image = read_image(frame.path)
        except ImageFileError as exc:
            return None, [f"{frame.label}: {exc.reason}"]
        g, cam = self.geometry, self.camera
        problems = []
        if image.ndim != 2:
            problems.append(f"{frame.label}: decoded to shape {image.shape}; expected a "
                            "grayscale (H, W) image")
        elif image.shape != g.shape:
            problems.append(f"{frame.label}: size {image.shape[1]}x{image.shape[0]} (width x "
                            f"height), expected {g.width}x{g.height} from geometry")
        if image.dtype != cam.dtype:
            problems.append(f"{frame.label}: decoded to {image.dtype}, expected {cam.dtype} for "
                            f"camera.bit_depth {cam.bit_depth}")
        elif cam.bit_depth not in (8, 16) and image.size:
            peak = int(image.max())
            if peak > cam.full_scale:
                problems.append(f"{frame.label}: value {peak} exceeds the {cam.bit_depth}-bit "
                                f"full scale {cam.full_scale} (values are stored as raw counts, "
                                "not scaled to 16 bits)")
        return (None if problems else image), problems

    def read(self, frame: Frame | int) -> np.ndarray:
        """Decode one frame and check it.

        Parameters
        ----------
        frame : Frame or int
            A frame of this scan, or its index.

        Returns
        -------
        ndarray, shape (H, W), uint8 (8-bit camera) or uint16
            Raw stored values, at most ``camera.full_scale``.

        Raises
        ------
        ScanFormatError
            Missing, truncated or corrupt file, wrong size or dtype, or values
            above full scale; the message names the frame and its file.
        """
        frame = self._frame(frame)
        image, problems = self._decode(frame)
        if problems:
            raise ScanFormatError(self.path, problems)
        return image

    def read_normalized(self, frame: Frame | int) -> np.ndarray:
        """``read(frame) / full_scale`` as float32 in [0, 1] (stored values, not linearized)."""
        raw = self.read(frame)
        # divide (not multiply by the reciprocal) so that full scale maps to exactly 1.0
        return raw.astype(np.float32) / np.float32(self.camera.full_scale)

    def read_stack(self, frames: Sequence[Frame | int], *, normalized: bool = False) -> np.ndarray:
        """Several frames as one ``(K, H, W)`` array (uint as stored, or float32 normalized)."""
        frames = [self._frame(f) for f in frames]
        dtype = np.float32 if normalized else self.camera.dtype
        out = np.empty((len(frames),) + self.geometry.shape, dtype=dtype)
        for k, f in enumerate(frames):
            out[k] = self.read_normalized(f) if normalized else self.read(f)
        return out

    def verify(self, *, workers: int | None = None) -> None:
        """Decode every frame; raise one ScanFormatError listing every bad frame.

        Parameters
        ----------
        workers : int, optional
            Decoding threads (default: up to 8).  Decoding releases the GIL.
        """
        workers = workers or min(8, os.cpu_count() or 1)
        with ThreadPoolExecutor(max_workers=workers) as pool:
            results = list(pool.map(lambda f: self._decode(f)[1], self.frames))
        problems = [p for r in results for p in r]
        if problems:
            raise ScanFormatError(self.path, problems)


# ----------------------------------------------------------------------------- writing

def projector_section(projector: dict) -> dict:
    """The manifest's ``projector`` section from ``{"response", "precompensated", "source"}``.

    Raises ValueError (naming the key) on a bad response or keys."""
    if not isinstance(projector, dict):
        raise ValueError(f"projector: expected a dict, got {projector!r}")
    extra = sorted(set(projector) - {"response", "precompensated", "source"})
    if extra or "response" not in projector or "precompensated" not in projector:
        raise ValueError(f"projector: expected keys response, precompensated (and source), got "
                         f"{sorted(projector)}")
    r = projector["response"]
    r = r if isinstance(r, ProjectorResponse) else ProjectorResponse.from_manifest(r)
    out = {"response": r.to_manifest(), "precompensated": bool(projector["precompensated"])}
    if projector.get("source") is not None:
        out["source"] = str(projector["source"])
    return out


class ScanWriter:
    """Writes a scan folder frame by frame.

    Every frame file and every manifest is written atomically.  After each
    frame the manifest so far is journaled as ``scan.json.partial``; the final
    ``scan.json`` is written by :meth:`close` only after the whole scan
    validates.  Used as a context manager, :meth:`close` runs on a clean exit;
    on an exception the frames already written stay on disk with the journal.

    Parameters
    ----------
    folder : path
        The scan folder (created if needed, with ``frames/`` inside).
    geometry, camera
        The rig; frames must be ``geometry.shape`` and ``camera.dtype``.
    background_reflectance : float
        0 < r <= 1.
    phase_increases : {"toward_light", "away_from_light"}, optional
        Required when fringe frames are written.
    calibration_height_mm : float, optional
        Required when calibration_fringe frames are written.
    metadata : dict, optional
        Free JSON-serializable metadata.
    projector : dict, optional
        The manifest's optional ``projector`` section: ``{"response": ProjectorResponse or its
        manifest dict, "precompensated": bool, "source": str (optional)}``.
    frame_format : {"png", "tiff"}
        PNG (default) or uncompressed TIFF.
    png_compression : int
        zlib level of PNG frames, 0-9 (lossless at every level).  Default 0 (stored): camera
        noise leaves deflate little to remove — on the simulated 5 Mpx 16-bit frames level 3
        saves 18 % of the bytes but takes 3x longer to decode (88 ms vs 29 ms per frame) and
        much longer to encode, and a reconstruction decodes hundreds of frames.
    overwrite : bool
        Allow a folder that already holds a scan.json or scan.json.partial.
    fsync : bool
        Flush each file to disk before it is renamed into place.
    journal_interval_s : float
        Rewrite ``scan.json.partial`` after a frame only if this long has
        passed since the last rewrite (0 = after every frame, the default for
        acquisitions, where a frame takes far longer than the rewrite).  The
        journal is always written on an exception and when validation fails.
        Rewriting the whole manifest per frame is O(N²) over a scan, which
        dominates a fast simulated scan of a thousand frames.

    Examples
    --------
    >>> with ScanWriter(folder, geometry=g, camera=c) as w:     # doctest: +SKIP
    ...     w.add_frame(img, "white", azimuth_deg=0)
    """

    def __init__(self, folder: str | os.PathLike, *, geometry: Geometry, camera: Camera,
                 background_reflectance: float = 1.0, phase_increases: str | None = None,
                 calibration_height_mm: float | None = None, metadata: dict | None = None,
                 frame_format: str = "png", overwrite: bool = False, fsync: bool = True,
                 journal_interval_s: float = 0.0, png_compression: int = 0,
                 projector: dict | None = None):
        if not isinstance(geometry, Geometry):
            raise TypeError(f"geometry must be a Geometry, got {type(geometry).__name__}")
        if not isinstance(camera, Camera):
            raise TypeError(f"camera must be a Camera, got {type(camera).__name__}")
        if not (_is_number(background_reflectance) and 0 < background_reflectance <= 1):
            raise ValueError(f"background_reflectance {background_reflectance!r}; "
                             "expected 0 < r <= 1")
        if phase_increases is not None and phase_increases not in PHASE_DIRECTIONS:
            raise ValueError(f"phase_increases {phase_increases!r}; expected one of "
                             f"{', '.join(PHASE_DIRECTIONS)}")
        if calibration_height_mm is not None and not (_is_number(calibration_height_mm)
                                                      and calibration_height_mm > 0):
            raise ValueError(f"calibration_height_mm {calibration_height_mm!r}; expected > 0")
        if frame_format not in ("png", "tiff"):
            raise ValueError(f"frame_format {frame_format!r}; expected 'png' or 'tiff'")
        if isinstance(png_compression, bool) or png_compression not in range(10):
            raise ValueError(f"png_compression {png_compression!r}; expected an integer 0-9")
        self.png_compression = int(png_compression)
        self.projector = projector_section(projector) if projector is not None else None
        metadata = dict(metadata or {})
        json.dumps(metadata, allow_nan=False)  # fail now, not at the end of an acquisition
        self.folder = Path(folder)
        self.geometry = geometry
        self.camera = camera
        self.background_reflectance = float(background_reflectance)
        self.phase_increases = phase_increases
        self.calibration_height_mm = (float(calibration_height_mm)
                                      if calibration_height_mm is not None else None)
        self.metadata = metadata
        self.frame_format = frame_format
        self.fsync = fsync
        self.journal_interval_s = float(journal_interval_s)
        self._last_journal = float("-inf")
        self.manifest_path = self.folder / MANIFEST_NAME
        self.partial_path = self.folder / PARTIAL_NAME
        for p in (self.manifest_path, self.partial_path):
            if p.exists() and not overwrite:
                raise FileExistsError(f"{p} exists; refusing to overwrite a scan "
                                      "(pass overwrite=True)")
        if overwrite and self.manifest_path.exists():
            # the old manifest would describe frames this writer is about to replace
            self.manifest_path.unlink()
        (self.folder / FRAMES_DIR).mkdir(parents=True, exist_ok=True)
        self._frames: list[Frame] = []
        self._keys: dict[tuple, Frame] = {}
        self._names: set[str] = set()
        self._periods: list[float] = []
        self._n_dark = 0
        self._closed = False
        self._journal()

    @property
    def frames(self) -> tuple[Frame, ...]:
        return tuple(self._frames)

    def manifest(self) -> dict:
        """The manifest of the frames written so far."""
        m: dict[str, Any] = {
            "format": FORMAT, "format_version": FORMAT_VERSION,
            "geometry": self.geometry.to_manifest(), "camera": self.camera.to_manifest(),
            "background": {"reflectance": _num(self.background_reflectance)},
        }
        if self.phase_increases is not None:
            m["fringes"] = {"phase_increases": self.phase_increases}
        if self.calibration_height_mm is not None:
            m["calibration_object"] = {"height_mm": _num(self.calibration_height_mm)}
        if self.projector is not None:
            m["projector"] = dict(self.projector)
        m["metadata"] = dict(self.metadata)
        m["frames"] = [f.to_manifest() for f in self._frames]
        return m

    def _journal(self) -> None:
        write_json_atomic(self.partial_path, self.manifest(), fsync=self.fsync)
        self._last_journal = time.monotonic()

    def _name(self, role: str, az: float | None, period: float | None,
              step: int | None) -> str:
        ext = ".png" if self.frame_format == "png" else ".tif"
        if role == "dark":
            stem = f"dark_{self._n_dark:03d}"
        else:
            a = f"{int(round(az)):03d}" if float(az).is_integer() else f"{az:07.3f}"
            stem = f"a{a}_{role}"
            if period is not None:
                ptxt = f"{period:.3f}"
                if abs(float(ptxt) - period) > 1e-9:
                    ptxt = f"{period:.9g}"
                stem += f"_p{ptxt}_s{step}"
        name = f"{FRAMES_DIR}/{stem}{ext}"
        if name in self._names:  # only if two keys format alike
            name = f"{FRAMES_DIR}/{stem}_{len(self._frames):04d}{ext}"
        return name

    def add_frame(self, image: np.ndarray, role: str, *, azimuth_deg: float | None = None,
                  period_mm: float | None = None, step_index: int | None = None,
                  nominal_step_deg: float | None = None) -> Frame:
        """Write one frame and record it.

        Parameters
        ----------
        image : ndarray, shape (H, W)
            ``camera.dtype`` (uint8 for 8 bits, else uint16), values at most
            ``camera.full_scale``.
        role : str
            One of :data:`ROLES`.
        azimuth_deg : float
            Required for every role but dark; must be a geometry azimuth.
        period_mm, step_index, nominal_step_deg
            Required for fringe roles, not allowed otherwise.  step_index 0..N-1 for the
            scan's N equal steps per period (MIN_PHASE_STEPS <= N <= MAX_PHASE_STEPS).

        Returns
        -------
        Frame

        Raises
        ------
        ValueError
            Unknown role, missing or extra parameters, wrong dtype/shape/values,
            or a frame with the same (role, azimuth, period, step) already added.
        RuntimeError
            The writer is closed.
        """
        if self._closed:
            raise RuntimeError("ScanWriter is closed")
        if role not in ROLES:
            raise ValueError(f"unknown role {role!r}; expected one of {', '.join(ROLES)}")
        given = {"azimuth_deg": azimuth_deg, "period_mm": period_mm, "step_index": step_index,
                 "nominal_step_deg": nominal_step_deg}
        needed = (set() if role == "dark" else {"azimuth_deg"} if role in PER_AZIMUTH_ROLES
                  else set(given))
        missing = [k for k in given if k in needed and given[k] is None]
        extra = [k for k in given if k not in needed and given[k] is not None]
        if missing or extra:
            raise ValueError(f"add_frame({role!r}): " + "; ".join(
                ([f"needs {', '.join(missing)}"] if missing else [])
                + ([f"does not take {', '.join(extra)}"] if extra else [])))
        az_idx = az = period = step = nominal = None
        if role != "dark":
            az_idx = self.geometry.azimuth_index(azimuth_deg)
            az = self.geometry.azimuths_deg[az_idx]
        if role in FRINGE_ROLES:
            if not (_is_number(period_mm) and period_mm > 0):
                raise ValueError(f"period_mm {period_mm!r}; expected a number > 0")
            if not (_is_int(step_index) and 0 <= step_index < MAX_PHASE_STEPS):
                raise ValueError(f"step_index {step_index!r}; expected an integer 0 .. "
                                 f"{MAX_PHASE_STEPS - 1} (0-based, N equal steps per period)")
            if not (_is_number(nominal_step_deg) and 0 < nominal_step_deg < 180):
                raise ValueError(f"nominal_step_deg {nominal_step_deg!r}; expected 0 < step < 180")
            period = next((q for q in self._periods if abs(q - period_mm) <= PERIOD_TOL_MM), None)
            if period is None:
                period = float(period_mm)
                self._periods.append(period)
            step, nominal = int(step_index), float(nominal_step_deg)
        key = (role, az_idx, period, step)
        if role != "dark" and key in self._keys:
            raise ValueError(f"duplicate frame: {_describe_key(role, az, period, step)} was "
                             f"already added as {self._keys[key].file}")
        image = np.asarray(image)
        if image.dtype != self.camera.dtype:
            raise ValueError(f"add_frame({role!r}): dtype {image.dtype}, expected "
                             f"{self.camera.dtype} for a {self.camera.bit_depth}-bit camera")
        if image.shape != self.geometry.shape:
            raise ValueError(f"add_frame({role!r}): shape {image.shape}, expected "
                             f"{self.geometry.shape} (height, width) from geometry")
        if self.camera.bit_depth not in (8, 16) and image.size and int(image.max()) > \
                self.camera.full_scale:
            raise ValueError(f"add_frame({role!r}): value {int(image.max())} exceeds the "
                             f"{self.camera.bit_depth}-bit full scale {self.camera.full_scale}")

        name = self._name(role, az, period, step)
        path = self.folder / name
        if self.frame_format == "png":
            write_png(path, image, compression=self.png_compression, fsync=self.fsync)
        else:
            write_tiff(path, image, fsync=self.fsync)
        frame = Frame(index=len(self._frames), role=role, file=name, path=path, azimuth_deg=az,
                      period_mm=period, step_index=step, nominal_step_deg=nominal,
                      azimuth_index=az_idx)
        self._frames.append(frame)
        self._names.add(name)
        if role == "dark":
            self._n_dark += 1
        else:
            self._keys[key] = frame
        if time.monotonic() - self._last_journal >= self.journal_interval_s:
            self._journal()
        return frame

    def close(self) -> Path:
        """Validate the complete scan and write ``scan.json``; return its path.

        Raises
        ------
        ScanFormatError
            The scan is incomplete or inconsistent (e.g. a role missing at an
            azimuth); the frames and ``scan.json.partial`` stay on disk.
        """
        if self._closed:
            return self.manifest_path
        manifest = self.manifest()
        problems = manifest_problems(manifest, self.folder)
        if problems:
            self._journal()
            raise ScanFormatError(self.folder, problems)
        write_json_atomic(self.manifest_path, manifest, fsync=self.fsync)
        try:
            self.partial_path.unlink()
        except FileNotFoundError:
            pass
        self._closed = True
        return self.manifest_path

    def __enter__(self) -> "ScanWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> bool:
        if exc_type is None:
            self.close()
            return False
        if not self._closed:
            try:
                self._journal()
            except Exception as jexc:  # never hide the original exception
                if hasattr(exc, "add_note"):
                    exc.add_note(f"(could not journal {self.partial_path}: {jexc})")
        return False
