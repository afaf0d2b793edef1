"""Phase-to-height calibration and the rig's saved maps, from a scan's frames.

:func:`calibrate` measures the constants c per azimuth on the calibration object's frames;
:func:`save_rig_maps` stores a calibration with the reference-plane phases and the flat-fields
measured on a scan (see :class:`acquisition.reconstruction.calibration.RigMaps`).  Both reuse
the per-azimuth phase helpers of :mod:`acquisition.reconstruction.structured_light`.
"""

from __future__ import annotations

import numpy as np

from ..errors import ReliefscanError
from ..scan import Scan
from .calibration import Calibration
from .corrections import Corrector
from .fringe_phases import _reference, _role_phases
from .preflight import ChecksConfig
from .structured_light import (
    ProgressFn,
    StructuredLightConfig,
    _azimuth_calibration,
    _calibration,
    _calibration_scan_ok,
    frame_groups,
)


def calibrate(
    scan: Scan,
    corrector: Corrector,
    config: StructuredLightConfig = StructuredLightConfig(),
    progress: ProgressFn | None = None,
    *,
    checks: ChecksConfig | None = None,
) -> Calibration:
    """Phase-to-height constants per azimuth from the scan's calibration object frames
    (``checks``: the signal checks' thresholds, see :func:`structured_light`)."""
    config.check()
    _calibration_scan_ok(scan)
    periods = scan.periods("calibration_fringe")
    azimuths = scan.geometry.azimuths_deg
    corrector.prefetch(frame_groups(scan, calibrate_only=True))
    out = []
    for k, a in enumerate(azimuths):
        ref, comps, _, _ = _reference(
            scan, corrector, config, a, periods, measure_steps=False, checks=checks
        )
        out.append(_azimuth_calibration(scan, corrector, config, a, periods, ref, comps, checks))
        if progress:
            progress("calibration", k + 1, len(azimuths))
    return _calibration(scan, periods, out)


def save_rig_maps(
    scan: Scan,
    corrector: Corrector,
    calibration: Calibration,
    path,
    progress: ProgressFn | None = None,
    config: StructuredLightConfig = StructuredLightConfig(),
) -> Calibration:
    """Save ``calibration`` at ``path`` with the rig's maps measured on ``scan``.

    The maps (see :class:`acquisition.reconstruction.calibration.RigMaps`): per azimuth and fringe period
    the reference-plane phase (``config.estimator``'s, uncompensated: the compensation is
    estimated again from it at each reconstruction) and its step, and the flat-field of every
    background role.  They go to ``<path stem>.maps/`` beside the JSON (written under a
    temporary name, then renamed).

    Returns the calibration with its maps.
    """
    import shutil
    from dataclasses import replace
    from pathlib import Path

    from .calibration import RigMaps

    config.check()
    path = Path(path)
    g = scan.geometry
    periods = scan.periods("fringe")
    if not scan.has("reference_fringe"):
        raise ReliefscanError(f"{scan.path}: no reference_fringe frames to measure rig maps from")
    from .. import safety

    folder = path.parent / f"{path.stem}.maps"
    inputs = safety.scan_inputs(scan)
    safety.check_file_output(path, inputs, what="calibration file")
    # an existing maps folder is replaced only if reliefscan wrote it (kind rig-maps)
    safety.check_output(folder, inputs, kinds=("rig-maps",), overwrite=True)
    tmp = safety.prepare_partial(folder, "rig-maps")
    backgrounds = [
        r
        for r in ("background_white", "background_red", "background_green", "background_blue")
        if scan.has(r)
    ]
    corrector.prefetch(
        grp for grp in frame_groups(scan, False) if grp[0][0].role == "reference_fringe"
    )
    reference, flats = [], []
    uncompensated = replace(config, compensation=False)
    try:
        for k, a in enumerate(g.azimuths_deg):
            fl = {}
            for role in backgrounds:
                name = f"flat_{role}_az{k:02d}.npy"
                np.save(tmp / name, corrector.flat(role, a))
                fl[role] = name
            flats.append(fl)
            ref = _role_phases(scan, corrector, uncompensated, "reference_fringe", a, periods)
            entries = []
            for i, (phase, step) in enumerate(zip(ref.phases, ref.steps)):
                name = f"reference_phase_az{k:02d}_p{i}.npy"
                np.save(tmp / name, np.ascontiguousarray(phase, np.float32))
                entries.append((float(step), name))
            reference.append(tuple(entries))
            if progress:
                progress("rig maps", k + 1, len(g.azimuths_deg))
        safety.replace_folder(tmp, folder, ("rig-maps",))
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    maps = RigMaps(
        folder=folder,
        shape=g.shape,
        azimuths_deg=tuple(float(a) for a in g.azimuths_deg),
        periods_mm=tuple(float(p) for p in periods),
        reference=tuple(reference),
        flats=tuple(flats),
        estimator=config.estimator,
    )
    cal = replace(calibration, maps=maps)
    cal.save(path)
    return cal
