"""Structured light (paper Eq. 6-8, Section 3B): phase estimation, phase-error compensation,
temporal unwrapping, phase to height, and the choice of one height per pixel over the azimuths.

Public functions take and return numpy arrays (or small frozen dataclasses of them).  Each
Taichi kernel has a public prepare/launch object (inputs checked and converted once, outputs
allocated once, :meth:`launch` runs the kernel only) and a plain numpy reference beside it
(``*_reference``), which the tests compare with and the benchmarks time.

Modules
-------
``phase``
    :func:`estimate_phase` (``"lsq"`` N-step least squares, ``"four_step"``, ``"carre"``),
    :class:`PhaseKernel`, :class:`LsqKernel`.
``steps``
    :func:`estimate_phase_steps`: the steps actually projected.
``carre``
    :func:`carre_phase`, :class:`CarreKernel`, :func:`estimate_carre_step` and the four-frame
    numpy helpers :func:`carre_step`, :func:`fringe_mean`, :func:`fringe_mean_coefficients`.
``ripple``
    :func:`estimate_phase_error`, :func:`estimate_mean_ripple`, :func:`estimate_ratio_ripple`
    (a flat plane's phase error and fringe-mean ripple as :class:`HarmonicCurve`),
    :func:`compensable`.
``compensation``
    :class:`CompensationKernel`, :func:`compensate_phase`: their removal.
``unwrap``
    :func:`phase_difference`, :func:`unwrap_phase`, :class:`UnwrapKernel`.
``height``
    :func:`geometric_height_per_radian`, :func:`calibrate_height_per_radian`,
    :func:`phase_to_height`.
``select``
    :func:`select_height`, :class:`SelectKernel`.

The stages stream: a phase estimator takes the N frames of one (azimuth, period);
:func:`unwrap_phase` the L wrapped phase differences of one azimuth; :func:`select_height` the
A per-azimuth heights of a scan.  Images are ``(H, W)``, stacks ``(N, H, W)`` (plane, row,
column), all float32 unless stated.

Conventions
-----------
The frame, units and 0-based indices of kernels/CONVENTIONS.md; the fringes as the scan format
defines them (acquisition/SCAN_FORMAT.md section 6).  Frame k = 0..N-1 of period p at azimuth
phi is ``I_k = A + B cos(Phi + k delta)`` with ``Phi = 2 pi s / p`` and, for
``phase_increases = "toward_light"``, ``s = x cos(phi) + y sin(phi) - h tan(theta)`` on the
object (x = +column, y = -row, mm).  The object minus reference phase difference is therefore
``dphi = -2 pi h tan(theta) / p`` (``+`` for ``"away_from_light"``) and ``h = c dphi`` with
``c = -p / (2 pi tan(theta))`` (``+p / ...`` for ``"away_from_light"``).  Every estimator
returns ``Phi``, the phase of frame 0.
"""

from .carre import (
    CARRE_FRAMES,
    PHASE_OUTPUTS,
    CarreKernel,
    CarreResult,
    PhaseResult,
    carre_phase,
    carre_phase_reference,
    carre_step,
    estimate_carre_step,
    fringe_mean,
    fringe_mean_coefficients,
)
from .compensation import (
    CompensationKernel,
    compensate_phase,
    compensate_phase_reference,
    correct_mean_reference,
    newton_steps,
)
from .height import (
    PHASE_INCREASES,
    HeightCalibration,
    calibrate_height_per_radian,
    geometric_height_per_radian,
    phase_to_height,
)
from .phase import (
    DEFAULT_ESTIMATOR,
    ESTIMATORS,
    MAX_FRAMES,
    LsqKernel,
    PhaseKernel,
    estimate_phase,
    estimate_phase_reference,
    four_step_phase,
    lsq_phase,
    lsq_weights,
    mean_variance_factor,
)
from .ripple import (
    HarmonicCurve,
    compensable,
    estimate_mean_ripple,
    estimate_phase_error,
    estimate_ratio_ripple,
    fringe_period_px,
    ripple_orders,
)
from .select import (
    SELECT_UNROLL_MAX_AZIMUTHS,
    HeightSelection,
    SelectKernel,
    select_height,
    select_height_reference,
)
from .steps import PhaseSteps, estimate_phase_steps, estimate_phase_steps_reference
from .unwrap import (
    DEFAULT_ORDER_TOLERANCE_RAD,
    UnwrapKernel,
    UnwrapResult,
    phase_difference,
    unwrap_phase,
    unwrap_phase_reference,
)

__all__ = [
    "CARRE_FRAMES",
    "CarreKernel",
    "CarreResult",
    "CompensationKernel",
    "DEFAULT_ESTIMATOR",
    "DEFAULT_ORDER_TOLERANCE_RAD",
    "ESTIMATORS",
    "HarmonicCurve",
    "HeightCalibration",
    "HeightSelection",
    "LsqKernel",
    "MAX_FRAMES",
    "PHASE_INCREASES",
    "PHASE_OUTPUTS",
    "PhaseKernel",
    "PhaseResult",
    "PhaseSteps",
    "SELECT_UNROLL_MAX_AZIMUTHS",
    "SelectKernel",
    "UnwrapKernel",
    "UnwrapResult",
    "calibrate_height_per_radian",
    "carre_phase",
    "carre_phase_reference",
    "carre_step",
    "compensable",
    "compensate_phase",
    "compensate_phase_reference",
    "correct_mean_reference",
    "estimate_carre_step",
    "estimate_mean_ripple",
    "estimate_phase",
    "estimate_phase_error",
    "estimate_phase_reference",
    "estimate_phase_steps",
    "estimate_phase_steps_reference",
    "estimate_ratio_ripple",
    "four_step_phase",
    "fringe_mean",
    "fringe_mean_coefficients",
    "fringe_period_px",
    "geometric_height_per_radian",
    "lsq_phase",
    "lsq_weights",
    "mean_variance_factor",
    "newton_steps",
    "phase_difference",
    "phase_to_height",
    "ripple_orders",
    "select_height",
    "select_height_reference",
    "unwrap_phase",
    "unwrap_phase_reference",
]
