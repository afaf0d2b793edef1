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

# No ``from __future__ import annotations``: Taichi reads the kernels' annotations as objects.
import math

import numpy as np
import taichi as ti

from kernels import runtime

from ._common import _is_finite

__all__ = ["frequency_bands"]

F32 = ti.types.ndarray(dtype=ti.f32, ndim=2)
U8 = ti.types.ndarray(dtype=ti.u8, ndim=2)


@ti.func
def _slope(n: ti.template(), valid: ti.template(), r, c):
    nx, ny, nz = n[r, c, 0], n[r, c, 1], n[r, c, 2]
    ok = (valid[r, c] != 0) & _is_finite(nx) & _is_finite(ny) & _is_finite(nz) & (nz > 0.05)
    inv = 1.0 / ti.select(ok, nz, 1.0)
    return ok, ti.select(ok, -nx * inv, 0.0), ti.select(ok, -ny * inv, 0.0)


@ti.kernel
def _inputs_kernel(
    h: F32,
    sl: F32,
    n: ti.types.ndarray(dtype=ti.f32, ndim=3),
    valid: U8,
    use_x: U8,
    use_y: U8,
    given: ti.i32,
    chi: ti.f32,
    d1: F32,
    rhs: F32,
):
    """d1 = h - sl (0 where either is missing) and rhs = D^T e with e = grad h - d on the
    constrained edges (x edge (p, q = p + col): -e at p, +e at q; y edge (p, q = p + row):
    +e at p, -e at q), gathered per pixel from its four edges."""
    height, width = h.shape[0], h.shape[1]
    for r, c in h:
        z, s = h[r, c], sl[r, c]
        d1[r, c] = ti.select(_is_finite(z) & _is_finite(s), z - s, 0.0)
        acc = 0.0
        ok, sx, sy = _slope(n, valid, r, c)
        for k in ti.static(range(4)):
            # k: 0 right, 1 left, 2 down, 3 up; the edge's own pixel (a) and its far end (b)
            ra, ca, rb, cb = r, c, r, c + 1
            if ti.static(k == 1):
                ra, ca, rb, cb = r, c - 1, r, c
            elif ti.static(k == 2):
                ra, ca, rb, cb = r, c, r + 1, c
            elif ti.static(k == 3):
                ra, ca, rb, cb = r - 1, c, r, c
            inside = (ra >= 0) & (ca >= 0) & (rb < height) & (cb < width)
            ra2, ca2 = ti.max(ra, 0), ti.max(ca, 0)
            rb2, cb2 = ti.min(rb, height - 1), ti.min(cb, width - 1)
            oka, sxa, sya = _slope(n, valid, ra2, ca2)
            okb, sxb, syb = _slope(n, valid, rb2, cb2)
            za, zb = h[ra2, ca2], h[rb2, cb2]
            use = inside & _is_finite(za) & _is_finite(zb)
            e = 0.0
            if ti.static(k < 2):
                use &= ti.select(given != 0, use_x[ra2, ca2] != 0, oka & okb)
                e = (zb - za) - 0.5 * chi * (sxa + sxb)
            else:
                use &= ti.select(given != 0, use_y[ra2, ca2] != 0, oka & okb)
                e = (za - zb) - 0.5 * chi * (sya + syb)
            e = ti.select(use, e, 0.0)
            if ti.static(k == 0):
                acc -= e
            elif ti.static(k == 1):
                acc += e
            elif ti.static(k == 2):
                acc += e
            else:
                acc -= e
        rhs[r, c] = acc


def _band_edges(shape) -> list:
    """Octave wavelength bands in pixels: [1, 4) (down to the shortest wavelength of the grid,
    sqrt(2) px on the diagonal), then [4, 8), [8, 16), ... to beyond the map's diagonal."""
    longest = 2.0 * math.hypot(*shape)
    edges = [1.0, 4.0]
    while edges[-1] < longest:
        edges.append(edges[-1] * 2.0)
    return edges


def frequency_bands(height, h_sl, normals, pitch_mm, *, use_x=None, use_y=None, valid=None) -> dict:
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

    h = np.ascontiguousarray(height, np.float32)
    sl = np.ascontiguousarray(h_sl, np.float32)
    n = np.ascontiguousarray(normals, np.float32)
    if h.ndim != 2 or sl.shape != h.shape or n.shape != h.shape + (3,):
        raise ValueError(
            f"height (H, W), h_sl (H, W) and normals (H, W, 3) must agree, got "
            f"{h.shape}, {sl.shape}, {n.shape}"
        )
    chi = float(pitch_mm)
    shape = h.shape
    runtime.ensure_initialized()
    v = (
        np.ones(shape, np.uint8)
        if valid is None
        else np.ascontiguousarray(valid, bool).view(np.uint8)
    )
    given = use_x is not None and use_y is not None
    ux = np.ascontiguousarray(use_x, bool).view(np.uint8) if given else v
    uy = np.ascontiguousarray(use_y, bool).view(np.uint8) if given else v
    d1 = np.empty(shape, np.float32)
    rhs = np.empty(shape, np.float32)
    _inputs_kernel(h, sl, n, v, ux, uy, 1 if given else 0, chi, d1, rhs)
    # L D = rhs; the DCT-II diagonalizes L with eigenvalues (2 - 2 cos(pi k / H)) + (...)
    # (h_int = h_f - D, so final - normals = D.)
    c2 = fft.dctn(rhs, type=2, norm="ortho", workers=2, overwrite_x=True)
    lam_r = (2.0 - 2.0 * np.cos(np.pi * np.arange(shape[0]) / shape[0])).astype(np.float32)
    lam_c = (2.0 - 2.0 * np.cos(np.pi * np.arange(shape[1]) / shape[1])).astype(np.float32)
    lam = lam_r[:, None] + lam_c[None, :]
    lam[0, 0] = 1.0
    c2 /= lam
    c2[0, 0] = 0.0
    del lam
    c1 = fft.dctn(d1, type=2, norm="ortho", workers=2, overwrite_x=True)

    # band of each coefficient: wavelength 1 / sqrt((k / 2H)^2 + (l / 2W)^2) pixels
    edges = _band_edges(shape)
    fk2 = (np.arange(shape[0], dtype=np.float32) / (2.0 * shape[0])) ** 2
    fl2 = (np.arange(shape[1], dtype=np.float32) / (2.0 * shape[1])) ** 2
    f2 = fk2[:, None] + fl2[None, :]
    # wavelength >= e  <=>  f2 <= 1 / e^2; band index = number of edges the wavelength passes
    bounds = np.array([1.0 / (e * e) for e in edges], np.float32)[::-1]  # ascending
    idx = len(edges) - np.searchsorted(bounds, f2.ravel(), side="left")  # 0: below edges[0]
    idx[0] = len(edges)  # (0, 0): infinite
    n_px = float(h.size)
    e1 = np.bincount(idx, weights=(c1.ravel().astype(np.float64) ** 2), minlength=len(edges) + 1)
    e2 = np.bincount(idx, weights=(c2.ravel().astype(np.float64) ** 2), minlength=len(edges) + 1)
    counts = np.bincount(idx, minlength=len(edges) + 1)
    bands = []
    for k, (lo, hi) in enumerate(zip(edges[:-1], edges[1:])):
        if counts[k + 1] == 0:
            continue
        bands.append(
            {
                "wavelength_px": [lo, hi],
                "wavelength_mm": [lo * chi, hi * chi],
                "final_minus_sl_rms_mm": float(math.sqrt(e1[k + 1] / n_px)),
                "final_minus_normals_rms_mm": float(math.sqrt(e2[k + 1] / n_px)),
            }
        )
    c1sq = float(np.sum(e1[: len(edges)]))  # the mean (DC) excluded
    c2sq = float(np.sum(e2[: len(edges)]))
    return {
        "bands": bands,
        "total_rms_mm": {
            "final_minus_sl": float(math.sqrt(c1sq / n_px)),
            "final_minus_normals": float(math.sqrt(c2sq / n_px)),
        },
        "method": "orthonormal 2-D DCT of final - SL and of final - (least-squares integral "
        "of the photometric normals, Neumann boundaries), octave bands of "
        "wavelength; the means (DC) are left out",
    }
