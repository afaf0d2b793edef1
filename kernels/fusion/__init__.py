"""Fusion of photometric normals and structured-light height.

Two families of methods (see ``README.md``, Fusion):

* the paper's (Hahn, Baldwin & Duncan 2007, Section 3C, Eq. 9-15): a 4x4 Fried block start
  (:mod:`.fried`), a median-filtered structured-light height (:mod:`.median`) and sweeps of the
  update rule, Jacobi (``paper``) or red-black SOR (``sor``) on the same energy
  (:mod:`.paper`, references in :mod:`.paper_reference`);
* ``lsq``: one weighted least-squares problem over the whole map (positions and
  forward-difference normal constraints, weights from the measured uncertainties,
  discontinuities cut), solved by multigrid-preconditioned conjugate gradients
  (:mod:`.lsq`, its options and result in :mod:`.lsq_options`, :mod:`.multigrid`, the rim
  test :mod:`.rim`; scipy.sparse reference in :mod:`.lsq_reference`), its
  surface's normals (:mod:`.surface`) and the frequency split report (:mod:`.bands`).

This package only re-exports; public functions take and return numpy arrays, and each kernel
has a prepare/launch object that allocates device buffers once (:class:`SweepSolver`,
:class:`FriedStart`, :class:`MedianFilter`, :class:`LsqSolver`).
"""

from ._common import METHODS
from .bands import frequency_bands
from .fill import push_pull_fill, push_pull_fill_reference, unanchored_holes
from .fried import FriedStart, fried_block_start, fried_block_start_reference
from .lsq import fuse_lsq
from .lsq_options import LSQ_DEFAULTS, LsqResult, estimate_sl_sigma
from .lsq_reference import fuse_lsq_reference, lsq_terms_reference, normal_matrix_reference
from .median import MEDIAN_MAX_SIZE, MedianFilter, median_filter_sl, median_filter_sl_reference
from .multigrid import COARSE_SCALE, LsqSolver, SolveResult, apply_operator_reference
from .paper import (
    DEFAULT_OMEGA,
    FusionResult,
    SweepProblem,
    SweepResult,
    SweepSolver,
    fuse_height,
    fusion_sweep,
    sweep_problem,
)
from .paper_reference import fusion_energy, fusion_sweep_reference
from .slopes import MIN_NORMAL_Z, photometric_slopes
from .surface import surface_normals, surface_normals_reference

FUSION_METHODS = ("lsq", "paper", "sor")
"""Every fusion method: ``lsq`` (:func:`fuse_lsq`), ``paper`` and ``sor`` (:func:`fuse_height`)."""

__all__ = [
    "COARSE_SCALE",
    "DEFAULT_OMEGA",
    "FUSION_METHODS",
    "FriedStart",
    "FusionResult",
    "LSQ_DEFAULTS",
    "LsqResult",
    "LsqSolver",
    "MEDIAN_MAX_SIZE",
    "METHODS",
    "MedianFilter",
    "MIN_NORMAL_Z",
    "SolveResult",
    "SweepProblem",
    "SweepResult",
    "SweepSolver",
    "apply_operator_reference",
    "estimate_sl_sigma",
    "frequency_bands",
    "fried_block_start",
    "fried_block_start_reference",
    "fuse_height",
    "fuse_lsq",
    "fuse_lsq_reference",
    "fusion_energy",
    "fusion_sweep",
    "fusion_sweep_reference",
    "lsq_terms_reference",
    "median_filter_sl",
    "median_filter_sl_reference",
    "normal_matrix_reference",
    "photometric_slopes",
    "push_pull_fill",
    "push_pull_fill_reference",
    "surface_normals",
    "surface_normals_reference",
    "sweep_problem",
    "unanchored_holes",
]
