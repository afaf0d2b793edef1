"""A camera through OpenCV's ``VideoCapture`` (USB/UVC cameras, V4L2, DirectShow, GStreamer).

OpenCV (``opencv-python-headless``, already a dependency) reads most USB
cameras and frame grabbers.  It is a pragmatic driver: 8-bit frames (16-bit
where the backend delivers them with ``convert_rgb = false``), exposure and gain
through ``CAP_PROP_EXPOSURE`` / ``CAP_PROP_GAIN``, whose units depend on the
backend (``exposure_units``).  Machine-vision cameras with 10–16-bit sensors,
software triggers and exact exposure control go through the GenICam driver
(:mod:`.genicam`, Aravis) behind the same :class:`~.base.Camera` interface.

``device`` is a camera index (``0``), a device path (``/dev/video2``), a video
file or an image sequence (``frames/img_%03d.png``), or a GStreamer pipeline.
Every read runs with a deadline: a camera that stops delivering frames yields
:class:`~.errors.DeviceTimeout`, not a hang.  After the projector changes its
image, ``flush_frames`` stale frames (queued in the driver's buffer while the
old image was shown) are read and dropped before the frames that count.
"""

from __future__ import annotations

import math
import threading

import numpy as np

from ..scan import Response
from .base import DriverCamera, average_frames
from .errors import DeviceError, DeviceNotAvailable, DeviceTimeout

__all__ = ["OpenCVCamera", "EXPOSURE_UNITS"]

#: How ``exposure_ms`` maps to CAP_PROP_EXPOSURE: V4L2 uses 100 µs steps,
#: DirectShow/MSMF log2(seconds); ``raw`` passes the number through.
EXPOSURE_UNITS = ("raw", "ms", "100us", "log2s")


def _to_driver(ms: float, units: str) -> float:
    if units == "ms" or units == "raw":
        return float(ms)
    if units == "100us":
        return float(ms) * 10.0
    return math.log2(float(ms) / 1000.0)


def _from_driver(v: float, units: str) -> float:
    if units == "ms" or units == "raw":
        return float(v)
    if units == "100us":
        return float(v) / 10.0
    return 1000.0 * 2.0 ** float(v)


class OpenCVCamera(DriverCamera):
    """A camera read with ``cv2.VideoCapture``.

    Parameters
    ----------
    device : int or str
        Camera index, device path, file, image-sequence pattern or pipeline.
    width, height : int, optional
        Requested frame size (the camera may refuse: the real size is read
        from the first frame and checked on every frame after).
    bit_depth : int
        8, or 10–16 for backends that deliver uint16 frames.
    response : Response
        The camera's response (record what it really is: Carré needs linear).
    exposure_ms, gain : float, optional
        Set on open (manual exposure is requested first).
    exposure_units : str
        One of :data:`EXPOSURE_UNITS`.
    flush_frames : int
        Frames read and dropped before each capture.
    timeout_s : float
        Deadline of one frame read.
    backend : str, optional
        OpenCV API preference by name, e.g. ``"V4L2"``, ``"DSHOW"``, ``"GSTREAMER"``.
    convert_rgb : bool
        Passed as CAP_PROP_CONVERT_RGB (false to receive raw 16-bit frames).
    """

    driver = "opencv"

    def __init__(
        self,
        device: int | str = 0,
        *,
        width: int | None = None,
        height: int | None = None,
        bit_depth: int = 8,
        response: Response | None = None,
        exposure_ms: float | None = None,
        gain: float | None = None,
        exposure_units: str = "raw",
        flush_frames: int = 1,
        timeout_s: float = 5.0,
        backend: str | None = None,
        convert_rgb: bool = True,
    ):
        if exposure_units not in EXPOSURE_UNITS:
            raise ValueError(
                f"opencv camera: exposure_units {exposure_units!r}; expected one of "
                f"{', '.join(EXPOSURE_UNITS)}"
            )
        if bit_depth not in (8, 10, 12, 14, 16):
            raise ValueError(
                f"opencv camera: bit_depth {bit_depth!r}; expected 8, 10, 12, 14 or 16"
            )
        self.device = device
        self.port = str(device)
        self.width, self.height = width, height
        self._bit_depth = int(bit_depth)
        self._response = response or Response()
        self._exposure_ms = exposure_ms
        self._gain = gain
        self.exposure_units = exposure_units
        self.flush_frames = int(flush_frames)
        self.timeout_s = float(timeout_s)
        self.backend = backend
        self.convert_rgb = bool(convert_rgb)
        self._cap = None
        self._shape: tuple[int, int] | None = None

    # -- connection
    def open(self) -> "OpenCVCamera":
        if self._cap is not None:
            return self
        import cv2

        api = cv2.CAP_ANY
        if self.backend:
            api = getattr(cv2, f"CAP_{str(self.backend).upper()}", None)
            if api is None:
                raise DeviceNotAvailable(
                    self.name, f"unknown OpenCV backend {self.backend!r}", port=self.port
                )
        cap = self._call(lambda: cv2.VideoCapture(self.device, api), "opening the camera")
        if not cap.isOpened():
            cap.release()
            raise DeviceNotAvailable(
                self.name,
                "cannot open the camera (not connected, in use "
                "by another program, or no permission)",
                port=self.port,
            )
        self._cap = cap
        try:
            if not self.convert_rgb:
                cap.set(cv2.CAP_PROP_CONVERT_RGB, 0)
            if self.width:
                cap.set(cv2.CAP_PROP_FRAME_WIDTH, int(self.width))
            if self.height:
                cap.set(cv2.CAP_PROP_FRAME_HEIGHT, int(self.height))
            if self._exposure_ms is not None:
                self.exposure_ms = self._exposure_ms
            if self._gain is not None:
                self.gain = self._gain
            self._shape = self._grab().shape
        except BaseException:
            self.close()
            raise
        return self

    def close(self) -> None:
        cap, self._cap = self._cap, None
        if cap is not None:
            try:
                cap.release()
            except Exception:
                pass

    def describe(self) -> dict:
        return {
            "driver": self.driver,
            "device": self.port,
            "bit_depth": self._bit_depth,
            "exposure_ms": self._exposure_ms,
            "gain": self._gain,
            "exposure_units": self.exposure_units,
            "flush_frames": self.flush_frames,
        }

    # -- settings
    @property
    def exposure_ms(self) -> float | None:
        if self._cap is not None:
            import cv2

            v = self._cap.get(cv2.CAP_PROP_EXPOSURE)
            if v and self.exposure_units != "raw":
                return _from_driver(v, self.exposure_units)
        return self._exposure_ms

    @exposure_ms.setter
    def exposure_ms(self, value: float) -> None:
        self._exposure_ms = float(value)
        if self._cap is None:
            return
        import cv2

        # manual exposure first: V4L2 wants 1 (0.25 through some builds), DirectShow 0
        for manual in (1, 0.25, 0):
            if self._cap.set(cv2.CAP_PROP_AUTO_EXPOSURE, manual):
                break
        if not self._cap.set(cv2.CAP_PROP_EXPOSURE, _to_driver(value, self.exposure_units)):
            raise DeviceError(
                self.name,
                f"the camera refused exposure {value:g} ms ({self.exposure_units} units)",
                port=self.port,
            )

    @property
    def gain(self) -> float | None:
        return self._gain

    @gain.setter
    def gain(self, value: float) -> None:
        self._gain = float(value)
        if self._cap is None:
            return
        import cv2

        if not self._cap.set(cv2.CAP_PROP_GAIN, float(value)):
            raise DeviceError(self.name, f"the camera refused gain {value:g}", port=self.port)

    # -- frames
    def _call(self, fn, what: str):
        """Run ``fn`` with a deadline (OpenCV calls cannot be interrupted)."""
        box: dict = {}

        def run():
            try:
                box["value"] = fn()
            except BaseException as exc:  # handed to the caller
                box["error"] = exc

        t = threading.Thread(target=run, daemon=True, name="opencv-camera")
        t.start()
        t.join(self.timeout_s)
        if t.is_alive():
            raise DeviceTimeout(
                self.name, f"{what} did not finish within {self.timeout_s:g} s", port=self.port
            )
        if "error" in box:
            raise DeviceError(self.name, f"{what} failed: {box['error']}", port=self.port)
        return box["value"]

    def _grab(self) -> np.ndarray:
        if self._cap is None:
            raise DeviceError(self.name, "the camera is not open", port=self.port)
        ok, frame = self._call(self._cap.read, "reading a frame")
        if not ok or frame is None:
            raise DeviceError(
                self.name,
                "no frame (the camera stopped delivering, or the stream ended)",
                port=self.port,
            )
        frame = np.asarray(frame)
        if frame.ndim == 3:
            import cv2

            frame = cv2.cvtColor(
                frame, cv2.COLOR_BGR2GRAY if frame.shape[2] == 3 else cv2.COLOR_BGRA2GRAY
            )
        if self._bit_depth == 8 and frame.dtype != np.uint8:
            raise DeviceError(
                self.name, f"frames are {frame.dtype}, but bit_depth is 8", port=self.port
            )
        if self._bit_depth > 8 and frame.dtype != np.uint16:
            raise DeviceError(
                self.name,
                f"frames are {frame.dtype}, but bit_depth "
                f"{self._bit_depth} needs uint16 frames (convert_rgb = false?)",
                port=self.port,
            )
        if self._shape is not None and frame.shape != self._shape:
            raise DeviceError(
                self.name,
                f"frame size changed to {frame.shape[1]}x"
                f"{frame.shape[0]} from {self._shape[1]}x{self._shape[0]}",
                port=self.port,
            )
        return frame

    def capture(self, averaging: int = 1, *, key: tuple | None = None) -> np.ndarray:
        for _ in range(max(0, self.flush_frames)):
            self._grab()
        return average_frames(self._grab, averaging, self._bit_depth, self.name)
