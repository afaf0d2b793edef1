"""Photo folders for the tests: a Lambertian sphere (albedo 0.8) rendered under given lights,
written in the DiLiGenT layout (``filenames.txt``, ``light_directions.txt``, ``mask.png``) or
with an RTI ``.lp`` light file."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from acquisition.scan.imageio import write_png

#: Six lights 19-31° off the view axis, all around it (the photo tests' and the hostile CLI tests')
LIGHTS = [
    (0.3, 0.1, 0.9),
    (-0.3, 0.2, 0.9),
    (0.05, -0.4, 0.9),
    (0.4, -0.3, 0.85),
    (-0.2, -0.3, 0.9),
    (0.0, 0.45, 0.88),
]


def sphere_frame(H: int, W: int, *, span: float = 2.4, max_r2: float = 1.0):
    """A unit sphere seen from above in an (H, W) frame.

    Parameters
    ----------
    H, W : int
        The frame's rows and columns.
    span : float
        The frame's half-width (and half-height) is ``2 / span`` sphere radii: 2.4 leaves a
        thin margin.
    max_r2 : float
        The mask keeps the pixels with x² + y² below this (1: the whole sphere; 0.8 stops at
        tilts of 63°).

    Returns
    -------
    x, y : numpy.ndarray
        (H, W) pixel centres in sphere radii (x right, y up).
    normals : numpy.ndarray
        (H, W, 3) unit normals, +z outside the mask.
    inside : numpy.ndarray
        (H, W) bool mask.
    """
    yy, xx = np.mgrid[0:H, 0:W]
    x = (xx + 0.5 - W / 2) / (W / span)
    y = -(yy + 0.5 - H / 2) / (H / span)
    r2 = x * x + y * y
    inside = r2 < max_r2
    n = np.zeros((H, W, 3))
    n[..., 2] = 1
    n[inside] = np.stack([x[inside], y[inside], np.sqrt(1 - r2[inside])], -1)
    return x, y, n, inside


def sphere_normals(H: int = 32, W: int = 32) -> tuple[np.ndarray, np.ndarray]:
    """(H, W, 3) normals of a sphere filling most of the frame (+z outside it), its mask."""
    _, _, n, inside = sphere_frame(H, W)
    return n, inside


def write_photo_set(
    folder: Path,
    lights,
    *,
    lp: bool = False,
    bits: int = 16,
    color: bool = True,
    ext: str = ".png",
    size: int = 32,
) -> tuple[np.ndarray, np.ndarray]:
    """Render the sphere under ``lights`` into ``folder``; returns its normals and mask."""
    n, inside = sphere_normals(size, size)
    folder.mkdir(parents=True, exist_ok=True)
    full = 2**bits - 1
    names = []
    for k, L in enumerate(lights):
        L = np.asarray(L, float) / np.linalg.norm(L)
        img = np.round(np.clip(0.8 * n @ L, 0, 1) * full).astype(
            np.uint16 if bits == 16 else np.uint8
        )
        if color:
            img = np.stack([img] * 3, -1)
        name = f"img_{k:03d}{ext}"
        if ext == ".png":
            write_png(folder / name, img)
        else:
            import cv2

            ok, buf = cv2.imencode(ext, img)
            assert ok
            (folder / name).write_bytes(buf.tobytes())
        names.append(name)
    write_png(folder / "mask.png", np.where(inside, 255, 0).astype(np.uint8))
    if lp:
        lines = [str(len(lights))] + [f"{nm} {L[0]} {L[1]} {L[2]}" for nm, L in zip(names, lights)]
        (folder / "lights.lp").write_text("\n".join(lines) + "\n")
    else:
        (folder / "filenames.txt").write_text("\n".join(names) + "\n")
        (folder / "light_directions.txt").write_text(
            "\n".join(" ".join(str(v) for v in L) for L in lights) + "\n"
        )
    return n, inside
