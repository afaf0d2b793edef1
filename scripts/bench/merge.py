"""``reliefscan bench --merge``: time ``merge`` on six faces of the simulated tablet.

Each face is the truth of a pose of the closed tablet (``simulate-solid --truth-only``: the
maps a reconstruction writes, without rendering frames) on a camera frame of
``--merge-shape`` (default 1024 x 1280 = 1.3 Mpx) at ``--merge-pitch`` mm; the faces are
cached in ``--work-dir`` (default a temporary folder).  Timed: one ``merge`` with the named
poses, as the command runs it (load, refinement, selection, Poisson, PLY and six-view
render), without the comparison with the truth, which a real object has not; that follows,
untimed, and its figures go to the JSON too.  The CPU seconds of the process (every thread)
and the load average are reported beside the wall time: on a shared machine the wall time
says more about the neighbours than about the merge.
"""

from __future__ import annotations

import json
import tempfile
import time
from pathlib import Path


def _loadavg():
    try:
        import os

        return [round(v, 1) for v in os.getloadavg()]
    except OSError:
        return None


def run(
    work: Path | None,
    pitch_mm: float,
    shape: tuple[int, int],
    json_path: Path | None,
    quiet: bool = False,
) -> dict:
    from acquisition.merge import POSES, merge
    from acquisition.merge.clouds import load_face
    from acquisition.merge.run import MergeConfig, _truth_of, evaluate_truth
    from acquisition.simulator.solid import make_solid
    from acquisition.simulator.solid_scan import pose_for, write_truth_face

    tmp = None
    if work is None:
        tmp = tempfile.TemporaryDirectory(prefix="reliefscan-bench-merge-")
        work = Path(tmp.name)
    work = Path(work)
    faces_dir = work / f"faces-{pitch_mm:g}mm-{shape[0]}x{shape[1]}"
    solid = make_solid(seed=7)
    folders = [faces_dir / p for p in POSES]
    t = time.perf_counter()
    if not all((f / "height.tif").is_file() for f in folders):
        mesh = solid.mesh(pitch_mm / 2)
        for name, f in zip(POSES, folders):
            if not (f / "height.tif").is_file():
                write_truth_face(
                    f,
                    solid,
                    pose_for(name, mesh[0]),
                    pitch_mm,
                    shape=shape,
                    mesh=mesh,
                    overwrite=True,
                )
    prep = time.perf_counter() - t
    model = work / "bench-model.ply"
    t, cpu = time.perf_counter(), time.process_time()
    res = merge(folders, model, poses=list(POSES), evaluate=False)
    seconds, cpu = time.perf_counter() - t, time.process_time() - cpu
    clouds = [load_face(f) for f in folders]
    truth = evaluate_truth(
        res.model,
        res.transforms,
        [_truth_of(f) for f in folders],
        clouds,
        samples=MergeConfig().truth_samples,
    )
    out = {
        "faces": len(folders),
        "frame": list(shape),
        "megapixels_per_face": shape[0] * shape[1] / 1e6,
        "pitch_mm": pitch_mm,
        "object_points_per_face": [len(c) for c in clouds],
        "merge_s": seconds,
        "merge_cpu_s": cpu,
        "load_average": _loadavg(),
        "timings_s": res.report["timings_s"],
        "cpu_s": res.report["cpu_s"],
        "prepare_faces_s": prep,
        "surface": res.report["surface"],
        "truth": truth,
    }
    if not quiet:
        d = truth["distances"]
        print(
            f"merge of {len(folders)} faces of {out['megapixels_per_face']:.2f} Mpx "
            f"(pitch {pitch_mm} mm, {sum(out['object_points_per_face'])} object points): "
            f"{seconds:.1f} s wall, {cpu:.1f} s CPU (all threads; load average "
            f"{out['load_average']})  ["
            + ", ".join(f"{k} {v:.1f}" for k, v in res.report["timings_s"].items())
            + "]  [CPU s: "
            + ", ".join(f"{k} {v:.1f}" for k, v in res.report["cpu_s"].items())
            + "]"
        )
        print(
            f"  watertight {res.report['surface']['watertight']}; vs truth RMS "
            f"{d['model_to_truth_rms_um']:.2f} um, p99 {d['model_to_truth_p99_um']:.2f} um; "
            "pose errors "
            + ", ".join(f"{e['rms_um']:.2f}" for e in truth["pose_errors"])
            + " um; edge wedge depth error max "
            f"{truth['edge_wedges']['max_abs_error_um']:.1f} um"
        )
    if json_path is not None:
        from acquisition.scan.imageio import write_json_atomic

        write_json_atomic(Path(json_path), json.loads(json.dumps(out, default=float)))
    if tmp is not None:
        tmp.cleanup()
    return out
