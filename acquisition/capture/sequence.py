"""The scan's frame order: the ordered :class:`Capture` steps of a resolved plan, in ONE place.

:func:`build_sequence` is the order of every scan reliefscan takes: ``reliefscan scan``
(:func:`acquisition.capture.run.run_scan`) and ``reliefscan simulate``
(:func:`acquisition.simulator.simulate`) both capture what it lists, in its order.

Order (the paper's)::

    dark frames                                  (projector black; lens capped if asked)
    per azimuth: white, red, green, blue, fringes coarse → fine × N steps      [object]
    calibration session:
      per azimuth: background white, background colors, reference fringes    [background]
                   calibration-plate fringes                                 [calibration]

Each step names the *scene* under the camera (``lens_capped``, ``object``,
``background``, ``calibration``).  Where it changes, a real rig asks the
operator (the ``operator`` callback, :data:`SCENE_PROMPTS`) to swap what lies under the
camera; the simulated rig swaps it itself.  ``calibration_order = "scene"`` (the default
for real rigs) scans the background at every azimuth before the calibration
plate, so the operator swaps twice; ``"azimuth"`` alternates them at each
azimuth as ``simulate`` does.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from typing import Callable

import numpy as np

from ..devices.base import Pattern
from ..errors import ReliefscanError
from .plan import Plan

__all__ = ["Capture", "SCENE_PROMPTS", "build_sequence", "console_operator"]

#: What the operator is asked to do when the scene changes.
SCENE_PROMPTS = {
    "lens_capped": "Cap the camera lens (dark frames).",
    "object": "Place the object on the white background under the camera (lens uncapped).",
    "background": "Remove the object: only the flat white background under the camera.",
    "calibration": "Place the flat calibration object on the background under the camera.",
}

OperatorFn = Callable[[str, str], None]


@dataclass(frozen=True)
class Capture:
    """One frame of the sequence: what lies under the camera, what the projector shows, and
    the frame's identity in the scan."""

    index: int
    """Position in the sequence (0-based); equals the frame's index in the manifest."""
    role: str
    scene: str
    pattern: Pattern
    azimuth_deg: float | None = None
    period_mm: float | None = None
    step_index: int | None = None
    nominal_step_deg: float | None = None
    dark_index: int | None = None

    @property
    def light(self) -> str:
        """The light setting: dark, white, red, green, blue or fringe."""
        return "dark" if self.pattern.kind == "black" else self.pattern.kind

    @property
    def key(self) -> tuple:
        """``(role, azimuth_deg, period_mm, step_index, n)``: the simulator's frame key."""
        return (
            self.role,
            self.azimuth_deg,
            self.period_mm,
            self.step_index,
            self.dark_index if self.role == "dark" else 0,
        )

    @property
    def label(self) -> str:
        if self.role == "dark":
            return f"dark {self.dark_index}"
        text = f"{self.role} at {self.azimuth_deg:g}°"
        if self.period_mm is not None:
            text += f", period {self.period_mm:g} mm, step {self.step_index}"
        return text

    def writer_args(self) -> dict:
        return {
            "azimuth_deg": self.azimuth_deg,
            "period_mm": self.period_mm,
            "step_index": self.step_index,
            "nominal_step_deg": self.nominal_step_deg,
        }


def build_sequence(plan: Plan) -> list[Capture]:
    """The ordered captures of a resolved plan (see the module docstring for the order)."""
    if plan.azimuths_deg is None or plan.periods_mm is None or plan.phase_step_deg is None:
        raise ValueError("build_sequence needs a resolved plan (resolve_plan)")
    steps = np.radians(plan.phase_step_deg)
    out: list[Capture] = []

    def add(role, scene, pattern, a=None, p=None, k=None, dark=None):
        out.append(
            Capture(
                len(out),
                role,
                scene,
                pattern,
                a,
                p,
                k,
                plan.nominal_step_deg if k is not None else None,
                dark,
            )
        )

    def fringes(role, scene, a):
        for p in plan.periods_mm:
            for k in range(plan.steps):
                add(role, scene, Pattern("fringe", p, k * steps, a), a, p, k)

    dark_scene = "lens_capped" if plan.cap_lens_for_darks else "object"
    for i in range(plan.n_dark):
        add("dark", dark_scene, Pattern("black"), dark=i)
    colors = ("red", "green", "blue") if plan.colors else ()
    for a in plan.azimuths_deg:
        add("white", "object", Pattern("white"), a)
        for c in colors:
            add(c, "object", Pattern(c), a)
        fringes("fringe", "object", a)
    plate = plan.calibration_plate and bool(plan.periods_mm)
    for a in plan.azimuths_deg:
        add("background_white", "background", Pattern("white"), a)
        for c in colors:
            add("background_" + c, "background", Pattern(c), a)
        fringes("reference_fringe", "background", a)
        if plate and plan.calibration_order == "azimuth":
            fringes("calibration_fringe", "calibration", a)
    if plate and plan.calibration_order == "scene":
        for a in plan.azimuths_deg:
            fringes("calibration_fringe", "calibration", a)
    return out


def console_operator(scene: str, message: str) -> None:
    """Ask at the terminal and wait for Enter (the default operator on a terminal)."""
    try:
        input(f"\n[reliefscan] {message}\n            Press Enter when ready (Ctrl-C aborts). ")
    except EOFError:
        raise ReliefscanError(
            f"the scan needs the operator ({message}) but standard input is closed"
        ) from None


def rig_operator(rig, operator: OperatorFn | None, unattended: str) -> OperatorFn | None:
    """The operator a run on ``rig`` asks: ``operator``, else the terminal where the rig needs one.

    Parameters
    ----------
    rig : Rig
        The rig; its ``needs_operator`` says whether someone must change the scene.
    operator : callable or None
        The caller's operator callback.
    unattended : str
        The error's message when the rig needs an operator, none is given and standard
        input is no terminal.

    Returns
    -------
    callable or None
        ``operator``, or :func:`console_operator` when the rig needs one and none is given.

    Raises
    ------
    ReliefscanError
        The rig needs an operator and there is neither a callback nor a terminal.
    """
    if getattr(rig, "needs_operator", False) and operator is None:
        if sys.stdin is not None and sys.stdin.isatty():
            return console_operator
        raise ReliefscanError(unattended)
    return operator
