"""``reliefscan bench``: the command (options, the table, the JSON report) and its dispatch to
the end-to-end, real-fringe and batch benchmarks."""

import shutil
import sys
import tempfile
import time
from pathlib import Path

from acquisition.errors import InputValueError
from scripts import cli_common
from scripts.bench.common import (
    COPY_PLANES,
    DEFAULT_SIZES,
    N_AZIMUTHS,
    N_LEVELS,
    N_LIGHTS,
    QUICK_REPEATS,
    QUICK_SIZES,
    TARGET_FRACTION_OF_COPY,
    parse_sizes,
)
from scripts.bench.specs import KERNELS
from scripts.bench.suite import profiler_on, run_suite
from scripts.cli_common import EXIT_OK, POSITIVE_INT

DESCRIPTION = (
    "Benchmark every compute kernel (Lambertian solve, Ward fit and normal search, "
    "Carré, 4-step and least-squares phase, unwrapping, selection, Fried start, "
    "fusion sweep, colour) at camera-like sizes against numpy versions of the same "
    "math and a Taichi copy (the bandwidth yardstick); table on stdout, everything "
    "with --json."
)


# ----------------------------------------------------------------------------------------------
# Report
# ----------------------------------------------------------------------------------------------


def format_table(results: dict) -> str:
    head = (
        f"{'size':>9} {'kernel':<22}{'bound':>7}{'first s':>9}{'compile s':>10}"
        f"{'median ms':>11}{'min ms':>9}{'max ms':>9}{'Mpx/s':>9}{'GB/s':>7}{'x numpy':>9}"
        f"{'of copy':>8}{'>=50%':>6}{'peak MB':>9}{'agree':>6}"
    )
    lines = [head, "-" * len(head)]
    for label, entry in results.items():
        if "skipped" in entry:
            lines.append(f"{label:>9} skipped: {entry['skipped']}")
            continue
        for name, r in entry["kernels"].items():
            if "skipped" in r:
                lines.append(f"{label:>9} {name:<22} skipped: {r['skipped']}")
                continue
            target = {True: "yes", False: "NO", None: "-"}[r["meets_copy_target"]]
            peak = f"{r['peak_rss_bytes'] / 1e6:.0f}" if r["peak_rss_bytes"] else "-"
            star = "*" if r["numpy_scaled"] else ""
            lines.append(
                f"{label:>9} {name:<22}{r['bound'][:3]:>7}{r['first_call_s']:>9.2f}"
                f"{r['compile_s']:>10.2f}{r['median_s'] * 1e3:>11.2f}{r['min_s'] * 1e3:>9.2f}"
                f"{r['max_s'] * 1e3:>9.2f}{r['mpx_per_s']:>9.1f}{r['gb_per_s']:>7.2f}"
                f"{r['speedup_vs_numpy']:>8.1f}{star or ' '}"
                f"{r['fraction_of_copy_bandwidth']:>8.0%}{target:>6}{peak:>9}"
                f"{'yes' if r['agreement']['agrees'] else 'NO':>6}"
            )
        if "copy" in entry:
            c = entry["copy"]
            lines.append(
                f"{label:>9} {'taichi copy (yardstick)':<22}{'mem':>7}{'':>9}{'':>10}"
                f"{c['median_s'] * 1e3:>11.2f}{c['min_s'] * 1e3:>9.2f}"
                f"{c['max_s'] * 1e3:>9.2f}{entry['mpx'] / c['median_s']:>9.1f}"
                f"{c['gb_per_s']:>7.2f}"
            )
        for name, r in entry["kernels"].items():
            p = r.get("profile")
            if p:
                top = ", ".join(
                    f"{t} {v['mean_ms']:.2f} ms x{v['launches']}"
                    for t, v in list(p["tasks"].items())[:3]
                )
                lines.append(
                    f"{'':>9}   profiler {name}: {p['kernel_ms_per_call']:.2f} ms/call ({top})"
                )
    lines.append(
        "x numpy: numpy time of the same math / kernel time (* = numpy on a subset, "
        "scaled per pixel); of copy: effective GB/s / the Taichi copy's GB/s "
        "(target >= 50 % for memory-bound kernels)"
    )
    return "\n".join(lines)


def kernel_list(text):
    if text is None:
        return list(KERNELS)
    names = [t.strip() for t in text.split(",") if t.strip()]
    unknown = [n for n in names if n not in KERNELS]
    if unknown or not names:
        raise InputValueError(
            f"--kernels: unknown {', '.join(unknown) or '(none given)'}; choose "
            f"from {', '.join(KERNELS)}"
        )
    return [n for n in KERNELS if n in names]  # the suite's order


def _check_outputs(args) -> None:
    """--json FILE and --scan-dir (re-rendered only if it is a simulated scan reliefscan
    wrote) checked up front by the output-safety rule of :mod:`acquisition.safety`."""
    from acquisition import safety

    inputs = []
    if getattr(args, "end_to_end", False) and getattr(args, "scan_dir", None) is not None:
        safety.check_output(args.scan_dir, kinds=("simulated-scan",), overwrite=True)
        inputs.append(safety.Input(Path(args.scan_dir), "benchmark scan folder", whole=True))
    if getattr(args, "json", None) is not None:
        safety.check_file_output(args.json, inputs, what="JSON file")


def cmd_bench(args) -> int:
    from scripts.bench.benchmarking import (
        PeakMemory,
        args_dict,
        machine_info,
        mem_available_bytes,
        write_json,
    )

    if getattr(args, "batch", False):
        from scripts.bench.batch import cmd as run_batch  # lazily: only for this

        return run_batch(args)
    if getattr(args, "merge", False):  # issue 21: scripts/bench/merge.py
        from scripts.bench.merge import run as run_merge  # lazily: only for this

        run_merge(
            args.work_dir,
            args.merge_pitch,
            args.merge_shape,
            args.json,
            quiet=getattr(args, "quiet", False),
        )
        return EXIT_OK
    if getattr(args, "read_cost", False):  # issue 20: scripts/bench/read_cost.py
        from scripts.bench.read_cost import run as run_read_cost  # lazily: only for this

        run_read_cost(
            tuple((args.sizes or "1.3,5").split(",")),
            args.repeats or 7,
            args.json,
            quiet=getattr(args, "quiet", False),
        )
        return EXIT_OK
    if getattr(args, "phase_real", None) is not None:
        from scripts.bench.phase_real import (
            run as run_phase_real,  # lazily: only for this
        )

        cli_common.init_runtime(args)
        folder = None if args.phase_real is True else args.phase_real
        run_phase_real(folder, args.json, quiet=getattr(args, "quiet", False))
        return EXIT_OK
    if getattr(args, "photometric_real", None) is not None:  # issue 18
        from scripts.bench.photometric_real import run as run_photos  # lazily: only for this

        cli_common.init_runtime(args)
        folder = None if args.photometric_real is True else args.photometric_real
        run_photos(
            folder,
            args.json,
            quiet=getattr(args, "quiet", False),
            objects=tuple(args.photo_objects.split(",")),
        )
        return EXIT_OK
    quick = bool(getattr(args, "quick", False))
    sizes = parse_sizes(args.sizes or (QUICK_SIZES if quick else DEFAULT_SIZES))
    kernels = kernel_list(args.kernels)
    repeats = args.repeats if args.repeats is not None else (QUICK_REPEATS if quick else 5)
    numpy_repeats = args.numpy_repeats if args.numpy_repeats is not None else (1 if quick else 3)
    if repeats < 1 or numpy_repeats < 1:
        raise InputValueError("--repeats and --numpy-repeats must be >= 1")
    _check_outputs(args)  # before any work
    log = cli_common.stderr_log(getattr(args, "quiet", False))
    info = cli_common.init_runtime(args, kernel_profiler=bool(args.profile))
    profile = bool(args.profile) and profiler_on()
    t0 = time.perf_counter()
    results = run_suite(
        sizes, kernels, repeats, numpy_repeats, seed=args.seed, profile=profile, log=log
    )
    out = {
        "benchmark": "reliefscan bench",
        "machine": machine_info(info),
        "arch": info.arch,
        "backend": info.backend,
        "memory": {
            "mem_available_bytes_at_start": mem_available_bytes(),
            "peak_method": PeakMemory().description(),
        },
        "settings": {
            "sizes": [{"label": s[0], "height": s[1], "width": s[2]} for s in sizes],
            "kernels": kernels,
            "repeats": repeats,
            "numpy_repeats": numpy_repeats,
            "quick": quick,
            "seed": args.seed,
            "lights": N_LIGHTS,
            "levels": N_LEVELS,
            "azimuths": N_AZIMUTHS,
            "copy_planes": COPY_PLANES,
            "target_fraction_of_copy": TARGET_FRACTION_OF_COPY,
            "profile": profile,
        },
        "byte_models": {n: KERNELS[n].bytes_model for n in kernels},
        "sizes": results,
        "seconds": None,
    }
    if args.profile and not profile:
        out["settings"]["profile_unavailable"] = (
            "Taichi was initialized without kernel_profiler before this command (it cannot be "
            "switched on in the same process)"
        )
        log(f"--profile: {out['settings']['profile_unavailable']}")
    if args.end_to_end:
        from scripts.bench.reconstruct import (
            run_end_to_end,  # lazily: only for this option
        )

        work = (
            Path(args.work_dir)
            if args.work_dir
            else Path(tempfile.mkdtemp(prefix="reliefscan-bench-e2e-"))
        )
        log(f"end-to-end reconstruction in {work} ...")
        try:
            out["end_to_end"] = run_end_to_end(
                work,
                quick=quick,
                repeats=args.e2e_repeats,
                scan_dir=args.scan_dir,
                calibration_file=args.calibration_file,
                log=cli_common.stderr_log(False),
                megapixels=args.e2e_megapixels,
            )
        finally:
            if not args.work_dir:
                shutil.rmtree(work, ignore_errors=True)
    out["seconds"] = time.perf_counter() - t0
    out["args"] = {k: v for k, v in args_dict(args).items() if k != "func"}
    if not getattr(args, "quiet", False):
        print(
            f"arch={info.arch} backend={info.backend}  K={N_LIGHTS} lights, L={N_LEVELS} "
            f"levels, A={N_AZIMUTHS} azimuths; repeats {repeats} (numpy {numpy_repeats})"
        )
        print(format_table(results))
    if args.json:
        write_json(args.json, out, default=float, announce=not getattr(args, "quiet", False))
    return EXIT_OK


# ----------------------------------------------------------------------------------------------
# Command line
# ----------------------------------------------------------------------------------------------


def register(subparsers, common_parent=None):
    """Add the ``bench`` subcommand to ``subparsers`` (``common_parent``: shared options)."""
    b = cli_common.add_command(
        subparsers,
        "bench",
        common_parent,
        cmd_bench,
        help="benchmark the compute kernels",
        description=DESCRIPTION,
    )
    b.add_argument(
        "--sizes",
        default=None,
        help=f"comma-separated Mpx (0.3, 1.3, 5, 20 are camera shapes; others 4:3) "
        f"or ROWSxCOLS (default {DEFAULT_SIZES}; --quick: {QUICK_SIZES})",
    )
    b.add_argument(
        "--kernels",
        default=None,
        help=f"comma-separated subset of: {', '.join(KERNELS)} (default: all)",
    )
    b.add_argument(
        "--repeats",
        type=int,
        default=None,
        help=f"timed calls per kernel (default 5; --quick: {QUICK_REPEATS})",
    )
    b.add_argument(
        "--numpy-repeats",
        type=int,
        default=None,
        help="timed calls of each numpy version (default 3; --quick: 1)",
    )
    b.add_argument(
        "--quick",
        action="store_true",
        help=f"tiny smoke run: size {QUICK_SIZES} Mpx, {QUICK_REPEATS} repeats",
    )
    b.add_argument(
        "--profile",
        action="store_true",
        help="Taichi's kernel profiler on: per-task times in the table and JSON",
    )
    b.add_argument(
        "--end-to-end",
        action="store_true",
        help="also reconstruct the benchmark scan end to end "
        "(scripts/bench/reconstruct.py); JSON key end_to_end",
    )
    b.add_argument(
        "--work-dir",
        type=Path,
        default=None,
        help="folder for --end-to-end (default: a temporary one, removed after)",
    )
    b.add_argument(
        "--scan-dir",
        type=Path,
        default=None,
        help="where --end-to-end caches its 5 Mpx benchmark scan (default "
        "~/.cache/reliefscan/bench-scan-v2; rendering it takes ~30 min once)",
    )
    b.add_argument(
        "--e2e-megapixels",
        type=int,
        choices=(5, 20),
        default=5,
        help="--end-to-end on the 5 Mpx benchmark scan (default) or the same field at 20 Mpx "
        "(4096 x 4896; ~33 GB, rendered once into ~/.cache/reliefscan/bench-scan-v2-20mpx)",
    )
    b.add_argument(
        "--e2e-repeats",
        type=POSITIVE_INT,
        default=1,
        help="timed end-to-end runs, each a fresh process (default 1)",
    )
    b.add_argument(
        "--calibration-file",
        action="store_true",
        help="--end-to-end also times reconstruct --calibration with saved rig maps "
        "(reference-plane phases, flat-fields), as a lab reuses them across scans",
    )
    b.add_argument(
        "--phase-real",
        nargs="?",
        type=Path,
        const=True,
        default=None,
        metavar="DIR",
        help="instead of the kernels: every phase estimator's error on the real board "
        "(DIR: the fringes-real folder, default $RELIEFSCAN_DATA/fringes-real or "
        "../shared/data/fringes-real); scripts/bench/phase_real.py",
    )
    b.add_argument(
        "--photometric-real",
        nargs="?",
        type=Path,
        const=True,
        default=None,
        metavar="DIR",
        help="instead of the kernels: the default `reliefscan photometric` on DiLiGenT "
        "objects in fresh processes (warm kernel cache): wall and CPU per stage, "
        "mean angular error (DIR: default $RELIEFSCAN_DATA/DiLiGenT or "
        "../shared/data/DiLiGenT); scripts/bench/photometric_real.py",
    )
    b.add_argument(
        "--photo-objects",
        default="ballPNG,catPNG",
        metavar="LIST",
        help="--photometric-real: the object folders (default ballPNG,catPNG)",
    )
    from scripts.bench import batch

    batch.add_args(b)  # the --batch options (reliefscan batch's benchmark)
    b.add_argument(
        "--read-cost",
        action="store_true",
        help="what reading one frame costs per layout (PNG deflate / stored, TIFF "
        "read / mapped) at --sizes (default 1.3,5)",
    )
    b.add_argument(
        "--merge",
        action="store_true",
        help="instead of the kernels: time `merge` of six faces of the simulated "
        "tablet (scripts/bench/merge.py; faces cached in --work-dir)",
    )
    b.add_argument("--merge-pitch", type=float, default=0.05, help="--merge: pitch in mm")
    b.add_argument(
        "--merge-shape",
        type=lambda t: tuple(int(v) for v in t.split("x")),
        default=(1024, 1280),
        metavar="ROWSxCOLS",
        help="--merge: camera frame per face (default 1024x1280, 1.3 Mpx)",
    )
    b.add_argument("--seed", type=int, default=0, help="seed of the synthetic scenes")
    b.add_argument(
        "--json",
        type=Path,
        default=None,
        metavar="FILE",
        help="write every figure, machine info, versions and commit here",
    )
    return b


def main(argv=None) -> int:
    """``python -m scripts.bench [bench] [options]``: ``reliefscan bench ...``
    (:func:`scripts.cli.main`, its exit-status contract: 0, 2 bad input, 1 internal error)."""
    return cli_common.main_as("bench", argv)


if __name__ == "__main__":
    sys.exit(main())
