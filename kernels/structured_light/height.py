"""Phase to height (paper Section 3B): the geometric constant of collimated fringes, the
constant calibrated on a flat object of known height, and the conversion.  Plain numpy."""

import math
from typing import NamedTuple

import numpy as np

from kernels._checks import _as_real_array, _shape_str

from ._common import TWO_PI

PHASE_INCREASES = {"toward_light": 1.0, "away_from_light": -1.0}
"""The scan format's ``phase_increases`` values and their sign s (SCAN_FORMAT.md section 6)."""


class HeightCalibration(NamedTuple):
    """Phase-to-height constant measured on a flat object of known height."""

    height_per_radian: float
    """c = h_cal / median(dphi_cal) (mm per radian)."""
    uncertainty: float
    """Standard error of c (mm per radian): 1.2533 * 1.4826 MAD of the per-pixel constants
    h_cal / dphi_cal, over sqrt(n) (the standard error of a median of Gaussian samples)."""


def geometric_height_per_radian(period_mm, polar_deg, phase_increases) -> float:
    """Geometric phase-to-height constant c (mm per radian) of collimated fringes.

    h = c * dphi with dphi = Phi_object - Phi_reference of period ``period_mm`` and
    c = -s p / (2 pi tan(theta)), s = +1 for ``"toward_light"``, -1 for ``"away_from_light"``
    (SCAN_FORMAT.md section 6: a point raised by h is lit by the ray that met the plane
    h tan(theta) farther from the light).  The check on :func:`calibrate_height_per_radian`.

    Parameters
    ----------
    period_mm : float
        Fringe period on the reference plane (the finest, for the unwrapped finest phase).
    polar_deg : float
        Projector polar angle theta in (0, 90) degrees.
    phase_increases : {"toward_light", "away_from_light"}
        The scan's ``phase_increases``.

    Returns
    -------
    float

    Raises
    ------
    ValueError
        Non-positive period, polar angle outside (0, 90), unknown ``phase_increases``.

    Examples
    --------
    >>> round(geometric_height_per_radian(0.6, 35.8, "toward_light"), 6)
    -0.132404
    """
    if phase_increases not in PHASE_INCREASES:
        raise ValueError(
            f"phase_increases must be one of {', '.join(PHASE_INCREASES)}, got {phase_increases!r}"
        )
    p = float(period_mm)
    if not (np.isfinite(p) and p > 0):
        raise ValueError(f"period_mm must be finite and positive, got {period_mm!r}")
    theta = float(polar_deg)
    if not (np.isfinite(theta) and 0.0 < theta < 90.0):
        raise ValueError(f"polar_deg must be in (0, 90), got {polar_deg!r}")
    return -PHASE_INCREASES[phase_increases] * p / (TWO_PI * math.tan(math.radians(theta)))


def calibrate_height_per_radian(dphi_cal, known_height_mm, valid=None) -> HeightCalibration:
    """Phase-to-height constant from a flat calibration object of known height.

    c = h_cal / median(dphi_cal over the usable pixels): the paper's calibration, which wins over
    :func:`geometric_height_per_radian` (the check; the caller reports their relative difference).

    Parameters
    ----------
    dphi_cal : (H, W) array_like
        Unwrapped object minus reference phase difference of the calibration plate (finest
        period, ``UnwrapResult.unwrapped``).
    known_height_mm : float
        The plate's height, non-zero.
    valid : (H, W) array_like of bool, optional
        Pixels to use (e.g. well modulated, unsaturated, no order error).  Non-finite
        ``dphi_cal`` is always left out.

    Returns
    -------
    HeightCalibration
        ``(height_per_radian, uncertainty)``.

    Raises
    ------
    ValueError
        Wrong shapes, zero or non-finite height, no usable pixel, or a median phase of 0.
    """
    d = _as_real_array(dphi_cal, "dphi_cal").astype(np.float64)
    if d.ndim != 2:
        raise ValueError(f"dphi_cal must be (H, W), got {_shape_str(d)}")
    h = float(known_height_mm)
    if not (np.isfinite(h) and h != 0.0):
        raise ValueError(f"known_height_mm must be finite and non-zero, got {known_height_mm!r}")
    use = np.isfinite(d)
    if valid is not None:
        valid = np.asarray(valid)
        if valid.shape != d.shape:
            raise ValueError(f"valid must be (H, W) = {d.shape}, got {_shape_str(valid)}")
        use &= valid.astype(bool)
    if not use.any():
        raise ValueError("no usable calibration pixel (valid and finite dphi_cal)")
    values = d[use]
    med = float(np.median(values))
    if med == 0.0:
        raise ValueError("median calibration phase difference is 0: no height signal")
    c = h / med
    per_pixel = h / values[values != 0]
    mad = float(np.median(np.abs(per_pixel - c))) if per_pixel.size else 0.0
    uncertainty = 1.2533 * 1.4826 * mad / math.sqrt(max(per_pixel.size, 1))
    return HeightCalibration(float(c), float(uncertainty))


def phase_to_height(dphi, height_per_radian) -> np.ndarray:
    """h = c * dphi (mm), float32; NaN propagates.

    Parameters
    ----------
    dphi : array_like
        Unwrapped phase difference (radians), e.g. ``UnwrapResult.unwrapped``.
    height_per_radian : float
        c, calibrated or geometric (mm per radian), finite.

    Raises
    ------
    ValueError
        Non-finite constant.
    """
    c = float(height_per_radian)
    if not np.isfinite(c):
        raise ValueError(f"height_per_radian must be finite, got {height_per_radian!r}")
    return (np.asarray(dphi, dtype=np.float32) * np.float32(c)).astype(np.float32)
