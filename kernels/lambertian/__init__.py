"""Lambertian photometric stereo (paper Eq. 1-3): per-pixel least squares for albedo and normal.

Public functions and :class:`LambertianSolve` (the prepare/launch object) take and return numpy
arrays; the Taichi kernel is private.  :func:`lambertian_stereo_reference` is the numpy version.

Stack layout: ``images`` is ``(K, H, W)`` (one corrected image per light), ``lights`` is ``(K, 3)``
in the world frame of ``kernels/CONVENTIONS.md`` (x = +column, y = -row, z toward the camera),
pointing from the surface toward the source.  Outputs are per pixel, ``(H, W)`` or ``(H, W, 3)``.

Modules
-------
``solve``
    :class:`LambertianSolve`, :func:`lambertian_stereo`, :class:`LambertianResult`,
    :data:`MIN_RELATIVE_DETERMINANT`: argument checks, layout, launch.
``kernel``
    The Taichi kernel: the per-pixel math, a thread per pixel (GPU backends) or runs of pixels
    per thread (CPU backends).
``reference``
    :func:`lambertian_stereo_reference`, the numpy version.
"""

from .reference import lambertian_stereo_reference
from .solve import MIN_RELATIVE_DETERMINANT, LambertianResult, LambertianSolve, lambertian_stereo

__all__ = [
    "LambertianResult",
    "LambertianSolve",
    "MIN_RELATIVE_DETERMINANT",
    "lambertian_stereo",
    "lambertian_stereo_reference",
]
