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

from ..export.outputs import Maps, decode_normals, read_maps
from ..scan.imageio import read_image
from .figures import (
    EvaluationError,
    _block_report,
    _region_reports,
    _sphere_report,
    _tablet_report,
    angle_stats,
    angular_error_deg,
    height_stats,
)

HISTOGRAM_FILE = "normal_error_histogram.png"
HISTOGRAM_PHOTOMETRIC_FILE = "normal_error_histogram_photometric.png"
REPORT_FILE = "evaluation.json"


def evaluate(
    reconstruction: str | Path | Maps,
    truth: str | Path,
    report_dir: str | Path | None = None,
    *,
    force: bool = False,
) -> dict:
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

        check_output(
            report_dir, report_inputs(reconstruction, truth), partial=False, allow_nonempty=True
        )
    check_same_object(reconstruction, truth, force=force)
    if (truth / "Normal_gt.mat").is_file():
        report = evaluate_photos(reconstruction, truth)
        errors = {"": report.pop("_errors")}
    elif (truth / "result.json").is_file():
        report, errors = _evaluate_simulated(reconstruction, truth)
    else:
        raise EvaluationError(
            f"{truth}: neither a simulated truth (result.json) nor a photo set with Normal_gt.mat"
        )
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
            problems.append(
                f"it was reconstructed from the scan {scan.get('path')}, the truth "
                f"{truth} is a photo set"
            )
        elif isinstance(photos, dict) and photos.get("path"):
            src = Path(str(photos["path"]))
            if not _same_path(src, truth) and src.name != truth.name:
                problems.append(
                    f"it was reconstructed from the photographs in {src} (object "
                    f"{src.name!r}), the truth is {truth} (object {truth.name!r})"
                )
    else:
        truth_result = {}
        try:
            truth_result = json.loads((truth / "result.json").read_text(encoding="utf-8"))
        except (OSError, ValueError):
            pass
        if isinstance(photos, dict) and not isinstance(scan, dict):
            problems.append(
                f"it was reconstructed from the photographs in {photos.get('path')}, "
                f"the truth {truth} is a simulated scan's"
            )
        elif isinstance(scan, dict) and isinstance(truth_result, dict):
            target = truth_result.get("target")
            obj = (scan.get("metadata") or {}).get("object")
            src = scan.get("path")
            same = src is not None and _same_path(Path(str(src)) / "truth", truth)
            if (
                not same
                and target
                and isinstance(obj, str)
                and obj.startswith("simulated ")
                and obj != f"simulated {target}"
            ):
                problems.append(
                    f"it was reconstructed from {src} ({obj}), the truth {truth} is "
                    f"of a simulated {target}"
                )
    if isinstance(size, (list, tuple)) and len(size) == 2 and (truth / "mask.png").is_file():
        try:
            from ..scan.imageio import image_size

            w, h = image_size(truth / "mask.png")
            if [h, w] != list(size):
                raise EvaluationError(
                    f"{rec_name}: image size {size[1]} x {size[0]}, but the "
                    f"truth {truth} is {w} x {h}: the maps differ in size"
                )
        except EvaluationError:
            raise
        except Exception:  # noqa: BLE001 - the full read reports an unreadable mask
            pass
    if problems and not force:
        raise EvaluationError(
            f"{rec_name}: {problems[0]}: not the same object (pass --force to compare anyway)"
        )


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
        write_histogram_png(
            folder / name,
            err,
            bins=60,
            title=f"angular error of the {what} ({err.size} px)",
            xlabel="degrees",
            markers={"mean": float(err.mean()), "median": float(np.median(err))},
        )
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
        rec = (
            reconstruction if isinstance(reconstruction, Maps) else read_maps(Path(reconstruction))
        )
        tru = read_maps(truth)
        obj = read_image(truth / "object_mask.png") > 0
    except (OSError, ValueError) as exc:
        raise EvaluationError(str(exc)) from None
    if rec.normals.shape != tru.normals.shape:
        raise EvaluationError(
            f"reconstruction {rec.normals.shape[:2]} and truth "
            f"{tru.normals.shape[:2]} differ in size"
        )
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
    report: dict = {
        "truth": str(truth),
        "target": tru.result.get("target"),
        "object_kind": info.get("kind"),
        "pixel_pitch_mm": pitch or None,
    }
    err = angular_error_deg(rec.normals, tru.normals)
    report["regions"] = _region_reports(err, rec.mask, regions)
    errors = {"": err[obj & rec.mask]}

    out = None if isinstance(reconstruction, Maps) else Path(reconstruction)
    if out is not None and (out / "normals_photometric.png").is_file():
        n_ps, v_ps = decode_normals(read_image(out / "normals_photometric.png"))
        err_ps = angular_error_deg(n_ps, tru.normals)
        report["regions_photometric"] = _region_reports(err_ps, v_ps, regions)
        errors["photometric"] = err_ps[obj & v_ps]
        both = obj & v_ps & rec.mask  # the object pixels both normal maps cover
        report["normals_common"] = {
            "pixels": int(both.sum()),
            "photometric": angle_stats(err_ps[both]),
            "final": angle_stats(err[both]),
        }

    h_true = _read_height(truth / "height.tif")
    maps = {}
    if out is not None and h_true is not None:
        for key, name in (("structured_light", "sl_height.tif"), ("final", "height.tif")):
            h = _read_height(out / name)
            if h is not None:
                if h.shape != h_true.shape:
                    raise EvaluationError(
                        f"{out / name}: {h.shape} but the truth is {h_true.shape}"
                    )
                maps[key] = (name, h)
        report["heights"] = {}
        for name, h in maps.values():
            sel = obj & np.isfinite(h)
            report["heights"][name] = {
                "hole_fraction_object": float(1 - sel.sum() / max(obj.sum(), 1)),
                "object": height_stats((h - h_true)[sel]),
            }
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
        report["albedo"] = {
            "median_relative_error": float(np.median(rel)),
            "median": float(np.median(rec.albedo[sel])),
            "truth_median": float(np.median(tru.albedo[sel])),
        }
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
    return {
        "pixels": int(both.sum()),
        "object_fraction": float(both.sum() / n_obj),
        "coverage_object": {
            "structured_light": float(has_sl.sum() / n_obj),
            "final": float(has_fin.sum() / n_obj),
        },
        "structured_light": height_stats((h_sl - h_true)[both]),
        "final": height_stats((h_fin - h_true)[both]),
        "final_only": height_stats((h_fin - h_true)[has_fin & ~has_sl]),
        "structured_light_only": height_stats((h_sl - h_true)[has_sl & ~has_fin]),
    }


def _pixel_grid(H: int, W: int, pitch: float) -> tuple[np.ndarray, np.ndarray]:
    from ..simulator.targets import pixel_grid

    return pixel_grid(H, W, pitch)


def _loadmat_normals(path: Path) -> np.ndarray:
    try:
        from scipy import io as scipy_io
    except ImportError:
        raise EvaluationError(
            f"{path}: reading MATLAB files needs scipy (pip install scipy)"
        ) from None
    try:
        data = scipy_io.loadmat(str(path))
    except Exception as exc:  # noqa: BLE001
        raise EvaluationError(f"{path}: not a readable MATLAB file ({exc})") from None
    arrays = {
        k: v
        for k, v in data.items()
        if not k.startswith("__") and isinstance(v, np.ndarray) and v.ndim == 3 and v.shape[2] == 3
    }
    if len(arrays) != 1:
        raise EvaluationError(
            f"{path}: expected one H×W×3 normal array, found {sorted(arrays) or 'none'}"
        )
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
        raise EvaluationError(
            f"normals {n.shape[:2]} and {truth / 'Normal_gt.mat'} {gt.shape[:2]} differ in size"
        )
    if m.shape != gt.shape[:2]:
        raise EvaluationError(f"{mask_file}: {m.shape} but Normal_gt is {gt.shape[:2]}")
    err = angular_error_deg(n, gt)
    err = np.where(valid, err, 90.0)
    e = err[m]
    return {
        "truth": str(truth),
        "object_kind": "photographs",
        "mask_pixels": int(m.sum()),
        "valid_fraction": float(valid[m].mean()),
        "mean_deg": float(e.mean()),
        "normals_deg": angle_stats(e),
        "valid_only_deg": angle_stats(err[m & valid]),
        "_errors": err[m & valid],
    }


def load_report(path: str | Path) -> dict:
    """Read an ``evaluation.json`` written by :func:`evaluate`."""
    return json.loads(Path(path).read_text())
