"""The camera lens's radial distortion in the simulator (``Optics.lens_k1_per_mm2``)."""

from __future__ import annotations

import numpy as np


def radial_distortion(
    img: np.ndarray, x: np.ndarray, y: np.ndarray, k1_per_mm2: float, pitch_mm: float
) -> np.ndarray:
    """``img`` (H, W) as a lens with radial distortion k1 (mm⁻²) images it.

    Pixel p (its centre at ``x``, ``y`` mm from the optical axis, :func:`.targets.pixel_grid`)
    shows the scene point q with p = q (1 + k1 |q|²): q by fixed-point iteration (it contracts
    by ~2 k1 r² a step), the scene resampled there (cubic spline; edge pixels repeated).
    """
    from scipy import ndimage

    k1 = float(k1_per_mm2)
    qx, qy = x, y
    for _ in range(30):
        f = 1.0 + k1 * (qx * qx + qy * qy)
        nx, ny = x / f, y / f
        done = max(np.abs(nx - qx).max(), np.abs(ny - qy).max()) < 1e-12
        qx, qy = nx, ny
        if done:
            break
    H, W = img.shape
    cols = qx / pitch_mm + W / 2.0 - 0.5  # pixel_grid inverted
    rows = H / 2.0 - 0.5 - qy / pitch_mm
    return ndimage.map_coordinates(
        np.asarray(img, np.float64), [rows, cols], order=3, mode="nearest"
    )
