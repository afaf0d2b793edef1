"""A projector driven as a full-screen window (pygame, an optional extra).

The projector is a second display; this driver opens a borderless full-screen
window on it and draws each pattern.  pygame is imported only when the window
opens, so a headless install (and the tests) never need it; install it with
``pip install 'reliefscan[projector]'``.

The pattern images are computed by :func:`pattern_image`, a plain numpy
function that needs no display.

Fringe geometry.  The rig file gives ``mm_per_pixel``, the size on the
reference plane of one projector pixel along ``fringe_axis`` (``"x"`` = the
projector image's columns, ``"y"`` = its rows), measured once (project fringes
of a known period in pixels and measure their period on the camera image,
in mm).  A period of p mm is then p / mm_per_pixel projector pixels.  Whether
the phase then increases toward the light or away from it depends on how the
projector is mounted: set ``fringe_sign`` (+1/−1) and record the outcome as
``phase_increases`` (SCAN_FORMAT.md §6); a scan of a tilted plane shows which.

Projector response.  Fringes must be sinusoidal in *irradiance*; a projector
maps pixel values through its own response, so the intensities are pre-compensated.
With a measured response (``reliefscan calibrate-projector``, then
:meth:`~.base.Projector.precompensate` — the plan's ``projector_calibration`` does it)
the drive level is its inverse, v = r⁻¹(I) in the projector's 8-bit levels
(:meth:`~acquisition.scan.ProjectorResponse.drive`); otherwise the rig file's
``gamma`` gives v = I^(1/gamma) (``gamma = 1`` for a linear projector).  ``gray``
patterns (the calibration ramp) are shown as they are.
"""

from __future__ import annotations

import time

import numpy as np

from .base import Pattern, Projector
from .errors import DeviceError, DeviceNotAvailable

__all__ = ["pattern_image", "WindowProjector"]

_PRIMARY = {"red": 0, "green": 1, "blue": 2}


def pattern_image(
    pattern: Pattern,
    width: int,
    height: int,
    *,
    mm_per_pixel: float,
    fringe_axis: str = "x",
    fringe_sign: int = 1,
    gamma: float = 1.0,
    levels: int = 256,
    response=None,
) -> np.ndarray:
    """The projector image of a pattern.

    Parameters
    ----------
    pattern : Pattern
    width, height : int
        Projector resolution.
    mm_per_pixel : float
        Projector pixel size on the reference plane along ``fringe_axis``.
    fringe_axis : {"x", "y"}
        Image axis along which the fringe phase varies.
    fringe_sign : {1, -1}
        Direction of increasing phase along that axis.
    gamma : float
        Projector gamma to pre-compensate (when no ``response`` is given).
    levels : int
        Output levels (256 for 8 bits).
    response : ProjectorResponse, optional
        The projector's measured response: fringes are driven at its inverse.

    Returns
    -------
    ndarray, uint8, shape (height, width, 3)
        RGB.
    """
    if fringe_axis not in ("x", "y"):
        raise ValueError(f"fringe_axis {fringe_axis!r}; expected 'x' or 'y'")
    img = np.zeros((height, width, 3), np.uint8)
    top = levels - 1
    if pattern.kind == "black":
        return img
    if pattern.kind == "white":
        img[...] = top
        return img
    if pattern.kind in _PRIMARY:
        img[..., _PRIMARY[pattern.kind]] = top
        return img
    if pattern.kind == "gray":
        img[...] = int(round(float(pattern.level) * top))
        return img
    n = width if fringe_axis == "x" else height
    s = (np.arange(n) + 0.5) * float(mm_per_pixel)  # mm along the axis on the reference plane
    phase = fringe_sign * 2.0 * np.pi * s / float(pattern.period_mm) + float(pattern.phase_rad)
    irradiance = 0.5 * (1.0 + np.cos(phase))
    if response is not None:
        line = np.round(response.drive(irradiance, levels=levels) * top).astype(np.uint8)
    else:
        line = np.round(irradiance ** (1.0 / float(gamma)) * top).astype(np.uint8)
    img[...] = line[None, :, None] if fringe_axis == "x" else line[:, None, None]
    return img


class WindowProjector(Projector):
    """A projector as a full-screen pygame window, pixel for pixel.

    The window covers its display at the display's current mode: no scaling, no
    filtering, no mode switch (set the projector's native resolution in the
    operating system; a ``size`` that differs from it is an error, never a
    rescaled image).  Each pattern is written into the window's framebuffer
    as 8-bit RGB; with ``verify`` the driver reads the framebuffer back after
    every pattern and fails on any pixel that differs (:meth:`framebuffer`,
    :meth:`self_check`).

    Parameters
    ----------
    display : int
        Index of the projector's display (0 = the primary screen; ``reliefscan
        devices`` lists them).
    size : (int, int), optional
        Projector resolution (width, height), checked against the display's;
        default: the display's.  With ``windowed``, the window's size.
    mm_per_pixel, fringe_axis, fringe_sign, gamma
        See :func:`pattern_image`.
    phase_increases : str
        What the mounting gives (SCAN_FORMAT.md §6).
    settle_s : float
        Wait after a new image (display latency and projector frame delay).
    windowed : bool
        A normal window instead of full screen (for a trial on a desk).
    verify : bool
        Read the framebuffer back after each pattern and compare (a few ms per
        pattern); a mismatch raises DeviceError.
    """

    driver = "window"

    def __init__(
        self,
        *,
        display: int = 0,
        size: tuple[int, int] | None = None,
        mm_per_pixel: float = 0.05,
        fringe_axis: str = "x",
        fringe_sign: int = 1,
        gamma: float = 1.0,
        phase_increases: str = "toward_light",
        settle_s: float = 0.25,
        windowed: bool = False,
        verify: bool = True,
    ):
        if fringe_sign not in (1, -1):
            raise ValueError(f"fringe_sign {fringe_sign!r}; expected 1 or -1")
        if not (float(mm_per_pixel) > 0):
            raise ValueError(f"mm_per_pixel {mm_per_pixel!r}; expected > 0")
        if fringe_axis not in ("x", "y"):
            raise ValueError(f"fringe_axis {fringe_axis!r}; expected 'x' or 'y'")
        if not (isinstance(display, int) and not isinstance(display, bool) and display >= 0):
            raise ValueError(f"display {display!r}; expected a display index >= 0")
        if size is not None and not (len(size) == 2 and all(int(v) > 0 for v in size)):
            raise ValueError(f"size {size!r}; expected (width, height) in pixels")
        self.display = int(display)
        self.size = (int(size[0]), int(size[1])) if size else None
        self.mm_per_pixel = float(mm_per_pixel)
        self.fringe_axis = fringe_axis
        self.fringe_sign = int(fringe_sign)
        self.gamma = float(gamma)
        self.phase_increases = phase_increases
        self.settle_s = float(settle_s)
        self.windowed = bool(windowed)
        self.verify = bool(verify)
        self.pattern: Pattern | None = None
        self.image: np.ndarray | None = None
        """The (H, W, 3) uint8 image last written to the window."""
        self._pg = None
        self._screen = None
        self._window = None

    @property
    def port(self) -> str:
        return f"display {self.display}"

    def open(self) -> "WindowProjector":
        if self._screen is not None:
            return self
        import os

        # before SDL starts: no minimizing when the operator clicks on the other screen, and
        # no Windows DPI scaling of the window's pixels
        os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
        os.environ.setdefault("SDL_VIDEO_MINIMIZE_ON_FOCUS_LOSS", "0")
        os.environ.setdefault("SDL_WINDOWS_DPI_AWARENESS", "permonitorv2")
        try:
            import pygame
        except ImportError:
            raise DeviceNotAvailable(
                self.name,
                "the projector window needs pygame; install it "
                "with pip install 'reliefscan[projector]'",
            ) from None
        try:
            pygame.display.init()
        except pygame.error as exc:
            raise DeviceNotAvailable(
                self.name,
                f"no display to open a window on ({exc}); on "
                "Linux is DISPLAY (X11) or WAYLAND_DISPLAY set?",
                port=self.port,
            ) from None
        self._pg = pygame
        try:
            self._open_window(pygame)
        except BaseException:
            self.close()
            raise
        self.show(Pattern("black"))
        return self

    def _open_window(self, pg) -> None:
        sizes = [tuple(s) for s in pg.display.get_desktop_sizes()]
        listed = ", ".join(f"{i}: {w}x{h}" for i, (w, h) in enumerate(sizes)) or "none"
        if self.display >= len(sizes):
            raise DeviceNotAvailable(
                self.name,
                f"there is no display {self.display}; the displays are {listed}",
                port=self.port,
            )
        desk = sizes[self.display]
        if self.windowed:
            size = self.size or desk
            flags = 0
        else:
            if self.size is not None and self.size != desk:
                raise DeviceNotAvailable(
                    self.name,
                    f"display {self.display} is {desk[0]}x{desk[1]}, the rig file "
                    f"asks for {self.size[0]}x{self.size[1]}: set the projector's resolution "
                    "in the operating system (the window never scales its pixels), or leave "
                    "width and height out",
                    port=self.port,
                )
            size = desk
            flags = pg.FULLSCREEN | pg.NOFRAME
        try:
            screen = pg.display.set_mode(size, flags, display=self.display)
        except pg.error as exc:
            raise DeviceNotAvailable(
                self.name, f"cannot open a window on display {self.display}: {exc}", port=self.port
            ) from None
        pg.mouse.set_visible(False)
        pg.display.set_caption("reliefscan projector")
        got = tuple(screen.get_size())
        if got != tuple(size):
            raise DeviceError(
                self.name,
                f"the window is {got[0]}x{got[1]}, expected "
                f"{size[0]}x{size[1]} (displays: {listed})",
                port=self.port,
            )
        if screen.get_bitsize() < 24:
            raise DeviceError(
                self.name,
                f"display {self.display} has {screen.get_bitsize()}-bit "
                "colour; 8-bit fringes need 24-bit colour",
                port=self.port,
            )
        self._window, index = _window_display_index()
        if index is not None and index != self.display:
            raise DeviceError(
                self.name,
                f"the window opened on display {index}, not on {self.display} (displays: {listed})",
                port=self.port,
            )
        self._screen = screen
        self.size = got

    def close(self) -> None:
        if self._pg is not None:
            try:
                self._pg.display.quit()
            except Exception:
                pass
        self._pg = self._screen = self._window = None

    def describe(self) -> dict:
        d = {
            "driver": self.driver,
            "display": self.display,
            "size": list(self.size or ()),
            "mm_per_pixel": self.mm_per_pixel,
            "fringe_axis": self.fringe_axis,
            "fringe_sign": self.fringe_sign,
            "gamma": self.gamma,
            "phase_increases": self.phase_increases,
            "windowed": self.windowed,
            "verify": self.verify,
        }
        if self.compensation is not None:
            d["precompensation"] = self.compensation.to_manifest()
        return d

    def render(self, pattern: Pattern) -> np.ndarray:
        """The (H, W, 3) uint8 image this projector shows for ``pattern`` (no display needed)."""
        if self.size is None:
            raise DeviceError(self.name, "the projector window is not open (its size is unknown)")
        w, h = self.size
        return pattern_image(
            pattern,
            w,
            h,
            mm_per_pixel=self.mm_per_pixel,
            fringe_axis=self.fringe_axis,
            fringe_sign=self.fringe_sign,
            gamma=self.gamma,
            response=self.compensation,
        )

    def framebuffer(self) -> np.ndarray:
        """The window's framebuffer read back, (H, W, 3) uint8 RGB."""
        if self._screen is None:
            raise DeviceError(self.name, "the projector window is not open")
        return np.ascontiguousarray(self._pg.surfarray.array3d(self._screen).transpose(1, 0, 2))

    def check_framebuffer(self) -> None:
        """DeviceError unless the framebuffer holds exactly the image last shown."""
        if self.image is None:
            return
        back = self.framebuffer()
        if back.shape != self.image.shape or not np.array_equal(back, self.image):
            if back.shape != self.image.shape:
                what = f"its size is {back.shape[1]}x{back.shape[0]}"
            else:
                d = np.abs(back.astype(np.int16) - self.image.astype(np.int16)).max(axis=2)
                what = (
                    f"{np.count_nonzero(d)} of {d.size} pixels differ, by up to "
                    f"{int(d.max())} levels"
                )
            shown = self.pattern.describe() if self.pattern is not None else "a pattern"
            raise DeviceError(
                self.name,
                f"the window does not hold the {shown} it was given: "
                f"{what} (colour depth, scaling or another program drawing)",
                port=self.port,
            )

    def show(self, pattern: Pattern) -> None:
        if self._screen is None:
            raise DeviceError(self.name, "the projector window is not open")
        pg = self._pg
        for event in pg.event.get():  # keep the window responsive; Esc aborts the scan
            if event.type == pg.QUIT or (event.type == pg.KEYDOWN and event.key == pg.K_ESCAPE):
                raise KeyboardInterrupt("projector window closed")
        img = self.render(pattern)
        pg.surfarray.blit_array(self._screen, img.transpose(1, 0, 2))
        pg.display.flip()
        self.pattern, self.image = pattern, img
        if self.verify:
            self.check_framebuffer()
        if self.settle_s > 0:
            time.sleep(self.settle_s)

    def self_check(self, period_px: float = 8.0) -> dict:
        """Show black, white, the primaries and fringes along the fringe axis; read each back.

        Returns ``{pattern: pixels compared}``; raises DeviceError at the first
        mismatch.  The pattern shown before is shown again at the end.
        """
        before = self.pattern
        p_mm = float(period_px) * self.mm_per_pixel
        out = {}
        try:
            for pat in (
                Pattern("black"),
                Pattern("white"),
                Pattern("red"),
                Pattern("green"),
                Pattern("blue"),
                Pattern("fringe", p_mm, 0.0),
                Pattern("fringe", p_mm, 2.0),
            ):
                self.show(pat)
                self.check_framebuffer()
                out[pat.describe()] = int(self.image.shape[0] * self.image.shape[1])
        finally:
            if before is not None and self._screen is not None:
                self.show(before)
        return out


def _window_display_index():
    """(SDL window object, the display it is on), or (None, None) where pygame cannot tell.

    The window object must live as long as the window: pygame's events refer to it, and
    a collected one leaves them pointing at freed memory (pygame 2.6 crashes).
    """
    try:
        from pygame._sdl2.video import Window

        w = Window.from_display_module()
        return w, int(w.display_index)
    except Exception:  # pragma: no cover - pygame without _sdl2
        return None, None
