"""The figures of an evaluation (part of :mod:`.metrics`): angular-error and height-deviation
statistics, and the per-target-shape reports of a simulated truth — spheres (the paper's
comparison with a fitted sphere), the flat block, the tablet's wedges."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from ..errors import InputValueError

if TYPE_CHECKING:
    from ..export.outputs import Maps

__all__ = [
    "EvaluationError",
    "angular_error_deg",
    "angle_stats",
    "height_stats",
    "fit_sphere_center",
    "sphere_deviation",
    "wedge_depth",
]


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
    return {
        "count": int(err.size),
        "mean": float(err.mean()),
        "median": float(np.median(err)),
        "std": float(err.std()),
        "p95": float(np.percentile(err, 95)),
        "p98": float(np.percentile(err, 98)),
        "max": float(err.max()),
    }


def height_stats(dev: np.ndarray) -> dict:
    """Statistics of height deviations (mm): |dev| mean, std, RMS, 98th percentile of |dev|,
    fractions within 0.1 and 0.2 mm, signed mean."""
    dev = np.asarray(dev, dtype=np.float64)
    if dev.size == 0:
        return {"count": 0}
    a = np.abs(dev)
    return {
        "count": int(dev.size),
        "mean_abs_mm": float(a.mean()),
        "std_mm": float(dev.std()),
        "rms_mm": float(np.sqrt(np.mean(dev**2))),
        "p98_abs_mm": float(np.percentile(a, 98)),
        "within_0.1mm": float((a <= 0.1).mean()),
        "within_0.2mm": float((a <= 0.2).mean()),
        "mean_signed_mm": float(dev.mean()),
    }


# --- entry point -----------------------------------------------------------------------
def _region_reports(err: np.ndarray, valid: np.ndarray, regions: dict) -> dict:
    out = {}
    for name, region in regions.items():
        sel = region & valid
        out[name] = {
            "valid_fraction": float(sel.sum() / max(region.sum(), 1)),
            "normals_deg": angle_stats(err[sel]),
        }
    return out


# --- spheres ----------------------------------------------------------------------------


def fit_sphere_center(
    h: np.ndarray,
    x: np.ndarray,
    y: np.ndarray,
    radius: float,
    *,
    inner: float = 0.9,
    iterations: int = 20,
) -> tuple[float, float, float]:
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
        s = np.sqrt(np.maximum(radius**2 - dx * dx - dy * dy, 1e-12))
        res = hs - (z0 + s)
        J = np.stack([dx / s, dy / s, np.ones_like(s)], axis=1)  # ∂model/∂(x0, y0, z0)
        step, *_ = np.linalg.lstsq(J, res, rcond=None)
        x0, y0, z0 = x0 + step[0], y0 + step[1], z0 + step[2]
        if np.abs(step).max() < 1e-7:
            break
    return float(x0), float(y0), float(z0)


def sphere_deviation(
    h: np.ndarray,
    x: np.ndarray,
    y: np.ndarray,
    radius: float,
    pitch: float,
    center: tuple[float, float] | None = None,
    top_radius_mm: float | None = None,
) -> dict:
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
    cap = np.sqrt(np.clip(radius**2 - r**2, 0.0, None)) - radius  # sphere below its top
    z_top = float((h[apex] - cap[apex]).mean())  # the measured top, the sphere's shape removed
    disk = r <= radius - pitch
    model = z_top + cap
    dev = h - model
    sel = disk & np.isfinite(h)
    return {
        "fit": {
            "center_x_mm": fx,
            "center_y_mm": fy,
            "center_z_mm": fz,
            "radius_mm": radius,
            "top_mm": z_top,
            "top_radius_mm": top_r,
        },
        "hole_fraction": float(1 - sel.sum() / max(disk.sum(), 1)),
        "deviation": height_stats(dev[sel]),
        "_dev": dev,
        "_sel": sel,
    }


def _sphere_report(maps: dict, rec: Maps, tru: Maps, x, y, info: dict, pitch: float) -> dict:
    R = 0.5 * float(info["diameter_mm"])
    cx, cy, cz = info.get("center_mm", [0.0, 0.0, R])
    out: dict = {
        "diameter_mm": 2 * R,
        "true_center_mm": [cx, cy, cz],
        "method": "sphere of the nominal diameter, least-squares centre, top set equal "
        "to the measured top; top half = visible disk",
    }
    for key, (name, h) in maps.items():
        d = sphere_deviation(h, x, y, R, pitch)
        d.pop("_dev"), d.pop("_sel")
        d["fit"]["center_offset_mm"] = float(
            np.hypot(d["fit"]["center_x_mm"] - cx, d["fit"]["center_y_mm"] - cy)
        )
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
    out["normals_top_half"] = {
        "valid_fraction": float(sel.sum() / max(disk.sum(), 1)),
        "normals_deg": angle_stats(err),
    }
    out["_normal_errors"] = err
    return out


# --- flat block -------------------------------------------------------------------------


def _block_report(h: np.ndarray, pitch: float, info: dict) -> dict:
    """Height std over the central 2 × 2 mm of the block (raw, and about the best plane)."""
    H, W = h.shape
    c = max(1, int(round(1.0 / pitch)))
    patch = h[H // 2 - c : H // 2 + c, W // 2 - c : W // 2 + c]
    fin = np.isfinite(patch)
    rep = {
        "region_mm": [2 * c * pitch, 2 * c * pitch],
        "true_mm": info.get("height_mm"),
        "hole_fraction": float(1 - fin.mean()),
    }
    if fin.sum() >= 3:
        rr, cc = np.nonzero(fin)
        A = np.stack([rr, cc, np.ones_like(rr)], axis=1).astype(np.float64)
        coef, *_ = np.linalg.lstsq(A, patch[fin], rcond=None)
        rep.update(
            {
                "mean_mm": float(patch[fin].mean()),
                "std_mm": float(patch[fin].std()),
                "std_detrended_mm": float((patch[fin] - A @ coef).std()),
                "tilt_deg": float(np.degrees(np.arctan(np.hypot(*coef[:2]) / pitch))),
            }
        )
    return rep


# --- tablet -----------------------------------------------------------------------------


def wedge_depth(
    h: np.ndarray, x: np.ndarray, y: np.ndarray, wedge: dict, pitch: float, all_cut: np.ndarray
) -> float:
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


def _tablet_report(
    maps: dict, h_true: np.ndarray, obj: np.ndarray, x, y, info: dict, pitch: float
) -> dict:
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
        row = {
            "index": i,
            "nominal_depth_mm": wd["depth"],
            "true_depth_mm": wedge_depth(h_true, x, y, wd, pitch, cut),
        }
        for key, (_, h) in maps.items():
            row[f"{key}_depth_mm"] = wedge_depth(h, x, y, wd, pitch, cut)
            row[f"{key}_error_mm"] = row[f"{key}_depth_mm"] - row["true_depth_mm"]
        if "final" in maps and "structured_light" in maps:
            row["final_minus_sl_mm"] = row["final_depth_mm"] - row["structured_light_depth_mm"]
        rep["wedges"].append(row)
    summary = {"count": len(wedges)}
    for key in list(maps) + (
        ["final_minus_sl"] if {"final", "structured_light"} <= set(maps) else []
    ):
        col = f"{key}_error_mm" if key != "final_minus_sl" else "final_minus_sl_mm"
        v = np.array([r[col] for r in rep["wedges"]], float)
        v = v[np.isfinite(v)]
        if v.size:
            summary[col] = {
                "count": int(v.size),
                "mean_abs": float(np.abs(v).mean()),
                "max_abs": float(np.abs(v).max()),
                "mean_signed": float(v.mean()),
            }
    rep["wedge_summary"] = summary
    return rep


# --- photographs with ground-truth normals (DiLiGenT) -----------------------------------
