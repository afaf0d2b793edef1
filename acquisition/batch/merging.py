"""The faces of each object of a collection merged into one model (``reliefscan batch --merge``).

After the reconstructions, every object with two or more faces reconstructed (now or in an
earlier run) is merged by :func:`acquisition.merge.merge` into
``OUTROOT/<object>/merged.ply`` (with ``merged.merge.json`` and ``merged.views.png`` beside it).
How each face lay on the stage comes from the item's ``pose`` field (a CSV column or TOML
key: a pose name such as ``obverse``, ``reverse``, ``right-edge``, ..., a pose JSON file,
relative to the collection file, or ``truth`` for a simulated scan), or, without one, from
its face name when that is a pose name.  An object whose faces all lack a pose is merged
from the feature-based start; one with some faces declared and others not is an error of that
object (named in its record), as is a failed face: its merge is not run, the others are.

A merge is skipped when ``merged.merge.json`` records the same faces with the same input
fingerprints and configuration (its ``batch`` section) and ``force`` is off.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

__all__ = ["MODEL_NAME", "merge_objects", "object_faces"]

MODEL_NAME = "merged.ply"
"""The merged model of an object: ``OUTROOT/<object>/merged.ply``."""
_SIDE_FILES = ("merged.ply", "merged.merge.json", "merged.views.png")


def _pose_of(rec: dict, base: Path):
    from acquisition.merge.poses import POSES

    decl = (rec.get("metadata") or {}).get("pose")
    if decl is None or (isinstance(decl, str) and not decl.strip()):
        return rec["face"] if rec["face"] in POSES else None
    decl = str(decl).strip()
    if decl in POSES or decl == "truth":
        return decl
    p = Path(decl)
    return str(p if p.is_absolute() else base / p)


def object_faces(records: list, base: Path) -> dict:
    """Object → list of (record, pose declaration or None), in collection order."""
    out: dict = {}
    for rec in records:
        out.setdefault(rec["object"], []).append((rec, _pose_of(rec, base)))
    return out


def _done_before(report_path: Path, inputs: dict, cfg_hash: str) -> bool:
    try:
        doc = json.loads(report_path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return False
    sec = doc.get("batch") if isinstance(doc, dict) else None
    return (
        isinstance(sec, dict) and sec.get("inputs") == inputs and sec.get("config_hash") == cfg_hash
    )


def merge_objects(
    records: list,
    outroot: Path,
    base: Path,
    *,
    cfg_hash: str = "",
    force: bool = False,
    render: bool = True,
    config=None,
    log=None,
) -> list[dict]:
    """Merge the faces of every object of ``records`` (the batch records, see the module notes).

    ``base``: the collection file's folder (relative pose files); ``cfg_hash``: the batch's
    configuration hash (a merge is redone when it changes).  Returns one record per object
    with two or more faces: ``object``, ``model``, ``status`` (``ok``, ``skipped``,
    ``failed``), ``error``, ``faces``, ``poses``, ``seconds`` and the model's figures
    (watertight, worst pair residual, and against a simulated solid's truth its RMS and
    worst pose error).
    """
    from acquisition.errors import ReliefscanError
    from acquisition.merge import MergeConfig, merge

    log = log or (lambda s: None)
    results = []
    for obj, faces in object_faces(records, base).items():
        if len(faces) < 2:
            continue
        model = Path(outroot) / obj / MODEL_NAME
        rec = {
            "object": obj,
            "model": str(model),
            "faces": [r["face"] for r, _ in faces],
            "poses": [p for _, p in faces],
            "status": "failed",
            "error": None,
            "seconds": None,
        }
        results.append(rec)
        bad = [r["face"] for r, _ in faces if r["status"] not in ("ok", "skipped")]
        clash = [r["face"] for r, _ in faces if r["face"] in _SIDE_FILES]
        declared = [p is not None for _, p in faces]
        if bad:
            rec["error"] = f"not merged: face(s) {', '.join(bad)} not reconstructed"
        elif clash:
            rec["error"] = (
                f"not merged: face {clash[0]!r} has the name of the merged model's "
                "files; rename the face"
            )
        elif any(declared) and not all(declared):
            missing = [r["face"] for (r, p) in faces if p is None]
            rec["error"] = (
                f"not merged: face(s) {', '.join(missing)} declare no pose while "
                "the others do; give every face a 'pose' (obverse, reverse, "
                "right-edge, left-edge, top-edge, bottom-edge, truth or a pose file) "
                "or none (feature registration)"
            )
        if rec["error"]:
            log(f"reliefscan batch: {obj}: {rec['error']}")
            continue
        inputs = {r["face"]: r.get("fingerprint") for r, _ in faces}
        report_path = model.with_suffix(".merge.json")
        if (
            not force
            and all(r["status"] == "skipped" for r, _ in faces)
            and _done_before(report_path, inputs, cfg_hash)
        ):
            rec.update(status="skipped", **_figures(report_path))
            continue
        t = time.perf_counter()
        try:
            res = merge(
                [r["out"] for r, _ in faces],
                model,
                poses=[p for _, p in faces] if all(declared) else None,
                config=config or MergeConfig(),
                render=render,
            )
        except ReliefscanError as e:
            rec.update(error=str(e), seconds=time.perf_counter() - t)
            log(f"reliefscan batch: {obj}: merge failed: {e}")
            continue
        res.report["batch"] = {"inputs": inputs, "config_hash": cfg_hash}
        from acquisition.scan.imageio import write_json_atomic

        write_json_atomic(report_path, res.report)
        rec.update(status="ok", seconds=time.perf_counter() - t, **_figures(report_path))
        log(
            f"reliefscan batch: {obj}: merged {len(faces)} faces into {model} "
            f"({rec['seconds']:.1f} s)"
        )
    return results


def _figures(report_path: Path) -> dict:
    try:
        r = json.loads(report_path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}
    pairs = [
        p.get("refine_sigma_um") for p in r.get("pairs", ()) if p.get("refine_sigma_um") is not None
    ]
    out = {
        "watertight": (r.get("surface") or {}).get("watertight"),
        "worst_pair_residual_um": max(pairs) if pairs else None,
    }
    tr = r.get("truth")
    if tr:
        out["truth_rms_um"] = tr["distances"]["model_to_truth_rms_um"]
        out["worst_pose_error_um"] = max(e["rms_um"] for e in tr["pose_errors"])
    return out
