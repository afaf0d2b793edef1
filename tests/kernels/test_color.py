"""Colour map (Eq. 16-17): the Taichi kernel against the numpy version and analytic cases."""

import numpy as np
import pytest

from kernels.color import MIN_COLOR_SUM, color_map, color_map_reference

TOL = 1e-6  # float32 kernel vs float64 reference, reflectances of order 1


@pytest.mark.parametrize("normalization", ["mean", "norm"])
def test_kernel_matches_reference_with_dropped_observations(normalization):
    rng = np.random.default_rng(5)
    A, H, W = 12, 37, 53
    Q = rng.uniform(0.1, 0.9, (H, W)).astype(np.float32)
    R, G, B = (rng.uniform(-0.01, 0.5, (A, H, W)).astype(np.float32) for _ in range(3))
    R[rng.uniform(size=R.shape) < 0.1] = np.nan  # dropped in one channel only
    B[:, 0, :5] = np.nan  # never observed
    Q[3, 3] = np.nan
    valid = rng.uniform(size=(H, W)) > 0.1
    out = color_map(Q, R, G, B, valid, normalization=normalization)
    ref = color_map_reference(Q, R, G, B, valid, normalization=normalization)
    assert out.dtype == np.float32 and out.shape == (H, W, 3)
    np.testing.assert_allclose(out, ref, atol=TOL)
    assert (out[~valid] == 0).all() and (out[0, :5] == 0).all() and (out[3, 3] == 0).all()


def test_grey_and_coloured_surfaces_come_back_exactly():
    A, H, W = 12, 4, 5
    E = np.linspace(0.2, 1.0, A)[:, None, None] * np.ones((A, H, W))  # geometry per azimuth
    rgb = np.array([0.6, 0.3, 0.15])
    Q = np.full((H, W), rgb.mean(), np.float32)  # white-light albedo = mean of the primaries
    out = color_map(Q, *(np.float32(c) * E.astype(np.float32) for c in rgb))
    np.testing.assert_allclose(out, np.broadcast_to(rgb, (H, W, 3)), atol=TOL)
    grey = np.full((A, H, W), 0.3, np.float32)
    np.testing.assert_allclose(color_map(np.full((H, W), 0.5), grey, grey, grey), 0.5, atol=TOL)
    dark = np.full((A, H, W), MIN_COLOR_SUM / (10 * A), np.float32)
    assert (color_map(np.full((H, W), 0.5), dark, dark, dark) == 0).all()


def test_errors_name_the_argument():
    Q = np.zeros((4, 5))
    s = np.zeros((3, 4, 5))
    with pytest.raises(ValueError, match="green_stack"):
        color_map(Q, s, np.zeros((3, 4, 6)), s)
    with pytest.raises(ValueError, match="different numbers of azimuths"):
        color_map(Q, s, s, np.zeros((2, 4, 5)))
    with pytest.raises(ValueError, match="normalization"):
        color_map(Q, s, s, s, normalization="max")
