"""Least-squares fusion of photometric normals and structured-light height (method ``lsq``).

One weighted least-squares problem over the whole map (after Nehab, Rusinkiewicz, Davis &
Ramamoorthi 2005), solved by multigrid-preconditioned conjugate gradients (:mod:`.multigrid`):

``E(h) = sum_edges w_e (h_q - h_p - d_e)^2 + sum_pixels mu_p (h_p - t_p)^2``

* Normal constraints on forward differences (edges between 4-neighbours, :mod:`.lsq_terms`):
  d_e = chi (S_p + S_q) / 2 with the photometric slopes S of Eq. 15.  Forward differences
  couple neighbours, so no mode of h escapes the normals (the paper's central differences
  leave the odd-even modes to the structured light alone).
* Weights are inverse variances.  w_e = 1 / (sigma_n^2 ev_e): ev_e is the variance factor of
  d_e for an angular error of the normals (it grows as 1 / n_z^4 on steep slopes), sigma_n the
  angular noise of the normals, estimated from their curl (a true surface's slopes are curl
  free, so the curl measures their noise).  mu_p = 1 / u_p^2 from the structured light's
  per-pixel uncertainty (its standard error over the azimuths), floored at a fraction of its
  median; holes have no position term (a weak pull toward a smooth fill keeps isolated pixels
  defined).  The split between the inputs follows: positions own the scales longer than about
  2 pi sqrt(w / mu) pixels, normals the shorter ones.
* Discontinuities are cut (no normal constraint across them, and the final surface's normals
  do not difference across them, :mod:`.surface`): creases where neighbouring normals differ
  by more than ``crease_deg``, steps where the structured light's difference disagrees with
  the normals' by more than ``step_sigmas`` standard deviations (silhouettes, cliffs).
  Cut and missing normal constraints are the Bilateral Normal Integration idea (Cao et al.
  2022) made explicit from the measurements.
* Optional Nehab-style bias correction: the normals' targets are corrected by the box-smoothed
  (``bias_window_px``) difference between the structured light's and the normals' edge
  differences, so that the normals carry no low-frequency bias into the fusion.
* Reweighting steps (``robust_iterations``, 2): a pixel whose normal disagrees with the fused
  surface by far more than its noise (outliers of the photometric fit) is down-weighted
  (Cauchy weight, scale ``robust_c`` sigma_n) and the map solved again; then, if the
  structured light's residual in a band of 3-9 pixels is ``sl_noise_ratio`` times larger than
  its uncertainty predicts (noise the uncertainty map does not see), the position weights are
  scaled down by that ratio and the map solved once more.
* Camera blur (``sl_blur_px``): a blurred structured-light height is biased by about
  sigma^2 / 2 times its Laplacian (pixels), which a steep rim or a groove makes far larger
  than the phase noise its uncertainty map measures (the simulated realistic rig: hundreds of
  um on a sphere's last pixels, which then pass the step test and are cut loose from the
  normals).  After the reweighting that bias, from the fused surface's curvature, joins u in
  quadrature, the links and cuts are decided again and the map solved once more.
* The rim test (``rim_test``, :mod:`.rim`): structured-light pixels in a piece of the link
  graph without a core pixel (a strip along a step: a blurred silhouette's or cliff's mixed
  pixels, whose stated uncertainty is blind to the mixing) keep their part in the step test
  but lose their position term; holes across a silhouette (the trusted structured light
  around them spans more than the normals can climb, and ``rim_grow_px`` more pixels of the
  same hole) and holes whose every link is too steep to carry the height to within
  ``fill_sigma_ratio`` x the structured light's median sigma are not filled.
* Pixels without structured light that no chain of normal links ties to a measured one are
  left unmeasured (NaN).
"""

import math
import time

import numpy as np

from kernels import runtime

from ._common import _GPU_BACKENDS, _LANES, _check_map, _check_normals, _check_pitch, _check_valid
from .fill import push_pull_fill, unanchored_holes
from .lsq_options import (
    _SAMPLE,
    LSQ_DEFAULTS,
    NORMAL_SIGMA_FALLBACK_DEG,
    NORMAL_SIGMA_FLOOR_DEG,
    LsqResult,
    _check_options,
    _sample,
    estimate_sl_sigma,
)
from .lsq_terms import (
    CREASE_X,
    CREASE_Y,
    CUT_X,
    CUT_Y,
    HAS_SL,
    LINK_X,
    LINK_Y,
    USABLE,
    _band_kernel,
    _bias_apply_kernel,
    _bias_residual_kernel,
    _blur_uncertainty_kernel,
    _curl_kernel,
    _robust_weights_kernel,
    _sl_residual_kernel,
    _slope_residual_kernel,
    _system_kernel,
    _terms_kernel,
    box_sum,
)
from .multigrid import LsqSolver
from .rim import rim_strips, silhouette_holes, silhouette_zone, steep_holes
from .surface import surface_normals

__all__ = ["LSQ_DEFAULTS", "LsqResult", "fuse_lsq", "estimate_sl_sigma"]


def fuse_lsq(
    normals, h_sl, pitch_mm, *, sl_uncertainty=None, valid=None, normal_weight=None, **options
) -> LsqResult:
    """Fuse photometric normals and structured-light height by weighted least squares (Taichi).

    Parameters
    ----------
    normals : (H, W, 3) array_like
        Photometric normals (CONVENTIONS.md frame: x = +col, y = -row, z toward the camera).
    h_sl : (H, W) array_like
        Structured-light height, mm, NaN in holes (not median filtered: the fusion weighs it).
    pitch_mm : float
        chi, mm.
    sl_uncertainty : (H, W) array_like, optional
        Standard deviation of ``h_sl`` per pixel, mm (the pipeline's ``sl_uncertainty.tif``;
        NaN: the median).  Default: one value for the map, :func:`estimate_sl_sigma`.
    valid : (H, W) array_like of bool, optional
        Pixels whose normal may be used (photometric validity, shadows).  Default: all.
    normal_weight : (H, W) array_like, optional
        Relative confidence of each pixel's normal in [0, 1] (e.g. its share of unshadowed
        observations: a least-squares normal from fewer lights is noisier); an edge takes the
        smaller of its two pixels'.  Default: 1.
    **options
        ``max_slope_deg`` (87): normals tilted more are not used.  ``crease_deg`` (10): a
        normal jump above this between neighbours cuts the edge.  ``step_sigmas`` (8),
        ``step_normal_sigma_deg`` (0.3): the step test (see module notes).
        ``uncertainty_floor`` (0.25): u is at least this x its median.  ``sl_weight`` (1):
        scale of mu.  ``normal_sigma_deg`` (None: from the curl).  ``bias_window_px`` (0 = off): the
        bias correction's box (odd).  ``robust_iterations`` (2), ``robust_c`` (2):
        reweighting.  ``sl_noise_ratio`` (4): the structured-light noise check.
        ``fill_weight`` (1e-6): the holes' pull toward the fill, relative to the median mu.
        ``sl_blur_px`` (0 = off): Gaussian sigma (pixels) of the camera blur the structured
        light went through; after the reweighting its bias, sigma^2 / 2 |laplacian h| of the
        fused surface, is added to u in quadrature, the links and cuts are decided again and
        the map solved once more (see module notes).
        ``tol_sl_fraction`` (0.1), ``max_iterations`` (100): each solve stops when an
        iteration changes h by less (RMS) than this x the structured light's median sigma,
        well below the noise that bounds the result.  ``levels`` (None): multigrid levels.
        ``rim_test`` (True), ``rim_grow_px`` (2), ``rim_zone_px`` (2: the silhouette window's
        radius), ``fill_sigma_ratio`` (2; 0 = off): the rim test and the holes left unfilled
        (see module notes).

    Returns
    -------
    LsqResult

    Raises
    ------
    ValueError
        Bad shapes, options, or no finite structured light.

    References
    ----------
    .. [1] D. Nehab, S. Rusinkiewicz, J. Davis, R. Ramamoorthi, "Efficiently combining
       positions and normals for precise 3D geometry", ACM TOG 24(3) (SIGGRAPH 2005).
    .. [2] X. Cao, H. Santo, B. Shi, F. Okura, Y. Matsushita, "Bilateral Normal Integration",
       ECCV 2022.
    .. [3] Hahn, Baldwin & Duncan, Applied Optics 46 (2007), Section 3C (the inputs, Eq. 15).
    """
    t_all = time.perf_counter()
    o = _check_options(options)
    n = _check_normals(normals)
    shape = n.shape[:2]
    hsl = _check_map(h_sl, "h_sl", shape)
    chi = _check_pitch(pitch_mm)
    v = _check_valid(valid, shape)
    v = np.ones(shape, np.uint8) if v is None else v.view(np.uint8)
    has = np.isfinite(hsl)
    if not has.any():
        raise ValueError("h_sl has no finite value")
    hsl = np.where(has, hsl, np.float32(np.nan)).astype(np.float32)
    info = runtime.ensure_initialized()
    lanes = 1 if info.backend in _GPU_BACKENDS else _LANES
    timings = {}

    # Structured-light standard deviation per pixel.
    t = time.perf_counter()
    if sl_uncertainty is None:
        sigma = estimate_sl_sigma(hsl)
        u = np.full(shape, sigma if np.isfinite(sigma) and sigma > 0 else chi / 100, np.float32)
    else:
        u = _check_map(sl_uncertainty, "sl_uncertainty", shape)
        fin = np.isfinite(u) & (u > 0)
        med = float(np.median(_sample(u[fin]))) if fin.any() else chi / 100
        u = np.where(fin, u, np.float32(med))
    u_med = float(np.median(_sample(u[has])))
    u = np.maximum(u, np.float32(o["uncertainty_floor"] * u_med)).astype(np.float32)
    u_med = float(np.median(_sample(u[has])))

    # Terms: targets, variance factors, links and cuts.
    dx, dy, evx, evy = (np.empty(shape, np.float32) for _ in range(4))
    flags = np.empty(shape, np.uint8)

    distrust = np.zeros(shape, bool)
    strip_holes = np.zeros(shape, bool)
    hpos = hsl  # the structured light trusted as positions (NaN: hole or distrusted)

    def terms(u):
        nonlocal hpos
        _terms_kernel(
            n,
            v,
            hsl,
            u,
            dx,
            dy,
            evx,
            evy,
            flags,
            chi,
            math.cos(math.radians(o["max_slope_deg"])),
            math.cos(math.radians(o["crease_deg"])),
            o["step_sigmas"] ** 2,
            math.radians(o["step_normal_sigma_deg"]) ** 2,
            lanes,
        )
        if o["rim_test"]:
            # the rim test (:mod:`.rim`): the cuts stay where the structured light put them,
            # the pixels of a blurred step lose their position term (no HAS_SL: the system
            # treats them as holes)
            distrust[...], strip_holes[...] = rim_strips(
                (flags & HAS_SL) != 0,
                (flags & LINK_X) != 0,
                (flags & LINK_Y) != 0,
                ((flags & CUT_X) != 0) & ((flags & CREASE_X) == 0),
                ((flags & CUT_Y) != 0) & ((flags & CREASE_Y) == 0),
                silhouette_zone(
                    hsl,
                    n,
                    (flags & USABLE) != 0,
                    chi,
                    u,
                    k=o["step_sigmas"],
                    radius_px=o["rim_zone_px"],
                    max_slope_deg=o["max_slope_deg"],
                ),
            )
            if distrust.any():
                flags[distrust] &= np.uint8(~HAS_SL & 0xFF)
                hpos = np.where(distrust, np.float32(np.nan), hsl)
            else:
                hpos = hsl

    terms(u)
    timings["terms"] = time.perf_counter() - t

    # Angular noise of the normals, from the normalized curl.
    t = time.perf_counter()
    if o["normal_sigma_deg"] is None:
        sig = float("nan")
        if min(shape) >= 2:
            stride = max(1, (shape[0] - 1) * (shape[1] - 1) // _SAMPLE)
            curl = np.empty(((shape[0] - 2) // stride + 1, shape[1] - 1), np.float32)
            _curl_kernel(dx, dy, evx, evy, flags, curl, stride)
            c = curl.ravel()
            c = c[np.isfinite(c)]
            if c.size >= 16:
                sig = 1.4826 * float(np.median(np.abs(c - np.median(c))))
        sigma_n = (
            max(sig, math.radians(NORMAL_SIGMA_FLOOR_DEG))
            if np.isfinite(sig)
            else math.radians(NORMAL_SIGMA_FALLBACK_DEG)
        )
    else:
        sigma_n = math.radians(float(o["normal_sigma_deg"]))

    # Optional correction of the normals' low-frequency bias from the positions.
    def bias():
        k = o["bias_window_px"]
        rx, okx, ry, oky = (np.empty(shape, np.float32) for _ in range(4))
        _bias_residual_kernel(dx, dy, hpos, flags, rx, okx, ry, oky)
        sq = _bias_apply_kernel(dx, box_sum(rx, k, lanes), box_sum(okx, k, lanes), flags, LINK_X)
        sq += _bias_apply_kernel(dy, box_sum(ry, k, lanes), box_sum(oky, k, lanes), flags, LINK_Y)
        n_links = int(np.count_nonzero(flags & LINK_X) + np.count_nonzero(flags & LINK_Y))
        return float(math.sqrt(sq / max(n_links, 1)))

    bias_rms = bias() if o["bias_window_px"] > 0 else None

    # Pixels no measurement reaches (islands of normals without structured light): their
    # links are dropped and they are pinned to the fill, so the solver does not chase their
    # free constants; they are reported unmeasured (NaN).
    def drop_unmeasured():
        if o["rim_test"]:
            # holes across a silhouette are not filled (:func:`.rim.silhouette_holes`)
            sil = silhouette_holes(
                hpos,
                n,
                (flags & USABLE) != 0,
                chi,
                u,
                k=o["step_sigmas"],
                max_slope_deg=o["max_slope_deg"],
                grow_px=o["rim_grow_px"],
            )
            sil |= strip_holes
            if o["fill_sigma_ratio"] > 0:  # holes the normals cannot carry the height into
                sil |= steep_holes(
                    np.isfinite(hpos),
                    evx,
                    evy,
                    (flags & LINK_X) != 0,
                    (flags & LINK_Y) != 0,
                    (o["fill_sigma_ratio"] * u_med) ** 2
                    / math.radians(o["step_normal_sigma_deg"]) ** 2,
                )
            if sil.any():
                drop_x = sil | np.roll(sil, -1, axis=1)
                drop_y = sil | np.roll(sil, -1, axis=0)
                flags[...] &= ~(drop_x * np.uint8(LINK_X) | drop_y * np.uint8(LINK_Y)).astype(
                    np.uint8
                )
        um = unanchored_holes(np.isfinite(hpos), (flags & LINK_X) != 0, (flags & LINK_Y) != 0)
        if um.any():
            drop_x = um | np.roll(um, -1, axis=1)
            drop_y = um | np.roll(um, -1, axis=0)
            flags[...] &= ~(drop_x * np.uint8(LINK_X) | drop_y * np.uint8(LINK_Y)).astype(np.uint8)
        return um

    unmeasured = drop_unmeasured()
    timings["weights"] = time.perf_counter() - t

    # The linear system, written into the solver's device buffers.
    t = time.perf_counter()
    fill = push_pull_fill(hpos, np.isfinite(hpos))
    inv_var = 1.0 / (sigma_n * sigma_n)
    mu_med = o["sl_weight"] / (u_med * u_med)
    if normal_weight is None:
        nw = np.ones(shape, np.float32)
    else:
        nw = _check_map(normal_weight, "normal_weight", shape)
        if not (np.all(np.isfinite(nw)) and nw.min() >= 0.0 and nw.max() <= 1.0):
            raise ValueError("normal_weight must be finite and in [0, 1]")
    wp = nw.copy()
    pinned = unmeasured.view(np.uint8)
    solver = LsqSolver(shape, levels=o["levels"], per_pixel=lanes == 1)
    buf = solver.buffers

    def system(sl_scale, start):
        _system_kernel(
            flags,
            evx,
            evy,
            wp,
            u,
            hpos,
            fill,
            pinned,
            dx,
            dy,
            inv_var,
            sl_scale,
            o["fill_weight"] * mu_med,
            mu_med,
            1 if start else 0,
            buf["wx"],
            buf["wy"],
            buf["mu"],
            buf["t"],
            buf["dx"],
            buf["dy"],
            buf["dinv"],
            buf["x"],
            lanes,
        )
        solver.rebuild(with_diagonal=False)

    system(o["sl_weight"], True)
    ev_links = _sample(evx[(flags & LINK_X) != 0])
    crossover = (
        2 * math.pi * math.sqrt(inv_var / float(np.median(ev_links)) / mu_med)
        if ev_links.size
        else float("inf")
    )
    solves = []
    tol_mm = o["tol_sl_fraction"] * u_med

    def solve():
        res = solver.solve(tol=tol_mm, max_iter=o["max_iterations"], energy=True)
        solves.append(
            {
                "iterations": res.iterations,
                "converged": bool(res.converged),
                "seconds": res.seconds,
                "residuals": [float(x) for x in res.residuals],
                "rms_update_mm": [float(x) for x in res.steps],
            }
        )
        return res.x

    h = solve()
    timings["solve"] = time.perf_counter() - t

    # Reweight (outlier normals), solve again; then check the structured light's noise.
    t = time.perf_counter()
    scale = o["sl_weight"]
    down = 0

    def reweight():
        # Cauchy weights on the normals' misfit in units of their noise sigma_n (a scale
        # taken from the misfit itself, which smooth photometric errors widen, let the
        # ball bearing's clustered outliers through: measured, README)
        rho2 = np.empty(shape, np.float32)
        _slope_residual_kernel(h, n, flags, chi, inv_var, rho2)
        count = int(_robust_weights_kernel(rho2, 1.0 / o["robust_c"] ** 2, wp))
        wp[...] *= nw
        return count

    blur_rms = None
    for it in range(max(o["robust_iterations"], 1 if o["sl_blur_px"] > 0 else 0)):
        if it < o["robust_iterations"]:
            down = reweight()
            system(scale, False)
            h = solve()
        if it == 0 and o["sl_blur_px"] > 0:
            # The camera blur's bias of the structured light, sigma^2 / 2 |laplacian h| of
            # the fused (once reweighted) surface, joins its uncertainty; links and cuts are
            # decided again (a steep rim's blurred structured light passes for steps) and
            # the robust weights start afresh (normals the cut-loose rim disagreed with were
            # down-weighted), solved again; the remaining reweightings follow.
            u2 = np.empty(shape, np.float32)
            _blur_uncertainty_kernel(h, u, 0.5 * o["sl_blur_px"] ** 2, u2)
            extra = np.sqrt(np.maximum(u2.astype(np.float64) ** 2 - u.astype(np.float64) ** 2, 0))
            blur_rms = float(np.sqrt(np.mean(_sample(extra[has]) ** 2)))
            u = u2
            terms(u)
            if o["bias_window_px"] > 0:
                bias_rms = bias()
            unmeasured[...] = drop_unmeasured()
            wp[...] = nw
            system(scale, False)
            h = solve()
    # Structured-light noise beyond its uncertainty, in the 3-9 px band of the residual (after
    # the reweighting: outlier normals would otherwise bend the surface and pass for it).
    res, hf = np.empty(shape, np.float32), np.empty(shape, np.float32)
    _sl_residual_kernel(h, hpos, res, hf)
    q = np.empty(shape, np.float32)
    _band_kernel(h, hpos, u, box_sum(res, 9, lanes), box_sum(hf, 9, lanes), q, lanes)
    q = _sample(q)
    q = q[np.isfinite(q)]
    ratio = float(np.median(q) / 0.4549) if q.size else None
    if ratio is not None and ratio > o["sl_noise_ratio"]:
        scale = o["sl_weight"] / ratio
        system(scale, False)
        h = solve()
    timings["reweight"] = time.perf_counter() - t

    # Unmeasured islands, the final surface's normals.
    t = time.perf_counter()
    h[unmeasured] = np.nan
    cut_x = (flags & CUT_X) != 0
    cut_y = (flags & CUT_Y) != 0
    # where both sides are cut the photometric normal stands in, however steep (a silhouette's
    # rim pixels are steeper than max_slope_deg yet measured)
    fallback = n if valid is None else np.where(v.astype(bool)[..., None], n, np.float32(np.nan))
    normals_out = surface_normals(h, chi, cut_x, cut_y, fallback)
    timings["normals"] = time.perf_counter() - t
    usable = (flags & USABLE) != 0
    link_x, link_y = (flags & LINK_X) != 0, (flags & LINK_Y) != 0

    counts = {
        "pixels": int(h.size),
        "usable_normals": int(usable.sum()),
        "links": int(link_x.sum() + link_y.sum()),
        "creases": int(np.count_nonzero(flags & CREASE_X) + np.count_nonzero(flags & CREASE_Y)),
        "steps": int(
            np.count_nonzero(cut_x & ((flags & CREASE_X) == 0))
            + np.count_nonzero(cut_y & ((flags & CREASE_Y) == 0))
        ),
        "holes": int((~has).sum()),
        "unmeasured": int(unmeasured.sum()),
        "rim_distrusted": int(distrust.sum()),
        "downweighted_fraction": down / max(int(usable.sum()), 1),
    }
    return LsqResult(
        height=h,
        normals=normals_out,
        link_x=link_x,
        link_y=link_y,
        cut_x=cut_x,
        cut_y=cut_y,
        normal_sigma_deg=math.degrees(sigma_n),
        sl_sigma_median_mm=u_med,
        sl_noise_ratio=ratio,
        sl_weight_scale=scale / o["sl_weight"],
        crossover_px=crossover,
        solves=tuple(solves),
        counts=counts,
        bias_rms_mm=bias_rms,
        seconds=time.perf_counter() - t_all,
        timings=timings,
        sl_blur_rms_mm=blur_rms,
    )
