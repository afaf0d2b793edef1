"""The simulated rig behind the device interfaces.

The physics is the simulator's (:class:`acquisition.simulator.renderer.SimulatedRig`);
this module only puts it behind :class:`~.base.Camera`, :class:`~.base.Projector`
and :class:`~.base.RotationStage`:

* the projector records the requested :class:`~.base.Pattern`;
* the stage records the azimuth (moves are instantaneous and report the target exactly; a
  stage *error* — ``Optics.stage_*`` — is the physics of the renderer, which lights the scene
  from the true azimuth, as a real stage reports its target and sits slightly off it);
* the projector pre-compensates its fringes with a measured response when told to
  (:meth:`~.base.Projector.precompensate`), and shows ``gray`` ramp levels as they are;
* the camera renders the current scene under the recorded pattern at the
  stage's azimuth, with the frame ``key`` the scan sequence passes, which is the
  key :func:`acquisition.simulator.simulate` uses, so a scripted scan of a
  simulated rig reproduces ``reliefscan simulate`` frame for frame, bit for bit.

What lies under the camera is a *scene*: ``object`` (the target on the
background), ``background`` (the flat white background alone), ``calibration``
(the flat calibration plate) and ``lens_capped`` (dark frames with the lens
capped).  A real rig asks the operator to swap them; the simulated one swaps
them itself (:meth:`SimulatedBench.set_scene`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace

import numpy as np

from ..scan import Response
from .base import Camera, Pattern, Projector, RotationStage, angle_difference
from .errors import DeviceError

__all__ = [
    "SCENES",
    "NOMINAL_EXPOSURE_MS",
    "SimulatedBench",
    "SimulatedCamera",
    "SimulatedProjector",
    "SimulatedStage",
    "SimulatedSetup",
    "build_simulated",
]

#: The scenes of a scan, in the order they first appear.
SCENES = ("lens_capped", "object", "background", "calibration")
#: The simulated camera's exposure at which it records exactly what ``simulate`` records.
NOMINAL_EXPOSURE_MS = 10.0


class SimulatedBench:
    """What lies under the simulated camera: one :class:`SimulatedRig` per scene.

    Parameters
    ----------
    scenes : dict
        ``{"object": SimulatedRig, "background": ..., "calibration": ...}``;
        ``lens_capped`` renders dark frames with the object rig (as ``simulate`` does).
    scene : str
        The scene at the start.
    """

    def __init__(self, scenes: dict, scene: str = "object"):
        if "object" not in scenes:
            raise ValueError("SimulatedBench: needs an 'object' scene")
        self.scenes = dict(scenes)
        self.base_gain = {k: float(r.gain) for k, r in self.scenes.items()}
        self.scene = "object"
        self.scene_changes = 0
        self.set_scene(scene)

    def set_scene(self, scene: str) -> None:
        """Put ``scene`` under the camera (what the operator does on a real rig)."""
        if scene != "lens_capped" and scene not in self.scenes:
            raise DeviceError(
                "simulated rig",
                f"no scene {scene!r}; it has {', '.join(['lens_capped', *self.scenes])}",
            )
        if scene != self.scene:
            self.scene_changes += 1
        self.scene = scene

    def rig_for(self, scene: str):
        return self.scenes["object" if scene == "lens_capped" else scene]


class SimulatedProjector(Projector):
    """Records the pattern it is asked to show; ``pattern`` is None until the first ``show``."""

    driver = "simulated"

    def __init__(self, phase_increases: str = "toward_light"):
        self.phase_increases = phase_increases
        self.pattern: Pattern | None = None
        self.shown = 0

    def show(self, pattern: Pattern) -> None:
        if not isinstance(pattern, Pattern):
            raise TypeError(f"expected a Pattern, got {type(pattern).__name__}")
        self.pattern = pattern
        self.shown += 1

    def drive(self, t):
        """Drive levels of the wanted fringe pattern t ∈ [0, 1] (pre-compensated, if set)."""
        return t if self.compensation is None else self.compensation.drive(t)

    def describe(self) -> dict:
        d = {"driver": self.driver, "phase_increases": self.phase_increases}
        if self.compensation is not None:
            d["precompensation"] = self.compensation.to_manifest()
        return d


class SimulatedStage(RotationStage):
    """An ideal rotation stage: moves are instantaneous and land exactly on the target."""

    driver = "simulated"

    def __init__(self, position_deg: float = 0.0):
        self._pos = float(position_deg)
        self.moves = 0
        self.homed = False

    def home(self, timeout_s: float | None = None) -> None:
        self._pos = 0.0
        self.homed = True

    def move_to(
        self, azimuth_deg: float, *, wait: bool = True, timeout_s: float | None = None
    ) -> None:
        a = float(azimuth_deg)
        if not (0.0 <= a < 360.0):
            raise ValueError(f"azimuth {azimuth_deg!r}; expected 0 <= φ < 360")
        self._pos = a  # kept exactly: the renderer is keyed on the azimuth value
        self.moves += 1

    def is_moving(self) -> bool:
        return False

    def position_deg(self) -> float:
        return self._pos


class SimulatedCamera(Camera):
    """Renders the bench's current scene under the projector's pattern at the stage's azimuth.

    Parameters
    ----------
    bench : SimulatedBench
    projector : Projector
        A :class:`SimulatedProjector` (its ``pattern`` is read at each capture).
    stage : RotationStage
        Any rotation stage: the simulated one, or a real driver talking to an
        emulated controller (its ``position_deg()`` is the rendered azimuth).
    delay_s : float
        Sleep per capture, a stand-in for exposure and readout time (tests use
        it to interrupt a scan midway).
    """

    driver = "simulated"

    def __init__(
        self,
        bench: SimulatedBench,
        projector: Projector,
        stage: RotationStage,
        delay_s: float = 0.0,
    ):
        self.bench = bench
        self.projector = projector
        self.stage = stage
        self.delay_s = float(delay_s)
        self._exposure_ms = NOMINAL_EXPOSURE_MS
        self._gain = 1.0
        self.captures = 0
        o = bench.scenes["object"].optics
        self._optics = o

    # -- settings
    @property
    def bit_depth(self) -> int:
        return int(self._optics.bit_depth)

    @property
    def shape(self) -> tuple[int, int]:
        return tuple(self.bench.scenes["object"].shape)

    @property
    def response(self) -> Response:
        g = self._optics.gamma
        return Response("gamma", float(g), None) if g else Response("linear", None, None)

    @property
    def exposure_ms(self) -> float:
        return self._exposure_ms

    @exposure_ms.setter
    def exposure_ms(self, value: float) -> None:
        if not (float(value) > 0):
            raise ValueError(f"exposure_ms {value!r}; expected > 0")
        self._exposure_ms = float(value)

    @property
    def gain(self) -> float:
        return self._gain

    @gain.setter
    def gain(self, value: float) -> None:
        if not (float(value) > 0):
            raise ValueError(f"gain {value!r}; expected > 0")
        self._gain = float(value)

    def describe(self) -> dict:
        return {
            "driver": self.driver,
            "bit_depth": self.bit_depth,
            "exposure_ms": self._exposure_ms,
            "gain": self._gain,
        }

    # -- capture
    def capture(self, averaging: int = 1, *, key: tuple | None = None) -> np.ndarray:
        if not (isinstance(averaging, (int, np.integer)) and averaging >= 1):
            raise ValueError(f"averaging {averaging!r}; expected an integer >= 1")
        pattern = getattr(self.projector, "pattern", None)
        if pattern is None:
            raise DeviceError(self.name, "the projector has shown nothing yet")
        scene = self.bench.scene
        rig = self.bench.rig_for(scene)
        light = "dark" if (pattern.kind == "black" or scene == "lens_capped") else pattern.kind
        az = None
        if light != "dark":
            az = float(self.stage.position_deg())
            if pattern.azimuth_deg is not None and angle_difference(az, pattern.azimuth_deg) > 1e-6:
                raise DeviceError(
                    self.name,
                    f"the stage is at {az:g}° but the fringes were "
                    f"made for azimuth {pattern.azimuth_deg:g}°",
                )
        if rig.optics.exposures_averaged != averaging:
            rig.optics = replace(rig.optics, exposures_averaged=int(averaging))
        factor = (self._exposure_ms / NOMINAL_EXPOSURE_MS) * self._gain
        base = self.bench.base_gain[scene if scene in self.bench.scenes else "object"]
        rig.gain = base if factor == 1.0 else base * factor
        comp = getattr(self.projector, "compensation", None)
        img = rig.capture(
            light,
            az,
            pattern.period_mm if light == "fringe" else None,
            pattern.phase_rad if light == "fringe" else 0.0,
            frame_key=tuple(key) if key is not None else (),
            drive=comp.drive if (comp is not None and light == "fringe") else None,
            level=pattern.level if light == "gray" else None,
        )
        self.captures += 1
        if self.delay_s > 0:
            time.sleep(self.delay_s)
        return img


@dataclass
class SimulatedSetup:
    """Everything :func:`build_simulated` makes for one simulated rig."""

    config: object
    """The :class:`~acquisition.simulator.SimulationConfig`."""
    bench: SimulatedBench
    camera: SimulatedCamera
    projector: SimulatedProjector
    stage: SimulatedStage
    azimuths_deg: tuple[float, ...]
    periods_mm: tuple[float, ...]
    """Coarsest first, as ``simulate`` scans them; empty without fringes."""
    pixel_pitch_mm: float
    polar_angle_deg: float
    background_reflectance: float
    calibration_height_mm: float
    calibration_edge_regions: tuple = ()
    """The plate's printed edge windows (``Optics.plate_edge_target_mm``), as simulate's."""


def build_simulated(
    cfg, *, delay_s: float = 0.0, stage: RotationStage | None = None
) -> SimulatedSetup:
    """Build the scenes of ``simulate(cfg)`` behind device interfaces.

    The scenes, seeds, exposure gain, azimuths and fringe periods are made
    exactly as :func:`acquisition.simulator.simulate` makes them.

    Parameters
    ----------
    cfg : SimulationConfig
    delay_s : float
        Per-capture sleep of the simulated camera.
    stage : RotationStage, optional
        Use this stage instead of a :class:`SimulatedStage` (e.g. a real
        driver talking to an emulated controller).
    """
    from ..errors import ReliefscanError
    from ..simulator.scan import config_target, fringe_periods, make_scenes
    from ..simulator.targets import TARGETS

    if cfg.target not in TARGETS:
        raise ReliefscanError(
            f"unknown simulated target {cfg.target!r}; expected one of {', '.join(TARGETS)}"
        )
    o = cfg.optics
    try:
        surface = config_target(cfg)
    except ValueError as e:
        raise ReliefscanError(f"simulated rig: {e}") from None
    azimuths = tuple(round(360.0 * k / cfg.n_azimuths, 6) for k in range(cfg.n_azimuths))
    obj, bg, cal = make_scenes(cfg, surface, list(azimuths))
    max_h = max(float(surface.height.max()), cfg.calibration_height_mm)
    periods = tuple(fringe_periods(cfg, max_h, o.polar_angle_deg)[::-1]) if cfg.fringes else ()
    bench = SimulatedBench({"object": obj, "background": bg, "calibration": cal})
    projector = SimulatedProjector("toward_light")
    stage = stage if stage is not None else SimulatedStage()
    camera = SimulatedCamera(bench, projector, stage, delay_s=delay_s)
    return SimulatedSetup(
        config=cfg,
        bench=bench,
        camera=camera,
        projector=projector,
        stage=stage,
        azimuths_deg=azimuths,
        periods_mm=periods,
        pixel_pitch_mm=float(o.pixel_pitch_mm),
        polar_angle_deg=float(o.polar_angle_deg),
        background_reflectance=float(cfg.background_reflectance),
        calibration_height_mm=float(cfg.calibration_height_mm),
        calibration_edge_regions=tuple(tuple(r) for r in cal.sharp_print.regions())
        if cal.sharp_print is not None
        else (),
    )
