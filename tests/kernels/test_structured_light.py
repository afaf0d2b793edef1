"""Structured light (Eq. 6-8): Carré phase, temporal unwrapping, phase to height, selection.

Kernels against their numpy references and both against analytic fringes, a sphere cap's phase
differences, the simulated rig's plate and hand-worked selection cases.
"""

import math

import numpy as np
import pytest

from acquisition.simulator import SimulatedRig
from acquisition.simulator.targets import background_plane, plate
from kernels import structured_light as sl
from kernels.structured_light import (
    DEFAULT_ORDER_TOLERANCE_RAD,
    calibrate_height_per_radian,
    carre_phase,
    carre_phase_reference,
    estimate_carre_step,
    fringe_mean,
    geometric_height_per_radian,
    phase_difference,
    phase_to_height,
    select_height,
    select_height_reference,
    unwrap_phase,
    unwrap_phase_reference,
)
from tests.ideal_optics import IDEAL
from tests.kernels.test_phase_estimators import assert_same_phase_result

# Tolerances, stated once.
PHASE_TOL = 1e-4  # rad: analytic noise-free phase (the brief's ~1e-4)
KERNEL_PHASE_TOL = 1e-5  # rad: kernel vs numpy reference on the same float32 frames
AMPLITUDE_TOL = 1e-5  # intensity units: modulation and mean vs analytic A, B
STEP_TOL = 1e-4  # rad: estimated step vs the true one, noise-free
UNWRAP_TOL = 1e-3  # rad: unwrapped finest phase vs analytic (phases up to ~150 rad)
HEIGHT_TOL_MM = 2e-3  # mm: plate height from the ideal simulated rig
CALIBRATION_RTOL = 1e-3  # calibrated vs geometric phase-to-height constant, ideal rig
SELECT_TOL_MM = 1e-5  # mm: selection kernel vs reference, and vs hand-worked values

THETA_DEG = 35.8
TAN_THETA = math.tan(math.radians(THETA_DEG))
FS = 65535.0


def _wrap(a):
    return np.angle(np.exp(1j * np.asarray(a, dtype=np.float64)))


def _fringes(a, b, phi, step, noise=0.0, seed=0):
    """(4, H, W) float32 frames I_k = a + b cos(phi + k step) (+ Gaussian noise)."""
    rng = np.random.default_rng(seed)
    k = np.arange(4).reshape(4, 1, 1)
    f = a + b * np.cos(phi + k * step)
    return (f + noise * rng.standard_normal(f.shape)).astype(np.float32)


def _random_fringes(shape=(40, 52), step=np.pi / 2, noise=0.003, seed=3):
    rng = np.random.default_rng(seed)
    a = rng.uniform(0.2, 0.8, shape)
    b = a * rng.uniform(0.1, 0.9, shape)
    phi = rng.uniform(-np.pi, np.pi, shape)
    return _fringes(a, b, phi, step, noise, seed + 1), a, b, phi


# ----------------------------------------------------------------------------------------------
# Carré
# ----------------------------------------------------------------------------------------------


def _assert_carre_equal(res, ref):
    for name in ("phase", "modulation", "mean", "ratio"):
        x, y = getattr(res, name), getattr(ref, name)
        assert x.dtype == np.float32 and x.shape == y.shape
    # 2 pi wrap differences are allowed near +-pi (the shared check wraps them)
    assert_same_phase_result(res, ref)


def test_carre_kernel_matches_reference_on_random_fringes():
    frames, *_ = _random_fringes()
    frames[2, 3, 4] = np.nan  # a non-finite observation
    frames[0, 5, 6] = np.inf
    frames[1, 7, 8] = 0.99  # a saturated, finite one
    res = carre_phase(frames, saturation=0.95)
    ref = carre_phase_reference(frames, saturation=0.95)
    assert res.step_rad == pytest.approx(ref.step_rad, abs=1e-6)
    _assert_carre_equal(res, ref)
    assert res.saturated[3, 4] and res.saturated[5, 6] and res.saturated[7, 8]
    assert np.isnan(res.phase[3, 4]) and np.isnan(res.modulation[5, 6])
    assert np.isfinite(res.phase[7, 8])  # finite but saturated: computed, flagged
    assert np.array_equal(res.saturated, ((frames >= 0.95) | ~np.isfinite(frames)).any(axis=0))
    # phases lie in (-pi, pi]
    ph = res.phase[np.isfinite(res.phase)]
    assert ph.min() > -np.float32(np.pi) and ph.max() <= np.float32(np.pi)


@pytest.mark.parametrize("per_pixel", [False, True])
def test_carre_both_drivers_agree(per_pixel):
    frames, *_ = _random_fringes(shape=(9, 70), seed=8)  # width not a multiple of the run
    frames[3, 2, 69] = np.nan
    out = sl.CarreKernel(frames, step_rad=np.pi / 2, saturation=0.9, per_pixel=per_pixel).launch()
    _assert_carre_equal(out, carre_phase_reference(frames, step_rad=np.pi / 2, saturation=0.9))


@pytest.mark.parametrize("step_deg", [90.0, 70.0, 110.0])
def test_carre_recovers_a_phase_ramp_for_any_step(step_deg):
    step = math.radians(step_deg)
    rows, cols = np.mgrid[0:24, 0:40]
    phi = _wrap(0.37 * cols - 0.21 * rows + 0.5)  # a ramp through every quadrant
    a = 0.5 + 0.1 * np.cos(0.1 * cols)
    b = 0.3 + 0.05 * np.sin(0.2 * rows)
    frames = _fringes(a, b, phi, step)
    for fn in (carre_phase, carre_phase_reference):
        res = fn(frames)  # step estimated from the frames
        assert res.step_rad == pytest.approx(step, abs=STEP_TOL)
        assert np.abs(_wrap(res.phase - phi)).max() < PHASE_TOL
        np.testing.assert_allclose(res.modulation, b, atol=AMPLITUDE_TOL)
        np.testing.assert_allclose(res.mean, a, atol=AMPLITUDE_TOL)
        np.testing.assert_allclose(res.ratio, b / a, atol=AMPLITUDE_TOL / 0.4 + 1e-5)
        assert not res.saturated.any()
    np.testing.assert_allclose(carre_phase(frames).mean, fringe_mean(frames, step), atol=1e-6)
    assert estimate_carre_step(frames) == pytest.approx(step, abs=STEP_TOL)


@pytest.mark.parametrize("true_step_deg", [70.0, 110.0])
def test_carre_with_a_wrong_step_keeps_fringe_positions_and_phase_differences(true_step_deg):
    """Carré's psi is step independent; a wrong delta shifts Phi by a constant that cancels."""
    true_step, nominal = math.radians(true_step_deg), math.pi / 2
    rows, cols = np.mgrid[0:20, 0:30]
    phi_ref = _wrap(0.45 * cols + 0.1 * rows)
    dphi = 1.7 * np.sin(0.15 * cols) * np.cos(0.2 * rows)  # object minus reference
    ref = carre_phase(_fringes(0.5, 0.3, phi_ref, true_step), step_rad=nominal)
    obj = carre_phase(_fringes(0.45, 0.2, phi_ref + dphi, true_step), step_rad=nominal)
    assert ref.step_rad == nominal
    assert np.abs(_wrap(phase_difference(obj.phase, ref.phase) - dphi)).max() < PHASE_TOL
    # Carré's centred phase psi = Phi + 3 delta / 2 is exact whatever delta was assumed
    psi = ref.phase + 1.5 * nominal
    assert np.abs(_wrap(psi - (phi_ref + 1.5 * true_step))).max() < PHASE_TOL


def test_carre_phase_is_the_phase_of_frame_zero():
    """Phi, not Carré's centred psi: frame 0 is brightest where the returned phase is 0."""
    phi = np.linspace(-3.0, 3.0, 61).reshape(1, 61)
    frames = _fringes(0.5, 0.4, phi, math.radians(80.0))
    res = carre_phase(frames)
    np.testing.assert_allclose(res.phase, phi, atol=PHASE_TOL)
    np.testing.assert_allclose(frames[0], 0.5 + 0.4 * np.cos(res.phase), atol=1e-4)


def test_carre_errors():
    good = np.zeros((4, 3, 5), np.float32)
    with pytest.raises(ValueError, match=r"\(4, H, W\)"):
        carre_phase(np.zeros((3, 4, 4)))
    with pytest.raises(ValueError, match=r"\(4, H, W\)"):
        carre_phase_reference(np.zeros((4, 4)))
    with pytest.raises(ValueError, match="real numeric"):
        carre_phase(np.zeros((4, 3, 5), bool))
    for bad_step in (0.0, math.pi, -1.0, float("nan")):
        with pytest.raises(ValueError, match="step_rad"):
            carre_phase(good, step_rad=bad_step)
    with pytest.raises(ValueError, match="saturation"):
        carre_phase(good, step_rad=1.0, saturation=float("inf"))
    with pytest.raises(ValueError, match="modulation"):
        carre_phase(np.ones((4, 3, 5)))  # no fringes: no step to estimate
    with pytest.raises(ValueError, match="modulation"):
        estimate_carre_step(np.ones((4, 3, 5)))
    with pytest.raises(ValueError, match="same shape"):
        phase_difference(np.zeros((2, 3)), np.zeros((3, 2)))


def test_phase_difference_wraps_to_half_open_interval():
    d = phase_difference(
        np.array([3.0, -3.0, np.pi, 0.0, np.nan]), np.array([-3.0, 3.0, -np.pi, np.pi, 0.0])
    )
    np.testing.assert_allclose(d[:2], [6.0 - 2 * np.pi, 2 * np.pi - 6.0], atol=1e-6)
    assert d[2] == pytest.approx(0.0, abs=1e-6)
    assert d[3] == pytest.approx(np.pi, abs=1e-6)  # -pi maps to +pi
    assert np.isnan(d[4]) and d.dtype == np.float32


def test_phase_difference_in_place_equals_the_wrap_formula():
    """In place into ``out`` (one level of a stack), equal to x - 2 pi ceil((x - pi) / 2 pi)
    of the float32 difference, written out here in float64 and rounded; NaN where either
    input is not finite."""
    rng = np.random.default_rng(5)
    a = rng.uniform(-4, 4, (3, 37, 41)).astype(np.float32)
    b = rng.uniform(-4, 4, (3, 37, 41)).astype(np.float32)
    a[0, 1, 2], b[1, 3, 4], a[2, 5, 6] = np.nan, np.inf, -np.inf
    stack = np.full((2,) + a.shape, 7.0, np.float32)
    with np.errstate(invalid="ignore"):  # inf - inf
        d = phase_difference(a, b, out=stack[1])
    assert d is not None and np.shares_memory(d, stack) and np.all(stack[0] == 7.0)
    bad = ~(np.isfinite(a) & np.isfinite(b))
    assert np.array_equal(np.isnan(stack[1]), bad)
    x = (a - b)[~bad].astype(np.float64)
    expected = x - 2 * np.pi * np.ceil((x - np.pi) / (2 * np.pi))
    np.testing.assert_allclose(stack[1][~bad], expected, atol=2e-6)
    assert np.all((stack[1][~bad] > -np.pi - 1e-6) & (stack[1][~bad] <= np.pi + 1e-6))
    with pytest.raises(ValueError, match="out must be"):
        phase_difference(a, b, out=np.empty((3, 37, 41), np.float64))


# ----------------------------------------------------------------------------------------------
# Unwrapping
# ----------------------------------------------------------------------------------------------

CAP_PERIODS = 0.6 * 2.0 ** np.arange(6, -1, -1)  # 38.4 ... 0.6 mm, coarsest first


def _cap_height(shape=(64, 64), cap_mm=20.0, radius_mm=25.0):
    """A sphere cap up to cap_mm high over a 50 x 50 mm field."""
    y, x = np.meshgrid(
        np.linspace(-25, 25, shape[0]), np.linspace(-25, 25, shape[1]), indexing="ij"
    )
    h = np.sqrt(np.maximum(radius_mm**2 - x**2 - y**2, 0.0)) - (radius_mm - cap_mm)
    return np.maximum(h, 0.0)


def _cap_phases(h, periods=CAP_PERIODS, noise=0.0, seed=0):
    """(true finest dphi, (L, H, W) wrapped dphi) for heights h, "toward_light"."""
    assert periods[0] > 2 * h.max() * TAN_THETA  # the coarsest never wraps
    true = -2 * np.pi * h[None] * TAN_THETA / periods[:, None, None]
    rng = np.random.default_rng(seed)
    wrapped = _wrap(true + noise * rng.standard_normal(true.shape)).astype(np.float32)
    return true[-1], wrapped


def _assert_unwrap_equal(res, ref):
    assert np.array_equal(res.order_error, ref.order_error)
    assert np.array_equal(res.first_error_level, ref.first_error_level)
    assert np.array_equal(np.isnan(res.unwrapped), np.isnan(ref.unwrapped))
    np.testing.assert_allclose(res.unwrapped, ref.unwrapped, atol=1e-4, equal_nan=True)
    np.testing.assert_allclose(
        res.max_disagreement, ref.max_disagreement, atol=1e-4, equal_nan=True
    )


def test_unwrap_recovers_sphere_cap_exactly():
    h = _cap_height()
    true, wrapped = _cap_phases(h)
    assert np.abs(true).max() > 100  # many fringe orders to find
    res = unwrap_phase(wrapped, CAP_PERIODS)
    assert not res.order_error.any()
    assert (res.first_error_level == -1).all()
    np.testing.assert_allclose(res.unwrapped, true, atol=UNWRAP_TOL)
    assert res.max_disagreement.max() < 1e-3
    _assert_unwrap_equal(res, unwrap_phase_reference(wrapped, CAP_PERIODS))
    # heights back through the geometric constant of the finest period
    c = geometric_height_per_radian(CAP_PERIODS[-1], THETA_DEG, "toward_light")
    np.testing.assert_allclose(phase_to_height(res.unwrapped, c), h, atol=1e-4)


def test_unwrap_uses_the_actual_period_ratios():
    periods = np.array([30.0, 13.0, 5.5, 2.9, 1.3])  # not a doubling series
    h = _cap_height((32, 40), cap_mm=9.0, radius_mm=25.0)
    true, wrapped = _cap_phases(h, periods)
    res = unwrap_phase(wrapped, periods)
    assert not res.order_error.any()
    np.testing.assert_allclose(res.unwrapped, true, atol=UNWRAP_TOL)


def test_unwrap_with_noise_flags_every_order_error():
    # One more doubling than the depth needs, so that the coarsest level's noise stays inside
    # its range (a coarsest value wrapped by noise is off by exactly 2 pi, which no finer level
    # can see: the caller's margin, or coarsest_limit_rad, must prevent it).
    periods = 0.6 * 2.0 ** np.arange(7, -1, -1)
    h = _cap_height((96, 96))
    true, wrapped = _cap_phases(h, periods, noise=0.4, seed=11)
    raw = unwrap_phase(wrapped, periods, tolerance_rad=np.pi)  # never flags
    assert not raw.order_error.any()
    wrong = np.abs(raw.unwrapped - true) > np.pi
    assert wrong.sum() >= 5  # noise made order errors ...
    res = unwrap_phase(wrapped, periods)
    assert res.order_error[wrong].all()  # ... and every one is flagged
    assert np.isnan(res.unwrapped[res.order_error]).all()
    good = np.isfinite(res.unwrapped)
    assert np.abs(res.unwrapped[good] - true[good]).max() < np.pi  # right order where kept
    # the price of the pi/2 tolerance at this (large) noise: false alarms at the Gaussian rate,
    # d_l = r n_{l-1} - n_l with sigma_d = 0.4 sqrt(5) at each of the 7 finer levels
    p_level = math.erfc(DEFAULT_ORDER_TOLERANCE_RAD / (0.4 * math.sqrt(5) * math.sqrt(2)))
    assert res.order_error.mean() == pytest.approx(1 - (1 - p_level) ** 7, abs=0.05)
    assert (res.max_disagreement[res.order_error] > DEFAULT_ORDER_TOLERANCE_RAD).all()
    _assert_unwrap_equal(res, unwrap_phase_reference(wrapped, periods))


def test_unwrap_flags_coarsest_values_beyond_the_depth_range():
    h = _cap_height()
    true, wrapped = _cap_phases(h)
    coarse = np.abs(true) * CAP_PERIODS[-1] / CAP_PERIODS[0]
    res = unwrap_phase(wrapped, CAP_PERIODS, coarsest_limit_rad=2.0)
    assert np.array_equal(res.order_error, coarse > 2.0) and (coarse > 2.0).sum() > 10
    assert (res.first_error_level[coarse > 2.0] == 0).all()
    _assert_unwrap_equal(res, unwrap_phase_reference(wrapped, CAP_PERIODS, coarsest_limit_rad=2.0))


@pytest.mark.parametrize("level", [0, 3])
def test_unwrap_flags_a_corrupted_level_region(level):
    h = _cap_height()
    true, wrapped = _cap_phases(h, noise=0.02, seed=5)
    region = (slice(10, 22), slice(30, 45))
    wrapped[level][region] = _wrap(wrapped[level][region] + 2.0)
    res = unwrap_phase(wrapped, CAP_PERIODS)
    expect = np.zeros(h.shape, bool)
    expect[region] = True
    assert np.array_equal(res.order_error, expect)
    assert (res.first_error_level[region] == max(level, 1)).all()
    assert np.isnan(res.unwrapped[region]).all()
    np.testing.assert_allclose(res.unwrapped[~expect], true[~expect], atol=0.2)
    _assert_unwrap_equal(res, unwrap_phase_reference(wrapped, CAP_PERIODS))


@pytest.mark.parametrize("per_pixel", [False, True])
def test_unwrap_both_drivers_and_non_finite_input(per_pixel):
    rng = np.random.default_rng(2)
    periods = np.array([8.0, 4.0, 2.0, 1.0, 0.5])
    wrapped = rng.uniform(-np.pi, np.pi, (5, 7, 45)).astype(np.float32)  # many order errors
    wrapped[2, 1, 3] = np.nan
    wrapped[0, 6, 44] = np.inf
    out = sl.UnwrapKernel(
        wrapped,
        periods,
        tolerance_rad=DEFAULT_ORDER_TOLERANCE_RAD,
        coarsest_limit_rad=3.0,
        per_pixel=per_pixel,
    ).launch()
    ref = unwrap_phase_reference(wrapped, periods, coarsest_limit_rad=3.0)
    assert ref.order_error.sum() > 100 and (ref.first_error_level == 0).sum() > 5
    _assert_unwrap_equal(out, ref)
    for r, c in ((1, 3), (6, 44)):
        assert np.isnan(out.unwrapped[r, c]) and np.isnan(out.max_disagreement[r, c])
        assert not out.order_error[r, c] and out.first_error_level[r, c] == -1


def test_unwrap_single_level_wraps_the_coarsest():
    res = unwrap_phase(np.array([[[0.5, 7.0, -np.pi]]], np.float32), [10.0])
    np.testing.assert_allclose(res.unwrapped[0], [0.5, 7.0 - 2 * np.pi, np.pi], atol=1e-6)
    assert not res.order_error.any() and (res.max_disagreement == 0).all()


def test_unwrap_errors():
    w = np.zeros((3, 4, 5), np.float32)
    with pytest.raises(ValueError, match=r"\(L, H, W\)"):
        unwrap_phase(np.zeros((4, 5)), [1.0])
    with pytest.raises(ValueError, match="periods_mm must be"):
        unwrap_phase(w, [4.0, 2.0])
    with pytest.raises(ValueError, match="decrease"):
        unwrap_phase(w, [1.0, 2.0, 4.0])
    with pytest.raises(ValueError, match="decrease"):
        unwrap_phase(w, [4.0, 2.0, 2.0])
    with pytest.raises(ValueError, match="positive"):
        unwrap_phase(w, [4.0, 2.0, -1.0])
    for tol in (0.0, 4.0, float("nan")):
        with pytest.raises(ValueError, match="tolerance_rad"):
            unwrap_phase_reference(w, [4.0, 2.0, 1.0], tolerance_rad=tol)
        with pytest.raises(ValueError, match="coarsest_limit_rad"):
            unwrap_phase(w, [4.0, 2.0, 1.0], coarsest_limit_rad=tol)


# ----------------------------------------------------------------------------------------------
# Phase to height, on the simulated rig
# ----------------------------------------------------------------------------------------------

SIM_PERIODS = [4.8, 2.4, 1.2, 0.6]  # coarsest > 2 h tan(theta) for h up to 3.3 mm
SIM_SHAPE = (16, 20)


def _rig_dphi(height_mm, azimuth_deg, albedo=0.7):
    """Unwrapped finest dphi of a plate at height_mm against the background, ideal rig."""
    bg = SimulatedRig(background_plane(SIM_SHAPE, 1.0), IDEAL, gain=0.5)
    pl = SimulatedRig(plate(SIM_SHAPE, height_mm, albedo), IDEAL, gain=0.5)
    wrapped, modulation = [], None
    for p in SIM_PERIODS:
        ref, obj = (
            carre_phase(
                np.stack(
                    [r.capture("fringe", azimuth_deg, p, k * np.pi / 2) for k in range(4)]
                ).astype(np.float32)
                / FS
            )
            for r in (bg, pl)
        )
        assert obj.step_rad == pytest.approx(np.pi / 2, abs=1e-3)
        wrapped.append(phase_difference(obj.phase, ref.phase))
        modulation = obj.modulation
    res = unwrap_phase(np.stack(wrapped), SIM_PERIODS)
    assert not res.order_error.any()
    return res.unwrapped, modulation


@pytest.mark.parametrize("azimuth_deg", [0.0, 90.0, 210.0, 330.0])
def test_plate_height_from_rig_with_geometric_constant(azimuth_deg):
    h = 1.3
    dphi, modulation = _rig_dphi(h, azimuth_deg)
    # the scan format's sign: dphi = -2 pi h tan(theta) / p for "toward_light"
    np.testing.assert_allclose(dphi, -2 * np.pi * h * TAN_THETA / SIM_PERIODS[-1], atol=0.02)
    c = geometric_height_per_radian(SIM_PERIODS[-1], THETA_DEG, "toward_light")
    assert c < 0
    np.testing.assert_allclose(phase_to_height(dphi, c), h, atol=HEIGHT_TOL_MM)
    # fringe amplitude of the ideal rig: gain * albedo * cos(theta) / 2 (the simulator's linear
    # interpolation of its fringe table, 64 samples a period, loses ~0.1% of the contrast)
    np.testing.assert_allclose(
        modulation, 0.5 * 0.7 * math.cos(math.radians(THETA_DEG)) / 2, rtol=3e-3
    )


def test_calibrated_constant_matches_geometry_on_rig():
    h_cal = 0.8
    dphi_cal, modulation = _rig_dphi(h_cal, 120.0, albedo=0.9)
    cal = calibrate_height_per_radian(dphi_cal, h_cal, valid=modulation > 0.05)
    c_geo = geometric_height_per_radian(SIM_PERIODS[-1], THETA_DEG, "toward_light")
    assert abs(cal.height_per_radian - c_geo) / abs(c_geo) < CALIBRATION_RTOL
    assert 0 <= cal.uncertainty < 1e-3 * abs(c_geo)
    c, u = cal  # unpacks as (c, uncertainty)
    dphi, _ = _rig_dphi(2.1, 300.0)
    np.testing.assert_allclose(phase_to_height(dphi, c), 2.1, atol=HEIGHT_TOL_MM)


def test_phase_to_height_constants_and_calibration_statistics():
    c = geometric_height_per_radian(0.6, 35.8, "toward_light")
    assert c == pytest.approx(-0.6 / (2 * np.pi * TAN_THETA))
    assert geometric_height_per_radian(0.6, 35.8, "away_from_light") == pytest.approx(-c)
    rng = np.random.default_rng(0)
    dphi = -10.0 + 0.1 * rng.standard_normal((50, 60))
    dphi[0, :5] = np.nan
    dphi[1, :5] = 100.0  # excluded through valid
    valid = np.ones(dphi.shape, bool)
    valid[1, :5] = False
    cal = calibrate_height_per_radian(dphi, 1.5, valid)
    assert cal.height_per_radian == pytest.approx(1.5 / -10.0, rel=2e-3)
    # standard error of the median of ~3000 samples of relative spread 1%
    expect_u = 1.2533 * 0.01 * 0.15 / math.sqrt(dphi.size - 10)
    assert cal.uncertainty == pytest.approx(expect_u, rel=0.1)
    h = phase_to_height(np.array([1.0, np.nan]), 2.0)
    assert h[0] == 2.0 and np.isnan(h[1]) and h.dtype == np.float32


def test_phase_to_height_errors():
    with pytest.raises(ValueError, match="phase_increases"):
        geometric_height_per_radian(0.6, 35.8, "up")
    with pytest.raises(ValueError, match="period_mm"):
        geometric_height_per_radian(0.0, 35.8, "toward_light")
    with pytest.raises(ValueError, match="polar_deg"):
        geometric_height_per_radian(0.6, 90.0, "toward_light")
    d = np.ones((3, 4))
    with pytest.raises(ValueError, match="known_height_mm"):
        calibrate_height_per_radian(d, 0.0)
    with pytest.raises(ValueError, match=r"valid must be \(H, W\)"):
        calibrate_height_per_radian(d, 1.0, valid=np.ones((4, 3), bool))
    with pytest.raises(ValueError, match="no usable"):
        calibrate_height_per_radian(d, 1.0, valid=np.zeros((3, 4), bool))
    with pytest.raises(ValueError, match="median"):
        calibrate_height_per_radian(np.zeros((3, 4)), 1.0)
    with pytest.raises(ValueError, match=r"\(H, W\)"):
        calibrate_height_per_radian(np.ones(5), 1.0)
    with pytest.raises(ValueError, match="height_per_radian"):
        phase_to_height(d, float("nan"))


# ----------------------------------------------------------------------------------------------
# Selection over the azimuths
# ----------------------------------------------------------------------------------------------


def _hand_cases():
    """Five azimuths, four pixels worked by hand (see the assertions)."""
    nan = np.nan
    h = np.array(
        [
            [1.00, 1.02, 0.98, 1.50, nan],  # equal weights; 1.50 an outlier
            [3.00, 3.01, nan, nan, nan],  # only two azimuths: a hole
            [5.00, 5.01, 5.02, nan, nan],  # third azimuth's weight below 10% of the best
            [2.00, 2.05, 2.30, 1.96, nan],  # weighted: 2.00 carries weight 3
        ]
    ).T.reshape(5, 1, 4)
    w = np.array(
        [
            [1.0, 1.0, 1.0, 1.0, 1.0],
            [1.0, 1.0, 1.0, 1.0, 1.0],
            [1.0, 1.0, 0.05, 1.0, 1.0],
            [3.0, 1.0, 1.0, 1.0, nan],
        ]
    ).T.reshape(5, 1, 4)
    return h.astype(np.float32), w.astype(np.float32)


@pytest.mark.parametrize("fn", [select_height, select_height_reference])
def test_selection_rule_on_hand_worked_pixels(fn):
    h, w = _hand_cases()
    res = fn(h, w, min_agree=3, tolerance_mm=0.1, min_relative_modulation=0.1)
    # pixel 0: median (1.00 + 1.02) / 2 = 1.01, 1.50 rejected, mean 1.00,
    # uncertainty sqrt((0 + 0.02^2 + 0.02^2) / (3 * 2))
    assert res.n_valid[0].tolist() == [4, 2, 2, 4]
    assert res.n_agree[0].tolist() == [3, 2, 2, 3]
    assert res.height[0, 0] == pytest.approx(1.00, abs=SELECT_TOL_MM)
    assert res.uncertainty[0, 0] == pytest.approx(math.sqrt(0.0008 / 6), abs=SELECT_TOL_MM)
    # pixels 1 and 2: fewer than three agree -> holes
    assert np.isnan(res.height[0, 1:3]).all() and np.isnan(res.uncertainty[0, 1:3]).all()
    # pixel 3: weighted median 2.00, 2.30 rejected, mean (3*2.00 + 2.05 + 1.96) / 5
    assert res.height[0, 3] == pytest.approx(10.01 / 5, abs=SELECT_TOL_MM)
    ss = 3 * 0.002**2 + 0.048**2 + 0.042**2
    assert res.uncertainty[0, 3] == pytest.approx(math.sqrt(ss / (5 * 2)), abs=SELECT_TOL_MM)
    # min_agree = 2 fills pixels 1 and 2
    res2 = fn(h, w, min_agree=2, tolerance_mm=0.1)
    assert res2.height[0, 1] == pytest.approx(3.005, abs=SELECT_TOL_MM)
    assert res2.height[0, 2] == pytest.approx(5.005, abs=SELECT_TOL_MM)
    # a zero tolerance keeps only values equal to the median: pixel 3's 2.00
    res3 = fn(h, w, min_agree=1, tolerance_mm=0.0)
    assert res3.n_agree[0, 3] == 1 and res3.height[0, 3] == pytest.approx(2.0)
    assert np.isnan(res3.uncertainty[0, 3])  # n = 1: no spread to estimate


@pytest.mark.slow  # 4.5 s; the quick run has the generic and unrolled kernels against the reference
def test_selection_kernel_matches_reference_with_outliers_and_nans():
    rng = np.random.default_rng(7)
    n_az, shape = 12, (30, 41)
    truth = rng.uniform(0, 5, shape)
    h = truth[None] + 0.01 * rng.standard_normal((n_az,) + shape)
    outlier = rng.uniform(size=h.shape) < 0.2
    h[outlier] += rng.choice([-1, 1], outlier.sum()) * rng.uniform(0.3, 2.0, outlier.sum())
    h[rng.uniform(size=h.shape) < 0.3] = np.nan  # shadowed / flagged
    h[:, 0, :10] = np.nan  # no data at all
    w = rng.uniform(0.05, 1.0, h.shape)
    w[rng.uniform(size=h.shape) < 0.02] = np.nan
    h, w = h.astype(np.float32), w.astype(np.float32)
    tol = np.full(shape, 0.05, np.float32)
    tol[:, :20] = 0.08  # a per-pixel tolerance map
    res = select_height(h, w, min_agree=3, tolerance_mm=tol)
    ref = select_height_reference(h, w, min_agree=3, tolerance_mm=tol)
    assert np.array_equal(res.n_valid, ref.n_valid)
    assert np.array_equal(res.n_agree, ref.n_agree)
    assert np.array_equal(np.isnan(res.height), np.isnan(ref.height))
    np.testing.assert_allclose(res.height, ref.height, atol=SELECT_TOL_MM, equal_nan=True)
    np.testing.assert_allclose(res.uncertainty, ref.uncertainty, atol=SELECT_TOL_MM, equal_nan=True)
    # holes exactly where fewer than three agree; outliers never pull the result
    holes = np.isnan(res.height)
    assert np.array_equal(holes, res.n_agree < 3)
    assert holes[0, :10].all() and 0 < holes.mean() < 0.2
    assert np.abs(res.height[~holes] - truth[~holes]).max() < 0.05
    assert np.nanmedian(res.uncertainty) < 0.01


def test_selection_errors():
    h = np.zeros((3, 4, 5), np.float32)
    with pytest.raises(ValueError, match=r"\(A, H, W\)"):
        select_height(np.zeros((4, 5)), np.zeros((4, 5)))
    with pytest.raises(ValueError, match="modulation must have the shape"):
        select_height(h, np.zeros((2, 4, 5)))
    with pytest.raises(ValueError, match="min_agree"):
        select_height(h, h, min_agree=0)
    with pytest.raises(ValueError, match="min_agree"):
        select_height(h, h, min_agree=2.5)
    with pytest.raises(ValueError, match="tolerance_mm"):
        select_height(h, h, tolerance_mm=-0.1)
    with pytest.raises(ValueError, match="tolerance_mm"):
        select_height_reference(h, h, tolerance_mm=np.ones((5, 4)))
    with pytest.raises(ValueError, match="min_relative_modulation"):
        select_height(h, h, min_relative_modulation=1.5)
    with pytest.raises(ValueError, match="min_modulation"):
        select_height(h, h, min_modulation=-1.0)


@pytest.mark.parametrize("n_az,generic", [(12, True), (20, False), (5, False)])
def test_selection_generic_and_unrolled_kernels_match_reference(n_az, generic):
    rng = np.random.default_rng(n_az)
    shape = (17, 23)
    h = rng.uniform(0, 3, shape)[None] + 0.01 * rng.standard_normal((n_az,) + shape)
    out = rng.uniform(size=h.shape) < 0.2
    h[out] += rng.uniform(0.3, 1.0, out.sum())
    h[rng.uniform(size=h.shape) < 0.25] = np.nan
    w = rng.uniform(0.05, 1.0, h.shape)
    h, w = h.astype(np.float32), w.astype(np.float32)
    res = sl.SelectKernel(h, w, min_agree=3, tolerance_mm=0.05, generic=generic).launch()
    ref = select_height_reference(h, w, min_agree=3, tolerance_mm=0.05)
    assert np.array_equal(res.n_agree, ref.n_agree) and np.array_equal(res.n_valid, ref.n_valid)
    np.testing.assert_allclose(res.height, ref.height, atol=SELECT_TOL_MM, equal_nan=True)
    np.testing.assert_allclose(res.uncertainty, ref.uncertainty, atol=SELECT_TOL_MM, equal_nan=True)
