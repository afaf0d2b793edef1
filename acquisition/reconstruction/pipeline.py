"""Stage orchestration: a scan folder in, the output layout out.

``reconstruct(scan, out)`` chains the stages of the paper's scanner -- corrections
(:mod:`.corrections`), structured light (:mod:`.structured_light`), photometric stereo
(:mod:`.photometric`: Lambertian, then Ward), fusion (:mod:`.fusion`), colour (:mod:`.colour`)
-- each where the scan has its frames, and writes the output layout of
:mod:`acquisition.export.outputs` (:mod:`.results`); ``reconstruct_photos`` runs the photometric
stage on photographs with known lights.  Every stage's settings are checked before any frame
is read; the frames the stages declare are read ahead in their order.
"""

from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from kernels import runtime

from .. import safety
from ..export.outputs import CONFIDENCE_FILE, REJECTED_FILE
from ..export.recording import OFF as _RECORDING_OFF
from ..export.recording import Recorder
from ..scan import Scan, load_scan
from . import colour as colour_stage
from . import photometric, preflight
from .calibration import Calibration, load_calibration
from .colour import ColourConfig
from .corrections import CorrectionConfig, Corrector
from .corrections import release_freed_memory as _release_freed_memory
from .fusion import FUSION_SERIES, FusionConfig, fuse
from .geometry import LightGeometryConfig
from .optics import check_config as _check_corrections
from .optics import restore_photometric, restoring_fringes
from .photometric import PhotometricConfig, ProgressFn, merge_fringe_means, photometric_stack
from .photometric_photos import solve_photos, warm_up
from .preflight import ChecksConfig
from .results import (
    OUTPUT_KINDS,
    OutputConfig,
    Reconstruction,
    _output_names,
    _record_inputs,
    _record_result,
    _software,
    _write_outputs,
    scan_result,
)
from .structured_light import StructuredLightConfig, frame_groups, structured_light
from .structured_light_report import structured_light_report

__all__ = [
    "FUSION_SERIES",
    "OUTPUT_KINDS",
    "FusionConfig",
    "OutputConfig",
    "PhotometricConfig",
    "ProgressFn",
    "ReconstructConfig",
    "Reconstruction",
    "merge_fringe_means",
    "photometric_stack",
    "reconstruct",
    "reconstruct_photos",
]


@dataclass(frozen=True)
class ReconstructConfig:
    """Everything that decides a reconstruction; saved in result.json."""

    corrections: CorrectionConfig = field(default_factory=CorrectionConfig)
    photometric: PhotometricConfig = field(default_factory=PhotometricConfig)
    structured: StructuredLightConfig = field(default_factory=StructuredLightConfig)
    fusion: FusionConfig = field(default_factory=FusionConfig)
    outputs: OutputConfig = field(default_factory=OutputConfig)
    light_geometry: LightGeometryConfig = field(default_factory=LightGeometryConfig)
    checks: ChecksConfig = field(default_factory=ChecksConfig)
    colour: ColourConfig = field(default_factory=ColourConfig)

    def to_dict(self) -> dict:
        return asdict(self)

    def check(self) -> None:
        """Every stage's settings, before any stage runs: ReliefscanError (ValueError for
        the corrections' camera-PSF settings) naming the field that is out of range."""
        _check_corrections(self.corrections)
        self.photometric.check()
        if self.structured.enabled:
            self.structured.check()
        if self.fusion.enabled:
            self.fusion.check()
        self.colour.check()


@dataclass
class _Run:
    """What every stage of one run shares: progress, recording, runtime and the timings."""

    progress: ProgressFn | None
    recorder: Recorder
    runtime: object
    allow_partial: bool
    psf_measured: dict | None = None
    """The camera PSF measured on the calibration object's printed edges (:mod:`.scan_psf`)."""
    psf_selection: dict | None = None
    """Where the restored fringe frames' heights were kept (:func:`_select_restored`)."""
    t_start: float = field(default_factory=time.perf_counter)
    timings: dict = field(default_factory=dict)
    spans: list = field(default_factory=list)
    """[name, start, end] in seconds from ``t_start``: the run's timeline (result.json)."""
    c_start: float = field(default_factory=time.process_time)

    def span(self, name: str, t0: float) -> None:
        """Record that ``name`` ran from ``t0`` (perf_counter) until now."""
        self.spans.append(
            [name, round(t0 - self.t_start, 4), round(time.perf_counter() - self.t_start, 4)]
        )


def reconstruct(
    scan: str | Path | Scan,
    out: str | Path | None,
    config: ReconstructConfig = ReconstructConfig(),
    *,
    overwrite: bool = False,
    calibration: "Calibration | str | Path | None" = None,
    progress: ProgressFn | None = None,
    recorder: Recorder | None = None,
    max_memory: int | None = None,
    allow_partial: bool = False,
) -> Reconstruction:
    """Reconstruct a scan folder into ``out`` (None: compute only, write nothing).

    Before any work: the settings of every stage (:meth:`ReconstructConfig.check`), the
    output-safety rule (:mod:`acquisition.safety`) and the memory estimate
    (:mod:`acquisition.reconstruction.preflight`; refused above ``max_memory`` bytes when
    given, else above the memory available).  Signal checks refuse a white frame that is not
    lit and fringe frames without fringes; a result valid on less than
    ``config.checks.min_valid_fraction`` of the object is refused unless ``allow_partial``.

    Stages (each only when the scan has its frames): corrections; photometric stereo;
    structured light (with the scan's calibration object, a stored ``calibration``, or
    the nominal geometry); fusion; colour map.  ``recorder``
    (:mod:`acquisition.export.recording`, default off) logs each stage's outputs to a Rerun
    recording.

    Raises
    ------
    ScanFormatError
        The scan is invalid (nothing is written).
    OutputSafetyError
        Before any work: ``out`` is, contains or lies inside the scan (or the calibration
        and its maps), is a file, cannot be written, or exists and is not empty (without
        ``overwrite``; with it, unless it is a reconstruction reliefscan wrote: see
        :mod:`acquisition.safety`).
    ReliefscanError
        A setting is out of range (before anything is read), or a stage cannot run.
    """
    config.check()
    run = _Run(progress, recorder if recorder is not None else _RECORDING_OFF, None, allow_partial)
    out = Path(out) if out is not None else None
    t = time.perf_counter()
    if not isinstance(scan, Scan):
        scan = load_scan(scan)
    cal_path = None
    if calibration is not None and not isinstance(calibration, Calibration):
        cal_path = calibration
        calibration = load_calibration(calibration)
    if out is not None:  # before any work: OUT must not touch the scan or the calibration
        safety.check_output(
            out,
            safety.scan_inputs(scan) + safety.calibration_inputs(cal_path, calibration),
            kinds=OUTPUT_KINDS,
            overwrite=overwrite,
        )
    run.timings["load_scan"] = time.perf_counter() - t
    run.span("load_scan", t)
    preflight.check_reconstruct_memory(scan, max_memory)

    t = time.perf_counter()
    run.runtime = runtime.ensure_initialized()
    run.span("taichi_init", t)
    t = time.perf_counter()
    maps = calibration.maps if calibration is not None else None
    with Corrector(
        scan, config.corrections, saved_flats=maps.flat if maps is not None else None
    ) as corrector:
        run.span("dark_frames", t)
        config = _measure_camera_psf(scan, config, corrector, run)
        return _stages(scan, out, config, calibration, corrector, run, t)


def _select_restored(
    scan: Scan, corrector: Corrector, config: ReconstructConfig, calibration, sl, run: _Run
):
    """The structured-light heights of the frames as captured beside the restored ones, and
    per pixel the better of the two (:func:`.optics.select_restored_heights`)."""
    from .optics import select_restored_heights

    t = time.perf_counter()
    restorer, corrector.restorer = corrector.restorer, None
    try:
        lgc = config.light_geometry
        plain = structured_light(
            scan,
            corrector,
            config.structured,
            calibration,
            None,
            light_geometry=lgc if lgc.measure else None,
            checks=config.checks,
        )
    finally:
        corrector.restorer = restorer
    sl, report = select_restored_heights(sl, plain, config.corrections.fringe_restoration_select_k)
    report["seconds"] = time.perf_counter() - t
    run.psf_selection = report
    run.span("structured_light_as_captured", t)
    return sl


def _measure_camera_psf(
    scan: Scan, config: ReconstructConfig, corrector: Corrector, run: _Run
) -> ReconstructConfig:
    """With no camera PSF given, the one measured from the scan's calibration object (when
    its manifest names printed edges), switched on when it is large enough to compensate."""

    from .scan_psf import SOURCE, measure_scan_psf

    cc = config.corrections
    if not cc.camera_psf_from_scan or cc.camera_psf_sigma_px > 0 or cc.camera_psf_source:
        return config
    t = time.perf_counter()
    m = measure_scan_psf(scan, corrector)
    if m is None:
        return config
    run.timings["camera_psf_measurement"] = time.perf_counter() - t
    run.span("camera_psf_measurement", t)
    sigma, unc = m["sigma_px"], m["sigma_uncertainty_px"]
    m["compensated"] = bool(
        sigma is not None and sigma >= cc.camera_psf_min_px and sigma >= 3.0 * unc
    )
    run.psf_measured = m
    if not m["compensated"]:
        return config
    cc = replace(cc, camera_psf_sigma_px=float(sigma), camera_psf_source=SOURCE)
    corrector.use_camera_psf(cc)
    return replace(config, corrections=cc)


def _frame_plan(
    scan: Scan, config: ReconstructConfig, calibration, run_sl: bool, share: bool
) -> list:
    """Every frame group the stages read after the dark frames, in their order, as each
    stage declares it (photometric images, structured light, colour)."""
    plan = photometric.frames(
        scan,
        read_fringe_means=(config.photometric.fringe_mean and scan.has("fringe")) and not share,
    )
    if run_sl:
        plan += frame_groups(
            scan,
            calibration is None and scan.has("calibration_fringe"),
            reference=calibration is None or calibration.maps is None,
        )
    return plan + colour_stage.frames(scan, config.colour)


def _stages(
    scan: Scan,
    out: Path | None,
    config: ReconstructConfig,
    calibration,
    corrector: Corrector,
    run: _Run,
    t_corrections: float,
) -> Reconstruction:
    """The stages of :func:`reconstruct` once the scan is loaded and its corrector made."""
    rr, timings = run.recorder, run.timings
    t_photometric_frames = time.perf_counter()
    run_sl = config.structured.enabled and scan.has("fringe")
    # restored fringe frames (camera PSF) must not reach the photometric images: read their
    # means apart, from the frames as captured
    share = run_sl and config.photometric.fringe_mean and not restoring_fringes(config.corrections)
    corrector.prefetch(_frame_plan(scan, config, calibration, run_sl, share))
    max_ripple = config.structured.fringe_mean_max_ripple
    lit_stats: list = []
    images, lights, fringe_stats = photometric_stack(
        scan,
        corrector,
        config.photometric,
        run.progress,
        read_fringe_means=None if not share else False,
        checks=config.checks,
        lit_stats=lit_stats,
        max_ripple=max_ripple,
        min_modulation=config.structured.min_modulation,
    )
    timings["corrections"] = time.perf_counter() - t_corrections
    run.span("photometric_frames", t_photometric_frames)

    sl = sl_report = None
    warnings: list = []
    lights_source = "nominal"
    if run_sl:
        t = time.perf_counter()

        def on_azimuth(k, means):  # the fringe means join the photometric images
            images[k] = merge_fringe_means(
                images[k], means, scan.geometry.azimuths_deg[k], fringe_stats, max_ripple=max_ripple
            )

        lgc = config.light_geometry
        sl = structured_light(
            scan,
            corrector,
            config.structured,
            calibration,
            run.progress,
            on_azimuth=on_azimuth if share else None,
            recorder=rr,
            light_geometry=lgc if lgc.measure else None,
            checks=config.checks,
        )
        if (
            restoring_fringes(config.corrections)
            and config.corrections.fringe_restoration_select_k > 0
        ):
            sl = _select_restored(scan, corrector, config, calibration, sl, run)
        timings["structured_light"] = time.perf_counter() - t
        run.span("structured_light", t)
        preflight.check_structured_height(
            sl.height, sl.per_azimuth, config.structured.min_agree, str(scan.path)
        )
        _release_freed_memory()
        sl_report, measured, warnings = structured_light_report(sl, scan, lgc)
        if measured is not None:  # the true light directions, from the scan itself
            lights, lights_source = measured, "measured"
        rr.depth("structured_light/height", sl.height)
        rr.segmentation("structured_light/agreement", sl.n_agree)
    if rr.enabled:
        _record_inputs(rr, scan, images, lights)

    t = time.perf_counter()
    images, deconvolution = restore_photometric(images, config.corrections)  # camera PSF
    if deconvolution is not None:
        timings["photometric_deconvolution"] = time.perf_counter() - t
        run.span("photometric_deconvolution", t)
    t = time.perf_counter()
    pc = config.photometric
    obj = None if sl is None else np.nan_to_num(sl.height, nan=0.0) > pc.object_min_height_mm
    ps = photometric.solve(
        images,
        lights,
        pc,
        where=str(scan.path),
        hint="white ",
        object_region=obj,
        progress=run.progress,
        recorder=rr,
    )
    timings.update(ps.timings)
    run.span("photometric", t)
    images = None  # the photometric images are not needed again (frees them)
    valid = ps.valid

    fused = None
    mask = valid
    if sl is not None and config.fusion.enabled:
        t = time.perf_counter()
        fused = fuse(
            ps.normals,
            sl.height,
            valid,
            scan.geometry.pixel_pitch_mm,
            config.fusion,
            sl.uncertainty,
            ps.n_used,
            camera_psf_sigma_px=config.corrections.camera_psf_sigma_px,
            progress=run.progress,
            recorder=rr,
        )
        mask = valid & np.isfinite(fused.height)
        timings["fusion"] = fused.seconds
        run.span("fusion", t)

    t = time.perf_counter()
    color, seconds = colour_stage.colour(scan, corrector, ps.albedo, valid, config.colour)
    if color is not None:
        timings["color"] = seconds
        run.span("color", t)

    if obj is not None and obj.any():  # the object: where the structured light sees it
        region, what = obj, f"object (structured-light height above {pc.object_min_height_mm:g} mm)"
    else:
        region, what = np.ones_like(mask), "frame"
    checks = preflight.check_valid_fraction(
        mask, region, what, str(scan.path), config.checks, run.allow_partial
    )
    checks["white_frames"] = lit_stats
    result = scan_result(
        scan,
        config,
        run.runtime,
        corrector,
        deconvolution,
        ps.report.to_json(fringe_stats=fringe_stats, lights_source=lights_source, lights=lights),
        sl_report.to_json() if sl_report is not None else None,
        fused.report.to_json() if fused is not None else None,
        _output_names(sl is not None, fused is not None, color is not None, config.outputs),
        warnings,
        checks,
        timings,
    )
    if run.psf_measured is not None:
        result["optics"]["camera_psf_measured"] = run.psf_measured
    if run.psf_selection is not None and result["optics"].get("fringe_deconvolution"):
        result["optics"]["fringe_deconvolution"]["height_selection"] = run.psf_selection
    rec = Reconstruction(
        fused.normals if fused is not None else ps.normals,
        ps.albedo,
        mask,
        result,
        out,
        normals_photometric=ps.normals if fused is not None else None,
        structured=sl,
        height=fused.height if fused is not None else None,
        color=color,
        pixel_pitch_mm=scan.geometry.pixel_pitch_mm,
        metadata=scan.metadata,
    )
    timings["total"] = time.perf_counter() - run.t_start
    result["timeline"] = _timeline(run, corrector)
    if rr.enabled:
        rr.stage_timeline(result["timeline"])
        _record_result(rr, scan, rec, config.outputs)
    if out is not None:
        _write_outputs(out, rec, config.outputs)
    return rec


def _timeline(run: _Run, corrector: Corrector) -> dict:
    """Where the run's seconds went (result.json ``timeline``): each stage's [name, start,
    end] from the start of :func:`reconstruct`, the gaps between them, the reading of frames
    (worker threads' busy spans, the stages' waits for frames) and CPU seconds."""
    spans = sorted(run.spans, key=lambda s: s[1])
    total = time.perf_counter() - run.t_start
    covered, gaps, last = 0.0, [], 0.0
    for _, a, b in spans:
        if a > last + 1e-3:
            gaps.append([round(last, 4), round(a, 4)])
        covered += max(0.0, b - max(a, last))
        last = max(last, b)
    reading = corrector.timeline.to_json(run.t_start)
    return {
        "stages": spans,
        "total_s": round(total, 4),
        "outside_stages_s": round(total - covered, 4),
        "gaps": gaps,
        "reading": reading,
        "cpu_s": round(time.process_time() - run.c_start, 3),
        "note": "seconds from the start of reconstruct (the process's own start, imports "
        "and writing the outputs are outside: timings_s.write_outputs)",
    }


def reconstruct_photos(
    photos: str | Path,
    out: str | Path | None,
    config: ReconstructConfig = ReconstructConfig(),
    *,
    overwrite: bool = False,
    progress: ProgressFn | None = None,
    recorder: Recorder | None = None,
    images: str | None = None,
    response: str = "auto",
    max_memory: int | None = None,
    allow_partial: bool = False,
) -> Reconstruction:
    """Photometric stereo on photographs with known lights (DiLiGenT folder or RTI ``.lp``).

    Same output layout as :func:`reconstruct`, from the same photometric stage
    (:func:`acquisition.reconstruction.photometric.solve`).  The images are used as they
    are (no dark or flat-field frames exist for them); the view direction is
    (0, 0, 1) at every pixel, as is customary for these data.  ``recorder`` as for
    :func:`reconstruct` (the photometric entities only).  ``images``: the subset to use,
    1-based ("21-96", "1,3,5-9"); ``response``: "auto", "linear" or "srgb"
    (:func:`acquisition.scan.photos.load_photo_set`); ``max_memory`` and ``allow_partial`` as
    for :func:`reconstruct` (the object is the photo set's mask).
    """
    from ..scan.photos import load_photo_set, photo_inputs, photo_lights

    config.photometric.check()
    rr = recorder if recorder is not None else _RECORDING_OFF
    t_start, c_start = time.perf_counter(), time.process_time()
    out = Path(out) if out is not None else None
    if out is not None:  # before any work: OUT must not touch the photographs
        safety.check_output(out, photo_inputs(photos), kinds=OUTPUT_KINDS, overwrite=overwrite)
    preflight.check_photometric_memory(photos, images, max_memory)
    rt = runtime.ensure_initialized()
    t, c = time.perf_counter(), time.process_time()
    sat = config.corrections.saturation
    with ThreadPoolExecutor(max_workers=1) as pool:
        # the photographs decode on threads while the solve's kernels load from Taichi's
        # cache on this one (Taichi compiles on the main thread only)
        loading = pool.submit(
            load_photo_set,
            photos,
            saturation=sat if sat < 1.0 else None,
            images=images,
            response=response,
        )
        warm_up(photo_lights(photos, images), config.photometric)
        ps = loading.result()
    timings = {"load_photos": time.perf_counter() - t}
    cpu = {"load_photos": time.process_time() - c}  # CPU seconds, all threads (+ warm-up)
    rr.tensor("photometric/lights", ps.lights)
    # saturated observations are already NaN (judged on the raw channels)
    res = solve_photos(
        ps.images,
        ps.lights,
        ps.mask,
        config.photometric,
        where=str(ps.source),
        progress=progress,
        recorder=rr,
    )
    timings.update(res.timings)
    cpu.update(res.cpu)
    checks = preflight.check_valid_fraction(
        res.valid, ps.mask, "mask", str(ps.source), config.checks, allow_partial
    )
    result = {
        "kind": "reconstruction",
        "software": _software(rt),
        "runtime": {"arch": rt.arch, "backend": rt.backend},
        "photos": {
            "path": str(ps.source),
            "layout": ps.layout,
            "images": len(ps.files),
            "image_size": list(ps.images.shape[1:]),
            "image_numbers": list(ps.numbers),
            "selection": images,
            "response": ps.response,
        },
        "config": config.to_dict(),
        "photometric": res.report,
        "checks": checks,
        "timings_s": timings,
        "cpu_s": cpu,
    }
    extra = {CONFIDENCE_FILE: np.round(np.clip(res.confidence, 0, 1) * 255).astype(np.uint8)}
    if res.rejected is not None:
        extra[REJECTED_FILE] = np.clip(res.rejected, 0, 65535).astype(np.uint16)
    rec = Reconstruction(res.normals, res.albedo, res.valid, result, out, extra_png=extra)
    timings["total"] = time.perf_counter() - t_start
    cpu["total"] = time.process_time() - c_start
    rr.text("documents/result.json", result)
    if out is not None:
        _write_outputs(out, rec, config.outputs)
    return rec
