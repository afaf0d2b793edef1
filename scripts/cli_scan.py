"""``reliefscan scan``: acquire a scan with a rig (real or simulated), resumably.

Wired into the ``reliefscan`` command line by ``scripts/cli.py`` calling
:func:`register`; also runs alone as ``python -m scripts.cli_scan``.

    reliefscan scan --rig RIG OUT [--plan PLAN.toml] [--resume] [--overwrite]

``RIG`` is a rig TOML file or ``sim:TARGET[,key=value,...]`` (e.g.
``sim:tablet,pitch=0.5,no_color,periods=2``).  An interrupted scan (Ctrl-C, a
device fault, a crash) keeps every frame it captured; ``--resume`` continues it.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from scripts import cli_common
from scripts.cli_common import EXIT_OK

DESCRIPTION = (
    "Acquire a scan (format v1) with a rig: dark frames, then per azimuth white, "
    "red, green, blue and fringes, then the calibration session (white background, "
    "reference-plane fringes, calibration plate).  Each frame is written as it is "
    "captured; an interrupted scan continues with --resume."
)


def register(subparsers, common_parent: argparse.ArgumentParser | None = None):
    """Add the ``scan`` subcommand to ``subparsers`` (``common_parent``: shared options)."""
    s = cli_common.add_command(
        subparsers,
        "scan",
        common_parent,
        cmd_scan,
        help="acquire a scan with a rig (real or simulated); resumable",
        description=DESCRIPTION,
    )
    s.add_argument("out", type=Path, help="scan folder to write")
    s.add_argument(
        "--rig",
        required=True,
        help="rig TOML file, or sim:TARGET[,key=value,...] for the simulated rig "
        "(e.g. sim:tablet,pitch=0.5,no_color,periods=2)",
    )
    s.add_argument(
        "--plan",
        type=Path,
        default=None,
        help="plan TOML (azimuths, colors, periods, exposures, averaging, ...); "
        "default: the rig's plan",
    )
    s.add_argument(
        "--resume",
        action="store_true",
        help="continue the interrupted scan in OUT (start one if there is none)",
    )
    s.add_argument("--overwrite", action="store_true", help="replace a scan in OUT")
    s.add_argument("--object", default=None, help="object name for the manifest metadata")
    s.add_argument(
        "--meta",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="more manifest metadata (repeatable), e.g. --meta operator='A. Scribe'",
    )
    s.add_argument(
        "--frame-format",
        choices=["tiff", "png"],
        default=None,
        help="frame files: uncompressed TIFF (default; mapped, not decoded, when "
        "read) or PNG; --resume goes on in the kind the scan began with",
    )
    s.add_argument(
        "--projector-calibration",
        default=None,
        metavar="FILE|ramp",
        help="pre-compensate the fringes with the projector response in FILE "
        "(from reliefscan calibrate-projector), or measure it first with "
        "'ramp'; recorded in the manifest (the plan's projector_calibration)",
    )

    c = cli_common.add_command(
        subparsers,
        "calibrate-projector",
        common_parent,
        cmd_calibrate_projector,
        help="measure the projector's intensity response (gray ramp on the background)",
        description="Cap the lens for dark frames, then show a gray ramp (>= 17 levels from 0 "
        "to 1, 8-bit) on the bare white background and fit the projector's "
        "response R(v) = b + (1 - b) v^gamma (or a monotone table).  Scans "
        "pre-compensate their fringes with it: reliefscan scan "
        "--projector-calibration FILE (or plan projector_calibration = FILE).",
    )
    c.add_argument("calibration", type=Path, help="projector calibration JSON to write")
    c.add_argument("--rig", required=True, help="rig TOML file, or sim:TARGET[,key=value,...]")
    c.add_argument("--levels", type=int, default=17, help="gray levels of the ramp (>= 17)")
    c.add_argument(
        "--model",
        choices=["gamma", "lut"],
        default="gamma",
        help="gamma: gamma and black level (default); lut: the measured levels as a monotone table",
    )
    c.add_argument(
        "--azimuth",
        type=float,
        default=None,
        metavar="DEG",
        help="stage azimuth of the ramp (default the rig's first)",
    )
    c.add_argument("--dark", type=int, default=8, help="dark frames averaged (default 8)")
    c.add_argument("--averaging", type=int, default=1, help="exposures averaged per frame")
    c.add_argument(
        "--repeats",
        type=int,
        default=4,
        help="frames per gray level, averaged (the projector flickers; default 4)",
    )
    c.add_argument("--overwrite", action="store_true", help="replace an existing file")
    return s


def cmd_calibrate_projector(args) -> int:
    from acquisition.capture.projector import measure_projector_response
    from acquisition.capture.rig import open_rig
    from acquisition.capture.run import rig_inputs
    from acquisition.errors import ReliefscanError
    from acquisition.safety import check_file_output

    check_file_output(args.calibration, rig_inputs(args.rig), what="projector calibration file")
    if args.calibration.exists() and not args.overwrite:
        raise ReliefscanError(f"{args.calibration}: exists (use --overwrite)")
    _init_sim_runtime(args)
    with open_rig(args.rig) as rig:
        cal = measure_projector_response(
            rig,
            levels=args.levels,
            kind=args.model,
            azimuth_deg=args.azimuth,
            n_dark=args.dark,
            averaging=args.averaging,
            repeats=args.repeats,
        )
    cal.save(args.calibration)
    if not getattr(args, "quiet", False):
        r = cal.response
        what = (
            f"gamma {r.gamma:.4f}, black level {100 * r.black_level:.3f}%"
            if r.kind == "gamma"
            else f"table of {len(r.table)} levels, black level {100 * r.black:.3f}%"
        )
        print(
            f"wrote {args.calibration}: {what} (RMS residual {100 * cal.residual_rms:.3f}% of "
            f"white over {cal.pixels} pixels, {len(cal.levels)} levels at "
            f"{cal.azimuth_deg:g}°)"
        )
    return EXIT_OK


def _init_sim_runtime(args) -> None:
    """The simulator renders with Taichi kernels (shadows): initialize it for simulated rigs."""
    rig_text = str(args.rig)
    if rig_text.startswith("sim:") or (rig_text.endswith(".toml") and _is_simulated_file(rig_text)):
        cli_common.init_runtime(args)


class _Bar:
    """A tqdm bar on a terminal; silent with --quiet."""

    def __init__(self, quiet: bool):
        self.quiet = quiet
        self.bar = None

    def __call__(self, done: int, total: int, capture) -> None:
        if self.quiet:
            return
        if self.bar is None:
            from tqdm import tqdm

            self.bar = tqdm(
                total=total,
                desc="scan",
                unit="frame",
                leave=False,
                file=sys.stderr,
                dynamic_ncols=True,
                disable=None,
            )
        self.bar.set_postfix_str(capture.label, refresh=False)
        self.bar.update(done - self.bar.n)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None


def cmd_scan(args) -> int:
    from acquisition.capture.plan import load_plan
    from acquisition.capture.rig import open_rig
    from acquisition.capture.run import run_scan
    from acquisition.errors import ReliefscanError

    if args.resume and args.overwrite:
        raise ReliefscanError("--resume and --overwrite exclude each other")
    metadata = {}
    for item in args.meta:
        if "=" not in item:
            raise ReliefscanError(f"--meta {item!r}: expected KEY=VALUE")
        k, v = item.split("=", 1)
        metadata[k.strip()] = v
    if args.object is not None:
        metadata["object"] = args.object
    plan = load_plan(args.plan) if args.plan is not None else None
    if getattr(args, "projector_calibration", None) is not None:
        import dataclasses

        from acquisition.capture.plan import Plan

        plan = dataclasses.replace(plan or Plan(), projector_calibration=args.projector_calibration)
    from acquisition.capture.run import check_scan_folder, rig_inputs
    from acquisition.safety import Input

    inputs = rig_inputs(args.rig) + ([Input(args.plan, "plan file")] if args.plan else [])
    check_scan_folder(args.out, inputs, overwrite=args.overwrite)  # before a device moves
    quiet = getattr(args, "quiet", False)
    _init_sim_runtime(args)
    bar = _Bar(quiet)
    t = time.perf_counter()
    try:
        with open_rig(args.rig) as rig:
            result = run_scan(
                rig,
                plan,
                args.out,
                resume=args.resume,
                overwrite=args.overwrite,
                progress=bar,
                metadata=metadata or None,
                frame_format=getattr(args, "frame_format", None),
            )
    except KeyboardInterrupt:
        bar.close()
        print(
            f"reliefscan: scan interrupted; the frames captured are kept in {args.out}; "
            f"continue with: reliefscan scan --rig {args.rig} {args.out} --resume",
            file=sys.stderr,
        )
        raise
    finally:
        bar.close()
    if not quiet:
        if result.already_complete:
            print(f"{result.path}: the scan is complete already ({result.total} frames)")
        else:
            kept = f", {result.restored} kept from the interrupted run" if result.restored else ""
            print(
                f"wrote scan {result.path}: {result.total} frames ({result.captured} "
                f"captured{kept}, {time.perf_counter() - t:.1f} s)"
            )
    return EXIT_OK


def _is_simulated_file(path) -> bool:
    try:
        from acquisition.capture.rig import load_rig_file

        return "simulator" in load_rig_file(path)
    except Exception:
        return False  # open_rig reports the problem


def main(argv: list[str] | None = None) -> int:
    """``python -m scripts.cli_scan [scan] --rig RIG OUT ...``: ``reliefscan scan ...``
    (:func:`scripts.cli.main`, its exit-status contract: 0, 2 bad input, 130 Ctrl-C)."""
    return cli_common.main_as("scan", argv)


if __name__ == "__main__":
    sys.exit(main())
