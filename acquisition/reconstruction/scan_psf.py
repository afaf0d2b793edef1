"""The camera PSF measured from the scan itself: the calibration object's printed slanted edges.

A scan whose calibration object carries a printed straight dark/bright edge (ISO 12233 style,
2-20° off the pixel axes; a rig design choice, ``capture/ACQUISITION.md``) names the pixel
windows that hold one edge each in its manifest (``calibration_object.edge_regions_px``).  The
mean of one period's phase-shifted frames is the plate under uniform light: the projector's
defocus blurs the fringes but not their mean, so the edges in it are blurred by the camera
alone.  That mean, averaged over the azimuths (which also averages out what the projector's
response leaves of its harmonics), is fitted in every window by
:func:`~acquisition.reconstruction.optics.measure_slanted_edge`; the σ of the windows are
combined by their standard errors.  Its uncertainty is the larger of the combined standard
error and the windows' spread (standard error of their mean), so that a PSF that is not the
same along rows and columns, or a print that is not straight, shows in it.

No extra frame is taken: a scan without the windows (or reconstructed with a stored
calibration and no calibration frames) is compensated only with a declared PSF.
"""

from __future__ import annotations

import math

import numpy as np

from ..scan import Scan
from .optics import OpticsError, measure_slanted_edge

SOURCE = "scan: calibration object's printed slanted edges"


def plate_uniform_image(scan: Scan, corrector) -> tuple[np.ndarray, int]:
    """The calibration object under uniform light: per azimuth the mean of its finest period's
    phase-shifted frames (corrected, not restored), averaged over the azimuths.

    Returns (image (H, W) float64, number of frames averaged)."""
    finest = min(scan.periods("calibration_fringe"))
    acc = None
    n = n_az = 0
    for a in scan.geometry.azimuths_deg:
        frames = scan.select("calibration_fringe", azimuth_deg=a, period_mm=finest)
        if not frames:
            continue
        stack = corrector.corrected_stack(frames, restore=False)
        m = stack.astype(np.float64).mean(axis=0)
        acc = m if acc is None else acc + m
        n += len(frames)
        n_az += 1
    if acc is None:
        raise OpticsError(f"{scan.path}: no calibration_fringe frames to measure the camera PSF on")
    return acc / n_az, n


def measure_scan_psf(scan: Scan, corrector) -> dict | None:
    """The camera PSF from the calibration object's edge windows, for result.json.

    Returns None when the scan names no edge window or has no calibration frames; else a dict
    with ``sigma_px``, ``sigma_uncertainty_px``, the per-window fits and the source.  A window
    whose edge cannot be measured is reported with its error and left out; with none left
    the dict has ``sigma_px`` None.
    """
    regions = getattr(scan, "calibration_edge_regions", ())
    if not regions or not scan.has("calibration_fringe"):
        return None
    img, n_frames = plate_uniform_image(scan, corrector)
    fits, errors = [], []
    for k, (r0, r1, c0, c1) in enumerate(regions):
        name = f"{scan.path}: calibration object edge window {k} {[r0, r1, c0, c1]}"
        crop = img[r0:r1, c0:c1]
        try:
            m = measure_slanted_edge(crop, name=name)
        except OpticsError as e:
            errors.append({"window": [r0, r1, c0, c1], "error": str(e)})
            continue
        fits.append(
            {
                "window": [r0, r1, c0, c1],
                "sigma_px": m.psf.sigma_px,
                "sigma_uncertainty_px": m.psf.sigma_uncertainty_px,
                "orientation": m.orientation,
                "edge_angle_deg": m.edge_angle_deg,
                "residual_rms": m.residual_rms,
                "rows_used": m.rows_used,
                "mtf50_cycles_per_px": m.mtf50_cycles_per_px,
            }
        )
    out = {
        "source": SOURCE,
        "frames_averaged": n_frames,
        "windows": fits,
        "failed": errors,
        "sigma_px": None,
        "sigma_uncertainty_px": None,
    }
    if not fits:
        return out
    s = np.array([f["sigma_px"] for f in fits])
    e = np.array([f["sigma_uncertainty_px"] for f in fits])
    e = np.where(np.isfinite(e) & (e > 0), e, max(1e-3, float(np.nanmax(e, initial=1e-3))))
    w = 1.0 / e**2
    sigma = float(np.sum(w * s) / np.sum(w))
    stat = float(1.0 / math.sqrt(np.sum(w)))
    spread = float(np.std(s, ddof=1) / math.sqrt(s.size)) if s.size >= 2 else 0.0
    out.update(
        sigma_px=sigma,
        sigma_uncertainty_px=max(stat, spread),
        sigma_standard_error_px=stat,
        sigma_spread_px=spread,
    )
    return out
