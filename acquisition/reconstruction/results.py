"""The reconstruction's results: the :class:`Reconstruction` it returns, ``result.json``
assembled from the stages' reports, its recording, and the output layout written.

The outputs are assembled in a temporary sibling folder and renamed into place only when every
stage succeeded, so a failed run writes nothing into ``out``.
"""

from __future__ import annotations

import platform
import shutil
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from kernels.color import encode_color16

from .. import __version__, safety
from ..export.outputs import (
    ALBEDO_FILE,
    COLOR_FILE,
    HEIGHT_FILE,
    MASK_FILE,
    MESH_FILE,
    NORMALS_FILE,
    NORMALS_PHOTOMETRIC_FILE,
    RESULT_FILE,
    SL_AGREEMENT_FILE,
    SL_HEIGHT_FILE,
    SL_UNCERTAINTY_FILE,
    encode_normals,
    flat_metadata,
    json_safe,
    map_jobs,
    write_height,
)
from ..export.recording import Recorder
from ..scan import Scan
from ..scan.imageio import write_json_atomic, write_png
from .corrections import release_freed_memory as _release_freed_memory
from .optics import optics_report
from .structured_light import StructuredLightResult


@dataclass(frozen=True)
class OutputConfig:
    """What is written besides the maps."""

    mesh: bool = True
    """Write surface.ply (binary PLY, mm, colours and normals) when a fused height exists."""
    mesh_step: int = 1
    """Decimation: keep every k-th row and column of the height map in the mesh."""


@dataclass(frozen=True)
class Reconstruction:
    """What :func:`reconstruct` produced (arrays as written, plus result.json's content)."""

    normals: np.ndarray  # (H, W, 3) float32: the final surface's if fused, else photometric
    albedo: np.ndarray  # (H, W) float32
    mask: np.ndarray  # (H, W) bool
    result: dict
    out: Path | None
    normals_photometric: np.ndarray | None = None  # (H, W, 3) when the surface was fused
    structured: StructuredLightResult | None = None
    height: np.ndarray | None = None  # (H, W) float32 mm, the fused surface
    color: np.ndarray | None = None  # (H, W, 3) float32 linear RGB reflectance
    pixel_pitch_mm: float | None = None
    metadata: dict = field(default_factory=dict)
    extra_png: dict = field(default_factory=dict)  # file name -> uint8/uint16 map to write


def _record_inputs(rr: Recorder, scan: Scan, images: np.ndarray, lights: np.ndarray) -> None:
    """The manifest, the light directions and the corrected photometric image per azimuth."""
    manifest = Path(scan.path) / "scan.json"
    if manifest.is_file():
        rr.text("documents/scan.json", manifest.read_text(encoding="utf-8"), "application/json")
    rr.tensor("photometric/lights", lights)
    for k, a in enumerate(scan.geometry.azimuths_deg):
        rr.image(f"frames/white/az_{round(a):03d}", images[k])


def _record_result(rr: Recorder, scan: Scan, rec: Reconstruction, oc: OutputConfig) -> None:
    """The final maps, the mesh and result.json."""
    if rec.height is not None:
        rr.depth("surface/height", rec.height, meter=1000.0)
        rr.mesh(
            "surface/mesh",
            rec.height,
            scan.geometry.pixel_pitch_mm,
            colors=rec.color,
            normals=rec.normals,
            step=oc.mesh_step,
        )
    rr.normals("surface/normals", rec.normals, rec.mask)
    rr.segmentation("surface/mask", rec.mask)
    if rec.color is not None:
        rr.color("surface/color", rec.color)
    rr.text("documents/result.json", rec.result)


def _output_names(structured: bool, fused: bool | None, color: bool, oc: OutputConfig) -> list[str]:
    names = [NORMALS_FILE, ALBEDO_FILE, MASK_FILE, RESULT_FILE]
    if structured:
        names += [SL_HEIGHT_FILE, SL_AGREEMENT_FILE, SL_UNCERTAINTY_FILE]
    if fused:
        names += [HEIGHT_FILE, NORMALS_PHOTOMETRIC_FILE]
        if oc.mesh:
            names.append(MESH_FILE)
    if color:
        names.append(COLOR_FILE)
    return names


OUTPUT_KINDS = ("reconstruction",)
"""The folder kinds (:mod:`acquisition.safety` markers) ``overwrite`` may replace."""


def _write_outputs(out: Path, rec: Reconstruction, oc: OutputConfig = OutputConfig()) -> None:
    """Assemble the layout in a temporary sibling folder, then rename it into place."""
    _release_freed_memory()
    t = time.perf_counter()
    tmp = safety.prepare_partial(out, "reconstruction")  # the marker is its first file
    try:
        pitch = rec.pixel_pitch_mm
        jobs: list = []  # independent files, encoded on two threads (zlib releases the GIL)
        if rec.height is not None and oc.mesh:

            def mesh_job():
                from ..export.mesh import height_to_mesh, write_ply

                mesh = height_to_mesh(
                    rec.height, pitch, colors=rec.color, normals=rec.normals, step=oc.mesh_step
                )
                write_ply(tmp / MESH_FILE, mesh, metadata=flat_metadata(rec.metadata))

            jobs.append(mesh_job)
        if rec.structured is not None:
            sl = rec.structured
            jobs.append(lambda: write_height(tmp, SL_HEIGHT_FILE, sl.height, pitch))
            jobs.append(
                lambda: write_png(
                    tmp / SL_AGREEMENT_FILE, np.clip(sl.n_agree, 0, 255).astype(np.uint8)
                )
            )
            jobs.append(lambda: write_height(tmp, SL_UNCERTAINTY_FILE, sl.uncertainty, pitch))
        if rec.color is not None:
            jobs.append(lambda: write_png(tmp / COLOR_FILE, encode_color16(rec.color)))
        if rec.height is not None:
            jobs.append(lambda: write_height(tmp, HEIGHT_FILE, rec.height, pitch))
            jobs.append(
                lambda: write_png(
                    tmp / NORMALS_PHOTOMETRIC_FILE,
                    encode_normals(rec.normals_photometric, rec.mask),
                )
            )
        for name, image in rec.extra_png.items():
            jobs.append(lambda name=name, image=image: write_png(tmp / name, image))
        jobs += map_jobs(tmp, rec.normals, rec.albedo, rec.mask)
        with ThreadPoolExecutor(max_workers=2) as pool:
            for fut in [pool.submit(job) for job in jobs]:
                fut.result()  # the first failure propagates
        timings = rec.result.get("timings_s")
        if timings is not None:  # the seconds spent writing every output but result.json
            timings["write_outputs"] = time.perf_counter() - t
        write_json_atomic(tmp / RESULT_FILE, json_safe(rec.result))
        safety.replace_folder(tmp, out, OUTPUT_KINDS)  # an old OUT only if reliefscan wrote it
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def _software(rt) -> dict:
    return {
        "name": "reliefscan",
        "version": __version__,
        "python": platform.python_version(),
        "taichi": rt.taichi_version,
    }


def scan_result(
    scan: Scan,
    config,
    rt,
    corrector,
    deconvolution,
    photometric: dict,
    structured: dict | None,
    fusion: dict | None,
    outputs: list,
    warnings: list,
    checks: dict,
    timings: dict,
) -> dict:
    """``result.json`` of a scan's reconstruction, from the stages' reports."""
    return {
        "kind": "reconstruction",
        "software": _software(rt),
        "runtime": {"arch": rt.arch, "backend": rt.backend},
        "scan": {
            "path": str(scan.path),
            "metadata": scan.metadata,
            "pixel_pitch_mm": scan.geometry.pixel_pitch_mm,
            "image_size": [scan.geometry.height, scan.geometry.width],
            "polar_angle_deg": scan.geometry.polar_angle_deg,
            "azimuths_deg": list(scan.geometry.azimuths_deg),
            "dark_frames": corrector.n_dark,
        },
        "config": config.to_dict(),
        "optics": optics_report(config.corrections, corrector.restorer, deconvolution),
        "photometric": photometric,
        "structured_light": structured,
        "fusion": fusion,
        "outputs": outputs,
        "warnings": warnings,
        "checks": checks,
        "timings_s": timings,
    }
