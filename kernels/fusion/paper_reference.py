"""numpy references of the paper's fusion: the energy and one sweep (Eq. 9-15, float64)."""

import numpy as np

from ._common import _check_map, _check_method, _check_omega
from .paper import (
    DEFAULT_OMEGA,
    SweepProblem,
    SweepResult,
    _links_np,
    _slope_weights,
    sweep_problem,
)
from .paper_kernels import _LN2_MINUS_1

__all__ = ["fusion_energy", "fusion_sweep_reference"]


def _phi_scaled_np(x: np.ndarray) -> np.ndarray:
    """float64 twin of :func:`_phi_scaled`."""
    xl = np.minimum(x, 0.5)
    return np.where(x < 0.5, -np.log1p(-xl) - xl, _LN2_MINUS_1 + x)


def fusion_energy(height, normals, h_sl, pitch_mm, valid=None) -> float:
    """The energy whose stationary point is the fixed point of the paper's update (numpy, float64).

    ``E(h) = sum_x w_x (S_x - S_Px)^2 + sum_y w_y (S_y - S_Py)^2
    + (4 / chi^2) sum_{h_SL finite} Phi(h - h_SL)``, dimensionless, with S from Eq. 14, S_P from
    Eq. 15, the weights w of the slope terms as in the module notes, and
    ``Phi(e) = chi^2 [-ln(1 - x) - x]``, x = e^2 / (2 chi^2), for |e| < chi;
    ``Phi(e) = chi^2 (ln 2 - 1/2) + (e^2 - chi^2) / 2`` beyond.

    Parameters
    ----------
    height : (H, W) array_like
        The surface h, mm.
    normals : (H, W, 3) array_like
        Photometric normals.
    h_sl : (H, W) array_like
        (Median-filtered) structured-light height, mm, NaN in holes.
    pitch_mm : float
        chi, mm.
    valid : (H, W) array_like of bool, optional
        Usable normals (see :func:`photometric_slopes`).

    Returns
    -------
    float

    Raises
    ------
    ValueError
        Bad shapes or pitch.

    Notes
    -----
    Why this energy: the slope part's gradient is dE_S/dh = -(4 / chi^2) dh_P with dh_P of Eq. 12
    (in our frame), and Phi was built so that (4 / chi^2) Phi'(e) = (4 / chi^2) lambda /
    (1 - lambda) e with lambda of Eq. 11.  Then the paper's update (Eq. 9) is exactly
    ``h_(n+1) - h_n = -(1 - lambda) (chi^2 / 4) dE/dh``, a diagonally preconditioned gradient
    step on E: it descends E, and its fixed points are the stationary points of E.  E is convex
    (Phi'' >= 0).  Phi is quartic near 0 (Phi ~ e^4 / (8 chi^2)) and quadratic beyond chi: the
    structured light pulls hard on gross errors and barely at all within a pixel pitch, where
    the normals decide.
    """
    p = sweep_problem(normals, h_sl, pitch_mm, valid)
    h = _check_map(height, "height", p.usable.shape).astype(np.float64)
    chi = p.chi
    wx, wy = _slope_weights(p.usable)
    sx = np.zeros_like(h)
    sy = np.zeros_like(h)
    sx[:, 1:-1] = (h[:, 2:] - h[:, :-2]) / (2 * chi)
    sy[1:-1, :] = (h[:-2, :] - h[2:, :]) / (2 * chi)
    dsx = np.where(wx, sx - p.slopes[..., 0], 0.0)
    dsy = np.where(wy, sy - p.slopes[..., 1], 0.0)
    has = np.isfinite(p.h_sl)
    e = np.where(has, h - p.h_sl, 0.0)
    x = e * e / (2 * chi * chi)
    return float(
        np.sum(dsx**2) + np.sum(dsy**2) + 4.0 * np.sum(np.where(has, _phi_scaled_np(x), 0))
    )


def _kappa_np(q: np.ndarray) -> np.ndarray:
    """float64 twin of :func:`_kappa`."""
    qc = np.minimum(q, 1.0)
    return np.where(q < 1, (6 * qc - qc * qc) / (2 - qc) ** 2, 1.0)


def _reference_terms(h: np.ndarray, p: SweepProblem):
    """dh_P (Eq. 12-14), the number of links, dh_SL and the has-SL mask, float64."""
    chi = p.chi
    wx, wy = _slope_weights(p.usable)
    sx = np.zeros_like(h)
    sy = np.zeros_like(h)
    sx[:, 1:-1] = (h[:, 2:] - h[:, :-2]) / (2 * chi)  # Eq. 14, x = +col
    sy[1:-1, :] = (h[:-2, :] - h[2:, :]) / (2 * chi)  # Eq. 14, y = -row
    dsx = np.pad(np.where(wx, sx - p.slopes[..., 0], 0.0), 1)  # Eq. 13, 0 outside
    dsy = np.pad(np.where(wy, sy - p.slopes[..., 1], 0.0), 1)
    # Eq. 12 in our frame: x+1 -> col+1, y+1 -> row-1.
    dh_p = (chi / 4) * (dsx[1:-1, 2:] - dsx[1:-1, :-2] + dsy[:-2, 1:-1] - dsy[2:, 1:-1])
    n_links = sum(_links_np(wx, wy))
    has = np.isfinite(p.h_sl)
    d_sl = np.where(has, p.h_sl - h, 0.0)  # Eq. 10
    return dh_p, n_links, d_sl, has


def fusion_sweep_reference(
    height, normals, h_sl, pitch_mm, valid=None, *, method="paper", omega=DEFAULT_OMEGA
) -> SweepResult:
    """numpy reference of one sweep, written from Eq. 9-15 directly (float64 inside).

    Same parameters and result as :func:`fusion_sweep`.
    """
    method = _check_method(method)
    omega = _check_omega(omega)
    p = sweep_problem(normals, h_sl, pitch_mm, valid)
    h = _check_map(height, "height", p.usable.shape).astype(np.float64)
    chi = p.chi
    _, n_links, _, has = _reference_terms(h, p)
    active = (n_links > 0) | has
    h_in = h.copy()
    if method == "paper":
        dh_p, _, d_sl, has = _reference_terms(h, p)
        lam = np.where(has, np.minimum((d_sl / chi) ** 2 / 2, 0.5), 0.0)  # Eq. 11
        h = h + (1 - lam) * dh_p + lam * d_sl  # Eq. 9
    else:
        rows, cols = np.indices(h.shape)
        colour = ((rows // 2) + (cols // 2)) % 2
        for c in (0, 1):
            dh_p, n_links, d_sl, has = _reference_terms(h, p)
            q = (d_sl / chi) ** 2
            lam = np.where(has, np.minimum(q / 2, 0.5), 0.0)
            grad = dh_p + lam / (1 - lam) * d_sl
            k_slope = n_links / 8
            curv = k_slope + np.where(has, _kappa_np(q), 0.0)
            trial = omega * grad / np.maximum(curv, 1e-30)
            d2 = d_sl - trial
            q2 = (d2 / chi) ** 2
            q_hi = np.maximum(q, q2)
            q_lo = np.where(d_sl * d2 < 0, 0.0, np.minimum(q, q2))
            k_max = np.where(q_hi < 1, _kappa_np(q_hi), np.where(q_lo < 1, 5.0, 1.0))
            bound = k_slope + np.where(has, k_max, 0.0)
            ok = (colour == c) & (curv > 1e-20)
            h = h + np.where(ok, omega * grad / np.where(ok, bound, 1.0), 0.0)
    n_active = int(active.sum())
    mean = float(np.abs(h - h_in)[active].sum() / n_active) if n_active else 0.0
    return SweepResult(height=h.astype(np.float32), mean_adjustment_mm=mean)
