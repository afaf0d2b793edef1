"""Orthographic z-buffer of a triangle mesh on a pixel grid (pure numpy).

The camera looks straight down the −z axis; pixel centres are those of
:func:`acquisition.simulator.targets.pixel_grid` (x = +column, y = −row, the optical axis
at the image centre, mm).  For every pixel the nearest triangle to the camera (the largest
z) wins.  Used by the simulated solid (the visible surface of a posed object is a height
field) and by the six-direction render of a merged model.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Raster:
    """What the camera sees of a mesh: per pixel the height and the triangle hit."""

    z: np.ndarray
    """(H, W) float64 height of the visible surface, NaN where no triangle covers the pixel."""
    face: np.ndarray
    """(H, W) int64 index of the visible triangle, −1 where none."""
    bary: np.ndarray
    """(H, W, 3) float64 barycentric coordinates of the pixel centre in that triangle."""


def _chunks(n: int, size: int):
    for s in range(0, n, size):
        yield s, min(n, s + size)


def rasterize(
    vertices: np.ndarray,
    faces: np.ndarray,
    shape: tuple[int, int],
    pitch_mm: float,
    chunk: int = 400_000,
) -> Raster:
    """Z-buffer ``faces`` of ``vertices`` (mm, already in the camera frame) on a grid.

    Parameters
    ----------
    vertices : (N, 3) array
        Vertex positions in mm (x, y on the image plane, z toward the camera).
    faces : (F, 3) int array
        Triangles (any winding).
    shape : (H, W)
        Image rows and columns.
    pitch_mm : float
        Pixel pitch in mm.
    chunk : int
        Triangles per vectorised batch (memory bound).

    Returns
    -------
    Raster
    """
    H, W = (int(v) for v in shape)
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    # continuous pixel coordinates: column c at x = (c + 0.5 - W/2) pitch, row r at y = (H/2 - r - 0.5) pitch
    col = v[:, 0] / pitch_mm + W / 2.0 - 0.5
    row = H / 2.0 - 0.5 - v[:, 1] / pitch_mm
    zbuf = np.full(H * W, -np.inf)
    best = np.full(H * W, -1, dtype=np.int64)
    hits_all = []
    for s, e in _chunks(len(f), chunk):
        tri = f[s:e]
        c = col[tri]  # (n, 3)
        r = row[tri]
        c0 = np.clip(np.ceil(c.min(1)), 0, W).astype(np.int64)
        c1 = np.clip(np.floor(c.max(1)), -1, W - 1).astype(np.int64)
        r0 = np.clip(np.ceil(r.min(1)), 0, H).astype(np.int64)
        r1 = np.clip(np.floor(r.max(1)), -1, H - 1).astype(np.int64)
        nc = np.maximum(c1 - c0 + 1, 0)
        nr = np.maximum(r1 - r0 + 1, 0)
        count = nc * nr
        keep = count > 0
        if not keep.any():
            continue
        idx = np.nonzero(keep)[0]
        cnt = count[idx]
        tid = np.repeat(idx, cnt)
        start = np.cumsum(cnt) - cnt
        k = np.arange(cnt.sum()) - np.repeat(start, cnt)
        ncr = np.repeat(nc[idx], cnt)
        pc = np.repeat(c0[idx], cnt) + k % ncr
        pr = np.repeat(r0[idx], cnt) + k // ncr
        # barycentrics of the pixel centre (pc, pr) in the triangle's (c, r) corners
        ca, cb, cc = c[tid, 0], c[tid, 1], c[tid, 2]
        ra, rb, rc = r[tid, 0], r[tid, 1], r[tid, 2]
        det = (cb - ca) * (rc - ra) - (cc - ca) * (rb - ra)
        ok = np.abs(det) > 1e-14
        with np.errstate(divide="ignore", invalid="ignore"):
            l1 = ((pc - ca) * (rc - ra) - (cc - ca) * (pr - ra)) / det
            l2 = ((cb - ca) * (pr - ra) - (pc - ca) * (rb - ra)) / det
            l0 = 1.0 - l1 - l2
        eps = -1e-9
        inside = ok & (l0 >= eps) & (l1 >= eps) & (l2 >= eps)
        tid, pc, pr = tid[inside], pc[inside], pr[inside]
        l0, l1, l2 = l0[inside], l1[inside], l2[inside]
        gtri = tri[tid]
        z = l0 * v[gtri[:, 0], 2] + l1 * v[gtri[:, 1], 2] + l2 * v[gtri[:, 2], 2]
        pix = pr * W + pc
        np.maximum.at(zbuf, pix, z)
        hits_all.append((pix, z, tid + s, l0, l1, l2))
    bary = np.zeros((H * W, 3))
    for pix, z, tid, l0, l1, l2 in hits_all:
        win = z >= zbuf[pix]
        best[pix[win]] = tid[win]
        bary[pix[win]] = np.stack([l0[win], l1[win], l2[win]], axis=-1)
    zimg = np.where(best >= 0, zbuf, np.nan).reshape(H, W)
    return Raster(zimg, best.reshape(H, W), bary.reshape(H, W, 3))


def face_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(F, 3) unit normals of triangles (right-hand rule on the vertex order)."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    return n / np.maximum(norm, 1e-300)
