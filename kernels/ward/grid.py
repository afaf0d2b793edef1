"""The normal search's coarse grid: evenly spread directions on the upper hemisphere."""

import numpy as np

from kernels._checks import _as_real_array, _shape_str
from kernels.ward.constants import GRID_MAX_TILT_DEG, GRID_SIZE, MAX_TILT_DEG

__all__ = ["hemisphere_grid"]

_POLE = np.array([[0.0, 0.0, 1.0]])
"""The one-direction grid: the fit's profile searches from the stored normals only."""


def hemisphere_grid(n: int = GRID_SIZE, max_tilt_deg: float = GRID_MAX_TILT_DEG) -> np.ndarray:
    """``n`` unit directions spread evenly (spherical Fibonacci) on the cap tilt <= max_tilt_deg.

    Returns (n, 3) float64, ordered from the pole outward.
    """
    i = np.arange(n, dtype=np.float64)
    z = 1.0 - (i + 0.5) / n * (1.0 - np.cos(np.deg2rad(max_tilt_deg)))
    phi = i * np.pi * (3.0 - np.sqrt(5.0))
    s = np.sqrt(1.0 - z * z)
    return np.stack([s * np.cos(phi), s * np.sin(phi), z], axis=1)


def _grid_directions(grid) -> np.ndarray:
    """(G, 3) float64 unit directions with n_z > 0, from an int (Fibonacci cap) or an array."""
    if np.ndim(grid) == 0:
        if isinstance(grid, bool) or int(grid) != grid or int(grid) < 1:
            raise ValueError(f"grid must be a positive integer or a (G, 3) array, got {grid!r}")
        return hemisphere_grid(int(grid))
    g = _as_real_array(grid, "grid").astype(np.float64)
    if g.ndim != 2 or g.shape[1] != 3 or g.shape[0] < 1:
        raise ValueError(f"grid must be a positive integer or a (G, 3) array, got {_shape_str(g)}")
    norms = np.linalg.norm(g, axis=1)
    if not np.all(np.isfinite(g)) or np.any(norms == 0):
        raise ValueError("grid directions must be finite and nonzero")
    g = g / norms[:, None]
    if np.any(g[:, 2] <= np.cos(np.deg2rad(MAX_TILT_DEG))):
        raise ValueError(f"grid directions must face the camera with tilt < {MAX_TILT_DEG} deg")
    return g
