"""The object visit's azimuth from the per-azimuth heights (issue 13: the stage's
repeatability between the reference-plane visit and the object's, which the reference plane
cannot see): a known azimuth offset per azimuth is recovered, and its tilt removed."""

import math

import numpy as np
import pytest

from acquisition.reconstruction.geometry import (
    AzimuthEstimate,
    correct_object_visit,
    perpendicular_coordinate,
    visit_tilts,
)
from acquisition.simulator.targets import pixel_grid

PITCH, PERIOD, THETA = 0.05, 0.6, 35.0


def _surface(shape):
    x, y = pixel_grid(*shape, PITCH)
    return 0.4 * np.exp(-((x - 0.3) ** 2 + y**2) / 0.8) + 0.05 * np.sin(3 * x) * np.cos(2 * y)


def _heights(shape, azimuths, offsets_deg, sign=1.0, noise=1e-3, seed=1):
    """Per-azimuth heights from the exact phase of an object visit turned by δ_a.

    dphi = s 2π/p [(x cos(φ+δ) + y sin(φ+δ)) − (x cos φ + y sin φ)] + h / c, h_a = c dphi:
    the rotated fringe exactly (no small-angle step), a height, noise, a shadowed strip per
    azimuth and a few order-error glitches.
    """
    rng = np.random.default_rng(seed)
    H, W = shape
    x, y = pixel_grid(H, W, PITCH)
    h = _surface(shape)
    c = -sign * PERIOD / (2 * np.pi * math.tan(math.radians(THETA)))
    out = np.empty((len(azimuths), H, W), np.float32)
    for k, (a, d) in enumerate(zip(azimuths, offsets_deg)):
        p, q = math.radians(a), math.radians(a + d)
        rot = (
            sign
            * 2
            * np.pi
            / PERIOD
            * (x * (math.cos(q) - math.cos(p)) + y * (math.sin(q) - math.sin(p)))
        )
        ha = c * (rot + h / c) + noise * rng.standard_normal(shape)
        u = perpendicular_coordinate(shape, PITCH, a)
        ha[(u > 0.2) & (u < 0.5)] = np.nan  # a shadow, different at every azimuth
        glitch = rng.random(shape) < 0.002
        ha[glitch] += 0.3  # order errors: ± a height step
        out[k] = ha
    return out, np.full(len(azimuths), c)


def _dirs(azimuths):
    return [
        AzimuthEstimate(
            nominal_deg=a,
            measured_deg=a,
            uncertainty_deg=0.001,
            period_mm=PERIOD,
            period_uncertainty_mm=0.0,
            pixels=1,
            nominal_period_mm=PERIOD,
        )
        for a in azimuths
    ]


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_known_azimuth_offsets_are_recovered(sign):
    az = np.arange(0.0, 360.0, 30.0)
    offsets = np.random.default_rng(4).normal(0.0, 0.03, az.size)
    heights, c = _heights((120, 140), az, offsets, sign=sign)
    tilts = visit_tilts(heights, az, PITCH)
    assert tilts is not None and tilts.iterations < 60
    got, unc = tilts.azimuth_offsets_deg(
        c, np.full(az.size, PERIOD), "toward_light" if sign > 0 else "away_from_light"
    )
    # 1 µm height noise over a 6 mm field: the offsets to ~1e-4°
    np.testing.assert_allclose(got, offsets, atol=1e-3)
    assert np.all(unc > 0) and np.all(np.abs(got - offsets) < 6 * unc + 2e-4)


def test_correction_removes_the_tilts_and_keeps_the_common_surface():
    az = np.arange(0.0, 360.0, 45.0)
    offsets = np.array([0.05, -0.02, 0.0, 0.03, -0.04, 0.01, 0.02, -0.03])
    heights, c = _heights((100, 100), az, offsets, noise=0.0)
    before = heights.copy()
    dirs, reports = correct_object_visit(heights, _dirs(az), c, PERIOD, PITCH, "toward_light")
    truth = _surface((100, 100))
    for k in range(az.size):
        ok = np.isfinite(heights[k]) & (np.abs(before[k] - truth) < 0.1)  # not the glitches
        assert np.abs(heights[k][ok] - truth[ok]).max() < 2e-6  # second-order terms only
        assert dirs[k].object_offset_deg == pytest.approx(offsets[k], abs=1e-4)
        assert dirs[k].object_measured_deg == pytest.approx(az[k] + offsets[k], abs=1e-4)
        assert reports[k]["height_removed"]
    assert np.abs(before - heights)[np.isfinite(before)].max() > 1e-3  # there was a tilt


def test_no_offset_gives_no_tilt_and_unresolvable_directions_give_none():
    az = np.array([0.0, 90.0, 180.0, 270.0])
    heights, _ = _heights((80, 80), az, np.zeros(4), noise=5e-4)
    tilts = visit_tilts(heights, az, PITCH)
    # a 1e-5 slope is 0.0004° at θ 35°, p 0.6 mm
    assert np.abs(tilts.slopes).max() < 1e-5
    # all directions parallel (0° and 180°): a tilt common to both is the surface's own
    assert visit_tilts(heights[[0, 2]], az[[0, 2]], PITCH) is None
    assert visit_tilts(np.stack([heights[0]] * 3), [0.0, 180.0, 0.0], PITCH) is None
    with pytest.raises(ValueError, match="azimuths_deg"):
        visit_tilts(heights, az[:3], PITCH)
