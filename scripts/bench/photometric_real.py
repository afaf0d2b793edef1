"""Photometric stereo on real photographs (issue 18): wall time per stage, CPU use, accuracy.

    reliefscan bench --photometric-real [DIR] [--objects ballPNG,catPNG] [--json FILE]
    python -m scripts.bench.photometric_real [DIR] [--json FILE]

DIR: the DiLiGenT folder (default ``$RELIEFSCAN_DATA/DiLiGenT`` or ``../shared/data/DiLiGenT``).
Each object runs the default ``reliefscan photometric`` command in a fresh process (the user's
case: Python start, imports, Taichi's kernel compile from its offline cache, loading), once
untimed to warm the kernel cache, then timed.  Reported per object: the process's wall time
and CPU utilisation (user + system CPU seconds over wall seconds; 200 % is both cores of a
2-core machine), the pipeline's own per-stage wall and CPU seconds (result.json's
``timings_s`` and ``cpu_s``), and the mean angular error against ``Normal_gt.mat``.
"""

import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

DEFAULT_OBJECTS = ("ballPNG", "catPNG")
PUBLISHED_DEG = {
    "ballPNG": {"LS": 4.10, "PS-FCN": 2.82, "ST14": 1.74},
    "catPNG": {"LS": 8.41, "PS-FCN": 6.16, "ST14": 6.12},
}
"""Published mean angular errors (Shi et al. 2016's table; PS-FCN: Chen et al. 2018)."""
STAGES = ("load_photos", "lambertian", "ward", "robust")
TARGET_WALL_S = 8.0
"""Issue 18's done-when: each object in at most this many wall seconds (warm kernel cache,
loading included) on the 2-core machine."""
TARGET_DEG = {"ballPNG": 1.8, "catPNG": 5.0}
"""Issue 18's done-when: the mean angular error of each object at most this (degrees)."""


def verdict(rows: list[dict], load=None) -> str:
    """One line per object: the issue's done-when figures (process wall, warm cache; mean
    error) against their targets, and the load average they were measured at."""
    lines = []
    for r in rows:
        wall, deg = r["process"]["wall_s"], r["mean_deg"]
        target = TARGET_DEG.get(r["object"])
        acc = (
            ""
            if target is None
            else f", mean error {deg:.2f}° {'<=' if deg <= target else '>'} {target}°"
        )
        lines.append(
            f"done-when {r['object']}: wall {wall:.2f} s "
            f"{'<=' if wall <= TARGET_WALL_S else '>'} {TARGET_WALL_S:.0f} s{acc}"
        )
    if load is not None and load[0] > 1.0:
        lines.append(
            f"(load average {load[0]:.1f}: other work shared the cores, so the wall "
            "times are not the quiet machine's)"
        )
    return "\n".join(lines)


def default_folder() -> Path:
    root = os.environ.get("RELIEFSCAN_DATA")
    if root:
        return Path(root) / "DiLiGenT"
    return Path(__file__).resolve().parents[3] / "shared" / "data" / "DiLiGenT"


def _run_once(photos: Path, out: Path, extra: list[str]) -> dict:
    """One ``reliefscan photometric`` process: wall seconds and its CPU seconds."""
    cmd = [
        sys.executable,
        "-m",
        "scripts.cli",
        "photometric",
        str(photos),
        str(out),
        "-q",
        "--overwrite",
        *extra,
    ]
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t = time.perf_counter()
    proc = subprocess.run(
        cmd, cwd=Path(__file__).resolve().parents[2], capture_output=True, text=True
    )
    wall = time.perf_counter() - t
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed ({proc.returncode}): {proc.stderr[-2000:]}")
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return {"wall_s": wall, "cpu_s": cpu, "cpu_percent": 100.0 * cpu / wall}


def bench_object(folder: Path, name: str, work: Path, extra: list[str]) -> dict:
    from acquisition.evaluation.metrics import evaluate_photos

    out = work / name
    _run_once(folder / name, out, extra)  # warm the kernel cache (not timed)
    run = _run_once(folder / name, out, extra)
    result = json.loads((out / "result.json").read_text())
    ev = {k: v for k, v in evaluate_photos(out, folder / name).items() if not k.startswith("_")}
    stages = {}
    for s in STAGES:
        if s in result["timings_s"]:
            w, c = result["timings_s"][s], result.get("cpu_s", {}).get(s)
            stages[s] = {
                "wall_s": w,
                "cpu_s": c,
                "cpu_percent": None if c is None or w <= 0 else 100.0 * c / w,
            }
    pm = result["photometric"]
    return {
        "object": name,
        "process": run,
        "stages": stages,
        "pipeline_total_s": result["timings_s"].get("total"),
        "mean_deg": ev["mean_deg"],
        "evaluation": ev,
        "valid_fraction_of_mask": pm["valid_fraction_of_mask"],
        "rejected_per_pixel": (pm.get("robust") or {}).get("rejected_per_pixel"),
        "published_deg": PUBLISHED_DEG.get(name),
    }


def format_table(rows: list[dict]) -> str:
    head = (
        "| object | mean error | wall (process) | CPU | "
        + " | ".join(f"{s} wall / CPU" for s in STAGES)
        + " | published LS / PS-FCN / ST14 |"
    )
    lines = [head, "|---" * (5 + len(STAGES)) + "|"]
    for r in rows:
        cells = []
        for s in STAGES:
            st = r["stages"].get(s)
            cells.append(
                "-"
                if st is None
                else f"{st['wall_s']:.2f} s / {st['cpu_percent']:.0f} %"
                if st["cpu_percent"] is not None
                else f"{st['wall_s']:.2f} s"
            )
        pub = r["published_deg"] or {}
        lines.append(
            f"| {r['object']} | {r['mean_deg']:.2f}° | {r['process']['wall_s']:.2f} s | "
            f"{r['process']['cpu_percent']:.0f} % | "
            + " | ".join(cells)
            + " | "
            + " / ".join(f"{pub[k]:.2f}°" for k in ("LS", "PS-FCN", "ST14") if k in pub)
            + " |"
        )
    return "\n".join(lines)


def run(folder=None, json_path=None, quiet=False, objects=DEFAULT_OBJECTS, extra=()) -> dict:
    from kernels import runtime
    from scripts.bench.benchmarking import machine_info, write_json

    folder = Path(folder) if folder else default_folder()
    if not folder.is_dir():
        raise SystemExit(f"bench --photometric-real: no DiLiGenT folder at {folder}")
    info = runtime.ensure_initialized()
    with tempfile.TemporaryDirectory(prefix="reliefscan-bench-photos-") as tmp:
        rows = [bench_object(folder, o, Path(tmp), list(extra)) for o in objects]
    try:
        load = os.getloadavg()
    except OSError:
        load = None
    result = {
        "kind": "bench-photometric-real",
        "folder": str(folder),
        "rows": rows,
        "load_average": load,
        "machine": machine_info(info),
    }
    if not quiet:
        print(
            f"photometric stereo on {folder} (default command, warm kernel cache, fresh "
            f"process; CPU 200 % = 2 cores; load average {load})"
        )
        print(format_table(rows))
        print(verdict(rows, load))
    if json_path:
        write_json(json_path, result, default=float, announce=not quiet)
    return result


def main(argv=None) -> int:
    from scripts.bench.benchmarking import folder_bench_parser

    ap = folder_bench_parser(__doc__)
    ap.add_argument("--objects", default=",".join(DEFAULT_OBJECTS))
    args = ap.parse_args(argv)
    run(args.folder, args.json, objects=tuple(args.objects.split(",")))
    return 0


if __name__ == "__main__":
    sys.exit(main())
