"""Helpers shared by the benchmark scripts (``scripts/bench/``): machine and version info,
timing with ``runtime.sync()`` inside the timed region, interleaved warm-up/timing, summary
statistics, the Taichi copy kernels that serve as the bandwidth yardstick, process memory
(available memory, RSS high-water mark), table headers and atomic JSON output.

No ``from __future__ import annotations`` here: the module defines Taichi kernels.
"""

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import taichi as ti

from kernels import runtime

REPO_ROOT = Path(__file__).resolve().parents[1]


def git_commit():
    """The repository's ``git rev-parse HEAD``, or None if git fails or is missing."""
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=REPO_ROOT, capture_output=True, text=True, timeout=10
        )
    except (OSError, subprocess.SubprocessError):
        return None
    commit = out.stdout.strip()
    return commit if out.returncode == 0 and commit else None


def usable_cpus() -> int:
    """The CPUs this process may run on (its affinity), else the machine's count."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:
        return os.cpu_count()


def machine_info(info, extra_versions=None):
    """Platform, CPU counts, Python/numpy/Taichi versions, arch/backend (from ``info``, the
    result of ``runtime.init``) and git commit; ``extra_versions`` (a dict) is inserted after
    the Taichi version."""
    return {
        "platform": platform.platform(),
        "machine": platform.machine(),
        "processor": platform.processor(),
        "cpu_count": os.cpu_count(),
        "usable_cpus": usable_cpus(),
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
    return {
        f"median_{unit}": float(np.median(times)) * scale,
        f"min_{unit}": min(times) * scale,
        f"max_{unit}": max(times) * scale,
        "repeats": len(times),
    }


def bench_parser(doc: str, frame: bool = False) -> argparse.ArgumentParser:
    """The command line of a kernel benchmark: described by the first paragraph of ``doc``
    (its module docstring), with ``--arch`` first, then with ``frame`` ``--height`` and
    ``--width`` (default the 5 Mpx camera frame, 2048 x 2448); the benchmark adds its own
    options and :func:`parse_bench_args` ends the list."""
    ap = argparse.ArgumentParser(description=doc.split("\n\n")[0])
    ap.add_argument("--arch", default="cpu", choices=runtime.ARCHES)
    if frame:
        ap.add_argument("--height", type=int, default=2048)
        ap.add_argument("--width", type=int, default=2448)
    return ap


def folder_bench_parser(doc: str) -> argparse.ArgumentParser:
    """The command line of a benchmark on a data folder, ``[DIR] [--json FILE]``: described by
    the first paragraph of ``doc`` (its module docstring); DIR may be left out (None: the
    benchmark's default folder)."""
    ap = argparse.ArgumentParser(description=doc.split("\n\n")[0])
    ap.add_argument("folder", nargs="?", type=Path, default=None)
    ap.add_argument("--json", type=Path, default=None)
    return ap


def parse_bench_args(ap: argparse.ArgumentParser, argv=None) -> argparse.Namespace:
    """Add the options a kernel benchmark's command line ends with (``--seed``, ``--json``)
    to ``ap`` (from :func:`bench_parser`) and parse ``argv``."""
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path, help="write results and machine info here")
    return ap.parse_args(argv)


def print_header(header: str) -> None:
    """Print a table's header line and a rule of dashes as wide."""
    print(header)
    print("-" * len(header))


def args_dict(args) -> dict:
    """``vars(args)`` with paths as strings, for JSON."""
    return {key: str(val) if isinstance(val, Path) else val for key, val in vars(args).items()}


def write_json(path: Path, result, default=None, announce=True) -> None:
    """Write ``result`` as indented JSON to ``path`` (parents created) and say so.

    Atomic: the text goes to a temporary file beside ``path`` that is then renamed over it, so
    a reader never sees half a file and an interrupted run leaves the previous one intact.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    text = json.dumps(result, indent=2, default=default)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".partial", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    if announce:
        print(f"wrote {path}")


# --- the bandwidth yardstick ------------------------------------------------------------------


@ti.kernel
def taichi_copy_3d(
    src: ti.types.ndarray(dtype=ti.f32, ndim=3), dst: ti.types.ndarray(dtype=ti.f32, ndim=3)
):
    """dst = src for a (K, H, W) float32 stack: reads and writes 4 B per element."""
    # One thread per (k, row), a plain loop along the row: the fastest simple Taichi copy on
    # CPUs (a thread per element runs at a fraction of this).
    for k, i in ti.ndrange(src.shape[0], src.shape[1]):
        for j in range(src.shape[2]):
            dst[k, i, j] = src[k, i, j]


@ti.kernel
def taichi_copy_2d(
    src: ti.types.ndarray(dtype=ti.f32, ndim=2), dst: ti.types.ndarray(dtype=ti.f32, ndim=2)
):
    """dst = src for an (H, W) float32 map (numpy array or ``ti.ndarray``)."""
    for i in range(src.shape[0]):
        for j in range(src.shape[1]):
            dst[i, j] = src[i, j]


# --- process memory ----------------------------------------------------------------------------


def mem_available_bytes():
    """``MemAvailable`` of /proc/meminfo in bytes, or None where there is no such file."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return None


def _status_bytes(key):
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith(key + ":"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return None


def current_rss_bytes():
    """Resident set size now (VmRSS), or None."""
    return _status_bytes("VmRSS")


class PeakMemory:
    """The process's RSS high-water mark over a stretch of code.

    Linux: ``reset()`` writes "5" to /proc/self/clear_refs, which resets VmHWM to the current
    RSS, and ``peak()`` reads VmHWM (method ``"vmhwm"``).  Where that is not permitted, the
    peak is the lifetime ``ru_maxrss``, which only shows a stretch that set a new record
    (method ``"ru_maxrss"``; ``peak()`` then reports max(ru_maxrss, RSS at reset)).
    """

    def __init__(self):
        self.method = "vmhwm" if self._try_reset() else "ru_maxrss"
        self.rss_at_reset = None

    @staticmethod
    def _try_reset() -> bool:
        if _status_bytes("VmHWM") is None:
            return False
        try:
            with open("/proc/self/clear_refs", "w") as f:
                f.write("5")
            return True
        except OSError:
            return False

    def reset(self) -> None:
        if self.method == "vmhwm":
            self._try_reset()
        self.rss_at_reset = current_rss_bytes()

    def peak(self):
        """Peak RSS in bytes since the last ``reset()`` (see the class notes)."""
        if self.method == "vmhwm":
            return _status_bytes("VmHWM")
        maxrss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024  # KiB on Linux
        return max(maxrss, self.rss_at_reset or 0)

    def description(self) -> str:
        if self.method == "vmhwm":
            return (
                "VmHWM of /proc/self/status, reset before each measurement by writing 5 "
                "to /proc/self/clear_refs"
            )
        return (
            "ru_maxrss (lifetime high-water mark; /proc/self/clear_refs not writable), "
            "so a measurement shows only a new record"
        )
