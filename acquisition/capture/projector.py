"""Measuring the projector's intensity response with the rig: a gray ramp on the background.

The response's model, its fit and its inverse are the scan format's
(:mod:`acquisition.scan.projector_response`); :func:`measure_projector_response` shows the
ramp, captures it and fits it (``reliefscan calibrate-projector``, and the plan's
``projector_calibration = "ramp"`` at the start of a scan).
"""

from __future__ import annotations

import time
from typing import Callable

import numpy as np

from ..devices.base import Pattern
from ..errors import ReliefscanError
from .sequence import SCENE_PROMPTS, OperatorFn, rig_operator

__all__ = ["measure_projector_response"]


def measure_projector_response(
    rig,
    *,
    levels: int = 17,
    kind: str = "gamma",
    azimuth_deg: float | None = None,
    n_dark: int = 8,
    averaging: int = 1,
    repeats: int = 4,
    operator: OperatorFn | None = None,
    progress: Callable[[int, int, str], None] | None = None,
):
    """Measure the projector's intensity response with a gray ramp on the white background.

    ``levels`` (>= 17) uniform gray drive levels from 0 to 1 (8-bit values) at
    ``azimuth_deg`` (default the rig's first), shown as they are (any pre-compensation is
    suspended), on the background alone, ``repeats`` frames each (the projector's
    frame-to-frame flicker averages down), at an exposure lowered until white does not
    saturate (restored afterwards); then dark frames with the lens capped at that exposure.
    The linear camera signal
    (the camera response undone, dark subtracted) is averaged over the pixels that are well
    lit and unsaturated at white, and
    :func:`~acquisition.scan.projector_response.fit_projector_response` fits ``kind``
    (``gamma``: γ and black level; ``lut``: a monotone table).

    Returns
    -------
    acquisition.reconstruction.calibration.ProjectorCalibration

    Raises
    ------
    ReliefscanError
        Too few usable pixels (nothing lit, or everything saturated), or a device error.
    """
    from ..reconstruction.calibration import ProjectorCalibration
    from ..scan.projector_response import fit_projector_response, ramp_levels

    v = ramp_levels(levels)
    cam, proj = rig.camera, rig.projector
    operator = rig_operator(
        rig,
        operator,
        "the projector calibration needs an operator (cap the lens, "
        "then show the bare background); run on a terminal",
    )
    az = float(azimuth_deg if azimuth_deg is not None else rig.azimuths_deg[0])
    total = n_dark + len(v) * repeats
    saved, proj.compensation = getattr(proj, "compensation", None), None
    exposure = cam.exposure_ms
    fs = 2**cam.bit_depth - 1
    try:
        if getattr(rig, "needs_operator", False):
            operator("background", SCENE_PROMPTS["background"])
        rig.set_scene("background")
        rig.stage.move_to(az)
        # an exposure at which the bare white background does not saturate: the levels near
        # white would read low (clipped noise) and bend the fitted response
        proj.show(Pattern("gray", level=1.0))
        for _ in range(8):
            probe = cam.capture(averaging, key=("projector_ramp", az, None, len(v), 99))
            if float(np.percentile(probe, 99.5)) < 0.85 * fs or cam.exposure_ms is None:
                break
            cam.exposure_ms = cam.exposure_ms * 0.6
        frames = []
        for i, level in enumerate(v):
            proj.show(Pattern("gray", level=float(level)))
            raws = [
                cam.capture(averaging, key=("projector_ramp", az, None, i, n))
                for n in range(max(1, repeats))
            ]
            frames.append(
                (
                    np.max(raws, axis=0),
                    np.mean([cam.response.linearize(r / fs) for r in raws], axis=0),
                )
            )
            if progress:
                progress((i + 1) * repeats, total, f"gray {level:.3f}")
        if getattr(rig, "needs_operator", False):
            operator("lens_capped", SCENE_PROMPTS["lens_capped"])
        rig.set_scene("lens_capped")
        proj.show(Pattern("black"))
        dark = np.mean(
            [
                cam.capture(averaging, key=("projector_dark", None, None, None, i)).astype(
                    np.float64
                )
                for i in range(max(1, n_dark))
            ],
            axis=0,
        )
        if progress:
            progress(total, total, "dark")
    finally:
        proj.compensation = saved
        if exposure is not None and cam.exposure_ms != exposure:
            cam.exposure_ms = exposure
    lin_dark = cam.response.linearize(dark / fs).astype(np.float64)
    frames = [(raw, lin - lin_dark) for raw, lin in frames]
    white_raw, white = frames[-1]
    use = (white_raw < 0.98 * fs) & (white > 0.2 * float(np.percentile(white, 99)))
    for raw, _ in frames:
        use &= raw < 0.98 * fs
    if use.sum() < 16:
        raise ReliefscanError(
            f"projector calibration: only {int(use.sum())} pixels are lit and "
            "unsaturated at white; check the exposure and the background"
        )
    signal = np.array([float(np.mean(f[use])) for _, f in frames])
    try:
        response, rms = fit_projector_response(v, signal, kind)
    except ValueError as e:
        raise ReliefscanError(f"projector calibration: {e}") from None
    return ProjectorCalibration(
        response=response,
        residual_rms=rms,
        levels=tuple(map(float, v)),
        signal=tuple(float(x / signal[-1]) for x in signal),
        azimuth_deg=az,
        pixels=int(use.sum()),
        rig=str(getattr(rig, "source", "")),
        date=time.strftime("%Y-%m-%d"),
    )
