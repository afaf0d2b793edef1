"""numpy / scipy.sparse reference of the least-squares fusion (:func:`~kernels.fusion.fuse_lsq`).

Every step written again in plain float64 numpy, the normal equations assembled as a
scipy.sparse matrix and solved directly (``spsolve``): the tests' independent reference of the
Taichi terms, solver and normals.  For small maps (a direct solve of a few 10^5 unknowns).
"""

import math

import numpy as np

from ._common import _check_map, _check_normals, _check_pitch, _check_valid
from .fill import push_pull_fill_reference, unanchored_holes
from .lsq_options import NORMAL_SIGMA_FALLBACK_DEG, NORMAL_SIGMA_FLOOR_DEG, _check_options
from .rim import rim_strips, silhouette_holes, silhouette_zone, steep_holes
from .surface import surface_normals_reference

__all__ = ["fuse_lsq_reference", "lsq_terms_reference", "normal_matrix_reference"]


def lsq_terms_reference(
    normals,
    h_sl,
    unc,
    pitch_mm,
    valid=None,
    *,
    max_slope_deg=87.0,
    crease_deg=10.0,
    step_sigmas=8.0,
    step_normal_sigma_deg=0.3,
) -> dict:
    """Edge targets dx, dy (mm), variance factors evx, evy, and the masks usable, has_sl,
    link_x, link_y, crease_x, crease_y, cut_x, cut_y (edge maps (H, W), the last column /
    row absent), as :mod:`.lsq_terms` defines them; float64."""
    n = np.asarray(normals, np.float64)
    hsl = np.asarray(h_sl, np.float64)
    u = np.asarray(unc, np.float64)
    chi = float(pitch_mm)
    shape = hsl.shape
    usable = np.all(np.isfinite(n), axis=-1) & (n[..., 2] > math.cos(math.radians(max_slope_deg)))
    if valid is not None:
        usable &= np.asarray(valid, bool)
    nn = np.where(usable[..., None], n, np.array([0.0, 0.0, 1.0]))
    nz = nn[..., 2]
    sx, sy = -nn[..., 0] / nz, -nn[..., 1] / nz
    vx = 0.5 * (nn[..., 0] ** 2 + nz**2) / nz**4
    vy = 0.5 * (nn[..., 1] ** 2 + nz**2) / nz**4
    has = np.isfinite(hsl)
    out = {"usable": usable, "has_sl": has}
    for axis, (s, var) in enumerate(((sx, vx), (sy, vy))):
        a = (slice(None), slice(None, -1)) if axis == 0 else (slice(None, -1), slice(None))
        b = (slice(None), slice(1, None)) if axis == 0 else (slice(1, None), slice(None))
        both = usable[a] & usable[b]
        d = np.where(both, 0.5 * chi * (s[a] + s[b]), 0.0)
        ev = np.where(both, 0.25 * chi * chi * (var[a] + var[b]), 0.0)
        cos = np.sum(nn[a] * nn[b], axis=-1) / np.sqrt(
            np.sum(nn[a] ** 2, axis=-1) * np.sum(nn[b] ** 2, axis=-1)
        )
        crease = both & (cos < math.cos(math.radians(crease_deg)))
        with np.errstate(invalid="ignore"):
            dsl = hsl[b] - hsl[a] if axis == 0 else hsl[a] - hsl[b]
            err = dsl - d
            step = (
                has[a]
                & has[b]
                & (
                    err * err
                    > step_sigmas**2
                    * (u[a] ** 2 + u[b] ** 2 + math.radians(step_normal_sigma_deg) ** 2 * ev)
                )
            )
        name = "xy"[axis]

        def full(x, fill=0.0):  # used within this iteration only
            m = np.full(shape, fill, dtype=np.asarray(x).dtype)
            m[a] = x  # noqa: B023
            return m

        out[f"d{name}"] = full(d)
        out[f"ev{name}"] = full(ev)
        out[f"crease_{name}"] = full(crease, False)
        out[f"cut_{name}"] = full(crease | step, False)
        out[f"link_{name}"] = full(both & ~crease & ~step, False)
    return out


def normal_matrix_reference(wx, wy, mu):
    """The normal matrix L_w + diag(mu) of :class:`~kernels.fusion.LsqSolver` as a
    scipy.sparse CSR matrix (unknowns in row-major order)."""
    import scipy.sparse as sp

    wx = np.array(wx, np.float64, copy=True)
    wy = np.array(wy, np.float64, copy=True)
    mu = np.asarray(mu, np.float64)
    h, w = mu.shape
    wx[:, -1] = 0.0
    wy[-1, :] = 0.0
    idx = np.arange(h * w).reshape(h, w)
    rows, cols, vals = [idx.ravel()], [idx.ravel()], [mu.ravel()]
    for p, q, ww in ((idx[:, :-1], idx[:, 1:], wx[:, :-1]), (idx[:-1, :], idx[1:, :], wy[:-1, :])):
        p, q, ww = p.ravel(), q.ravel(), ww.ravel()
        rows += [p, q, p, q]
        cols += [p, q, q, p]
        vals += [ww, ww, -ww, -ww]
    return sp.csr_matrix(
        (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(h * w, h * w)
    )


def _box(a, k):
    from scipy.ndimage import uniform_filter

    return uniform_filter(np.asarray(a, np.float64), k, mode="constant") * (k * k)


def fuse_lsq_reference(
    normals, h_sl, pitch_mm, *, sl_uncertainty=None, valid=None, normal_weight=None, **options
) -> dict:
    """numpy / scipy reference of :func:`~kernels.fusion.fuse_lsq` (direct sparse solves).

    Same parameters.  Returns a dict: ``height``, ``normals``, ``link_x``, ``link_y``,
    ``cut_x``, ``cut_y``, ``normal_sigma_deg``, ``sl_noise_ratio``, ``unmeasured``.
    """
    from scipy.sparse.linalg import spsolve

    from .lsq_options import estimate_sl_sigma

    o = _check_options(options)
    n = _check_normals(normals).astype(np.float64)
    shape = n.shape[:2]
    hsl_all = _check_map(h_sl, "h_sl", shape).astype(np.float64)
    chi = _check_pitch(pitch_mm)
    v = _check_valid(valid, shape)
    has = np.isfinite(hsl_all)
    if not has.any():
        raise ValueError("h_sl has no finite value")
    hsl = hsl_all
    if sl_uncertainty is None:
        u = np.full(shape, estimate_sl_sigma(hsl))
    else:
        u = _check_map(sl_uncertainty, "sl_uncertainty", shape).astype(np.float64)
        fin = np.isfinite(u) & (u > 0)
        u = np.where(fin, u, np.median(u[fin]))
    u = np.maximum(u, o["uncertainty_floor"] * np.median(u[has]))
    u_med = float(np.median(u[has]))
    has_all = has

    def terms(u):
        # the step test sees all the structured light; the rim test's pixels then lose their
        # position term (hsl, has: the trusted positions)
        nonlocal hsl, has
        t = lsq_terms_reference(
            n,
            hsl_all,
            u,
            chi,
            v,
            max_slope_deg=o["max_slope_deg"],
            crease_deg=o["crease_deg"],
            step_sigmas=o["step_sigmas"],
            step_normal_sigma_deg=o["step_normal_sigma_deg"],
        )
        t["distrust"] = np.zeros(shape, bool)
        t["strip_holes"] = np.zeros(shape, bool)
        if o["rim_test"]:
            t["distrust"], t["strip_holes"] = rim_strips(
                has_all,
                t["link_x"],
                t["link_y"],
                t["cut_x"] & ~t["crease_x"],
                t["cut_y"] & ~t["crease_y"],
                silhouette_zone(
                    hsl_all,
                    n,
                    t["usable"],
                    chi,
                    u,
                    k=o["step_sigmas"],
                    radius_px=o["rim_zone_px"],
                    max_slope_deg=o["max_slope_deg"],
                ),
            )
        has = has_all & ~t["distrust"]
        hsl = np.where(has, hsl_all, np.nan)
        return t

    t = terms(u)
    dx, dy, evx, evy = t["dx"], t["dy"], t["evx"], t["evy"]
    lx, ly = t["link_x"], t["link_y"]

    if o["normal_sigma_deg"] is None:
        ok = lx[:-1, :-1] & lx[1:, :-1] & ly[:-1, :-1] & ly[:-1, 1:]
        curl = dx[:-1, :-1] - dy[:-1, 1:] - dx[1:, :-1] + dy[:-1, :-1]
        var = evx[:-1, :-1] + evx[1:, :-1] + evy[:-1, :-1] + evy[:-1, 1:]
        c = (curl / np.sqrt(np.maximum(var, 1e-30)))[ok & (var > 0)]
        sig = 1.4826 * np.median(np.abs(c - np.median(c))) if c.size >= 16 else math.nan
        sigma_n = (
            max(sig, math.radians(NORMAL_SIGMA_FLOOR_DEG))
            if np.isfinite(sig)
            else math.radians(NORMAL_SIGMA_FALLBACK_DEG)
        )
    else:
        sigma_n = math.radians(o["normal_sigma_deg"])

    def bias(dx, dy, lx, ly):
        k = o["bias_window_px"]
        for d, link, axis in ((dx, lx, 1), (dy, ly, 0)):
            nb = np.roll(hsl, -1, axis=axis)
            ok = link & has & np.isfinite(nb)
            with np.errstate(invalid="ignore"):
                r = np.where(ok, (nb - hsl if axis == 1 else hsl - nb) - d, 0.0)
            num, den = _box(r, k), _box(ok, k)
            d += np.where(link & (den > 1e-6), num / np.maximum(den, 1e-6), 0.0)

    def drop_unmeasured(lx, ly):
        if o["rim_test"]:
            sil = silhouette_holes(
                hsl,
                n,
                t["usable"],
                chi,
                u,
                k=o["step_sigmas"],
                max_slope_deg=o["max_slope_deg"],
                grow_px=o["rim_grow_px"],
            )
            sil |= t["strip_holes"]
            if o["fill_sigma_ratio"] > 0:
                sil |= steep_holes(
                    has,
                    evx,
                    evy,
                    lx,
                    ly,
                    (o["fill_sigma_ratio"] * u_med) ** 2
                    / math.radians(o["step_normal_sigma_deg"]) ** 2,
                )
            lx = lx & ~(sil | np.roll(sil, -1, axis=1))
            ly = ly & ~(sil | np.roll(sil, -1, axis=0))
        um = unanchored_holes(has, lx, ly)
        return (um, lx & ~(um | np.roll(um, -1, axis=1)), ly & ~(um | np.roll(um, -1, axis=0)))

    if o["bias_window_px"] > 0:
        bias(dx, dy, lx, ly)
    unmeasured, lx, ly = drop_unmeasured(lx, ly)
    fill = push_pull_fill_reference(hsl, has).astype(np.float64)
    inv_var = 1.0 / sigma_n**2
    mu_med = o["sl_weight"] / u_med**2

    def system(wp, scale):
        rwx = np.minimum(wp, np.roll(wp, -1, axis=1))
        rwy = np.minimum(wp, np.roll(wp, -1, axis=0))
        wx = np.where(lx, rwx * inv_var / np.maximum(evx, 1e-30), 0.0)
        wy = np.where(ly, rwy * inv_var / np.maximum(evy, 1e-30), 0.0)
        mu = np.where(has, scale / u**2, o["fill_weight"] * mu_med)
        mu = np.where(unmeasured, mu_med, mu)
        target = np.where(has, hsl, fill)
        b = mu * target - wx * dx + wy * dy
        b[:, 1:] += (wx * dx)[:, :-1]
        b[1:, :] -= (wy * dy)[:-1, :]
        return normal_matrix_reference(wx, wy, mu), b

    nw = np.ones(shape) if normal_weight is None else np.asarray(normal_weight, np.float64)
    a, b = system(nw, o["sl_weight"])
    h = spsolve(a.tocsc(), b.ravel()).reshape(shape)
    scale = o["sl_weight"]
    wp = nw

    def reweight(h):
        # robust weights from the surface's slopes at the pixels
        gx = np.zeros(shape)
        cx = np.zeros(shape)
        fx = np.where(lx[:, :-1], h[:, 1:] - h[:, :-1], 0.0)
        gx[:, :-1] += fx
        gx[:, 1:] += fx
        cx[:, :-1] += lx[:, :-1]
        cx[:, 1:] += lx[:, :-1]
        gy = np.zeros(shape)
        cy = np.zeros(shape)
        fy = np.where(ly[:-1, :], h[:-1, :] - h[1:, :], 0.0)
        gy[:-1, :] += fy
        gy[1:, :] += fy
        cy[:-1, :] += ly[:-1, :]
        cy[1:, :] += ly[:-1, :]
        us = t["usable"]
        nn = np.where(us[..., None], n, np.array([0.0, 0.0, 1.0]))
        nz = nn[..., 2]
        sx, sy = -nn[..., 0] / nz, -nn[..., 1] / nz
        vx = 0.5 * (nn[..., 0] ** 2 + nz**2) / nz**4
        vy = 0.5 * (nn[..., 1] ** 2 + nz**2) / nz**4
        ex = np.where(cx > 0, gx / (np.maximum(cx, 1) * chi) - sx, 0.0)
        ey = np.where(cy > 0, gy / (np.maximum(cy, 1) * chi) - sy, 0.0)
        rho2 = (ex**2 / vx + ey**2 / vy) * inv_var
        wp = np.where(us, 1.0 / (1.0 + rho2 / o["robust_c"] ** 2), 1.0) * nw
        return wp

    for it in range(max(o["robust_iterations"], 1 if o["sl_blur_px"] > 0 else 0)):
        if it < o["robust_iterations"]:
            wp = reweight(h)
            a, b = system(wp, scale)
            h = spsolve(a.tocsc(), b.ravel()).reshape(shape)
        if it == 0 and o["sl_blur_px"] > 0:
            # the camera blur's bias sigma^2 / 2 |laplacian h| of the fused surface joins u
            lap = np.zeros(shape)
            lap[1:-1, :] += h[:-2, :] + h[2:, :] - 2 * h[1:-1, :]
            lap[:, 1:-1] += h[:, :-2] + h[:, 2:] - 2 * h[:, 1:-1]
            u = np.sqrt(u**2 + (0.5 * o["sl_blur_px"] ** 2 * lap) ** 2)
            t = terms(u)
            dx, dy, evx, evy = t["dx"], t["dy"], t["evx"], t["evy"]
            if o["bias_window_px"] > 0:
                bias(dx, dy, t["link_x"], t["link_y"])
            unmeasured, lx, ly = drop_unmeasured(t["link_x"], t["link_y"])
            wp = nw
            a, b = system(wp, scale)
            h = spsolve(a.tocsc(), b.ravel()).reshape(shape)
    # the structured light's noise check, after the reweighting
    res = np.where(has, hsl - h, 0.0)
    s3, n3 = _box(res, 3), _box(has, 3)
    s9, n9 = _box(res, 9), np.maximum(_box(has, 9), 1.0)
    band = s3 / np.maximum(n3, 1.0) - s9 / n9
    expected = u**2 * np.maximum(1.0 / np.maximum(n3, 1.0) - 1.0 / n9, 1e-6)
    ratio = float(np.median((band**2 / expected)[has]) / 0.4549)
    if ratio > o["sl_noise_ratio"]:
        a, b = system(wp, o["sl_weight"] / ratio)
        h = spsolve(a.tocsc(), b.ravel()).reshape(shape)
    h = np.where(unmeasured, np.nan, h)
    fb = n if v is None else np.where(v[..., None], n, np.nan)
    normals_out = surface_normals_reference(h.astype(np.float32), chi, t["cut_x"], t["cut_y"], fb)
    return {
        "height": h.astype(np.float32),
        "normals": normals_out,
        "link_x": lx,
        "link_y": ly,
        "cut_x": t["cut_x"],
        "cut_y": t["cut_y"],
        "normal_sigma_deg": math.degrees(sigma_n),
        "sl_noise_ratio": ratio,
        "unmeasured": unmeasured,
        "distrust": t["distrust"],
    }
