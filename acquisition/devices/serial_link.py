"""Line-oriented serial I/O with a deadline on every read (pyserial, imported lazily).

:class:`SerialLink` is what the stage drivers (:mod:`.zaber`, :mod:`.grbl`)
speak through.  The port is anything :func:`serial.serial_for_url` opens: a
device (``/dev/ttyUSB0``, ``COM3``), a pseudo-terminal, ``socket://host:port``
or ``loop://``.  Reads poll in short slices until a deadline, so a silent device
yields :class:`~.errors.DeviceTimeout` after the timeout and never a hang; a
broken connection yields :class:`~.errors.DeviceDisconnected`; bytes that are
not a line of ASCII text yield :class:`~.errors.DeviceProtocolError`.

One link may be shared by several drivers (two Zaber devices daisy-chained on
one port, two GRBL axes): every command/reply exchange holds :attr:`lock`.
"""

from __future__ import annotations

import threading
import time

from .errors import (
    DeviceDisconnected,
    DeviceError,
    DeviceNotAvailable,
    DeviceProtocolError,
    DeviceTimeout,
)

__all__ = ["SerialAxis", "SerialLink", "open_serial"]

#: The pyserial read slice: how often a waiting read looks at the deadline.
POLL_S = 0.02
#: A reply line longer than this without a newline is garbage.
MAX_LINE = 4096


def _import_serial():
    try:
        import serial  # noqa: F401
    except ImportError:  # pragma: no cover - depends on the install
        raise DeviceNotAvailable(
            "serial port",
            "pyserial is not installed; install it with "
            "pip install 'reliefscan[stage]' (or pip install pyserial)",
        ) from None
    return serial


def open_serial(
    port: str,
    *,
    baudrate: int = 115200,
    device: str = "serial device",
    write_timeout_s: float = 1.0,
):
    """Open ``port`` with pyserial (a device path or any pyserial URL).

    Raises
    ------
    DeviceNotAvailable
        pyserial is missing, or the port does not exist or is busy.
    """
    serial = _import_serial()
    try:
        return serial.serial_for_url(
            port, baudrate=baudrate, timeout=POLL_S, write_timeout=write_timeout_s
        )
    except (serial.SerialException, OSError, ValueError) as exc:
        raise DeviceNotAvailable(
            device, f"cannot open the port: {' '.join(str(exc).split())}", port=port
        ) from None


class SerialLink:
    """A serial connection that reads and writes text lines with timeouts.

    Parameters
    ----------
    port : str
        Device path or pyserial URL.
    baudrate : int
    device : str
        How errors name the device, e.g. ``"zaber stage"``.
    timeout_s : float
        Default time to wait for one reply line.
    eol : bytes
        Line terminator written after each command.
    serial : object, optional
        An already open pyserial object to use instead of opening ``port``.
    """

    def __init__(
        self,
        port: str,
        *,
        baudrate: int = 115200,
        device: str = "serial device",
        timeout_s: float = 1.0,
        eol: bytes = b"\n",
        serial=None,
    ):
        self.port = str(port)
        self.baudrate = int(baudrate)
        self.device = device
        self.timeout_s = float(timeout_s)
        self.eol = eol
        self.lock = threading.RLock()
        self._ser = serial
        self._buf = bytearray()
        self._users = 0

    # -- connection
    @property
    def is_open(self) -> bool:
        return self._ser is not None and getattr(self._ser, "is_open", True)

    def open(self) -> "SerialLink":
        """Open the port (counted: each ``open`` needs one ``close``)."""
        with self.lock:
            if self._ser is None:
                self._ser = open_serial(
                    self.port,
                    baudrate=self.baudrate,
                    device=self.device,
                    write_timeout_s=self.timeout_s,
                )
                self._buf.clear()
            self._users += 1
        return self

    def close(self) -> None:
        with self.lock:
            self._users = max(0, self._users - 1)
            if self._users == 0 and self._ser is not None:
                ser, self._ser = self._ser, None
                try:
                    ser.close()
                except Exception:  # a broken port may fail to close; nothing to do about it
                    pass

    def _require(self, command: str | None):
        if self._ser is None:
            raise DeviceDisconnected(
                self.device, "the port is not open", port=self.port, command=command
            )
        return self._ser

    def _broken(self, exc: BaseException, command: str | None, what: str):
        serial = _import_serial()
        if isinstance(exc, serial.SerialTimeoutException):
            return DeviceTimeout(self.device, f"{what} timed out", port=self.port, command=command)
        return DeviceDisconnected(
            self.device,
            f"connection lost while {what} ({' '.join(str(exc).split())})",
            port=self.port,
            command=command,
        )

    # -- I/O
    def discard_input(self) -> None:
        """Drop whatever arrived unasked (late replies to an earlier, timed-out command)."""
        ser = self._require(None)
        self._buf.clear()
        try:
            waiting = ser.in_waiting
            while waiting:
                ser.read(waiting)
                waiting = ser.in_waiting
        except Exception as exc:
            raise self._broken(exc, None, "flushing input") from None

    def write(self, data: bytes, command: str | None = None) -> None:
        """Write raw bytes (a command with its terminator, or a real-time byte)."""
        ser = self._require(command)
        try:
            ser.write(data)
            ser.flush()
        except Exception as exc:
            raise self._broken(exc, command, "writing") from None

    def write_line(self, text: str) -> None:
        """Write ``text`` followed by the line terminator."""
        self.write(text.encode("ascii") + self.eol, text)

    def read_line(
        self,
        timeout_s: float | None = None,
        command: str | None = None,
        waiting_for: str = "reply",
        deadline: float | None = None,
    ) -> str:
        """The next non-empty line, without its terminator (``\\r`` and ``\\n`` stripped).

        Raises
        ------
        DeviceTimeout
            No complete line within ``timeout_s`` (default: the link's timeout),
            or by ``deadline`` (a :func:`time.monotonic` time) when given, in
            which case ``timeout_s`` is only what the message reports; the
            message includes any partial line received.
        DeviceProtocolError
            The line is not printable ASCII, or is longer than 4096 bytes.
        DeviceDisconnected
            The port broke.
        """
        timeout = self.timeout_s if timeout_s is None else float(timeout_s)
        if deadline is None:
            deadline = time.monotonic() + timeout
        ser = self._require(command)
        while True:
            nl = self._buf.find(b"\n")
            if nl >= 0:
                raw = bytes(self._buf[:nl])
                del self._buf[: nl + 1]
                raw = raw.strip(b"\r")
                if not raw.strip():
                    continue
                try:
                    text = raw.decode("ascii")
                except UnicodeDecodeError:
                    raise DeviceProtocolError(
                        self.device,
                        "garbled reply (not ASCII text)",
                        port=self.port,
                        command=command,
                        reply=raw,
                    ) from None
                if not text.isprintable():
                    raise DeviceProtocolError(
                        self.device,
                        "garbled reply (control characters)",
                        port=self.port,
                        command=command,
                        reply=raw,
                    )
                return text
            if len(self._buf) > MAX_LINE:
                raw = bytes(self._buf[:80])
                self._buf.clear()
                raise DeviceProtocolError(
                    self.device,
                    f"garbled reply (more than {MAX_LINE} bytes without a line end)",
                    port=self.port,
                    command=command,
                    reply=raw,
                )
            if time.monotonic() >= deadline:
                partial = bytes(self._buf)
                raise DeviceTimeout(
                    self.device,
                    f"no {waiting_for} within {timeout:.3g} s"
                    + (" (only a partial line)" if partial.strip() else ""),
                    port=self.port,
                    command=command,
                    reply=partial or None,
                )
            try:
                chunk = ser.read(max(1, ser.in_waiting))
            except Exception as exc:
                raise self._broken(exc, command, "reading") from None
            if chunk:
                self._buf.extend(chunk)

    def exchange(
        self,
        command: str,
        answer,
        timeout_s: float,
        *,
        data: bytes | None = None,
        waiting_for: str = "reply",
    ):
        """Send ``command`` and read reply lines until ``answer`` recognizes one.

        The whole exchange holds :attr:`lock`; input that arrived unasked is dropped before
        sending, and one deadline, ``timeout_s`` from the send, covers every line read.

        Parameters
        ----------
        command : str
            The command line, written with the line terminator; also how errors name it.
        answer : callable
            ``answer(line)``: the result of the exchange, or None to skip ``line`` (another
            device's reply, an unsolicited message) and read the next one.  What it raises
            (a rejection, a garbled reply) ends the exchange.
        timeout_s : float
            Time for the whole exchange.
        data : bytes, optional
            Bytes to write instead of ``command`` and a line terminator (a real-time byte).
        waiting_for : str
            What a timeout says was awaited.

        Raises
        ------
        DeviceTimeout
            No recognized reply within ``timeout_s``.
        """
        with self.lock:
            self.discard_input()
            if data is None:
                self.write_line(command)
            else:
                self.write(data, command)
            deadline = time.monotonic() + timeout_s
            while True:
                result = answer(
                    self.read_line(timeout_s, command, waiting_for=waiting_for, deadline=deadline)
                )
                if result is not None:
                    return result

    def __repr__(self) -> str:
        return f"SerialLink({self.port!r}, {self.baudrate} baud, {self.device})"


class SerialAxis:
    """What the serial stage drivers (Zaber, GRBL) share: the link (their own or a shared one),
    the timing settings, and opening and closing.

    A driver's constructor takes its own options and passes the rest, the options below, to
    :meth:`_setup_link`; the driver implements :meth:`_on_open` (the first exchange with the
    controller) and ``home``; :meth:`open` homes after it when ``home_on_open``, and closes
    the link again when either fails.

    Parameters
    ----------
    port : str, optional
        Serial device or pyserial URL (``/dev/ttyUSB0``, ``COM3``, ``socket://…``).
    link : SerialLink, optional
        A shared link instead of ``port`` (several devices or axes on one port).
    baudrate : int
        The port's speed when the axis opens its own link.
    zero_offset : float
        Stage (machine) position, in degrees or mm, that is azimuth 0 / height 0.
    timeout_s : float
        Time to wait for one reply.
    move_timeout_s : float
        Time a move or homing may take before DeviceTimeout.
    poll_s : float
        Interval between position polls while waiting.
    settle_s : float
        Extra wait after a move has stopped (mechanical ringing).
    retries : int
        Extra attempts of an idempotent query after a timeout or garbled reply.
    home_on_open : bool
        Home when opened.
    tolerance : float, optional
        How close (degrees or mm) a finished move must stop to its target (default: the
        stage class's).
    """

    # ``driver`` comes from the driver class, ``kind`` from the stage class (RotationStage,
    # ElevationStage) it is mixed with: none here, or it would shadow theirs

    def _setup_link(
        self,
        port: str | None = None,
        *,
        link: SerialLink | None = None,
        baudrate: int = 115200,
        zero_offset: float = 0.0,
        timeout_s: float = 1.0,
        move_timeout_s: float = 60.0,
        poll_s: float = 0.05,
        settle_s: float = 0.0,
        retries: int = 2,
        home_on_open: bool = False,
        tolerance: float | None = None,
    ) -> None:
        """Take the options every serial axis has (see the class); raise ValueError when
        neither a port nor a link is given."""
        if link is None and port is None:
            raise ValueError(f"{self.driver} stage: give a port or a link")
        self.link = (
            link
            if link is not None
            else SerialLink(
                port, baudrate=baudrate, device=f"{self.driver} {self.kind}", timeout_s=timeout_s
            )
        )
        self.port = self.link.port
        self.zero_offset = float(zero_offset)
        self.timeout_s = float(timeout_s)
        self.move_timeout_s = float(move_timeout_s)
        self.poll_s = float(poll_s)
        self.settle_s = float(settle_s)
        self.retries = int(retries)
        self.home_on_open = bool(home_on_open)
        if tolerance is not None:
            self.tolerance = float(tolerance)
        self._opened = False

    def _on_open(self) -> None:
        """The first exchange once the link is open (is the controller there, in what state)."""
        raise NotImplementedError

    def _stage_azimuth(self, azimuth_deg: float) -> float:
        """The stage angle (degrees, in [0, 360)) of azimuth φ: ``(φ + zero_offset) mod 360``,
        so a rotary stage never turns more than one revolution."""
        a = float(azimuth_deg)
        if not (0.0 <= a < 360.0):
            raise ValueError(f"azimuth {azimuth_deg!r}; expected 0 <= φ < 360")
        return (a + self.zero_offset) % 360.0

    def _retried(self, attempt, *, also=lambda exc: False):
        """``attempt()`` (an idempotent query) retried ``retries`` times after a timeout, a
        garbled reply, or a DeviceError ``also(exc)`` accepts; the last error, saying how many
        attempts were made, when none succeeds."""
        attempts = 1 + max(0, self.retries)
        for i in range(attempts):
            try:
                return attempt()
            except (DeviceTimeout, DeviceProtocolError) as exc:
                last = exc
            except DeviceError as exc:
                if not also(exc):
                    raise
                last = exc
            if i + 1 < attempts:
                time.sleep(min(self.poll_s, 0.1))
        if attempts > 1:
            last.message += f" (after {attempts} attempts)"
        raise last

    def open(self):
        if self._opened:
            return self
        self.link.open()
        self._opened = True
        try:
            self._on_open()
            if self.home_on_open:
                self.home()
        except BaseException:
            self.close()
            raise
        return self

    def close(self) -> None:
        if self._opened:
            self._opened = False
            self.link.close()
