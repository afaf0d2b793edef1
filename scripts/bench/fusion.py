"""Benchmark of the fusion sweeps (paper Eq. 9-15) and of the whole fusion (not a test).

    python -m scripts.bench.fusion [--arch cpu] [--height 2048 --width 2448] [--repeats 10]
                                   [--fuse-repeats 3] [--omega 1.6] [--json out.json]

1. Sweep throughput, Mpx*sweeps/s, after a warm-up launch (compile or cache load, reported
   apart), ``runtime.sync()`` inside the timed region, the cases interleaved round by round:
   ``paper`` (one Jacobi sweep), ``paper+energy`` (the same, also computing E of its input, as
   ``fuse_height`` does by default), ``sor`` (one red and one black half-sweep), ``energy``
   (the energy kernel alone) and ``taichi copy`` (a trivial Taichi kernel copying the height
   buffer, the bandwidth yardstick).
2. Time to converge of ``fuse_height`` with ``method="paper"`` and ``method="sor"`` on a
   synthetic tablet-like scene (dome, V grooves, bumps; exact normals with 0.3 deg noise;
   structured light blurred over ~3 px, 10 um noise, holes in the grooves), each with the
   paper's stop rule (mean adjustment < chi/100 after >= 10 sweeps) and with a tight one
   (chi/10^4), and the RMS error of each final surface against the truth and against the
   converged minimizer of the energy (a long SOR run).  Sweep time (the loop of sweeps, energy
   recorded every sweep as by default) and total time (median filter, Fried start, set-up,
   sweeps, read-back) are medians over ``--fuse-repeats`` runs.
3. Sweeps each method needs, from the same h0 and without a stop rule, to come within
   3, 1, 0.3, 0.1, 0.03, 0.01 um RMS of that minimizer, and the sweep time this takes (sweeps x
   the median sweep time of part 1).

4. ``fuse_lsq`` (the default fusion, kernels/fusion/lsq.py) on the same scene with its
   uncertainty map (10 um everywhere): wall time of the whole call (median over
   ``--lsq-repeats`` runs after a warm-up that compiles or loads every kernel), its phases,
   iterations per solve, and the RMS error against the truth beside the other methods'.

Targets (from the issues): paper sweep >= 200 Mpx*sweeps/s, and the lsq fusion <= 5 s, at
2448 x 2048 on the 2-core CPU.  ``--only-lsq`` runs part 4 alone.
"""

import time

import numpy as np
import taichi as ti

from kernels import fusion, runtime
from scripts.bench.benchmarking import (
    args_dict,
    bench_parser,
    machine_info,
    parse_bench_args,
    print_header,
    taichi_copy_2d,
    time_interleaved,
    timing_stats,
    write_json,
)

TARGET_MPX_SWEEPS = 200.0
TARGET_LSQ_SECONDS = 5.0  # the fusion issue: lsq fusion of a 5 Mpx scan <= 5 s (2 cores)
PAPER_PITCH_MM = 0.0268  # 6.7 um / 4x (the paper's chi)
SYNTHETIC_SL_SIGMA_MM = 0.010  # the scene's structured-light noise (its uncertainty map)


def _box_blur(a: np.ndarray, radius: int, axis: int) -> np.ndarray:
    """Running mean of width 2 radius + 1 along ``axis`` (edges replicated)."""
    pad = [(0, 0), (0, 0)]
    pad[axis] = (radius + 1, radius)
    c = np.cumsum(np.pad(a, pad, mode="edge"), axis=axis)
    n = a.shape[axis]
    hi = np.take(c, np.arange(2 * radius + 1, 2 * radius + 1 + n), axis=axis)
    lo = np.take(c, np.arange(0, n), axis=axis)
    return (hi - lo) / (2 * radius + 1)


def gaussian_like_blur(a: np.ndarray, sigma_px: float) -> np.ndarray:
    """Three box blurs per axis (close to a Gaussian of the given sigma), numpy only."""
    radius = max(1, int(round((np.sqrt(4 * sigma_px**2 + 1) - 1) / 2)))
    out = a.astype(np.float64)
    for axis in (0, 1):
        for _ in range(3):
            out = _box_blur(out, radius, axis)
    return out


def synthetic_scene(height: int, width: int, pitch_mm: float = PAPER_PITCH_MM, seed: int = 0):
    """A tablet-like relief with analytic slopes.

    Returns (truth (H, W) mm, normals (H, W, 3), h_sl (H, W) mm with NaN holes, valid (H, W)).
    """
    rng = np.random.default_rng(seed)
    r, c = np.indices((height, width), dtype=np.float64)
    x = (c - width / 2) * pitch_mm
    y = -(r - height / 2) * pitch_mm
    ax, ay = 0.6 * width * pitch_mm, 0.6 * height * pitch_mm
    # Dome 3 mm high: h = 3 (1 - (x/ax)^2 - (y/ay)^2).
    h = 3.0 * (1 - (x / ax) ** 2 - (y / ay) ** 2)
    gx = -6.0 * x / ax**2
    gy = -6.0 * y / ay**2
    # V grooves ("wedges"): depth 0.25 mm, half-width 0.5 mm, random lines.
    groove = np.zeros_like(h)
    for _ in range(40):
        th = rng.uniform(0, np.pi)
        ux, uy = np.cos(th), np.sin(th)
        x0 = rng.uniform(-0.4, 0.4) * width * pitch_mm
        y0 = rng.uniform(-0.4, 0.4) * height * pitch_mm
        length = rng.uniform(2.0, 8.0)
        t = (x - x0) * ux + (y - y0) * uy  # along the groove
        d = -(x - x0) * uy + (y - y0) * ux  # across
        inside = (np.abs(d) < 0.5) & (np.abs(t) < length / 2)
        depth = np.where(inside, 0.25 * (1 - np.abs(d) / 0.5), 0.0)
        deeper = depth > groove
        sgn = np.sign(d)
        # d(depth)/dx = -0.5 sign(d) * dd/dx, dd/dx = -uy, dd/dy = ux
        dgx = np.where(inside, -0.5 * sgn * -uy, 0.0)
        dgy = np.where(inside, -0.5 * sgn * ux, 0.0)
        groove = np.where(deeper, depth, groove)
        gx = np.where(deeper, -6.0 * x / ax**2 - dgx, gx)
        gy = np.where(deeper, -6.0 * y / ay**2 - dgy, gy)
    h = h - groove
    # Gaussian bumps, 0.1-0.3 mm high, 1-3 mm wide.
    for _ in range(30):
        bx = rng.uniform(-0.45, 0.45) * width * pitch_mm
        by = rng.uniform(-0.45, 0.45) * height * pitch_mm
        amp, s = rng.uniform(0.1, 0.3), rng.uniform(1.0, 3.0)
        g = amp * np.exp(-((x - bx) ** 2 + (y - by) ** 2) / (2 * s * s))
        h += g
        gx += -g * (x - bx) / (s * s)
        gy += -g * (y - by) / (s * s)
    # Normals from the slopes, with 0.3 deg of noise.
    noise = np.deg2rad(0.3)
    px = gx + rng.normal(0, noise, gx.shape)
    py = gy + rng.normal(0, noise, gy.shape)
    nz = 1 / np.sqrt(1 + px**2 + py**2)
    normals = np.stack([-px * nz, -py * nz, nz], axis=-1).astype(np.float32)
    # Structured light: blurred over ~3 px, 10 um noise, holes at groove bottoms and at random.
    h_sl = gaussian_like_blur(h, 3.0) + rng.normal(0, 0.010, h.shape)
    holes = (groove > 0.2) | (rng.uniform(size=h.shape) < 0.01)
    h_sl = np.where(holes, np.nan, h_sl).astype(np.float32)
    valid = np.ones(h.shape, bool)
    return h.astype(np.float32), normals, h_sl, valid


REACH_UM = (3.0, 1.0, 0.3, 0.1, 0.03, 0.01)


def problem_raw(normals, h_sl, chi, valid):
    """The problem ``fuse_height`` solves: median-filtered structured light, usable normals."""
    return fusion.sweep_problem(normals, fusion.median_filter_sl(h_sl, 5), chi, valid)


def sweeps_to_reach(method, h0, problem, target, mask, omega, max_sweeps):
    """First sweep at which the RMS distance to ``target`` over ``mask`` is below each of
    REACH_UM (None if not within ``max_sweeps``)."""
    solver = fusion.SweepSolver(h0, problem)
    todo = list(REACH_UM)
    found = {}
    for n in range(1, max_sweeps + 1):
        solver.sweep(method, omega)
        d = rms_um(solver.height(), target, mask)
        while todo and d < todo[0]:
            found[todo.pop(0)] = n
        if not todo:
            break
    return [{"within_um": t, "sweeps": found.get(t)} for t in REACH_UM]


def rms_um(a, b, mask):
    return float(np.sqrt(np.mean((a.astype(np.float64) - b)[mask] ** 2)) * 1e3)


def lsq_benchmark(normals, h_sl, valid, chi, truth, inner, repeats) -> dict:
    """Part 4: fuse_lsq timed (warm-up on a crop first), its phases and accuracy."""
    unc = np.full(h_sl.shape, SYNTHETIC_SL_SIGMA_MM, np.float32)
    crop = (slice(0, 96), slice(0, 128))
    t = time.perf_counter()
    fusion.fuse_lsq(normals[crop], h_sl[crop], chi, sl_uncertainty=unc[crop], valid=valid[crop])
    first_s = time.perf_counter() - t
    print(f"fuse_lsq, {repeats} runs ...", flush=True)
    runs = []
    for _ in range(repeats):
        runtime.sync()
        t = time.perf_counter()
        res = fusion.fuse_lsq(normals, h_sl, chi, sl_uncertainty=unc, valid=valid)
        runtime.sync()
        runs.append((time.perf_counter() - t, res))
    runs.sort(key=lambda x: x[0])
    med_s, res = runs[len(runs) // 2]
    err = (res.height.astype(np.float64) - truth)[inner & np.isfinite(res.height)]
    return {
        "warm_up_s": first_s,
        "median_s": med_s,
        "min_s": runs[0][0],
        "max_s": runs[-1][0],
        "runs": repeats,
        "phases_s": res.timings,
        "iterations": [s["iterations"] for s in res.solves],
        "solve_seconds": [s["seconds"] for s in res.solves],
        "rms_vs_truth_um": float(np.sqrt(np.mean(err**2)) * 1e3),
        "normal_sigma_deg": res.normal_sigma_deg,
        "crossover_px": res.crossover_px,
        "counts": res.counts,
    }


def print_lsq(info, h, w, lsq, sl_rms):
    print()
    print(f"arch={info.arch} backend={info.backend} map {h} x {w} ({h * w / 1e6:.2f} Mpx)")
    print(
        f"fuse_lsq: median {lsq['median_s']:.2f} s (min {lsq['min_s']:.2f}, max "
        f"{lsq['max_s']:.2f}, {lsq['runs']} runs; warm-up {lsq['warm_up_s']:.2f} s), "
        f"iterations per solve {lsq['iterations']}"
    )
    print("  phases: " + ", ".join(f"{k} {v:.2f} s" for k, v in lsq["phases_s"].items()))
    print(
        f"  RMS vs truth {lsq['rms_vs_truth_um']:.2f} um (structured light alone "
        f"{sl_rms:.2f} um); crossover {lsq['crossover_px']:.0f} px"
    )
    verdict = "met" if lsq["median_s"] <= TARGET_LSQ_SECONDS else "MISSED"
    print(f"target fuse_lsq <= {TARGET_LSQ_SECONDS:.0f} s: {lsq['median_s']:.2f} s ({verdict})")


def main(argv=None):
    ap = bench_parser(__doc__, frame=True)
    ap.add_argument("--pitch", type=float, default=PAPER_PITCH_MM, help="chi, mm")
    ap.add_argument("--repeats", type=int, default=10, help="timed sweeps of each case")
    ap.add_argument("--omega", type=float, default=fusion.DEFAULT_OMEGA)
    ap.add_argument(
        "--fuse-repeats",
        type=int,
        default=3,
        help="runs of each fuse_height case (median time reported)",
    )
    ap.add_argument(
        "--reference-sweeps",
        type=int,
        default=600,
        help="SOR sweeps for the converged minimizer (0 skips the comparison)",
    )
    ap.add_argument(
        "--reach-max-sweeps",
        type=int,
        default=1500,
        help="cap on the sweeps of the distance-to-minimizer table",
    )
    ap.add_argument("--lsq-repeats", type=int, default=3, help="timed runs of fuse_lsq")
    ap.add_argument("--only-lsq", action="store_true", help="part 4 (fuse_lsq) only")
    args = parse_bench_args(ap, argv)

    info = runtime.init(args.arch)
    h, w, chi = args.height, args.width, args.pitch
    pixels = h * w
    print(f"building a {h} x {w} scene at chi = {chi} mm ...", flush=True)
    truth, normals, h_sl, valid = synthetic_scene(h, w, chi, args.seed)

    inner = np.zeros((h, w), bool)
    inner[16:-16, 16:-16] = True
    finite = np.isfinite(h_sl) & inner
    sl_rms = float(np.sqrt(np.mean((h_sl[finite].astype(np.float64) - truth[finite]) ** 2)) * 1e3)
    lsq = lsq_benchmark(normals, h_sl, valid, chi, truth, inner, args.lsq_repeats)
    print_lsq(info, h, w, lsq, sl_rms)
    if args.only_lsq:
        if args.json:
            write_json(
                args.json,
                {
                    "benchmark": "fusion",
                    "shape": {"height": h, "width": w, "pitch_mm": chi},
                    "machine": machine_info(info),
                    "lsq": lsq,
                    "structured_light_rms_um": sl_rms,
                    "args": args_dict(args),
                },
            )
        return

    # 1. Sweep throughput on the scene's own buffers.
    h_sl_f = fusion.median_filter_sl(h_sl, 5)
    h0 = fusion.fried_block_start(normals, h_sl_f, chi, valid=valid)
    problem = fusion.sweep_problem(normals, h_sl_f, chi, valid)
    solver = fusion.SweepSolver(h0, problem)
    copy_src = solver.h
    copy_dst = ti.ndarray(dtype=ti.f32, shape=copy_src.shape)
    cases = [
        ("paper", lambda: solver.sweep("paper")),
        ("paper+energy", lambda: solver.sweep("paper", with_energy=True)),
        ("sor", lambda: solver.sweep("sor", args.omega)),
        ("energy", lambda: solver.energy()),
        ("taichi copy", lambda: taichi_copy_2d(copy_src, copy_dst)),
    ]
    print(f"timing sweeps, {args.repeats} interleaved rounds ...", flush=True)
    first, times = time_interleaved(
        [(name, fn, args.repeats) for name, fn in cases], announce=False
    )
    sweep_rows = {}
    for name, _ in cases:
        t = times[name]
        med = float(np.median(t))
        sweep_rows[name] = {
            "first_call_s": first[name],
            **timing_stats(t, "ms"),
            "mpx_sweeps_per_s": pixels / med / 1e6,
        }

    # 2. Time to converge.  Warm-up on a crop compiles every kernel variant first.
    crop = (slice(0, 64), slice(0, 64))
    for method in fusion.METHODS:
        fusion.fuse_height(
            normals[crop],
            h_sl[crop],
            chi,
            valid[crop],
            method=method,
            omega=args.omega,
            max_sweeps=12,
        )
    minimizer = None
    if args.reference_sweeps > 0:
        print(f"converged minimizer: {args.reference_sweeps} SOR sweeps ...", flush=True)
        minimizer = fusion.fuse_height(
            normals,
            h_sl,
            chi,
            valid,
            method="sor",
            omega=args.omega,
            min_sweeps=args.reference_sweeps,
            max_sweeps=args.reference_sweeps,
            energy_every=0,
        )
    runs = {}
    for rule, tol in (("chi/100", chi / 100), ("chi/1e4", chi / 1e4)):
        for method in fusion.METHODS:
            print(
                f"fuse_height method={method} tol={rule}, {args.fuse_repeats} runs ...", flush=True
            )
            results = [
                fusion.fuse_height(
                    normals,
                    h_sl,
                    chi,
                    valid,
                    method=method,
                    omega=args.omega,
                    tol=tol,
                    max_sweeps=5000,
                )
                for _ in range(args.fuse_repeats)
            ]
            res = results[0]
            sweep_s = [r.seconds for r in results]
            total_s = [r.seconds_total for r in results]
            row = {
                "method": method,
                "tol_rule": rule,
                "tol_mm": tol,
                "sweeps": res.sweeps,
                "converged": res.converged,
                "sweep_seconds": float(np.median(sweep_s)),
                "sweep_seconds_min": min(sweep_s),
                "sweep_seconds_max": max(sweep_s),
                "total_seconds": float(np.median(total_s)),
                "energy": res.history[-1]["energy"],
                "rms_vs_truth_um": rms_um(res.height, truth, inner),
                "rms_h0_vs_truth_um": rms_um(res.h0, truth, inner),
            }
            if minimizer is not None:
                row["rms_vs_minimizer_um"] = rms_um(res.height, minimizer.height, inner)
            runs[f"{method} {rule}"] = row
    # 3. Sweeps (and sweep time, from the medians above) to come within each distance of the
    #    minimizer, from the same h0, without a stop rule.
    reach = {}
    if minimizer is not None:
        for method in fusion.METHODS:
            print(f"distance to the minimizer per sweep, method={method} ...", flush=True)
            reach[method] = sweeps_to_reach(
                method,
                h0,
                problem_raw(normals, h_sl, chi, valid),
                minimizer.height,
                inner,
                args.omega,
                args.reach_max_sweeps,
            )
        med = {
            "paper": sweep_rows["paper"]["median_ms"] / 1e3,
            "sor": sweep_rows["sor"]["median_ms"] / 1e3,
        }
        for method, rows in reach.items():
            for row in rows:
                row["sweep_seconds"] = (
                    row["sweeps"] * med[method] if row["sweeps"] is not None else None
                )
    print()
    print(
        f"arch={info.arch} backend={info.backend} map {h} x {w} ({pixels / 1e6:.2f} Mpx), "
        f"chi = {chi} mm, omega = {args.omega}"
    )
    header = (
        f"{'sweep case':<16}{'first s':>9}{'median ms':>11}{'min ms':>9}{'max ms':>9}"
        f"{'Mpx*sweeps/s':>14}"
    )
    print_header(header)
    for name, r in sweep_rows.items():
        print(
            f"{name:<16}{r['first_call_s']:>9.2f}{r['median_ms']:>11.2f}{r['min_ms']:>9.2f}"
            f"{r['max_ms']:>9.2f}{r['mpx_sweeps_per_s']:>14.0f}"
        )
    print()
    print(
        f"structured light alone: RMS {sl_rms:.2f} um vs truth (finite pixels, 16 px border "
        "excluded)"
    )
    if minimizer is not None:
        print(
            f"minimizer ({args.reference_sweeps} SOR sweeps): RMS "
            f"{rms_um(minimizer.height, truth, inner):.3f} um vs truth, "
            f"E = {minimizer.history[-1]['energy']:.6g}"
        )
    header = (
        f"{'fusion':<18}{'sweeps':>7}{'conv':>6}{'sweeps s':>10}{'total s':>9}"
        f"{'energy':>12}{'RMS truth um':>14}{'RMS min. um':>13}"
    )
    print_header(header)
    for name, r in runs.items():
        vs_min = f"{r['rms_vs_minimizer_um']:.3f}" if "rms_vs_minimizer_um" in r else "-"
        print(
            f"{name:<18}{r['sweeps']:>7}{str(r['converged']):>6}{r['sweep_seconds']:>10.2f}"
            f"{r['total_seconds']:>9.2f}{r['energy']:>12.6g}{r['rms_vs_truth_um']:>14.3f}"
            f"{vs_min:>13}"
        )
    speedups = {}
    for rule in ("chi/100", "chi/1e4"):
        p, s = runs[f"paper {rule}"], runs[f"sor {rule}"]
        speedups[rule] = {
            "sweeps": p["sweeps"] / s["sweeps"],
            "time": p["sweep_seconds"] / s["sweep_seconds"],
        }
        print(
            f"sor vs paper, tol {rule}: {speedups[rule]['sweeps']:.2f}x fewer sweeps, "
            f"{speedups[rule]['time']:.2f}x less sweep time"
        )
    if reach:
        print()
        header = (
            f"{'within um of min.':<18}{'paper sweeps':>13}{'paper s':>9}{'sor sweeps':>12}"
            f"{'sor s':>8}{'time ratio':>12}"
        )
        print_header(header)
        for p_row, s_row in zip(reach["paper"], reach["sor"]):

            def cell(row, key, fmt):
                return fmt.format(row[key]) if row[key] is not None else "-"

            ratio = (
                p_row["sweep_seconds"] / s_row["sweep_seconds"]
                if p_row["sweeps"] is not None and s_row["sweeps"] is not None
                else None
            )
            print(
                f"{p_row['within_um']:<18}{cell(p_row, 'sweeps', '{:d}'):>13}"
                f"{cell(p_row, 'sweep_seconds', '{:.2f}'):>9}{cell(s_row, 'sweeps', '{:d}'):>12}"
                f"{cell(s_row, 'sweep_seconds', '{:.2f}'):>8}"
                f"{(f'{ratio:.1f}x' if ratio else '-'):>12}"
            )
    measured = sweep_rows["paper"]["mpx_sweeps_per_s"]
    verdict = "met" if measured >= TARGET_MPX_SWEEPS else "MISSED"
    print(f"target paper sweep >= {TARGET_MPX_SWEEPS:.0f} Mpx*sweeps/s: {measured:.0f} ({verdict})")

    if args.json:
        result = {
            "benchmark": "fusion",
            "shape": {"height": h, "width": w, "pitch_mm": chi},
            "machine": machine_info(info),
            "sweeps": sweep_rows,
            "fusion": runs,
            "speedup_sor_vs_paper": speedups,
            "sweeps_to_reach_minimizer": reach,
            "lsq": lsq,
            "structured_light_rms_um": sl_rms,
            "minimizer_rms_vs_truth_um": (
                rms_um(minimizer.height, truth, inner) if minimizer is not None else None
            ),
            "target": {
                "paper_mpx_sweeps_per_s": TARGET_MPX_SWEEPS,
                "measured": measured,
                "lsq_seconds": TARGET_LSQ_SECONDS,
                "lsq_measured": lsq["median_s"],
            },
            "args": args_dict(args),
        }
        write_json(args.json, result)


if __name__ == "__main__":
    main()
