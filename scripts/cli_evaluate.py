"""``reliefscan validate``, ``evaluate`` and ``paper``: checking scans and reconstructions."""

from __future__ import annotations

import json
from pathlib import Path

from scripts import cli_common


def register(sub, common) -> None:
    """Add ``validate``, ``evaluate`` and ``paper`` to ``sub``."""
    from acquisition.simulator import TARGETS

    v = cli_common.add_command(
        sub,
        "validate",
        common,
        cmd_validate,
        help="check a scan folder",
        description="Validate a scan's manifest and frame headers; --deep decodes every frame.",
    )
    v.add_argument("scan", type=Path)
    v.add_argument("--deep", action="store_true", help="decode every frame")
    v.add_argument("--json", action="store_true", help="machine-readable output")

    e = cli_common.add_command(
        sub,
        "evaluate",
        common,
        cmd_evaluate,
        help="accuracy of a reconstruction against a truth",
        description="The paper's accuracy figures against a simulated truth (SCAN/truth): "
        "normal angular errors; height deviations of the structured light and the "
        "final surface; for spheres the paper's comparison (top height set equal, "
        "top half: |dev| mean, std, 98th percentile, within 0.2 mm); for the flat "
        "block the std over the central 2 x 2 mm; for the tablet RMS and wedge "
        "depths.  Against photographs with Normal_gt.mat (DiLiGenT) the mean "
        "angular error over the mask.  Writes evaluation.json and a histogram "
        "of the normal errors to OUT/evaluation/ (see --report).",
    )
    e.add_argument(
        "out",
        type=Path,
        help="reconstruction output folder (or, against Normal_gt.mat, a "
        "normal map file: .mat, .npy or normals.png)",
    )
    e.add_argument(
        "truth", type=Path, help="SCAN/truth (or the scan folder), or a DiLiGenT object folder"
    )
    e.add_argument("--json", action="store_true", help="print the full report as JSON")
    e.add_argument(
        "--report",
        type=Path,
        default=None,
        help="folder for evaluation.json and the histogram PNG (default OUT/evaluation)",
    )
    e.add_argument("--no-report", action="store_true", help="write no files, only print")
    e.add_argument(
        "--force",
        action="store_true",
        help="compare even when OUT/result.json says OUT was made from another object "
        "than the truth's (sizes must still match)",
    )

    pa = cli_common.add_command(
        sub,
        "paper",
        common,
        cmd_paper,
        help="the paper's Section 4 experiments, ours beside theirs",
        description="Simulate the paper's targets with the paper's rig (26.8 µm, "
        "35.8°, 12 azimuths), reconstruct and evaluate them, and print "
        "the paper's Section 4 figures beside ours as a markdown table "
        "(takes several minutes at the "
        "paper's pitch).",
    )
    pa.add_argument(
        "--targets",
        default=",".join(TARGETS),
        help=f"comma-separated subset of {','.join(TARGETS)} (default all)",
    )
    pa.add_argument(
        "--pitch",
        type=cli_common.POSITIVE,
        default=0.0268,
        help="pixel pitch in mm (default the paper's 0.0268; coarser is faster, and the "
        "table says it is not the paper's rig)",
    )
    pa.add_argument("--seed", type=int, default=0, help="simulation noise seed (default 0)")
    pa.add_argument(
        "--work-dir",
        type=Path,
        default=None,
        help="keep scans and outputs here (TARGET/scan, TARGET/out; existing scans are "
        "reused); default a temporary folder, removed",
    )
    pa.add_argument("--json", type=Path, default=None, help="write the full report as JSON")
    pa.add_argument(
        "--markdown", type=Path, default=None, help="write the table as a markdown file"
    )


def cmd_validate(args) -> int:
    from acquisition.scan import load_scan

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
        print(
            f"{scan.path}: valid scan v1, {len(scan.frames)} frames, {g.width}x{g.height} px at "
            f"{g.pixel_pitch_mm * 1000:.1f} µm, θ={g.polar_angle_deg}°, {len(g.azimuths_deg)} azimuths"
        )
        for r, n in sorted(roles.items()):
            print(f"  {r:20s} {n}")
    return cli_common.EXIT_OK


def _print_regions(title: str, regions: dict) -> None:
    print(f"{title:16s} {'valid':>7s} {'mean°':>8s} {'median°':>8s} {'std°':>8s} {'p95°':>8s}")
    for name, r in regions.items():
        s = r["normals_deg"]
        if s["count"] == 0:
            print(f"  {name:14s} {100 * r['valid_fraction']:6.1f}%  (no pixels)")
            continue
        print(
            f"  {name:14s} {100 * r['valid_fraction']:6.1f}% {s['mean']:8.3f} {s['median']:8.3f} "
            f"{s['std']:8.3f} {s['p95']:8.3f}"
        )


def cmd_evaluate(args) -> int:
    from acquisition.evaluation.metrics import evaluate

    report_dir = None
    if not args.no_report:
        report_dir = args.report or (args.out / "evaluation" if args.out.is_dir() else None)
    report = evaluate(args.out, args.truth, report_dir=report_dir, force=args.force)
    if args.json:
        from acquisition.export.outputs import json_safe

        print(json.dumps(json_safe(report), indent=2))
        return cli_common.EXIT_OK
    print(format_evaluation(report))
    return cli_common.EXIT_OK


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
            print(
                f"normals vs Normal_gt over the mask ({report['mask_pixels']} px, valid "
                f"{100 * report['valid_fraction']:.1f}%): mean {report['mean_deg']:.3f}°, median "
                f"{s['median']:.3f}°, std {s['std']:.3f}°"
            )
        for title, key in (
            ("normals.png", "regions"),
            ("normals_photometric.png", "regions_photometric"),
        ):
            if key in report:
                _print_regions(title, report[key])
        for name, h in report.get("heights", {}).items():
            o = h.get("object", {})
            if o.get("count"):
                print(
                    f"{name}: object |dev| mean {_um(o['mean_abs_mm'])}, std {_um(o['std_mm'])}, "
                    f"rms {_um(o['rms_mm'])}, 98% within {_um(o['p98_abs_mm'])}, "
                    f"{100 * o['within_0.2mm']:.2f}% within 0.2 mm, holes on object "
                    f"{100 * h['hole_fraction_object']:.2f}%"
                )
        c = report.get("heights", {}).get("common")
        if c and c["pixels"]:
            a, b, cov = c["structured_light"], c["final"], c["coverage_object"]
            print(
                f"common object pixels ({100 * c['object_fraction']:.2f}%; coverage SL "
                f"{100 * cov['structured_light']:.2f}%, final {100 * cov['final']:.2f}%): SL "
                f"rms {_um(a['rms_mm'])} |dev| {_um(a['mean_abs_mm'])}, final rms "
                f"{_um(b['rms_mm'])} |dev| {_um(b['mean_abs_mm'])}; final only: rms "
                f"{_um(c['final_only'].get('rms_mm'))} ({c['final_only']['count']} px)"
            )
        nc = report.get("normals_common")
        if nc and nc["pixels"]:
            print(
                f"normals on the object pixels both cover ({nc['pixels']} px): photometric mean "
                f"{nc['photometric']['mean']:.3f}°, final {nc['final']['mean']:.3f}°"
            )
        sph = report.get("sphere")
        if sph:
            print(f"sphere {sph['diameter_mm']} mm, top half, top set equal to the measured top:")
            for key in ("structured_light", "final"):
                if key in sph:
                    d, f = sph[key]["deviation"], sph[key]["fit"]
                    print(
                        f"  {key:16s} |dev| mean {_um(d['mean_abs_mm'])}, std {_um(d['std_mm'])}, "
                        f"98th pct {_um(d['p98_abs_mm'])}, {100 * d['within_0.2mm']:.2f}% within 0.2 mm "
                        f"(centre off by {_um(f['center_offset_mm'])}, holes "
                        f"{100 * sph[key]['hole_fraction']:.2f}%)"
                    )
            s = sph["normals_top_half"]["normals_deg"]
            if s.get("count"):
                print(
                    f"  final normals    mean {s['mean']:.3f}°, std {s['std']:.3f}°, median "
                    f"{s['median']:.3f}°, p98 {s['p98']:.3f}° (valid "
                    f"{100 * sph['normals_top_half']['valid_fraction']:.1f}%)"
                )
        for key, b in report.get("block", {}).items():
            if "std_mm" in b:
                print(
                    f"block {key}: central {b['region_mm'][0]:.2f} × {b['region_mm'][1]:.2f} mm mean "
                    f"{b['mean_mm']:.4f} mm (true {b['true_mm']}), std {_um(b['std_mm'])} "
                    f"(about the best plane {_um(b['std_detrended_mm'])})"
                )
        tab = report.get("tablet")
        if tab:
            rms = ", ".join(f"{k} {_um(v)}" for k, v in tab["rms_mm"].items())
            print(f"tablet RMS height error: {rms}")
            summ = tab["wedge_summary"]
            for col, v in summ.items():
                if isinstance(v, dict):
                    print(
                        f"  wedge depth {col[:-3]:16s} mean |·| {_um(v['mean_abs'])}, max |·| "
                        f"{_um(v['max_abs'])}, mean {_um(v['mean_signed'])} over {v['count']} wedges"
                    )
        if "albedo" in report:
            a = report["albedo"]
            print(
                f"albedo: median {a['median']:.4f} vs truth {a['truth_median']:.4f} "
                f"(median relative error {100 * a['median_relative_error']:+.2f}%)"
            )
        for path in report.get("files", {}).values():
            print(f"wrote {path}")
    return buf.getvalue().rstrip("\n")


def cmd_paper(args) -> int:
    from acquisition import safety
    from acquisition.evaluation.paper import markdown_table, run_paper
    from acquisition.export.outputs import json_safe
    from acquisition.scan.imageio import write_bytes_atomic, write_json_atomic

    targets = [t.strip() for t in args.targets.split(",") if t.strip()]
    inputs = (
        [safety.Input(args.work_dir / t / "scan", "scan folder", whole=True) for t in targets]
        if args.work_dir is not None
        else []
    )
    for path, what in ((args.json, "JSON file"), (args.markdown, "markdown file")):
        if path is not None:
            safety.check_file_output(path, inputs, what=what)
    cli_common.init_runtime(args)
    say = cli_common.stderr_log(args.quiet)
    report = run_paper(
        args.work_dir,
        targets=targets,
        pitch_mm=args.pitch,
        seed=args.seed,
        keep=args.work_dir is not None,
        message=say,
    )
    table = markdown_table(report)
    if args.json:
        write_json_atomic(args.json, json_safe(report))
    if args.markdown:
        write_bytes_atomic(args.markdown, (table + "\n").encode())
    print(table)
    for path in (args.json, args.markdown):
        if path:
            say(f"wrote {path}")
    return cli_common.EXIT_OK
