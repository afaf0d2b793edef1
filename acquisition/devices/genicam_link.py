"""The GenICam driver's link to Aravis: importing it, and the one worker thread every camera
call runs on with a deadline (:class:`CallWorker`).  Used by :mod:`.genicam`."""

from __future__ import annotations

import queue
import threading
from typing import Callable

from .errors import DeviceNotAvailable

__all__ = ["CallWorker", "load_aravis"]


def load_aravis():
    """Import Aravis 0.8 through PyGObject; DeviceNotAvailable (with how to install) if absent."""
    try:
        import gi
    except ImportError:
        raise DeviceNotAvailable(
            "genicam camera",
            "the GenICam driver needs PyGObject (pip "
            "install 'reliefscan[genicam]') and Aravis 0.8 (Debian/Ubuntu: "
            "apt install gir1.2-aravis-0.8)",
        ) from None
    try:
        gi.require_version("Aravis", "0.8")
        from gi.repository import Aravis
    except (ValueError, ImportError) as exc:
        raise DeviceNotAvailable(
            "genicam camera",
            f"Aravis 0.8 is not installed ({exc}); Debian/Ubuntu: apt install gir1.2-aravis-0.8",
        ) from None
    return Aravis


def _without_tracebacks(exc: BaseException) -> BaseException:
    """``exc`` with the tracebacks of its chain dropped: their frames would keep the camera
    objects alive (and the camera taken: a GigE Vision camera serves one controller)."""
    seen = set()
    e = exc
    while e is not None and id(e) not in seen:
        seen.add(id(e))
        e.__traceback__ = None
        e = e.__cause__ or e.__context__
    return exc


class CallWorker:
    """One daemon thread that runs the camera's calls in order, each waited for with a deadline.

    Aravis blocks in its own protocol timeouts (2.5 s per unanswered GigE Vision
    request, retried); a deadline on our side reports a dead camera sooner and the
    abandoned call finishes (and fails) in the background.
    """

    def __init__(self, name: str):
        self._jobs: queue.Queue = queue.Queue()
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()
        self.stuck: str | None = None

    def _run(self) -> None:
        while True:
            job = self._jobs.get()
            if job is None:
                return
            fn, box, done = job
            try:
                box["value"] = fn()
            except BaseException as exc:  # handed to the waiting caller
                box["error"] = _without_tracebacks(exc)
            del fn, job
            done.set()

    def call(self, fn: Callable, timeout_s: float):
        """``fn()`` on the worker; (True, value or exception) or (False, None) past the deadline."""
        box: dict = {}
        done = threading.Event()
        self._jobs.put((fn, box, done))
        if not done.wait(timeout_s):
            return False, None
        return True, box.get("error", box.get("value"))

    def submit(self, fn: Callable) -> None:
        """Run ``fn()`` later without waiting (release of resources after a fault)."""
        self._jobs.put((fn, {}, threading.Event()))

    def stop(self) -> None:
        self._jobs.put(None)
