"""Fusion stage: the photometric normals and the structured-light height made one surface.

:func:`fuse` runs the configured method (:class:`FusionConfig`) and records its history; it
reads no frames.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace

import numpy as np

from ..errors import ReliefscanError
from .report_json import fields_json


@dataclass(frozen=True)
class FusionConfig:
    """Surface fusion of the photometric normals and the structured-light height."""

    enabled: bool = True
    """Fuse when a structured-light height exists."""
    method: str = "lsq"
    """"lsq" (default): one weighted least-squares problem over the map (forward-difference
    normal constraints and position terms weighted by their measured variances,
    discontinuities cut), solved by multigrid-preconditioned conjugate gradients
    (kernels.fusion.fuse_lsq); "paper": the paper's Jacobi sweep of Eq. 9-15; "sor":
    red-black over-relaxed sweeps on the paper's energy (its minimizer in far fewer sweeps)."""
    min_sweeps: int = 10
    """paper / sor: the paper's minimum number of sweeps."""
    max_sweeps: int = 2000
    """paper / sor: cap on sweeps."""
    tol_fraction_of_pitch: float = 0.01
    """paper / sor: stop when the mean adjustment is below this × χ (the paper: χ/100)."""
    median_size: int = 3
    """paper / sor: median filter window of the structured-light height (holes excluded, not
    spread).  3×3 removes isolated outliers; 5×5 lifts V-groove bottoms (tablet at 26.8 µm:
    wedges 22 µm shallow with 5×5, 7 µm with 3×3).  lsq weighs the unfiltered height."""
    max_slope_deg: float = 80.0
    """paper / sor: slope terms are dropped where the structured light sees a steeper step
    across the central difference (a silhouette or a cliff the normals cannot represent), and
    where the photometric normal is tilted beyond this: there the height follows the
    structured light alone."""
    lsq_max_slope_deg: float = 87.0
    """lsq: normals tilted beyond this give no constraint (the weights already fall as
    n_z^4: a steep normal's slope is uncertain)."""
    lsq_crease_deg: float = 10.0
    """lsq: neighbouring normals differing by more than this are a crease (a V-groove's
    bottom or rim): no constraint across it, and the final normals do not difference across
    it."""
    lsq_step_sigmas: float = 8.0
    """lsq: a step (silhouette, cliff) where the structured light's difference between
    neighbours disagrees with the normals' by more than this many standard deviations."""
    lsq_sl_weight: float = 1.0
    """lsq: scale of the position weights 1 / sl_uncertainty^2."""
    lsq_bias_window_px: int = 0
    """lsq: box (pixels, odd; 0 = off, the default) over which the normals' differences are
    corrected toward the structured light's (their low-frequency bias, after Nehab et al.
    2005).  Off by default: on the simulated ball bearing it imports the structured light's
    own mid-scale errors at the apex (README, Fusion)."""
    lsq_robust_iterations: int = 2
    """lsq: reweighting steps (outlier normals down-weighted), then the check for
    structured-light noise beyond its uncertainty."""
    lsq_robust_c: float = 2.0
    """lsq: Cauchy scale of the normals' misfit, in units of their noise."""
    lsq_sl_noise_ratio: float = 4.0
    """lsq: position weights are scaled down by the structured light's band residual over
    its prediction when that ratio exceeds this."""
    lsq_shadow_weight: bool = True
    """lsq: weight each normal by its share of unshadowed observations (a normal from fewer
    lights is noisier)."""
    lsq_tol_sl_fraction: float = 0.1
    """lsq: a solve stops when an iteration changes the height by less (RMS) than this × the
    structured light's median uncertainty."""
    lsq_max_iterations: int = 100
    """lsq: cap on conjugate-gradient iterations per solve."""
    lsq_sl_blur_px: float = 0.0
    """lsq: Gaussian sigma (camera pixels) of a blur the fringe frames went through; its bias
    (sigma^2 / 2 x the fused surface's Laplacian) joins the structured light's uncertainty
    (kernels.fusion.fuse_lsq ``sl_blur_px``).  Off (0) by default: measured on the realistic
    rig it rescues a sphere's blurred rim (mouseball: final normals 2.4 -> 0.72 x the
    photometric ones) but hides true steps from the step test (flat block with --camera-psf:
    RMS 0.39 -> 28 um) and costs the ideal ball bearing 3x in height (README, Fusion)."""
    lsq_rim_test: bool = True
    """lsq: the rim test (kernels.fusion.rim): structured-light pixels that the normals tie to
    no surface of their own (a strip along a step: a blurred silhouette's or cliff's mixed
    pixels) keep their part in the step test but lose their position term, and holes across
    a silhouette are not filled from the normals; what no normal link ties to a trusted pixel
    is left out of the surface and the mask (README, Fusion)."""
    lsq_rim_min_blur_px: float = 0.3
    """lsq: the rim test runs on a scan only when its camera PSF (declared with --camera-psf or
    measured on the calibration plate's printed edge; ``CorrectionConfig.camera_psf_sigma_px``)
    is at least this sigma, in camera pixels: mixed pixels come from the blur.  On a sharp
    image the test has nothing to find and would only cost narrow true features: at a coarse
    pitch (a 0.25 mm tablet preview) the wedges are one or two pixels wide and it left a third
    of the object out.  0: run it whatever the blur."""
    band_report: bool = True
    """Report the frequency split in result.json (band table of final − SL and final −
    integrated normals)."""

    def check(self) -> None:
        """ReliefscanError naming the method when it is not one of kernels.fusion's."""
        from kernels.fusion import FUSION_METHODS

        if self.method not in FUSION_METHODS:
            raise ReliefscanError(
                f"fusion.method {self.method!r}: expected one of "
                f"{', '.join(repr(m) for m in FUSION_METHODS)}"
            )
        if not float(self.lsq_rim_min_blur_px) >= 0.0:
            raise ReliefscanError(
                f"fusion.lsq_rim_min_blur_px {self.lsq_rim_min_blur_px!r}: "
                "expected a sigma >= 0 camera pixels"
            )


@dataclass(frozen=True)
class LsqFusionReport:
    """The lsq fusion's figures (``result.json``'s ``fusion`` with method "lsq")."""

    iterations: int
    """Conjugate-gradient iterations over all solves."""
    converged: bool
    solves: list
    """Per solve: iterations, converged, seconds, start_residual."""
    normal_sigma_deg: float
    sl_sigma_median_mm: float
    sl_noise_ratio: float
    sl_weight_scale: float
    crossover_wavelength_px: float
    crossover_wavelength_mm: float
    bias_correction_rms_mm: float
    sl_blur_px: float
    sl_blur_rms_mm: float | None
    rim_test: bool
    """Whether the rim test (``FusionConfig.lsq_rim_test``) ran."""
    counts: dict
    unmeasured_fraction: float
    seconds: float
    timings_s: dict
    history: list
    """Per CG iteration: solve, residual, RMS update (mm)."""
    frequency_bands: dict | None = None
    method: str = "lsq"

    def to_json(self) -> dict:
        return fields_json(self, optional=("frequency_bands",), first=("method",))


@dataclass(frozen=True)
class PaperFusionReport:
    """The paper's fusion's figures (``result.json``'s ``fusion`` with its sweep method)."""

    method: str
    sweeps: int
    converged: bool
    slope_terms_dropped_fraction: float
    tol_mm: float
    energy_start: float
    seconds: float
    history: list
    """Per sweep: mean adjustment (mm), energy."""
    frequency_bands: dict | None = None

    def to_json(self) -> dict:
        return fields_json(self, optional=("frequency_bands",))


@dataclass(frozen=True)
class FusionResult:
    """What :func:`fuse` produced."""

    height: np.ndarray
    """(H, W) float32 mm, the fused surface (NaN where undetermined)."""
    normals: np.ndarray
    """(H, W, 3) float32, the fused surface's normals."""
    report: LsqFusionReport | PaperFusionReport
    """``result.json``'s ``fusion`` (``report.to_json()``): the method's figures, history and
    frequency bands."""
    seconds: float


def fuse(
    normals,
    h_sl,
    valid,
    pitch,
    config: "FusionConfig",
    sl_uncertainty=None,
    n_used=None,
    *,
    camera_psf_sigma_px=None,
    progress=None,
    recorder=None,
) -> FusionResult:
    """The fusion stage: :func:`_fuse` timed, its history recorded (``recorder``).

    ``camera_psf_sigma_px``: the scan's camera blur (declared or measured), when known; the rim
    test runs only when it is at least ``config.lsq_rim_min_blur_px`` (None: as configured).
    """
    from ..export.recording import OFF
    from .corrections import release_freed_memory

    if (
        camera_psf_sigma_px is not None
        and config.lsq_rim_test
        and camera_psf_sigma_px < config.lsq_rim_min_blur_px
    ):
        config = replace(config, lsq_rim_test=False)  # a sharp image has no mixed pixels
    rr = recorder if recorder is not None else OFF
    t = time.perf_counter()
    height, n, report = _fuse(normals, h_sl, valid, pitch, config, sl_uncertainty, n_used)
    seconds = time.perf_counter() - t
    release_freed_memory()
    if progress:
        progress("fusion", 1, 1)
    timeline, fields = FUSION_SERIES["lsq" if config.method == "lsq" else "paper"]
    rr.series(timeline, report.history, fields)
    return FusionResult(height, n, report, seconds)


FUSION_SERIES = {
    "lsq": (
        "cg_iteration",
        {"fusion/residual": "residual", "fusion/rms_update_mm": "rms_update_mm"},
    ),
    "paper": (
        "sweep",
        {"fusion/mean_adjustment_mm": "mean_adjustment_mm", "fusion/energy": "energy"},
    ),
}
"""Rerun timeline and scalar series of each fusion method's history (sor as paper)."""


def _fuse(normals, h_sl, valid, pitch, fc: FusionConfig, sl_uncertainty=None, n_used=None):
    """Fused height, the final surface's normals, and the fusion report."""
    from kernels.fusion import FUSION_METHODS

    if fc.method not in FUSION_METHODS:
        raise ReliefscanError(
            f"fusion.method {fc.method!r}: expected one of "
            f"{', '.join(repr(m) for m in FUSION_METHODS)}"
        )
    if fc.method == "lsq":
        height, n, report, links = _fuse_lsq(
            normals, h_sl, valid, pitch, fc, sl_uncertainty, n_used
        )
    else:
        height, n, report, links = _fuse_paper(normals, h_sl, valid, pitch, fc)
    if fc.band_report:
        from kernels.fusion import frequency_bands

        t = time.perf_counter()
        bands = frequency_bands(
            height, h_sl, normals, pitch, use_x=links[0], use_y=links[1], valid=valid
        )
        bands["seconds"] = time.perf_counter() - t
        report = replace(report, frequency_bands=bands)
    return height, n, report


def _fuse_lsq(normals, h_sl, valid, pitch, fc: FusionConfig, sl_uncertainty, n_used):
    from kernels.fusion import fuse_lsq

    blur = fc.lsq_sl_blur_px
    weight = None
    if fc.lsq_shadow_weight and n_used is not None and n_used.max() > 0:
        weight = np.clip(n_used.astype(np.float32) / float(n_used.max()), 0.0, 1.0)
    try:
        f = fuse_lsq(
            normals,
            h_sl,
            pitch,
            sl_uncertainty=sl_uncertainty,
            valid=valid,
            normal_weight=weight,
            max_slope_deg=fc.lsq_max_slope_deg,
            crease_deg=fc.lsq_crease_deg,
            step_sigmas=fc.lsq_step_sigmas,
            sl_weight=fc.lsq_sl_weight,
            bias_window_px=fc.lsq_bias_window_px,
            robust_iterations=fc.lsq_robust_iterations,
            robust_c=fc.lsq_robust_c,
            sl_noise_ratio=fc.lsq_sl_noise_ratio,
            tol_sl_fraction=fc.lsq_tol_sl_fraction,
            max_iterations=fc.lsq_max_iterations,
            sl_blur_px=blur,
            rim_test=fc.lsq_rim_test,
        )
    except ValueError as exc:  # an option out of range (the fields are lsq_<option>)
        raise ReliefscanError(f"fusion (lsq): {exc}") from None
    history, k = [], 0
    for s, solve in enumerate(f.solves):
        for it, (res, upd) in enumerate(zip(solve["residuals"][1:], solve["rms_update_mm"])):
            k += 1
            history.append(
                {
                    "cg_iteration": k,
                    "solve": s + 1,
                    "solve_iteration": it + 1,
                    "residual": res,
                    "rms_update_mm": upd,
                }
            )
    report = LsqFusionReport(
        iterations=k,
        converged=all(s["converged"] for s in f.solves),
        solves=[
            {key: s[key] for key in ("iterations", "converged", "seconds")}
            | {"start_residual": s["residuals"][0]}
            for s in f.solves
        ],
        normal_sigma_deg=f.normal_sigma_deg,
        sl_sigma_median_mm=f.sl_sigma_median_mm,
        sl_noise_ratio=f.sl_noise_ratio,
        sl_weight_scale=f.sl_weight_scale,
        crossover_wavelength_px=f.crossover_px,
        crossover_wavelength_mm=f.crossover_px * pitch,
        bias_correction_rms_mm=f.bias_rms_mm,
        sl_blur_px=blur,
        sl_blur_rms_mm=f.sl_blur_rms_mm,
        rim_test=fc.lsq_rim_test,
        counts=f.counts,
        unmeasured_fraction=f.counts["unmeasured"] / max(f.counts["pixels"], 1),
        seconds=float(f.seconds),
        timings_s=f.timings,
        history=history,
    )
    return f.height.astype(np.float32), f.normals, report, (f.link_x, f.link_y)


def _fuse_paper(normals, h_sl, valid, pitch, fc: FusionConfig):
    from kernels.fusion import fuse_height
    from kernels.relight import normals_from_height

    slope_ok = valid & _no_cliff(h_sl, pitch, fc.max_slope_deg)
    slope_ok &= np.nan_to_num(normals[..., 2]) > np.cos(np.radians(fc.max_slope_deg))
    f = fuse_height(
        normals,
        h_sl,
        pitch,
        slope_ok,
        method=fc.method,
        min_sweeps=fc.min_sweeps,
        max_sweeps=fc.max_sweeps,
        tol=fc.tol_fraction_of_pitch * pitch,
        median_size=fc.median_size,
    )
    height = f.height.astype(np.float32)
    n = normals_from_height(height, pitch).astype(np.float32)
    report = PaperFusionReport(
        method=f.method,
        sweeps=int(f.sweeps),
        converged=bool(f.converged),
        slope_terms_dropped_fraction=float(1.0 - slope_ok.mean()),
        tol_mm=float(f.tol_mm),
        energy_start=float(f.energy_start),
        seconds=float(f.seconds_total),
        history=[
            {k: (float(v) if isinstance(v, (float, np.floating)) else v) for k, v in h.items()}
            for h in f.history
        ],
    )
    links = (slope_ok & np.roll(slope_ok, -1, axis=1), slope_ok & np.roll(slope_ok, -1, axis=0))
    return height, n, report, links


def _no_cliff(h_sl: np.ndarray, pitch: float, max_slope_deg: float) -> np.ndarray:
    """False where the structured-light height steps by more than tan(max) · 2χ across a
    pixel's central difference, horizontally or vertically (NaN neighbours: no evidence)."""
    limit = 2.0 * pitch * np.tan(np.radians(max_slope_deg))
    h = np.pad(h_sl.astype(np.float64), 1, mode="edge")
    with np.errstate(invalid="ignore"):
        dx = np.abs(h[1:-1, 2:] - h[1:-1, :-2])
        dy = np.abs(h[2:, 1:-1] - h[:-2, 1:-1])
    return ~((dx > limit) | (dy > limit))
