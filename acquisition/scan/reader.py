"""Scan format v1, reading: :func:`load_scan` validates a scan folder completely
(manifest, files and frame headers, without decoding pixels) and reports every problem at
once in one :class:`~acquisition.errors.ScanFormatError`; :class:`Scan` gives typed access,
:meth:`Scan.read` decodes one frame and checks it, :meth:`Scan.verify` decodes them all.
"""

from __future__ import annotations

import json
import os
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from ..errors import ImageFileError, ScanFormatError
from .imageio import read_image
from .model import (
    FRINGE_ROLES,
    MANIFEST_NAME,
    PARTIAL_NAME,
    PERIOD_TOL_MM,
    ROLES,
    Camera,
    Frame,
    Geometry,
)
from .projector_response import ProjectorResponse
from .validation import _check

__all__ = ["load_scan", "Scan"]


# ----------------------------------------------------------------------------- loading


class _BadConstant(ValueError):
    pass


def _reject_constant(name: str):
    raise _BadConstant(name)


def _read_manifest(manifest_path: Path, folder: Path) -> tuple[Any, list[str]]:
    """Parse scan.json; return (manifest, duplicate-key problems) or raise ScanFormatError."""
    name = manifest_path.name
    try:
        raw = manifest_path.read_bytes()
    except OSError as exc:
        raise ScanFormatError(folder, [f"{name}: cannot be read ({exc.strerror or exc})"]) from None
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise ScanFormatError(
            folder, [f"{name}: not UTF-8 text (invalid byte at offset {exc.start})"]
        ) from None
    duplicates: list[str] = []

    def hook(pairs):
        obj: dict = {}
        dup = []
        for k, v in pairs:
            if k in obj:
                dup.append(k)
            obj[k] = v
        for k in dup:
            ctx = (
                f" (the entry with file {obj['file']!r})"
                if isinstance(obj.get("file"), str)
                else ""
            )
            duplicates.append(
                f"{name}: key {k!r} appears twice in one object{ctx}; JSON keeps only the last"
            )
        return obj

    try:
        manifest = json.loads(text, object_pairs_hook=hook, parse_constant=_reject_constant)
    except json.JSONDecodeError as exc:
        raise ScanFormatError(
            folder, [f"{name}: invalid JSON at line {exc.lineno}, column {exc.colno}: {exc.msg}"]
        ) from None
    except _BadConstant as exc:
        raise ScanFormatError(
            folder,
            [f"{name}: invalid JSON: {exc} is not a JSON number (JSON has no NaN or infinity)"],
        ) from None
    except RecursionError:
        raise ScanFormatError(folder, [f"{name}: invalid JSON: nested too deeply"]) from None
    return manifest, duplicates


def load_scan(path: str | os.PathLike) -> "Scan":
    """Load and validate a scan folder.

    Checks the manifest against the schema and the cross-field rules, that
    every frame file exists inside the folder, and every frame's header (kind,
    size, grayscale, bit depth) without decoding pixel data.  Pixel data are
    decoded, and checked, by :meth:`Scan.read` and :meth:`Scan.verify`.

    Parameters
    ----------
    path : path
        The scan folder, or its ``scan.json``.

    Returns
    -------
    Scan

    Raises
    ------
    ScanFormatError
        With every problem found in ``.problems``: a missing folder or
        manifest, invalid JSON (with line and column), schema violations,
        inconsistent frame sets, missing or wrong frame files.
    """
    path = Path(path)
    if path.suffix == ".json" and path.is_file():
        folder, manifest_path = path.parent, path
    else:
        folder, manifest_path = path, path / MANIFEST_NAME
    if not folder.exists():
        raise ScanFormatError(folder, ["scan folder not found"])
    if not folder.is_dir():
        raise ScanFormatError(
            folder, ["not a folder (a scan is a folder holding scan.json and its frames)"]
        )
    if not manifest_path.is_file():
        msg = f"{MANIFEST_NAME}: not found in the scan folder"
        if (folder / PARTIAL_NAME).exists():
            msg += (
                f"; {PARTIAL_NAME} exists, so the acquisition did not finish (see "
                "SCAN_FORMAT.md, 'Interrupted acquisitions')"
            )
        raise ScanFormatError(folder, [msg])
    manifest, duplicates = _read_manifest(manifest_path, folder)
    checked = _check(manifest, folder)
    problems = duplicates + checked.problems
    if problems:
        raise ScanFormatError(folder, problems)
    return Scan(
        folder, manifest, checked.geometry, checked.camera, tuple(checked.frames), checked.projector
    )


class Scan:
    """A validated scan; returned by :func:`load_scan`.

    Attributes
    ----------
    path : Path
        The scan folder.
    manifest : dict
        The parsed manifest as loaded.
    geometry : Geometry
    camera : Camera
    background_reflectance : float
        Lambertian reflectance of the white background (default 1).
    phase_increases : {"toward_light", "away_from_light"} or None
        None when the scan has no fringe frames and no ``fringes`` section.
    calibration_height_mm : float or None
    calibration_edge_regions : tuple of (row0, row1, col0, col1)
        Windows of the calibration object's frames that each hold one printed slanted edge
        (manifest ``calibration_object.edge_regions_px``; empty when it has none).
    projector_response : ProjectorResponse or None
        The projector's measured response (manifest ``projector``, optional).
    projector_precompensated : bool
        True when the fringes were pre-compensated with it.
    metadata : dict
    frames : tuple of Frame
        In manifest order.
    """

    def __init__(
        self,
        path: Path,
        manifest: dict,
        geometry: Geometry,
        camera: Camera,
        frames: tuple[Frame, ...],
        projector: ProjectorResponse | None = None,
    ):
        self.path = Path(path)
        self.manifest = manifest
        self.geometry = geometry
        self.camera = camera
        self.background_reflectance = float(manifest.get("background", {}).get("reflectance", 1.0))
        self.phase_increases = manifest.get("fringes", {}).get("phase_increases")
        cal = manifest.get("calibration_object")
        self.calibration_height_mm = float(cal["height_mm"]) if cal is not None else None
        self.calibration_edge_regions = tuple(
            tuple(int(v) for v in r) for r in (cal or {}).get("edge_regions_px", ())
        )
        self.projector_response = projector
        self.projector_precompensated = bool(
            manifest.get("projector", {}).get("precompensated", False)
        )
        self.metadata = dict(manifest.get("metadata", {}))
        self.frames = frames

    def __repr__(self) -> str:
        g = self.geometry
        return (
            f"Scan({str(self.path)!r}: {len(self.frames)} frames, {len(g.azimuths_deg)} "
            f"azimuths, {g.width}x{g.height}, {self.camera.bit_depth}-bit)"
        )

    # -- selection
    def select(
        self, role: str, azimuth_deg: float | None = None, period_mm: float | None = None
    ) -> list[Frame]:
        """Frames of one role, optionally at one azimuth and/or one period.

        Azimuth (mod 360) and period match within 1e-6.  Sorted by azimuth in
        geometry order, then period coarsest first, then step_index (dark
        frames: manifest order).

        Raises
        ------
        ValueError
            Unknown role, or an azimuth that is not a geometry azimuth.
        """
        if role not in ROLES:
            raise ValueError(f"unknown role {role!r}; expected one of {', '.join(ROLES)}")
        ai = self.geometry.azimuth_index(azimuth_deg) if azimuth_deg is not None else None
        out = [
            f
            for f in self.frames
            if f.role == role
            and (ai is None or f.azimuth_index == ai)
            and (
                period_mm is None
                or (f.period_mm is not None and abs(f.period_mm - period_mm) <= PERIOD_TOL_MM)
            )
        ]
        out.sort(
            key=lambda f: (
                -1 if f.azimuth_index is None else f.azimuth_index,
                -(f.period_mm or 0.0),
                f.step_index or 0,
                f.index,
            )
        )
        return out

    def has(self, role: str) -> bool:
        """True if the scan has at least one frame of ``role``."""
        if role not in ROLES:
            raise ValueError(f"unknown role {role!r}; expected one of {', '.join(ROLES)}")
        return any(f.role == role for f in self.frames)

    def periods(self, role: str = "fringe") -> tuple[float, ...]:
        """The distinct fringe periods of a role in mm, coarsest first."""
        if role not in FRINGE_ROLES:
            raise ValueError(f"periods: {role!r} is not a fringe role ({', '.join(FRINGE_ROLES)})")
        return tuple(sorted({f.period_mm for f in self.frames if f.role == role}, reverse=True))

    def phase_steps(self, role: str = "fringe") -> int | None:
        """N, the phase steps per (azimuth, period) of a fringe role (the same for all its
        periods and azimuths in a valid scan); None without frames of the role."""
        if role not in FRINGE_ROLES:
            raise ValueError(
                f"phase_steps: {role!r} is not a fringe role ({', '.join(FRINGE_ROLES)})"
            )
        steps = {f.step_index for f in self.frames if f.role == role}
        return len(steps) if steps else None

    def nominal_step_deg(self, role: str = "fringe") -> float | None:
        """The nominal phase step of a fringe role (degrees; None without frames of the role).
        A valid scan has one per period; this is that of the finest period."""
        if role not in FRINGE_ROLES:
            raise ValueError(
                f"nominal_step_deg: {role!r} is not a fringe role ({', '.join(FRINGE_ROLES)})"
            )
        frames = [f for f in self.frames if f.role == role]
        if not frames:
            return None
        finest = min(f.period_mm for f in frames)
        return next(f.nominal_step_deg for f in frames if f.period_mm == finest)

    # -- pixel data
    def _frame(self, frame: Frame | int) -> Frame:
        if isinstance(frame, (int, np.integer)) and not isinstance(frame, bool):
            return self.frames[int(frame)]
        if not isinstance(frame, Frame):
            raise TypeError(f"expected a Frame or a frame index, got {type(frame).__name__}")
        return frame

    def _decode(self, frame: Frame) -> tuple[np.ndarray | None, list[str]]:
        try:
            image = read_image(frame.path, mapped=True)  # uncompressed TIFF: a memory map
        except ImageFileError as exc:
            return None, [f"{frame.label}: {exc.reason}"]
        g, cam = self.geometry, self.camera
        problems = []
        if image.ndim != 2:
            problems.append(
                f"{frame.label}: decoded to shape {image.shape}; expected a grayscale (H, W) image"
            )
        elif image.shape != g.shape:
            problems.append(
                f"{frame.label}: size {image.shape[1]}x{image.shape[0]} (width x "
                f"height), expected {g.width}x{g.height} from geometry"
            )
        if image.dtype != cam.dtype:
            problems.append(
                f"{frame.label}: decoded to {image.dtype}, expected {cam.dtype} for "
                f"camera.bit_depth {cam.bit_depth}"
            )
        elif cam.bit_depth not in (8, 16) and image.size:
            peak = int(image.max())
            if peak > cam.full_scale:
                problems.append(
                    f"{frame.label}: value {peak} exceeds the {cam.bit_depth}-bit "
                    f"full scale {cam.full_scale} (values are stored as raw counts, "
                    "not scaled to 16 bits)"
                )
        return (None if problems else image), problems

    def read(self, frame: Frame | int) -> np.ndarray:
        """Decode one frame and check it.

        Parameters
        ----------
        frame : Frame or int
            A frame of this scan, or its index.

        Returns
        -------
        ndarray, shape (H, W), uint8 (8-bit camera) or uint16
            Raw stored values, at most ``camera.full_scale``.  An uncompressed TIFF frame
            comes back as a copy-on-write memory map of its file (nothing decoded; writing
            into it never changes the file), any other as a decoded array.

        Raises
        ------
        ScanFormatError
            Missing, truncated or corrupt file, wrong size or dtype, or values
            above full scale; the message names the frame and its file.
        """
        frame = self._frame(frame)
        image, problems = self._decode(frame)
        if problems:
            raise ScanFormatError(self.path, problems)
        return image

    def read_normalized(self, frame: Frame | int) -> np.ndarray:
        """``read(frame) / full_scale`` as float32 in [0, 1] (stored values, not linearized)."""
        raw = self.read(frame)
        # divide (not multiply by the reciprocal) so that full scale maps to exactly 1.0
        return raw.astype(np.float32) / np.float32(self.camera.full_scale)

    def read_stack(self, frames: Sequence[Frame | int], *, normalized: bool = False) -> np.ndarray:
        """Several frames as one ``(K, H, W)`` array (uint as stored, or float32 normalized)."""
        frames = [self._frame(f) for f in frames]
        dtype = np.float32 if normalized else self.camera.dtype
        out = np.empty((len(frames),) + self.geometry.shape, dtype=dtype)
        for k, f in enumerate(frames):
            out[k] = self.read_normalized(f) if normalized else self.read(f)
        return out

    def verify(self, *, workers: int | None = None) -> None:
        """Decode every frame; raise one ScanFormatError listing every bad frame.

        Parameters
        ----------
        workers : int, optional
            Decoding threads (default: up to 8).  Decoding releases the GIL.
        """
        workers = workers or min(8, os.cpu_count() or 1)
        with ThreadPoolExecutor(max_workers=workers) as pool:
            results = list(pool.map(lambda f: self._decode(f)[1], self.frames))
        problems = [p for r in results for p in r]
        if problems:
            raise ScanFormatError(self.path, problems)
