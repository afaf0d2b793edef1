"""Running the suite: one case at a time, timed interleaved with its numpy version and the
copy yardstick, within the available memory."""

import numpy as np

from scripts.bench.cases_fusion import LSQ_NUMPY_PIXELS
from scripts.bench.common import (
    COPY_PLANES,
    MEMORY_SAFETY,
    NUMPY_MAX_PIXELS,
    TARGET_FRACTION_OF_COPY,
    WARD_FIT_NUMPY_PIXELS,
    WARD_SEARCH_NUMPY_PIXELS,
    Scenes,
)
from scripts.bench.specs import KERNELS, KernelSpec
from scripts.cli_common import stderr_log

# ----------------------------------------------------------------------------------------------
# Running the suite
# ----------------------------------------------------------------------------------------------


def profiler_on() -> bool:
    try:
        from taichi.lang import impl

        return bool(impl.current_cfg().kernel_profiler)
    except Exception:
        return False


def _profiler_clear() -> None:
    import taichi as ti

    ti.profiler.clear_kernel_profiler_info()


def _profiler_records(repeats: int) -> dict:
    """Per Taichi task (offloaded loop) launched since the last clear: launches, total, mean,
    min, max ms, from the kernel profiler's records (``prog.get_kernel_profiler_records``, the
    data ``ti.profiler.print_kernel_profiler_info`` prints)."""
    import taichi as ti
    from taichi.lang import impl

    runtime_sync()
    prog = impl.get_runtime().prog
    prog.sync_kernel_profiler()
    prog.update_kernel_profiler()
    tasks = {}
    for rec in prog.get_kernel_profiler_records():
        t = tasks.setdefault(rec.name, [])
        t.append(float(rec.kernel_time))
    out = {}
    for name, times in sorted(tasks.items(), key=lambda kv: -sum(kv[1])):
        out[name] = {
            "launches": len(times),
            "total_ms": sum(times),
            "mean_ms": sum(times) / len(times),
            "min_ms": min(times),
            "max_ms": max(times),
        }
    kernel_ms = sum(v["total_ms"] for k, v in out.items() if not k.startswith("taichi_copy"))
    return {
        "tasks": out,
        "total_s": float(ti.profiler.get_kernel_profiler_total_time()),
        "kernel_ms_per_call": kernel_ms / max(repeats, 1),
        "note": "kernel_ms_per_call: the kernel's tasks (copy yardstick excluded) over the "
        "timed calls",
    }


def runtime_sync():
    from kernels import runtime

    runtime.sync()


def _estimate_bytes(spec: KernelSpec, pixels: int, numpy_pixels: int) -> int:
    return int(spec.memory_per_pixel * pixels + spec.numpy_memory_per_pixel * numpy_pixels)


def _numpy_pixels_estimate(name: str, pixels: int) -> int:
    if name in ("ward_search", "ward_search_per_pixel"):
        return min(pixels, 4 * WARD_SEARCH_NUMPY_PIXELS)
    if name == "ward_fit":
        return min(pixels, WARD_FIT_NUMPY_PIXELS)
    if name in ("fried", "fusion_sweep"):
        return pixels
    if name == "fusion_lsq":
        return min(pixels, LSQ_NUMPY_PIXELS)
    return min(pixels, NUMPY_MAX_PIXELS)


def run_case(
    name, sc: Scenes, repeats, numpy_repeats, copy_src, copy_dst, memory, profile, log
) -> dict:
    """Set up, time, measure and check one kernel at one size."""
    from scripts.bench.benchmarking import (
        taichi_copy_3d,
        time_interleaved,
        timed,
        timing_stats,
    )

    spec = KERNELS[name]
    h, w = sc.height, sc.width
    pixels = h * w
    memory.reset()
    case_start = memory.rss_at_reset
    case = spec.setup(sc)
    cases = [
        ("kernel", case.taichi, repeats),
        ("copy", lambda: taichi_copy_3d(copy_src, copy_dst), repeats),
    ]
    cases += [(f"numpy:{label}", fn, numpy_repeats) for label, fn, _ in case.numpy_parts]
    log(f"  {name}: warm-up and {repeats} interleaved rounds ...")
    if profile:
        # Warm-up first (its compile-time launches are not wanted in the records).
        first = {}
        for label, fn, _ in cases:
            first[label] = timed(fn)
        _profiler_clear()
        times = {label: [] for label, _, _ in cases}
        for r in range(max(c[2] for c in cases)):
            for label, fn, n in cases:
                if r < n:
                    times[label].append(timed(fn))
        prof = _profiler_records(repeats)
    else:
        first, times = time_interleaved(cases, announce=False)
        prof = None
    case_peak = memory.peak()

    # Peak RSS of one call of the kernel and of the numpy version (inputs stay resident).
    memory.reset()
    base = memory.rss_at_reset
    case.taichi()
    runtime_sync()
    peak = memory.peak()
    np_peak = None
    if case.numpy_parts:
        memory.reset()
        for _, fn, _ in case.numpy_parts:
            fn()
        np_peak = memory.peak()
    agreement = case.check()

    med = float(np.median(times["kernel"]))
    nbytes = spec.bytes_per_pixel * pixels
    copy_med = float(np.median(times["copy"]))
    copy_bytes = 2 * COPY_PLANES * 4 * pixels
    copy_gbs = copy_bytes / copy_med / 1e9
    gbs = nbytes / med / 1e9
    parts = []
    numpy_full = 0.0
    for label, _, scale in case.numpy_parts:
        st = timing_stats(times[f"numpy:{label}"])
        parts.append({"label": label, "scale": scale, **st})
        numpy_full += scale * st["median_s"]
    if case.numpy_parts:
        speedup = numpy_full / med
        scaled = any(abs(p["scale"] - 1.0) > 1e-12 for p in parts)
    else:
        numpy_full, speedup, scaled = med, 1.0, False
    fraction = gbs / copy_gbs
    row = {
        "label": spec.label,
        "module": spec.module,
        "implementation": case.extra.get("implementation", "taichi"),
        "bound": spec.bound,
        "bound_reason": spec.bound_reason,
        "timed": case.timed,
        "numpy_timed": case.numpy_timed,
        "bytes_model": spec.bytes_model,
        "bytes_per_pixel": spec.bytes_per_pixel,
        "bytes_per_call": nbytes,
        "first_call_s": first["kernel"],
        "compile_s": first["kernel"] - med,
        **timing_stats(times["kernel"]),
        "mpx_per_s": pixels / med / 1e6,
        "gb_per_s": gbs,
        "numpy": {
            "parts": parts,
            "full_frame_s": numpy_full,
            "first_call_s": {p["label"]: first[f"numpy:{p['label']}"] for p in parts},
        },
        "numpy_pixels": case.numpy_pixels,
        "numpy_scaled": scaled,
        "speedup_vs_numpy": speedup,
        "copy_median_s": copy_med,
        "copy_gb_per_s": copy_gbs,
        "fraction_of_copy_bandwidth": fraction,
        "meets_copy_target": (
            bool(fraction >= TARGET_FRACTION_OF_COPY) if spec.bound == "memory" else None
        ),
        "peak_rss_bytes": peak,
        "rss_before_call_bytes": base,
        "peak_rss_increase_bytes": (peak - base) if peak and base else None,
        "numpy_peak_rss_bytes": np_peak,
        "case_peak_rss_bytes": case_peak,
        "case_rss_increase_bytes": (case_peak - case_start) if case_peak and case_start else None,
        "agreement": agreement,
        **{k: v for k, v in case.extra.items() if k != "implementation"},
    }
    if prof is not None:
        row["profile"] = prof
    row["_copy_times"] = times["copy"]
    return row


def run_suite(sizes, kernels, repeats, numpy_repeats, seed=0, profile=False, log=None) -> dict:
    """Time ``kernels`` at ``sizes`` ([(label, rows, cols)]).  Returns the JSON's ``sizes``."""
    from scripts.bench.benchmarking import PeakMemory, mem_available_bytes, timing_stats

    log = log or stderr_log(True)
    memory = PeakMemory()
    results = {}
    for label, h, w in sizes:
        pixels = h * w
        entry = {"height": h, "width": w, "mpx": pixels / 1e6, "kernels": {}}
        results[label] = entry
        copy_need = 2 * COPY_PLANES * 4 * pixels
        avail = mem_available_bytes()
        if avail is not None and copy_need > MEMORY_SAFETY * avail:
            entry["skipped"] = (
                f"the copy yardstick alone needs {copy_need / 1e9:.1f} GB, "
                f"{avail / 1e9:.1f} GB available"
            )
            log(f"{label} Mpx ({h} x {w}): skipped: {entry['skipped']}")
            continue
        log(f"{label} Mpx ({h} x {w}):")
        copy_src = np.ones((COPY_PLANES, h, w), np.float32)
        copy_dst = np.ones_like(copy_src)
        scenes = Scenes(h, w, seed)
        copy_times = []
        for name in kernels:
            spec = KERNELS[name]
            est = _estimate_bytes(spec, pixels, _numpy_pixels_estimate(name, pixels))
            avail = mem_available_bytes()
            if avail is not None and est > MEMORY_SAFETY * avail:
                reason = (
                    f"estimated {est / 1e9:.1f} GB needed, {avail / 1e9:.1f} GB available "
                    f"(MemAvailable x {MEMORY_SAFETY})"
                )
                entry["kernels"][name] = {
                    "label": spec.label,
                    "skipped": reason,
                    "estimated_bytes": est,
                    "available_bytes": avail,
                }
                log(f"  {name}: skipped: {reason}")
                continue
            row = run_case(
                name, scenes, repeats, numpy_repeats, copy_src, copy_dst, memory, profile, log
            )
            row["estimated_bytes"] = est
            copy_times += row.pop("_copy_times")
            entry["kernels"][name] = row
            if name in ("ward_fit",) or (name == "ward_search_per_pixel"):
                scenes.drop("ward")
            if name == "fusion_sweep":
                scenes.drop("fusion")
            if name == "lsq":
                scenes.drop("frames")
            if name == "fusion_lsq":
                scenes.drop("fusion_lsq")
        del copy_src, copy_dst, scenes
        if copy_times:
            med = float(np.median(copy_times))
            entry["copy"] = {
                "what": f"taichi_copy_3d of a ({COPY_PLANES}, H, W) float32 stack, "
                "timed beside every kernel; median over all its runs",
                "bytes_per_call": 2 * COPY_PLANES * 4 * pixels,
                **timing_stats(copy_times),
                "gb_per_s": 2 * COPY_PLANES * 4 * pixels / med / 1e9,
            }
    return results
