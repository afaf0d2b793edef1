"""The least-squares fusion under camera blur (``sl_blur_px``): a sphere standing on a plane
whose structured light went through a Gaussian blur (its steep rim is biased by tens of um, far
beyond the noise its uncertainty map states), against the analytic truth; the term leaves a
plane alone; the Taichi path against the numpy / scipy reference."""

import numpy as np
import pytest
from scipy.ndimage import gaussian_filter

from kernels.fusion import fuse_lsq, fuse_lsq_reference

from .test_fusion_lsq import (
    CHI,
    KERNEL_REF_UM,
    angle_deg,
    grid,
    normals_from_slopes,
    rms_um,
    tilt_normals,
)

BLUR_PX = 1.0  # Gaussian sigma of the scene's camera blur, pixels
SL_UM = 2.0  # structured-light noise (and its stated uncertainty), um
NORMAL_DEG = 0.2  # photometric noise per tangent direction, degrees


def blurred_sphere(rng, shape=(112, 112), radius=2.2):
    """A sphere of ``radius`` mm cut by the plane z = 0 (its silhouette a vertical step of
    the full radius); structured light = the blurred truth plus noise."""
    x, y = grid(shape)
    r2 = x * x + y * y
    inside = r2 < radius * radius
    z = np.sqrt(np.maximum(radius * radius - r2, 0.0))
    truth = np.where(inside, z, 0.0)
    gx = np.where(inside, -x / np.maximum(z, 1e-9), 0.0)
    gy = np.where(inside, -y / np.maximum(z, 1e-9), 0.0)
    n_true = normals_from_slopes(gx, gy)
    n = tilt_normals(n_true, NORMAL_DEG, rng)
    h_sl = (gaussian_filter(truth, BLUR_PX) + rng.normal(0, SL_UM * 1e-3, shape)).astype(np.float32)
    tilt = np.degrees(np.arccos(np.clip(n_true[..., 2], -1, 1)))
    return truth, n_true, n, h_sl, inside, tilt


def test_blurred_rim_is_not_cut_loose_and_the_normals_own_it():
    rng = np.random.default_rng(11)
    truth, n_true, n, h_sl, inside, tilt = blurred_sphere(rng)
    u = np.full(h_sl.shape, SL_UM * 1e-3, np.float32)
    ring = inside & (tilt > 60) & (tilt < 78)  # steep, still well inside the rim
    cap = inside & (tilt < 45)
    plain = fuse_lsq(n, h_sl, CHI, sl_uncertainty=u)
    blur = fuse_lsq(n, h_sl, CHI, sl_uncertainty=u, sl_blur_px=BLUR_PX)
    # the blur bias on the steep ring is ~10x the stated noise; without the term the step test
    # cuts hundreds of edges there and the surface keeps the structured light's bias
    assert rms_um(h_sl, truth, ring) >= 10 * SL_UM
    assert plain.counts["steps"] >= 200
    assert blur.counts["steps"] <= 10
    assert rms_um(blur.height, truth, ring) <= 0.5 * rms_um(h_sl, truth, ring)
    assert rms_um(blur.height, truth, ring) <= 0.5 * rms_um(plain.height, truth, ring)
    e_blur = angle_deg(blur.normals, n_true)[ring].mean()
    assert e_blur <= 0.7 * angle_deg(plain.normals, n_true)[ring].mean()
    # the cap, where the blur's bias is below the noise, is no worse
    assert rms_um(blur.height, truth, cap) <= 1.05 * rms_um(plain.height, truth, cap)
    assert rms_um(blur.height, truth, cap) <= 0.8 * rms_um(h_sl, truth, cap)
    assert blur.sl_blur_rms_mm is not None and blur.sl_blur_rms_mm > 0
    assert plain.sl_blur_rms_mm is None


def test_blur_term_leaves_a_plane_alone():
    rng = np.random.default_rng(12)
    shape = (64, 80)
    x, y = grid(shape)
    truth = 0.3 * x - 0.2 * y + 1.0
    n = tilt_normals(normals_from_slopes(np.full(shape, 0.3), np.full(shape, -0.2)), 0.1, rng)
    h_sl = (truth + rng.normal(0, 0.004, shape)).astype(np.float32)
    u = np.full(shape, 0.004, np.float32)
    a = fuse_lsq(n, h_sl, CHI, sl_uncertainty=u)
    b = fuse_lsq(n, h_sl, CHI, sl_uncertainty=u, sl_blur_px=BLUR_PX)
    # a plane has no curvature: the term (the fused surface's noise) stays below 2 % of u,
    # i.e. adds < 0.02 % to it in quadrature
    assert b.sl_blur_rms_mm <= 0.02 * 0.004
    # the same surface up to the solver's stopping tolerance (0.1 u RMS per iteration)
    assert np.abs(a.height - b.height).max() * 1e3 <= 0.2
    assert rms_um(b.height, truth) <= 1.02 * rms_um(a.height, truth)
    assert b.counts["steps"] == a.counts["steps"] == 0


@pytest.mark.parametrize("options", [{}, {"bias_window_px": 9}])
def test_blur_term_matches_the_reference(options):
    rng = np.random.default_rng(13)
    truth, n_true, n, h_sl, inside, tilt = blurred_sphere(rng, shape=(64, 64), radius=1.2)
    u = np.full(h_sl.shape, SL_UM * 1e-3, np.float32)
    got = fuse_lsq(
        n, h_sl, CHI, sl_uncertainty=u, sl_blur_px=BLUR_PX, tol_sl_fraction=1e-4, **options
    )
    ref = fuse_lsq_reference(n, h_sl, CHI, sl_uncertainty=u, sl_blur_px=BLUR_PX, **options)
    for key in ("link_x", "link_y", "cut_x", "cut_y"):
        assert np.mean(getattr(got, key) != ref[key]) <= 0.002, key  # float32 vs float64 ties
    fin = np.isfinite(got.height) & np.isfinite(ref["height"])
    assert np.abs(got.height - ref["height"])[fin].max() * 1e3 <= 5 * KERNEL_REF_UM


def test_fusion_config_passes_the_blur_option_and_reports_it():
    from acquisition.reconstruction.fusion import FusionConfig, fuse

    rng = np.random.default_rng(14)
    truth, n_true, n, h_sl, inside, tilt = blurred_sphere(rng, shape=(64, 64), radius=1.2)
    u = np.full(h_sl.shape, SL_UM * 1e-3, np.float32)
    valid = np.ones(h_sl.shape, bool)
    off = fuse(n, h_sl, valid, CHI, FusionConfig(band_report=False), u)
    on = fuse(n, h_sl, valid, CHI, FusionConfig(band_report=False, lsq_sl_blur_px=BLUR_PX), u)
    assert off.report.sl_blur_px == 0.0 and off.report.sl_blur_rms_mm is None
    assert len(off.report.solves) == 3  # the default: unchanged
    assert on.report.sl_blur_px == BLUR_PX and on.report.sl_blur_rms_mm > 0
    assert len(on.report.solves) == 4  # one more solve
    ring = inside & (tilt > 60) & (tilt < 78)
    assert rms_um(on.height, truth, ring) < rms_um(off.height, truth, ring)
