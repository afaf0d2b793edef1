"""Scan format v1, the frames' rules (part of :mod:`.validation`): per-frame fields, files and
headers (read without decoding pixels), and the sets a reconstruction needs (every azimuth's
fringe steps, periods and colours).  Each problem names the frame (``frames[i] (file)``)."""

from __future__ import annotations

import re
from pathlib import Path, PurePosixPath
from typing import Any

from ..errors import ImageFileError
from .imageio import read_header
from .model import (
    BACKGROUND_COLOR_ROLES,
    COLOR_ROLES,
    FRINGE_ROLES,
    MAX_PHASE_STEPS,
    MIN_PHASE_STEPS,
    PERIOD_TOL_MM,
    ROLES,
    Frame,
    Geometry,
    _describe_key,
    _fmt,
    _fmt_list,
    _is_int,
    _is_number,
)

__all__: list[str] = []


def _frame_label(manifest: Any, i: int) -> str:
    frames = manifest.get("frames") if isinstance(manifest, dict) else None
    entry = frames[i] if isinstance(frames, list) and i < len(frames) else None
    if isinstance(entry, dict) and isinstance(entry.get("file"), str) and entry["file"]:
        return f"frames[{i}] ({entry['file']})"
    return f"frames[{i}]"


_ABS_RE = re.compile(r"^(/|[A-Za-z]:)")


def _check_frames(
    manifest: dict,
    entries: list,
    geometry: Geometry | None,
    size: tuple[int, int] | None,
    bit_depth: int | None,
    folder: Path | None,
    problems: list[str],
    check_files: bool,
) -> list[Frame]:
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
                problems.append(
                    f"{label}: file is an absolute path; expected a path relative "
                    "to the scan folder"
                )
            elif ".." in parts:
                problems.append(
                    f"{label}: file leaves the scan folder ('..'); frames must lie inside it"
                )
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
                problems.append(
                    f"{label}: azimuth_deg {_fmt(a)} is not one of "
                    f"geometry.azimuths_deg ({_fmt_list(geometry.azimuths_deg)})"
                )
                continue
            az_deg = geometry.azimuths_deg[az_idx]
        if role in FRINGE_ROLES:
            p, s, n = entry.get("period_mm"), entry.get("step_index"), entry.get("nominal_step_deg")
            if not (
                _is_number(p) and p > 0 and _is_int(s) and s >= 0 and _is_number(n) and 0 < n < 180
            ):
                continue
            period, step, nominal = canonical_period(float(p)), int(s), float(n)
        frame = Frame(
            index=i,
            role=role,
            file=file,
            path=path,
            azimuth_deg=az_deg,
            period_mm=period,
            step_index=step,
            nominal_step_deg=nominal,
            azimuth_index=az_idx,
        )
        if role != "dark":
            other = seen_keys.get(frame.key)
            if other is not None:
                problems.append(
                    f"{label}: duplicate of {other.label}: both are "
                    f"{_describe_key(role, az_deg, period, step)}"
                )
                continue
            seen_keys[frame.key] = frame
        frames.append(frame)
    return frames


def _file_problems(
    label: str, path: Path, size: tuple[int, int] | None, bit_depth: int | None
) -> list[str]:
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
        out.append(
            f"{label}: size {h.width}x{h.height} (width x height), expected "
            f"{size[0]}x{size[1]} from geometry"
        )
    if bit_depth is not None:
        want = "uint8" if bit_depth == 8 else "uint16"
        if h.dtype != want or h.bit_depth != (8 if bit_depth == 8 else 16):
            plain = h.dtype.startswith("uint") or h.dtype == "unknown"
            stored = f"{h.bit_depth}-bit" + ("" if plain else f" {h.dtype}")
            out.append(
                f"{label}: {stored} {kind}, expected {8 if bit_depth == 8 else 16}-bit "
                f"unsigned integer samples for camera.bit_depth {bit_depth}"
            )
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
            why = (
                "every geometry azimuth needs a white frame (photometric stereo)"
                if role == "white"
                else "every azimuth needs one for the flat-field of its white frame"
            )
            problems.append(f"{role}: no frame at azimuth(s) {_fmt_list(missing)}; {why}")

    for role in COLOR_ROLES + BACKGROUND_COLOR_ROLES + FRINGE_ROLES:
        if role in by_role:
            missing = azimuths_missing(role)
            if missing:
                problems.append(
                    f"{role}: no frame at azimuth(s) {_fmt_list(missing)}; a role "
                    "captured at one azimuth must be captured at every azimuth"
                )

    colors = [r for r in COLOR_ROLES if r in by_role]
    if colors and len(colors) < 3:
        absent = [r for r in COLOR_ROLES if r not in by_role]
        problems.append(
            f"color frames: found {', '.join(colors)} but not {', '.join(absent)}; "
            "red, green and blue come together"
        )
    for c, bg in zip(COLOR_ROLES, BACKGROUND_COLOR_ROLES):
        if c in by_role and bg not in by_role:
            problems.append(
                f"{bg}: missing; the {c} frames need the background under {c} "
                "light at every azimuth (color correction)"
            )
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
        problems.append(
            f"fringe frames: different numbers of phase steps per period ({found}); "
            "every fringe role uses the same N steps at every azimuth and period"
        )

    fr_periods = sorted({f.period_mm for f in by_role.get("fringe", [])}, reverse=True)
    for role in ("reference_fringe", "calibration_fringe"):
        if "fringe" not in by_role:
            if role in by_role:
                problems.append(f"{role}: present but the scan has no fringe frames")
            continue
        if role not in by_role:
            if role == "reference_fringe":
                problems.append(
                    "reference_fringe: missing; every fringe frame needs a "
                    "reference_fringe frame (the flat reference plane) with the same "
                    "azimuth, period_mm and step_index"
                )
            continue
        if consistent.get("fringe") and consistent.get(role):
            # both are complete grids (azimuths x periods x steps 0..3): compare periods
            periods = sorted({f.period_mm for f in by_role[role]}, reverse=True)
            if periods != fr_periods:
                problems.append(
                    f"{role}: periods {_fmt_list(periods, ' mm')} differ from the "
                    f"fringe periods {_fmt_list(fr_periods, ' mm')}; each fringe frame "
                    f"needs a {role} frame with the same azimuth, period and step"
                )


def _check_fringe_role(
    role: str, frames: list[Frame], geometry: Geometry, problems: list[str]
) -> bool:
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
            problems.append(
                f"{role} at azimuth {_fmt(az)}: no frames for period(s) "
                f"{_fmt_list(missing, ' mm')} (the role's periods are "
                f"{_fmt_list(all_periods, ' mm')}; every azimuth needs them all)"
            )
    for (ai, p), group in sorted(groups.items(), key=lambda kv: (kv[0][0], -kv[0][1])):
        where = f"{role} at azimuth {_fmt(geometry.azimuths_deg[ai])}, period {_fmt(p)} mm"
        steps = sorted(f.step_index for f in group)
        if steps != list(range(len(steps))) or not (
            MIN_PHASE_STEPS <= len(steps) <= MAX_PHASE_STEPS
        ):
            problems.append(
                f"{where}: step indices {', '.join(map(str, steps))}; expected "
                f"0 .. N-1 for N = {MIN_PHASE_STEPS} to {MAX_PHASE_STEPS} equal phase "
                "steps, each once (the paper's patterns: 0, 1, 2, 3)"
            )
        nominal = sorted({f.nominal_step_deg for f in group})
        if nominal[-1] - nominal[0] > 1e-6:
            problems.append(
                f"{where}: nominal_step_deg differs between steps "
                f"({_fmt_list(nominal)}); the steps of a period share one nominal "
                "step"
            )
    complete = len(problems) == n0
    if complete:
        azimuths = {a for (a, _) in groups}
        complete = len(azimuths) == len(geometry.azimuths_deg)
    return complete
