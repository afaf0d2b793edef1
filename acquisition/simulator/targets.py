"""Built-in simulated targets: analytic height fields with normals and reflectance.

Every target is a surface z = h(x, y) over the background plane z = 0 in the
frame of CONVENTIONS.md (x = +column, y = −row, z toward the camera, mm), sampled
at pixel centres.  Normals come from the analytic surface (spheres) or from
central differences of the analytic height function with a step far below
the pixel pitch (tablet), never from the pixel grid.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

TARGETS = ("mouseball", "ballbearing", "flat", "tablet")


@dataclass(frozen=True)
class Surface:
    """A target sampled on the camera grid.  All arrays are (H, W[, 3])."""

    name: str
    height: np.ndarray  # (H, W) float32, mm above the reference plane
    normals: np.ndarray  # (H, W, 3) float32 unit normals
    albedo: np.ndarray  # (H, W) float32 Lambertian coefficient ρ_L (white light)
    tint: np.ndarray  # (H, W, 3) float32 RGB reflectance = albedo * tint
    rho_s: np.ndarray  # (H, W) float32 Ward specular coefficient ρ_s
    beta: float  # Ward lobe width β (one per scene)
    object_mask: np.ndarray  # (H, W) bool: the target itself (not the background)
    info: dict = field(default_factory=dict)  # analytic description for evaluation

    @classmethod
    def of_maps(cls, name, height, normals, albedo, tint, rho_s, beta, object_mask, info):
        """A Surface of maps in any float type, stored as the float32 the fields hold.

        Parameters
        ----------
        name : str
            The target's name.
        height, normals, albedo, tint, rho_s : numpy.ndarray
            The maps of the fields of the same names, cast to float32.
        beta : float
            The Ward lobe width.
        object_mask : numpy.ndarray
            (H, W) bool: the target itself.
        info : dict
            The analytic description.

        Returns
        -------
        Surface
        """
        f32 = np.float32
        return cls(
            name,
            height.astype(f32),
            normals.astype(f32),
            albedo.astype(f32),
            tint.astype(f32),
            rho_s.astype(f32),
            beta,
            object_mask,
            info,
        )


def pixel_grid(height: int, width: int, pitch: float) -> tuple[np.ndarray, np.ndarray]:
    """World x, y (mm) of pixel centres; the optical axis is the image centre."""
    rows = np.arange(height, dtype=np.float64)
    cols = np.arange(width, dtype=np.float64)
    x = (cols + 0.5 - width / 2.0) * pitch
    y = (height / 2.0 - rows - 0.5) * pitch
    return np.meshgrid(x, y)  # each (H, W)


def _size(
    extent_mm: tuple[float, float], pitch: float, shape: tuple[int, int] | None = None
) -> tuple[int, int]:
    """(H, W) for a field of view (height_mm, width_mm); even sizes.  An explicit camera
    ``shape`` (rows, columns) wins."""
    if shape is not None:
        H, W = (int(v) for v in shape)
        if H < 8 or W < 8:
            raise ValueError(f"image shape {shape}: expected at least 8 x 8 pixels")
        return H, W
    h = int(np.ceil(extent_mm[0] / pitch / 2.0)) * 2
    w = int(np.ceil(extent_mm[1] / pitch / 2.0)) * 2
    return max(h, 8), max(w, 8)


def _normals_from_gradient(hx: np.ndarray, hy: np.ndarray) -> np.ndarray:
    n = np.stack([-hx, -hy, np.ones_like(hx)], axis=-1)
    return n / np.linalg.norm(n, axis=-1, keepdims=True)


def _background(shape, reflectance: float):
    H, W = shape
    albedo = np.full(shape, reflectance, dtype=np.float64)
    tint = np.ones((H, W, 3), dtype=np.float64)
    return albedo, tint


def sphere(
    name: str,
    diameter_mm: float,
    pitch: float,
    albedo: float,
    rho_s: float,
    beta: float,
    background_reflectance: float,
    tint=(1.0, 1.0, 1.0),
    margin_mm: float = 2.0,
    shape: tuple[int, int] | None = None,
) -> Surface:
    """A sphere resting on the background plane (centre at height R)."""
    R = diameter_mm / 2.0
    H, W = _size((diameter_mm + 2 * margin_mm,) * 2, pitch, shape)
    x, y = pixel_grid(H, W, pitch)
    r2 = x * x + y * y
    inside = r2 < R * R
    zc = np.sqrt(np.clip(R * R - r2, 0.0, None))
    height = np.where(inside, R + zc, 0.0)
    normals = np.zeros((H, W, 3))
    normals[..., 2] = 1.0
    normals[inside] = np.stack([x[inside], y[inside], zc[inside]], axis=-1) / R
    alb, tin = _background((H, W), background_reflectance)
    alb[inside] = albedo
    tin[inside] = np.asarray(tint, dtype=np.float64)
    rs = np.where(inside, rho_s, 0.0)
    info = {
        "kind": "sphere",
        "diameter_mm": diameter_mm,
        "center_mm": [0.0, 0.0, R],
        "center_px": [H / 2.0 - 0.5, W / 2.0 - 0.5],
        "radius_px": R / pitch,
    }
    return Surface.of_maps(
        name,
        height,
        normals,
        alb,
        tin,
        rs,
        float(beta),
        inside,
        info,
    )


def flat_block(
    pitch: float,
    height_mm: float = 1.0,
    side_mm: float = 6.0,
    albedo: float = 0.6,
    background_reflectance: float = 1.0,
    margin_mm: float = 2.0,
    shape: tuple[int, int] | None = None,
) -> Surface:
    """A square block of known height on the background plane."""
    H, W = _size((side_mm + 2 * margin_mm,) * 2, pitch, shape)
    x, y = pixel_grid(H, W, pitch)
    inside = (np.abs(x) < side_mm / 2) & (np.abs(y) < side_mm / 2)
    height = np.where(inside, height_mm, 0.0)
    normals = np.zeros((H, W, 3))
    normals[..., 2] = 1.0
    alb, tin = _background((H, W), background_reflectance)
    alb[inside] = albedo
    tin[inside] = (1.02, 1.0, 0.97)
    info = {"kind": "block", "height_mm": height_mm, "side_mm": side_mm}
    return Surface.of_maps(
        "flat",
        height,
        normals,
        alb,
        tin,
        np.zeros((H, W), np.float32),
        0.2,
        inside,
        info,
    )


def plate(shape: tuple[int, int], height_mm: float, albedo: float) -> Surface:
    """A plate covering the whole field at a known height (phase-to-height calibration)."""
    H, W = shape
    normals = np.zeros((H, W, 3), np.float32)
    normals[..., 2] = 1.0
    return Surface(
        "calibration_plate",
        np.full(shape, height_mm, np.float32),
        normals,
        np.full(shape, albedo, np.float32),
        np.ones((H, W, 3), np.float32),
        np.zeros(shape, np.float32),
        0.2,
        np.ones(shape, bool),
        {"kind": "plate", "height_mm": height_mm},
    )


def background_plane(shape: tuple[int, int], reflectance: float) -> Surface:
    """The bare white background (reference plane z = 0)."""
    s = plate(shape, 0.0, reflectance)
    return Surface(
        "background",
        s.height,
        s.normals,
        s.albedo,
        s.tint,
        s.rho_s,
        s.beta,
        np.zeros(shape, bool),
        {"kind": "plane", "height_mm": 0.0},
    )


# --- tablet --------------------------------------------------------------------------


@dataclass(frozen=True)
class Wedge:
    """A stylus impression: planar-faced tapered V groove with a steep head."""

    x: float  # head position, mm
    y: float
    angle: float  # direction from head to tail, radians from +x toward +y
    length: float  # head to tail, mm
    width: float  # width at the head, mm
    depth: float  # depth at the head, mm

    def depth_at(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        c, s = np.cos(self.angle), np.sin(self.angle)
        u = (x - self.x) * c + (y - self.y) * s  # along the wedge
        t = -(x - self.x) * s + (y - self.y) * c  # across
        head = 0.25 * self.width  # horizontal run of the head wall
        along = np.minimum(self.depth * (1.0 - u / self.length), self.depth * (1.0 + u / head))
        d = along - 2.0 * self.depth * np.abs(t) / self.width
        return np.clip(d, 0.0, None)


def _wedge_window(w: Wedge, xx: np.ndarray, yy: np.ndarray) -> tuple[slice, slice]:
    """Row and column slices of a pixel grid (``pixel_grid`` layout: x along columns, y
    along rows) that cover the wedge's footprint, u in [−width/4, length], |t| <= width/2."""
    c, s = np.cos(w.angle), np.sin(w.angle)
    us = np.array([-0.25 * w.width, w.length])
    ts = np.array([-0.5 * w.width, 0.5 * w.width])
    px = w.x + us[:, None] * c - ts[None, :] * s
    py = w.y + us[:, None] * s + ts[None, :] * c
    pad = 1e-3
    xs, ys = xx[0, :], yy[:, 0]
    cols = np.nonzero((xs >= px.min() - pad) & (xs <= px.max() + pad))[0]
    rows = np.nonzero((ys >= py.min() - pad) & (ys <= py.max() + pad))[0]
    if cols.size == 0 or rows.size == 0:
        return slice(0, 0), slice(0, 0)
    return slice(rows[0], rows[-1] + 1), slice(cols[0], cols[-1] + 1)


def _wave_noise(x, y, rng, n_waves: int, lam_min: float, lam_max: float) -> np.ndarray:
    """Pitch-independent smooth noise: a sum of random plane waves, unit RMS."""
    out = np.zeros_like(x)
    lams = np.exp(rng.uniform(np.log(lam_min), np.log(lam_max), n_waves))
    for lam in lams:
        a = rng.uniform(0, 2 * np.pi)
        ph = rng.uniform(0, 2 * np.pi)
        amp = (lam / lam_max) ** 0.5  # more power at coarse scales, like clay
        out += amp * np.cos(2 * np.pi * (x * np.cos(a) + y * np.sin(a)) / lam + ph)
    return out / np.sqrt(0.5 * np.sum((lams / lam_max)))


def tablet_wedges(a: float, b: float, rng: np.random.Generator) -> list[Wedge]:
    """Lines of cuneiform-like wedges on the obverse, depths 0.1–0.5 mm."""
    wedges = []
    n_lines = max(2, int(2 * b / 2.6))
    line_y = np.linspace(b * 0.62, -b * 0.62, n_lines)
    for ly in line_y:
        half = a * np.sqrt(max(0.0, 1 - (ly / b) ** 4)) ** 0.5 * 0.72
        xpos = -half
        while xpos < half - 1.0:
            kind = rng.choice(["h", "v", "d"], p=[0.5, 0.3, 0.2])
            if kind == "h":
                ang, length, dx = 0.0, rng.uniform(1.4, 2.2), None
            elif kind == "v":
                ang, length, dx = -np.pi / 2, rng.uniform(1.2, 1.8), None
            else:
                ang, length, dx = -np.pi / 4, rng.uniform(1.0, 1.5), None
            width = rng.uniform(0.8, 1.1)
            depth = rng.uniform(0.1, 0.5)
            yy = ly + (0.6 if kind != "h" else 0.0)
            wedges.append(
                Wedge(float(xpos), float(yy), float(ang), float(length), float(width), float(depth))
            )
            xpos += (length if kind == "h" else width) + rng.uniform(0.35, 0.7)
            del dx
    return wedges


def tablet(
    pitch: float,
    seed: int = 7,
    size_mm=(24.0, 16.0),
    thickness_mm: float = 6.0,
    background_reflectance: float = 1.0,
    margin_mm: float = 2.0,
    shape: tuple[int, int] | None = None,
) -> Surface:
    """A pillow-shaped clay tablet with wedge impressions, clay texture and colour.

    ``size_mm`` is (width along x, height along y); the field is the tablet plus
    ``margin_mm`` on every side unless a camera ``shape`` (rows, columns) is given.
    """
    rng = np.random.default_rng(seed)
    a, b = size_mm[0] / 2.0, size_mm[1] / 2.0
    H, W = _size((size_mm[1] + 2 * margin_mm, size_mm[0] + 2 * margin_mm), pitch, shape)
    x, y = pixel_grid(H, W, pitch)
    wedges = tablet_wedges(a, b, rng)

    def height_fn(xx, yy):
        rho4 = (xx / a) ** 4 + (yy / b) ** 4
        base = thickness_mm * np.sqrt(np.clip(1.0 - rho4, 0.0, None))
        cut = np.zeros_like(xx)
        for w in wedges:  # each wedge only on its bounding box: it is zero outside
            rows, cols = _wedge_window(w, xx, yy)
            cut[rows, cols] = np.maximum(
                cut[rows, cols], w.depth_at(xx[rows, cols], yy[rows, cols])
            )
        inner = rho4 < 0.85**4
        return np.where(rho4 < 1.0, base - np.where(inner, cut, 0.0), 0.0), rho4 < 1.0

    h, inside = height_fn(x, y)
    eps = 1e-4 * pitch
    hx = (height_fn(x + eps, y)[0] - height_fn(x - eps, y)[0]) / (2 * eps)
    hy = (height_fn(x, y + eps)[0] - height_fn(x, y - eps)[0]) / (2 * eps)
    # at the rim the pillow meets the plane with a vertical wall; keep normals finite
    hx = np.clip(hx, -50, 50)
    hy = np.clip(hy, -50, 50)
    normals = _normals_from_gradient(hx, hy)
    normals[~inside] = (0.0, 0.0, 1.0)
    tex = _wave_noise(x, y, rng, 80, 0.08, 4.0)
    alb, tin = _background((H, W), background_reflectance)
    clay = np.clip(0.52 * (1.0 + 0.12 * tex), 0.2, 0.9)
    alb[inside] = clay[inside]
    warm = _wave_noise(x, y, rng, 30, 1.0, 8.0)
    tint = np.stack([1.18 + 0.05 * warm, 0.98 + 0.0 * warm, 0.80 - 0.05 * warm], axis=-1)
    tin[inside] = tint[inside]
    rho_s = np.where(inside, 0.03, 0.0)
    info = {
        "kind": "tablet",
        "size_mm": list(size_mm),
        "thickness_mm": thickness_mm,
        "wedges": [w.__dict__ for w in wedges],
        "seed": seed,
    }
    return Surface.of_maps(
        "tablet",
        h,
        normals,
        alb,
        tin,
        rho_s,
        0.35,
        inside,
        info,
    )


# the sphere targets: diameter (mm) and reflectance
_SPHERES = {
    "mouseball": dict(diameter_mm=22.7, albedo=0.85, rho_s=0.0, beta=0.2, tint=(1.0, 1.0, 1.0)),
    "ballbearing": dict(
        diameter_mm=12.7, albedo=0.22, rho_s=0.15, beta=0.25, tint=(0.95, 1.0, 1.05)
    ),
}


def make_target(
    name: str,
    pitch: float,
    background_reflectance: float = 1.0,
    seed: int = 7,
    shape: tuple[int, int] | None = None,
    tablet_size_mm: tuple[float, float] | None = None,
) -> Surface:
    """Build a named built-in target at the given pixel pitch (mm).

    ``shape``: camera (rows, columns), centred on the target (default: the target's own
    field with a 2 mm margin).  ``tablet_size_mm``: the tablet's (width, height) in mm
    (default 24 × 16).
    """
    if tablet_size_mm is not None and name != "tablet":
        raise ValueError(f"tablet_size_mm is for the tablet target, not {name!r}")
    if name in _SPHERES:
        return sphere(
            name,
            pitch=pitch,
            background_reflectance=background_reflectance,
            shape=shape,
            **_SPHERES[name],
        )
    if name == "flat":
        return flat_block(pitch, background_reflectance=background_reflectance, shape=shape)
    if name == "tablet":
        size = (
            tuple(float(v) for v in tablet_size_mm) if tablet_size_mm is not None else (24.0, 16.0)
        )
        if len(size) != 2 or min(size) <= 0:
            raise ValueError(f"tablet_size_mm {tablet_size_mm!r}: expected (width, height) > 0")
        return tablet(
            pitch,
            seed=seed,
            size_mm=size,
            background_reflectance=background_reflectance,
            shape=shape,
        )
    raise ValueError(f"unknown target {name!r}; expected one of {', '.join(TARGETS)}")
