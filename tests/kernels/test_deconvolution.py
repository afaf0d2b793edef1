"""kernels.deconvolution: the camera PSF's taps, the Wiener-type filter, the TV deconvolution.

Each kernel against its numpy reference, and both against analytic truth: a known PSF's
transfer function, sinusoids blurred by an independent implementation of the PSF and restored
(the MTF after restoration), white noise through the filter (the predicted noise gain), and a
piecewise-constant scene blurred and restored by the TV deconvolution.
"""

import math

import numpy as np
import pytest
from scipy import ndimage
from scipy.stats import norm

from kernels.deconvolution import (
    SeparableFilter,
    TVDeconvolution,
    filter_stack,
    filter_stack_reference,
    gaussian_psf_taps,
    psf_transfer,
    tv_deconvolve,
    tv_deconvolve_reference,
    wiener_filter,
)

SIGMA = 0.7  # the realistic profile's camera PSF


def independent_taps(sigma):
    """The pixel-integrated Gaussian written independently (scipy's normal CDF)."""
    r = int(math.ceil(4 * sigma)) + 1
    n = np.arange(-r, r + 1)
    t = norm.cdf((n + 0.5) / sigma) - norm.cdf((n - 0.5) / sigma)
    return t / t.sum()


def blur(img, taps):
    """h ⊗ h with the image's edge pixels mirrored (scipy, not the kernels)."""
    out = ndimage.correlate1d(np.asarray(img, np.float64), taps, axis=-1, mode="reflect")
    return ndimage.correlate1d(out, taps, axis=-2, mode="reflect")


# --- the PSF --------------------------------------------------------------------------------


@pytest.mark.parametrize("sigma", [0.3, 0.7, 1.0, 2.5])
def test_taps_are_the_pixel_integrated_gaussian(sigma):
    t = gaussian_psf_taps(sigma)
    np.testing.assert_allclose(t, independent_taps(sigma), atol=1e-12)
    assert t.sum() == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_allclose(t, t[::-1], atol=1e-15)


@pytest.mark.parametrize("sigma", [0.7, 1.0])
def test_transfer_is_gaussian_times_pixel_aperture(sigma):
    """H(f) = Σ_k G(f + k)·sinc(f + k), G(f) = exp(−2π²σ²f²): the lens times the pixel
    aperture, sampled on the pixel grid (Poisson summation: the aliases k ≠ 0)."""
    f = np.linspace(0.0, 0.5, 21)
    analytic = sum(
        np.exp(-2 * (np.pi * sigma * (f + k)) ** 2) * np.sinc(f + k) for k in range(-3, 4)
    )
    np.testing.assert_allclose(psf_transfer(gaussian_psf_taps(sigma), f), analytic, atol=2e-4)


@pytest.mark.parametrize("bad", [0.0, -1.0, 6.0, float("nan")])
def test_taps_reject_bad_sigma(bad):
    with pytest.raises(ValueError, match="sigma_px"):
        gaussian_psf_taps(bad)


# --- the Wiener-type filter -------------------------------------------------------------------


def test_wiener_design_matches_its_formula():
    taps = gaussian_psf_taps(SIGMA)
    lam = 1e-3
    filt = wiener_filter(taps, lam)
    assert filt.design["rank"] <= 8
    assert filt.transfer(0.0, 0.0) == pytest.approx(1.0, abs=1e-9)  # flat fields keep their level
    f = np.array([0.05, 0.15, 0.25, 0.35])
    for fr, fc in [(f, 0 * f), (0 * f, f), (f, f)]:
        h = psf_transfer(taps, fr) * psf_transfer(taps, fc)
        d = 4 * np.sin(np.pi * fr) ** 2 + 4 * np.sin(np.pi * fc) ** 2
        design = h / (h * h + lam * d)
        np.testing.assert_allclose(filt.transfer(fr, fc), design, rtol=0.01, atol=0.01)
    assert filt.noise_gain == pytest.approx(np.sqrt(np.sum(filt.kernel**2)))


@pytest.mark.parametrize("per_pixel", [False, True])
def test_filter_kernel_matches_reference(per_pixel):
    rng = np.random.default_rng(3)
    img = rng.random((3, 37, 53)).astype(np.float32)
    img[1, 4, 7] = np.nan
    filt = wiener_filter(gaussian_psf_taps(SIGMA), 1e-2)
    got = filter_stack(img, filt, per_pixel=per_pixel)
    ref = filter_stack_reference(img, filt)
    assert got.shape == img.shape and got.dtype == np.float32
    np.testing.assert_allclose(got, ref, atol=2e-5, equal_nan=True)
    assert np.isnan(got[1, 4, 7]) and np.isfinite(got).sum() == img.size - 1
    two_d = filter_stack(img[0], filt, per_pixel=per_pixel)  # (H, W) in, (H, W) out
    np.testing.assert_allclose(two_d, got[0], atol=1e-6)


MTF_LAMBDA = 1e-3
MTF_FREQ_MAX = 0.3
MTF_TOL = 0.03


def test_restored_mtf():
    """Sinusoids blurred by σ = 0.7 px (MTF 0.41 at 0.3 cycles/px) come back within 3 % of
    their amplitude up to 0.3 cycles/px with λ = 1e-3, and exactly as the filter's
    transfer function predicts (0.3 %)."""
    taps = independent_taps(SIGMA)
    filt = wiener_filter(gaussian_psf_taps(SIGMA), MTF_LAMBDA)
    cols = np.arange(256)
    for f in (0.05, 0.1, 0.15, 0.2, 0.25, 0.3):
        img = np.broadcast_to(0.5 + 0.3 * np.cos(2 * np.pi * f * cols + 0.4), (48, 256))
        restored = filter_stack(blur(img, taps), filt)[:, 24:-24]
        x = cols[24:-24]
        design = np.stack(
            [np.ones_like(x), np.cos(2 * np.pi * f * x), np.sin(2 * np.pi * f * x)], 1
        )
        c, *_ = np.linalg.lstsq(design, restored[24], rcond=None)
        amp = np.hypot(c[1], c[2]) / 0.3
        predicted = psf_transfer(taps, f) * filt.transfer(0.0, f)
        assert amp == pytest.approx(predicted, abs=3e-3)
        if f <= MTF_FREQ_MAX:
            assert abs(amp - 1.0) <= MTF_TOL, (f, amp)
    assert psf_transfer(taps, 0.3) < 0.42  # the blur being undone is real


@pytest.mark.parametrize("lam", [1e-2, 1e-3])
def test_noise_gain_as_predicted(lam):
    rng = np.random.default_rng(5)
    noise = rng.standard_normal((4, 200, 200)).astype(np.float32)
    filt = wiener_filter(gaussian_psf_taps(SIGMA), lam)
    out = filter_stack(noise, filt)[:, 20:-20, 20:-20]
    assert out.std() == pytest.approx(filt.noise_gain, rel=0.02)
    assert filt.noise_gain > 1.5  # an inverse amplifies noise


def test_filter_errors():
    taps = gaussian_psf_taps(SIGMA)
    with pytest.raises(ValueError, match="regularization"):
        wiener_filter(taps, 0.0)
    with pytest.raises(ValueError, match="odd length"):
        wiener_filter(np.ones(4) / 4, 1e-2)
    with pytest.raises(ValueError, match="symmetric"):
        wiener_filter(np.array([0.1, 0.5, 0.4]), 1e-2)
    filt = wiener_filter(taps, 1e-2)
    with pytest.raises(ValueError, match="radius"):
        filter_stack(np.zeros((5, 5), np.float32), filt)
    with pytest.raises(ValueError, match=r"\(H, W\) or \(K, H, W\)"):
        filter_stack(np.zeros(5, np.float32), filt)
    with pytest.raises(ValueError, match="SeparableFilter"):
        filter_stack(np.zeros((40, 40), np.float32), "wiener")
    assert isinstance(filt, SeparableFilter)


# --- the TV deconvolution ---------------------------------------------------------------------


def scene(shape=(64, 72), k=3):
    """K images of one piecewise-constant scene (a disk, a bar, a step; shared edges, different
    levels per image), on the frame extended by the PSF radius."""
    rows, cols = np.mgrid[: shape[0], : shape[1]]
    disk = np.hypot(rows - 30.3, cols - 25.7) < 12.5
    bar = (cols > 45.5) & (cols < 53.2) & (rows > 10) & (rows < 55)
    step = rows > 47.4
    out = []
    for i in range(k):
        out.append(0.3 + 0.25 * disk * (1 + 0.3 * i) + 0.2 * bar * (2 - i) * 0.5 + 0.1 * step)
    return np.stack(out)


def blurred_valid(truth, taps):
    """The blur of the extended scene, cropped to the frame the camera sees."""
    r = len(taps) // 2
    b = blur(truth, taps)
    return b[:, r:-r, r:-r]


@pytest.mark.parametrize("per_pixel", [False, True])
def test_tv_kernel_matches_reference(per_pixel):
    rng = np.random.default_rng(2)
    g = (
        blurred_valid(scene(), independent_taps(SIGMA)) + 0.01 * rng.standard_normal((3, 56, 64))
    ).astype(np.float32)
    g[2, 10, 11] = np.nan
    taps = gaussian_psf_taps(SIGMA)
    got = tv_deconvolve(g, taps, 0.004, 40, per_pixel=per_pixel)
    ref = tv_deconvolve_reference(g, taps, 0.004, 40)
    np.testing.assert_allclose(got, ref, atol=2e-5, equal_nan=True)
    assert np.isnan(got[2, 10, 11]) and np.isfinite(got).sum() == g.size - 1
    solver = TVDeconvolution(g, taps, 0.004, per_pixel=per_pixel)  # resumable
    solver.run(15)
    np.testing.assert_allclose(solver.run(25), got, atol=1e-6, equal_nan=True)


TV_NOISE = 0.005
TV_RMS_MAX = 0.008  # restored RMS error bound (the blurred frames: 0.021)


def test_tv_restores_a_blurred_piecewise_constant_scene():
    """σ = 0.7 px blur and noise 0.005: the TV deconvolution (μ = 0.4 × noise) brings the RMS
    error against the sharp scene from 0.021 to below 0.008 (below the noise itself), and the
    disk's edge from two pixels between its 10 % and 90 % levels back to at most one."""
    taps = independent_taps(SIGMA)
    truth = scene()
    r = len(taps) // 2
    sharp = truth[:, r:-r, r:-r]
    rng = np.random.default_rng(7)
    g = blurred_valid(truth, taps) + TV_NOISE * rng.standard_normal(sharp.shape)
    u = tv_deconvolve(g, gaussian_psf_taps(SIGMA), 0.4 * TV_NOISE, 300)
    err_blurred = np.sqrt(np.mean((g - sharp) ** 2))
    err_restored = np.sqrt(np.mean((u - sharp) ** 2))
    assert err_blurred > 0.018
    assert err_restored < TV_RMS_MAX
    assert err_restored < 0.4 * err_blurred

    def transition_pixels(img):  # the disk's left edge along one row, at column ~9.5
        row = img[0, 30 - r, :24].astype(np.float64)
        lo, hi = row[:6].mean(), row[14:22].mean()
        v = (row - lo) / (hi - lo)
        return int(np.sum((v > 0.1) & (v < 0.9)))

    assert transition_pixels(sharp) == 0
    assert transition_pixels(g) >= 2
    assert transition_pixels(u) <= 1


def test_tv_without_weight_tends_to_the_inverse():
    """μ = 0 is the Landweber iteration: a noise-free smooth sinusoid (0.15 cycles/px, blurred
    MTF 0.82) is restored to 0.5 % of its amplitude."""
    taps = independent_taps(SIGMA)
    cols = np.arange(96)
    truth = np.broadcast_to(0.5 + 0.2 * np.cos(2 * np.pi * 0.15 * cols), (1, 40, 96))
    r = len(taps) // 2
    g = blurred_valid(truth, taps)
    u = tv_deconvolve(g, gaussian_psf_taps(SIGMA), 0.0, 200)
    sharp = truth[:, r:-r, r:-r]
    inner = (slice(None), slice(8, -8), slice(8, -8))
    assert np.abs(u - sharp)[inner].max() < 0.005 * 0.2 * 2
    assert np.abs(g - sharp)[inner].max() > 0.03


def test_tv_fills_missing_observations():
    taps = independent_taps(SIGMA)
    truth = scene(k=2)
    g = blurred_valid(truth, taps).astype(np.float32)
    g[0, 20:23, 30:33] = np.nan
    u_missing = TVDeconvolution(g, gaussian_psf_taps(SIGMA), 1e-3)
    out = u_missing.run(200)
    assert np.isnan(out[0, 20:23, 30:33]).all() and np.isfinite(out[1]).all()
    full = tv_deconvolve(
        np.nan_to_num(blurred_valid(truth, taps)), gaussian_psf_taps(SIGMA), 1e-3, 200
    )
    far = np.ones(g.shape[1:], bool)
    far[14:30, 24:40] = False
    assert np.abs(out[0][far] - full[0][far]).max() < 0.01


def test_tv_errors():
    taps = gaussian_psf_taps(SIGMA)
    g = np.zeros((2, 20, 20), np.float32)
    with pytest.raises(ValueError, match="weight"):
        tv_deconvolve(g, taps, -1.0)
    with pytest.raises(ValueError, match="iterations"):
        tv_deconvolve(g, taps, 0.01, -3)
    with pytest.raises(ValueError, match="non-negative"):
        tv_deconvolve(g, np.array([-0.1, 1.2, -0.1]), 0.01)
    with pytest.raises(ValueError, match="stack"):
        tv_deconvolve(np.zeros((2, 2, 2, 2)), taps, 0.01)
