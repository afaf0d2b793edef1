"""The diffuse falloff of real materials: a global factor f(cos_i) on the Ward model's diffuse
term, fitted from the photographs.

Real diffuse reflection falls off faster than cos_i toward grazing incidence: light entering a
dielectric is partly reflected at its surface (Fresnel transmission, Wolff 1994), and rough
surfaces mask and shadow themselves (Oren and Nayar 1994).  On DiLiGenT ball, with the
ground-truth normals, I / (rho cos_i) is 0.84 at cos_i = 0.2, 0.96 at 0.5 and 0.99 at 0.8; on
cat 0.91 at 0.4 to 0.98 at 0.9.  Fitted with the Lambertian cos_i, the normals absorb that
deficit: they tilt away from the grazing lights, by about 2 deg at 30-60 deg tilt on ball (the
bias the robust rounds cannot remove, since it is no outlier).

The model, with the view direction fixed per pixel (any factor of the view angle alone is
absorbed by the pixel's diffuse coefficient)::

    I = f(cos_i) (rho_L cos_i + rho_s S),    f(c) = 1 - a (1 - c)^b,  f(1) = 1

with (a, b) global, a = 0 the plain model.  :func:`fit_falloff` chooses (a, b) among
FALLOFF_CANDIDATES (by a coordinate then downhill search over their grid, the plain model
always scored) by
the profiled residual: for each candidate scored the sample pixels' normals and
diffuse coefficients are re-optimized (a few fixed-point passes of the normal search on the
observations divided by f), the rejection rule of :mod:`kernels.ward.robust` is applied
afresh, and the candidate with the least mean squared residual of the kept observations wins.
The normal search then sees the data divided by f at the current normal (a fixed point: the
passes converge since c f'(c) / f(c) is small, < 0.4 over the candidates).

References
----------
.. [1] L. B. Wolff, "Diffuse-reflectance model for smooth dielectric surfaces", JOSA A 11
   (1994) 2956-2968.
.. [2] M. Oren, S. K. Nayar, "Generalization of Lambert's reflectance model", SIGGRAPH 1994.
"""

from dataclasses import dataclass

import numpy as np

from kernels.parallel import for_columns
from kernels.ward.model import _model_tables

__all__ = [
    "FALLOFF_CANDIDATES",
    "FALLOFF_PASSES",
    "FalloffFit",
    "falloff",
    "fit_falloff",
    "reject_round",
]

FALLOFF_CANDIDATES = ((0.0, 1.0),) + tuple(
    (a, b) for a in (0.1, 0.2, 0.3, 0.4, 0.5) for b in (1.0, 1.5, 2.0, 3.0, 4.0)
)
"""(a, b) of f(c) = 1 - a (1 - c)^b tried by :func:`fit_falloff` (the first: no falloff)."""
FALLOFF_PASSES = 2
"""Fixed-point passes (divide by f, search) per candidate in :func:`fit_falloff`."""


def falloff(cos_i, a, b):
    """f(c) = 1 - a (1 - c)^b at c = clip(cos_i, 0, 1) (float32 for float32 input)."""
    c = np.clip(cos_i, 0, 1)
    if a == 0:
        return np.ones_like(c)
    return (1 - np.float32(a) * (1 - c) ** np.float32(b)).astype(c.dtype)


@dataclass(frozen=True)
class FalloffFit:
    """What :func:`fit_falloff` chose, and each candidate's score."""

    a: float
    b: float
    scores: tuple
    """((a, b, mean squared residual of the kept observations), ...) per candidate scored."""


def _model_from_tables(d, sp, alb, theta, per_pixel, ab):
    """(f, I_model), (K, P) each, from the model tables d, sp (P, K) of the pixels."""
    f = falloff(d, *ab)
    diffuse = alb[:, None] if per_pixel else np.float32(theta[0])
    return f.T, (f * (diffuse * d + np.float32(theta[1]) * sp)).T


def _model(n, alb, theta, lights32, per_pixel, ab):
    """(f, I_model), (K, P) each, at normals n (P, 3)."""
    d, sp, _ = _model_tables(n, lights32, max(theta[2], 1e-6))  # (P, K)
    return _model_from_tables(d, sp, alb, theta, per_pixel, ab)


def reject_round(intensity, use, normals, albedo, d, sp, ab, theta, per_pixel, reject):
    """One round's model, rejection and cleaned observations on compact pixels: (bad (K, P)
    bool, clean (K, 1, P) float32 = intensity / f where kept, NaN elsewhere).

    ``d``, ``sp``: the (P, K) model tables at ``normals``; ``ab``: the falloff; ``reject``: the
    robust rule (as :func:`fit_falloff` takes it).  The numpy work runs on every core
    (:func:`kernels.parallel.for_columns`), each pixel as in one call on all of them.
    """
    n_obs, n_pix = use.shape
    bad = np.empty_like(use)
    clean = np.empty((n_obs, 1, n_pix), np.float32)

    def columns(cols):
        f, model = _model_from_tables(d[cols], sp[cols], albedo[cols], theta, per_pixel, ab)
        bad[:, cols] = reject(intensity[:, cols], model, use[:, cols], normals[cols], albedo[cols])
        kept = use[:, cols] & ~bad[:, cols]
        clean[:, 0, cols] = np.where(kept, intensity[:, cols] / f, np.float32(np.nan))

    for_columns(columns, n_pix)
    return bad, clean


def fit_falloff(
    intensity,
    use,
    normals,
    albedo,
    lights32,
    theta,
    *,
    per_pixel,
    reject,
    search,
    candidates=FALLOFF_CANDIDATES,
    passes=FALLOFF_PASSES,
) -> FalloffFit:
    """Choose the falloff (a, b) by the profiled residual on a pixel sample (module doc).

    Parameters
    ----------
    intensity, use : (K, P)
        The sample's observations and their usable mask (the drop rule).
    normals : (P, 3) float32
        Start normals.
    albedo : (P,) float32
        Start diffuse coefficients (per pixel; the rule's scale floor in global mode).
    lights32 : (K, 3) float32
        Unit light directions.
    theta : (rho_L, rho_s, beta)
        The BRDF, fixed during the choice.
    per_pixel : bool
        Per-pixel diffuse coefficient (else the global rho_L).
    reject : callable
        ``reject(intensity, model, use, normals, albedo) -> (K, P) bool``: the robust rule.
    search : callable
        ``search(clean, normals) -> (normals, albedo, ok)``: the normal search (LM steps
        from ``normals``) on ``clean`` (K, P) with non-finite values unusable.
    candidates, passes :
        FALLOFF_CANDIDATES, FALLOFF_PASSES.

    Returns
    -------
    FalloffFit
    """

    def score(ab):
        n, alb = normals, albedo
        for _ in range(int(passes)):
            d, sp, _ = _model_tables(n, lights32, max(theta[2], 1e-6))  # (P, K)
            _, clean = reject_round(intensity, use, n, alb, d, sp, ab, theta, per_pixel, reject)
            n_new, a_new, ok = search(clean[:, 0, :], n)
            n = np.where(ok[:, None], n_new, n).astype(np.float32)
            if per_pixel:
                alb = np.where(ok, a_new, alb).astype(np.float32)
        f, model = _model(n, alb, theta, lights32, per_pixel, ab)
        keep = use & ~reject(intensity, model, use, n, alb)
        r = np.where(keep, intensity - model, 0.0)
        return float(np.sum(r * r, dtype=np.float64) / max(int(keep.sum()), 1))

    # A search over the candidates' grid of a and b (the plain model always scored): b at
    # the middle a, then a at the best b, then b at the best a, then downhill over the
    # neighbours.  On DiLiGenT ball and cat and the tests' spheres it ends where scoring every
    # candidate does, with fewer evaluations.
    scored = {}

    def best_of(options):
        for ab in options:
            if ab not in scored:
                scored[ab] = score(ab)
        return min(options, key=lambda ab: scored[ab])

    grid = [ab for ab in candidates if ab[0] > 0]
    options = [ab for ab in candidates if ab[0] == 0]  # the plain model
    if grid:
        a_values = sorted({a for a, _ in grid})
        b_values = sorted({b for _, b in grid})
        a_mid = a_values[len(a_values) // 2]
        b_best = best_of([ab for ab in grid if ab[0] == a_mid])[1]
        a_best = best_of([ab for ab in grid if ab[1] == b_best])[0]
        here = best_of([ab for ab in grid if ab[0] == a_best])
        while True:  # then downhill over the grid's 8 neighbours (the valley runs diagonally)
            i, j = a_values.index(here[0]), b_values.index(here[1])
            near = [
                ab
                for ab in grid
                if abs(a_values.index(ab[0]) - i) <= 1 and abs(b_values.index(ab[1]) - j) <= 1
            ]
            step = best_of(near)
            if step == here:
                break
            here = step
        options.append(here)
    best = best_of(options)
    scores = tuple((float(a), float(b), v) for (a, b), v in scored.items())
    return FalloffFit(float(best[0]), float(best[1]), scores)
