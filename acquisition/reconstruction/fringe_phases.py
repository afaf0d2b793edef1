"""One role's fringe phases at one azimuth (part of the structured-light stage,
:mod:`.structured_light`): for each period, coarsest first, the phase of its N frames by the
chosen estimator, the modulation, the step used and (on the reference plane) the steps
measured; the fringe means for the photometric images; the reference plane's phase-error
compensation; the reference phases of saved rig maps."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from kernels.structured_light import (
    CompensationKernel,
    PhaseKernel,
    compensable,
    estimate_phase_error,
    estimate_phase_steps,
    phase_difference,
    ripple_orders,
)

from ..errors import ReliefscanError
from ..scan import Scan
from .calibration import Calibration, CalibrationError
from .corrections import Corrector
from .preflight import ChecksConfig, check_fringes

if TYPE_CHECKING:
    from .structured_light import StructuredLightConfig

__all__ = ["FringeMean", "KNOWN_STEP_ESTIMATORS", "COMPENSATION_SAMPLES", "STEP_CHECK_MIN_PERIODS"]

KNOWN_STEP_ESTIMATORS = ("lsq", "four_step")
"""Estimators whose phases share one convention for a given step (the 4-step formula is the
least-squares solution of four 90-degree frames): reference phases of one serve the other."""

COMPENSATION_SAMPLES = 1 << 14
"""Reference-plane pixels (in windows) a phase-error curve is fitted on (its coefficients'
noise ~ sigma_phi sqrt(2 / samples): ~1e-4 rad at 0.01 rad phase noise)."""
STEP_SAMPLE_ROW_STRIDE = 8
STEP_SAMPLE_MIN_ROWS = 256
"""Every STEP_SAMPLE_ROW_STRIDE-th row of the reference frames (but at least this many rows)
measures the projected phase steps."""
STEP_CHECK_MIN_PERIODS = 3.0
"""A period with fewer fringes than this across the field does not judge the projected step
(the frame-wise regression needs the phase spread over many fringes)."""


@dataclass(frozen=True)
class FringeMean:
    """The fringe mean of one (azimuth, period) of the object, for the photometric images."""

    period_mm: float
    mean: np.ndarray
    """(H, W) float32 fringe mean A (corrected units), NaN where unusable."""
    variance_factor: float
    """var(A) / sigma^2 for independent frame noise sigma."""
    phase: np.ndarray
    """(H, W) float32 wrapped (compensated) phase: the abscissa of the mean's ripple."""
    orders: tuple
    """Fourier orders at which the estimator's mean can carry a ripple."""
    step_rad: float


@dataclass
class _RolePhases:
    phases: list  # per period (coarsest first), (H, W) float32
    modulation: list  # per period (H, W) float32 (None where not computed)
    steps: list  # per period: the step the estimator used (rad)
    measured: list  # per period: PhaseSteps or None
    means: list  # per period: FringeMean or None


def _group(scan: Scan, role: str, azimuth: float, period: float):
    frames = scan.select(role, azimuth_deg=azimuth, period_mm=period)
    n = scan.phase_steps(role)
    if len(frames) != n or n is None or n < 3:
        raise ReliefscanError(
            f"{scan.path}: {role} at azimuth {azimuth}°, period {period} mm: "
            f"expected {n} phase-step frames, found {len(frames)}"
        )
    return frames


def _estimator_step(config: StructuredLightConfig, nominal_rad: float, n: int, where: str):
    """The step passed to the estimator: the nominal one for the known-step estimators,
    None (estimated from the frames) for Carré."""
    if config.estimator == "carre":
        if n != 4:
            raise ReliefscanError(
                f"{where}: the carre estimator takes 4 phase steps, the scan "
                f"has {n}; use --phase-estimator lsq"
            )
        return None
    if config.estimator == "four_step" and (n != 4 or abs(nominal_rad - math.pi / 2) > 1e-6):
        raise ReliefscanError(
            f"{where}: the four_step estimator takes 4 steps of 90°, the scan "
            f"has {n} of {math.degrees(nominal_rad):g}°; use --phase-estimator "
            "lsq"
        )
    return nominal_rad


def _role_phases(
    scan: Scan,
    corrector: Corrector,
    config: StructuredLightConfig,
    role: str,
    azimuth: float,
    periods,
    *,
    steps: list | None = None,
    comps=None,
    measure_steps: bool = False,
    want_means: bool = False,
    all_modulations: bool = False,
    coarse_modulations: int = 0,
    checks: ChecksConfig | None = None,
) -> _RolePhases:
    """Phases of one role at one azimuth for every period (coarsest first).

    The modulation is kept for the finest period (and the ``coarse_modulations`` next coarser
    ones, for the coarse fallback; for every period: ``all_modulations``, when
    a recording wants it).

    ``steps``: per period, the estimator's step (Carré: the reference plane's estimate; None:
    estimate / nominal).  ``comps``: per period, a CompensationKernel or None.  Each group
    of frames must show fringes (:func:`~acquisition.reconstruction.preflight.check_fringes` with the run's
    ``config.min_modulation`` and ``checks``, the run's thresholds; default ones when None).
    """
    out = _RolePhases([], [], [], [], [])
    n_levels = len(periods)
    for i, p in enumerate(periods):
        frames = _group(scan, role, azimuth, p)
        where = f"{scan.path}: {role} at azimuth {azimuth}°, period {p} mm"
        n = len(frames)
        nominal = math.radians(frames[0].nominal_step_deg)
        stack = corrector.corrected_stack(frames)
        check_fringes(
            stack, frames, role, azimuth, p, config.min_modulation, checks or ChecksConfig()
        )
        measured = None
        g = scan.geometry
        if measure_steps and (
            max(g.height, g.width) * g.pixel_pitch_mm / float(p) >= STEP_CHECK_MIN_PERIODS
        ):
            try:
                stride = max(1, min(STEP_SAMPLE_ROW_STRIDE, g.height // STEP_SAMPLE_MIN_ROWS))
                measured = estimate_phase_steps(stack, nominal_step_rad=nominal, row_stride=stride)
            except ValueError:
                measured = None  # no modulation: nothing to report
        step = steps[i] if steps is not None else _estimator_step(config, nominal, n, where)
        finest = i == n_levels - 1
        keep_mod = all_modulations or i >= n_levels - 1 - coarse_modulations  # finest too
        outputs = (
            ("phase", "modulation", "mean")
            if (finest or want_means)
            else ("phase", "modulation")
            if keep_mod
            else ("phase",)
        )
        res = PhaseKernel(
            stack, estimator=config.estimator, step_rad=step, outputs=outputs
        ).launch()
        del stack
        phase = res.phase
        comp = comps[i] if comps is not None else None
        if comp is not None:
            phase = comp.phase(phase, out=phase)
        out.phases.append(phase)
        out.modulation.append(res.modulation if keep_mod else None)
        out.steps.append(float(res.step_rad))
        out.measured.append(measured)
        if want_means:
            vf = 1.0 / n if config.estimator != "carre" else _carre_mean_variance(res.step_rad)
            out.means.append(
                FringeMean(
                    float(p),
                    res.mean,
                    vf,
                    phase,
                    ripple_orders(config.estimator, n),
                    float(res.step_rad),
                )
            )
        else:
            out.means.append(None)
    return out


def _carre_mean_variance(step: float) -> float:
    from kernels.structured_light import fringe_mean_coefficients

    return fringe_mean_coefficients(step)[2]


def _compensations(
    config: StructuredLightConfig, ref: _RolePhases, n_steps: int, ref_modulation: np.ndarray | None
):
    """Per period a CompensationKernel (the finest period only) and the curve's report.

    The curve is fitted on the reference plane's finest phase where its modulation is at least
    half the median (the plane is uniform; shadows and the field's edge are left out)."""
    n_levels = len(ref.phases)
    comps = [None] * n_levels
    report = {"estimated": False}
    if not config.compensation:
        report["reason"] = "off"
        return comps, report, None
    phase = ref.phases[-1]
    valid = None
    if ref_modulation is not None:
        med = float(np.nanmedian(ref_modulation[::7, ::7]))
        with np.errstate(invalid="ignore"):
            valid = ref_modulation >= 0.5 * med  # NaN compares False
    curve = estimate_phase_error(
        phase,
        valid,
        harmonics=ripple_orders(config.estimator, n_steps),
        max_samples=COMPENSATION_SAMPLES,
    )
    ok, why = compensable(curve)
    if not ok:
        report["reason"] = why
        if curve is not None:
            report.update({"before_rms_rad": curve.rms, "validated_rms_rad": curve.validated_rms})
        return comps, report, None
    kern = CompensationKernel(curve)
    comps[-1] = kern
    ref.phases[-1] = kern.phase(phase, out=phase)
    report = {
        "estimated": True,
        "before_rms_rad": curve.rms,
        "after_rms_rad": curve.validated_rms,
        "curve": curve.to_json(),
    }
    return comps, report, curve


def _dphi_levels(obj_phases, ref_phases):
    """(L, H, W) wrapped object minus reference phases, each level written in place."""
    out = np.empty((len(obj_phases),) + np.shape(obj_phases[0]), np.float32)
    for i, (o, r) in enumerate(zip(obj_phases, ref_phases)):
        phase_difference(o, r, out=out[i])
    return out


def _reference(scan, corrector, config, azimuth, periods, measure_steps=True, checks=None):
    """The reference plane's phases at one azimuth, compensated, with the compensation."""
    ref = _role_phases(
        scan,
        corrector,
        config,
        "reference_fringe",
        azimuth,
        periods,
        measure_steps=measure_steps,
        checks=checks,
    )
    comps, report, curve = _compensations(
        config, ref, scan.phase_steps("reference_fringe"), ref.modulation[-1]
    )
    return ref, comps, report, curve


def _maps_reference(
    scan: Scan, config: StructuredLightConfig, calibration: Calibration, azimuth: float, periods
):
    """The saved rig maps' reference phases at one azimuth, compensated like measured ones."""
    maps = calibration.maps
    compatible = maps.estimator == config.estimator or {maps.estimator, config.estimator} <= set(
        KNOWN_STEP_ESTIMATORS
    )
    if not compatible:
        raise CalibrationError(
            f"{scan.path}: the rig maps in {maps.folder} hold reference phases of the "
            f"{maps.estimator!r} estimator, this reconstruction uses {config.estimator!r} (their "
            f"phase offsets differ); reconstruct with --phase-estimator {maps.estimator} or save "
            "the maps again (reliefscan calibrate ... --maps)"
        )
    phases, steps = maps.reference_phases(azimuth)
    phases[-1] = np.array(phases[-1], np.float32)  # its own copy: compensated in place
    ref = _RolePhases(
        list(phases), [None] * len(phases), list(steps), [None] * len(phases), [None] * len(phases)
    )
    comps, report, curve = _compensations(config, ref, scan.phase_steps("fringe"), None)
    return ref, comps, report, curve
