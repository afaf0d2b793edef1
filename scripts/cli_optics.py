"""The camera optics on the command line: ``reliefscan calibrate-camera`` and the camera-PSF
options of ``reliefscan reconstruct``.

Wired into ``scripts/cli.py``: :func:`register` adds the subcommand, :func:`add_reconstruct_args`
the options, :func:`correction_options` turns them into ``CorrectionConfig`` fields.

    reliefscan calibrate-camera CAMERA.json --edge EDGE.png [--dark DARK.png ...]
    reliefscan calibrate-camera CAMERA.json --rig sim:tablet,pitch=0.05,profile=realistic
    reliefscan reconstruct SCAN OUT --camera-psf CAMERA.json
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from scripts import cli_common
from scripts.cli_common import EXIT_OK

DESCRIPTION = (
    "Measure the camera lens's point spread (PSF) from one frame of a slanted straight edge "
    "(ISO 12233 style: a knife edge or a printed black/white edge 2-20 degrees off the pixel "
    "columns, about 5 degrees best, across the field, under the projector's white light; "
    "dark frames with the lens capped).  Fits the pixel-integrated Gaussian PSF to the "
    "edge-spread function and writes its sigma (camera pixels) with its standard error.  "
    "reconstruct --camera-psf FILE then compensates the blur."
)


def register(subparsers, common_parent: argparse.ArgumentParser | None = None):
    """Add ``calibrate-camera`` to ``subparsers``."""
    c = cli_common.add_command(
        subparsers,
        "calibrate-camera",
        common_parent,
        cmd_calibrate_camera,
        help="measure the camera PSF from a slanted-edge frame",
        description=DESCRIPTION,
    )
    c.add_argument("calibration", type=Path, help="camera calibration JSON to write")
    src = c.add_mutually_exclusive_group(required=True)
    src.add_argument(
        "--edge",
        type=Path,
        default=None,
        metavar="IMAGE",
        help="the slanted-edge frame (PNG or TIFF as the camera stores it)",
    )
    src.add_argument(
        "--rig",
        default=None,
        metavar="sim:TARGET[,key=value,...]",
        help="render the edge frame on a simulated rig (its optics and camera; "
        "e.g. sim:tablet,pitch=0.05,shape=216x216,profile=realistic)",
    )
    c.add_argument(
        "--dark",
        type=Path,
        action="append",
        default=[],
        metavar="IMAGE",
        help="a dark frame (lens capped), repeatable; averaged and subtracted",
    )
    c.add_argument(
        "--bit-depth",
        type=int,
        default=None,
        help="camera bit depth of the frames (default: 8 for uint8 files, 16 for uint16)",
    )
    c.add_argument(
        "--camera-gamma",
        type=float,
        default=None,
        metavar="GAMMA",
        help="camera response: stored = linear^(1/GAMMA) (default linear)",
    )
    c.add_argument(
        "--angle",
        type=float,
        default=5.0,
        metavar="DEG",
        help="--rig: the edge's angle from the pixel columns (default 5)",
    )
    c.add_argument("--overwrite", action="store_true", help="replace an existing file")
    return c


def _read_frame(path: Path, what: str):
    import numpy as np

    from acquisition.reconstruction.optics import OpticsError
    from acquisition.scan.imageio import read_image

    img = read_image(path)
    if img.ndim != 2 or img.dtype not in (np.uint8, np.uint16):
        raise OpticsError(
            f"{path}: {what}: expected a grayscale 8- or 16-bit frame, got {img.dtype} {img.shape}"
        )
    return img


def cmd_calibrate_camera(args) -> int:
    from acquisition.reconstruction.optics import OpticsError, calibrate_camera_from_frames

    if args.calibration.exists() and not args.overwrite:
        raise OpticsError(f"{args.calibration}: exists (use --overwrite)")
    if args.rig is not None:
        from acquisition.capture.rig_config import parse_sim_spec, sim_config
        from acquisition.simulator.edge import render_slanted_edge

        if not str(args.rig).startswith("sim:"):
            raise OpticsError(
                f"--rig {args.rig!r}: only simulated rigs (sim:TARGET,...) render "
                "an edge frame; with a real rig capture one and pass --edge"
            )
        cfg, _ = sim_config(parse_sim_spec(args.rig), f"--rig {args.rig}")
        edge, darks = render_slanted_edge(cfg, angle_deg=args.angle)
        full_scale = 2**cfg.optics.bit_depth - 1
        gamma = cfg.optics.gamma
        source = f"simulated {args.rig} (slanted edge {args.angle:g} deg)"
    else:
        edge = _read_frame(args.edge, "edge frame")
        darks = [_read_frame(p, "dark frame") for p in args.dark]
        bits = args.bit_depth or (8 if edge.dtype.itemsize == 1 else 16)
        full_scale = 2**bits - 1
        if int(edge.max()) > full_scale:
            raise OpticsError(
                f"{args.edge}: values up to {int(edge.max())} exceed the "
                f"{bits}-bit full scale {full_scale} (--bit-depth)"
            )
        gamma = args.camera_gamma
        source = str(args.edge) + (
            f" (dark: {', '.join(map(str, args.dark))})" if args.dark else ""
        )
    cal = calibrate_camera_from_frames(
        edge,
        darks,
        full_scale,
        gamma,
        source=source,
        name=str(args.edge or "the simulated edge frame"),
    )
    cal.save(args.calibration)
    if not getattr(args, "quiet", False):
        m = cal.edge
        print(
            f"wrote {args.calibration}: camera PSF Gaussian sigma {m.psf.sigma_px:.3f} "
            f"+- {m.psf.sigma_uncertainty_px:.3f} px (edge {m.edge_angle_deg:+.2f} deg from "
            f"the pixel {'columns' if m.orientation == 'vertical' else 'rows'}, "
            f"{m.samples} samples, fit residual {100 * m.residual_rms:.2f} % of the "
            f"contrast, MTF50 {m.mtf50_cycles_per_px:.3f} cycles/px)"
        )
    return EXIT_OK


def add_reconstruct_args(p: argparse.ArgumentParser) -> None:
    """The camera-PSF options of ``reconstruct``."""
    g = p.add_argument_group(
        "camera optics",
        "compensate the camera lens's blur: a PSF given by --camera-psf, else "
        "the one measured on the calibration object's printed slanted edges when the scan's "
        "manifest names them (calibration_object.edge_regions_px) and its sigma is at least "
        "0.3 px; --camera-psf 0 turns it off",
    )
    g.add_argument(
        "--camera-psf",
        default=None,
        metavar="FILE|SIGMA",
        help="the camera PSF: a camera calibration from `reliefscan calibrate-camera`, "
        "or a Gaussian sigma in camera pixels; the photometric images and the "
        "fringe frames are deconvolved by it",
    )
    g.add_argument(
        "--deconvolution",
        choices=["tv", "wiener", "off"],
        default=None,
        help="how the photometric images are restored: tv (joint total-variation "
        "deconvolution, default), wiener (linear) or off",
    )
    g.add_argument(
        "--tv-weight",
        type=float,
        default=None,
        metavar="K",
        help="TV weight in units of the photometric images' noise sigma (default "
        "0.4; larger smooths more)",
    )
    g.add_argument(
        "--fringe-deconvolution",
        choices=["off", "wiener"],
        default=None,
        help="wiener (default): also restore the fringe frames before the phase is "
        "estimated (the phase at creases and silhouettes); off: as captured",
    )


def correction_options(args) -> dict:
    """CorrectionConfig fields from the options of :func:`add_reconstruct_args`."""
    from acquisition.reconstruction.optics import camera_psf_option

    out: dict = {}
    # how to compensate: for a declared PSF and for one measured from the scan alike
    if getattr(args, "deconvolution", None) is not None:
        out["photometric_deconvolution"] = args.deconvolution
    if getattr(args, "fringe_deconvolution", None) is not None:
        out["fringe_deconvolution"] = args.fringe_deconvolution
    if getattr(args, "tv_weight", None) is not None:
        out["tv_weight"] = args.tv_weight
    if getattr(args, "camera_psf", None) is None:
        return out
    sigma, source = camera_psf_option(args.camera_psf)
    out.update(camera_psf_sigma_px=sigma, camera_psf_source=source)
    return out


def camera_psf_inputs(args) -> list:
    """The camera calibration file ``--camera-psf`` reads, as an output-safety input (OUT must
    not be it)."""
    from acquisition.safety import Input

    p = getattr(args, "camera_psf", None)
    if p is None:
        return []
    try:
        float(p)
        return []
    except ValueError:
        return [Input(Path(p), "camera calibration file")]


if __name__ == "__main__":  # pragma: no cover
    parser = argparse.ArgumentParser(prog="reliefscan-camera")
    register(parser.add_subparsers(dest="command", required=True))
    ns = parser.parse_args()
    sys.exit(ns.func(ns))
