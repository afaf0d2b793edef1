"""The object visit's azimuth from the per-azimuth heights (issue 13).

The stage's repeatability puts the object session a little off the reference-plane visit at
every azimuth; the reference plane cannot see it, the heights can: each azimuth's height then
carries a tilt across its light that the other azimuths do not share.  :func:`visit_tilts`
measures those tilts, :func:`correct_object_visit` removes them and gives the offsets to the
light geometry (:mod:`acquisition.reconstruction.geometry`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["VisitTilts", "visit_tilts", "perpendicular_coordinate", "correct_object_visit"]


def perpendicular_coordinate(
    shape, pixel_pitch_mm: float, azimuth_deg: float, stride: int = 1
) -> np.ndarray:
    """n · (x, y) in mm at the pixel centres, n = (−sin φ, cos φ) ⟂ the light's azimuth φ.

    World x = +column, y = −row, origin at the frame centre (the stage axis, CONVENTIONS.md);
    every ``stride``-th row and column.  float64 (H', W').
    """
    H, W = shape
    xs = (np.arange(0, W, stride, dtype=np.float64) + 0.5 - W / 2.0) * pixel_pitch_mm
    ys = (H / 2.0 - np.arange(0, H, stride, dtype=np.float64) - 0.5) * pixel_pitch_mm
    a = math.radians(azimuth_deg)
    return -math.sin(a) * xs[None, :] + math.cos(a) * ys[:, None]


@dataclass(frozen=True)
class VisitTilts:
    """Each azimuth's height tilt about the stage axis, relative to the other azimuths."""

    slopes: np.ndarray
    """(A,) float64: height slope (mm per mm) of azimuth a's height along n_a (⟂ its light)
    that the other azimuths do not share."""
    uncertainties: np.ndarray
    """(A,) float64: their standard errors (the four quadrants' scatter, at least the formal
    least-squares error)."""
    pixels: int
    iterations: int

    def azimuth_offsets_deg(
        self, height_per_radian_mm, periods_mm, phase_increases: str = "toward_light"
    ):
        """The offsets δ_a (degrees) of the object visit's azimuths from the reference's.

        On the plane a visit turned by δ adds s (2π/p) δ n·r to the object-minus-reference
        phase (SCAN_FORMAT.md §6), a height slope t = c s (2π/p) δ: δ = t s p / (2π c).
        ``height_per_radian_mm`` and ``periods_mm`` (the finest, as measured): per azimuth.
        Returns (offsets, uncertainties), each (A,) float64.
        """
        s = 1.0 if phase_increases == "toward_light" else -1.0
        k = (
            s
            * np.asarray(periods_mm, np.float64)
            / (2 * np.pi * np.asarray(height_per_radian_mm, np.float64))
        )
        return np.degrees(self.slopes * k), np.degrees(self.uncertainties * np.abs(k))


ROBUST_ITERATIONS = 3
"""Iterations of :func:`visit_tilts` that re-select each azimuth's outliers."""


def _line(u, d):
    """Least squares d ≈ t u + o; returns (t, o, ok), ok False when u does not vary (then
    t = 0 and o the mean of d)."""
    um, dm = float(u.mean()), float(d.mean())
    du = u - um
    suu = float(np.einsum("i,i", du, du))  # (not np.dot: BLAS threads badly here)
    if suu <= 0:
        return 0.0, dm, False
    t = float(np.einsum("i,i", du, d - dm)) / suu
    return t, dm - t * um, True


def _robust_line(u, d, clip: float = 5.0):
    """Robust least squares d ≈ t u + o (MAD clipping); returns (t, o, keep, rms)."""
    keep = np.ones(d.size, bool)
    t = o = 0.0
    rms = 0.0
    for _ in range(4):
        t, o, ok = _line(u[keep], d[keep])
        if not ok:
            return t, o, keep, 0.0
        res = d - (t * u + o)
        mad = float(np.median(np.abs(res[keep]))) * 1.4826
        rms = float(np.sqrt(np.mean(res[keep] ** 2)))
        new = np.abs(res) <= max(clip * mad, 1e-9)
        if np.array_equal(new, keep):
            break
        keep = new
    return t, o, keep, rms


def _nanmedian0(a):
    """Median over axis 0 of the finite values, NaN where a column has none (np.sort puts
    NaN last; faster than np.nanmedian's masked sort for a short axis 0)."""
    srt = np.sort(a, axis=0)
    cnt = np.isfinite(a).sum(axis=0)
    lo = np.maximum((cnt - 1) // 2, 0)
    hi = np.maximum(cnt // 2, 0)
    idx = np.arange(a.shape[1])
    med = 0.5 * (srt[lo, idx] + srt[hi, idx])
    med[cnt == 0] = np.nan
    return med


def visit_tilts(
    heights,
    azimuths_deg,
    pixel_pitch_mm: float,
    max_samples: int = 40_000,
    max_iterations: int = 60,
    tolerance: float = 1e-9,
) -> VisitTilts | None:
    """The tilt of each azimuth's height that the others do not share.

    The stage lands each visit a little off the last one (its repeatability): the object is
    scanned at azimuth φ_a + δ_a while its reference plane was scanned at φ_a.  The phase
    difference then carries s (2π/p) δ_a n_a·r besides the height, a plane through the stage
    axis, tilted along n_a = (−sin φ_a, cos φ_a), which the reference plane cannot see.  Every
    azimuth sees the same surface, so the model h_a = h + t_a n_a·r + o_a determines every t_a
    as soon as the azimuths' directions are not all parallel (a plane common to all is the
    surface's own and is absorbed into h): alternately h = median_a(h_a − t_a n_a·r − o_a)
    and a robust line fit of h_a − h against n_a·r per azimuth, until the slopes settle
    (the error contracts by about ½ an iteration for azimuths spread around the circle).

    Parameters
    ----------
    heights : (A, H, W) array_like
        Per-azimuth heights (mm, NaN where unmeasured).
    azimuths_deg : (A,) array_like
        Each azimuth's direction (the reference visit's, measured or nominal).
    pixel_pitch_mm : float
    max_samples : int
        Sub-sample the frame to about this many pixels.

    Returns
    -------
    VisitTilts, or None with fewer than 3 azimuths, directions that do not span the plane, or
    fewer than 256 pixels seen by 3 azimuths.
    """
    h = np.asarray(heights)
    if h.ndim != 3:
        raise ValueError(f"heights: expected (A, H, W), got shape {h.shape}")
    A, H, W = h.shape
    az = np.asarray(azimuths_deg, np.float64)
    if az.shape != (A,):
        raise ValueError(f"azimuths_deg: expected {A} values, got shape {az.shape}")
    if A < 3:
        return None
    n = np.stack([-np.sin(np.radians(az)), np.cos(np.radians(az))], axis=1)
    sv = np.linalg.svd(n, compute_uv=False)
    if sv[-1] < 0.1 * sv[0]:
        return None
    stride = max(1, int(math.ceil(math.sqrt(H * W / max(int(max_samples), 1)))))
    hs = h[:, ::stride, ::stride].astype(np.float64)
    finite = np.isfinite(hs)
    use = finite.sum(axis=0) >= 3
    if use.sum() < 256:
        return None
    hs, finite = hs[:, use], finite[:, use]
    u = np.stack([perpendicular_coordinate((H, W), pixel_pitch_mm, a, stride)[use] for a in az])
    t = np.zeros(A)
    o = np.zeros(A)
    keep = finite.copy()
    it = 0
    for it in range(1, max_iterations + 1):
        model = t[:, None] * u + o[:, None]
        common = _nanmedian0(np.where(keep, hs - model, np.nan))
        new_t = t.copy()
        for a in range(A):
            if it <= ROBUST_ITERATIONS:  # the outliers settle in the first iterations
                sel = finite[a] & np.isfinite(common)
                ta, oa, k, _ = _robust_line(u[a][sel], hs[a][sel] - common[sel])
                keep[a] = False
                keep[a, np.flatnonzero(sel)[k]] = True
            else:  # then plain least squares on the pixels kept
                sel = keep[a] & np.isfinite(common)
                ta, oa, _ = _line(u[a][sel], hs[a][sel] - common[sel])
            new_t[a], o[a] = ta, oa
        change = float(np.max(np.abs(new_t - t)))
        t = new_t
        if change < tolerance:
            break
    # uncertainties: the four quadrants' scatter, at least the formal error
    unc = np.zeros(A)
    model = t[:, None] * u + o[:, None]
    common = _nanmedian0(np.where(keep, hs - model, np.nan))
    rows, cols = np.nonzero(use)
    rm, cm = np.median(rows), np.median(cols)
    quadrants = [sr & sc for sr in (rows < rm, rows >= rm) for sc in (cols < cm, cols >= cm)]
    for a in range(A):
        sel = keep[a] & np.isfinite(common)
        ua, d = u[a][sel], (hs[a] - common)[sel]
        res = d - (t[a] * ua + o[a])
        rms = float(np.sqrt(np.mean(res * res))) if res.size else 0.0
        spread = float(np.std(ua)) if ua.size else 0.0
        formal = rms / (spread * math.sqrt(max(ua.size, 1))) if spread > 0 else np.inf
        q = []
        for quad_mask in quadrants:
            m = quad_mask[sel]
            if m.sum() >= 32 and np.std(ua[m]) > 0:
                q.append(_line(ua[m], d[m])[0])
        quad = float(np.std(q, ddof=1) / math.sqrt(len(q))) if len(q) >= 3 else 0.0
        unc[a] = max(quad, formal)
    return VisitTilts(slopes=t, uncertainties=unc, pixels=int(use.sum()), iterations=it)


def correct_object_visit(
    heights,
    directions,
    height_per_radian_mm,
    finest_period_mm: float,
    pixel_pitch_mm: float,
    phase_increases: str,
    max_samples: int = 40_000,
):
    """Measure the object visit's azimuth offsets and remove their tilt from the heights.

    ``heights`` (A, H, W) float32 is corrected in place (h_a −= t_a n_a·r, see
    :func:`visit_tilts`); ``directions``: the reference visit's :class:`AzimuthEstimate` per
    azimuth; ``height_per_radian_mm``: the constant each azimuth's height used (of the finest
    period, ``finest_period_mm`` nominal, scaled by each azimuth's measured magnification).  Returns the
    directions with their ``object_offset_deg`` set and one report dict per azimuth, or the
    directions unchanged and None where the offsets cannot be measured.
    """
    from dataclasses import replace

    A, H, W = heights.shape
    tilts = visit_tilts(
        heights, [d.measured_deg for d in directions], pixel_pitch_mm, max_samples=max_samples
    )
    if tilts is None:
        return list(directions), None
    periods = [finest_period_mm * d.period_scale for d in directions]
    xs = (np.arange(W, dtype=np.float64) + 0.5 - W / 2.0) * pixel_pitch_mm
    ys = (H / 2.0 - np.arange(H, dtype=np.float64) - 0.5) * pixel_pitch_mm
    off, unc = tilts.azimuth_offsets_deg(height_per_radian_mm, periods, phase_increases)
    out, reports = [], []
    for a, d in enumerate(directions):
        # t n·r = t (−sin φ x + cos φ y): a row plus a column, added without a full frame
        phi = math.radians(d.measured_deg)
        cx = (-tilts.slopes[a] * math.sin(phi) * xs).astype(np.float32)
        cy = (tilts.slopes[a] * math.cos(phi) * ys).astype(np.float32)
        heights[a] -= cx[None, :]
        heights[a] -= cy[:, None]
        out.append(
            replace(d, object_offset_deg=float(off[a]), object_offset_uncertainty_deg=float(unc[a]))
        )
        reports.append(
            {
                "height_slope": float(tilts.slopes[a]),
                "height_slope_uncertainty": float(tilts.uncertainties[a]),
                "azimuth_offset_deg": float(off[a]),
                "azimuth_offset_uncertainty_deg": float(unc[a]),
                "pixels": tilts.pixels,
                "iterations": tilts.iterations,
                "height_removed": True,
            }
        )
    return out, reports
