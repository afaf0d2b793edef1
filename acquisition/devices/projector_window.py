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
(:meth:`~acquisition.projector.ProjectorResponse.drive`); otherwise the rig file's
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


def pattern_image(pattern: Pattern, width: int, height: int, *, mm_per_pixel: float,
                  fringe_axis: str = "x", fringe_sign: int = 1, gamma: float = 1.0,
                  levels: int = 256, response=None) -> np.ndarray:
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
    img[...] = (line[None, :, None] if fringe_axis == "x" else line[:, None, None])
    return img


class WindowProjector(Projector):
    """A projector as a full-screen pygame window.

    Parameters
    ----------
    display : int
        Index of the projector's display (0 = the primary screen).
    size : (int, int), optional
        Projector resolution (width, height); default: the display's.
    mm_per_pixel, fringe_axis, fringe_sign, gamma
        See :func:`pattern_image`.
    phase_increases : str
        What the mounting gives (SCAN_FORMAT.md §6).
    settle_s : float
        Wait after a new image (display latency and projector frame delay).
    windowed : bool
        A normal window instead of full screen (for a trial on a desk).
    """

    driver = "window"

    def __init__(self, *, display: int = 0, size: tuple[int, int] | None = None,
                 mm_per_pixel: float = 0.05, fringe_axis: str = "x", fringe_sign: int = 1,
                 gamma: float = 1.0, phase_increases: str = "toward_light",
                 settle_s: float = 0.25, windowed: bool = False):
        if fringe_sign not in (1, -1):
            raise ValueError(f"fringe_sign {fringe_sign!r}; expected 1 or -1")
        if not (float(mm_per_pixel) > 0):
            raise ValueError(f"mm_per_pixel {mm_per_pixel!r}; expected > 0")
        self.display = int(display)
        self.size = tuple(size) if size else None
        self.mm_per_pixel = float(mm_per_pixel)
        self.fringe_axis = fringe_axis
        self.fringe_sign = int(fringe_sign)
        self.gamma = float(gamma)
        self.phase_increases = phase_increases
        self.settle_s = float(settle_s)
        self.windowed = bool(windowed)
        self.pattern: Pattern | None = None
        self._pg = None
        self._screen = None

    def open(self) -> "WindowProjector":
        if self._screen is not None:
            return self
        try:
            import pygame
        except ImportError:
            raise DeviceNotAvailable(self.name, "the projector window needs pygame; install it "
                                     "with pip install 'reliefscan[projector]'") from None
        try:
            pygame.display.init()
            flags = 0 if self.windowed else (pygame.FULLSCREEN | pygame.NOFRAME)
            size = self.size or (0, 0)
            self._screen = pygame.display.set_mode(size, flags, display=self.display)
            pygame.mouse.set_visible(False)
            pygame.display.set_caption("reliefscan projector")
        except pygame.error as exc:
            pygame.display.quit()
            raise DeviceNotAvailable(self.name, f"cannot open a window on display "
                                     f"{self.display}: {exc}") from None
        self._pg = pygame
        self.size = self._screen.get_size()
        self.show(Pattern("black"))
        return self

    def close(self) -> None:
        if self._pg is not None:
            try:
                self._pg.display.quit()
            except Exception:
                pass
        self._pg = self._screen = None

    def describe(self) -> dict:
        d = {"driver": self.driver, "display": self.display, "size": list(self.size or ()),
             "mm_per_pixel": self.mm_per_pixel, "fringe_axis": self.fringe_axis,
             "fringe_sign": self.fringe_sign, "gamma": self.gamma,
             "phase_increases": self.phase_increases}
        if self.compensation is not None:
            d["precompensation"] = self.compensation.to_manifest()
        return d

    def show(self, pattern: Pattern) -> None:
        if self._screen is None:
            raise DeviceError(self.name, "the projector window is not open")
        pg = self._pg
        for event in pg.event.get():  # keep the window responsive; Esc aborts the scan
            if event.type == pg.QUIT or (event.type == pg.KEYDOWN and event.key == pg.K_ESCAPE):
                raise KeyboardInterrupt("projector window closed")
        w, h = self.size
        img = pattern_image(pattern, w, h, mm_per_pixel=self.mm_per_pixel,
                            fringe_axis=self.fringe_axis, fringe_sign=self.fringe_sign,
                            gamma=self.gamma, response=self.compensation)
        surface = pg.surfarray.make_surface(np.ascontiguousarray(img.transpose(1, 0, 2)))
        self._screen.blit(surface, (0, 0))
        pg.display.flip()
        self.pattern = pattern
        if self.settle_s > 0:
            time.sleep(self.settle_s)
