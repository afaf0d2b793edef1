"""The resumable run: :func:`run_scan` drives a rig (:mod:`acquisition.capture.rig`)
through the plan's frame order (:mod:`.sequence`) and writes a scan folder (format v1),
journaled so that an interrupted scan continues where it stopped (:mod:`.journal`).
See ACQUISITION.md.
"""

from __future__ import annotations

import contextlib
import json
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np

from .. import __version__
from ..devices.base import angle_difference
from ..devices.errors import DeviceError
from ..errors import ReliefscanError
from ..scan.model import MANIFEST_NAME, PARTIAL_NAME, Camera, Geometry
from .journal import (
    LOCK_NAME,
    LOG_NAME,
    ResumeError,
    _clean_temporaries,
    _compare_journal,
    _folder_lock,
    _journal_count,
    _Log,
    _manifest_sections,
    _read_journal,
    _restorable,
    _ResumingWriter,
)
from .plan import Plan, PlanError, resolve_plan
from .projector import measure_projector_response
from .sequence import SCENE_PROMPTS, Capture, OperatorFn, build_sequence, rig_operator

__all__ = ["ScanResult", "ScanInterrupted", "run_scan", "rig_inputs", "check_scan_folder"]

ProgressFn = Callable[[int, int, "Capture"], None]


class ScanInterrupted(ReliefscanError):
    """A device fault stopped a scan; the frames captured so far are kept.

    Attributes
    ----------
    folder : Path
    frames_kept : int
        Frames on disk and in the journal.
    total : int
        Frames of the complete scan.
    cause : ReliefscanError
        The device error (also ``__cause__``).
    """

    def __init__(
        self, folder, frames_kept: int, total: int, capture: "Capture | None", cause: BaseException
    ):
        self.folder = Path(folder)
        self.frames_kept = frames_kept
        self.total = total
        self.capture = capture
        self.cause = cause
        super().__init__(str(folder), frames_kept, total, str(cause))

    def __str__(self) -> str:
        at = f" at {self.capture.label}" if self.capture is not None else ""
        return (
            f"scan stopped{at}: {self.cause}; {self.frames_kept} of {self.total} frames "
            f"are kept in {self.folder}; continue with resume (reliefscan scan ... --resume)"
        )

    def __reduce__(self):
        return (ReliefscanError, (str(self),))


@dataclass(frozen=True)
class ScanResult:
    """What :func:`run_scan` did."""

    path: Path
    """The scan folder (with scan.json when complete)."""
    total: int
    """Frames of the complete scan."""
    restored: int
    """Frames kept from an interrupted run."""
    captured: int
    """Frames captured by this run."""
    seconds: float
    already_complete: bool = False
    """The folder held a complete scan already (resume had nothing to do)."""


_SCAN_ENTRIES = (MANIFEST_NAME, PARTIAL_NAME, LOG_NAME, "frames")
"""What ``overwrite`` removes from a scan folder (nothing else in it is touched)."""


def rig_inputs(rig_source) -> list:
    """What a scan reads besides its devices, for :mod:`acquisition.safety`: the rig file,
    and the folder of a camera that replays an image sequence (``device = "dir/img_%03d.png"``)."""
    from ..safety import Input

    if rig_source is None or isinstance(rig_source, Mapping):
        return []
    text = os.fspath(rig_source)
    if text.startswith("sim:"):
        return []
    out = [Input(Path(text), "rig file")]
    try:
        from .rig import load_rig_file

        device = (load_rig_file(text).get("camera") or {}).get("device")
    except Exception:  # noqa: BLE001 - open_rig reports a bad rig file
        device = None
    if isinstance(device, str) and not device.startswith("/dev/") and os.sep in device:
        folder = Path(device).parent
        if not folder.is_absolute():
            folder = Path(text).parent / folder
        if folder.is_dir():
            out.append(Input(folder, "camera image-sequence folder", whole=True))
    return out


def check_scan_folder(folder, inputs=(), *, overwrite: bool = False) -> None:
    """Output safety of a scan folder (:mod:`acquisition.safety`), before any device moves:
    the folder must not be, contain or lie inside an input; ``overwrite`` replaces only a scan
    reliefscan wrote (marker kind "scan", or a legacy reliefscan scan), and removes only the
    scan's own entries (scan.json, its journal, the log, frames/)."""
    from .. import safety

    folder = Path(folder)
    safety.check_output(
        folder, inputs, kinds=("scan",), overwrite=False, partial=False, allow_nonempty=True
    )
    if (
        overwrite
        and os.path.isdir(folder)
        and any(os.path.lexists(folder / n) for n in _SCAN_ENTRIES)
    ):
        kind, _ = safety.folder_kind(folder)
        if kind != "scan":
            what = f"a reliefscan {kind} folder" if kind else "not a scan reliefscan wrote"
            raise safety.OutputSafetyError(
                folder,
                f"is {what} (no {safety.MARKER_NAME} of kind scan); --overwrite only "
                "replaces a scan captured by reliefscan scan: remove it yourself or "
                "choose another folder",
            )


def _prepare_folder(folder: Path, overwrite: bool) -> None:
    if overwrite:
        import shutil

        for name in (MANIFEST_NAME, PARTIAL_NAME, LOG_NAME):
            with contextlib.suppress(FileNotFoundError):
                (folder / name).unlink()
        if (folder / "frames").is_dir():
            shutil.rmtree(folder / "frames")
        return
    frames = folder / "frames"
    if frames.is_dir() and any(frames.iterdir()):
        raise ResumeError(
            f"{folder}: holds frames/ but no scan journal; refusing to mix scans "
            "(choose another folder, or overwrite)"
        )


def run_scan(
    rig,
    plan: Plan | None,
    folder: str | os.PathLike,
    *,
    resume: bool = False,
    overwrite: bool = False,
    progress: ProgressFn | None = None,
    operator: OperatorFn | None = None,
    metadata: Mapping[str, Any] | None = None,
    fsync: bool = True,
    verify: str = "decode",
    frame_format: str | None = None,
) -> ScanResult:
    """Scan with ``rig`` into ``folder`` (format v1), or continue an interrupted scan.

    Parameters
    ----------
    rig : acquisition.capture.rig.Rig
        An open rig (:func:`acquisition.capture.rig.open_rig`).
    plan : Plan or None
        What to capture; unset fields come from the rig's default plan and the
        built-in one.  On resume, None means the plan the scan was started with.
    folder : path
        The scan folder (created if needed).
    resume : bool
        Continue the interrupted scan in ``folder`` (its ``scan.json.partial``);
        start one if there is none; do nothing if the scan is complete.
    overwrite : bool
        Replace a scan (complete or not) in ``folder``.
    progress : callable, optional
        ``progress(done, total, capture)`` after each frame (``done`` counts
        kept frames too).
    operator : callable, optional
        ``operator(scene, message)``, called where a real rig needs the scene
        changed (return when done; raise to abort).  Default: ask on the
        terminal if there is one.  The simulated rig changes scenes itself.
    metadata : dict, optional
        Manifest metadata (over the rig's and the plan's).  On resume the
        journal's metadata is kept.
    fsync : bool
        Flush every frame to disk before it counts as captured.
    verify : {"decode", "header"}
        How resume checks the journaled frames: decode every one, or read headers only.
    frame_format : {"tiff", "png"}, optional
        How frames are stored (:class:`~acquisition.scan.writer.ScanWriter`); default
        uncompressed TIFF, or on resume the kind of the frames already captured.

    Returns
    -------
    ScanResult

    Raises
    ------
    ScanInterrupted
        A device error stopped the scan; the captured frames are kept (resume).
    ResumeError
        ``folder`` holds an interrupted scan and ``resume`` is false, or the
        interrupted scan cannot be continued with this rig and plan.
    PlanError, RigConfigError
        Invalid plan, or a plan the rig cannot carry out.
    KeyboardInterrupt
        Ctrl-C: frames captured so far are kept (resume).
    """
    t0 = time.perf_counter()
    if verify not in ("decode", "header"):
        raise ValueError(f"verify {verify!r}; expected 'decode' or 'header'")
    folder = Path(folder)
    check_scan_folder(folder, rig_inputs(getattr(rig, "source", None)), overwrite=overwrite)
    manifest_path, partial_path = folder / MANIFEST_NAME, folder / PARTIAL_NAME
    journal = None
    if not overwrite:
        if manifest_path.exists():
            if resume:
                from ..scan import load_scan

                scan = load_scan(folder)
                return ScanResult(
                    folder,
                    len(scan.frames),
                    len(scan.frames),
                    0,
                    time.perf_counter() - t0,
                    already_complete=True,
                )
            raise ResumeError(
                f"{folder}: holds a complete scan (scan.json); choose another "
                "folder or overwrite it"
            )
        if partial_path.exists():
            if not resume:
                n = _journal_count(partial_path)
                raise ResumeError(
                    f"{folder}: holds an interrupted scan ({PARTIAL_NAME}, {n} "
                    "frames); continue it with resume (--resume) or start over "
                    "with overwrite (--overwrite)"
                )
            journal = _read_journal(partial_path)
    if journal is not None and plan is None:
        old = (journal.get("metadata") or {}).get("acquisition", {}).get("plan")
        if isinstance(old, dict):
            plan = Plan.from_dict(old, where=f"{partial_path}: metadata.acquisition.plan")
    resolved = resolve_plan(plan, rig)
    captures = build_sequence(resolved)
    plan_dict = json.loads(json.dumps(resolved.to_dict()))

    operator = rig_operator(
        rig,
        operator,
        "this rig needs an operator to change what lies under the "
        "camera (object, background, calibration plate); pass an "
        "operator callback, or run on a terminal",
    )

    camera = rig.camera
    shape = tuple(camera.shape)
    geometry = Geometry(
        pixel_pitch_mm=rig.pixel_pitch_mm,
        height=shape[0],
        width=shape[1],
        polar_angle_deg=rig.polar_angle_deg,
        azimuths_deg=resolved.azimuths_deg,
    )
    cam = Camera(
        bit_depth=camera.bit_depth, response=camera.response, exposures_averaged=resolved.averaging
    )
    periods = bool(resolved.periods_mm)
    phase_increases = rig.phase_increases if periods else None
    cal_height = rig.calibration_height_mm if (periods and resolved.calibration_plate) else None
    cal_edges = (
        [list(r) for r in getattr(rig, "calibration_edge_regions", ())]
        if cal_height is not None
        else []
    )
    background = float(rig.background_reflectance)

    if resolved.projector_calibration is not None and resolved.projector_calibration != "ramp":
        projector = _projector_section(resolved, rig, journal, operator, None)
    elif resolved.projector_calibration == "ramp" and journal is not None:
        projector = journal.get("projector")
        if not isinstance(projector, dict):
            raise ResumeError(
                f"{folder}: the plan measures the projector response at the "
                "start, but the interrupted scan's journal records none"
            )
    else:
        projector = None  # none, or the ramp still to be measured (under the folder lock)
    if journal is not None:
        _compare_journal(
            journal,
            _manifest_sections(
                geometry, cam, background, phase_increases, cal_height, projector, cal_edges
            ),
            plan_dict,
            folder,
        )
        meta = dict(journal.get("metadata") or {})
    else:
        meta = {
            "object": "",
            "collection_number": "",
            "operator": "",
            "date": time.strftime("%Y-%m-%d"),
            "notes": "",
        }
        meta.update(getattr(rig, "metadata", None) or {})
        meta.update(resolved.metadata or {})
        meta.update(metadata or {})
        meta["acquisition"] = {
            "software": f"reliefscan {__version__}",
            "rig": rig.describe(),
            "plan": plan_dict,
        }

    folder.mkdir(parents=True, exist_ok=True)
    log = _Log(folder)
    with _folder_lock(folder):
        adopt: list[dict] = []
        if journal is not None:
            _clean_temporaries(folder)
            adopt, why = _restorable(journal, captures, folder, cam, shape, verify)
            log(
                "resume",
                kept=len(adopt),
                journaled=len(journal["frames"]),
                total=len(captures),
                dropped=why,
            )
        else:
            _prepare_folder(folder, overwrite)
            from ..safety import write_marker

            write_marker(folder, "scan")
            log("start", total=len(captures), rig=getattr(rig, "source", None))
        if resolved.projector_calibration == "ramp" and projector is None:
            projector = _projector_section(resolved, rig, None, operator, log)
        if projector is not None:  # the fringes are pre-compensated from the first frame on
            from ..scan.projector_response import ProjectorResponse

            rig.projector.precompensate(ProjectorResponse.from_manifest(projector["response"]))
            if journal is None:  # record the driver's state with its pre-compensation
                meta.setdefault("acquisition", {})["rig"] = rig.describe()
        if frame_format is None:  # a resumed scan goes on as it began
            frame_format = (
                "png" if adopt and str(adopt[-1].get("file", "")).endswith(".png") else "tiff"
            )
        writer = _ResumingWriter(
            folder,
            adopt=adopt,
            geometry=geometry,
            camera=cam,
            frame_format=frame_format,
            background_reflectance=background,
            phase_increases=phase_increases,
            calibration_height_mm=cal_height,
            calibration_edge_regions=cal_edges or None,
            metadata=meta,
            overwrite=True,
            fsync=fsync,
            projector=projector,
        )
        done = len(adopt)
        if progress and done:
            progress(done, len(captures), captures[done - 1])
        current = None
        try:
            with writer:
                runner = _Runner(rig, resolved, operator, log, resumed=journal is not None)
                for cap in captures[done:]:
                    current = cap
                    image = runner.capture(cap)
                    writer.add_frame(image, cap.role, **cap.writer_args())
                    done += 1
                    if progress:
                        progress(done, len(captures), cap)
                current = None
        except ReliefscanError as exc:
            log("interrupted", kept=done, error=str(exc))
            if current is None:
                raise  # validation at close: not a device fault
            raise ScanInterrupted(folder, done, len(captures), current, exc) from exc
        except BaseException as exc:
            log("interrupted", kept=done, error=f"{type(exc).__name__}: {exc}")
            raise
        log("complete", frames=done)
    with contextlib.suppress(OSError):
        (folder / LOCK_NAME).unlink()
    return ScanResult(
        folder, len(captures), len(adopt), len(captures) - len(adopt), time.perf_counter() - t0
    )


def _projector_section(plan: Plan, rig, journal: dict | None, operator, log) -> dict | None:
    """The manifest's ``projector`` section the plan asks for (None: none), measuring the
    response first for ``"ramp"`` (on resume: the journal's)."""
    what = plan.projector_calibration
    if what is None:
        return None
    if what == "ramp":
        if journal is not None and isinstance(journal.get("projector"), dict):
            return journal["projector"]
        cal = measure_projector_response(rig, operator=operator)
        log(
            "projector calibration",
            response=cal.response.to_manifest(),
            residual_rms=cal.residual_rms,
        )
        return {
            "response": cal.response.to_manifest(),
            "precompensated": True,
            "source": "ramp at the start of the scan",
        }
    from ..reconstruction.calibration import CalibrationError, load_projector_response

    try:
        response = load_projector_response(what)
    except CalibrationError as exc:
        raise PlanError(f"plan: projector_calibration: {exc}") from None
    return {"response": response.to_manifest(), "precompensated": True, "source": str(what)}


class _Runner:
    """Drives the devices for each capture, changing only what differs from the last one."""

    def __init__(self, rig, plan: Plan, operator: OperatorFn | None, log: _Log, resumed: bool):
        self.rig, self.plan, self.operator, self.log = rig, plan, operator, log
        self.resumed = resumed
        self.scene: str | None = None
        self.azimuth: float | None = None
        self.exposure: float | None = None
        self.started = False

    def _start(self) -> None:
        rig, plan = self.rig, self.plan
        if plan.home_stage:
            rig.stage.home()
        if plan.elevation_mm is not None:
            if getattr(rig, "elevation", None) is None:
                from ..devices.errors import RigConfigError

                raise RigConfigError("plan: elevation_mm needs an elevation stage in the rig file")
            rig.elevation.move_to(plan.elevation_mm)
        if plan.gain is not None:
            rig.camera.gain = plan.gain
        self.started = True

    def capture(self, cap: Capture) -> np.ndarray:
        rig, plan = self.rig, self.plan
        if not self.started:
            self._start()
        if cap.scene != self.scene:
            if getattr(rig, "needs_operator", False):
                message = SCENE_PROMPTS[cap.scene]
                if self.scene is None and self.resumed:
                    message = f"Resuming the scan. {message}"
                self.operator(cap.scene, message)
            rig.set_scene(cap.scene)
            self.log("scene", scene=cap.scene, frame=cap.index)
            self.scene = cap.scene
        if cap.azimuth_deg is not None and (
            self.azimuth is None or angle_difference(self.azimuth, cap.azimuth_deg) > 1e-9
        ):
            self.azimuth = None
            rig.stage.move_to(cap.azimuth_deg)
            pos = rig.stage.position_deg()
            if angle_difference(pos, cap.azimuth_deg) > rig.stage.tolerance:
                raise DeviceError(
                    rig.stage.name,
                    f"at {pos:g}° after the move to {cap.azimuth_deg:g}°",
                    port=getattr(rig.stage, "port", None),
                )
            self.azimuth = cap.azimuth_deg
        exp = plan.exposure_ms or {}
        want = exp.get(cap.light, exp.get("default"))
        if want is not None and want != self.exposure:
            rig.camera.exposure_ms = want
            self.exposure = want
        rig.projector.show(cap.pattern)
        return rig.camera.capture(plan.averaging, key=cap.key)
