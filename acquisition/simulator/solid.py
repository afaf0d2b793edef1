"""A closed simulated tablet (issue 21): every face, the edges included, carries wedges.

The solid is a superellipsoid ``|x/a|^p + |y/b|^p + |z/c|^p <= 1`` (a pillow: flat faces,
rounded transitions) cut by wedge impressions on each of its six faces.  Its frame (the
*object frame*, mm) has the obverse toward +z, the right edge toward +x, the top edge toward
+y.  Face ``f`` has an outward axis ``e_f`` and in-face axes ``e_u, e_v`` (``e_u × e_v =
e_f``); a wedge of that face with depth ``d(u, v)`` lowers the surface by ``d`` along
``−e_f``: the cut surface is ``p·e_f = H_f(u, v) − d(u, v)`` exactly, where ``H_f`` is the
superellipsoid's extent along ``e_f``.

The mesh is a "cube sphere": the lattice of a box's surface mapped radially (in the
p-norm) onto the superellipsoid, then displaced by the cuts, so each face's wedges lie on
one lattice patch.  A *pose* puts the solid on the stage (``p_scan = R p_object + t``); the
camera looks straight down, so the visible surface is a height field: :func:`posed_surface`
z-buffers the posed mesh on the scan's pixel grid into a :class:`~.targets.Surface`, which
the simulated rig renders like any built-in target.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..merge.poses import FACES, POSES, Pose, face_axes, named_rotation, rotation_xyz  # noqa: F401
from ..raster import face_normals, rasterize
from .targets import Surface, Wedge, _size


def _wave_noise3(
    p: np.ndarray, rng: np.random.Generator, n_waves: int, lam_min: float, lam_max: float
) -> np.ndarray:
    """Smooth solid noise (a sum of random 3D plane waves), unit RMS, at points (N, 3)."""
    lams = np.exp(rng.uniform(np.log(lam_min), np.log(lam_max), n_waves))
    dirs = rng.normal(size=(n_waves, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    phases = rng.uniform(0, 2 * np.pi, n_waves)
    out = np.zeros(len(p))
    for lam, d, ph in zip(lams, dirs, phases):
        out += (lam / lam_max) ** 0.5 * np.cos(2 * np.pi * (p @ d) / lam + ph)
    return out / np.sqrt(0.5 * np.sum(lams / lam_max))


def face_wedges(
    half_u: float,
    half_v: float,
    rng: np.random.Generator,
    fill_u: float = 0.72,
    fill_v: float = 0.6,
) -> list[Wedge]:
    """Lines of wedges (depth 0.1-0.5 mm) in a face's (u, v) plane, inside
    ``|u| < fill_u half_u`` and ``|v| < fill_v half_v`` (the flat part of the face)."""
    wedges: list[Wedge] = []
    span_v = fill_v * half_v
    n_lines = max(1, int(2 * span_v / 2.6) + 1)
    lines = [0.0] if n_lines == 1 else list(np.linspace(span_v - 0.6, -span_v + 0.6, n_lines))
    for lv in lines:
        upos, end = -fill_u * half_u, fill_u * half_u
        while True:
            kind = rng.choice(["h", "v", "d"], p=[0.5, 0.3, 0.2])
            width = float(rng.uniform(0.8, 1.1))
            depth = float(rng.uniform(0.1, 0.5))
            if kind == "h":
                ang, length, head = 0.0, float(rng.uniform(1.4, 2.2)), (upos + 0.25 * width, lv)
                run = length + 0.25 * width
            elif kind == "v":
                length = float(min(rng.uniform(1.2, 1.8), 2 * span_v if n_lines == 1 else 1.8))
                ang, head = -np.pi / 2, (upos + 0.5 * width, lv + 0.5 * length)
                run = width
            else:
                length = float(rng.uniform(1.0, 1.5))
                ang, head = -np.pi / 4, (upos + 0.3 * width, lv + 0.35 * length)
                run = 0.71 * length + 0.5 * width
            if upos + run > end:
                break
            wedges.append(Wedge(float(head[0]), float(head[1]), float(ang), length, width, depth))
            upos += run + float(rng.uniform(0.35, 0.7))
    return wedges


@dataclass(frozen=True)
class TabletSolid:
    """The closed tablet: superellipsoid half-axes, exponent, wedges per face, texture seed."""

    size_mm: tuple[float, float, float] = (24.0, 16.0, 8.0)
    """Full extents along x (width), y (height), z (thickness), mm."""
    exponent: float = 4.0
    """Superellipsoid exponent p (2: an ellipsoid; larger: boxier)."""
    seed: int = 7
    wedges: dict = field(default_factory=dict)
    """face name → list of Wedge in that face's (u, v) coordinates."""

    @property
    def half(self) -> np.ndarray:
        return np.asarray(self.size_mm, dtype=np.float64) / 2.0

    def extent(self, name: str, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """H_f(u, v): the uncut surface's extent along e_f (NaN off the face's shadow)."""
        ef, eu, ev = face_axes(name)
        a = self.half
        p = self.exponent
        au, av, af = abs(eu @ a), abs(ev @ a), abs(ef @ a)
        rest = 1.0 - np.abs(u / au) ** p - np.abs(v / av) ** p
        with np.errstate(invalid="ignore"):
            return np.where(rest >= 0, af * np.abs(rest) ** (1.0 / p), np.nan)

    def cut_depth(self, name: str, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Depth of the wedge cuts of face ``name`` at (u, v), mm (0 outside every wedge)."""
        u = np.asarray(u, dtype=np.float64)
        v = np.asarray(v, dtype=np.float64)
        d = np.zeros(u.shape)
        for w in self.wedges.get(name, ()):
            reach = w.length + w.width
            near = (np.abs(u - w.x) <= reach) & (np.abs(v - w.y) <= reach)
            if near.any():
                d[near] = np.maximum(d[near], w.depth_at(u[near], v[near]))
        return d

    def info(self) -> dict:
        return {
            "kind": "tablet-solid",
            "size_mm": list(self.size_mm),
            "exponent": self.exponent,
            "seed": self.seed,
            "frame": "object frame: obverse +z, right edge +x, top edge +y",
            "wedges": {k: [w.__dict__ for w in ws] for k, ws in self.wedges.items()},
        }

    @staticmethod
    def from_info(d: dict) -> "TabletSolid":
        wedges = {k: [Wedge(**w) for w in ws] for k, ws in d["wedges"].items()}
        return TabletSolid(
            tuple(float(v) for v in d["size_mm"]), float(d["exponent"]), int(d["seed"]), wedges
        )

    # --- the mesh ------------------------------------------------------------------
    def mesh(self, spacing_mm: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Triangle mesh of the cut solid, outward-oriented, in the object frame.

        Returns (vertices (N, 3) float64 mm, faces (F, 3) int64, patch (N,) int8: the face
        index in ``FACES`` order whose lattice patch holds the vertex, −1 on patch seams).
        Vertex spacing is at most ``spacing_mm`` on the faces (finer toward the corners).
        """
        a = self.half
        n = np.maximum(2, np.ceil(2 * a / spacing_mm).astype(np.int64))
        quads = []
        lattice = []
        for axis in range(3):
            o1, o2 = [k for k in range(3) if k != axis]
            for side in (0, n[axis]):
                i1, i2 = np.meshgrid(np.arange(n[o1] + 1), np.arange(n[o2] + 1), indexing="ij")
                pts = np.zeros(i1.shape + (3,), np.int64)
                pts[..., axis] = side
                pts[..., o1] = i1
                pts[..., o2] = i2
                lattice.append(pts.reshape(-1, 3))
                g = np.arange(i1.size).reshape(i1.shape)
                q = np.stack([g[:-1, :-1], g[1:, :-1], g[1:, 1:], g[:-1, 1:]], -1).reshape(-1, 4)
                # (o1, o2, axis) right-handed? then (+o1, +o2) winds toward +axis
                rh = (o1, o2, axis) in ((0, 1, 2), (1, 2, 0), (2, 0, 1))
                outward = (side > 0) == rh
                quads.append((q if outward else q[:, ::-1], len(lattice) - 1))
        allpts = np.concatenate(lattice)
        uniq, inverse = np.unique(allpts, axis=0, return_inverse=True)
        inverse = inverse.reshape(-1)
        offsets = np.cumsum([0] + [len(p) for p in lattice])
        tris = []
        for q, li in quads:
            g = inverse[q + offsets[li]]
            tris.append(np.concatenate([g[:, [0, 1, 2]], g[:, [0, 2, 3]]]))
        faces = np.concatenate(tris)
        qc = 2.0 * uniq / n - 1.0  # cube coordinates in [-1, 1]
        norm = np.sum(np.abs(qc) ** self.exponent, axis=1) ** (1.0 / self.exponent)
        verts = qc * a / norm[:, None]
        # which face's patch: the cube face the lattice point lies on (seams: -1)
        on = np.abs(qc) >= 1.0 - 1e-12
        patch = np.full(len(uniq), -1, np.int8)
        single = on.sum(1) == 1
        for k, name in enumerate(FACES):
            ef, eu, ev = face_axes(name)
            axis = int(np.argmax(np.abs(ef)))
            sel = single & on[:, axis] & (np.sign(qc[:, axis]) == ef[axis])
            patch[sel] = k
            if not self.wedges.get(name):
                continue
            idx = np.nonzero(sel)[0]
            d = self.cut_depth(name, verts[idx] @ eu, verts[idx] @ ev)
            cut = d > 0
            verts[idx[cut]] -= d[cut, None] * ef
        return verts, faces, patch

    def albedo_tint(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Clay reflectance ρ_L and RGB tint at object-frame points (N, 3)."""
        rng = np.random.default_rng(self.seed + 1000)
        tex = _wave_noise3(p, rng, 60, 0.08, 4.0)
        warm = _wave_noise3(p, rng, 20, 1.0, 8.0)
        albedo = np.clip(0.52 * (1.0 + 0.12 * tex), 0.2, 0.9)
        tint = np.stack([1.18 + 0.05 * warm, np.full_like(warm, 0.98), 0.80 - 0.05 * warm], -1)
        return albedo, tint


def make_solid(seed: int = 7, size_mm=(24.0, 16.0, 8.0), exponent: float = 4.0) -> TabletSolid:
    """The tablet solid with wedges on all six faces (deterministic in ``seed``)."""
    rng = np.random.default_rng(seed)
    half = np.asarray(size_mm, dtype=np.float64) / 2.0
    wedges = {}
    for name in FACES:
        ef, eu, ev = face_axes(name)
        wedges[name] = face_wedges(abs(eu @ half), abs(ev @ half), rng)
    return TabletSolid(tuple(float(v) for v in size_mm), float(exponent), int(seed), wedges)


def place(vertices: np.ndarray, rotation: np.ndarray, offset_mm=(0.0, 0.0), name: str = "") -> Pose:
    """The pose that rests rotated ``vertices`` on the stage (lowest point at z = 0), centred
    on the optical axis (its bounding box), then moved by ``offset_mm`` (x, y)."""
    r = np.asarray(rotation, dtype=np.float64)
    p = vertices @ r.T
    lo, hi = p.min(0), p.max(0)
    t = np.array([-(lo[0] + hi[0]) / 2 + offset_mm[0], -(lo[1] + hi[1]) / 2 + offset_mm[1], -lo[2]])
    return Pose(r, t, name)


def posed_surface(
    solid: TabletSolid,
    pose: Pose,
    pitch_mm: float,
    *,
    margin_mm: float = 2.0,
    shape: tuple[int, int] | None = None,
    mesh=None,
    background_reflectance: float = 1.0,
) -> Surface:
    """The height field the camera sees of the posed solid, as a simulator target.

    ``mesh``: (vertices, faces, patch) of ``solid.mesh`` (default: spacing pitch / 2).
    """
    verts, faces, _ = mesh if mesh is not None else solid.mesh(pitch_mm / 2.0)
    world = pose.apply(verts)
    if shape is None:
        ext = np.abs(world[:, :2]).max(0) * 2.0
        shape = _size((ext[1] + 2 * margin_mm, ext[0] + 2 * margin_mm), pitch_mm)
    H, W = shape
    ras = rasterize(world, faces, (H, W), pitch_mm)
    hit = ras.face >= 0
    height = np.where(hit, np.maximum(ras.z, 0.0), 0.0)
    normals = np.zeros((H, W, 3))
    normals[..., 2] = 1.0
    fn = face_normals(world, faces)
    n_hit = fn[ras.face[hit]]
    n_hit[:, 2] = np.maximum(n_hit[:, 2], 1e-3)  # a visible facet faces the camera
    normals[hit] = n_hit / np.linalg.norm(n_hit, axis=1, keepdims=True)
    obj = hit & (height > 1e-6)
    # the object-frame point of every visible pixel: barycentric mix of its triangle's corners
    tri = faces[ras.face[obj]]
    b = ras.bary[obj]
    p_obj = verts[tri[:, 0]] * b[:, :1] + verts[tri[:, 1]] * b[:, 1:2] + verts[tri[:, 2]] * b[:, 2:]
    alb, tin = solid.albedo_tint(p_obj)
    albedo = np.full((H, W), background_reflectance)
    tint = np.ones((H, W, 3))
    albedo[obj] = alb
    tint[obj] = tin
    rho_s = np.where(obj, 0.03, 0.0)
    info = {**solid.info(), "pose": pose.to_dict()}
    return Surface.of_maps(
        "tablet-solid",
        height,
        normals,
        albedo,
        tint,
        rho_s,
        0.35,
        obj,
        info,
    )
