"""Output safety: no command may destroy its input, and ``--overwrite`` removes only our own folders.

One rule for every command that writes (``simulate``, ``scan``, ``reconstruct``,
``photometric``, ``calibrate``, ``render -o``, ``export``, ``evaluate --report``,
``paper``, ``bench``, ``--rrd``), checked before any work starts:

1. **No output touches an input.**  An output path (and the temporary sibling it is
   assembled in) must not *be* an input, must not *contain* an input, and must not lie
   *inside* an input folder that is read as a whole (a scan folder, a photo folder, a
   truth folder, a rig-maps folder).  Paths are compared after resolving symbolic links,
   and by device and inode, so a symlink or a bind mount of the input is caught as well.
   Inputs that are read file by file (the maps of a reconstruction folder read by
   ``render``, ``export`` and ``evaluate``) are declared file by file: writing a new file
   beside them (``OUT/render_az0_el45.png``, ``OUT/evaluation/``) is allowed.
2. **``--overwrite`` removes only a folder that a previous reliefscan run wrote**, and only
   one of the same kind: every folder reliefscan creates as a whole (reconstruction
   outputs, simulated scans, scans of ``reliefscan scan``, rig-maps folders) holds a
   marker file :data:`MARKER_NAME` with the run's identity (kind, command, version, time,
   run id).  A non-empty folder without a marker is never removed; a marked folder of
   another kind (a captured scan as the OUT of ``reconstruct``) neither.
   Legacy folders, written before the marker existed, are recognised only when *every*
   entry is one of reliefscan's own file names for that kind and their ``result.json`` /
   ``scan.json`` says reliefscan wrote them (see :func:`legacy_kind`); anything else in
   them (a user's file) makes them arbitrary folders.
3. **The kind and writability of an output are checked up front**: an output folder that
   is a file (or a file output that is a folder), a symbolic link as an output folder, a
   parent path through a file, or a parent folder that cannot be written is refused,
   naming the path.

Refusals raise :class:`OutputSafetyError` (a :class:`~acquisition.errors.ReliefscanError`,
exit status 2 on the command line).
"""

from __future__ import annotations

import json
import os
import platform
import re
import shutil
import socket
import time
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Sequence

from .errors import _PathError

__all__ = [
    "MARKER_NAME",
    "KINDS",
    "OutputSafetyError",
    "Input",
    "check_output",
    "check_file_output",
    "write_marker",
    "read_marker",
    "legacy_kind",
    "folder_kind",
    "partial_folder",
    "remove_output_folder",
    "replace_folder",
    "set_command",
    "run_id",
    "scan_inputs",
    "calibration_inputs",
]

MARKER_NAME = ".reliefscan-output.json"
"""The marker file in every folder reliefscan creates as a whole."""
MARKER_FORMAT = "reliefscan-output"

KINDS = ("reconstruction", "simulated-scan", "scan", "rig-maps", "viewer", "collection")
"""Folder kinds a marker may name."""

_RUN_ID = uuid.uuid4().hex
_COMMAND: str | None = None


class OutputSafetyError(_PathError):
    """An output would overwrite, contain or lie inside an input, or cannot be written
    (``path``: the output or input concerned; ``reason``: why)."""


@dataclass(frozen=True)
class Input:
    """A path a command reads.  ``whole``: a folder read as a whole (nothing may be written
    inside it); otherwise only the path itself and its ancestors are protected."""

    path: Path
    what: str
    whole: bool = False


def set_command(argv: Sequence[str] | str | None) -> None:
    """Record the command line of this process for the markers (the CLI calls it)."""
    global _COMMAND
    if argv is None:
        _COMMAND = None
    else:
        _COMMAND = argv if isinstance(argv, str) else " ".join(["reliefscan", *map(str, argv)])


def run_id() -> str:
    """This process's run id (one per command-line invocation)."""
    return _RUN_ID


# --- path identity ------------------------------------------------------------------------


def _real(path: str | os.PathLike) -> Path:
    return Path(os.path.realpath(os.path.abspath(os.fspath(path))))


def _ident(path: Path) -> tuple[int, int] | None:
    try:
        st = os.stat(path)
    except OSError:
        return None
    return st.st_dev, st.st_ino


def _chain(path: Path) -> list[tuple[Path, tuple[int, int] | None]]:
    """``path`` and its ancestors (real paths), each with its (device, inode) if it exists."""
    return [(p, _ident(p)) for p in (path, *path.parents)]


def _relation(out: Path, inp: Path) -> str | None:
    """ "is", "contains" or "inside" when ``out`` is, contains or lies inside ``inp``
    (both real paths), by name or by inode; else None."""
    out_chain, in_chain = _chain(out), _chain(inp)
    o_id, i_id = out_chain[0][1], in_chain[0][1]
    if out == inp or (o_id is not None and o_id == i_id):
        return "is"
    if out in inp.parents or (o_id is not None and any(i == o_id for _, i in in_chain[1:])):
        return "contains"
    if inp in out.parents or (i_id is not None and any(i == i_id for _, i in out_chain[1:])):
        return "inside"
    return None


def _conflict(out: Path, inputs: Iterable[Input], shown: Path | None = None) -> None:
    real_out = _real(out)
    for inp in inputs:
        rel = _relation(real_out, _real(inp.path))
        if rel is None or (rel == "inside" and not inp.whole):
            continue
        where = shown if shown is not None else out
        text = {
            "is": f"is the {inp.what} {inp.path}",
            "contains": f"contains the {inp.what} {inp.path}",
            "inside": f"lies inside the {inp.what} {inp.path}",
        }[rel]
        raise OutputSafetyError(
            where,
            f"the output {text}; writing there could destroy the "
            "input: choose an output outside every input",
        )


def _writable(folder: Path) -> bool:
    return os.access(folder, os.W_OK | os.X_OK)


def _check_parent(out: Path) -> None:
    """The nearest existing ancestor of ``out`` must be a writable folder."""
    p = Path(os.path.abspath(os.fspath(out))).parent
    while not os.path.lexists(p):
        if p.parent == p:
            break
        p = p.parent
    if not p.is_dir():
        raise OutputSafetyError(out, f"cannot be created: {p} is a file, not a folder")
    if not _writable(p):
        raise OutputSafetyError(out, f"cannot be written: the folder {p} is not writable")


# --- markers -------------------------------------------------------------------------------


def write_marker(folder: str | os.PathLike, kind: str, command: str | None = None, **extra) -> Path:
    """Write the marker of ``kind`` into ``folder`` (which must exist); return its path."""
    from . import __version__
    from .scan.imageio import write_json_atomic

    if kind not in KINDS:
        raise ValueError(f"marker kind {kind!r}; expected one of {', '.join(KINDS)}")
    body = {
        "format": MARKER_FORMAT,
        "format_version": 1,
        "kind": kind,
        "command": command or _COMMAND or "python API",
        "software": {
            "name": "reliefscan",
            "version": __version__,
            "python": platform.python_version(),
        },
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "run_id": _RUN_ID,
        "host": socket.gethostname(),
        "pid": os.getpid(),
        **extra,
    }
    return write_json_atomic(Path(folder) / MARKER_NAME, body, fsync=False)


def read_marker(folder: str | os.PathLike) -> dict | None:
    """The marker of ``folder`` as a dict, or None if it has none (or an unreadable one)."""
    p = Path(folder) / MARKER_NAME
    try:
        d = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if not isinstance(d, dict) or d.get("format") != MARKER_FORMAT or d.get("kind") not in KINDS:
        return None
    return d


# --- legacy folders (written before the marker) ---------------------------------------------

_RECONSTRUCTION_NAMES = {
    "normals.png",
    "albedo.png",
    "mask.png",
    "result.json",
    "sl_height.tif",
    "sl_agreement.png",
    "sl_uncertainty.tif",
    "height.tif",
    "normals_photometric.png",
    "color.png",
    "surface.ply",
}
_RENDER_NAME = re.compile(r"render_az-?[0-9.e+-]+_el[0-9.e+-]+\.png$")
_EVALUATION_NAME = re.compile(r"(evaluation\.json|[A-Za-z0-9_.-]+\.png)$")
_SIM_SCAN_NAMES = {"scan.json", "frames", "truth", "bench_settings.json"}
_SCAN_NAMES = {"scan.json", "scan.json.partial", "acquisition.log", "frames", ".reliefscan.lock"}
_MAPS_NAME = re.compile(r"(flat_background_[a-z]+_az\d+|reference_phase_az\d+_p\d+)\.npy$")


def json_object(path: Path) -> dict:
    try:
        d = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}
    return d if isinstance(d, dict) else {}


def _names(folder: Path) -> list[str]:
    try:
        return sorted(os.listdir(folder))
    except OSError:
        return []


def legacy_kind(folder: str | os.PathLike) -> str | None:
    """The kind of a folder reliefscan wrote before markers existed, or None.

    Recognised strictly (every entry must be one of reliefscan's own names):

    * ``reconstruction``: only output file names (normals.png, albedo.png, mask.png,
      result.json, the structured-light and fused maps, color.png, surface.ply,
      ``render_az*_el*.png`` and an ``evaluation/`` folder of evaluation.json and PNGs), and
      result.json says ``software.name == "reliefscan"``, ``kind == "reconstruction"``;
    * ``simulated-scan``: scan.json, frames/, truth/ (and the benchmark's settings file),
      scan.json's ``metadata.operator`` is "reliefscan simulator" and truth/result.json
      says reliefscan wrote it;
    * ``scan``: scan.json / scan.json.partial, acquisition.log, frames/, and the manifest's
      ``metadata.acquisition.software`` starts with "reliefscan";
    * ``rig-maps``: only ``flat_*.npy`` and ``reference_phase_*.npy`` files.
    """
    folder = Path(folder)
    names = [n for n in _names(folder) if n != MARKER_NAME]
    if not names:
        return None
    entries = set(names)

    def reconstruction() -> bool:
        for n in names:
            if n in _RECONSTRUCTION_NAMES or _RENDER_NAME.match(n):
                continue
            if (
                n == "evaluation"
                and (folder / n).is_dir()
                and not (folder / n).is_symlink()
                and all(_EVALUATION_NAME.match(e) for e in _names(folder / n))
            ):
                continue
            return False
        r = json_object(folder / "result.json")
        return (
            r.get("kind") == "reconstruction"
            and (r.get("software") or {}).get("name") == "reliefscan"
        )

    if "result.json" in entries and reconstruction():
        return "reconstruction"
    if entries <= _SIM_SCAN_NAMES and {"scan.json", "truth"} <= entries:
        m = json_object(folder / "scan.json")
        t = json_object(folder / "truth" / "result.json")
        if (
            (m.get("metadata") or {}).get("operator") == "reliefscan simulator"
            and t.get("kind") == "truth"
            and (t.get("software") or {}).get("name") == "reliefscan"
        ):
            return "simulated-scan"
    if entries <= _SCAN_NAMES and entries & {"scan.json", "scan.json.partial"}:
        for name in ("scan.json", "scan.json.partial"):
            acq = (json_object(folder / name).get("metadata") or {}).get("acquisition") or {}
            if str(acq.get("software", "")).startswith("reliefscan"):
                return "scan"
    if all(_MAPS_NAME.match(n) for n in names):
        return "rig-maps"
    return None


def folder_kind(folder: str | os.PathLike) -> tuple[str | None, str]:
    """(kind, how) of a folder: from its marker ("marker"), recognised as a legacy output
    ("legacy"), or (None, "none")."""
    m = read_marker(folder)
    if m is not None:
        return m["kind"], "marker"
    k = legacy_kind(folder)
    return (k, "legacy") if k is not None else (None, "none")


def _overwritable(folder: Path, kinds: Sequence[str]) -> None:
    kind, how = folder_kind(folder)
    wanted = " or ".join(kinds)
    if kind is None:
        raise OutputSafetyError(
            folder,
            f"exists, is not empty and was not written by reliefscan "
            f"(no {MARKER_NAME}); --overwrite only replaces a "
            f"{wanted} folder that reliefscan wrote: remove it "
            "yourself or choose another output",
        )
    if kind not in kinds:
        raise OutputSafetyError(
            folder,
            f"is a reliefscan {kind} folder, not a {wanted} folder; "
            f"--overwrite only replaces a {wanted} folder",
        )


# --- the checks ------------------------------------------------------------------------------


def partial_folder(out: str | os.PathLike) -> Path:
    """The temporary sibling an output folder is assembled in: ``.OUT.partial``."""
    out = Path(out)
    return out.parent / f".{out.name}.partial"


def check_output(
    out: str | os.PathLike,
    inputs: Iterable[Input] = (),
    *,
    kinds: Sequence[str] = ("reconstruction",),
    overwrite: bool = False,
    partial: bool = True,
    allow_nonempty: bool = False,
) -> Path:
    """Refuse (raise :class:`OutputSafetyError`) unless writing the output folder ``out`` is safe.

    Parameters
    ----------
    out : path
        The output folder.
    inputs : iterable of Input
        Everything the command reads.
    kinds : sequence of str
        The marker kinds ``--overwrite`` may replace here.
    overwrite : bool
        Whether an existing non-empty ``out`` may be replaced (only a folder of ``kinds``).
    partial : bool
        ``out`` is assembled in :func:`partial_folder` and renamed: check that sibling too.
    allow_nonempty : bool
        A non-empty ``out`` is fine without ``overwrite`` (the caller adds to it, e.g. a
        resumed scan); it must still be a folder.

    Returns
    -------
    Path
        ``out``.
    """
    out = Path(out)
    inputs = list(inputs)
    _conflict(out, inputs)
    if os.path.islink(out):
        raise OutputSafetyError(
            out, "is a symbolic link; give the folder it points to, or another output"
        )
    if os.path.lexists(out):
        if not out.is_dir():
            raise OutputSafetyError(out, "exists and is a file, not a folder")
        if _names(out) and not allow_nonempty:
            if not overwrite:
                raise OutputSafetyError(
                    out,
                    "exists and is not empty (use --overwrite to replace "
                    "a folder reliefscan wrote)",
                )
            _overwritable(out, kinds)
            _check_no_mounts(out)
        if allow_nonempty and not _writable(out):
            raise OutputSafetyError(out, "exists but is not writable")
    _check_parent(out)
    if partial:
        tmp = partial_folder(out)
        _conflict(tmp, inputs, shown=tmp)
        if os.path.lexists(tmp):
            if os.path.islink(tmp) or not tmp.is_dir():
                raise OutputSafetyError(
                    tmp, "the temporary folder name is taken by a file or link: remove it"
                )
            if _names(tmp) and read_marker(tmp) is None:
                raise OutputSafetyError(
                    tmp,
                    "the temporary folder name is taken by a folder "
                    "reliefscan did not write: remove it or choose "
                    "another output",
                )
    return out


def check_file_output(
    path: str | os.PathLike, inputs: Iterable[Input] = (), *, what: str = "output file"
) -> Path:
    """Refuse an output *file* that is, contains or lies inside an input, is a folder, or
    cannot be written (its parent is a file or read-only).  An existing file is replaced
    (atomically) by the writers."""
    path = Path(path)
    _conflict(path, list(inputs))
    if os.path.isdir(path):
        raise OutputSafetyError(path, f"is a folder; expected the {what} name")
    _check_parent(path)  # replaced by a rename: its folder must be writable
    return path


def prepare_partial(out: str | os.PathLike, kind: str) -> Path:
    """Create the temporary sibling of ``out`` (removing one a killed run of ours left), with
    the marker of ``kind`` written first."""
    tmp = partial_folder(out)
    if os.path.lexists(tmp):
        marker = read_marker(tmp)
        if (
            os.path.islink(tmp)
            or not tmp.is_dir()
            or (_names(tmp) and (marker is None or marker["kind"] != kind))
        ):
            raise OutputSafetyError(
                tmp,
                "the temporary folder name is taken by something "
                f"that is not a {kind} reliefscan left: remove it",
            )
        shutil.rmtree(tmp)  # the leftover of a killed run of ours
    tmp.mkdir(parents=True)
    write_marker(tmp, kind)
    return tmp


def _check_no_mounts(folder: Path) -> None:
    """``shutil.rmtree`` crosses mount points: refuse to remove a folder holding one (a bind
    mount of an input inside an old output would be emptied)."""
    for dirpath, dirnames, _ in os.walk(folder):
        for d in dirnames:
            p = Path(dirpath) / d
            if os.path.ismount(p):
                raise OutputSafetyError(folder, f"holds the mount point {p}; not removed")


def remove_output_folder(folder: str | os.PathLike, kinds: Sequence[str]) -> None:
    """``shutil.rmtree`` a folder, but only a reliefscan folder of ``kinds`` (re-checked now)."""
    folder = Path(folder)
    if os.path.islink(folder) or not folder.is_dir():
        raise OutputSafetyError(folder, "is not a folder; not removed")
    if _names(folder):
        _overwritable(folder, kinds)
    _check_no_mounts(folder)
    shutil.rmtree(folder)


SET_ASIDE_INFIX = ".old-"
""":func:`replace_folder` moves an old ``out`` aside to ``.<name>.old-<12 hex of the run id>``
beside it (a process killed before it removes that folder leaves it behind)."""


def set_aside_leftovers(out: Path) -> list[Path]:
    """The folders :func:`replace_folder` moved ``out`` aside to and did not remove (their
    process was killed): exactly ``.<out name>.old-<12 lowercase hex>`` beside ``out``, real
    folders (not links)."""
    out = Path(out)
    pattern = re.compile(re.escape(f".{out.name}{SET_ASIDE_INFIX}") + "[0-9a-f]{12}")
    try:
        names = os.listdir(out.parent)
    except OSError:
        return []
    return sorted(
        out.parent / n
        for n in names
        if pattern.fullmatch(n) and not os.path.islink(out.parent / n) and (out.parent / n).is_dir()
    )


def remove_set_aside(out: Path) -> list[Path]:
    """Remove the folders :func:`replace_folder` moved ``out`` aside to and a killed process
    left behind (:func:`set_aside_leftovers`), only while ``out`` holds a complete result (a
    reliefscan folder with its marker: until then the folder set aside may be the only copy of
    the previous one) and only those with no mount point inside.  Their own marker is not
    required: replace_folder checked it before moving the folder aside, and a removal killed
    half-way may have taken it already.  Returns the folders removed."""
    out = Path(out)
    if os.path.islink(out) or not out.is_dir() or read_marker(out) is None:
        return []
    removed = []
    for old in set_aside_leftovers(out):
        try:
            _check_no_mounts(old)
        except OutputSafetyError:
            continue
        shutil.rmtree(old, ignore_errors=True)
        if not os.path.lexists(old):
            removed.append(old)
    return removed


def replace_folder(tmp: Path, out: Path, kinds: Sequence[str]) -> None:
    """Rename the finished ``tmp`` into ``out``; an existing ``out`` (re-checked to be a
    reliefscan folder of ``kinds``) is moved aside first and removed after the rename, so
    ``out`` is never missing a complete result for long.  Folders an earlier, killed call left
    set aside beside ``out`` go too (:func:`remove_set_aside`: before ``out`` is moved aside
    while it holds a complete result, else after the rename)."""
    out = Path(out)
    old = None
    if os.path.lexists(out):
        if os.path.islink(out) or not out.is_dir():
            raise OutputSafetyError(out, "is not a folder; not replaced")
        if _names(out):
            _overwritable(out, kinds)
            _check_no_mounts(out)
            remove_set_aside(out)  # an earlier call's, which may have this run's very name
            old = out.parent / f".{out.name}{SET_ASIDE_INFIX}{_RUN_ID[:12]}"
            os.rename(out, old)
        else:
            out.rmdir()
    try:
        os.rename(tmp, out)
    except BaseException:
        if old is not None:
            os.rename(old, out)
        raise
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)
    remove_set_aside(out)


# --- what commands read ------------------------------------------------------------------------


def scan_inputs(scan) -> list[Input]:
    """The scan folder (whole) and every frame file whose real path lies outside it."""
    root = _real(scan.path)
    out = [Input(Path(scan.path), "scan folder", whole=True)]
    for f in scan.frames:
        real = _real(f.path)
        if root not in real.parents:
            out.append(Input(Path(f.path), f"frame file of {f.label}"))
    return out


def calibration_inputs(path: str | os.PathLike | None, calibration=None) -> list[Input]:
    """A calibration file and its rig-maps folder (whole), when given."""
    if path is None and calibration is None:
        return []
    out = []
    if path is not None:
        out.append(Input(Path(path), "calibration file"))
    maps = getattr(calibration, "maps", None)
    if maps is not None:
        out.append(Input(Path(maps.folder), "rig-maps folder", whole=True))
    elif path is not None:
        p = Path(path)
        default = p.parent / f"{p.stem}.maps"
        if default.is_dir():
            out.append(Input(default, "rig-maps folder", whole=True))
    return out
