"""The device interfaces of the rig: camera, projector (the light), rotation and elevation stage.

A scan (:mod:`acquisition.capture.run`) talks to the hardware only through these
small abstract classes; the drivers (simulated, OpenCV camera, full-screen
projector window, Zaber and GRBL stages) implement them.  Hardware libraries
(pyserial, OpenCV capture, pygame) are imported by the drivers only, lazily, and
never reach ``kernels/``.

Every device is a context manager: ``open()`` connects, ``close()`` releases
(closing twice is harmless).  Every operation that waits on hardware has a
timeout and raises :class:`~acquisition.devices.errors.DeviceTimeout` when it
passes; no call blocks forever.

Conventions (kernels/CONVENTIONS.md): frames are ``(H, W)`` arrays indexed ``[row, col]``;
azimuths in degrees, φ from +x (image right) toward +y (image up); lengths in mm.
"""

from __future__ import annotations

import abc
import math
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from ..scan import Response
from .errors import DeviceError, DeviceTimeout

__all__ = [
    "PATTERN_KINDS",
    "COLORS",
    "Pattern",
    "Device",
    "Camera",
    "DriverCamera",
    "Projector",
    "RotationStage",
    "ElevationStage",
    "average_frames",
    "angle_difference",
    "wait_until",
]

COLORS = ("red", "green", "blue")
#: What a projector can show.  ``black`` is the projector's darkest image (dark frames);
#: ``gray`` a uniform drive level (the projector calibration's ramp, never pre-compensated).
PATTERN_KINDS = ("black", "white") + COLORS + ("fringe", "gray")


@dataclass(frozen=True)
class Pattern:
    """One projector image.

    For ``kind == "fringe"`` the projector casts on the reference plane
    (z = 0) ``I = A + B cos(s · 2π (x cos φ + y sin φ) / period_mm + phase_rad)``
    (SCAN_FORMAT.md §6), φ = ``azimuth_deg`` being the light's azimuth.  The
    fringes are oriented by the projector's mounting: on the paper's rig the
    projector rides the rotation stage, so ``azimuth_deg`` is the azimuth the
    pattern is meant for (a check for the simulated rig and a record for a real
    one); the sign s is the rig's ``phase_increases``.
    """

    kind: str
    """One of :data:`PATTERN_KINDS`."""
    period_mm: float | None = None
    """Fringe period measured on the reference plane along the light's horizontal direction."""
    phase_rad: float = 0.0
    """Fringe phase offset (the k-th Carré step is k·δ)."""
    azimuth_deg: float | None = None
    """The light azimuth the fringes are projected from."""
    level: float | None = None
    """``gray``: the drive level in [0, 1] (8-bit value / 255), shown as it is."""

    def __post_init__(self):
        if self.kind not in PATTERN_KINDS:
            raise ValueError(
                f"unknown pattern {self.kind!r}; expected one of {', '.join(PATTERN_KINDS)}"
            )
        if self.kind == "gray":
            if self.level is None or not (0.0 <= float(self.level) <= 1.0):
                raise ValueError(f"gray pattern: level {self.level!r}; expected 0 <= level <= 1")
        elif self.level is not None:
            raise ValueError(f"{self.kind} pattern: takes no level")
        if self.kind == "fringe":
            if self.period_mm is None or not (float(self.period_mm) > 0):
                raise ValueError(f"fringe pattern: period_mm {self.period_mm!r}; expected > 0")
        elif self.period_mm is not None:
            raise ValueError(f"{self.kind} pattern: takes no period_mm")

    def describe(self) -> str:
        if self.kind == "gray":
            return f"gray {self.level:g}"
        if self.kind != "fringe":
            return self.kind
        return (
            f"fringes p={self.period_mm:g} mm phase={math.degrees(self.phase_rad):g}° "
            f"az={self.azimuth_deg:g}°"
            if self.azimuth_deg is not None
            else f"fringes p={self.period_mm:g} mm phase={math.degrees(self.phase_rad):g}°"
        )


class Device(abc.ABC):  # noqa: B024 (abstract by role; every method has a harmless default)
    """Base of every device: open/close and a context manager.

    Subclasses set ``kind`` (``"camera"``, ...) and ``driver`` (``"zaber"``, ...)
    and override :meth:`open`, :meth:`close` and :meth:`describe` as needed.
    """

    kind: str = "device"
    driver: str = "abstract"

    @property
    def name(self) -> str:
        """How messages name this device, e.g. ``"zaber stage"``."""
        return f"{self.driver} {self.kind}"

    def open(self) -> "Device":
        """Connect.  Returns self.  Raises DeviceNotAvailable if the device cannot be opened."""
        return self

    def close(self) -> None:  # noqa: B027 (a default that does nothing, on purpose)
        """Release the device; harmless when closed already."""

    def describe(self) -> dict:
        """Settings to record with a scan (JSON-serializable, no secrets)."""
        return {"driver": self.driver}

    def __enter__(self):
        return self.open()

    def __exit__(self, exc_type, exc, tb) -> bool:
        self.close()
        return False


class Camera(Device):
    """A camera: exposure, gain, bit depth; captures (N-frame averaged) grayscale frames."""

    kind = "camera"

    @property
    @abc.abstractmethod
    def bit_depth(self) -> int:
        """Bits per pixel of the frames (8, 10, 12, 14 or 16; values right-aligned)."""

    @property
    @abc.abstractmethod
    def shape(self) -> tuple[int, int]:
        """``(height, width)`` of every frame."""

    @property
    def response(self) -> Response:
        """How stored values relate to linear intensity (recorded in the manifest)."""
        return Response()

    @property
    def dtype(self) -> np.dtype:
        return np.dtype(np.uint8 if self.bit_depth == 8 else np.uint16)

    @property
    @abc.abstractmethod
    def exposure_ms(self) -> float | None:
        """Exposure time in ms (None: the camera's automatic or unknown setting)."""

    @exposure_ms.setter
    @abc.abstractmethod
    def exposure_ms(self, value: float) -> None: ...

    @property
    @abc.abstractmethod
    def gain(self) -> float | None:
        """Analog gain (driver units; None: unknown)."""

    @gain.setter
    @abc.abstractmethod
    def gain(self, value: float) -> None: ...

    @abc.abstractmethod
    def capture(self, averaging: int = 1, *, key: tuple | None = None) -> np.ndarray:
        """One frame, the mean of ``averaging`` exposures.

        Parameters
        ----------
        averaging : int
            Exposures averaged into the frame (noise falls as its square root).
        key : tuple, optional
            The frame's identity in the scan ``(role, azimuth_deg, period_mm,
            step_index, n)``.  Real cameras ignore it (or log it); the
            simulated camera seeds its noise with it, so a frame is
            reproducible whatever the order or the interruptions of a scan.

        Returns
        -------
        ndarray, shape (H, W)
            uint8 for 8 bits, else uint16 with values ≤ 2**bit_depth − 1.

        Raises
        ------
        DeviceError, DeviceTimeout
        """


class DriverCamera(Camera):
    """A camera driver whose format is set when it is made (``_bit_depth``, ``_response``) and
    whose frame size it learns when it opens (``_shape``, None until then); the OpenCV and
    GenICam drivers."""

    _shape: tuple[int, int] | None = None

    @property
    def bit_depth(self) -> int:
        return self._bit_depth

    @property
    def response(self) -> Response:
        return self._response

    @property
    def shape(self) -> tuple[int, int]:
        if self._shape is None:
            raise DeviceError(self.name, "the camera is not open", port=self.port)
        return self._shape


class Projector(Device):
    """The light: a projector showing solid white, a solid color, fringes, or black."""

    kind = "projector"
    #: Sign of the projected phase (SCAN_FORMAT.md §6): "toward_light" or "away_from_light".
    phase_increases: str = "toward_light"
    #: The measured response (:class:`~acquisition.scan.ProjectorResponse`) the fringes
    #: are pre-compensated with, in the projector's 8-bit levels; None: none.
    compensation = None

    def precompensate(self, response) -> None:
        """Pre-compensate every later fringe pattern with ``response`` (None: stop)."""
        self.compensation = response

    @abc.abstractmethod
    def show(self, pattern: Pattern) -> None:
        """Show ``pattern`` and return once it is on the object (after the projector's latency)."""

    def show_black(self) -> None:
        self.show(Pattern("black"))

    def show_white(self) -> None:
        self.show(Pattern("white"))

    def show_color(self, color: str) -> None:
        """Solid ``"red"``, ``"green"`` or ``"blue"``."""
        if color not in COLORS:
            raise ValueError(f"unknown color {color!r}; expected one of {', '.join(COLORS)}")
        self.show(Pattern(color))

    def show_fringes(
        self, period_mm: float, phase_rad: float, azimuth_deg: float | None = None
    ) -> None:
        self.show(Pattern("fringe", float(period_mm), float(phase_rad), azimuth_deg))


class _Axis(Device):
    """A motorized axis: home, move, wait until settled, report its position."""

    #: How close (in the axis unit) the settled position must be to the target.
    tolerance: float = 0.01
    #: Default time to wait for a move or homing to finish, seconds.
    move_timeout_s: float = 60.0

    @abc.abstractmethod
    def home(self, timeout_s: float | None = None) -> None:
        """Find the reference position and wait until done."""

    @abc.abstractmethod
    def is_moving(self) -> bool:
        """True while the axis moves."""

    def wait_settled(self, timeout_s: float | None = None) -> None:
        """Return once the axis has stopped; DeviceTimeout after ``timeout_s``."""
        timeout = self.move_timeout_s if timeout_s is None else timeout_s
        wait_until(
            lambda: not self.is_moving(),
            timeout,
            lambda: DeviceTimeout(self.name, f"still moving after {timeout:g} s"),
        )


class RotationStage(_Axis):
    """The azimuth stage that turns the projector about the object (degrees)."""

    kind = "stage"
    tolerance = 0.01

    @abc.abstractmethod
    def move_to(
        self, azimuth_deg: float, *, wait: bool = True, timeout_s: float | None = None
    ) -> None:
        """Start a move to ``azimuth_deg`` (0 ≤ φ < 360); with ``wait``, return once settled."""

    @abc.abstractmethod
    def position_deg(self) -> float:
        """The current azimuth in degrees, in [0, 360)."""


class ElevationStage(_Axis):
    """Optional stage that brings the object into the working distance (mm, up = +z)."""

    kind = "elevation"
    tolerance = 0.005

    @abc.abstractmethod
    def move_to(self, z_mm: float, *, wait: bool = True, timeout_s: float | None = None) -> None:
        """Start a move to height ``z_mm``; with ``wait``, return once settled."""

    @abc.abstractmethod
    def position_mm(self) -> float:
        """The current height in mm."""


# ----------------------------------------------------------------------------- helpers


def angle_difference(a: float, b: float) -> float:
    """|a − b| in degrees modulo 360, in [0, 180]."""
    d = abs(float(a) - float(b)) % 360.0
    return min(d, 360.0 - d)


def wait_until(
    condition: Callable[[], bool],
    timeout_s: float,
    on_timeout: Callable[[], Exception],
    poll_s: float = 0.05,
) -> None:
    """Poll ``condition`` until it holds; raise ``on_timeout()`` after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while True:
        if condition():
            return
        if time.monotonic() >= deadline:
            raise on_timeout()
        time.sleep(min(poll_s, max(0.0, deadline - time.monotonic())))


def average_frames(
    grab: Callable[[], np.ndarray], n: int, bit_depth: int, device: str = "camera"
) -> np.ndarray:
    """Mean of ``n`` frames from ``grab()``, rounded to the camera's integer type.

    Parameters
    ----------
    grab : callable
        Returns one (H, W) integer frame.
    n : int
        Frames to average (≥ 1).
    bit_depth : int
        Output: uint8 for 8, else uint16, clipped to 2**bit_depth − 1.

    Raises
    ------
    DeviceError
        A frame's shape differs from the first one's.
    """
    if not (isinstance(n, (int, np.integer)) and n >= 1):
        raise ValueError(f"averaging {n!r}; expected an integer >= 1")
    dtype = np.uint8 if bit_depth == 8 else np.uint16
    first = np.asarray(grab())
    if n == 1:
        return np.clip(first, 0, 2**bit_depth - 1).astype(dtype, copy=False)
    total = first.astype(np.float64)
    for _ in range(n - 1):
        f = np.asarray(grab())
        if f.shape != first.shape:
            raise DeviceError(
                device, f"frame size changed while averaging: {f.shape} after {first.shape}"
            )
        total += f
    return np.clip(np.rint(total / n), 0, 2**bit_depth - 1).astype(dtype)
