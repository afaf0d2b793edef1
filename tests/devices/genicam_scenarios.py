"""GenICam scenarios against Aravis's fake GigE Vision camera, run in a private network namespace.

``tests/devices/test_genicam.py`` runs this file as a child process under ``unshare
--net`` (a network namespace with nothing but its own loopback): the fake
camera listens on that 127.0.0.1, GigE Vision discovery broadcasts reach no
real network, and a test run beside it (another checkout's) cannot meet this
one's camera.  Each scenario writes what happened (timings, errors, results)
to ``OUT/results.json``; the scans it takes stay under ``OUT`` for the parent
test to validate and check pixel by pixel.

    python tests/devices/genicam_scenarios.py OUT
"""

from __future__ import annotations

import fcntl
import json
import socket
import struct
import subprocess
import sys
import time
import traceback
from pathlib import Path

SIOCGIFFLAGS, SIOCSIFFLAGS, IFF_UP = 0x8913, 0x8914, 0x1


def loopback_up() -> None:
    """Bring up ``lo`` (a new network namespace starts with it down)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        req = struct.pack("16sH14x", b"lo", 0)
        flags = struct.unpack("16sH", fcntl.ioctl(s, SIOCGIFFLAGS, req)[:18])[1]
        fcntl.ioctl(s, SIOCSIFFLAGS, struct.pack("16sH14x", b"lo", flags | IFF_UP))


def rig_toml(
    pixel_format: str, *, width=64, height=48, timeout_s=1.0, retries=2, plan: str = ""
) -> str:
    return f'''name = "fake GigE camera, simulated projector and stage"

[geometry]
pixel_pitch_mm = 0.1
polar_angle_deg = 35.8
azimuths_deg = [0, 120, 240]

[background]
reflectance = 0.98

[calibration_object]
height_mm = 2.0

[camera]
driver = "genicam"
device = "127.0.0.1"
pixel_format = "{pixel_format}"
width = {width}
height = {height}
exposure_ms = 10
gain = 0
trigger = "software"
buffers = 4
timeout_s = {timeout_s}
retries = {retries}

[projector]
driver = "simulated"

[stage]
driver = "simulated"

[plan]
n_dark = 2
{plan}
'''


class Prompts:
    """The operator: records each scene change (nothing to swap under a fake camera)."""

    def __init__(self):
        self.scenes: list[str] = []

    def __call__(self, scene: str, message: str) -> None:
        self.scenes.append(scene)


def scan(out: Path, name: str, pixel_format: str, serial: str, plan: str = "") -> dict:
    from acquisition.capture.rig import open_rig
    from acquisition.capture.run import run_scan
    from tests.emulators import FakeGigECamera

    rig_file = out / f"{name}.toml"
    rig_file.write_text(rig_toml(pixel_format, plan=plan), "utf-8")
    prompts = Prompts()
    with FakeGigECamera(serial=serial):
        t = time.perf_counter()
        with open_rig(rig_file) as rig:
            r = run_scan(
                rig, None, out / name, operator=prompts, fsync=False, metadata={"object": name}
            )
        return {
            "frames": r.total,
            "captured": r.captured,
            "seconds": time.perf_counter() - t,
            "scenes": prompts.scenes,
            "folder": str(out / name),
        }


def kill_and_resume(out: Path) -> dict:
    from acquisition.capture.rig import open_rig
    from acquisition.capture.run import ScanInterrupted, run_scan
    from tests.emulators import FakeGigECamera

    name = "scan_killed"
    rig_file = out / f"{name}.toml"
    rig_file.write_text(
        rig_toml(
            "Mono8",
            timeout_s=1.0,
            retries=2,
            plan="colors = false\nperiods_mm = [2.0]\ncalibration_plate = false",
        ),
        "utf-8",
    )
    folder = out / name
    res: dict = {"folder": str(folder), "timeout_s": 1.0, "kill_after": 9}
    first = FakeGigECamera(serial="KILLED")
    first.start()
    t_kill = {}

    def progress(done, total, capture):
        res["total"] = total
        if done == res["kill_after"]:
            first.kill()
            t_kill["t"] = time.perf_counter()

    try:
        rig = open_rig(rig_file)
        try:
            run_scan(rig, None, folder, operator=Prompts(), fsync=False, progress=progress)
            res["interrupted"] = False
        except ScanInterrupted as exc:
            res.update(
                interrupted=True,
                error=str(exc),
                kept=exc.frames_kept,
                cause=type(exc.__cause__).__name__,
                seconds_to_error=time.perf_counter() - t_kill["t"],
            )
        t = time.perf_counter()
        rig.close()
        res["close_seconds"] = time.perf_counter() - t
    finally:
        first.stop()
    with FakeGigECamera(serial="RESUMED"):
        with open_rig(rig_file) as rig:
            r = run_scan(rig, None, folder, resume=True, operator=Prompts(), fsync=False)
        res.update(resumed_total=r.total, restored=r.restored, captured=r.captured)
    return res


def lost_packets(out: Path) -> dict:
    """Every image packet lost: the capture fails after 1 + retries attempts.  A tenth of
    them lost: every frame still arrives whole, after retries."""
    import numpy as np

    from acquisition.devices.genicam import GenICamCamera
    from tests.emulators import FakeGigECamera

    res: dict = {}
    with FakeGigECamera(serial="LOSTALL", lost_packets_per_thousand=1000):
        cam = GenICamCamera(
            "127.0.0.1", pixel_format="Mono8", width=16, height=16, timeout_s=0.3, retries=2
        ).open()
        res["all_lost"] = _device_error(cam.capture)
        if res["all_lost"]["raised"]:
            res["all_lost"]["attempts_failed"] = cam.attempts_failed
        cam.close()
    with FakeGigECamera(serial="LOSTSOME", lost_packets_per_thousand=100):
        cam = GenICamCamera(
            "127.0.0.1", pixel_format="Mono8", width=16, height=16, timeout_s=0.5, retries=12
        ).open()
        frames = [cam.capture() for _ in range(12)]
        np.save(out / "lost_some.npy", np.stack(frames))
        res["some_lost"] = {"frames": len(frames), "attempts_failed": cam.attempts_failed}
        cam.close()
    return res


def _device_error(call, *, timed: bool = True) -> dict:
    """Call ``call()`` and say whether it raised a DeviceError.

    Parameters
    ----------
    call : callable
        What to try, with no arguments.
    timed : bool
        Also record the seconds until the error.

    Returns
    -------
    dict
        ``{"raised": False}``, or ``raised`` True with the error's ``type`` and message
        (``error``) and, when ``timed``, ``seconds``.
    """
    from acquisition.devices.errors import DeviceError

    t = time.perf_counter()
    try:
        call()
    except DeviceError as exc:
        res = {"raised": True, "type": type(exc).__name__, "error": str(exc)}
        if timed:
            res["seconds"] = time.perf_counter() - t
        return res
    return {"raised": False}


def open_errors(out: Path) -> dict:
    from acquisition.devices.genicam import GenICamCamera
    from tests.emulators import FakeGigECamera

    res = {}
    with FakeGigECamera(serial="FORMATS"):
        for key, kw in (
            ("mono12", {"pixel_format": "Mono12"}),
            ("exposure", {"pixel_format": "Mono8", "exposure_ms": 1e6}),
        ):
            cam = GenICamCamera("127.0.0.1", timeout_s=1.0, **kw)
            res[key] = _device_error(lambda cam=cam: cam.open().close(), timed=False)
    cam = GenICamCamera("127.0.0.9", pixel_format="Mono8", timeout_s=1.0)
    res["absent"] = _device_error(cam.open)
    return res


def devices(out: Path) -> dict:
    from tests.emulators import FakeGigECamera

    with FakeGigECamera(serial="LISTED"):
        p = subprocess.run(
            [sys.executable, "-m", "scripts.cli", "devices", "--only", "genicam,serial", "--json"],
            capture_output=True,
            text=True,
            timeout=60,
        )
    return {
        "rc": p.returncode,
        "report": json.loads(p.stdout) if p.returncode == 0 else None,
        "stderr": p.stderr[-2000:],
    }


SCENARIOS = {
    # every light and session; the fake camera answers a trigger on its 25 Hz clock
    "scan_mono8": lambda out: scan(
        out, "scan_mono8", "Mono8", "MONO8", plan="colors = false\nperiods_mm = [2.0]"
    ),
    # 16 bits, two exposures averaged into each frame; no fringes (a shorter scan)
    "scan_mono16": lambda out: scan(
        out,
        "scan_mono16",
        "Mono16",
        "MONO16",
        plan="averaging = 2\ncolors = false\nperiods_mm = []",
    ),
    "kill_and_resume": kill_and_resume,
    "lost_packets": lost_packets,
    "open_errors": open_errors,
    "devices": devices,
}


def main(argv) -> int:
    out = Path(argv[1])
    out.mkdir(parents=True, exist_ok=True)
    loopback_up()
    results = {}
    for name, fn in SCENARIOS.items():
        t = time.perf_counter()
        try:
            results[name] = {"ok": True, **fn(out)}
        except BaseException as exc:  # reported to the parent test, which fails on it
            results[name] = {
                "ok": False,
                "error": f"{type(exc).__name__}: {exc}",
                "traceback": traceback.format_exc(),
            }
        results[name]["scenario_seconds"] = time.perf_counter() - t
    (out / "results.json").write_text(json.dumps(results, indent=2, default=str), "utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
