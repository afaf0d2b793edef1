"""``reliefscan merge``, ``simulate-solid`` and ``render-mesh`` (issue 21): the whole object.

Wired into the ``reliefscan`` command line by ``scripts/cli.py`` calling :func:`register`.

    reliefscan merge OUT1 OUT2 ... MODEL.ply [--poses obverse,reverse,...|truth|none]
    reliefscan simulate-solid DIR [--poses obverse,...] [--pitch MM] [--tilt DEG] [--shift MM]
                                  [--truth-only] [--reconstruct]
    reliefscan render-mesh MODEL.ply [-o VIEWS.png]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from scripts import cli_common
from scripts.cli_common import EXIT_OK

MERGE_DESCRIPTION = (
    "Register the faces of one object (reconstruction folders, e.g. the obverse, the reverse "
    "and the four edges) and merge them into one closed, coloured PLY model.  Writes MODEL.ply "
    "(its header names every face and its pose), MODEL.merge.json (per-pair overlap and RMS, "
    "watertightness; against the truth of a simulated solid: distances, edge wedge depths, "
    "pose errors) and MODEL.views.png (six directions)."
)


def _poses_arg(text: str):
    if text == "none":
        return None
    return [p.strip() for p in text.split(",") if p.strip()]


def register(subparsers, common_parent: argparse.ArgumentParser | None = None):
    """Add ``merge``, ``simulate-solid`` and ``render-mesh`` to ``subparsers``."""
    m = cli_common.add_command(
        subparsers,
        "merge",
        common_parent,
        cmd_merge,
        help="merge the faces of an object into one watertight model",
        description=MERGE_DESCRIPTION,
    )
    m.add_argument(
        "paths",
        nargs="+",
        type=Path,
        metavar="OUT... MODEL.ply",
        help="reconstruction folders (two or more), then the model file (.ply)",
    )
    m.add_argument(
        "--poses",
        type=_poses_arg,
        default=None,
        metavar="LIST",
        help="how each face lay on the stage, in input order: the face toward the "
        "camera (obverse, reverse, right-edge, left-edge, top-edge, "
        "bottom-edge), a pose JSON file, or 'truth' (a simulated scan's own "
        "pose); one word alone applies to every input ('truth'); default or "
        "'none': found by feature registration",
    )
    m.add_argument(
        "--depth",
        type=int,
        default=None,
        help="Poisson octree depth (default: cells of about one pixel)",
    )
    m.add_argument(
        "--poisson-voxel",
        type=float,
        default=0.0,
        metavar="PX",
        help="give Poisson one confidence-weighted point per cube of PX pixels "
        "(faster, coarser; default 0: every selected point)",
    )
    m.add_argument(
        "--no-sharpen",
        action="store_true",
        help="keep the Poisson surface as it is (default: every vertex is put on "
        "the sharpest faces' own height maps)",
    )
    m.add_argument("--no-render", action="store_true", help="skip MODEL.views.png")
    m.add_argument(
        "--no-truth", action="store_true", help="skip the comparison with a simulated solid's truth"
    )

    s = cli_common.add_command(
        subparsers,
        "simulate-solid",
        common_parent,
        cmd_simulate_solid,
        help="simulate scans of the closed tablet in several poses",
        description="Simulate the closed tablet (wedges on every face) "
        "lying in each pose: DIR/POSE is a scan folder "
        "(truth in DIR/POSE/truth: solid.json, pose.json, "
        "solid.ply); --reconstruct adds DIR/POSE-out.",
    )
    s.add_argument("dir", type=Path, help="output folder (one scan per pose inside)")
    s.add_argument(
        "--poses",
        default="obverse,reverse,right-edge,left-edge,top-edge,bottom-edge",
        help="comma-separated named poses (default all six)",
    )
    s.add_argument("--pitch", type=float, default=0.2, help="pixel pitch in mm (default 0.2)")
    s.add_argument(
        "--tilt",
        type=float,
        default=0.0,
        metavar="DEG",
        help="tilt every pose by DEG about a random axis (seeded), as a tablet lies askew",
    )
    s.add_argument(
        "--shift",
        type=float,
        default=0.0,
        metavar="MM",
        help="move every pose by MM on the stage in a random direction",
    )
    s.add_argument("--seed", type=int, default=0, help="seed of the tilts, shifts and noise")
    s.add_argument(
        "--truth-only",
        action="store_true",
        help="write only each pose's truth maps (DIR/POSE/truth), no frames: the "
        "merge's accuracy apart from the reconstruction's",
    )
    s.add_argument(
        "--reconstruct", action="store_true", help="also reconstruct every scan into DIR/POSE-out"
    )
    s.add_argument(
        "--resume",
        action="store_true",
        help="keep the poses already written (a scan folder, or a reconstruction "
        "with --reconstruct, is renamed into place only when complete) and do "
        "the rest: an interrupted long run goes on where it stopped",
    )

    r = cli_common.add_command(
        subparsers,
        "render-mesh",
        common_parent,
        cmd_render_mesh,
        help="six-direction render of a closed mesh",
        description="Render a PLY model from its six sides (obverse, "
        "reverse, four edges) into one PNG.",
    )
    r.add_argument("mesh", type=Path, help="model file (.ply)")
    r.add_argument(
        "-o", "--output", type=Path, default=None, help="PNG to write (default MESH.views.png)"
    )
    r.add_argument("--tile", type=int, default=320, help="pixels per view (default 320)")
    return m


def cmd_merge(args) -> int:
    from acquisition.errors import ReliefscanError
    from acquisition.merge import merge

    if len(args.paths) < 3:
        raise ReliefscanError("merge: give two or more reconstruction folders and MODEL.ply")
    *folders, model = args.paths
    poses = args.poses
    if poses is not None and len(poses) == 1:
        poses = poses * len(folders)
    t = time.perf_counter()
    quiet = getattr(args, "quiet", False)
    say = (
        (lambda stage: None)
        if quiet
        else (
            lambda stage: print(
                f"merge: {stage} ({time.perf_counter() - t:.1f} s)", file=sys.stderr
            )
        )
    )
    from acquisition.merge.run import MergeConfig

    config = MergeConfig(
        depth=args.depth,
        poisson_voxel_px=args.poisson_voxel,
        sharpen_px=0.0 if args.no_sharpen else MergeConfig.sharpen_px,
    )
    res = merge(
        folders,
        model,
        poses=poses,
        config=config,
        render=not args.no_render,
        evaluate=not args.no_truth,
        progress=say,
    )
    if not quiet:
        r = res.report
        s = r["surface"]
        print(
            f"wrote {res.paths['model']} ({s['vertices']} vertices, watertight "
            f"{s['watertight']}), {res.paths['report']}"
            + (f", {res.paths['views']}" if not args.no_render else "")
            + f" in {r['timings_s']['total']:.1f} s"
        )
        for p in r["pairs"]:
            sig = p["refine_sigma_um"]
            print(
                f"  faces {p['faces'][0]}-{p['faces'][1]}: overlap {p['overlap']:.3f}, "
                f"nearest-neighbour RMS {p['rms_um']:.1f} um, surface residual "
                + (f"{sig:.2f} um" if sig is not None else "-")
            )
        if "truth" in r:
            d = r["truth"]["distances"]
            print(
                f"  vs truth: RMS {d['model_to_truth_rms_um']:.1f} um, p99 "
                f"{d['model_to_truth_p99_um']:.1f} um, Hausdorff {d['hausdorff_um']:.1f} um; "
                "pose errors "
                + ", ".join(f"{e['rms_um']:.1f}" for e in r["truth"]["pose_errors"])
                + " um"
            )
    return EXIT_OK


def cmd_simulate_solid(args) -> int:
    import numpy as np

    from acquisition.errors import ReliefscanError
    from acquisition.merge.poses import perturbed
    from acquisition.simulator import quick_config
    from acquisition.simulator.solid import POSES, make_solid, place
    from acquisition.simulator.solid_scan import pose_for, simulate_solid_pose, write_truth_face

    poses = [p.strip() for p in args.poses.split(",") if p.strip()]
    bad = [p for p in poses if p not in POSES]
    if bad:
        raise ReliefscanError(f"--poses: unknown {', '.join(bad)}; expected {', '.join(POSES)}")
    if not args.pitch > 0:
        raise ReliefscanError(f"--pitch must be > 0, got {args.pitch}")
    cfg = quick_config("tablet", args.pitch, seed=args.seed)
    solid = make_solid(seed=7)  # one tablet; --seed draws the tilts, shifts and noise
    mesh = solid.mesh(args.pitch / 2)
    rng = np.random.default_rng(args.seed)
    args.dir.mkdir(parents=True, exist_ok=True)
    if not args.truth_only or args.reconstruct:
        cli_common.init_runtime(args)
    for name in poses:
        base = pose_for(name, mesh[0])
        rot = perturbed(np.eye(4), args.tilt, 0.0, rng)[:3, :3] @ base.rotation
        d = rng.normal(size=2)
        d *= args.shift / np.linalg.norm(d)
        pose = place(mesh[0], rot, tuple(d), name)
        scan = args.dir / name
        out = args.dir / f"{name}-out"
        done_scan = (
            args.resume
            and (scan / ("truth/pose.json" if args.truth_only else "scan.json")).is_file()
        )
        if args.truth_only:
            if not done_scan:
                write_truth_face(scan / "truth", solid, pose, args.pitch, mesh=mesh)
        else:
            if not done_scan:
                simulate_solid_pose(scan, cfg, name, solid=solid, mesh=mesh, pose=pose)
            if args.reconstruct and not (args.resume and (out / "result.json").is_file()):
                from acquisition.reconstruction.pipeline import ReconstructConfig, reconstruct
                from acquisition.scan import load_scan

                reconstruct(load_scan(scan), out, ReconstructConfig())
        if not getattr(args, "quiet", False):
            print(f"wrote {scan}", file=sys.stderr)
    return EXIT_OK


def cmd_render_mesh(args) -> int:
    import numpy as np
    import trimesh

    from acquisition import safety
    from acquisition.errors import ReliefscanError
    from acquisition.merge.views import write_six_views

    out = args.output or args.mesh.with_suffix(".views.png")
    safety.check_file_output(out, [safety.Input(args.mesh, "mesh file")])
    try:
        m = trimesh.load(args.mesh, process=False, force="mesh")
    except Exception as e:  # noqa: BLE001 - any parser failure is a bad file
        raise ReliefscanError(f"{args.mesh}: cannot read a mesh ({e})") from None
    if len(m.faces) == 0:
        raise ReliefscanError(f"{args.mesh}: no triangles")
    colors = getattr(m.visual, "vertex_colors", None)
    c = (
        (np.asarray(colors)[:, :3] / 255.0)
        if colors is not None and len(colors) == len(m.vertices)
        else None
    )
    if c is None:
        c = np.full((len(m.vertices), 3), 0.7)
    write_six_views(out, np.asarray(m.vertices), np.asarray(m.faces), c, tile=args.tile)
    if not getattr(args, "quiet", False):
        print(f"wrote {out}")
    return EXIT_OK
