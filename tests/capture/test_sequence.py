"""Scan plans, the capture sequence, scripted scans and resuming interrupted ones.

The simulated rig must reproduce ``reliefscan simulate`` bit for bit, and a scan interrupted
anywhere (a device fault, Ctrl-C, kill -9, a pulled stage cable) must finish with resume
into exactly the scan an uninterrupted run writes: no frame lost, none duplicated."""

import copy
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from acquisition.capture.journal import LOG_NAME, ResumeError
from acquisition.capture.plan import Plan
from acquisition.capture.rig import Rig, open_rig
from acquisition.capture.run import ScanInterrupted, run_scan
from acquisition.devices import DeviceDisconnected, DeviceProtocolError, DeviceTimeout
from acquisition.errors import ReliefscanError, ScanFormatError
from acquisition.scan import PARTIAL_NAME, load_scan
from tests.sim_rig import assert_same_frames, simulate_and_scan

ROOT = Path(__file__).resolve().parents[2]
# 4 darks, 4 azimuths, 2 periods, no color: 108 frames of 56 x 40 px
SPEC = "sim:tablet,pitch=0.5,no_color,periods=2,azimuths=4,dark=4"
META = {"date": "2000-01-01"}
TOTAL = 4 + 4 * (1 + 8) + 4 * (1 + 8 + 8)


def _scan(folder, spec=SPEC, plan=None, **kw):
    kw.setdefault("metadata", META)
    with open_rig(spec) as rig:
        return run_scan(rig, plan, folder, **kw)


def _strip_rig(manifest):
    m = copy.deepcopy(manifest)
    m.get("metadata", {}).get("acquisition", {}).pop("rig", None)
    return m


def assert_same_scan(a, b, *, ignore_rig=False, ignore_metadata=False):
    """Same manifest (optionally but the rig's description) and the same pixels, frame by frame."""
    A, B = load_scan(a), load_scan(b)
    ma, mb = A.manifest, B.manifest
    if ignore_metadata:
        ma, mb = dict(ma, metadata={}), dict(mb, metadata={})
    elif ignore_rig:
        ma, mb = _strip_rig(ma), _strip_rig(mb)
    assert ma == mb
    assert len(A.frames) == len(B.frames)
    for fa, fb in zip(A.frames, B.frames):
        assert fa.file == fb.file
        np.testing.assert_array_equal(A.read(fa), B.read(fb), err_msg=fa.file)


def _journal(folder) -> dict:
    return json.loads((Path(folder) / PARTIAL_NAME).read_text())


def _interrupt_at(folder, done: int) -> None:
    """A scan of SPEC into ``folder``, stopped by Ctrl-C once ``done`` frames are captured."""

    def progress(d, total, cap):
        if d == done:
            raise KeyboardInterrupt

    pytest.raises(KeyboardInterrupt, _scan, folder, progress=progress)


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """An uninterrupted scan of SPEC."""
    folder = tmp_path_factory.mktemp("reference") / "scan"
    r = _scan(folder)
    assert (r.total, r.captured, r.restored) == (TOTAL, TOTAL, 0)
    return folder


# ----------------------------------------------------------------------------- equal to simulate


@pytest.mark.slow
def test_cli_scan_of_the_simulated_rig_equals_reliefscan_simulate(tmp_path):
    A, B = simulate_and_scan(
        tmp_path,
        "tablet",
        ["--pitch", "0.5", "--azimuths", "4", "--no-color"],
        "sim:tablet,pitch=0.5,azimuths=4,no_color",
    )
    for k in ("geometry", "camera", "background", "fringes", "calibration_object"):
        assert A.manifest[k] == B.manifest[k]
    assert B.metadata["object"] == "simulated tablet"
    assert B.metadata["acquisition"]["plan"]["calibration_order"] == "azimuth"


@pytest.mark.slow
def test_python_api_with_colors_equals_simulate(tmp_path):
    from acquisition.simulator import quick_config, simulate

    simulate(tmp_path / "sim", quick_config("flat", 0.5, n_azimuths=4, n_periods=2, n_dark=3))
    _scan(tmp_path / "scan", "sim:flat,pitch=0.5,azimuths=4,periods=2,dark=3")
    _, B = assert_same_frames(tmp_path / "sim", tmp_path / "scan")
    assert B.has("background_red")


@pytest.mark.slow
def test_exposures_and_averaging_reach_the_camera_and_the_manifest(tmp_path, reference):
    plan = Plan(exposure_ms={"white": 5.0, "default": 10.0}, averaging=3)
    _scan(tmp_path / "scan", plan=plan)
    A, B = load_scan(reference), load_scan(tmp_path / "scan")
    assert B.camera.exposures_averaged == 3
    wa = A.read(A.select("white", 90.0)[0]).astype(float)
    wb = B.read(B.select("white", 90.0)[0]).astype(float)
    dark = A.read(A.select("dark")[0]).astype(float)
    assert np.median((wb - dark) / np.maximum(wa - dark, 1)) == pytest.approx(0.5, rel=0.05)
    fa = A.read(A.select("fringe", 90.0)[0]).astype(float)
    fb = B.read(B.select("fringe", 90.0)[0]).astype(float)
    assert np.median(fb / np.maximum(fa, 1)) == pytest.approx(1.0, rel=0.05)


# ----------------------------------------------------------------------------- interruptions


def _faulty_camera(rig, at: int, exc: Exception):
    real = rig.camera.capture
    calls = {"n": 0}

    def capture(*a, **k):
        calls["n"] += 1
        if calls["n"] == at:
            raise exc
        return real(*a, **k)

    rig.camera.capture = capture


@pytest.mark.slow
def test_device_fault_mid_scan_then_resume_equals_an_uninterrupted_scan(tmp_path, reference):
    out = tmp_path / "scan"
    with open_rig(SPEC) as rig:
        _faulty_camera(
            rig, 40, DeviceTimeout("simulated camera", "no frame within 5 s", port="cam0")
        )
        exc = pytest.raises(ScanInterrupted, run_scan, rig, None, out, metadata=META).value
    assert exc.frames_kept == 39 and exc.total == TOTAL
    assert isinstance(exc.__cause__, DeviceTimeout) and "cam0" in str(exc)
    assert "resume" in str(exc) and isinstance(exc, ReliefscanError)
    assert len(_journal(out)["frames"]) == 39
    pytest.raises(ScanFormatError, load_scan, out)  # incomplete: scan.json.partial only
    pytest.raises(ResumeError, _scan, out)  # not without resume

    # a second fault during the resumed run, then the rest
    with open_rig(SPEC) as rig:
        _faulty_camera(rig, 25, DeviceDisconnected("simulated camera", "cable", port="cam0"))
        exc = pytest.raises(ScanInterrupted, run_scan, rig, None, out, resume=True).value
    assert exc.frames_kept == 39 + 24
    r = _scan(out, resume=True, metadata=None)
    assert (r.restored, r.captured, r.total) == (63, TOTAL - 63, TOTAL)
    assert_same_scan(out, reference)
    assert not (out / PARTIAL_NAME).exists()
    events = [json.loads(line)["event"] for line in (out / LOG_NAME).read_text().splitlines()]
    assert events.count("resume") == 2 and events[-1] == "complete"


@pytest.mark.slow
def test_ctrl_c_mid_scan_then_resume(tmp_path, reference):
    out = tmp_path / "scan"
    _interrupt_at(out, 70)
    assert len(_journal(out)["frames"]) == 70
    seen = []
    r = _scan(out, resume=True, progress=lambda d, n, c: seen.append(d))
    assert r.restored == 70 and seen[0] == 70 and seen[-1] == TOTAL
    assert_same_scan(out, reference)


@pytest.mark.slow
def test_resume_recaptures_a_damaged_frame_and_cleans_temporaries(tmp_path, reference):
    out = tmp_path / "scan"
    _interrupt_at(out, 50)
    entries = _journal(out)["frames"]
    damaged = out / entries[30]["file"]
    damaged.write_bytes(damaged.read_bytes()[:100])  # truncated
    stale = out / "frames" / ".a090_fringe_p1.200_s1.tmp-0123456789ab.png"
    stale.write_bytes(b"half a frame")  # left by a write killed mid-way
    r = _scan(out, resume=True)
    assert r.restored == 30 and r.captured == TOTAL - 30
    assert not stale.exists()
    assert_same_scan(out, reference)
    events = [json.loads(line) for line in (out / LOG_NAME).read_text().splitlines()]
    (resume,) = [e for e in events if e["event"] == "resume"]
    assert resume["kept"] == 30 and resume["journaled"] == 50
    assert resume["dropped"].startswith(f"frame 30: {entries[30]['file']}")


@pytest.mark.slow
def test_resume_refuses_another_plan_or_rig(tmp_path):
    out = tmp_path / "scan"
    _interrupt_at(out, 20)
    exc = pytest.raises(ResumeError, _scan, out, plan=Plan(n_dark=5), resume=True).value
    assert "n_dark" in str(exc)
    exc = pytest.raises(
        ResumeError, _scan, out, spec=SPEC.replace("pitch=0.5", "pitch=0.6"), resume=True
    ).value
    assert "geometry" in str(exc)
    assert len(_journal(out)["frames"]) == 20  # untouched
    r = _scan(out, overwrite=True)  # starting over is allowed
    assert (r.restored, r.captured) == (0, TOTAL) and load_scan(out)


@pytest.mark.slow
def test_resume_of_a_complete_scan_does_nothing(tmp_path, reference):
    out = tmp_path / "scan"
    _scan(out)
    before = (out / "scan.json").stat().st_mtime_ns
    r = _scan(out, resume=True)
    assert r.already_complete and r.captured == 0
    assert (out / "scan.json").stat().st_mtime_ns == before
    pytest.raises(ResumeError, _scan, out)  # neither overwrite nor resume


@pytest.mark.slow
def test_sigkill_mid_scan_then_resume(tmp_path, reference):
    out = tmp_path / "scan"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    cmd = [
        sys.executable,
        "-m",
        "scripts.cli_scan",
        "--rig",
        SPEC + ",delay=0.05",
        str(out),
        "-q",
        "--meta",
        "date=2000-01-01",
    ]
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 120
        n = 0
        while time.monotonic() < deadline and proc.poll() is None:
            try:
                n = len(_journal(out)["frames"])
            except (FileNotFoundError, json.JSONDecodeError):
                n = 0
            if n >= 25:
                break
            time.sleep(0.02)
        assert proc.poll() is None, proc.communicate()[1].decode()[-2000:]
        proc.send_signal(signal.SIGKILL)
        assert proc.wait(timeout=30) == -signal.SIGKILL
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    kept = len(_journal(out)["frames"])
    assert 25 <= kept < TOTAL
    r = _scan(out, resume=True)
    assert r.restored == kept and r.restored + r.captured == TOTAL
    assert_same_scan(out, reference, ignore_rig=True)


# ----------------------------------------------------------------------------- a real stage driver

STAGE_RIG = """
[simulator]
target = "tablet"
pitch = 0.5
no_color = true
periods = 2
azimuths = 4
dark = 4
[stage]
driver = "zaber"
port = "{port}"
steps_per_degree = 1000
timeout_s = 0.2
move_timeout_s = 1.0
poll_s = 0.01
retries = 1
"""


@pytest.mark.slow
@pytest.mark.parametrize(
    "fault, value",
    [("disconnect_on_move", True), ("never_idle", True), ("silent", True), ("garble", 10**6)],
)
def test_stage_fault_over_serial_then_resume(tmp_path, reference, fault, value):
    pytest.importorskip("serial")
    from tests.emulators import ZaberEmulator

    out, rig_file = tmp_path / "scan", tmp_path / "rig.toml"

    def progress(done, total, cap):
        if done == 30:  # mid-way through the second azimuth's object frames
            setattr(emu, fault, value)

    with ZaberEmulator(move_s=0.02) as emu:
        rig_file.write_text(STAGE_RIG.format(port=emu.port))
        with open_rig(rig_file) as rig:
            assert rig.stage.driver == "zaber" and not rig.needs_operator
            t = time.monotonic()
            exc = pytest.raises(
                ScanInterrupted, run_scan, rig, None, out, metadata=META, progress=progress
            ).value
            took = time.monotonic() - t
    cause = {
        "disconnect_on_move": DeviceDisconnected,
        "never_idle": DeviceTimeout,
        "silent": DeviceTimeout,
        "garble": DeviceProtocolError,
    }[fault]
    assert isinstance(exc.__cause__, cause), repr(exc.__cause__)
    assert "zaber" in str(exc) and "/dev/" in str(exc) and took < 30
    # a silent or garbling stage fails at once (the simulated camera asks it where it is for
    # every frame); the others on the move to the fourth azimuth
    assert exc.frames_kept == (30 if fault in ("silent", "garble") else 4 + 9 * 3)
    with ZaberEmulator(move_s=0.02) as emu:  # the stage reconnected (a new port name)
        rig_file.write_text(STAGE_RIG.format(port=emu.port))
        with open_rig(rig_file) as rig:
            r = run_scan(rig, None, out, resume=True)
    assert r.restored == exc.frames_kept
    assert_same_scan(out, reference, ignore_rig=True)


# ----------------------------------------------------------------------------- operator prompts


def _operated_rig():
    """The simulated devices as a 'real' rig: a person (the callback) swaps the scenes."""
    sim = open_rig(SPEC, open_devices=False)
    rig = Rig(
        camera=sim.camera,
        projector=sim.projector,
        stage=sim.stage,
        pixel_pitch_mm=sim.pixel_pitch_mm,
        polar_angle_deg=sim.polar_angle_deg,
        azimuths_deg=sim.azimuths_deg,
        background_reflectance=sim.background_reflectance,
        calibration_height_mm=sim.calibration_height_mm,
        source="operated",
        default_plan=sim.default_plan,
    )
    return rig, sim.bench


@pytest.mark.slow
def test_a_real_rig_asks_the_operator_to_swap_scenes(tmp_path, reference, monkeypatch):
    rig, bench = _operated_rig()
    assert rig.needs_operator
    prompts = []

    def operator(scene, message):
        prompts.append((scene, message))
        bench.set_scene(scene)  # what the person does

    plan = Plan(calibration_order="scene", cap_lens_for_darks=True)
    with rig:
        run_scan(rig, plan, tmp_path / "scan", operator=operator, metadata=META)
    assert [s for s, _ in prompts] == ["lens_capped", "object", "background", "calibration"]
    assert "Cap the camera lens" in prompts[0][1]
    # the same frames as the simulated rig's scan, in another order
    A, B = load_scan(reference), load_scan(tmp_path / "scan")
    fa, fb = {f.file: f for f in A.frames}, {f.file: f for f in B.frames}
    assert fa.keys() == fb.keys()
    for name in fa:
        np.testing.assert_array_equal(A.read(fa[name]), B.read(fb[name]), err_msg=name)

    monkeypatch.setattr(sys, "stdin", open(os.devnull))
    exc = pytest.raises(ReliefscanError, run_scan, rig, plan, tmp_path / "other").value
    assert "operator" in str(exc) and not (tmp_path / "other").exists()


@pytest.mark.slow
def test_resuming_a_real_rig_asks_to_check_the_scene_first(tmp_path):
    rig, bench = _operated_rig()
    prompts = []

    def operator(scene, message):
        prompts.append((scene, message))
        bench.set_scene(scene)

    with rig:
        _faulty_camera(rig, 50, DeviceTimeout("camera", "stuck"))
        pytest.raises(ScanInterrupted, run_scan, rig, None, tmp_path / "scan", operator=operator)
    prompts.clear()
    rig, bench = _operated_rig()
    with rig:
        run_scan(rig, None, tmp_path / "scan", operator=operator, resume=True)
    # frame 49 (the 50th) is the first calibration-plate frame at azimuth 0
    assert prompts[0][0] == "calibration" and prompts[0][1].startswith("Resuming")
    assert load_scan(tmp_path / "scan")
