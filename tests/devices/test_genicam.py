"""The GenICam camera driver: pixel formats, rig files, retries, and scans over real GigE Vision.

The protocol tests run Aravis's fake GigE Vision camera (``arv-fake-gv-camera-0.8``)
and the real driver in a child process in a private network namespace
(``tests/devices/genicam_scenarios.py``), then check what it left here: the scans validate
(``reliefscan validate --deep``) and every frame is the fake camera's test pattern,
computed here from Aravis's definition of it (not from the driver):

    Mono8   P(x, y) = (x + y + frame_id) mod 255
    Mono16  P(x, y) = 256 (x + y + frame_id) mod 65535

(at the default exposure 10 ms and gain 0, where its brightness scale is 1).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import types
from pathlib import Path

import numpy as np
import pytest

from acquisition.devices.errors import DeviceDisconnected, DeviceError, RigConfigError
from acquisition.devices.genicam import PIXEL_FORMATS, GenICamCamera, decode_pixels

ROOT = Path(__file__).resolve().parents[2]


# ----------------------------------------------------------------------------- pixel formats
# Reference packers written from the format definitions, bit by bit: GigE Vision
# MonoNPacked puts the 8 high bits of each pixel in bytes 0 and 2 and their low bits
# in the two nibbles of byte 1; PFNC MonoNp is one little-endian bit stream.


def _pack_gige(img: np.ndarray, bits: int) -> bytes:
    out = bytearray()
    low = bits - 8
    for row in img:
        px = [int(v) for v in row] + ([0] if len(row) % 2 else [])
        for a, b in zip(px[0::2], px[1::2]):
            out += bytes(
                [a >> low, (a & ((1 << low) - 1)) | ((b & ((1 << low) - 1)) << 4), b >> low]
            )
        if len(row) % 2:
            del out[-1]  # the last pixel's partner does not exist: its byte is not sent
    return bytes(out)


def _pack_lsb(img: np.ndarray, bits: int) -> bytes:
    out = bytearray()
    for row in img:
        stream = []
        for v in row:
            stream += [(int(v) >> k) & 1 for k in range(bits)]
        stream += [0] * (-len(stream) % 8)
        out += bytes(
            sum(bit << k for k, bit in enumerate(stream[i : i + 8]))
            for i in range(0, len(stream), 8)
        )
    return bytes(out)


@pytest.mark.parametrize("fmt", sorted(PIXEL_FORMATS))
@pytest.mark.parametrize("width", [8, 7])
def test_decode_pixels_matches_the_format_definition(fmt, width):
    bits, layout = PIXEL_FORMATS[fmt]
    rng = np.random.default_rng(bits + width)
    img = rng.integers(0, 2**bits, size=(5, width))
    img[0, :2] = (0, 2**bits - 1)  # both extremes
    if layout == "u8":
        data = img.astype(np.uint8).tobytes()
    elif layout == "u16":
        data = img.astype("<u2").tobytes()
    elif layout == "gige":
        data = _pack_gige(img, bits)
    else:
        data = _pack_lsb(img, bits)
    got = decode_pixels(data, width, 5, fmt)
    assert got.dtype == (np.uint8 if bits == 8 else np.uint16)
    assert got.shape == (5, width)
    np.testing.assert_array_equal(got, img)


def test_decode_pixels_line_padding_and_short_buffers():
    img = np.arange(12, dtype=np.uint16).reshape(3, 4) * 300
    rows = [r.astype("<u2").tobytes() + b"\xff\xff" for r in img]  # 2 padding bytes per line
    np.testing.assert_array_equal(decode_pixels(b"".join(rows), 4, 3, "Mono12", padding=2), img)
    with pytest.raises(ValueError, match="expected at least 24"):
        decode_pixels(b"\x00" * 23, 4, 3, "Mono16")
    with pytest.raises(ValueError, match="supported"):
        decode_pixels(b"\x00" * 12, 4, 3, "Mono12Packedp")
    # bits above a 12-bit format are not data (cameras may set them): masked off
    hi = np.full((1, 2), 0xF123, "<u2").tobytes()
    assert decode_pixels(hi, 2, 1, "Mono12").tolist() == [[0x123, 0x123]]


# ----------------------------------------------------------------------------- rig files


def _rig_file(
    tmp_path, camera: str, projector='driver = "simulated"', stage='driver = "simulated"'
) -> Path:
    p = tmp_path / "rig.toml"
    p.write_text(
        f"""
[geometry]
pixel_pitch_mm = 0.1
polar_angle_deg = 35.8
n_azimuths = 3
[camera]
{camera}
[projector]
{projector}
[stage]
{stage}
""",
        "utf-8",
    )
    return p


def test_rig_file_genicam_camera_and_simulated_stand_ins(tmp_path):
    from acquisition.capture.rig import open_rig
    from acquisition.devices.simulated import SimulatedProjector, SimulatedStage

    rig = open_rig(
        _rig_file(
            tmp_path,
            """driver = "genicam"
device = "Basler-21512345"
pixel_format = "Mono12Packed"
bit_depth = 12
exposure_ms = 25
gain = 1.5
black_level = 4
trigger = "off"
flush_frames = 2
buffers = 8
timeout_s = 3
retries = 4
width = 640
height = 480
binning = 2
packet_size = "auto"
features = {ReverseX = false, LUTEnable = false}
response = {type = "linear"}""",
            projector='driver = "simulated"\nphase_increases = "away_from_light"',
        ),
        open_devices=False,
    )
    cam = rig.camera
    assert isinstance(cam, GenICamCamera)
    assert (cam.device, cam.pixel_format, cam.bit_depth) == ("Basler-21512345", "Mono12Packed", 12)
    assert cam.exposure_ms == 25 and cam.gain == 1.5 and cam.trigger == "off"
    assert (cam.flush_frames, cam.buffers, cam.timeout_s, cam.retries) == (2, 8, 3.0, 4)
    assert cam.region["width"] == 640 and cam.binning == 2 and cam.packet_size == "auto"
    assert cam.features == {"ReverseX": False, "LUTEnable": False}
    assert isinstance(rig.projector, SimulatedProjector)
    assert rig.phase_increases == "away_from_light"
    assert isinstance(rig.stage, SimulatedStage)
    assert rig.needs_operator  # a real camera: someone changes what lies under it


@pytest.mark.parametrize(
    "camera, match",
    [
        (
            'driver = "genicam"\npixel_format = "Mono12"\nbit_depth = 16',
            "bit_depth 16 does not match pixel_format Mono12",
        ),
        ('driver = "genicam"\npixel_format = "Mono24"', "pixel_format 'Mono24'; supported"),
        ('driver = "genicam"\ntrigger = "Line0"', "trigger 'Line0'; expected one of software, off"),
        ('driver = "genicam"\nretries = -1', "retries -1; expected an integer >= 0"),
        ('driver = "genicam"\nexposure = 10', "unknown key 'exposure' .did you mean 'exposure_ms'"),
        ('driver = "genicam"\npacket_size = "jumbo"', "packet_size = 'jumbo'"),
        ('driver = "genicam"\nfeatures = {Gamma = [1, 2]}', "features: expected a table"),
        ('driver = "gencam"', "driver 'gencam': expected 'genicam'"),
    ],
)
def test_rig_file_genicam_errors_name_the_key(tmp_path, camera, match):
    from acquisition.capture.rig import open_rig

    with pytest.raises(RigConfigError, match=r"rig.toml \[camera\]: .*" + match):
        open_rig(_rig_file(tmp_path, camera), open_devices=False)


def test_rig_file_simulated_stand_in_errors(tmp_path):
    from acquisition.capture.rig import open_rig

    with pytest.raises(RigConfigError, match=r"\[projector\]: unknown key 'display'"):
        open_rig(
            _rig_file(
                tmp_path, 'driver = "genicam"', projector='driver = "simulated"\ndisplay = 1'
            ),
            open_devices=False,
        )
    with pytest.raises(RigConfigError, match=r"\[stage\]: unknown key 'port'"):
        open_rig(
            _rig_file(
                tmp_path, 'driver = "genicam"', stage='driver = "simulated"\nport = "/dev/ttyUSB0"'
            ),
            open_devices=False,
        )


# ----------------------------------------------------------------------------- retries (stubbed)


class _Status:
    def __init__(self, nick):
        self.value_nick = nick


class _FakeAravis:
    """The few Aravis names the capture path reads, for a stubbed stream."""

    class BufferStatus:
        SUCCESS = _Status("success")

    class BufferPayloadType:
        IMAGE = "image"


class _Buffer:
    def __init__(self, status, data=b"", w=4, h=2):
        self.status, self.data, self.w, self.h = status, data, w, h

    def get_status(self):
        return self.status

    def get_payload_type(self):
        return "image"

    def get_image_width(self):
        return self.w

    def get_image_height(self):
        return self.h

    def get_image_pixel_format(self):
        return 0x01080001

    def get_image_padding(self):
        return (0, 0)

    def get_image_data(self):
        return self.data


class _Stream:
    """Hands out a scripted sequence of buffers (None: nothing arrived in time)."""

    def __init__(self, script):
        self.script = list(script)
        self.pushed = 0

    def timeout_pop_buffer(self, _us):
        return self.script.pop(0) if self.script else None

    def try_pop_buffer(self):
        return None

    def push_buffer(self, _buf):
        self.pushed += 1


def _stubbed_camera(script, retries=2, alive=True):
    from acquisition.devices.genicam_link import CallWorker

    cam = GenICamCamera("stub", pixel_format="Mono8", timeout_s=0.2, retries=retries)
    cam._ar = _FakeAravis
    cam._worker = CallWorker("test-genicam")
    cam._stream = _Stream(script)
    cam._shape, cam._format_code = (2, 4), 0x01080001
    triggers = []
    cam._cam = types.SimpleNamespace(software_trigger=lambda: triggers.append(1))

    def read_register(_address):
        if not alive:
            from gi.repository import GLib

            raise GLib.Error("GigEVision read_register timeout")
        return 0

    cam._dev = types.SimpleNamespace(read_register=read_register)
    return cam, triggers


def test_incomplete_buffers_are_retried_a_bounded_number_of_times():
    good = bytes(range(8))
    cam, triggers = _stubbed_camera(
        [
            _Buffer(_Status("missing-packets")),
            _Buffer(_Status("size-mismatch")),
            _Buffer(_FakeAravis.BufferStatus.SUCCESS, good),
        ],
        retries=2,
    )
    img = cam.capture()
    np.testing.assert_array_equal(img, np.arange(8, dtype=np.uint8).reshape(2, 4))
    assert len(triggers) == 3 and cam.attempts_failed == 2
    assert cam.last_problems == ["MISSING_PACKETS", "SIZE_MISMATCH"]
    assert cam._stream.pushed == 3  # every buffer went back to the stream

    cam, triggers = _stubbed_camera(
        [
            _Buffer(_Status("missing-packets")),
            None,
            _Buffer(_Status("aborted")),
            _Buffer(_FakeAravis.BufferStatus.SUCCESS, good),
        ],
        retries=2,
    )
    with pytest.raises(
        DeviceError,
        match=r"no complete frame in 3 attempts \(MISSING_PACKETS; "
        r"no frame within 0.2 s; ABORTED\)",
    ):
        cam.capture()
    assert len(triggers) == 3  # bounded: the fourth buffer was never asked for


def test_a_silent_camera_is_disconnected_not_retried():
    pytest.importorskip("gi")
    cam, triggers = _stubbed_camera([None, None, None], retries=2, alive=False)
    with pytest.raises(DeviceDisconnected, match="register read after a missing frame failed"):
        cam.capture()
    assert len(triggers) == 1
    with pytest.raises(DeviceDisconnected, match="stopped answering earlier"):
        cam.capture()  # later calls fail at once


def test_a_hung_call_fails_within_its_deadline():
    import time

    cam, _ = _stubbed_camera([])
    cam._cam = types.SimpleNamespace(software_trigger=lambda: time.sleep(2.0))
    t = time.perf_counter()
    with pytest.raises(DeviceDisconnected, match="no answer to the software trigger within 0.2 s"):
        cam.capture()
    assert time.perf_counter() - t < 1.0
    cam.close()  # does not wait for the hung call


# ----------------------------------------------------------------------------- over GigE Vision


def _skip_reason() -> str | None:
    from acquisition.devices.errors import DeviceNotAvailable
    from acquisition.devices.genicam import load_aravis
    from tests.emulators import FakeGigECamera

    try:
        load_aravis()
    except DeviceNotAvailable as exc:
        return f"Aravis is not usable here: {exc.message} (.ci/run installs it with apt)"
    if FakeGigECamera.available() is None:
        return (
            "arv-fake-gv-camera-0.8 is not installed (Debian/Ubuntu: apt install "
            "aravis-tools; .ci/run installs it)"
        )
    if sys.platform != "linux" or shutil.which("unshare") is None:
        return "needs Linux network namespaces (unshare) to keep GigE Vision traffic private"
    return None


def _netns_prefix() -> list[str] | None:
    """``unshare --net`` (root) or ``unshare -r --net`` (user namespaces), whichever works."""
    for prefix in (["unshare", "--net"], ["unshare", "-r", "--net"]):
        try:
            if subprocess.run(prefix + ["true"], capture_output=True, timeout=10).returncode == 0:
                return prefix
        except (OSError, subprocess.SubprocessError):
            pass
    return None


@pytest.fixture(scope="module")
def gige(tmp_path_factory):
    """Run every GigE Vision scenario once (about 15 s); their results and scans."""
    reason = _skip_reason()
    if reason:
        pytest.skip(reason)
    prefix = _netns_prefix()
    if prefix is None:
        pytest.skip(
            "cannot make a private network namespace here (unshare --net needs root "
            "or user namespaces); the fake camera's traffic would meet the real network"
        )
    out = tmp_path_factory.mktemp("gige")
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    p = subprocess.run(
        prefix
        + [sys.executable, str(ROOT / "tests" / "devices" / "genicam_scenarios.py"), str(out)],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    results = json.loads((out / "results.json").read_text("utf-8"))
    return out, results


def _scenario(gige, name) -> dict:
    r = gige[1][name]
    assert r["ok"], r.get("traceback") or r.get("error")
    return r


def _validate_deep(folder) -> None:
    from scripts.cli import main

    assert main(["validate", "--deep", str(folder)]) == 0


def _pattern(frame: np.ndarray, bits: int) -> np.ndarray:
    """The fake camera's frame whose top-left pixel is ``frame[0, 0]``."""
    h, w = frame.shape
    s = np.arange(w)[None, :] + np.arange(h)[:, None]
    if bits == 8:
        return ((int(frame[0, 0]) + s) % 255).astype(np.uint8)
    return ((int(frame[0, 0]) + 256 * s) % 65535).astype(np.uint16)


def _pattern_mean2(frame: np.ndarray) -> np.ndarray | None:
    """Mono16: the rounded mean of two consecutive fake frames k, k+1 that fits ``frame``."""
    h, w = frame.shape
    k = np.arange(65535)
    first = (256 * k) % 65535
    mean = np.rint((first + (256 * (k + 1)) % 65535) / 2.0)
    s = np.arange(w)[None, :] + np.arange(h)[:, None]
    for kk in k[mean == int(frame[0, 0])]:
        want = np.rint(((256 * (kk + s)) % 65535 + (256 * (kk + 1 + s)) % 65535) / 2.0)
        if np.array_equal(want, frame):
            return want.astype(np.uint16)
    return None


def _check_frames(folder, bits, averaged: bool = False) -> list[int]:
    from acquisition.scan import load_scan

    scan = load_scan(folder)
    assert scan.camera.bit_depth == bits
    corners = []
    for f in scan.frames:
        img = scan.read(f)
        assert img.dtype == (np.uint8 if bits == 8 else np.uint16), f.path
        assert img.shape == (48, 64)
        want = _pattern_mean2(img) if averaged else _pattern(img, bits)
        assert want is not None and np.array_equal(img, want), f"{f.path}: not the fake pattern"
        corners.append(int(img[0, 0]))
    return corners


@pytest.mark.slow
@pytest.mark.parametrize(
    "name, bits, averaged", [("scan_mono8", 8, False), ("scan_mono16", 16, True)]
)
def test_scan_with_the_fake_gige_camera_validates_and_carries_its_pattern(
    gige, name, bits, averaged
):
    r = _scenario(gige, name)
    assert r["captured"] == r["frames"] > 0
    # the operator was asked for each scene (no calibration plate without fringes)
    assert r["scenes"] == ["object", "background"] + (["calibration"] if bits == 8 else [])
    _validate_deep(r["folder"])
    corners = _check_frames(r["folder"], bits, averaged)
    # a fresh exposure for every frame: consecutive frames are different camera frames
    assert all(a != b for a, b in zip(corners, corners[1:]))
    manifest = json.loads((Path(r["folder"]) / "scan.json").read_text("utf-8"))
    assert manifest["camera"]["exposures_averaged"] == (2 if averaged else 1)
    cam = manifest["metadata"]["acquisition"]["rig"]["camera"]
    assert cam["driver"] == "genicam" and cam["vendor"] == "Aravis" and cam["model"] == "Fake"
    assert cam["serial"] == name.split("_")[1].upper()
    assert cam["pixel_format"] == ("Mono8" if bits == 8 else "Mono16")
    assert cam["bit_depth"] == bits and cam["firmware"]  # the fake reports Aravis's version
    assert cam["exposure_ms"] == pytest.approx(10.0) and cam["gain"] == 0
    assert (cam["width"], cam["height"]) == (64, 48)


@pytest.mark.slow
def test_killing_the_camera_mid_scan_is_a_clear_error_and_resume_completes(gige):
    r = _scenario(gige, "kill_and_resume")
    assert r["interrupted"] and r["cause"] == "DeviceDisconnected"
    assert "no answer to the software trigger within 1 s" in r["error"]
    assert f"{r['kill_after']} of {r['total']} frames are kept" in r["error"]
    assert "resume" in r["error"]
    # the camera's per-frame timeout is 1 s: the error came within it (plus scheduling)
    assert r["seconds_to_error"] <= r["timeout_s"] + 0.5
    assert r["close_seconds"] < 0.5  # closing a dead camera does not wait on the network
    assert r["restored"] == r["kill_after"] and r["resumed_total"] == r["total"]
    assert r["captured"] == r["total"] - r["kill_after"]
    _validate_deep(r["folder"])
    _check_frames(r["folder"], 8)
    log = [
        json.loads(line)
        for line in (Path(r["folder"]) / "acquisition.log").read_text("utf-8").splitlines()
    ]
    assert [
        e["event"] for e in log if e["event"] in ("start", "interrupted", "resume", "complete")
    ] == ["start", "interrupted", "resume", "complete"]


@pytest.mark.slow
def test_lost_packets_are_retried_then_an_error(gige):
    r = _scenario(gige, "lost_packets")
    a = r["all_lost"]
    assert a["raised"] and a["type"] == "DeviceError" and a["attempts_failed"] == 3
    assert "no complete frame in 3 attempts" in a["error"]
    assert a["seconds"] < 3 * (0.3 + 0.3) + 0.5  # bounded by (1 + retries) timeouts
    s = r["some_lost"]
    frames = np.load(gige[0] / "lost_some.npy")
    assert len(frames) == s["frames"] == 12
    for f in frames:  # every frame arrived whole despite the lost packets
        np.testing.assert_array_equal(f, _pattern(f, 8))


@pytest.mark.slow
def test_open_errors_are_clear(gige):
    r = _scenario(gige, "open_errors")
    assert r["mono12"]["raised"]
    assert "pixel_format Mono12 is not offered by this camera; it offers" in r["mono12"]["error"]
    assert "Mono8" in r["mono12"]["error"] and "Mono16" in r["mono12"]["error"]
    assert "exposure 1e+06 ms is outside the camera's range" in r["exposure"]["error"]
    a = r["absent"]
    assert a["raised"] and a["type"] == "DeviceNotAvailable" and "127.0.0.9" in a["error"]
    assert a["seconds"] < 6.0  # the open deadline, never a hang


@pytest.mark.slow
def test_devices_lists_the_fake_camera(gige):
    r = _scenario(gige, "devices")
    assert r["rc"] == 0, r["stderr"]
    cams = r["report"]["genicam"]["devices"]
    assert {
        "id": "Aravis-Fake-LISTED",
        "vendor": "Aravis",
        "model": "Fake",
        "serial": "LISTED",
        "protocol": "GigEVision",
        "address": "127.0.0.1",
    }.items() <= cams[0].items()
    assert len(cams) == 1 and r["report"]["serial"]["available"] in (True, False)


def test_the_worked_rig_file_in_acquisition_md_builds(tmp_path):
    """ACQUISITION.md's GigE camera + USB stage + second-display projector rig file is valid."""
    import re

    from acquisition.capture.rig import open_rig
    from acquisition.devices.projector_window import WindowProjector
    from acquisition.devices.zaber import ZaberRotationStage

    pytest.importorskip("serial")
    text = (ROOT / "acquisition" / "capture" / "ACQUISITION.md").read_text("utf-8")
    section = text[text.index("### A worked rig file: GigE camera") :]
    (tmp_path / "bench2.toml").write_text(
        re.findall(r"```toml\n(.*?)```", section, re.S)[0], "utf-8"
    )
    rig = open_rig(tmp_path / "bench2.toml", open_devices=False)
    assert isinstance(rig.camera, GenICamCamera)
    assert (rig.camera.pixel_format, rig.camera.bit_depth) == ("Mono12Packed", 12)
    assert isinstance(rig.projector, WindowProjector) and rig.projector.display == 1
    assert rig.projector.size == (1280, 800) and rig.projector.verify
    assert isinstance(rig.stage, ZaberRotationStage)
    assert rig.default_plan.averaging == 2 and len(rig.azimuths_deg) == 12
