"""Tests for the deliverables: color map (Eq. 16-17), meshes (PLY/OBJ/GLB/STL), relit renderings."""

import os
from pathlib import Path

import numpy as np
import pytest

from acquisition.export import mesh as mesh_mod
from acquisition.export.mesh import (
    Mesh,
    height_to_mesh,
    ply_header_comments,
    read_ply_comments,
    write_mesh,
    write_ply,
)
from kernels.color import MIN_COLOR_SUM, color_map, encode_color16
from kernels.frames import light_direction
from kernels.relight import (
    RAKING_ELEVATION_DEG,
    normals_from_height,
    render_raking,
    render_relit,
    to_png8,
    to_png16,
)

trimesh = pytest.importorskip("trimesh")

# Tolerances, stated once.
COLOR_EXACT_RTOL = 1e-5  # noise-free color map (float32 output)
COLOR_NOISY_RTOL = 0.01  # the brief: chromaticity and albedo within 1 % with camera noise
COLOR_NOISE = 0.001  # per-frame σ of the corrected color images (≈ 4 counts of 12 bits)
FLOAT32_ATOL = 1e-6  # mm; positions written as float32 (values of order 1 mm)
OBJ_ATOL = 1e-7  # mm; OBJ text holds 8 decimals
NORMAL_ATOL = 1e-6
SHADE_ATOL = 1e-5  # relit value vs analytic on a plane
SPHERE_NORMAL_ATOL = 1e-4  # central-difference normals of a sphere cap vs analytic (interior)
SPHERE_BORDER_NORMAL_ATOL = 5e-3  # one-sided differences on the border: error ~ χ/(2R)
SHADOW_TOL_PX = 1.0  # shadow length vs analytic: the edge lies between two pixel centres

PAPER_POLAR_DEG = 35.8


# ----------------------------------------------------------------------------------------------
# Color map
# ----------------------------------------------------------------------------------------------


def ring_lights(polar_deg=PAPER_POLAR_DEG, n=12):
    th = np.deg2rad(polar_deg)
    ph = np.deg2rad(np.arange(n) * 360.0 / n)
    return np.stack(
        [np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.full(n, np.cos(th))], axis=-1
    )


def random_normals(shape, rng, min_z=0.5):
    n = rng.normal(size=shape + (3,))
    n[..., 2] = np.abs(n[..., 2])
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    n[..., 2] = np.maximum(n[..., 2], min_z)
    return n / np.linalg.norm(n, axis=-1, keepdims=True)


def color_stacks(reflectance_rgb, normals, lights, noise=0.0, rng=None):
    """Flat-fielded R, G, B images: reflectance_X · max(0, n·L) per azimuth (A, H, W) each."""
    cos_i = np.clip(np.einsum("hwc,kc->khw", normals, lights), 0.0, None)
    stacks = []
    for ch in range(3):
        img = reflectance_rgb[None, ..., ch] * cos_i
        if noise:
            img = img + noise * rng.standard_normal(img.shape)
        stacks.append(img)
    return stacks


def test_color_neutral_surface_maps_to_albedo():
    rng = np.random.default_rng(0)
    shape = (16, 20)
    n = random_normals(shape, rng)
    Q = rng.uniform(0.2, 0.9, size=shape)
    grey = np.repeat(Q[..., None], 3, axis=-1)
    R, G, B = color_stacks(grey, n, ring_lights())
    for norm in ("mean", "norm"):
        out = color_map(Q, R, G, B, normalization=norm)
        assert out.shape == shape + (3,) and out.dtype == np.float32
        np.testing.assert_allclose(out, grey, rtol=COLOR_EXACT_RTOL)


def test_color_neutral_independent_of_channel_scale():
    """Only the chromaticity of C is used: a neutral grey seen by a camera whose three corrected
    channels differ by one global factor is still grey."""
    rng = np.random.default_rng(1)
    shape = (8, 8)
    n = random_normals(shape, rng)
    grey = np.full(shape + (3,), 0.4)
    R, G, B = color_stacks(grey, n, ring_lights())
    out = color_map(np.full(shape, 0.7), 2.5 * R, 2.5 * G, 2.5 * B)
    np.testing.assert_allclose(out, 0.7, rtol=COLOR_EXACT_RTOL)


def _rel_err(a, b):
    return np.abs(np.asarray(a, np.float64) / b - 1.0)


def test_color_recovers_reflectance_exactly_without_noise():
    rng = np.random.default_rng(2)
    shape = (16, 16)
    n = random_normals(shape, rng)
    refl = rng.uniform(0.05, 0.95, size=shape + (3,))
    Q = refl.mean(axis=-1)  # white light = equal mix of the primaries
    R, G, B = color_stacks(refl, n, ring_lights())
    np.testing.assert_allclose(color_map(Q, R, G, B), refl, rtol=COLOR_EXACT_RTOL)
    out_n = color_map(Q, R, G, B, normalization="norm")
    chroma = refl / np.linalg.norm(refl, axis=-1, keepdims=True)
    np.testing.assert_allclose(
        out_n / np.linalg.norm(out_n, axis=-1, keepdims=True), chroma, rtol=COLOR_EXACT_RTOL
    )
    np.testing.assert_allclose(
        np.linalg.norm(out_n, axis=-1) / np.sqrt(3.0), Q, rtol=COLOR_EXACT_RTOL
    )


def test_color_recovers_reflectance_and_chromaticity_with_noise():
    rng = np.random.default_rng(2)
    shape = (32, 32)
    n = random_normals(shape, rng)
    refl = np.empty(shape + (3,))
    refl[:, :16] = [0.72, 0.45, 0.21]  # terracotta
    refl[:, 16:] = [0.20, 0.55, 0.35]  # a green patch
    Q = refl.mean(axis=-1)
    R, G, B = color_stacks(refl, n, ring_lights(), noise=COLOR_NOISE, rng=rng)

    out = color_map(Q, R, G, B)  # channel-mean normalization
    np.testing.assert_allclose(out.mean(axis=-1), Q, rtol=COLOR_EXACT_RTOL)  # albedo kept
    err = _rel_err(out, refl)
    assert np.quantile(err, 0.99) < COLOR_NOISY_RTOL
    for sl in (np.s_[:, :16], np.s_[:, 16:]):  # each patch's mean color
        assert np.all(
            _rel_err(out[sl].reshape(-1, 3).mean(0), refl[sl][0, 0]) < 0.1 * COLOR_NOISY_RTOL
        )

    chroma = refl / np.linalg.norm(refl, axis=-1, keepdims=True)
    out_n = color_map(Q, R, G, B, normalization="norm")
    np.testing.assert_allclose(
        np.linalg.norm(out_n, axis=-1) / np.sqrt(3.0), Q, rtol=COLOR_EXACT_RTOL
    )
    err_c = _rel_err(out_n / np.linalg.norm(out_n, axis=-1, keepdims=True), chroma)
    assert np.quantile(err_c, 0.99) < COLOR_NOISY_RTOL


def test_color_albedo_scales_result():
    rng = np.random.default_rng(3)
    shape = (6, 7)
    n = random_normals(shape, rng)
    refl = np.broadcast_to([0.6, 0.3, 0.3], shape + (3,))
    R, G, B = color_stacks(refl, n, ring_lights())
    Q = np.full(shape, 0.5)
    out = color_map(Q, R, G, B)
    np.testing.assert_allclose(
        out,
        np.broadcast_to(0.5 * np.array([0.6, 0.3, 0.3]) / 0.4, out.shape),
        rtol=COLOR_EXACT_RTOL,
    )


def test_color_dark_invalid_and_dropped_observations():
    rng = np.random.default_rng(4)
    shape = (10, 10)
    n = random_normals(shape, rng)
    refl = np.broadcast_to([0.5, 0.4, 0.3], shape + (3,)).copy()
    R, G, B = color_stacks(refl, n, ring_lights())
    Q = refl.mean(axis=-1)
    # shadowed at every azimuth
    for X in (R, G, B):
        X[:, 0, 0] = 0.0
    # one channel's observation dropped (saturated): the azimuth is skipped in all channels
    R[3, 5, 5] = np.nan
    G[7, 5, 6] = np.nan
    valid = np.ones(shape, bool)
    valid[9, 9] = False
    out = color_map(Q, R, G, B, valid)
    np.testing.assert_array_equal(out[0, 0], 0.0)
    np.testing.assert_array_equal(out[9, 9], 0.0)
    np.testing.assert_allclose(out[5, 5], refl[5, 5], rtol=COLOR_EXACT_RTOL)
    np.testing.assert_allclose(out[5, 6], refl[5, 6], rtol=COLOR_EXACT_RTOL)
    ok = np.ones(shape, bool)
    ok[0, 0] = ok[9, 9] = False
    np.testing.assert_allclose(out[ok], refl[ok], rtol=COLOR_EXACT_RTOL)
    # NaN albedo -> 0, tiny total -> 0
    Qn = Q.copy()
    Qn[1, 1] = np.nan
    assert np.all(color_map(Qn, R, G, B)[1, 1] == 0)
    tiny = np.full((1, 2, 2), MIN_COLOR_SUM / 10)
    assert np.all(color_map(np.ones((2, 2)), tiny, tiny, tiny) == 0)


def test_color_single_image_and_errors():
    Q = np.full((3, 4), 0.5)
    img = np.full((3, 4), 0.2)
    np.testing.assert_allclose(color_map(Q, img, img, img), 0.5)
    stack = np.full((4, 3, 4), 0.2)
    with pytest.raises(ValueError, match="different numbers"):
        color_map(Q, stack, stack[:3], stack)
    with pytest.raises(ValueError, match="shape"):
        color_map(Q, stack, stack, np.zeros((4, 3, 5)))
    with pytest.raises(ValueError, match="albedo"):
        color_map(np.zeros(4), stack, stack, stack)
    with pytest.raises(ValueError, match="valid"):
        color_map(Q, stack, stack, stack, np.ones((4, 3), bool))
    with pytest.raises(ValueError, match="normalization"):
        color_map(Q, stack, stack, stack, normalization="max")
    with pytest.raises(ValueError, match="stack"):
        color_map(Q, np.zeros((2, 2, 3, 4)), stack, stack)


def test_encode_color16():
    rgb = np.array([[[0.0, 0.5, 1.0], [-0.2, 1.7, np.nan]]], dtype=np.float32)
    enc = encode_color16(rgb)
    assert enc.dtype == np.uint16 and enc.shape == (1, 2, 3)
    np.testing.assert_array_equal(enc, [[[0, 32768, 65535], [0, 65535, 0]]])
    with pytest.raises(ValueError):
        encode_color16(np.zeros((2, 2)))


# ----------------------------------------------------------------------------------------------
# Meshes
# ----------------------------------------------------------------------------------------------

PITCH = 0.05  # mm


def small_map_with_hole(rng, H=6, W=5, hole=(2, 2)):
    h = (0.01 * rng.random((H, W))).astype(np.float32)  # gentle: all faces face +z
    h[hole] = np.nan
    return h


def sphere_cap(H=64, W=64, R=10.0, pitch=PITCH):
    """A shallow cap of a sphere of radius R over the full grid (no holes)."""
    from acquisition.simulator.targets import pixel_grid

    x, y = pixel_grid(H, W, pitch)
    zc = np.sqrt(R * R - x * x - y * y)
    h = (zc - (R - 1.0)).astype(np.float32)
    n = np.stack([x, y, zc], axis=-1) / R
    return h, n


def load(path):
    t = trimesh.load(path, process=False)
    if isinstance(t, trimesh.Scene):
        (t,) = t.geometry.values()
    return t


def no_temp_files(folder: Path):
    return [p.name for p in folder.iterdir() if ".tmp-" in p.name] == []


def test_mesh_counts_with_hole(tmp_path):
    rng = np.random.default_rng(5)
    H, W = 6, 5
    h = small_map_with_hole(rng, H, W, (2, 2))
    m = height_to_mesh(h, PITCH)
    n_quads = (H - 1) * (W - 1)
    assert len(m.vertices) == H * W - 1
    assert len(m.faces) == 2 * (n_quads - 4)  # an interior hole removes four quads
    path = write_ply(tmp_path / "m.ply", m)
    t = load(path)
    assert len(t.vertices) == H * W - 1
    assert len(t.faces) == 2 * (n_quads - 4)
    np.testing.assert_array_equal(t.faces, m.faces)
    # a hole at a corner removes one quad
    h2 = small_map_with_hole(rng, H, W, (0, 0))
    assert len(height_to_mesh(h2, PITCH).faces) == 2 * (n_quads - 1)
    # no face uses a hole's neighbours across the hole: every face's corners are grid neighbours
    assert np.all(np.ptp(m.vertices[m.faces][..., :2], axis=1) <= PITCH * 1.0001)
    # every face faces the camera (counter-clockwise from +z)
    assert np.all(t.face_normals[:, 2] > 0)


def test_mesh_vertices_at_pixel_centres():
    from acquisition.simulator.targets import pixel_grid

    rng = np.random.default_rng(6)
    h = small_map_with_hole(rng, 6, 5, (2, 2))
    m = height_to_mesh(h, PITCH)
    x, y = pixel_grid(6, 5, PITCH)
    fin = np.isfinite(h)
    np.testing.assert_allclose(m.vertices[:, 0], x[fin], atol=FLOAT32_ATOL)
    np.testing.assert_allclose(m.vertices[:, 1], y[fin], atol=FLOAT32_ATOL)
    np.testing.assert_array_equal(m.vertices[:, 2], h[fin])


def test_ply_sphere_cap_extents_normals_colors(tmp_path):
    H, W = 64, 64
    h, n_true = sphere_cap(H, W)
    rng = np.random.default_rng(7)
    colors = rng.random((H, W, 3))
    m = height_to_mesh(h, PITCH, colors=colors)
    path = write_ply(tmp_path / "cap.ply", m)
    t = load(path)
    assert len(t.vertices) == H * W
    assert len(t.faces) == 2 * (H - 1) * (W - 1)
    ext = t.bounds[1] - t.bounds[0]
    np.testing.assert_allclose(ext[0], (W - 1) * PITCH, atol=FLOAT32_ATOL)
    np.testing.assert_allclose(ext[1], (H - 1) * PITCH, atol=FLOAT32_ATOL)
    np.testing.assert_allclose(ext[2], float(h.max() - h.min()), atol=FLOAT32_ATOL)
    np.testing.assert_allclose(
        t.bounds[0, :2], [(0.5 - W / 2) * PITCH, (0.5 - H / 2) * PITCH], atol=FLOAT32_ATOL
    )
    # normals: round trip exactly, and the default (central differences) match the sphere
    np.testing.assert_allclose(t.vertex_normals, m.normals, atol=NORMAL_ATOL)
    n_mesh = m.normals.reshape(H, W, 3)
    np.testing.assert_allclose(n_mesh[1:-1, 1:-1], n_true[1:-1, 1:-1], atol=SPHERE_NORMAL_ATOL)
    np.testing.assert_allclose(n_mesh, n_true, atol=SPHERE_BORDER_NORMAL_ATOL)  # one-sided
    # winding: face normals toward the camera and agreeing with the vertex normals
    assert np.all(t.face_normals[:, 2] > 0)
    assert np.all(np.einsum("fc,fc->f", t.face_normals, m.normals[m.faces[:, 0]]) > 0.99)
    # colors: uint8, round trip exactly
    np.testing.assert_array_equal(
        t.visual.vertex_colors[:, :3], np.round(colors.reshape(-1, 3) * 255).astype(np.uint8)
    )


def test_ply_given_normals_round_trip(tmp_path):
    h, n_true = sphere_cap(16, 16)
    m = height_to_mesh(h, PITCH, normals=n_true)
    t = load(write_ply(tmp_path / "n.ply", m))
    np.testing.assert_allclose(t.vertex_normals, n_true.reshape(-1, 3), atol=NORMAL_ATOL)
    assert m.colors is None


def test_ply_header_and_layout(tmp_path):
    h, _ = sphere_cap(8, 10)
    m = height_to_mesh(h, PITCH, colors=np.full((8, 10, 3), 0.5))
    meta = {"scan_id": "T24-front", "object": "cuneiform tablet T24", "polar deg": 35.8}
    path = write_ply(tmp_path / "t.ply", m, metadata=meta, comments=["fused surface\nfinal"])
    data = path.read_bytes()
    head, body = data.split(b"end_header\n", 1)
    lines = head.decode("ascii").splitlines()
    assert lines[:2] == ["ply", "format binary_little_endian 1.0"]
    assert "comment units mm" in lines
    assert f"comment pixel_pitch_mm {PITCH!r}" in lines
    assert "comment decimation_step 1" in lines
    assert "comment scan_id T24-front" in lines
    assert "comment object cuneiform tablet T24" in lines
    assert "comment polar_deg 35.8" in lines
    assert "comment fused surface final" in lines
    assert f"element vertex {len(m.vertices)}" in lines
    assert f"element face {len(m.faces)}" in lines
    assert "property list uchar int vertex_indices" in lines
    props = [
        ln.split()[-1]
        for ln in lines
        if ln.startswith("property float") or ln.startswith("property uchar")
    ]
    assert props == ["x", "y", "z", "nx", "ny", "nz", "red", "green", "blue"]
    assert len(body) == len(m.vertices) * (6 * 4 + 3) + len(m.faces) * (1 + 3 * 4)
    assert read_ply_comments(path) == ply_header_comments(m, meta, ["fused surface\nfinal"])
    # without colors: no color properties, 24-byte vertices
    m2 = height_to_mesh(h, PITCH)
    body2 = write_ply(tmp_path / "u.ply", m2).read_bytes().split(b"end_header\n", 1)[1]
    assert len(body2) == len(m2.vertices) * 24 + len(m2.faces) * 13


def test_mesh_decimation_step():
    h, _ = sphere_cap(9, 12)
    full = height_to_mesh(h, PITCH)
    m = height_to_mesh(h, PITCH, step=2)
    assert len(m.vertices) == 5 * 6
    assert len(m.faces) == 2 * 4 * 5
    assert m.step == 2
    # the kept vertices sit at their original pixel centres
    grid = full.vertices.reshape(9, 12, 3)[::2, ::2].reshape(-1, 3)
    np.testing.assert_array_equal(m.vertices, grid)
    assert np.all(trimesh.Trimesh(m.vertices, m.faces, process=False).face_normals[:, 2] > 0)


@pytest.mark.parametrize("suffix", [".obj", ".glb", ".stl"])
def test_write_mesh_other_formats(tmp_path, suffix):
    rng = np.random.default_rng(8)
    h = small_map_with_hole(rng, 7, 6, (3, 2))
    h[0, 5] = np.nan
    colors = rng.random((7, 6, 3))
    m = height_to_mesh(h, PITCH, colors=colors)
    path = write_mesh(tmp_path / f"m{suffix}", m, metadata={"scan_id": "x"})
    t = load(path)
    if suffix == ".stl":  # triangle soup: compare the triangles' corners
        np.testing.assert_allclose(t.triangles, m.vertices[m.faces], atol=FLOAT32_ATOL)
    else:
        atol = OBJ_ATOL if suffix == ".obj" else 0.0
        np.testing.assert_allclose(t.vertices, m.vertices, atol=atol)
        np.testing.assert_array_equal(t.faces, m.faces)
        np.testing.assert_allclose(t.vertex_normals, m.normals, atol=NORMAL_ATOL)
        np.testing.assert_array_equal(t.visual.vertex_colors[:, :3], m.colors)
    if suffix == ".obj":
        text = path.read_text()
        assert text.startswith("# generator reliefscan")
        assert "# units mm\n" in text and "# scan_id x\n" in text
    assert no_temp_files(tmp_path)


def test_mesh_writes_are_atomic(tmp_path, monkeypatch):
    h, _ = sphere_cap(8, 8)
    m = height_to_mesh(h, PITCH)
    path = write_ply(tmp_path / "a.ply", m)
    before = path.read_bytes()
    assert no_temp_files(tmp_path)

    def boom(_mesh):
        raise RuntimeError("disk full")

    monkeypatch.setattr(mesh_mod, "_ply_face_records", boom)
    with pytest.raises(RuntimeError, match="disk full"):
        write_ply(path, height_to_mesh(h + 1, PITCH))
    assert path.read_bytes() == before  # the old file is untouched
    assert no_temp_files(tmp_path)
    with pytest.raises(ValueError, match="unsupported"):
        write_mesh(tmp_path / "a.fbx", m)
    assert sorted(os.listdir(tmp_path)) == ["a.ply"]


def test_mesh_errors(tmp_path):
    h = np.zeros((4, 4), np.float32)
    with pytest.raises(ValueError, match="height"):
        height_to_mesh(np.zeros(4), PITCH)
    with pytest.raises(ValueError, match="pitch"):
        height_to_mesh(h, 0.0)
    with pytest.raises(ValueError, match="step"):
        height_to_mesh(h, PITCH, step=0)
    with pytest.raises(ValueError, match="colors"):
        height_to_mesh(h, PITCH, colors=np.zeros((4, 4)))
    with pytest.raises(ValueError, match="normals"):
        height_to_mesh(h, PITCH, normals=np.zeros((4, 3, 3)))
    with pytest.raises(ValueError, match="valid"):
        height_to_mesh(h, PITCH, valid=np.ones((3, 4), bool))
    # an all-hole map is an empty (but writable) mesh
    empty = height_to_mesh(np.full((3, 3), np.nan), PITCH)
    assert isinstance(empty, Mesh) and len(empty.vertices) == 0 and len(empty.faces) == 0
    data = write_ply(tmp_path / "empty.ply", empty).read_bytes()
    assert b"element vertex 0\n" in data and data.endswith(b"end_header\n")


def test_mesh_valid_mask_acts_as_hole():
    h = np.zeros((5, 5), np.float32)
    valid = np.ones((5, 5), bool)
    valid[2, 2] = False
    m = height_to_mesh(h, PITCH, valid=valid)
    assert len(m.vertices) == 24 and len(m.faces) == 2 * (16 - 4)


# ----------------------------------------------------------------------------------------------
# Relit rendering
# ----------------------------------------------------------------------------------------------


def plane(slope_x, H=32, W=32, pitch=PITCH):
    from acquisition.simulator.targets import pixel_grid

    x, _ = pixel_grid(H, W, pitch)
    return (slope_x * x).astype(np.float32)


def test_light_direction():
    """The relit views' light at azimuth az and elevation el is light_direction(90 - el, az)."""
    np.testing.assert_allclose(light_direction(90 - 90, 0), [0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(
        light_direction(90 - 30, 90), [0, np.cos(np.pi / 6), 0.5], atol=1e-12
    )
    np.testing.assert_allclose(
        light_direction(90 - (0.0 + 45), 180), [-np.sqrt(0.5), 0, np.sqrt(0.5)], atol=1e-12
    )
    h = plane(0.0, 8, 8)
    for bad in (0.0, -5.0, 91.0):
        with pytest.raises(ValueError, match="elevation"):
            render_relit(h, PITCH, 1.0, 0, bad)


def test_normals_from_height_plane_and_hole():
    h = plane(0.3).astype(np.float64)
    h[10, 10] = np.nan
    n = normals_from_height(h, PITCH)
    expect = np.array([-0.3, 0.0, 1.0]) / np.sqrt(1.09)
    fin = np.isfinite(h)
    np.testing.assert_allclose(n[fin], np.broadcast_to(expect, (fin.sum(), 3)), atol=1e-6)
    np.testing.assert_array_equal(n[10, 10], 0.0)
    # y = -row: a height rising toward the top of the image has a normal with -y
    rows = np.arange(8, dtype=np.float64)[:, None] * np.ones((1, 8))
    n_up = normals_from_height(-rows * PITCH, PITCH)  # higher at row 0 (image top, +y)
    assert np.all(n_up[..., 1] < 0)


def test_relit_plane_toward_light_is_brighter_and_analytic():
    az, el, rho = 0.0, 45.0, 0.8
    L = light_direction(90.0 - el, az)
    toward = plane(-0.3)  # descends toward +x: faces the light at azimuth 0
    away = plane(+0.3)
    for ambient in (0.0, 0.1):
        img_t = render_relit(toward, PITCH, rho, az, el, ambient=ambient)
        img_a = render_relit(away, PITCH, rho, az, el, ambient=ambient)
        assert img_t.shape == toward.shape + (3,) and img_t.dtype == np.float32
        assert np.all(img_t > img_a)
        for h, sx in ((toward, -0.3), (away, 0.3)):
            n = np.array([-sx, 0.0, 1.0]) / np.sqrt(1 + sx * sx)
            expect = rho * (ambient + (1 - ambient) * max(0.0, float(n @ L)))
            img = render_relit(h, PITCH, rho, az, el, ambient=ambient)
            np.testing.assert_allclose(img, expect, atol=SHADE_ATOL)


def test_relit_colour_normals_and_holes():
    h = plane(0.0, 16, 16)
    rgb = np.broadcast_to([0.9, 0.5, 0.1], (16, 16, 3))
    img = render_relit(h, PITCH, rgb, 30.0, 60.0, ambient=0.0)
    np.testing.assert_allclose(
        img,
        np.broadcast_to(np.array([0.9, 0.5, 0.1]) * np.sin(np.pi / 3), img.shape),
        atol=SHADE_ATOL,
    )
    # given normals are used for shading (the height only casts shadows)
    n = np.zeros((16, 16, 3))
    n[..., 0] = 1.0  # facing +x, light from +x at elevation 0+30 deg
    img2 = render_relit(h, PITCH, 1.0, 0.0, 30.0, ambient=0.0, normals=n)
    np.testing.assert_allclose(img2, np.cos(np.pi / 6), atol=SHADE_ATOL)
    # holes are black
    hh = h.copy()
    hh[4, 4] = np.nan
    img3 = render_relit(hh, PITCH, 1.0, 0.0, 45.0)
    assert np.all(img3[4, 4] == 0) and np.all(img3[5, 5] > 0)


def _step(H, W, edge_col, step_mm):
    h = np.zeros((H, W), np.float32)
    h[:, :edge_col] = step_mm
    return h


def test_relit_step_casts_shadow_of_analytic_length():
    H, W, edge = 16, 64, 16
    el = 30.0
    length_px = 20.5  # analytic shadow length in pixels
    s = length_px * PITCH * np.tan(np.deg2rad(el))
    h = _step(H, W, edge, s)
    ambient = 0.1
    img = render_relit(h, PITCH, 1.0, 180.0, el, ambient=ambient)  # light from the left
    row = img[H // 2, :, 0]
    lit_floor = ambient + (1 - ambient) * np.sin(np.deg2rad(el))
    np.testing.assert_allclose(row[: edge - 1], lit_floor, atol=SHADE_ATOL)  # block top
    np.testing.assert_allclose(row[-5:], lit_floor, atol=SHADE_ATOL)  # far floor
    dark = row < ambient + 1e-4
    # the shadow starts at the block's edge pixel (the top corner of the step) ...
    first_dark = int(np.argmax(dark))
    assert first_dark == edge - 1
    # ... and ends s / tan(E) further on
    first_lit = first_dark + int(np.argmin(dark[first_dark:]))
    assert np.all(dark[first_dark:first_lit])
    assert abs((first_lit - first_dark) - length_px) <= SHADOW_TOL_PX
    # every row alike (the step is straight)
    np.testing.assert_array_equal(img[:, :, 0], np.broadcast_to(row, (H, W)))
    # without cast shadows only the step's own (attached) edge pixels are dark
    img_ns = render_relit(h, PITCH, 1.0, 180.0, el, ambient=ambient, shadows=False)
    assert np.sum(img_ns[H // 2, :, 0] < ambient + 1e-4) <= 2
    # a lower light throws a longer shadow
    img_low = render_relit(h, PITCH, 1.0, 180.0, el / 2, ambient=ambient)
    assert np.sum(img_low[H // 2, :, 0] < ambient + 1e-4) > np.sum(dark) + 10


def test_raking_preset_and_errors():
    h = _step(16, 48, 10, 0.1)
    np.testing.assert_array_equal(
        render_raking(h, PITCH, 0.7, 180.0),
        render_relit(h, PITCH, 0.7, 180.0, RAKING_ELEVATION_DEG),
    )
    assert 10.0 <= RAKING_ELEVATION_DEG <= 15.0
    with pytest.raises(ValueError, match="elevation"):
        render_relit(h, PITCH, 1.0, 0.0, 0.0)
    with pytest.raises(ValueError, match="ambient"):
        render_relit(h, PITCH, 1.0, 0.0, 30.0, ambient=1.5)
    with pytest.raises(ValueError, match="albedo_or_rgb"):
        render_relit(h, PITCH, np.ones((3, 3)), 0.0, 30.0)
    with pytest.raises(ValueError, match="normals"):
        render_relit(h, PITCH, 1.0, 0.0, 30.0, normals=np.ones((16, 48)))
    with pytest.raises(ValueError, match="pitch"):
        render_relit(h, 0.0, 1.0, 0.0, 30.0)


def test_png_helpers():
    img = np.array([[[0.0, 0.5, 1.0], [2.0, -1.0, np.nan]]], dtype=np.float32)
    p16 = to_png16(img)
    assert p16.dtype == np.uint16
    np.testing.assert_array_equal(p16, [[[0, 32768, 65535], [65535, 0, 0]]])
    p8 = to_png8(img)
    assert p8.dtype == np.uint8
    np.testing.assert_array_equal(p8[0, 0], [0, 188, 255])  # sRGB(0.5) = 0.735
    np.testing.assert_array_equal(to_png8(img, srgb=False)[0, 0], [0, 128, 255])
