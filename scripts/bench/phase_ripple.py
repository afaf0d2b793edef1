"""The phase ripple a nonlinear projector leaves, before and after the reference-plane
compensation, on the simulator (issue 13's done-when; not a test).

    python -m scripts.bench.phase_ripple [--target tablet] [--pitch 0.05] [--shape 216x216]
                                         [--options "projector_gamma=2.2"] [--work-dir DIR]
                                         [--json FILE]

Simulates (once, cached in ``--work-dir``) the target with the given rig options (default a
projector gamma of 2.2 alone), then per azimuth computes the finest period's phases exactly as
the structured-light stage does, with the compensation on and off, against the truth: the
reference plane's phase is exactly linear (collimated fringes, telecentric camera; the format's
``s 2 pi (x cos phi + y sin phi) / p`` plus a fitted plane for the offset), the object's is that
minus ``s 2 pi h tan(theta) / p`` with h from ``truth/height.tif``.  The ripple is the RMS of the
error's Fourier series in the true phase at the estimator's orders (N, 2N, ...), on the whole
reference plane and on the object where its height is smooth (no edge within a few pixels).
The reference plane's ripple as the stage itself measures it (cross-validated) is reported
too.

``--baseline-options`` (e.g. ``""``: the ideal rig) also simulates the same target with those
options and the same seed (the same noise, projector pixelation and defocus, frame by frame) and
measures the ripple of the difference of the two scans' phases, both uncompensated and both
compensated: what the projector response alone adds, and what of it the compensation leaves,
free of the errors both scans share (noise; the ideal rig's own phase-locked error, which the
compensation removes from both) that leak into the fitted orders over a region the size of an
object.
"""

import argparse
import math
from pathlib import Path

import numpy as np


def _ripple(err, phase, orders):
    """RMS of the Fourier series of ``err`` in ``phase`` at ``orders`` (least squares)."""
    t = phase.reshape(-1).astype(np.float64)
    cols = [np.ones_like(t)]
    for m in orders:
        cols += [np.cos(m * t), np.sin(m * t)]
    d = np.stack(cols, axis=1)
    c, *_ = np.linalg.lstsq(d, err.reshape(-1).astype(np.float64), rcond=1e-6)
    # the fitted curve's RMS over the samples (well defined also where a lattice of phases,
    # fringes aligned with the pixels, makes some orders coincide)
    return float(np.std(d[:, 1:] @ c[1:]))


def _wrap(x):
    return np.angle(np.exp(1j * x))


def _true_reference_phase(measured, nominal, ok):
    """The reference plane's phase is exactly linear (collimated fringes, telecentric camera):
    ``nominal`` (the format's s 2 pi (x cos phi + y sin phi) / p) plus a plane fitted to the
    wrapped residual (the unknown offset and any small scale or direction difference)."""
    res = _wrap(measured - nominal)
    h, w = res.shape
    yy, xx = np.mgrid[0:h, 0:w]
    d = np.stack([np.ones(ok.sum()), xx[ok], yy[ok]], axis=1).astype(np.float64)
    # the residual may sit near +-pi: fit it around its circular mean
    c0 = float(np.angle(np.mean(np.exp(1j * res[ok]))))
    r = _wrap(res - c0)
    coef, *_ = np.linalg.lstsq(d, r[ok], rcond=None)
    return nominal + c0 + coef[0] + coef[1] * xx + coef[2] * yy


def _phases(scan, corrector, cfg, a):
    from acquisition.reconstruction.structured_light import _reference, _role_phases

    ref, comps, report, _ = _reference(
        scan, corrector, cfg, a, scan.periods("fringe"), measure_steps=False
    )
    obj = _role_phases(
        scan, corrector, cfg, "fringe", a, scan.periods("fringe"), steps=ref.steps, comps=comps
    )
    return ref, obj, report


def measure(
    scan_dir: Path, estimator: str = "lsq", erode_px: int = 4, baseline_dir: Path | None = None
) -> dict:
    import tifffile
    from scipy.ndimage import binary_erosion

    from acquisition.reconstruction.corrections import Corrector
    from acquisition.reconstruction.structured_light import StructuredLightConfig
    from acquisition.scan import load_scan
    from acquisition.scan.imageio import read_image
    from acquisition.simulator.targets import pixel_grid
    from kernels.structured_light import PHASE_INCREASES, ripple_orders

    scan = load_scan(scan_dir)
    g = scan.geometry
    p = scan.periods("fringe")[-1]
    truth = tifffile.imread(scan_dir / "truth" / "height.tif").astype(np.float64)
    obj_mask = read_image(scan_dir / "truth" / "object_mask.png") > 0
    # the object where its height is smooth: no edge, wall or groove within erode_px
    gy, gx = np.gradient(truth)
    smooth = binary_erosion(np.hypot(gx, gy) < 0.05 * g.pixel_pitch_mm, iterations=erode_px)
    s = PHASE_INCREASES[scan.phase_increases]
    tan = math.tan(math.radians(g.polar_angle_deg))
    x, y = pixel_grid(g.height, g.width, g.pixel_pitch_mm)
    orders = ripple_orders(estimator, scan.phase_steps("fringe"))
    rows = []
    base = load_scan(baseline_dir) if baseline_dir is not None else None
    base_corr = Corrector(base) if base is not None else None
    with Corrector(scan) as corrector:
        for a in g.azimuths_deg:
            b_phases = {}
            for comp in (False, True) if base is not None else ():
                # the baseline rig's phases, compensated alike: the compensation fits the
                # phase-locked errors both rigs share (projector pixelation) in both
                bref, bobj, _ = _phases(
                    base,
                    base_corr,
                    StructuredLightConfig(estimator=estimator, compensation=comp),
                    a,
                )
                b_phases[comp] = (
                    bref.phases[-1].astype(np.float64),
                    bobj.phases[-1].astype(np.float64),
                )
            c, sn = math.cos(math.radians(a)), math.sin(math.radians(a))
            nominal = s * 2 * math.pi * (x * c + y * sn) / p
            row = {"azimuth_deg": float(a)}
            for comp in (False, True):
                cfg = StructuredLightConfig(estimator=estimator, compensation=comp)
                ref, obj, report = _phases(scan, corrector, cfg, a)
                rp, op = ref.phases[-1].astype(np.float64), obj.phases[-1].astype(np.float64)
                ok_r = np.isfinite(rp)
                if not comp:
                    true_ref = _true_reference_phase(rp, nominal, ok_r)
                true_obj = true_ref - s * 2 * math.pi * truth * tan / p
                mod = np.nan_to_num(obj.modulation[-1], nan=0.0)
                ok_o = np.isfinite(op) & (mod >= cfg.min_modulation) & obj_mask & smooth
                e_r = _wrap(rp - true_ref)
                e_o = _wrap(op - true_obj)
                key = "compensated" if comp else "uncompensated"
                region = ok_r & obj_mask & smooth  # the reference over the object's pixels
                row[key] = {
                    "reference_ripple_rad": _ripple(e_r[ok_r], true_ref[ok_r], orders),
                    "reference_ripple_object_region_rad": _ripple(
                        e_r[region], true_ref[region], orders
                    ),
                    "object_ripple_rad": _ripple(e_o[ok_o], true_obj[ok_o], orders),
                    "object_pixels": int(ok_o.sum()),
                    "reference_plane_report": report,
                }
                if base is not None:  # what this rig adds to the baseline's phase
                    b_rp, b_op = b_phases[comp]
                    d_r, d_o = _wrap(rp - b_rp), _wrap(op - b_op)
                    okr, oko = ok_r & np.isfinite(d_r), ok_o & np.isfinite(d_o)
                    regb = region & np.isfinite(d_r)
                    row[key].update(
                        {
                            "added_reference_ripple_rad": _ripple(d_r[okr], true_ref[okr], orders),
                            "added_reference_ripple_object_region_rad": _ripple(
                                d_r[regb], true_ref[regb], orders
                            ),
                            "added_object_ripple_rad": _ripple(d_o[oko], true_obj[oko], orders),
                        }
                    )
            rows.append(row)
    if base_corr is not None:
        base_corr.close()
    out = {
        "scan": str(scan_dir),
        "estimator": estimator,
        "orders": list(orders),
        "azimuths": rows,
        "baseline": str(baseline_dir) if baseline_dir else None,
    }
    keys = ["reference_ripple_rad", "reference_ripple_object_region_rad", "object_ripple_rad"]
    if base is not None:
        keys += ["added_" + k for k in keys]
    for where in keys:
        before = float(np.mean([r["uncompensated"][where] for r in rows]))
        after = float(np.mean([r["compensated"][where] for r in rows]))
        out[where] = {"before": before, "after": after, "ratio": after / before}
    plane = [
        r["compensated"]["reference_plane_report"]
        for r in rows
        if r["compensated"]["reference_plane_report"].get("estimated")
    ]
    out["reference_plane_as_the_stage_measures_it"] = {
        "before": float(np.mean([q["before_rms_rad"] for q in plane])) if plane else None,
        "after": float(np.mean([q["after_rms_rad"] for q in plane])) if plane else None,
        "azimuths_compensated": len(plane),
    }
    return out


def _options(text):
    over = {}
    for item in filter(None, (x.strip() for x in text.split(","))):
        k, v = item.split("=", 1)
        try:
            over[k] = float(v)
        except ValueError:
            over[k] = v
    return over


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--target", default="tablet")
    ap.add_argument("--pitch", type=float, default=0.05)
    ap.add_argument("--shape", default="216x216")
    ap.add_argument(
        "--options",
        default="projector_gamma=2.2",
        help="comma-separated SimulationConfig/Optics overrides (KEY=VALUE)",
    )
    ap.add_argument(
        "--baseline-options",
        default=None,
        help='also simulate with these options ("" = the ideal rig), same seed, '
        "and measure the ripple of the phase difference to it",
    )
    ap.add_argument("--estimator", default="lsq")
    ap.add_argument(
        "--samples",
        type=int,
        default=None,
        help="reference-plane pixels the stage fits its curve on (default the "
        "stage's COMPENSATION_SAMPLES)",
    )
    ap.add_argument(
        "--work-dir",
        type=Path,
        default=Path.home() / ".cache" / "reliefscan" / "bench-phase-ripple",
    )
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)

    from acquisition.simulator import quick_config, simulate
    from kernels import runtime
    from scripts.bench.benchmarking import write_json

    runtime.ensure_initialized()
    over = _options(args.options)
    rows, cols = (int(v) for v in args.shape.lower().split("x"))

    def scan_for(over):
        name = f"{args.target}_{args.pitch}_{args.shape}_" + "_".join(
            f"{k}{v}" for k, v in sorted(over.items())
        )
        scan_dir = args.work_dir / name
        if not (scan_dir / "scan.json").is_file():
            over = dict(over)
            profile = over.pop("profile", "ideal")
            simulate(
                scan_dir,
                quick_config(
                    args.target, args.pitch, profile=profile, image_shape=(rows, cols), **over
                ),
            )
        return scan_dir

    scan_dir = scan_for(over)
    base_dir = None
    if args.baseline_options is not None:
        base_dir = scan_for(_options(args.baseline_options))
    if args.samples:
        import acquisition.reconstruction.structured_light as structured

        structured.COMPENSATION_SAMPLES = int(args.samples)
    out = measure(scan_dir, args.estimator, baseline_dir=base_dir)
    for where in [k for k in out if k.endswith("_rad")]:
        r = out[where]
        print(
            f"{where} (against the true phase, mean over the azimuths): {r['before']:.5f} -> "
            f"{r['after']:.5f} rad ({100 * r['ratio']:.1f} %)"
        )
    r = out["reference_plane_as_the_stage_measures_it"]
    print(
        f"reference plane as the stage measures it ({r['azimuths_compensated']} azimuths "
        f"compensated): {r['before']} -> {r['after']}"
    )
    if args.json:
        write_json(args.json, out, default=float)


if __name__ == "__main__":
    main()
