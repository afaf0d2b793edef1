"""Reflectance models (paper Eq. 4), numpy versions.

The Ward model of the paper, isotropic, normalized as in Eq. 4:

    f = ρ_L/π + ρ_s · exp(−tan²δ / β²) / (4π β² √(cos θ_i cos θ_r))

δ is the angle between the normal n and the half vector H = (L + V)/|L + V|.
The observed intensity of a point under a collimated light of irradiance E is
E · f · max(0, n·L).  After the flat-field correction of the pipeline (which
divides by the white background, a Lambertian of known reflectance) the
corrected intensity is π · f · max(0, n·L): the "reflectance-normalized"
intensity that this module calls ``shading``.
"""

import numpy as np

# cos θ_r below this is treated as grazing: the Ward term's 1/√cos θ_r is clamped
MIN_COS = 1e-3


def ward_specular(
    normals: np.ndarray, light: np.ndarray, rho_s, beta, view=(0.0, 0.0, 1.0)
) -> np.ndarray:
    """Specular part of Eq. 4 times π (so that π·f = ρ_L + this).

    Parameters
    ----------
    normals : (..., 3) array
        Unit normals.
    light : (3,) array
        Unit light direction (surface toward source).
    rho_s : float or (...) array
        Specular coefficient ρ_s.
    beta : float
        Lobe width β (> 0).
    view : (3,) array
        Unit view direction; (0, 0, 1) for the telecentric camera.

    Returns
    -------
    (...) float array
        π · ρ_s · exp(−tan²δ/β²) / (4π β² √(cos θ_i cos θ_r)), 0 where
        n·L ≤ 0 or n·H ≤ 0.

    Notes
    -----
    tan²δ = (|H|² − (H·n)²)/(H·n)² with the unnormalized H = L + V avoids trig.
    """
    n = np.asarray(normals, dtype=np.float64)
    L = np.asarray(light, dtype=np.float64)
    V = np.asarray(view, dtype=np.float64)
    Hv = L + V
    h2 = float(Hv @ Hv)
    hn = n @ Hv
    cos_i = n @ L
    cos_r = n @ V
    ok = (cos_i > 0) & (hn > 0)
    hn_safe = np.where(ok, hn, 1.0)
    tan2 = (h2 - hn_safe**2) / hn_safe**2
    root = np.sqrt(np.clip(cos_i, MIN_COS, None) * np.clip(cos_r, MIN_COS, None))
    spec = np.asarray(rho_s) * np.exp(-tan2 / beta**2) / (4.0 * beta**2 * root)
    return np.where(ok, spec, 0.0)


def ward_shading(
    normals: np.ndarray, light: np.ndarray, rho_L, rho_s=0.0, beta=0.2, view=(0.0, 0.0, 1.0)
) -> np.ndarray:
    """Reflectance-normalized intensity π · f · max(0, n·L) of Eq. 4.

    Parameters are those of :func:`ward_specular`; ``rho_L`` is the Lambertian
    coefficient (float or per-point array).  With ``rho_s = 0`` this is the
    Lambertian ρ_L · max(0, n·L).
    """
    n = np.asarray(normals, dtype=np.float64)
    cos_i = np.clip(n @ np.asarray(light, dtype=np.float64), 0.0, None)
    f_pi = np.asarray(rho_L, dtype=np.float64)
    if np.any(np.asarray(rho_s) != 0):
        f_pi = f_pi + ward_specular(n, light, rho_s, beta, view)
    return f_pi * cos_i
