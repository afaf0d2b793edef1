"""``reliefscan simulate``: a scan (format v1) of a built-in target with the paper's rig."""

from __future__ import annotations

import time
from pathlib import Path

from scripts import cli_common


def register(sub, common) -> None:
    """Add ``simulate`` to ``sub`` (``common``: the shared options' parent parser)."""
    from acquisition.simulator import TARGETS

    s = cli_common.add_command(
        sub,
        "simulate",
        common,
        cmd_simulate,
        help="render a simulated scan of a built-in target",
        description="Render a scan (format v1) of a built-in target with the paper's "
        "rig, and its ground truth in SCAN/truth.",
    )
    s.add_argument("target", choices=list(TARGETS))
    s.add_argument("scan", type=Path, help="output scan folder")
    s.add_argument(
        "--pitch",
        type=cli_common.POSITIVE,
        default=None,
        help="pixel pitch on the object in mm (default 0.0268; coarser renders faster)",
    )
    s.add_argument(
        "--azimuths",
        type=cli_common.number(int, low=3, what="an integer >= 3"),
        default=None,
        help="number of azimuths (default 12)",
    )
    s.add_argument(
        "--gamma",
        type=cli_common.POSITIVE,
        default=None,
        help="camera response gamma (recorded in the manifest; default linear)",
    )
    s.add_argument(
        "--noise",
        type=cli_common.NON_NEGATIVE,
        default=None,
        help="Gaussian noise σ as a fraction of full scale (default 0.005)",
    )
    s.add_argument("--no-fringes", action="store_true", help="skip structured-light frames")
    s.add_argument("--no-color", action="store_true", help="skip red/green/blue frames")
    s.add_argument("--no-shadows", action="store_true", help="disable cast shadows")
    s.add_argument("--seed", type=int, default=0, help="noise seed (default 0)")
    s.add_argument(
        "--shape",
        type=cli_common.shape_arg,
        default=None,
        metavar="ROWSxCOLS",
        help="camera frame in pixels (default: the target with a 2 mm margin)",
    )
    s.add_argument(
        "--tablet-size",
        type=cli_common.size_arg,
        default=None,
        metavar="WxH",
        help="tablet width x height in mm (default 24x16)",
    )
    s.add_argument(
        "--periods",
        type=cli_common.number(int, low=1, high=12, what="an integer 1-12"),
        default=None,
        help="number of doubled fringe periods (default: enough for the target's depth)",
    )
    s.add_argument("--overwrite", action="store_true", help="replace an existing scan folder")
    s.add_argument(
        "--frame-format",
        choices=["tiff", "png"],
        default="tiff",
        help="frame files: uncompressed TIFF (default; read by memory-mapping, "
        "nothing decoded) or PNG (smaller, decoded when read)",
    )
    rf = s.add_argument_group(
        "rig fidelity",
        "what real rigs add (the true values go to SCAN/truth/result.json; the "
        "manifest keeps the nominal geometry).  Each option overrides the profile.",
    )
    rf.add_argument(
        "--rig-profile",
        choices=["ideal", "realistic"],
        default="ideal",
        help="ideal: the paper's rig as always simulated (default); realistic: "
        "projector gamma 2.2 with a 2%% black level, camera PSF σ 0.7 px, stage "
        "azimuth offsets N(0, 0.2°) repeatable + 0.02° per visit, polar +0.5°, "
        "a 5 mm slanted-edge square printed on the calibration plate",
    )
    rf.add_argument(
        "--projector-gamma",
        type=float,
        default=None,
        metavar="GAMMA",
        help="projector response R(v) = b + (1-b) v^GAMMA on every pattern (typical 1.8-2.6)",
    )
    rf.add_argument(
        "--projector-black",
        type=float,
        default=None,
        metavar="B",
        help="projector black level b relative to white (default 0.02)",
    )
    rf.add_argument(
        "--psf",
        choices=["gaussian", "airy"],
        default=None,
        help="camera optics point-spread shape (default gaussian)",
    )
    rf.add_argument(
        "--psf-sigma",
        type=float,
        default=None,
        metavar="PX",
        help="camera optics point spread σ in camera pixels (typical 0.3-1; 0 = off)",
    )
    rf.add_argument(
        "--stage-zero-offset",
        type=float,
        default=None,
        metavar="DEG",
        help="stage azimuth error common to every position, degrees",
    )
    rf.add_argument(
        "--stage-offset-sigma",
        type=float,
        default=None,
        metavar="DEG",
        help="std of the repeatable per-position stage azimuth error, degrees",
    )
    rf.add_argument(
        "--stage-repeatability",
        type=float,
        default=None,
        metavar="DEG",
        help="std of the random stage azimuth error per visit, degrees",
    )
    rf.add_argument(
        "--polar-error",
        type=float,
        default=None,
        metavar="DEG",
        help="true polar angle minus the nominal 35.8°, degrees",
    )
    rf.add_argument(
        "--lens-k1",
        type=float,
        default=None,
        metavar="PER_MM2",
        help="radial lens distortion k1 in mm^-2: radius r imaged at r(1 + k1 r^2) "
        "(5e-6: 0.15 %% at the corner of a 28 x 20 mm field; default 0)",
    )
    rf.add_argument(
        "--interreflection",
        type=float,
        default=None,
        metavar="MM",
        help="one diffuse bounce between facing surfaces up to MM apart (a groove's "
        "walls; e.g. 1); default off",
    )
    rf.add_argument(
        "--plate-edge-target",
        type=float,
        default=None,
        metavar="MM",
        help="side of a dark square printed on the calibration plate, its edges 5° "
        "off the pixel axes, for the camera PSF measured from the scan "
        "(realistic: 5 mm; 0 = a bare plate)",
    )


def cmd_simulate(args) -> int:
    from acquisition.simulator import quick_config, simulate

    options = {
        "n_azimuths": args.azimuths,
        "gamma": args.gamma,
        "noise_sigma": args.noise,
        "image_shape": args.shape,
        "tablet_size_mm": args.tablet_size,
        "n_periods": args.periods,
        # rig fidelity (issue 13): over the --rig-profile
        "projector_gamma": args.projector_gamma,
        "fringe_black": args.projector_black,
        "psf": args.psf,
        "psf_sigma_px": args.psf_sigma,
        "stage_zero_offset_deg": args.stage_zero_offset,
        "stage_offset_sigma_deg": args.stage_offset_sigma,
        "stage_repeatability_deg": args.stage_repeatability,
        "polar_error_deg": args.polar_error,
        "plate_edge_target_mm": args.plate_edge_target,
        "lens_k1_per_mm2": args.lens_k1,
        "interreflection_radius_mm": args.interreflection,
    }
    overrides = {key: val for key, val in options.items() if val is not None}
    for flag, key in (
        (args.no_fringes, "fringes"),
        (args.no_color, "color"),
        (args.no_shadows, "shadows"),
    ):
        if flag:
            overrides[key] = False
    overrides["seed"] = args.seed
    cfg = quick_config(args.target, args.pitch, profile=args.rig_profile, **overrides)
    from acquisition import safety

    safety.check_output(args.scan, kinds=("simulated-scan",), overwrite=args.overwrite)
    cli_common.init_runtime(args)
    prog = cli_common.Progress(args.quiet)
    t = time.perf_counter()
    try:
        path = simulate(
            args.scan,
            cfg,
            overwrite=args.overwrite,
            frame_format=args.frame_format,
            progress=lambda d, n, role: prog("simulate", d, n),
        )
    finally:
        prog.close()
    if not args.quiet:
        print(
            f"wrote simulated {args.target} scan to {path} "
            f"({time.perf_counter() - t:.1f} s); truth in {path / 'truth'}"
        )
    return cli_common.EXIT_OK
