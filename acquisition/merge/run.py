"""``merge``: the faces of one object (reconstruction folders) into one closed, coloured model.

Steps: each folder → a face cloud (:mod:`.clouds`); initial scan → model transforms from the
declared poses (:mod:`.poses`) or, with none, from feature registration; star sweeps and a
pose graph (:mod:`.register`); confidence selection, screened Poisson and sharpening
(every vertex put on the sharpest faces' own height maps, :mod:`.surface`);
the PLY (its header names every face and its pose), a JSON report (per-pair overlap and RMS,
watertightness, and against the truth of a simulated solid its distances, wedge depths and
pose errors) and the six-direction render, written beside the model.

Output safety (:mod:`acquisition.safety`): checked before any work; no output may lie in an
input folder; every file is written under a temporary name and renamed.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from .. import safety
from ..errors import ReliefscanError
from ..scan.imageio import write_json_atomic
from . import register as reg
from .clouds import FaceCloud, load_face
from .poses import (
    POSES,
    Pose,
    from_declared,
    invert,
    measured_rotation,
    named_rotation,
    pose_errors,
)
from .refine import refine
from .surface import Model, poisson, select, sharpen, voxel_downsample


@dataclass
class MergeConfig:
    """Settings of a merge (defaults scale with the pixel pitch)."""

    init_error_mm: float = 0.3
    """How far off (mm) the start may put a face: the first correspondence cut-off of the
    joint refinement (the feature start's ICP sweeps begin at ``feature_voxel_mm`` x 3)."""
    voxel_px: float = 2.0
    """ICP voxel size in pixels of the coarsest face."""
    keep_ratio: float = 0.5
    """Confidence selection (:mod:`.surface`)."""
    cell_px: float = 3.0
    depth: int | None = None
    """Poisson octree depth (None: from the pitch, :func:`.surface.poisson_depth`: cells of
    about one pixel when the model is sharpened, else at most one pixel)."""
    trim_px: float = 4.0
    poisson_voxel_px: float = 0.0
    """> 0: Poisson gets one confidence-weighted point per cube of this many pixels (faster,
    coarser: at 0.05 mm, 2 px took the benchmark from 44 to 22 s of CPU but its edge wedges
    from 7.3 to 14.6 µm, README); 0: every selected point."""
    sharpen_px: float = 3.0
    """Vertices are moved onto the sharpest faces' own surfaces by at most this many pixels
    (:func:`.surface.sharpen`; 0: the Poisson surface as it is)."""
    sweeps: int = 3
    """ICP sweeps after a feature-based start (:func:`.register.star_sweeps`); a declared
    start goes to the joint refinement directly."""
    graph_rounds: int = 0
    """Rounds of Open3D's pose graph between the sweeps and the joint refinement (0: none;
    the joint refinement of :mod:`.refine` optimises all poses together, on every pair)."""
    refine_iterations: int = 30
    refine_points: int = 40_000
    """Points per face in the joint refinement (a random subset; 40 000 instead of 80 000
    took the benchmark's refinement from 7.4 to 2.8 s of CPU, its pose errors from 0.17 to
    0.24 µm, and those of the reconstructed 0.05 mm faces from 1.65 to 1.67 µm)."""
    truth_samples: int = 400_000
    """Surface samples per direction of the comparison with a simulated solid's truth."""
    feature_voxel_mm: float = 0.6
    """Voxel of the feature (FPFH + RANSAC) start when no pose is declared."""


@dataclass
class MergeResult:
    model: Model
    transforms: list
    report: dict
    paths: dict


def outputs_for(model_path: Path) -> dict:
    """The files a merge writes: the model, its report and its six-direction render."""
    model_path = Path(model_path)
    if model_path.suffix.lower() != ".ply":
        raise ReliefscanError(f"{model_path}: the merged model is written as PLY (.ply)")
    stem = model_path.with_suffix("")
    return {
        "model": model_path,
        "report": Path(f"{stem}.merge.json"),
        "views": Path(f"{stem}.views.png"),
    }


def _truth_of(folder: Path):
    """(solid, pose) of a simulated solid behind a reconstruction (or truth) folder, or None."""
    from ..simulator.solid_scan import POSE_FILE, load_truth

    cands = [folder, folder / "truth"]
    try:
        res = json.loads((folder / "result.json").read_text())
        scan = res.get("scan", {}).get("path")
        if scan:
            cands.append(Path(scan) / "truth")
    except (OSError, ValueError, AttributeError):
        pass
    for c in cands:
        if (c / POSE_FILE).is_file():
            return load_truth(c)
    return None


def declared_transform(decl, face: FaceCloud, folder: Path) -> np.ndarray:
    """The initial scan → model transform of a face from its declaration: a pose name
    (:data:`.poses.POSES`), ``truth`` (the simulated scan's own pose), a pose JSON file, a
    :class:`.poses.Pose` or a 4 x 4 scan → model matrix."""
    if isinstance(decl, np.ndarray) and decl.shape == (4, 4):
        return decl.astype(np.float64)
    if isinstance(decl, Pose):
        return invert(decl.matrix())
    decl = str(decl)
    if decl in POSES:
        rot, _corr = measured_rotation(face.points, face.normals, named_rotation(decl))
        return from_declared(rot, face.center_mm)
    if decl == "truth":
        t = _truth_of(folder)
        if t is None:
            raise ReliefscanError(
                f"{folder}: --poses truth, but no truth pose.json found "
                "(only simulated solid scans have one)"
            )
        return invert(t[1].matrix())
    p = Path(decl)
    if p.is_file():
        try:
            return invert(Pose.from_dict(json.loads(p.read_text())).matrix())
        except (KeyError, TypeError, ValueError) as e:
            raise ReliefscanError(f"{p}: not a pose file ({e})") from None
    raise ReliefscanError(
        f"pose {decl!r} for {folder}: expected one of {', '.join(POSES)}, "
        "'truth' or a pose JSON file"
    )


def merge(
    folders: Sequence[str | Path],
    model_path: str | Path,
    *,
    poses: Sequence | None = None,
    config: MergeConfig | None = None,
    render: bool = True,
    evaluate: bool = True,
    initial: Sequence[np.ndarray] | None = None,
    progress=None,
) -> MergeResult:
    """Merge reconstruction folders (one per face) into ``model_path`` (PLY); see the module.

    ``config``: :class:`MergeConfig` (default settings when None).  ``poses``: one
    declaration per folder (:func:`declared_transform`), or None for the
    feature-based start.  ``initial``: explicit 4 x 4 scan → model starts (overrides poses;
    the perturbation experiments use it).  ``progress(stage)``: called per stage.
    """
    config = config if config is not None else MergeConfig()
    folders = [Path(f) for f in folders]
    if len(folders) < 2:
        raise ReliefscanError("merge: give at least two reconstruction folders")
    if poses is not None and len(poses) != len(folders):
        raise ReliefscanError(f"merge: {len(poses)} poses for {len(folders)} folders")
    paths = outputs_for(Path(model_path))
    inputs = [safety.Input(f, "reconstruction folder", whole=True) for f in folders]
    for p in paths.values():
        safety.check_file_output(p, inputs)
    say = progress or (lambda stage: None)
    t0, c0 = time.perf_counter(), time.process_time()
    timings, cpu = {}, {}
    mark = c0
    say("load")
    clouds = [load_face(f) for f in folders]
    timings["load"] = time.perf_counter() - t0
    cpu["load"], mark = time.process_time() - mark, time.process_time()
    pitch = max(c.pitch_mm for c in clouds)
    voxel = config.voxel_px * pitch
    t = time.perf_counter()
    say("register")
    tree = None
    if initial is not None:
        T0 = [np.asarray(m, np.float64) for m in initial]
        start = "given"
    elif poses is not None:
        T0 = [declared_transform(d, c, f) for d, c, f in zip(poses, clouds, folders)]
        # (a named pose is corrected by the face's own axes: poses.measured_rotation)
        start = "declared"
    else:
        T0, tree = reg.feature_start(clouds, config.feature_voxel_mm)
        start = "features"
    T = T0
    if start == "features" and config.sweeps:
        T = reg.star_sweeps(
            clouds,
            T0,
            init_error_mm=3 * config.feature_voxel_mm,
            voxel_mm=voxel,
            sweeps=config.sweeps,
        )
    if len(clouds) > 2 and config.graph_rounds:
        T = reg.pose_graph(clouds, T, voxel_mm=voxel, rounds=config.graph_rounds)
    timings["register_icp"] = time.perf_counter() - t
    cpu["register_icp"], mark = time.process_time() - mark, time.process_time()
    t = time.perf_counter()
    say("refine")
    T, refine_report = refine(
        clouds,
        T,
        iterations=config.refine_iterations,
        max_points=config.refine_points,
        start_mm=config.init_error_mm,
    )
    timings["refine"] = time.perf_counter() - t
    cpu["refine"], mark = time.process_time() - mark, time.process_time()
    stats = reg.final_stats(clouds, T)
    t = time.perf_counter()
    say("surface")
    moved = [c.transformed(m) for c, m in zip(clouds, T)]
    keep = select(
        [c.points for c in moved],
        [c.weights for c in moved],
        config.cell_px * pitch,
        config.keep_ratio,
    )
    pts = np.concatenate([c.points[k] for c, k in zip(moved, keep)])
    nrm = np.concatenate([c.normals[k] for c, k in zip(moved, keep)])
    col = np.concatenate([c.colors[k] for c, k in zip(moved, keep)])
    if config.poisson_voxel_px > 0:
        w = np.concatenate([c.weights[k] for c, k in zip(moved, keep)])
        pts, nrm, col = voxel_downsample(pts, nrm, col, w, config.poisson_voxel_px * pitch)
    model = poisson(
        pts,
        nrm,
        col,
        pitch,
        depth=config.depth,
        trim_px=config.trim_px,
        coarse=config.sharpen_px > 0,
    )
    if config.sharpen_px > 0:
        model = sharpen(
            model, clouds, T, pitch, keep_ratio=config.keep_ratio, max_move_px=config.sharpen_px
        )
    timings["surface"] = time.perf_counter() - t
    cpu["surface"], mark = time.process_time() - mark, time.process_time()
    decl = (
        [str(d) if not isinstance(d, (np.ndarray, Pose)) else "matrix" for d in poses]
        if poses is not None
        else None
    )
    report = {
        "kind": "merge",
        "faces": [
            {
                "folder": str(f),
                "pose": decl[k] if decl else None,
                "points": len(c),
                "selected": int(keep[k].sum()),
                "scan_to_model": T[k].tolist(),
            }
            for k, (f, c) in enumerate(zip(folders, clouds))
        ],
        "start": start,
        "feature_tree": tree,
        "pitch_mm": pitch,
        "refine": refine_report,
        "pairs": _pairs(stats, refine_report),
        "surface": model.report,
        "config": config.__dict__,
        "timings_s": timings,
        "cpu_s": cpu,
    }
    if evaluate:
        truths = [_truth_of(f) for f in folders]
        if all(tr is not None for tr in truths):
            say("truth")
            report["truth"] = evaluate_truth(model, T, truths, clouds, samples=config.truth_samples)
    say("write")
    _write(paths, model, report, folders, decl, render)
    timings["total"] = time.perf_counter() - t0
    cpu["total"] = time.process_time() - c0
    write_json_atomic(paths["report"], report)
    return MergeResult(model, T, report, paths)


def _pairs(stats, refine_report) -> list[dict]:
    """Per pair: overlap and nearest-neighbour RMS (:func:`.register.final_stats`; biased by
    the sampling on the curved overlaps) and the joint refinement's robust residual spread
    against the other face's interpolated surface (the larger of the two directions)."""
    sig: dict = {}
    for p in refine_report["pairs"]:
        key = tuple(sorted((p["target"], p["source"])))
        sig[key] = max(sig.get(key, 0.0), p["robust_sigma_um"])
    out = []
    for st in stats:
        d = st.to_dict()
        d["refine_sigma_um"] = sig.get((st.i, st.j))
        out.append(d)
    return out


def evaluate_truth(
    model: Model, T, truths, clouds, spacing_mm: float | None = None, samples: int = 400_000
) -> dict:
    """The model against the simulated solid (:mod:`.truth`), in face 0's gauge."""
    from . import truth as tr

    solid = truths[0][0]
    t_true = [invert(p.matrix()) for _s, p in truths]  # scan → object
    gauge = t_true[0] @ invert(T[0])  # model → object
    v = model.vertices @ gauge[:3, :3].T + gauge[:3, 3]
    pitch = max(c.pitch_mm for c in clouds)
    tv, tf, _ = solid.mesh(spacing_mm or min(pitch / 2, 0.05))
    out = {
        "gauge": "face 0's true pose",
        "distances": tr.distances(v, model.faces, tv, tf, samples),
        "edge_wedges": tr.wedge_depth_errors(solid, v, model.faces, tv, tf),
        "pose_errors": pose_errors(T, t_true, [c.points for c in clouds]),
    }
    return out


def _write(paths, model: Model, report: dict, folders, decl, render: bool) -> None:
    from ..export.mesh import Mesh, write_ply

    comments = [
        f"merged_from {k} {f} pose {decl[k] if decl else 'features'}" for k, f in enumerate(folders)
    ]
    comments.append(f"merge_faces {len(folders)} watertight {model.report['watertight']}")
    comments += [
        f"merge_pair {p['faces'][0]} {p['faces'][1]} overlap {p['overlap']:.3f} "
        f"rms_um {p['rms_um']:.2f} refine_sigma_um "
        + (f"{p['refine_sigma_um']:.2f}" if p["refine_sigma_um"] is not None else "-")
        for p in report["pairs"]
    ]
    colors = np.round(np.clip(model.colors, 0, 1) * 255).astype(np.uint8)
    mesh = Mesh(
        model.vertices.astype(np.float32),
        model.faces.astype(np.int32),
        model.normals.astype(np.float32),
        colors,
        float(report["pitch_mm"]),
    )
    write_ply(paths["model"], mesh, comments=comments)
    if render:
        from .views import write_six_views

        write_six_views(paths["views"], model.vertices, model.faces, model.colors)
