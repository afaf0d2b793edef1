"""Scan format v1, the rules: the JSON Schema and what a schema cannot say.

The structural truth is the JSON Schema ``acquisition/scan/schema/scan-v1.schema.json``
(:func:`schema`).  This module adds cross-field rules (azimuth sets, fringe step sets),
file checks and frame header checks (without decoding pixels), and turns every problem
into a message naming the field or frame (``frames[i] (file)``) and what was expected.
:func:`manifest_problems` lists them all; :func:`~.reader.load_scan` raises them in one
:class:`~acquisition.errors.ScanFormatError`.
"""

from __future__ import annotations

import difflib
import json
import os
import re
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path, PurePosixPath
from typing import Any, Sequence

from ..errors import ImageFileError
from .imageio import read_header
from .model import (
    BACKGROUND_COLOR_ROLES,
    BIT_DEPTHS,
    COLOR_ROLES,
    FORMAT,
    FORMAT_VERSION,
    FRINGE_ROLES,
    MAX_PHASE_STEPS,
    MIN_PHASE_STEPS,
    PERIOD_TOL_MM,
    ROLES,
    Camera,
    Frame,
    Geometry,
    Response,
    _azimuth_problems,
    _describe_key,
    _fmt,
    _fmt_list,
    _is_int,
    _is_number,
    _show,
    _table_problems,
)
from .png_check import size_problem
from .projector_response import ProjectorResponse

__all__ = ["schema", "manifest_problems"]

_SECTION_ORDER = ("format", "format_version", "geometry", "camera", "background", "fringes",
                  "calibration_object", "projector", "metadata", "frames")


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

    # calibration object's edge windows (optional): inside the frame, big enough
    co = manifest.get("calibration_object")
    if isinstance(co, dict) and "edge_regions_px" in co and size is not None \
            and _clean(bad, ("calibration_object",)):
        problems += _edge_region_problems(co["edge_regions_px"], (size[1], size[0]))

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


def _edge_region_problems(regions: list, size: tuple[int, int]) -> list[str]:
    """``calibration_object.edge_regions_px``: each window inside the frame, >= 16 x 16 px."""
    H, W = size
    out = []
    for i, (r0, r1, c0, c1) in enumerate(regions):
        if not (0 <= r0 < r1 <= H and 0 <= c0 < c1 <= W):
            out.append(f"calibration_object.edge_regions_px[{i}] {[r0, r1, c0, c1]}: expected "
                       f"0 <= row0 < row1 <= {H} and 0 <= col0 < col1 <= {W} (the frame)")
        elif min(r1 - r0, c1 - c0) < 16:
            out.append(f"calibration_object.edge_regions_px[{i}] {[r0, r1, c0, c1]}: expected "
                       "a window of at least 16 x 16 pixels")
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
