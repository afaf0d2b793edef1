"""Four-step fringe phase of the simulated rig's frames (shared by the simulator and the
rig-fidelity tests)."""

import numpy as np

from acquisition.simulator import SimulatedRig
from acquisition.simulator.targets import background_plane, plate


def wrap(a):
    """Angles wrapped into [-π, π)."""
    return (a + np.pi) % (2 * np.pi) - np.pi


def four_step_phase(rig, azimuth_deg, period_mm):
    """Wrapped phase φ of the rig's four fringe frames I_k = a + b cos(φ + kπ/2), k = 0..3."""
    i0, i1, i2, i3 = [
        rig.capture("fringe", azimuth_deg, period_mm, k * np.pi / 2).astype(np.float64)
        for k in range(4)
    ]
    return np.arctan2(i3 - i1, i0 - i2)


def plate_phase_shift(optics, period_mm, height_mm):
    """The wrapped phase of a 16 x 16 px plate ``height_mm`` high (reflectance 0.7) minus the
    background plane's (reflectance 1), lit at azimuth 90° (gain 0.5)."""
    bg = SimulatedRig(background_plane((16, 16), 1.0), optics, gain=0.5)
    pl = SimulatedRig(plate((16, 16), height_mm, 0.7), optics, gain=0.5)
    return wrap(four_step_phase(pl, 90.0, period_mm) - four_step_phase(bg, 90.0, period_mm))
