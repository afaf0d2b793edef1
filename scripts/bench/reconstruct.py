"""End-to-end benchmark: ``reliefscan reconstruct`` on a 5 Mpx simulated scan.

The figure is what a user waits for: a fresh ``reliefscan reconstruct`` process
(interpreter start, Taichi init and kernel-cache load, reading and correcting every
frame, every stage, writing every output), its wall time and its peak resident
memory (the child's own ``ru_maxrss`` from ``wait4``, cross-checked by polling
``/proc/<pid>/status`` VmHWM).  Targets: ≤ 60 s and ≤ 3 GB on the 2-core CPU.

The benchmark scan — a clay tablet of 56 × 44 mm filling the paper's field
(2448 × 2048 camera pixels at χ = 26.8 µm: 65.6 × 54.9 mm), 12 azimuths,
5 fringe periods × 4 steps, red/green/blue frames, 832 frames, 8.4 GB of
16-bit uncompressed TIFF (mapped, not decoded, when read; version 1 of the cache held PNG) —
takes many minutes to render, so it is cached
(default ``~/.cache/reliefscan/bench-scan-v2``) and reused when its manifest
validates and its settings hash matches.  Each run's JSON holds the run's ``timeline``
(result.json: every stage's start and end, the gaps, the frames' reading and the stages'
waits for them) and its CPU seconds.

``python -m scripts.bench.reconstruct [--work-dir D] [--scan-dir S] [--quick]
[--json F] [--repeats N] [--calibration-file] [--megapixels {5,20}]``

``--megapixels 20`` benchmarks the same field at 4096 × 4896 pixels (χ = 13.4 µm, ~33 GB of
frames, cached as ``bench-scan-v2-20mpx``): issue 20's scaling bar, ≤ 4.5 × the 5 Mpx run's
wall time and ≤ 10 GB peak RSS.

``--calibration-file`` adds a second variant: the rig calibration a lab saves once —
phase-to-height constants plus the rig maps (reference-plane phases and flat-fields,
:func:`acquisition.reconstruction.rig_maps.save_rig_maps`) — passed with ``--calibration``, so the
scan's calibration-object, reference-plane and background frames are not read.  Both
figures are reported; the first (the scan's own calibration frames) is the full
end-to-end figure.
"""

import argparse
import hashlib
import json
import os
import platform
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

BENCH_SCAN_VERSION = 2
"""2: frames as uncompressed TIFF (issue 20; 1 was 16-bit PNG, stored)."""
BENCH_FRAME_FORMAT = "tiff"
TARGET_WALL_S = 60.0
TARGET_PEAK_BYTES = 3 * 10**9  # "3 GB", decimal: the stricter reading
SCAN_SIZES = {5: ((2048, 2448), 0.0268), 20: ((4096, 4896), 0.0134)}
"""Benchmark scans by megapixels: (camera rows, cols) and pixel pitch in mm.  Both image the
same 65.6 × 54.9 mm field, so the 20 Mpx scan is the 5 Mpx one at twice the resolution."""
TARGETS_20MPX = {"peak_rss_bytes": 10 * 10**9, "wall_ratio_to_5mpx": 4.5}
"""Issue 20's bars for the 20 Mpx scan: peak RSS and wall time as a multiple of the 5 Mpx run's
(the ratio is for the reader to take from two runs; a run of one size cannot know it)."""
SETTINGS_FILE = "bench_settings.json"


def _check_megapixels(megapixels) -> int:
    if megapixels not in SCAN_SIZES:
        raise ValueError(
            f"benchmark scan of {megapixels!r} Mpx: expected one of {sorted(SCAN_SIZES)}"
        )
    return int(megapixels)


def default_scan_dir(quick: bool = False, megapixels: int = 5) -> Path:
    """Where the benchmark scan is cached (``$RELIEFSCAN_BENCH_SCAN_DIR`` overrides the parent
    folder); the 20 Mpx scan beside the 5 Mpx one, with ``-20mpx`` in its name."""
    env = os.environ.get("RELIEFSCAN_BENCH_SCAN_DIR")
    base = Path(env) if env else Path.home() / ".cache" / "reliefscan"
    size = "" if quick or _check_megapixels(megapixels) == 5 else f"-{megapixels}mpx"
    return base / (f"bench-scan-v{BENCH_SCAN_VERSION}" + ("-quick" if quick else "") + size)


def bench_scan_config(quick: bool = False, megapixels: int = 5):
    """The benchmark scan's SimulationConfig (``quick``: a tiny tablet for tests;
    ``megapixels``: 5 or 20, :data:`SCAN_SIZES`)."""
    from acquisition.simulator import quick_config

    if quick:
        # 0.4 mm pitch: a 70 x 50 px tablet, every role present, seconds end to end
        return quick_config("tablet", 0.4, n_azimuths=4, n_dark=2)
    shape, pitch = SCAN_SIZES[_check_megapixels(megapixels)]
    return quick_config(
        "tablet",
        pitch,
        image_shape=shape,
        tablet_size_mm=(56.0, 44.0),
        n_azimuths=12,
        n_periods=5,
        color=True,
        fringes=True,
        n_dark=16,
    )


def settings_hash(cfg) -> str:
    text = json.dumps(
        {
            "bench_scan_version": BENCH_SCAN_VERSION,
            "simulation": cfg.to_dict(),
            "frame_format": BENCH_FRAME_FORMAT,
        },
        sort_keys=True,
        default=list,
    )
    return hashlib.sha256(text.encode()).hexdigest()


def _scan_complete(scan_dir: Path, digest: str) -> bool:
    """The cached scan validates (manifest and every frame header) and has these settings."""
    from acquisition.errors import ReliefscanError
    from acquisition.scan import load_scan

    try:
        stored = json.loads((scan_dir / SETTINGS_FILE).read_text())
    except (OSError, ValueError):
        return False
    if stored.get("settings_hash") != digest:
        return False
    try:
        load_scan(scan_dir)
    except ReliefscanError:
        return False
    return (scan_dir / "truth" / "result.json").is_file()


def ensure_scan(
    scan_dir: Path, quick: bool = False, log=print, megapixels: int = 5
) -> tuple[Path, dict]:
    """The benchmark scan at ``scan_dir``: reused when complete, else (re)rendered.

    Returns (scan folder, {"reused": bool, "simulate_s": float | None, "settings_hash": str}).
    """
    from acquisition.scan.imageio import write_json_atomic
    from acquisition.simulator import simulate

    cfg = bench_scan_config(quick, megapixels)
    digest = settings_hash(cfg)
    scan_dir = Path(scan_dir)
    if _scan_complete(scan_dir, digest):
        return scan_dir, {"reused": True, "simulate_s": None, "settings_hash": digest}
    log(f"rendering the benchmark scan into {scan_dir} (cached for later runs) ...")
    scan_dir.parent.mkdir(parents=True, exist_ok=True)
    t = time.perf_counter()
    last = [0.0]

    def progress(done, total, role):
        now = time.perf_counter()
        if now - last[0] > 30 or done == total:
            last[0] = now
            log(f"  {done}/{total} frames ({now - t:.0f} s)")

    simulate(
        scan_dir,
        cfg,
        overwrite=True,
        progress=None if quick else progress,
        frame_format=BENCH_FRAME_FORMAT,
    )
    seconds = time.perf_counter() - t
    write_json_atomic(
        scan_dir / SETTINGS_FILE,
        {
            "settings_hash": digest,
            "bench_scan_version": BENCH_SCAN_VERSION,
            "simulation": cfg.to_dict(),
            "simulate_s": seconds,
        },
    )
    return scan_dir, {"reused": False, "simulate_s": seconds, "settings_hash": digest}


def scan_frames(scan_dir: Path) -> dict:
    """Frame count and bytes per role, from the manifest."""
    manifest = json.loads((scan_dir / "scan.json").read_text())
    roles: dict = {}
    for f in manifest["frames"]:
        r = roles.setdefault(f["role"], {"frames": 0, "bytes": 0})
        r["frames"] += 1
        r["bytes"] += (scan_dir / f["file"]).stat().st_size
    g = manifest["geometry"]
    return {
        "image_size": [g["image_height"], g["image_width"]],
        "megapixels": g["image_height"] * g["image_width"] / 1e6,
        "azimuths": len(g["azimuths_deg"]),
        "frames": sum(r["frames"] for r in roles.values()),
        "bytes": sum(r["bytes"] for r in roles.values()),
        "by_role": roles,
    }


def reliefscan_command() -> list[str]:
    """The installed ``reliefscan`` beside this interpreter, else ``python -m scripts.cli``."""
    exe = Path(sys.executable).with_name("reliefscan")
    if exe.is_file():
        return [str(exe)]
    return [sys.executable, "-c", "import sys; from scripts.cli import main; sys.exit(main())"]


def _vm_hwm_bytes(pid: int) -> int | None:
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        return None
    return None


def run_child(args: list[str], log_path: Path, cwd: Path | None = None) -> dict:
    """Run one command (in ``cwd``, default the repository root); wall seconds, peak RSS
    (bytes) and exit status of that child."""
    peak = [0]
    with open(log_path, "wb") as log:
        t = time.perf_counter()
        proc = subprocess.Popen(
            args,
            stdout=log,
            stderr=subprocess.STDOUT,
            cwd=cwd or Path(__file__).resolve().parents[1],
        )
        done = threading.Event()

        def poll():  # VmHWM while it runs: a cross-check of ru_maxrss
            while not done.wait(0.05):
                v = _vm_hwm_bytes(proc.pid)
                if v:
                    peak[0] = max(peak[0], v)

        poller = threading.Thread(target=poll, daemon=True)
        poller.start()
        _, status, usage = os.wait4(proc.pid, 0)
        wall = time.perf_counter() - t
        done.set()
        poller.join()
        proc.returncode = os.waitstatus_to_exitcode(status)
    return {
        "wall_s": wall,
        "peak_rss_bytes": int(usage.ru_maxrss) * 1024,
        "peak_rss_polled_bytes": peak[0] or None,
        "user_s": usage.ru_utime,
        "system_s": usage.ru_stime,
        "returncode": proc.returncode,
    }


def _tail(path: Path, n: int = 2000) -> str:
    try:
        return path.read_text(errors="replace")[-n:]
    except OSError:
        return ""


_TARGETS_5MPX = {"wall_s": TARGET_WALL_S, "peak_rss_bytes": TARGET_PEAK_BYTES}


def meets_targets(targets: dict | None, wall_s: float, peak_bytes: int) -> dict:
    """``meets_wall_target`` (None where ``targets`` has no absolute wall time: the 20 Mpx
    scan's bar is a ratio) and ``meets_memory_target``."""
    t = _TARGETS_5MPX if targets is None else targets
    return {
        "meets_wall_target": wall_s <= t["wall_s"] if "wall_s" in t else None,
        "meets_memory_target": peak_bytes <= t["peak_rss_bytes"],
    }


def reconstruct_once(
    scan_dir: Path,
    out: Path,
    log_path: Path,
    calibration: Path | None = None,
    targets: dict | None = None,
) -> dict:
    """One timed ``reliefscan reconstruct`` into ``out`` (removed first, only if it is a
    reconstruction reliefscan wrote); ``targets`` as in :func:`run_end_to_end`'s result
    (default the 5 Mpx scan's)."""
    if out.exists():
        from acquisition.safety import remove_output_folder

        remove_output_folder(out, ("reconstruction",))
    cmd = reliefscan_command() + ["reconstruct", str(scan_dir), str(out), "-q"]
    if calibration is not None:
        cmd += ["--calibration", str(calibration)]
    load_before = os.getloadavg()
    run = run_child(cmd, log_path)
    run["load_avg_before"] = list(load_before)
    run["load_avg_after"] = list(os.getloadavg())
    run["command"] = " ".join(cmd)
    if run["returncode"] != 0:
        raise RuntimeError(
            f"reconstruct failed (exit {run['returncode']}); log {log_path}:\n" + _tail(log_path)
        )
    result = json.loads((out / "result.json").read_text())
    run["timings_s"] = result.get("timings_s", {})
    # where each second went: stages' [name, start, end], gaps, frame reading and waits
    run["timeline"] = result.get("timeline")
    run["cpu_s"] = run["user_s"] + run["system_s"]
    # what result.json cannot see: interpreter start, imports, Taichi init, argument parsing
    inside = run["timings_s"].get("total", 0.0) + run["timings_s"].get("write_outputs", 0.0)
    run["outside_pipeline_s"] = run["wall_s"] - inside
    run["outputs"] = {p.name: p.stat().st_size for p in sorted(out.iterdir()) if p.is_file()}
    run["output_bytes"] = sum(run["outputs"].values())
    run.update(meets_targets(targets, run["wall_s"], run["peak_rss_bytes"]))
    return run


def _summary(runs: list[dict], targets: dict | None = None) -> dict:
    walls = [r["wall_s"] for r in runs]
    peaks = [r["peak_rss_bytes"] for r in runs]
    stages = sorted({k for r in runs for k in r["timings_s"]})
    median_wall = statistics.median(walls)
    return {
        "repeats": len(runs),
        "wall_s_median": median_wall,
        "wall_s_min": min(walls),
        "wall_s_max": max(walls),
        "peak_rss_bytes_max": max(peaks),
        "peak_rss_gb_max": max(peaks) / 1e9,
        "stage_s_median": {
            k: statistics.median(r["timings_s"][k] for r in runs if k in r["timings_s"])
            for k in stages
        },
        **meets_targets(targets, median_wall, max(peaks)),
    }


def _machine() -> dict:
    from scripts.bench.benchmarking import git_commit, usable_cpus

    return {
        "platform": platform.platform(),
        "machine": platform.machine(),
        "cpu_count": os.cpu_count(),
        "usable_cpus": usable_cpus(),
        "python": platform.python_version(),
        "git_commit": git_commit(),
    }


# the rig calibration a lab saves once: phase-to-height constants (as `reliefscan calibrate`)
# plus the rig maps (reference-plane phases and steps, flat-fields) of
# acquisition.reconstruction.rig_maps.save_rig_maps
_RIG_CALIBRATION = """
import sys
from acquisition.reconstruction.corrections import Corrector
from acquisition.scan import load_scan
from acquisition.reconstruction.rig_maps import calibrate, save_rig_maps
scan = load_scan(sys.argv[1])
with Corrector(scan) as c:
    save_rig_maps(scan, c, calibrate(scan, c), sys.argv[2])
"""


def run_end_to_end(
    work_dir: Path,
    quick: bool = False,
    *,
    repeats: int = 1,
    scan_dir: Path | None = None,
    calibration_file: bool = False,
    warmup: bool = True,
    log=print,
    megapixels: int = 5,
) -> dict:
    """Benchmark ``reliefscan reconstruct`` end to end; a JSON-able dict.

    Parameters
    ----------
    work_dir : Path
        Outputs and child logs go here (the cached scan does not, unless ``scan_dir``
        points here).
    quick : bool
        A tiny scan (seconds), for tests; the figures then say nothing about the target.
    repeats : int
        Timed runs (each a fresh process); the summary reports medians.
    scan_dir : Path, optional
        Where the benchmark scan is cached (default :func:`default_scan_dir`).
    calibration_file : bool
        Also time the variant with a saved rig calibration (``--calibration``: constants
        and rig maps), after writing it once from the same scan (not timed).
    warmup : bool
        One untimed run first (fills Taichi's offline kernel cache).
    megapixels : {5, 20}
        The benchmark scan's size (:data:`SCAN_SIZES`; the 20 Mpx scan is cached apart and
        takes about an hour to render here, ~33 GB).

    Returns
    -------
    dict
        ``scan`` (size, frames, bytes per role, cache), ``runs`` and ``summary`` (wall,
        peak RSS, per-stage seconds from result.json, targets met), ``targets``,
        ``machine``; with ``calibration_file`` also ``calibration_file_runs`` and
        ``calibration_file_summary``.
    """
    work_dir = Path(work_dir)
    work_dir.mkdir(parents=True, exist_ok=True)
    if scan_dir is None:
        scan_dir = work_dir / "quick-scan" if quick else default_scan_dir(megapixels=megapixels)
    scan_dir, cache = ensure_scan(Path(scan_dir), quick, log, megapixels)
    result = {
        "kind": "bench_end_to_end",
        "quick": quick,
        "targets": dict(TARGETS_20MPX if megapixels == 20 and not quick else _TARGETS_5MPX),
        "machine": _machine(),
        "scan": {"path": str(scan_dir), **cache, **scan_frames(scan_dir)},
    }
    # warm-up: one untimed run fills Taichi's offline kernel cache, so the timed runs measure
    # what a user sees from the second scan on (cache load, not first compile)
    result["warmup_wall_s"] = None
    if warmup:
        # on the tiny scan: Taichi's kernels do not depend on the image size, so it fills
        # the same cache as a 5 Mpx run would, in seconds
        log("warm-up run on the tiny scan (fills the kernel cache; not timed) ...")
        small = scan_dir if quick else ensure_scan(work_dir / "quick-scan", True, log)[0]
        warm = reconstruct_once(small, work_dir / "warmup-out", work_dir / "warmup.log")
        result["warmup_wall_s"] = warm["wall_s"]
        from acquisition.safety import remove_output_folder

        remove_output_folder(work_dir / "warmup-out", ("reconstruction",))
    runs = []
    for i in range(max(1, repeats)):
        log(f"timed run {i + 1}/{max(1, repeats)} ...")
        runs.append(
            reconstruct_once(
                scan_dir, work_dir / "out", work_dir / f"run{i}.log", targets=result["targets"]
            )
        )
        log(
            f"  {runs[-1]['wall_s']:.1f} s, peak {runs[-1]['peak_rss_bytes'] / 1e9:.2f} GB, "
            f"load {runs[-1]['load_avg_before'][0]:.2f}"
        )
    result["runs"] = runs
    result["summary"] = _summary(runs, result["targets"])
    if calibration_file:
        cal = work_dir / "rig-calibration.json"
        c = run_child(
            [sys.executable, "-c", _RIG_CALIBRATION, str(scan_dir), str(cal)],
            work_dir / "calibrate.log",
        )
        if c["returncode"] != 0:
            raise RuntimeError(
                "saving the rig calibration failed:\n" + _tail(work_dir / "calibrate.log")
            )
        result["calibrate_s"] = c["wall_s"]
        maps = cal.parent / f"{cal.stem}.maps"
        result["calibration_maps_bytes"] = sum(p.stat().st_size for p in maps.iterdir())
        cruns = []
        for i in range(max(1, repeats)):
            log(f"timed run with the saved calibration {i + 1}/{max(1, repeats)} ...")
            cruns.append(
                reconstruct_once(
                    scan_dir,
                    work_dir / "out-cal",
                    work_dir / f"cal{i}.log",
                    calibration=cal,
                    targets=result["targets"],
                )
            )
            log(f"  {cruns[-1]['wall_s']:.1f} s, peak {cruns[-1]['peak_rss_bytes'] / 1e9:.2f} GB")
        result["calibration_file_runs"] = cruns
        result["calibration_file_summary"] = _summary(cruns, result["targets"])
    return result


def _verdict(met) -> str:
    if met is None:
        return "a ratio to the 5 Mpx run (compare the two)"
    return "met" if met else "NOT met"


def _report(res: dict) -> None:
    s, sc = res["summary"], res["scan"]
    print(
        f"\nscan {sc['image_size'][1]}x{sc['image_size'][0]} ({sc['megapixels']:.2f} Mpx), "
        f"{sc['frames']} frames, {sc['bytes'] / 1e9:.2f} GB"
    )
    for name, key in (
        ("scan's own calibration frames", "summary"),
        ("saved rig calibration", "calibration_file_summary"),
    ):
        if key not in res:
            continue
        s = res[key]
        print(
            f"{name}: wall {s['wall_s_median']:.1f} s (median of {s['repeats']}; "
            f"{s['wall_s_min']:.1f}-{s['wall_s_max']:.1f}), peak RSS {s['peak_rss_gb_max']:.2f} GB; "
            f"targets: wall {_verdict(s['meets_wall_target'])}, memory "
            f"{_verdict(s['meets_memory_target'])}"
        )
        for k, v in s["stage_s_median"].items():
            print(f"  {k:<18} {v:8.2f} s")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m scripts.bench.reconstruct",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--work-dir",
        type=Path,
        default=None,
        help="outputs and logs (default: a folder under the system temp dir)",
    )
    p.add_argument(
        "--scan-dir",
        type=Path,
        default=None,
        help="benchmark scan cache (default ~/.cache/reliefscan/bench-scan-v2)",
    )
    p.add_argument("--quick", action="store_true", help="tiny scan (seconds); for smoke tests")
    p.add_argument(
        "--megapixels",
        type=int,
        choices=sorted(SCAN_SIZES),
        default=5,
        help="the benchmark scan's size (default 5; 20: the same field at twice the resolution)",
    )
    p.add_argument("--json", type=Path, default=None, help="write the result here")
    p.add_argument("--repeats", type=int, default=1, help="timed runs, each a fresh process")
    p.add_argument(
        "--calibration-file",
        action="store_true",
        help="also time reconstruct --calibration with a saved rig calibration",
    )
    args = p.parse_args(argv)
    work = args.work_dir
    if work is None:
        import tempfile

        work = Path(tempfile.gettempdir()) / "reliefscan-bench-e2e"
    res = run_end_to_end(
        work,
        args.quick,
        repeats=args.repeats,
        scan_dir=args.scan_dir,
        calibration_file=args.calibration_file,
        megapixels=args.megapixels,
    )
    _report(res)
    if args.json is not None:
        from scripts.bench.benchmarking import write_json

        write_json(args.json, res)
    return 0


if __name__ == "__main__":
    sys.exit(main())
