"""The rim test of the least-squares fusion (kernels.fusion.rim): a blurred silhouette or cliff
(structured-light pixels mixed across the step, their uncertainty blind to it) is not trusted,
while a sharp step is kept; holes across a silhouette are not filled from the normals.  Against
the analytic truth."""

import numpy as np
from scipy.ndimage import gaussian_filter

from kernels.fusion import fuse_lsq
from kernels.fusion.rim import rim_strips, silhouette_holes

from .test_fusion_lsq import CHI, normals_from_slopes, rms_um, tilt_normals
from .test_fusion_lsq_blur import SL_UM, blurred_sphere

LEVEL_MM = 3.0  # a plateau this high over the background
BLUR_PX = 1.0  # the structured light's blur (Gaussian sigma, pixels)


def plateau(rng, shape=(64, 96), blur=BLUR_PX):
    """A flat plateau LEVEL_MM high on columns >= 48, background 0 elsewhere (a vertical
    cliff the normals cannot see: (0, 0, 1) on both sides); structured light blurred across
    the cliff plus noise."""
    truth = np.zeros(shape)
    truth[:, 48:] = LEVEL_MM
    n = tilt_normals(normals_from_slopes(np.zeros(shape), np.zeros(shape)), 0.1, rng)
    h = gaussian_filter(truth, blur) if blur > 0 else truth
    h_sl = (h + rng.normal(0, SL_UM * 1e-3, shape)).astype(np.float32)
    return truth, n, h_sl


def test_blurred_cliff_is_not_trusted_and_stays_sharp():
    rng = np.random.default_rng(21)
    truth, n, h_sl = plateau(rng)
    u = np.full(h_sl.shape, SL_UM * 1e-3, np.float32)
    on = fuse_lsq(n, h_sl, CHI, sl_uncertainty=u)
    off = fuse_lsq(n, h_sl, CHI, sl_uncertainty=u, rim_test=False)
    ramp = np.zeros(truth.shape, bool)
    ramp[:, 46:50] = True  # within 2 px of the cliff: the blur mixes the sides
    far = ~ramp
    # without the test the ramp's mixed heights are kept (hundreds of um off)
    assert rms_um(off.height, truth, ramp) >= 300
    # with it the ramp is trimmed or takes its own side's height; the sides stay exact
    kept = ramp & np.isfinite(on.height)
    if kept.any():
        assert rms_um(on.height, truth, kept) <= 20
    assert on.counts["rim_distrusted"] >= 2 * truth.shape[0]
    assert rms_um(on.height, truth, far) <= 2 * SL_UM
    assert np.isfinite(on.height[far]).all()


def test_sharp_cliff_distrusts_nothing():
    rng = np.random.default_rng(22)
    truth, n, h_sl = plateau(rng, blur=0.0)
    u = np.full(h_sl.shape, SL_UM * 1e-3, np.float32)
    res = fuse_lsq(n, h_sl, CHI, sl_uncertainty=u)
    assert res.counts["rim_distrusted"] == 0
    assert res.cut_x[:, 47].all()
    assert np.isfinite(res.height).all()
    assert rms_um(res.height, truth) <= 2 * SL_UM


def test_blurred_sphere_rim_is_no_worse():
    # a sphere's steep blurred rim is biased by its curvature (tens of um), not mixed across
    # a step: the rim test leaves it to the normals' links as before (the blur term,
    # test_fusion_lsq_blur, is what addresses it) and must not make it worse
    rng = np.random.default_rng(23)
    truth, n_true, n, h_sl, inside, tilt = blurred_sphere(rng)
    u = np.full(h_sl.shape, SL_UM * 1e-3, np.float32)
    on = fuse_lsq(n, h_sl, CHI, sl_uncertainty=u)
    off = fuse_lsq(n, h_sl, CHI, sl_uncertainty=u, rim_test=False)
    rim = inside & (tilt > 78)
    kept = rim & np.isfinite(on.height)
    assert kept.sum() >= 0.5 * rim.sum()
    assert rms_um(on.height, truth, kept) <= 1.05 * rms_um(off.height, truth, rim)
    assert rms_um(on.height, truth, inside & (tilt < 60)) <= 1.05 * rms_um(
        off.height, truth, inside & (tilt < 60)
    )


def test_rim_strips_and_silhouette_holes_on_small_maps():
    # a strip of structured-light pixels cut from both sides, linked only along itself
    H, W = 6, 8
    has = np.ones((H, W), bool)
    lx = np.ones((H, W), bool)
    ly = np.ones((H, W), bool)
    lx[:, -1] = False
    ly[-1, :] = False
    cx = np.zeros((H, W), bool)
    cy = np.zeros((H, W), bool)
    for c in (2, 3):  # cuts on the edges 2|3 and 3|4: column 3 is a strip
        lx[:, c] = False
        cx[:, c] = True
    out = rim_strips(has, lx, ly, cx, cy)[0]  # the cuts are steps
    assert out[:, 3].all() and out.sum() == H
    # a lone pixel without links that touches a cut is not trusted; one that touches none is
    lx2, ly2, cx2 = lx.copy(), ly.copy(), cx.copy()
    lx2[1, 0] = ly2[0, 0] = ly2[1, 0] = False
    assert not rim_strips(has, lx2, ly2, cx2, cy)[0][1, 0]
    cx2[1, 0] = True
    assert rim_strips(has, lx2, ly2, cx2, cy)[0][1, 0]
    # with a silhouette zone, such a pixel is distrusted only inside it (a wedge's apex with an
    # unusable normal keeps its structured light; a blurred rim's link-less pixel does not)
    zone = np.zeros((H, W), bool)
    assert not rim_strips(has, lx2, ly2, cx2, cy, zone)[0][1, 0]
    zone[1, 0] = True
    assert rim_strips(has, lx2, ly2, cx2, cy, zone)[0][1, 0]
    # holes between a 3 mm plateau and the background are across a silhouette; a hole inside
    # the plateau is not
    h = np.zeros((20, 20), np.float32)
    h[:, 10:] = LEVEL_MM
    h[:, 9:11] = np.nan
    h[15, 15] = np.nan
    nz = np.zeros((20, 20, 3), np.float32)
    nz[..., 2] = 1.0
    sil = silhouette_holes(h, nz, np.ones((20, 20), bool), CHI, np.full((20, 20), 0.002))
    assert sil[:, 9:11].all()
    assert not sil[15, 15]
