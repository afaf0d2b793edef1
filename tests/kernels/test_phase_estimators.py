"""Phase estimators (issue 13): N-step least squares, the 4-step formula and Carré, kernels against
their numpy references and against analytic fringes, including fringes through a projector
gamma, whose harmonic content is known in closed form.

A sinusoid 1/2 + 1/2 cos(psi) through I = v^gamma is cos(psi/2)^(2 gamma), whose Fourier
coefficients are c_m / c_0 = Gamma(g + 1)^2 / (Gamma(g + m + 1) Gamma(g - m + 1)), g = gamma.
N-step least squares cancels the harmonics 2 .. N - 2; harmonics N - 1 and N + 1 leave the
phase error e(Phi) = (B_{N+1} - B_{N-1}) / B_1 sin(N Phi) to first order.
"""

import math

import numpy as np
import pytest
from scipy.special import gammaln

from kernels import structured_light as sl
from kernels.structured_light import (
    PhaseKernel,
    estimate_phase,
    estimate_phase_reference,
    estimate_phase_steps,
    estimate_phase_steps_reference,
    lsq_weights,
)

PHASE_TOL = 1e-5  # rad: noise-free analytic fringes (float32)
KERNEL_PHASE_TOL = 1e-5  # rad: kernel vs numpy reference, same frames
AMPLITUDE_TOL = 1e-5
STEP_TOL_DEG = 0.05  # measured steps of noise-free frames with harmonics
RIPPLE_REL_TOL = 0.05  # measured vs first-order analytic harmonic ripple


def _wrap(a):
    return np.angle(np.exp(1j * np.asarray(a, dtype=np.float64)))


def gamma_harmonics(g: float, m_max: int) -> np.ndarray:
    """B_m / B_1, m = 0..m_max, of cos(psi/2)^(2g) = (1/2 + 1/2 cos psi)^g (B_0 = the mean /
    B_1)."""
    m = np.arange(m_max + 1)
    with np.errstate(invalid="ignore"):
        # c_m / c_0 with Gamma of a negative non-integer argument: use the reflection through
        # the sign of prod (g - k) for k < m
        logc = 2 * gammaln(g + 1) - gammaln(g + m + 1)
        sign = np.ones(m.size)
        ratio = np.empty(m.size)
        for k in m:
            # c_k / c_0 = prod_{j=1..k} (g - j + 1) / (g + j)
            ratio[k] = np.prod([(g - j + 1) / (g + j) for j in range(1, k + 1)])
    del logc, sign
    b = 2 * ratio
    b[0] = 1.0
    return b / b[1]


def _frames(phi, n, step=None, a=0.5, b=0.3, gamma=None, black=0.0, noise=0.0, seed=0):
    step = 2 * np.pi / n if step is None else step
    k = np.arange(n).reshape(n, 1, 1)
    if gamma is None:
        f = a + b * np.cos(phi + k * step)
    else:  # a projector response: the pattern 1/2 + 1/2 cos through v^gamma, then a, b
        v = 0.5 + 0.5 * np.cos(phi + k * step)
        f = a * (black + (1 - black) * v**gamma)
    rng = np.random.default_rng(seed)
    return (f + noise * rng.standard_normal(f.shape)).astype(np.float32)


def _random_phase(shape=(24, 70), seed=1):
    return np.random.default_rng(seed).uniform(-np.pi, np.pi, shape)


def assert_same_phase_result(res, ref):
    """A phase kernel's result equals its numpy reference's (NaNs, wrapped phase, modulation,
    mean, ratio, saturation); test_structured_light uses it for Carré too."""
    for name in ("phase", "modulation", "mean", "ratio"):
        x, y = getattr(res, name), getattr(ref, name)
        assert np.array_equal(np.isnan(x), np.isnan(y)), name
    ok = ~np.isnan(ref.phase)
    assert np.abs(_wrap(res.phase[ok] - ref.phase[ok])).max() < KERNEL_PHASE_TOL
    for name in ("modulation", "mean", "ratio"):
        np.testing.assert_allclose(
            getattr(res, name)[ok],
            getattr(ref, name)[ok],
            atol=AMPLITUDE_TOL,
            rtol=1e-5,
            err_msg=name,
        )
    assert np.array_equal(res.saturated, ref.saturated)


# ----------------------------------------------------------------------------------------------
# Kernels against references and analytic fringes
# ----------------------------------------------------------------------------------------------


# each step count is its own kernel variant (~1 s to build): the quick run keeps 4 and 12
@pytest.mark.parametrize(
    "n",
    [
        pytest.param(3, marks=pytest.mark.slow),
        4,
        pytest.param(5, marks=pytest.mark.slow),
        pytest.param(6, marks=pytest.mark.slow),
        12,
    ],
)
@pytest.mark.parametrize("per_pixel", [False, True])
def test_lsq_kernel_matches_reference_and_truth(n, per_pixel):
    phi = _random_phase()
    f = _frames(phi, n)
    f[1, 3, 5] = np.nan
    f[0, 7, 9] = 0.95  # saturated, finite
    res = PhaseKernel(f, estimator="lsq", saturation=0.9, per_pixel=per_pixel).launch()
    ref = estimate_phase_reference(f, estimator="lsq", saturation=0.9)
    assert_same_phase_result(res, ref)
    ok = np.ones(phi.shape, bool)
    ok[3, 5] = ok[7, 9] = False
    assert np.abs(_wrap(res.phase[ok] - phi[ok])).max() < PHASE_TOL
    np.testing.assert_allclose(res.modulation[ok], 0.3, atol=AMPLITUDE_TOL)
    np.testing.assert_allclose(res.mean[ok], 0.5, atol=AMPLITUDE_TOL)
    assert np.isnan(res.phase[3, 5]) and res.saturated[3, 5] and res.saturated[7, 9]
    assert res.estimator == "lsq" and res.step_rad == pytest.approx(2 * np.pi / n)


def test_four_step_is_the_textbook_formula_and_lsq_equals_it():
    phi = _random_phase(seed=4)
    f = _frames(phi, 4, noise=0.01)
    four = estimate_phase(f, estimator="four_step")
    textbook = np.arctan2(f[3] - f[1], f[0] - f[2])
    assert np.abs(_wrap(four.phase - textbook)).max() < KERNEL_PHASE_TOL
    lsq = estimate_phase(f)
    assert np.abs(_wrap(four.phase - lsq.phase)).max() < KERNEL_PHASE_TOL
    assert_same_phase_result(four, estimate_phase_reference(f, estimator="four_step"))
    np.testing.assert_allclose(four.mean, f.mean(axis=0), atol=1e-6)


@pytest.mark.parametrize("step_deg", [60.0, 75.0, 110.0])
def test_lsq_with_a_known_step_that_is_not_2pi_over_n(step_deg):
    phi = _random_phase(seed=2)
    step = math.radians(step_deg)
    f = _frames(phi, 4, step=step)
    res = estimate_phase(f, step_rad=step)
    assert np.abs(_wrap(res.phase - phi)).max() < PHASE_TOL
    steps = step * np.arange(4) + np.array([0.0, 0.02, -0.01, 0.03])  # per-frame steps
    k = np.arange(4).reshape(4, 1, 1)
    f2 = (0.5 + 0.3 * np.cos(phi + steps.reshape(4, 1, 1) + 0 * k)).astype(np.float32)
    res2 = estimate_phase(f2, steps_rad=steps)
    assert np.abs(_wrap(res2.phase - phi)).max() < PHASE_TOL


def test_selected_outputs_only():
    f = _frames(_random_phase(seed=5), 4)
    res = estimate_phase(f, outputs=("phase", "mean"))
    full = estimate_phase(f)
    assert res.modulation is None and res.ratio is None and res.saturated is None
    np.testing.assert_allclose(res.phase, full.phase, atol=KERNEL_PHASE_TOL)
    np.testing.assert_allclose(res.mean, full.mean, atol=AMPLITUDE_TOL)


def test_estimator_errors():
    f4 = _frames(_random_phase(), 4)
    with pytest.raises(ValueError, match="estimator must be one of"):
        estimate_phase(f4, estimator="hariharan")
    with pytest.raises(ValueError, match=r"\(N, H, W\) with 3 <= N"):
        estimate_phase(f4[:2])
    with pytest.raises(ValueError, match="four_step estimator takes 4 frames"):
        estimate_phase(_frames(_random_phase(), 5), estimator="four_step")
    with pytest.raises(ValueError, match="90-degree step"):
        estimate_phase(f4, estimator="four_step", step_rad=1.0)
    with pytest.raises(ValueError, match="do not determine the phase"):
        lsq_weights(4, step_rad=np.pi)
    with pytest.raises(ValueError, match="steps_rad must be"):
        estimate_phase(f4, steps_rad=[0.0, 1.0])
    with pytest.raises(ValueError, match="frames must be"):
        estimate_phase(_frames(_random_phase(), 5), estimator="carre")
    with pytest.raises(ValueError, match="outputs must include 'phase'"):
        estimate_phase(f4, outputs=("mean",))


# ----------------------------------------------------------------------------------------------
# A projector gamma: the harmonic content and what each estimator makes of it
# ----------------------------------------------------------------------------------------------


def _ripple_coefficient(err, phi, m):
    """(a, b) of err = a cos(m phi) + b sin(m phi) + ... (least squares over the samples)."""
    d = np.stack([np.cos(m * phi), np.sin(m * phi), np.ones_like(phi)], axis=-1).reshape(-1, 3)
    c, *_ = np.linalg.lstsq(d, err.reshape(-1), rcond=None)
    return c[0], c[1]


@pytest.mark.parametrize("n", [3, 4, 6])
def test_gamma_ripple_matches_the_harmonic_content(n):
    g = 2.2
    b = gamma_harmonics(g, 2 * n + 2)
    assert b[2] == pytest.approx((g - 1) / (g + 2), rel=1e-12)  # B2 / B1 = 1.2 / 4.2
    phi = np.linspace(-np.pi, np.pi, 4096, endpoint=False).reshape(64, 64)
    res = estimate_phase(_frames(phi, n, gamma=g, a=1.0))
    err = _wrap(res.phase - phi)
    a_c, b_s = _ripple_coefficient(err, phi, n)
    predicted = b[n + 1] - b[n - 1]  # first order: e = predicted sin(N Phi)
    assert abs(a_c) < 1e-3 * max(abs(predicted), 1e-3)
    assert b_s == pytest.approx(predicted, rel=RIPPLE_REL_TOL, abs=2e-5)
    # nothing at the orders least squares cancels (first order)
    for m in range(1, n):
        assert np.hypot(*_ripple_coefficient(err, phi, m)) < 0.02 * abs(predicted) + 2e-5


def test_carre_under_gamma_is_far_worse_than_least_squares():
    phi = _random_phase((64, 128), seed=9)
    f = _frames(phi, 4, gamma=2.2, a=1.0, noise=0.002)
    e_lsq = _wrap(estimate_phase(f).phase - phi)
    carre = estimate_phase(f, estimator="carre")
    e_carre = _wrap(carre.phase - phi - np.median(_wrap(carre.phase - phi)))
    assert np.sqrt(np.mean(e_lsq**2)) < 0.015
    assert np.sqrt(np.mean(e_carre**2)) > 5 * np.sqrt(np.mean(e_lsq**2))


# ----------------------------------------------------------------------------------------------
# Measured phase steps
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("n, true_deg", [(4, 90.0), (4, 84.0), (6, 62.0), (3, 120.0)])
def test_measured_steps_are_not_biased_by_harmonics(n, true_deg):
    yy, xx = np.mgrid[0:96, 0:160]
    phi = 2 * np.pi * (0.9 * xx + 0.35 * yy) / 17.0
    frames = _frames(phi, n, step=math.radians(true_deg), gamma=2.2, a=1.0, noise=0.002)
    st = estimate_phase_steps(frames, nominal_step_rad=2 * np.pi / n)
    assert math.degrees(st.step_rad) == pytest.approx(true_deg, abs=STEP_TOL_DEG * 4)
    assert np.allclose(np.degrees(st.steps_rad), true_deg * np.arange(n), atol=0.5)
    ref = estimate_phase_steps_reference(frames, nominal_step_rad=2 * np.pi / n)
    assert st.step_rad == pytest.approx(ref.step_rad, abs=1e-4)
    assert st.pixels == ref.pixels == phi.size
    if n == 4 and true_deg == 90.0:
        # Carré's step estimate on the same frames drifts (second harmonic B2/B1 = 0.29)
        assert abs(math.degrees(sl.estimate_carre_step(frames)) - 90.0) > 2.0
    with pytest.raises(ValueError, match="no fringe modulation"):
        estimate_phase_steps(np.ones((n, 8, 8), np.float32))
