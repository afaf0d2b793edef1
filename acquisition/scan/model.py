"""Scan format v1, the model: its constants, the rig's :class:`Geometry`, the
:class:`Camera` and its :class:`Response`, and one :class:`Frame` entry.

A scan is a folder with a JSON manifest ``scan.json`` and lossless frames; the
specification a person can write one from is ``acquisition/scan/SCAN_FORMAT.md``.  The
rules are checked by :mod:`.validation`, scans are read by :mod:`.reader` and written by
:mod:`.writer`.

Conventions (kernels/CONVENTIONS.md): images are ``(H, W)`` indexed ``[row, col]``; world x
is +column (image right), y is -row (image up), z toward the camera; the light
at polar θ and azimuth φ (φ from +x toward +y) has direction
``L = (sin θ cos φ, sin θ sin φ, cos θ)``.  Millimetres and degrees in files.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np

from kernels.frames import light_direction

__all__ = [
    "FORMAT",
    "FORMAT_VERSION",
    "MANIFEST_NAME",
    "PARTIAL_NAME",
    "FRAMES_DIR",
    "ROLES",
    "PER_AZIMUTH_ROLES",
    "FRINGE_ROLES",
    "COLOR_ROLES",
    "BACKGROUND_COLOR_ROLES",
    "BIT_DEPTHS",
    "RESPONSE_TYPES",
    "PHASE_DIRECTIONS",
    "CARRE_STEPS",
    "MIN_PHASE_STEPS",
    "MAX_PHASE_STEPS",
    "AZIMUTH_TOL_DEG",
    "PERIOD_TOL_MM",
    "Geometry",
    "Response",
    "Camera",
    "Frame",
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

_SHOW_MAX = 6  # items listed in one message before "... and N more"


# ----------------------------------------------------------------------------- small helpers


def _is_number(x: Any) -> bool:
    return (
        isinstance(x, (int, float, np.integer, np.floating))
        and not isinstance(x, bool)
        and math.isfinite(float(x))
    )


def _is_int(x: Any) -> bool:
    if isinstance(x, bool):
        return False
    if isinstance(x, (int, np.integer)):
        return True
    return isinstance(x, (float, np.floating)) and math.isfinite(x) and float(x).is_integer()


def _num(x: float) -> int | float:
    """A number for the manifest: integral floats written as integers (30, not 30.0)."""
    x = float(x)
    return int(x) if x.is_integer() and abs(x) < 2**53 else x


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
        return light_direction(
            self.polar_angle_deg, np.asarray(self.azimuths_deg, dtype=np.float64)
        )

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
            raise ValueError(
                f"azimuth {azimuth_deg!r}° is not one of the geometry azimuths "
                f"({_fmt_list(self.azimuths_deg)})"
            )
        return i

    def to_manifest(self) -> dict:
        return {
            "pixel_pitch_mm": _num(self.pixel_pitch_mm),
            "image_height": self.height,
            "image_width": self.width,
            "polar_angle_deg": _num(self.polar_angle_deg),
            "azimuths_deg": [_num(a) for a in self.azimuths_deg],
        }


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
                problems.append(
                    f"{where}: [{j}] = {_fmt(b)} and [{i}] = {_fmt(a)} are the same "
                    f"azimuth (within {AZIMUTH_TOL_DEG:g}°); azimuths must be unique"
                )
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
            raise ValueError(
                f"Response: unknown kind {self.kind!r}; expected one of {', '.join(RESPONSE_TYPES)}"
            )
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
    problems = [
        f"[{i}] = {t!r} is not a finite number" for i, t in enumerate(table) if not _is_number(t)
    ]
    if problems:
        return problems
    for i in range(1, len(table)):
        if table[i] < table[i - 1]:
            problems.append(
                f"must be non-decreasing, but [{i}] = {_fmt(table[i])} < "
                f"[{i - 1}] = {_fmt(table[i - 1])}"
            )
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
            raise ValueError(
                f"Camera: bit_depth {self.bit_depth!r}; expected one of "
                f"{', '.join(map(str, BIT_DEPTHS))}"
            )
        if not isinstance(self.response, Response):
            raise ValueError(f"Camera: response must be a Response, got {self.response!r}")
        if not (_is_int(self.exposures_averaged) and self.exposures_averaged >= 1):
            raise ValueError(
                f"Camera: exposures_averaged {self.exposures_averaged!r}; expected an integer >= 1"
            )
        object.__setattr__(self, "bit_depth", int(self.bit_depth))
        object.__setattr__(self, "exposures_averaged", int(self.exposures_averaged))

    @property
    def full_scale(self) -> int:
        """The largest stored value, ``2**bit_depth - 1``."""
        return 2**self.bit_depth - 1

    @property
    def dtype(self) -> np.dtype:
        """numpy dtype of the frames: uint8 for 8 bits, else uint16."""
        return np.dtype(np.uint8 if self.bit_depth == 8 else np.uint16)

    def to_manifest(self) -> dict:
        return {
            "bit_depth": self.bit_depth,
            "response": self.response.to_manifest(),
            "exposures_averaged": self.exposures_averaged,
        }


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
