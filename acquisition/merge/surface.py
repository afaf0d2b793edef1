"""One surface from registered faces: confidence selection, screened Poisson, trimming.

*Selection*: the model is cut into cubes of ``cell_px`` pixels; in each cube every face's
mean confidence (:mod:`.clouds`) is compared and only the faces within ``keep_ratio`` of the
best one keep their points there, so that every region is made from its sharpest, most
frontal views and a grazing view of the same region does not blur it.

*Surface*: Open3D's screened Poisson reconstruction (Kazhdan & Hoppe 2013) of the selected
oriented points, with their colours; the octree depth gives cells of about one pixel.
Poisson closes the surface everywhere; vertices farther than ``trim_px`` pixels from every
selected point (regions no scan saw) are removed with their triangles, so the model is
watertight exactly when every region was seen.

*Sharpening* (:func:`project_to_faces`): Poisson's implicit function is smooth on the scale of
its octree cells and rounds a wedge of a few pixels' width (at 0.1 mm, 8 pixels across a
0.8 mm wedge: up to 56 µm off in its walls while the points there are right to 2 µm), so
every vertex is then moved onto the exact surface of the faces that see it best: carried into
face i's scan frame, the face's surface under it is the bilinear interpolation of i's height
map, with i's confidence there, ``(n · view_i)² / (σ_i² + σ_0²)`` with ``n`` the model's
normal smoothed over ``region_mm`` (:func:`smooth_normals`: the orientation of the region, so
that a steep view of one wedge wall does not count as frontal); the new vertex is the
confidence-weighted mean of those surface points over the faces within ``keep_ratio`` of the
best one at that vertex (the selection's rule, per vertex and from each face's own map).  A
face counts only where it sees the region (within ``max_view_deg``) and its surface is within
``max_move_mm`` (not the other side of the object).  Poisson keeps the
topology (closed, watertight); the faces give the shape.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from ..errors import ReliefscanError
from .o3d import open3d


@dataclass
class Model:
    """A merged surface (model frame, mm) and how it was made."""

    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray
    colors: np.ndarray
    """(N, 3) float64 linear RGB in [0, 1]."""
    report: dict


def select(
    points: list[np.ndarray], weights: list[np.ndarray], cell_mm: float, keep_ratio: float = 0.5
) -> list[np.ndarray]:
    """Per face, the boolean mask of its points that survive the confidence selection."""
    allp = np.concatenate(points)
    face = np.concatenate([np.full(len(p), k) for k, p in enumerate(points)])
    w = np.concatenate(weights)
    key = np.floor((allp - allp.min(0)) / cell_mm).astype(np.int64)
    dims = key.max(0) + 1
    cell = (key[:, 0] * dims[1] + key[:, 1]) * dims[2] + key[:, 2]
    n_faces = len(points)
    uc, inv = np.unique(cell, return_inverse=True)
    slot = inv * n_faces + face
    sums = np.bincount(slot, weights=w, minlength=len(uc) * n_faces).reshape(-1, n_faces)
    cnt = np.bincount(slot, minlength=len(uc) * n_faces).reshape(-1, n_faces)
    mean = np.where(cnt > 0, sums / np.maximum(cnt, 1), 0.0)
    best = mean.max(1)
    keep = mean[inv, face] >= keep_ratio * best[inv]
    out, s = [], 0
    for p in points:
        out.append(keep[s : s + len(p)])
        s += len(p)
    return out


def poisson_depth(
    extent_mm: float, pitch_mm: float, scale: float = 1.1, *, at_most_one_pixel: bool = True
) -> int:
    """Octree depth whose cells are at most one pixel over the padded extent, or (with
    ``at_most_one_pixel`` off: a model :func:`sharpen` will shape) the nearest to one pixel,
    which is up to 2³ times fewer cells: at 0.05 and 0.1 mm, depth 9 and 8 gave the same
    distances and wedge depths as 10 and 9 once sharpened (README)."""
    d = np.log2(extent_mm * scale / pitch_mm)
    return int(np.clip(np.ceil(d) if at_most_one_pixel else np.round(d), 5, 12))


def voxel_downsample(
    points: np.ndarray,
    normals: np.ndarray,
    colors: np.ndarray,
    weights: np.ndarray,
    voxel_mm: float,
):
    """One point per occupied cube of ``voxel_mm``: the confidence-weighted mean position,
    normal (renormalised) and colour of the points in it; (points, normals, colors)."""
    key = np.floor((points - points.min(0)) / voxel_mm).astype(np.int64)
    dims = key.max(0) + 1
    cell = (key[:, 0] * dims[1] + key[:, 1]) * dims[2] + key[:, 2]
    _, inv = np.unique(cell, return_inverse=True)
    inv = inv.ravel()
    w = np.asarray(weights, np.float64)
    tot = np.bincount(inv, weights=w)

    def mean(a):
        return (
            np.stack([np.bincount(inv, weights=w * a[:, k]) for k in range(a.shape[1])], 1)
            / tot[:, None]
        )

    n = mean(normals)
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    return mean(points), n, mean(colors)


def poisson(
    points: np.ndarray,
    normals: np.ndarray,
    colors: np.ndarray,
    pitch_mm: float,
    *,
    depth: int | None = None,
    trim_px: float = 4.0,
    threads: int = -1,
    samples_per_node: float = 1.5,
    coarse: bool = False,
) -> Model:
    """Screened Poisson surface of oriented, coloured points, trimmed where unseen.

    ``depth`` None: from the pitch (:func:`poisson_depth`; ``coarse``: cells of about one
    pixel rather than at most one)."""
    o3d = open3d()
    if len(points) < 100:
        raise ReliefscanError(f"merge: only {len(points)} points to mesh")
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    pc.normals = o3d.utility.Vector3dVector(normals)
    pc.colors = o3d.utility.Vector3dVector(np.clip(colors, 0, 1))
    extent = float(np.max(points.max(0) - points.min(0)))
    depth = depth or poisson_depth(extent, pitch_mm, at_most_one_pixel=not coarse)
    mesh, _density = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(
        pc,
        depth=depth,
        scale=1.1,
        linear_fit=False,
        n_threads=threads,
        samples_per_node=samples_per_node,
    )
    v = np.asarray(mesh.vertices)
    f = np.asarray(mesh.triangles)
    c = np.asarray(mesh.vertex_colors) if mesh.has_vertex_colors() else np.full_like(v, 0.5)
    d, _ = cKDTree(points).query(v, distance_upper_bound=trim_px * pitch_mm)
    seen = np.isfinite(d)
    trimmed = int((~seen).sum())
    if trimmed:
        keep_f = seen[f].all(1)
        f = f[keep_f]
        used = np.zeros(len(v), bool)
        used[f.ravel()] = True
        remap = np.cumsum(used) - 1
        v, c, f = v[used], c[used], remap[f]
    m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(v), o3d.utility.Vector3iVector(f))
    m.compute_vertex_normals()
    report = {
        "poisson_depth": depth,
        "poisson_cell_mm": extent * 1.1 / 2**depth,
        "vertices": len(v),
        "triangles": len(f),
        "trimmed_vertices": trimmed,
        **watertightness(v, f),
    }
    return Model(v, f, np.asarray(m.vertex_normals), c, report)


def watertightness(vertices: np.ndarray, faces: np.ndarray) -> dict:
    """Edge-manifold and watertight checks: every edge in exactly two triangles, in
    opposite directions; the Euler characteristic and the enclosed volume."""
    f = np.asarray(faces, dtype=np.int64)
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    key = np.minimum(e[:, 0], e[:, 1]) * (len(vertices) + 1) + np.maximum(e[:, 0], e[:, 1])
    _, counts = np.unique(key, return_counts=True)
    directed = e[:, 0] * (len(vertices) + 1) + e[:, 1]
    oriented = len(np.unique(directed)) == len(directed)
    boundary = int((counts == 1).sum())
    nonmanifold = int((counts > 2).sum())
    v = np.asarray(vertices, dtype=np.float64)
    vol = float(np.einsum("ij,ij->i", v[f[:, 0]], np.cross(v[f[:, 1]], v[f[:, 2]])).sum() / 6.0)
    return {
        "watertight": bool(boundary == 0 and nonmanifold == 0 and oriented),
        "boundary_edges": boundary,
        "nonmanifold_edges": nonmanifold,
        "consistently_oriented": bool(oriented),
        "euler_characteristic": int(len(vertices) - len(counts) + len(f)),
        "volume_mm3": vol,
    }


def _sample(stack: np.ndarray, pitch: float, x: np.ndarray, y: np.ndarray):
    """Bilinear samples of an (H, W, C) scan-frame map at points (x, y): (values (N, C),
    inside the grid with all four neighbours finite)."""
    H, W = stack.shape[:2]
    c = x / pitch + W / 2.0 - 0.5
    r = H / 2.0 - 0.5 - y / pitch
    c0, r0 = np.floor(c).astype(np.int64), np.floor(r).astype(np.int64)
    inside = (c0 >= 0) & (c0 < W - 1) & (r0 >= 0) & (r0 < H - 1)
    c0, r0 = np.where(inside, c0, 0), np.where(inside, r0, 0)
    fc, fr = (c - c0)[:, None], (r - r0)[:, None]
    v = (1 - fr) * ((1 - fc) * stack[r0, c0] + fc * stack[r0, c0 + 1]) + fr * (
        (1 - fc) * stack[r0 + 1, c0] + fc * stack[r0 + 1, c0 + 1]
    )
    return v, inside & np.isfinite(v).all(1)


def smooth_normals(vertices: np.ndarray, faces: np.ndarray, radius_mm: float) -> np.ndarray:
    """Vertex normals of a mesh averaged over about ``radius_mm``: the orientation of a
    region, not of each wedge wall in it.  The area-weighted normals are summed in cubes of
    ``radius_mm / 2``, box-filtered over 3 x 3 x 3 cubes and interpolated trilinearly at the
    vertices (from the cube centres)."""
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])  # 2 x area x normal
    n = np.zeros_like(v)
    for k in range(3):
        np.add.at(n, f[:, k], fn)
    cell = radius_mm / 2.0
    lo = v.min(0) - 2 * cell
    ijk = np.floor((v - lo) / cell).astype(np.int64)
    dims = ijk.max(0) + 3

    def key(i):
        return (i[:, 0] * dims[1] + i[:, 1]) * dims[2] + i[:, 2]

    cells, inv = np.unique(key(ijk), return_inverse=True)
    sums = np.zeros((len(cells), 3))
    np.add.at(sums, inv.ravel(), n)
    c_ijk = np.stack(np.unravel_index(cells, tuple(dims)), 1)

    def lookup(keys):
        pos = np.clip(np.searchsorted(cells, keys), 0, len(cells) - 1)
        return pos, cells[pos] == keys

    box = np.zeros_like(sums)
    for off in np.stack(np.meshgrid(*[(-1, 0, 1)] * 3, indexing="ij"), -1).reshape(-1, 3):
        pos, ok = lookup(key(c_ijk + off))
        box[ok] += sums[pos[ok]]
    t = (v - lo) / cell - 0.5  # in units of cells, from the first cube's centre
    base = np.floor(t).astype(np.int64)
    fr = t - base
    out = np.zeros_like(v)
    for corner in np.stack(np.meshgrid(*[(0, 1)] * 3, indexing="ij"), -1).reshape(-1, 3):
        pos, ok = lookup(key(base + corner))
        w = np.prod(np.where(corner, fr, 1 - fr), axis=1)
        out[ok] += w[ok, None] * box[pos[ok]]
    return out / np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-300)


def project_to_faces(
    vertices: np.ndarray,
    normals: np.ndarray,
    clouds,
    transforms,
    *,
    keep_ratio: float = 0.5,
    max_move_mm: float = 0.3,
    max_view_deg: float = 75.0,
) -> tuple[np.ndarray, dict]:
    """Vertices (model frame) moved onto the faces' own surfaces (module notes).

    ``normals``: the region's orientation at each vertex (:func:`smooth_normals`): face k's
    confidence there is ``(n · view_k)² / (σ_k² + σ_0²)``.  ``clouds``: the faces
    (:class:`.clouds.FaceCloud` with their grids, scan frames); ``transforms``: their scan →
    model 4 x 4.  Returns (new vertices, report: vertices moved, the RMS and largest move in
    µm, how many vertices each face shaped).
    """
    v = np.asarray(vertices, np.float64)
    nrm = np.asarray(normals, np.float64)
    n_faces = len(clouds)
    wts = np.zeros((n_faces, len(v)), np.float32)
    found = []
    cos_view = np.cos(np.radians(max_view_deg))
    for k, (c, m) in enumerate(zip(clouds, transforms)):
        found.append(None)
        if c.grid is None or c.grid_inv_var is None:
            continue
        R, t = m[:3, :3], m[:3, 3]
        nz = (nrm @ R)[:, 2]
        idx = np.nonzero(nz > cos_view)[0]
        q = (v[idx] - t) @ R  # model → scan k
        stack = np.concatenate([c.grid[..., None], c.grid_inv_var[..., None]], -1)
        val, ok = _sample(stack, c.pitch_mm, q[:, 0], q[:, 1])
        ok &= (np.abs(val[:, 0] - q[:, 2]) < max_move_mm) & (val[:, 1] > 0)
        idx, q, val = idx[ok], q[ok], val[ok]
        wts[k, idx] = nz[idx] ** 2 * val[:, 1]
        found[k] = (idx, np.stack([q[:, 0], q[:, 1], val[:, 0]], 1) @ R.T + t)
    best = wts.max(0)
    wts[wts < keep_ratio * best[None]] = 0.0
    total = wts.sum(0, dtype=np.float64)
    acc = np.zeros_like(v)
    for k, fk in enumerate(found):
        if fk is not None:
            acc[fk[0]] += wts[k, fk[0], None] * fk[1]
    moved = total > 0
    new = v.copy()
    new[moved] = acc[moved] / total[moved, None]
    d = 1e3 * np.linalg.norm(new - v, axis=1)[moved]
    report = {
        "moved_vertices": int(moved.sum()),
        "unmoved_vertices": int((~moved).sum()),
        "move_rms_um": float(np.sqrt(np.mean(d**2))) if d.size else 0.0,
        "move_p99_um": float(np.percentile(d, 99)) if d.size else 0.0,
        "move_max_um": float(d.max()) if d.size else 0.0,
        "vertices_per_face": [int(x) for x in (wts > 0).sum(1)],
    }
    return new, report


def sharpen(
    model: Model,
    clouds,
    transforms,
    pitch_mm: float,
    *,
    keep_ratio: float = 0.5,
    max_move_px: float = 3.0,
    region_mm: float = 1.0,
) -> Model:
    """``model`` with its vertices on the faces' surfaces (:func:`project_to_faces`, the
    confidences from the normals smoothed over ``region_mm``) and its normals recomputed;
    the report gains ``sharpen``."""
    o3d = open3d()
    region = smooth_normals(model.vertices, model.faces, region_mm)
    v, rep = project_to_faces(
        model.vertices,
        region,
        clouds,
        transforms,
        keep_ratio=keep_ratio,
        max_move_mm=max_move_px * pitch_mm,
    )
    m = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(v), o3d.utility.Vector3iVector(model.faces)
    )
    m.compute_vertex_normals()
    report = {
        **model.report,
        "sharpen": {**rep, "region_mm": region_mm},
        **watertightness(v, model.faces),
    }
    return Model(v, model.faces, np.asarray(m.vertex_normals), model.colors, report)
