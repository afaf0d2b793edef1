"""Tests for kernels.shadows (cast shadows: kernel vs numpy reference vs analytic) and
kernels.frames (the one light direction)."""

import numpy as np
import pytest

from kernels.frames import VIEW, light_direction
from kernels.shadows import cast_shadows, cast_shadows_reference

PITCH = 0.05  # mm per pixel
SHADOW_TOL_PX = 1.0  # shadow length vs analytic: the edge lies between pixel centres
AGREE_FRACTION = 0.998  # kernel (float32) vs reference (float64): ties may differ
UNIT_ATOL = 1e-12


def _bumps(shape=(48, 56), seed=0):
    """A height field (mm) of Gaussian bumps and a groove, with a hole (NaN)."""
    rng = np.random.default_rng(seed)
    rows, cols = np.mgrid[0 : shape[0], 0 : shape[1]] * PITCH
    h = np.zeros(shape)
    for _ in range(8):
        r0, c0 = rng.uniform(0, shape[0] * PITCH), rng.uniform(0, shape[1] * PITCH)
        s = rng.uniform(0.05, 0.3)
        h += rng.uniform(0.02, 0.2) * np.exp(-((rows - r0) ** 2 + (cols - c0) ** 2) / (2 * s * s))
    h[:, shape[1] // 3 : shape[1] // 3 + 3] -= 0.1
    h[shape[0] * 2 // 3, shape[1] // 5] = np.nan
    return h.astype(np.float32)


def _step(height_px=16, width_px=64, edge_col=16, step_mm=0.3):
    h = np.zeros((height_px, width_px), np.float32)
    h[:, :edge_col] = step_mm
    return h


@pytest.mark.parametrize(
    "polar, azimuth", [(60.0, 0.0), (78.0, 135.0), (75.0, 250.0), (80.0, 90.0)]
)
def test_kernel_matches_reference(polar, azimuth):
    h = _bumps()
    L = light_direction(polar, azimuth)
    got = cast_shadows(h, PITCH, L)
    ref = cast_shadows_reference(h, PITCH, L)
    assert got.dtype == ref.dtype == bool and got.shape == ref.shape == h.shape
    assert np.mean(got == ref) >= AGREE_FRACTION
    assert 0.01 < 1 - got.mean() < 0.9  # the scene does cast shadows


@pytest.mark.parametrize("fn", [cast_shadows, cast_shadows_reference], ids=["kernel", "reference"])
def test_step_shadow_has_the_analytic_length(fn):
    """A step of height s lit from the left at elevation E shades s / tan(E) of the floor."""
    edge, elevation = 16, 30.0
    length_px = 20.5
    h = _step(edge_col=edge, step_mm=length_px * PITCH * np.tan(np.radians(elevation)))
    lit = fn(h, PITCH, light_direction(90.0 - elevation, 180.0))
    assert np.all(lit[:, :edge])  # the block's top
    row = lit[8]
    assert np.all(lit == row)  # every row alike
    shadowed = np.flatnonzero(~row)
    assert shadowed.size and shadowed[0] == edge and np.all(np.diff(shadowed) == 1)
    assert abs(shadowed.size - length_px) <= SHADOW_TOL_PX
    assert np.all(row[shadowed[-1] + 1 :])  # the far floor


@pytest.mark.parametrize("fn", [cast_shadows, cast_shadows_reference], ids=["kernel", "reference"])
def test_overhead_light_and_errors(fn):
    h = _bumps((12, 14))
    assert fn(h, PITCH, np.array(VIEW)).all()  # straight overhead: no cast shadow
    with pytest.raises(ValueError, match="z > 0"):
        fn(h, PITCH, [0.5, 0.0, -0.5])
    with pytest.raises(ValueError, match="light must be a \\(3,\\)"):
        fn(h, PITCH, [0.0, 1.0])
    with pytest.raises(ValueError, match="height must be \\(H, W\\)"):
        fn(h[0], PITCH, [0.0, 0.5, 0.5])


def test_light_direction_formula_and_broadcasting():
    np.testing.assert_allclose(light_direction(0.0, 77.0), [0, 0, 1], atol=UNIT_ATOL)
    np.testing.assert_allclose(light_direction(90.0, 0.0), [1, 0, 0], atol=UNIT_ATOL)
    np.testing.assert_allclose(light_direction(90.0, 90.0), [0, 1, 0], atol=UNIT_ATOL)  # image up
    t, p = np.radians(35.8), np.radians(210.0)
    np.testing.assert_allclose(
        light_direction(35.8, 210.0),
        [np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)],
        atol=UNIT_ATOL,
    )
    ring = light_direction(35.8, np.arange(0.0, 360.0, 30.0))
    assert ring.shape == (12, 3)
    np.testing.assert_allclose(np.linalg.norm(ring, axis=1), 1.0, atol=UNIT_ATOL)
    np.testing.assert_allclose(ring[:, 2], np.cos(np.radians(35.8)), atol=UNIT_ATOL)
    grid = light_direction(np.array([[10.0], [50.0]]), np.array([0.0, 120.0, 240.0]))
    assert grid.shape == (2, 3, 3)
    np.testing.assert_allclose(grid[1, 2], light_direction(50.0, 240.0), atol=0)


def test_every_light_direction_is_the_canonical_one():
    """The simulator and the scan geometry use kernels.frames.light_direction."""
    from acquisition.scan import Geometry
    from acquisition.simulator import light_direction as simulator_light

    assert simulator_light is light_direction
    azimuths = (0.0, 30.0, 95.5, 181.0, 330.0)
    geometry = Geometry(PITCH, 8, 8, 35.8, azimuths)
    np.testing.assert_array_equal(
        geometry.light_directions(), light_direction(35.8, np.array(azimuths))
    )
