"""Shared helpers of the scan-format tests: tiny scans (8 x 10 pixels, 3 azimuths) written
to a folder, and the manifest edits the cases make."""

from __future__ import annotations

import json

import numpy as np
import pytest

from acquisition.errors import ScanFormatError
from acquisition.scan import (
    Camera,
    Geometry,
    Response,
    ScanWriter,
    load_scan,
)

H, W = 8, 10
AZ = (0.0, 120.0, 240.0)
PERIODS = (1.2, 0.6)


def _geometry(**kw) -> Geometry:
    args = dict(pixel_pitch_mm=0.0268, height=H, width=W, polar_angle_deg=35.8, azimuths_deg=AZ)
    args.update(kw)
    return Geometry(**args)


def _image(camera: Camera, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.integers(0, camera.full_scale + 1, (H, W)).astype(camera.dtype)


def _write_scan(
    folder,
    *,
    camera: Camera | None = None,
    fringes: bool = True,
    color: bool = False,
    calibration: bool = True,
    n_dark: int = 2,
    frame_format: str = "png",
    n_steps: int = 4,
):
    """Write a complete valid scan; return (folder, {frame index: image})."""
    camera = camera or Camera(16, Response("gamma", 2.2), exposures_averaged=4)
    images = {}
    roles = ["white", "background_white"]
    if color:
        roles += ["red", "green", "blue", "background_red", "background_green", "background_blue"]
    fr = ["fringe", "reference_fringe"] + (["calibration_fringe"] if calibration else [])
    with ScanWriter(
        folder,
        geometry=_geometry(),
        camera=camera,
        background_reflectance=0.95,
        phase_increases="toward_light" if fringes else None,
        calibration_height_mm=1.5 if fringes and calibration else None,
        metadata={"object": "test tablet", "operator": "pytest", "custom": [1, 2]},
        frame_format=frame_format,
    ) as w:
        for _ in range(n_dark):
            img = _image(camera, len(images))
            images[w.add_frame(img, "dark").index] = img
        for a in AZ:
            for r in roles:
                img = _image(camera, len(images))
                images[w.add_frame(img, r, azimuth_deg=a).index] = img
            if fringes:
                for r in fr:
                    for p in PERIODS:
                        for s in range(n_steps):
                            img = _image(camera, len(images))
                            f = w.add_frame(
                                img,
                                r,
                                azimuth_deg=a,
                                period_mm=p,
                                step_index=s,
                                nominal_step_deg=360.0 / n_steps,
                            )
                            images[f.index] = img
    return folder, images


def _manifest(folder) -> dict:
    return json.loads((folder / "scan.json").read_text())


def _save(folder, manifest) -> None:
    (folder / "scan.json").write_text(json.dumps(manifest, indent=1))


def _problems(folder) -> list[str]:
    with pytest.raises(ScanFormatError) as info:
        load_scan(folder)
    err = info.value
    assert err.problems and "\n" not in str(err)
    return err.problems


def _index(manifest, role, azimuth=None, period=None, step=None) -> int:
    for i, f in enumerate(manifest["frames"]):
        if (
            f["role"] == role
            and (azimuth is None or f["azimuth_deg"] == azimuth)
            and (period is None or f["period_mm"] == period)
            and (step is None or f["step_index"] == step)
        ):
            return i
    raise LookupError(role)


def _label(manifest, i) -> str:
    return f"frames[{i}] ({manifest['frames'][i]['file']})"
