"""Errors of the acquisition devices and the rig file.

Every one derives from :class:`~acquisition.errors.ReliefscanError`, so the
command line prints it as one line (exit status 2) instead of a traceback.
A device error names the device and its port, the command that was sent and
what came back (or that nothing did), so that a person at the rig can act on
it without a debugger.
"""

from __future__ import annotations

from ..errors import ReliefscanError

__all__ = [
    "DeviceError",
    "DeviceTimeout",
    "DeviceProtocolError",
    "DeviceDisconnected",
    "DeviceNotAvailable",
    "RigConfigError",
]


def _short(value, limit: int = 80) -> str:
    text = (
        value.decode("ascii", "backslashreplace")
        if isinstance(value, (bytes, bytearray))
        else str(value)
    )
    text = " ".join(text.split()) if text.strip() else repr(text)
    return text if len(text) <= limit else text[: limit - 3] + "..."


class DeviceError(ReliefscanError):
    """A device failed, refused a command or answered something unusable.

    Parameters
    ----------
    device : str
        What the device is, e.g. ``"zaber stage"``.
    message : str
        What went wrong, in words.
    port : str, optional
        The port or URL (``/dev/ttyUSB0``, ``socket://127.0.0.1:5000``, camera 0).
    command : str, optional
        The command that was sent.
    reply : str or bytes, optional
        What came back (the raw line); None when nothing did.

    Attributes
    ----------
    device, port, command, reply, message
    """

    def __init__(
        self,
        device: str,
        message: str,
        *,
        port: str | None = None,
        command: str | None = None,
        reply: str | bytes | None = None,
    ):
        self.device = device
        self.message = message
        self.port = port
        self.command = command
        self.reply = reply
        super().__init__(device, message, port, command, reply)

    def __str__(self) -> str:
        where = f"{self.device}" + (f" on {self.port}" if self.port else "")
        text = f"{where}: {' '.join(self.message.split())}"
        if self.command is not None:
            text += f" (command {_short(self.command)!r}"
            text += f", reply {_short(self.reply)!r})" if self.reply not in (None, b"", "") else ")"
        elif self.reply not in (None, b"", ""):
            text += f" (reply {_short(self.reply)!r})"
        return text

    def __reduce__(self):
        return (
            _rebuild,
            (type(self), self.device, self.message, self.port, self.command, self.reply),
        )


def _rebuild(cls, device, message, port, command, reply):
    return cls(device, message, port=port, command=command, reply=reply)


class DeviceTimeout(DeviceError):
    """A device did not answer, or did not finish (settle, home), within its timeout."""


class DeviceProtocolError(DeviceError):
    """A device answered something that is not a valid reply of its protocol (garbled)."""


class DeviceDisconnected(DeviceError):
    """The connection to a device broke (cable pulled, power lost, port closed)."""


class DeviceNotAvailable(DeviceError):
    """A device cannot be opened: not found, busy, or its optional library is not installed."""


class RigConfigError(ReliefscanError):
    """A rig file or spec is invalid; the message names the file, the key and what was expected."""
