"""What the phase-error compensation costs the structured-light stage at 5 Mpx (not a test).

    python -m scripts.bench.phase_stage [--work-dir DIR] [--azimuths 3] [--repeats 3]
                                        [--height 2048 --width 2448] [--json FILE]

Writes once (cached in ``--work-dir``, default ``~/.cache/reliefscan/bench-phase-stage-v1``) a
scan of a dome through a projector gamma of 2.2: ``--azimuths`` azimuths (default 3, the fewest
a scan may have), 5 doubled periods from 0.6 mm, 4 steps, reference plane, white and background
frames, 16-bit PNG at 26.8 um, no colour and no calibration plate (geometric constant).  Then
reconstructs it with the structured-light stage's phase compensation on and off, alternately,
``--repeats`` times each (photometric stereo Lambertian, fusion off), and reports the median of
result.json's ``timings_s.structured_light`` (which includes reading and correcting the frames,
as the stage does) for both, and their ratio.  Target (issue 13): compensation adds <= 10 %.

On a shared machine the stage's wall time varies by tens of percent from run to run, so the
script also times, in one process on frames already in memory (one azimuth, interleaved, min
and median of ``--repeats`` x 3), the stage's compute for that azimuth (every period's phase of
the reference and object frames, the step measurement, the unwrapping) and the compensation's
own work (the curve fitted on the reference plane, the reference's and the object's finest
phase corrected).
"""

import argparse
import json
import math
import time
from pathlib import Path

import numpy as np

TARGET_OVERHEAD = 0.10
PITCH = 0.0268
THETA = 35.8
GAMMA = 2.2


def dome_height(height: int, width: int) -> np.ndarray:
    """The benchmark dome's true height (mm), (H, W) float32."""
    rows = np.arange(height, dtype=np.float32)[:, None]
    cols = np.arange(width, dtype=np.float32)[None, :]
    r2 = ((cols - width / 2) / (0.4 * width)) ** 2 + ((rows - height / 2) / (0.4 * height)) ** 2
    return (1.5 * np.clip(1 - r2, 0, None) ** 2).astype(np.float32)


def accuracy(folders: dict, log=print) -> list:
    """Structured-light height RMS against the truth for every estimator, compensation on
    and off: ``folders`` maps a label to (scan folder, truth (H, W) mm, evaluation mask)."""
    from acquisition.reconstruction.pipeline import (
        FusionConfig,
        PhotometricConfig,
        ReconstructConfig,
        reconstruct,
    )
    from acquisition.reconstruction.structured_light import StructuredLightConfig
    from kernels.structured_light import ESTIMATORS

    rows = []
    for label, (folder, truth, mask) in folders.items():
        for est in ESTIMATORS:
            for comp in (False, True):
                cfg = ReconstructConfig(
                    photometric=PhotometricConfig(model="lambertian", fringe_mean=False),
                    structured=StructuredLightConfig(estimator=est, compensation=comp),
                    fusion=FusionConfig(enabled=False),
                )
                h = reconstruct(folder, None, cfg).structured.height
                ok = mask & np.isfinite(h)
                d = (h - truth)[ok]
                rows.append(
                    {
                        "scan": label,
                        "estimator": est,
                        "compensation": comp,
                        "rms_um": 1000 * float(np.sqrt(np.mean(d**2))),
                        "holes": float(1 - ok.sum() / mask.sum()),
                    }
                )
                log(
                    f"  {label}: {est:9s} compensation {str(comp):5s}: structured-light RMS "
                    f"{rows[-1]['rms_um']:.3f} um, holes {100 * rows[-1]['holes']:.2f} %"
                )
    return rows


def build_scan(folder: Path, height: int, width: int, azimuths: int) -> Path:
    from acquisition.simulator.gamma_scan import write_gamma_scan

    if (folder / "scan.json").is_file():
        return folder
    rows = np.arange(height, dtype=np.float32)[:, None]
    cols = np.arange(width, dtype=np.float32)[None, :]
    albedo = (0.6 + 0.2 * np.sin(cols / 40.0) * np.cos(rows / 35.0)).astype(np.float32)
    return write_gamma_scan(
        folder,
        dome_height(height, width),
        albedo,
        pitch_mm=PITCH,
        polar_angle_deg=THETA,
        azimuths_deg=[round(360.0 * k / azimuths, 6) for k in range(azimuths)],
        periods_mm=[0.6 * 2**k for k in range(4, -1, -1)],
        gamma=GAMMA,
        level=0.85,
        noise=0.002,
        name="bench dome, gamma 2.2",
    )


def time_components(folder: Path, repeats: int) -> dict:
    """Compute of one azimuth of the stage vs the compensation's own work (frames in memory)."""
    from acquisition.reconstruction.corrections import Corrector
    from acquisition.scan import load_scan
    from kernels import runtime
    from kernels.structured_light import (
        CompensationKernel,
        PhaseKernel,
        estimate_phase_error,
        estimate_phase_steps,
        phase_difference,
        ripple_orders,
        unwrap_phase,
    )
    from scripts.bench.benchmarking import time_interleaved

    scan = load_scan(folder)
    periods = scan.periods("fringe")
    a = scan.geometry.azimuths_deg[0]
    with Corrector(scan) as c:
        stacks = {
            (r, p): c.corrected_stack(scan.select(r, azimuth_deg=a, period_mm=p))
            for r in ("reference_fringe", "fringe")
            for p in periods
        }
    kernels = {
        k: PhaseKernel(
            s, outputs=("phase", "modulation", "mean") if k[1] == periods[-1] else ("phase",)
        )
        for k, s in stacks.items()
    }
    state = {}

    def stage():
        ref = [kernels[("reference_fringe", p)].launch().phase.copy() for p in periods]
        obj = [kernels[("fringe", p)].launch().phase.copy() for p in periods]
        for p in periods[1:]:
            estimate_phase_steps(
                stacks[("reference_fringe", p)], nominal_step_rad=np.pi / 2, row_stride=8
            )
        unwrap_phase(np.stack([phase_difference(o, r) for o, r in zip(obj, ref)]), periods)
        runtime.sync()
        state["ref"], state["obj"] = ref[-1], obj[-1]
        state["mod"] = kernels[("reference_fringe", periods[-1])].out.modulation

    def compensation():
        mod = state["mod"]
        with np.errstate(invalid="ignore"):
            valid = mod >= 0.5 * float(np.nanmedian(mod[::7, ::7]))
        curve = estimate_phase_error(
            state["ref"], valid, harmonics=ripple_orders("lsq", 4), max_samples=1 << 14
        )
        k = CompensationKernel(curve)
        k.phase(state["ref"].copy())
        k.phase(state["obj"].copy())
        runtime.sync()

    # the object visit's azimuths (once per scan, after the azimuths): 12 azimuths' heights
    # of the dome, each tilted by a stage offset of N(0, 0.02°), with 1 µm noise and the
    # shadows of its light; timed with the copy it corrects in place
    from acquisition.reconstruction.geometry import (
        AzimuthEstimate,
        correct_object_visit,
        perpendicular_coordinate,
    )

    H, W = scan.geometry.height, scan.geometry.width
    n_az = 12
    rng = np.random.default_rng(0)
    dome = dome_height(H, W)
    c = -periods[-1] / (2 * math.pi * math.tan(math.radians(THETA)))
    visits = np.empty((n_az, H, W), np.float32)
    dirs = []
    for k, az in enumerate(np.arange(0.0, 360.0, 360.0 / n_az)):
        u = perpendicular_coordinate((H, W), PITCH, az)
        delta = math.radians(rng.normal(0.0, 0.02))
        visits[k] = (
            dome
            + c * 2 * math.pi / periods[-1] * delta * u
            + 1e-3 * rng.standard_normal((H, W)).astype(np.float32)
        )
        visits[k][u > 0.8 * u.max()] = np.nan
        dirs.append(AzimuthEstimate(az, az, 0.001, periods[-1], 0.0, 1, periods[-1]))

    def visit():
        correct_object_visit(visits.copy(), dirs, [c] * n_az, periods[-1], PITCH, "toward_light")

    stage()
    first, times = time_interleaved(
        [
            ("stage compute", stage, 3 * repeats),
            ("compensation", compensation, 3 * repeats),
            ("object visit", visit, repeats),
        ],
        announce=False,
    )
    s, c, v = times["stage compute"], times["compensation"], times["object visit"]
    return {
        "stage_compute_s": {"min": float(np.min(s)), "median": float(np.median(s))},
        "compensation_s": {"min": float(np.min(c)), "median": float(np.median(c))},
        "ratio_of_min": float(np.min(c) / np.min(s)),
        "ratio_of_median": float(np.median(c) / np.median(s)),
        "object_visit_12_azimuths_s": {"min": float(np.min(v)), "median": float(np.median(v))},
        "object_visit_ratio_of_min": float(np.min(v) / (n_az * np.min(s))),
        "object_visit_ratio_of_median": float(np.median(v) / (n_az * np.median(s))),
    }


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "--work-dir",
        type=Path,
        default=Path.home() / ".cache" / "reliefscan" / "bench-phase-stage-v1",
    )
    ap.add_argument("--azimuths", type=int, default=3)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--height", type=int, default=2048)
    ap.add_argument("--width", type=int, default=2448)
    ap.add_argument("--arch", default="cpu")
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument(
        "--components-only",
        action="store_true",
        help="only the in-memory component timing (no reconstructions)",
    )
    ap.add_argument(
        "--accuracy",
        action="store_true",
        help="instead: every estimator with and without compensation, structured-"
        "light RMS against the truth, on this gamma-2.2 dome scan and on the "
        "simulator's flat block at 0.05 mm (rendered into --work-dir)",
    )
    args = ap.parse_args(argv)

    from acquisition.reconstruction.pipeline import (
        FusionConfig,
        PhotometricConfig,
        ReconstructConfig,
        reconstruct,
    )
    from acquisition.reconstruction.structured_light import StructuredLightConfig
    from kernels import runtime
    from scripts.bench.benchmarking import machine_info, write_json

    info = runtime.init(args.arch)
    folder = args.work_dir / f"scan_{args.height}x{args.width}_a{args.azimuths}"
    t = time.perf_counter()
    build_scan(folder, args.height, args.width, args.azimuths)
    print(f"scan {folder} ready ({time.perf_counter() - t:.0f} s)", flush=True)
    if args.accuracy:
        import tifffile

        from acquisition.scan.imageio import read_image
        from acquisition.simulator import quick_config, simulate

        sim = args.work_dir / "sim_flat_0.05"
        if not (sim / "scan.json").is_file():
            simulate(sim, quick_config("flat", 0.05))
        inner = np.zeros((args.height, args.width), bool)
        inner[args.height // 10 : -args.height // 10, args.width // 10 : -args.width // 10] = True
        folders = {
            "gamma 2.2 dome (this script)": (folder, dome_height(args.height, args.width), inner),
            "simulator flat block 0.05 mm": (
                sim,
                tifffile.imread(sim / "truth" / "height.tif"),
                read_image(sim / "truth" / "object_mask.png") > 0,
            ),
        }
        rows = accuracy(folders)
        if args.json:
            write_json(args.json, {"accuracy": rows, "machine": machine_info(info)})
        return
    if args.components_only:
        comp = time_components(folder, args.repeats)
        print(json.dumps(comp, indent=1))
        if args.json:
            write_json(args.json, {"components_one_azimuth": comp, "machine": machine_info(info)})
        return
    runs = {True: [], False: []}
    per_az = {True: [], False: []}
    ripple = None
    for r in range(args.repeats + 1):  # round 0 warms up (compiles, page cache)
        for comp in (False, True):
            cfg = ReconstructConfig(
                photometric=PhotometricConfig(model="lambertian", fringe_mean=False),
                structured=StructuredLightConfig(compensation=comp),
                fusion=FusionConfig(enabled=False),
            )
            rec = reconstruct(folder, None, cfg)
            if r == 0:
                continue
            runs[comp].append(rec.result["timings_s"]["structured_light"])
            per_az[comp] += [a["seconds"] for a in rec.result["structured_light"]["per_azimuth"]]
            if comp:
                ripple = rec.result["structured_light"]["phase_ripple_rad"]
            print(
                f"  round {r} compensation {comp}: structured light {runs[comp][-1]:.2f} s",
                flush=True,
            )
    off, on = float(np.median(runs[False])), float(np.median(runs[True]))
    overhead = on / off - 1.0
    # a shared machine's load spikes inflate single runs: the fastest run of each is the other
    # estimate (both are printed)
    off_min, on_min = float(np.min(runs[False])), float(np.min(runs[True]))
    print(
        f"fastest runs: {off_min:.2f} s without, {on_min:.2f} s with: "
        f"+{100 * (on_min / off_min - 1):.1f} %"
    )
    print(
        f"{args.height} x {args.width}, {args.azimuths} azimuths, 5 periods x 4 steps: "
        f"structured-light stage median {off:.2f} s without, {on:.2f} s with compensation: "
        f"+{100 * overhead:.1f} % (target <= {100 * TARGET_OVERHEAD:.0f} %: "
        f"{'met' if overhead <= TARGET_OVERHEAD else 'MISSED'})"
    )
    print(
        f"reference-plane ripple (finest period): before {ripple['before_rms_max']:.4f} rad, "
        f"after {ripple['after_rms_max']:.5f} rad RMS (worst azimuth)"
    )
    comp = time_components(folder, args.repeats)
    print(
        f"one azimuth, frames in memory: the stage's compute {comp['stage_compute_s']['min']:.3f}"
        f" s (min; median {comp['stage_compute_s']['median']:.3f}), the compensation "
        f"{comp['compensation_s']['min']:.3f} s (median {comp['compensation_s']['median']:.3f}): "
        f"{100 * comp['ratio_of_min']:.1f} % of the compute (min), "
        f"{100 * comp['ratio_of_median']:.1f} % (median)"
    )
    if args.json:
        write_json(
            args.json,
            {
                "components_one_azimuth": comp,
                "benchmark": "phase compensation, structured-light stage",
                "machine": machine_info(info),
                "shape": [args.height, args.width],
                "azimuths": args.azimuths,
                "stage_s": {"off": runs[False], "on": runs[True]},
                "per_azimuth_s": {"off": per_az[False], "on": per_az[True]},
                "median_s": {"off": off, "on": on},
                "overhead": overhead,
                "min_s": {"off": off_min, "on": on_min},
                "overhead_of_fastest": on_min / off_min - 1.0,
                "ripple": ripple,
            },
        )


if __name__ == "__main__":
    main()
