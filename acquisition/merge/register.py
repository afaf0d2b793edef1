"""Registration of an object's faces: ICP refinement, a pose graph, a feature-based start.

Open3D does the geometry (point-to-plane ICP with a robust Tukey loss, FPFH features, RANSAC,
the pose graph's Levenberg-Marquardt); what is ours is the schedule:

1. *Star sweeps* (after a feature-based start): the model grows from face 0, each face
   registered by ICP to the union of those already placed, coarse to fine (correspondence
   distance from ``init_error_mm`` down to a few pixels); later sweeps take every face to
   the union of all the others.  A face overlaps each neighbour only in a narrow band along a
   rounded edge, where a pair alone slides; the union of its neighbours pins it.
2. *Pose graph* (optional): every pair that overlaps gets an ICP edge with a point-to-plane
   information matrix (a pair that can slide along an edge says so in its matrix) and the
   graph is optimised with face 0 fixed.

Nearest-neighbour ICP stops tens of µm short of the truth on these narrow, curved overlaps;
the final poses come from the joint projective refinement of :mod:`.refine`.

Transforms are 4 x 4 scan → model matrices; the model frame is the declared object frame
(or face 0's scan frame when nothing was declared).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from ..errors import ReliefscanError
from .clouds import FaceCloud
from .o3d import open3d


def _o3d():
    return open3d()


def to_o3d(points: np.ndarray, normals: np.ndarray, voxel: float | None = None):
    """An Open3D point cloud with normals, voxel-downsampled when ``voxel`` is given."""
    o3d = _o3d()
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.ascontiguousarray(points)))
    pc.normals = o3d.utility.Vector3dVector(np.ascontiguousarray(normals))
    if voxel:
        pc = pc.voxel_down_sample(voxel)
        pc.normalize_normals()
    return pc


def _apply(m: np.ndarray, p: np.ndarray) -> np.ndarray:
    return p @ m[:3, :3].T + m[:3, 3]


@dataclass
class PairStats:
    """How two registered faces agree where they overlap."""

    i: int
    j: int
    overlap: float
    """Fraction of the smaller face's points within ``distance`` of the other face."""
    rms_mm: float
    """RMS point-to-plane distance of those points."""
    n: int

    def to_dict(self) -> dict:
        return {
            "faces": [self.i, self.j],
            "overlap": self.overlap,
            "rms_um": self.rms_mm * 1000.0,
            "points": self.n,
        }


def pair_stats(
    a: np.ndarray,
    b: np.ndarray,
    nb: np.ndarray,
    distance: float,
    i: int = 0,
    j: int = 1,
    tree: cKDTree | None = None,
) -> PairStats:
    """Overlap and point-to-plane RMS of points ``a`` against surface points ``b`` (normals
    ``nb``)."""
    tree = tree if tree is not None else cKDTree(b)
    d, k = tree.query(a, distance_upper_bound=distance)
    ok = np.isfinite(d)
    if not ok.any():
        return PairStats(i, j, 0.0, float("nan"), 0)
    r = np.einsum("ij,ij->i", a[ok] - b[k[ok]], nb[k[ok]])
    return PairStats(i, j, float(ok.mean()), float(np.sqrt(np.mean(r**2))), int(ok.sum()))


def icp(
    source, target, init: np.ndarray, distances, *, tukey: float | None = None, iterations: int = 40
) -> np.ndarray:
    """Point-to-plane ICP of ``source`` onto ``target`` (Open3D clouds with normals), once per
    correspondence distance in ``distances`` (coarse to fine); returns the 4 x 4 transform."""
    o3d = _o3d()
    reg = o3d.pipelines.registration
    m = np.asarray(init, dtype=np.float64)
    for dist in distances:
        loss = reg.TukeyLoss(k=tukey if tukey else dist / 2.0)
        res = reg.registration_icp(
            source,
            target,
            dist,
            m,
            reg.TransformationEstimationPointToPlane(loss),
            reg.ICPConvergenceCriteria(
                relative_fitness=1e-9, relative_rmse=1e-9, max_iteration=iterations
            ),
        )
        m = np.asarray(res.transformation)
    return m


def schedule(init_error_mm: float, pitch_mm: float, finest: float = 2.0) -> list[float]:
    """Correspondence distances from ``init_error_mm`` down to ``finest`` pixels, halving."""
    out = [max(init_error_mm, finest * pitch_mm)]
    while out[-1] / 2 > finest * pitch_mm:
        out.append(out[-1] / 2)
    if out[-1] > finest * pitch_mm:
        out.append(finest * pitch_mm)
    return out


def information(src: np.ndarray, dst: np.ndarray, ndst: np.ndarray, distance: float) -> np.ndarray:
    """Point-to-plane information matrix (Open3D order: rotation, then translation) of the
    correspondences of ``src`` in ``dst`` (both in the target's frame)."""
    d, k = cKDTree(dst).query(src, distance_upper_bound=distance)
    ok = np.isfinite(d)
    q, n = dst[k[ok]], ndst[k[ok]]
    j = np.concatenate([np.cross(q, n), n], axis=1)
    return j.T @ j


def _view_axis(m: np.ndarray) -> np.ndarray:
    """The camera's axis (+z of the scan) in the model frame."""
    return m[:3, :3] @ np.array([0.0, 0.0, 1.0])


def grow_order(transforms: list[np.ndarray]) -> list[int]:
    """Faces in the order they join face 0: next the face seen most nearly like one already
    placed (an edge next to the obverse before the reverse opposite it)."""
    placed, order = [0], []
    rest = list(range(1, len(transforms)))
    while rest:
        best = max(
            rest,
            key=lambda j: max(
                float(_view_axis(transforms[j]) @ _view_axis(transforms[k])) for k in placed
            ),
        )
        rest.remove(best)
        placed.append(best)
        order.append(best)
    return order


def star_sweeps(
    clouds: list[FaceCloud],
    transforms: list[np.ndarray],
    *,
    init_error_mm: float,
    voxel_mm: float,
    sweeps: int = 3,
) -> list[np.ndarray]:
    """Step 1 of the module notes.  The first sweep grows the model from face 0
    (:func:`grow_order`), each face to the union of those already placed, coarse to fine;
    later sweeps take each face (but 0) to the union of all the others at the fine end."""
    T = [np.array(m, dtype=np.float64) for m in transforms]
    pitch = max(c.pitch_mm for c in clouds)
    coarse = schedule(init_error_mm, max(voxel_mm, pitch), finest=3.0)
    order = grow_order(T)
    placed = [0]
    for s in range(sweeps):
        for j in order:
            others = placed if s == 0 else [k for k in range(len(clouds)) if k != j]
            dists = coarse if s == 0 else coarse[-2:]
            pts = np.concatenate([_apply(T[k], clouds[k].points) for k in others])
            nrm = np.concatenate([clouds[k].normals @ T[k][:3, :3].T for k in others])
            target = to_o3d(pts, nrm, voxel_mm)
            source = to_o3d(clouds[j].points, clouds[j].normals, voxel_mm)
            T[j] = icp(source, target, T[j], dists)
            if s == 0:
                placed.append(j)
    return T


def pose_graph(
    clouds: list[FaceCloud],
    transforms: list[np.ndarray],
    *,
    voxel_mm: float,
    min_overlap: float = 0.02,
    rounds: int = 2,
) -> list[np.ndarray]:
    """Step 2 of the module notes: pairwise ICP edges, Open3D's global optimisation."""
    o3d = _o3d()
    reg = o3d.pipelines.registration
    T = [np.array(m, dtype=np.float64) for m in transforms]
    n = len(clouds)
    pitch = max(c.pitch_mm for c in clouds)
    dist = 3.0 * max(pitch, voxel_mm)
    for _ in range(rounds):
        down = [
            to_o3d(_apply(T[k], c.points), c.normals @ T[k][:3, :3].T, voxel_mm)
            for k, c in enumerate(clouds)
        ]
        g = reg.PoseGraph()
        for _k in range(n):
            g.nodes.append(reg.PoseGraphNode(np.eye(4)))
        edges = 0
        for i in range(n):
            for j in range(i + 1, n):
                a, b = np.asarray(down[j].points), np.asarray(down[i].points)
                st = pair_stats(a, b, np.asarray(down[i].normals), dist)
                if st.overlap < min_overlap or st.n < 50:
                    continue
                m = icp(down[j], down[i], np.eye(4), [dist, dist / 2])
                info = information(_apply(m, a), b, np.asarray(down[i].normals), dist / 2)
                g.edges.append(reg.PoseGraphEdge(j, i, m, info, uncertain=False))
                edges += 1
        if edges < n - 1:
            raise ReliefscanError(
                f"pose graph: only {edges} overlapping pairs among {n} faces; "
                "the faces do not connect (declare poses, or scan more overlap)"
            )
        option = reg.GlobalOptimizationOption(
            max_correspondence_distance=dist, edge_prune_threshold=0.25, reference_node=0
        )
        reg.global_optimization(
            g,
            reg.GlobalOptimizationLevenbergMarquardt(),
            reg.GlobalOptimizationConvergenceCriteria(),
            option,
        )
        T = [np.asarray(g.nodes[k].pose) @ T[k] for k in range(n)]
    return T


def feature_pair(
    source: FaceCloud,
    target: FaceCloud,
    voxel_mm: float,
    seed: int = 0,
    tries: int = 6,
    min_view_angle_deg: float = 45.0,
):
    """FPFH + RANSAC start of ``source`` onto ``target`` (their scan frames), refined by ICP.

    Faces of a closed object are scans from different sides: a hypothesis that puts the two
    cameras within ``min_view_angle_deg`` of each other lays one face over the other (the
    obverse over the look-alike reverse) and is rejected; RANSAC is rerun with other seeds
    (``tries``) and the best remaining hypothesis kept.  Returns (4 x 4 transform, overlap
    fraction after refinement; 0 when no hypothesis was acceptable)."""
    o3d = _o3d()
    reg = o3d.pipelines.registration
    s = to_o3d(source.points, source.normals, voxel_mm)
    t = to_o3d(target.points, target.normals, voxel_mm)
    par = o3d.geometry.KDTreeSearchParamHybrid(radius=5 * voxel_mm, max_nn=100)
    fs, ft = reg.compute_fpfh_feature(s, par), reg.compute_fpfh_feature(t, par)
    best = (np.eye(4), 0.0)
    cos_min = np.cos(np.radians(min_view_angle_deg))
    for k in range(tries):
        o3d.utility.random.seed(seed + k)
        res = reg.registration_ransac_based_on_feature_matching(
            s,
            t,
            fs,
            ft,
            k % 2 == 0,
            1.5 * voxel_mm,
            reg.TransformationEstimationPointToPoint(False),
            3,
            [
                reg.CorrespondenceCheckerBasedOnEdgeLength(0.9),
                reg.CorrespondenceCheckerBasedOnDistance(1.5 * voxel_mm),
            ],
            reg.RANSACConvergenceCriteria(100_000, 0.999),
        )
        m = icp(s, t, np.asarray(res.transformation), [2 * voxel_mm, voxel_mm])
        if m[2, 2] > cos_min:  # the source's camera axis, seen from the target, too close
            continue
        st = pair_stats(
            _apply(m, np.asarray(s.points)), np.asarray(t.points), np.asarray(t.normals), voxel_mm
        )
        if st.overlap > best[1]:
            best = (m, st.overlap)
    return best


def feature_start(clouds: list[FaceCloud], voxel_mm: float) -> tuple[list[np.ndarray], list]:
    """Initial scan → model transforms with nothing declared: feature registration of every
    pair, then the spanning tree of the best overlaps from face 0 (model = face 0's frame).
    Returns (transforms, [(i, j, overlap), ...] of the tree)."""
    n = len(clouds)
    rel, score = {}, np.zeros((n, n))
    for i in range(n):
        for j in range(n):
            if i != j and (j, i) not in rel:
                m, ov = feature_pair(clouds[j], clouds[i], voxel_mm)
                rel[(i, j)] = m  # j's scan frame → i's
                rel[(j, i)] = np.linalg.inv(m)
                score[i, j] = score[j, i] = ov
    T = [None] * n
    T[0] = np.eye(4)
    tree = []
    while any(t is None for t in T):  # Prim: attach the best-overlapping face next
        s, i, j = max(
            (score[i, j], i, j)
            for i in range(n)
            if T[i] is not None
            for j in range(n)
            if T[j] is None
        )
        if s <= 0:
            raise ReliefscanError(
                f"feature registration: face {j} matches no placed face "
                "(declare the poses with --poses)"
            )
        T[j] = T[i] @ rel[(i, j)]
        tree.append((i, j, float(s)))
    return T, tree


def final_stats(
    clouds: list[FaceCloud], transforms: list[np.ndarray], distance_px: float = 2.0
) -> list[PairStats]:
    """Overlap and RMS of every pair of faces in their final placement."""
    moved = [(_apply(m, c.points), c.normals @ m[:3, :3].T) for c, m in zip(clouds, transforms)]
    trees = [cKDTree(p) for p, _ in moved]
    out = []
    for i in range(len(clouds)):
        for j in range(i + 1, len(clouds)):
            a, b = (j, i) if len(moved[j][0]) <= len(moved[i][0]) else (i, j)
            d = distance_px * max(clouds[i].pitch_mm, clouds[j].pitch_mm)
            st = pair_stats(moved[a][0], moved[b][0], moved[b][1], d, i, j, trees[b])
            if st.n:
                out.append(st)
    return out
