"""User-facing errors.

Every error a user can cause by giving reliefscan bad input (a malformed scan,
a missing file) derives from :class:`ReliefscanError`, so a command line can
catch that one class and print a clean message instead of a traceback.
"""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["ReliefscanError", "InputValueError", "ScanFormatError", "ImageFileError"]


class ReliefscanError(Exception):
    """Base class of the errors a user can cause; ``str()`` is a one-line summary."""


class InputValueError(ReliefscanError, ValueError):
    """Bad input found where the Python API has always raised ``ValueError`` (an option's
    value, a map of the wrong size): still a ``ValueError`` for callers, and a user error
    (exit status 2) on the command line, unlike a ``ValueError`` from inside the code."""


class ScanFormatError(ReliefscanError):
    """A scan folder, its manifest or one of its frame files is invalid.

    Parameters
    ----------
    path : path or None
        The scan folder (or the file) the problems belong to.
    problems : list of str
        Every problem found, each naming the field or frame and what was
        expected.

    Attributes
    ----------
    path : Path or None
    problems : list of str
        The full list; ``str()`` shows only the first few.
    """

    #: How many problems ``str()`` spells out before summarizing the rest.
    SHOWN = 3

    def __init__(self, path: str | os.PathLike | None, problems: list[str] | str):
        if isinstance(problems, str):
            problems = [problems]
        self.path = Path(path) if path is not None else None
        self.problems = list(problems) or ["unspecified problem"]
        super().__init__(self.path, self.problems)

    def __str__(self) -> str:
        n = len(self.problems)
        head = "; ".join(" ".join(p.split()) for p in self.problems[: self.SHOWN])
        if n > self.SHOWN:
            head += f"; ... and {n - self.SHOWN} more (see .problems)"
        where = f"{self.path}: " if self.path is not None else ""
        return f"{where}{n} problem{'s' if n != 1 else ''}: {head}"

    def __reduce__(self):
        # Exception pickles as cls(*args); keep that working for multiprocessing.
        return (type(self), (self.path, self.problems))


class _PathError(ReliefscanError):
    """What is wrong (``reason``) with one path (``path``); ``str()`` is ``"path: reason"``.
    The base of :class:`ImageFileError` and :class:`acquisition.safety.OutputSafetyError`."""

    def __init__(self, path: str | os.PathLike, reason: str):
        self.path = Path(path)
        self.reason = reason
        super().__init__(self.path, reason)

    def __str__(self) -> str:
        return f"{self.path}: {self.reason}"

    def __reduce__(self):
        # Exception pickles as cls(*args); keep that working for multiprocessing.
        return (type(self), (self.path, self.reason))


class ImageFileError(_PathError):
    """An image file is missing, of an unsupported kind, truncated or corrupt.

    Raised by :mod:`acquisition.scan.imageio`; :class:`acquisition.scan.Scan`
    turns it into a :class:`ScanFormatError` naming the frame.

    Attributes
    ----------
    path : Path
        The image file.
    reason : str
        What is wrong, without the path.
    """

    def __str__(self) -> str:
        return f"{self.path}: {' '.join(self.reason.split())}"
