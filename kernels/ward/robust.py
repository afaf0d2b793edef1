"""Robust per-pixel Ward refinement for many lights: reject the observations the model cannot
explain (cast shadows, highlights off the Ward lobe, interreflections) and search again.

:func:`robust_ward_refine` takes the alternation's result (normals, per-pixel diffuse
coefficient, global lobe) and runs a few rounds of a trimmed fit, an iteratively reweighted
least squares with 0/1 weights:

0. (first round) the diffuse falloff f(cos_i) is chosen on a pixel sample
   (:mod:`kernels.ward.falloff`); the model is then f (rho_L D + rho_s S);
1. every usable observation (the drop rule of the Lambertian step) gets its residual
   r_k = I_k - I_model(n, L_k) under the current normal and BRDF;
2. the pixel's robust scale is s = 1.4826 median_k |r_k| (the MAD, a standard deviation for
   Gaussian noise), floored at ROBUST_MIN_SCALE times the pixel's diffuse coefficient (a pixel
   the model explains to the noise level must not reject its ordinary observations);
3. an observation is rejected when |r_k| > ROBUST_THRESHOLD s, or when its half vector
   H = L + V lies within ROBUST_SPECULAR_CONE_DEG of the normal (the mirror direction: a real
   highlight's peak is narrower, brighter and more often clipped than any Ward lobe fitted
   over the object, and a perspective camera's view direction already differs from the
   telecentric V by a degree or two over the object);
4. the BRDF lobe is refitted on a pixel sample of the kept observations divided by f, and
   every pixel's normal and diffuse coefficient are re-optimized by the search's
   Levenberg-Marquardt steps from the previous normal on them (no grid: the normals move
   little).

Rejections are decided afresh every round from all usable observations, so an observation
rejected against a wrong early normal comes back once the normal is right.  A pixel never
keeps fewer than half its usable observations nor fewer than MIN_OBSERVATIONS: where the
rule would reject more, it rejects nothing (such a pixel is one the model does not describe,
and its confidence says so).

Choices measured on DiLiGenT ball and cat (README, Photometric stereo on photographs).

References
----------
.. [1] P. J. Huber, "Robust Statistics", Wiley 1981 (M-estimation, MAD scale).
.. [2] B. Shi, P. Tan, Y. Matsushita, K. Ikeuchi, "Bi-polynomial modeling of low-frequency
   reflectances", IEEE TPAMI 36 (2014): low-intensity, off-specular observations are the
   reliable ones for the normal.
"""

from dataclasses import dataclass, field

import numpy as np

from kernels._checks import _check_drop_rule, _check_image_stack, _check_pixel_mask
from kernels._drop_rule import _drop_rule_reference
from kernels.ward._checks import _check_lights, _check_mode, _check_normals
from kernels.ward.constants import MIN_OBSERVATIONS
from kernels.ward.falloff import fit_falloff, reject_round
from kernels.ward.fit import fit_ward_brdf
from kernels.ward.model import _model_tables
from kernels.ward.search import WardSearch

__all__ = [
    "FALLOFF_FIT_PIXELS",
    "ROBUST_FIT_PIXELS",
    "ROBUST_MIN_LIGHTS",
    "ROBUST_MIN_SCALE",
    "ROBUST_ROUNDS",
    "ROBUST_TOL",
    "ROBUST_SPECULAR_CONE_DEG",
    "ROBUST_THRESHOLD",
    "RobustWardResult",
    "rejection_rule",
    "robust_ward_refine",
]

ROBUST_MIN_LIGHTS = 20
"""Fewest lights for which the pipeline runs the robust refinement: with fewer, rejecting a few
observations leaves too few for the four unknowns (normal, diffuse coefficient) to stay
determined, and the scale (a median) is too noisy."""
ROBUST_ROUNDS = 3
"""Most reject-refit-search rounds (DiLiGenT ball / cat with the diffuse falloff: 1.036 / 4.735
deg after 3 rounds, 1.026 / 4.736 after 4; without it 1.93 / 5.02 after 3, 1.91 / 5.00 after
5).  Each round costs about 1.2 s CPU on cat (45 k pixels)."""
ROBUST_TOL = 0.005
"""The rounds stop when the total of rejected observations changes by less than this share from
one round to the next (ball: after 4 rounds; cat: the rejections still creep by ~1 % a round at
the fifth)."""
ROBUST_THRESHOLD = 2.5
"""Rejection at this many robust standard deviations (MAD scale)."""
ROBUST_MIN_SCALE = 0.01
"""Floor of the robust scale, as a fraction of the pixel's diffuse coefficient."""
ROBUST_SPECULAR_CONE_DEG = 5.0
"""Observations whose half vector is within this angle of the normal are rejected."""
ROBUST_FIT_PIXELS = 4096
"""Pixels (evenly strided) of each round's BRDF refit."""
FALLOFF_FIT_PIXELS = 1024
"""Pixels (evenly strided) on which the first round chooses the diffuse falloff
(:mod:`kernels.ward.falloff`)."""

_MAD_TO_SIGMA = 1.4826


@dataclass(frozen=True)
class RobustWardResult:
    """Output of :func:`robust_ward_refine` (arrays (H, W) unless noted; 0 outside ``valid``)."""

    normals: np.ndarray
    """(H, W, 3) float32 unit normals."""
    albedo: np.ndarray
    """float32 diffuse coefficient (per pixel, or the global rho_L)."""
    rejected: np.ndarray
    """int32 observations rejected in the last round."""
    usable: np.ndarray
    """int32 observations passing the drop rule (the candidates for rejection)."""
    confidence: np.ndarray
    """float32 in [0, 1]: the kept share of the usable observations."""
    rejected_observations: np.ndarray
    """(K, H, W) bool: which observations the last round rejected."""
    valid: np.ndarray
    """bool: the pixels refined (input ``valid`` with >= MIN_OBSERVATIONS usable)."""
    params: dict
    """rho_L (global mode), rho_s, beta of the last round."""
    history: list = field(default_factory=list)
    """Per round: rejected observations in total, psi of the kept observations, rho_s, beta."""


def _median_abs(r, use):
    """Per column, the median of |r| over the rows where ``use`` (the lower middle for even
    counts; +inf where none)."""
    a = np.where(use, np.abs(r), np.inf).astype(np.float32)
    a.sort(axis=0)
    n = use.sum(axis=0)
    return np.take_along_axis(a, np.maximum((n - 1) // 2, 0)[None], axis=0)[0]


def rejection_rule(
    intensity,
    model,
    use,
    normals,
    lights,
    albedo,
    *,
    threshold=ROBUST_THRESHOLD,
    min_scale=ROBUST_MIN_SCALE,
    specular_cone_deg=ROBUST_SPECULAR_CONE_DEG,
):
    """The rejection of one round on compact pixels (numpy).

    Parameters
    ----------
    intensity, model : (K, P) array_like
        Observed and modelled intensities.
    use : (K, P) bool
        Usable observations (the drop rule).
    normals : (P, 3)
        Current normals.
    lights : (K, 3)
        Unit light directions.
    albedo : (P,)
        Diffuse coefficient (the scale floor's reference).
    threshold, min_scale, specular_cone_deg :
        The module's ROBUST_* settings.

    Returns
    -------
    (K, P) bool
        Rejected observations (a subset of ``use``).
    """
    use = np.asarray(use, bool)
    r = np.where(use, np.asarray(intensity, np.float64) - model, 0.0)
    scale = np.maximum(_MAD_TO_SIGMA * _median_abs(r, use), min_scale * np.abs(albedo))
    bad = use & (np.abs(r) > threshold * scale[None])
    if specular_cone_deg > 0:
        h = np.asarray(lights, np.float64) + np.array([0.0, 0.0, 1.0])
        h /= np.maximum(np.linalg.norm(h, axis=1, keepdims=True), 1e-12)
        n = np.asarray(normals, np.float64)
        n = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        bad |= use & ((h @ n.T) > np.cos(np.radians(specular_cone_deg)))
    n_use = use.sum(axis=0)
    kept = n_use - bad.sum(axis=0)
    keep_all = kept < np.maximum(MIN_OBSERVATIONS, -(-n_use // 2))
    bad[:, keep_all] = False
    return bad


def robust_ward_refine(
    images,
    lights,
    normals,
    albedo,
    valid,
    rho_L,
    rho_s,
    beta,
    *,
    mode="per_pixel",
    shadow_fraction=0.1,
    saturation=None,
    rounds=ROBUST_ROUNDS,
    tol=ROBUST_TOL,
    threshold=ROBUST_THRESHOLD,
    min_scale=ROBUST_MIN_SCALE,
    specular_cone_deg=ROBUST_SPECULAR_CONE_DEG,
    fit_pixels=ROBUST_FIT_PIXELS,
    refit=True,
    diffuse_falloff=True,
    progress=None,
) -> RobustWardResult:
    """Trimmed Ward photometric stereo from a first estimate (module docstring).

    Parameters
    ----------
    images : (K, H, W) array_like
        Corrected reflectance-normalized intensities (non-finite: unusable).
    lights : (K, 3) array_like
        Unit light directions.
    normals : (H, W, 3) array_like
        Start normals (the Ward alternation's).
    albedo : (H, W) array_like
        Start diffuse coefficient (per pixel; global mode uses ``rho_L``).
    valid : (H, W) array_like of bool
        Pixels to refine.
    rho_L, rho_s, beta : float
        The start BRDF (rho_L: global mode only; rho_s = 0 gives a robust Lambertian).
    mode : {"per_pixel", "global"}
    shadow_fraction, saturation :
        The drop rule.
    rounds, tol, threshold, min_scale, specular_cone_deg, fit_pixels :
        The ROBUST_* settings (``rounds``: the most; ``tol``: the relative change of the
        rejected total that ends them; 0 runs all).
    refit : bool
        Refit the lobe each round (default); False keeps (rho_L, rho_s, beta).
    diffuse_falloff : bool
        Choose a diffuse falloff f(cos_i) in the first round (:mod:`kernels.ward.falloff`,
        on FALLOFF_FIT_PIXELS pixels) and fit the model f (rho_L D + rho_s S) (default);
        False: f = 1.
    progress : callable, optional
        ``progress(stage, i, n)`` after each round.

    Returns
    -------
    RobustWardResult

    Raises
    ------
    ValueError
        Bad shapes or options.
    """
    per_pixel = _check_mode(mode)
    images32 = _check_image_stack(images)
    n_obs, height, width = images32.shape
    lights32 = _check_lights(lights, n_obs)
    start = _check_normals(normals, height, width, "normals")
    valid = _check_pixel_mask(valid, height, width, "valid")
    shadow_fraction, saturation = _check_drop_rule(shadow_fraction, saturation)
    albedo = np.asarray(albedo, np.float32)
    if albedo.shape != (height, width):
        raise ValueError(f"albedo must be ({height}, {width}), got {albedo.shape}")
    rounds = int(rounds)
    if rounds < 1:
        raise ValueError(f"rounds must be >= 1, got {rounds}")
    if not (threshold > 0 and min_scale >= 0 and specular_cone_deg >= 0 and fit_pixels >= 16):
        raise ValueError(
            "threshold > 0, min_scale >= 0, specular_cone_deg >= 0 and "
            f"fit_pixels >= 16 expected, got {threshold}, {min_scale}, "
            f"{specular_cone_deg}, {fit_pixels}"
        )
    intensity, used = _drop_rule_reference(images32, shadow_fraction, saturation, valid)
    n_usable = used.sum(axis=0)
    valid = valid & (n_usable >= MIN_OBSERVATIONS)
    idx = np.flatnonzero(valid)
    i_c = intensity.reshape(n_obs, -1)[:, idx]
    u_c = used.reshape(n_obs, -1)[:, idx]
    n_c = start.reshape(-1, 3)[idx].astype(np.float32)
    a_c = albedo.reshape(-1)[idx].astype(np.float32)
    theta = [float(rho_L), float(rho_s), float(beta)]
    sample = np.round(np.linspace(0, idx.size - 1, min(idx.size, int(fit_pixels)))).astype(int)
    history = []
    bad = np.zeros_like(u_c)
    one = np.ones((1, idx.size), bool)
    fall, fall_fit = (0.0, 1.0), None

    def floor(a):
        return a if per_pixel else np.full(a.shape, theta[0], np.float32)

    def reject(i, model, u, n, a):
        return rejection_rule(
            i,
            model,
            u,
            n,
            lights32,
            floor(a),
            threshold=threshold,
            min_scale=min_scale,
            specular_cone_deg=specular_cone_deg,
        )

    def run_search(clean, n):
        s = WardSearch(
            clean[:, None, :],
            lights32,
            np.ones((1, n.shape[0]), bool),
            mode=mode,
            shadow_fraction=0.0,
        )
        return s.set_brdf(theta[0] if not per_pixel else 0.0, theta[1], theta[2]).run(
            n[None], use_grid=False
        )

    def search(clean, n):
        out = run_search(clean, n)
        return out.normals[0], out.albedo[0], out.valid[0]

    for k in range(1, rounds + 1):
        if idx.size == 0:
            break
        if k == 1 and diffuse_falloff and idx.size >= 16:
            fs = np.round(np.linspace(0, idx.size - 1, min(idx.size, FALLOFF_FIT_PIXELS))).astype(
                int
            )
            fall_fit = fit_falloff(
                i_c[:, fs],
                u_c[:, fs],
                n_c[fs],
                a_c[fs],
                lights32,
                tuple(theta),
                per_pixel=per_pixel,
                reject=reject,
                search=search,
            )
            fall = (fall_fit.a, fall_fit.b)
        d, sp, _ = _model_tables(n_c, lights32, max(theta[2], 1e-6))  # (P, K), Taichi
        bad, clean = reject_round(i_c, u_c, n_c, a_c, d, sp, fall, theta, per_pixel, reject)
        if refit and sample.size >= 16:
            fit = fit_ward_brdf(
                clean[:, :, sample],
                lights32,
                n_c[None, sample],
                one[:, sample],
                mode=mode,
                shadow_fraction=0.0,
                initial=(theta[0] if not per_pixel else 0.0, theta[1], theta[2]),
            )
            theta = [fit.rho_L if not per_pixel else 0.0, fit.rho_s, fit.beta]
        out = run_search(clean[:, 0, :], n_c)
        ok = out.valid[0]
        n_c = np.where(ok[:, None], out.normals[0], n_c).astype(np.float32)
        if per_pixel:
            a_c = np.where(ok, out.albedo[0], a_c).astype(np.float32)
        history.append(
            {
                "round": k,
                "rejected": int(bad.sum()),
                "psi_kept": float(np.sum(out.psi[0][ok], dtype=np.float64)),
                "rho_s": theta[1],
                "beta": theta[2],
            }
        )
        if progress is not None:
            progress("robust rejection round", k, rounds)
        if k > 1 and abs(history[-1]["rejected"] - history[-2]["rejected"]) <= tol * max(
            history[-2]["rejected"], 1
        ):
            break
    n_out = np.zeros((height * width, 3), np.float32)
    n_out[idx] = n_c / np.maximum(np.linalg.norm(n_c, axis=1, keepdims=True), 1e-12)
    a_out = np.zeros(height * width, np.float32)
    a_out[idx] = a_c if per_pixel else theta[0]
    rej = np.zeros(height * width, np.int32)
    rej[idx] = bad.sum(axis=0)
    rej_obs = np.zeros((n_obs, height * width), bool)
    rej_obs[:, idx] = bad
    n_u = np.where(valid, n_usable, 0).astype(np.int32)
    conf = np.zeros(height * width, np.float32)
    conf[idx] = 1.0 - rej[idx] / np.maximum(n_usable.reshape(-1)[idx], 1)
    params = {
        "rho_L": theta[0] if not per_pixel else None,
        "rho_s": theta[1],
        "beta": theta[2],
        "falloff_a": fall[0],
        "falloff_b": fall[1],
        "falloff_scored": len(fall_fit.scores) if fall_fit is not None else 0,
    }
    return RobustWardResult(
        normals=n_out.reshape(height, width, 3),
        albedo=a_out.reshape(height, width),
        rejected=rej.reshape(height, width),
        usable=n_u,
        confidence=conf.reshape(height, width),
        rejected_observations=rej_obs.reshape(n_obs, height, width),
        valid=valid,
        params=params,
        history=history,
    )
