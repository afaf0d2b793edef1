"""The projector's intensity response: its model, its fit from a gray ramp, its inverse.

A digital projector maps its drive level v ∈ [0, 1] (the 8-bit value / 255) to irradiance
through a nonlinear response with a black level.  :class:`ProjectorResponse` holds one, as
relative irradiance (white = 1):

* ``gamma``: R(v) = b + (1 − b) · v^γ, b the black level relative to white (real projectors:
  γ about 1.8–2.6, b a few tenths of a percent to a few percent);
* ``lut``: R measured at drive levels ``levels`` (0 first, 1 last), linear between them.

Fringes must be sinusoidal in *irradiance*.  :meth:`ProjectorResponse.drive` inverts the
normalized response r(v) = (R(v) − R(0)) / (R(1) − R(0)): the drive v = r⁻¹(t) casts
R(0) + (R(1) − R(0)) · t, the pattern t ∈ [0, 1] linear over the projector's whole range
(the black level only lowers the contrast, as on a linear projector).

:func:`fit_projector_response` fits either model to a gray ramp (``reliefscan
calibrate-projector``, :func:`acquisition.capture.projector.measure_projector_response`).  The
scan manifest records the response in its optional ``projector`` section (SCAN_FORMAT.md §3.3).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = [
    "RESPONSE_KINDS",
    "MIN_RAMP_LEVELS",
    "ProjectorResponse",
    "fit_projector_response",
    "ramp_levels",
]

RESPONSE_KINDS = ("gamma", "lut")
MIN_RAMP_LEVELS = 17
"""The fewest gray levels a calibration ramp shows (0 and 1 included)."""


def _finite(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


@dataclass(frozen=True)
class ProjectorResponse:
    """A projector's response R(v): drive level v ∈ [0, 1] → irradiance relative to white.

    Parameters
    ----------
    kind : {"gamma", "lut"}
    gamma : float
        ``gamma``: the exponent γ > 0 (1 = linear).
    black_level : float
        ``gamma``: R(0) = b, 0 <= b < 1, relative to white (default 0).
    levels, table : tuple of float
        ``lut``: R(levels[i]) = table[i]; levels strictly increasing from 0 to 1, table
        non-decreasing with table[-1] > table[0] (normalized so that table[-1] = 1).

    Raises
    ------
    ValueError
        A value out of range (the message names it).
    """

    kind: str = "gamma"
    gamma: float | None = None
    black_level: float | None = None
    levels: tuple[float, ...] | None = None
    table: tuple[float, ...] | None = None

    def __post_init__(self):
        problems = []
        if self.kind == "gamma":
            if self.black_level is None:
                object.__setattr__(self, "black_level", 0.0)
            if not (_finite(self.gamma) and self.gamma > 0):
                problems.append(f"gamma {self.gamma!r}: expected a number > 0")
            if not (_finite(self.black_level) and 0 <= self.black_level < 1):
                problems.append(f"black_level {self.black_level!r}: expected 0 <= b < 1")
            if self.levels is not None or self.table is not None:
                problems.append("levels and table belong to kind 'lut'")
        elif self.kind == "lut":
            if self.gamma is not None or self.black_level is not None:
                problems.append("gamma and black_level belong to kind 'gamma'")
            try:
                lv = tuple(float(v) for v in self.levels)
                tb = tuple(float(v) for v in self.table)
            except (TypeError, ValueError):
                raise ValueError(
                    f"ProjectorResponse: lut needs numeric levels and table, got "
                    f"{self.levels!r}, {self.table!r}"
                ) from None
            if len(lv) != len(tb) or len(lv) < 2:
                problems.append(
                    f"levels ({len(lv)}) and table ({len(tb)}): expected the same "
                    "length, at least 2"
                )
            elif not all(map(math.isfinite, lv + tb)):
                problems.append("levels and table must be finite numbers")
            else:
                if lv[0] != 0.0 or lv[-1] != 1.0 or any(b <= a for a, b in zip(lv, lv[1:])):
                    problems.append(f"levels {list(lv)}: expected strictly increasing from 0 to 1")
                if any(b < a for a, b in zip(tb, tb[1:])) or not tb[-1] > tb[0] or tb[0] < 0:
                    problems.append(
                        f"table {list(tb)}: expected non-decreasing, >= 0, with "
                        "its last entry above its first"
                    )
            if not problems:
                tb = tuple(t / tb[-1] for t in tb)  # white = 1
            object.__setattr__(self, "levels", lv)
            object.__setattr__(self, "table", tb)
        else:
            problems.append(f"kind {self.kind!r}: expected one of {', '.join(RESPONSE_KINDS)}")
        if problems:
            raise ValueError("ProjectorResponse: " + "; ".join(problems))
        if self.kind == "gamma":
            object.__setattr__(self, "gamma", float(self.gamma))
            object.__setattr__(self, "black_level", float(self.black_level))

    # -- the model
    def irradiance(self, v) -> np.ndarray:
        """R(v): relative irradiance (white = 1) at drive levels v (clipped to [0, 1])."""
        v = np.clip(np.asarray(v, dtype=np.float64), 0.0, 1.0)
        if self.kind == "gamma":
            return self.black_level + (1.0 - self.black_level) * v**self.gamma
        return np.interp(v, self.levels, self.table)

    def drive(self, t, levels: int | None = None) -> np.ndarray:
        """The drive level that casts the fraction t ∈ [0, 1] of the projector's range.

        The inverse of the normalized response r(v) = (R(v) − R(0)) / (R(1) − R(0)).
        ``levels`` (e.g. 256): round to the projector's levels (v = k / (levels − 1)).
        """
        t = np.clip(np.asarray(t, dtype=np.float64), 0.0, 1.0)
        if self.kind == "gamma":
            v = t ** (1.0 / self.gamma)
        else:
            tb = np.asarray(self.table)
            r = (tb - tb[0]) / (tb[-1] - tb[0])
            # flat segments of a measured table: a tiny slope keeps the inverse single-valued
            r = r + np.arange(r.size) * 1e-12
            v = np.interp(t, r / r[-1], self.levels)
        if levels:
            q = levels - 1
            v = np.round(v * q) / q
        return v

    @property
    def black(self) -> float:
        """R(0), the black level relative to white."""
        return float(self.irradiance(0.0))

    def harmonic_ratio(self, n: int = 2, samples: int = 4096) -> float:
        """|B_n / B_1| of the uncompensated sinusoid t = ½(1 + cos x) cast through R."""
        x = 2 * np.pi * np.arange(samples) / samples
        c = np.fft.rfft(self.irradiance(0.5 * (1 + np.cos(x))))
        return float(abs(c[n]) / abs(c[1]))

    # -- files
    def to_manifest(self) -> dict:
        if self.kind == "gamma":
            return {
                "type": "gamma",
                "gamma": _num(self.gamma),
                "black_level": _num(self.black_level),
            }
        return {
            "type": "lut",
            "levels": [_num(v) for v in self.levels],
            "table": [_num(t) for t in self.table],
        }

    @staticmethod
    def from_manifest(d, where: str = "projector.response") -> "ProjectorResponse":
        """From the manifest form (``{"type": "gamma", ...}``); ValueError naming ``where``."""
        if not isinstance(d, dict):
            raise ValueError(f"{where}: expected an object, found {d!r}")
        kind = d.get("type")
        allowed = {
            "gamma": {"type", "gamma", "black_level"},
            "lut": {"type", "levels", "table"},
        }.get(kind)
        if allowed is None:
            raise ValueError(f"{where}.type: expected 'gamma' or 'lut', found {kind!r}")
        extra = sorted(set(d) - allowed)
        if extra:
            raise ValueError(f"{where}: unknown key(s) {', '.join(extra)} for type {kind!r}")
        try:
            if kind == "gamma":
                if "gamma" not in d:
                    raise ValueError("gamma: missing")
                return ProjectorResponse("gamma", d["gamma"], d.get("black_level", 0.0))
            return ProjectorResponse("lut", None, None, tuple(d["levels"]), tuple(d["table"]))
        except KeyError as e:
            raise ValueError(f"{where}: missing {e.args[0]!r}") from None
        except (TypeError, ValueError) as e:
            raise ValueError(f"{where}: {str(e).replace('ProjectorResponse: ', '')}") from None


def _num(x: float):
    x = float(x)
    return int(x) if x.is_integer() else x


def ramp_levels(n: int = MIN_RAMP_LEVELS, bits: int = 8) -> np.ndarray:
    """``n`` drive levels from 0 to 1, evenly spaced and rounded to the projector's ``bits``."""
    if n < MIN_RAMP_LEVELS:
        raise ValueError(f"ramp of {n} levels: expected at least {MIN_RAMP_LEVELS}")
    q = 2**bits - 1
    return np.unique(np.round(np.linspace(0.0, 1.0, n) * q)) / q


def fit_projector_response(levels, signal, kind: str = "gamma") -> tuple[ProjectorResponse, float]:
    """Fit a response to a gray ramp.

    Parameters
    ----------
    levels : (N,) array_like
        Drive levels in [0, 1], 0 and 1 included, N >= :data:`MIN_RAMP_LEVELS`.
    signal : (N,) array_like
        Linear camera signal at each level, dark-subtracted (any scale).
    kind : {"gamma", "lut"}
        ``gamma``: S = A + B v^γ by least squares (for each γ the model is linear in A, B;
        γ by a bounded scalar search), b = A / (A + B).  ``lut``: the measured levels
        normalized by the white level, made non-decreasing.

    Returns
    -------
    (ProjectorResponse, float)
        The response and the RMS residual of the fit relative to white.
    """
    v = np.asarray(levels, dtype=np.float64)
    s = np.asarray(signal, dtype=np.float64)
    if v.ndim != 1 or v.shape != s.shape:
        raise ValueError(f"levels {v.shape} and signal {s.shape}: expected two (N,) arrays")
    if v.size < MIN_RAMP_LEVELS:
        raise ValueError(f"{v.size} ramp levels: expected at least {MIN_RAMP_LEVELS}")
    order = np.argsort(v)
    v, s = v[order], s[order]
    if v[0] != 0.0 or v[-1] != 1.0:
        raise ValueError("the ramp must include drive levels 0 and 1")
    if not np.all(np.isfinite(s)) or not s[-1] > s[0]:
        raise ValueError("ramp signal: expected finite values, white above black")
    if kind == "lut":
        tb = np.maximum.accumulate(np.clip(s, 0.0, None)) / s[-1]
        tb = np.minimum(tb, 1.0)
        resp = ProjectorResponse("lut", None, None, tuple(v), tuple(tb))
        return resp, float(np.sqrt(np.mean((resp.irradiance(v) - s / s[-1]) ** 2)))
    if kind != "gamma":
        raise ValueError(f"kind {kind!r}: expected 'gamma' or 'lut'")
    from scipy.optimize import minimize_scalar

    def solve(g):
        X = np.stack([np.ones_like(v), v**g], axis=1)
        coef, *_ = np.linalg.lstsq(X, s, rcond=None)
        return coef, float(np.sum((X @ coef - s) ** 2))

    best = minimize_scalar(
        lambda g: solve(g)[1], bounds=(0.2, 6.0), method="bounded", options={"xatol": 1e-6}
    )
    g = float(best.x)
    (a, b), sse = solve(g)
    white = a + b
    resp = ProjectorResponse("gamma", g, float(np.clip(a / white, 0.0, 0.999)))
    return resp, float(np.sqrt(sse / v.size) / white)
