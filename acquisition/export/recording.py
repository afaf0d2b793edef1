"""Rerun recordings of a reconstruction (optional: ``pip install reliefscan[rerun]``).

A :class:`Recorder` has the same methods whether recording is on or off.  Off
(``Recorder()``, the default everywhere) every method returns at once: no array
is copied or converted, and :mod:`rerun` is never imported.  On, the arrays are
logged to a Rerun recording stream: :meth:`Recorder.to_file` writes an ``.rrd``
file without a viewer; :meth:`Recorder.spawn` and :meth:`Recorder.connect`
stream to a viewer (best effort).

Entity paths (README "Recordings"): static images at the stage boundaries
(``frames/white/az_XXX``, ``photometric/...``, ``structured_light/...``,
``fusion/...``, ``surface/...``, ``documents/...``), and scalar series on the
``iteration`` (Ward) and ``sweep`` (fusion) timelines.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

APPLICATION_ID = "reliefscan"

MESH_MAX_SIDE = 256
"""The recorded mesh keeps at most about this many vertices along its longer side."""


def _import_rerun():
    try:
        import rerun as rr
    except ImportError as exc:  # pragma: no cover - depends on the environment
        from ..errors import ReliefscanError

        raise ReliefscanError("recording needs rerun-sdk: pip install 'reliefscan[rerun]'") from exc
    return rr


def _normals_rgb(normals: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
    """(H, W, 3) unit normals → uint8 RGB ((n + 1) / 2), black where invalid."""
    n = np.nan_to_num(np.asarray(normals, np.float32), nan=0.0)
    rgb = np.clip((n + 1.0) * 127.5, 0, 255).astype(np.uint8)
    bad = ~np.all(np.isfinite(normals), axis=-1)
    if mask is not None:
        bad |= ~np.asarray(mask, bool)
    rgb[bad] = 0
    return rgb


class Recorder:
    """Logs a reconstruction's stages to Rerun; off unless made by a constructor below."""

    def __init__(self, stream: Any = None, rr: Any = None, path: Path | None = None):
        self._stream = stream
        self._rr = rr
        self.path = path

    # --- construction -------------------------------------------------------------------

    @classmethod
    def off(cls) -> "Recorder":
        return cls()

    @classmethod
    def _new_stream(cls, recording_name: str | None):
        rr = _import_rerun()
        stream = rr.RecordingStream(APPLICATION_ID)
        # only the explicit timelines (iteration, sweep): the stage outputs are static
        stream.set_log_time_enabled(False)
        stream.set_log_tick_enabled(False)
        if recording_name:
            stream.send_recording_name(recording_name)
        return rr, stream

    @classmethod
    def to_file(
        cls, path: str | Path, recording_name: str | None = None, *, spawn: bool = False
    ) -> "Recorder":
        """Record into an ``.rrd`` file (no viewer; ``spawn``: also to a spawned viewer)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        rr, stream = cls._new_stream(recording_name)
        if spawn:
            stream.spawn(connect=False)
            stream.set_sinks(rr.FileSink(str(path)), rr.GrpcSink())
        else:
            stream.save(str(path))
        return cls(stream, rr, path)

    @classmethod
    def spawn(cls, recording_name: str | None = None) -> "Recorder":
        """Stream to a freshly spawned viewer (best effort: needs the ``rerun`` viewer)."""
        rr, stream = cls._new_stream(recording_name)
        stream.spawn()
        return cls(stream, rr)

    @classmethod
    def connect(cls, url: str | None = None, recording_name: str | None = None) -> "Recorder":
        """Stream to a running viewer over gRPC (best effort)."""
        rr, stream = cls._new_stream(recording_name)
        stream.connect_grpc(url)
        return cls(stream, rr)

    @property
    def enabled(self) -> bool:
        return self._stream is not None

    def close(self) -> None:
        """Flush and end the recording (the file is complete afterwards)."""
        if self._stream is None:
            return
        self._stream.flush()
        self._stream.disconnect()
        self._stream = None

    def __enter__(self) -> "Recorder":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # --- logging --------------------------------------------------------------------------

    def image(self, path: str, image: np.ndarray) -> None:
        """A grey (H, W) or RGB (H, W, 3) image (float32 as is; NaN stays NaN)."""
        if self._stream is None:
            return
        self._stream.log(path, self._rr.Image(np.asarray(image)), static=True)

    def normals(self, path: str, normals: np.ndarray, mask: np.ndarray | None = None) -> None:
        """Unit normals as an RGB image ((n + 1) / 2)."""
        if self._stream is None:
            return
        self._stream.log(path, self._rr.Image(_normals_rgb(normals, mask)), static=True)

    def color(self, path: str, rgb: np.ndarray) -> None:
        """Linear RGB reflectance in [0, 1] as an 8-bit RGB image."""
        if self._stream is None:
            return
        u8 = (np.clip(np.nan_to_num(rgb, nan=0.0), 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
        self._stream.log(path, self._rr.Image(u8), static=True)

    def depth(self, path: str, height_mm: np.ndarray, meter: float = 1000.0) -> None:
        """A height map; ``meter`` is its units per metre (mm: 1000)."""
        if self._stream is None:
            return
        self._stream.log(
            path, self._rr.DepthImage(np.asarray(height_mm, np.float32), meter=meter), static=True
        )

    def segmentation(self, path: str, labels: np.ndarray) -> None:
        """Class ids per pixel (a bool mask: 0 / 1)."""
        if self._stream is None:
            return
        self._stream.log(
            path, self._rr.SegmentationImage(np.asarray(labels).astype(np.uint8)), static=True
        )

    def tensor(self, path: str, array: np.ndarray) -> None:
        if self._stream is None:
            return
        self._stream.log(path, self._rr.Tensor(np.asarray(array)), static=True)

    def text(self, path: str, text: str | dict, media_type: str = "text/plain") -> None:
        """A text document; a dict is written as JSON."""
        if self._stream is None:
            return
        if not isinstance(text, str):
            text = json.dumps(text, indent=2, default=str)
            media_type = "application/json" if media_type == "text/plain" else media_type
        self._stream.log(path, self._rr.TextDocument(text, media_type=media_type), static=True)

    def curve(self, path: str, x: np.ndarray, y: np.ndarray) -> None:
        """A static curve y(x) as a 2-D line strip (e.g. a phase-error curve over the phase)."""
        if self._stream is None:
            return
        pts = np.stack([np.asarray(x, np.float32), np.asarray(y, np.float32)], axis=1)
        self._stream.log(path, self._rr.LineStrips2D([pts]), static=True)

    def series(self, timeline: str, rows, fields: dict[str, str]) -> None:
        """Scalars per row on a sequence timeline.

        ``rows``: dicts (e.g. a result history); row i is at ``timeline`` = i + 1, or at
        its own ``timeline`` key when it has one.  ``fields`` maps an entity path to
        the row's key; missing, None or non-finite values are not logged.
        """
        if self._stream is None:
            return
        for i, row in enumerate(rows):
            self._stream.set_time(timeline, sequence=int(row.get(timeline, i + 1)))
            for path, key in fields.items():
                v = row.get(key)
                if isinstance(v, (int, float, np.floating, np.integer)) and math.isfinite(v):
                    self._stream.log(path, self._rr.Scalars(float(v)))
        self._stream.reset_time()

    def stage_timeline(self, timeline: dict) -> None:
        """A reconstruction's timeline (result.json ``timeline``) on the ``run_s`` timeline:
        ``timeline/stage/NAME`` is 1 while the stage runs, ``timeline/reading/read`` and
        ``timeline/reading/wait`` 1 while a worker reads frames / a stage waits for them."""
        if self._stream is None:
            return
        rows = [(f"timeline/stage/{name}", a, b) for name, a, b in timeline.get("stages", [])]
        reading = timeline.get("reading", {})
        rows += [("timeline/reading/read", r[0], r[1]) for r in reading.get("reads", [])]
        rows += [("timeline/reading/wait", w[0], w[1]) for w in reading.get("waits", [])]
        for path, a, b in sorted(rows, key=lambda r: r[1]):
            for t, v in ((a, 1.0), (b, 0.0)):
                self._stream.set_time("run_s", duration=float(t))
                self._stream.log(path, self._rr.Scalars(v))
        self._stream.reset_time()

    def mesh(
        self,
        path: str,
        height_mm: np.ndarray,
        pixel_pitch_mm: float,
        *,
        colors: np.ndarray | None = None,
        normals: np.ndarray | None = None,
        step: int = 1,
    ) -> None:
        """The surface as a triangle mesh in mm (decimated to ≤ MESH_MAX_SIDE per side)."""
        if self._stream is None:
            return
        from .mesh import height_to_mesh

        step = max(int(step), math.ceil(max(height_mm.shape) / MESH_MAX_SIDE))
        m = height_to_mesh(height_mm, pixel_pitch_mm, colors=colors, normals=normals, step=step)
        self._stream.log(
            path,
            self._rr.Mesh3D(
                vertex_positions=m.vertices,
                triangle_indices=m.faces,
                vertex_normals=m.normals,
                vertex_colors=m.colors,
            ),
            static=True,
        )


OFF = Recorder()
"""The shared recorder that records nothing."""
