"""A scan of a height map written frame by frame through a projector response ``v ** gamma``.

No rig simulation (optics, shadows, interreflections): only the object's and the flat
reference plane's fringes through the response, and Gaussian noise, so that the
structured-light stage's phase ripple and its compensation show alone (the test of the
compensation over whole scans, the benchmark of its cost).  The frames: a dark one, then per
azimuth the white and background frames and four 90° phase steps of every period, of the
object and of the reference plane.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from ..scan import Camera, Geometry, Response, ScanWriter

__all__ = ["write_gamma_scan"]


def write_gamma_scan(
    folder: Path,
    height_mm: np.ndarray,
    albedo: np.ndarray,
    *,
    pitch_mm: float,
    polar_angle_deg: float,
    azimuths_deg,
    periods_mm,
    gamma: float,
    level: float,
    noise: float,
    name: str,
    seed: int = 0,
) -> Path:
    """Write a 16-bit scan of ``height_mm`` whose fringes (four 90° steps a period) went
    through ``v ** gamma``.

    Parameters
    ----------
    folder : Path
        The scan folder to write.
    height_mm : ndarray
        (H, W) the object's true height; its dtype (float32 or float64) is the one the
        frames are computed in.
    albedo : ndarray
        (H, W) the object's reflectance (the reference plane's is 1), as ``height_mm``.
    pitch_mm, polar_angle_deg : float
        The pixel pitch and the projector's polar angle.
    azimuths_deg, periods_mm : sequence of float
        The azimuths, and the fringe periods of each, in the order they are written.
    gamma : float
        The projector response's exponent (no black level).
    level : float
        The white level, a fraction of full scale.
    noise : float
        The Gaussian noise's σ, a fraction of full scale, drawn in the dtype of ``height_mm``
        from a generator seeded with ``seed``.
    name : str
        The object's name in the manifest's metadata.
    seed : int

    Returns
    -------
    Path
        ``folder``.
    """
    shape = height_mm.shape
    dtype = height_mm.dtype
    rows = np.arange(shape[0], dtype=dtype)[:, None]
    cols = np.arange(shape[1], dtype=dtype)[None, :]
    x, y = cols * pitch_mm, -rows * pitch_mm
    azimuths = tuple(azimuths_deg)
    tan = math.tan(math.radians(polar_angle_deg))
    fs = 65535
    rng = np.random.default_rng(seed)

    def frame(v):
        img = level * v + noise * rng.standard_normal(v.shape, dtype=dtype)
        return np.clip(np.round(img * fs), 0, fs).astype(np.uint16)

    geometry = Geometry(
        pixel_pitch_mm=pitch_mm,
        height=shape[0],
        width=shape[1],
        polar_angle_deg=polar_angle_deg,
        azimuths_deg=azimuths,
    )
    with ScanWriter(
        folder,
        geometry=geometry,
        camera=Camera(16, Response("linear")),
        phase_increases="toward_light",
        metadata={"object": name},
        fsync=False,
    ) as w:
        w.add_frame(np.zeros(shape, np.uint16), "dark")
        for a in azimuths:
            c, s = math.cos(math.radians(a)), math.sin(math.radians(a))
            w.add_frame(frame(albedo), "white", azimuth_deg=a)
            w.add_frame(frame(np.ones(shape, dtype)), "background_white", azimuth_deg=a)
            for role, refl, h in (
                ("fringe", albedo, height_mm),
                ("reference_fringe", 1.0, 0 * height_mm),
            ):
                for p in periods_mm:
                    phi = (2 * np.pi / p) * (x * c + y * s - h * tan)
                    for k in range(4):
                        v = (0.5 + 0.5 * np.cos(phi + k * np.pi / 2)) ** gamma
                        w.add_frame(
                            frame(refl * v),
                            role,
                            azimuth_deg=a,
                            period_mm=p,
                            step_index=k,
                            nominal_step_deg=90,
                        )
    return folder
