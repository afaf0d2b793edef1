"""The journal of a scan in progress, and what resuming an interrupted scan checks.

Nothing is lost.  :class:`~acquisition.scan.writer.ScanWriter` writes each
frame atomically as it is captured and journals the manifest in
``scan.json.partial`` after each one.  After an interruption (Ctrl-C, a device
fault, a power cut, ``kill -9``) ``run_scan(..., resume=True)`` reads the
journal (:func:`_read_journal`), checks that it belongs to the same rig settings and plan
(:func:`_compare_journal`), keeps the longest run of journaled frames that still decode
(:func:`_restorable`), and captures the rest in plan order (:class:`_ResumingWriter` takes
the kept frames over), so the result equals an uninterrupted scan: no frame lost, none
duplicated.  Beside the scan: the event log (``acquisition.log``) and the folder lock.
See ACQUISITION.md.
"""

from __future__ import annotations

import contextlib
import json
import os
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

from ..devices.base import angle_difference
from ..errors import ImageFileError, ReliefscanError
from ..scan.imageio import read_image
from ..scan.model import FRINGE_ROLES, Camera, Geometry
from ..scan.writer import ScanWriter
from .sequence import Capture

__all__ = ["ResumeError", "LOG_NAME", "LOCK_NAME"]

LOG_NAME = "acquisition.log"
LOCK_NAME = ".reliefscan.lock"


class ResumeError(ReliefscanError):
    """An interrupted scan cannot be continued with this rig or plan (or needs ``resume``)."""


class _ResumingWriter(ScanWriter):
    """A ScanWriter that can take over the frames of an interrupted scan.

    ``adopt`` lists journaled frame entries whose files were verified; they are
    recorded as if ``add_frame`` had written them, without rewriting the files.
    The journal is not rewritten until they all are, so an interruption here
    cannot shorten it.  (This reaches into ScanWriter's bookkeeping; the
    result is checked against the journal, so a change there fails loudly.)
    """

    def __init__(self, folder, *, adopt: list[dict] = (), **kwargs):
        self._adopting = True
        try:
            super().__init__(folder, **kwargs)
            for entry in adopt:
                self._adopt(entry)
        finally:
            self._adopting = False
        if [f.to_manifest() for f in self._frames] != list(adopt):
            raise RuntimeError(
                "resuming: the restored frame list differs from the journal "
                "(ScanWriter's bookkeeping changed?)"
            )
        self._journal()

    def _journal(self) -> None:
        if getattr(self, "_adopting", False):
            return
        super()._journal()

    def _adopt(self, entry: dict) -> None:
        role = entry["role"]
        az_idx = az = period = step = nominal = None
        if role != "dark":
            az_idx = self.geometry.azimuth_index(entry["azimuth_deg"])
            az = self.geometry.azimuths_deg[az_idx]
        if role in FRINGE_ROLES:
            period = self._period(float(entry["period_mm"]))
            step, nominal = int(entry["step_index"]), float(entry["nominal_step_deg"])
        self._record(role, entry["file"], az_idx, az, period, step, nominal)


class _Log:
    """Append-only JSON lines next to the scan: start, resume, scene changes, faults, end."""

    def __init__(self, folder: Path):
        self.path = folder / LOG_NAME

    def __call__(self, event: str, **fields) -> None:
        rec = {"time": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "event": event, **fields}
        try:
            with open(self.path, "a", encoding="utf-8") as f:
                f.write(json.dumps(rec, default=str) + "\n")
        except OSError:
            pass  # the log is a courtesy; never fail a scan for it


@contextlib.contextmanager
def _folder_lock(folder: Path):
    """One writer per scan folder (released by the OS if the process dies)."""
    try:
        import fcntl
    except ImportError:  # pragma: no cover - Windows
        yield
        return
    path = folder / LOCK_NAME
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            raise ResumeError(f"{folder}: another scan is writing to this folder") from None
        yield
    finally:
        os.close(fd)


def _clean_temporaries(folder: Path) -> int:
    """Remove hidden temporary files left by an atomic write that was killed mid-way."""
    n = 0
    for d in (folder, folder / "frames"):
        if d.is_dir():
            for p in d.glob(".*.tmp-*"):
                with contextlib.suppress(OSError):
                    p.unlink()
                    n += 1
    return n


def _read_journal(path: Path) -> dict:
    try:
        journal = json.loads(path.read_text("utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ResumeError(
            f"{path}: the journal cannot be read ({exc}); the frames are still "
            "in frames/, but this scan cannot be resumed automatically"
        ) from None
    if not isinstance(journal, dict) or not isinstance(journal.get("frames"), list):
        raise ResumeError(f"{path}: not a scan journal (no frames list)")
    return journal


def _same(a, b, tol=1e-6) -> bool:
    if a is None or b is None:
        return a is None and b is None
    return abs(float(a) - float(b)) <= tol


def _matches(entry: Any, cap: Capture) -> bool:
    if not isinstance(entry, dict) or entry.get("role") != cap.role:
        return False
    if cap.azimuth_deg is None:
        return "azimuth_deg" not in entry
    return (
        isinstance(entry.get("azimuth_deg"), (int, float))
        and angle_difference(entry["azimuth_deg"], cap.azimuth_deg) <= 1e-6
        and _same(entry.get("period_mm"), cap.period_mm)
        and entry.get("step_index") == cap.step_index
        and _same(entry.get("nominal_step_deg"), cap.nominal_step_deg)
    )


def _frame_ok(folder: Path, entry: dict, camera: Camera, shape, verify: str) -> str | None:
    """None if the journaled frame's file is intact, else what is wrong."""
    file = entry.get("file")
    if not isinstance(file, str) or file.startswith("/") or ".." in Path(file).parts:
        return f"bad file name {file!r}"
    path = folder / file
    try:
        if verify == "header":
            from ..scan.imageio import read_header

            h = read_header(path)
            if (h.height, h.width) != tuple(shape):
                return f"{file}: size {h.width}x{h.height}"
            return None
        img = read_image(path)
    except ImageFileError as exc:
        return f"{file}: {exc.reason}"
    if img.shape != tuple(shape) or img.dtype != camera.dtype:
        return f"{file}: decodes to {img.dtype} {img.shape}"
    if camera.bit_depth not in (8, 16) and img.size and int(img.max()) > camera.full_scale:
        return f"{file}: values above the {camera.bit_depth}-bit full scale"
    return None


def _restorable(
    journal: dict, captures: list[Capture], folder: Path, camera: Camera, shape, verify: str
) -> tuple[list[dict], str | None]:
    """The journaled frames to keep (the longest intact prefix) and why the rest is not kept."""
    entries = journal["frames"]
    if len(entries) > len(captures):
        raise ResumeError(
            f"{folder}: the journal lists {len(entries)} frames but the plan has "
            f"only {len(captures)}; it was started with another plan"
        )
    for i, (entry, cap) in enumerate(zip(entries, captures)):
        if not _matches(entry, cap):
            name = entry.get("file") if isinstance(entry, dict) else repr(entry)
            raise ResumeError(
                f"{folder}: journaled frame {i} ({name}) is not the plan's "
                f"frame {i} ({cap.label}); the scan was started "
                "with another plan (pass the same plan, or none to use the "
                "journal's)"
            )
    with ThreadPoolExecutor(max_workers=min(8, (os.cpu_count() or 2))) as pool:
        problems = list(pool.map(lambda e: _frame_ok(folder, e, camera, shape, verify), entries))
    for i, p in enumerate(problems):
        if p is not None:
            return entries[:i], f"frame {i}: {p}"
    return list(entries), None


def _manifest_sections(
    geometry: Geometry,
    camera: Camera,
    background: float,
    phase_increases,
    calibration_height,
    projector=None,
    edge_regions=None,
) -> dict:
    m = {
        "geometry": geometry.to_manifest(),
        "camera": camera.to_manifest(),
        "background": {"reflectance": background},
    }
    if phase_increases is not None:
        m["fringes"] = {"phase_increases": phase_increases}
    if calibration_height is not None:
        m["calibration_object"] = {"height_mm": calibration_height}
        if edge_regions:
            m["calibration_object"]["edge_regions_px"] = [list(r) for r in edge_regions]
    if projector is not None:
        from ..scan import projector_section

        m["projector"] = projector_section(projector)
    return json.loads(json.dumps(m))


def _compare_journal(journal: dict, expected: dict, plan_dict: dict, folder: Path) -> None:
    problems = []
    for k, v in expected.items():
        got = journal.get(k)
        if json.loads(json.dumps(got)) != v and not _close(got, v):
            problems.append(f"{k} {json.dumps(got)} (the rig now gives {json.dumps(v)})")
    for k in ("fringes", "calibration_object", "projector"):
        if k in journal and k not in expected:
            problems.append(f"{k} {json.dumps(journal[k])} (the plan now has none)")
    old = (journal.get("metadata") or {}).get("acquisition", {}).get("plan")
    if isinstance(old, dict):
        skip = {"home_stage", "elevation_mm"}
        diff = sorted(
            k for k in set(old) | set(plan_dict) if k not in skip and old.get(k) != plan_dict.get(k)
        )
        if diff:
            problems.append(
                "plan " + ", ".join(f"{k}: {old.get(k)!r} → {plan_dict.get(k)!r}" for k in diff)
            )
    if problems:
        raise ResumeError(
            f"{folder}: cannot resume: the interrupted scan was taken with other "
            "settings: " + "; ".join(problems)
        )


def _close(a, b) -> bool:
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_close(a[k], b[k]) for k in a)
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(_close(x, y) for x, y in zip(a, b))
    if (
        isinstance(a, (int, float))
        and isinstance(b, (int, float))
        and not isinstance(a, bool)
        and not isinstance(b, bool)
    ):
        return abs(a - b) <= 1e-9 * max(1.0, abs(a), abs(b))
    return a == b


def _journal_count(path: Path) -> int | str:
    try:
        return len(json.loads(path.read_text("utf-8"))["frames"])
    except Exception:
        return "?"
