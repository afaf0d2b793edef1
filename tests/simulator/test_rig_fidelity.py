"""Rig fidelity (issue 13): the simulator's projector response, camera optics, stage and polar
errors against analytic truth, the ``realistic`` profile, and bit-reproducible frames."""

import json
from dataclasses import replace

import numpy as np
import pytest

from acquisition.scan.projector_response import ProjectorResponse
from acquisition.simulator import RIG_PROFILES, Optics, SimulatedRig, quick_config
from acquisition.simulator.renderer import PRIMARY_IRRADIANCE, airy_intensity, apply_psf, psf_kernel
from acquisition.simulator.targets import background_plane, make_target, pixel_grid
from tests.ideal_optics import IDEAL
from tests.sim_rig import simulate_and_scan
from tests.simulator.fringes import four_step_phase, plate_phase_shift, wrap

# ----------------------------------------------------------------------------- projector response

# t = (1 + cos x)/2 through v^γ: (1 + c)²/4 = (3/2 + 2c + cos 2x / 2)/4, so B2/B1 = 1/4, B3 = 0;
# (1 + c)³/8 = (5/2 + 15c/4 + 3 cos 2x / 2 + cos 3x / 4)/8, so B2/B1 = 2/5, B3/B1 = 1/15.
ANALYTIC_HARMONICS = {2.0: (0.25, 0.0), 3.0: (0.4, 1.0 / 15.0)}


@pytest.mark.parametrize("gamma", sorted(ANALYTIC_HARMONICS))
def test_a_known_gamma_gives_the_known_harmonics_in_rendered_fringes(gamma):
    b2, b3 = ANALYTIC_HARMONICS[gamma]
    o = replace(IDEAL, projector_gamma=gamma, fringe_black=0.05)
    rig = SimulatedRig(background_plane((4, 64), 1.0), o, gain=0.5)
    row = rig.irradiance("fringe", 0.0, 16 * 0.2, 0.3)[1]  # 4 periods over the row
    c = np.abs(np.fft.rfft(row))
    # (to the renderer's pattern grid: linear interpolation between steps of period/64)
    assert c[8] / c[4] == pytest.approx(b2, abs=3e-4)
    assert c[12] / c[4] == pytest.approx(b3, abs=3e-4)
    # the black level: the mean is b + (1 − b)·E[t^γ] of the full scale the plane reaches
    white = rig.irradiance("white", 0.0)[1].mean()
    mean_t = {2.0: 3 / 8, 3.0: 5 / 16}[gamma]
    assert row.mean() / white == pytest.approx(0.05 + 0.95 * mean_t, abs=1e-4)
    r = ProjectorResponse("gamma", gamma, 0.05)
    assert r.harmonic_ratio(2) == pytest.approx(b2, abs=1e-9)
    assert r.harmonic_ratio(3) == pytest.approx(b3, abs=1e-9)


def test_linear_response_renders_the_linear_projector():
    """γ = 1 with black b is the legacy projector (black on the fringes) frame for frame."""
    o = Optics(pixel_pitch_mm=0.4, noise_sigma=0.0, quantize=False)
    a = SimulatedRig(make_target("flat", 0.4), o, gain=0.5)
    b = SimulatedRig(make_target("flat", 0.4), replace(o, projector_gamma=1.0), gain=0.5)
    for k in range(4):
        np.testing.assert_allclose(
            a.irradiance("fringe", 30.0, 1.2, k * np.pi / 2),
            b.irradiance("fringe", 30.0, 1.2, k * np.pi / 2),
            atol=1e-12,
        )
    np.testing.assert_allclose(a.irradiance("white", 30.0), b.irradiance("white", 30.0))


def test_black_level_lights_the_other_primaries_of_a_colour():
    o = replace(IDEAL, projector_gamma=2.2, fringe_black=0.02)
    rig = SimulatedRig(background_plane((8, 8), 1.0), o, gain=1.0)
    cos_t = np.cos(np.radians(35.8))
    red = rig.irradiance("red", 0.0)
    expect = (
        PRIMARY_IRRADIANCE["red"]
        + 0.02 * (PRIMARY_IRRADIANCE["green"] + PRIMARY_IRRADIANCE["blue"])
    ) * cos_t
    np.testing.assert_allclose(red, expect, rtol=1e-12)
    np.testing.assert_allclose(rig.irradiance("white", 0.0), cos_t, rtol=1e-12)
    gray = rig.irradiance("gray", 0.0, level=0.5)
    np.testing.assert_allclose(gray, (0.02 + 0.98 * 0.5**2.2) * cos_t, rtol=1e-12)


def test_precompensated_fringes_are_sinusoidal_again():
    """The drive r⁻¹(t) of the true response undoes it: no harmonics, full 4-step accuracy."""
    resp = ProjectorResponse("gamma", 2.2, 0.02)
    o = replace(IDEAL, projector_gamma=2.2, fringe_black=0.02)
    rig = SimulatedRig(background_plane((4, 64), 1.0), o, gain=0.5)
    row = rig.irradiance("fringe", 0.0, 3.2, 0.0, drive=resp.drive)[1]
    c = np.abs(np.fft.rfft(row))
    assert c[8] / c[4] < 1e-6 and c[12] / c[4] < 1e-6
    lut = ProjectorResponse(
        "lut",
        levels=tuple(np.linspace(0, 1, 33)),
        table=tuple(resp.irradiance(np.linspace(0, 1, 33))),
    )
    t = np.linspace(0, 1, 101)
    assert np.abs(lut.drive(t) - resp.drive(t)).max() < 0.02  # a 33-entry table is close
    assert np.abs(lut.irradiance(lut.drive(t)) - (0.02 + 0.98 * t)).max() < 1e-9


def test_projector_response_checks_its_values():
    with pytest.raises(ValueError, match="gamma"):
        ProjectorResponse("gamma", -1.0)
    with pytest.raises(ValueError, match="black_level"):
        ProjectorResponse("gamma", 2.2, 1.5)
    with pytest.raises(ValueError, match="levels"):
        ProjectorResponse("lut", levels=(0.0, 0.7), table=(0.0, 1.0))
    with pytest.raises(ValueError, match="table"):
        ProjectorResponse("lut", levels=(0.0, 0.5, 1.0), table=(0.0, 0.8, 0.5))
    with pytest.raises(ValueError, match="projector.response.type"):
        ProjectorResponse.from_manifest({"type": "spline"})
    with pytest.raises(ValueError, match="unknown key"):
        ProjectorResponse.from_manifest({"type": "gamma", "gamma": 2.2, "gama": 1})
    r = ProjectorResponse.from_manifest({"type": "gamma", "gamma": 2.2, "black_level": 0.02})
    assert r == ProjectorResponse("gamma", 2.2, 0.02)
    assert ProjectorResponse.from_manifest(r.to_manifest()) == r
    with pytest.raises(ValueError, match="projector_gamma or projector_lut"):
        Optics(projector_gamma=2.2, projector_lut=(0.0, 1.0))
    with pytest.raises(ValueError, match="psf"):
        Optics(psf="box")


# ----------------------------------------------------------------------------- camera optics


@pytest.mark.parametrize("kind", ["gaussian", "airy"])
def test_psf_conserves_flux(kind):
    img = np.zeros((41, 41))
    img[20, 20] = 1.0
    img[12, 27] = 0.5
    out = apply_psf(img, kind, 0.7)
    assert out.sum() == pytest.approx(1.5, rel=1e-12)
    assert out[20, 20] < 0.5  # it spreads
    k = psf_kernel(kind, 0.7)
    assert k.sum() == pytest.approx(1.0, rel=1e-12)
    np.testing.assert_allclose(k, k[::-1, ::-1])  # centred and symmetric


@pytest.mark.parametrize("sigma", [0.7, 1.0])
def test_gaussian_psf_blurs_a_rendered_step_by_its_width(sigma):
    """An albedo step at a pixel boundary (the flat block's edge, x = 3 mm): the differences
    of the blurred row are the pixel-integrated Gaussian, of variance σ² + 1/12 px² (Sheppard;
    exact to ~exp(−2π²σ²) relative, 6e-5 at σ = 0.7)."""
    o = replace(IDEAL, psf_sigma_px=sigma)
    s = make_target("flat", 0.2)
    sharp = SimulatedRig(s, IDEAL, gain=1.0).irradiance("white", 0.0)
    blurred = SimulatedRig(s, o, gain=1.0)
    img = blurred.camera_optics(blurred.irradiance("white", 0.0))
    H, W = img.shape
    x, _ = pixel_grid(H, W, 0.2)
    row = img[H // 2]
    edge = int(np.argmin(np.abs(x[0] - 3.1)))  # the first background pixel right of the block
    assert sharp[H // 2, edge - 1] < sharp[H // 2, edge]  # sharp: a step there
    d = np.diff(row[edge - 8 : edge + 8])
    pos = np.arange(d.size) - 7.0  # d[7] straddles the step (pixels edge−1 → edge)
    w = d / d.sum()
    assert np.sum(w * pos) == pytest.approx(0.0, abs=2e-3)
    assert np.sum(w * pos**2) == pytest.approx(sigma**2 + 1 / 12, rel=5e-3)


def test_airy_psf_has_its_zero_and_half_width():
    sigma = 0.7
    lam_n = sigma / 0.42
    assert airy_intensity(0.0, sigma) == pytest.approx(1.0)
    assert airy_intensity(1.2197 * lam_n, sigma) < 1e-6  # first dark ring at 1.22 λN
    assert airy_intensity(0.5145 * lam_n, sigma) == pytest.approx(0.5, abs=2e-3)  # FWHM 1.029 λN


def test_psf_blurs_fringes_by_its_transfer_function():
    """A Gaussian PSF multiplies a fringe's modulation by its MTF, exp(−2π²σ²/P²) (P in px)."""
    sigma, period_px = 0.8, 8
    o = replace(IDEAL, psf_sigma_px=sigma)
    rig = SimulatedRig(background_plane((24, 64), 1.0), o, gain=0.5)
    f = [
        rig.camera_optics(rig.irradiance("fringe", 0.0, period_px * 0.2, k * np.pi / 2))[12]
        for k in range(4)
    ]
    amp = 0.5 * np.hypot(f[3] - f[1], f[0] - f[2]) / (np.sum(f, axis=0) / 4)
    # the pixel-integrated taps: MTF of the sampled Gaussian, times the pixel box's sinc
    mtf = np.exp(-2 * np.pi**2 * sigma**2 / period_px**2) * np.sinc(1 / period_px)
    np.testing.assert_allclose(amp[16:48], mtf, rtol=2e-3)


# ----------------------------------------------------------------------------- stage and polar


def _fringe_direction_deg(rig, azimuth):
    phi = np.unwrap(np.unwrap(four_step_phase(rig, azimuth, 2.4), axis=0), axis=1)
    H, W = phi.shape
    x, y = pixel_grid(H, W, rig.optics.pixel_pitch_mm)
    A = np.stack([x.ravel(), y.ravel(), np.ones(x.size)], axis=1)
    gx, gy, _ = np.linalg.lstsq(A, phi.ravel(), rcond=None)[0]
    return np.degrees(np.arctan2(gy, gx)), 2 * np.pi / np.hypot(gx, gy)


@pytest.mark.parametrize("azimuth", [0.0, 120.0, 330.0])
def test_a_known_azimuth_offset_turns_the_reference_plane_fringes(azimuth):
    o = replace(IDEAL, stage_zero_offset_deg=0.25)
    rig = SimulatedRig(background_plane((40, 40), 1.0), o, gain=0.5, visit="background")
    direction, period = _fringe_direction_deg(rig, azimuth)
    assert wrap(np.radians(direction - azimuth - 0.25)) == pytest.approx(0.0, abs=1e-5)
    assert period == pytest.approx(2.4, rel=1e-5)
    assert rig.true_azimuth_deg(azimuth) == pytest.approx(azimuth + 0.25)


def test_stage_offsets_repeat_across_scenes_and_repeatability_does_not():
    o = replace(IDEAL, stage_offset_sigma_deg=0.2, stage_repeatability_deg=0.02)
    shape = (8, 8)
    rigs = [
        SimulatedRig(background_plane(shape, 1.0), o, seed=s, visit=v, stage_seed=3)
        for s, v in ((3, "object"), (4, "background"), (5, "calibration"))
    ]
    az = np.arange(0, 360, 30.0)
    err = np.array([[r.stage_error_deg(a) for a in az] for r in rigs])
    # the repeatable part dominates: the visits agree to the repeatability, not the offset
    assert 0.08 < np.std(err[0]) < 0.4
    spread = err - err.mean(axis=0)
    assert 0.002 < np.std(spread) < 0.05
    again = SimulatedRig(background_plane(shape, 1.0), o, seed=9, visit="object", stage_seed=3)
    assert [again.stage_error_deg(a) for a in az] == list(err[0])  # seeded, reproducible


def test_polar_error_changes_the_plate_phase_as_the_true_angle():
    p, h = 6.4, 1.3
    dphi = plate_phase_shift(replace(IDEAL, polar_error_deg=0.8), p, h)
    np.testing.assert_allclose(dphi, -2 * np.pi * h * np.tan(np.radians(36.6)) / p, atol=1e-4)


# ----------------------------------------------------------------------------- the profile


def test_realistic_profile_through_quick_config_and_the_sim_spec():
    from acquisition.capture.rig import open_rig

    cfg = quick_config("flat", 0.5, profile="realistic", psf_sigma_px=0.5)
    o = cfg.optics
    assert cfg.rig_profile == "realistic"
    assert (
        o.projector_gamma,
        o.fringe_black,
        o.psf_sigma_px,
        o.stage_offset_sigma_deg,
        o.stage_repeatability_deg,
        o.polar_error_deg,
    ) == (2.2, 0.02, 0.5, 0.2, 0.02, 0.5)
    rig = open_rig("sim:flat,pitch=0.5,profile=realistic,shape=40x48", open_devices=False)
    r = rig.bench.scenes["object"]
    assert r.optics == replace(Optics(**RIG_PROFILES["realistic"]), pixel_pitch_mm=0.5)
    assert r.shape == (40, 48) and rig.polar_angle_deg == 35.8  # the nominal geometry
    with pytest.raises(ValueError, match="perfect"):
        quick_config("flat", 0.5, profile="perfect")


@pytest.mark.slow  # a realistic scan simulated twice
def test_realistic_scan_records_the_truth_and_the_sim_rig_renders_it_bit_for_bit(tmp_path):
    A, _ = simulate_and_scan(
        tmp_path,
        "flat",
        ["--pitch", "0.5", "--azimuths", "4", "--periods", "2"]
        + ["--rig-profile", "realistic", "--psf", "airy"],
        "sim:flat,pitch=0.5,azimuths=4,periods=2,profile=realistic,psf=airy",
    )
    assert A.geometry.polar_angle_deg == 35.8 and A.geometry.azimuths_deg == (0, 90, 180, 270)
    truth = json.loads((tmp_path / "sim" / "truth" / "result.json").read_text())
    rig = truth["rig"]
    assert rig["profile"] == "realistic" and rig["polar_angle_true_deg"] == pytest.approx(36.3)
    true = np.array([rig["azimuths_true_deg"][v] for v in ("object", "background", "calibration")])
    assert np.all(np.abs(true - [0, 90, 180, 270]) < 1.0) and np.any(
        np.abs(true - [0, 90, 180, 270]) > 1e-3
    )
    assert rig["projector_response"] == {"type": "gamma", "gamma": 2.2, "black_level": 0.02}
    assert rig["camera_psf"] == {"kind": "airy", "sigma_px": 0.7}
    assert truth["simulation"]["optics"]["projector_gamma"] == 2.2


def test_realistic_frames_are_reproducible_per_frame_key():
    cfg = quick_config("flat", 0.5, profile="realistic")
    s = make_target("flat", 0.5)
    a = SimulatedRig(s, cfg.optics, seed=4)
    b = SimulatedRig(s, cfg.optics, seed=4)
    key = ("fringe", 60.0, 1.2, 2, 0)
    fa = a.capture("fringe", 60.0, 1.2, np.pi, frame_key=key)
    a.capture("white", 90.0, frame_key=("white", 90.0, None, None, 0))  # another frame between
    np.testing.assert_array_equal(fa, b.capture("fringe", 60.0, 1.2, np.pi, frame_key=key))
    np.testing.assert_array_equal(fa, a.capture("fringe", 60.0, 1.2, np.pi, frame_key=key))
