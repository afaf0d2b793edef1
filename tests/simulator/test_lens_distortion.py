"""The simulator's lens radial distortion (Optics.lens_k1_per_mm2) against its analytic model."""

import numpy as np
import pytest

from acquisition.simulator.renderer import Optics, SimulatedRig
from acquisition.simulator.targets import plate


def _rig(k1, shape=(60, 80), pitch=0.25):
    o = Optics(pixel_pitch_mm=pitch, lens_k1_per_mm2=k1, nonuniformity=0.0, shadows=False)
    return SimulatedRig(plate(shape, 0.0, 1.0), o, gain=1.0)


@pytest.mark.parametrize("k1", [2e-4, -2e-4])
def test_pixel_shows_the_scene_point_of_the_inverse_model(k1):
    """A scene whose irradiance is its own x (mm) and y: after the lens each pixel p reads the
    scene point q with p = q (1 + k1 |q|²), within 1 nm (cubic resampling is exact on a linear
    ramp away from the border, where the repeated edge pixels take over)."""
    rig = _rig(k1)
    gx, gy = rig.distort(rig.x), rig.distort(rig.y)
    r2 = gx**2 + gy**2
    inner = (slice(10, -10), slice(10, -10))  # the spline's border handling decays inward
    np.testing.assert_allclose((gx * (1 + k1 * r2))[inner], rig.x[inner], rtol=0, atol=1e-6)
    np.testing.assert_allclose((gy * (1 + k1 * r2))[inner], rig.y[inner], rtol=0, atol=1e-6)
    # the model's own displacement there is up to k1 r³ ≈ 0.2 mm: the check is not vacuous
    assert np.abs(gx - rig.x)[inner].max() > 0.05
    # pincushion (k1 > 0) shows points nearer the axis than the pixel's own position
    corner = np.hypot(rig.x[10, 10], rig.y[10, 10])
    assert np.sign(corner - np.hypot(gx[10, 10], gy[10, 10])) == np.sign(k1)


def test_no_distortion_leaves_frames_unchanged_and_bad_k1_is_refused():
    rig = _rig(0.0)
    img = np.random.default_rng(1).random(rig.shape)
    assert rig.camera_optics(img) is img
    with pytest.raises(ValueError, match="lens_k1_per_mm2"):
        Optics(lens_k1_per_mm2=0.01)
