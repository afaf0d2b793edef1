"""The phase ripple a nonlinear projector leaves, before and after the reference-plane
compensation, on the simulator (issue 13's done-when; not a test).

    python -m scripts.bench_phase_ripple [--target tablet] [--pitch 0.05] [--shape 216x216]
                                         [--options "projector_gamma=2.2"] [--work-dir DIR]
                                         [--json FILE]

Simulates (once, cached in ``--work-dir``) the target with the given rig options (default a
projector gamma of 2.2 alone), then per azimuth computes the finest period's phases exactly as
the structured-light stage does, with the compensation on and off, and compares the unwrapped
object-minus-reference phase difference with the truth, ``-s 2 pi h tan(theta) / p`` from
``truth/height.tif``.  Its error is ``e(Phi_object) - e(Phi_reference)`` plus noise: the ripple
on the object is the Fourier series of the error in the object's phase at the estimator's
orders (N, 2N, ...), on the reference the same in the reference's phase (both RMS, over the
modulated pixels of the object and of the background respectively); the reference plane's own
ripple as the stage measures it (cross-validated) is reported too.
"""

import argparse
import math
from pathlib import Path

import numpy as np


def _ripple(err, phase, orders):
    t = phase.reshape(-1).astype(np.float64)
    cols = [np.ones_like(t)]
    for m in orders:
        cols += [np.cos(m * t), np.sin(m * t)]
    d = np.stack(cols, axis=1)
    c, *_ = np.linalg.lstsq(d, err.reshape(-1).astype(np.float64), rcond=None)
    return math.sqrt(0.5 * float(np.sum(c[1:] ** 2)))


def measure(scan_dir: Path, estimator: str = "lsq") -> dict:
    import tifffile

    from acquisition.corrections import Corrector
    from acquisition.imageio import read_image
    from acquisition.scanformat import load_scan
    from acquisition.structured import (StructuredLightConfig, _dphi_levels, _reference,
                                        _role_phases)
    from kernels.structured_light import PHASE_INCREASES, ripple_orders, unwrap_phase

    scan = load_scan(scan_dir)
    g = scan.geometry
    periods = scan.periods("fringe")
    truth = tifffile.imread(scan_dir / "truth" / "height.tif").astype(np.float64)
    obj_mask = read_image(scan_dir / "truth" / "object_mask.png") > 0
    s = PHASE_INCREASES[scan.phase_increases]
    tan = math.tan(math.radians(g.polar_angle_deg))
    dphi_true = -s * 2 * math.pi * truth * tan / periods[-1]
    orders = ripple_orders(estimator, scan.phase_steps("fringe"))
    rows = []
    with Corrector(scan) as corrector:
        for a in g.azimuths_deg:
            row = {"azimuth_deg": float(a)}
            for comp in (False, True):
                cfg = StructuredLightConfig(estimator=estimator, compensation=comp)
                ref, comps, report, _ = _reference(scan, corrector, cfg, a, periods,
                                                   measure_steps=False)
                obj = _role_phases(scan, corrector, cfg, "fringe", a, periods, steps=ref.steps,
                                   comps=comps)
                un = unwrap_phase(_dphi_levels(obj.phases, ref.phases), periods)
                err = un.unwrapped - dphi_true
                mod = np.nan_to_num(obj.modulation[-1], nan=0.0)
                ok = np.isfinite(err) & (mod >= cfg.min_modulation)
                e = err - np.median(err[ok])
                on_obj, on_bg = ok & obj_mask, ok & ~obj_mask
                key = "compensated" if comp else "uncompensated"
                row[key] = {
                    "object_ripple_rad": _ripple(e[on_obj], obj.phases[-1][on_obj], orders),
                    "reference_ripple_rad": _ripple(e[on_bg], ref.phases[-1][on_bg], orders),
                    "error_rms_rad": float(np.sqrt(np.mean(e[ok] ** 2))),
                    "reference_plane": report}
            rows.append(row)
    out = {"scan": str(scan_dir), "estimator": estimator, "orders": list(orders),
           "azimuths": rows}
    for where in ("object_ripple_rad", "reference_ripple_rad", "error_rms_rad"):
        before = float(np.mean([r["uncompensated"][where] for r in rows]))
        after = float(np.mean([r["compensated"][where] for r in rows]))
        out[where] = {"before": before, "after": after, "ratio": after / before}
    plane = [r["compensated"]["reference_plane"] for r in rows
             if r["compensated"]["reference_plane"].get("estimated")]
    if plane:
        out["reference_plane_measured"] = {
            "before": float(np.mean([p["before_rms_rad"] for p in plane])),
            "after": float(np.mean([p["after_rms_rad"] for p in plane])),
            "azimuths": len(plane)}
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--target", default="tablet")
    ap.add_argument("--pitch", type=float, default=0.05)
    ap.add_argument("--shape", default="216x216")
    ap.add_argument("--options", default="projector_gamma=2.2",
                    help="comma-separated SimulationConfig/Optics overrides (KEY=VALUE)")
    ap.add_argument("--estimator", default="lsq")
    ap.add_argument("--work-dir", type=Path,
                    default=Path.home() / ".cache" / "reliefscan" / "bench-phase-ripple")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)

    from acquisition.simulator import quick_config, simulate
    from kernels import runtime
    from scripts.benchmarking import write_json

    runtime.ensure_initialized()
    over = {}
    for item in filter(None, (x.strip() for x in args.options.split(","))):
        k, v = item.split("=", 1)
        try:
            over[k] = float(v)
        except ValueError:
            over[k] = v
    rows, cols = (int(v) for v in args.shape.lower().split("x"))
    name = f"{args.target}_{args.pitch}_{args.shape}_" + "_".join(f"{k}{v}" for k, v in
                                                                  sorted(over.items()))
    scan_dir = args.work_dir / name
    if not (scan_dir / "scan.json").is_file():
        profile = over.pop("profile", "ideal")
        simulate(scan_dir, quick_config(args.target, args.pitch, profile=profile,
                                        image_shape=(rows, cols), **over))
    out = measure(scan_dir, args.estimator)
    for where in ("object_ripple_rad", "reference_ripple_rad", "error_rms_rad"):
        r = out[where]
        print(f"{where}: {r['before']:.5f} -> {r['after']:.5f} rad ({100 * r['ratio']:.1f} %)")
    if "reference_plane_measured" in out:
        r = out["reference_plane_measured"]
        print(f"reference plane as the stage measures it ({r['azimuths']} azimuths): "
              f"{r['before']:.5f} -> {r['after']:.5f} rad")
    if args.json:
        write_json(args.json, out, default=float)


if __name__ == "__main__":
    main()
