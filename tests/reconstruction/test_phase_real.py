"""Phase estimators on real frames (issue 13's done-when): the flat board of data/fringes-real.

The reference is the 12-step least-squares phase; an estimator's error on a 4-frame set
(J = s, s+3, s+6, s+9, a 90-degree set) is its wrapped difference to the reference less a
degree-2 surface over the mask (acquisition/phase_real.py).  The 12-step phase's own error is
estimated from its two disjoint 6-step halves.  Skipped where the data is not present.
"""

import math

import numpy as np
import pytest

from acquisition.evaluation.phase_real import (
    FREQUENCIES,
    default_data_dir,
    frame_sets,
    load_board,
    phase_error_rms,
    surface_residual,
)
from kernels.structured_light import (
    DEFAULT_ESTIMATOR,
    compensable,
    compensate_phase,
    estimate_phase,
    estimate_phase_error,
    ripple_orders,
)

DATA = default_data_dir()
needs_data = pytest.mark.skipif(
    not (DATA / "plane").is_dir(), reason=f"real fringe data not found at {DATA}"
)

DEFAULT_4_FRAME_MAX_RAD = 0.015  # done-when: the default estimator, any 90-degree 4-frame set
LSQ_12_MAX_RAD = 0.010  # done-when: 12-step least squares
CARRE_MIN_RATIO = 10.0  # Carré's error is many times the known-step estimators'


@pytest.fixture(scope="module")
def board():
    return load_board(DATA, FREQUENCIES)


@pytest.fixture(scope="module")
def references(board):
    return {f: estimate_phase(s, estimator="lsq").phase for f, s in board.frames.items()}


@pytest.mark.slow
@needs_data
@pytest.mark.parametrize("frequency", FREQUENCIES)
def test_default_estimator_on_every_90_degree_set(board, references, frequency):
    stack, ref = board.frames[frequency], references[frequency]
    assert DEFAULT_ESTIMATOR == "lsq"
    for idx in frame_sets(4):
        offset = math.radians(30.0 * idx[0])
        res = estimate_phase(stack[idx])  # the default estimator
        rms = phase_error_rms(res.phase, ref, offset, board.mask)
        assert rms <= DEFAULT_4_FRAME_MAX_RAD, (frequency, idx, rms)
        # and with the pipeline's compensation, curve estimated on the board (the flat plane),
        # removed where the pipeline would remove it (reproducible and invertible)
        curve = estimate_phase_error(res.phase, board.mask, harmonics=ripple_orders("lsq", 4))
        assert curve is not None and curve.rms < 0.01
        ok, _ = compensable(curve)
        rms_c = phase_error_rms(
            compensate_phase(res.phase, curve if ok else None), ref, offset, board.mask
        )
        assert rms_c <= DEFAULT_4_FRAME_MAX_RAD, (frequency, idx, rms_c)
        # the textbook 4-step formula is the same estimate
        four = estimate_phase(stack[idx], estimator="four_step").phase
        assert np.nanmax(np.abs(np.angle(np.exp(1j * (four - res.phase))))) < 1e-5


@needs_data
@pytest.mark.parametrize("frequency", FREQUENCIES)
def test_twelve_step_least_squares_error_from_its_halves(board, frequency):
    stack = board.frames[frequency]
    odd = estimate_phase(stack[0::2]).phase
    even = estimate_phase(stack[1::2]).phase
    half = 0.5 * np.angle(np.exp(1j * (even - odd - math.radians(30.0))))
    _, rms = surface_residual(half, board.mask)
    assert 0.001 < rms <= LSQ_12_MAX_RAD, rms  # noise is there, and small


@pytest.mark.slow
@needs_data
def test_carre_is_far_worse_on_the_real_board(board, references):
    stack, ref = board.frames[4], references[4]
    idx = frame_sets(4)[0]
    carre = estimate_phase(stack[idx], estimator="carre")
    lsq = estimate_phase(stack[idx])
    # the second harmonic drags Carré's step estimate away from the projected 90 degrees
    assert math.degrees(carre.step_rad) > 92.0
    e_carre = phase_error_rms(carre.phase, ref, 0.0, board.mask)
    e_lsq = phase_error_rms(lsq.phase, ref, 0.0, board.mask)
    assert e_carre > CARRE_MIN_RATIO * e_lsq, (e_carre, e_lsq)
    # and its error is no function of the phase that could be removed: it folds the phase over
    curve = estimate_phase_error(carre.phase, board.mask, harmonics=ripple_orders("carre", 4))
    ok, why = compensable(curve)
    assert not ok and "folds the phase over" in why
