"""Simulated scans of the closed tablet in several poses (issue 21).

Each pose is an ordinary scan folder rendered by :func:`.scan.simulate`; its ``truth/``
holds, besides the usual maps, ``solid.json`` (the solid: sizes, exponent, every wedge, so
that the exact mesh can be rebuilt at any resolution), ``pose.json`` (``p_scan = R p_object
+ t``) and ``solid.ply`` (the truth mesh in the object frame, vertex spacing
``TRUTH_PLY_SPACING_MM`` or the pitch if coarser).
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np

from ..errors import ReliefscanError
from ..scan.imageio import write_json_atomic
from .scan import SimulationConfig, simulate
from .solid import (
    POSES,
    Pose,
    TabletSolid,
    make_solid,
    named_rotation,
    place,
    posed_surface,
    rotation_xyz,
)

TRUTH_PLY_SPACING_MM = 0.1
SOLID_FILE = "solid.json"
POSE_FILE = "pose.json"
SOLID_PLY = "solid.ply"


def pose_for(
    name: str, vertices: np.ndarray, tilt_deg=(0.0, 0.0, 0.0), offset_mm=(0.0, 0.0)
) -> Pose:
    """The named pose (face ``name`` up), tilted by ``tilt_deg`` (x, y, z, degrees, applied
    after it), resting on the stage and moved by ``offset_mm`` in x, y."""
    if name not in POSES:
        raise ReliefscanError(f"pose {name!r}: expected one of {', '.join(POSES)}")
    rot = rotation_xyz(tilt_deg) @ named_rotation(name)
    return place(vertices, rot, offset_mm, name)


def write_solid_ply(path: Path, solid: TabletSolid, spacing_mm: float) -> None:
    """The truth mesh (object frame) as a binary PLY through :func:`acquisition.export.mesh.write_ply`."""
    import trimesh

    from ..export.mesh import Mesh, write_ply

    v, f, _ = solid.mesh(spacing_mm)
    n = trimesh.Trimesh(v, f, process=False).vertex_normals
    write_ply(
        path,
        Mesh(
            v.astype(np.float32), f.astype(np.int32), n.astype(np.float32), None, float(spacing_mm)
        ),
        comments=[
            "frame object (obverse +z, right edge +x, top edge +y)",
            f"tablet_solid seed {solid.seed} size_mm {list(solid.size_mm)} "
            f"exponent {solid.exponent}",
        ],
        fsync=False,
    )


def simulate_solid_pose(
    scan_dir: str | Path,
    cfg: SimulationConfig,
    pose_name: str,
    *,
    solid: TabletSolid | None = None,
    tilt_deg=(0.0, 0.0, 0.0),
    offset_mm=(0.0, 0.0),
    overwrite: bool = False,
    progress=None,
    mesh=None,
    pose: Pose | None = None,
) -> Path:
    """Simulate one scan of the tablet solid in a pose; returns the scan folder.

    ``cfg``: the rig and scan settings (its target and image shape are ignored: the field
    is the posed solid plus 2 mm).  ``mesh``: a precomputed ``solid.mesh(pitch / 2)``;
    ``pose``: an explicit pose (instead of ``pose_name`` with ``tilt_deg`` and ``offset_mm``).
    """
    solid = solid if solid is not None else make_solid(seed=cfg.seed + 7)
    pitch = cfg.optics.pixel_pitch_mm
    mesh = mesh if mesh is not None else solid.mesh(pitch / 2.0)
    pose = pose if pose is not None else pose_for(pose_name, mesh[0], tilt_deg, offset_mm)
    surface = posed_surface(
        solid, pose, pitch, mesh=mesh, background_reflectance=cfg.background_reflectance
    )
    cfg = replace(cfg, target="tablet", image_shape=None)

    def extra(truth: Path) -> None:
        write_json_atomic(truth / SOLID_FILE, solid.info())
        write_json_atomic(
            truth / POSE_FILE,
            {**pose.to_dict(), "tilt_deg": list(tilt_deg), "offset_mm": list(offset_mm)},
        )
        write_solid_ply(truth / SOLID_PLY, solid, max(TRUTH_PLY_SPACING_MM, pitch))

    return simulate(
        scan_dir, cfg, overwrite=overwrite, progress=progress, surface=surface, truth_extra=extra
    )


def load_truth(folder: str | Path) -> tuple[TabletSolid, Pose]:
    """The solid and pose of a simulated solid scan (``SCAN/truth`` or a folder holding
    ``solid.json`` and ``pose.json``)."""
    folder = Path(folder)
    for base in (folder, folder / "truth"):
        if (base / SOLID_FILE).is_file() and (base / POSE_FILE).is_file():
            try:
                return (
                    TabletSolid.from_info(json.loads((base / SOLID_FILE).read_text())),
                    Pose.from_dict(json.loads((base / POSE_FILE).read_text())),
                )
            except (KeyError, TypeError, ValueError) as e:
                raise ReliefscanError(f"{base}: bad {SOLID_FILE}/{POSE_FILE} ({e})") from None
    raise ReliefscanError(f"{folder}: no {SOLID_FILE} and {POSE_FILE} (not a simulated solid scan)")


def write_truth_face(
    folder: str | Path,
    solid: TabletSolid,
    pose: Pose,
    pitch_mm: float,
    *,
    shape: tuple[int, int] | None = None,
    mesh=None,
    overwrite: bool = False,
) -> Path:
    """A face's truth without rendering a scan: the folder ``simulate`` would write as
    ``truth/`` for this pose (height.tif, normals.png, mask.png, color.png, albedo.png,
    result.json, solid.json, pose.json), which ``merge`` reads like a reconstruction: the
    merge's own accuracy, apart from the reconstruction's."""
    import shutil

    from .. import safety
    from ..export.outputs import encode_unit, write_height, write_maps
    from ..scan.imageio import write_png

    folder = Path(folder)
    safety.check_output(folder, kinds=("simulated-scan",), overwrite=overwrite)
    mesh = mesh if mesh is not None else solid.mesh(pitch_mm / 2.0)
    s = posed_surface(solid, pose, pitch_mm, mesh=mesh, shape=shape)
    tmp = safety.prepare_partial(folder, "simulated-scan")
    try:
        result = {
            "kind": "truth",
            "target": s.name,
            "object": s.info,
            "scan": {"pixel_pitch_mm": pitch_mm, "image_size": list(s.height.shape)},
        }
        write_maps(tmp, s.normals, s.albedo, np.ones(s.height.shape, bool), result)
        write_height(tmp, "height.tif", s.height, pitch_mm)
        write_png(tmp / "object_mask.png", np.where(s.object_mask, 255, 0).astype(np.uint8))
        write_png(tmp / "color.png", encode_unit(s.albedo[..., None] * s.tint))
        write_json_atomic(tmp / SOLID_FILE, solid.info())
        write_json_atomic(tmp / POSE_FILE, pose.to_dict())
        safety.replace_folder(tmp, folder, ("simulated-scan",))
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return folder
