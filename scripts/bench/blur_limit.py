"""How far a camera's blur alone puts a simulated scan's heights from the truth (issue 13's
analysis of its structured-light bar; not a test).

    python -m scripts.bench.blur_limit SCAN OUT [--psf-sigma S] [--erode N]
                                       [--tv-weights 3e-5,1e-4,3e-4] [--wiener 1e-3,1e-2]
                                       [--json FILE]

``SCAN`` is a simulated scan (its ``truth/`` holds ``height.tif`` and ``object_mask.png``),
``OUT`` its reconstruction.  Over the object, and over its interior (the object less ``--erode``
pixels inside its silhouette), RMS from the true height of:

- the structured-light map (``sl_height.tif``) and the final map (``height.tif``);
- the blurred truth ``G ∗ h``: the true height seen through the camera's PSF, applied as the
  simulator applies it (kind and σ from the scan's ``truth/result.json`` ``rig.camera_psf``, or
  a Gaussian of ``--psf-sigma``).  To first order in the phase's variation over the PSF, an
  exact phase measurement of the blurred fringes returns this, so it is a floor that no phase
  estimator beats;
- the structured-light map restored by the joint TV deconvolution and by the Wiener filter of
  :mod:`kernels.deconvolution` (the same PSF) at the given weights: whether deconvolving the
  heights gets under that floor.
"""

import argparse
import json
from pathlib import Path

import numpy as np


def _floats(text: str) -> list[float]:
    return [float(x) for x in text.split(",") if x.strip()]


def _truth_psf(scan: Path) -> tuple[str, float]:
    """The simulated camera PSF's (kind, σ px) from ``truth/result.json``; ValueError without."""
    path = scan / "truth" / "result.json"
    try:
        psf = json.loads(path.read_text())["rig"]["camera_psf"]
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise ValueError(f"{path}: no rig.camera_psf to read ({e}); pass --psf-sigma") from e
    if not psf:
        raise ValueError(f"{path}: the scan was simulated without a camera PSF; pass --psf-sigma")
    return str(psf.get("kind", "gaussian")), float(psf["sigma_px"])


def rms_um(h: np.ndarray, truth: np.ndarray, region: np.ndarray) -> dict:
    """RMS of ``h - truth`` in µm over the finite pixels of ``region``, and its holes there."""
    sel = region & np.isfinite(h)
    d = (h - truth)[sel]
    return {
        "rms_um": float(np.sqrt(np.mean(d * d)) * 1000.0) if d.size else None,
        "holes": float(1.0 - sel.sum() / max(int(region.sum()), 1)),
    }


def blur_limit(
    scan: Path,
    out: Path,
    psf_sigma: float | None = None,
    erode: int = 6,
    tv_weights=(3e-5, 1e-4, 3e-4),
    wiener=(1e-3, 1e-2),
) -> dict:
    """The figures of the module docstring, as a JSON-able dict (heights in mm, RMS in µm)."""
    from scipy import ndimage

    from acquisition.scan.imageio import read_image
    from acquisition.simulator.renderer import apply_psf
    from kernels.deconvolution import (
        filter_stack,
        gaussian_psf_taps,
        tv_deconvolve,
        wiener_filter,
    )

    scan, out = Path(scan), Path(out)
    truth = read_image(scan / "truth" / "height.tif").astype(np.float64)
    obj = read_image(scan / "truth" / "object_mask.png") > 0
    interior = ndimage.binary_erosion(obj, iterations=erode) if erode > 0 else obj
    kind, sigma = _truth_psf(scan) if psf_sigma is None else ("gaussian", float(psf_sigma))
    taps = gaussian_psf_taps(sigma)  # the restorations model the PSF as a Gaussian
    regions = {"object": obj, "interior": interior}

    def report(h):
        return {k: rms_um(h, truth, r) for k, r in regions.items()}

    blurred = apply_psf(truth, kind, sigma)  # the simulator's own camera optics
    sl = read_image(out / "sl_height.tif").astype(np.float32)
    res = {
        "scan": str(scan),
        "out": str(out),
        "psf_kind": kind,
        "psf_sigma_px": sigma,
        "erode_px": erode,
        "pixels": {k: int(r.sum()) for k, r in regions.items()},
        "structured_light": report(sl.astype(np.float64)),
        "final": report(read_image(out / "height.tif").astype(np.float64)),
        "blurred_truth": report(blurred),
        "sl_tv_deconvolved": {},
        "sl_wiener": {},
    }
    for mu in tv_weights:
        res["sl_tv_deconvolved"][f"{mu:g}"] = report(
            np.asarray(tv_deconvolve(sl, taps, mu), np.float64)
        )
    for lam in wiener:
        res["sl_wiener"][f"{lam:g}"] = report(
            np.asarray(filter_stack(sl, wiener_filter(taps, lam)), np.float64)
        )
    return res


def _print(res: dict) -> None:
    print(
        f"PSF {res['psf_kind']} σ {res['psf_sigma_px']:.3g} px; "
        f"object {res['pixels']['object']} px, interior "
        f"(less {res['erode_px']} px of the silhouette) {res['pixels']['interior']} px"
    )
    print(f"{'map':<28} {'object RMS':>12} {'interior RMS':>13}")

    def row(name, r):
        o, i = r["object"]["rms_um"], r["interior"]["rms_um"]
        print(f"{name:<28} {o:>9.2f} µm {i:>10.2f} µm")

    row("structured light", res["structured_light"])
    row("final", res["final"])
    row("blurred truth G * h", res["blurred_truth"])
    for k, r in res["sl_tv_deconvolved"].items():
        row(f"SL, TV deconvolved μ {k}", r)
    for k, r in res["sl_wiener"].items():
        row(f"SL, Wiener λ {k}", r)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m scripts.bench.blur_limit",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("scan", type=Path, help="a simulated scan folder (with truth/)")
    p.add_argument("out", type=Path, help="its reconstruction folder")
    p.add_argument("--psf-sigma", type=float, default=None, help="PSF σ in px (default: truth)")
    p.add_argument("--erode", type=int, default=6, help="silhouette margin in px (default 6)")
    p.add_argument("--tv-weights", type=_floats, default=[3e-5, 1e-4, 3e-4])
    p.add_argument("--wiener", type=_floats, default=[1e-3, 1e-2])
    p.add_argument("--json", type=Path, default=None, help="write the figures here")
    args = p.parse_args(argv)
    from kernels import runtime

    runtime.init()
    try:
        res = blur_limit(
            args.scan, args.out, args.psf_sigma, args.erode, args.tv_weights, args.wiener
        )
    except ValueError as e:
        raise SystemExit(f"blur_limit: {e}") from e
    _print(res)
    if args.json is not None:
        from scripts.bench.benchmarking import write_json

        write_json(args.json, res)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
