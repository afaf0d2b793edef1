"""``reliefscan devices``: serial ports with USB ids, V4L2 cameras, the report and the command.

The GenICam section is tested against the fake GigE Vision camera (tests/devices/test_genicam.py)
and the displays under Xvfb (tests/devices/test_projector_window.py); here the port list and
the sysfs tree are stand-ins, since this machine has no USB devices.
"""

from __future__ import annotations

import json
import types

import pytest

from acquisition.devices import discovery


def _port(device, vid=None, pid=None, **kw):
    base = dict(
        device=device,
        description="n/a",
        vid=vid,
        pid=pid,
        serial_number=None,
        manufacturer=None,
        product=None,
        location=None,
    )
    base.update(kw)
    return types.SimpleNamespace(**base)


def test_serial_ports_carry_their_usb_ids(monkeypatch):
    pytest.importorskip("serial")
    from serial.tools import list_ports

    ports = [
        _port(
            "/dev/ttyUSB0",
            0x0403,
            0x6001,
            description="FT232R USB UART",
            serial_number="A10K1LJ7",
            manufacturer="FTDI",
            location="1-1.2:1.0",
        ),
        _port("/dev/ttyACM0", 0x2341, 0x0043, description="Arduino Uno"),
        _port("/dev/ttyS0"),
    ]
    monkeypatch.setattr(list_ports, "comports", lambda: ports)
    sec = discovery.list_serial()
    assert sec["available"]
    by = {d["device"]: d for d in sec["devices"]}
    assert by["/dev/ttyUSB0"] == {
        "device": "/dev/ttyUSB0",
        "description": "FT232R USB UART",
        "usb": "0403:6001",
        "serial_number": "A10K1LJ7",
        "manufacturer": "FTDI",
        "location": "1-1.2:1.0",
    }
    assert by["/dev/ttyACM0"]["usb"] == "2341:0043"
    assert by["/dev/ttyS0"] == {"device": "/dev/ttyS0", "description": ""}  # no USB, no "n/a"
    text = discovery.format_report({"serial": sec})
    assert "/dev/ttyUSB0: FT232R USB UART, USB 0403:6001, serial A10K1LJ7, FTDI" in text


def test_v4l2_capture_nodes_and_their_usb_ids(tmp_path):
    # /sys/class/video4linux/videoN -> .../usb1/1-1/1-1:1.0/video4linux/videoN
    usb = tmp_path / "devices" / "usb1" / "1-1"
    (usb / "1-1:1.0" / "video4linux").mkdir(parents=True)
    (usb / "idVendor").write_text("046d\n")
    (usb / "idProduct").write_text("0825\n")
    cls = tmp_path / "class"
    cls.mkdir()
    for n, index, name in (
        (0, "0", "UVC Camera (046d:0825)"),
        (1, "1", "UVC Camera (046d:0825)"),
        (10, "0", "bcm2835-isp"),
    ):
        node = (
            usb / "1-1:1.0" / "video4linux" / f"video{n}"
            if n < 10
            else tmp_path / "devices" / "platform" / f"video{n}"
        )
        node.mkdir(parents=True)
        (node / "index").write_text(index + "\n")
        (node / "name").write_text(name + "\n")
        (node / "device").symlink_to(node.parent.parent if n < 10 else node)
        (cls / f"video{n}").symlink_to(node)
    sec = discovery.list_opencv(sysfs=cls)
    assert sec["available"] and sec["method"] == "v4l2"
    # video1 is the camera's metadata node: not a camera of its own
    assert sec["devices"] == [
        {"device": "/dev/video0", "name": "UVC Camera (046d:0825)", "usb": "046d:0825"},
        {"device": "/dev/video10", "name": "bcm2835-isp"},
    ]


def test_without_sysfs_opencv_needs_probe(tmp_path):
    sec = discovery.list_opencv(sysfs=tmp_path / "absent")
    assert not sec["available"] and "--probe" in sec["reason"]


def test_missing_libraries_are_reasons_not_failures(monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "pygame", None)
    monkeypatch.setitem(sys.modules, "gi", None)
    monkeypatch.setitem(sys.modules, "serial", None)
    monkeypatch.setitem(sys.modules, "serial.tools", None)
    rep = discovery.discover(("genicam", "serial", "displays"))
    assert (
        "PyGObject" in rep["genicam"]["reason"]
        and "reliefscan[genicam]" in rep["genicam"]["reason"]
    )
    assert "pyserial is not installed" in rep["serial"]["reason"]
    assert "reliefscan[projector]" in rep["displays"]["reason"]
    text = discovery.format_report(rep)
    assert text.count("none found") >= 2 and "GenICam cameras" in text
    with pytest.raises(ValueError, match="unknown device kind"):
        discovery.discover(("cameras",))


def test_devices_command_prints_json(capsys, monkeypatch):
    from scripts.cli import main

    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    assert main(["devices", "--only", "serial,displays", "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert set(rep) == {"serial", "displays"}
    assert rep["displays"]["available"] is False and "DISPLAY" in rep["displays"]["reason"]
