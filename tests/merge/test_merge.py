"""The whole object (issue 21): the closed solid, the z-buffer, registration, the merge."""

from __future__ import annotations

import math

import numpy as np
import pytest

from acquisition.errors import ReliefscanError
from acquisition.merge.clouds import heightmap_cloud
from acquisition.merge.poses import invert, named_rotation, perturbed, rotation_angle_deg
from acquisition.merge.refine import refine
from acquisition.merge.surface import watertightness
from acquisition.raster import rasterize
from acquisition.simulator.solid import FACES, TabletSolid, make_solid

# --- two height maps of an analytic surface with a known relative pose -------------------


def _surface(x, y):
    """A smooth, asymmetric relief (mm): no direction it could slide along."""
    return (
        2.0 * np.exp(-(x**2 / 20.0 + y**2 / 9.0))
        + 0.35 * np.exp(-((x - 1.5) ** 2 + (y + 1.0) ** 2) / 1.5)
        + 0.15 * np.cos(0.9 * x + 0.3) * np.sin(0.7 * y - 0.2)
    )


def _grad(x, y, eps=1e-6):
    return (
        (_surface(x + eps, y) - _surface(x - eps, y)) / (2 * eps),
        (_surface(x, y + eps) - _surface(x, y - eps)) / (2 * eps),
    )


def _height_map(m: np.ndarray, shape, pitch):
    """Exact height map of the surface moved by the rigid ``m`` (object → scan): for each
    pixel centre (X, Y), Newton on the surface point (x, y) with (m p)_xy = (X, Y)."""
    H, W = shape
    X, Y = np.meshgrid((np.arange(W) + 0.5 - W / 2) * pitch, (H / 2 - np.arange(H) - 0.5) * pitch)
    R, t = m[:3, :3], m[:3, 3]
    inv = invert(m)
    x = inv[0, 0] * X + inv[0, 1] * Y + inv[0, 3]
    y = inv[1, 0] * X + inv[1, 1] * Y + inv[1, 3]
    for _ in range(30):
        z = _surface(x, y)
        fx, fy = _grad(x, y)
        qx = R[0, 0] * x + R[0, 1] * y + R[0, 2] * z + t[0] - X
        qy = R[1, 0] * x + R[1, 1] * y + R[1, 2] * z + t[1] - Y
        a, b = R[0, 0] + R[0, 2] * fx, R[0, 1] + R[0, 2] * fy
        c, d = R[1, 0] + R[1, 2] * fx, R[1, 1] + R[1, 2] * fy
        det = a * d - b * c
        x, y = x - (d * qx - b * qy) / det, y - (a * qy - c * qx) / det
    assert max(np.abs(qx).max(), np.abs(qy).max()) < 1e-9
    z = _surface(x, y)
    return R[2, 0] * x + R[2, 1] * y + R[2, 2] * z + t[2]


def test_two_height_maps_register_to_1um_and_0_01deg():
    pitch, shape = 0.05, (160, 160)
    rng = np.random.default_rng(3)
    move = perturbed(np.eye(4), 4.0, 0.6, rng)  # scan B sees the object turned 4°, shifted 0.6 mm
    move[2, 3] += 1.0
    ha = _height_map(np.eye(4), shape, pitch)
    hb = _height_map(move, shape, pitch)
    a = heightmap_cloud(ha, pitch, min_height_mm=-1.0, erode_px=1)
    b = heightmap_cloud(hb, pitch, min_height_mm=-1.0, erode_px=1)
    truth_b = invert(move)  # scan B → model (= scan A's frame)
    start = perturbed(truth_b, 0.5, 0.1, rng)
    T, report = refine([a, b], [np.eye(4), start], iterations=40, start_mm=0.3)
    err = T[1] @ invert(truth_b)
    moved = b.points @ T[1][:3, :3].T + T[1][:3, 3]
    exact = b.points @ truth_b[:3, :3].T + truth_b[:3, 3]
    disp_um = 1e3 * np.sqrt(np.mean(np.sum((moved - exact) ** 2, 1)))
    assert rotation_angle_deg(err) < 0.01
    assert disp_um < 1.0
    # and it really moved: the start was 0.5° and 100 µm off
    assert rotation_angle_deg(start @ invert(truth_b)) > 0.49


# --- the closed solid and its z-buffer ---------------------------------------------------


def _superellipsoid_volume(half, p):
    g = math.gamma
    return 8 * half[0] * half[1] * half[2] * g(1 + 1 / p) ** 3 / g(1 + 3 / p)


def test_solid_mesh_is_closed_and_has_the_analytic_volume():
    plain = TabletSolid((12.0, 8.0, 4.0), 4.0, 0, {})
    v, f, patch = plain.mesh(0.1)
    w = watertightness(v, f)
    assert w["watertight"] and w["euler_characteristic"] == 2
    exact = _superellipsoid_volume((6.0, 4.0, 2.0), 4.0)
    assert abs(w["volume_mm3"] - exact) / exact < 2e-3  # chords cut a little off
    cut = make_solid(seed=1, size_mm=(12.0, 8.0, 4.0))
    assert all(len(cut.wedges[k]) > 0 for k in FACES)
    vc, fc, _ = cut.mesh(0.1)
    wc = watertightness(vc, fc)
    assert wc["watertight"] and wc["volume_mm3"] < w["volume_mm3"] - 0.05


def test_zbuffer_of_a_posed_solid_matches_the_analytic_surface():
    plain = TabletSolid((12.0, 8.0, 4.0), 4.0, 0, {})
    v, f, _ = plain.mesh(0.05)
    pitch = 0.2
    for name in ("obverse", "right-edge"):
        r = named_rotation(name)
        world = v @ r.T
        ras = rasterize(world, f, (60, 80), pitch)
        H, W = ras.z.shape
        X, Y = np.meshgrid(
            (np.arange(W) + 0.5 - W / 2) * pitch, (H / 2 - np.arange(H) - 0.5) * pitch
        )
        # the face's own (u, v) are the image's x, y in a named pose
        exact = plain.extent(name, X, Y)
        ok = (
            np.isfinite(exact)
            & np.isfinite(ras.z)
            & (exact > 0.3 * exact[np.isfinite(exact)].max())
        )
        assert ok.sum() > 300
        e = np.abs(ras.z[ok] - exact[ok])  # chords of a 0.05 mm mesh: largest on steep rims
        assert e.max() < 5e-3 and np.median(e) < 3e-4
        assert np.all(np.isnan(ras.z[~np.isfinite(exact)]))  # nothing outside the outline


# --- the merge end to end (a coarse tablet) ----------------------------------------------


@pytest.fixture(scope="module")
def faces(tmp_path_factory):
    from acquisition.simulator.solid import POSES, place
    from acquisition.simulator.solid_scan import pose_for, write_truth_face

    root = tmp_path_factory.mktemp("solid")
    solid = make_solid(seed=2, size_mm=(16.0, 11.0, 6.0))
    pitch = 0.15
    mesh = solid.mesh(pitch / 2)
    rng = np.random.default_rng(5)
    out = []
    for name in POSES:  # each face lies 6° askew and 1.5 mm off its named pose
        rot = perturbed(np.eye(4), 6.0, 0.0, rng)[:3, :3] @ pose_for(name, mesh[0]).rotation
        d = rng.normal(size=2)
        pose = place(mesh[0], rot, tuple(1.5 * d / np.linalg.norm(d)), name)
        out.append(write_truth_face(root / name, solid, pose, pitch, mesh=mesh))
    return root, out


@pytest.mark.slow  # six faces (~5 s CPU); batch's three-face merge is in the quick run
def test_merge_six_faces_from_named_poses(faces):
    from acquisition.export.mesh import read_ply_comments
    from acquisition.merge import POSES, MergeConfig, merge

    root, folders = faces
    res = merge(
        folders, root / "model.ply", poses=list(POSES), config=MergeConfig(truth_samples=50_000)
    )
    rep = res.report
    assert rep["surface"]["watertight"] and rep["surface"]["euler_characteristic"] == 2
    errs = [e["rms_um"] for e in rep["truth"]["pose_errors"]]
    assert max(errs) < 15.0, errs  # from 6° / 1.5 mm off
    d = rep["truth"]["distances"]
    assert d["model_to_truth_rms_um"] < 25.0, d
    comments = read_ply_comments(root / "model.ply")
    assert sum(c.startswith("merged_from") for c in comments) == 6
    assert any("pose right-edge" in c for c in comments)
    assert (root / "model.views.png").is_file() and (root / "model.merge.json").is_file()


def test_merge_refuses_an_output_inside_an_input(faces):
    from acquisition.merge import merge

    root, folders = faces
    with pytest.raises(ReliefscanError):
        merge(folders[:2], folders[0] / "model.ply", poses=["obverse", "reverse"])
    with pytest.raises(ReliefscanError, match="PLY"):
        merge(folders[:2], root / "model.obj", poses=["obverse", "reverse"])


def test_load_face_names_the_missing_file(tmp_path):
    from acquisition.merge import load_face

    with pytest.raises(ReliefscanError, match="height.tif"):
        load_face(tmp_path)


def test_open3d_that_cannot_load_is_a_clear_error(monkeypatch):
    """A missing Open3D (or one whose libGL cannot load) names what to install."""
    import sys

    from acquisition.merge.o3d import open3d

    monkeypatch.setitem(sys.modules, "open3d", None)  # `import open3d` raises ImportError
    with pytest.raises(ReliefscanError, match=r"needs Open3D .*libgl1 libegl1"):
        open3d()


# --- sharpening: vertices put on the faces' own surfaces ---------------------------------


def test_sharpen_puts_vertices_on_the_sharpest_face_and_ignores_the_far_side():
    """Two faces of a tilted plane z = a x + b y + c (bilinear interpolation is exact on it):
    face A sees it frontally (σ 1 µm), face B is the same plane seen through a 40° turn with
    a 10 µm bias and σ 20 µm (much less confident), face C is 2 mm away (another sheet)."""
    from acquisition.merge.surface import project_to_faces

    pitch, shape = 0.05, (80, 100)
    H, W = shape
    X, Y = np.meshgrid((np.arange(W) + 0.5 - W / 2) * pitch, (H / 2 - np.arange(H) - 0.5) * pitch)
    a, b, c = 0.12, -0.07, 1.5

    def plane(x, y):
        return a * x + b * y + c

    A = heightmap_cloud(
        plane(X, Y), pitch, sigma_mm=np.full(shape, 0.001), min_height_mm=-9, erode_px=0
    )
    turn = np.eye(4)  # model → scan B: turned 40° about y
    ang = np.radians(40.0)
    turn[:3, :3] = np.array(
        [[np.cos(ang), 0, np.sin(ang)], [0, 1, 0], [-np.sin(ang), 0, np.cos(ang)]]
    )
    m_b = invert(turn)  # scan B → model
    # the plane in B's frame, read as a height map (plus B's bias along its view)
    n_plane = np.array([-a, -b, 1.0]) / np.linalg.norm([-a, -b, 1.0])
    nb = turn[:3, :3] @ n_plane
    p0b = turn[:3, :3] @ np.array([0, 0, c])
    hb = p0b[2] - (nb[0] * (X - p0b[0]) + nb[1] * (Y - p0b[1])) / nb[2] + 0.010
    B = heightmap_cloud(hb, pitch, sigma_mm=np.full(shape, 0.020), min_height_mm=-9, erode_px=0)
    C = heightmap_cloud(
        plane(X, Y) + 2.0, pitch, sigma_mm=np.full(shape, 0.0005), min_height_mm=-9, erode_px=0
    )
    rng = np.random.default_rng(1)
    vx, vy = rng.uniform(-1.5, 1.5, 400), rng.uniform(-1.2, 1.2, 400)
    v = np.stack([vx, vy, plane(vx, vy) + rng.uniform(-0.04, 0.04, 400)], 1)  # Poisson-like error
    nrm = np.tile(n_plane, (400, 1))
    new, rep = project_to_faces(
        v, nrm, [A, B, C], [np.eye(4), m_b, np.eye(4)], keep_ratio=0.5, max_move_mm=0.15
    )
    assert np.abs(new[:, 2] - plane(new[:, 0], new[:, 1])).max() < 1e-9  # on face A exactly
    assert np.allclose(new[:, :2], v[:, :2])  # moved along A's view only
    assert rep["vertices_per_face"] == [400, 0, 0]  # B too unsure, C too far
    # with B as sure as A, both shape the vertices: half of B's 10 µm bias along its view
    B.grid_inv_var[:] = A.grid_inv_var.max()
    new2, rep2 = project_to_faces(
        v, nrm, [A, B], [np.eye(4), m_b], keep_ratio=0.1, max_move_mm=0.15
    )
    assert rep2["vertices_per_face"] == [400, 400]
    off = (new2 - new) @ n_plane  # A's and B's weights: cos² of their views of the plane
    wa, wb = n_plane[2] ** 2, (turn[:3, :3] @ n_plane)[2] ** 2
    expect = 0.010 * nb[2] * wb / (wa + wb)  # B's bias, normal to the plane, weighted
    assert np.allclose(off, expect, atol=2e-6), (off.mean(), expect)


def test_voxel_downsample_is_the_confidence_weighted_mean_per_cube():
    from acquisition.merge.surface import voxel_downsample

    pts = np.array([[0.01, 0.01, 0.01], [0.03, 0.02, 0.04], [0.31, 0.0, 0.0]])
    nrm = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    col = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.5, 0.5, 0.5]])
    p, n, c = voxel_downsample(pts, nrm, col, np.array([1.0, 3.0, 2.0]), 0.1)
    order = np.argsort(p[:, 0])
    p, n, c = p[order], n[order], c[order]
    assert np.allclose(p, [[0.025, 0.0175, 0.0325], [0.31, 0.0, 0.0]])
    assert np.allclose(n[0], np.array([3.0, 0.0, 1.0]) / np.sqrt(10.0)) and np.allclose(
        n[1], [0, 1, 0]
    )
    assert np.allclose(c[0], [0.25, 0.0, 0.75])
