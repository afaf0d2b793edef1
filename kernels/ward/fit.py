"""The Ward BRDF fit (paper Eq. 4-5): (rho_L, rho_s, beta) by bounded Levenberg-Marquardt.

:class:`WardFitProblem` is the prepare/launch object: the fitted pixels laid out once for the
Taichi reductions (:mod:`kernels.ward.fit_kernels`), then :meth:`WardFitProblem.evaluate` (one
reduction) and :meth:`WardFitProblem.fit` (the beta grid with NNLS starts, then the LM polish on
the host in float64).  :func:`fit_ward_brdf` is the one-call version on an image stack.  The
numpy twin of the reduction is :class:`kernels.ward.reference.WardFitProblemReference`.
"""

import math
from typing import NamedTuple

import numpy as np

from kernels import runtime
from kernels._checks import (
    _as_real_array,
    _shape_str,
)
from kernels.parallel import spread_plan
from kernels.ward._checks import (
    _check_betas_initial,
    _check_fit_options,
    _check_lights,
    _check_max_pixels,
    _check_mode,
    _check_observations,
    _check_steps,
)
from kernels.ward.constants import (
    _ACC_SIZE,
    _FIT_FTOL,
    _FIT_MAX_ITERATIONS,
    _FIT_RUNS,
    _FIT_XTOL,
    BETA_BOUNDS,
    BETA_GRID,
    FIT_MAX_PIXELS,
    LOBE_MIN_IMPROVEMENT,
    LOBE_SIGMAS,
    RHO_MAX,
)
from kernels.ward.fit_kernels import _reduce_kernel
from kernels.ward.grid import _POLE, _grid_directions
from kernels.ward.observations import (
    _compact,
    _fit_subsample,
    _gather_obs,
    _lanes,
    _pad_lights,
    _prepare_obs,
    _usable_normals,
)
from kernels.ward.results import WardFit
from kernels.ward.search import _empty_normals, _launch_search, _search_plan

__all__ = ["FitReduction", "WardFitProblem", "fit_ward_brdf"]

_NO_DIFFUSE = np.zeros(1, np.float32)
"""The reduction kernel's ``diffuse`` with the normals fixed (not read there)."""


class FitReduction(NamedTuple):
    """One evaluation of the fit's objective at theta = (rho_L, rho_s, log beta)."""

    psi: float
    """Sum of squared residuals over the usable observations."""
    jtj: np.ndarray
    """(3, 3) float64 J^T J (J = d I_model / d theta; in per_pixel mode the projected
    Jacobian, its rho_L row and column 0; profiled, the reduced (Schur complement) matrix)."""
    jtr: np.ndarray
    """(3,) float64 J^T r, r = I - I_model (= -1/2 d psi / d theta)."""
    n_observations: int
    """Usable observations summed."""
    mean_diffuse: float
    """Mean diffuse coefficient over the pixels with an observation (rho_L in global mode)."""
    n_pixels: int
    """Pixels with at least one usable observation."""


def _check_compact(observations, normals):
    """(K, P) observations (finite, >= 0) and (P, 3) normals as float32 arrays."""
    obs = _as_real_array(observations, "observations")
    if obs.ndim != 2 or obs.shape[0] < 1:
        raise ValueError(f"observations must be (K, P), got {_shape_str(obs)}")
    obs = np.asarray(obs, np.float32)
    if not np.all(np.isfinite(obs)) or np.any(obs < 0):
        raise ValueError("observations must be finite and >= 0 (0 marks an unusable one)")
    normals = _as_real_array(normals, "normals")
    if normals.shape != (obs.shape[1], 3):
        raise ValueError(f"normals must be (P, 3) = ({obs.shape[1]}, 3), got {_shape_str(normals)}")
    return obs, np.asarray(normals, np.float32)


class WardFitProblem:
    """The BRDF fit's reductions bound to a set of fitted pixels: prepare once, evaluate often.

    Stores the pixels compactly for the Taichi reductions: obs (Kp, 1, Pp) (0 = unusable; a
    one-row image for the search kernel when the fit is profiled), normals (1, Pp, 3) and
    (3, Pp), Pp padded to a multiple of the pixel run with pixels that have no usable
    observation, Kp padded like the search's obs.  Every :meth:`evaluate` is one Taichi
    reduction (psi, J^T J, J^T r); :meth:`fit` runs the whole fit on them.
    :meth:`from_images` picks the pixels from an image stack as :func:`fit_ward_brdf` does.

    Parameters
    ----------
    observations : (K, P) array_like
        Observations of the P fitted pixels: the intensity where usable, 0 where not (as
        :func:`kernels.ward.usable_observations` gives them).  Finite, >= 0.
    normals : (P, 3) array_like
        Their normals (unit, n_z > 0 expected): fixed, or the start of the profile.
    lights : (K, 3) array_like
        Unit light directions.
    mode : {"global", "per_pixel"}
        As :func:`fit_ward_brdf`.
    profile_steps : int
        0 (default): normals fixed.  > 0: the profiled objective (see :func:`fit_ward_brdf`).
    profile_grid : int or (G, 3) array_like, optional
        With ``profile_steps`` > 0: the profile also searches this grid (as the normal search's
        ``grid``) before its LM steps; default None, LM from the stored normals only.

    Attributes
    ----------
    observations : (K, P) float32
        The fitted pixels' observations.
    normals : (P, 3) float32
        Their stored normals.
    n_pixels : int
        P.
    per_pixel : bool
        ``mode == "per_pixel"``.
    profile_steps : int
    pixel_indices : (P,) int64 or None
        Flat (row-major) indices of the fitted pixels in the frame (:meth:`from_images`).
    evaluations : int
        Reductions evaluated so far (a fit's cost).

    Raises
    ------
    ValueError
        Shapes that do not match, non-finite or negative observations, lights not unit
        vectors, an unknown mode, profile_steps < 0.
    """

    def __init__(
        self, observations, normals, lights, *, mode="global", profile_steps=0, profile_grid=None
    ):
        per_pixel = _check_mode(mode)
        obs_c, normals_c = _check_compact(observations, normals)
        lights32 = _check_lights(lights, obs_c.shape[0])
        profile_steps = _check_steps(profile_steps, "profile_steps")
        grid = None if profile_grid is None else _grid_directions(profile_grid)
        self._setup(obs_c, normals_c, lights32, per_pixel, profile_steps, grid)

    @classmethod
    def _from_checked(
        cls, obs_c, normals_c, lights32, per_pixel, profile_steps=0, profile_grid=None
    ) -> "WardFitProblem":
        """From checked arrays: obs_c (K, P), normals_c (P, 3), lights32 (K, 3) float32."""
        self = cls.__new__(cls)
        self._setup(obs_c, normals_c, lights32, per_pixel, profile_steps, profile_grid)
        return self

    def _setup(self, obs_c, normals_c, lights32, per_pixel, profile_steps, profile_grid):
        self.obs, self.start, self.valid = _compact(obs_c, normals_c)
        self.observations = obs_c
        self.n_pixels = obs_c.shape[1]
        self.normals = self.start[0, : self.n_pixels]
        self.obs2 = self.obs[:, 0, :]
        runs = self.obs2.shape[1] // _lanes()
        self._spread = spread_plan(-(-runs // _FIT_RUNS))  # the kernel's work items
        self.normals_t = np.ascontiguousarray(self.start[0].T)
        self.lights32 = lights32
        self.lights = _pad_lights(lights32)
        self.per_pixel = per_pixel
        self.profile_steps = profile_steps
        self.profile_grid = profile_grid  # (G, 3) directions: the profile searches the grid
        self.pixel_indices = None
        self.evaluations = 0
        self._work = None

    @classmethod
    def from_images(
        cls,
        images,
        lights,
        normals,
        valid,
        *,
        mode="global",
        shadow_fraction=0.1,
        saturation=None,
        max_pixels=FIT_MAX_PIXELS,
        profile_steps=0,
    ) -> "WardFitProblem":
        """The problem :func:`fit_ward_brdf` fits: the drop rule on the stack, then at most
        ``max_pixels`` of the valid pixels with usable normals (evenly strided, row-major).

        Parameters, defaults and errors as :func:`fit_ward_brdf`; ``pixel_indices`` records
        the chosen pixels.
        """
        checked = _check_observations(
            mode, images, lights, normals, valid, shadow_fraction, saturation
        )
        max_pixels = _check_max_pixels(max_pixels)
        return cls._from_stack(checked, max_pixels, _check_steps(profile_steps, "profile_steps"))

    @classmethod
    def _from_stack(cls, checked, max_pixels, profile_steps) -> "WardFitProblem":
        """From the tuple of :func:`_check_observations` and checked options."""
        per_pixel, images32, lights32, normals32, valid, shadow_fraction, saturation = checked
        n_obs, _, width = images32.shape
        runtime.ensure_initialized()
        obs, _, valid_out = _prepare_obs(images32, valid, shadow_fraction, saturation)
        valid_out = valid_out & _usable_normals(normals32)
        idx = _fit_subsample(valid_out, max_pixels)
        problem = cls._from_checked(
            _gather_obs(obs, idx, n_obs, width),
            normals32.reshape(-1, 3)[idx],
            lights32,
            per_pixel,
            profile_steps,
        )
        problem.pixel_indices = idx
        return problem

    def evaluate(self, theta, profile=True) -> FitReduction:
        """The objective at theta = (rho_L, rho_s, log beta): one Taichi reduction.

        Normals fixed, or with profile_steps > 0 (and ``profile``) the profile:
        each pixel's normal (and a) re-optimized for theta by profile_steps LM steps of the
        normal search from the stored normals (after the grid too, with ``profile_grid``),
        then the reduced normal equations (_reduce_kernel's ``schur`` reduction).
        """
        acc = np.zeros(_ACC_SIZE, np.float64)
        ib2 = float(np.float32(math.exp(-2.0 * theta[2])))
        schur = bool(profile and self.profile_steps > 0)
        normals_t, diffuse, rho_L, rho_s = self.normals_t, _NO_DIFFUSE, theta[0], theta[1]
        if self.n_pixels and schur:
            beta = math.exp(theta[2])
            grid = _POLE if self.profile_grid is None else self.profile_grid
            plan = _search_plan(
                grid, self.lights32, theta[0], theta[1], beta, self.per_pixel, self.profile_steps
            )
            if self._work is None:
                self._work = _empty_normals(1, self.obs.shape[2], None, None)
            _launch_search(
                self.obs,
                self.valid,
                self.start,
                plan,
                self._work,
                use_grid=self.profile_grid is not None,
            )
            normals_t = np.ascontiguousarray(self._work.normals[0].T)
            diffuse, rho_L, rho_s, ib2 = self._work.albedo[0], plan.rho_L, plan.rho_s, plan.ib2
        if self.n_pixels:
            _reduce_kernel(
                self.obs2,
                normals_t,
                diffuse,
                self.lights,
                float(rho_L),
                float(rho_s),
                ib2,
                _FIT_RUNS,
                *self._spread,
                acc,
                bool(self.per_pixel),
                schur,
                _lanes(),
            )
        self.evaluations += 1
        a = np.array([[acc[1], acc[2], acc[3]], [acc[2], acc[4], acc[5]], [acc[3], acc[5], acc[6]]])
        mean_a = acc[11] / acc[12] if acc[12] > 0 else 0.0
        return FitReduction(
            float(acc[0]), a, acc[7:10].copy(), int(round(acc[10])), mean_a, int(round(acc[12]))
        )

    def fit(self, betas=BETA_GRID, initial=None) -> WardFit:
        """Fit (rho_L, rho_s, beta) on these pixels, as :func:`fit_ward_brdf` describes.

        ``betas``: the beta grid of the starts; ``initial``: one more start (rho_L, rho_s,
        beta), used when its psi is lower.
        """
        return _fit(self, *_check_betas_initial(betas, initial))


def _nnls2(gram, b):
    """min x^T G x - 2 b^T x over x >= 0 for a 2x2 (or 1x1) G: enumerate the active sets."""
    n = len(b)
    best_x, best_v = np.zeros(n), 0.0
    for mask in range(1, 1 << n):
        free = [i for i in range(n) if mask >> i & 1]
        g = gram[np.ix_(free, free)]
        if abs(np.linalg.det(g)) <= 1e-300:
            continue
        xf = np.linalg.solve(g, b[free])
        if np.any(xf < 0):
            continue
        x = np.zeros(n)
        x[free] = xf
        v = float(x @ gram @ x - 2 * b @ x)
        if v < best_v:
            best_x, best_v = x, v
    return best_x, best_v


def _lm_fit(problem, theta0, free, lower, upper):
    """Bounded LM on theta (float64, host).  Returns theta, psi, A, g, iterations, converged."""
    theta = np.clip(np.asarray(theta0, np.float64), lower, upper)
    psi, a, g, *_ = problem.evaluate(theta)
    lam = 1e-3
    converged = False
    it = 0
    for it in range(1, _FIT_MAX_ITERATIONS + 1):  # noqa: B007 (it is reported after the loop)
        # Active bounds: a parameter on a bound whose GN step leaves the box stays there.
        f = free.copy()
        for _ in range(3):
            idx = np.flatnonzero(f)
            if idx.size == 0:
                break
            m = a[np.ix_(idx, idx)].copy()
            diag = np.diag(m).copy()
            floor = 1e-12 * max(float(diag.max()), 1e-300)
            m[np.diag_indices_from(m)] = diag + lam * np.maximum(diag, floor)
            try:
                step_f = np.linalg.solve(m, g[idx])
            except np.linalg.LinAlgError:
                step_f = np.zeros(idx.size)
            step = np.zeros(3)
            step[idx] = step_f
            out = ((theta <= lower) & (step < 0)) | ((theta >= upper) & (step > 0))
            if not np.any(out & f):
                break
            f &= ~out
        trial = np.clip(theta + step, lower, upper)
        if np.all(np.abs(trial - theta) <= _FIT_XTOL * np.maximum(np.abs(theta), 1.0)):
            converged = True
            break
        psi_t, a_t, g_t, *_ = problem.evaluate(trial)
        if psi_t < psi:
            decrease = (psi - psi_t) / max(psi, 1e-300)
            theta, psi, a, g = trial, psi_t, a_t, g_t
            lam = max(lam * 0.1, 1e-12)
            if decrease < _FIT_FTOL:
                converged = True
                break
        else:
            lam *= 10.0
            if lam > 1e12:
                converged = True
                break
    return theta, psi, a, g, it, converged


def _sigmas(a, psi, n_obs, n_params, free):
    """Standard errors sqrt(diag((J^T J)^-1) psi / (N - n_params)) over the free parameters."""
    sig = np.full(3, np.nan)
    dof = n_obs - n_params
    if dof <= 0:
        return sig
    s2 = psi / dof
    idx = [i for i in np.flatnonzero(free)]
    tr = max(float(np.trace(a)), 1e-300)
    # A parameter with a (numerically) zero column (beta when rho_s = 0) is undetermined.
    zero = [i for i in idx if a[i, i] <= 1e-14 * tr]
    for i in zero:
        sig[i] = np.inf
    idx = [i for i in idx if i not in zero]
    if idx:
        try:
            cov = np.linalg.inv(a[np.ix_(idx, idx)]) * s2
            sig[idx] = np.sqrt(np.maximum(np.diag(cov), 0.0))
        except np.linalg.LinAlgError:
            sig[idx] = np.inf
    return sig


def _fit(problem, betas, initial) -> WardFit:
    """The fit on any problem with ``evaluate``, ``per_pixel`` and ``profile_steps``."""
    per_pixel = problem.per_pixel
    free = np.array([not per_pixel, True, True])
    lower = np.array([0.0, 0.0, math.log(BETA_BOUNDS[0])])
    upper = np.array([RHO_MAX, RHO_MAX, math.log(BETA_BOUNDS[1])])

    # beta grid: for fixed beta the model is linear in (rho_L, rho_s) (in rho_s alone, per pixel
    # mode, after projecting out each pixel's diffuse coefficient): evaluated at rho = 0, the
    # reduction's J^T J and J^T r are that linear problem's Gram matrix and right-hand side.
    starts = []
    psi_lambertian = None
    rho_lambertian = 0.0
    for beta in betas:
        psi0, a, g, *_ = problem.evaluate(np.array([0.0, 0.0, math.log(beta)]), profile=False)
        if per_pixel:
            x, v = _nnls2(a[1:2, 1:2], g[1:2])
            rho = np.array([0.0, x[0]])
            lam_psi = psi0  # = sum |P_perp I|^2: the per-pixel Lambertian
        else:
            x, v = _nnls2(a[:2, :2], g[:2])
            rho = x
            lam_psi = psi0 - (g[0] ** 2 / a[0, 0] if a[0, 0] > 0 else 0.0)
            rho_lambertian = g[0] / a[0, 0] if a[0, 0] > 0 else 0.0
        psi_lambertian = lam_psi if psi_lambertian is None else min(psi_lambertian, lam_psi)
        starts.append((psi0 + v, np.array([rho[0], rho[1], math.log(beta)])))
    psi_start, theta0 = min(starts, key=lambda s: s[0])
    if problem.profile_steps > 0:
        # Profiled objectives: the grid's start and the Lambertian reference re-evaluated with
        # the normals free.
        psi_start = problem.evaluate(theta0)[0]
        psi_lambertian = min(
            psi_lambertian,
            problem.evaluate(np.array([min(max(rho_lambertian, 0.0), RHO_MAX), 0.0, theta0[2]]))[0],
        )
    if initial is not None:
        th_i = np.clip(np.array([initial[0], initial[1], math.log(initial[2])]), lower, upper)
        psi_i = problem.evaluate(th_i)[0]
        if psi_i < psi_start:
            theta0 = th_i

    theta, psi, a, g, iterations, converged = _lm_fit(problem, theta0, free, lower, upper)
    _, _, _, n_obs, mean_a, n_pix = problem.evaluate(theta)
    # Per-pixel unknowns count against the degrees of freedom: a (per_pixel), and the
    # normal's two slopes when the fit is profiled.
    n_params = (2 + n_pix) if per_pixel else 3
    if problem.profile_steps > 0:
        n_params += 2 * n_pix
    sig = _sigmas(a, psi, n_obs, n_params, free)
    beta = math.exp(theta[2])
    rho_s = float(theta[1])
    psi_lambertian = max(float(psi_lambertian), 0.0)
    lobe = bool(
        rho_s > LOBE_SIGMAS * sig[1]
        and psi_lambertian - psi > LOBE_MIN_IMPROVEMENT * psi_lambertian
    )
    return WardFit(
        mode="per_pixel" if per_pixel else "global",
        rho_L=float(mean_a if per_pixel else theta[0]),
        rho_s=rho_s,
        beta=beta,
        sigma_rho_L=float(sig[0]),
        sigma_rho_s=float(sig[1]),
        sigma_beta=float(beta * sig[2]),
        psi=float(psi),
        psi_lambertian=psi_lambertian,
        n_pixels=n_pix,
        n_observations=n_obs,
        lobe_observed=lobe,
        iterations=iterations,
        converged=converged,
    )


def fit_ward_brdf(
    images,
    lights,
    normals,
    valid,
    *,
    mode="global",
    shadow_fraction=0.1,
    saturation=None,
    max_pixels=FIT_MAX_PIXELS,
    betas=BETA_GRID,
    initial=None,
    profile_steps=0,
) -> WardFit:
    """Fit the Ward parameters (rho_L, rho_s, beta) with the normals fixed (Eq. 4-5).

    Minimizes psi = sum over pixels p and usable observations k of (I_pk - I_model)^2 by
    Levenberg-Marquardt in (rho_L, rho_s, log beta), bounded (rho in [0, RHO_MAX], beta in
    BETA_BOUNDS), started from the best of a beta grid with (rho_L, rho_s) by non-negative
    least squares.

    Parameters
    ----------
    images : (K, H, W) array_like
        Corrected reflectance-normalized intensities, K >= 3.
    lights : (K, 3) array_like
        Unit light directions.
    normals : (H, W, 3) array_like
        Fixed normals (unit, n_z > 0 expected).
    valid : (H, W) array_like of bool
        Pixels that may be fitted.
    mode : {"global", "per_pixel"}
        ``per_pixel``: each pixel's diffuse coefficient is solved in closed form (clamped >= 0)
        for every (rho_s, beta) and only (rho_s, beta) are fitted (variable projection).
    shadow_fraction, saturation :
        The drop rule of :func:`ward_normal_search`.
    max_pixels : int
        Fit on at most this many valid pixels (evenly strided, deterministic).  Default
        FIT_MAX_PIXELS.
    betas : sequence of float
        The beta grid.  Default BETA_GRID (0.05 ... 0.6, 16 values, log spaced).
    initial : (rho_L, rho_s, beta), optional
        One more start (e.g. the previous iteration's fit), used when its psi is lower.
    profile_steps : int
        0 (default): normals fixed.  > 0: the profile, each pixel's normal (and diffuse
        coefficient) re-optimized for every trial BRDF by this many LM steps of the normal
        search from ``normals``; the LM step uses the reduced (Schur complement) normal
        equations, the normals eliminated to first order (variable projection).  What the
        alternation uses (PROFILE_STEPS).

    Returns
    -------
    WardFit

    Raises
    ------
    ValueError
        Bad shapes, an unknown mode, or an option out of range.

    Notes
    -----
    psi, J^T J and J^T r come from one Taichi reduction over the fitted pixels (float32 per
    pixel, float64 per-thread and global sums: 1e7 terms lose no more than the float32
    rounding of a pixel's K-term sums); the bounded LM step runs on the host in float64
    (active bounds held fixed, up to 100 iterations, relative psi decrease < 1e-9 or step
    < 1e-7 ends it).  The beta grid's starts need no LM: for fixed beta the model is linear
    in (rho_L, rho_s), and the reduction evaluated at rho = 0 returns that problem's Gram
    matrix and right-hand side; non-negative least squares by enumerating the active sets.

    Standard errors are sqrt(diag((J^T J)^-1) psi / (N - n_params)) at the optimum, N the
    usable observations, n_params = 3 (global) or 2 + pixels (per_pixel), plus 2 per pixel
    when profiled (J^T J then the reduced matrix: the normals' uncertainty included);
    sigma_beta = beta sigma(log beta) and is inf when rho_s = 0 (beta undetermined).  With
    subsampling they are those of the fitted subsample.  ``lobe_observed`` is
    rho_s > LOBE_SIGMAS sigma(rho_s) and psi below psi_lambertian (the best fit with
    rho_s = 0) by more than LOBE_MIN_IMPROVEMENT of it.

    References
    ----------
    .. [1] E. Hahn, J. Baldwin, P. Duncan, Applied Optics 46 (2007), Section 3A, Eq. 4-5.
    .. [2] G. J. Ward, "Measuring and modeling anisotropic reflection", SIGGRAPH 1992.
    """
    checked = _check_observations(mode, images, lights, normals, valid, shadow_fraction, saturation)
    max_pixels, betas, initial = _check_fit_options(max_pixels, betas, initial)
    problem = WardFitProblem._from_stack(
        checked, max_pixels, _check_steps(profile_steps, "profile_steps")
    )
    return _fit(problem, betas, initial)
