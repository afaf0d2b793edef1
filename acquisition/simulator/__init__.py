"""The simulated scanner: built-in targets, the rig's physics, whole simulated scans."""

from .renderer import Optics, SimulatedRig, light_direction
from .scan import (
    RIG_PROFILES,
    SimulationConfig,
    fringe_periods,
    profile_optics,
    quick_config,
    simulate,
)
from .targets import TARGETS, Surface, make_target

__all__ = [
    "Optics",
    "SimulatedRig",
    "light_direction",
    "SimulationConfig",
    "fringe_periods",
    "RIG_PROFILES",
    "profile_optics",
    "quick_config",
    "simulate",
    "TARGETS",
    "Surface",
    "make_target",
]
