"""Scan format v1, writing: :class:`ScanWriter` writes a scan atomically, frame by frame,
journaling the manifest so an interrupted acquisition loses nothing it captured.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import ScanFormatError
from .imageio import write_json_atomic, write_png, write_tiff
from .model import (
    FORMAT,
    FORMAT_VERSION,
    FRAMES_DIR,
    FRINGE_ROLES,
    MANIFEST_NAME,
    MAX_PHASE_STEPS,
    PARTIAL_NAME,
    PER_AZIMUTH_ROLES,
    PERIOD_TOL_MM,
    PHASE_DIRECTIONS,
    ROLES,
    Camera,
    Frame,
    Geometry,
    _describe_key,
    _is_int,
    _is_number,
    _num,
)
from .projector_response import ProjectorResponse
from .validation import manifest_problems

__all__ = ["FRAME_FORMATS", "ScanWriter", "projector_section"]

FRAME_FORMATS = ("tiff", "png")
"""How ScanWriter stores frames: uncompressed TIFF (the default) or PNG."""


# ----------------------------------------------------------------------------- writing


def projector_section(projector: dict) -> dict:
    """The manifest's ``projector`` section from ``{"response", "precompensated", "source"}``.

    Raises ValueError (naming the key) on a bad response or keys."""
    if not isinstance(projector, dict):
        raise ValueError(f"projector: expected a dict, got {projector!r}")
    extra = sorted(set(projector) - {"response", "precompensated", "source"})
    if extra or "response" not in projector or "precompensated" not in projector:
        raise ValueError(
            f"projector: expected keys response, precompensated (and source), got "
            f"{sorted(projector)}"
        )
    r = projector["response"]
    r = r if isinstance(r, ProjectorResponse) else ProjectorResponse.from_manifest(r)
    out = {"response": r.to_manifest(), "precompensated": bool(projector["precompensated"])}
    if projector.get("source") is not None:
        out["source"] = str(projector["source"])
    return out


class ScanWriter:
    """Writes a scan folder frame by frame.

    Every frame file and every manifest is written atomically.  After each
    frame the manifest so far is journaled as ``scan.json.partial``; the final
    ``scan.json`` is written by :meth:`close` only after the whole scan
    validates.  Used as a context manager, :meth:`close` runs on a clean exit;
    on an exception the frames already written stay on disk with the journal.

    Parameters
    ----------
    folder : path
        The scan folder (created if needed, with ``frames/`` inside).
    geometry, camera
        The rig; frames must be ``geometry.shape`` and ``camera.dtype``.
    background_reflectance : float
        0 < r <= 1.
    phase_increases : {"toward_light", "away_from_light"}, optional
        Required when fringe frames are written.
    calibration_height_mm : float, optional
        Required when calibration_fringe frames are written.
    calibration_edge_regions : list of [row0, row1, col0, col1], optional
        Windows of the calibration object's frames that each hold one printed slanted edge
        (manifest ``calibration_object.edge_regions_px``; needs ``calibration_height_mm``).
    metadata : dict, optional
        Free JSON-serializable metadata.
    projector : dict, optional
        The manifest's optional ``projector`` section: ``{"response": ProjectorResponse or its
        manifest dict, "precompensated": bool, "source": str (optional)}``.
    frame_format : {"tiff", "png"}
        Uncompressed TIFF (default: a reader maps it into memory, nothing to decode; see the
        read-cost table in the README) or PNG.
    png_compression : int
        zlib level of PNG frames, 0-9 (lossless at every level).  Default 0 (stored): camera
        noise leaves deflate little to remove — on the simulated 5 Mpx 16-bit frames level 3
        saves 18 % of the bytes but takes 3x longer to decode (88 ms vs 29 ms per frame) and
        much longer to encode, and a reconstruction decodes hundreds of frames.
    overwrite : bool
        Allow a folder that already holds a scan.json or scan.json.partial.
    fsync : bool
        Flush each file to disk before it is renamed into place.
    journal_interval_s : float
        Rewrite ``scan.json.partial`` after a frame only if this long has
        passed since the last rewrite (0 = after every frame, the default for
        acquisitions, where a frame takes far longer than the rewrite).  The
        journal is always written on an exception and when validation fails.
        Rewriting the whole manifest per frame is O(N²) over a scan, which
        dominates a fast simulated scan of a thousand frames.

    Examples
    --------
    >>> with ScanWriter(folder, geometry=g, camera=c) as w:     # doctest: +SKIP
    ...     w.add_frame(img, "white", azimuth_deg=0)
    """

    def __init__(
        self,
        folder: str | os.PathLike,
        *,
        geometry: Geometry,
        camera: Camera,
        background_reflectance: float = 1.0,
        phase_increases: str | None = None,
        calibration_height_mm: float | None = None,
        metadata: dict | None = None,
        frame_format: str = "tiff",
        overwrite: bool = False,
        fsync: bool = True,
        journal_interval_s: float = 0.0,
        png_compression: int = 0,
        projector: dict | None = None,
        calibration_edge_regions: list | None = None,
    ):
        if not isinstance(geometry, Geometry):
            raise TypeError(f"geometry must be a Geometry, got {type(geometry).__name__}")
        if not isinstance(camera, Camera):
            raise TypeError(f"camera must be a Camera, got {type(camera).__name__}")
        if not (_is_number(background_reflectance) and 0 < background_reflectance <= 1):
            raise ValueError(
                f"background_reflectance {background_reflectance!r}; expected 0 < r <= 1"
            )
        if phase_increases is not None and phase_increases not in PHASE_DIRECTIONS:
            raise ValueError(
                f"phase_increases {phase_increases!r}; expected one of "
                f"{', '.join(PHASE_DIRECTIONS)}"
            )
        if calibration_height_mm is not None and not (
            _is_number(calibration_height_mm) and calibration_height_mm > 0
        ):
            raise ValueError(f"calibration_height_mm {calibration_height_mm!r}; expected > 0")
        if calibration_edge_regions and calibration_height_mm is None:
            raise ValueError(
                "calibration_edge_regions need calibration_height_mm (the "
                "calibration object they lie on)"
            )
        self.calibration_edge_regions = [
            [int(v) for v in r] for r in (calibration_edge_regions or [])
        ]
        if frame_format not in FRAME_FORMATS:
            raise ValueError(
                f"frame_format {frame_format!r}; expected one of {', '.join(FRAME_FORMATS)}"
            )
        if isinstance(png_compression, bool) or png_compression not in range(10):
            raise ValueError(f"png_compression {png_compression!r}; expected an integer 0-9")
        self.png_compression = int(png_compression)
        self.projector = projector_section(projector) if projector is not None else None
        metadata = dict(metadata or {})
        json.dumps(metadata, allow_nan=False)  # fail now, not at the end of an acquisition
        self.folder = Path(folder)
        self.geometry = geometry
        self.camera = camera
        self.background_reflectance = float(background_reflectance)
        self.phase_increases = phase_increases
        self.calibration_height_mm = (
            float(calibration_height_mm) if calibration_height_mm is not None else None
        )
        self.metadata = metadata
        self.frame_format = frame_format
        self.fsync = fsync
        self.journal_interval_s = float(journal_interval_s)
        self._last_journal = float("-inf")
        self.manifest_path = self.folder / MANIFEST_NAME
        self.partial_path = self.folder / PARTIAL_NAME
        for p in (self.manifest_path, self.partial_path):
            if p.exists() and not overwrite:
                raise FileExistsError(
                    f"{p} exists; refusing to overwrite a scan (pass overwrite=True)"
                )
        if overwrite and self.manifest_path.exists():
            # the old manifest would describe frames this writer is about to replace
            self.manifest_path.unlink()
        (self.folder / FRAMES_DIR).mkdir(parents=True, exist_ok=True)
        self._frames: list[Frame] = []
        self._keys: dict[tuple, Frame] = {}
        self._names: set[str] = set()
        self._periods: list[float] = []
        self._n_dark = 0
        self._closed = False
        self._journal()

    @property
    def frames(self) -> tuple[Frame, ...]:
        return tuple(self._frames)

    def manifest(self) -> dict:
        """The manifest of the frames written so far."""
        m: dict[str, Any] = {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "geometry": self.geometry.to_manifest(),
            "camera": self.camera.to_manifest(),
            "background": {"reflectance": _num(self.background_reflectance)},
        }
        if self.phase_increases is not None:
            m["fringes"] = {"phase_increases": self.phase_increases}
        if self.calibration_height_mm is not None:
            m["calibration_object"] = {"height_mm": _num(self.calibration_height_mm)}
            if self.calibration_edge_regions:
                m["calibration_object"]["edge_regions_px"] = self.calibration_edge_regions
        if self.projector is not None:
            m["projector"] = dict(self.projector)
        m["metadata"] = dict(self.metadata)
        m["frames"] = [f.to_manifest() for f in self._frames]
        return m

    def _journal(self) -> None:
        write_json_atomic(self.partial_path, self.manifest(), fsync=self.fsync)
        self._last_journal = time.monotonic()

    def _name(self, role: str, az: float | None, period: float | None, step: int | None) -> str:
        ext = ".png" if self.frame_format == "png" else ".tif"
        if role == "dark":
            stem = f"dark_{self._n_dark:03d}"
        else:
            a = f"{int(round(az)):03d}" if float(az).is_integer() else f"{az:07.3f}"
            stem = f"a{a}_{role}"
            if period is not None:
                ptxt = f"{period:.3f}"
                if abs(float(ptxt) - period) > 1e-9:
                    ptxt = f"{period:.9g}"
                stem += f"_p{ptxt}_s{step}"
        name = f"{FRAMES_DIR}/{stem}{ext}"
        if name in self._names:  # only if two keys format alike
            name = f"{FRAMES_DIR}/{stem}_{len(self._frames):04d}{ext}"
        return name

    def _period(self, period_mm: float) -> float:
        """The period already in the scan within PERIOD_TOL_MM of ``period_mm``, else that
        one (then in the scan)."""
        period = next((q for q in self._periods if abs(q - period_mm) <= PERIOD_TOL_MM), None)
        if period is None:
            period = float(period_mm)
            self._periods.append(period)
        return period

    def _record(self, role, name, az_idx, az, period, step, nominal) -> Frame:
        """Enter a written frame file (``name`` in the folder) into the scan's frame list."""
        frame = Frame(
            index=len(self._frames),
            role=role,
            file=name,
            path=self.folder / name,
            azimuth_deg=az,
            period_mm=period,
            step_index=step,
            nominal_step_deg=nominal,
            azimuth_index=az_idx,
        )
        self._frames.append(frame)
        self._names.add(name)
        if role == "dark":
            self._n_dark += 1
        else:
            self._keys[(role, az_idx, period, step)] = frame
        return frame

    def add_frame(
        self,
        image: np.ndarray,
        role: str,
        *,
        azimuth_deg: float | None = None,
        period_mm: float | None = None,
        step_index: int | None = None,
        nominal_step_deg: float | None = None,
    ) -> Frame:
        """Write one frame and record it.

        Parameters
        ----------
        image : ndarray, shape (H, W)
            ``camera.dtype`` (uint8 for 8 bits, else uint16), values at most
            ``camera.full_scale``.
        role : str
            One of :data:`ROLES`.
        azimuth_deg : float
            Required for every role but dark; must be a geometry azimuth.
        period_mm, step_index, nominal_step_deg
            Required for fringe roles, not allowed otherwise.  step_index 0..N-1 for the
            scan's N equal steps per period (MIN_PHASE_STEPS <= N <= MAX_PHASE_STEPS).

        Returns
        -------
        Frame

        Raises
        ------
        ValueError
            Unknown role, missing or extra parameters, wrong dtype/shape/values,
            or a frame with the same (role, azimuth, period, step) already added.
        RuntimeError
            The writer is closed.
        """
        if self._closed:
            raise RuntimeError("ScanWriter is closed")
        if role not in ROLES:
            raise ValueError(f"unknown role {role!r}; expected one of {', '.join(ROLES)}")
        given = {
            "azimuth_deg": azimuth_deg,
            "period_mm": period_mm,
            "step_index": step_index,
            "nominal_step_deg": nominal_step_deg,
        }
        needed = (
            set()
            if role == "dark"
            else {"azimuth_deg"}
            if role in PER_AZIMUTH_ROLES
            else set(given)
        )
        missing = [k for k in given if k in needed and given[k] is None]
        extra = [k for k in given if k not in needed and given[k] is not None]
        if missing or extra:
            raise ValueError(
                f"add_frame({role!r}): "
                + "; ".join(
                    ([f"needs {', '.join(missing)}"] if missing else [])
                    + ([f"does not take {', '.join(extra)}"] if extra else [])
                )
            )
        az_idx = az = period = step = nominal = None
        if role != "dark":
            az_idx = self.geometry.azimuth_index(azimuth_deg)
            az = self.geometry.azimuths_deg[az_idx]
        if role in FRINGE_ROLES:
            if not (_is_number(period_mm) and period_mm > 0):
                raise ValueError(f"period_mm {period_mm!r}; expected a number > 0")
            if not (_is_int(step_index) and 0 <= step_index < MAX_PHASE_STEPS):
                raise ValueError(
                    f"step_index {step_index!r}; expected an integer 0 .. "
                    f"{MAX_PHASE_STEPS - 1} (0-based, N equal steps per period)"
                )
            if not (_is_number(nominal_step_deg) and 0 < nominal_step_deg < 180):
                raise ValueError(f"nominal_step_deg {nominal_step_deg!r}; expected 0 < step < 180")
            period = self._period(period_mm)
            step, nominal = int(step_index), float(nominal_step_deg)
        key = (role, az_idx, period, step)
        if role != "dark" and key in self._keys:
            raise ValueError(
                f"duplicate frame: {_describe_key(role, az, period, step)} was "
                f"already added as {self._keys[key].file}"
            )
        image = np.asarray(image)
        if image.dtype != self.camera.dtype:
            raise ValueError(
                f"add_frame({role!r}): dtype {image.dtype}, expected "
                f"{self.camera.dtype} for a {self.camera.bit_depth}-bit camera"
            )
        if image.shape != self.geometry.shape:
            raise ValueError(
                f"add_frame({role!r}): shape {image.shape}, expected "
                f"{self.geometry.shape} (height, width) from geometry"
            )
        if (
            self.camera.bit_depth not in (8, 16)
            and image.size
            and int(image.max()) > self.camera.full_scale
        ):
            raise ValueError(
                f"add_frame({role!r}): value {int(image.max())} exceeds the "
                f"{self.camera.bit_depth}-bit full scale {self.camera.full_scale}"
            )

        name = self._name(role, az, period, step)
        path = self.folder / name
        if self.frame_format == "png":
            write_png(path, image, compression=self.png_compression, fsync=self.fsync)
        else:
            write_tiff(path, image, fsync=self.fsync)
        frame = self._record(role, name, az_idx, az, period, step, nominal)
        if time.monotonic() - self._last_journal >= self.journal_interval_s:
            self._journal()
        return frame

    def close(self) -> Path:
        """Validate the complete scan and write ``scan.json``; return its path.

        Raises
        ------
        ScanFormatError
            The scan is incomplete or inconsistent (e.g. a role missing at an
            azimuth); the frames and ``scan.json.partial`` stay on disk.
        """
        if self._closed:
            return self.manifest_path
        manifest = self.manifest()
        problems = manifest_problems(manifest, self.folder)
        if problems:
            self._journal()
            raise ScanFormatError(self.folder, problems)
        write_json_atomic(self.manifest_path, manifest, fsync=self.fsync)
        try:
            self.partial_path.unlink()
        except FileNotFoundError:
            pass
        self._closed = True
        return self.manifest_path

    def __enter__(self) -> "ScanWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> bool:
        if exc_type is None:
            self.close()
            return False
        if not self._closed:
            try:
                self._journal()
            except Exception as jexc:  # never hide the original exception
                if hasattr(exc, "add_note"):
                    exc.add_note(f"(could not journal {self.partial_path}: {jexc})")
        return False
