"""Triangle meshes of a height map, and their files (PLY by our own writer; OBJ, GLB, STL by trimesh).

Geometry
--------
One vertex per finite pixel, at the pixel centre's world position in the frame of
kernels/CONVENTIONS.md (the same as :func:`acquisition.simulator.targets.pixel_grid`)::

    x = (col + 0.5 − W/2) χ,   y = (H/2 − row − 0.5) χ,   z = h[row, col]      (mm)

Every 2×2 block of pixels whose four heights are finite gives two triangles; a block touching a
hole (NaN) gives none, so holes stay open.  Vertices are numbered in row-major order of the finite
pixels.  With corners a = (r, c), b = (r, c+1), c' = (r+1, c), d = (r+1, c+1) the triangles are
(a, c', d) and (a, d, b): counter-clockwise seen from +z, so face normals point toward the camera
(right-hand rule), as every mesh viewer expects of an outward surface.

Decimation: ``step=k`` keeps every k-th row and column (rows 0, k, 2k, ...), at their original
world positions, so the mesh has about 1/k² of the vertices and the same extent up to the last
kept pixel.  (Quadric decimation is left out: trimesh's needs the extra ``fast_simplification``
package, and a regular grid keeps the mesh registered with the maps.)

PLY layout (binary little endian, read by MeshLab, GigaMesh, CloudCompare, Blender, trimesh)::

    ply
    format binary_little_endian 1.0
    comment generator reliefscan <version>
    comment units mm
    comment pixel_pitch_mm <χ>
    comment decimation_step <k>
    comment grid_rows <H> / grid_cols <W>
    comment <key> <value>        one per metadata entry, in the given order
    comment <text>               one per free comment
    element vertex N
    property float x / y / z
    property float nx / ny / nz
    property uchar red / green / blue     (only when colors are given)
    element face F
    property list uchar int vertex_indices
    end_header

A metadata key has its white space replaced by ``_``; line breaks in any comment become spaces.

Memory: a 2448×2048 map gives 5 M vertices and 10 M faces; everything is built with numpy
(no Python loop over pixels) and written as two structured arrays.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .. import __version__
from ..errors import InputValueError
from ..scan.imageio import atomic_write

__all__ = [
    "Mesh",
    "MESH_SUFFIXES",
    "height_to_mesh",
    "write_ply",
    "write_mesh",
    "read_ply_comments",
    "ply_header_comments",
]

MESH_SUFFIXES = (".ply", ".obj", ".glb", ".stl")
"""File types :func:`write_mesh` writes, chosen by suffix."""


@dataclass(frozen=True, eq=False)
class Mesh:
    """A triangle mesh of a height map, kernels/CONVENTIONS.md frame, mm."""

    vertices: np.ndarray
    """(N, 3) float32 x, y, z."""
    faces: np.ndarray
    """(F, 3) int32 vertex indices, counter-clockwise seen from +z."""
    normals: np.ndarray
    """(N, 3) float32 unit vertex normals."""
    colors: np.ndarray | None
    """(N, 3) uint8 RGB, or None."""
    pixel_pitch_mm: float
    """χ of the height map (not multiplied by ``step``)."""
    step: int = 1
    """Decimation step: every ``step``-th row and column of the map."""
    grid_shape: tuple[int, int] = (0, 0)
    """(H, W) of the height map the mesh was made from."""


def _colors_u8(colors: np.ndarray) -> np.ndarray:
    c = np.nan_to_num(np.asarray(colors, dtype=np.float32), nan=0.0, posinf=1.0, neginf=0.0)
    c = np.clip(c, 0.0, 1.0, out=c)
    c *= 255.0
    return np.rint(c, out=c).astype(np.uint8)


def height_to_mesh(
    height: np.ndarray,
    pixel_pitch_mm: float,
    *,
    colors: np.ndarray | None = None,
    normals: np.ndarray | None = None,
    valid: np.ndarray | None = None,
    step: int = 1,
) -> Mesh:
    """Triangulate a height map on its pixel grid.

    Parameters
    ----------
    height : (H, W) array
        Height in mm (z toward the camera); NaN marks holes.
    pixel_pitch_mm : float
        χ in mm.
    colors : (H, W, 3) array, optional
        Vertex colors, linear RGB in [0, 1] (e.g. the color map); stored as uint8 (clipped).
    normals : (H, W, 3) array, optional
        Vertex normals (e.g. the fused normals).  Default: central differences of ``height``
        (:func:`kernels.relight.normals_from_height`).  Renormalized; a zero normal becomes
        (0, 0, 1).
    valid : (H, W) bool array, optional
        Extra mask: pixels outside it are treated as holes.
    step : int
        Decimation step (see the module notes); 1 keeps every pixel.

    Returns
    -------
    Mesh

    Raises
    ------
    ValueError
        Bad shapes, pitch ≤ 0, step < 1, or more than 2**31 − 1 vertices.
    """
    h = np.asarray(height, dtype=np.float32)
    if h.ndim != 2 or min(h.shape) < 2:
        raise InputValueError(f"height must be (H, W) with H, W >= 2, got shape {h.shape}")
    if not pixel_pitch_mm > 0:
        raise ValueError(f"pixel_pitch_mm must be > 0, got {pixel_pitch_mm}")
    step = int(step)
    if step < 1:
        raise ValueError(f"step must be >= 1, got {step}")
    H, W = h.shape
    for name, arr in (("colors", colors), ("normals", normals)):
        if arr is not None and np.shape(arr) != (H, W, 3):
            raise ValueError(f"{name} must be {(H, W, 3)}, got shape {np.shape(arr)}")
    finite = np.isfinite(h)
    if valid is not None:
        if np.shape(valid) != (H, W):
            raise ValueError(f"valid must be {(H, W)}, got shape {np.shape(valid)}")
        finite &= np.asarray(valid, dtype=bool)

    if normals is None:
        from kernels.relight import normals_from_height  # numpy only; no Taichi launch

        normals = normals_from_height(np.where(finite, h, np.nan), pixel_pitch_mm)

    rows = np.arange(0, H, step)
    cols = np.arange(0, W, step)
    keep = np.s_[::step, ::step]  # slices are views: no copy of the full-size maps
    sub = finite[keep]
    h_sub = h[keep]
    n_vert = int(sub.sum())
    if n_vert > np.iinfo(np.int32).max:
        raise InputValueError(f"{n_vert} vertices do not fit 32-bit indices; use a larger step")

    # vertex index of each kept pixel, -1 in holes
    index = np.full(sub.shape, -1, dtype=np.int64)
    index[sub] = np.arange(n_vert)

    r_idx, c_idx = np.nonzero(sub)  # row-major, matching index
    x = (cols[c_idx] + 0.5 - W / 2.0) * pixel_pitch_mm
    y = (H / 2.0 - rows[r_idx] - 0.5) * pixel_pitch_mm
    vertices = np.empty((n_vert, 3), dtype=np.float32)
    vertices[:, 0] = x
    vertices[:, 1] = y
    vertices[:, 2] = h_sub[sub]

    # two triangles per 2x2 block with four finite corners
    a = index[:-1, :-1]
    b = index[:-1, 1:]
    c = index[1:, :-1]
    d = index[1:, 1:]
    quad = (a >= 0) & (b >= 0) & (c >= 0) & (d >= 0)
    a, b, c, d = a[quad], b[quad], c[quad], d[quad]
    faces = np.empty((2 * a.size, 3), dtype=np.int32)
    faces[0::2, 0], faces[0::2, 1], faces[0::2, 2] = a, c, d  # CCW from +z
    faces[1::2, 0], faces[1::2, 1], faces[1::2, 2] = a, d, b

    n = np.asarray(normals)[keep][sub].astype(np.float32)
    norm = np.sqrt(np.einsum("nc,nc->n", n, n))
    ok = (norm > 0) & np.isfinite(norm)
    n /= np.where(ok, norm, 1.0)[:, None]
    n[~ok] = (0.0, 0.0, 1.0)

    col_u8 = None
    if colors is not None:
        col_u8 = _colors_u8(np.asarray(colors)[keep][sub])
    return Mesh(
        vertices=vertices,
        faces=faces,
        normals=n,
        colors=col_u8,
        pixel_pitch_mm=float(pixel_pitch_mm),
        step=step,
        grid_shape=(H, W),
    )


# ----------------------------------------------------------------------------- PLY


def _one_line(text) -> str:
    return " ".join(str(text).split())


def ply_header_comments(
    mesh: Mesh, metadata: Mapping | None = None, comments: Sequence[str] = ()
) -> list[str]:
    """The comment lines (without ``comment ``) a PLY header gets, in order."""
    lines = [
        f"generator reliefscan {__version__}",
        "units mm",
        f"pixel_pitch_mm {mesh.pixel_pitch_mm!r}",
        f"decimation_step {mesh.step}",
    ]
    if mesh.grid_shape != (0, 0):
        lines += [f"grid_rows {mesh.grid_shape[0]}", f"grid_cols {mesh.grid_shape[1]}"]
    for key, value in (metadata or {}).items():
        key = "_".join(str(key).split()) or "_"
        lines.append(f"{key} {_one_line(value)}".rstrip())
    lines += [_one_line(c) for c in comments]
    return lines


def _ply_header(mesh: Mesh, comment_lines: Sequence[str]) -> bytes:
    out = ["ply", "format binary_little_endian 1.0"]
    out += [f"comment {c}".rstrip() for c in comment_lines]
    out.append(f"element vertex {len(mesh.vertices)}")
    out += [f"property float {p}" for p in ("x", "y", "z", "nx", "ny", "nz")]
    if mesh.colors is not None:
        out += [f"property uchar {p}" for p in ("red", "green", "blue")]
    out.append(f"element face {len(mesh.faces)}")
    out.append("property list uchar int vertex_indices")
    out.append("end_header")
    return ("\n".join(out) + "\n").encode("ascii", errors="replace")


def _ply_vertex_records(mesh: Mesh) -> np.ndarray:
    fields = [(p, "<f4") for p in ("x", "y", "z", "nx", "ny", "nz")]
    if mesh.colors is not None:
        fields += [(p, "u1") for p in ("red", "green", "blue")]
    rec = np.empty(len(mesh.vertices), dtype=np.dtype(fields))
    for i, p in enumerate(("x", "y", "z")):
        rec[p] = mesh.vertices[:, i]
    for i, p in enumerate(("nx", "ny", "nz")):
        rec[p] = mesh.normals[:, i]
    if mesh.colors is not None:
        for i, p in enumerate(("red", "green", "blue")):
            rec[p] = mesh.colors[:, i]
    return rec


def _ply_face_records(mesh: Mesh) -> np.ndarray:
    rec = np.empty(len(mesh.faces), dtype=np.dtype([("n", "u1"), ("v", "<i4", (3,))]))
    rec["n"] = 3
    rec["v"] = mesh.faces
    return rec


def _check_mesh(mesh: Mesh) -> None:
    n = len(mesh.vertices)
    if mesh.vertices.shape != (n, 3) or mesh.normals.shape != (n, 3):
        raise ValueError("mesh vertices and normals must both be (N, 3)")
    if mesh.colors is not None and mesh.colors.shape != (n, 3):
        raise ValueError("mesh colors must be (N, 3)")
    if mesh.faces.ndim != 2 or mesh.faces.shape[1] != 3:
        raise ValueError("mesh faces must be (F, 3)")


def write_ply(
    path: str | os.PathLike,
    mesh: Mesh,
    *,
    comments: Sequence[str] = (),
    metadata: Mapping | None = None,
    fsync: bool = True,
) -> Path:
    """Write a binary little-endian PLY atomically (layout in the module notes).

    Parameters
    ----------
    path : path
        Destination; its folder must exist.
    mesh : Mesh
    comments : sequence of str
        Free header comments, after the metadata.
    metadata : mapping, optional
        Scan metadata, one ``comment <key> <value>`` line each (e.g. scan id, object, date).
    fsync : bool
        See :func:`acquisition.scan.imageio.atomic_write`.

    Returns
    -------
    Path
        ``path``.
    """
    _check_mesh(mesh)
    header = _ply_header(mesh, ply_header_comments(mesh, metadata, comments))
    with atomic_write(path, fsync=fsync) as tmp:
        with open(tmp, "wb") as f:
            f.write(header)
            _ply_vertex_records(mesh).tofile(f)
            _ply_face_records(mesh).tofile(f)
    return Path(path)


def read_ply_comments(path: str | os.PathLike) -> list[str]:
    """The ``comment`` lines of a PLY header (text after ``comment ``), in order."""
    with open(path, "rb") as f:
        head = b""
        while b"end_header" not in head:
            chunk = f.read(4096)
            if not chunk:
                raise InputValueError(f"{path}: no end_header in the PLY header")
            head += chunk
    text = head.split(b"end_header", 1)[0].decode("ascii", errors="replace")
    return [line[len("comment ") :] for line in text.splitlines() if line.startswith("comment ")]


# ----------------------------------------------------------------------------- other formats


def _trimesh(mesh: Mesh):
    import trimesh

    kwargs = {}
    if mesh.colors is not None:
        rgba = np.concatenate([mesh.colors, np.full((len(mesh.colors), 1), 255, np.uint8)], axis=1)
        kwargs["vertex_colors"] = rgba
    return trimesh.Trimesh(
        vertices=mesh.vertices,
        faces=mesh.faces,
        vertex_normals=mesh.normals,
        process=False,
        validate=False,
        **kwargs,
    )


def write_mesh(
    path: str | os.PathLike,
    mesh: Mesh,
    *,
    comments: Sequence[str] = (),
    metadata: Mapping | None = None,
    fsync: bool = True,
) -> Path:
    """Write a mesh atomically, the format chosen by the suffix.

    ``.ply``: :func:`write_ply` (metadata in the header).  ``.obj``: trimesh's writer, with
    vertex normals and colors, and the same header lines as PLY as leading ``#`` comments.
    ``.glb``: trimesh's glTF writer (binary, float32 positions, normals, COLOR_0); glTF is y-up
    with the default camera on +z, which is the scanner's own view.  ``.stl``: binary STL
    (geometry only: no normals per vertex, colors or metadata; each triangle has its own
    three vertices).

    Raises
    ------
    ValueError
        An unsupported suffix (nothing is written).
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in MESH_SUFFIXES:
        raise InputValueError(
            f"unsupported mesh file type {path.suffix!r}; expected one of "
            f"{', '.join(MESH_SUFFIXES)}"
        )
    if suffix == ".ply":
        return write_ply(path, mesh, comments=comments, metadata=metadata, fsync=fsync)
    _check_mesh(mesh)
    tm = _trimesh(mesh)
    with atomic_write(path, fsync=fsync) as tmp:
        if suffix == ".obj":
            from trimesh.exchange.obj import export_obj

            text = export_obj(
                tm,
                include_normals=True,
                include_color=mesh.colors is not None,
                include_texture=False,
                header=None,
            )
            lines = "".join(f"# {c}\n" for c in ply_header_comments(mesh, metadata, comments))
            tmp.write_text(lines + text, encoding="utf-8")
        elif suffix == ".glb":
            from trimesh.exchange.gltf import export_glb

            tmp.write_bytes(export_glb(tm, include_normals=True))
        else:  # .stl
            tmp.write_bytes(tm.export(file_type="stl"))
    return path
