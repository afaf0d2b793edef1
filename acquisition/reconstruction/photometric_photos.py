"""Photometric stereo on photographs with many lights (``reconstruct_photos``): robust and
hole-free.

:func:`solve_photos` runs on the object's pixels only (the photo set's mask, laid out as one
row for the kernels): the photometric stage's :func:`~.photometric.solve` (the Lambertian
solve, then the Ward alternation with BRDF fits on a pixel sample), a fallback for pixels the
drop rule leaves with too few observations, and, with at least
ROBUST_MIN_LIGHTS lights, the robust rounds of :mod:`kernels.ward.robust` that reject the
observations the model cannot explain and fit the diffuse falloff of real materials
(:mod:`kernels.ward.falloff`).  It returns full-frame maps plus a confidence map and the
rejected-observation count.  :func:`warm_up` loads the solve's kernels while the photographs
decode.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from kernels.lambertian import lambertian_stereo
from kernels.ward.robust import ROBUST_MIN_LIGHTS

from .photometric import WARD_SERIES, PhotometricConfig, ProgressFn, solve

__all__ = ["PhotoSolve", "solve_photos", "warm_up"]


@dataclass(frozen=True)
class PhotoSolve:
    """What :func:`solve_photos` produced (full-frame maps)."""

    normals: np.ndarray
    """(H, W, 3) float32."""
    albedo: np.ndarray
    """(H, W) float32."""
    valid: np.ndarray
    """(H, W) bool: mask pixels with at least 3 positive observations (all of them but pixels
    without data)."""
    confidence: np.ndarray
    """(H, W) float32 in [0, 1]: the robust fit's kept share of the usable observations (1
    without the robust rounds; 0 for fallback normals)."""
    rejected: np.ndarray | None
    """(H, W) int32 rejected observations per pixel (None: no robust rounds)."""
    report: dict
    """``result.json``'s ``photometric``."""
    timings: dict
    """Wall seconds per stage."""
    cpu: dict
    """CPU seconds per stage (all threads)."""


def _frame(pix, shape, a, fill=0):
    """A compact (1, P, ...) map back onto the (H, W, ...) image."""
    out = np.full((int(np.prod(shape)),) + a.shape[2:], fill, a.dtype)
    out[pix] = a[0]
    return out.reshape(tuple(shape) + a.shape[2:])


def _robust(
    stack, lights, normals, albedo, valid, ward_report, pc: PhotometricConfig, progress=None
):
    """The robust rounds on the compact stack: (normals, albedo, confidence, rejected,
    report), the maps (1, P)."""
    from kernels.ward.robust import robust_ward_refine

    lobe = bool(ward_report and ward_report.get("lobe_observed"))
    params = ward_report["params"] if lobe else {}
    per_pixel = pc.ward_mode == "per_pixel" or not lobe
    rho_L = float(params.get("rho_L") or np.median(albedo[valid]))
    r = robust_ward_refine(
        stack,
        lights,
        normals,
        albedo,
        valid,
        rho_L,
        float(params.get("rho_s", 0.0)),
        float(params.get("beta", 1.0)),
        mode="per_pixel" if per_pixel else "global",
        shadow_fraction=pc.shadow_fraction,
        refit=lobe,
        progress=progress,
    )
    use = r.valid
    n = np.where(use[..., None], r.normals, normals).astype(np.float32)
    a = np.where(use, r.albedo, albedo).astype(np.float32)
    conf = np.where(use, r.confidence, 0.0).astype(np.float32)
    n_rej = r.rejected[use]
    report = {
        "pixels": int(use.sum()),
        "params": r.params,
        "history": r.history,
        "rejected_observations": int(n_rej.sum()),
        "rejected_per_pixel": {
            "mean": float(n_rej.mean()) if n_rej.size else 0.0,
            "max": int(n_rej.max()) if n_rej.size else 0,
        },
        "per_light_rejected": r.rejected_observations[:, 0, :].sum(axis=1).tolist(),
    }
    return n, a, conf, r.rejected, report


def solve_photos(
    images: np.ndarray,
    lights: np.ndarray,
    mask: np.ndarray,
    pc: PhotometricConfig,
    *,
    where: str,
    progress: ProgressFn | None = None,
    recorder=None,
) -> PhotoSolve:
    """Photometric stereo on the ``mask`` pixels of a (K, H, W) photo stack (module doc).

    Raises
    ------
    ReliefscanError
        No pixel has ``pc.min_observations`` usable observations (``where`` names the input).
    """
    from ..export.recording import OFF

    rr = recorder if recorder is not None else OFF
    t, c = time.perf_counter(), time.process_time()
    pix = np.flatnonzero(mask)
    n_lights = len(lights)
    stack = np.ascontiguousarray(images.reshape(n_lights, -1)[:, pix])[:, None, :]
    t_lay, c_lay = time.perf_counter() - t, time.process_time() - c
    robust = pc.robust and n_lights >= ROBUST_MIN_LIGHTS
    # With the robust rounds after it (their lobe refit starts from the alternation's BRDF),
    # the alternation needs no start scan and one iteration: on ball and cat the final
    # normals are within 0.01 deg of those after two (README, Photometric stereo on
    # photographs).
    fast = (
        dict(scan=False, max_iterations=min(1, pc.ward_max_iterations))
        if robust
        else dict(coarse_max_pixels=1024)
    )
    # the photometric stage's solve (Lambertian, then Ward) on the compact stack; it records
    # nothing (its maps are (1, P)): the full-frame maps are recorded here
    ps = solve(
        stack,
        lights,
        pc,
        where=where,
        progress=progress,
        advice="",
        ward_options=dict(max_fit_pixels=pc.photo_fit_pixels, **fast),
    )
    lam = ps.lambertian
    lam_normals, lam_albedo, lam_valid = lam.normals, lam.albedo, lam.valid.copy()
    fallback = ~lam_valid
    measured = lam_valid.copy()
    t, c = time.perf_counter(), time.process_time()
    if fallback.any():
        # No pixel is left out for want of a threshold: where the drop rule leaves too few
        # observations, all the pixel's observations (shadow_fraction 0) give its normal
        # (confidence 0).  Pixels without 3 positive observations stay invalid: no data.
        lam0 = lambertian_stereo(
            stack, lights, shadow_fraction=0.0, min_observations=3, mask=fallback
        )
        use0 = fallback & lam0.valid
        lam_normals = np.where(use0[..., None], lam0.normals, lam_normals)
        lam_albedo = np.where(use0, lam0.albedo, lam_albedo)
        measured |= use0
    timings = {"lambertian": t_lay + ps.timings["lambertian"] + time.perf_counter() - t}
    cpu = {"lambertian": c_lay + ps.cpu["lambertian"] + time.process_time() - c}
    shape = mask.shape
    rr.normals(
        "photometric/lambertian/normals",
        _frame(pix, shape, lam.normals),
        _frame(pix, shape, lam.valid, False),
    )
    rr.image("photometric/lambertian/albedo", _frame(pix, shape, lam.albedo))
    rr.segmentation("photometric/lambertian/valid", _frame(pix, shape, lam.valid, False))
    normals, albedo = ps.normals, ps.albedo
    confidence = np.where(lam_valid, 1.0, 0.0).astype(np.float32)
    ward_report, robust_report, rejected = ps.report.ward, None, None
    if pc.model == "ward":
        timings["ward"], cpu["ward"] = ps.timings["ward"], ps.cpu["ward"]
        rr.series(
            "iteration",
            ward_report.get("history", ()),
            {f"photometric/ward/{k}": k for k in WARD_SERIES},
        )
    if robust:
        t, c = time.perf_counter(), time.process_time()
        normals, albedo, confidence, rejected, robust_report = _robust(
            stack, lights, normals, albedo, lam_valid, ward_report, pc, progress
        )
        timings["robust"], cpu["robust"] = time.perf_counter() - t, time.process_time() - c
        rr.series(
            "round",
            robust_report["history"],
            {"photometric/robust/rejected": "rejected", "photometric/robust/psi_kept": "psi_kept"},
        )
    normals = np.where(fallback[..., None], lam_normals, normals)
    albedo = np.where(fallback, lam_albedo, albedo)
    confidence = np.where(fallback, 0.0, confidence).astype(np.float32)
    counts = np.bincount(lam.n_used.ravel(), minlength=n_lights + 1)
    normals = _frame(pix, shape, normals.astype(np.float32))
    albedo = _frame(pix, shape, albedo.astype(np.float32))
    confidence = _frame(pix, shape, confidence)
    valid = _frame(pix, shape, measured, False)
    if rejected is not None:
        rejected = _frame(pix, shape, rejected)
        rr.image("photometric/robust/rejected", rejected.astype(np.float32))
    rr.normals("photometric/normals", normals, valid)
    rr.image("photometric/albedo", albedo)
    rr.image("photometric/confidence", confidence)
    alb = albedo[valid]
    lobe = bool(ward_report and ward_report.get("lobe_observed"))
    report = {
        "model": "ward" if lobe else "lambertian",
        "ward": ward_report,
        "valid_fraction_of_mask": float(valid.sum() / max(mask.sum(), 1)),
        "albedo": {"median": float(np.median(alb)), "mean": float(alb.mean())},
        "observations_used_histogram": counts.tolist(),
        "fallback_pixels": int(fallback.sum()),
        "robust": robust_report,
        "confidence": {
            "mean": float(confidence[valid].mean()),
            "min": float(confidence[valid].min()),
        },
    }
    return PhotoSolve(normals, albedo, valid, confidence, rejected, report, timings, cpu)


WARM_UP_SIZE = 24
"""Side (pixels) of the rendered sphere :func:`warm_up` solves."""


def _warm_up(lights: np.ndarray, pc: PhotometricConfig) -> None:
    from kernels.ward.model import ward_intensity

    s = WARM_UP_SIZE
    yy, xx = np.mgrid[0:s, 0:s]
    x, y = (xx + 0.5 - s / 2) / (s / 2.2), -(yy + 0.5 - s / 2) / (s / 2.2)
    mask = x * x + y * y < 0.8
    n = np.stack([x, y, np.sqrt(np.clip(1 - x * x - y * y, 0, 1))], -1)
    img = ward_intensity(n, lights, 0.5, 0.2, 0.15).astype(np.float32)
    solve_photos(img, lights, mask, pc, where="kernel warm-up")


def warm_up(lights: np.ndarray | None, pc: PhotometricConfig) -> None:
    """Materialize the solve's Taichi kernels while the photographs decode on other threads.

    A fresh process spends ~3 s of one core loading the kernels from Taichi's offline cache
    (the Python front end and the JIT of the cached code) on their first launch.  Taichi
    compiles on the main thread only, and the PNG decoder releases the GIL, so the caller
    decodes on a thread and calls this meanwhile: it solves a small rendered Ward sphere under
    the photo set's own ``lights`` (the kernels do not depend on the pixel count), and on two
    cores the two overlap.  Errors are ignored (an optimisation only: the real solve reports
    its own); nothing to do without lights.
    """
    if lights is None or len(lights) < 3:
        return
    try:
        _warm_up(np.asarray(lights, np.float64), pc)
    except Exception:  # noqa: BLE001, S110 - see the docstring
        pass
