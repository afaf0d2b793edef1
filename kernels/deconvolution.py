"""Camera blur and its regularised inverses: the pixel-integrated Gaussian PSF, a Wiener-type
filter (separable terms) and a joint total-variation deconvolution (Taichi, with numpy references).

A camera lens spreads each object point over a point spread function (PSF); the sensor then
integrates over each pixel.  Modelled as a Gaussian of σ camera pixels integrated over square
pixels, the blur of an image sampled on the pixel grid is the separable discrete convolution
with the taps of :func:`gaussian_psf_taps` along rows and along columns (``h ⊗ h``).  Both
inverses here take those taps:

* :func:`wiener_filter` designs a linear restoration filter (regularised inverse, DC gain 1) as
  a short sum of separable terms, :func:`filter_stack` applies it (no FFT: each term is a pass
  along the rows and one along the columns).  Linear, so its transfer function and its noise
  gain are known in closed form (:class:`SeparableFilter`).
* :func:`tv_deconvolve` restores a stack of K images of the same scene jointly:
  ``argmin_u ½ Σ_k ‖M_k (h⊗h ∗ u_k − g_k)‖² + μ Σ_x sqrt(Σ_k |∇u_k(x)|²)``,
  a vectorial total variation that keeps edges shared by the images sharp (creases, albedo
  and shadow edges) where a linear inverse would trade them against noise.  Solved by the
  primal–dual iteration of Condat (2013) / Vũ (2013) with an explicit data gradient, on the
  image extended by the PSF radius (the blur of the unknown outside the frame is part of the
  model, so the borders are restored without a boundary assumption).

Layouts (CONVENTIONS.md): images ``(H, W)`` or stacks ``(K, H, W)``, indexed [row, col];
float32 in the kernels, float64 in the references.  Non-finite pixels are missing
observations: the filter fills them from the nearest finite pixel and returns them NaN again;
the TV deconvolution leaves them out of its data term (the TV fills them) and returns NaN there.

References
----------
.. [1] L. Condat, "A primal-dual splitting method for convex optimization involving Lipschitzian,
   proximable and linear composite terms", J. Optim. Theory Appl. 158 (2013) 460-479.
.. [2] P. Blomgren, T. F. Chan, "Color TV: total variation methods for restoration of
   vector-valued images", IEEE Trans. Image Processing 7 (1998) 304-309.
"""

# No ``from __future__ import annotations``: Taichi reads the kernels' annotations as objects.
import math
from dataclasses import dataclass

import numpy as np
import taichi as ti

from kernels import runtime
from kernels._checks import _as_real_array, _shape_str

__all__ = [
    "SeparableFilter",
    "TVDeconvolution",
    "TV_TAU",
    "filter_stack",
    "filter_stack_reference",
    "gaussian_psf_taps",
    "psf_transfer",
    "tv_deconvolve",
    "tv_deconvolve_reference",
    "wiener_filter",
]

MAX_SIGMA_PX = 5.0
"""Largest PSF σ (camera pixels) the taps are made for."""

TV_TAU = 0.9
"""Primal step τ of the TV iteration.  With the data term's Lipschitz constant β = ‖h⊗h‖² <= 1
(non-negative taps summing to 1) and ‖∇‖² <= 8, Condat's condition 1/τ − 8 σ_d >= β/2 holds
for the dual step σ_d = 0.95 (1/τ − 1/2) / 8 used here."""


# ----------------------------------------------------------------------------------------------
# The PSF and the filter design (host side, numpy)
# ----------------------------------------------------------------------------------------------

def gaussian_psf_taps(sigma_px: float) -> np.ndarray:
    """Taps of a Gaussian PSF of σ pixels integrated over unit pixels: (2R+1,) float64, sum 1.

    ``taps[R + n] = Φ((n + ½)/σ) − Φ((n − ½)/σ)`` for |n| <= R = ceil(4σ) + 1, renormalized
    (the tails beyond R hold < 1e-4 of the flux).  The 2-D PSF is ``outer(taps, taps)``.

    Raises
    ------
    ValueError
        σ not in (0, 5] pixels.
    """
    sigma = float(sigma_px)
    if not (0.0 < sigma <= MAX_SIGMA_PX):
        raise ValueError(f"sigma_px {sigma_px!r}: expected 0 < σ <= {MAX_SIGMA_PX} pixels")
    r = int(math.ceil(4.0 * sigma)) + 1
    edges = (np.arange(-r, r + 2) - 0.5) / sigma  # pixel edges in units of σ
    cdf = np.array([0.5 * (1.0 + math.erf(e / math.sqrt(2.0))) for e in edges])  # Φ
    taps = np.diff(cdf)
    return taps / taps.sum()


def _check_taps(taps, name: str = "psf_taps") -> np.ndarray:
    t = np.asarray(_as_real_array(taps, name), dtype=np.float64)
    if t.ndim != 1 or t.size % 2 != 1:
        raise ValueError(f"{name} must be 1-D with an odd length, got shape {_shape_str(t)}")
    if not np.all(np.isfinite(t)):
        raise ValueError(f"{name} must be finite")
    if not np.allclose(t, t[::-1], rtol=0, atol=1e-12 * max(1.0, np.abs(t).max())):
        raise ValueError(f"{name} must be symmetric (a centred PSF)")
    return t


def psf_transfer(taps, freq) -> np.ndarray:
    """Transfer function of symmetric 1-D taps at ``freq`` cycles per pixel (real, float64).

    ``H(f) = Σ_n taps[R + n] cos(2π f n)``; the 2-D PSF ``h ⊗ h`` has H(f_row) H(f_col).
    """
    t = _check_taps(taps, "taps")
    r = t.size // 2
    n = np.arange(-r, r + 1, dtype=np.float64)
    f = np.asarray(freq, dtype=np.float64)
    return np.tensordot(np.cos(2.0 * np.pi * f[..., None] * n), t, axes=([-1], [0]))


@dataclass(frozen=True)
class SeparableFilter:
    """A 2-D FIR filter as a sum of separable terms: ``k = Σ_j outer(rows[j], cols[j])``.

    ``rows[j]`` runs along the image rows (the first axis), ``cols[j]`` along the columns; all
    taps have the same odd length 2R+1 and are applied as a correlation centred on tap R.
    """

    rows: tuple
    cols: tuple
    design: dict
    """How it was designed (kind, regularisation, radius, rank, energy left out)."""

    @property
    def radius(self) -> int:
        return (len(self.rows[0]) - 1) // 2

    @property
    def kernel(self) -> np.ndarray:
        """The (2R+1, 2R+1) kernel, float64."""
        return sum(np.outer(np.asarray(a), np.asarray(b)) for a, b in zip(self.rows, self.cols))

    def transfer(self, f_row, f_col) -> np.ndarray:
        """Transfer function at (f_row, f_col) cycles per pixel (real part; the designs here
        are symmetric, so it is real)."""
        k = self.kernel
        r = self.radius
        n = np.arange(-r, r + 1)
        er = np.exp(-2j * np.pi * np.asarray(f_row, float)[..., None] * n)
        ec = np.exp(-2j * np.pi * np.asarray(f_col, float)[..., None] * n)
        return np.real(np.einsum("...a,ab,...b->...", er, k, ec))

    @property
    def noise_gain(self) -> float:
        """Std of the output over the std of white input noise: ‖k‖₂."""
        return float(np.sqrt(np.sum(self.kernel ** 2)))


def wiener_filter(psf_taps, regularization: float, *, radius: int | None = None,
                  rank_tol: float = 1e-6, grid: int = 256) -> SeparableFilter:
    """Regularised inverse of the separable PSF ``h ⊗ h``, as a few separable terms.

    The filter's transfer function is

        W(f) = H(f) / (H(f)² + λ D(f)),   H = H(f_row) H(f_col),
        D = 4 sin²(π f_row) + 4 sin²(π f_col)  (the squared gradient),

    the Wiener filter for a signal power ∝ 1/|f|² (natural images) and white noise, with
    λ = noise variance / signal-gradient variance.  D(0) = 0, so flat fields keep their level
    (DC gain 1).  It is sampled on a ``grid`` × ``grid`` frequency grid, its kernel truncated
    to (2R+1)² taps, and written as the fewest singular-value terms that hold all but
    ``rank_tol`` of its energy, rescaled to DC gain 1.

    Parameters
    ----------
    psf_taps : (2r+1,) array_like
        Symmetric PSF taps (e.g. :func:`gaussian_psf_taps`).
    regularization : float
        λ > 0.  Smaller restores more (closer to the inverse) and amplifies noise more.
    radius : int, optional
        R; default 2r + 2 (the filter is longer than the PSF).

    Returns
    -------
    SeparableFilter

    Raises
    ------
    ValueError
        Bad taps, λ <= 0, R < 1 or R >= grid / 2.
    """
    t = _check_taps(psf_taps)
    lam = float(regularization)
    if not (lam > 0 and math.isfinite(lam)):
        raise ValueError(f"regularization {regularization!r}: expected a finite number > 0")
    R = 2 * (t.size // 2) + 2 if radius is None else int(radius)
    if not (1 <= R < grid // 2):
        raise ValueError(f"radius {radius!r}: expected 1 <= R < {grid // 2}")
    f = np.fft.fftfreq(grid)
    h = psf_transfer(t, f)
    hh = h[:, None] * h[None, :]
    s2 = 4.0 * np.sin(np.pi * f) ** 2
    w = hh / (hh * hh + lam * (s2[:, None] + s2[None, :]))
    k = np.fft.fftshift(np.real(np.fft.ifft2(w)))
    c = grid // 2
    k = k[c - R:c + R + 1, c - R:c + R + 1]
    k = k / k.sum()  # the truncation's DC loss put back
    u, s, vt = np.linalg.svd(k)
    energy = np.cumsum(s ** 2) / np.sum(s ** 2)
    rank = int(np.searchsorted(energy, 1.0 - rank_tol) + 1)
    approx = sum(np.outer(u[:, j], vt[j]) * s[j] for j in range(rank))
    dc = float(approx.sum())  # the rank truncation moves the DC gain a little: put it back
    rows = tuple(np.ascontiguousarray(u[:, j] * math.sqrt(s[j]) / dc) for j in range(rank))
    cols = tuple(np.ascontiguousarray(vt[j] * math.sqrt(s[j])) for j in range(rank))
    design = {"kind": "wiener", "regularization": lam, "radius": R, "rank": rank,
              "energy_left_out": float(1.0 - energy[rank - 1])}
    return SeparableFilter(rows, cols, design)


# ----------------------------------------------------------------------------------------------
# Taichi kernels: separable correlation passes
# ----------------------------------------------------------------------------------------------
# Every kernel takes ``lanes`` (a template): a thread handles ``lanes`` adjacent pixels of one
# row, and each pass over the taps ends in a loop over those pixels, which LLVM vectorizes with
# contiguous loads on CPU backends (_CPU_LANES); GPU backends take one pixel per thread
# (lanes = 1).

_CPU_LANES = 64
"""Pixels per thread on CPU backends."""


def _lanes(per_pixel: bool | None = None) -> int:
    info = runtime.ensure_initialized()
    if per_pixel is None:
        per_pixel = info.on_gpu
    return 1 if per_pixel else _CPU_LANES


@ti.func
def _mirror(i, n):
    """Index i reflected into [0, n) (edge pixel repeated: d c b a | a b c d), |overhang| <= n."""
    j = i
    if j < 0:
        j = -j - 1
    if j >= n:
        j = 2 * n - j - 1
    return j


@ti.kernel
def _pass_cols_mirror(src: ti.types.ndarray(dtype=ti.f32, ndim=3),
                      taps: ti.types.ndarray(dtype=ti.f32, ndim=1),
                      dst: ti.types.ndarray(dtype=ti.f32, ndim=3), lanes: ti.template()):
    n_img, height, width = src.shape[0], src.shape[1], src.shape[2]
    r = (taps.shape[0] - 1) // 2
    for k, i, run in ti.ndrange(n_img, height, (width + lanes - 1) // lanes):
        j0 = run * lanes
        n = ti.min(lanes, width - j0)
        acc = ti.Vector.zero(ti.f32, lanes)
        for t in range(taps.shape[0]):
            w = taps[t]
            for q in range(n):
                acc[q] += w * src[k, i, _mirror(j0 + q + t - r, width)]
        for q in range(n):
            dst[k, i, j0 + q] = acc[q]


@ti.kernel
def _pass_rows_mirror(src: ti.types.ndarray(dtype=ti.f32, ndim=3),
                      taps: ti.types.ndarray(dtype=ti.f32, ndim=1),
                      dst: ti.types.ndarray(dtype=ti.f32, ndim=3), lanes: ti.template()):
    """dst += the pass along the rows (the terms of a SeparableFilter accumulate)."""
    n_img, height, width = src.shape[0], src.shape[1], src.shape[2]
    r = (taps.shape[0] - 1) // 2
    for k, i, run in ti.ndrange(n_img, height, (width + lanes - 1) // lanes):
        j0 = run * lanes
        n = ti.min(lanes, width - j0)
        acc = ti.Vector.zero(ti.f32, lanes)
        for t in range(taps.shape[0]):
            w = taps[t]
            ii = _mirror(i + t - r, height)
            for q in range(n):
                acc[q] += w * src[k, ii, j0 + q]
        for q in range(n):
            dst[k, i, j0 + q] += acc[q]


def _as_stack(images, name: str = "images"):
    """(H, W) or (K, H, W) real → (float32 (K, H, W) C-contiguous copy, was 2-D)."""
    a = _as_real_array(images, name)
    if a.ndim not in (2, 3):
        raise ValueError(f"{name} must be (H, W) or (K, H, W), got {_shape_str(a)}")
    two_d = a.ndim == 2
    a = np.array(a[None] if two_d else a, dtype=np.float32, order="C", copy=True)
    if a.shape[1] < 1 or a.shape[2] < 1:
        raise ValueError(f"{name} must not be empty, got {_shape_str(images)}")
    return a, two_d


def _fill_missing(stack: np.ndarray) -> np.ndarray | None:
    """Replace non-finite pixels by their nearest finite pixel of the same image, in place;
    returns the missing mask (None when every pixel is finite)."""
    bad = ~np.isfinite(stack)
    if not bad.any():
        return None
    from scipy import ndimage
    for k in range(stack.shape[0]):
        if bad[k].all():
            stack[k] = 0.0
        elif bad[k].any():
            idx = ndimage.distance_transform_edt(bad[k], return_distances=False,
                                                 return_indices=True)
            stack[k] = stack[k][idx[0], idx[1]]
    return bad


def _check_filter(filt: SeparableFilter, height: int, width: int) -> None:
    if not isinstance(filt, SeparableFilter):
        raise ValueError(f"filt must be a SeparableFilter, got {type(filt).__name__}")
    if filt.radius >= min(height, width):
        raise ValueError(f"filter radius {filt.radius} must be below the image size "
                         f"({height} x {width})")


def filter_stack(images, filt: SeparableFilter, *, per_pixel: bool | None = None) -> np.ndarray:
    """Apply a :class:`SeparableFilter` to an image or a stack (Taichi kernels).

    Parameters
    ----------
    images : (H, W) or (K, H, W) array_like
        Real images (converted to float32).  Non-finite pixels are filled from the nearest
        finite pixel before filtering and are NaN in the result.
    filt : SeparableFilter
        E.g. :func:`wiener_filter`.  Its radius must be below H and W.
    per_pixel : bool, optional
        One thread per pixel (default on GPU backends) or runs of pixels per thread (default
        on CPU backends); the tests run both.

    Returns
    -------
    float32 array of the input's shape.  Borders: the image mirrored about its edge pixels.

    Raises
    ------
    ValueError
        Bad shape or filter.
    """
    stack, two_d = _as_stack(images)
    _, height, width = stack.shape
    _check_filter(filt, height, width)
    lanes = _lanes(per_pixel)
    bad = _fill_missing(stack)
    tmp = np.empty_like(stack)
    out = np.zeros_like(stack)
    for a, b in zip(filt.rows, filt.cols):
        _pass_cols_mirror(stack, np.ascontiguousarray(b, np.float32), tmp, lanes)
        _pass_rows_mirror(tmp, np.ascontiguousarray(a, np.float32), out, lanes)
    if bad is not None:
        out[bad] = np.nan
    return out[0] if two_d else out


def filter_stack_reference(images, filt: SeparableFilter) -> np.ndarray:
    """Plain numpy version of :func:`filter_stack` (float64 arithmetic, float32 result): the
    full 2-D kernel ``filt.kernel`` correlated with the mirrored image, pixel by pixel offset."""
    stack, two_d = _as_stack(images)
    _, height, width = stack.shape
    _check_filter(filt, height, width)
    bad = _fill_missing(stack)
    k = filt.kernel
    R = filt.radius
    padded = np.pad(stack.astype(np.float64), ((0, 0), (R, R), (R, R)), mode="symmetric")
    out = np.zeros(stack.shape, np.float64)
    for di in range(2 * R + 1):
        for dj in range(2 * R + 1):
            out += k[di, dj] * padded[:, di:di + height, dj:dj + width]
    out = out.astype(np.float32)
    if bad is not None:
        out[bad] = np.nan
    return out[0] if two_d else out


# ----------------------------------------------------------------------------------------------
# Taichi kernels: the TV deconvolution
# ----------------------------------------------------------------------------------------------
# The unknown u lives on the frame extended by R (the PSF radius) on every side, (K, H+2R, W+2R);
# the blur of u is the "valid" correlation onto the frame (K, H, W), and its adjoint the "full"
# convolution back onto the extended frame.  With symmetric taps the adjoint uses the same taps.

@ti.kernel
def _blur_cols_valid(u: ti.types.ndarray(dtype=ti.f32, ndim=3),
                     taps: ti.types.ndarray(dtype=ti.f32, ndim=1),
                     a: ti.types.ndarray(dtype=ti.f32, ndim=3), lanes: ti.template()):
    n_img, height_e, width = a.shape[0], a.shape[1], a.shape[2]
    for k, i, run in ti.ndrange(n_img, height_e, (width + lanes - 1) // lanes):
        j0 = run * lanes
        n = ti.min(lanes, width - j0)
        acc = ti.Vector.zero(ti.f32, lanes)
        for t in range(taps.shape[0]):
            w = taps[t]
            for q in range(n):
                acc[q] += w * u[k, i, j0 + q + t]
        for q in range(n):
            a[k, i, j0 + q] = acc[q]


@ti.kernel
def _blur_rows_residual(a: ti.types.ndarray(dtype=ti.f32, ndim=3),
                        taps: ti.types.ndarray(dtype=ti.f32, ndim=1),
                        g: ti.types.ndarray(dtype=ti.f32, ndim=3),
                        m: ti.types.ndarray(dtype=ti.f32, ndim=3),
                        res: ti.types.ndarray(dtype=ti.f32, ndim=3), lanes: ti.template()):
    """res = m (blur(u) − g): m is 1 where observed, 0 where missing."""
    n_img, height, width = res.shape[0], res.shape[1], res.shape[2]
    for k, i, run in ti.ndrange(n_img, height, (width + lanes - 1) // lanes):
        j0 = run * lanes
        n = ti.min(lanes, width - j0)
        acc = ti.Vector.zero(ti.f32, lanes)
        for t in range(taps.shape[0]):
            w = taps[t]
            for q in range(n):
                acc[q] += w * a[k, i + t, j0 + q]
        for q in range(n):
            res[k, i, j0 + q] = m[k, i, j0 + q] * (acc[q] - g[k, i, j0 + q])


@ti.kernel
def _adjoint_rows(res: ti.types.ndarray(dtype=ti.f32, ndim=3),
                  taps: ti.types.ndarray(dtype=ti.f32, ndim=1),
                  c: ti.types.ndarray(dtype=ti.f32, ndim=3), lanes: ti.template()):
    n_img, height_e, width = c.shape[0], c.shape[1], c.shape[2]
    height = res.shape[1]
    for k, i, run in ti.ndrange(n_img, height_e, (width + lanes - 1) // lanes):
        j0 = run * lanes
        n = ti.min(lanes, width - j0)
        acc = ti.Vector.zero(ti.f32, lanes)
        for t in range(taps.shape[0]):
            s = i - t
            if 0 <= s < height:
                w = taps[t]
                for q in range(n):
                    acc[q] += w * res[k, s, j0 + q]
        for q in range(n):
            c[k, i, j0 + q] = acc[q]


@ti.kernel
def _adjoint_cols(c: ti.types.ndarray(dtype=ti.f32, ndim=3),
                  taps: ti.types.ndarray(dtype=ti.f32, ndim=1),
                  d: ti.types.ndarray(dtype=ti.f32, ndim=3), lanes: ti.template()):
    n_img, height_e, width_e = d.shape[0], d.shape[1], d.shape[2]
    width = c.shape[2]
    for k, i, run in ti.ndrange(n_img, height_e, (width_e + lanes - 1) // lanes):
        j0 = run * lanes
        n = ti.min(lanes, width_e - j0)
        acc = ti.Vector.zero(ti.f32, lanes)
        for t in range(taps.shape[0]):
            w = taps[t]
            for q in range(n):
                s = j0 + q - t
                inside = (s >= 0) & (s < width)
                acc[q] += ti.select(inside, w * c[k, i, ti.min(ti.max(s, 0), width - 1)], 0.0)
        for q in range(n):
            d[k, i, j0 + q] = acc[q]


@ti.kernel
def _dual_step(ubar: ti.types.ndarray(dtype=ti.f32, ndim=3),
               px: ti.types.ndarray(dtype=ti.f32, ndim=3),
               py: ti.types.ndarray(dtype=ti.f32, ndim=3), sigma: ti.f32, weight: ti.f32,
               lanes: ti.template()):
    """p ← projection onto {|p(x)| <= μ} of p + σ ∇ū (forward differences, Neumann; the
    norm of p(x) is taken over all K images jointly)."""
    n_img, height_e, width_e = ubar.shape[0], ubar.shape[1], ubar.shape[2]
    for i, run in ti.ndrange(height_e, (width_e + lanes - 1) // lanes):
        j0 = run * lanes
        n = ti.min(lanes, width_e - j0)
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
def _primal_step(u: ti.types.ndarray(dtype=ti.f32, ndim=3),
                 ubar: ti.types.ndarray(dtype=ti.f32, ndim=3),
                 d: ti.types.ndarray(dtype=ti.f32, ndim=3),
                 px: ti.types.ndarray(dtype=ti.f32, ndim=3),
                 py: ti.types.ndarray(dtype=ti.f32, ndim=3), tau: ti.f32, lanes: ti.template()):
    """u ← u − τ (Hᵀ r − div p); ū ← 2 u_new − u (div = −∇ᵀ; p is 0 on the last column/row)."""
    n_img, height_e, width_e = u.shape[0], u.shape[1], u.shape[2]
    for k, i, run in ti.ndrange(n_img, height_e, (width_e + lanes - 1) // lanes):
        j0 = run * lanes
        n = ti.min(lanes, width_e - j0)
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
    if isinstance(iterations, bool) or int(iterations) != iterations or int(iterations) < 0:
        raise ValueError(f"iterations {iterations!r}: expected an integer >= 0")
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
        if isinstance(iterations, bool) or int(iterations) != iterations or iterations < 0:
            raise ValueError(f"iterations {iterations!r}: expected an integer >= 0")
        for _ in range(int(iterations)):
            lanes = self.lanes
            _dual_step(self._ubar, self._px, self._py, self.sigma, self.weight, lanes)
            _blur_cols_valid(self._u, self._taps, self._a, lanes)
            _blur_rows_residual(self._a, self._taps, self._g, self._m, self._res, lanes)
            _adjoint_rows(self._res, self._taps, self._c, lanes)
            _adjoint_cols(self._c, self._taps, self._d, lanes)
            _primal_step(self._u, self._ubar, self._d, self._px, self._py, self.tau, lanes)
        self.iterations += int(iterations)
        r = self.r
        h, w = self.shape
        out = np.ascontiguousarray(self._u.to_numpy()[:, r:r + h, r:r + w])
        out[self._missing] = np.nan
        return out[0] if self._two_d else out


def tv_deconvolve(stack, psf_taps, weight: float, iterations: int = 300, *,
                  per_pixel: bool | None = None) -> np.ndarray:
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
    if isinstance(iterations, bool) or int(iterations) != iterations or iterations < 0:
        raise ValueError(f"iterations {iterations!r}: expected an integer >= 0")
    return solver.run(int(iterations))


def tv_deconvolve_reference(stack, psf_taps, weight: float, iterations: int = 300) -> np.ndarray:
    """Plain numpy version of :func:`tv_deconvolve` (float64 arithmetic, float32 result): the
    same iteration written with array slicing and ``np.convolve``-style sums."""
    g, two_d, taps, weight, iterations, observed = _tv_prepare(stack, psf_taps, weight,
                                                                iterations)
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
        a = sum(taps[t] * u[:, :, t:t + width] for t in range(n))  # (K, H+2r, W)
        b = sum(taps[t] * a[:, t:t + height, :] for t in range(n))  # (K, H, W)
        res = m * (b - g)
        c = np.zeros((n_img, height + 2 * r, width))
        for t in range(n):
            c[:, t:t + height, :] += taps[t] * res
        d = np.zeros_like(u)
        for t in range(n):
            d[:, :, t:t + width] += taps[t] * c
        div = px + py
        div[:, :, 1:] -= px[:, :, :-1]
        div[:, 1:, :] -= py[:, :-1, :]
        new = u - tau * (d - div)
        ubar = 2.0 * new - u
        u = new
    out = u[:, r:r + height, r:r + width].astype(np.float32)
    out[~observed] = np.nan
    return out[0] if two_d else out
