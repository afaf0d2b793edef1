"""The frequency split of a fusion, measured: which input owns which scale (numpy / scipy.fft).

For a fused height h_f, two difference maps are decomposed into octave bands of spatial
wavelength with the orthonormal 2-D DCT (the transform whose basis diagonalizes the Neumann
grid Laplacian, so band energies add up to the map's, Parseval):

* ``final - SL``: h_f minus the structured-light height (0 where either is missing);
* ``final - normals``: h_f minus the least-squares integral of the photometric normals'
  forward differences d = chi (S_p + S_q) / 2 (Eq. 15).  It is computed without forming the
  integral: the difference D solves L D = D^T (grad h_f - d) with L the Neumann Laplacian,
  one DCT division; across edges without a normal constraint (no usable normal, a cut
  discontinuity, a hole of h_f) the integral takes h_f's own difference, and its free
  constant is set so that D has zero mean.

A band's RMS is sqrt(sum of its squared DCT coefficients / pixels); the bands' squares sum to
the map's mean square.  Positions own a band where ``final - SL`` is small there; normals own
it where ``final - normals`` is.
"""

import math

import numpy as np

__all__ = ["frequency_bands"]


def _band_edges(shape) -> list:
    """Octave wavelength bands in pixels: [1, 4) (down to the shortest wavelength of the grid,
    sqrt(2) px on the diagonal), then [4, 8), [8, 16), ... to beyond the map's diagonal."""
    longest = 2.0 * math.hypot(*shape)
    edges = [1.0, 4.0]
    while edges[-1] < longest:
        edges.append(edges[-1] * 2.0)
    return edges


def _wavelengths(shape) -> np.ndarray:
    """Wavelength (pixels) of each DCT-II coefficient (k, l): 1 / sqrt((k / 2H)^2 + (l / 2W)^2);
    inf for (0, 0)."""
    h, w = shape
    fk = np.arange(h)[:, None] / (2.0 * h)
    fl = np.arange(w)[None, :] / (2.0 * w)
    f = np.sqrt(fk * fk + fl * fl)
    with np.errstate(divide="ignore"):
        return np.where(f > 0, 1.0 / np.maximum(f, 1e-300), np.inf)


def frequency_bands(height, h_sl, normals, pitch_mm, *, use_x=None, use_y=None,
                    valid=None) -> dict:
    """Band table of ``final - SL`` and ``final - normals`` (see the module notes).

    Parameters
    ----------
    height : (H, W) array_like
        Fused height h_f, mm (NaN where unmeasured).
    h_sl : (H, W) array_like
        Structured-light height, mm (NaN in holes).
    normals : (H, W, 3) array_like
        Photometric normals.
    pitch_mm : float
        chi, mm.
    use_x, use_y : (H, W) array_like of bool, optional
        Edges that carry a normal constraint (x edge (r, c)-(r, c+1), y edge (r, c)-(r+1, c)),
        e.g. :attr:`LsqResult.link_x` / ``link_y``.  Default: both normals finite with
        n_z > 0.05 (and ``valid``).
    valid : (H, W) array_like of bool, optional
        Usable normals, for the default edges.

    Returns
    -------
    dict
        ``bands``: one dict per octave, ``wavelength_px`` [lo, hi), ``wavelength_mm``,
        ``final_minus_sl_rms_mm``, ``final_minus_normals_rms_mm``; ``total_rms_mm`` of both
        maps; ``method`` (a sentence).
    """
    from scipy import fft

    h = np.asarray(height, np.float64)
    sl = np.asarray(h_sl, np.float64)
    n = np.asarray(normals, np.float64)
    if h.ndim != 2 or sl.shape != h.shape or n.shape != h.shape + (3,):
        raise ValueError(f"height (H, W), h_sl (H, W) and normals (H, W, 3) must agree, got "
                         f"{h.shape}, {sl.shape}, {n.shape}")
    chi = float(pitch_mm)
    shape = h.shape
    fin = np.isfinite(h)
    hf = np.where(fin, h, 0.0)

    d1 = np.where(fin & np.isfinite(sl), h - sl, 0.0)
    d1 -= d1[fin & np.isfinite(sl)].mean() if (fin & np.isfinite(sl)).any() else 0.0

    # final - normals: L D = D^T e, e = grad h_f - d on the constrained edges
    nz = n[..., 2]
    usable = np.all(np.isfinite(n), axis=-1) & (nz > 0.05)
    if valid is not None:
        usable &= np.asarray(valid, bool)
    nzs = np.where(usable, nz, 1.0)
    sx = np.where(usable, -n[..., 0] / nzs, 0.0)
    sy = np.where(usable, -n[..., 1] / nzs, 0.0)
    ux = usable[:, :-1] & usable[:, 1:] if use_x is None else np.asarray(use_x, bool)[:, :-1]
    uy = usable[:-1, :] & usable[1:, :] if use_y is None else np.asarray(use_y, bool)[:-1, :]
    ux = ux & fin[:, :-1] & fin[:, 1:]
    uy = uy & fin[:-1, :] & fin[1:, :]
    ex = np.where(ux, (hf[:, 1:] - hf[:, :-1]) - 0.5 * chi * (sx[:, :-1] + sx[:, 1:]), 0.0)
    ey = np.where(uy, (hf[:-1, :] - hf[1:, :]) - 0.5 * chi * (sy[:-1, :] + sy[1:, :]), 0.0)
    # D^T e: x edge (p, q = p + col): -e at p, +e at q; y edge (p, q = p + row): +e at p, -e at q
    rhs = np.zeros(shape)
    rhs[:, :-1] -= ex
    rhs[:, 1:] += ex
    rhs[:-1, :] += ey
    rhs[1:, :] -= ey
    # L D = rhs; the DCT-II diagonalizes L with eigenvalues (2 - 2 cos(pi k / H)) + (...)
    # (D is the integral's difference to h_f, with the sign of the normal equations:
    # h_int = h_f - D, so final - normals = D.)
    c = fft.dctn(rhs, type=2, norm="ortho", workers=2)
    lam = (2.0 - 2.0 * np.cos(np.pi * np.arange(shape[0]) / shape[0]))[:, None] + \
          (2.0 - 2.0 * np.cos(np.pi * np.arange(shape[1]) / shape[1]))[None, :]
    lam[0, 0] = 1.0
    c2 = c / lam
    c2[0, 0] = 0.0
    c1 = fft.dctn(d1, type=2, norm="ortho", workers=2)

    wl = _wavelengths(shape)
    edges = _band_edges(shape)
    n_px = float(h.size)
    bands = []
    for lo, hi in zip(edges[:-1], edges[1:]):
        sel = (wl >= lo) & (wl < hi)
        if not sel.any():
            continue
        bands.append({"wavelength_px": [lo, hi], "wavelength_mm": [lo * chi, hi * chi],
                      "final_minus_sl_rms_mm": float(math.sqrt(np.sum(c1[sel] ** 2) / n_px)),
                      "final_minus_normals_rms_mm": float(math.sqrt(np.sum(c2[sel] ** 2) / n_px))})
    return {"bands": bands,
            "total_rms_mm": {"final_minus_sl": float(math.sqrt(np.sum(c1 ** 2) / n_px)),
                             "final_minus_normals": float(math.sqrt(np.sum(c2 ** 2) / n_px))},
            "method": "orthonormal 2-D DCT of final - SL and of final - (least-squares integral "
                      "of the photometric normals, Neumann boundaries), octave bands of "
                      "wavelength; both differences have zero mean"}
