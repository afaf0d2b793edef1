"""Zaber stages over the Zaber ASCII protocol (pyserial).

The subset spoken here (Zaber ASCII protocol manual, "Command format" and
"Reply format"):

Commands, one line each, terminated by ``\\n``::

    /<device> <axis> [<id>] <command> [<data>][:<checksum>]
    /1 1 07 home               find the home (reference) position
    /1 1 08 move abs 123456    move to an absolute position in microsteps
    /1 1 09 get pos            the current position in microsteps
    /1 1 10 stop               decelerate and stop (used when a wait is abandoned)

Replies, one line each (``\\r\\n``)::

    @<device> <axis> [<id>] <flag> <status> <warning> <data>[:<checksum>]
    @01 1 07 OK BUSY WR 0      accepted; moving; warning WR (no reference position)
    @01 1 09 OK IDLE -- 123456 accepted; idle; no warning; the data
    @01 1 08 RJ IDLE -- BADDATA  rejected (the reason is the data)

``flag`` is OK or RJ; ``status`` IDLE or BUSY; ``warning`` ``--`` or the
highest-priority two-letter flag: ``F…`` are faults (the stage stopped: FS
stalled, FD driver disabled, FQ encoder error, FT excessive twist, …), ``W…``
warnings (WR/WH no reference position, WL unexpected limit, …), ``N…`` notices.
Info (``#…``) and alert (``!…``) lines are skipped.  The optional message id
(0–99) pairs a reply with its command, so a late reply to a command that timed
out is recognized and dropped.  A device that answers without the id (firmware
that ignores ids, or that leaves them out of a rejection: ``@01 1 RJ IDLE --
BADCOMMAND``) is still heard: a reply from the right device and axis (or axis 0,
the device itself) without an id is taken as the command's answer, and the
driver then stops sending ids (``ids_ignored``).  A rejection is reported with
the device's reason word and its reply line verbatim.  The optional checksum is the LRC: the two's
complement of the byte sum of the text between the ``/`` or ``@`` and the
``:``, in two upper-case hex digits; replies that carry one are checked.

Waiting: a move is finished when ``get pos`` reports IDLE at the target; the
poll has a deadline (``move_timeout_s``) and a stage that never reports IDLE
gets a ``stop`` and a :class:`~.errors.DeviceTimeout`.  Only idempotent
queries (``get pos``) are retried, at most ``retries`` times, after a timeout,
a garbled reply or ``RJ AGAIN``; moves and homing are sent once.
"""

from __future__ import annotations

import re
import time
from dataclasses import dataclass

from .base import ElevationStage, RotationStage
from .errors import DeviceError, DeviceProtocolError, DeviceTimeout
from .serial_link import SerialAxis

__all__ = ["ZaberReply", "ZaberRotationStage", "ZaberLinearStage", "parse_reply", "lrc"]

_REPLY = re.compile(
    r"^@(?P<device>\d{2}) (?P<axis>\d+) (?:(?P<id>\d{1,2}) )?(?P<flag>OK|RJ) "
    r"(?P<status>IDLE|BUSY) (?P<warning>--|[A-Z]{2}) ?(?P<data>[^:]*?)"
    r"(?::(?P<checksum>[0-9A-Fa-f]{2}))?$"
)

FAULTS = {
    "FD": "driver disabled",
    "FQ": "encoder error",
    "FS": "stalled and stopped",
    "FT": "excessive twist",
    "FB": "stream bounds error",
    "FP": "interpolated path deviation",
    "FE": "limit error",
    "FM": "peripheral mismatch",
    "FR": "unexpected limit trigger",
    "FO": "driver overheated or overcurrent",
    "FH": "hardware emergency stop",
}
NO_REFERENCE = {"WR": "no reference position", "WH": "device not homed"}
REJECTIONS = {
    "BADDATA": "the value is out of range or malformed",
    "BADCOMMAND": "the device does not know the command",
    "BADAXIS": "the axis number does not exist",
    "DEVICEONLY": "the command is for the device, not an axis",
    "AGAIN": "the device is busy; try again",
    "PARKED": "the axis is parked",
    "DRIVERDISABLED": "the driver is disabled (check the motor power)",
    "STATUSBUSY": "the axis is busy",
    "LOCKSTEP": "the axis is in lockstep mode",
}


def lrc(text: str) -> str:
    """Zaber's checksum of ``text`` (without the leading / or @): two upper-case hex digits."""
    return f"{(-sum(text.encode('ascii'))) & 0xFF:02X}"


@dataclass(frozen=True)
class ZaberReply:
    """One parsed reply line."""

    device: int
    axis: int
    message_id: int | None
    ok: bool
    busy: bool
    warning: str | None
    data: str
    line: str


def parse_reply(line: str) -> ZaberReply | None:
    """Parse an ``@`` reply; None if ``line`` is not a well-formed reply (checksum included)."""
    m = _REPLY.match(line)
    if not m:
        return None
    cs = m.group("checksum")
    if cs is not None:
        body = line[1 : line.rindex(":")]
        if (sum(body.encode("ascii")) + int(cs, 16)) & 0xFF:
            return None
    w = m.group("warning")
    return ZaberReply(
        int(m.group("device")),
        int(m.group("axis")),
        int(m.group("id")) if m.group("id") is not None else None,
        m.group("flag") == "OK",
        m.group("status") == "BUSY",
        None if w == "--" else w,
        m.group("data").strip(),
        line,
    )


class _ZaberAxis(SerialAxis):
    """Commands and waiting shared by the rotary and the linear Zaber stage.

    Parameters
    ----------
    port : str, optional
        Serial device or pyserial URL (``/dev/ttyUSB0``, ``COM3``, ``socket://…``).
    device, axis : int
        Device address (1–99) and axis number (1 for a single-axis device).
    steps_per_unit : float
        Microsteps per degree (rotary) or per mm (linear).
    message_ids : bool
        Send message ids (and insist on them in replies).
    checksum : bool
        Append checksums to commands (replies with checksums are always checked).
    **link_options
        ``link`` (a shared one: several devices on one daisy chain), ``baudrate`` (115200
        for the ASCII protocol), ``zero_offset`` (the stage position), the timing options
        and the rest of :class:`~.serial_link.SerialAxis`.
    """

    driver = "zaber"

    def __init__(
        self,
        port: str | None = None,
        *,
        device: int = 1,
        axis: int = 1,
        steps_per_unit: float = 1.0,
        message_ids: bool = True,
        checksum: bool = False,
        **link_options,
    ):
        self._setup_link(port, **link_options)
        if not (float(steps_per_unit) > 0):
            raise ValueError(f"zaber stage: steps_per_unit {steps_per_unit!r}; expected > 0")
        self.device = int(device)
        self.axis = int(axis)
        self.steps_per_unit = float(steps_per_unit)
        self.message_ids = bool(message_ids)
        self.checksum = bool(checksum)
        self._next_id = 0
        self.ids_ignored = False
        """True once the device answered without a message id (ids are no longer sent)."""
        self.last_reply: ZaberReply | None = None

    # -- connection (open and close: SerialAxis)
    def _on_open(self) -> None:
        self._query("get pos")  # is anybody there?

    def describe(self) -> dict:
        return {
            "driver": self.driver,
            "port": self.port,
            "device": self.device,
            "axis": self.axis,
            "steps_per_unit": self.steps_per_unit,
            "zero_offset": self.zero_offset,
        }

    # -- protocol
    def _error(self, cls, message, command, reply=None):
        return cls(
            self.name,
            message,
            port=self.port,
            command=command,
            reply=reply.line if isinstance(reply, ZaberReply) else reply,
        )

    def _format(self, command: str) -> tuple[str, int | None]:
        mid = None
        head = f"{self.device} {self.axis}"
        if self.message_ids:
            mid = self._next_id
            self._next_id = (self._next_id + 1) % 100
            head += f" {mid:02d}"
        body = f"{head} {command}"
        if self.checksum:
            body += ":" + lrc(body)
        return "/" + body, mid

    def _answer(self, text: str, line: str, mid: int | None) -> ZaberReply | None:
        """The reply ``text`` if it answers ``line`` (sent with message id ``mid``), None for a
        line to skip (an info or alert message, another device's or a late reply)."""
        if text[:1] in ("#", "!"):
            return None  # info and alert messages
        reply = parse_reply(text)
        if reply is None:
            raise self._error(
                DeviceProtocolError,
                "garbled reply (not a Zaber ASCII reply, or a bad checksum)",
                line,
                text,
            )
        if reply.device != self.device or reply.axis not in (self.axis, 0):
            return None  # another device's (or axis') reply
        if mid is not None and reply.message_id is None:
            # the device does not echo ids (at least not in this reply): this is the
            # answer to what was just sent (stale input was discarded before sending);
            # stop sending ids, which it does not use to pair replies anyway
            self.ids_ignored = True
            self.message_ids = False
            return reply
        if mid is not None and reply.message_id != mid:
            return None  # a late reply to an earlier command
        return reply

    def _command(self, command: str, timeout_s: float | None = None) -> ZaberReply:
        """Send one command and return its reply; raise on RJ or a fault flag."""
        timeout = self.timeout_s if timeout_s is None else timeout_s
        with self.link.lock:
            line, mid = self._format(command)
            reply = self.link.exchange(line, lambda text: self._answer(text, line, mid), timeout)
        self.last_reply = reply
        if not reply.ok:
            word = reply.data.split()[0] if reply.data.split() else "(no reason given)"
            why = REJECTIONS.get(word, "")
            exc = self._error(
                DeviceError,
                f"command rejected: the device replied RJ {reply.data}"
                + (f" ({why})" if why else ""),
                line,
                reply,
            )
            exc.rejection = word
            raise exc
        if reply.warning and reply.warning in FAULTS:
            raise self._error(
                DeviceError,
                f"fault {reply.warning} "
                f"({FAULTS[reply.warning]}); clear it at the stage "
                "('warnings clear') once the cause is fixed",
                line,
                reply,
            )
        if reply.warning and reply.warning.startswith("F"):
            raise self._error(DeviceError, f"fault flag {reply.warning}", line, reply)
        return reply

    def _query(self, command: str) -> ZaberReply:
        """An idempotent query, retried after a timeout, a garbled reply or RJ AGAIN."""
        return self._retried(
            lambda: self._command(command),
            also=lambda exc: getattr(exc, "rejection", None) == "AGAIN",
        )

    def _position_steps(self) -> tuple[float, bool]:
        reply = self._query("get pos")
        try:
            steps = float(reply.data.split()[0])
        except (ValueError, IndexError):
            raise self._error(
                DeviceProtocolError, "garbled position (not a number)", "get pos", reply
            ) from None
        return steps, reply.busy

    def is_moving(self) -> bool:
        return self._position_steps()[1]

    def _stop_quietly(self) -> None:
        try:
            self._command("stop")
        except Exception:
            pass

    def wait_settled(
        self, timeout_s: float | None = None, target_steps: float | None = None, what: str = "move"
    ) -> None:
        timeout = self.move_timeout_s if timeout_s is None else float(timeout_s)
        deadline = time.monotonic() + timeout
        while True:
            steps, busy = self._position_steps()
            if not busy:
                break
            if time.monotonic() >= deadline:
                self._stop_quietly()
                raise self._error(
                    DeviceTimeout,
                    f"{what} not finished after {timeout:g} s: "
                    f"still BUSY at {self._from_steps(steps):g} {self.unit}; "
                    "the stage was told to stop",
                    "get pos",
                    self.last_reply,
                )
            time.sleep(min(self.poll_s, max(0.0, deadline - time.monotonic())))
        if target_steps is not None:
            tol = max(1.0, self.tolerance * self.steps_per_unit)
            if abs(steps - target_steps) > tol:
                raise self._error(
                    DeviceError,
                    f"{what} stopped at "
                    f"{self._from_steps(steps):g} {self.unit}, not at the target "
                    f"{self._from_steps(target_steps):g} {self.unit} (stalled or "
                    "out of range?)",
                    "get pos",
                    self.last_reply,
                )
        if self.settle_s > 0:
            time.sleep(self.settle_s)

    def home(self, timeout_s: float | None = None) -> None:
        self._command("home")
        self.wait_settled(timeout_s, what="homing")
        if self.last_reply is not None and self.last_reply.warning in NO_REFERENCE:
            raise self._error(
                DeviceError,
                f"homing finished without a reference position (warning {self.last_reply.warning})",
                "home",
                self.last_reply,
            )

    def _move_steps(self, steps: int, wait: bool, timeout_s: float | None) -> None:
        reply = self._command(f"move abs {steps}")
        if reply.warning in NO_REFERENCE:
            self._stop_quietly()
            raise self._error(
                DeviceError,
                f"the stage has no reference position (warning "
                f"{reply.warning}); home it first (home_on_open = true in the "
                "rig file, or home_stage = true in the plan)",
                f"move abs {steps}",
                reply,
            )
        if wait:
            self.wait_settled(timeout_s, target_steps=steps)

    def _to_steps(self, value: float) -> int:
        return int(round((value + self.zero_offset) * self.steps_per_unit))

    def _from_steps(self, steps: float) -> float:
        return steps / self.steps_per_unit - self.zero_offset


class ZaberRotationStage(_ZaberAxis, RotationStage):
    """A Zaber rotary stage turning the projector in azimuth.

    Azimuth φ is at stage position ``(φ + zero_offset) mod 360`` degrees, so the
    stage never turns more than one revolution (the projector's cable stays
    unwound); ``steps_per_unit`` is microsteps per degree (e.g. 4266.67 for a
    0.000234375°/microstep stage).  See :class:`_ZaberAxis` for the parameters.
    """

    unit = "°"

    def move_to(
        self, azimuth_deg: float, *, wait: bool = True, timeout_s: float | None = None
    ) -> None:
        stage_deg = self._stage_azimuth(azimuth_deg)
        self._move_steps(int(round(stage_deg * self.steps_per_unit)), wait, timeout_s)

    def position_deg(self) -> float:
        steps, _ = self._position_steps()
        return (steps / self.steps_per_unit - self.zero_offset) % 360.0


class ZaberLinearStage(_ZaberAxis, ElevationStage):
    """A Zaber linear stage (elevation); ``steps_per_unit`` is microsteps per mm."""

    unit = "mm"

    def move_to(self, z_mm: float, *, wait: bool = True, timeout_s: float | None = None) -> None:
        self._move_steps(self._to_steps(float(z_mm)), wait, timeout_s)

    def position_mm(self) -> float:
        steps, _ = self._position_steps()
        return self._from_steps(steps)
