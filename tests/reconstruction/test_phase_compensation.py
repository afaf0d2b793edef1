"""Phase-error compensation from the reference plane (issue 13, item 2), against analytic truth.

Frames are synthesized in numpy through a projector gamma (a known harmonic content, see
tests/kernels/test_phase_estimators.py): a flat reference plane whose phase is a tilted ramp, and an
object whose phase is that ramp plus a smooth bump, with its own albedo texture.  The curve is
estimated on the reference alone and removed from both; the ripple left, measured against the
true phase as the Fourier series at the estimator's orders, must drop below 10 % of the
uncompensated ripple (the done-when figure with gamma 2.2 alone).
"""

import math

import numpy as np
import pytest

from acquisition.reconstruction.fringe_phases import FringeMean
from acquisition.reconstruction.pipeline import merge_fringe_means
from kernels.structured_light import (
    CompensationKernel,
    HarmonicCurve,
    compensable,
    compensate_phase,
    compensate_phase_reference,
    correct_mean_reference,
    estimate_phase,
    estimate_phase_error,
    estimate_ratio_ripple,
    ripple_orders,
)
from tests.kernels.test_phase_estimators import gamma_harmonics

RESIDUAL_FRACTION_MAX = 0.10  # done-when: ripple after < 10 % of before (gamma 2.2 alone)
KERNEL_TOL = 2e-5  # rad: LUT kernel vs the curve itself
SHAPE = (240, 320)
PERIOD_PX = 13.7


def _wrap(a):
    return np.angle(np.exp(1j * np.asarray(a, dtype=np.float64)))


def _gamma_frames(phi, n, gamma=2.2, albedo=1.0, black=0.0, noise=0.002, seed=0):
    k = np.arange(n).reshape(n, 1, 1)
    v = 0.5 + 0.5 * np.cos(phi + 2 * np.pi * k / n)
    f = albedo * (black + (1 - black) * v**gamma)
    rng = np.random.default_rng(seed)
    return (f + noise * rng.standard_normal(f.shape)).astype(np.float32)


def _scene(seed=0):
    yy, xx = np.mgrid[0 : SHAPE[0], 0 : SHAPE[1]].astype(np.float64)
    ref = 2 * np.pi * (0.93 * xx + 0.37 * yy) / PERIOD_PX + 0.3
    bump = 6.0 * np.exp(-(((xx - 170) / 60) ** 2 + ((yy - 110) / 45) ** 2))
    obj = ref + bump
    rng = np.random.default_rng(seed)
    albedo = 0.45 + 0.3 * (0.5 + 0.5 * np.sin(xx / 23.0) * np.cos(yy / 31.0))
    albedo = albedo * (1 + 0.02 * rng.standard_normal(SHAPE))
    return ref, obj, albedo


def ripple_rms(err, phi, orders):
    """RMS of the Fourier series of err in phi at ``orders`` (least squares over the pixels)."""
    t = phi.reshape(-1)
    cols = [np.ones_like(t)]
    for m in orders:
        cols += [np.cos(m * t), np.sin(m * t)]
    d = np.stack(cols, axis=1)
    c, *_ = np.linalg.lstsq(d, err.reshape(-1), rcond=None)
    return math.sqrt(0.5 * float(np.sum(c[1:] ** 2)))


@pytest.mark.parametrize("n", [4, 3])
def test_gamma_ripple_is_removed_on_the_reference_and_the_object(n):
    ref_phi, obj_phi, albedo = _scene()
    ref = estimate_phase(_gamma_frames(ref_phi, n, seed=1))
    obj = estimate_phase(_gamma_frames(obj_phi, n, albedo=albedo, seed=2))
    orders = ripple_orders("lsq", n)
    assert orders[0] == n
    curve = estimate_phase_error(ref.phase, harmonics=orders)
    assert curve is not None and curve.validated_rms < 0.1 * curve.rms
    # the analytic first-order ripple (B_{N+1} - B_{N-1}) / B_1 sin(N Phi)
    b = gamma_harmonics(2.2, n + 1)
    amp = abs(b[n + 1] - b[n - 1])
    i = curve.orders.index(n)
    assert np.hypot(*curve.coefficients[i]) == pytest.approx(amp, rel=0.1)
    for truth, res in ((ref_phi, ref), (obj_phi, obj)):
        before = ripple_rms(_wrap(res.phase - truth), _wrap(truth), orders)
        fixed = compensate_phase(res.phase, curve)
        after = ripple_rms(_wrap(fixed - truth), _wrap(truth), orders)
        assert before > 0.5 * amp / math.sqrt(2)
        assert after < RESIDUAL_FRACTION_MAX * before, (n, before, after)
        # and the phase itself is no worse anywhere than its noise allows
        assert np.sqrt(np.mean(_wrap(fixed - truth) ** 2)) < np.sqrt(
            np.mean(_wrap(res.phase - truth) ** 2)
        )


def test_height_ripple_of_the_phase_difference_drops():
    """What the height sees: the object minus reference phase difference."""
    ref_phi, obj_phi, albedo = _scene(seed=3)
    ref = estimate_phase(_gamma_frames(ref_phi, 4, seed=4)).phase
    obj = estimate_phase(_gamma_frames(obj_phi, 4, albedo=albedo, seed=5)).phase
    curve = estimate_phase_error(ref, harmonics=ripple_orders("lsq", 4))
    truth = obj_phi - ref_phi
    raw = _wrap(obj - ref - truth)
    fixed = _wrap(compensate_phase(obj, curve) - compensate_phase(ref, curve) - truth)
    # the ripple lives at 4 x the object's and the reference's phases
    for phi in (obj_phi, ref_phi):
        before = ripple_rms(raw, _wrap(phi), (4, 8))
        after = ripple_rms(fixed, _wrap(phi), (4, 8))
        assert after < RESIDUAL_FRACTION_MAX * before


def test_compensation_kernel_matches_reference_and_inverts():
    curve = HarmonicCurve(
        orders=(4, 8),
        coefficients=np.array([[0.02, -0.01], [0.004, 0.003]]),
        samples=0,
        period_px=10.0,
        residual_rms=0.0,
    )
    rng = np.random.default_rng(0)
    truth = rng.uniform(-np.pi, np.pi, (37, 91))
    measured = _wrap(truth + curve(truth)).astype(np.float32)
    measured[3, 4] = np.nan
    for per_pixel in (False, True):
        got = CompensationKernel(curve, per_pixel=per_pixel).phase(measured)
        ref = compensate_phase_reference(measured, curve)
        assert np.array_equal(np.isnan(got), np.isnan(ref)) and np.isnan(got[3, 4])
        ok = ~np.isnan(ref)
        assert np.abs(_wrap(got[ok] - ref[ok])).max() < KERNEL_TOL
        # two fixed-point steps invert Phi + e(Phi) to ~|e'|^2 |e|
        assert np.abs(_wrap(got[ok] - truth[ok])).max() < 2e-4
    # the mean correction
    mean = rng.uniform(0.2, 0.8, truth.shape).astype(np.float32)
    got = CompensationKernel(None, mean_curve=curve).mean(mean, truth.astype(np.float32))
    np.testing.assert_allclose(
        got, correct_mean_reference(mean, truth.astype(np.float32), curve), rtol=1e-4
    )
    assert compensate_phase(measured, None) is not None  # no curve: the phase unchanged


def test_only_reproducible_invertible_curves_are_compensable():
    def curve(coef, validated):
        return HarmonicCurve(
            orders=(3,),
            coefficients=np.array([coef]),
            samples=1,
            period_px=10.0,
            residual_rms=0.0,
            validated_rms=validated,
        )

    assert compensable(curve([0.05, 0.0], 0.001)) == (True, "")
    ok, why = compensable(curve([0.05, 0.0], 0.03))  # halves disagree: noise
    assert not ok and "reproducible" in why
    ok, why = compensable(curve([0.3, 0.0], 0.001))  # 1 + e' = 1 - 0.9 somewhere
    assert not ok and "folds" in why
    assert compensable(curve([0.25, 0.0], 0.001))[0]  # 1 + e' >= 0.25: Newton inverts it
    ok, why = compensable(curve([0.34, 0.0], 0.001))
    assert not ok and "folds" in why
    assert not compensable(None)[0]


def test_a_lattice_sampled_plane_keeps_only_identifiable_orders():
    """Fringes along the pixel columns with a whole number of pixels per period: the plane's
    phase takes 12 values, on which orders 8, 12, 16 coincide with 4 or a constant."""
    yy, xx = np.mgrid[0:200, 0:200].astype(np.float64)
    phi = 2 * np.pi * xx / 12.0
    res = estimate_phase(_gamma_frames(phi, 4, seed=7))
    curve = estimate_phase_error(res.phase, harmonics=ripple_orders("lsq", 4))
    assert curve.orders == (4,)
    assert curve.rms < 0.05
    fixed = compensate_phase(res.phase, curve)
    err_before = np.sqrt(np.mean(_wrap(res.phase - phi) ** 2))
    assert np.sqrt(np.mean(_wrap(fixed - phi) ** 2)) < err_before


def test_too_few_fringes_give_no_curve():
    yy, xx = np.mgrid[0:100, 0:100].astype(np.float64)
    res = estimate_phase(_gamma_frames(2 * np.pi * xx / 80.0, 4))
    assert estimate_phase_error(res.phase) is None
    with pytest.raises(ValueError, match="harmonics"):
        estimate_phase_error(res.phase, harmonics=0)
    with pytest.raises(ValueError, match="valid must be"):
        estimate_phase_error(res.phase, np.ones((3, 3), bool))


# ----------------------------------------------------------------------------------------------
# The fringe mean's ripple and the photometric guard
# ----------------------------------------------------------------------------------------------


def test_fringe_mean_ripple_matches_the_harmonic_content_and_is_corrected():
    g, n = 2.6, 3  # the 3-step mean keeps harmonics 3, 6, ...: a visible ripple
    ref_phi, obj_phi, albedo = _scene(seed=8)
    frames = _gamma_frames(obj_phi, n, gamma=g, albedo=albedo, noise=0.0005, seed=9)
    res = estimate_phase(frames)
    white = (albedo * 1.0).astype(np.float32)  # the same light, a uniform pattern of 1
    # the mean of N steps is the profile's mean plus harmonics kN: relative ripple B3 / B0
    b = gamma_harmonics(g, 6)
    rel = b[3] / b[0]
    q = res.mean / white
    curve = estimate_ratio_ripple(q, obj_phi.astype(np.float32), harmonics=(3, 6))
    assert np.hypot(*curve.coefficients[0]) == pytest.approx(abs(rel), rel=0.05)
    # the quotient taken on the sampled pixels only is the same fit, bit for bit
    sampled = estimate_ratio_ripple(
        res.mean, obj_phi.astype(np.float32), harmonics=(3, 6), denominator=white
    )
    assert np.array_equal(sampled.coefficients, curve.coefficients)
    assert sampled.samples == curve.samples and sampled.residual_rms == curve.residual_rms
    # merge: corrected, then used (what remains is below the tolerance)
    fm = FringeMean(1.0, res.mean, 1.0 / n, obj_phi.astype(np.float32), (3, 6), 2 * np.pi / n)
    stats = []
    merged = merge_fringe_means(white, [fm], 0.0, stats, max_ripple=0.1 * abs(rel))
    (s,) = stats
    assert s["used"] and s["ripple_corrected"]
    assert s["ripple_rms_before"] > 0.5 * abs(rel) and s["ripple_rms_after"] < 0.1 * abs(rel)
    assert np.nanmax(np.abs(merged / white - 1)) < 0.2 * abs(rel) + 0.01
    # a tolerance the corrected mean cannot meet: the mean is left out
    stats = []
    merged = merge_fringe_means(white, [fm], 0.0, stats, max_ripple=1e-7)
    assert not stats[0]["used"] and "after correction" in stats[0]["reason"]
    np.testing.assert_allclose(merged, white, rtol=1e-6)
    # no guard: the legacy tuple form is averaged in as before
    stats = []
    merge_fringe_means(white, [(1.0, res.mean, 2 * np.pi / 3)], 0.0, stats)
    assert stats[0]["used"] and "ripple_rms_before" not in stats[0]
