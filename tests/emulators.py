"""Emulated devices for the tests: the real drivers against real protocols, without hardware.

Stage controllers on a pseudo-terminal, and Aravis's fake GigE Vision camera
(:class:`FakeGigECamera`, below) as a child process on a loopback address.

They live beside the tests, not in the package: nothing in reliefscan starts them (a dry run
without hardware is the simulated rig, ``reliefscan scan --rig sim:TARGET``), they need a
POSIX pseudo-terminal or Aravis's ``arv-fake-gv-camera-0.8``, and only the tests drive them
(``tests/devices/test_devices.py``, ``capture/test_sequence.py``, ``cli/test_hostile_photos.py``,
``devices/test_genicam.py`` and ``devices/genicam_scenarios.py``).

:class:`ZaberEmulator` and :class:`GrblEmulator` open a pseudo-terminal pair
(POSIX only) and answer the protocol subset of :mod:`.zaber` / :mod:`.grbl` in
a background thread; ``emulator.port`` is the terminal's name, which the real
drivers open with pyserial as they would ``/dev/ttyUSB0``.  Faults can be
switched on at any time to exercise the drivers' error paths:

``silent``            no replies at all (a dead or unpowered controller)
``garble``            the next N replies are garbage bytes
``never_idle``        moves never finish (status stays BUSY / Run)
``disconnect_on_move``  answer a move, then hang up (the cable is pulled mid-move)

Example::

    with ZaberEmulator(steps_per_degree=1000) as emu:
        stage = ZaberRotationStage(emu.port, steps_per_unit=1000).open()
        stage.move_to(30.0)
"""

from __future__ import annotations

import os
import re
import select
import threading
import time

__all__ = ["PtyEmulator", "ZaberEmulator", "GrblEmulator", "FakeGigECamera", "gvcp_read_register"]


class PtyEmulator:
    """A device on the master side of a pseudo-terminal; subclasses implement :meth:`on_bytes`."""

    def __init__(self, move_s: float = 0.05):
        self.move_s = float(move_s)
        self.silent = False
        self.garble = 0
        self.never_idle = False
        self.disconnect_on_move = False
        self.received: list[str] = []
        self._master = self._slave = None
        self._thread = None
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self.port: str | None = None
        self.disconnected = False

    # -- life cycle
    def start(self) -> "PtyEmulator":
        import tty

        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)  # no echo, no newline translation, before anybody opens it
        self.port = os.ttyname(self._slave)
        self._thread = threading.Thread(target=self._run, name=type(self).__name__, daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        self._close_ends()

    def hang_up(self) -> None:
        """Close both ends now: the driver's next read or write fails (an unplugged cable)."""
        self.disconnected = True
        self._stop.set()
        self._close_ends()

    def _close_ends(self) -> None:
        for attr in ("_master", "_slave"):
            fd = getattr(self, attr)
            if fd is not None:
                try:
                    os.close(fd)
                except OSError:
                    pass
                setattr(self, attr, None)

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()
        return False

    # -- I/O
    def send(self, data: bytes | str) -> None:
        if self.silent or self._master is None:
            return
        if isinstance(data, str):
            data = data.encode("ascii")
        if self.garble > 0:
            self.garble -= 1
            data = b"\x00\xfe@#garbled\xff reply\r\n"
        try:
            os.write(self._master, data)
        except OSError:
            pass

    def _run(self) -> None:
        while not self._stop.is_set():
            fd = self._master
            if fd is None:
                return
            try:
                ready, _, _ = select.select([fd], [], [], 0.01)
            except (OSError, ValueError):
                return
            if ready:
                try:
                    data = os.read(fd, 4096)
                except OSError:
                    data = b""
                if data:
                    with self._lock:
                        self.on_bytes(data)
            with self._lock:
                if not self._stop.is_set():
                    self.tick()

    def on_bytes(self, data: bytes) -> None:  # pragma: no cover - abstract
        raise NotImplementedError

    def tick(self) -> None:
        """Called every few ms (time-based events: moves finishing)."""


class _Motion:
    """A move that ends ``duration`` seconds after it started."""

    def __init__(self):
        self.pos = 0.0
        self.start = self.target = 0.0
        self.t0 = self.t1 = 0.0

    def begin(self, target: float, duration: float) -> None:
        self.start, self.target = self.current(), float(target)
        self.t0 = time.monotonic()
        self.t1 = self.t0 + duration

    def current(self) -> float:
        now = time.monotonic()
        if now >= self.t1:
            return self.target if self.t1 else self.pos
        f = (now - self.t0) / max(self.t1 - self.t0, 1e-9)
        return self.start + f * (self.target - self.start)

    def moving(self) -> bool:
        return time.monotonic() < self.t1


class ZaberEmulator(PtyEmulator):
    """A single-axis Zaber device (address ``device``, axis 1) speaking ASCII.

    Parameters
    ----------
    device : int
        Device address.
    move_s : float
        Duration of every move and of homing.
    require_home : bool
        Report warning WR (no reference position) until homed.
    reply_ids : {"always", "never", "not_on_rejection"}
        Whether replies echo the command's message id: always (the protocol), never
        (firmware that ignores ids), or not in RJ replies (seen on real devices).
    """

    _CMD = re.compile(
        r"^/(\d+)(?: (\d+))?(?: (\d{1,2}))?(?: ([a-z][a-z .0-9-]*?))?"
        r"(?::([0-9A-Fa-f]{2}))?$"
    )

    def __init__(
        self,
        device: int = 1,
        move_s: float = 0.05,
        require_home: bool = False,
        reply_ids: str = "always",
    ):
        super().__init__(move_s)
        if reply_ids not in ("always", "never", "not_on_rejection"):
            raise ValueError(f"reply_ids {reply_ids!r}")
        self.reply_ids = reply_ids
        self.device = int(device)
        self.motion = _Motion()
        self.homed = not require_home
        self._buf = b""

    def on_bytes(self, data: bytes) -> None:
        self._buf += data
        while b"\n" in self._buf:
            raw, self._buf = self._buf.split(b"\n", 1)
            line = raw.strip(b"\r").decode("ascii", "replace")
            if line:
                self.received.append(line)
                self._line(line)

    def _reply(self, axis: int, mid: str | None, ok: bool, data: str) -> None:
        busy = self.never_idle or self.motion.moving()
        warn = "--" if self.homed else "WR"
        if self.reply_ids == "never" or (self.reply_ids == "not_on_rejection" and not ok):
            mid = None
        head = f"@{self.device:02d} {axis}" + (f" {mid}" if mid is not None else "")
        self.send(f"{head} {'OK' if ok else 'RJ'} {'BUSY' if busy else 'IDLE'} {warn} {data}\r\n")

    def _line(self, line: str) -> None:
        m = self._CMD.match(line)
        if not m:
            return  # a real device ignores what it cannot parse as a command to it
        dev, axis, mid, cmd = (
            int(m.group(1)),
            int(m.group(2) or 0),
            m.group(3),
            (m.group(4) or "").strip(),
        )
        if dev not in (0, self.device):
            return
        if m.group(5) is not None:
            body = line[1 : line.rindex(":")]
            if (sum(body.encode()) + int(m.group(5), 16)) & 0xFF:
                self._reply(axis, mid, False, "BADDATA")
                return
        words = cmd.split()
        if cmd in ("", "get pos"):
            self._reply(axis, mid, True, str(int(round(self.motion.current()))))
        elif words[:2] == ["move", "abs"] and len(words) == 3:
            try:
                target = int(words[2])
            except ValueError:
                self._reply(axis, mid, False, "BADDATA")
                return
            if target < 0:
                self._reply(axis, mid, False, "BADDATA")
                return
            self.motion.begin(target, self.move_s)
            self._reply(axis, mid, True, "0")
            if self.disconnect_on_move:
                self.hang_up()
        elif cmd == "home":
            self.motion.begin(0, self.move_s)
            self.homed = True
            self._reply(axis, mid, True, "0")
        elif cmd == "stop":
            self.motion.pos = self.motion.current()
            self.motion.t1 = 0.0
            self.motion.target = self.motion.pos
            self._reply(axis, mid, True, "0")
        else:
            self._reply(axis, mid, False, "BADCOMMAND")


class GrblEmulator(PtyEmulator):
    """A GRBL 1.1 controller with axes X, Y, Z in machine coordinates.

    Parameters
    ----------
    move_s : float
        Duration of every move; homing takes the same.
    alarm : bool
        Start in Alarm state (as after a power-up with homing lock).
    banner_on_wake : bool
        Answer the first blank line with the start-up banner (as after a reset).
    """

    BANNER = "Grbl 1.1h ['$' for help]"

    def __init__(self, move_s: float = 0.05, alarm: bool = False, banner_on_wake: bool = True):
        super().__init__(move_s)
        self.axes = [_Motion(), _Motion(), _Motion()]
        self.state = "Alarm" if alarm else "Idle"
        self.banner_on_wake = banner_on_wake
        self._homing_until = 0.0
        self._buf = b""

    def _moving(self) -> bool:
        return any(a.moving() for a in self.axes)

    def _state(self) -> str:
        if self.state == "Alarm":
            return "Alarm"
        if time.monotonic() < self._homing_until:
            return "Home"
        return "Run" if (self.never_idle or self._moving()) else "Idle"

    def status_line(self) -> str:
        pos = ",".join(f"{a.current():.3f}" for a in self.axes)
        return f"<{self._state()}|MPos:{pos}|FS:0,0>\r\n"

    def on_bytes(self, data: bytes) -> None:
        for b in data:
            c = bytes([b])
            if c == b"?":
                self.send(self.status_line())
            elif c in (b"!", b"~"):
                pass
            elif c == b"\x18":
                self.send(f"\r\n{self.BANNER}\r\n")
            elif c == b"\n":
                line = self._buf.strip(b"\r").decode("ascii", "replace").strip()
                self._buf = b""
                self.received.append(line)
                self._line(line)
            else:
                self._buf += c

    def _line(self, line: str) -> None:
        if line == "":
            if self.banner_on_wake:
                self.banner_on_wake = False
                self.send(
                    f"\r\n{self.BANNER}\r\n[MSG:'$H'|'$X' to unlock]\r\n"
                    if self.state == "Alarm"
                    else f"\r\n{self.BANNER}\r\n"
                )
            else:
                self.send("ok\r\n")
            return
        if line == "$X":
            self.state = "Idle"
            self.send("[MSG:Caution: Unlocked]\r\nok\r\n")
            return
        if line == "$H":
            self.state = "Idle"
            for a in self.axes:
                a.begin(0.0, self.move_s)
            self._homing_until = time.monotonic() + self.move_s
            time.sleep(self.move_s)  # GRBL answers $H only when homing is done
            self.send("ok\r\n")
            return
        if self.state == "Alarm":
            self.send("error:9\r\n")
            return
        m = re.fullmatch(r"(?:G53 )?G0 ([XYZ])(-?\d+(?:\.\d*)?)", line)
        if m:
            self.axes["XYZ".index(m.group(1))].begin(float(m.group(2)), self.move_s)
            self.send("ok\r\n")
            if self.disconnect_on_move:
                self.hang_up()
            return
        self.send("error:20\r\n")


# ----------------------------------------------------------------------------- GigE Vision

GVCP_PORT = 3956


def gvcp_read_register(
    host: str, address: int = 0x0000, timeout_s: float = 0.2, port: int = GVCP_PORT
) -> int | None:
    """Read one register of a GigE Vision device with one GVCP READREG request (no library).

    Returns the 32-bit value, or None when nothing answers within ``timeout_s``.
    """
    import socket
    import struct

    # GVCP command header: key 0x42, flags (0x01: acknowledge), command, length, request id
    packet = struct.pack(">BBHHHI", 0x42, 0x01, 0x0080, 4, 0x5253, address)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.settimeout(timeout_s)
        try:
            s.sendto(packet, (host, port))
            reply, _ = s.recvfrom(64)
        except OSError:  # timeout, refused, unreachable
            return None
    if len(reply) < 12:
        return None
    status, answer, length, ack_id = struct.unpack(">HHHH", reply[:8])
    if answer != 0x0081 or ack_id != 0x5253 or status != 0:
        return None
    return struct.unpack(">I", reply[8:12])[0]


class FakeGigECamera:
    """Aravis's fake GigE Vision camera (``arv-fake-gv-camera-0.8``) on a local address.

    A real GigE Vision device on the wire: GVCP control on UDP port 3956 and a
    GVSP image stream, with a GenICam feature tree (``PixelFormat`` Mono8 and
    Mono16, ``ExposureTimeAbs``, ``GainRaw``, software trigger).  Its test
    pattern is a diagonal ramp that moves by one level per frame:
    Mono8 ``(x + y + frame_id) mod 255``, Mono16 ``256 (x + y + frame_id) mod
    65535``, times ``1 + gain + log10(exposure_us / 10000)`` (1 at the default
    10 ms and gain 0).  Debian/Ubuntu ship the program in ``aravis-tools``.

    Parameters
    ----------
    interface : str
        Address (of a local interface) the camera listens on; ``127.0.0.1`` keeps
        it on this machine.  One camera per address: a second is refused.
    serial : str
        Its serial number (the device id is ``Aravis-Fake-SERIAL``).
    lost_packets_per_thousand : int
        Image packets it drops on purpose (``--gvsp-lost-ratio``).
    executable : str
        The program (default: found on PATH).
    """

    PROGRAM = "arv-fake-gv-camera-0.8"

    def __init__(
        self,
        interface: str = "127.0.0.1",
        serial: str = "RELIEFSCAN",
        lost_packets_per_thousand: int = 0,
        executable: str | None = None,
    ):
        self.interface = interface
        self.serial = serial
        self.lost = int(lost_packets_per_thousand)
        self.executable = executable
        self.process = None

    @classmethod
    def available(cls) -> str | None:
        """The program's path, or None when it is not installed."""
        import shutil

        return shutil.which(cls.PROGRAM)

    @property
    def device_id(self) -> str:
        return f"Aravis-Fake-{self.serial}"

    def start(self, timeout_s: float = 5.0) -> "FakeGigECamera":
        import subprocess

        exe = self.executable or self.available()
        if exe is None:
            raise RuntimeError(
                f"{self.PROGRAM} is not installed (Debian/Ubuntu: apt install aravis-tools)"
            )
        if gvcp_read_register(self.interface) is not None:
            raise RuntimeError(
                f"a GigE Vision device answers on {self.interface}:{GVCP_PORT} "
                "already; one fake camera per address"
            )
        cmd = [exe, "-i", self.interface, "-s", self.serial]
        if self.lost:
            cmd += ["-r", str(self.lost)]
        self.process = subprocess.Popen(
            cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, stdin=subprocess.DEVNULL
        )
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.process.poll() is not None:
                err = self.process.stderr.read().decode("utf-8", "replace").strip()
                raise RuntimeError(
                    f"{self.PROGRAM} exited ({self.process.returncode}): {err or 'no message'}"
                )
            if gvcp_read_register(self.interface, timeout_s=0.1) is not None:
                return self
            time.sleep(0.02)
        self.stop()
        raise RuntimeError(
            f"{self.PROGRAM} did not answer on {self.interface} within {timeout_s:g} s"
        )

    def kill(self) -> None:
        """SIGKILL: the camera vanishes mid-frame, as when its power or cable goes."""
        if self.process is not None and self.process.poll() is None:
            self.process.kill()
            self.process.wait()

    def stop(self) -> None:
        if self.process is None:
            return
        if self.process.poll() is None:
            self.process.terminate()
            try:
                self.process.wait(timeout=2.0)
            except Exception:
                self.process.kill()
                self.process.wait()
        if self.process.stderr is not None:
            self.process.stderr.close()

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()
        return False
