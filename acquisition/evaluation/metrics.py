"""Accuracy of a reconstruction against a truth: the paper's metrics (Section 4) and more.

Two kinds of truth:

* a simulated scan's ``SCAN/truth`` folder (``reliefscan simulate``): normal regions, height
  deviations against ``truth/height.tif``, and per target kind
  - sphere (mouseball, ballbearing): the paper's sphere comparison — a perfect sphere of the
    nominal diameter, centred by a least-squares fit, with its top set equal to the measured
    top, over the top half (the whole visible disk); |height deviation| mean, std, 98th
    percentile and fraction within 0.2 mm for the structured-light height and the final
    surface; final normals' angular error mean, std, median and a histogram (Fig. 6);
  - flat block: height std over the central 2 × 2 mm (raw and with the best plane removed);
  - tablet: RMS height error and, per wedge, the depth (surrounding rim − bottom) of the final
    surface and of the structured light against the truth's, measured by the same operator;
* a photograph folder with ground-truth normals (DiLiGenT: ``Normal_gt.mat`` and
  ``mask.png``): the mean angular error over the mask, for an output folder of
  ``reliefscan photometric`` or a normal map file (``.mat``, ``.npy``, ``normals.png``).

Normal regions of a simulated truth (inside the reconstruction's valid mask, reported with
the fraction of the region that is valid): ``object`` (``truth/object_mask.png``),
``object_tilt50`` (true tilt ≤ 50°), ``all``; spheres add ``sphere_r95`` (within 95 % of the
radius of the true centre).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from ..errors import InputValueError
from ..export.outputs import Maps, decode_normals, read_maps
from ..scan.imageio import read_image

HISTOGRAM_FILE = "normal_error_histogram.png"
HISTOGRAM_PHOTOMETRIC_FILE = "normal_error_histogram_photometric.png"
REPORT_FILE = "evaluation.json"


class EvaluationError(InputValueError):
    """A truth or reconstruction that cannot be compared (missing file, wrong shape)."""


def angular_error_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle in degrees between (…, 3) vectors (robust near 0° via atan2)."""
    cross = np.linalg.norm(np.cross(a, b), axis=-1)
    dot = np.sum(a * b, axis=-1)
    return np.degrees(np.arctan2(cross, dot))


def angle_stats(err: np.ndarray) -> dict:
    """count, mean, median, std, p95, p98 and max of angular errors (degrees)."""
    err = np.asarray(err, dtype=np.float64)
    if err.size == 0:
        return {"count": 0}
    return {"count": int(err.size), "mean": float(err.mean()), "median": float(np.median(err)),
            "std": float(err.std()), "p95": float(np.percentile(err, 95)),
            "p98": float(np.percentile(err, 98)), "max": float(err.max())}


def height_stats(dev: np.ndarray) -> dict:
    """Statistics of height deviations (mm): |dev| mean, std, RMS, 98th percentile of |dev|,
    fractions within 0.1 and 0.2 mm, signed mean."""
    dev = np.asarray(dev, dtype=np.float64)
    if dev.size == 0:
        return {"count": 0}
    a = np.abs(dev)
    return {"count": int(dev.size), "mean_abs_mm": float(a.mean()), "std_mm": float(dev.std()),
            "rms_mm": float(np.sqrt(np.mean(dev ** 2))), "p98_abs_mm": float(np.percentile(a, 98)),
            "within_0.1mm": float((a <= 0.1).mean()), "within_0.2mm": float((a <= 0.2).mean()),
            "mean_signed_mm": float(dev.mean())}


# --- entry point -----------------------------------------------------------------------

def evaluate(reconstruction: str | Path | Maps, truth: str | Path,
             report_dir: str | Path | None = None, *, force: bool = False) -> dict:
    """Compare a reconstruction with a truth (see the module docstring for what is measured).

    Parameters
    ----------
    reconstruction : an output folder, a :class:`~acquisition.export.outputs.Maps`, or (photo truth
        only) a normal map file ``.mat`` / ``.npy`` / ``.png``
    truth : ``SCAN/truth``, the scan folder, or a DiLiGenT object folder
    report_dir : if given, ``evaluation.json`` and the normal-error histogram PNG(s) are
        written there (atomically); their names are in the report's ``files``
    force : compare even when the reconstruction's result.json says it is of another object
        than the truth (:func:`check_same_object`); maps of different sizes are never compared

    Raises
    ------
    EvaluationError
        A missing or unreadable truth or reconstruction file, maps of different sizes, or
        (without ``force``) a truth of another object than the reconstruction's input.
    """
    truth = Path(truth)
    if (truth / "truth").is_dir():
        truth = truth / "truth"
    if not truth.is_dir():
        raise EvaluationError(f"{truth}: no such truth folder")
    if report_dir is not None:  # before any work: the report must not touch an input
        from ..safety import check_output
        check_output(report_dir, report_inputs(reconstruction, truth), partial=False,
                     allow_nonempty=True)
    check_same_object(reconstruction, truth, force=force)
    if (truth / "Normal_gt.mat").is_file():
        report = evaluate_photos(reconstruction, truth)
        errors = {"": report.pop("_errors")}
    elif (truth / "result.json").is_file():
        report, errors = _evaluate_simulated(reconstruction, truth)
    else:
        raise EvaluationError(f"{truth}: neither a simulated truth (result.json) nor a photo set "
                              f"with Normal_gt.mat")
    if report_dir is not None:
        report["files"] = _write_report(Path(report_dir), report, errors)
    return report


def _same_path(a, b) -> bool:
    return os.path.realpath(a) == os.path.realpath(b)


def check_same_object(reconstruction, truth: Path, *, force: bool = False) -> None:
    """Refuse a truth of another object or size than the one the reconstruction was made from.

    The reconstruction's ``result.json`` records its input: for photographs the photo folder
    (its name is the object, e.g. DiLiGenT's ``catPNG``) and the image size; for a scan its
    folder, its metadata ``object`` (a simulated scan: "simulated mouseball") and the image
    size.  The truth: a DiLiGenT folder (its name, ``Normal_gt.mat``), or ``SCAN/truth``
    (``result.json`` with the target, ``mask.png`` with the size).  The same real path always
    matches.  ``force`` skips the object test; a size mismatch is refused anyway.
    """
    if isinstance(reconstruction, Maps):
        result = reconstruction.result or {}
        rec_name = "the reconstruction"
    else:
        rec = Path(reconstruction)
        if not rec.is_dir() or not (rec / "result.json").is_file():
            return  # a bare normal map: nothing recorded to compare
        try:
            result = json.loads((rec / "result.json").read_text(encoding="utf-8"))
        except (OSError, ValueError):
            return  # read_maps reports an unreadable result.json
        rec_name = str(rec / "result.json")
    if not isinstance(result, dict):
        return
    photos_truth = (truth / "Normal_gt.mat").is_file()
    photos, scan = result.get("photos"), result.get("scan")
    problems = []
    recorded = photos if isinstance(photos, dict) else scan if isinstance(scan, dict) else {}
    size = recorded.get("image_size")
    if photos_truth:
        if isinstance(scan, dict) and not isinstance(photos, dict):
            problems.append(f"it was reconstructed from the scan {scan.get('path')}, the truth "
                            f"{truth} is a photo set")
        elif isinstance(photos, dict) and photos.get("path"):
            src = Path(str(photos["path"]))
            if not _same_path(src, truth) and src.name != truth.name:
                problems.append(f"it was reconstructed from the photographs in {src} (object "
                                f"{src.name!r}), the truth is {truth} (object {truth.name!r})")
    else:
        truth_result = {}
        try:
            truth_result = json.loads((truth / "result.json").read_text(encoding="utf-8"))
        except (OSError, ValueError):
            pass
        if isinstance(photos, dict) and not isinstance(scan, dict):
            problems.append(f"it was reconstructed from the photographs in {photos.get('path')}, "
                            f"the truth {truth} is a simulated scan's")
        elif isinstance(scan, dict) and isinstance(truth_result, dict):
            target = truth_result.get("target")
            obj = (scan.get("metadata") or {}).get("object")
            src = scan.get("path")
            same = src is not None and _same_path(Path(str(src)) / "truth", truth)
            if not same and target and isinstance(obj, str) and obj.startswith("simulated ") \
                    and obj != f"simulated {target}":
                problems.append(f"it was reconstructed from {src} ({obj}), the truth {truth} is "
                                f"of a simulated {target}")
    if isinstance(size, (list, tuple)) and len(size) == 2 and (truth / "mask.png").is_file():
        try:
            from ..scan.imageio import image_size
            w, h = image_size(truth / "mask.png")
            if [h, w] != list(size):
                raise EvaluationError(f"{rec_name}: image size {size[1]} x {size[0]}, but the "
                                      f"truth {truth} is {w} x {h}: the maps differ in size")
        except EvaluationError:
            raise
        except Exception:  # noqa: BLE001 - the full read reports an unreadable mask
            pass
    if problems and not force:
        raise EvaluationError(f"{rec_name}: {problems[0]}: not the same object (pass --force to "
                              "compare anyway)")


def report_inputs(reconstruction, truth: Path) -> list:
    """What :func:`evaluate` reads, for :mod:`acquisition.safety`: the truth folder (whole)
    and the reconstruction's files (a report folder inside the output folder is fine)."""
    from ..safety import Input
    out = [Input(Path(truth), "truth folder", whole=True)]
    if isinstance(reconstruction, (str, os.PathLike)):
        rec = Path(reconstruction)
        if rec.is_dir():
            out += [Input(p, "reconstruction file") for p in sorted(rec.iterdir()) if p.is_file()]
        else:
            out.append(Input(rec, "normal map"))
    return out


def _write_report(folder: Path, report: dict, errors: dict[str, np.ndarray]) -> dict:
    from ..export.outputs import json_safe
    from ..scan.imageio import write_json_atomic
    from .plots import write_histogram_png

    folder.mkdir(parents=True, exist_ok=True)
    files = {}
    for key, err in errors.items():
        if err is None or err.size == 0:
            continue
        name = HISTOGRAM_PHOTOMETRIC_FILE if key == "photometric" else HISTOGRAM_FILE
        what = "photometric normals" if key == "photometric" else "normals"
        write_histogram_png(folder / name, err, bins=60,
                            title=f"angular error of the {what} ({err.size} px)",
                            xlabel="degrees",
                            markers={"mean": float(err.mean()), "median": float(np.median(err))})
        files[f"histogram{'_' + key if key else ''}"] = str(folder / name)
    files["report"] = str(folder / REPORT_FILE)
    write_json_atomic(folder / REPORT_FILE, json_safe({**report, "files": files}))
    return files


# --- simulated truth -------------------------------------------------------------------

def _read_height(path: Path) -> np.ndarray | None:
    import tifffile
    if not path.is_file():
        return None
    try:
        return np.asarray(tifffile.imread(path), dtype=np.float64)
    except Exception as exc:  # noqa: BLE001 - any decoder failure is a bad file
        raise EvaluationError(f"{path}: not a readable height TIFF ({exc})") from None


def _evaluate_simulated(reconstruction, truth: Path) -> tuple[dict, dict]:
    try:
        rec = reconstruction if isinstance(reconstruction, Maps) else read_maps(Path(reconstruction))
        tru = read_maps(truth)
        obj = read_image(truth / "object_mask.png") > 0
    except (OSError, ValueError) as exc:
        raise EvaluationError(str(exc)) from None
    if rec.normals.shape != tru.normals.shape:
        raise EvaluationError(f"reconstruction {rec.normals.shape[:2]} and truth "
                              f"{tru.normals.shape[:2]} differ in size")
    info = tru.result.get("object", {})
    pitch = float(tru.result.get("simulation", {}).get("optics", {}).get("pixel_pitch_mm", 0) or 0)
    H, W = obj.shape
    x, y = _pixel_grid(H, W, pitch) if pitch > 0 else (None, None)

    tilt = np.degrees(np.arccos(np.clip(tru.normals[..., 2], -1, 1)))
    regions = {"object": obj, "object_tilt50": obj & (tilt <= 50.0), "all": np.ones_like(obj)}
    if info.get("kind") == "sphere" and x is not None:
        R = 0.5 * float(info["diameter_mm"])
        cx, cy = info.get("center_mm", [0.0, 0.0])[:2]
        regions["sphere_r95"] = np.hypot(x - cx, y - cy) < 0.95 * R
    report: dict = {"truth": str(truth), "target": tru.result.get("target"),
                    "object_kind": info.get("kind"), "pixel_pitch_mm": pitch or None}
    err = angular_error_deg(rec.normals, tru.normals)
    report["regions"] = _region_reports(err, rec.mask, regions)
    errors = {"": err[obj & rec.mask]}

    out = None if isinstance(reconstruction, Maps) else Path(reconstruction)
    if out is not None and (out / "normals_photometric.png").is_file():
        n_ps, v_ps = decode_normals(read_image(out / "normals_photometric.png"))
        err_ps = angular_error_deg(n_ps, tru.normals)
        report["regions_photometric"] = _region_reports(err_ps, v_ps, regions)
        errors["photometric"] = err_ps[obj & v_ps]
        both = obj & v_ps & rec.mask   # the object pixels both normal maps cover
        report["normals_common"] = {"pixels": int(both.sum()),
                                    "photometric": angle_stats(err_ps[both]),
                                    "final": angle_stats(err[both])}

    h_true = _read_height(truth / "height.tif")
    maps = {}
    if out is not None and h_true is not None:
        for key, name in (("structured_light", "sl_height.tif"), ("final", "height.tif")):
            h = _read_height(out / name)
            if h is not None:
                if h.shape != h_true.shape:
                    raise EvaluationError(f"{out / name}: {h.shape} but the truth is {h_true.shape}")
                maps[key] = (name, h)
        report["heights"] = {}
        for name, h in maps.values():
            sel = obj & np.isfinite(h)
            report["heights"][name] = {"hole_fraction_object": float(1 - sel.sum() / max(obj.sum(), 1)),
                                       "object": height_stats((h - h_true)[sel])}
        if len(maps) == 2:
            report["heights"]["common"] = common_heights(maps, h_true, obj)

    kind = info.get("kind")
    if kind == "sphere" and x is not None:
        report["sphere"] = _sphere_report(maps, rec, tru, x, y, info, pitch)
        if report["sphere"].get("normals_top_half") is not None:
            errors[""] = report["sphere"].pop("_normal_errors")
    elif kind == "block" and pitch > 0 and maps:
        report["block"] = {key: _block_report(h, pitch, info) for key, (_, h) in maps.items()}
    elif kind == "tablet" and x is not None and maps:
        report["tablet"] = _tablet_report(maps, h_true, obj, x, y, info, pitch)

    sel = obj & rec.mask
    if sel.any():
        rel = rec.albedo[sel] / np.maximum(tru.albedo[sel], 1e-6) - 1.0
        report["albedo"] = {"median_relative_error": float(np.median(rel)),
                            "median": float(np.median(rec.albedo[sel])),
                            "truth_median": float(np.median(tru.albedo[sel]))}
    return report, errors


def common_heights(maps: dict, h_true: np.ndarray, obj: np.ndarray) -> dict:
    """The structured-light and final heights compared over honest pixel sets: each one's
    coverage of the object, both over the object pixels they both measure (``common``), and
    each over the pixels only it measures (the final surface's fills from the normals, the
    structured light's pixels the fusion left out)."""
    (_, h_sl), (_, h_fin) = maps["structured_light"], maps["final"]
    has_sl, has_fin = obj & np.isfinite(h_sl), obj & np.isfinite(h_fin)
    both = has_sl & has_fin
    n_obj = max(int(obj.sum()), 1)
    return {"pixels": int(both.sum()), "object_fraction": float(both.sum() / n_obj),
            "coverage_object": {"structured_light": float(has_sl.sum() / n_obj),
                                "final": float(has_fin.sum() / n_obj)},
            "structured_light": height_stats((h_sl - h_true)[both]),
            "final": height_stats((h_fin - h_true)[both]),
            "final_only": height_stats((h_fin - h_true)[has_fin & ~has_sl]),
            "structured_light_only": height_stats((h_sl - h_true)[has_sl & ~has_fin])}


def _pixel_grid(H: int, W: int, pitch: float) -> tuple[np.ndarray, np.ndarray]:
    from ..simulator.targets import pixel_grid
    return pixel_grid(H, W, pitch)


def _region_reports(err: np.ndarray, valid: np.ndarray, regions: dict) -> dict:
    out = {}
    for name, region in regions.items():
        sel = region & valid
        out[name] = {"valid_fraction": float(sel.sum() / max(region.sum(), 1)),
                     "normals_deg": angle_stats(err[sel])}
    return out


# --- spheres ----------------------------------------------------------------------------

def fit_sphere_center(h: np.ndarray, x: np.ndarray, y: np.ndarray, radius: float,
                      *, inner: float = 0.9, iterations: int = 20) -> tuple[float, float, float]:
    """Centre (x0, y0, z0) of the sphere z = z0 + sqrt(R² − r²) of known radius R that fits the
    height map ``h`` (mm; NaN = hole) in least squares, over the measured cap within ``inner``·R
    of the centre (the steep rim would dominate otherwise). Gauss–Newton from the centroid of
    the upper half of the measured heights."""
    finite = np.isfinite(h)
    if not finite.any():
        raise EvaluationError("height map has no finite value to fit a sphere to")
    top = float(np.nanmax(h))
    cap = finite & (h > top - 0.5 * radius)
    if cap.sum() < 10:
        raise EvaluationError("too few height samples near the top to fit a sphere")
    x0, y0, z0 = float(x[cap].mean()), float(y[cap].mean()), top - radius
    for _ in range(iterations):
        r2 = (x - x0) ** 2 + (y - y0) ** 2
        sel = finite & (r2 < (inner * radius) ** 2)
        dx, dy, hs = x[sel] - x0, y[sel] - y0, h[sel]
        s = np.sqrt(np.maximum(radius ** 2 - dx * dx - dy * dy, 1e-12))
        res = hs - (z0 + s)
        J = np.stack([dx / s, dy / s, np.ones_like(s)], axis=1)  # ∂model/∂(x0, y0, z0)
        step, *_ = np.linalg.lstsq(J, res, rcond=None)
        x0, y0, z0 = x0 + step[0], y0 + step[1], z0 + step[2]
        if np.abs(step).max() < 1e-7:
            break
    return float(x0), float(y0), float(z0)


def sphere_deviation(h: np.ndarray, x: np.ndarray, y: np.ndarray, radius: float, pitch: float,
                     center: tuple[float, float] | None = None, top_radius_mm: float | None = None) -> dict:
    """The paper's comparison: a perfect sphere of radius R centred at ``center`` (default: the
    least-squares fit) with its top set equal to the measured top (the mean, within
    ``top_radius_mm`` of the apex (default max(0.25 mm, 2 px)), of the height plus the sphere's
    drop below its top), over the top half of the
    sphere — every pixel of the visible disk whose centre lies at least one pixel inside the
    rim.  Returns statistics of the deviation, the fit, and the deviation map."""
    fx, fy, fz = fit_sphere_center(h, x, y, radius)
    cx, cy = (fx, fy) if center is None else center
    r = np.hypot(x - cx, y - cy)
    top_r = max(0.25, 2 * pitch) if top_radius_mm is None else top_radius_mm
    apex = np.isfinite(h) & (r <= top_r)
    if not apex.any():
        raise EvaluationError("no finite height at the top of the sphere")
    cap = np.sqrt(np.clip(radius ** 2 - r ** 2, 0.0, None)) - radius  # sphere below its top
    z_top = float((h[apex] - cap[apex]).mean())  # the measured top, the sphere's shape removed
    disk = r <= radius - pitch
    model = z_top + cap
    dev = h - model
    sel = disk & np.isfinite(h)
    return {"fit": {"center_x_mm": fx, "center_y_mm": fy, "center_z_mm": fz, "radius_mm": radius,
                    "top_mm": z_top, "top_radius_mm": top_r},
            "hole_fraction": float(1 - sel.sum() / max(disk.sum(), 1)),
            "deviation": height_stats(dev[sel]), "_dev": dev, "_sel": sel}


def _sphere_report(maps: dict, rec: Maps, tru: Maps, x, y, info: dict, pitch: float) -> dict:
    R = 0.5 * float(info["diameter_mm"])
    cx, cy, cz = info.get("center_mm", [0.0, 0.0, R])
    out: dict = {"diameter_mm": 2 * R, "true_center_mm": [cx, cy, cz],
                 "method": "sphere of the nominal diameter, least-squares centre, top set equal "
                           "to the measured top; top half = visible disk"}
    for key, (name, h) in maps.items():
        d = sphere_deviation(h, x, y, R, pitch)
        d.pop("_dev"), d.pop("_sel")
        d["fit"]["center_offset_mm"] = float(np.hypot(d["fit"]["center_x_mm"] - cx,
                                                      d["fit"]["center_y_mm"] - cy))
        out[key] = {"file": name, **d}
    # final normals against the perfect sphere over the same top half (centre of the final fit)
    ref = out.get("final", out.get("structured_light"))
    if ref is not None:
        c = (ref["fit"]["center_x_mm"], ref["fit"]["center_y_mm"])
    else:
        c = (cx, cy)
    dx, dy = x - c[0], y - c[1]
    r2 = dx * dx + dy * dy
    disk = np.sqrt(r2) <= R - pitch
    n_sphere = np.stack([dx, dy, np.sqrt(np.clip(R * R - r2, 0.0, None))], axis=-1) / R
    sel = disk & rec.mask
    err = angular_error_deg(rec.normals, n_sphere)[sel]
    out["normals_top_half"] = {"valid_fraction": float(sel.sum() / max(disk.sum(), 1)),
                               "normals_deg": angle_stats(err)}
    out["_normal_errors"] = err
    return out


# --- flat block -------------------------------------------------------------------------

def _block_report(h: np.ndarray, pitch: float, info: dict) -> dict:
    """Height std over the central 2 × 2 mm of the block (raw, and about the best plane)."""
    H, W = h.shape
    c = max(1, int(round(1.0 / pitch)))
    patch = h[H // 2 - c:H // 2 + c, W // 2 - c:W // 2 + c]
    fin = np.isfinite(patch)
    rep = {"region_mm": [2 * c * pitch, 2 * c * pitch], "true_mm": info.get("height_mm"),
           "hole_fraction": float(1 - fin.mean())}
    if fin.sum() >= 3:
        rr, cc = np.nonzero(fin)
        A = np.stack([rr, cc, np.ones_like(rr)], axis=1).astype(np.float64)
        coef, *_ = np.linalg.lstsq(A, patch[fin], rcond=None)
        rep.update({"mean_mm": float(patch[fin].mean()), "std_mm": float(patch[fin].std()),
                    "std_detrended_mm": float((patch[fin] - A @ coef).std()),
                    "tilt_deg": float(np.degrees(np.arctan(np.hypot(*coef[:2]) / pitch)))})
    return rep


# --- tablet -----------------------------------------------------------------------------

def wedge_depth(h: np.ndarray, x: np.ndarray, y: np.ndarray, wedge: dict, pitch: float,
                all_cut: np.ndarray) -> float:
    """Depth of one wedge in a height map: the median, over its deepest core (where the wedge's
    own cut is at least 90 % of its depth), of the rim surface minus the height; the rim surface is
    the least-squares quadratic through the ring 2 to 6 pixels outside the wedge (pixels near any
    other wedge left out).  NaN if the core or the ring has no finite sample."""
    import cv2

    from ..simulator.targets import Wedge

    w = Wedge(**wedge)
    d = w.depth_at(x, y)
    core = (d >= 0.9 * w.depth) & np.isfinite(h)
    foot = (d > 0).astype(np.uint8)
    k_in, k_out = 2 * 2 + 1, 2 * 6 + 1
    near = cv2.dilate(foot, np.ones((k_out, k_out), np.uint8)) > 0
    close = cv2.dilate(foot, np.ones((k_in, k_in), np.uint8)) > 0
    ring = near & ~close & ~all_cut & np.isfinite(h)
    if core.sum() < 1 or ring.sum() < 12:
        return float("nan")
    # the tablet's pillow tilts and curves under a wedge: the rim is the best quadratic
    # surface through the ring (coordinates about the core's centre)
    x0, y0 = x[core].mean(), y[core].mean()

    def design(sel):
        u, v = x[sel] - x0, y[sel] - y0
        return np.stack([np.ones_like(u), u, v, u * u, u * v, v * v], axis=1)

    coef, *_ = np.linalg.lstsq(design(ring), h[ring], rcond=None)
    return float(np.median(design(core) @ coef - h[core]))


def _tablet_report(maps: dict, h_true: np.ndarray, obj: np.ndarray, x, y, info: dict, pitch: float) -> dict:
    import cv2

    from ..simulator.targets import Wedge

    wedges = info.get("wedges", [])
    cut = np.zeros(h_true.shape, bool)
    for wd in wedges:
        cut |= Wedge(**wd).depth_at(x, y) > 0
    cut = cv2.dilate(cut.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0  # keep the ring off walls
    rep: dict = {"rms_mm": {}, "wedges": []}
    for key, (_, h) in maps.items():
        sel = obj & np.isfinite(h)
        rep["rms_mm"][key] = float(np.sqrt(np.mean((h - h_true)[sel] ** 2))) if sel.any() else None
    for i, wd in enumerate(wedges):
        row = {"index": i, "nominal_depth_mm": wd["depth"],
               "true_depth_mm": wedge_depth(h_true, x, y, wd, pitch, cut)}
        for key, (_, h) in maps.items():
            row[f"{key}_depth_mm"] = wedge_depth(h, x, y, wd, pitch, cut)
            row[f"{key}_error_mm"] = row[f"{key}_depth_mm"] - row["true_depth_mm"]
        if "final" in maps and "structured_light" in maps:
            row["final_minus_sl_mm"] = row["final_depth_mm"] - row["structured_light_depth_mm"]
        rep["wedges"].append(row)
    summary = {"count": len(wedges)}
    for key in list(maps) + (["final_minus_sl"] if {"final", "structured_light"} <= set(maps) else []):
        col = f"{key}_error_mm" if key != "final_minus_sl" else "final_minus_sl_mm"
        v = np.array([r[col] for r in rep["wedges"]], float)
        v = v[np.isfinite(v)]
        if v.size:
            summary[col] = {"count": int(v.size), "mean_abs": float(np.abs(v).mean()),
                            "max_abs": float(np.abs(v).max()), "mean_signed": float(v.mean())}
    rep["wedge_summary"] = summary
    return rep


# --- photographs with ground-truth normals (DiLiGenT) -----------------------------------

def _loadmat_normals(path: Path) -> np.ndarray:
    try:
        from scipy import io as scipy_io
    except ImportError:
        raise EvaluationError(f"{path}: reading MATLAB files needs scipy (pip install scipy)") from None
    try:
        data = scipy_io.loadmat(str(path))
    except Exception as exc:  # noqa: BLE001
        raise EvaluationError(f"{path}: not a readable MATLAB file ({exc})") from None
    arrays = {k: v for k, v in data.items() if not k.startswith("__") and isinstance(v, np.ndarray)
              and v.ndim == 3 and v.shape[2] == 3}
    if len(arrays) != 1:
        raise EvaluationError(f"{path}: expected one H×W×3 normal array, found "
                              f"{sorted(arrays) or 'none'}")
    return np.asarray(next(iter(arrays.values())), dtype=np.float64)


def read_normal_map(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Normals (H, W, 3) and validity from an output folder (``normals.png``), a PNG written by
    reliefscan, a MATLAB ``.mat`` file (one H×W×3 variable) or a ``.npy`` array."""
    path = Path(path)
    if path.is_dir():
        path = path / "normals.png"
    if not path.is_file():
        raise EvaluationError(f"{path}: no such normal map")
    suffix = path.suffix.lower()
    if suffix == ".mat":
        n = _loadmat_normals(path)
    elif suffix == ".npy":
        n = np.load(path).astype(np.float64)
        if n.ndim != 3 or n.shape[2] != 3:
            raise EvaluationError(f"{path}: expected an H×W×3 array, got {n.shape}")
    else:
        try:
            n, valid = decode_normals(read_image(path))
        except (OSError, ValueError) as exc:
            raise EvaluationError(f"{path}: {exc}") from None
        return n.astype(np.float64), valid
    norm = np.linalg.norm(n, axis=-1)
    return n, np.isfinite(norm) & (norm > 0)


def evaluate_photos(reconstruction: str | Path | Maps, truth: Path) -> dict:
    """Mean angular error over ``mask.png`` against ``Normal_gt.mat``; pixels of the mask the
    reconstruction leaves invalid count as 90° in ``mean_deg`` (and are also reported apart)."""
    gt = _loadmat_normals(truth / "Normal_gt.mat")
    mask_file = truth / "mask.png"
    mask = read_image(mask_file) if mask_file.is_file() else None
    if mask is None:
        m = np.linalg.norm(gt, axis=-1) > 0
    else:
        m = (mask.max(axis=-1) if mask.ndim == 3 else mask) > 0
    if isinstance(reconstruction, Maps):
        n, valid = reconstruction.normals.astype(np.float64), reconstruction.mask
    else:
        n, valid = read_normal_map(reconstruction)
    if n.shape != gt.shape:
        raise EvaluationError(f"normals {n.shape[:2]} and {truth / 'Normal_gt.mat'} "
                              f"{gt.shape[:2]} differ in size")
    if m.shape != gt.shape[:2]:
        raise EvaluationError(f"{mask_file}: {m.shape} but Normal_gt is {gt.shape[:2]}")
    err = angular_error_deg(n, gt)
    err = np.where(valid, err, 90.0)
    e = err[m]
    return {"truth": str(truth), "object_kind": "photographs",
            "mask_pixels": int(m.sum()), "valid_fraction": float(valid[m].mean()),
            "mean_deg": float(e.mean()), "normals_deg": angle_stats(e),
            "valid_only_deg": angle_stats(err[m & valid]), "_errors": err[m & valid]}


def load_report(path: str | Path) -> dict:
    """Read an ``evaluation.json`` written by :func:`evaluate`."""
    return json.loads(Path(path).read_text())
