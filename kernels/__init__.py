"""Compute kernels: pure array in, array out (Taichi kernels and numpy references).

No I/O, logging or hardware here.  Taichi is initialized only by
:mod:`kernels.runtime`; importing this package does not initialize it.

Modules: ``runtime`` (Taichi init), ``frames`` (light directions in the one world frame),
``lambertian`` (subpackage: photometric stereo, Eq. 1–3), ``brdf`` (Ward model in numpy,
Eq. 4), ``ward`` (subpackage: Ward fit and normal search, Eq. 4–5), ``structured_light``
(subpackage: phase estimators — N-step least squares, the 4-step formula, Carré —
phase-error compensation, unwrapping, phase to height, selection, Eq. 6–8), ``fusion``
(subpackage: least-squares fusion, multigrid CG, and the paper's Eq. 9–15), ``color``
(Eq. 16–17), ``shadows`` (cast shadows of a height field), ``relight`` (relit views),
``deconvolution`` (subpackage: the camera PSF and its regularised inverses), ``parallel``
(how small loops and per-pixel numpy steps are shared over the CPU's cores).  Private
helpers shared by the kernel modules: ``_checks`` (argument checks), ``_tifuncs`` (tiny
``ti.func``s: the finite-value bit test, ...),
``_drop_rule`` (the photometric drop rule in numpy).

Frames, units and array layouts: ``kernels/CONVENTIONS.md``.  Kernels that benchmarks and
tests drive step by step have a public prepare/launch object (``lambertian.LambertianSolve``,
``ward.WardSearch``, ``ward.WardFitProblem``, ``structured_light.PhaseKernel``,
``CarreKernel``, ``UnwrapKernel``, ``SelectKernel``, ``CompensationKernel``,
``fusion.LsqSolver``, ``SweepSolver``, ``FriedStart``, ``MedianFilter``,
``deconvolution.TVDeconvolution``): inputs checked and laid out once, then launched; each
kernel has its numpy reference beside it.
"""

import os as _os

# Taichi prints a banner when it is imported; a lab's scripts and logs want quiet libraries.
_os.environ.setdefault("ENABLE_TAICHI_HEADER_PRINT", "0")
