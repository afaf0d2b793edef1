"""Compare a reconstruction with the truth of a simulated scan.

Regions (all inside the reconstruction's valid mask, and reported with the
fraction of the region that is valid):

``object``        the target's own pixels (``truth/object_mask.png``; for a
                  sphere, its visible disk, attached shadows included);
``object_tilt50`` object pixels whose true normal is tilted ≤ 50° from z;
``all``           every pixel.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .imageio import read_image
from .outputs import Maps, read_maps


def angular_error_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle in degrees between (…, 3) unit vectors (robust near 0° via atan2)."""
    cross = np.linalg.norm(np.cross(a, b), axis=-1)
    dot = np.sum(a * b, axis=-1)
    return np.degrees(np.arctan2(cross, dot))


def _stats(err: np.ndarray) -> dict:
    if err.size == 0:
        return {"count": 0}
    return {"count": int(err.size), "mean": float(err.mean()), "median": float(np.median(err)),
            "std": float(err.std()), "p95": float(np.percentile(err, 95)),
            "max": float(err.max())}


def evaluate(reconstruction: str | Path | Maps, truth: str | Path) -> dict:
    """Normal and albedo errors of a reconstruction against ``SCAN/truth``.

    Parameters
    ----------
    reconstruction : path of an output folder, or :class:`~acquisition.outputs.Maps`
    truth : path of a truth folder (``SCAN/truth``) or of the scan folder

    Returns
    -------
    dict with per-region ``normals_deg`` statistics, ``valid_fraction`` and
    ``albedo`` (median relative error on the object).
    """
    truth = Path(truth)
    if (truth / "truth").is_dir():
        truth = truth / "truth"
    rec = reconstruction if isinstance(reconstruction, Maps) else read_maps(Path(reconstruction))
    tru = read_maps(truth)
    if rec.normals.shape != tru.normals.shape:
        raise ValueError(f"reconstruction {rec.normals.shape[:2]} and truth "
                         f"{tru.normals.shape[:2]} differ in size")
    obj = read_image(truth / "object_mask.png") > 0
    tilt = np.degrees(np.arccos(np.clip(tru.normals[..., 2], -1, 1)))
    err = angular_error_deg(rec.normals, tru.normals)
    regions = {"object": obj, "object_tilt50": obj & (tilt <= 50.0),
               "all": np.ones_like(obj)}
    report: dict = {"regions": {}}
    for name, region in regions.items():
        sel = region & rec.mask
        report["regions"][name] = {
            "valid_fraction": float(sel.sum() / max(region.sum(), 1)),
            "normals_deg": _stats(err[sel]),
        }
    if not isinstance(reconstruction, Maps) and (Path(reconstruction) / "normals_photometric.png").is_file():
        from .outputs import decode_normals
        n_ps, v_ps = decode_normals(read_image(Path(reconstruction) / "normals_photometric.png"))
        err_ps = angular_error_deg(n_ps, tru.normals)
        report["regions_photometric"] = {}
        for name, region in regions.items():
            sel = region & v_ps
            report["regions_photometric"][name] = {
                "valid_fraction": float(sel.sum() / max(region.sum(), 1)),
                "normals_deg": _stats(err_ps[sel])}
    heights = _height_reports(Path(reconstruction) if not isinstance(reconstruction, Maps) else None,
                              truth, obj, tru.result)
    if heights:
        report["heights"] = heights
    sel = obj & rec.mask
    if sel.any():
        rel = rec.albedo[sel] / np.maximum(tru.albedo[sel], 1e-6) - 1.0
        report["albedo"] = {"median_relative_error": float(np.median(rel)),
                            "median": float(np.median(rec.albedo[sel])),
                            "truth_median": float(np.median(tru.albedo[sel]))}
    return report


def _height_stats(dev: np.ndarray) -> dict:
    a = np.abs(dev)
    return {"count": int(dev.size), "mean_abs_mm": float(a.mean()), "std_mm": float(dev.std()),
            "rms_mm": float(np.sqrt(np.mean(dev ** 2))), "p98_abs_mm": float(np.percentile(a, 98)),
            "within_0.1mm": float((a <= 0.1).mean()), "within_0.2mm": float((a <= 0.2).mean()),
            "mean_signed_mm": float(dev.mean())}


def _height_reports(out: Path | None, truth: Path, obj: np.ndarray, truth_result: dict) -> dict:
    """Height deviations of sl_height.tif and height.tif against truth/height.tif."""
    import tifffile
    if out is None or not (truth / "height.tif").is_file():
        return {}
    h_true = tifffile.imread(truth / "height.tif")
    pitch = float(truth_result.get("simulation", {}).get("optics", {}).get("pixel_pitch_mm", 0) or 0)
    reports = {}
    for name in ("sl_height.tif", "height.tif"):
        if not (out / name).is_file():
            continue
        h = tifffile.imread(out / name)
        finite = np.isfinite(h)
        sel = obj & finite
        rep = {"hole_fraction_object": float(1 - sel.sum() / max(obj.sum(), 1))}
        if sel.any():
            rep["object"] = _height_stats((h - h_true)[sel])
        info = truth_result.get("object", {})
        if info.get("kind") == "block" and pitch > 0:
            H, W = h.shape
            c = int(round(1.0 / pitch))
            centre = h[H // 2 - c:H // 2 + c, W // 2 - c:W // 2 + c]
            rep["block_centre_2x2mm"] = {"mean_mm": float(np.nanmean(centre)),
                                         "std_mm": float(np.nanstd(centre)),
                                         "true_mm": float(info.get("height_mm", np.nan))}
        reports[name] = rep
    return reports
