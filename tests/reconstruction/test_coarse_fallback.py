"""The structured-light stage's coarse fallback (``StructuredLightConfig.coarse_fallback_levels``):
where an azimuth's finest fringes are unmodulated, its height comes from a coarser period.

Against analytic truth: exact wrapped phase differences of known heights at three periods
(coarsest first), the modulation of each period set per pixel."""

import math

import numpy as np
import pytest

from acquisition.errors import ReliefscanError
from acquisition.reconstruction.structured_light import StructuredLightConfig, _coarse_fallback

PERIODS = (2.4, 1.2, 0.6)  # mm, coarsest first
C = 0.05  # mm per radian of the finest period's phase


def _wrap(x):
    return np.angle(np.exp(1j * x)).astype(np.float32)


def _dphi(height_mm: np.ndarray) -> np.ndarray:
    fine = height_mm / C  # the finest period's unwrapped phase difference
    return np.stack([_wrap(fine * PERIODS[-1] / p) for p in PERIODS])


def _case(levels: int):
    h_true = np.array([[0.40, 0.55, 0.70, 0.85, 0.30, 0.62]], np.float64)
    dphi = _dphi(h_true)
    # per pixel: modulation of (coarsest, middle, finest)
    mods = np.array(
        [
            [0.5, 0.5, 0.01],  # finest blurred away, the middle one fine -> from the middle
            [0.5, 0.01, 0.01],  # both finer ones gone -> from the coarsest (2 levels down)
            [0.5, 0.5, 0.5],  # finest fine (its height is the caller's): left alone
            [0.01, 0.01, 0.01],  # nothing modulated: a hole
            [0.5, 0.5, 0.01],  # as the first, but the middle level's order is wrong
            [0.5, 0.5, 0.5],  # finest modulated but in order error: left out
        ],
        np.float32,
    ).T[:, None, :]
    dphi[1, 0, 4] += np.float32(math.pi)  # the middle level disagrees with the coarsest
    lit = mods[-1] >= 0.04
    h = np.where(lit, (C * (h_true / C)).astype(np.float32), np.nan).astype(np.float32)
    h[0, 5] = np.nan  # the caller's order error at the finest level
    w = np.where(np.isfinite(h), mods[-1], 0.0).astype(np.float32)
    cfg = StructuredLightConfig(coarse_fallback_levels=levels)
    down = _coarse_fallback(h, w, lit, dphi, list(mods), PERIODS, C, cfg)
    return h_true, h, w, down


def test_heights_come_from_the_finest_modulated_coarser_period():
    h_true, h, w, down = _case(levels=2)
    np.testing.assert_allclose(h[0, :2], h_true[0, :2], atol=1e-6)  # exact phases: exact
    assert list(down[0]) == [1, 2, 0, 0, 0, 0]
    assert w[0, 0] == pytest.approx(0.5 / 2) and w[0, 1] == pytest.approx(0.5 / 4)
    assert h[0, 2] == pytest.approx(h_true[0, 2])  # the finest's own height untouched
    assert np.isnan(h[0, 3]) and w[0, 3] == 0  # nothing modulated: still a hole
    assert np.isnan(h[0, 4])  # the middle level's order error: no fallback past it
    assert np.isnan(h[0, 5])  # a modulated finest period in order error is not replaced


def test_levels_bound_how_far_down_it_goes():
    h_true, h, _, down = _case(levels=1)
    assert list(down[0]) == [1, 0, 0, 0, 0, 0]
    assert h[0, 0] == pytest.approx(h_true[0, 0], abs=1e-6) and np.isnan(h[0, 1])
    _, h0, _, down0 = _case(levels=0)
    assert not down0.any() and np.isnan(h0[0, :2]).all()


def test_noise_grows_with_the_period_ratio():
    """A phase error e on a level d periods down is a height error c * 2^d * e."""
    h_true = np.full((1, 1), 0.5)
    dphi = _dphi(h_true)
    dphi[1] += np.float32(0.01)  # 0.01 rad on the middle level
    mods = [np.full((1, 1), 0.5, np.float32)] * 2 + [np.full((1, 1), 0.0, np.float32)]
    h = np.full((1, 1), np.nan, np.float32)
    w = np.zeros((1, 1), np.float32)
    _coarse_fallback(h, w, mods[-1] >= 0.04, dphi, mods, PERIODS, C, StructuredLightConfig())
    assert h[0, 0] - h_true[0, 0] == pytest.approx(C * 2 * 0.01, rel=1e-3)


def test_bad_levels_are_refused():
    with pytest.raises(ReliefscanError, match="coarse_fallback_levels"):
        StructuredLightConfig(coarse_fallback_levels=-1).check()
