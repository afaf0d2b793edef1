"""Four-frame phase-shift arithmetic (kept for old imports): now in
:mod:`kernels.structured_light.carre`, where Carré's formula uses it."""

from kernels.structured_light.carre import carre_step, fringe_mean, fringe_mean_coefficients

__all__ = ["carre_step", "fringe_mean", "fringe_mean_coefficients"]
