"""Views and exports of a reconstruction output folder: relit renderings and meshes."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from kernels.relight import RAKING_ELEVATION_DEG, render_relit, to_png8, to_png16

from ..errors import ReliefscanError
from ..scan.imageio import read_image, write_png
from .outputs import ALBEDO_FILE, COLOR_FILE, HEIGHT_FILE, RESULT_FILE, flat_metadata, read_height


def _load(out: Path):
    height, pitch, result = read_height(out)
    if (out / COLOR_FILE).is_file():
        color = read_image(out / COLOR_FILE).astype(np.float32) / 65535.0
    else:
        color = read_image(out / ALBEDO_FILE).astype(np.float32) / 65535.0
    return height, pitch, color, result


def output_normals(out: Path, height: np.ndarray, pitch: float) -> np.ndarray:
    """The final surface's normals: ``normals.png`` of a fused output (the fusion's one-sided
    differences at creases and silhouettes), and the height's own normals where it has none
    (or when there is no normals.png) -- the normals ``reliefscan view`` shades with."""
    from kernels.relight import normals_from_height

    from .outputs import NORMALS_FILE, decode_normals

    n = normals_from_height(height, pitch).astype(np.float32)
    path = out / NORMALS_FILE
    if path.is_file():
        img = read_image(path)
        try:
            decoded, valid = decode_normals(img)
        except ValueError as e:
            raise ReliefscanError(f"{path}: {e}") from None
        if decoded.shape[:2] != height.shape:
            raise ReliefscanError(
                f"{path}: {decoded.shape[1]}x{decoded.shape[0]} pixels, but "
                f"{HEIGHT_FILE} has {height.shape[1]}x{height.shape[0]}"
            )
        n[valid] = decoded[valid]
    return n


def _inputs(out: Path) -> list:
    """The files of OUT that render and export read (a new file beside them is fine)."""
    from ..safety import Input

    return [
        Input(out / n, "reconstruction file")
        for n in (HEIGHT_FILE, RESULT_FILE, COLOR_FILE, ALBEDO_FILE, "normals.png")
        if (out / n).exists()
    ]


def render_output(
    out: str | Path,
    *,
    azimuth_deg: float = 0.0,
    elevation_deg: float = 45.0,
    raking: bool = False,
    ambient: float = 0.1,
    shadows: bool = True,
    png16: bool = False,
    output: str | Path | None = None,
) -> Path:
    """Render OUT's surface under a directional light; returns the PNG written."""
    from ..safety import check_file_output

    if raking:
        elevation_deg = RAKING_ELEVATION_DEG
    if not 0 < elevation_deg <= 90:
        raise ReliefscanError(f"--elevation {elevation_deg}: expected 0 < E <= 90 degrees")
    path = (
        Path(output) if output else Path(out) / f"render_az{azimuth_deg:g}_el{elevation_deg:g}.png"
    )
    check_file_output(path, _inputs(Path(out)), what="rendering file")  # before any work
    height, pitch, color, _ = _load(Path(out))
    img = render_relit(
        height,
        pitch,
        color,
        azimuth_deg,
        elevation_deg,
        shadows=shadows,
        ambient=ambient,
        normals=output_normals(Path(out), height, pitch),
    )
    write_png(path, to_png16(img) if png16 else to_png8(img))
    return path


def export_mesh(out: str | Path, mesh_path: str | Path, *, step: int = 1) -> Path:
    """Write OUT's surface as a mesh (format from the suffix)."""
    from .mesh import MESH_SUFFIXES, height_to_mesh, write_mesh

    mesh_path = Path(mesh_path)
    if mesh_path.suffix.lower() not in MESH_SUFFIXES:
        raise ReliefscanError(
            f"{mesh_path}: unknown mesh format; expected one of {', '.join(MESH_SUFFIXES)}"
        )
    if step < 1:
        raise ReliefscanError(f"--step {step}: expected an integer >= 1")
    from ..safety import check_file_output

    check_file_output(mesh_path, _inputs(Path(out)), what="mesh file")  # before any work
    height, pitch, color, result = _load(Path(out))
    rgb = color if color.ndim == 3 else np.repeat(color[..., None], 3, axis=2)
    mesh = height_to_mesh(height, pitch, colors=rgb, step=step)  # normals from the surface
    write_mesh(mesh_path, mesh, metadata=flat_metadata(result.get("scan", {}).get("metadata")))
    return mesh_path
