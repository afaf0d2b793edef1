"""A GenICam machine-vision camera (GigE Vision, USB3 Vision) through Aravis.

Scientific cameras — 12-bit mono sensors, fixed exposure, software trigger —
speak GenICam: every setting is a named feature (``PixelFormat``,
``ExposureTime``, ``Gain``, ``TriggerSoftware``) described by an XML file the
camera serves.  `Aravis <https://github.com/AravisProject/aravis>`_ (LGPL)
implements the GigE Vision and USB3 Vision protocols and that feature tree; this
driver reaches it through GObject introspection (PyGObject and the system's
``Aravis-0.8`` typelib: Debian/Ubuntu ``gir1.2-aravis-0.8``; ``pip install
'reliefscan[genicam]'`` brings PyGObject).  They are imported when the camera
opens, never before.

Frames.  ``pixel_format`` chooses the sensor format; its bit depth is the
manifest's (values right-aligned, as the format defines them):

=================================  =====  =========================================
pixel_format                       bits   layout
=================================  =====  =========================================
Mono8                              8      one byte per pixel
Mono10, Mono12, Mono14, Mono16     10-16  little-endian uint16, right-aligned
Mono10Packed, Mono12Packed         10/12  GigE Vision: 2 pixels in 3 bytes
Mono10p, Mono12p                   10/12  PFNC: LSB-first bit stream (5 / 3 bytes)
=================================  =====  =========================================

Triggering.  ``trigger = "software"`` (the default) arms the camera's
``FrameStart`` trigger: each frame is exposed after the projector has shown its
pattern, so no stale frame can be taken.  ``trigger = "off"`` lets the camera
run free; each capture then drops the queued frames and ``flush_frames`` more,
whose exposure may have begun under the previous pattern.  ``averaging`` (the
plan's) averages that many frames into one.

Faults.  Every call that talks to the camera runs on one worker thread with a
deadline (``timeout_s``): a camera that stops answering (power, cable) is an
error within ``timeout_s`` of the unanswered request — at most twice
``timeout_s`` after its last frame — never a hang; later calls fail at once.
An incomplete buffer (missing packets, size mismatch, aborted) or a frame that
does not arrive while the camera still answers is taken again, at most
``retries`` times, then the capture fails naming every attempt.

:meth:`GenICamCamera.describe` records the camera (vendor, model, serial,
firmware, address) and its feature values (pixel format, region, exposure,
gain, black level, temperature where the camera has one) in the scan's
manifest metadata.

The driver is three modules: this one (the camera: connection, settings, frames),
:mod:`.genicam_features` (the feature tree written and read back) and :mod:`.genicam_link`
(Aravis and the worker thread); the pure pixel decoding is :mod:`.pixel_formats`.
"""

from __future__ import annotations

from typing import Any, Callable, Mapping

import numpy as np

from ..scan import Response
from .base import DriverCamera, average_frames
from .errors import DeviceDisconnected, DeviceError, DeviceNotAvailable
from .genicam_features import GenICamFeatures
from .genicam_link import CallWorker, load_aravis
from .pixel_formats import PIXEL_FORMATS, decode_pixels

__all__ = ["PIXEL_FORMATS", "TRIGGERS", "GenICamCamera", "decode_pixels", "load_aravis"]

TRIGGERS = ("software", "off")


# ----------------------------------------------------------------------------- the camera


class GenICamCamera(GenICamFeatures, DriverCamera):
    """A GenICam camera (GigE Vision / USB3 Vision) read through Aravis.

    Parameters
    ----------
    device : str, optional
        Which camera: an Aravis device id (``Basler-21512345``), a serial number,
        an IP address or host name (GigE Vision), as ``reliefscan devices``
        lists them; None: the first camera found.
    pixel_format : str
        One of :data:`PIXEL_FORMATS`; fixes :attr:`bit_depth`.
    bit_depth : int, optional
        Must equal the format's depth when given (a check of the rig file).
    response : Response
        The camera's response (machine-vision sensors: linear, the default).
    exposure_ms, gain, black_level : float, optional
        Set on open (automatic exposure and gain are switched off first) and
        read back; the camera's own units for gain and black level.
    trigger : {"software", "off"}
        Software ``FrameStart`` trigger per frame, or a free-running camera.
    flush_frames : int
        Free-running only: frames dropped after the queued ones, before each capture.
    buffers : int
        Frame buffers queued on the stream.
    timeout_s : float
        Deadline of one frame and of every camera request.
    retries : int
        Extra attempts at a frame after an incomplete buffer or a frame that
        did not arrive (the camera still answering).
    width, height, offset_x, offset_y : int, optional
        Sensor region (default: the camera's current one).
    binning : int, optional
        Horizontal and vertical binning.
    packet_size : int or "auto", optional
        GigE Vision stream packet size in bytes, or negotiate the largest the
        network carries (jumbo frames).
    features : dict, optional
        More GenICam features set on open by name, after the ones above
        (``{"ReverseX": false, "LUTEnable": false}``); their values are recorded.
    """

    driver = "genicam"

    def __init__(
        self,
        device: str | None = None,
        *,
        pixel_format: str = "Mono12",
        bit_depth: int | None = None,
        response: Response | None = None,
        exposure_ms: float | None = None,
        gain: float | None = None,
        black_level: float | None = None,
        trigger: str = "software",
        flush_frames: int = 1,
        buffers: int = 4,
        timeout_s: float = 2.0,
        retries: int = 2,
        width: int | None = None,
        height: int | None = None,
        offset_x: int | None = None,
        offset_y: int | None = None,
        binning: int | None = None,
        packet_size: int | str | None = None,
        features: Mapping[str, Any] | None = None,
    ):
        if pixel_format not in PIXEL_FORMATS:
            raise ValueError(
                f"genicam camera: pixel_format {pixel_format!r}; supported: "
                f"{', '.join(PIXEL_FORMATS)}"
            )
        bits = PIXEL_FORMATS[pixel_format][0]
        if bit_depth is not None and int(bit_depth) != bits:
            raise ValueError(
                f"genicam camera: bit_depth {bit_depth} does not match pixel_format "
                f"{pixel_format} ({bits} bits); leave bit_depth out or change one"
            )
        if trigger not in TRIGGERS:
            raise ValueError(
                f"genicam camera: trigger {trigger!r}; expected one of {', '.join(TRIGGERS)}"
            )
        for name, v, lo in (
            ("buffers", buffers, 1),
            ("retries", retries, 0),
            ("flush_frames", flush_frames, 0),
        ):
            if not (isinstance(v, int) and not isinstance(v, bool) and v >= lo):
                raise ValueError(f"genicam camera: {name} {v!r}; expected an integer >= {lo}")
        if not (float(timeout_s) > 0):
            raise ValueError(f"genicam camera: timeout_s {timeout_s!r}; expected > 0")
        if (
            packet_size is not None
            and packet_size != "auto"
            and not (isinstance(packet_size, int) and packet_size > 0)
        ):
            raise ValueError(
                f"genicam camera: packet_size {packet_size!r}; expected bytes > 0 or 'auto'"
            )
        self.device = None if device in (None, "") else str(device)
        self.port = self.device or "first camera found"
        self.pixel_format = pixel_format
        self._bit_depth = bits
        self._response = response or Response()
        self._want = {"exposure_ms": exposure_ms, "gain": gain, "black_level": black_level}
        self.trigger = trigger
        self.flush_frames = int(flush_frames)
        self.buffers = int(buffers)
        self.timeout_s = float(timeout_s)
        self.retries = int(retries)
        self.region = {"width": width, "height": height, "offset_x": offset_x, "offset_y": offset_y}
        self.binning = binning
        self.packet_size = packet_size
        self.features = dict(features or {})
        self._ar = None
        self._cam = None
        self._dev = None
        self._stream = None
        self._worker: CallWorker | None = None
        self._format_code: int | None = None
        self._shape: tuple[int, int] | None = None
        self._exposure_ms: float | None = None
        self._gain: float | None = None
        self._info: dict = {}
        self._lost = False
        self.frames_taken = 0
        self.attempts_failed = 0
        #: The last frames' problems (status names, timeouts) that led to a retry.
        self.last_problems: list[str] = []

    # -- plumbing
    def _err(self, cls, message: str) -> DeviceError:
        return cls(self.name, message, port=self.port)

    def _call(self, fn: Callable, what: str, timeout_s: float | None = None):
        """``fn()`` on the worker thread within the deadline; Aravis errors become DeviceErrors."""
        w = self._worker
        if w is None:
            raise self._err(DeviceError, "the camera is not open")
        if w.stuck is not None:
            raise self._err(
                DeviceDisconnected,
                f"the camera stopped answering earlier "
                f"({w.stuck}); check its power and cable, then resume the scan",
            )
        if self._lost:
            raise self._err(
                DeviceDisconnected,
                "the camera's control connection was lost "
                "(heartbeat); check its power and cable, then resume the scan",
            )
        t = self.timeout_s if timeout_s is None else timeout_s
        finished, value = w.call(fn, t)
        if not finished:
            w.stuck = f"no answer to {what} within {t:g} s"
            raise self._err(
                DeviceDisconnected,
                f"no answer to {what} within {t:g} s: the camera is off, unplugged or unreachable",
            )
        if isinstance(value, BaseException):
            if isinstance(value, DeviceError):
                raise value
            from gi.repository import GLib

            if isinstance(value, GLib.Error):
                msg = value.message
                cls = DeviceDisconnected if "timeout" in msg.lower() else DeviceError
                if cls is DeviceDisconnected:
                    w.stuck = f"{what}: {msg}"
                raise self._err(cls, f"{what} failed: {msg}") from None
            raise value
        return value

    # -- connection
    def open(self) -> "GenICamCamera":
        if self._cam is not None:
            return self
        self._ar = load_aravis()
        self._worker = CallWorker("genicam-camera")
        self._lost = False
        try:
            # opening searches the network when the camera is named by id or not at all
            self._call(
                self._open_on_worker, "opening the camera", timeout_s=max(self.timeout_s, 5.0)
            )
        except DeviceDisconnected as exc:
            self.close()
            raise DeviceNotAvailable(self.name, exc.message, port=self.port) from None
        except BaseException:
            self.close()
            raise
        return self

    def _open_on_worker(self) -> None:
        ar = self._ar
        from gi.repository import GLib

        try:
            cam = ar.Camera.new(self.device)
        except GLib.Error as exc:
            raise DeviceNotAvailable(
                self.name,
                f"cannot open the camera: {exc.message} "
                "(reliefscan devices lists the cameras found)",
                port=self.port,
            ) from None
        if cam is None:  # pragma: no cover - older Aravis returns None instead of raising
            raise DeviceNotAvailable(
                self.name,
                "no GenICam camera found (reliefscan devices lists the cameras found)",
                port=self.port,
            )
        self._cam, self._dev = cam, cam.get_device()
        try:
            self._dev.connect("control-lost", self._on_control_lost)
        except TypeError:  # pragma: no cover - a device without the signal
            pass
        self._configure()
        self._info = self._read_info()
        self._start_stream()

    def _on_control_lost(self, *_args) -> None:
        self._lost = True

    def _start_stream(self) -> None:
        ar, cam = self._ar, self._cam
        from gi.repository import GLib

        try:
            stream = cam.create_stream(None, None)
        except GLib.Error as exc:
            raise self._err(DeviceError, f"cannot open the image stream: {exc.message}") from None
        if stream is None:  # pragma: no cover
            raise self._err(DeviceError, "cannot open the image stream")
        payload = int(cam.get_payload())
        for _ in range(self.buffers):
            stream.push_buffer(ar.Buffer.new_allocate(payload))
        self._stream = stream
        cam.start_acquisition()

    def close(self) -> None:
        w, self._worker = self._worker, None
        if w is None:
            return
        # the last references go on the worker: freeing a GigE Vision device says goodbye to
        # the camera, which waits on the network when the camera is gone
        held = [self._stream, self._cam, self._dev]
        self._cam = self._dev = self._stream = None
        healthy = w.stuck is None and not self._lost

        def release():
            if healthy and held[1] is not None:
                try:
                    held[1].stop_acquisition()
                except Exception:
                    pass
            held.clear()

        if healthy:
            w.call(release, self.timeout_s)
        else:
            w.submit(release)
        w.stop()

    def describe(self) -> dict:
        d = {
            "driver": self.driver,
            "device": self.device,
            "pixel_format": self.pixel_format,
            "bit_depth": self._bit_depth,
            "trigger": self.trigger,
            "buffers": self.buffers,
            "timeout_s": self.timeout_s,
            "retries": self.retries,
        }
        if self.trigger == "off":
            d["flush_frames"] = self.flush_frames
        if self._cam is not None and self._worker is not None and self._worker.stuck is None:
            try:
                d.update(self._info)
                d.update(self._call(self._read_features, "reading the camera's features"))
            except DeviceError:
                d["features_unread"] = True
        return d

    # -- settings
    @property
    def exposure_ms(self) -> float | None:
        return self._exposure_ms if self._cam is not None else self._want["exposure_ms"]

    @exposure_ms.setter
    def exposure_ms(self, value: float) -> None:
        self._want["exposure_ms"] = float(value)
        if self._cam is not None:
            self._call(lambda: self._set_exposure(value), f"setting exposure {value:g} ms")

    @property
    def gain(self) -> float | None:
        return self._gain if self._cam is not None else self._want["gain"]

    @gain.setter
    def gain(self, value: float) -> None:
        self._want["gain"] = float(value)
        if self._cam is not None:
            self._call(lambda: self._set_gain(value), f"setting gain {value:g}")

    # -- frames
    def _drain(self) -> int:
        """Requeue the frames waiting in the stream's output queue (taken before this capture)."""
        n = 0
        while True:
            buf = self._stream.try_pop_buffer()
            if buf is None:
                return n
            self._stream.push_buffer(buf)
            n += 1

    def _pop(self):
        return self._stream.timeout_pop_buffer(int(self.timeout_s * 1e6))

    def _take(self):
        """One buffer's image, or a str saying what went wrong with it (the buffer requeued)."""
        buf = self._pop()
        if buf is None:
            return None
        ar = self._ar
        try:
            status = buf.get_status()
            if status != ar.BufferStatus.SUCCESS:
                return status.value_nick.upper().replace("-", "_")
            kinds = ar.BufferPayloadType
            images = (kinds.IMAGE, getattr(kinds, "EXTENDED_CHUNK_DATA", kinds.IMAGE))  # + chunks
            if buf.get_payload_type() not in images:
                return DeviceError(
                    self.name,
                    f"the camera sent a {buf.get_payload_type()} "
                    "buffer, not an image (multipart or compressed streams are "
                    "not supported)",
                    port=self.port,
                )
            w, h = int(buf.get_image_width()), int(buf.get_image_height())
            code = int(buf.get_image_pixel_format())
            if (h, w) != self._shape or code != self._format_code:
                return DeviceError(
                    self.name,
                    f"the camera sent a {w}x{h} frame in pixel format "
                    f"0x{code:08x}, expected {self._shape[1]}x{self._shape[0]} "
                    f"{self.pixel_format} (0x{self._format_code:08x})",
                    port=self.port,
                )
            try:
                pad = int(buf.get_image_padding()[0])
            except (AttributeError, TypeError):  # pragma: no cover - older Aravis
                pad = 0
            data = buf.get_image_data() if hasattr(buf, "get_image_data") else buf.get_data()
            try:
                return decode_pixels(data, w, h, self.pixel_format, pad)
            except ValueError as exc:
                return f"incomplete image ({exc})"
        finally:
            self._stream.push_buffer(buf)

    def _grab(self) -> np.ndarray:
        problems: list[str] = []
        for _attempt in range(self.retries + 1):
            if self.trigger == "software":
                self._call(self._drain, "reading the stream")
                self._call(self._cam.software_trigger, "the software trigger")
            result = self._call(self._take, "waiting for a frame", timeout_s=self.timeout_s + 1.0)
            if isinstance(result, np.ndarray):
                self.frames_taken += 1
                self.last_problems = problems
                return result
            if isinstance(result, DeviceError):
                raise result
            if result is None:
                # no frame: is the camera still there?  (a register read, on its control channel)
                self._call(
                    lambda: self._dev.read_register(0x0000), "a register read after a missing frame"
                )
                problems.append(f"no frame within {self.timeout_s:g} s")
            else:
                problems.append(str(result))
            self.attempts_failed += 1
        raise self._err(
            DeviceError,
            f"no complete frame in {self.retries + 1} attempts ("
            + "; ".join(problems)
            + "): the camera answers, but its images do not "
            "arrive whole (network: cable, switch, packet size, firewall; or a too "
            "short timeout_s)",
        )

    def capture(self, averaging: int = 1, *, key: tuple | None = None) -> np.ndarray:
        if self._cam is None:
            raise self._err(DeviceError, "the camera is not open")
        if self.trigger == "off":
            self._call(self._drain, "reading the stream")
            for _ in range(self.flush_frames):
                self._grab()
        return average_frames(self._grab, averaging, self._bit_depth, self.name)
