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
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any, Sequence

from .frame_rules import _check_frames, _check_sets, _frame_label
from .model import (
    BIT_DEPTHS,
    FORMAT,
    FORMAT_VERSION,
    Camera,
    Frame,
    Geometry,
    Response,
    _azimuth_problems,
    _is_int,
    _show,
    _table_problems,
)
from .png_check import size_problem
from .projector_response import ProjectorResponse

__all__ = ["schema", "manifest_problems"]

_SECTION_ORDER = (
    "format",
    "format_version",
    "geometry",
    "camera",
    "background",
    "fringes",
    "calibration_object",
    "projector",
    "metadata",
    "frames",
)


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
                    msg = (
                        f"{_label(manifest, path)}: unknown key {k!r}{hint} "
                        f"(allowed: {', '.join(allowed)})"
                    )
                else:
                    msg = (
                        f"unknown top-level key {k!r}{hint} (allowed: {', '.join(allowed)}; "
                        "free information belongs in metadata)"
                    )
                items.append((path + (k,), v, msg))
            continue
        if (
            v == "not"
            and isinstance(e.validator_value, dict)
            and list(e.validator_value) == ["required"]
        ):
            k = e.validator_value["required"][0]
            if path[:1] == ("frames",):
                why = f"is not used by role {inst.get('role')!r}" if isinstance(inst, dict) else ""
            elif path == ("camera", "response"):
                why = (
                    f"is not used by response type {inst.get('type')!r}"
                    if isinstance(inst, dict)
                    else ""
                )
            else:
                why = "is not allowed here"
            items.append((path + (k,), v, f"{_label(manifest, path)}: key {k!r} {why}"))
            continue
        label = _label(manifest, path)
        if v == "const":
            msg = f"{label}: expected {_show(e.validator_value)}, found {_show(inst)}"
        elif v == "enum" and path[:1] == ("frames",) and path[-1:] == ("role",):
            head = _frame_label(manifest, path[1])
            msg = (
                f"{head}: unknown role {_show(inst)}; expected one of "
                f"{', '.join(e.validator_value)}"
            )
        elif v in (
            "type",
            "enum",
            "minimum",
            "maximum",
            "exclusiveMinimum",
            "exclusiveMaximum",
            "minLength",
            "uniqueItems",
        ):
            what = "duplicate entries" if v == "uniqueItems" else _found(inst)
            msg = f"{label}: found {what}{_expected(path)}"
        elif v == "minItems":
            msg = (
                f"{label}: found {len(inst)} entr{'y' if len(inst) == 1 else 'ies'}"
                f"{_expected(path)}"
            )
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
        return _Checked(
            [f"scan.json: expected a JSON object at the top level, found {_found(manifest)}"]
        )
    version = manifest.get("format_version")
    if _is_int(version) and int(version) != FORMAT_VERSION:
        # Another version's manifest cannot be judged by v1 rules: say only that.
        problems = [f"format_version: expected {FORMAT_VERSION}, found {_show(version)}"]
        if manifest.get("format") != FORMAT:
            problems.insert(
                0, f"format: expected {_show(FORMAT)}, found {_show(manifest.get('format'))}"
            )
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
        out.geometry = Geometry(
            pixel_pitch_mm=g["pixel_pitch_mm"],
            height=size[1],
            width=size[0],
            polar_angle_deg=g["polar_angle_deg"],
            azimuths_deg=azimuths,
        )
    # a stand-in carrying only the azimuths, for matching frames to them
    matcher = Geometry(1.0, 1, 1, 45.0, azimuths) if azimuths is not None else None

    # camera
    c = manifest.get("camera")
    bit_depth = None
    if (
        isinstance(c, dict)
        and c.get("bit_depth") in BIT_DEPTHS
        and _clean(bad, ("camera", "bit_depth"))
    ):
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
    if (
        isinstance(co, dict)
        and "edge_regions_px" in co
        and size is not None
        and _clean(bad, ("calibration_object",))
    ):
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
        out.frames = _check_frames(
            manifest, frames, matcher, size, bit_depth, folder, problems, check_files
        )
        if matcher is not None:
            _check_sets(out.frames, matcher, problems)
    return out


def _edge_region_problems(regions: list, size: tuple[int, int]) -> list[str]:
    """``calibration_object.edge_regions_px``: each window inside the frame, >= 16 x 16 px."""
    H, W = size
    out = []
    for i, (r0, r1, c0, c1) in enumerate(regions):
        if not (0 <= r0 < r1 <= H and 0 <= c0 < c1 <= W):
            out.append(
                f"calibration_object.edge_regions_px[{i}] {[r0, r1, c0, c1]}: expected "
                f"0 <= row0 < row1 <= {H} and 0 <= col0 < col1 <= {W} (the frame)"
            )
        elif min(r1 - r0, c1 - c0) < 16:
            out.append(
                f"calibration_object.edge_regions_px[{i}] {[r0, r1, c0, c1]}: expected "
                "a window of at least 16 x 16 pixels"
            )
    return out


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
