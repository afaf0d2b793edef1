"""Six-direction render of a closed model (issue 21): obverse, reverse and the four edges.

Each view turns the model by the named pose of that face (:mod:`.poses`: the face toward
the camera) and z-buffers it orthographically (:func:`acquisition.raster.rasterize`); a
pixel is shaded Lambertian under a light from the upper left, in the vertex colours
interpolated over the visible triangle.  The six tiles are laid out as the unfolded tablet
(reverse below obverse, the edges beside) with their names, on one PNG.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..raster import face_normals, rasterize
from ..scan.imageio import write_png
from .poses import named_rotation

LAYOUT = (
    ("top-edge", 0, 1),
    ("left-edge", 1, 0),
    ("obverse", 1, 1),
    ("right-edge", 1, 2),
    ("bottom-edge", 2, 1),
    ("reverse", 3, 1),
)
"""(face, grid row, grid column) of the unfolded layout."""

LIGHT = np.array([-1.0, 1.0, 1.5]) / np.linalg.norm([-1.0, 1.0, 1.5])


def render_view(vertices, faces, colors, rotation, pitch_mm: float, size: int) -> np.ndarray:
    """(size, size, 3) float RGB in [0, 1] of the model seen along −z after ``rotation``."""
    v = np.asarray(vertices, np.float64) @ np.asarray(rotation).T
    v[:, :2] -= 0.5 * (v[:, :2].min(0) + v[:, :2].max(0))
    ras = rasterize(v, faces, (size, size), pitch_mm)
    img = np.ones((size, size, 3))
    hit = ras.face >= 0
    if hit.any():
        n = face_normals(v, faces)[ras.face[hit]]
        shade = 0.15 + 0.85 * np.clip(n @ LIGHT, 0, 1)
        tri = np.asarray(faces)[ras.face[hit]]
        c = np.asarray(colors, np.float64)
        b = ras.bary[hit]
        col = c[tri[:, 0]] * b[:, :1] + c[tri[:, 1]] * b[:, 1:2] + c[tri[:, 2]] * b[:, 2:]
        img[hit] = np.clip(col * shade[:, None], 0, 1)
    return img


def six_views(vertices, faces, colors, tile: int = 320) -> np.ndarray:
    """The unfolded six-view image (uint8 RGB)."""
    import cv2

    v = np.asarray(vertices, np.float64)
    extent = float(np.max(v.max(0) - v.min(0))) * 1.05
    pitch = extent / tile
    out = np.ones((4 * tile, 3 * tile, 3))
    for name, r, c in LAYOUT:
        out[r * tile : (r + 1) * tile, c * tile : (c + 1) * tile] = render_view(
            v, faces, colors, named_rotation(name), pitch, tile
        )
    img = np.round(255 * out ** (1 / 2.2)).astype(np.uint8)
    for name, r, c in LAYOUT:
        cv2.putText(
            img,
            name,
            (c * tile + 6, r * tile + 18),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.5,
            (40, 40, 40),
            1,
            cv2.LINE_AA,
        )
    return img


def write_six_views(path: str | Path, vertices, faces, colors, tile: int = 320) -> Path:
    """Write :func:`six_views` as a PNG (atomically)."""
    write_png(Path(path), six_views(vertices, faces, colors, tile))
    return Path(path)
