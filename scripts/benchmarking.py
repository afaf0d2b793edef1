"""Helpers shared by the benchmark scripts (``scripts/bench_*.py``): machine and version info,
timing with ``runtime.sync()`` inside the timed region, interleaved warm-up/timing, summary
statistics, table headers and JSON output."""

import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from kernels import runtime

REPO_ROOT = Path(__file__).resolve().parents[1]


def git_commit():
    """The repository's ``git rev-parse HEAD``, or None if git fails or is missing."""
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO_ROOT,
                             capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    commit = out.stdout.strip()
    return commit if out.returncode == 0 and commit else None


def machine_info(info, extra_versions=None):
    """Platform, CPU counts, Python/numpy/Taichi versions, arch/backend (from ``info``, the
    result of ``runtime.init``) and git commit; ``extra_versions`` (a dict) is inserted after
    the Taichi version."""
    try:
        usable_cpus = len(os.sched_getaffinity(0))
    except AttributeError:
        usable_cpus = os.cpu_count()
    return {
        "platform": platform.platform(),
        "machine": platform.machine(),
        "processor": platform.processor(),
        "cpu_count": os.cpu_count(),
        "usable_cpus": usable_cpus,
        "python": sys.version.split()[0],
        "numpy": np.__version__,
        "taichi": info.taichi_version,
        **(extra_versions or {}),
        "arch": info.arch,
        "backend": info.backend,
        "git_commit": git_commit(),
    }


def timed(fn) -> float:
    """Seconds for one call, ``runtime.sync()`` inside the timed region."""
    t0 = time.perf_counter()
    fn()
    runtime.sync()
    return time.perf_counter() - t0


def time_interleaved(cases, announce=True, skip_unrepeated=False, timing_message=None):
    """First-call seconds and timed seconds per case, ``cases`` being (name, fn, repeats).

    After one warm-up call of each case (compile or cache load included; "warming up ..." is
    printed unless ``announce`` is false), the timed runs are interleaved round by round, so
    that a slow spell of a shared machine hits all cases alike and the ratios between them stay
    meaningful.  ``skip_unrepeated``: cases with ``repeats <= 0`` are neither warmed up nor
    returned.  ``timing_message`` is printed between the warm-up and the timed rounds.
    Returns (first: {name: s}, times: {name: [s, ...]}).
    """
    first = {}
    for name, fn, repeats in cases:
        if skip_unrepeated and repeats <= 0:
            continue
        if announce:
            print(f"warming up {name} ...", flush=True)
        first[name] = timed(fn)
    if timing_message is not None:
        print(timing_message, flush=True)
    times = {name: [] for name in first}
    for r in range(max(c[2] for c in cases)):
        for name, fn, repeats in cases:
            if r < repeats:
                times[name].append(timed(fn))
    return first, times


def timing_stats(times, unit="s"):
    """Median, min, max (as ``median_s`` ..., or ``median_ms`` ... for ``unit="ms"``) and the
    number of runs of a list of timings in seconds."""
    scale = {"s": 1.0, "ms": 1e3}[unit]
    return {f"median_{unit}": float(np.median(times)) * scale, f"min_{unit}": min(times) * scale,
            f"max_{unit}": max(times) * scale, "repeats": len(times)}


def print_header(header: str) -> None:
    """Print a table's header line and a rule of dashes as wide."""
    print(header)
    print("-" * len(header))


def args_dict(args) -> dict:
    """``vars(args)`` with paths as strings, for JSON."""
    return {key: str(val) if isinstance(val, Path) else val for key, val in vars(args).items()}


def write_json(path: Path, result, default=None) -> None:
    """Write ``result`` as indented JSON to ``path`` (parents created) and say so."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(result, indent=2, default=default))
    print(f"wrote {path}")
