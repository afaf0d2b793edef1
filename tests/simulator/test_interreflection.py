"""One diffuse bounce between facing surfaces (simulator/interreflection.py) against the
analytic view factor of a V-groove."""

import math

import numpy as np
import pytest

from acquisition.simulator.interreflection import add_bounce, one_bounce_operator
from acquisition.simulator.renderer import Optics, SimulatedRig
from acquisition.simulator.targets import Surface


def v_groove(H=60, W=60, pitch=0.05, half_mm=0.5, wall_deg=45.0):
    """A long straight V-groove along y (walls at ``wall_deg``) in a flat plane."""
    x = (np.arange(W) + 0.5 - W / 2) * pitch
    b = math.radians(wall_deg)
    inside = np.abs(x) < half_mm
    h = np.tile(np.where(inside, -(half_mm - np.abs(x)) * math.tan(b), 0.0), (H, 1))
    n = np.zeros((H, W, 3))
    n[..., 0] = np.where(inside, -np.sign(x) * math.sin(b), 0.0)
    n[..., 2] = np.where(inside, math.cos(b), 1.0)
    return h, n, x


@pytest.mark.parametrize("wall_deg", [45.0, 60.0])
def test_groove_wall_receives_the_analytic_view_factor(wall_deg):
    """Unit exitance everywhere: the mean second-bounce irradiance on a wall, away from the
    groove's ends, is the 2-D view factor between the walls, 1 − sin(α/2) with α the opening
    angle (0.293 at 90°, 0.134 at 60°), within 4 % (pixel sampling near the vertex, the window
    of 1.5 mm); the flat plane beside the groove and a flat scene see nothing."""
    pitch = 0.05
    h, n, x = v_groove(pitch=pitch, wall_deg=wall_deg)
    K = one_bounce_operator(h, n, pitch, 1.5)
    e2 = (K @ np.ones(h.size)).reshape(h.shape)
    mid = slice(25, 35)
    wall = (x > 0) & (x < 0.5)
    alpha = math.pi - 2 * math.radians(wall_deg)
    assert e2[mid][:, wall].mean() == pytest.approx(1 - math.sin(alpha / 2), rel=0.04)
    np.testing.assert_allclose(e2[mid][:, wall], e2[mid][:, wall[::-1]][:, ::-1], atol=1e-9)
    assert np.all(e2[:, np.abs(x) > 0.55] == 0)
    flat = np.zeros((3, 3, 3))
    flat[..., 2] = 1
    assert one_bounce_operator(np.zeros((3, 3)), flat, pitch, 1.0).nnz == 0


def test_rendered_frames_gain_the_second_bounce_only_in_the_groove():
    """On the rig the white frame of the groove gains ρ · K (ρ E1): zero on the plane, positive
    on the walls, and linear in the first bounce."""
    h, n, x = v_groove()
    H, W = h.shape
    alb = np.full((H, W), 0.5, np.float32)
    s = Surface(
        "groove",
        h.astype(np.float32),
        n.astype(np.float32),
        alb,
        np.ones((H, W, 3), np.float32),
        np.zeros((H, W), np.float32),
        0.2,
        np.abs(x)[None, :].repeat(H, 0) < 0.5,
        {},
    )
    plain = SimulatedRig(s, Optics(pixel_pitch_mm=0.05, shadows=False), gain=1.0)
    bounce = SimulatedRig(
        s, Optics(pixel_pitch_mm=0.05, shadows=False, interreflection_radius_mm=1.5), gain=1.0
    )
    e1 = plain.irradiance("white", 0.0)
    e12 = bounce.second_bounce(e1, "white")
    extra = e12 - e1
    assert np.all(extra[:, np.abs(x) > 0.55] == 0) and np.all(extra[:, np.abs(x) < 0.45] > 0)
    np.testing.assert_allclose(
        bounce.second_bounce(2 * e1, "white") - 2 * e1, 2 * extra, rtol=1e-12, atol=1e-15
    )
    np.testing.assert_allclose(extra, alb * (bounce._bounce @ e1.ravel()).reshape(H, W))
    assert add_bounce(e1, alb, None) is e1
