"""The task of one batch item, run in a Dask worker process (or in-process).

:func:`run_item` reconstructs one scan into its ``OUT`` atomically: it claims a staging folder
``OUTROOT/<object>/.<face>.batch-<pid>-<id>`` (empty, created first so that a lab can see who
holds an item), lets :func:`acquisition.reconstruction.pipeline.reconstruct` assemble the output there (itself
in a temporary sibling, renamed when complete), adds the batch section (fingerprint,
configuration hash) to ``result.json`` (atomically), builds the viewer when asked, and only then
renames the staging folder onto ``OUT`` (an old, stale ``OUT`` is moved aside first and
removed after, :func:`acquisition.safety.replace_folder`).  A worker killed at any point leaves
``OUT`` as it was (absent, or the previous complete result) plus a staging folder, or, killed
inside replace_folder, the old result moved aside (``.<face>.old-<hex>``): the next attempt
removes both (replace_folder removes what an earlier call set aside; for a skipped item the
planning step does, :func:`remove_set_aside`).

Every exception is caught and returned in the record (status ``failed``, its message and exit
class): a bad scan must not be retried by the scheduler, only a worker that died is.
Taichi is initialised once per worker process (:func:`kernels.runtime.init` keeps its state).
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import threading
import time
import traceback
import uuid
from pathlib import Path

__all__ = ["run_item", "STAGING_INFIX", "staging_leftovers", "remove_set_aside", "exit_class_of"]

STAGING_INFIX = ".batch-"
"""Staging folders are ``.<face>.batch-<pid>-<hex>`` beside ``OUT`` (reconstruct's own
temporary sibling of it starts with two dots)."""

_CALIBRATIONS: dict = {}
_ONE_AT_A_TIME = threading.Lock()
"""One item at a time per process: a reconstruction already uses every core through Taichi,
and Taichi's runtime is one per process; a worker started with several threads runs its
items one after another (start workers with ``--nthreads 1``)."""


def exit_class_of(exc: BaseException) -> tuple[str, int]:
    """(exit class, exit status) of an exception, as ``reliefscan reconstruct`` would exit:
    ``input`` (2) for a ReliefscanError or an OS error about a path, else ``internal`` (1)."""
    from acquisition.errors import ReliefscanError

    path_errors = (
        FileNotFoundError,
        NotADirectoryError,
        IsADirectoryError,
        PermissionError,
        FileExistsError,
    )
    if isinstance(exc, (ReliefscanError, *path_errors)):
        return "input", 2
    return "internal", 1


def error_text(exc: BaseException) -> str:
    """One line: the error's message (an OS error with its path), its type for internal ones."""
    if isinstance(exc, OSError) and exc.filename is not None:
        return f"{os.fsdecode(exc.filename)}: {exc.strerror or type(exc).__name__}"
    text = " ".join(str(exc).split())
    cls, _ = exit_class_of(exc)
    if cls == "internal":
        return f"{type(exc).__name__}: {text}"[:2000]
    return text[:2000] or type(exc).__name__


def staging_leftovers(out: Path) -> list[Path]:
    """Staging folders of earlier, killed attempts at ``out`` (and reconstruct's temporary
    siblings of them)."""
    parent = out.parent
    prefixes = (f".{out.name}{STAGING_INFIX}", f"..{out.name}{STAGING_INFIX}")
    try:
        names = os.listdir(parent)
    except OSError:
        return []
    return [parent / n for n in names if n.startswith(prefixes)]


def _remove_leftover(path: Path) -> None:
    """Remove a staging folder only if it is empty or a reliefscan reconstruction folder."""
    from acquisition import safety

    if os.path.islink(path) or not path.is_dir():
        return
    if not os.listdir(path) or (safety.read_marker(path) or {}).get("kind") == "reconstruction":
        shutil.rmtree(path, ignore_errors=True)


def remove_set_aside(out: Path, outroot: Path) -> list[Path]:
    """For a skipped item: remove the old results :func:`acquisition.safety.replace_folder`
    moved aside from ``out`` (``OUTROOT/<object>/.<face>.old-<hex>``) and a killed worker left
    behind (an item that is redone has them removed by replace_folder itself).

    Only when ``out`` is ``OUTROOT/<object>/<face>`` and holds a reconstruction reliefscan
    wrote; the removal itself is :func:`acquisition.safety.remove_set_aside`.  Returns the
    folders removed.
    """
    from acquisition import safety

    out, outroot = Path(out), Path(outroot)
    if (
        os.path.islink(out)
        or not out.is_dir()
        or os.path.islink(out.parent)
        or os.path.realpath(out.parent.parent) != os.path.realpath(outroot)
        or (safety.read_marker(out) or {}).get("kind") != "reconstruction"
    ):
        return []
    return safety.remove_set_aside(out)


def _calibration(path):
    """The shared calibration, loaded once per worker (keyed by path and mtime)."""
    if path is None:
        return None
    from acquisition.reconstruction.calibration import load_calibration

    key = (str(path), os.stat(path).st_mtime_ns)
    if key not in _CALIBRATIONS:
        _CALIBRATIONS.clear()
        _CALIBRATIONS[key] = load_calibration(path)
    return _CALIBRATIONS[key]


def run_item(task: dict) -> dict:
    """Reconstruct one item; returns its record (never raises).  See :func:`_run_item`."""
    t = time.perf_counter()
    with _ONE_AT_A_TIME:
        rec = _run_item(task)
    rec["waited_s"] = max(0.0, time.perf_counter() - t - rec["seconds"])
    return rec


def _run_item(task: dict) -> dict:
    """Reconstruct one item; returns its record (never raises).

    Parameters
    ----------
    task : dict
        ``scan``, ``out``, ``thumbnail`` (path or None) as strings; ``config`` (a
        ReconstructConfig), ``calibration`` (path or None), ``allow_partial``, ``max_memory``,
        ``viewer``, ``config_hash``, ``arch``, ``cache_dir``, ``command``.
    """
    os.environ.setdefault("ENABLE_TAICHI_HEADER_PRINT", "0")
    os.environ.setdefault("TI_SKIP_VERSION_CHECK", "ON")
    t0 = time.perf_counter()
    rec = {
        "status": "failed",
        "host": socket.gethostname(),
        "pid": os.getpid(),
        "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "warnings": [],
    }
    out = Path(task["out"])
    staging = out.parent / f".{out.name}{STAGING_INFIX}{os.getpid()}-{uuid.uuid4().hex[:8]}"
    try:
        from acquisition import safety
        from acquisition.reconstruction.pipeline import reconstruct
        from acquisition.scan import load_scan
        from acquisition.scan.imageio import write_json_atomic
        from kernels import runtime

        from .fingerprint import BATCH_SECTION, scan_fingerprint

        if task.get("command"):
            safety.set_command(task["command"])
        t = time.perf_counter()
        runtime.init(task.get("arch"), cache_dir=task.get("cache_dir"))
        rec["runtime_init_s"] = time.perf_counter() - t
        scan = load_scan(task["scan"])
        fingerprint = scan_fingerprint(scan)
        calibration = _calibration(task.get("calibration"))
        out.parent.mkdir(parents=True, exist_ok=True)
        staging.mkdir()  # the claim: empty until reconstruct renames its output onto it
        result_rec = reconstruct(
            scan,
            staging,
            task["config"],
            calibration=calibration,
            max_memory=task.get("max_memory"),
            allow_partial=bool(task.get("allow_partial")),
        )
        del result_rec  # the arrays; result.json on disk is what reconstruct wrote
        result_path = staging / "result.json"
        result = json.loads(result_path.read_text(encoding="utf-8"))
        result[BATCH_SECTION] = {
            "fingerprint": fingerprint,
            "config_hash": task["config_hash"],
            "calibration": task.get("calibration"),
            "run_id": safety.run_id(),
            "host": rec["host"],
            "pid": rec["pid"],
        }
        write_json_atomic(result_path, result, fsync=False)
        if task.get("viewer"):
            try:
                from acquisition.export.viewer import write_viewer

                write_viewer(staging)
            except Exception as e:  # noqa: BLE001 - the reconstruction stands without it
                rec["warnings"].append(f"viewer not built: {error_text(e)}")
        safety.replace_folder(staging, out, ("reconstruction",))
        for old in staging_leftovers(out):  # attempts of killed workers
            _remove_leftover(old)
        if task.get("thumbnail"):
            try:
                from .report import write_thumbnail

                write_thumbnail(out, Path(task["thumbnail"]))
            except Exception as e:  # noqa: BLE001 - a missing thumbnail is not a failure
                rec["warnings"].append(f"thumbnail not written: {error_text(e)}")
        rec.update(status="ok", fingerprint=fingerprint, result=result)
    except BaseException as e:  # noqa: BLE001 - every failure is recorded, none retried
        if isinstance(e, (KeyboardInterrupt, SystemExit)):
            raise
        cls, code = exit_class_of(e)
        rec.update(error=error_text(e), exit_class=cls, exit_status=code)
        if cls == "internal":
            rec["traceback"] = traceback.format_exc(limit=8)
    finally:
        for p in (staging, staging.parent / f".{staging.name}.partial"):
            if p.exists():
                _remove_leftover(p)
        if rec["status"] != "ok":
            try:
                out.parent.rmdir()  # only when empty: made for this item alone
            except OSError:
                pass
    rec["seconds"] = time.perf_counter() - t0
    rec["finished"] = time.strftime("%Y-%m-%dT%H:%M:%S%z")
    return rec
