"""Results of the Ward stage: frozen dataclasses of numpy arrays and floats."""

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class WardFit:
    """The BRDF fit with normals fixed (:func:`fit_ward_brdf`)."""

    mode: str
    """``global`` or ``per_pixel``."""
    rho_L: float
    """Lambertian coefficient; in ``per_pixel`` mode the mean per-pixel diffuse coefficient over
    the fitted pixels."""
    rho_s: float
    """Specular coefficient."""
    beta: float
    """Lobe width (rad-like: tan of the lobe angle)."""
    sigma_rho_L: float
    """Standard error of rho_L from (J^T J)^-1 psi / (N - n_params); NaN in ``per_pixel`` mode."""
    sigma_rho_s: float
    sigma_beta: float
    """Standard error of beta (beta * sigma(log beta)); inf where beta is undetermined
    (rho_s = 0)."""
    psi: float
    """Sum of squared residuals over the fitted pixels' usable observations."""
    psi_lambertian: float
    """The same for the best fit with rho_s = 0 (rho_L global or per pixel as the mode says)."""
    n_pixels: int
    """Pixels fitted (at most ``max_pixels``)."""
    n_observations: int
    """Usable observations over those pixels (N)."""
    lobe_observed: bool
    """rho_s significantly above 0 (see LOBE_SIGMAS, LOBE_MIN_IMPROVEMENT)."""
    iterations: int
    """LM iterations of the polish."""
    converged: bool
    """The LM polish met its tolerance (else it ran out of iterations)."""

    def params(self) -> dict:
        """rho_L, rho_s, beta and their sigmas as a plain dict of floats."""
        return {
            "rho_L": self.rho_L,
            "rho_s": self.rho_s,
            "beta": self.beta,
            "sigma_rho_L": self.sigma_rho_L,
            "sigma_rho_s": self.sigma_rho_s,
            "sigma_beta": self.sigma_beta,
        }


@dataclass(frozen=True)
class WardNormals:
    """Per-pixel output of the normal search (:func:`ward_normal_search`)."""

    normals: np.ndarray
    """(H, W, 3) float32 unit normals; (0, 0, 0) where invalid."""
    albedo: np.ndarray
    """(H, W) float32 diffuse coefficient: rho_L (``global``) or the pixel's closed-form value
    (``per_pixel``); 0 where invalid."""
    psi: np.ndarray
    """(H, W) float32 sum over the usable observations of (I - I_model)^2; 0 where invalid."""
    n_used: np.ndarray
    """(H, W) int32 usable observations (0 outside ``valid``)."""
    valid: np.ndarray
    """(H, W) bool: inside the input ``valid`` and n_used >= MIN_OBSERVATIONS."""


@dataclass(frozen=True)
class WardResult:
    """Output of :func:`ward_photometric_stereo`."""

    normals: np.ndarray
    """(H, W, 3) float32 unit normals; (0, 0, 0) where invalid.  The input normals when the lobe
    was not observed."""
    albedo: np.ndarray
    """(H, W) float32 diffuse coefficient (rho_L, or per pixel); 0 where invalid."""
    params: dict
    """Floats: rho_L, rho_s, beta, sigma_rho_L, sigma_rho_s, sigma_beta of the last BRDF fit (in
    per_pixel mode rho_L is the mean diffuse coefficient and sigma_rho_L NaN), psi and
    psi_lambertian of that fit, and scan_rho_s, scan_beta: the start BRDF found by the scan and
    the coarse alternation (0 and NaN when the scan chose no lobe or was off)."""
    lobe_observed: bool
    """False: the last fit found no significant specular lobe; normals are the input ones."""
    history: list
    """One dict per iteration: rho_L, rho_s, beta (the fit), psi (the fit's psi over its pixels),
    psi_normals (sum of the normal search's psi over all valid pixels, None when not run)."""
    iterations: int
    """Alternation iterations run (BRDF fits)."""
    converged: bool
    """All three parameters changed by less than ``tol`` (relative) in the last iteration."""
    valid: np.ndarray
    """(H, W) bool: input ``valid`` and n_used >= MIN_OBSERVATIONS."""
