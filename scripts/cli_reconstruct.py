"""``reliefscan reconstruct``, ``calibrate`` and ``photometric``: the reconstruction commands."""

from __future__ import annotations

import sys
from pathlib import Path

from scripts import cli_common


def register(sub, common) -> None:
    """Add ``reconstruct``, ``calibrate`` and ``photometric`` to ``sub``."""
    r = cli_common.add_command(
        sub,
        "reconstruct",
        common,
        cmd_reconstruct,
        help="reconstruct a scan folder",
        description="Corrections and photometric stereo on a scan folder; writes "
        "normals.png, albedo.png, mask.png and result.json into OUT.",
    )
    r.add_argument("scan", type=Path, help="scan folder (with scan.json)")
    r.add_argument("out", type=Path, help="output folder (must be empty or absent)")
    reconstruction_args(
        r,
        calibration_help="phase-to-height calibration from `reliefscan calibrate` (default: "
        "the scan's own calibration frames, else the nominal geometry)",
    )
    _overwrite_arg(r)
    cli_common.preflight_args(r)
    cli_common.recording_args(r)
    from scripts import cli_optics

    cli_optics.add_reconstruct_args(r)

    c = cli_common.add_command(
        sub,
        "calibrate",
        common,
        cmd_calibrate,
        help="phase-to-height calibration from a scan",
        description="Measure the phase-to-height constant per azimuth from a scan's "
        "flat calibration object of known height and store it for later "
        "scans on the same rig (reconstruct --calibration).",
    )
    c.add_argument("scan", type=Path, help="scan folder with calibration_fringe frames")
    c.add_argument("calibration", type=Path, help="calibration JSON to write")
    c.add_argument("--overwrite", action="store_true", help="replace an existing calibration file")
    cli_common.phase_args(c)
    c.add_argument(
        "--maps",
        action="store_true",
        help="also save the rig maps (reference-plane phase and step per azimuth and "
        "period, flat-fields) in CALIBRATION.maps/: reconstruct --calibration then "
        "reads no reference-plane or background frames of later scans",
    )

    ph = cli_common.add_command(
        sub,
        "photometric",
        common,
        cmd_photometric,
        help="photometric stereo on photographs with known light directions",
        description="Photometric stereo on a folder of photographs: the DiLiGenT "
        "layout (filenames.txt, light_directions.txt, "
        "light_intensities.txt, mask.png) or an RTI .lp light file. "
        "Writes the same layout as reconstruct.",
    )
    ph.add_argument(
        "photos", type=Path, help="DiLiGenT folder, folder with one .lp file, or a .lp file"
    )
    ph.add_argument("out", type=Path, help="output folder (must be empty or absent)")
    _shadow_fraction_arg(ph)
    cli_common.photometric_args(ph)
    _overwrite_arg(ph)
    ph.add_argument(
        "--images",
        default=None,
        metavar="LIST",
        help="the images to use, 1-based as DiLiGenT numbers them: ranges and lists, "
        "e.g. 21-96 or 1,3,5-9 (default all)",
    )
    ph.add_argument(
        "--response",
        choices=["auto", "linear", "srgb"],
        default="auto",
        help="how pixel values relate to light: linear (raw, DiLiGenT's 16-bit PNG), "
        "srgb (camera JPEG), auto: srgb for JPEG files, linear otherwise",
    )
    cli_common.preflight_args(ph)
    cli_common.recording_args(ph, spawn=False)


def reconstruction_args(p, calibration_help: str) -> None:
    """Add the options :func:`reconstruct_config` reads (but the camera optics' of
    :func:`scripts.cli_optics.add_reconstruct_args`) and ``--calibration``: reconstruct's and
    batch's (``calibration_help``: which scans the calibration applies to)."""
    _shadow_fraction_arg(p)
    p.add_argument(
        "--flatfield-sigma",
        type=cli_common.NON_NEGATIVE,
        default=2.0,
        help="Gaussian σ in pixels smoothing the white background (default 2; 0 = off)",
    )
    cli_common.photometric_args(p)
    p.add_argument(
        "--fusion",
        choices=["lsq", "paper", "sor"],
        default="lsq",
        help="fusion: weighted least squares solved by multigrid CG (default), the "
        "paper's sweep of Eq. 9-15, or red-black SOR on the paper's energy",
    )
    cli_common.phase_args(p)
    p.add_argument("--calibration", type=Path, default=None, help=calibration_help)
    p.add_argument(
        "--light-geometry",
        choices=["measured", "nominal"],
        default="measured",
        help="light directions of photometric stereo: measured from the scan "
        "(azimuths from the reference-plane fringes, the polar angle from the "
        "calibration constants; default) or the manifest's nominal ones",
    )
    p.add_argument(
        "--no-object-visit",
        action="store_true",
        help="do not measure the object visit's azimuths from the per-azimuth "
        "heights' relative tilts (the stage's repeatability since the "
        "reference-plane visit) nor remove those tilts from the heights",
    )
    p.add_argument(
        "--azimuth-tolerance",
        type=float,
        default=0.1,
        metavar="DEG",
        help="warn when a measured azimuth differs from the manifest's by more (default 0.1°)",
    )
    p.add_argument(
        "--polar-tolerance",
        type=float,
        default=0.2,
        metavar="DEG",
        help="warn when the measured polar angle differs from the manifest's by "
        "more (default 0.2°)",
    )


def _shadow_fraction_arg(p) -> None:
    """Add ``--shadow-fraction`` (reconstruct and photometric share it)."""
    p.add_argument(
        "--shadow-fraction",
        type=cli_common.FRACTION,
        default=0.1,
        help="drop observations below this fraction of the pixel's brightest (default 0.1)",
    )


def _overwrite_arg(p) -> None:
    """Add ``--overwrite`` of a command writing an output folder."""
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="replace an existing output folder (only one reliefscan wrote)",
    )


def _run_into_output(args, inputs, preflight, run):
    """Check OUT, start the runtime and call ``run`` with a progress bar and recorder.

    Parameters
    ----------
    args : argparse.Namespace
        The command's options (``out``, ``overwrite``, ``quiet`` and the recording ones).
    inputs : list
        The paths OUT and the recording file must keep clear of.
    preflight : callable
        Called with no arguments after the output checks, before the runtime starts
        (the memory estimate).
    run : callable
        ``run(progress, recorder)``: the reconstruction itself.

    Returns
    -------
    object
        What ``run`` returned; the recording is kept only when it returned.
    """
    from acquisition import safety
    from acquisition.reconstruction.pipeline import OUTPUT_KINDS

    safety.check_output(args.out, inputs, kinds=OUTPUT_KINDS, overwrite=args.overwrite)
    cli_common.check_rrd(args, inputs)
    preflight()
    cli_common.init_runtime(args)
    prog = cli_common.Progress(args.quiet)
    recorder = cli_common.recorder(args)
    ok = False
    try:
        result = run(prog, recorder)
        ok = True
    finally:
        prog.close()
        cli_common.finish_recording(args, recorder, ok)
    return result


def structured_config(args):
    """The StructuredLightConfig of the phase options (``--phase-estimator`` and the rest)."""
    from acquisition.reconstruction.structured_light import StructuredLightConfig

    return StructuredLightConfig(
        estimator=args.phase_estimator,
        compensation=not args.no_phase_compensation,
        coarse_fallback_levels=args.coarse_fallback,
    )


def photometric_config(args):
    """The PhotometricConfig of the photometric options (reconstruct's and photometric's)."""
    from acquisition.reconstruction.pipeline import PhotometricConfig

    return PhotometricConfig(
        shadow_fraction=args.shadow_fraction, model=args.model, ward_mode=args.ward_mode
    )


def reconstruct_config(args):
    """The ReconstructConfig of reconstruct's options (batch maps its options through it too)."""
    from acquisition.reconstruction.corrections import CorrectionConfig
    from acquisition.reconstruction.geometry import LightGeometryConfig
    from acquisition.reconstruction.pipeline import FusionConfig, ReconstructConfig
    from scripts import cli_optics

    return ReconstructConfig(
        corrections=CorrectionConfig(
            flatfield_sigma_px=args.flatfield_sigma, **cli_optics.correction_options(args)
        ),
        photometric=photometric_config(args),
        structured=structured_config(args),
        fusion=FusionConfig(method=args.fusion),
        light_geometry=LightGeometryConfig(
            use_measured=args.light_geometry == "measured",
            azimuth_tolerance_deg=args.azimuth_tolerance,
            polar_tolerance_deg=args.polar_tolerance,
            object_visit=not args.no_object_visit,
        ),
    )


def cmd_reconstruct(args) -> int:
    from acquisition.reconstruction.pipeline import reconstruct
    from scripts import cli_optics

    cfg = reconstruct_config(args)
    from acquisition import safety
    from acquisition.reconstruction.calibration import load_calibration
    from acquisition.reconstruction.preflight import check_reconstruct_memory
    from acquisition.scan import load_scan

    scan = load_scan(args.scan)  # validate before the (slow) runtime start
    calibration = load_calibration(args.calibration) if args.calibration else None
    inputs = safety.scan_inputs(scan) + safety.calibration_inputs(args.calibration, calibration)
    inputs += cli_optics.camera_psf_inputs(args)
    rec = _run_into_output(
        args,
        inputs,
        lambda: check_reconstruct_memory(scan, args.max_memory),
        lambda prog, recorder: reconstruct(
            scan,
            args.out,
            cfg,
            overwrite=args.overwrite,
            calibration=calibration,
            progress=prog,
            recorder=recorder,
            max_memory=args.max_memory,
            allow_partial=args.allow_partial,
        ),
    )
    for w in rec.result.get("warnings", ()):  # e.g. the light geometry measured off the manifest's
        print(f"reliefscan: warning: {w}", file=sys.stderr)
    if not args.quiet:
        r = rec.result
        p = r["photometric"]
        line = (
            f"wrote {args.out}: {' '.join(r['outputs'])} (valid {100 * p['valid_fraction']:.1f}%, "
            f"median albedo {p['albedo']['median']:.3f}"
        )
        if r.get("structured_light"):
            sl = r["structured_light"]
            line += (
                f", structured-light holes {100 * sl['hole_fraction']:.2f}% "
                f"[calibration: {sl['calibration_source']}]"
            )
        print(line + f", {r['timings_s']['total']:.2f} s)")
    return cli_common.EXIT_OK


def cmd_calibrate(args) -> int:
    from acquisition.reconstruction.corrections import Corrector
    from acquisition.reconstruction.rig_maps import calibrate
    from acquisition.scan import load_scan

    scan = load_scan(args.scan)
    from acquisition import safety

    inputs = safety.scan_inputs(scan)
    safety.check_file_output(args.calibration, inputs, what="calibration file")
    if args.calibration.exists():
        if not args.overwrite:
            raise safety.OutputSafetyError(args.calibration, "exists (use --overwrite)")
        from acquisition.reconstruction.calibration import CALIBRATION_FORMAT

        if safety.json_object(args.calibration).get("format") != CALIBRATION_FORMAT:
            raise safety.OutputSafetyError(
                args.calibration,
                f"exists and is not a reliefscan calibration (format "
                f"{CALIBRATION_FORMAT!r}); --overwrite replaces only a "
                "calibration file: remove it yourself or choose another name",
            )
    if args.maps:
        maps = args.calibration.parent / f"{args.calibration.stem}.maps"
        safety.check_output(maps, inputs, kinds=("rig-maps",), overwrite=args.overwrite)
    cli_common.init_runtime(args)
    prog = cli_common.Progress(args.quiet)
    # one corrector (its dark frame, flat-fields and reader threads) for both steps
    sc = structured_config(args)
    with Corrector(scan) as corrector:
        try:
            cal = calibrate(scan, corrector, sc, progress=prog)
            if args.maps:
                from acquisition.reconstruction.rig_maps import save_rig_maps

                cal = save_rig_maps(
                    scan, corrector, cal, args.calibration, progress=prog, config=sc
                )
        finally:
            prog.close()
    if not args.maps:
        cal.save(args.calibration)
    if not args.quiet:
        if args.maps:
            print(f"wrote the rig maps (reference-plane phases, flat-fields) to {maps}")
        worst = max(cal.azimuths, key=lambda a: abs(a.relative_difference))
        print(
            f"wrote {args.calibration}: {len(cal.azimuths)} azimuths, known height "
            f"{cal.known_height_mm} mm, finest period {cal.finest_period_mm} mm; calibrated vs "
            f"geometric constant differ by at most {100 * abs(worst.relative_difference):.3f}% "
            f"(azimuth {worst.azimuth_deg:g}°)"
        )
    return cli_common.EXIT_OK


def cmd_photometric(args) -> int:
    from acquisition.reconstruction.pipeline import ReconstructConfig, reconstruct_photos

    cfg = ReconstructConfig(photometric=photometric_config(args))
    from acquisition.reconstruction.preflight import check_photometric_memory
    from acquisition.scan.photos import photo_inputs

    rec = _run_into_output(
        args,
        photo_inputs(args.photos),
        lambda: check_photometric_memory(args.photos, args.images, args.max_memory),
        lambda prog, recorder: reconstruct_photos(
            args.photos,
            args.out,
            cfg,
            overwrite=args.overwrite,
            progress=prog,
            recorder=recorder,
            images=args.images,
            response=args.response,
            max_memory=args.max_memory,
            allow_partial=args.allow_partial,
        ),
    )
    if not args.quiet:
        p = rec.result["photometric"]
        extra = " rejected.png" if p.get("robust") else ""
        print(
            f"wrote {args.out}: normals.png albedo.png mask.png confidence.png{extra} result.json "
            f"({rec.result['photos']['images']} images, valid {100 * p['valid_fraction_of_mask']:.1f}% "
            f"of the mask, {rec.result['timings_s']['total']:.2f} s)"
        )
        robust = p.get("robust")
        if robust and robust["rejected_observations"]:
            # which photographs the robust fit distrusted most (their 1-based numbers)
            counts = robust["per_light_rejected"]
            numbers = rec.result["photos"]["image_numbers"]
            worst = sorted(range(len(counts)), key=lambda k: -counts[k])[:3]
            print(
                "most rejected photos: "
                + ", ".join(f"#{numbers[k]} ({counts[k]} px)" for k in worst)
            )
    return cli_common.EXIT_OK
