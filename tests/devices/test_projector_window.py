"""The projector window on a real X display (Xvfb): what it lights is what the scan asked for.

The window (pygame) draws each pattern full screen; the test grabs the X
server's screen with python-xlib — a separate client reading the server's
framebuffer, not the window's own copy — and compares every pixel with the
pattern computed here from its definition (ACQUISITION.md §9):

    I(s) = ½ (1 + cos(±2π s / p + φ)),  s = (pixel + ½) · mm_per_pixel,

driven at I^(1/γ) for a rig-file gamma, or at the inverse of a measured response
r(v) = v^γ (black level b: R = b + (1 − b) r) when one is configured, in 8 bits.
"""

from __future__ import annotations

import math
import os
import shutil
import subprocess
import time

import numpy as np
import pytest

from acquisition.devices.base import Pattern
from acquisition.devices.errors import DeviceError, DeviceNotAvailable

W, H = 200, 120


def _xvfb_reason() -> str | None:
    if shutil.which("Xvfb") is None:
        return "Xvfb is not installed (Debian/Ubuntu: apt install xvfb; .ci/run installs it)"
    for mod, what in (
        ("pygame", "pygame (pip install 'reliefscan[projector]')"),
        ("Xlib", "python-xlib (a test dependency)"),
    ):
        try:
            __import__(mod)
        except ImportError:
            return f"{what} is not installed"
    return None


@pytest.fixture(scope="module")
def xdisplay():
    """A private X server (Xvfb, 24-bit TrueColor, one W x H screen); its display name."""
    reason = _xvfb_reason()
    if reason:
        pytest.skip(reason)
    r, w = os.pipe()
    proc = subprocess.Popen(
        [
            "Xvfb",
            "-displayfd",
            str(w),
            "-screen",
            "0",
            f"{W}x{H}x24",
            "-nolisten",
            "tcp",
            "-noreset",
        ],
        pass_fds=(w,),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    os.close(w)
    try:
        number = b""
        deadline = time.monotonic() + 15
        while not number.endswith(b"\n") and time.monotonic() < deadline:
            chunk = os.read(r, 16)  # Xvfb writes the display number once it accepts clients
            if not chunk:
                break
            number += chunk
        if not number.strip():
            proc.kill()
            pytest.skip(f"Xvfb did not start: {proc.stderr.read().decode(errors='replace')}")
        name = f":{number.decode().strip()}"
        old = os.environ.get("DISPLAY")
        os.environ["DISPLAY"] = name
        yield name
    finally:
        os.close(r)
        proc.terminate()
        proc.wait(timeout=10)
        if proc.stderr:
            proc.stderr.close()
    if old is None:
        os.environ.pop("DISPLAY", None)
    else:
        os.environ["DISPLAY"] = old


def grab_screen(display_name: str) -> np.ndarray:
    """The X screen's pixels as (H, W, 3) uint8 RGB, read by a separate X client."""
    from Xlib import X
    from Xlib import display as xdisplay

    d = xdisplay.Display(display_name)
    try:
        scr = d.screen()
        geo = scr.root.get_geometry()
        reply = scr.root.get_image(0, 0, geo.width, geo.height, X.ZPixmap, 0xFFFFFFFF)
        visual = next(
            v
            for depth in scr.allowed_depths
            for v in depth.visuals
            if v.visual_id == scr.root_visual
        )
        fmt = next(f for f in d.display.info.pixmap_formats if f.depth == reply.depth)
        assert fmt.bits_per_pixel == 32, "the test reads 32-bit pixels"
        order = "<" if d.display.info.image_byte_order == X.LSBFirst else ">"
        px = np.frombuffer(reply.data, order + "u4").reshape(geo.height, geo.width)

        def channel(mask):
            shift = (mask & -mask).bit_length() - 1
            return ((px & mask) >> shift).astype(np.uint8)

        return np.stack(
            [channel(visual.red_mask), channel(visual.green_mask), channel(visual.blue_mask)],
            axis=-1,
        )
    finally:
        d.close()


def fringe_levels(
    n: int, period_mm: float, phase: float, mm_per_pixel: float, sign: int = 1, drive=lambda t: t
) -> np.ndarray:
    """8-bit levels along the fringe axis, from the pattern's definition."""
    s = (np.arange(n) + 0.5) * mm_per_pixel
    t = 0.5 * (1.0 + np.cos(sign * 2.0 * math.pi * s / period_mm + phase))
    return 255.0 * drive(t)


@pytest.fixture
def projector(xdisplay):
    from acquisition.devices.projector_window import WindowProjector

    opened = []

    def make(**kw):
        kw.setdefault("settle_s", 0.0)
        p = WindowProjector(display=0, **kw).open()
        opened.append(p)
        return p

    yield make
    for p in opened:
        p.close()


def _max_error(grabbed: np.ndarray, want: np.ndarray) -> float:
    return float(np.abs(grabbed.astype(np.float64) - want).max())


def test_window_lights_exactly_the_requested_patterns(xdisplay, projector):
    p = projector(mm_per_pixel=0.05)
    assert p.size == (W, H)
    for pattern, rgb in (
        (Pattern("white"), (255, 255, 255)),
        (Pattern("black"), (0, 0, 0)),
        (Pattern("red"), (255, 0, 0)),
        (Pattern("green"), (0, 255, 0)),
        (Pattern("blue"), (0, 0, 255)),
        (Pattern("gray", level=0.5), (128, 128, 128)),
    ):
        p.show(pattern)
        screen = grab_screen(xdisplay)
        assert screen.shape == (H, W, 3)
        assert _max_error(screen, np.array(rgb, float)) <= 1.0, pattern.describe()
    # fringes: period 1.3 mm = 26 projector pixels, phase 0.7 rad, varying along x
    p.show(Pattern("fringe", 1.3, 0.7, 0.0))
    screen = grab_screen(xdisplay)
    want = fringe_levels(W, 1.3, 0.7, 0.05)[None, :, None]
    err = _max_error(screen, want)
    assert err <= 1.0, f"fringes off by {err} levels"
    assert err <= 0.5 + 1e-9  # in fact exactly the nearest 8-bit level
    # and the phase moves the fringes: a quarter period shifts them by 6.5 pixels
    p.show(Pattern("fringe", 1.3, 0.7 + math.pi / 2, 0.0))
    shifted = grab_screen(xdisplay)
    assert (
        _max_error(shifted, fringe_levels(W, 1.3, 0.7 + math.pi / 2, 0.05)[None, :, None])
        <= 0.5 + 1e-9
    )
    assert _max_error(shifted, want) > 100  # not the same image


def test_fringes_along_y_with_the_other_sign(xdisplay, projector):
    p = projector(mm_per_pixel=0.08, fringe_axis="y", fringe_sign=-1)
    p.show(Pattern("fringe", 2.4, -1.1))
    want = fringe_levels(H, 2.4, -1.1, 0.08, sign=-1)[:, None, None]
    assert _max_error(grab_screen(xdisplay), want) <= 0.5 + 1e-9


def test_window_lights_the_precompensated_fringes(xdisplay, projector):
    from acquisition.scan.projector_response import ProjectorResponse

    # the rig file's gamma: drive t^(1/γ)
    p = projector(mm_per_pixel=0.05, gamma=2.2)
    p.show(Pattern("fringe", 1.0, 0.3))
    want = fringe_levels(W, 1.0, 0.3, 0.05, drive=lambda t: t ** (1 / 2.2))
    assert _max_error(grab_screen(xdisplay), want[None, :, None]) <= 1.0
    # a measured response (gamma 1.8, black level 2 %) replaces it: the drive inverts
    # r(v) = (R(v) - R(0)) / (R(1) - R(0)) = v^1.8, so v = t^(1/1.8) whatever the black level
    p.precompensate(ProjectorResponse("gamma", 1.8, 0.02))
    p.show(Pattern("fringe", 1.0, 0.3))
    screen = grab_screen(xdisplay)
    want = fringe_levels(W, 1.0, 0.3, 0.05, drive=lambda t: t ** (1 / 1.8))
    assert _max_error(screen, want[None, :, None]) <= 1.0
    # what the projector then casts, through its response, is the sinusoid (to 8-bit steps)
    cast = ProjectorResponse("gamma", 1.8, 0.02).irradiance(screen[0, :, 0] / 255.0)
    t = fringe_levels(W, 1.0, 0.3, 0.05) / 255.0
    assert np.abs((cast - 0.02) / 0.98 - t).max() < 0.02
    # white, black and the colours are never pre-compensated
    p.show(Pattern("white"))
    assert grab_screen(xdisplay).min() == 255
    assert p.describe()["precompensation"] == {"type": "gamma", "gamma": 1.8, "black_level": 0.02}


def test_self_check_reads_back_the_framebuffer_and_catches_a_stray_pixel(xdisplay, projector):
    p = projector(mm_per_pixel=0.05)
    p.show(Pattern("fringe", 0.9, 0.0))
    report = p.self_check()
    assert len(report) == 7 and all(n == W * H for n in report.values())
    assert p.pattern == Pattern("fringe", 0.9, 0.0)  # shown again after the check
    np.testing.assert_array_equal(p.framebuffer(), p.image)
    np.testing.assert_array_equal(grab_screen(xdisplay), p.image)
    p._screen.set_at((3, 4), (1, 2, 3))  # another hand draws into the window
    with pytest.raises(
        DeviceError,
        match=r"does not hold the fringes .*1 of 24000 pixels "
        r"differ",
    ):
        p.check_framebuffer()


def test_window_errors_name_the_display(xdisplay):
    from acquisition.devices.projector_window import WindowProjector

    with pytest.raises(
        DeviceNotAvailable,
        match=r"there is no display 2; the displays are "
        rf"0: {W}x{H}",
    ):
        WindowProjector(display=2).open()
    with pytest.raises(
        DeviceNotAvailable,
        match=rf"display 0 is {W}x{H}, the rig file asks "
        r"for 1920x1080: set the projector's "
        r"resolution",
    ):
        WindowProjector(display=0, size=(1920, 1080)).open()
    p = WindowProjector(display=0, size=(80, 50), windowed=True, settle_s=0).open()
    try:
        assert p.size == (80, 50) and p.framebuffer().shape == (50, 80, 3)
    finally:
        p.close()


def test_devices_lists_the_display(xdisplay):
    from acquisition.devices.discovery import list_displays

    sec = list_displays()
    assert sec["available"] and sec["devices"] == [{"index": 0, "width": W, "height": H}]
    assert sec["driver"] == "x11"
