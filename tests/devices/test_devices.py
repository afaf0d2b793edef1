"""Device drivers without hardware: the real pyserial drivers against emulated controllers on a
pseudo-terminal, the OpenCV camera on an image sequence, projector patterns, the simulated
devices, rig files and specs.

Every fault (silence, garbage, a stage that never settles, a pulled cable) must end in a
clear DeviceError subclass naming the port and the command, within a bounded time."""

import os
import pickle
import subprocess
import sys
import time

import numpy as np
import pytest

from acquisition.devices import (
    DeviceDisconnected,
    DeviceError,
    DeviceNotAvailable,
    DeviceProtocolError,
    DeviceTimeout,
    Pattern,
    RigConfigError,
    average_frames,
)
from acquisition.devices.projector_window import WindowProjector, pattern_image
from acquisition.errors import ReliefscanError

serial = pytest.importorskip("serial", reason="the stage drivers need pyserial (extra 'stage')")
if not hasattr(os, "openpty"):  # pragma: no cover
    pytest.skip("emulated controllers need a POSIX pseudo-terminal", allow_module_level=True)

from acquisition.devices.grbl import GrblRotationStage, parse_status  # noqa: E402
from acquisition.devices.serial_link import MAX_LINE, SerialLink  # noqa: E402
from acquisition.devices.zaber import ZaberLinearStage, ZaberRotationStage, lrc, parse_reply  # noqa: E402
from tests.emulators import GrblEmulator, ZaberEmulator  # noqa: E402

T = 0.2  # reply timeout in these tests, s
MOVE_T = 0.6  # move timeout, s
SLACK = 2.0  # scheduling slack when bounding how long a failure takes, s


@pytest.fixture
def zaber():
    with ZaberEmulator(move_s=0.03) as emu:
        yield emu


@pytest.fixture
def grbl():
    with GrblEmulator(move_s=0.03) as emu:
        yield emu


def _zaber_stage(emu, **kw):
    args = dict(steps_per_unit=1000, timeout_s=T, move_timeout_s=MOVE_T, poll_s=0.01)
    args.update(kw)
    return ZaberRotationStage(emu.port, **args)


def _grbl_stage(emu, **kw):
    args = dict(timeout_s=T, move_timeout_s=MOVE_T, poll_s=0.01, startup_s=0.5)
    args.update(kw)
    return GrblRotationStage(emu.port, **args)


def _timed(fn):
    t = time.monotonic()
    try:
        fn()
    except Exception as exc:  # returned for inspection
        return exc, time.monotonic() - t
    raise AssertionError("expected an error")


# ----------------------------------------------------------------------------- Zaber


def test_zaber_reply_parser_and_checksum():
    r = parse_reply("@01 1 07 OK BUSY WR 0")
    assert (r.device, r.axis, r.message_id, r.ok, r.busy, r.warning, r.data) == (
        1,
        1,
        7,
        True,
        True,
        "WR",
        "0",
    )
    r = parse_reply("@02 1 RJ IDLE -- BADDATA")
    assert (r.device, r.message_id, r.ok, r.busy, r.warning, r.data) == (
        2,
        None,
        False,
        False,
        None,
        "BADDATA",
    )
    body = "01 1 OK IDLE -- 1234"
    assert parse_reply(f"@{body}:{lrc(body)}").data == "1234"
    bad = f"{(int(lrc(body), 16) + 1) % 256:02X}"
    assert parse_reply(f"@{body}:{bad}") is None  # a corrupted line fails its checksum
    for junk in ("", "@01 1 OK", "OK IDLE", "@xx 1 OK IDLE -- 0", "\x00garbage"):
        assert parse_reply(junk) is None
    assert (sum(b"1 1 get pos") + int(lrc("1 1 get pos"), 16)) & 0xFF == 0


def test_zaber_moves_homes_and_reports_position(zaber):
    with _zaber_stage(zaber, zero_offset=10.0) as stage:
        stage.home()
        stage.move_to(30.0)
        assert stage.position_deg() == pytest.approx(30.0)
        assert zaber.motion.current() == 40000  # (30° + 10° offset) × 1000 microsteps/°
        stage.move_to(355.0)  # stays within one turn: stage at 5°, not 365°
        assert zaber.motion.current() == 5000
        assert stage.position_deg() == pytest.approx(355.0)
        assert not stage.is_moving()
    assert any(" home" in c for c in zaber.received)
    assert all(c.startswith("/1 1 ") for c in zaber.received)


def test_zaber_checksums_and_linear_stage(zaber):
    with ZaberLinearStage(
        zaber.port,
        steps_per_unit=200,
        timeout_s=T,
        checksum=True,
        move_timeout_s=MOVE_T,
        poll_s=0.01,
    ) as z:
        z.move_to(2.5)
        assert z.position_mm() == pytest.approx(2.5)
    assert all(":" in c for c in zaber.received)


def test_zaber_refuses_to_move_without_reference(zaber):
    zaber.homed = False
    with _zaber_stage(zaber) as stage:
        exc = pytest.raises(DeviceError, stage.move_to, 30.0).value
        assert "no reference position" in str(exc) and "home" in str(exc)
        stage.home()
        stage.move_to(30.0)


def test_zaber_rejection_names_the_reason(zaber):
    with _zaber_stage(zaber) as stage:
        exc = pytest.raises(DeviceError, stage._command, "frobnicate").value
        assert "BADCOMMAND" in str(exc) and "frobnicate" in str(exc)
        assert zaber.port in str(exc)


def test_zaber_silent_device_times_out_with_retries_bounded(zaber):
    with _zaber_stage(zaber, retries=2) as stage:
        zaber.silent = True
        exc, took = _timed(stage.position_deg)
    assert isinstance(exc, DeviceTimeout) and isinstance(exc, ReliefscanError)
    assert took < 3 * T + SLACK
    text = str(exc)
    assert zaber.port in text and "get pos" in text and "3 attempts" in text


def test_zaber_opening_a_dead_port_fails_fast(zaber):
    zaber.silent = True
    exc, took = _timed(lambda: _zaber_stage(zaber, retries=0).open())
    assert isinstance(exc, DeviceTimeout) and took < T + SLACK


def test_zaber_one_garbled_reply_is_retried(zaber):
    with _zaber_stage(zaber) as stage:
        zaber.garble = 1
        assert stage.position_deg() == pytest.approx(0.0)


def test_zaber_persistently_garbled_replies_are_an_error(zaber):
    with _zaber_stage(zaber, retries=1) as stage:
        zaber.garble = 10
        exc, took = _timed(stage.position_deg)
    assert isinstance(exc, DeviceProtocolError) and took < 2 * T + SLACK
    assert "garbled" in str(exc) and "reply" in str(exc)


def test_zaber_moves_are_not_retried(zaber):
    with _zaber_stage(zaber) as stage:
        zaber.garble = 1
        pytest.raises(DeviceProtocolError, stage.move_to, 30.0)
    assert sum("move abs" in c for c in zaber.received) == 1


def test_zaber_stage_that_never_settles_times_out_and_is_stopped(zaber):
    with _zaber_stage(zaber) as stage:
        zaber.never_idle = True
        exc, took = _timed(lambda: stage.move_to(90.0))
    assert isinstance(exc, DeviceTimeout)
    assert MOVE_T <= took < MOVE_T + SLACK
    assert "still BUSY" in str(exc) and zaber.port in str(exc)
    assert zaber.received[-1].endswith("stop")


def test_zaber_disconnect_mid_move_is_reported(zaber):
    with _zaber_stage(zaber) as stage:
        zaber.disconnect_on_move = True
        exc, took = _timed(lambda: stage.move_to(90.0))
        assert isinstance(exc, DeviceDisconnected) and took < T + SLACK
        assert zaber.port in str(exc)
        # and every later call fails the same way, at once
        exc2, took2 = _timed(stage.position_deg)
        assert isinstance(exc2, DeviceDisconnected) and took2 < T + SLACK


def test_zaber_late_reply_to_a_timed_out_command_is_not_taken_for_the_next(zaber):
    with _zaber_stage(zaber, retries=0) as stage:
        stage.move_to(30.0)
        # a stale reply with another message id arrives before the real one
        zaber.send("@01 1 99 OK IDLE -- 12345\r\n")
        assert stage.position_deg() == pytest.approx(30.0)


# ----------------------------------------------------------------------------- GRBL


def test_grbl_status_parser():
    s = parse_status("<Idle|MPos:30.000,1.500,-2.000|FS:0,0>")
    assert (s.state, s.mpos) == ("Idle", (30.0, 1.5, -2.0))
    s = parse_status("<Run,MPos:5.000,0.000,0.000,WPos:4.000,0.000,0.000>")  # GRBL 0.9
    assert (s.state, s.mpos, s.wpos) == ("Run", (5.0, 0.0, 0.0), (4.0, 0.0, 0.0))
    s = parse_status("<Hold:0|WPos:1.000,2.000,3.000|WCO:1.000,0.000,0.000>")
    assert (s.state, s.wpos, s.wco) == ("Hold", (1.0, 2.0, 3.0), (1.0, 0.0, 0.0))
    for junk in ("<Flying|MPos:0,0,0>", "ok", "<Idle|MPos:0.000,0.0", ""):
        assert parse_status(junk) is None


def test_grbl_moves_homes_and_reads_machine_position(grbl):
    with _grbl_stage(grbl) as stage:
        assert stage.banner.startswith("Grbl 1.1")
        stage.home()
        stage.move_to(45.0)
        assert stage.position_deg() == pytest.approx(45.0)
        assert grbl.axes[0].current() == pytest.approx(45.0)
    assert "$H" in grbl.received and "G53 G0 X45.0000" in grbl.received


def test_grbl_error_replies_are_explained(grbl):
    with _grbl_stage(grbl) as stage:
        exc = pytest.raises(DeviceError, stage._send, "G99").value
        assert "error 20" in str(exc) and "unsupported" in str(exc) and "G99" in str(exc)


def test_grbl_alarm_at_open_is_an_error_unless_unlocking_is_allowed():
    with GrblEmulator(alarm=True) as emu:
        exc = pytest.raises(DeviceError, _grbl_stage(emu).open).value
        assert "Alarm" in str(exc) and "$X" in str(exc)
        with _grbl_stage(emu, unlock_on_open=True) as stage:
            stage.move_to(10.0)
        assert "$X" in emu.received


def test_grbl_silent_controller_times_out(grbl):
    with _grbl_stage(grbl, retries=1) as stage:
        grbl.silent = True
        exc, took = _timed(stage.position_deg)
    assert isinstance(exc, DeviceTimeout) and took < 2 * T + SLACK
    assert "status report" in str(exc) and grbl.port in str(exc)


def test_grbl_garbled_status_is_retried_then_an_error(grbl):
    with _grbl_stage(grbl, retries=1) as stage:
        grbl.garble = 1
        assert stage.position_deg() == pytest.approx(0.0)
        grbl.garble = 10
        exc, took = _timed(stage.position_deg)
    assert isinstance(exc, DeviceProtocolError) and took < 2 * T + SLACK


def test_grbl_never_idle_times_out_with_a_feed_hold(grbl):
    with _grbl_stage(grbl) as stage:
        grbl.never_idle = True
        exc, took = _timed(lambda: stage.move_to(90.0))
    assert isinstance(exc, DeviceTimeout) and MOVE_T <= took < MOVE_T + SLACK
    assert "state Run" in str(exc)


def test_grbl_disconnect_mid_move(grbl):
    with _grbl_stage(grbl) as stage:
        grbl.disconnect_on_move = True
        exc, took = _timed(lambda: stage.move_to(90.0))
    assert isinstance(exc, DeviceDisconnected) and took < T + SLACK


def test_missing_port_is_device_not_available(tmp_path):
    exc = pytest.raises(
        DeviceNotAvailable, ZaberRotationStage(str(tmp_path / "ttyNOPE"), steps_per_unit=1).open
    ).value
    assert "ttyNOPE" in str(exc)


# ----------------------------------------------------------------------------- the link


def test_serial_link_rejects_non_ascii_and_endless_lines():
    link = SerialLink("loop://", baudrate=10_000_000, device="loop", timeout_s=T).open()
    try:
        link.write(b"\xff\xfe\r\n")
        pytest.raises(DeviceProtocolError, link.read_line)
        link.write(b"x" * 3000)  # (loop:// holds 4 kB: feed it in two parts)
        exc, took = _timed(link.read_line)
        assert isinstance(exc, DeviceTimeout) and "partial" in str(exc) and took < T + SLACK
        link.write(b"x" * (MAX_LINE - 2000))
        exc, took = _timed(link.read_line)
        assert isinstance(exc, DeviceProtocolError) and "without a line end" in str(exc)
        link.discard_input()
        link.write(b"\r\n\r\nhello\r\n")
        assert link.read_line() == "hello"  # blank lines are skipped
    finally:
        link.close()


def test_device_errors_are_one_line_and_pickle():
    e = DeviceTimeout(
        "zaber stage",
        "no reply\nwithin 1 s",
        port="/dev/ttyUSB0",
        command="/1 1 get pos",
        reply=b"\x00junk",
    )
    text = str(e)
    assert "\n" not in text and "/dev/ttyUSB0" in text and "get pos" in text
    e2 = pickle.loads(pickle.dumps(e))
    assert type(e2) is DeviceTimeout and str(e2) == text


# ----------------------------------------------------------------------------- camera


def test_opencv_camera_reads_an_image_sequence_with_averaging(tmp_path):
    import cv2

    from acquisition.devices.opencv_camera import OpenCVCamera

    values = [10, 20, 31, 40]
    for i, v in enumerate(values):
        img = np.full((6, 8, 3), v, np.uint8)
        img[0, 0] = (v, v, v + 1) if i == 2 else (v, v, v)
        cv2.imwrite(str(tmp_path / f"img_{i:02d}.png"), img)
    cam = OpenCVCamera(str(tmp_path / "img_%02d.png"), flush_frames=0, timeout_s=5)
    with cam:  # the first frame is read at open to learn the size
        assert cam.shape == (6, 8) and cam.bit_depth == 8
        f = cam.capture(averaging=2)
        assert f.dtype == np.uint8 and f.shape == (6, 8)
        assert int(f[3, 3]) == round((20 + 31) / 2)  # frames 1 and 2
        exc = pytest.raises(DeviceError, cam.capture, 2).value  # the sequence ends
        assert "no frame" in str(exc)


def test_opencv_camera_not_found(tmp_path):
    from acquisition.devices.opencv_camera import OpenCVCamera

    cam = OpenCVCamera(str(tmp_path / "none_%02d.png"))
    exc = pytest.raises(DeviceNotAvailable, cam.open).value
    assert "cannot open" in str(exc)


def test_average_frames_rounds_and_checks_shapes():
    frames = iter([np.array([[1, 2]], np.uint16), np.array([[2, 5]], np.uint16)])
    out = average_frames(lambda: next(frames), 2, 12)
    assert out.dtype == np.uint16 and out.tolist() == [[2, 4]]  # rint: 1.5 → 2, 3.5 → 4
    frames = iter([np.zeros((2, 2)), np.zeros((3, 2))])
    pytest.raises(DeviceError, average_frames, lambda: next(frames), 2, 8)


# ----------------------------------------------------------------------------- projector


def test_pattern_image_fringes_have_the_requested_period_and_phase():
    img = pattern_image(Pattern("fringe", 1.6, np.pi / 2, 0.0), 64, 4, mm_per_pixel=0.1)
    assert img.shape == (4, 64, 3) and img.dtype == np.uint8
    line = img[0, :, 0].astype(float) / 255
    s = (np.arange(64) + 0.5) * 0.1
    np.testing.assert_allclose(
        line, 0.5 * (1 + np.cos(2 * np.pi * s / 1.6 + np.pi / 2)), atol=0.5 / 255 + 1e-9
    )
    assert (img[1] == img[0]).all() and (img[..., 1] == img[..., 0]).all()
    rows = pattern_image(
        Pattern("fringe", 1.6, 0.0),
        4,
        64,
        mm_per_pixel=0.1,
        fringe_axis="y",
        fringe_sign=-1,
        gamma=2.2,
    )
    assert (rows[:, 0] == rows[:, 3]).all() and rows[:, 0, 0].std() > 50


def test_pattern_image_solid_colors():
    assert pattern_image(Pattern("black"), 3, 2, mm_per_pixel=1).max() == 0
    assert pattern_image(Pattern("white"), 3, 2, mm_per_pixel=1).min() == 255
    g = pattern_image(Pattern("green"), 3, 2, mm_per_pixel=1)
    assert g[..., 1].min() == 255 and g[..., 0].max() == 0 and g[..., 2].max() == 0
    pytest.raises(ValueError, Pattern, "purple")
    pytest.raises(ValueError, Pattern, "fringe")  # no period


def test_projector_window_without_pygame_is_a_clear_error(monkeypatch):
    monkeypatch.setitem(sys.modules, "pygame", None)  # import pygame now fails, installed or not
    exc = pytest.raises(DeviceNotAvailable, WindowProjector().open).value
    assert "reliefscan[projector]" in str(exc)


def test_importing_the_devices_needs_no_hardware_library():
    code = (
        "import sys, acquisition.devices, acquisition.capture.rig, acquisition.capture.sequence;"
        "bad = [m for m in ('serial', 'pygame', 'gi') if m in sys.modules];"
        "sys.exit(3 if bad else 0)"
    )
    assert subprocess.run([sys.executable, "-c", code]).returncode == 0


# ----------------------------------------------------------------------------- simulated devices


def test_simulated_camera_renders_what_the_simulator_renders():
    from acquisition.devices.simulated import build_simulated
    from acquisition.simulator import quick_config

    setup = build_simulated(quick_config("flat", 0.5, n_azimuths=4))
    cam, proj, stage = setup.camera, setup.projector, setup.stage
    pytest.raises(DeviceError, cam.capture)  # nothing projected yet
    stage.move_to(90.0)
    proj.show_fringes(1.2, np.pi / 2, 90.0)
    key = ("fringe", 90.0, 1.2, 1, 0)
    got = cam.capture(key=key)
    want = setup.bench.scenes["object"].capture("fringe", 90.0, 1.2, np.pi / 2, frame_key=key)
    np.testing.assert_array_equal(got, want)
    setup.bench.set_scene("background")
    proj.show_white()
    bg = cam.capture(key=("background_white", 90.0, None, None, 0))
    np.testing.assert_array_equal(
        bg,
        setup.bench.scenes["background"].capture(
            "white", 90.0, frame_key=("background_white", 90.0, None, None, 0)
        ),
    )
    proj.show_fringes(1.2, 0.0, 180.0)  # made for another azimuth than the stage's
    assert "stage is at 90" in str(pytest.raises(DeviceError, cam.capture).value)
    pytest.raises(DeviceError, setup.bench.set_scene, "moon")


def test_simulated_camera_exposure_scales_the_signal():
    from acquisition.devices.simulated import build_simulated
    from acquisition.simulator import quick_config

    setup = build_simulated(
        quick_config(
            "flat",
            0.5,
            n_azimuths=4,
            noise_sigma=0.0,
            dark_level=0.0,
            dark_fixed_pattern=0.0,
            flicker=0.0,
        )
    )
    setup.projector.show_white()
    a = setup.camera.capture(key=("white", 0.0, None, None, 0)).astype(float)
    setup.camera.exposure_ms = 5.0
    b = setup.camera.capture(key=("white", 0.0, None, None, 0)).astype(float)
    np.testing.assert_allclose(b, a / 2, atol=1.0)


# ----------------------------------------------------------------------------- rig files

RIG_TOML = """
name = "bench rig"
[geometry]
pixel_pitch_mm = 0.0268
polar_angle_deg = 35.8
n_azimuths = 6
[background]
reflectance = 0.98
[calibration_object]
height_mm = 2.0
[camera]
driver = "opencv"
device = "{camera}"
flush_frames = 0
response = {{type = "gamma", gamma = 2.2}}
[projector]
driver = "window"
mm_per_pixel = 0.05
phase_increases = "away_from_light"
[stage]
driver = "zaber"
port = "{port}"
steps_per_degree = 1000
timeout_s = 0.2
[plan]
n_dark = 4
colors = false
[metadata]
operator = "A. Scribe"
"""


def test_rig_file_builds_the_named_drivers(tmp_path, zaber):
    from acquisition.capture.rig import open_rig
    from acquisition.devices.grbl import GrblLinearStage

    path = tmp_path / "rig.toml"
    path.write_text(
        RIG_TOML.format(camera=tmp_path / "img_%02d.png", port=zaber.port)
        + f'[elevation]\ndriver = "grbl"\nport = "{zaber.port}x"\n'
    )
    rig = open_rig(path, open_devices=False)  # no window, no camera opened
    assert rig.camera.driver == "opencv" and rig.projector.driver == "window"
    assert isinstance(rig.stage, ZaberRotationStage) and rig.stage.steps_per_unit == 1000
    assert isinstance(rig.elevation, GrblLinearStage) and rig.elevation.axis == "Z"
    assert rig.azimuths_deg == (0, 60, 120, 180, 240, 300)
    assert rig.background_reflectance == 0.98 and rig.calibration_height_mm == 2.0
    assert rig.phase_increases == "away_from_light" and rig.needs_operator
    assert rig.camera.response.kind == "gamma"
    assert rig.default_plan.n_dark == 4 and rig.metadata["operator"] == "A. Scribe"


def test_two_axes_on_one_port_share_the_link(tmp_path):
    from acquisition.capture.rig import open_rig

    path = tmp_path / "rig.toml"
    path.write_text(
        RIG_TOML.format(camera="x", port="/dev/ttyUSB7")
        + '[elevation]\ndriver = "zaber"\nport = "/dev/ttyUSB7"\ndevice = 2\n'
        "steps_per_mm = 100\n"
    )
    rig = open_rig(path, open_devices=False)
    assert rig.stage.link is rig.elevation.link and rig.elevation.device == 2


@pytest.mark.parametrize(
    "edit, message",
    [
        (
            lambda t: t.replace("steps_per_degree", "steps_per_degre"),
            "did you mean 'steps_per_degree'",
        ),
        (lambda t: t.replace('driver = "zaber"', 'driver = "acme"'), "expected 'zaber' or 'grbl'"),
        (lambda t: t.replace("[geometry]", "[geometry]\nfoo = 1"), "unknown key 'foo'"),
        (lambda t: t.replace("polar_angle_deg = 35.8", "polar_angle_deg = 95"), "0 < θ < 90"),
        (lambda t: t.replace("[projector]", "[projektor]"), "unknown key 'projektor'"),
        (lambda t: t.replace("n_dark = 4", "n_darks = 4"), "did you mean 'n_dark'"),
        (lambda t: t.replace("timeout_s = 0.2", 'timeout_s = "fast"'), "expected a float"),
        (lambda t: t + "[[", "invalid TOML"),
    ],
)
def test_rig_file_errors_name_the_key(tmp_path, edit, message):
    from acquisition.capture.rig import open_rig

    path = tmp_path / "rig.toml"
    path.write_text(edit(RIG_TOML.format(camera="x", port="/dev/null")))
    exc = pytest.raises(ReliefscanError, open_rig, path, open_devices=False).value
    assert message in str(exc) and str(path) in str(exc)


def test_missing_rig_file(tmp_path):
    from acquisition.capture.rig import open_rig

    exc = pytest.raises(RigConfigError, open_rig, tmp_path / "nope.toml").value
    assert "not found" in str(exc)


def test_sim_spec_parsing():
    from acquisition.capture.rig import open_rig, parse_sim_spec

    assert parse_sim_spec("sim:tablet,pitch=0.5,no_color,periods=2,seed=3,gamma=none") == {
        "target": "tablet",
        "pitch": 0.5,
        "no_color": True,
        "periods": 2,
        "seed": 3,
        "gamma": None,
    }
    for bad, message in [
        ("sim:", "sim:TARGET"),
        ("sim:flat,pich=0.5", "did you mean 'pitch'"),
        ("sim:moon", "unknown simulated target"),
    ]:
        assert message in str(pytest.raises(ReliefscanError, open_rig, bad).value)
    rig = open_rig("sim:flat,pitch=0.5,azimuths=4,no_fringes")
    assert rig.azimuths_deg == (0, 90, 180, 270) and not rig.needs_operator
    assert rig.default_plan.periods_mm == () and rig.default_plan.calibration_order == "azimuth"
