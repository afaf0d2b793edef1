"""Ward BRDF photometric stereo (paper Eq. 4-5): BRDF fit, normal search and their alternation.

Public functions take and return numpy arrays; the Taichi kernels stay private to the modules of
this package.  This module only re-exports:

* :func:`ward_photometric_stereo` (``alternation``): the alternation of the paper (BRDF fit with
  the normals fixed, normal search with the BRDF fixed), with a profiled fit and a start scan;
* :func:`fit_ward_brdf` and :class:`WardFitProblem` (``fit``): (rho_L, rho_s, beta) by bounded
  Levenberg-Marquardt (Taichi reductions, host LM in float64), with uncertainties and a
  lobe-detection verdict;
* :func:`ward_normal_search` and :class:`WardSearch` (``search``): per-pixel normals by a
  hemisphere grid and LM in slope coordinates (Taichi);
* the numpy references beside them (``reference``): :func:`ward_normal_search_reference`,
  :class:`WardFitProblemReference`; the model and its twins (``model``): :func:`ward_intensity`,
  :func:`ward_terms`, :func:`slope_model_terms` and their ``_reference`` versions; the drop rule
  (``observations``): :func:`usable_observations` and its reference; :func:`hemisphere_grid`
  (``grid``); the settings (``constants``) and result types (``results``).

The prepare/launch objects (:class:`WardSearch`, :class:`WardFitProblem`) check and lay out the
inputs once and then launch the kernels as often as wanted; the one-call functions build them.

Stack layout: ``images`` is ``(K, H, W)`` (one corrected image per light), ``lights`` is ``(K, 3)``
unit vectors in the world frame of ``kernels/CONVENTIONS.md`` (x = +column, y = -row, z toward the
camera), pointing from the surface toward the source.  The camera is telecentric: V = (0, 0, 1)
at every pixel.  Outputs are per pixel, ``(H, W)`` or ``(H, W, 3)``.

Intensities are the pipeline's corrected, reflectance-normalized intensities I = pi f max(0, n.L)
(a Lambertian of albedo rho facing the light reads rho), so the model of one observation is

    I = (rho_L + rho_s exp(-tan^2 d / beta^2) / (4 beta^2 sqrt(cos_i cos_r))) cos_i,

for cos_i = n.L > 0 (else 0); the lobe is 0 where n.H <= 0.  H = L + V (unnormalized),
tan^2 d = |H x n|^2 / (H.n)^2, cos_r = n_z; both cosines are clamped to >= MIN_COS (1e-3) inside
the square root.  This is :func:`kernels.brdf.ward_shading`.

``mode="global"`` is the paper's BRDF, constant over the object; ``mode="per_pixel"`` gives every
pixel its own diffuse coefficient (solved in closed form) with a global lobe.
"""

from kernels.brdf import MIN_COS
from kernels.ward.alternation import ward_photometric_stereo
from kernels.ward.constants import (
    BETA_BOUNDS,
    BETA_GRID,
    COARSE_MAX_ITERATIONS,
    COARSE_MAX_PIXELS,
    CPU_LANES,
    FIT_MAX_PIXELS,
    GN_STEPS,
    GRID_MAX_TILT_DEG,
    GRID_SIZE,
    LOBE_MIN_IMPROVEMENT,
    LOBE_SIGMAS,
    MAX_TILT_DEG,
    MIN_OBSERVATIONS,
    MODES,
    PROFILE_STEPS,
    RHO_MAX,
    SCAN_BETAS,
    SCAN_DIFFUSE_FRACTIONS,
    SCAN_MAX_PIXELS,
    SCAN_PEAK_RATIOS,
    WARM_SEARCH_MAX_CHANGE,
)
from kernels.ward.fit import FitReduction, WardFitProblem, fit_ward_brdf
from kernels.ward.grid import hemisphere_grid
from kernels.ward.model import (
    slope_model_reference,
    slope_model_terms,
    ward_intensity,
    ward_terms,
    ward_terms_reference,
)
from kernels.ward.observations import usable_observations, usable_observations_reference
from kernels.ward.reference import WardFitProblemReference, ward_normal_search_reference
from kernels.ward.results import WardFit, WardNormals, WardResult
from kernels.ward.search import WardSearch, ward_normal_search

__all__ = [
    "BETA_BOUNDS",
    "BETA_GRID",
    "COARSE_MAX_ITERATIONS",
    "COARSE_MAX_PIXELS",
    "CPU_LANES",
    "FIT_MAX_PIXELS",
    "FitReduction",
    "GN_STEPS",
    "GRID_MAX_TILT_DEG",
    "GRID_SIZE",
    "LOBE_MIN_IMPROVEMENT",
    "LOBE_SIGMAS",
    "MAX_TILT_DEG",
    "MIN_COS",
    "MIN_OBSERVATIONS",
    "MODES",
    "PROFILE_STEPS",
    "RHO_MAX",
    "SCAN_BETAS",
    "SCAN_DIFFUSE_FRACTIONS",
    "SCAN_MAX_PIXELS",
    "SCAN_PEAK_RATIOS",
    "WARM_SEARCH_MAX_CHANGE",
    "WardFit",
    "WardFitProblem",
    "WardFitProblemReference",
    "WardNormals",
    "WardResult",
    "WardSearch",
    "fit_ward_brdf",
    "hemisphere_grid",
    "slope_model_reference",
    "slope_model_terms",
    "usable_observations",
    "usable_observations_reference",
    "ward_intensity",
    "ward_normal_search",
    "ward_normal_search_reference",
    "ward_photometric_stereo",
    "ward_terms",
    "ward_terms_reference",
]
