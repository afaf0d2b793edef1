"""Holes of the least-squares fusion: a smooth fill of the structured light (Taichi push-pull)
and the pixels no measurement reaches (scipy, on the hole pixels only)."""

# No ``from __future__ import annotations``: Taichi reads the kernels' annotations as objects.
import numpy as np
import taichi as ti

from kernels import runtime

__all__ = ["push_pull_fill", "push_pull_fill_reference", "unanchored_holes"]

F32 = ti.types.ndarray(dtype=ti.f32, ndim=2)


@ti.kernel
def _pull_kernel(v: F32, w: F32, v2: F32, w2: F32) -> ti.i32:
    """One level up: validity-weighted 2 x 2 means (v2) and min(1, sum of weights) (w2);
    returns the count of coarse pixels with weight < 1."""
    h, ww = v.shape[0], v.shape[1]
    short = 0
    for a, b in v2:
        sv, sw = 0.0, 0.0
        for di, dj in ti.static(ti.ndrange(2, 2)):
            i, j = 2 * a + di, 2 * b + dj
            if i < h and j < ww:
                sv += v[i, j] * w[i, j]
                sw += w[i, j]
        v2[a, b] = ti.select(sw > 0.0, sv / ti.max(sw, 1e-30), 0.0)
        w2[a, b] = ti.min(sw, 1.0)
        if sw < 1.0:
            short += 1
    return short


@ti.kernel
def _push_kernel(v: F32, w: F32, coarse: F32):
    """One level down, in place: v = w v + (1 - w) coarse value of the pixel's block."""
    for i, j in v:
        wv = w[i, j]
        v[i, j] = ti.select(wv >= 1.0, v[i, j], wv * v[i, j] + (1.0 - wv) * coarse[i // 2, j // 2])


def push_pull_fill(values, known) -> np.ndarray:
    """Fill the unknown pixels of a map smoothly from the known ones (Taichi push-pull).

    Parameters
    ----------
    values : (H, W) array_like
        Map; only ``known`` pixels are read.
    known : (H, W) array_like of bool

    Returns
    -------
    (H, W) float32
        ``values`` where known; elsewhere the validity-weighted 2 x 2 means of coarser and
        coarser levels blended back down (Gortler et al. 1996, "The Lumigraph": pull-push),
        so a hole takes a smooth blend of its surroundings.  All zero if nothing is known.
    """
    known = np.asarray(known, bool)
    vals = np.asarray(values, np.float32)
    v = np.where(known, vals, np.float32(0.0)).astype(np.float32)
    if known.all() or not known.any():
        return v
    runtime.ensure_initialized()
    levels = [(v, known.astype(np.float32))]
    while True:
        v0, w0 = levels[-1]
        if min(v0.shape) <= 1:
            break
        shape = ((v0.shape[0] + 1) // 2, (v0.shape[1] + 1) // 2)
        v2, w2 = np.empty(shape, np.float32), np.empty(shape, np.float32)
        short = _pull_kernel(v0, w0, v2, w2)
        levels.append((v2, w2))
        if short == 0:
            break
    for (vf, wf), (vc, _) in zip(reversed(levels[:-1]), reversed(levels[1:])):
        _push_kernel(vf, wf, vc)
    return np.where(known, vals, levels[0][0]).astype(np.float32)


def push_pull_fill_reference(values, known) -> np.ndarray:
    """numpy reference of :func:`push_pull_fill` (same parameters and result)."""
    known = np.asarray(known, bool)
    vals = np.asarray(values, np.float32)
    v = np.where(known, vals, np.float32(0.0)).astype(np.float64)
    if known.all() or not known.any():
        return v.astype(np.float32)
    w = known.astype(np.float64)
    levels = [(v, w)]
    while min(v.shape) > 1:
        h, ww = v.shape
        h2, w2 = (h + 1) // 2, (ww + 1) // 2
        vp, wp = np.zeros((2 * h2, 2 * w2)), np.zeros((2 * h2, 2 * w2))
        vp[:h, :ww] = v * w
        wp[:h, :ww] = w
        vs = vp.reshape(h2, 2, w2, 2).sum(axis=(1, 3))
        ws = wp.reshape(h2, 2, w2, 2).sum(axis=(1, 3))
        v = np.where(ws > 0, vs / np.maximum(ws, 1e-30), 0.0)
        w = np.minimum(ws, 1.0)
        levels.append((v, w))
        if w.min() >= 1.0:
            break
    fill = levels[-1][0]
    for vl, wl in reversed(levels[:-1]):
        h, ww = vl.shape
        up = np.repeat(np.repeat(fill, 2, axis=0), 2, axis=1)[:h, :ww]
        fill = np.where(wl >= 1.0, vl, wl * vl + (1.0 - wl) * up)
    return np.where(known, vals, fill).astype(np.float32)


def unanchored_holes(has_sl: np.ndarray, link_x: np.ndarray, link_y: np.ndarray) -> np.ndarray:
    """Pixels without structured light that no chain of normal links ties to one with it.

    Such a pixel's height is known only up to a constant (an island of normals surrounded by
    discontinuities, or a hole without usable normals): the fusion leaves it unmeasured.

    Parameters
    ----------
    has_sl : (H, W) bool
    link_x, link_y : (H, W) bool
        Normal links of the x edge (r, c)-(r, c+1) and the y edge (r, c)-(r+1, c).

    Returns
    -------
    (H, W) bool
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    has_sl = np.asarray(has_sl, bool)
    hole = ~has_sl
    n_hole = int(np.count_nonzero(hole))
    out = np.zeros(has_sl.shape, bool)
    if n_hole == 0:
        return out
    lx = np.asarray(link_x, bool)[:, :-1]
    ly = np.asarray(link_y, bool)[:-1, :]
    rows, cols = np.nonzero(hole)
    hid = np.full(has_sl.shape, -1, np.int64)
    hid[rows, cols] = np.arange(n_hole)
    # work on the hole pixels only: their links to the right and downward
    H, W = has_sl.shape
    a, b = [], []
    anchored_px = np.zeros(n_hole, bool)
    for dr, dc, links in ((0, 1, lx), (1, 0, ly)):
        ok = (rows + dr < H) & (cols + dc < W)
        r0, c0 = rows[ok], cols[ok]
        lk = links[r0, c0]
        r1, c1 = r0[lk] + dr, c0[lk] + dc
        src = hid[r0[lk], c0[lk]]
        dst = hid[r1, c1]
        both = dst >= 0
        a.append(src[both])
        b.append(dst[both])
        anchored_px[src[~both]] = True  # linked to a pixel with structured light
    # links from a pixel with structured light into a hole (to the right / downward)
    for dr, dc, links in ((0, 1, lx), (1, 0, ly)):
        ok = (rows - dr >= 0) & (cols - dc >= 0)
        r0, c0 = rows[ok] - dr, cols[ok] - dc
        lk = links[r0, c0] & has_sl[r0, c0]
        anchored_px[hid[r0[lk] + dr, c0[lk] + dc]] = True
    a, b = np.concatenate(a), np.concatenate(b)
    graph = coo_matrix((np.ones(a.size, np.int8), (a, b)), shape=(n_hole, n_hole))
    _, label = connected_components(graph, directed=False)
    anchored = np.zeros(label.max() + 1, bool)
    anchored[label[anchored_px]] = True
    out[rows, cols] = ~anchored[label]
    return out
