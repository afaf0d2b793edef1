"""Shared tolerances and scenes of the kernels.ward tests (the paper's rig, the rendered
Ward sphere)."""

import numpy as np

from kernels import lambertian
from kernels.brdf import ward_shading

# ----------------------------------------------------------------------------------------------
# Tolerances (stated once)
# ----------------------------------------------------------------------------------------------
# The Taichi model (float32) against kernels.brdf.ward_shading (float64): a few float32 ulps
# of the lobe near its peak (measured up to 2.7e-6 relative on one CPU's LLVM code, 2e-6 on
# another; the compiled code's operation order differs between CPUs).
MODEL_RTOL = 5e-6
MODEL_ATOL = 2e-6
# numpy model (float64, cross-product form of tan^2) against ward_shading.
NUMPY_MODEL_RTOL = 1e-10
NUMPY_MODEL_ATOL = 1e-12
# Slope derivatives: Taichi vs numpy (float32), numpy vs central differences (float64).
DERIV_ATOL_F32 = 5e-5
DERIV_RTOL_FD = 1e-5
DERIV_ATOL_FD = 1e-7
# Normal search kernel vs numpy reference (same grid and LM steps, float32 vs float64).
SEARCH_ANGLE_TOL = 1e-4  # rad
SEARCH_PSI_RTOL = 1e-3
SEARCH_PSI_ATOL = 1e-7
SEARCH_ALBEDO_ATOL = 2e-4
DRIVERS_ANGLE_TOL = 1e-6  # rad, median, pixel-run driver vs one pixel per thread
# Fit reduction vs numpy (float32 per pixel vs float64).
REDUCTION_RTOL = 1e-4
GRADIENT_RTOL = 2e-3  # J^T r vs -1/2 d psi / d theta by central differences
# The brief's targets for the full alternation on the rendered Ward sphere.
PARAM_RTOL = 0.05  # rho_L, rho_s, beta within 5 %
NOISY_MEAN_ANGLE_DEG = 1.0  # mean angular error over tilt <= 60 deg, 0.5 % noise
IMPROVEMENT_FACTOR = 5.0  # at least 5x below the Lambertian start's error
EVAL_MAX_TILT_DEG = 60.0
# Noise free, the alternation should be exact (measured: 2e-6 deg, parameters to 1e-7 rel).
CLEAN_PARAM_RTOL = 1e-3
CLEAN_MEAN_ANGLE_DEG = 0.02
# Per-pixel diffuse mode (spatially varying albedo, noisy).
ALBEDO_MEDIAN_RTOL = 0.02
ALBEDO_P95_RTOL = 0.06
PER_PIXEL_MEAN_ANGLE_DEG = 1.5
# Lambertian sphere: the Lambertian albedo read back.
LAMBERTIAN_ALBEDO_RTOL = 1e-3

# The scenes (the paper's rig and the simulated "ballbearing").
PAPER_POLAR_DEG = 35.8
BALLBEARING = (0.22, 0.15, 0.25)  # rho_L, rho_s, beta
MOUSEBALL_ALBEDO = 0.85
NOISE = 0.005  # Gaussian, absolute (0.5 % of the [0, 1] range)
SHAPE = (64, 64)


# ----------------------------------------------------------------------------------------------
# Scenes
# ----------------------------------------------------------------------------------------------


def ring_lights(polar_deg=PAPER_POLAR_DEG, n=12):
    """L = (sin th cos ph, sin th sin ph, cos th), azimuths 0, 30, ..., 330 deg."""
    th = np.deg2rad(polar_deg)
    ph = np.deg2rad(np.arange(n) * 360.0 / n)
    return np.stack(
        [np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.full(n, np.cos(th))], axis=1
    )


def sphere_normals(shape=SHAPE, radius=29.0, rim=0.97):
    """True normals (H, W, 3) of a sphere centred in the image (CONVENTIONS.md frame: y = -row) and
    the mask of pixels within rim * radius of the centre (the limb left out)."""
    rows, cols = np.mgrid[0 : shape[0], 0 : shape[1]].astype(np.float64)
    x = (cols - (shape[1] - 1) / 2) / radius
    y = -(rows - (shape[0] - 1) / 2) / radius
    r2 = x * x + y * y
    inside = r2 < rim * rim
    normals = np.zeros(shape + (3,))
    normals[inside] = np.stack([x[inside], y[inside], np.sqrt(1 - r2[inside])], axis=1)
    return normals, inside


def render(normals, inside, lights, rho_L, rho_s, beta, noise=0.0, seed=1):
    """Images (K, H, W) float32 by kernels.brdf.ward_shading, plus Gaussian noise."""
    images = np.stack(
        [ward_shading(normals, lights[k], rho_L, rho_s, beta) for k in range(len(lights))]
    )
    images += np.random.default_rng(seed).normal(0, noise, images.shape)
    images[:, ~inside] = 0
    return images.astype(np.float32)


def lambertian_start(images, lights, inside):
    lam = lambertian.lambertian_stereo(images, lights, mask=inside)
    return lam, lam.valid & inside


def angle_deg(a, b):
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    return np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), np.sum(a * b, axis=-1)))


def tilt_deg(normals):
    return np.degrees(np.arccos(np.clip(normals[..., 2], -1, 1)))


def ward_sphere(noise, albedo=BALLBEARING[0]):
    lights = ring_lights()
    normals, inside = sphere_normals()
    images = render(normals, inside, lights, albedo, BALLBEARING[1], BALLBEARING[2], noise)
    lam, valid = lambertian_start(images, lights, inside)
    return images, lights, normals, lam, valid
