"""Ward photometric stereo (paper Section 3A): alternate the BRDF fit and the normal search.

:func:`ward_photometric_stereo` runs a start scan over candidate BRDFs, a coarse alternation on
a few thousand pixels, then the alternation on all pixels (fits on at most FIT_MAX_PIXELS of
them), with :class:`kernels.ward.WardFitProblem` and :class:`kernels.ward.WardSearch` doing
the work.
"""

import numpy as np

from kernels._checks import _check_integer
from kernels.ward._checks import (
    _check_fit_options,
    _check_steps,
)
from kernels.ward.constants import (
    BETA_GRID,
    COARSE_MAX_ITERATIONS,
    COARSE_MAX_PIXELS,
    FIT_MAX_PIXELS,
    GN_STEPS,
    GRID_SIZE,
    LOBE_MIN_IMPROVEMENT,
    PROFILE_STEPS,
    SCAN_BETAS,
    SCAN_DIFFUSE_FRACTIONS,
    SCAN_MAX_PIXELS,
    SCAN_PEAK_RATIOS,
    WARM_SEARCH_MAX_CHANGE,
)
from kernels.ward.fit import WardFitProblem, _fit
from kernels.ward.observations import _compact, _fit_subsample, _gather_obs, _usable_normals
from kernels.ward.results import WardResult
from kernels.ward.search import (
    WardSearch,
    _empty_normals,
    _launch_search,
    _search_inputs,
    _search_plan,
)

__all__ = ["ward_photometric_stereo"]


def _brdf_scan(obs_c, normals_c, lights32, directions, n_steps, per_pixel):
    """Pick a start BRDF for the alternation by scoring a coarse BRDF grid with the normal
    search.

    From Lambertian normals the alternation can miss a strong lobe, or settle in a wrong
    minimum: the Lambertian normals tilt toward the highlights and absorb the lobe (on a relief
    of small tilts a fit from them returns rho_s = 0 at a psi 200x that of the true BRDF).  So
    BRDF candidates are scored by sum psi after the full normal search (grid and LM) on the
    given pixels (at most SCAN_MAX_PIXELS of the fit pixels): beta in SCAN_BETAS, rho_s =
    R 4 beta^2 Q (the lobe's peak R times the median Lambertian albedo Q) for R in
    SCAN_PEAK_RATIOS, rho_L = F Q for F in SCAN_DIFFUSE_FRACTIONS (global mode; per_pixel mode
    searches with the per-pixel diffuse coefficient instead), and the Lambertian candidate
    rho_s = 0.

    Returns (rho_L, rho_s, beta) of the best candidate (per_pixel: rho_L the median of its
    per-pixel coefficients), or None when the Lambertian candidate is within
    LOBE_MIN_IMPROVEMENT of the best.
    """
    n_obs, n_pix = obs_c.shape
    if n_pix == 0:
        return None
    d = np.maximum(normals_c.astype(np.float64) @ lights32.T.astype(np.float64), 0).T  # (K, P)
    w = obs_c > 0
    sdd = np.sum(w * d * d, axis=0)
    q = np.median(np.sum(d * obs_c, axis=0)[sdd > 0] / sdd[sdd > 0]) if np.any(sdd > 0) else 0
    if not q > 0:
        return None
    obs, start, valid = _compact(obs_c, normals_c)
    work = _empty_normals(1, obs.shape[2], None, None)
    fractions = (1.0,) if per_pixel else SCAN_DIFFUSE_FRACTIONS
    candidates = [(q, 0.0, BETA_GRID[0])] + [
        (f * q, r * 4 * b * b * q, b)
        for b in SCAN_BETAS
        for r in SCAN_PEAK_RATIOS
        for f in fractions
    ]
    scores = []
    for rho_L, rho_s, beta in candidates:
        plan = _search_plan(directions, lights32, rho_L, rho_s, beta, per_pixel, n_steps)
        _launch_search(obs, valid, start, plan, work)
        scores.append(
            (
                float(np.sum(work.psi[0, :n_pix], dtype=np.float64)),
                float(np.median(work.albedo[0, :n_pix])),
            )
        )
    best = int(np.argmin([sc[0] for sc in scores]))
    if best == 0 or scores[best][0] > (1 - LOBE_MIN_IMPROVEMENT) * scores[0][0]:
        return None
    rho_L = scores[best][1] if per_pixel else candidates[best][0]
    return rho_L, candidates[best][1], candidates[best][2]


def _coarse_alternation(
    obs_c, normals_c, lights32, directions, n_steps, per_pixel, profile_steps, theta, tol
):
    """The alternation on the scan's pixels from the scan's BRDF: normal search, then a fit
    whose profile searches the whole grid (basin changes happen inside the fit, affordable on
    SCAN_MAX_PIXELS pixels), until the parameters change by less than ``tol``.

    Returns (rho_L, rho_s, beta), or None when a fit finds no lobe.
    """
    obs, start, valid = _compact(obs_c, normals_c)
    n_pix = obs_c.shape[1]
    work = _empty_normals(1, obs.shape[2], None, None)
    for _ in range(COARSE_MAX_ITERATIONS):
        plan = _search_plan(directions, lights32, theta[0], theta[1], theta[2], per_pixel, n_steps)
        _launch_search(obs, valid, start, plan, work)
        problem = WardFitProblem._from_checked(
            obs_c,
            work.normals[0, :n_pix],
            lights32,
            per_pixel,
            max(profile_steps, 1),
            profile_grid=directions,
        )
        fit = _fit(problem, BETA_GRID, theta)
        if not fit.lobe_observed:
            return None
        new = (fit.rho_L, fit.rho_s, fit.beta)
        done = np.all(np.abs(np.subtract(new, theta)) <= tol * np.abs(theta))
        theta = new
        if done:
            break
    return theta


def _lambertian_albedo(obs, normals32, lights32, valid, per_pixel, rho_L):
    """Diffuse coefficient for the Lambertian result: rho_L, or per pixel sum wDI / sum wD^2."""
    if not per_pixel:
        return np.where(valid, np.float32(rho_L), np.float32(0)).astype(np.float32)
    obs = obs[: lights32.shape[0], :, : normals32.shape[1]]
    d = np.maximum(np.einsum("kc,hwc->khw", lights32, normals32), 0)
    w = obs > 0
    sdd = np.sum(w * d * d, axis=0)
    sdi = np.sum(d * obs, axis=0)
    a = np.where(sdd > 0, sdi / np.where(sdd > 0, sdd, 1), 0)
    return np.where(valid, a, 0).astype(np.float32)


def ward_photometric_stereo(
    images,
    lights,
    init_normals,
    valid,
    *,
    mode="global",
    shadow_fraction=0.1,
    saturation=None,
    tol=1e-3,
    max_iterations=10,
    grid=GRID_SIZE,
    gn_steps=GN_STEPS,
    max_fit_pixels=FIT_MAX_PIXELS,
    profile_steps=PROFILE_STEPS,
    scan=True,
    warm_search=True,
    coarse_max_pixels=COARSE_MAX_PIXELS,
    progress=None,
) -> WardResult:
    """Ward photometric stereo (paper Section 3A): alternate BRDF fit and normal search.

    Each iteration fits the BRDF (:func:`fit_ward_brdf`), then searches every valid pixel's
    normal with the BRDF fixed (:func:`ward_normal_search`), until rho_L, rho_s and beta all
    change by less than ``tol`` (relative) from one fit to the next, or ``max_iterations``
    fits.

    Parameters
    ----------
    images : (K, H, W) array_like
        Corrected reflectance-normalized intensities, K >= 3.
    lights : (K, 3) array_like
        Unit light directions (any directions).
    init_normals : (H, W, 3) array_like
        Start normals (the Lambertian step's).
    valid : (H, W) array_like of bool
        Pixels to reconstruct (e.g. the Lambertian step's ``valid``).
    mode : {"global", "per_pixel"}
        ``global``: rho_L, rho_s, beta constant over the object (the paper).  ``per_pixel``:
        per-pixel diffuse coefficient, global (rho_s, beta) (beyond the paper).
    shadow_fraction, saturation :
        The drop rule of :func:`ward_normal_search` (the Lambertian step's).
    tol : float
        Relative change of every parameter that ends the alternation (paper: 0.1%).
    max_iterations : int
        Most BRDF fits on all pixels.
    grid, gn_steps :
        Of the normal search.
    max_fit_pixels : int
        Of the BRDF fit (subsampling).
    profile_steps : int
        LM steps re-optimizing each pixel's normal for every trial BRDF inside the fit
        (default PROFILE_STEPS); 0 keeps the normals fixed in the fit, as the paper.
    scan : bool
        Choose the start BRDF by a coarse scan scored with the normal search, and run the
        alternation on a few thousand pixels first (default).  False starts from the fit on
        the input normals, as the paper.
    warm_search : bool
        A search whose BRDF differs from the previous full-frame search's by at most
        ``WARM_SEARCH_MAX_CHANGE`` (relative, every parameter) runs only the LM steps from the
        previous normals, without the grid (default): the normals then move little, and the
        grid is most of the search's cost.  False searches the grid every time.

    Returns
    -------
    WardResult
        ``params`` also holds ``psi`` and ``psi_lambertian`` of the last fit and the start
        BRDF of the scan and coarse alternation, ``scan_rho_s`` (0 when the scan chose no
        lobe or was off) and ``scan_beta``.

    Raises
    ------
    ValueError
        Bad shapes, an unknown mode, or an option out of range.

    Notes
    -----
    Two departures from the paper's plain alternation, both measured on rendered Ward scenes
    (the tests):

    * The fit profiles the normals (``profile_steps``): for every trial BRDF each fitted
      pixel's normal (and diffuse coefficient) is re-optimized by a few LM steps of the normal
      search, and the LM step uses the reduced normal equations with the normals eliminated
      (variable projection).  Alternating with the normals fixed converges linearly in a
      narrow valley: on the tests' Ward sphere 37 iterations to reach the truth, 10 leave
      rho_s 77 % off; profiled, 2-4.
    * The start (``scan``): from Lambertian normals, which tilt toward the highlights and
      absorb much of the lobe, the fit can find no lobe at all (a relief of small tilts:
      rho_s = 0 at 200x the true BRDF's psi) or settle in a wrong minimum.  So BRDF
      candidates (121 in global mode, 25 per pixel; see _brdf_scan) are scored by the full
      normal search on SCAN_MAX_PIXELS pixels, and the alternation first runs from the best
      on COARSE_MAX_PIXELS pixels with fits profiled over the whole search, where basin
      changes are cheap.  Its result seeds a full normal search, then the alternation on
      all pixels starts.

    When a fit finds no significant lobe (``WardFit.lobe_observed`` False), the alternation
    stops and returns the input normals with the Lambertian diffuse coefficient (global rho_L
    of the rho_s = 0 fit, or per pixel sum w D I / sum w D^2) and ``lobe_observed`` False: the
    caller keeps the Lambertian result.  ``params`` still reports that Ward fit (the evidence).
    In ``per_pixel`` mode rho_L is the mean per-pixel diffuse coefficient of the fit pixels.
    The usable observations are computed once and shared by all fits and searches.  Each fit
    also tries the previous fit (or the scan's BRDF) as a start.

    Limits (measured): the grid must resolve the lobe: with beta = 0.1 (narrower than the
    ~9 deg between the half vectors of the paper's ring) even the true BRDF's search errs by
    ~4 deg on a relief and rho_s comes out half its value.  ``per_pixel`` mode needs a range
    of tilts: on a relief of small tilts (median ~10 deg) the diffuse coefficient and the
    lobe trade off (the per-pixel search with the true BRDF errs by ~10 deg there); on a
    sphere it recovers albedo and lobe.

    References
    ----------
    .. [1] E. Hahn, J. Baldwin, P. Duncan, Applied Optics 46 (2007), Section 3A, Eq. 4-5.
    .. [2] G. H. Golub, V. Pereyra, "Separable nonlinear least squares: the variable
       projection method and its applications", Inverse Problems 19 (2003) R1-R26.
    """
    inputs = _search_inputs(
        mode, images, lights, init_normals, valid, shadow_fraction, saturation, grid, gn_steps
    )
    per_pixel, lights32, start = inputs.per_pixel, inputs.lights32, inputs.start
    directions, n_steps = inputs.directions, inputs.n_steps
    n_obs, height, width = inputs.images32.shape
    profile_steps = _check_steps(profile_steps, "profile_steps")
    tol = float(tol)
    if not tol > 0:
        raise ValueError(f"tol must be > 0, got {tol}")
    _check_integer(max_iterations, "max_iterations", 1)
    max_fit_pixels, _, _ = _check_fit_options(max_fit_pixels, BETA_GRID, None)

    # The frame's search holds the usable observations, shared by all fits and searches.
    frame = WardSearch._from_checked(inputs)
    obs, valid_out = frame._obs, frame.valid
    fit_valid = valid_out & _usable_normals(start)
    idx = _fit_subsample(fit_valid, max_fit_pixels)
    obs_c = _gather_obs(obs, idx, n_obs, width)

    normals = start
    scanned = None
    searched_with = None  # the BRDF of the last full-frame search (None: none yet)

    def fit_sample(max_pixels):
        """Observations and start normals of at most ``max_pixels`` of the fit pixels."""
        sub = idx[_fit_subsample(np.ones(idx.size, bool), max_pixels)]
        return _gather_obs(obs, sub, n_obs, width), start.reshape(-1, 3)[sub]

    if scan:
        search_args = (lights32, directions, n_steps, per_pixel)
        scanned = _brdf_scan(*fit_sample(SCAN_MAX_PIXELS), *search_args)
        if scanned is not None:
            scanned = _coarse_alternation(
                *fit_sample(coarse_max_pixels), *search_args, profile_steps, scanned, tol
            )
    if progress is not None:
        progress("ward start scan", 1, 1)
    if scanned is not None:
        # The scan's BRDF found a lobe: start the alternation from its normal map.
        frame._set_brdf(scanned[0], scanned[1], scanned[2])
        normals = frame._launch(start, out=frame.new_output()).normals
        searched_with = np.array(scanned[:3], dtype=np.float64)
    history = []
    previous = None
    converged = False
    fit = None
    search = None
    iterations = 0
    for iterations in range(1, int(max_iterations) + 1):
        problem = WardFitProblem._from_checked(
            obs_c, normals.reshape(-1, 3)[idx], lights32, per_pixel, profile_steps
        )
        initial = (
            scanned
            if previous is None
            else (previous.rho_L if not per_pixel else 0.0, previous.rho_s, previous.beta)
        )
        fit = _fit(problem, BETA_GRID, initial)
        entry = {
            "rho_L": fit.rho_L,
            "rho_s": fit.rho_s,
            "beta": fit.beta,
            "psi": fit.psi,
            "psi_normals": None,
        }
        history.append(entry)
        if not fit.lobe_observed:
            search = None
            break
        frame._set_brdf(fit.rho_L, fit.rho_s, fit.beta)
        brdf = np.array([fit.rho_L, fit.rho_s, fit.beta])
        used = slice(1, 3) if per_pixel else slice(0, 3)  # per pixel, the search solves rho_L
        warm = (
            warm_search
            and searched_with is not None
            and bool(
                np.all(
                    np.abs(brdf - searched_with)[used]
                    <= WARM_SEARCH_MAX_CHANGE * np.abs(searched_with)[used]
                )
            )
        )
        search = frame._launch(normals, use_grid=not warm, out=frame.new_output())
        searched_with = brdf
        normals = search.normals
        entry["psi_normals"] = float(np.sum(search.psi[valid_out], dtype=np.float64))
        if progress is not None:
            progress(
                f"ward alternation: psi {entry['psi_normals']:.5g}", iterations, int(max_iterations)
            )
        if previous is not None:
            old = np.array([previous.rho_L, previous.rho_s, previous.beta])
            new = np.array([fit.rho_L, fit.rho_s, fit.beta])
            if np.all(np.abs(new - old) <= tol * np.abs(old)):
                converged = True
                break
        previous = fit

    params = dict(
        fit.params(),
        psi=fit.psi,
        psi_lambertian=fit.psi_lambertian,
        scan_rho_s=0.0 if scanned is None else float(scanned[1]),
        scan_beta=float("nan") if scanned is None else float(scanned[2]),
    )
    if search is None:  # no lobe: the Lambertian result stands
        lam_rho = (
            _lambertian_rho(obs_c, start.reshape(-1, 3)[idx], lights32) if not per_pixel else 0.0
        )
        out_normals = np.where(valid_out[..., None], start, 0).astype(np.float32)
        albedo = _lambertian_albedo(obs, start, lights32, valid_out, per_pixel, lam_rho)
        return WardResult(
            normals=out_normals,
            albedo=albedo,
            params=params,
            lobe_observed=False,
            history=history,
            iterations=iterations,
            converged=converged,
            valid=valid_out,
        )
    return WardResult(
        normals=search.normals,
        albedo=search.albedo,
        params=params,
        lobe_observed=True,
        history=history,
        iterations=iterations,
        converged=converged,
        valid=valid_out,
    )


def _lambertian_rho(obs_c, normals_c, lights32) -> float:
    """Global rho_L of the rho_s = 0 fit: sum w D I / sum w D^2 over the fit pixels."""
    d = np.maximum(normals_c.astype(np.float64) @ lights32.T.astype(np.float64), 0).T  # (K, P)
    w = obs_c > 0
    sdd = float(np.sum(w * d * d))
    return float(np.sum(d * obs_c) / sdd) if sdd > 0 else 0.0
