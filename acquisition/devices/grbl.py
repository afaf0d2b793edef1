"""Stages on a GRBL motion controller (G-code over a serial port, pyserial).

The subset spoken here (GRBL 1.1 interface; 0.9 status reports are read too):

* G-code lines, each answered by ``ok`` or ``error:N`` once parsed::

      G53 G0 X30.0000    rapid move in machine coordinates to X = 30
      $H                 homing cycle (``ok`` only once homing has finished)
      $X                 clear an alarm lock (only with ``unlock_on_open = true``)

* the real-time status query ``?`` (one byte, no line end, no ``ok``), answered by
  ``<Idle|MPos:30.000,0.000,0.000|FS:0,0>`` (1.1) or
  ``<Idle,MPos:30.000,0.000,0.000,WPos:…>`` (0.9); states Idle, Run, Jog, Home,
  Hold[:n], Door[:n], Alarm, Check, Sleep;
* the real-time feed hold ``!`` (sent when a wait is abandoned);
* unsolicited lines: ``ALARM:N`` (the controller locked itself: raised as a
  DeviceError), ``[MSG:…]`` / ``[…]`` feedback and the start-up banner
  ``Grbl 1.1h ['$' for help]`` (skipped).

Moves use machine coordinates (``G53``) and are read back from ``MPos`` (or
``WPos`` + ``WCO``), so work offsets on the controller do not shift the
azimuth.  Configure the rotary axis in degrees on the controller (``$100`` =
steps per degree) or give ``units_per_degree``.  A move is finished when the
status is Idle at the target; the wait has a deadline.  Only the ``?`` query is
retried.  Opening an Arduino-based GRBL resets it: the driver waits up to
``startup_s`` for the banner.
"""

from __future__ import annotations

import re
import time
from dataclasses import dataclass

from .base import ElevationStage, RotationStage
from .errors import DeviceError, DeviceProtocolError, DeviceTimeout
from .serial_link import SerialAxis

__all__ = ["GrblStatus", "GrblRotationStage", "GrblLinearStage", "parse_status", "GRBL_ERRORS"]

GRBL_ERRORS = {
    1: "G-code words consist of a letter and a value; letter not found",
    2: "numeric value format is not valid or missing",
    3: "'$' system command not recognized",
    5: "homing cycle is not enabled in the settings ($22)",
    8: "'$' command only valid when idle",
    9: "G-code locked out during alarm or jog state (home with $H or unlock with $X)",
    15: "jog target exceeds machine travel",
    20: "unsupported or invalid G-code command",
    22: "feed rate has not been set",
    33: "invalid motion target",
}
GRBL_ALARMS = {
    1: "hard limit triggered",
    2: "soft limit: the target exceeds machine travel",
    3: "reset while in motion",
    4: "probe fail",
    5: "probe fail",
    6: "homing fail: reset during homing",
    7: "homing fail: door opened",
    8: "homing fail: could not clear the limit switch",
    9: "homing fail: limit switch not found",
}
STATES = ("Idle", "Run", "Jog", "Home", "Hold", "Door", "Alarm", "Check", "Sleep")
_STATUS = re.compile(r"^<(?P<state>[A-Za-z]+)(?::\d+)?(?P<rest>(?:[|,].*)?)>$")
_FIELD = re.compile(r"(MPos|WPos|WCO):(-?\d+(?:\.\d*)?(?:,-?\d+(?:\.\d*)?)*)")
AXES = "XYZABC"


@dataclass(frozen=True)
class GrblStatus:
    """A parsed status report."""

    state: str
    mpos: tuple[float, ...] | None
    wpos: tuple[float, ...] | None
    wco: tuple[float, ...] | None
    line: str


def parse_status(line: str) -> GrblStatus | None:
    """Parse a ``<…>`` status report (GRBL 1.1 or 0.9); None if it is not one."""
    m = _STATUS.match(line.strip())
    if not m or m.group("state") not in STATES:
        return None
    fields = {
        k: tuple(float(v) for v in vals.split(",")) for k, vals in _FIELD.findall(m.group("rest"))
    }
    return GrblStatus(
        m.group("state"), fields.get("MPos"), fields.get("WPos"), fields.get("WCO"), line.strip()
    )


class _GrblAxis(SerialAxis):
    """Commands and waiting shared by the rotary and the linear GRBL axis.

    Parameters
    ----------
    port : str, optional
        Serial device or pyserial URL.
    axis : str
        The controller axis, X Y Z A B or C.
    units_per_unit : float
        Controller units per degree (rotary) or per mm (linear): 1 when the
        controller is set up in degrees / mm.
    home_command : str
        ``$H``; empty to skip homing (a stage without limit switches).
    startup_s : float
        Time to wait for the start-up banner after opening.
    unlock_on_open : bool
        Send ``$X`` when the controller starts in Alarm (only if you know why).
    **link_options
        ``link`` (a shared one: two axes of one controller), ``baudrate`` (115200 for
        GRBL 1.1 and 0.9; 0.8: 9600), ``zero_offset`` (the machine position), the timing
        options and the rest of :class:`~.serial_link.SerialAxis`.
    """

    driver = "grbl"

    def __init__(
        self,
        port: str | None = None,
        *,
        axis: str = "X",
        units_per_unit: float = 1.0,
        home_command: str = "$H",
        startup_s: float = 2.5,
        unlock_on_open: bool = False,
        **link_options,
    ):
        self._setup_link(port, **link_options)
        axis = str(axis).upper()
        if axis not in AXES or len(axis) != 1:
            raise ValueError(f"grbl stage: axis {axis!r}; expected one of {', '.join(AXES)}")
        if not (float(units_per_unit) > 0):
            raise ValueError(f"grbl stage: units_per_unit {units_per_unit!r}; expected > 0")
        self.axis = axis
        self.units_per_unit = float(units_per_unit)
        self.home_command = str(home_command)
        self.startup_s = float(startup_s)
        self.unlock_on_open = bool(unlock_on_open)
        self._wco: tuple[float, ...] | None = None
        self.last_status: GrblStatus | None = None
        self.banner: str | None = None

    # -- connection (open and close: SerialAxis)
    def _on_open(self) -> None:
        self._await_banner()
        st = self.status()
        if st.state == "Alarm":
            if not self.unlock_on_open:
                raise self._error(
                    DeviceError,
                    "the controller is in Alarm state; home it "
                    "($H) or clear the alarm ($X) once it is safe, or set "
                    "unlock_on_open = true",
                    "?",
                    st.line,
                )
            self._send("$X")

    def describe(self) -> dict:
        return {
            "driver": self.driver,
            "port": self.port,
            "axis": self.axis,
            "units_per_unit": self.units_per_unit,
            "zero_offset": self.zero_offset,
            "banner": self.banner,
        }

    def _await_banner(self) -> None:
        """Wait (bounded) for the banner an Arduino prints after the reset that opening causes."""
        if self.startup_s <= 0:
            return
        with self.link.lock:
            self.link.write(b"\r\n\r\n", "(wake up)")
            deadline = time.monotonic() + self.startup_s
            while time.monotonic() < deadline:
                try:
                    line = self.link.read_line(
                        min(0.25, max(0.0, deadline - time.monotonic())), "(start-up)"
                    )
                except (DeviceTimeout, DeviceProtocolError):
                    continue  # a controller that does not reset says nothing; noise at reset
                if line.lower().startswith("grbl"):
                    self.banner = line
                    break
                if line == "ok":
                    break  # it answers the wake-up lines: running, not resetting
            time.sleep(0.05)
            self.link.discard_input()

    # -- protocol
    def _error(self, cls, message, command, reply=None):
        return cls(self.name, message, port=self.port, command=command, reply=reply)

    def _check_unsolicited(self, line: str, command: str) -> bool:
        """True if ``line`` is to be skipped; raises on an alarm."""
        if line.startswith("ALARM:"):
            code = line[6:].strip()
            why = GRBL_ALARMS.get(int(code), "") if code.isdigit() else code
            raise self._error(
                DeviceError,
                f"alarm {code}"
                + (f" ({why})" if why else "")
                + "; the controller is locked until homed ($H) or unlocked ($X)",
                command,
                line,
            )
        return line.startswith("[") or line.lower().startswith("grbl") or line.startswith("<")

    def _send(self, line: str, timeout_s: float | None = None) -> None:
        """Send a G-code or $ line and wait for its ``ok``; raise on ``error:N``."""

        def answer(text: str) -> bool | None:
            if text == "ok":
                return True
            if text.startswith("error:"):
                code = text[6:].strip()
                why = GRBL_ERRORS.get(int(code), "") if code.isdigit() else code
                raise self._error(
                    DeviceError,
                    f"error {code}" + (f" ({why})" if why and why != code else ""),
                    line,
                    text,
                )
            if self._check_unsolicited(text, line):
                return None
            raise self._error(
                DeviceProtocolError, "garbled reply (expected 'ok' or 'error:N')", line, text
            )

        timeout = self.timeout_s if timeout_s is None else timeout_s
        self.link.exchange(line, answer, timeout, waiting_for="'ok'")

    def _status_once(self) -> GrblStatus:
        def answer(text: str) -> GrblStatus | None:
            if text.startswith("<"):
                st = parse_status(text)
                if st is None:
                    raise self._error(DeviceProtocolError, "garbled status report", "?", text)
                return st
            if text == "ok" or self._check_unsolicited(text, "?"):
                return None
            raise self._error(
                DeviceProtocolError, "garbled reply (expected a <status> report)", "?", text
            )

        return self.link.exchange(
            "?", answer, self.timeout_s, data=b"?", waiting_for="status report"
        )

    def status(self) -> GrblStatus:
        """The status report, retried after a timeout or a garbled reply."""
        st = self._retried(self._status_once)
        if st.wco is not None:
            self._wco = st.wco
        self.last_status = st
        return st

    def _machine_position(self, st: GrblStatus) -> float:
        i = AXES.index(self.axis)
        if st.mpos is not None and len(st.mpos) > i:
            return st.mpos[i]
        wco = st.wco or self._wco
        if st.wpos is not None and wco is not None and len(st.wpos) > i and len(wco) > i:
            return st.wpos[i] + wco[i]
        raise self._error(
            DeviceProtocolError,
            f"the status report has no machine position of "
            f"axis {self.axis}; set $10=1 so that reports carry MPos",
            "?",
            st.line,
        )

    def is_moving(self) -> bool:
        return self.status().state in ("Run", "Jog", "Home")

    def _hold_quietly(self) -> None:
        try:
            self.link.write(b"!", "!")
        except Exception:
            pass

    def wait_settled(
        self, timeout_s: float | None = None, target: float | None = None, what: str = "move"
    ) -> None:
        """Wait for Idle (at ``target``, machine units); DeviceTimeout after ``timeout_s``.

        Idle away from the target is accepted only after a short grace period
        (the controller may report Idle just before a queued move starts).
        """
        timeout = self.move_timeout_s if timeout_s is None else float(timeout_s)
        deadline = time.monotonic() + timeout
        idle_off_target_since = None
        tol = self.tolerance * self.units_per_unit
        while True:
            st = self.status()
            if st.state == "Alarm":
                raise self._error(DeviceError, f"{what} ended in Alarm state", "?", st.line)
            pos = self._machine_position(st) if target is not None else None
            if st.state == "Idle":
                if target is None or abs(pos - target) <= tol:
                    break
                now = time.monotonic()
                idle_off_target_since = idle_off_target_since or now
                if now - idle_off_target_since > max(0.5, 5 * self.poll_s):
                    raise self._error(
                        DeviceError,
                        f"{what} stopped at "
                        f"{pos / self.units_per_unit:g}, not at the target "
                        f"{target / self.units_per_unit:g} (in machine "
                        f"{self.unit})",
                        "?",
                        st.line,
                    )
            else:
                idle_off_target_since = None
            if time.monotonic() >= deadline:
                self._hold_quietly()
                raise self._error(
                    DeviceTimeout,
                    f"{what} not finished after {timeout:g} s "
                    f"(state {st.state}); a feed hold was sent",
                    "?",
                    st.line,
                )
            time.sleep(min(self.poll_s, max(0.0, deadline - time.monotonic())))
        if self.settle_s > 0:
            time.sleep(self.settle_s)

    def home(self, timeout_s: float | None = None) -> None:
        timeout = self.move_timeout_s if timeout_s is None else float(timeout_s)
        if self.home_command:
            self._send(self.home_command, timeout_s=timeout)  # ok arrives once homing is done
        self.wait_settled(timeout, what="homing")

    def _move_machine(self, value: float, wait: bool, timeout_s: float | None) -> None:
        target = round(value * self.units_per_unit, 4)
        self._send(f"G53 G0 {self.axis}{target:.4f}")
        if wait:
            self.wait_settled(timeout_s, target=target)


class GrblRotationStage(_GrblAxis, RotationStage):
    """A rotary axis of a GRBL controller: azimuth φ at machine ``(φ + zero_offset) mod 360``."""

    unit = "°"

    def move_to(
        self, azimuth_deg: float, *, wait: bool = True, timeout_s: float | None = None
    ) -> None:
        self._move_machine(self._stage_azimuth(azimuth_deg), wait, timeout_s)

    def position_deg(self) -> float:
        return (
            self._machine_position(self.status()) / self.units_per_unit - self.zero_offset
        ) % 360.0


class GrblLinearStage(_GrblAxis, ElevationStage):
    """A linear axis of a GRBL controller (elevation, mm)."""

    unit = "mm"

    def move_to(self, z_mm: float, *, wait: bool = True, timeout_s: float | None = None) -> None:
        self._move_machine(float(z_mm) + self.zero_offset, wait, timeout_s)

    def position_mm(self) -> float:
        return self._machine_position(self.status()) / self.units_per_unit - self.zero_offset
