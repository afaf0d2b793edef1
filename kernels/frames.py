"""The world frame of reliefscan (kernels/CONVENTIONS.md): light directions from angles.

Plain numpy; the one place that turns a light's polar and azimuth angles into a direction.
"""

import numpy as np

__all__ = ["VIEW", "light_direction"]

VIEW = (0.0, 0.0, 1.0)
"""View direction V at every pixel (telecentric camera, looking down -z)."""


def light_direction(polar_deg, azimuth_deg) -> np.ndarray:
    """Unit vector from the surface toward a collimated source (CONVENTIONS.md frame).

    ``L = (sin θ cos φ, sin θ sin φ, cos θ)``: θ the polar angle from the camera axis (+z), φ
    the azimuth from +x (image right) toward +y (image up).

    Parameters
    ----------
    polar_deg : float or array_like
        θ in degrees (0 = overhead; a light at elevation E above the horizontal has θ = 90 - E).
    azimuth_deg : float or array_like
        φ in degrees.  Broadcast against ``polar_deg``.

    Returns
    -------
    (..., 3) float64
        One unit vector per broadcast pair of angles; ``(3,)`` for two scalars.

    Examples
    --------
    >>> (light_direction(0.0, 123.0).round(12) + 0.0).tolist()  # + 0.0: -0.0 printed as 0.0
    [0.0, 0.0, 1.0]
    >>> light_direction(90.0, [0.0, 90.0]).round(12).tolist()
    [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]
    """
    t = np.radians(np.asarray(polar_deg, dtype=np.float64))
    p = np.radians(np.asarray(azimuth_deg, dtype=np.float64))
    s = np.sin(t)
    return np.stack(np.broadcast_arrays(s * np.cos(p), s * np.sin(p), np.cos(t)), axis=-1)
