"""``reliefscan view OUT --serve``: the viewer folder over HTTP on 127.0.0.1 only.

For browsers that refuse pages from ``file://`` (the page itself needs no server).  Serves the
files of one viewer folder, read-only (GET and HEAD), to the loopback interface; nothing
outside that folder is reachable (the standard library's handler resolves paths under it).
"""

from __future__ import annotations

import functools
import http.server
import threading
from pathlib import Path

from ...errors import ReliefscanError

__all__ = ["serve_viewer", "ViewerServer"]

HOST = "127.0.0.1"


class _Handler(http.server.SimpleHTTPRequestHandler):
    extensions_map = {
        **http.server.SimpleHTTPRequestHandler.extensions_map,
        ".js": "text/javascript",
        ".css": "text/css",
        ".html": "text/html",
    }

    def list_directory(self, path):  # no folder listings
        self.send_error(404, "not found")
        return None

    def end_headers(self):
        self.send_header("Cache-Control", "no-cache")
        super().end_headers()

    def log_message(self, format, *args):  # quiet: the command prints the URL once
        pass


class ViewerServer:
    """A threaded HTTP server of one viewer folder; ``url`` is its index page."""

    def __init__(self, folder: Path, port: int = 0):
        folder = Path(folder)
        if not (folder / "index.html").is_file():
            raise ReliefscanError(f"{folder}: no index.html (run reliefscan view OUT first)")
        handler = functools.partial(_Handler, directory=str(folder.resolve()))
        try:
            self.httpd = http.server.ThreadingHTTPServer((HOST, int(port)), handler)
        except OSError as e:
            raise ReliefscanError(
                f"--port {port}: cannot listen on {HOST} ({e.strerror})"
            ) from None
        self.httpd.daemon_threads = True
        self.port = self.httpd.server_address[1]
        self.url = f"http://{HOST}:{self.port}/index.html"
        self._thread: threading.Thread | None = None

    def start(self) -> "ViewerServer":
        """Serve in a background thread (for tests and scripts)."""
        self._thread = threading.Thread(target=self.httpd.serve_forever, daemon=True)
        self._thread.start()
        return self

    def serve_forever(self) -> None:
        self.httpd.serve_forever()

    def close(self) -> None:
        self.httpd.shutdown() if self._thread is not None else None
        self.httpd.server_close()


def serve_viewer(folder: str | Path, port: int = 0) -> ViewerServer:
    """A :class:`ViewerServer` of ``folder`` (not started)."""
    return ViewerServer(Path(folder), port)
