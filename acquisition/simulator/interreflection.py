"""One bounce of diffuse light between facing surfaces of a height field (a groove's walls).

The first bounce lights a point x with irradiance E1(x); a Lambertian surface then leaves it
with exitance B(y) = ρ(y) E1(y) at every point y, and a point x that faces y receives from it

    E2(x) = Σ_y B(y) · cos θ_x cos θ_y / (π r²) · dA_y,

the differential form factor, with r = |y − x|, θ_x and θ_y the angles between the two normals
and the line joining the points, and dA_y = pitch² / n_z(y) the area of y's pixel on the
surface.  A pair counts when both cosines are positive (each point faces the other) and r is
within ``radius_mm``.  No visibility is tested: between the two walls of a V-groove (and any
concave patch seen from inside) nothing lies between facing points, while a third surface
between them, which this ignores, is rare at the scale of a groove.  Convex and flat surfaces
see nothing of themselves (one cosine is ≤ 0), so they get no second bounce.  The specular
part and further bounces are left out (each further bounce is a further factor ρ F ≲ 0.15 on a
clay groove).

:func:`one_bounce_operator` builds the sparse matrix K (E2 = K B) once per scene;
:func:`add_bounce` applies it to a rendered image.
"""

from __future__ import annotations

import math

import numpy as np


def one_bounce_operator(height: np.ndarray, normals: np.ndarray, pitch_mm: float, radius_mm: float):
    """The sparse (N, N) matrix K of E2 = K B over the pixels of an (H, W) height field
    (N = H·W, row-major), for pairs within ``radius_mm`` that face each other.

    ``normals``: (H, W, 3) unit normals (x right, y up, z toward the camera);
    ``height``: (H, W) mm.  Rows are pixels [row, col] with y = −row · pitch.
    """
    from scipy import sparse

    h = np.asarray(height, np.float64)
    n = np.asarray(normals, np.float64)
    H, W = h.shape
    R = int(math.floor(radius_mm / pitch_mm))
    area = pitch_mm**2 / np.clip(n[..., 2], 0.05, None)  # a pixel's area on the surface
    rows_all, cols_all, vals_all = [], [], []
    idx = np.arange(H * W).reshape(H, W)
    for di in range(-R, R + 1):
        for dj in range(-R, R + 1):
            if (di == 0 and dj == 0) or di * di + dj * dj > R * R:
                continue
            # x = pixel (i, j), y = pixel (i + di, j + dj), both inside the frame
            i0, i1 = max(0, -di), min(H, H - di)
            j0, j1 = max(0, -dj), min(W, W - dj)
            if i0 >= i1 or j0 >= j1:
                continue
            hx = h[i0:i1, j0:j1]
            hy = h[i0 + di : i1 + di, j0 + dj : j1 + dj]
            d = np.stack(np.broadcast_arrays(dj * pitch_mm, -di * pitch_mm, hy - hx), axis=-1)
            r2 = np.sum(d * d, axis=-1)
            nx = n[i0:i1, j0:j1]
            ny = n[i0 + di : i1 + di, j0 + dj : j1 + dj]
            cx = np.sum(nx * d, axis=-1)  # r cos θ_x
            cy = -np.sum(ny * d, axis=-1)  # r cos θ_y
            ok = (cx > 0) & (cy > 0)
            if not ok.any():
                continue
            w = (
                cx[ok]
                * cy[ok]
                / (math.pi * r2[ok] ** 2)
                * area[i0 + di : i1 + di, j0 + dj : j1 + dj][ok]
            )
            rows_all.append(idx[i0:i1, j0:j1][ok])
            cols_all.append(idx[i0 + di : i1 + di, j0 + dj : j1 + dj][ok])
            vals_all.append(w)
    if not rows_all:
        return sparse.csr_matrix((H * W, H * W))
    return sparse.csr_matrix(
        (np.concatenate(vals_all), (np.concatenate(rows_all), np.concatenate(cols_all))),
        shape=(H * W, H * W),
    )


def add_bounce(img: np.ndarray, reflectance: np.ndarray, operator) -> np.ndarray:
    """``img`` (the first bounce's reflected image ρ E1, linear) plus the second bounce
    ρ(x) · (K ρE1)(x)."""
    if operator is None or operator.nnz == 0:
        return img
    img = np.asarray(img, np.float64)
    e2 = (operator @ img.ravel()).reshape(img.shape)
    return img + np.asarray(reflectance, np.float64) * e2
