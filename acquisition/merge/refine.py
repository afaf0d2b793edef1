"""Joint refinement of all faces' poses with projective correspondences (the final stage).

Nearest-neighbour point-to-plane ICP between two sampled surfaces is biased where they
overlap: the overlap of two faces is the rounded band between them, strongly curved and seen
at a steep angle by both, where neighbouring samples lie far apart on the surface.  A face is
a height map, though, so the other face's exact surface is at hand: a point ``x`` of face j
is carried into face i's scan frame, where the surface of i under it is the bilinear
interpolation of i's height map, and the residual is the height difference times i's
``n_z`` (the distance to i's tangent plane there).

All faces move together (face 0 fixed: the gauge): one Gauss-Newton step on the poses of
faces 1..n−1 from every ordered pair's residuals, with small motions ``x → x + ω × x + τ``
in the model frame, Tukey weights (the cut-off follows the residuals' robust spread down to
``floor_mm``), and weights ``n_z² n'_z²`` for the grazing angle in both faces.  Points whose
normals disagree with the target's by more than ``max_normal_deg`` are not correspondences
(the other side of a thin part, an occluded sheet).
"""

from __future__ import annotations

import numpy as np

from .clouds import FaceCloud


def bilinear(grid: np.ndarray, normals: np.ndarray, pitch: float, x: np.ndarray, y: np.ndarray):
    """Height and normal of a scan-frame height map at points (x, y); (z, n, valid)."""
    H, W = grid.shape
    c = x / pitch + W / 2.0 - 0.5
    r = H / 2.0 - 0.5 - y / pitch
    c0 = np.floor(c).astype(np.int64)
    r0 = np.floor(r).astype(np.int64)
    inside = (c0 >= 0) & (c0 < W - 1) & (r0 >= 0) & (r0 < H - 1)
    c0, r0 = np.where(inside, c0, 0), np.where(inside, r0, 0)
    fc, fr = (c - c0)[:, None], (r - r0)[:, None]
    z = (1 - fr[:, 0]) * ((1 - fc[:, 0]) * grid[r0, c0] + fc[:, 0] * grid[r0, c0 + 1]) + fr[
        :, 0
    ] * ((1 - fc[:, 0]) * grid[r0 + 1, c0] + fc[:, 0] * grid[r0 + 1, c0 + 1])
    n = (1 - fr) * ((1 - fc) * normals[r0, c0] + fc * normals[r0, c0 + 1]) + fr * (
        (1 - fc) * normals[r0 + 1, c0] + fc * normals[r0 + 1, c0 + 1]
    )
    valid = inside & np.isfinite(z)
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    return z, n, valid


def _rodrigues(w: np.ndarray) -> np.ndarray:
    a = np.linalg.norm(w)
    if a < 1e-15:
        return np.eye(3)
    k = w / a
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(a) * K + (1 - np.cos(a)) * (K @ K)


def refine(
    clouds: list[FaceCloud],
    transforms: list[np.ndarray],
    *,
    iterations: int = 30,
    max_points: int = 150_000,
    start_mm: float = 0.3,
    floor_mm: float = 0.002,
    max_normal_deg: float = 30.0,
    tol_um: float = 0.05,
    max_step_mm: float = 0.05,
    seed: int = 0,
) -> tuple[list, dict]:
    """Refine scan → model transforms of all faces jointly (module notes).

    Returns (transforms, report: iterations run, final robust residual spread per pair).
    """
    rng = np.random.default_rng(seed)
    n = len(clouds)
    T = [np.array(m, dtype=np.float64) for m in transforms]
    idx = [rng.choice(len(c), size=min(len(c), max_points), replace=False) for c in clouds]
    P = [c.points[k] for c, k in zip(clouds, idx)]
    N = [c.normals[k] for c, k in zip(clouds, idx)]
    cos_max = np.cos(np.radians(max_normal_deg))
    thr = {(i, j): start_mm for i in range(n) for j in range(n) if i != j}
    cand: dict = {}
    pairs_stats: dict = {}
    it = 0
    for it in range(1, iterations + 1):
        A = np.zeros((6 * n, 6 * n))
        b = np.zeros(6 * n)
        refresh = it % 8 == 1  # which points of j may fall on i: all of them now and then
        for j in range(n):
            x_all = P[j] @ T[j][:3, :3].T + T[j][:3, 3]
            nj_all = N[j] @ T[j][:3, :3].T
            for i in range(n):
                if i == j or thr[(i, j)] is None:
                    continue
                Ri, ti = T[i][:3, :3], T[i][:3, 3]
                if refresh:
                    q = (x_all - ti) @ Ri
                    z, _n, ok = bilinear(
                        clouds[i].grid, clouds[i].grid_normals, clouds[i].pitch_mm, q[:, 0], q[:, 1]
                    )
                    cand[(i, j)] = np.nonzero(
                        ok & (np.abs(q[:, 2] - np.where(ok, z, 0.0)) < 4 * thr[(i, j)])
                    )[0]
                x, nj = x_all[cand[(i, j)]], nj_all[cand[(i, j)]]
                q = (x - ti) @ Ri  # model → scan i
                z, ni, ok = bilinear(
                    clouds[i].grid, clouds[i].grid_normals, clouds[i].pitch_mm, q[:, 0], q[:, 1]
                )
                r = (q[:, 2] - np.where(ok, z, 0.0)) * ni[:, 2]
                m = ni @ Ri.T
                ok &= (np.einsum("ij,ij->i", m, nj) > cos_max) & (np.abs(r) < thr[(i, j)])
                if ok.sum() < 30:
                    if it == 1:
                        thr[(i, j)] = None  # these two faces do not overlap
                    continue
                r, m, xo, qo = r[ok], m[ok], x[ok], q[ok]
                s = np.stack([qo[:, 0], qo[:, 1], z[ok]], 1) @ Ri.T + ti
                sigma = 1.4826 * np.median(np.abs(r))
                pairs_stats[(i, j)] = (float(sigma), int(ok.sum()))
                thr[(i, j)] = float(
                    np.clip(4.685 * max(sigma, floor_mm / 4.685), floor_mm, thr[(i, j)])
                )
                w = (1 - (r / thr[(i, j)]) ** 2) ** 2 * ni[ok, 2] ** 2 * nj[ok, 2] ** 2
                Jj = np.concatenate([np.cross(xo, m), m], 1)
                Ji = -np.concatenate([np.cross(s, m), m], 1)
                for a, Ja in ((j, Jj), (i, Ji)):
                    b[6 * a : 6 * a + 6] += Ja.T @ (w * r)
                    for c, Jc in ((j, Jj), (i, Ji)):
                        A[6 * a : 6 * a + 6, 6 * c : 6 * c + 6] += (Ja * w[:, None]).T @ Jc
        free = slice(6, 6 * n)
        Af = A[free, free]
        # Levenberg-Marquardt damping: a face held by few correspondences moves little
        Af = (
            Af
            + 1e-3 * np.diag(np.diag(Af))
            + 1e-9 * np.trace(Af) / Af.shape[0] * np.eye(Af.shape[0])
        )
        try:
            xi = np.linalg.solve(Af, -b[free])
        except np.linalg.LinAlgError:
            break
        step = 0.0
        for k in range(1, n):
            w_, t_ = xi[6 * (k - 1) : 6 * (k - 1) + 3], xi[6 * (k - 1) + 3 : 6 * k]
            ext = np.max(np.linalg.norm(P[k], axis=1)) if len(P[k]) else 0.0
            motion = np.linalg.norm(t_) + np.linalg.norm(w_) * ext
            if motion > max_step_mm:  # a step past the correspondences' reach is not trusted
                w_, t_ = w_ * max_step_mm / motion, t_ * max_step_mm / motion
            d = np.eye(4)
            d[:3, :3] = _rodrigues(w_)
            d[:3, 3] = t_
            T[k] = d @ T[k]
            step = max(step, 1e3 * (np.linalg.norm(t_) + np.linalg.norm(w_) * ext))
        if step < tol_um:
            break
    report = {
        "iterations": it,
        "pairs": [
            {"target": i, "source": j, "robust_sigma_um": 1e3 * s, "points": c}
            for (i, j), (s, c) in sorted(pairs_stats.items())
        ],
    }
    return T, report
