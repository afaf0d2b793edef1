"""Benchmark of the structured-light kernels: Carré phase and temporal unwrapping (not a test).

    python -m scripts.bench.structured_light [--arch cpu] [--height 2048 --width 2448]
                                             [--levels 5] [--repeats 5] [--numpy-repeats 3]
                                             [--json out.json]

Per (azimuth, frequency) at the camera's full frame: Carré on the four frames of one period, and
the hierarchical unwrapping of one azimuth's ``--levels`` phase differences (reported per stack
and per level).  After a warm-up call of each case (compile or cache load included, reported
apart), the timed runs are interleaved round by round with ``runtime.sync()`` inside the timed
region:

* ``carre_phase``: the public wrapper with the step given (checks, allocation, kernel);
* ``carre_phase est. step``: the same with the step estimated (a reduction pass first);
* ``carre kernel``: the kernel on prepared inputs into preallocated outputs;
* ``carre kernel 1 px/thread``: the GPU driver (on a CPU, for comparison);
* ``carre numpy``: :func:`carre_phase_reference`, the same math in float32 numpy, step given;
* ``unwrap_phase``, ``unwrap kernel``, ``unwrap kernel 1 px/thread``, ``unwrap numpy``: likewise.

Target (from the issue): the Taichi versions >= 3x the numpy versions of the same math.
"""

import numpy as np

from kernels import runtime
from kernels import structured_light as sl
from scripts.bench.benchmarking import (
    args_dict,
    bench_parser,
    machine_info,
    parse_bench_args,
    print_header,
    time_interleaved,
    timing_stats,
    write_json,
)

TARGET_SPEEDUP = 3.0
NOMINAL_STEP = np.pi / 2
POLAR_DEG = 35.8


def synthetic_frames(height: int, width: int, period_px: float = 22.0, seed: int = 0):
    """Four plausible (4, H, W) float32 fringe frames: a tilted fringe field over a smooth relief,
    reflectance 0.2-0.9, contrast 0.3-0.9, noise 0.005, ~1% of the pixels saturated."""
    rng = np.random.default_rng(seed)
    rows = np.arange(height, dtype=np.float32)[:, None]
    cols = np.arange(width, dtype=np.float32)[None, :]
    relief = 3.0 * np.sin(cols / 300.0) * np.cos(rows / 250.0)
    phi = (2 * np.pi / period_px) * (0.9 * cols + 0.3 * rows) + relief
    a = rng.uniform(0.2, 0.9, (height, width)).astype(np.float32) * 0.5
    b = a * rng.uniform(0.3, 0.9, (height, width)).astype(np.float32)
    frames = np.empty((4, height, width), np.float32)
    for k in range(4):
        frames[k] = a + b * np.cos(phi + k * NOMINAL_STEP)
        frames[k] += rng.normal(0, 0.005, (height, width)).astype(np.float32)
    hot = rng.uniform(size=(height, width)) < 0.01
    frames[:, hot] = np.maximum(frames[:, hot], 1.0)
    return frames


def synthetic_wrapped(levels: int, height: int, width: int, seed: int = 1):
    """(L, H, W) wrapped phase differences, coarsest first, of a relief up to 8 mm, noise 0.05 rad,
    with periods 0.6 * 2^k mm; returns (wrapped, periods)."""
    rng = np.random.default_rng(seed)
    periods = 0.6 * 2.0 ** np.arange(levels - 1, -1, -1)
    rows = np.arange(height)[:, None]
    cols = np.arange(width)[None, :]
    h = (periods[0] / (2.4 * np.tan(np.radians(POLAR_DEG)))) * (
        0.5 + 0.5 * np.sin(cols / 400.0) * np.cos(rows / 350.0)
    )
    wrapped = np.empty((levels, height, width), np.float32)
    for i, p in enumerate(periods):
        dphi = -2 * np.pi * h * np.tan(np.radians(POLAR_DEG)) / p
        dphi = dphi + rng.normal(0, 0.05, (height, width))
        wrapped[i] = np.angle(np.exp(1j * dphi))
    return wrapped, periods


def synthetic_azimuth_heights(n_azimuths: int, height: int, width: int, seed: int = 2):
    """(A, H, W) per-azimuth heights (mm) and (A, H, W) modulation for :func:`select_height`.

    A smooth relief up to 3 mm seen by every azimuth with 10 um noise; 5 % of the observations
    are outliers (a wrong fringe order: +-0.6 mm), 3 % NaN (flagged), and the modulation is
    0.05-0.5 with 5 % of it weak (below a tenth of the best).
    """
    rng = np.random.default_rng(seed)
    rows = np.arange(height, dtype=np.float32)[:, None]
    cols = np.arange(width, dtype=np.float32)[None, :]
    truth = 1.5 + 1.5 * np.sin(cols / 350.0) * np.cos(rows / 300.0)
    shape = (n_azimuths, height, width)
    heights = (truth[None] + rng.normal(0, 0.010, shape)).astype(np.float32)
    wrong = rng.uniform(size=shape) < 0.05
    heights[wrong] += rng.choice(np.float32([-0.6, 0.6]), size=int(wrong.sum()))
    heights[rng.uniform(size=shape) < 0.03] = np.nan
    modulation = rng.uniform(0.05, 0.5, shape).astype(np.float32)
    weak = rng.uniform(size=shape) < 0.05
    modulation[weak] *= np.float32(0.05)
    return heights, modulation


def main(argv=None):
    ap = bench_parser(__doc__, frame=True)
    ap.add_argument("--levels", type=int, default=5, help="periods (unwrapping levels)")
    ap.add_argument("--repeats", type=int, default=5, help="timed runs of each Taichi case")
    ap.add_argument("--numpy-repeats", type=int, default=3, help="timed runs of the numpy cases")
    args = parse_bench_args(ap, argv)
    if args.levels < 2:
        ap.error("--levels must be >= 2")

    info = runtime.init(args.arch)
    h, w, levels = args.height, args.width, args.levels
    pixels = h * w
    print(
        f"building ({4}, {h}, {w}) frames and ({levels}, {h}, {w}) phase differences ...",
        flush=True,
    )
    frames = synthetic_frames(h, w, seed=args.seed)
    wrapped, periods = synthetic_wrapped(levels, h, w, seed=args.seed + 1)

    ck = sl.CarreKernel(frames, step_rad=NOMINAL_STEP, saturation=1.0)
    ck_pp = sl.CarreKernel(frames, step_rad=NOMINAL_STEP, saturation=1.0, per_pixel=True)
    c_out = ck.out
    uk = sl.UnwrapKernel(wrapped, periods)
    uk_pp = sl.UnwrapKernel(wrapped, periods, per_pixel=True)
    u_out = uk.out

    # (name, fn, repeats, group)
    cases = [
        (
            "carre_phase",
            lambda: sl.carre_phase(frames, step_rad=NOMINAL_STEP, saturation=1.0),
            args.repeats,
            "carre",
        ),
        (
            "carre_phase est. step",
            lambda: sl.carre_phase(frames, saturation=1.0),
            args.repeats,
            "carre",
        ),
        ("carre kernel", ck.launch, args.repeats, "carre"),
        ("carre kernel 1 px/thread", ck_pp.launch, args.repeats, "carre"),
        (
            "carre numpy",
            lambda: sl.carre_phase_reference(frames, step_rad=NOMINAL_STEP, saturation=1.0),
            args.numpy_repeats,
            "carre",
        ),
        (
            "carre numpy est. step",
            lambda: sl.carre_phase_reference(frames, saturation=1.0),
            args.numpy_repeats,
            "carre",
        ),
        ("unwrap_phase", lambda: sl.unwrap_phase(wrapped, periods), args.repeats, "unwrap"),
        ("unwrap kernel", uk.launch, args.repeats, "unwrap"),
        ("unwrap kernel 1 px/thread", uk_pp.launch, args.repeats, "unwrap"),
        (
            "unwrap numpy",
            lambda: sl.unwrap_phase_reference(wrapped, periods),
            args.numpy_repeats,
            "unwrap",
        ),
    ]
    print(f"timing, {args.repeats} interleaved rounds ...", flush=True)
    first, times = time_interleaved([(name, fn, repeats) for name, fn, repeats, _ in cases])

    baseline = {"carre": "carre numpy", "unwrap": "unwrap numpy"}
    baseline_est = {"carre_phase est. step": "carre numpy est. step"}
    rows = {}
    for name, _, _, group in cases:
        t = times[name]
        med = float(np.median(t))
        rows[name] = {
            "group": group,
            "first_call_s": first[name],
            **timing_stats(t),
            "mpx_per_s": pixels / med / 1e6,
        }
        if group == "unwrap":
            rows[name]["mpx_levels_per_s"] = pixels * levels / med / 1e6
    for name, row in rows.items():
        base = baseline_est.get(name, baseline[row["group"]])
        row["speedup_vs_numpy"] = rows[base]["median_s"] / row["median_s"]

    # Check the outputs once against the references on a crop (catches a broken build).
    crop = (slice(0, 64), slice(0, 256))
    ref_c = sl.carre_phase_reference(
        frames[:, crop[0], crop[1]], step_rad=NOMINAL_STEP, saturation=1.0
    )
    ok = np.isfinite(ref_c.phase)
    agree_c = bool(
        np.array_equal(ref_c.saturated, c_out.saturated[crop])
        and np.abs(np.angle(np.exp(1j * (c_out.phase[crop][ok] - ref_c.phase[ok])))).max() < 1e-5
    )
    ref_u = sl.unwrap_phase_reference(wrapped[:, crop[0], crop[1]], periods)
    agree_u = bool(
        np.array_equal(ref_u.order_error, u_out.order_error[crop])
        and np.allclose(ref_u.unwrapped, u_out.unwrapped[crop], atol=1e-4, equal_nan=True)
    )

    print()
    print(
        f"arch={info.arch} backend={info.backend} frame {h} x {w} = {pixels / 1e6:.2f} Mpx; "
        f"Carré on 4 frames of one (azimuth, period); unwrapping {levels} levels "
        f"(periods {', '.join(f'{p:g}' for p in periods)} mm) of one azimuth"
    )
    header = (
        f"{'case':<27}{'first s':>9}{'median ms':>11}{'min ms':>9}{'max ms':>9}"
        f"{'Mpx/s':>9}{'Mpx*lvl/s':>11}{'x numpy':>9}"
    )
    print_header(header)
    for name, r in rows.items():
        lvl = f"{r['mpx_levels_per_s']:.0f}" if "mpx_levels_per_s" in r else "-"
        print(
            f"{name:<27}{r['first_call_s']:>9.2f}{r['median_s'] * 1e3:>11.1f}"
            f"{r['min_s'] * 1e3:>9.1f}{r['max_s'] * 1e3:>9.1f}{r['mpx_per_s']:>9.1f}"
            f"{lvl:>11}{r['speedup_vs_numpy']:>9.1f}"
        )
    targets = {
        name: {"target": TARGET_SPEEDUP, "measured": rows[name]["speedup_vs_numpy"]}
        for name in ("carre_phase", "carre_phase est. step", "unwrap_phase")
    }
    print()
    for name, t in targets.items():
        verdict = "met" if t["measured"] >= t["target"] else "MISSED"
        print(f"target {name} >= {t['target']:.0f}x numpy: {t['measured']:.1f}x ({verdict})")
    print(
        f"outputs agree with the references on a 64x256 crop: Carré {agree_c}, unwrapping {agree_u}"
    )

    if args.json:
        result = {
            "benchmark": "structured_light",
            "shape": {"height": h, "width": w, "levels": levels},
            "periods_mm": periods.tolist(),
            "machine": machine_info(info),
            "results": rows,
            "targets": targets,
            "agrees_with_reference": {"carre": agree_c, "unwrap": agree_u},
            "args": args_dict(args),
        }
        write_json(args.json, result)


if __name__ == "__main__":
    main()
