"""Photometric stereo stage: the photometric images and the normals and albedo from them.

The images: one per azimuth, its white frame with the object fringe frames' means averaged in
(:func:`photometric_stack`, reading :func:`frames`).  The normals: Lambertian photometric
stereo (paper Eq. 1-3), then on the object the Ward BRDF fit and normal search (paper Eq. 4-5)
(:func:`solve`, also used by ``reconstruct_photos`` on photographs).
"""

from __future__ import annotations

import functools
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from kernels.lambertian import LambertianResult, lambertian_stereo
from kernels.structured_light import fringe_mean_coefficients

from ..errors import ReliefscanError
from ..scan import Scan
from . import preflight
from .corrections import Corrector, release_freed_memory
from .preflight import ChecksConfig
from .structured_light import StructuredLightConfig

ProgressFn = Callable[[str, int, int], None]


@dataclass(frozen=True)
class PhotometricConfig:
    """Photometric stereo: the Lambertian solve (paper Eq. 1–3), the Ward BRDF fit and normal
    search that refine it on the object (paper Eq. 4–5), and the photometric images."""

    shadow_fraction: float = 0.1
    """An observation below this fraction of the pixel's brightest is shadowed and dropped."""
    min_observations: int = 3
    """Fewer usable observations than this → the pixel is invalid."""
    model: str = "ward"
    """"ward": Lambertian start, then the Ward BRDF fit and normal search on the object
    (kept Lambertian where the fit finds no specular lobe); "lambertian": Eq. 1–3 only."""
    ward_mode: str = "per_pixel"
    """"global": ρ_L, ρ_s, β constant over the object (the paper); "per_pixel": per-pixel
    diffuse coefficient with a global lobe (ρ_s, β)."""
    ward_tol: float = 1e-3
    """Alternation ends when all three parameters change by less than this (relative)."""
    ward_max_iterations: int = 10
    """Most BRDF fits of the alternation."""
    object_min_height_mm: float = 0.1
    """With structured light, the object (where the one BRDF is fitted) is where the height
    exceeds this; the background plane keeps its Lambertian normals."""
    fringe_mean: bool = True
    """Average the fringe frames' means (the N steps of each period) into each azimuth's white
    image, weighted by their noise: the same light direction, several times the photometric
    signal.  Off, or without fringe frames, the white frames alone are used."""
    robust: bool = True
    """Photographs (``reconstruct_photos``) with at least ROBUST_MIN_LIGHTS (20) lights: after
    the Ward alternation, reject per pixel the observations the model cannot explain (cast
    shadows, highlights, interreflections) and search again (kernels.ward.robust); the
    rejected count and a confidence map are written (rejected.png, confidence.png)."""
    photo_fit_pixels: int = 4096
    """Photographs: the Ward alternation's BRDF fits use this many object pixels (an even
    stride; the normal search still runs on every pixel).  On DiLiGenT cat the lobe of a
    4096-pixel fit is within 0.4 % (rho_s) and 0.2 % (beta) of the all-pixel fit's."""

    def check(self) -> None:
        """ReliefscanError naming the mode string that is not one of its choices."""
        if self.model not in MODELS:
            raise ReliefscanError(
                f"photometric.model {self.model!r}: expected 'ward' or 'lambertian'"
            )
        if self.model == "ward":
            from kernels.ward.constants import MODES

            if self.ward_mode not in MODES:
                raise ReliefscanError(
                    f"photometric.ward_mode {self.ward_mode!r}: expected one "
                    f"of {', '.join(repr(m) for m in MODES)}"
                )


MODELS = ("ward", "lambertian")
"""The photometric models (:attr:`PhotometricConfig.model`)."""


RATIO_SAMPLE_PIXELS = 262144
"""At most about this many lit pixels (an even stride over them) give a fringe mean's level."""
RIPPLE_SAMPLE_PIXELS = 1 << 16
"""Lit pixels whose fringe-mean-to-white ratio measures the mean's ripple."""


def _as_fringe_mean(item):
    """A FringeMean, or a legacy (period_mm, mean, step_rad) tuple of four 90°-style frames."""
    from .fringe_phases import FringeMean

    if isinstance(item, FringeMean):
        return item
    period, a, step = item
    return FringeMean(float(period), a, fringe_mean_coefficients(step)[2], None, (), float(step))


def merge_fringe_means(
    white: np.ndarray, means, azimuth: float, stats: list, max_ripple: float | None = None
) -> np.ndarray:
    """Inverse-variance average of the white frame and each period's fringe mean.

    ``means`` yields :class:`acquisition.reconstruction.structured_light.FringeMean` (or legacy
    (period_mm, fringe mean a (H, W), step δ) tuples).  The fringe mean of N equal steps is
    r · white with r the pattern's mean level; r is the median ratio over well-lit pixels.  In
    white units a/r has variance (var factor / r²) σ², so its weight is r² / var factor against
    the white frame's 1.

    The guard (issue 13): a nonlinear projector leaves a ripple in the fringe mean, a function
    of the fringe phase (harmonics at multiples of N for least squares).  With a phase, the
    ratio a / (r · white) − 1 is fitted by that Fourier series over lit pixels (each pixel is its
    own reference: the same light, the same surface); a ripple above a tenth of ``max_ripple``
    is divided out, and the mean joins only where what remains (measured again) is at most
    ``max_ripple`` RMS (None: no guard).  ``stats`` receives one entry per period.
    """
    from kernels.structured_light import CompensationKernel, estimate_ratio_ripple

    finite = np.isfinite(white)
    num = np.where(finite, white, np.float32(0.0)).astype(np.float32)
    den = finite.astype(np.float32)
    lit = finite & (white > 0.2 * np.nanmax(white))
    for item in means:
        fm = _as_fringe_mean(item)
        a = fm.mean
        sel = np.flatnonzero(np.isfinite(a) & lit)
        # the median ratio of a few hundred thousand lit pixels is as good as all of them
        # (its relative standard error ~1e-5 at the frames' noise) and far cheaper at 5 Mpx
        sel = sel[:: max(1, sel.size // RATIO_SAMPLE_PIXELS)]
        ratio = float(np.median(a.ravel()[sel] / white.ravel()[sel])) if sel.size else float("nan")
        entry = {
            "azimuth_deg": azimuth,
            "period_mm": fm.period_mm,
            "step_deg": float(np.degrees(fm.step_rad)),
            "mean_level": ratio,
        }
        if not np.isfinite(ratio) or ratio <= 0.05:
            stats.append({**entry, "used": False, "reason": "no fringe mean level"})
            continue
        if max_ripple is not None and fm.phase is not None and fm.orders:
            ripple = functools.partial(
                estimate_ratio_ripple,
                phase=fm.phase,
                valid=lit,
                harmonics=fm.orders,
                max_samples=RIPPLE_SAMPLE_PIXELS,
                denominator=white,
            )
            after = before = ripple(a)
            if before is not None and before.rms > 0.1 * max_ripple:
                a = CompensationKernel(None, mean_curve=before).mean(a, fm.phase)
                after = ripple(a)
            entry["ripple_rms_before"] = None if before is None else before.rms
            entry["ripple_rms_after"] = None if after is None else after.rms
            entry["ripple_corrected"] = after is not before
            if after is None or after.rms > max_ripple:
                stats.append(
                    {
                        **entry,
                        "used": False,
                        "reason": "no ripple measurement"
                        if after is None
                        else f"ripple {after.rms:.2e} > {max_ripple:g} after correction",
                    }
                )
                continue
        weight = ratio**2 / fm.variance_factor
        ok = np.isfinite(a)  # in place, where the mean is finite (a 5 Mpx period: ~4 passes)
        np.add(num, np.float32(weight / ratio) * a, out=num, where=ok)
        np.add(den, np.float32(weight), out=den, where=ok)
        stats.append({**entry, "weight": float(weight), "used": True})
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(den > 0, num / den, np.nan).astype(np.float32)


def _frame_fringe_means(
    scan: Scan,
    corrector: Corrector,
    azimuth: float,
    lit: np.ndarray,
    min_modulation: float = StructuredLightConfig.min_modulation,
    checks: ChecksConfig | None = None,
):
    """The object fringes' means at one azimuth, read from the frames (no structured light):
    least squares with the nominal step, uncompensated phase.  Each group must show fringes
    (``min_modulation`` and ``checks``: the run's thresholds)."""
    from kernels.structured_light import estimate_phase, ripple_orders

    from .fringe_phases import FringeMean

    n = scan.phase_steps("fringe")
    for period in scan.periods("fringe"):
        frames = scan.select("fringe", azimuth_deg=azimuth, period_mm=period)
        # unrestored: the photometric images are deconvolved as a whole (restore_photometric)
        f = corrector.corrected_stack(frames, restore=False)
        preflight.check_fringes(
            f, frames, "fringe", azimuth, period, min_modulation, checks or ChecksConfig()
        )
        step = float(np.radians(frames[0].nominal_step_deg))
        res = estimate_phase(f, estimator="lsq", step_rad=step, outputs=("phase", "mean"))
        yield FringeMean(float(period), res.mean, 1.0 / n, res.phase, ripple_orders("lsq", n), step)


def frames(scan: Scan, read_fringe_means: bool) -> list:
    """The frame groups :func:`photometric_stack` reads, in its order (for
    :meth:`Corrector.prefetch`): per azimuth its white frame, then with ``read_fringe_means``
    the object fringe frames of each period."""
    groups = []
    for a in scan.geometry.azimuths_deg:
        groups.append(((scan.select("white", azimuth_deg=a)[0],), "background_white"))
        if read_fringe_means:
            groups += [
                (tuple(scan.select("fringe", azimuth_deg=a, period_mm=p)), "background_white")
                for p in scan.periods("fringe")
            ]
    return groups


def photometric_stack(
    scan: Scan,
    corrector: Corrector,
    config: PhotometricConfig = PhotometricConfig(),
    progress: ProgressFn | None = None,
    *,
    read_fringe_means: bool | None = None,
    checks: ChecksConfig | None = None,
    lit_stats: list | None = None,
    max_ripple: float | None = None,
    min_modulation: float = StructuredLightConfig.min_modulation,
) -> tuple[np.ndarray, np.ndarray, list]:
    """Corrected photometric images (K, H, W) float32, light directions (K, 3), fringe-mean stats.

    One image per azimuth: the white frame, averaged with the object fringe
    frames' means when ``config.fringe_mean`` and the scan has fringe frames
    (``read_fringe_means=False`` leaves that to the structured-light stage,
    which computes the same means from the frames it reads anyway).  ``checks`` and
    ``min_modulation`` (the run's ``structured.min_modulation``) are the signal checks'
    thresholds for the white and fringe frames read here.
    """
    az = scan.geometry.azimuths_deg
    lights = scan.geometry.light_directions()
    stack = np.empty((len(az), scan.geometry.height, scan.geometry.width), np.float32)
    if read_fringe_means is None:
        read_fringe_means = config.fringe_mean and scan.has("fringe")
    stats: list = []
    for k, a in enumerate(az):
        frames = scan.select("white", azimuth_deg=a)
        if len(frames) != 1:
            raise ReliefscanError(
                f"{scan.path}: expected one white frame at azimuth {a}°, found {len(frames)}"
            )
        stack[k] = corrector.corrected(frames[0])
        figures = preflight.check_lit(
            stack[k], frames[0], a, scan, corrector, checks or ChecksConfig()
        )  # refuses an unlit azimuth
        if lit_stats is not None:
            lit_stats.append(figures)
        if read_fringe_means:
            w = stack[k]
            lit = np.isfinite(w) & (w > 0.2 * np.nanmax(w))
            means = _frame_fringe_means(scan, corrector, a, lit, min_modulation, checks)
            stack[k] = merge_fringe_means(w, means, a, stats, max_ripple=max_ripple)
        if progress:
            progress("photometric frames", k + 1, len(az))
    return stack, lights, stats


WARD_SERIES = ("rho_L", "rho_s", "beta", "psi")
"""The Ward history's keys recorded as scalars (photometric/ward/<key>) per iteration."""


def _ward(images, lights, lam, region, pc: PhotometricConfig, progress=None, **options):
    """Ward alternation on ``region``; returns (normals, albedo, report).  ``options`` go to
    :func:`kernels.ward.ward_photometric_stereo` (``progress`` there too)."""
    from kernels.ward import ward_photometric_stereo

    if region.sum() < 16:
        return (
            lam.normals,
            lam.albedo,
            {"lobe_observed": False, "skipped": "object too small", "pixels": int(region.sum())},
        )
    options = {"max_iterations": pc.ward_max_iterations, **options}
    w = ward_photometric_stereo(
        images,
        lights,
        lam.normals,
        region,
        mode=pc.ward_mode,
        shadow_fraction=pc.shadow_fraction,
        tol=pc.ward_tol,
        progress=progress,
        **options,
    )
    if progress:
        progress("ward", 1, 1)
    report = {
        "lobe_observed": bool(w.lobe_observed),
        "mode": pc.ward_mode,
        "pixels": int(region.sum()),
        "iterations": int(w.iterations),
        "converged": bool(w.converged),
        "params": {k: (float(v) if v is not None else None) for k, v in w.params.items()},
        "history": w.history,
    }
    if not w.lobe_observed:
        report["note"] = "no specular lobe observed: the Lambertian normals and albedo are kept"
        return lam.normals, lam.albedo, report
    use = region & w.valid
    normals = np.where(use[..., None], w.normals, lam.normals).astype(np.float32)
    albedo = np.where(use, w.albedo, lam.albedo).astype(np.float32)
    return normals, albedo, report


@dataclass(frozen=True)
class PhotometricReport:
    """The photometric stage's figures (``result.json``'s ``photometric``)."""

    model: str
    """The model of the final normals: "ward" where the fit observed a specular lobe, else
    "lambertian"."""
    valid: int
    """Pixels with enough usable observations."""
    pixels: int
    """Pixels of the frame (of the photo set's mask for photographs)."""
    albedo: dict
    """Median, mean, 5th and 95th percentile of the albedo over the valid pixels."""
    observations_used_histogram: list
    """Valid pixels by the number of observations used (index = number)."""
    residual_rms_median: float
    """Median over the valid pixels of the Lambertian fit's RMS residual."""
    ward: dict | None
    """The Ward alternation's report (None: Lambertian model)."""

    def to_json(
        self, *, fringe_stats: list | None = None, lights_source: str = "nominal", lights=None
    ) -> dict:
        """``result.json``'s ``photometric`` of a scan (its fringe-mean stats and light
        directions given)."""
        d = {
            "model": "lambertian",
            "valid_fraction": self.valid / self.pixels,
            "albedo": self.albedo,
            "observations_used_histogram": self.observations_used_histogram,
            "residual_rms_median": self.residual_rms_median,
            "fringe_means_used": sum(1 for s in fringe_stats or () if s.get("used")),
            "fringe_means": fringe_stats if fringe_stats is not None else [],
            "light_directions": {"source": lights_source, "L": np.asarray(lights).tolist()},
        }
        if self.ward is not None:
            d["ward"] = self.ward
            d["model"] = self.model
        return d

    def to_json_photos(self) -> dict:
        """``result.json``'s ``photometric`` of a photo set."""
        return {
            "model": self.model,
            "ward": self.ward,
            "valid_fraction_of_mask": float(self.valid / max(self.pixels, 1)),
            "albedo": {k: self.albedo[k] for k in ("median", "mean")},
            "observations_used_histogram": self.observations_used_histogram,
        }


@dataclass(frozen=True)
class PhotometricResult:
    """What :func:`solve` produced."""

    normals: np.ndarray
    """(H, W, 3) float32: Ward where the fit observed a lobe, else Lambertian."""
    albedo: np.ndarray
    """(H, W) float32."""
    valid: np.ndarray
    """(H, W) bool: enough usable observations."""
    n_used: np.ndarray
    """(H, W): observations used per pixel (the fusion weighs normals by it)."""
    report: PhotometricReport
    timings: dict
    """Seconds of the Lambertian solve and of the Ward fit (``result.json``'s timings)."""
    cpu: dict = field(default_factory=dict)
    """CPU seconds (all threads) of the same steps."""
    lambertian: LambertianResult | None = None
    """The Lambertian solve itself (the photographs' solve continues from it)."""


def solve(
    images: np.ndarray,
    lights: np.ndarray,
    config: PhotometricConfig,
    *,
    where: str,
    hint: str = "",
    mask: np.ndarray | None = None,
    object_region: np.ndarray | None = None,
    progress: ProgressFn | None = None,
    recorder=None,
    ward_options: dict | None = None,
    advice: str = "; check exposure, dark frames and the backgrounds",
) -> PhotometricResult:
    """Lambertian photometric stereo, then (``config.model == "ward"``) the Ward fit.

    ``mask``: pixels to solve (None: all); the Ward fit runs on the valid pixels inside
    ``object_region`` (None: all valid pixels; with ``mask`` given, inside it).  ``where``
    names the input in the error raised when no pixel is valid (``hint`` follows it, and
    ``advice`` when no ``mask`` is given).  ``recorder`` gets the Lambertian and final normals
    and albedo and the Ward history.  ``ward_options`` go to the Ward fit
    (:func:`kernels.ward.ward_photometric_stereo`; the photographs' solve passes its own).
    """
    from ..export.recording import OFF

    rr = recorder if recorder is not None else OFF
    pc = config
    timings, cpu = {}, {}
    t, c = time.perf_counter(), time.process_time()
    kw = {} if mask is None else {"mask": mask}
    lam = lambertian_stereo(
        images,
        lights,
        shadow_fraction=pc.shadow_fraction,
        min_observations=pc.min_observations,
        **kw,
    )
    timings["lambertian"], cpu["lambertian"] = time.perf_counter() - t, time.process_time() - c
    if progress:
        progress("lambertian", 1, 1)
    valid = lam.valid
    n_valid = int(valid.sum())
    if n_valid == 0:
        raise ReliefscanError(
            f"{where}: no pixel has {pc.min_observations} usable "
            f"{hint}observations" + ("" if mask is not None else advice)
        )
    alb = lam.albedo[valid]
    albedo_stats = {
        "median": float(np.median(alb)),
        "mean": float(alb.mean()),
        "p05": float(np.percentile(alb, 5)),
        "p95": float(np.percentile(alb, 95)),
    }
    counts = np.bincount(lam.n_used[valid], minlength=len(lights) + 1)
    normals, albedo = lam.normals, lam.albedo
    rr.normals("photometric/lambertian/normals", lam.normals, valid)
    rr.image("photometric/lambertian/albedo", lam.albedo)
    rr.segmentation("photometric/lambertian/valid", valid)
    ward = None
    if pc.model == "ward":
        t, c = time.perf_counter(), time.process_time()
        region = valid if mask is None else valid & mask
        if object_region is not None:
            region = region & object_region
        normals, albedo, ward = _ward(
            images, lights, lam, region, pc, progress, **(ward_options or {})
        )
        timings["ward"], cpu["ward"] = time.perf_counter() - t, time.process_time() - c
        release_freed_memory()
        rr.series(
            "iteration", ward.get("history", ()), {f"photometric/ward/{k}": k for k in WARD_SERIES}
        )
    rr.normals("photometric/normals", normals, valid)
    rr.image("photometric/albedo", albedo)
    report = PhotometricReport(
        model="ward" if ward and ward["lobe_observed"] else "lambertian",
        valid=n_valid,
        pixels=int(mask.sum()) if mask is not None else valid.size,
        albedo=albedo_stats,
        observations_used_histogram=counts.tolist(),
        residual_rms_median=float(np.median(lam.residual_rms[valid])),
        ward=ward,
    )
    return PhotometricResult(normals, albedo, valid, lam.n_used, report, timings, cpu, lam)
