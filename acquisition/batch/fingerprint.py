"""What makes a batch item done: the fingerprint of its input and the hash of its configuration.

An item's output ``OUT/result.json`` carries a ``batch`` section with both (see
:func:`done_state`).  The **input fingerprint** is the SHA-256 of the manifest's bytes and of
every frame file's path (relative to the scan), size and modification time (nanoseconds): a
re-captured, edited or touched frame, or an edited manifest, changes it, while reading the
frames' contents (gigabytes per scan) is not needed.  The **configuration hash** is the
SHA-256 of the reconstruction configuration (every option of ``reconstruct``), the
``allow_partial`` flag, and the shared calibration file's bytes when there is one.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

__all__ = [
    "FINGERPRINT_VERSION",
    "scan_fingerprint",
    "folder_fingerprint",
    "config_hash",
    "done_state",
    "BATCH_SECTION",
]

FINGERPRINT_VERSION = 1
"""Changes when what the fingerprint covers changes (every item is then stale)."""
BATCH_SECTION = "batch"
"""The key of result.json under which batch stores the fingerprint and configuration hash."""


def scan_fingerprint(scan) -> str:
    """``v1:<sha256>`` of a loaded scan's manifest and its frame files' sizes and mtimes.

    Parameters
    ----------
    scan : acquisition.scan.Scan
        The loaded scan (its ``path`` and ``frames``).

    Raises
    ------
    OSError
        A frame file or the manifest cannot be read (the item then fails as bad input).
    """
    root = Path(scan.path)
    h = hashlib.sha256()
    manifest = root / "scan.json"
    h.update(manifest.read_bytes())
    entries = []
    for f in scan.frames:
        p = Path(f.path)
        st = os.stat(p)
        try:
            rel = os.path.relpath(p, root)
        except ValueError:  # another drive (Windows)
            rel = str(p)
        entries.append((rel, st.st_size, st.st_mtime_ns))
    for rel, size, mtime in sorted(entries):
        h.update(f"\0{rel}\0{size}\0{mtime}".encode())
    return f"v{FINGERPRINT_VERSION}:{h.hexdigest()}"


def folder_fingerprint(folder: str | os.PathLike) -> str | None:
    """``f1:<sha256>`` of every file below ``folder`` (relative path, size, mtime): the
    fingerprint of a scan that cannot be loaded (so that its failure is not repeated while it
    is unchanged); None when the folder cannot be listed."""
    root = Path(folder)
    h = hashlib.sha256()
    try:
        if not root.is_dir():
            return None
        for dirpath, dirnames, filenames in os.walk(root):
            dirnames.sort()
            for name in sorted(filenames):
                p = Path(dirpath) / name
                st = os.stat(p)
                h.update(f"\0{os.path.relpath(p, root)}\0{st.st_size}\0{st.st_mtime_ns}".encode())
    except OSError:
        return None
    return f"f{FINGERPRINT_VERSION}:{h.hexdigest()}"


def _canonical(obj) -> bytes:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), default=str).encode()


def config_hash(
    config_dict: dict, *, allow_partial: bool = False, calibration: str | os.PathLike | None = None
) -> str:
    """``<sha256>`` of the reconstruction configuration as it decides the result.

    Parameters
    ----------
    config_dict : dict
        ``ReconstructConfig.to_dict()``.
    allow_partial : bool
        Whether partial results are kept (it decides whether an item succeeds).
    calibration : path, optional
        The shared calibration file: its bytes are hashed (a re-calibration makes every item
        stale), and its rig-maps folder's file names, sizes and mtimes when it has one.
    """
    h = hashlib.sha256(_canonical({"config": config_dict, "allow_partial": bool(allow_partial)}))
    if calibration is not None:
        cal = Path(calibration)
        h.update(b"\0calibration\0" + cal.read_bytes())
        maps = cal.parent / f"{cal.stem}.maps"
        if maps.is_dir():
            for p in sorted(maps.iterdir()):
                st = p.stat()
                h.update(f"\0{p.name}\0{st.st_size}\0{st.st_mtime_ns}".encode())
    return h.hexdigest()


def done_state(
    out: str | os.PathLike, fingerprint: str | None, cfg_hash: str
) -> tuple[str, dict | None]:
    """Whether the item whose output folder is ``out`` is done.

    Returns
    -------
    state : {"done", "stale", "missing"}
        ``done``: ``OUT/result.json`` exists and its batch section holds this fingerprint and
        configuration hash; ``stale``: OUT holds a result, but of other inputs or another
        configuration (or none written by batch); ``missing``: no result.
    result : dict or None
        The parsed result.json when there is one.
    """
    path = Path(out) / "result.json"
    try:
        result = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        return "missing", None
    except (OSError, ValueError):
        return "stale", None
    if not isinstance(result, dict):
        return "stale", None
    section = result.get(BATCH_SECTION)
    if (
        fingerprint is not None
        and isinstance(section, dict)
        and section.get("fingerprint") == fingerprint
        and section.get("config_hash") == cfg_hash
    ):
        return "done", result
    return "stale", result
