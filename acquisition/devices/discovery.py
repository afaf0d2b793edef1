"""What is attached: cameras, serial ports, displays — the facts a rig file needs.

``reliefscan devices`` prints :func:`discover`'s report, so that a user can write
a rig file without guessing device ids, ports or display numbers:

* GenICam cameras (GigE Vision, USB3 Vision) found by Aravis: the ``device``
  of a ``driver = "genicam"`` camera.  Finding GigE Vision cameras broadcasts a
  discovery request on every network interface (that is how the protocol finds
  them) and waits about a second for answers.
* OpenCV (V4L2 / UVC) cameras: on Linux the ``/dev/video*`` capture nodes and
  their names; elsewhere, with ``probe``, the camera indices OpenCV can open.
* Serial ports, with their USB vendor:product ids, serial number and maker
  (a Zaber or GRBL controller's ``port``), through pyserial.
* Displays for the projector window (the ``display`` index and its resolution),
  through pygame.

A section whose library is missing says so (and how to install it) instead of
failing; nothing here opens a device for long or changes its settings.
"""

from __future__ import annotations

import glob
import os
import sys
from pathlib import Path

__all__ = [
    "KINDS",
    "discover",
    "list_genicam",
    "list_opencv",
    "list_serial",
    "list_displays",
    "format_report",
]

KINDS = ("genicam", "opencv", "serial", "displays")


def _section(devices: list | None = None, reason: str | None = None, **extra) -> dict:
    out = {"available": reason is None, "devices": list(devices or [])}
    if reason is not None:
        out["reason"] = reason
    out.update(extra)
    return out


def list_genicam() -> dict:
    """GenICam cameras Aravis finds (GigE Vision broadcast discovery, USB3 Vision enumeration)."""
    from .errors import DeviceNotAvailable

    try:
        from .genicam import load_aravis

        ar = load_aravis()
    except DeviceNotAvailable as exc:
        return _section(reason=exc.message)
    ar.update_device_list()
    found = []
    for i in range(ar.get_n_devices()):
        entry = {
            "id": ar.get_device_id(i),
            "vendor": ar.get_device_vendor(i),
            "model": ar.get_device_model(i),
            "serial": ar.get_device_serial_nbr(i),
            "protocol": ar.get_device_protocol(i),
            "address": ar.get_device_address(i),
            "physical_id": ar.get_device_physical_id(i),
        }
        found.append({k: v for k, v in entry.items() if v not in (None, "")})
    return _section(found)


def list_opencv(
    probe: bool = False, sysfs: str | os.PathLike = "/sys/class/video4linux", max_index: int = 4
) -> dict:
    """OpenCV cameras: V4L2 capture nodes (Linux), or with ``probe`` the indices that open."""
    root = Path(sysfs)
    found = []
    if root.is_dir():
        for node in sorted(root.glob("video*"), key=lambda p: (len(p.name), p.name)):
            # a UVC camera has several nodes; index 0 is its image stream (the others metadata)
            index = _read(node / "index")
            if index not in (None, "0"):
                continue
            entry = {"device": f"/dev/{node.name}", "name": _read(node / "name") or ""}
            usb = _usb_ids(node / "device")
            if usb:
                entry["usb"] = usb
            if probe:
                entry.update(_probe_opencv(entry["device"]))
            found.append(entry)
        return _section(found, method="v4l2")
    if not probe:
        return _section(
            reason=f"no {root} here; pass --probe to try OpenCV camera indices 0-{max_index - 1}",
            method="none",
        )
    for i in range(max_index):
        entry = {"device": i, **_probe_opencv(i)}
        if entry.get("opens"):
            found.append(entry)
    return _section(found, method="probe")


def _probe_opencv(device) -> dict:
    try:
        import cv2
    except ImportError:  # pragma: no cover - opencv is a dependency
        return {"opens": False, "error": "opencv is not installed"}
    cap = cv2.VideoCapture(device)
    try:
        if not cap.isOpened():
            return {"opens": False}
        ok, frame = cap.read()
        if not ok or frame is None:
            return {"opens": True, "frame": None}
        return {"opens": True, "frame": f"{frame.shape[1]}x{frame.shape[0]}"}
    finally:
        cap.release()


def _read(path: Path) -> str | None:
    try:
        return path.read_text("utf-8", "replace").strip()
    except OSError:
        return None


def _usb_ids(device_link: Path) -> str | None:
    """vendor:product of the USB device above a sysfs node, e.g. ``046d:0825``."""
    try:
        p = device_link.resolve()
    except OSError:
        return None
    for d in (p, *p.parents):
        vid, pid = _read(d / "idVendor"), _read(d / "idProduct")
        if vid and pid:
            return f"{vid}:{pid}"
    return None


def list_serial() -> dict:
    """Serial ports (pyserial), with USB vendor:product ids where the port is a USB adapter."""
    try:
        from serial.tools import list_ports
    except ImportError:
        fallback = sorted(glob.glob("/dev/ttyUSB*") + glob.glob("/dev/ttyACM*"))
        return _section(
            [{"device": d} for d in fallback],
            reason="pyserial is not installed (pip install 'reliefscan[stage]'); USB ids need it",
        )
    found = []
    for p in sorted(list_ports.comports(), key=lambda p: p.device):
        entry = {
            "device": p.device,
            "description": p.description if p.description not in (None, "n/a") else "",
        }
        if p.vid is not None and p.pid is not None:
            entry["usb"] = f"{p.vid:04x}:{p.pid:04x}"
        for key, val in (
            ("serial_number", p.serial_number),
            ("manufacturer", p.manufacturer),
            ("product", p.product),
            ("location", p.location),
        ):
            if val:
                entry[key] = val
        found.append(entry)
    return _section(found)


def list_displays() -> dict:
    """Displays the projector window can open on: index and desktop resolution (pygame)."""
    os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
    try:
        import pygame
    except ImportError:
        return _section(reason="pygame is not installed (pip install 'reliefscan[projector]')")
    if sys.platform.startswith("linux") and not (
        os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")
    ):
        return _section(reason="no display: neither DISPLAY nor WAYLAND_DISPLAY is set")
    try:
        pygame.display.init()
    except pygame.error as exc:
        return _section(reason=f"no display ({exc})")
    try:
        sizes = pygame.display.get_desktop_sizes()
        driver = pygame.display.get_driver()
        found = [{"index": i, "width": int(w), "height": int(h)} for i, (w, h) in enumerate(sizes)]
        return _section(
            found,
            driver=driver,
            server=os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"),
        )
    finally:
        pygame.display.quit()


def discover(kinds=KINDS, *, probe: bool = False) -> dict:
    """``{kind: section}`` for each kind in ``kinds`` (a subset of :data:`KINDS`).

    A section is ``{"available": bool, "devices": [...], "reason": why not}``.
    """
    unknown = [k for k in kinds if k not in KINDS]
    if unknown:
        raise ValueError(
            f"unknown device kind(s) {', '.join(unknown)}; expected {', '.join(KINDS)}"
        )
    out = {}
    for k in kinds:
        if k == "genicam":
            out[k] = list_genicam()
        elif k == "opencv":
            out[k] = list_opencv(probe=probe)
        elif k == "serial":
            out[k] = list_serial()
        else:
            out[k] = list_displays()
    return out


_TITLES = {
    "genicam": 'GenICam cameras (rig: [camera] driver = "genicam", device = ID)',
    "opencv": 'OpenCV cameras (rig: [camera] driver = "opencv", device = DEVICE)',
    "serial": "Serial ports (rig: [stage] port = DEVICE)",
    "displays": 'Displays (rig: [projector] driver = "window", display = INDEX)',
}


def format_report(report: dict) -> str:
    """The report as text, one block per kind."""
    lines = []
    for kind, sec in report.items():
        lines.append(_TITLES.get(kind, kind))
        for d in sec["devices"]:
            if kind == "genicam":
                lines.append(
                    f"  {d.get('id', '?')}: {d.get('vendor', '')} {d.get('model', '')}"
                    f", serial {d.get('serial', '?')}, {d.get('protocol', '')}"
                    + (f" at {d['address']}" if d.get("address") else "")
                )
            elif kind == "opencv":
                extra = [
                    d.get("name") or "",
                    f"USB {d['usb']}" if d.get("usb") else "",
                    f"{d['frame']} frames" if d.get("frame") else "",
                ]
                lines.append(f"  {d['device']}: " + ", ".join(x for x in extra if x))
            elif kind == "serial":
                extra = [
                    d.get("description") or "",
                    f"USB {d['usb']}" if d.get("usb") else "",
                    f"serial {d['serial_number']}" if d.get("serial_number") else "",
                    d.get("manufacturer") or "",
                ]
                lines.append(f"  {d['device']}: " + ", ".join(x for x in extra if x))
            else:
                lines.append(f"  {d['index']}: {d['width']}x{d['height']}")
        if not sec["devices"]:
            lines.append("  none found")
        if sec.get("reason"):
            lines.append(f"  ({sec['reason']})")
    return "\n".join(lines)
