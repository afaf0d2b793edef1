"""Settings of the Ward stage: the public defaults (documented) and the kernels' private ones."""

import numpy as np

MODES = ("global", "per_pixel")
"""``global``: rho_L, rho_s, beta constant over the object (the paper).  ``per_pixel``: the diffuse
coefficient is per pixel (solved in closed form), rho_s and beta global (beyond the paper)."""

GRID_SIZE = 640
"""Directions of the normal search's coarse grid (spherical Fibonacci points on the cap of polar
radius GRID_MAX_TILT_DEG, about 5 deg apart).  On the noise-free Ward sphere of the tests
(rho_s = 0.15, beta = 0.25, the paper's ring of 12 lights) 384 directions leave 2 of 2480
pixels in a wrong basin, 640 none."""
GRID_MAX_TILT_DEG = 80.0
"""Largest tilt of a grid direction (deg)."""
GN_STEPS = 8
"""Levenberg-Marquardt steps in slope coordinates after the grid."""
MAX_TILT_DEG = 88.0
"""The refinement keeps tilt <= this (deg): slopes are clipped to tan(MAX_TILT_DEG)."""
PROFILE_STEPS = 4
"""LM steps that re-optimize each pixel's normal for every trial BRDF in the alternation's fit
(0: normals fixed, the paper's plain alternation)."""
MIN_OBSERVATIONS = 3
"""Fewest usable observations for a pixel to be searched and fitted (as the Lambertian step)."""

BETA_GRID = tuple(float(b) for b in np.geomspace(0.05, 0.6, 16))
"""Lobe widths tried before the LM polish of the BRDF fit."""
BETA_BOUNDS = (0.01, 2.0)
"""Bounds of beta in the BRDF fit (the fit runs in log beta)."""
RHO_MAX = 10.0
"""Upper bound of rho_L and rho_s in the BRDF fit (the lower bound is 0)."""
FIT_MAX_PIXELS = 200_000
"""The BRDF fit uses at most this many valid pixels, evenly strided over the valid pixels in
row-major order (deterministic); the normal search always runs on every valid pixel."""
SCAN_BETAS = tuple(float(b) for b in np.geomspace(0.05, 0.6, 6))
SCAN_PEAK_RATIOS = (0.1, 0.3, 1.0, 3.0)
SCAN_DIFFUSE_FRACTIONS = (0.2, 0.35, 0.5, 0.7, 0.9)
SCAN_MAX_PIXELS = 1024
"""The alternation's start scan: BRDF candidates beta in SCAN_BETAS, rho_s = R 4 beta^2 Q (lobe
peak R times the median Lambertian albedo Q) for R in SCAN_PEAK_RATIOS, rho_L = F Q for F in
SCAN_DIFFUSE_FRACTIONS (global mode), and rho_s = 0, each scored by the normal search on at most
SCAN_MAX_PIXELS of the fit pixels (121 candidates in global mode, 25 per pixel)."""
COARSE_MAX_PIXELS = 4096
COARSE_MAX_ITERATIONS = 10
"""The alternation from the scan's BRDF on at most COARSE_MAX_PIXELS of the fit pixels, its fit
profiled over the whole normal search, before the alternation on all pixels."""
LOBE_SIGMAS = 3.0
LOBE_MIN_IMPROVEMENT = 0.01
"""The specular lobe counts as observed when rho_s > LOBE_SIGMAS * sigma(rho_s) and the Ward fit
lowers psi by more than LOBE_MIN_IMPROVEMENT (relative) below the best fit with rho_s = 0."""
WARM_SEARCH_MAX_CHANGE = 0.05
"""Largest relative change of rho_L, rho_s and beta between two searches of the alternation for
which the later one starts from the earlier one's normals without the grid (``warm_search``)."""

CPU_LANES = 32
"""Pixels per thread of the normal search and the fit's reductions on CPU backends (adjacent
pixels of a row, so that LLVM vectorizes across them); GPU backends take one pixel per thread."""

# Levenberg-Marquardt schedule of the per-pixel refinement (kernel and reference alike).
_LM_LAMBDA0 = 1e-3
_LM_DOWN = 0.2
_LM_UP = 10.0
_LM_EPS = 1e-12  # added to the damped diagonal: keeps a zero column solvable
_BIG = 3.0e38  # "no candidate yet" (float32 max is 3.4e38)

# BRDF fit (host LM, float64).
_FIT_MAX_ITERATIONS = 100
_FIT_FTOL = 1e-9  # relative psi decrease that ends the fit
_FIT_XTOL = 1e-7  # relative parameter step that ends the fit
_FIT_RUNS = 16  # pixel runs per thread in the fit's reductions
_ACC_SIZE = 13  # psi, A00 A01 A02 A11 A12 A22, g0 g1 g2, n_obs, sum_a, n_pix
_LIGHT_UNIT_TOL = 1e-3

_K_BLOCK = 4
"""The search's observation axis is padded to a multiple of this (with unusable observations)."""
