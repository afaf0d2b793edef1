"""Write ``OUT/viewer/``: the offline relighting viewer of a reconstruction output folder.

Layout of ``OUT/viewer/``
-------------------------
``index.html``                the page (open it from the disk; no server, no network)
``assets/viewer.js``, ``assets/viewer.css``
                              the hand-written WebGL2 viewer (package data of this package)
``data/manifest.js``          ``window.RSV_MANIFEST = {...}``: sizes, pitch, levels, light
                              defaults, the fitted Ward lobe, the scan's metadata
``data/L<l>/<ty>_<tx>.js``    one tile of pyramid level ``l`` (level 0 = full resolution, each
                              next level halves both sides), ``RSV_TILE("L<l>/<ty>_<tx>", {...})``
``data/mesh.js``              ``RSV_MESH({...})``: the surface decimated for the browser
``.reliefscan-output.json``   the marker (kind ``viewer``): ``--overwrite`` replaces only this

Why scripts and not images or binary files: a page opened from ``file://`` may not ``fetch``
files in Chromium, and an ``<img>`` from ``file://`` taints a WebGL upload; ``<script>`` files
load from the disk in every browser.  Each channel is packed little-endian, byte-shuffled (the
k-th byte of every value together: smooth maps then deflate well), zlib-compressed and base64
encoded; the page inflates it with the browser's own ``DecompressionStream``.

Channels of a tile (``w × h`` pixels, row-major)
------------------------------------------------
``c``  uint8 RGBA: R, G, B = the colour map (``color.png``, else ``albedo.png`` as grey), sRGB
       encoded as :func:`kernels.relight.to_png8` does; A = 255 where the pixel is valid
       (finite height, or the normal map's mask without a height), else 0.
``n``  int16 ×2: the unit normal's x and y times 32767 (z = √(1 − x² − y²) > 0), from
       ``normals.png``; where that is empty but the height is finite, the normal of the height
       (:func:`kernels.relight.normals_from_height`, which is what ``reliefscan render`` shades
       with everywhere).
``h``  float32: the height in mm (``height.tif``), NaN in holes; absent without a height.

Levels: a pixel of level l+1 is the mean of the valid pixels of its 2 × 2 block in level l
(colour in linear light, normals renormalized, heights over finite values); valid when any
of the four is.  Levels stop at the first that fits one tile.
"""

from __future__ import annotations

import base64
import json
import math
import os
import shutil
import zlib
from concurrent.futures import ThreadPoolExecutor
from importlib import resources
from pathlib import Path

import numpy as np
import tifffile

from ... import safety
from ...errors import ReliefscanError
from ...scan.imageio import read_image, write_bytes_atomic
from ..outputs import (
    ALBEDO_FILE,
    COLOR_FILE,
    HEIGHT_FILE,
    MASK_FILE,
    MESH_FILE,
    NORMALS_FILE,
    RESULT_FILE,
    decode_normals,
    json_safe,
)

__all__ = [
    "VIEWER_DIR",
    "VIEWER_KIND",
    "ViewerConfig",
    "write_viewer",
    "viewer_inputs",
    "load_maps",
    "ViewerMaps",
    "build_levels",
]

VIEWER_DIR = "viewer"
"""The viewer folder inside a reconstruction output folder."""
VIEWER_KIND = "viewer"
"""The marker kind of a viewer folder (:data:`acquisition.safety.KINDS`)."""
ASSETS = ("index.html", "viewer.js", "viewer.css")
FORMAT = "reliefscan-viewer"
FORMAT_VERSION = 1


class ViewerConfig:
    """Settings of :func:`write_viewer` (defaults suit 0.3–20 Mpx scans)."""

    def __init__(self, tile: int = 512, mesh_vertices: int = 250_000, compression: int = 6):
        if tile < 64 or tile > 4096 or tile & (tile - 1):
            raise ReliefscanError(f"--tile {tile}: expected a power of two from 64 to 4096")
        if mesh_vertices < 1000:
            raise ReliefscanError(f"--mesh-vertices {mesh_vertices}: expected at least 1000")
        if not 0 <= compression <= 9:
            raise ReliefscanError(f"compression {compression}: expected 0..9")
        self.tile = int(tile)
        """Tile side in pixels (a power of two)."""
        self.mesh_vertices = int(mesh_vertices)
        """Most vertices of the 3D tab's mesh (the surface is resampled every k-th pixel)."""
        self.compression = int(compression)
        """zlib level of the data files."""


class ViewerMaps:
    """The maps of an output folder the viewer shows (level 0)."""

    def __init__(self, rgb, valid, normals, height, pitch_mm, result, sources):
        self.rgb = rgb  # (H, W, 3) float32 linear colour (or grey albedo)
        self.valid = valid  # (H, W) bool
        self.normals = normals  # (H, W, 3) float32 unit normals, 0 where invalid
        self.height = height  # (H, W) float32 mm with NaN, or None
        self.pitch_mm = pitch_mm  # float or None (photographs without a pitch)
        self.result = result  # result.json
        self.sources = sources  # file names read


def viewer_inputs(out: str | os.PathLike) -> list[safety.Input]:
    """The files of ``out`` the viewer reads (declared file by file: writing OUT/viewer beside
    them is allowed, overwriting one of them is not)."""
    out = Path(out)
    names = (RESULT_FILE, NORMALS_FILE, ALBEDO_FILE, MASK_FILE, COLOR_FILE, HEIGHT_FILE, MESH_FILE)
    return [safety.Input(out / n, "reconstruction map") for n in names if (out / n).exists()]


def _read(path: Path, what: str) -> np.ndarray:
    try:
        return read_image(path)
    except ReliefscanError:
        raise
    except Exception as e:  # pragma: no cover - read_image reports its own errors
        raise ReliefscanError(f"{path}: cannot read the {what} ({e})") from None


def load_maps(out: str | os.PathLike) -> ViewerMaps:
    """Read and check what the viewer needs from a reconstruction output folder."""
    out = Path(out)
    if not out.is_dir():
        raise ReliefscanError(f"{out}: not a folder (expected the OUT of reliefscan reconstruct)")
    for name in (RESULT_FILE, NORMALS_FILE):
        if not (out / name).is_file():
            raise ReliefscanError(
                f"{out}: no {name} (expected the OUT of reliefscan reconstruct or photometric)"
            )
    try:
        result = json.loads((out / RESULT_FILE).read_text(encoding="utf-8"))
    except (OSError, ValueError) as e:
        raise ReliefscanError(f"{out / RESULT_FILE}: not readable JSON ({e})") from None
    if not isinstance(result, dict):
        raise ReliefscanError(f"{out / RESULT_FILE}: expected a JSON object")
    pitch = (result.get("scan") or {}).get("pixel_pitch_mm")
    if pitch is not None:
        try:
            pitch = float(pitch)
        except (TypeError, ValueError):
            raise ReliefscanError(
                f"{out / RESULT_FILE}: scan.pixel_pitch_mm {pitch!r} is not a number"
            ) from None
        if not (math.isfinite(pitch) and pitch > 0):
            raise ReliefscanError(f"{out / RESULT_FILE}: scan.pixel_pitch_mm {pitch} must be > 0")
    sources = [RESULT_FILE, NORMALS_FILE]
    img = _read(out / NORMALS_FILE, "normal map")
    try:
        normals, nvalid = decode_normals(img)
    except ValueError as e:
        raise ReliefscanError(f"{out / NORMALS_FILE}: {e}") from None
    shape = normals.shape[:2]

    def same_shape(name, a):
        if a.shape[:2] != shape:
            raise ReliefscanError(
                f"{out / name}: {a.shape[1]}x{a.shape[0]} pixels, but "
                f"{NORMALS_FILE} has {shape[1]}x{shape[0]}"
            )
        return a

    height = None
    if (out / HEIGHT_FILE).is_file():
        try:
            height = tifffile.imread(out / HEIGHT_FILE).astype(np.float32)
        except Exception as e:
            raise ReliefscanError(f"{out / HEIGHT_FILE}: cannot read the height ({e})") from None
        if height.ndim != 2:
            raise ReliefscanError(
                f"{out / HEIGHT_FILE}: expected one float32 page, got shape {height.shape}"
            )
        same_shape(HEIGHT_FILE, height)
        sources.append(HEIGHT_FILE)
        if pitch is None:
            raise ReliefscanError(
                f"{out / RESULT_FILE}: no scan.pixel_pitch_mm, but the folder has a {HEIGHT_FILE}"
            )
    if (out / COLOR_FILE).is_file():
        rgb = same_shape(COLOR_FILE, _read(out / COLOR_FILE, "colour map"))
        if rgb.ndim != 3 or rgb.shape[2] < 3:
            raise ReliefscanError(
                f"{out / COLOR_FILE}: expected an RGB image, got shape {rgb.shape}"
            )
        rgb = rgb[..., :3].astype(np.float32) / float(np.iinfo(rgb.dtype).max)
        sources.append(COLOR_FILE)
    elif (out / ALBEDO_FILE).is_file():
        a = same_shape(ALBEDO_FILE, _read(out / ALBEDO_FILE, "albedo"))
        if a.ndim != 2:
            raise ReliefscanError(
                f"{out / ALBEDO_FILE}: expected a gray image, got shape {a.shape}"
            )
        a = a.astype(np.float32) / float(np.iinfo(a.dtype).max)
        rgb = np.repeat(a[..., None], 3, axis=2)
        sources.append(ALBEDO_FILE)
    else:
        raise ReliefscanError(f"{out}: neither {COLOR_FILE} nor {ALBEDO_FILE}")
    if height is not None:
        # as reliefscan render: normals.png (the final surface's) where set, elsewhere on a
        # finite height the height's own normals
        valid = np.isfinite(height)
        fill = valid & ~nvalid
        if fill.any():
            from kernels.relight import normals_from_height

            normals[fill] = normals_from_height(height, pitch)[fill]
    else:
        valid = nvalid
        if (out / MASK_FILE).is_file():
            m = same_shape(MASK_FILE, _read(out / MASK_FILE, "mask"))
            valid = valid & (m.reshape(shape) > 0)
            sources.append(MASK_FILE)
    normals[~valid] = 0.0
    return ViewerMaps(rgb, valid, normals, height, pitch, result, sources)


# --- pyramid -------------------------------------------------------------------------------


def _blocks(a: np.ndarray, fill) -> np.ndarray:
    """(H, W, ...) -> (ceil(H/2), ceil(W/2), 4, ...): the 2 × 2 blocks, edges padded with fill."""
    H, W = a.shape[:2]
    ph, pw = H % 2, W % 2
    if ph or pw:
        pad = [(0, ph), (0, pw)] + [(0, 0)] * (a.ndim - 2)
        a = np.pad(a, pad, constant_values=fill)
    h2, w2 = a.shape[0] // 2, a.shape[1] // 2
    b = a.reshape(h2, 2, w2, 2, *a.shape[2:]).swapaxes(1, 2)
    return b.reshape(h2, w2, 4, *a.shape[2:])


def _halve(rgb, valid, normals, height):
    vb = _blocks(valid, False)  # (h, w, 4)
    cnt = vb.sum(axis=2)
    v2 = cnt > 0
    wgt = vb[..., None].astype(np.float32)
    denom = np.maximum(cnt, 1)[..., None].astype(np.float32)
    rgb2 = (_blocks(rgb, 0.0) * wgt).sum(axis=2) / denom
    n2 = (_blocks(normals, 0.0) * wgt).sum(axis=2)
    norm = np.linalg.norm(n2, axis=-1, keepdims=True)
    n2 = np.where(norm > 0, n2 / np.where(norm > 0, norm, 1.0), 0.0).astype(np.float32)
    h2 = None
    if height is not None:
        hb = _blocks(height, np.nan)
        fin = np.isfinite(hb)
        hs = np.where(fin, hb, 0.0).sum(axis=2, dtype=np.float64)
        hc = fin.sum(axis=2)
        h2 = np.where(hc > 0, hs / np.maximum(hc, 1), np.nan).astype(np.float32)
        v2 &= hc > 0
    return rgb2.astype(np.float32), v2, n2, h2


def build_levels(maps: ViewerMaps, tile: int) -> list[tuple]:
    """[(rgb, valid, normals, height)] for level 0, 1, ... until a level fits one tile."""
    levels = [(maps.rgb, maps.valid, maps.normals, maps.height)]
    while max(levels[-1][1].shape) > tile:
        levels.append(_halve(*levels[-1]))
    return levels


# --- packing -----------------------------------------------------------------------------------


def _pack(a: np.ndarray, level: int) -> str:
    """Little-endian, byte-shuffled, zlib, base64 (see the module notes)."""
    a = np.ascontiguousarray(a)
    le = a.astype(a.dtype.newbyteorder("<"), copy=False)
    b = le.view(np.uint8).reshape(-1, a.dtype.itemsize)
    if a.dtype.itemsize > 1:
        b = b.T
    return base64.b64encode(zlib.compress(np.ascontiguousarray(b).tobytes(), level)).decode("ascii")


def _tile_channels(rgb, valid, normals, height, level: int) -> dict:
    from kernels.relight import to_png8

    c = np.empty(valid.shape + (4,), np.uint8)
    c[..., :3] = to_png8(rgb)
    c[..., 3] = np.where(valid, 255, 0)
    c[~valid, :3] = 0
    n = np.round(np.clip(normals[..., :2], -1.0, 1.0) * 32767.0).astype(np.int16)
    out = {"c": _pack(c, level), "n": _pack(n, level)}
    if height is not None:
        out["h"] = _pack(height.astype(np.float32), level)
    return out


def _js(name: str, *args) -> bytes:
    """``name(arg, ...);`` with JSON arguments: a script that hands its data to the page."""
    text = ",".join(json.dumps(a, separators=(",", ":"), allow_nan=False) for a in args)
    return f"{name}({text});\n".encode()


def _mesh_payload(maps: ViewerMaps, budget: int, level: int) -> dict | None:
    """The surface (same vertices as surface.ply's grid) every ``step``-th pixel."""
    if maps.height is None:
        return None
    from ..mesh import height_to_mesh

    finite = int(np.isfinite(maps.height).sum())
    if finite < 4:
        return None
    step = max(1, math.ceil(math.sqrt(finite / budget)))
    mesh = height_to_mesh(
        maps.height, maps.pitch_mm, colors=maps.rgb, normals=maps.normals, step=step
    )
    if len(mesh.faces) == 0:
        return None
    v = mesh.vertices.astype(np.float32)
    nrm = np.round(np.clip(mesh.normals, -1, 1) * 32767).astype(np.int16)
    # the PLY's colours: linear light in uint8; the page shades in linear light too
    col = mesh.colors if mesh.colors is not None else np.full((len(v), 3), 200, np.uint8)
    return {
        "vertices": int(len(v)),
        "faces": int(len(mesh.faces)),
        "step": step,
        "bounds_min": v.min(axis=0).tolist(),
        "bounds_max": v.max(axis=0).tolist(),
        "p": _pack(v, level),
        "n": _pack(nrm, level),
        "c": _pack(col, level),
        "i": _pack(mesh.faces.astype(np.uint32), level),
    }


def _ward(result: dict) -> dict | None:
    w = (result.get("photometric") or {}).get("ward") or {}
    p = w.get("params") or {}
    if not w.get("lobe_observed") or p.get("rho_s") is None or not p.get("beta"):
        return None
    return {"rho_s": float(p["rho_s"]), "beta": float(p["beta"]), "mode": w.get("mode")}


def _asset_bytes(name: str) -> bytes:
    return resources.files(__package__).joinpath("assets", name).read_bytes()


def write_viewer(
    out: str | os.PathLike, *, overwrite: bool = False, config: ViewerConfig | None = None
) -> Path:
    """Write ``OUT/viewer/`` for the reconstruction output folder ``out``; return its index.html.

    Parameters
    ----------
    out : path
        A folder written by ``reliefscan reconstruct`` (or ``photometric``).
    overwrite : bool
        Replace an existing ``OUT/viewer`` (only one that reliefscan wrote as a viewer).
    config : ViewerConfig, optional

    Raises
    ------
    ReliefscanError
        Missing or malformed maps (naming the file), an unsafe or unwritable output.
    """
    from kernels.relight import DEFAULT_AMBIENT, RAKING_ELEVATION_DEG

    from ... import __version__

    cfg = config or ViewerConfig()
    out = Path(out)
    dest = out / VIEWER_DIR
    safety.check_output(dest, viewer_inputs(out), kinds=(VIEWER_KIND,), overwrite=overwrite)
    maps = load_maps(out)
    levels = build_levels(maps, cfg.tile)
    tmp = safety.prepare_partial(dest, VIEWER_KIND)
    try:
        (tmp / "assets").mkdir()
        for name in ASSETS:
            target = tmp / name if name.endswith(".html") else tmp / "assets" / name
            write_bytes_atomic(target, _asset_bytes(name), fsync=False)
        jobs = []
        level_info = []
        T = cfg.tile
        for li, (rgb, valid, normals, height) in enumerate(levels):
            H, W = valid.shape
            (tmp / "data" / f"L{li}").mkdir(parents=True)
            fin = height[np.isfinite(height)] if height is not None else np.empty(0)
            level_info.append(
                {
                    "width": W,
                    "height": H,
                    "tiles_x": -(-W // T),
                    "tiles_y": -(-H // T),
                    "h_max": float(fin.max()) if fin.size else None,
                }
            )
            for ty in range(-(-H // T)):
                for tx in range(-(-W // T)):
                    sl = np.s_[ty * T : (ty + 1) * T, tx * T : (tx + 1) * T]
                    key = f"L{li}/{ty}_{tx}"

                    def job(sl=sl, key=key, rgb=rgb, valid=valid, normals=normals, height=height):
                        ch = _tile_channels(
                            rgb[sl],
                            valid[sl],
                            normals[sl],
                            None if height is None else height[sl],
                            cfg.compression,
                        )
                        write_bytes_atomic(
                            tmp / "data" / f"{key}.js", _js("RSV_TILE", key, ch), fsync=False
                        )

                    jobs.append(job)
        with ThreadPoolExecutor(max_workers=2) as pool:  # zlib releases the GIL
            mesh_future = pool.submit(_mesh_payload, maps, cfg.mesh_vertices, cfg.compression)
            for f in [pool.submit(j) for j in jobs]:
                f.result()
            mesh = mesh_future.result()
        if mesh is not None:
            write_bytes_atomic(tmp / "data" / "mesh.js", _js("RSV_MESH", mesh), fsync=False)
        h = maps.height
        fin = h[np.isfinite(h)] if h is not None else np.empty(0)
        scan = maps.result.get("scan") or {}
        manifest = {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "software": {"name": "reliefscan", "version": __version__},
            "source": {"folder": out.name, "files": maps.sources},
            "width": int(maps.valid.shape[1]),
            "height": int(maps.valid.shape[0]),
            "pixel_pitch_mm": maps.pitch_mm,
            "tile": T,
            "levels": level_info,
            "has_height": h is not None,
            "has_color": COLOR_FILE in maps.sources,
            "height_mm": (
                {
                    "min": float(fin.min()),
                    "max": float(fin.max()),
                    "p01": float(np.percentile(fin, 1)),
                    "p99": float(np.percentile(fin, 99)),
                }
                if fin.size
                else None
            ),
            "light": {
                "ambient": DEFAULT_AMBIENT,
                "raking_elevation_deg": RAKING_ELEVATION_DEG,
                "paper_polar_deg": scan.get("polar_angle_deg"),
                "default_polar_deg": 45.0,
                "default_azimuth_deg": 0.0,
            },
            "ward": _ward(maps.result),
            "metadata": scan.get("metadata") or {},
            "mesh": (
                {k: mesh[k] for k in ("vertices", "faces", "step", "bounds_min", "bounds_max")}
                | {"file": "data/mesh.js"}
                if mesh is not None
                else None
            ),
        }
        text = (
            "window.RSV_MANIFEST = "
            + json.dumps(json_safe(manifest), indent=1, allow_nan=False)
            + ";\n"
        )
        write_bytes_atomic(tmp / "data" / "manifest.js", text.encode(), fsync=False)
        safety.replace_folder(tmp, dest, (VIEWER_KIND,))
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return dest / "index.html"
