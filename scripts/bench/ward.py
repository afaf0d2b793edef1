"""Benchmark of the Ward BRDF kernels (not a test).

    python -m scripts.bench.ward [--arch cpu] [--size 1024] [--k 12] [--mode global]
                                 [--repeats 5] [--fit-repeats 3] [--alternation-repeats 1]
                                 [--scipy-pixels 200] [--json out.json]

Scene: a size x size relief (a dome with bumps; tilts mostly below 30 deg, where the lobe
dominates and the Lambertian start is ~30 deg off) rendered with the Ward model of the simulated
"ballbearing" (rho_L 0.22, rho_s 0.15, beta 0.25) under the paper's ring of K lights (polar
35.8 deg), 0.5 % Gaussian noise, Lambertian start from ``lambertian_stereo``.

Times, after a warm-up call (compile or cache load included, reported apart), with
``runtime.sync()`` inside the timed region, median / min / max over the repeats:

* ``ward_normal_search``: the public wrapper (checks, usable observations, grid table, kernel);
* ``search kernel only``: the kernel on prepared inputs into preallocated outputs (the two
  interleaved round by round: a shared machine's slow spells hit both alike);
* ``fit_ward_brdf``: the LM fit of (rho_L, rho_s, beta) with the normals fixed (the Lambertian
  start), on at most FIT_MAX_PIXELS of the pixels;
* ``fit_ward_brdf profiled``: the same with the normals re-optimized per trial BRDF (the
  alternation's fit, ``profile_steps=PROFILE_STEPS``);
* ``ward_photometric_stereo``: the whole alternation, once (``--alternation-repeats``);
* ``scipy least_squares``: beside them, on ``--scipy-pixels`` of the same pixels, a per-pixel
  normal search (global mode, the true BRDF) with the same grid (numpy) and
  scipy.optimize.least_squares ("lm", analytic Jacobian) from its best direction: ms per
  pixel, the implied Mpx/s, and its angle to the kernel's normals.  Skipped, with a message,
  without scipy (imported only there).

Targets (from the issue): normal search >= 0.5 Mpx/s for K = 12 on the 2-core CPU; LM fit on
1 Mpx <= 3 s.
"""

import time

import numpy as np

from kernels import lambertian, runtime, ward
from scripts.bench import benchmarking
from scripts.bench.benchmarking import (
    args_dict,
    bench_parser,
    parse_bench_args,
    print_header,
    timed,
    timing_stats,
    write_json,
)

TARGET_SEARCH_MPX_PER_S = 0.5
TARGET_FIT_S = 3.0
PAPER_POLAR_DEG = 35.8
BALLBEARING = (0.22, 0.15, 0.25)
NOISE = 0.005


def ring_lights(k, polar_deg=PAPER_POLAR_DEG):
    th = np.deg2rad(polar_deg)
    ph = 2 * np.pi * np.arange(k) / k
    return np.stack(
        [np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.full(k, np.cos(th))], axis=1
    )


def relief_scene(size, k, seed=0, width=None):
    """Images (K, H, W) float32, true normals (H, W, 3), lights (K, 3) of a rendered relief.

    The image is ``size`` x ``size`` pixels, or ``size`` rows by ``width`` columns (the relief
    stretched over the frame).
    """
    rng = np.random.default_rng(seed)
    height, width = size, (size if width is None else width)
    y, x = np.mgrid[0:height, 0:width].astype(np.float64)
    y /= height
    x /= width
    h = 0.35 * np.sqrt(np.clip(1.2 - (x - 0.5) ** 2 - (y - 0.5) ** 2, 0, None))  # a dome
    for _ in range(40):  # bumps
        cx, cy = rng.uniform(0, 1, 2)
        s = rng.uniform(0.01, 0.05)
        h += rng.uniform(-1, 1) * 0.6 * s * np.exp(-((x - cx) ** 2 + (y - cy) ** 2) / (2 * s * s))
    d_row, d_col = np.gradient(h, 1.0 / height, 1.0 / width)
    # x = +column, y = -row: n = (-dh/dx, -dh/dy, 1) = (-dh/dcol, dh/drow, 1)
    n = np.stack([-d_col, d_row, np.ones_like(h)], axis=-1)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    lights = ring_lights(k)
    images = ward.ward_intensity(n, lights, *BALLBEARING)
    images += rng.normal(0, NOISE, images.shape)
    return images.astype(np.float32), n.astype(np.float32), lights


def time_case(name, fn, repeats, warm_up=True):
    """First-call seconds (compile or cache load included) and the timed runs after it.

    ``warm_up=False``: no separate first call (its kernels were compiled by earlier cases).
    """
    first = None
    if warm_up:
        print(f"warming up {name} ...", flush=True)
        first = timed(fn)
    print(f"timing {name}, {repeats} runs ...", flush=True)
    times = [timed(fn) for _ in range(repeats)]
    return {"first_call_s": first, **timing_stats(times)}


def time_interleaved(cases, repeats):
    """As time_case for several cases, the timed runs interleaved round by round, so that a
    slow spell of a shared machine hits all of them alike."""
    first, times = benchmarking.time_interleaved(
        [(name, fn, repeats) for name, fn in cases],
        timing_message=f"timing {', '.join(n for n, _ in cases)}, {repeats} interleaved rounds ...",
    )
    return {name: {"first_call_s": first[name], **timing_stats(t)} for name, t in times.items()}


def angle_deg(a, b):
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    return np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), np.sum(a * b, axis=-1)))


def scipy_search(images, lights, pixels, rho, grid):
    """Per-pixel normal search with scipy.optimize.least_squares: grid (numpy, the kernel's
    grid and rule), then least_squares on the slopes from the best grid direction.

    Returns (seconds, normals (n, 3)) or None without scipy.
    """
    try:
        from scipy.optimize import least_squares
    except ImportError:
        return None
    rho_L, rho_s, beta = rho
    obs, _ = ward.usable_observations_reference(
        images[:, pixels[:, 0], pixels[:, 1]][:, :, None], np.ones((len(pixels), 1), bool)
    )
    obs = obs[:, :, 0].astype(np.float64)
    table = ward.ward_intensity(grid, lights, rho_L, rho_s, beta)  # (K, G)
    out = np.zeros((len(pixels), 3))
    t0 = time.perf_counter()
    for u in range(len(pixels)):
        o = obs[:, u]
        w = (o > 0).astype(np.float64)
        psi = np.sum(w[:, None] * (o[:, None] - table) ** 2, axis=0)
        g = grid[np.argmin(psi)]
        x0 = np.array([-g[0] / g[2], -g[1] / g[2]])

        def residual(x, o=o, w=w):
            i_m = ward.slope_model_reference(x[:1], x[1:], rho_L, rho_s, beta, lights)[0][:, 0]
            return w * (o - i_m)

        def jacobian(x, w=w):
            _, dp, dq, _ = ward.slope_model_reference(x[:1], x[1:], rho_L, rho_s, beta, lights)
            return -w[:, None] * np.concatenate([dp, dq], axis=1)

        sol = least_squares(residual, x0, jac=jacobian, method="lm")
        p, q = sol.x
        out[u] = np.array([-p, -q, 1.0]) / np.sqrt(1 + p * p + q * q)
    return time.perf_counter() - t0, out


def machine_info(info):
    """benchmarking.machine_info with the scipy version (None without scipy)."""
    try:
        import scipy

        scipy_version = scipy.__version__
    except ImportError:
        scipy_version = None
    return benchmarking.machine_info(info, {"scipy": scipy_version})


def main(argv=None):
    ap = bench_parser(__doc__)
    ap.add_argument("--size", type=int, default=1024, help="image is size x size pixels")
    ap.add_argument("--k", type=int, default=12, help="number of lights / images")
    ap.add_argument(
        "--mode",
        default="global",
        choices=ward.MODES,
        help="BRDF mode of the search, the fits and the alternation",
    )
    ap.add_argument("--repeats", type=int, default=5, help="timed runs of the normal search")
    ap.add_argument("--fit-repeats", type=int, default=3, help="timed runs of each fit")
    ap.add_argument(
        "--alternation-repeats",
        type=int,
        default=1,
        help="timed runs of the whole alternation; 0 skips it",
    )
    ap.add_argument(
        "--scipy-pixels",
        type=int,
        default=200,
        help="pixels for the scipy least_squares comparison; 0 skips it",
    )
    args = parse_bench_args(ap, argv)

    info = runtime.init(args.arch)
    size, k = args.size, args.k
    pixels = size * size
    print(f"rendering a ({k}, {size}, {size}) Ward relief ...", flush=True)
    images, truth, lights = relief_scene(size, k, args.seed)
    lam = lambertian.lambertian_stereo(images, lights)
    valid = lam.valid
    n_valid = int(valid.sum())
    rho_L, rho_s, beta = BALLBEARING

    # Prepared inputs for the bare kernel (what ward_normal_search does before launching).
    prepared = ward.WardSearch(images, lights, valid, mode=args.mode).set_brdf(rho_L, rho_s, beta)
    holder = {}

    rows = time_interleaved(
        [
            (
                "ward_normal_search",
                lambda: holder.__setitem__(
                    "search",
                    ward.ward_normal_search(
                        images, lights, lam.normals, valid, rho_L, rho_s, beta, mode=args.mode
                    ),
                ),
            ),
            ("search kernel only", lambda: prepared.run(lam.normals)),
        ],
        args.repeats,
    )
    for name in ("ward_normal_search", "search kernel only"):
        rows[name]["mpx_per_s"] = pixels / rows[name]["median_s"] / 1e6
        rows[name]["valid_mpx_per_s"] = n_valid / rows[name]["median_s"] / 1e6
    rows["fit_ward_brdf"] = time_case(
        "fit_ward_brdf",
        lambda: holder.__setitem__(
            "fit", ward.fit_ward_brdf(images, lights, lam.normals, valid, mode=args.mode)
        ),
        args.fit_repeats,
    )
    rows["fit_ward_brdf profiled"] = time_case(
        "fit_ward_brdf profiled",
        lambda: holder.__setitem__(
            "fit_p",
            ward.fit_ward_brdf(
                images, lights, lam.normals, valid, mode=args.mode, profile_steps=ward.PROFILE_STEPS
            ),
        ),
        args.fit_repeats,
    )
    if args.alternation_repeats > 0:
        # Its kernels were all compiled by the cases above: no separate warm-up.
        rows["ward_photometric_stereo"] = time_case(
            "ward_photometric_stereo",
            lambda: holder.__setitem__(
                "alt",
                ward.ward_photometric_stereo(images, lights, lam.normals, valid, mode=args.mode),
            ),
            args.alternation_repeats,
            warm_up=False,
        )

    search = holder["search"]
    sel = valid & (truth[..., 2] >= np.cos(np.deg2rad(60)))
    accuracy = {
        "lambertian_mean_angle_deg": float(angle_deg(lam.normals, truth)[sel].mean()),
        "search_true_brdf_mean_angle_deg": float(angle_deg(search.normals, truth)[sel].mean()),
        "fit": {
            key: getattr(holder["fit"], key)
            for key in ("rho_L", "rho_s", "beta", "iterations", "n_pixels", "lobe_observed")
        },
        "fit_profiled": {
            key: getattr(holder["fit_p"], key)
            for key in ("rho_L", "rho_s", "beta", "iterations", "n_pixels")
        },
    }
    if "alt" in holder:
        alt = holder["alt"]
        accuracy["alternation"] = {
            "rho_L": alt.params["rho_L"],
            "rho_s": alt.params["rho_s"],
            "beta": alt.params["beta"],
            "iterations": alt.iterations,
            "converged": alt.converged,
            "mean_angle_deg": float(angle_deg(alt.normals, truth)[sel].mean()),
        }

    scipy_row = None
    if args.scipy_pixels > 0:
        rng = np.random.default_rng(args.seed + 1)
        cand = np.argwhere(valid)
        pick = cand[rng.choice(len(cand), min(args.scipy_pixels, len(cand)), replace=False)]
        print(f"scipy least_squares on {len(pick)} pixels ...", flush=True)
        res = scipy_search(images, lights, pick, BALLBEARING, ward.hemisphere_grid(ward.GRID_SIZE))
        if res is None:
            print(
                "scipy is not installed: skipping the scipy comparison "
                "(pip install scipy to run it)"
            )
        else:
            secs, normals = res
            per_px = secs / len(pick)
            agree = angle_deg(normals, search.normals[pick[:, 0], pick[:, 1]])
            scipy_row = {
                "pixels": len(pick),
                "total_s": secs,
                "ms_per_pixel": per_px * 1e3,
                "implied_mpx_per_s": 1e-6 / per_px,
                "kernel_speedup": rows["ward_normal_search"]["mpx_per_s"] / (1e-6 / per_px),
                "median_angle_to_kernel_deg": float(np.median(agree)),
                "max_angle_to_kernel_deg": float(agree.max()),
            }

    print()
    print(
        f"arch={info.arch} backend={info.backend} mode={args.mode} "
        f"images=({k}, {size}, {size}) float32, "
        f"{pixels / 1e6:.2f} Mpx ({n_valid / 1e6:.2f} Mpx valid), grid {ward.GRID_SIZE}, "
        f"{ward.GN_STEPS} LM steps"
    )
    header = f"{'case':<26}{'first s':>9}{'median s':>10}{'min s':>8}{'max s':>8}{'Mpx/s':>8}"
    print_header(header)
    for name, r in rows.items():
        mpx = f"{r['mpx_per_s']:.2f}" if "mpx_per_s" in r else "-"
        first = "-" if r["first_call_s"] is None else f"{r['first_call_s']:.2f}"
        print(
            f"{name:<26}{first:>9}{r['median_s']:>10.3f}{r['min_s']:>8.3f}"
            f"{r['max_s']:>8.3f}{mpx:>8}"
        )
    if scipy_row:
        print(
            f"{'scipy least_squares':<26}{'':>9}{scipy_row['ms_per_pixel']:>9.2f}ms/px"
            f"{'':>10}{scipy_row['implied_mpx_per_s']:>10.5f}  "
            f"(kernel {scipy_row['kernel_speedup']:.0f}x faster; median angle to the kernel "
            f"{scipy_row['median_angle_to_kernel_deg']:.1e} deg)"
        )
    print()
    print(
        f"accuracy (tilt <= 60 deg): Lambertian {accuracy['lambertian_mean_angle_deg']:.2f} deg,"
        f" search with the true BRDF {accuracy['search_true_brdf_mean_angle_deg']:.3f} deg"
    )
    if "alternation" in accuracy:
        a = accuracy["alternation"]
        print(
            f"alternation: rho_L {a['rho_L']:.4f} rho_s {a['rho_s']:.4f} beta {a['beta']:.4f} "
            f"in {a['iterations']} fits, mean angle {a['mean_angle_deg']:.3f} deg"
        )
    targets = {
        "search_mpx_per_s": {
            "target": TARGET_SEARCH_MPX_PER_S,
            "measured": rows["ward_normal_search"]["mpx_per_s"],
            "met": rows["ward_normal_search"]["mpx_per_s"] >= TARGET_SEARCH_MPX_PER_S,
        },
        "fit_s": {
            "target": TARGET_FIT_S,
            "measured": rows["fit_ward_brdf"]["median_s"],
            "met": rows["fit_ward_brdf"]["median_s"] <= TARGET_FIT_S,
        },
    }
    print(
        f"target normal search >= {TARGET_SEARCH_MPX_PER_S} Mpx/s: "
        f"{targets['search_mpx_per_s']['measured']:.2f} "
        f"({'met' if targets['search_mpx_per_s']['met'] else 'MISSED'})"
    )
    fit_verdict = "met" if targets["fit_s"]["met"] else "MISSED"
    print(
        f"target LM fit on {pixels / 1e6:.2f} Mpx <= {TARGET_FIT_S} s: "
        f"{targets['fit_s']['measured']:.2f} s ({fit_verdict})"
    )

    if args.json:
        result = {
            "benchmark": "ward",
            "shape": {"k": k, "height": size, "width": size, "valid_pixels": n_valid},
            "settings": {
                "mode": args.mode,
                "grid": ward.GRID_SIZE,
                "gn_steps": ward.GN_STEPS,
                "fit_max_pixels": ward.FIT_MAX_PIXELS,
                "profile_steps": ward.PROFILE_STEPS,
                "brdf": BALLBEARING,
                "noise": NOISE,
            },
            "machine": machine_info(info),
            "results": rows,
            "scipy_least_squares": scipy_row,
            "accuracy": accuracy,
            "targets": targets,
            "args": args_dict(args),
        }
        write_json(args.json, result, default=float)


if __name__ == "__main__":
    main()
