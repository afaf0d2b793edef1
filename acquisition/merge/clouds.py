"""One face of an object as a point cloud: a reconstruction folder in mm, with normals,
colours and per-point confidence.

Points are the pixel centres of ``height.tif`` in the scan frame of CONVENTIONS.md (x = +column,
y = −row, z toward the camera, the optical axis at the image centre, mm), the same grid the
simulator renders on (:func:`acquisition.simulator.targets.pixel_grid`).  Kept: pixels in
``mask.png`` with a finite height above the stage (``min_height_mm``), not on a silhouette
(``erode_px`` pixels away from any dropped pixel) and seen at less than ``max_grazing_deg``
from the view direction.  The confidence of a point is ``cos²(grazing) / (σ² + σ_0²)``, σ
the structured-light uncertainty of the pixel (``sl_uncertainty.tif``) where the folder has
one: a steep or noisy view of a region counts less than a frontal, sharp one.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import ReliefscanError
from ..scan.imageio import read_image

HEIGHT_FILE = "height.tif"
SIGMA_FLOOR_MM = 0.002
"""σ_0: uncertainty added to every pixel's (a perfect pixel is not infinitely certain)."""


@dataclass
class FaceCloud:
    """A face's points (scan frame, mm) and what the merge needs of them."""

    source: str
    """The reconstruction folder the face was read from."""
    points: np.ndarray
    """(N, 3) float64 mm, scan frame."""
    normals: np.ndarray
    """(N, 3) float64 unit outward normals."""
    colors: np.ndarray
    """(N, 3) float64 linear RGB in [0, 1]."""
    weights: np.ndarray
    """(N,) float64 confidence (see the module notes)."""
    pitch_mm: float
    center_mm: np.ndarray
    """Object centre guess in the scan frame: the silhouette's bounding-box centre in x, y and
    half the top height in z (the object rests on the stage, z = 0)."""
    grid: np.ndarray | None = None
    """(H, W) height map of the kept pixels (NaN elsewhere), scan frame: the face's surface
    for projective correspondences (:mod:`.refine`)."""
    grid_normals: np.ndarray | None = None
    """(H, W, 3) normals on ``grid``."""
    grid_inv_var: np.ndarray | None = None
    """(H, W) ``1 / (σ² + σ_0²)`` on ``grid`` (0 where ``grid`` is NaN): the weights without
    their grazing-angle factor, which :func:`.surface.project_to_faces` takes from the model."""

    def __len__(self) -> int:
        return len(self.points)

    def transformed(self, m: np.ndarray) -> "FaceCloud":
        """This face moved by the 4 x 4 rigid transform ``m``."""
        r, t = m[:3, :3], m[:3, 3]
        return FaceCloud(
            self.source,
            self.points @ r.T + t,
            self.normals @ r.T,
            self.colors,
            self.weights,
            self.pitch_mm,
            r @ self.center_mm + t,
        )  # no grid: moved


def _erode(mask: np.ndarray, px: int) -> np.ndarray:
    if px <= 0:
        return mask
    import cv2

    k = np.ones((2 * px + 1, 2 * px + 1), np.uint8)
    return cv2.erode(mask.astype(np.uint8), k, borderValue=0).astype(bool)


def heightmap_cloud(
    height: np.ndarray,
    pitch_mm: float,
    *,
    normals: np.ndarray | None = None,
    colors: np.ndarray | None = None,
    mask: np.ndarray | None = None,
    sigma_mm: np.ndarray | None = None,
    source: str = "",
    min_height_mm: float = 0.3,
    max_grazing_deg: float = 75.0,
    erode_px: int = 2,
) -> FaceCloud:
    """A height map (mm, NaN holes) on the scan grid as a :class:`FaceCloud`.

    ``normals`` default to the height's central differences; ``colors`` to mid grey.
    """
    h = np.asarray(height, dtype=np.float64)
    if h.ndim != 2:
        raise ReliefscanError(f"{source}: height map must be 2-D, got shape {h.shape}")
    H, W = h.shape
    seen = np.isfinite(h) & (np.nan_to_num(h, nan=-1.0) > min_height_mm)
    if mask is not None:
        seen &= mask
    if not seen.any():
        raise ReliefscanError(
            f"{source}: no valid pixel above the stage (min_height_mm {min_height_mm})"
        )
    rows, cols = np.nonzero(seen)
    x = (cols + 0.5 - W / 2.0) * pitch_mm
    y = (H / 2.0 - rows - 0.5) * pitch_mm
    center = np.array([(x.min() + x.max()) / 2, (y.min() + y.max()) / 2, np.nanmax(h[seen]) / 2])
    if normals is None:
        hz = np.where(np.isfinite(h), h, 0.0)
        gy, gx = np.gradient(hz, pitch_mm)
        n = np.stack([-gx, gy, np.ones_like(hz)], -1)  # rows run toward −y
        normals = n / np.linalg.norm(n, axis=-1, keepdims=True)
    n = np.asarray(normals, dtype=np.float64)
    keep = _erode(seen, erode_px) & (n[..., 2] >= np.cos(np.radians(max_grazing_deg)))
    if not keep.any():
        raise ReliefscanError(f"{source}: every pixel is on a silhouette or too steep")
    rows, cols = np.nonzero(keep)
    pts = np.stack(
        [(cols + 0.5 - W / 2.0) * pitch_mm, (H / 2.0 - rows - 0.5) * pitch_mm, h[rows, cols]], -1
    )
    nn = n[rows, cols]
    nn = nn / np.linalg.norm(nn, axis=1, keepdims=True)
    col = (
        np.asarray(colors, dtype=np.float64)[rows, cols]
        if colors is not None
        else np.full((len(rows), 3), 0.5)
    )
    s = (
        np.zeros(len(rows))
        if sigma_mm is None
        else np.nan_to_num(np.asarray(sigma_mm, dtype=np.float64)[rows, cols], nan=1.0)
    )
    w = nn[:, 2] ** 2 / (s**2 + SIGMA_FLOOR_MM**2)
    grid = np.where(keep, h, np.nan)
    gw = np.zeros(h.shape)
    gw[rows, cols] = 1.0 / (s**2 + SIGMA_FLOOR_MM**2)
    return FaceCloud(
        source,
        pts,
        nn,
        np.clip(col, 0, 1),
        w,
        float(pitch_mm),
        center,
        grid,
        n.astype(np.float64),
        gw,
    )


def load_face(folder: str | Path, **options) -> FaceCloud:
    """A reconstruction folder (``reliefscan reconstruct`` OUT, or a simulated scan's
    ``truth/``) as a :class:`FaceCloud`; ``options`` as for :func:`heightmap_cloud`."""
    import tifffile

    from ..export.outputs import decode_normals, read_height

    folder = Path(folder)
    height, pitch, result = read_height(folder)
    height = height.astype(np.float64)

    def same(img, name):
        if img.shape[:2] != height.shape:
            raise ReliefscanError(
                f"{folder / name}: {img.shape[1]}x{img.shape[0]} pixels, but "
                f"{HEIGHT_FILE} has {height.shape[1]}x{height.shape[0]}"
            )
        return img

    mask = (
        same(read_image(folder / "mask.png"), "mask.png") > 0
        if (folder / "mask.png").is_file()
        else None
    )
    normals = None
    if (folder / "normals.png").is_file():
        n, valid = decode_normals(same(read_image(folder / "normals.png"), "normals.png"))
        normals = np.where(valid[..., None], n, np.array([0.0, 0.0, 1.0]))
        mask = valid if mask is None else mask & valid
    colors = None
    for name in ("color.png", "albedo.png"):
        if (folder / name).is_file():
            c = same(read_image(folder / name), name).astype(np.float64)
            c = c / (65535.0 if c.max() > 255 else 255.0)
            colors = c if c.ndim == 3 else np.repeat(c[..., None], 3, -1)
            colors = colors / max(float(np.percentile(colors, 99.5)), 1e-6)
            break
    sigma = None
    if (folder / "sl_uncertainty.tif").is_file():
        sigma = same(tifffile.imread(folder / "sl_uncertainty.tif"), "sl_uncertainty.tif")
    return heightmap_cloud(
        height,
        pitch,
        normals=normals,
        colors=colors,
        mask=mask,
        sigma_mm=sigma,
        source=str(folder),
        **options,
    )
