"""A slanted-edge target under the simulated camera, for ``reliefscan calibrate-camera``.

A flat card on the reference plane, bright (the background's reflectance) on one side of a
straight edge through the frame's centre and dark on the other, the edge tilted a few degrees
off the pixel columns (ISO 12233), lit by the projector's white light at one azimuth.

The scans' scenes are sampled at the pixel centres and blurred by the pixel-integrated PSF
taps (:func:`~acquisition.simulator.renderer.apply_psf`), which is the camera seeing a scene
that is smooth within a pixel.  An edge is not: its frame is rendered from the continuous
scene instead, ``supersample``² points per pixel, blurred by the continuous PSF and then
integrated over each pixel, so that its edge-spread function is the one a real camera with
that lens records.  The camera (gain, flicker, dark offset and fixed pattern, noise, response,
quantization) is the rig's own (:meth:`SimulatedRig.expose`).
"""

from __future__ import annotations

import math

import numpy as np

from .plate_target import continuous_blur
from .renderer import SimulatedRig
from .targets import background_plane, pixel_grid


def edge_albedo(
    shape: tuple[int, int], angle_deg: float, bright: float, dark: float, supersample: int = 8
) -> np.ndarray:
    """Reflectance of the edge card on a grid ``supersample`` times finer than the pixels:
    (H·s, W·s), dark where x cos α − y sin α < 0 (α from the pixel columns, x right, y up, mm
    and pixels alike), bright elsewhere."""
    H, W = shape
    s = int(supersample)
    x, y = pixel_grid(H * s, W * s, 1.0 / s)  # pixel units, centred on the frame
    a = math.radians(angle_deg)
    return np.where(x * math.cos(a) - y * math.sin(a) < 0.0, dark, bright)


def render_slanted_edge(
    cfg,
    *,
    angle_deg: float = 5.0,
    dark_reflectance: float = 0.1,
    azimuth_deg: float = 0.0,
    n_dark: int = 8,
    supersample: int = 8,
    seed: int | None = None,
) -> tuple[np.ndarray, list[np.ndarray]]:
    """Raw frames of the slanted-edge card on the simulated rig of ``cfg``.

    Parameters
    ----------
    cfg : SimulationConfig
        The rig (its optics: camera PSF, noise, dark level, camera response, bit depth) and the
        camera frame (``image_shape``, else the target's own field at the optics' pitch).
    angle_deg : float
        Edge angle from the pixel columns.
    dark_reflectance : float
        Reflectance of the dark side (the bright side has the background's).

    Returns
    -------
    (edge frame, dark frames): uint8/uint16 arrays as the camera stores them.  The exposure
    puts the bright side at the optics' ``exposure_target``.
    """
    from .scan import config_target

    o = cfg.optics
    if cfg.image_shape is not None:
        shape = tuple(int(v) for v in cfg.image_shape)
    else:
        shape = config_target(cfg).height.shape
    seed = cfg.seed if seed is None else int(seed)
    rig = SimulatedRig(
        background_plane(shape, cfg.background_reflectance), o, seed=seed + 31, visit="background"
    )
    s = int(supersample)
    fine = edge_albedo(shape, angle_deg, cfg.background_reflectance, dark_reflectance, s)
    fine = continuous_blur(fine, o.psf, o.psf_sigma_px, s)
    H, W = shape
    pixel = fine.reshape(H, s, W, s).mean(axis=(1, 3))  # integrated over each pixel
    lit = rig.irradiance("white", azimuth_deg)  # beam, cos θ, projector response; reflectance
    img = lit * (pixel / cfg.background_reflectance)
    edge = rig.expose(img, ("edge", azimuth_deg, angle_deg))
    darks = [rig.expose(np.zeros(shape), ("edge_dark", k)) for k in range(n_dark)]
    return edge, darks
