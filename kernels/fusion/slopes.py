"""Photometric slopes S_P of the paper's Eq. 15 (numpy)."""

import numpy as np

from ._common import _check_normals, _check_valid

__all__ = ["MIN_NORMAL_Z", "photometric_slopes"]

MIN_NORMAL_Z = 0.05
"""Normals with n_z <= this (steeper than ~87 deg, slope > 20) give no slope constraint."""


def photometric_slopes(normals, valid=None):
    """Slopes S_P = (-n_x / n_z, -n_y / n_z) of Eq. 15 and where they are usable.

    Parameters
    ----------
    normals : (H, W, 3) array_like
        Normals in the CONVENTIONS.md frame (need not be unit length).
    valid : (H, W) array_like of bool, optional
        Pixels whose normal may be used.  Default: all.

    Returns
    -------
    slopes : (H, W, 2) float32
        (dh/dx, dh/dy) with x = +col and y = -row; 0 where not usable.
    usable : (H, W) bool
        ``valid`` and finite normal and n_z > :data:`MIN_NORMAL_Z`.

    Raises
    ------
    ValueError
        If ``normals`` is not (H, W, 3) or ``valid`` is not (H, W).
    """
    n = _check_normals(normals)
    v = _check_valid(valid, n.shape[:2])
    usable = np.all(np.isfinite(n), axis=2) & (n[..., 2] > MIN_NORMAL_Z)
    if v is not None:
        usable &= v
    nz = np.where(usable, n[..., 2], np.float32(1))
    slopes = np.zeros(n.shape[:2] + (2,), np.float32)
    slopes[..., 0] = np.where(usable, -n[..., 0] / nz, 0)
    slopes[..., 1] = np.where(usable, -n[..., 1] / nz, 0)
    return slopes, usable
