"""A collection: the scans ``reliefscan batch`` reconstructs, read from a CSV or TOML file or a folder.

Three ways to give one (see the README's "Collections" section):

* **CSV** (``.csv``): a header row naming the columns; ``path`` (the scan folder) is required,
  ``object`` and ``face`` are optional, every other column is free metadata kept with the item.
  Blank lines and lines starting with ``#`` are skipped.
* **TOML** (``.toml``): an array of tables ``[[scan]]`` with the same keys (``path`` required);
  any other key (strings, numbers, booleans, tables) is metadata.
* **A folder** whose sub-folders are scans: ``ROOT/<object>/scan.json`` (face ``main``) or
  ``ROOT/<object>/<face>/scan.json``.

Relative paths are taken from the collection file's folder.  ``object`` defaults to the scan
folder's name and ``face`` to ``main``; both name the item's output folder
``OUTROOT/<object>/<face>/``, so they must be plain path components (letters, digits, ``.``,
``_``, ``-``, ``+``, ``@``, spaces inside; not starting with a dot) and each (object, face) pair
must appear once.  Errors name the file, the line (CSV), or the table (TOML) and the field.
A scan that is missing or invalid is *not* a collection error: it becomes a failed item, so
the rest of the collection still runs.
"""

from __future__ import annotations

import csv
import os
import re
from dataclasses import dataclass, field
from pathlib import Path

from ..errors import ReliefscanError

__all__ = [
    "CollectionError",
    "Item",
    "Collection",
    "load_collection",
    "DEFAULT_FACE",
    "RESERVED_NAMES",
]

DEFAULT_FACE = "main"
"""The face of an item that names none."""

RESERVED_NAMES = frozenset({"collection.json", "collection.csv", "index.html", "thumbnails"})
"""Entries of OUTROOT that batch writes itself: no object may be called so."""

_NAME = re.compile(r"[A-Za-z0-9_+@-][A-Za-z0-9_.+@ -]{0,127}")
_KNOWN = ("path", "object", "face")
MANIFEST_NAME = "scan.json"


class CollectionError(ReliefscanError):
    """A collection file or folder cannot be read (names the file, line or table, and field)."""


@dataclass(frozen=True)
class Item:
    """One scan of a collection.

    Attributes
    ----------
    scan : Path
        The scan folder (absolute).
    object, face : str
        Its output goes to ``OUTROOT/<object>/<face>/``.
    metadata : dict
        The row's other columns (CSV: strings) or keys (TOML).
    source : str
        Where it was listed (``file:line``, ``file [[scan]] #n`` or the folder).
    """

    scan: Path
    object: str
    face: str
    metadata: dict = field(default_factory=dict)
    source: str = ""

    @property
    def key(self) -> str:
        """``object/face``: the item's name in reports and its output path below OUTROOT."""
        return f"{self.object}/{self.face}"


@dataclass(frozen=True)
class Collection:
    """The items of a collection, in the order listed, and where they came from."""

    items: tuple
    source: Path
    kind: str  # "csv", "toml" or "folder"

    def __len__(self) -> int:
        return len(self.items)

    def __iter__(self):
        return iter(self.items)


def _check_name(value, where: str, what: str) -> str:
    if not isinstance(value, str):
        raise CollectionError(
            f"{where}: field {what!r} must be a string, got {type(value).__name__} {value!r}"
        )
    text = value.strip()
    if not _NAME.fullmatch(text) or text.endswith(" ") or text in (".", ".."):
        raise CollectionError(
            f"{where}: field {what!r} = {value!r}: expected a folder name "
            "(letters, digits, . _ - + @ and inner spaces, not starting with a "
            "dot, at most 128 characters): it names OUTROOT/<object>/<face>/"
        )
    if what == "object" and text in RESERVED_NAMES:
        raise CollectionError(
            f"{where}: field 'object' = {value!r} is a name batch writes in "
            f"OUTROOT itself ({', '.join(sorted(RESERVED_NAMES))})"
        )
    return text


def _make_item(row: dict, base: Path, where: str) -> Item:
    raw = row.get("path")
    if raw is None or (isinstance(raw, str) and not raw.strip()):
        raise CollectionError(f"{where}: field 'path' is missing or empty (the scan folder)")
    if not isinstance(raw, str):
        raise CollectionError(
            f"{where}: field 'path' must be a string, got {type(raw).__name__} {raw!r}"
        )
    scan = Path(os.path.expanduser(raw.strip()))
    if not scan.is_absolute():
        scan = base / scan
    scan = Path(os.path.abspath(scan))
    if scan.name == MANIFEST_NAME:
        scan = scan.parent
    obj = row.get("object")
    obj = scan.name if obj is None or obj == "" else obj
    face = row.get("face")
    face = DEFAULT_FACE if face is None or face == "" else face
    meta = {k: v for k, v in row.items() if k not in _KNOWN}
    return Item(
        scan=scan,
        object=_check_name(obj, where, "object"),
        face=_check_name(face, where, "face"),
        metadata=meta,
        source=where,
    )


def _unique(items: list[Item]) -> tuple:
    seen: dict[str, Item] = {}
    for it in items:
        if it.key in seen:
            raise CollectionError(
                f"{it.source}: object {it.object!r}, face {it.face!r} is "
                f"listed twice (first at {seen[it.key].source}): each item needs "
                "its own OUTROOT/<object>/<face>/"
            )
        seen[it.key] = it
    return tuple(items)


def _read_csv(path: Path) -> list[Item]:
    try:
        text = path.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError as e:
        raise CollectionError(f"{path}: not UTF-8 text ({e.reason} at byte {e.start})") from None
    lines = [
        (n, line)
        for n, line in enumerate(text.splitlines(), 1)
        if line.strip() and not line.lstrip().startswith("#")
    ]
    if not lines:
        raise CollectionError(
            f"{path}: empty; expected a header row with a 'path' column and one row per scan"
        )
    reader = csv.reader([line for _, line in lines])
    try:
        header = [h.strip() for h in next(reader)]
    except csv.Error as e:
        raise CollectionError(f"{path}:{lines[0][0]}: {e}") from None
    hline = lines[0][0]
    if "path" not in header:
        raise CollectionError(
            f"{path}:{hline}: the header {','.join(header)!r} has no 'path' "
            "column (the scan folder); expected e.g. path,object,face"
        )
    for i, h in enumerate(header):
        if not h:
            raise CollectionError(f"{path}:{hline}: column {i + 1} of the header has no name")
        if header.index(h) != i:
            raise CollectionError(f"{path}:{hline}: column {h!r} appears twice in the header")
    items = []
    for (n, _), cells in zip(lines[1:], reader):
        where = f"{path}:{n}"
        if len(cells) != len(header):
            raise CollectionError(
                f"{where}: {len(cells)} fields, but the header has "
                f"{len(header)} ({','.join(header)})"
            )
        items.append(_make_item({h: c.strip() for h, c in zip(header, cells)}, path.parent, where))
    if not items:
        raise CollectionError(f"{path}: a header but no scan rows")
    return items


def _read_toml(path: Path) -> list[Item]:
    try:
        import tomllib
    except ModuleNotFoundError:  # Python < 3.11
        import tomli as tomllib
    try:
        doc = tomllib.loads(path.read_text(encoding="utf-8"))
    except UnicodeDecodeError as e:
        raise CollectionError(f"{path}: not UTF-8 text ({e.reason} at byte {e.start})") from None
    except tomllib.TOMLDecodeError as e:
        raise CollectionError(f"{path}: not valid TOML: {e}") from None
    unknown = sorted(set(doc) - {"scan"})
    if unknown:
        raise CollectionError(
            f"{path}: unknown top-level key {unknown[0]!r}; expected only [[scan]] tables"
        )
    scans = doc.get("scan")
    if not isinstance(scans, list) or not scans:
        raise CollectionError(
            f"{path}: no [[scan]] tables; expected one per scan, e.g. "
            '[[scan]] path = "scans/t1-obv" object = "t1" face = "obverse"'
        )
    items = []
    for i, row in enumerate(scans, 1):
        where = f"{path} [[scan]] #{i}"
        if not isinstance(row, dict):
            raise CollectionError(f"{where}: expected a table, got {type(row).__name__}")
        items.append(_make_item(row, path.parent, where))
    return items


def _read_folder(root: Path) -> list[Item]:
    items = []
    for sub in sorted(p for p in root.iterdir() if p.is_dir() and not p.name.startswith(".")):
        if (sub / MANIFEST_NAME).is_file():
            items.append(_make_item({"path": str(sub), "object": sub.name}, root, str(sub)))
            continue
        faces = sorted(
            p
            for p in sub.iterdir()
            if p.is_dir() and not p.name.startswith(".") and (p / MANIFEST_NAME).is_file()
        )
        for f in faces:
            items.append(
                _make_item({"path": str(f), "object": sub.name, "face": f.name}, root, str(f))
            )
    if not items:
        raise CollectionError(
            f"{root}: no scans found (expected sub-folders holding "
            f"{MANIFEST_NAME}: ROOT/<object>/{MANIFEST_NAME} or "
            f"ROOT/<object>/<face>/{MANIFEST_NAME})"
        )
    return items


def load_collection(source: str | os.PathLike) -> Collection:
    """Read a collection from a ``.csv`` or ``.toml`` file or a folder of scans.

    Raises
    ------
    CollectionError
        The file cannot be parsed, a row lacks ``path``, an object or face is not a folder
        name, or an (object, face) pair repeats; the message names the file, line or table
        and field.
    FileNotFoundError
        ``source`` does not exist.
    """
    path = Path(source)
    if not path.exists():
        raise FileNotFoundError(2, "no such collection file or folder", str(path))
    path = Path(os.path.abspath(path))
    if path.is_dir():
        if (path / MANIFEST_NAME).is_file():
            raise CollectionError(
                f"{path}: is a single scan (it holds {MANIFEST_NAME}); a "
                "collection folder holds scans in sub-folders (or use "
                "reliefscan reconstruct)"
            )
        return Collection(_unique(_read_folder(path)), path, "folder")
    suffix = path.suffix.lower()
    if suffix == ".csv":
        return Collection(_unique(_read_csv(path)), path, "csv")
    if suffix == ".toml":
        return Collection(_unique(_read_toml(path)), path, "toml")
    raise CollectionError(
        f"{path}: unknown collection file type {path.suffix!r}; expected a "
        ".csv or .toml file, or a folder of scans"
    )
