"""The joint total-variation deconvolution: Taichi kernels of the primal-dual iteration,
:class:`TVDeconvolution` (prepared once, run in steps), :func:`tv_deconvolve` and its numpy
reference :func:`tv_deconvolve_reference`."""

# No ``from __future__ import annotations``: Taichi reads the kernels' annotations as objects.
import math

import numpy as np
import taichi as ti

from kernels._tifuncs import lane_span

from ._common import _as_stack, _fill_missing, _lanes
from .psf import _check_taps
from .separable import _tap_pass

TV_TAU = 0.9
"""Primal step τ of the TV iteration.  With the data term's Lipschitz constant β = ‖h⊗h‖² <= 1
(non-negative taps summing to 1) and ‖∇‖² <= 8, Condat's condition 1/τ − 8 σ_d >= β/2 holds
for the dual step σ_d = 0.95 (1/τ − 1/2) / 8 used here."""


# ----------------------------------------------------------------------------------------------
# Taichi kernels: the TV deconvolution
# ----------------------------------------------------------------------------------------------
# The unknown u lives on the frame extended by R (the PSF radius) on every side, (K, H+2R, W+2R);
# the blur of u is the "valid" correlation onto the frame (K, H, W), and its adjoint the "full"
# convolution back onto the extended frame (both separable._tap_pass).  With symmetric taps the
# adjoint uses the same taps.


@ti.kernel
def _dual_step(
    ubar: ti.types.ndarray(dtype=ti.f32, ndim=3),
    px: ti.types.ndarray(dtype=ti.f32, ndim=3),
    py: ti.types.ndarray(dtype=ti.f32, ndim=3),
    sigma: ti.f32,
    weight: ti.f32,
    lanes: ti.template(),
):
    """p ← projection onto {|p(x)| <= μ} of p + σ ∇ū (forward differences, Neumann; the
    norm of p(x) is taken over all K images jointly)."""
    n_img, height_e, width_e = ubar.shape[0], ubar.shape[1], ubar.shape[2]
    for i, run in ti.ndrange(height_e, (width_e + lanes - 1) // lanes):
        j0, n = lane_span(run, lanes, width_e)
        i1 = ti.min(i + 1, height_e - 1)
        has_y = ti.select(i + 1 < height_e, 1.0, 0.0)
        norm2 = ti.Vector.zero(ti.f32, lanes)
        for k in range(n_img):
            for q in range(n):
                j = j0 + q
                here = ubar[k, i, j]
                gx = ti.select(j + 1 < width_e, ubar[k, i, ti.min(j + 1, width_e - 1)] - here, 0.0)
                gy = has_y * (ubar[k, i1, j] - here)
                qx = px[k, i, j] + sigma * gx
                qy = py[k, i, j] + sigma * gy
                px[k, i, j] = qx
                py[k, i, j] = qy
                norm2[q] += qx * qx + qy * qy
        scale = ti.Vector.zero(ti.f32, lanes)
        for q in range(n):
            big = norm2[q] > weight * weight
            scale[q] = ti.select(big, weight / ti.sqrt(ti.select(big, norm2[q], 1.0)), 1.0)
        for k in range(n_img):
            for q in range(n):
                px[k, i, j0 + q] *= scale[q]
                py[k, i, j0 + q] *= scale[q]


@ti.kernel
def _primal_step(
    u: ti.types.ndarray(dtype=ti.f32, ndim=3),
    ubar: ti.types.ndarray(dtype=ti.f32, ndim=3),
    d: ti.types.ndarray(dtype=ti.f32, ndim=3),
    px: ti.types.ndarray(dtype=ti.f32, ndim=3),
    py: ti.types.ndarray(dtype=ti.f32, ndim=3),
    tau: ti.f32,
    lanes: ti.template(),
):
    """u ← u − τ (Hᵀ r − div p); ū ← 2 u_new − u (div = −∇ᵀ; p is 0 on the last column/row)."""
    n_img, height_e, width_e = u.shape[0], u.shape[1], u.shape[2]
    for k, i, run in ti.ndrange(n_img, height_e, (width_e + lanes - 1) // lanes):
        j0, n = lane_span(run, lanes, width_e)
        i0 = ti.max(i - 1, 0)
        has_up = ti.select(i > 0, 1.0, 0.0)
        for q in range(n):
            j = j0 + q
            div = px[k, i, j] + py[k, i, j] - has_up * py[k, i0, j]
            div -= ti.select(j > 0, px[k, i, ti.max(j - 1, 0)], 0.0)
            old = u[k, i, j]
            new = old - tau * (d[k, i, j] - div)
            u[k, i, j] = new
            ubar[k, i, j] = 2.0 * new - old


def _check_iterations(iterations) -> int:
    if isinstance(iterations, bool) or int(iterations) != iterations or int(iterations) < 0:
        raise ValueError(f"iterations {iterations!r}: expected an integer >= 0")
    return int(iterations)


def _tv_prepare(stack, psf_taps, weight, iterations):
    """Checks shared by the kernel wrapper and the reference: (stack float32 (K, H, W), was 2-D,
    taps float64, weight, iterations, observed mask (K, H, W) bool)."""
    stack, two_d = _as_stack(stack, "stack")
    taps = _check_taps(psf_taps)
    if np.any(taps < 0):
        raise ValueError("psf_taps must be non-negative (a PSF)")
    taps = taps / taps.sum()
    weight = float(weight)
    if not (weight >= 0 and math.isfinite(weight)):
        raise ValueError(f"weight {weight!r}: expected a finite number >= 0")
    iterations = _check_iterations(iterations)
    observed = np.isfinite(stack)
    stack[~observed] = 0.0
    return stack, two_d, taps, float(np.float32(weight)), int(iterations), observed


def _tv_start(g: np.ndarray, observed: np.ndarray, r: int) -> np.ndarray:
    """The starting point: the observations, missing pixels filled from the nearest observed
    one, extended by the edge pixels (float64, (K, H+2r, W+2r))."""
    start = g.astype(np.float64)
    filled = start.copy()
    filled[~observed] = np.nan
    _fill_missing(filled)
    return np.pad(filled, ((0, 0), (r, r), (r, r)), mode="edge")


class TVDeconvolution:
    """The joint TV deconvolution of one stack, prepared: device buffers allocated once.

    Parameters
    ----------
    stack, psf_taps, weight, per_pixel :
        As :func:`tv_deconvolve`.

    :meth:`run` iterates (continuing from the previous call) and returns the restored stack.
    """

    def __init__(self, stack, psf_taps, weight, *, per_pixel: bool | None = None):
        g, self._two_d, taps, self.weight, _, observed = _tv_prepare(stack, psf_taps, weight, 0)
        self.lanes = _lanes(per_pixel)
        n_img, height, width = g.shape
        self.r = r = taps.size // 2
        self.shape = (height, width)
        he, we = height + 2 * r, width + 2 * r
        self._missing = ~observed
        self.tau = TV_TAU
        self.sigma = 0.95 * (1.0 / TV_TAU - 0.5) / 8.0
        self.iterations = 0

        def dev(a, dtype=ti.f32):
            arr = ti.ndarray(dtype=dtype, shape=a.shape)
            arr.from_numpy(a)
            return arr

        def zeros(shape):
            return dev(np.zeros(shape, np.float32))

        self._taps = dev(taps.astype(np.float32))
        self._g = dev(g)
        self._m = dev(observed.astype(np.float32))
        start = _tv_start(g, observed, r).astype(np.float32)
        self._u = dev(start)
        self._ubar = dev(start)
        self._px = zeros((n_img, he, we))
        self._py = zeros((n_img, he, we))
        self._a = zeros((n_img, he, width))
        self._res = zeros((n_img, height, width))
        self._c = zeros((n_img, he, width))
        self._d = zeros((n_img, he, we))

    def run(self, iterations: int) -> np.ndarray:
        """Run ``iterations`` more iterations; returns the restored stack (float32, the input's
        shape, NaN where the input was)."""
        iterations = _check_iterations(iterations)
        for _ in range(iterations):
            lanes = self.lanes
            _dual_step(self._ubar, self._px, self._py, self.sigma, self.weight, lanes)
            g, m = self._g, self._m
            _tap_pass(self._u, self._taps, self._a, g, m, False, "valid", "set", lanes)
            _tap_pass(self._a, self._taps, self._res, g, m, True, "valid", "residual", lanes)
            _tap_pass(self._res, self._taps, self._c, g, m, True, "adjoint", "set", lanes)
            _tap_pass(self._c, self._taps, self._d, g, m, False, "adjoint", "set", lanes)
            _primal_step(self._u, self._ubar, self._d, self._px, self._py, self.tau, lanes)
        self.iterations += int(iterations)
        r = self.r
        h, w = self.shape
        out = np.ascontiguousarray(self._u.to_numpy()[:, r : r + h, r : r + w])
        out[self._missing] = np.nan
        return out[0] if self._two_d else out


def tv_deconvolve(
    stack, psf_taps, weight: float, iterations: int = 300, *, per_pixel: bool | None = None
) -> np.ndarray:
    """Joint (vectorial) total-variation deconvolution of images of one scene (Taichi kernels).

    Minimizes ``½ Σ_k Σ_x m_k(x) ((h⊗h ∗ u_k)(x) − g_k(x))² + μ Σ_x sqrt(Σ_k |∇u_k(x)|²)``
    over u on the frame extended by the PSF radius R, m_k = 1 where g_k is finite, by
    ``iterations`` primal–dual steps (Condat–Vũ, explicit data gradient, τ = :data:`TV_TAU`),
    starting from the observations.

    Parameters
    ----------
    stack : (K, H, W) or (H, W) array_like
        Blurred images g_k (converted to float32); non-finite pixels are missing.
    psf_taps : (2R+1,) array_like
        Symmetric non-negative PSF taps (renormalized to sum 1), e.g. :func:`gaussian_psf_taps`.
    weight : float
        μ >= 0, in image units (about a third of the images' noise σ suits photometric images;
        0: plain Landweber iterations towards the inverse).
    iterations : int
        Number of steps (>= 0; 0 returns the observations).
    per_pixel : bool, optional
        As :func:`filter_stack`.

    Returns
    -------
    float32 array of the input's shape: the restored images, NaN where the input was not finite.

    Raises
    ------
    ValueError
        Bad shapes, taps, weight or iterations.

    Notes
    -----
    The joint norm makes the K images share their edges, as the photometric images of one
    surface under K lights do.  The iteration converges for any start; a few hundred steps
    bring the photometric images within noise of the minimizer.
    """
    solver = TVDeconvolution(stack, psf_taps, weight, per_pixel=per_pixel)
    return solver.run(iterations)


def tv_deconvolve_reference(stack, psf_taps, weight: float, iterations: int = 300) -> np.ndarray:
    """Plain numpy version of :func:`tv_deconvolve` (float64 arithmetic, float32 result): the
    same iteration written with array slicing and ``np.convolve``-style sums."""
    g, two_d, taps, weight, iterations, observed = _tv_prepare(stack, psf_taps, weight, iterations)
    g = g.astype(np.float64)
    m = observed.astype(np.float64)
    n_img, height, width = g.shape
    r = taps.size // 2
    tau = TV_TAU
    sigma = 0.95 * (1.0 / TV_TAU - 0.5) / 8.0
    u = _tv_start(g, observed, r)
    ubar = u.copy()
    px = np.zeros_like(u)
    py = np.zeros_like(u)
    n = taps.size
    for _ in range(iterations):
        gx = np.zeros_like(u)
        gy = np.zeros_like(u)
        gx[:, :, :-1] = ubar[:, :, 1:] - ubar[:, :, :-1]
        gy[:, :-1, :] = ubar[:, 1:, :] - ubar[:, :-1, :]
        px += sigma * gx
        py += sigma * gy
        norm = np.sqrt(np.sum(px * px + py * py, axis=0))
        scale = np.where(norm > weight, weight / np.maximum(norm, 1e-300), 1.0)
        px *= scale
        py *= scale
        a = sum(taps[t] * u[:, :, t : t + width] for t in range(n))  # (K, H+2r, W)
        b = sum(taps[t] * a[:, t : t + height, :] for t in range(n))  # (K, H, W)
        res = m * (b - g)
        c = np.zeros((n_img, height + 2 * r, width))
        for t in range(n):
            c[:, t : t + height, :] += taps[t] * res
        d = np.zeros_like(u)
        for t in range(n):
            d[:, :, t : t + width] += taps[t] * c
        div = px + py
        div[:, :, 1:] -= px[:, :, :-1]
        div[:, 1:, :] -= py[:, :-1, :]
        new = u - tau * (d - div)
        ubar = 2.0 * new - u
        u = new
    out = u[:, r : r + height, r : r + width].astype(np.float32)
    out[~observed] = np.nan
    return out[0] if two_d else out
