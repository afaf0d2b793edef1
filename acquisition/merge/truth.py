"""A merged model against the truth of a simulated solid: surface distances, wedge depths.

Distances are unsigned point-to-mesh distances (Open3D's raycasting scene) between
area-uniform samples of one mesh and the other mesh, both ways: RMS and 99th percentile of
model → truth ("over the surface"), the Hausdorff distance (the larger of the two maxima)
and the chamfer distance (the mean of the two means).  The model is put on the truth by the
gauge of face 0 (:func:`.poses.pose_errors`), never by fitting it to the truth.

Wedge depth on a face: cast rays along −e_f onto the mesh on a ring just outside the
wedge's footprint (a plane fitted to it, evaluated at the head, is the uncut surface) and on
the inner part of its two side walls (a plane fitted to each, evaluated at the head on the
axis, is the crease's bottom): the depth is their difference.  The *apex* depth casts one ray
at the head instead, and so includes the rounding of the sharp crease by any sampled surface
(about the walls' slope times half a pixel).  The same measurements on the truth mesh are
the reference, so that the ring's curvature is no error.
"""

from __future__ import annotations

import numpy as np

from ..simulator.solid import FACES, TabletSolid, face_axes
from .o3d import open3d

EDGE_FACES = ("right-edge", "left-edge", "top-edge", "bottom-edge")


def _scene(vertices, faces):
    o3d = open3d()
    s = o3d.t.geometry.RaycastingScene()
    s.add_triangles(
        o3d.core.Tensor(np.asarray(vertices, np.float32)),
        o3d.core.Tensor(np.asarray(faces, np.uint32)),
    )
    return s


def sample_surface(vertices, faces, n: int, seed: int = 0) -> np.ndarray:
    """``n`` points uniformly over the area of a triangle mesh."""
    rng = np.random.default_rng(seed)
    v, f = np.asarray(vertices, np.float64), np.asarray(faces, np.int64)
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    tri = rng.choice(len(f), size=n, p=area / area.sum())
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)
    return a[tri] * (1 - s)[:, None] + b[tri] * (s * (1 - r2))[:, None] + c[tri] * (s * r2)[:, None]


def distances(model_v, model_f, truth_v, truth_f, n: int = 400_000) -> dict:
    """Model ↔ truth surface distance figures in µm (module notes)."""
    o3d = open3d()
    st, sm = _scene(truth_v, truth_f), _scene(model_v, model_f)
    pm = sample_surface(model_v, model_f, n, 1)
    pt = sample_surface(truth_v, truth_f, n, 2)
    d_mt = (
        st.compute_distance(o3d.core.Tensor(pm.astype(np.float32))).numpy().astype(np.float64) * 1e3
    )
    d_tm = (
        sm.compute_distance(o3d.core.Tensor(pt.astype(np.float32))).numpy().astype(np.float64) * 1e3
    )
    return {
        "samples": n,
        "model_to_truth_rms_um": float(np.sqrt(np.mean(d_mt**2))),
        "model_to_truth_p99_um": float(np.percentile(d_mt, 99)),
        "model_to_truth_median_um": float(np.median(d_mt)),
        "truth_to_model_rms_um": float(np.sqrt(np.mean(d_tm**2))),
        "truth_to_model_p99_um": float(np.percentile(d_tm, 99)),
        "hausdorff_um": float(max(d_mt.max(), d_tm.max())),
        "chamfer_um": float(0.5 * (d_mt.mean() + d_tm.mean())),
    }


def _cast(scene, origins: np.ndarray, direction: np.ndarray) -> np.ndarray:
    o3d = open3d()
    rays = np.concatenate([origins, np.broadcast_to(direction, origins.shape)], 1)
    t = scene.cast_rays(o3d.core.Tensor(rays.astype(np.float32)))["t_hit"].numpy()
    return np.where(np.isfinite(t), t, np.nan)


def wedge_depths(solid: TabletSolid, vertices, faces, names=EDGE_FACES) -> list[dict]:
    """Measured depth (mm) of every wedge of faces ``names`` on a mesh (object frame)."""
    scene = _scene(vertices, faces)
    out = []
    far = float(np.max(solid.size_mm)) + 5.0
    for name in names:
        ef, eu, ev = face_axes(name)
        for k, w in enumerate(solid.wedges.get(name, ())):
            ring_r = 0.5 * w.length + 0.5 * w.width + 0.3
            ang = np.linspace(0, 2 * np.pi, 48, endpoint=False)
            cu = w.x + 0.5 * w.length * np.cos(w.angle)
            cv = w.y + 0.5 * w.length * np.sin(w.angle)
            uv = np.concatenate(
                [[[w.x, w.y]], np.stack([cu + ring_r * np.cos(ang), cv + ring_r * np.sin(ang)], 1)]
            )
            # stay where the surface is seen along e_f (inside the face's outline)
            origins = uv[:, :1] * eu + uv[:, 1:] * ev + far * ef
            t = _cast(scene, origins, -ef)
            s = far - t  # surface coordinate along e_f
            ring = np.isfinite(s[1:])
            if not np.isfinite(s[0]) or ring.sum() < 12:
                out.append({"face": name, "wedge": k, "depth_mm": None})
                continue
            A = np.concatenate([uv[1:], np.ones((len(uv) - 1, 1))], 1)
            for _ in range(3):  # drop ring points that fall into a neighbouring wedge
                coef, *_ = np.linalg.lstsq(A[ring], s[1:][ring], rcond=None)
                ring &= np.nan_to_num(s[1:] - A @ coef, nan=-1.0) > -0.01
                if ring.sum() < 12:
                    break
            ref = coef[0] * w.x + coef[1] * w.y + coef[2]
            out.append(
                {
                    "face": name,
                    "wedge": k,
                    "depth_mm": float(ref - s[0]),
                    "walls_depth_mm": _walls_bottom(scene, w, eu, ev, ef, far, ref),
                    "nominal_depth_mm": w.depth,
                }
            )
    return out


def _walls_bottom(scene, w, eu, ev, ef, far, ref) -> float | None:
    """Depth at the head from planes fitted to the wedge's two side walls (their inner part,
    away from the crease and the rims): the crease's depth without the rounding that any
    sampled surface gives a sharp crease."""
    u, f = np.meshgrid(np.linspace(0.15, 0.75, 13) * w.length, np.linspace(0.25, 0.75, 7))
    u, f = u.ravel(), f.ravel()
    half = 0.5 * w.width * (1 - u / w.length)
    c, sn = np.cos(w.angle), np.sin(w.angle)
    bottoms = []
    for side in (1.0, -1.0):
        t = side * f * half
        U, V = w.x + u * c - t * sn, w.y + u * sn + t * c
        hit = far - _cast(scene, U[:, None] * eu + V[:, None] * ev + far * ef, -ef)
        ok = np.isfinite(hit)
        if ok.sum() < 20:
            return None
        A = np.stack([u, t, np.ones_like(u)], 1)[ok]
        coef, *_ = np.linalg.lstsq(A, hit[ok], rcond=None)
        bottoms.append(coef[2])
    return float(ref - np.mean(bottoms))


def wedge_depth_errors(
    solid: TabletSolid, model_v, model_f, truth_v, truth_f, names=EDGE_FACES
) -> dict:
    """Model − truth wedge depths (µm) on faces ``names``."""
    m = wedge_depths(solid, model_v, model_f, names)
    t = wedge_depths(solid, truth_v, truth_f, names)
    out = {"faces": list(names), "wedges": len(t)}
    for key, label in (("walls_depth_mm", ""), ("depth_mm", "apex_")):
        err = [
            1e3 * (a[key] - b[key])
            for a, b in zip(m, t)
            if a.get(key) is not None and b.get(key) is not None
        ]
        e = np.abs(np.asarray(err)) if err else np.zeros(0)
        out.update(
            {
                f"{label}measured": len(err),
                f"{label}max_abs_error_um": float(e.max()) if err else None,
                f"{label}rms_error_um": float(np.sqrt(np.mean(e**2))) if err else None,
                f"{label}mean_error_um": float(np.mean(err)) if err else None,
            }
        )
    return out


__all__ = ["distances", "wedge_depths", "wedge_depth_errors", "sample_surface", "FACES"]
