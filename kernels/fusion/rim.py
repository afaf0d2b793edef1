"""The rim test of the least-squares fusion (:mod:`.lsq`): structured-light pixels that a
blurred step mixed with the other side are not trusted as positions.

A camera (or projector) blur mixes, at a silhouette or a cliff, the light of the object with
that of the surface beyond the step, 10-20 mm away in height.  A mixed pixel's phase, hence its
structured-light height, lies somewhere between the two sides, and the spread over the azimuths
(its uncertainty) does not show it: every azimuth sees the same mixture.  Such a pixel is
recognisable from the structured light alone: a sharp step is *one* edge where the structured
light disagrees with the normals (the step test of :mod:`.lsq_terms`), while a blurred one is
a ramp of them, so the pixels inside the ramp have a step on both opposite edges (left and
right, or up and down).  Those pixels, and the structured-light pixels touching them (the
next ring still carries the blur's tail), keep their part in the step test (the cuts stay
where the structured light put them) but lose their position term: their height comes from
the normals that link them to trusted pixels on their own side of the step, or, where no link
reaches one, they are left unmeasured (trimmed from the surface and the mask).

An ideal step (no blur) is one cut edge and distrusts nothing; an isolated structured-light
outlier (a spike) is two cuts in a row and is distrusted too, which is what it deserves.
"""

import numpy as np

__all__ = ["rim_strips", "silhouette_holes", "silhouette_zone", "steep_holes"]


def rim_strips(has_sl, link_x, link_y, step_x, step_y, zone=None):
    """Structured-light pixels that the normals tie to no surface of their own.

    The link graph (normal constraints between 4-neighbours) splits the map into pieces at
    the cuts.  A piece in which no pixel is linked on all four sides is at most about two
    pixels wide: a strip along a step (the ramp of a blurred silhouette or cliff) or a lone
    pixel; a piece that is a surface has such core pixels.  The structured-light pixels of
    core-less pieces that touch a step (the structured light's difference disagreeing with
    the normals'), a silhouette zone or a hole of the structured light (a strip between
    trusted creases only, such as a V-groove's bottom, is a true feature), and
    structured-light pixels without any link that touch a step (with a ``zone``: only those in
    it), are returned: their positions are not trusted.

    Parameters
    ----------
    has_sl : (H, W) bool
        Structured light present.
    link_x, link_y : (H, W) bool
        Normal links of the x edge (r, c)-(r, c+1) and the y edge (r, c)-(r+1, c).
    step_x, step_y : (H, W) bool
        Steps (cuts that are not creases) on the same edges.
    zone : (H, W) bool, optional
        Pixels near a silhouette (:func:`silhouette_zone`): a core-less piece with a pixel
        there is a rim strip too, steps or not; a pixel without links beside a step is
        distrusted only there (without a zone: wherever it is).

    Returns
    -------
    distrusted : (H, W) bool
        Structured-light pixels whose position is not trusted.
    strip_holes : (H, W) bool
        Holes in core-less pieces: a fill along a strip from its ends is an extrapolation,
        they are not filled.
    """
    from scipy import ndimage

    has = np.asarray(has_sl, bool)
    lx, ly = np.asarray(link_x, bool), np.asarray(link_y, bool)
    cx, cy = np.asarray(step_x, bool), np.asarray(step_y, bool)
    H, W = has.shape
    nl = lx.astype(np.int8) + ly
    nl[:, 1:] += lx[:, :-1]
    nl[1:, :] += ly[:-1, :]
    # the link graph on a doubled grid: pixels at even positions, their links between them
    g = np.zeros((2 * H - 1, 2 * W - 1), bool)
    g[::2, ::2] = True
    g[::2, 1::2] = lx[:, :-1]
    g[1::2, ::2] = ly[:-1, :]
    lab = ndimage.label(g)[0][::2, ::2]
    with_core = np.zeros(int(lab.max()) + 1, bool)
    with_core[lab[nl == 4]] = True
    touches = cx | cy
    touches[:, 1:] |= cx[:, :-1]
    touches[1:, :] |= cy[:-1, :]
    with_step = np.zeros_like(with_core)
    with_step[lab[touches]] = True
    # a piece that borders a hole of the structured light (the ramp of a silhouette whose
    # steep side the structured light lost)
    hole = ~has
    near = hole.copy()
    near[:, 1:] |= hole[:, :-1]
    near[:, :-1] |= hole[:, 1:]
    near[1:, :] |= hole[:-1, :]
    near[:-1, :] |= hole[1:, :]
    with_step[lab[has & near]] = True
    if zone is not None:
        with_step[lab[np.asarray(zone, bool)]] = True
    # a pixel without any link (its normal unusable, or every edge cut) beside a step: near a
    # silhouette it is a blurred rim's, elsewhere (a wedge's apex, whose normal is unusable)
    # its structured light is the only measurement there is
    lone = touches if zone is None else touches & np.asarray(zone, bool)
    distrusted = has & np.where(nl > 0, ~with_core[lab] & with_step[lab], lone)
    return distrusted, ~has & (nl > 0) & ~with_core[lab]


def silhouette_holes(
    h_sl: np.ndarray,
    normals: np.ndarray,
    usable: np.ndarray,
    chi: float,
    sigma: np.ndarray,
    *,
    radius_px: int = 2,
    k: float = 8.0,
    grow_px: int = 2,
    max_slope_deg: float = 87.0,
) -> np.ndarray:
    """Holes of the structured light that lie across a silhouette: not to be filled.

    Within ``radius_px`` of the hole pixel the trusted structured light spans a height range
    that the photometric slopes there cannot climb (more than their steepest slope over the
    window's width plus ``k`` times the structured light's standard deviation): the hole
    separates two surfaces (an object and the background far below it), and a fill from the
    normals would be an extrapolation along grazing normals into the step.

    Parameters
    ----------
    h_sl : (H, W) float
        Trusted structured-light height, mm (NaN: hole or distrusted).
    normals : (H, W, 3) float
    usable : (H, W) bool
        Pixels whose normal is usable.
    chi : float
        Pixel pitch, mm.
    sigma : (H, W) float
        Standard deviation of ``h_sl``, mm.

    Returns
    -------
    (H, W) bool
        Hole pixels at a silhouette.
    """
    from scipy import ndimage

    h = np.asarray(h_sl, np.float32)
    hole = ~np.isfinite(h)
    if not hole.any():
        return hole
    sil = hole & silhouette_zone(
        h, normals, usable, chi, sigma, radius_px=radius_px, k=k, max_slope_deg=max_slope_deg
    )
    if sil.any() and grow_px > 0:  # the hole's pixels near them: the same extrapolation
        sil = ndimage.binary_dilation(sil, iterations=int(grow_px), mask=hole)
    return sil


def silhouette_zone(
    h_sl,
    normals,
    usable,
    chi,
    sigma,
    *,
    radius_px: int = 2,
    k: float = 8.0,
    max_slope_deg: float = 87.0,
) -> np.ndarray:
    """Pixels within ``radius_px`` of which the trusted structured light spans more height
    than the photometric slopes there can climb over the window (plus ``k`` sigma): a
    silhouette or a cliff is near (see :func:`silhouette_holes`)."""
    from scipy import ndimage

    h = np.asarray(h_sl, np.float32)
    hole = ~np.isfinite(h)
    size = 2 * int(radius_px) + 1
    hi = ndimage.maximum_filter(np.where(hole, -np.inf, h), size=size, mode="nearest")
    lo = ndimage.minimum_filter(np.where(hole, np.inf, h), size=size, mode="nearest")
    nz = np.clip(
        np.abs(np.nan_to_num(np.asarray(normals, np.float32)[..., 2])),
        np.cos(np.radians(max_slope_deg)),
        1.0,
    )
    slope = np.where(
        usable,
        np.sqrt(np.maximum(1.0 - nz * nz, 0.0)) / nz,
        np.float32(np.tan(np.radians(max_slope_deg))),
    )
    climb = ndimage.maximum_filter(slope, size=size, mode="nearest") * np.float32((size - 1) * chi)
    s = ndimage.maximum_filter(
        np.where(hole, 0.0, np.asarray(sigma, np.float32)), size=size, mode="nearest"
    )
    with np.errstate(invalid="ignore"):
        return np.isfinite(hi) & np.isfinite(lo) & (hi - lo > climb + k * s)


def steep_holes(has_sl, evx, evy, link_x, link_y, max_ev) -> np.ndarray:
    """Holes whose every normal link has a variance factor above ``max_ev``.

    A fill from the normals is only as good as its links: at a grazing normal the slope's
    variance per unit angular variance (``ev``, mm^2 / rad^2, :mod:`.lsq_terms`) grows as
    1 / n_z^4, and a hole reached only through such links is not filled.

    Parameters
    ----------
    has_sl : (H, W) bool
        Trusted structured light.
    evx, evy : (H, W) float
        Variance factors of the x and y edges.
    link_x, link_y : (H, W) bool
        Normal links of the same edges.
    max_ev : float
        Largest variance factor a fill may rest on (mm^2 / rad^2).

    Returns
    -------
    (H, W) bool
    """
    hole = ~np.asarray(has_sl, bool)
    lx, ly = np.asarray(link_x, bool), np.asarray(link_y, bool)
    best = np.where(lx, evx, np.inf)
    best[:, 1:] = np.minimum(best[:, 1:], np.where(lx, evx, np.inf)[:, :-1])
    best = np.minimum(best, np.where(ly, evy, np.inf))
    best[1:, :] = np.minimum(best[1:, :], np.where(ly, evy, np.inf)[:-1, :])
    return hole & np.isfinite(best) & (best > max_ev)
