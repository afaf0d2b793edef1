"""Benchmark of the Lambertian photometric-stereo kernel (not a test).

    python -m scripts.bench.lambertian [--arch cpu] [--height 2048 --width 2448 --k 12]
                                       [--repeats 5] [--numpy-repeats 2] [--json out.json]

Times, after a warm-up call (whose time, compile or cache load included, is reported apart),
with ``runtime.sync()`` inside the timed region, the cases interleaved round by round:

* ``lambertian_stereo``: the public wrapper (checks, output allocation, kernel);
* ``kernel only``: the same kernel launched on prepared inputs into preallocated outputs;
* ``kernel 1 px/thread``: the same, with the one-thread-per-pixel driver meant for GPUs
  (on a CPU, for comparison with the pixel-run driver the CPU default uses);
* ``numpy reference``: ``lambertian_stereo_reference``, the same rule in plain numpy;
* ``taichi copy``: a trivial Taichi kernel copying the (K, H, W) stack into an equal array,
  the bandwidth yardstick;
* ``numpy copyto``: the same copy by numpy (memcpy), for context only.

Targets (from the issue): kernel >= 2x the numpy reference and >= 50% of the Taichi copy's
effective bandwidth.
"""

import numpy as np

from kernels import lambertian, runtime
from scripts.bench.benchmarking import (
    args_dict,
    bench_parser,
    machine_info,
    parse_bench_args,
    print_header,
    taichi_copy_3d,
    time_interleaved,
    timing_stats,
    write_json,
)

TARGET_SPEEDUP = 2.0
TARGET_COPY_FRACTION = 0.5
OUTPUT_BYTES_PER_PIXEL = 3 * 4 + 4 + 4 + 1 + 4  # normals, albedo, n_used, valid, residual_rms


def synthetic_stack(k: int, height: int, width: int, seed: int = 0):
    """A plausible (K, H, W) float32 stack: random normals within 60 deg of the view, albedo
    0.3-0.9, the paper's ring of lights (polar 35.8 deg), attached shadows, ~10% cast-shadowed
    observations and a little noise."""
    rng = np.random.default_rng(seed)
    th = np.deg2rad(35.8)
    ph = 2 * np.pi * np.arange(k) / k
    lights = np.stack(
        [np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.full(k, np.cos(th))], axis=1
    ).astype(np.float32)
    z = rng.uniform(0.5, 1.0, (height, width)).astype(np.float32)
    az = rng.uniform(0, 2 * np.pi, (height, width)).astype(np.float32)
    s = np.sqrt(1 - z * z)
    nx, ny = s * np.cos(az), s * np.sin(az)
    albedo = rng.uniform(0.3, 0.9, (height, width)).astype(np.float32)
    images = np.empty((k, height, width), np.float32)
    for i in range(k):
        lx, ly, lz = lights[i]
        img = albedo * np.maximum(0, nx * lx + ny * ly + z * lz)
        cast = rng.uniform(size=(height, width)) < 0.1
        img[cast] *= 0.02
        img += rng.normal(0, 2e-3, (height, width)).astype(np.float32)
        images[i] = img
    return images, lights


def main(argv=None):
    ap = bench_parser(__doc__, frame=True)
    ap.add_argument("--k", type=int, default=12, help="number of lights / images")
    ap.add_argument("--repeats", type=int, default=5, help="timed runs of each Taichi case")
    ap.add_argument(
        "--numpy-repeats",
        type=int,
        default=2,
        help="timed runs of the (slow) numpy reference; 0 skips it",
    )
    args = parse_bench_args(ap, argv)

    info = runtime.init(args.arch)
    k, h, w = args.k, args.height, args.width
    pixels = h * w
    print(f"building a ({k}, {h}, {w}) float32 stack ...", flush=True)
    images, lights = synthetic_stack(k, h, w, args.seed)

    stack_bytes = k * pixels * 4
    lam_bytes = stack_bytes + pixels * OUTPUT_BYTES_PER_PIXEL
    copy_bytes = 2 * stack_bytes

    solve = lambertian.LambertianSolve(images, lights)
    out = solve.output
    out_pp = solve.new_output()
    copy_dst = np.empty_like(images)

    cases = [
        (
            "lambertian_stereo",
            lambda: lambertian.lambertian_stereo(images, lights),
            lam_bytes,
            args.repeats,
        ),
        ("kernel only", lambda: solve.run(), lam_bytes, args.repeats),
        (
            "kernel 1 px/thread",
            lambda: solve.run(per_pixel=True, out=out_pp),
            lam_bytes,
            args.repeats,
        ),
        (
            "numpy reference",
            lambda: lambertian.lambertian_stereo_reference(images, lights),
            lam_bytes,
            args.numpy_repeats,
        ),
        ("taichi copy", lambda: taichi_copy_3d(images, copy_dst), copy_bytes, args.repeats),
        ("numpy copyto", lambda: np.copyto(copy_dst, images), copy_bytes, args.repeats),
    ]
    print(f"timing, {args.repeats} interleaved rounds ...", flush=True)
    first, times = time_interleaved(
        [(name, fn, repeats) for name, fn, _, repeats in cases], skip_unrepeated=True
    )
    rows = {}
    for name, _, nbytes, _ in cases:
        if name not in times:
            continue
        t = times[name]
        med = float(np.median(t))
        rows[name] = {
            "first_call_s": first[name],
            **timing_stats(t),
            "bytes": nbytes,
            "mpx_per_s": pixels / med / 1e6,
            "gb_per_s": nbytes / med / 1e9,
        }

    # Check the kernel's output once against the reference on a crop (cheap, catches a
    # benchmark of a broken build).
    crop = (slice(None), slice(0, 64), slice(0, 256))
    ref = lambertian.lambertian_stereo_reference(images[crop], lights)
    agree = bool(
        np.array_equal(ref.valid, out.valid[crop[1:]])
        and np.allclose(ref.normals[ref.valid], out.normals[crop[1:]][ref.valid], atol=1e-4)
    )

    copy_gbs = rows["taichi copy"]["gb_per_s"]
    numpy_s = rows.get("numpy reference", {}).get("median_s")
    for row in rows.values():
        row["speedup_vs_numpy"] = numpy_s / row["median_s"] if numpy_s else None
        row["fraction_of_copy_bandwidth"] = row["gb_per_s"] / copy_gbs

    print()
    print(
        f"arch={info.arch} backend={info.backend} stack=({k}, {h}, {w}) float32, "
        f"{pixels / 1e6:.2f} Mpx"
    )
    print(
        f"bytes moved: Lambertian = K*H*W*4 read + H*W*{OUTPUT_BYTES_PER_PIXEL} written "
        f"(normals 12 + albedo 4 + n_used 4 + valid 1 + residual 4) = {lam_bytes / 1e6:.1f} MB; "
        f"copy = 2*K*H*W*4 = {copy_bytes / 1e6:.1f} MB"
    )
    header = (
        f"{'case':<20}{'first s':>9}{'median ms':>11}{'min ms':>9}{'max ms':>9}"
        f"{'Mpx/s':>9}{'GB/s':>8}{'x numpy':>9}{'of copy':>9}"
    )
    print_header(header)
    for name, r in rows.items():
        speed = f"{r['speedup_vs_numpy']:.1f}" if r["speedup_vs_numpy"] else "-"
        print(
            f"{name:<20}{r['first_call_s']:>9.2f}{r['median_s'] * 1e3:>11.1f}"
            f"{r['min_s'] * 1e3:>9.1f}{r['max_s'] * 1e3:>9.1f}{r['mpx_per_s']:>9.1f}"
            f"{r['gb_per_s']:>8.2f}{speed:>9}{r['fraction_of_copy_bandwidth']:>9.0%}"
        )
    kern = rows["kernel only"]
    targets = {
        "speedup_vs_numpy": {"target": TARGET_SPEEDUP, "measured": kern["speedup_vs_numpy"]},
        "fraction_of_copy_bandwidth": {
            "target": TARGET_COPY_FRACTION,
            "measured": kern["fraction_of_copy_bandwidth"],
        },
    }
    print()
    for key, t in targets.items():
        m = t["measured"]
        verdict = "n/a" if m is None else ("met" if m >= t["target"] else "MISSED")
        shown = "-" if m is None else f"{m:.2f}"
        print(f"target {key} >= {t['target']}: {shown} ({verdict})")
    print(f"kernel output agrees with the reference on a 64x256 crop: {agree}")

    if args.json:
        result = {
            "benchmark": "lambertian",
            "shape": {"k": k, "height": h, "width": w},
            "bytes_formula": {
                "lambertian": f"K*H*W*4 + H*W*{OUTPUT_BYTES_PER_PIXEL}",
                "copy": "2*K*H*W*4",
            },
            "machine": machine_info(info),
            "results": rows,
            "targets": targets,
            "agrees_with_reference": agree,
            "args": args_dict(args),
        }
        write_json(args.json, result)


if __name__ == "__main__":
    main()
