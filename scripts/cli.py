"""``reliefscan`` command line: a thin layer over the acquisition/kernels API.

Exit status: 0 success, 2 bad input or usage (one-line reason on stderr),
1 unexpected internal error.  ``--debug`` shows tracebacks.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

# Taichi prints a banner on import and may look for a newer version; a lab's
# scripts want neither.
os.environ.setdefault("ENABLE_TAICHI_HEADER_PRINT", "0")
os.environ.setdefault("TI_SKIP_VERSION_CHECK", "ON")

EXIT_OK, EXIT_INTERNAL, EXIT_INPUT = 0, 1, 2


class _Progress:
    """tqdm bars per stage on a terminal (or when forced), silent with --quiet."""

    def __init__(self, quiet: bool):
        self.quiet = quiet
        self.bar = None
        self.desc = None

    def __call__(self, desc: str, done: int, total: int):
        if self.quiet:
            return
        from tqdm import tqdm
        if self.bar is None or desc != self.desc:
            self.close()
            # disable=None: bars on a terminal only, no spam in a lab's log files
            self.bar = tqdm(total=total, desc=desc, unit="frame" if total > 1 else "step",
                            leave=False, file=sys.stderr, dynamic_ncols=True, disable=None)
            self.desc = desc
        self.bar.update(done - self.bar.n)

    def close(self):
        if self.bar is not None:
            self.bar.close()
            self.bar = None


def _init_runtime(args):
    from kernels import runtime
    runtime.init(args.arch, cache_dir=args.cache_dir, debug=False)


def _recorder(args):
    """The Rerun recorder of --rrd / --rerun-spawn, or None (recording off).

    The recording is written under a temporary name beside OUT (so that ``--rrd OUT/rec.rrd``
    works although OUT must be empty) and moved into place by :func:`_finish_recording`
    only when the command succeeded; a failed run leaves no half recording.
    """
    rrd, spawn = getattr(args, "rrd", None), getattr(args, "rerun_spawn", False)
    if rrd is None and not spawn:
        return None
    from acquisition.recording import Recorder
    name = str(getattr(args, "scan", None) or getattr(args, "photos", ""))
    if rrd is None:
        return Recorder.spawn(name)
    out = Path(args.out).resolve()
    final = Path(rrd).resolve()
    where = out.parent if out in final.parents or final == out else final.parent
    where.mkdir(parents=True, exist_ok=True)
    args._rrd_tmp = where / f".{final.name}.{os.getpid()}.partial"
    args._rrd_final = final
    return Recorder.to_file(args._rrd_tmp, recording_name=name, spawn=spawn)


def _finish_recording(args, recorder, ok: bool) -> None:
    if recorder is None:
        return
    recorder.close()
    tmp = getattr(args, "_rrd_tmp", None)
    if tmp is None:
        return
    if ok:
        args._rrd_final.parent.mkdir(parents=True, exist_ok=True)
        os.replace(tmp, args._rrd_final)
    else:
        Path(tmp).unlink(missing_ok=True)


def _recording_args(p: argparse.ArgumentParser, spawn: bool = True) -> None:
    p.add_argument("--rrd", type=Path, default=None, metavar="FILE",
                   help="record the stages' images, maps, mesh and convergence series into a "
                        "Rerun .rrd file (needs reliefscan[rerun])")
    if spawn:
        p.add_argument("--rerun-spawn", action="store_true",
                       help="stream the same recording to a spawned Rerun viewer (best effort)")


def _float_list(text: str) -> list[float]:
    return [float(v) for v in text.split(",") if v.strip()]


# --- commands -------------------------------------------------------------------------

def _shape_arg(text: str) -> tuple[int, int]:
    try:
        rows, cols = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected ROWSxCOLS, e.g. 2048x2448, got {text!r}") from None
    if rows < 8 or cols < 8:
        raise argparse.ArgumentTypeError(f"a frame of at least 8x8 pixels, got {text!r}")
    return rows, cols


def _size_arg(text: str) -> tuple[float, float]:
    try:
        w, h = (float(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT in mm, e.g. 56x44, got {text!r}") from None
    if not (w > 0 and h > 0):
        raise argparse.ArgumentTypeError(f"sizes must be positive, got {text!r}")
    return w, h


def cmd_simulate(args) -> int:
    from acquisition.simulator import quick_config, simulate
    options = {"n_azimuths": args.azimuths, "gamma": args.gamma, "noise_sigma": args.noise,
               "image_shape": args.shape, "tablet_size_mm": args.tablet_size,
               "n_periods": args.periods}
    overrides = {key: val for key, val in options.items() if val is not None}
    for flag, key in ((args.no_fringes, "fringes"), (args.no_color, "color"),
                      (args.no_shadows, "shadows")):
        if flag:
            overrides[key] = False
    overrides["seed"] = args.seed
    cfg = quick_config(args.target, args.pitch, **overrides)
    _init_runtime(args)
    prog = _Progress(args.quiet)
    t = time.perf_counter()
    try:
        path = simulate(args.scan, cfg, overwrite=args.overwrite,
                        progress=lambda d, n, role: prog("simulate", d, n))
    finally:
        prog.close()
    if not args.quiet:
        print(f"wrote simulated {args.target} scan to {path} "
              f"({time.perf_counter() - t:.1f} s); truth in {path / 'truth'}")
    return EXIT_OK


def cmd_reconstruct(args) -> int:
    from acquisition.pipeline import FusionConfig, ReconstructConfig, PhotometricConfig, reconstruct
    from acquisition.corrections import CorrectionConfig
    cfg = ReconstructConfig(
        corrections=CorrectionConfig(flatfield_sigma_px=args.flatfield_sigma),
        photometric=PhotometricConfig(shadow_fraction=args.shadow_fraction, model=args.model,
                                      ward_mode=args.ward_mode),
        fusion=FusionConfig(method=args.fusion))
    from acquisition.calibration import load_calibration
    from acquisition.scanformat import load_scan
    scan = load_scan(args.scan)  # validate before the (slow) runtime start
    calibration = load_calibration(args.calibration) if args.calibration else None
    _init_runtime(args)
    prog = _Progress(args.quiet)
    recorder = _recorder(args)
    ok = False
    try:
        rec = reconstruct(scan, args.out, cfg, overwrite=args.overwrite, calibration=calibration,
                          progress=prog, recorder=recorder)
        ok = True
    finally:
        prog.close()
        _finish_recording(args, recorder, ok)
    if not args.quiet:
        r = rec.result
        p = r["photometric"]
        line = (f"wrote {args.out}: {' '.join(r['outputs'])} (valid {100 * p['valid_fraction']:.1f}%, "
                f"median albedo {p['albedo']['median']:.3f}")
        if r.get("structured_light"):
            sl = r["structured_light"]
            line += (f", structured-light holes {100 * sl['hole_fraction']:.2f}% "
                     f"[calibration: {sl['calibration_source']}]")
        print(line + f", {r['timings_s']['total']:.2f} s)")
    return EXIT_OK


def cmd_calibrate(args) -> int:
    from acquisition.corrections import Corrector
    from acquisition.scanformat import load_scan
    from acquisition.structured import calibrate
    scan = load_scan(args.scan)
    if args.calibration.exists() and not args.overwrite:
        from acquisition.errors import ReliefscanError
        raise ReliefscanError(f"{args.calibration}: exists (use --overwrite)")
    _init_runtime(args)
    prog = _Progress(args.quiet)
    # one corrector (its dark frame, flat-fields and reader threads) for both steps
    with Corrector(scan) as corrector:
        try:
            cal = calibrate(scan, corrector, progress=prog)
            if args.maps:
                from acquisition.structured import save_rig_maps
                cal = save_rig_maps(scan, corrector, cal, args.calibration, progress=prog)
        finally:
            prog.close()
    if not args.maps:
        cal.save(args.calibration)
    if not args.quiet:
        if args.maps:
            print(f"wrote the rig maps (reference-plane phases, flat-fields) to "
                  f"{args.calibration.parent / (args.calibration.stem + '.maps')}")
        worst = max(cal.azimuths, key=lambda a: abs(a.relative_difference))
        print(f"wrote {args.calibration}: {len(cal.azimuths)} azimuths, known height "
              f"{cal.known_height_mm} mm, finest period {cal.finest_period_mm} mm; calibrated vs "
              f"geometric constant differ by at most {100 * abs(worst.relative_difference):.3f}% "
              f"(azimuth {worst.azimuth_deg:g}°)")
    return EXIT_OK


def cmd_photometric(args) -> int:
    from acquisition.pipeline import ReconstructConfig, PhotometricConfig, reconstruct_photos
    cfg = ReconstructConfig(photometric=PhotometricConfig(shadow_fraction=args.shadow_fraction,
                                                          model=args.model, ward_mode=args.ward_mode))
    _init_runtime(args)
    prog = _Progress(args.quiet)
    recorder = _recorder(args)
    ok = False
    try:
        rec = reconstruct_photos(args.photos, args.out, cfg, overwrite=args.overwrite, progress=prog,
                                 recorder=recorder)
        ok = True
    finally:
        prog.close()
        _finish_recording(args, recorder, ok)
    if not args.quiet:
        p = rec.result["photometric"]
        print(f"wrote {args.out}: normals.png albedo.png mask.png result.json "
              f"({rec.result['photos']['images']} images, valid {100 * p['valid_fraction_of_mask']:.1f}% "
              f"of the mask, {rec.result['timings_s']['total']:.2f} s)")
    return EXIT_OK


def cmd_render(args) -> int:
    from acquisition.render import render_output
    path = render_output(args.out, azimuth_deg=args.azimuth, elevation_deg=args.elevation,
                         raking=args.raking, ambient=args.ambient, shadows=not args.no_shadows,
                         png16=args.png16, output=args.output)
    if not args.quiet:
        print(f"wrote {path}")
    return EXIT_OK


def cmd_export(args) -> int:
    from acquisition.render import export_mesh
    path = export_mesh(args.out, args.mesh, step=args.step)
    if not args.quiet:
        print(f"wrote {path}")
    return EXIT_OK


def cmd_validate(args) -> int:
    from acquisition.scanformat import load_scan
    scan = load_scan(args.scan)
    if args.deep:
        scan.verify()
    g = scan.geometry
    roles = {}
    for f in scan.frames:
        roles[f.role] = roles.get(f.role, 0) + 1
    if args.json:
        print(json.dumps({"valid": True, "frames": len(scan.frames), "roles": roles}))
    else:
        print(f"{scan.path}: valid scan v1, {len(scan.frames)} frames, {g.width}x{g.height} px at "
              f"{g.pixel_pitch_mm * 1000:.1f} µm, θ={g.polar_angle_deg}°, {len(g.azimuths_deg)} azimuths")
        for r, n in sorted(roles.items()):
            print(f"  {r:20s} {n}")
    return EXIT_OK


def _print_regions(title: str, regions: dict) -> None:
    print(f"{title:16s} {'valid':>7s} {'mean°':>8s} {'median°':>8s} {'std°':>8s} {'p95°':>8s}")
    for name, r in regions.items():
        s = r["normals_deg"]
        if s["count"] == 0:
            print(f"  {name:14s} {100 * r['valid_fraction']:6.1f}%  (no pixels)")
            continue
        print(f"  {name:14s} {100 * r['valid_fraction']:6.1f}% {s['mean']:8.3f} {s['median']:8.3f} "
              f"{s['std']:8.3f} {s['p95']:8.3f}")


def cmd_evaluate(args) -> int:
    from acquisition.evaluation import evaluate
    report_dir = None
    if not args.no_report:
        report_dir = args.report or (args.out / "evaluation" if args.out.is_dir() else None)
    report = evaluate(args.out, args.truth, report_dir=report_dir)
    if args.json:
        from acquisition.outputs import json_safe
        print(json.dumps(json_safe(report), indent=2))
        return EXIT_OK
    print(format_evaluation(report))
    return EXIT_OK


def _um(v) -> str:
    import math
    return "—" if v is None or not math.isfinite(v) else f"{1000 * v:.2f} µm"


def format_evaluation(report: dict) -> str:
    """The human-readable summary of an evaluation report (``reliefscan evaluate``)."""
    import io
    from contextlib import redirect_stdout
    buf = io.StringIO()
    with redirect_stdout(buf):
        if report.get("object_kind") == "photographs":
            s = report["normals_deg"]
            print(f"normals vs Normal_gt over the mask ({report['mask_pixels']} px, valid "
                  f"{100 * report['valid_fraction']:.1f}%): mean {report['mean_deg']:.3f}°, median "
                  f"{s['median']:.3f}°, std {s['std']:.3f}°")
        for title, key in (("normals.png", "regions"), ("normals_photometric.png", "regions_photometric")):
            if key in report:
                _print_regions(title, report[key])
        for name, h in report.get("heights", {}).items():
            o = h.get("object", {})
            if o.get("count"):
                print(f"{name}: object |dev| mean {_um(o['mean_abs_mm'])}, std {_um(o['std_mm'])}, "
                      f"rms {_um(o['rms_mm'])}, 98% within {_um(o['p98_abs_mm'])}, "
                      f"{100 * o['within_0.2mm']:.2f}% within 0.2 mm, holes on object "
                      f"{100 * h['hole_fraction_object']:.2f}%")
        sph = report.get("sphere")
        if sph:
            print(f"sphere {sph['diameter_mm']} mm, top half, top set equal to the measured top:")
            for key in ("structured_light", "final"):
                if key in sph:
                    d, f = sph[key]["deviation"], sph[key]["fit"]
                    print(f"  {key:16s} |dev| mean {_um(d['mean_abs_mm'])}, std {_um(d['std_mm'])}, "
                          f"98th pct {_um(d['p98_abs_mm'])}, {100 * d['within_0.2mm']:.2f}% within 0.2 mm "
                          f"(centre off by {_um(f['center_offset_mm'])}, holes "
                          f"{100 * sph[key]['hole_fraction']:.2f}%)")
            s = sph["normals_top_half"]["normals_deg"]
            if s.get("count"):
                print(f"  final normals    mean {s['mean']:.3f}°, std {s['std']:.3f}°, median "
                      f"{s['median']:.3f}°, p98 {s['p98']:.3f}° (valid "
                      f"{100 * sph['normals_top_half']['valid_fraction']:.1f}%)")
        for key, b in report.get("block", {}).items():
            if "std_mm" in b:
                print(f"block {key}: central {b['region_mm'][0]:.2f} × {b['region_mm'][1]:.2f} mm mean "
                      f"{b['mean_mm']:.4f} mm (true {b['true_mm']}), std {_um(b['std_mm'])} "
                      f"(about the best plane {_um(b['std_detrended_mm'])})")
        tab = report.get("tablet")
        if tab:
            rms = ", ".join(f"{k} {_um(v)}" for k, v in tab["rms_mm"].items())
            print(f"tablet RMS height error: {rms}")
            summ = tab["wedge_summary"]
            for col, v in summ.items():
                if isinstance(v, dict):
                    print(f"  wedge depth {col[:-3]:16s} mean |·| {_um(v['mean_abs'])}, max |·| "
                          f"{_um(v['max_abs'])}, mean {_um(v['mean_signed'])} over {v['count']} wedges")
        if "albedo" in report:
            a = report["albedo"]
            print(f"albedo: median {a['median']:.4f} vs truth {a['truth_median']:.4f} "
                  f"(median relative error {100 * a['median_relative_error']:+.2f}%)")
        for key, path in report.get("files", {}).items():
            print(f"wrote {path}")
    return buf.getvalue().rstrip("\n")


def cmd_paper(args) -> int:
    from acquisition.imageio import write_bytes_atomic, write_json_atomic
    from acquisition.outputs import json_safe
    from acquisition.paper import markdown_table, run_paper
    _init_runtime(args)
    say = (lambda line: None) if args.quiet else (lambda line: print(line, file=sys.stderr, flush=True))
    targets = [t.strip() for t in args.targets.split(",") if t.strip()]
    report = run_paper(args.work_dir, targets=targets, pitch_mm=args.pitch, seed=args.seed,
                       keep=args.work_dir is not None, message=say)
    table = markdown_table(report)
    if args.json:
        write_json_atomic(args.json, json_safe(report))
    if args.markdown:
        write_bytes_atomic(args.markdown, (table + "\n").encode())
    print(table)
    for path in (args.json, args.markdown):
        if path:
            say(f"wrote {path}")
    return EXIT_OK


# --- parser ---------------------------------------------------------------------------

def _photometric_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--model", choices=["ward", "lambertian"], default="ward",
                   help="photometric model: Lambertian start then Ward BRDF (default), or Lambertian only")
    p.add_argument("--ward-mode", choices=["per_pixel", "global"], default="per_pixel",
                   help="per_pixel: per-pixel diffuse coefficient with a global lobe (default); "
                        "global: one (rho_L, rho_s, beta) over the object, as the paper")


def build_parser() -> argparse.ArgumentParser:
    from acquisition import __version__
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--arch", choices=["cpu", "cuda", "vulkan", "auto"], default=None,
                        help="Taichi backend (default: $RELIEFSCAN_ARCH or cpu)")
    common.add_argument("--cache-dir", default=None,
                        help="Taichi offline kernel cache folder (default: $RELIEFSCAN_CACHE_DIR "
                             "or ~/.cache/reliefscan/taichi)")
    common.add_argument("--debug", action="store_true", help="show tracebacks on errors")
    common.add_argument("-q", "--quiet", action="store_true", help="no progress bars or summary")

    p = argparse.ArgumentParser(
        prog="reliefscan",
        description="Non-laser 3D relief scanner: photometric stereo + structured light "
                    "(Hahn, Baldwin & Duncan, Applied Optics 2007).")
    p.add_argument("--version", action="version", version=f"reliefscan {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", required=True)

    s = sub.add_parser("simulate", parents=[common], help="render a simulated scan of a built-in target",
                       description="Render a scan (format v1) of a built-in target with the paper's "
                                   "rig, and its ground truth in SCAN/truth.")
    s.add_argument("target", choices=["mouseball", "ballbearing", "flat", "tablet"])
    s.add_argument("scan", type=Path, help="output scan folder")
    s.add_argument("--pitch", type=float, default=None,
                   help="pixel pitch on the object in mm (default 0.0268; coarser renders faster)")
    s.add_argument("--azimuths", type=int, default=None, help="number of azimuths (default 12)")
    s.add_argument("--gamma", type=float, default=None,
                   help="camera response gamma (recorded in the manifest; default linear)")
    s.add_argument("--noise", type=float, default=None,
                   help="Gaussian noise σ as a fraction of full scale (default 0.005)")
    s.add_argument("--no-fringes", action="store_true", help="skip structured-light frames")
    s.add_argument("--no-color", action="store_true", help="skip red/green/blue frames")
    s.add_argument("--no-shadows", action="store_true", help="disable cast shadows")
    s.add_argument("--seed", type=int, default=0, help="noise seed (default 0)")
    s.add_argument("--shape", type=_shape_arg, default=None, metavar="ROWSxCOLS",
                   help="camera frame in pixels (default: the target with a 2 mm margin)")
    s.add_argument("--tablet-size", type=_size_arg, default=None, metavar="WxH",
                   help="tablet width x height in mm (default 24x16)")
    s.add_argument("--periods", type=int, default=None,
                   help="number of doubled fringe periods (default: enough for the target's depth)")
    s.add_argument("--overwrite", action="store_true", help="replace an existing scan folder")
    s.set_defaults(func=cmd_simulate)

    r = sub.add_parser("reconstruct", parents=[common], help="reconstruct a scan folder",
                       description="Corrections and photometric stereo on a scan folder; writes "
                                   "normals.png, albedo.png, mask.png and result.json into OUT.")
    r.add_argument("scan", type=Path, help="scan folder (with scan.json)")
    r.add_argument("out", type=Path, help="output folder (must be empty or absent)")
    r.add_argument("--shadow-fraction", type=float, default=0.1,
                   help="drop observations below this fraction of the pixel's brightest (default 0.1)")
    r.add_argument("--flatfield-sigma", type=float, default=2.0,
                   help="Gaussian σ in pixels smoothing the white background (default 2; 0 = off)")
    _photometric_args(r)
    r.add_argument("--fusion", choices=["lsq", "paper", "sor"], default="lsq",
                   help="fusion: weighted least squares solved by multigrid CG (default), the "
                        "paper's sweep of Eq. 9-15, or red-black SOR on the paper's energy")
    r.add_argument("--calibration", type=Path, default=None,
                   help="phase-to-height calibration from `reliefscan calibrate` (default: the "
                        "scan's own calibration frames, else the nominal geometry)")
    r.add_argument("--overwrite", action="store_true", help="replace an existing output folder")
    _recording_args(r)
    r.set_defaults(func=cmd_reconstruct)

    c = sub.add_parser("calibrate", parents=[common], help="phase-to-height calibration from a scan",
                       description="Measure the phase-to-height constant per azimuth from a scan's "
                                   "flat calibration object of known height and store it for later "
                                   "scans on the same rig (reconstruct --calibration).")
    c.add_argument("scan", type=Path, help="scan folder with calibration_fringe frames")
    c.add_argument("calibration", type=Path, help="calibration JSON to write")
    c.add_argument("--overwrite", action="store_true", help="replace an existing calibration file")
    c.add_argument("--maps", action="store_true",
                   help="also save the rig maps (reference-plane phase and step per azimuth and "
                        "period, flat-fields) in CALIBRATION.maps/: reconstruct --calibration then "
                        "reads no reference-plane or background frames of later scans")
    c.set_defaults(func=cmd_calibrate)

    ph = sub.add_parser("photometric", parents=[common],
                        help="photometric stereo on photographs with known light directions",
                        description="Photometric stereo on a folder of photographs: the DiLiGenT "
                                    "layout (filenames.txt, light_directions.txt, "
                                    "light_intensities.txt, mask.png) or an RTI .lp light file. "
                                    "Writes the same layout as reconstruct.")
    ph.add_argument("photos", type=Path, help="DiLiGenT folder, folder with one .lp file, or a .lp file")
    ph.add_argument("out", type=Path, help="output folder (must be empty or absent)")
    ph.add_argument("--shadow-fraction", type=float, default=0.1,
                    help="drop observations below this fraction of the pixel's brightest (default 0.1)")
    _photometric_args(ph)
    ph.add_argument("--overwrite", action="store_true", help="replace an existing output folder")
    _recording_args(ph, spawn=False)
    ph.set_defaults(func=cmd_photometric)

    rd = sub.add_parser("render", parents=[common], help="relit rendering of a reconstructed surface",
                        description="Render OUT/height.tif with its colour (or albedo) under a "
                                    "directional light with cast shadows: the view the paper compares "
                                    "with a photograph (Fig. 11).")
    rd.add_argument("out", type=Path, help="reconstruction output folder (with height.tif)")
    rd.add_argument("--azimuth", type=float, default=0.0,
                    help="light azimuth in degrees from image right toward image up (default 0)")
    rd.add_argument("--elevation", type=float, default=45.0,
                    help="light elevation above the horizontal in degrees (default 45)")
    rd.add_argument("--raking", action="store_true",
                    help="raking-light preset: elevation 12° (wedges throw long shadows)")
    rd.add_argument("--ambient", type=float, default=0.1, help="ambient fraction (default 0.1)")
    rd.add_argument("--no-shadows", action="store_true", help="no cast shadows")
    rd.add_argument("--png16", action="store_true", help="16-bit linear PNG instead of 8-bit sRGB")
    rd.add_argument("-o", "--output", type=Path, default=None,
                    help="output file (default OUT/render_az{A}_el{E}.png)")
    rd.set_defaults(func=cmd_render)

    ex = sub.add_parser("export", parents=[common], help="write the surface as PLY, OBJ, GLB or STL",
                        description="Mesh OUT/height.tif (mm, with colours and normals) into the "
                                    "format given by the file suffix: .ply (binary, GigaMesh/MeshLab "
                                    "header comments), .obj, .glb or .stl.")
    ex.add_argument("out", type=Path, help="reconstruction output folder (with height.tif)")
    ex.add_argument("mesh", type=Path, help="mesh file to write (.ply, .obj, .glb, .stl)")
    ex.add_argument("--step", type=int, default=1, help="decimation: every k-th row/column (default 1)")
    ex.set_defaults(func=cmd_export)

    v = sub.add_parser("validate", parents=[common], help="check a scan folder",
                       description="Validate a scan's manifest and frame headers; --deep decodes "
                                   "every frame.")
    v.add_argument("scan", type=Path)
    v.add_argument("--deep", action="store_true", help="decode every frame")
    v.add_argument("--json", action="store_true", help="machine-readable output")
    v.set_defaults(func=cmd_validate)

    e = sub.add_parser("evaluate", parents=[common], help="accuracy of a reconstruction against a truth",
                       description="The paper's accuracy figures against a simulated truth (SCAN/truth): "
                                   "normal angular errors; height deviations of the structured light and the "
                                   "final surface; for spheres the paper's comparison (top height set equal, "
                                   "top half: |dev| mean, std, 98th percentile, within 0.2 mm); for the flat "
                                   "block the std over the central 2 x 2 mm; for the tablet RMS and wedge "
                                   "depths.  Against photographs with Normal_gt.mat (DiLiGenT) the mean "
                                   "angular error over the mask.  Writes evaluation.json and a histogram "
                                   "of the normal errors to OUT/evaluation/ (see --report).")
    e.add_argument("out", type=Path, help="reconstruction output folder (or, against Normal_gt.mat, a "
                                          "normal map file: .mat, .npy or normals.png)")
    e.add_argument("truth", type=Path, help="SCAN/truth (or the scan folder), or a DiLiGenT object folder")
    e.add_argument("--json", action="store_true", help="print the full report as JSON")
    e.add_argument("--report", type=Path, default=None,
                   help="folder for evaluation.json and the histogram PNG (default OUT/evaluation)")
    e.add_argument("--no-report", action="store_true", help="write no files, only print")
    e.set_defaults(func=cmd_evaluate)

    pa = sub.add_parser("paper", parents=[common], help="the paper's Section 4 experiments, ours beside theirs",
                        description="Simulate the paper's targets with the paper's rig (26.8 µm, 35.8°, 12 "
                                    "azimuths), reconstruct and evaluate them, and print the paper's Section 4 "
                                    "figures beside ours as a markdown table (takes several minutes at the "
                                    "paper's pitch).")
    pa.add_argument("--targets", default=",".join(("mouseball", "ballbearing", "flat", "tablet")),
                    help="comma-separated subset of mouseball,ballbearing,flat,tablet (default all)")
    pa.add_argument("--pitch", type=float, default=0.0268,
                    help="pixel pitch in mm (default the paper's 0.0268; coarser is faster, and the "
                         "table says it is not the paper's rig)")
    pa.add_argument("--seed", type=int, default=0, help="simulation noise seed (default 0)")
    pa.add_argument("--work-dir", type=Path, default=None,
                    help="keep scans and outputs here (TARGET/scan, TARGET/out; existing scans are "
                         "reused); default a temporary folder, removed")
    pa.add_argument("--json", type=Path, default=None, help="write the full report as JSON")
    pa.add_argument("--markdown", type=Path, default=None, help="write the table as a markdown file")
    pa.set_defaults(func=cmd_paper)

    from scripts import bench, cli_scan
    cli_scan.register(sub, common)
    bench.register(sub, common)
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    from acquisition.errors import ReliefscanError
    try:
        return args.func(args)
    except KeyboardInterrupt:
        print("reliefscan: interrupted", file=sys.stderr)
        return 130
    except (ReliefscanError, FileNotFoundError, NotADirectoryError, PermissionError,
            ValueError, RuntimeError) as exc:
        if args.debug:
            raise
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        print(f"reliefscan: error: {msg}", file=sys.stderr)
        return EXIT_INPUT
    except Exception as exc:  # pragma: no cover - unexpected
        if args.debug:
            raise
        print(f"reliefscan: internal error: {type(exc).__name__}: {exc} (rerun with --debug)",
              file=sys.stderr)
        return EXIT_INTERNAL


if __name__ == "__main__":
    sys.exit(main())
