"""The camera PSF and the filter design (host side, numpy): the pixel-integrated Gaussian's
taps, their transfer function, and the Wiener-type restoration filter as a sum of separable terms.
"""

import math
from dataclasses import dataclass

import numpy as np

from kernels._checks import _as_real_array, _shape_str

MAX_SIGMA_PX = 5.0
"""Largest PSF σ (camera pixels) the taps are made for."""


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
        return float(np.sqrt(np.sum(self.kernel**2)))


def wiener_filter(
    psf_taps,
    regularization: float,
    *,
    radius: int | None = None,
    rank_tol: float = 1e-6,
    grid: int = 256,
) -> SeparableFilter:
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
    k = k[c - R : c + R + 1, c - R : c + R + 1]
    k = k / k.sum()  # the truncation's DC loss put back
    u, s, vt = np.linalg.svd(k)
    energy = np.cumsum(s**2) / np.sum(s**2)
    rank = int(np.searchsorted(energy, 1.0 - rank_tol) + 1)
    approx = sum(np.outer(u[:, j], vt[j]) * s[j] for j in range(rank))
    dc = float(approx.sum())  # the rank truncation moves the DC gain a little: put it back
    rows = tuple(np.ascontiguousarray(u[:, j] * math.sqrt(s[j]) / dc) for j in range(rank))
    cols = tuple(np.ascontiguousarray(vt[j] * math.sqrt(s[j])) for j in range(rank))
    design = {
        "kind": "wiener",
        "regularization": lam,
        "radius": R,
        "rank": rank,
        "energy_left_out": float(1.0 - energy[rank - 1]),
    }
    return SeparableFilter(rows, cols, design)
