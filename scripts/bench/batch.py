"""Benchmark of ``reliefscan batch``: a collection of scans on 2 local workers against
``reliefscan reconstruct`` run on them one after another (a command, not a test).

    reliefscan bench --batch [--batch-scans 8] [--batch-shape 1024x1280] [--batch-workers 2]
                     [--work-dir D] [--json FILE] [--quick]

1. Renders one benchmark scan (the simulator's clay tablet filling a 1280 x 1024 frame, 1.3 Mpx,
   4 azimuths, 3 fringe periods x 4 steps, no colour frames; cached in the work folder and
   reused) and copies it ``--batch-scans`` times (each copy a scan folder of its own: the work
   per item is the same, rendering 8 different tablets would only cost time).
2. Sequential: a fresh ``reliefscan reconstruct SCAN OUT -q`` process per scan, one after
   another (what a lab's shell loop does); the wall time of each and the sum.
3. Batch: one fresh ``reliefscan batch COLLECTION OUTROOT --workers W -q`` process (embedded
   LocalCluster, W worker processes); its wall time, and per item the worker's time.
4. The ratio batch / sequential, and a **simulated scale-out table**: items per hour against
   the number of workers, from the measured per-item cost (one worker = one machine like this
   one: the item's time in a worker that already runs, i.e. without the process start and
   kernel loading that a worker pays once), the measured start-up of a worker (amortized
   over the items a worker runs), and the bytes each item reads (a shared file system of
   1 GB/s and of 10 GB/s bounds the rate whatever the number of workers).

Both runs are timed on the same machine in the same state; on a machine shared with other
work the figures carry that load (the JSON records the load average before and after).
"""

from __future__ import annotations

import csv
import hashlib
import json
import os
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

SCAN_VERSION = 1
SCALE_WORKERS = (1, 2, 4, 8, 16, 32, 64, 128)
STORAGE_BYTES_PER_S = (1e9, 10e9)


def add_args(b) -> None:
    """The ``bench --batch`` options (called by :func:`scripts.bench.register`)."""
    from scripts.cli_common import POSITIVE_INT, shape_arg

    b.add_argument(
        "--batch",
        action="store_true",
        help="instead of the kernels: reliefscan batch on --batch-scans scans with "
        "--batch-workers local workers against reconstruct one after another "
        "(scripts/bench/batch.py), plus a simulated scale-out table",
    )
    b.add_argument(
        "--batch-scans",
        type=POSITIVE_INT,
        default=8,
        metavar="N",
        help="--batch: number of scans (default 8)",
    )
    b.add_argument(
        "--batch-shape",
        type=shape_arg,
        default=(1024, 1280),
        metavar="ROWSxCOLS",
        help="--batch: frame size of the scans (default 1024x1280, 1.3 Mpx)",
    )
    b.add_argument(
        "--batch-workers",
        type=POSITIVE_INT,
        default=2,
        metavar="W",
        help="--batch: worker processes of the batch run (default 2)",
    )


def scan_config(shape: tuple[int, int], quick: bool = False):
    """The benchmark scan: a tablet filling the frame (``quick``: a tiny one for a smoke run)."""
    from acquisition.simulator import quick_config

    if quick:
        return quick_config("tablet", 0.4, n_azimuths=4, n_periods=2, color=False, n_dark=2)
    rows, cols = shape
    pitch = 0.0268 * 2448 / cols  # the paper's field of view (65.6 mm wide) at this width
    w, h = cols * pitch, rows * pitch
    return quick_config(
        "tablet",
        pitch,
        image_shape=(rows, cols),
        tablet_size_mm=(0.85 * w, 0.8 * h),
        n_azimuths=4,
        n_periods=3,
        color=False,
        fringes=True,
        n_dark=4,
    )


def _digest(cfg) -> str:
    from dataclasses import asdict

    text = json.dumps({"v": SCAN_VERSION, "cfg": asdict(cfg)}, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def ensure_scans(work: Path, n: int, shape, quick: bool, log) -> list[Path]:
    """The base scan (rendered once, reused while its settings match) and ``n`` copies."""
    from acquisition.scan import load_scan
    from acquisition.simulator import simulate

    cfg = scan_config(shape, quick)
    digest = _digest(cfg)
    base = work / f"base-{digest}"
    try:
        load_scan(base)
    except Exception:  # noqa: BLE001 - absent or incomplete: render it
        log(f"rendering the benchmark scan {shape[1]}x{shape[0]} into {base} ...")
        t = time.perf_counter()
        simulate(base, cfg, overwrite=True)
        log(f"  rendered in {time.perf_counter() - t:.0f} s")
    scans = []
    for i in range(n):
        dst = work / "scans" / f"tablet{i + 1:02d}"
        if not (dst / "scan.json").is_file():
            shutil.rmtree(dst, ignore_errors=True)
            shutil.copytree(base, dst)
        scans.append(dst)
    return scans


def _reliefscan() -> list[str]:
    return [sys.executable, "-m", "scripts.cli"]


def _run(cmd: list[str], log_path: Path) -> float:
    t = time.perf_counter()
    with open(log_path, "w") as f:
        rc = subprocess.run(
            cmd, stdout=f, stderr=subprocess.STDOUT, cwd=Path(__file__).resolve().parents[1]
        ).returncode
    wall = time.perf_counter() - t
    if rc != 0:
        raise RuntimeError(f"{' '.join(cmd)} exited with {rc}; see {log_path}")
    return wall


def _loadavg():
    try:
        return list(os.getloadavg())
    except OSError:
        return None


def _bytes(folder: Path) -> int:
    return sum(p.stat().st_size for p in folder.rglob("*") if p.is_file())


def scale_out(
    item_s: float, worker_start_s: float, item_bytes: int, items_per_worker: int = 100
) -> list[dict]:
    """Items per hour against workers, from the measured costs (see the module notes)."""
    rows = []
    for w in SCALE_WORKERS:
        per_item = item_s + worker_start_s / items_per_worker
        compute = 3600.0 * w / per_item
        row = {"workers": w, "compute_items_per_hour": compute}
        for bw in STORAGE_BYTES_PER_S:
            limit = 3600.0 * bw / item_bytes
            row[f"items_per_hour_at_{bw / 1e9:g}GBps"] = min(compute, limit)
        rows.append(row)
    return rows


def run(
    work: Path, n: int = 8, shape=(1024, 1280), workers: int = 2, quick: bool = False, log=print
) -> dict:
    work.mkdir(parents=True, exist_ok=True)
    scans = ensure_scans(work, n, shape, quick, log)
    from acquisition.scan import load_scan

    g = load_scan(scans[0]).geometry
    shape = (g.height, g.width)
    logs = work / "logs"
    logs.mkdir(exist_ok=True)
    seq_root = work / "sequential"
    shutil.rmtree(seq_root, ignore_errors=True)
    seq_root.mkdir()
    load_before = _loadavg()
    log(f"sequential: reconstruct on {n} scans, one after another ...")
    seq = []
    for s in scans:
        wall = _run(
            _reliefscan() + ["reconstruct", str(s), str(seq_root / s.name), "-q"],
            logs / f"reconstruct-{s.name}.log",
        )
        result = json.loads((seq_root / s.name / "result.json").read_text())
        seq.append({"scan": s.name, "wall_s": wall, "reconstruct_s": result["timings_s"]["total"]})
        log(f"  {s.name}: {wall:.1f} s (reconstruct {result['timings_s']['total']:.1f} s)")
    t_seq = sum(r["wall_s"] for r in seq)
    coll = work / "collection.csv"
    with open(coll, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["path", "object", "face"])
        for s in scans:
            w.writerow([str(s), s.name, "obverse"])
    outroot = work / "batch"
    if outroot.exists():
        shutil.rmtree(outroot)
    log(f"batch: reliefscan batch with {workers} workers ...")
    t_batch = _run(
        _reliefscan() + ["batch", str(coll), str(outroot), "--workers", str(workers), "-q"],
        logs / "batch.log",
    )
    doc = json.loads((outroot / "collection.json").read_text())
    items = doc["items"]
    if any(r["status"] != "ok" for r in items):
        raise RuntimeError(f"batch: not every item succeeded; see {outroot / 'collection.json'}")
    load_after = _loadavg()
    item_s = [r["seconds"] for r in items]
    first = {}
    for r in items:  # each worker's first item pays its Taichi start and kernel loading
        first.setdefault(r["pid"], r)
    warm = [r["seconds"] for r in items if first.get(r["pid"]) is not r] or item_s
    seq_wall = [r["wall_s"] for r in seq]
    seq_rec = [r["reconstruct_s"] for r in seq]
    item_bytes = _bytes(scans[0])
    worker_start = max(0.0, statistics.median(seq_wall) - statistics.median(seq_rec))
    res = {
        "benchmark": "reliefscan bench --batch",
        "scans": n,
        "shape": list(shape),
        "workers": workers,
        "quick": quick,
        "scan_bytes": item_bytes,
        "cpus": len(os.sched_getaffinity(0)),
        "loadavg_before": load_before,
        "loadavg_after": load_after,
        "sequential": {
            "total_s": t_seq,
            "runs": seq,
            "median_wall_s": statistics.median(seq_wall),
            "median_reconstruct_s": statistics.median(seq_rec),
        },
        "batch": {
            "total_s": t_batch,
            "cluster": doc.get("cluster"),
            "item_s": item_s,
            "median_item_s": statistics.median(item_s),
            "median_warm_item_s": statistics.median(warm),
            "runtime_init_s": [r.get("runtime_init_s") for r in items],
            "items_per_worker": {str(p): sum(r["pid"] == p for r in items) for p in first},
        },
        "ratio_batch_over_sequential": t_batch / t_seq,
    }
    # one worker of the scale-out = one machine like this one running one item at a time: its
    # per-item cost is a sequential reconstruct without the process start (measured here as
    # the wall time minus reconstruct's own total), paid once per worker instead
    res["scale_out"] = {
        "per_item_s": statistics.median(seq_rec),
        "worker_start_s": worker_start,
        "items_per_worker": 100,
        "storage_bytes_per_s": list(STORAGE_BYTES_PER_S),
        "rows": scale_out(statistics.median(seq_rec), worker_start, item_bytes),
    }
    return res


def report(res: dict) -> str:
    s, b = res["sequential"], res["batch"]
    lines = [
        f"{res['scans']} scans of {res['shape'][1]}x{res['shape'][0]} px "
        f"({res['scan_bytes'] / 1e6:.0f} MB each) on {res['cpus']} CPUs "
        f"(load average before {res['loadavg_before']}, after {res['loadavg_after']})",
        f"sequential reconstruct: {s['total_s']:.1f} s (median {s['median_wall_s']:.1f} s "
        f"per scan, of which reconstruct itself {s['median_reconstruct_s']:.1f} s)",
        f"batch, {res['workers']} workers:  {b['total_s']:.1f} s (median item "
        f"{b['median_item_s']:.1f} s in its worker, {b['median_warm_item_s']:.1f} s once "
        f"the worker is warm; items per worker {b['items_per_worker']})",
        f"ratio batch / sequential: {res['ratio_batch_over_sequential']:.2f}",
        "",
        "simulated scale-out (one worker = one machine like this; per item "
        f"{res['scale_out']['per_item_s']:.1f} s, worker start "
        f"{res['scale_out']['worker_start_s']:.1f} s over 100 items):",
        f"{'workers':>8} {'compute items/h':>16} {'at 1 GB/s':>10} {'at 10 GB/s':>11}",
    ]
    for r in res["scale_out"]["rows"]:
        lines.append(
            f"{r['workers']:>8} {r['compute_items_per_hour']:>16.0f} "
            f"{r['items_per_hour_at_1GBps']:>10.0f} {r['items_per_hour_at_10GBps']:>11.0f}"
        )
    return "\n".join(lines)


def cmd(args) -> int:
    """``reliefscan bench --batch`` (dispatched from :func:`scripts.bench.cmd_bench`)."""
    import tempfile

    from scripts.cli_common import stderr_log

    work = (
        Path(args.work_dir)
        if args.work_dir
        else Path(tempfile.gettempdir()) / "reliefscan-bench-batch"
    )
    quiet = getattr(args, "quiet", False)
    log = stderr_log(quiet)
    res = run(
        work,
        args.batch_scans,
        tuple(args.batch_shape),
        args.batch_workers,
        quick=bool(args.quick),
        log=log,
    )
    if not quiet:
        print(report(res))
    if args.json:
        from scripts.bench.benchmarking import write_json

        write_json(args.json, res, default=float, announce=not quiet)
    return 0
