"""The simulated rig against analytic truth: exposure, geometry, fringes, shadows."""

from dataclasses import replace

import numpy as np
import pytest

from acquisition.scan import load_scan
from acquisition.simulator import SimulatedRig, light_direction, quick_config, simulate
from acquisition.simulator.targets import background_plane, make_target, pixel_grid
from tests.ideal_optics import IDEAL
from tests.simulator.fringes import four_step_phase, plate_phase_shift, wrap

FS = 65535.0
THETA = np.radians(35.8)


def test_background_white_level_is_gain_times_reflectance_cos_theta():
    rig = SimulatedRig(background_plane((20, 30), 0.9), IDEAL, gain=0.5)
    img = rig.capture("white", 60.0).astype(np.float64) / FS
    np.testing.assert_allclose(img, 0.5 * 0.9 * np.cos(THETA), rtol=1e-4)


def test_sphere_shading_is_lambertian_albedo_times_cos():
    s = make_target("mouseball", 0.5)
    rig = SimulatedRig(s, IDEAL, gain=1.0)
    for az in (0.0, 150.0):
        L = light_direction(35.8, az)
        img = rig.capture("white", az).astype(np.float64) / FS
        expect = np.clip(s.albedo * np.clip(s.normals @ L, 0, None), 0, 1)
        np.testing.assert_allclose(img, expect, atol=1.0 / FS)  # one count (truncation)


def test_auto_exposure_puts_brightest_pixel_at_target():
    s = make_target("mouseball", 0.5)
    rig = SimulatedRig(s, replace(IDEAL, exposure_target=0.9))
    peak = max(rig.capture("white", a).max() for a in np.arange(0, 360, 30.0)) / FS
    assert peak == pytest.approx(0.9, abs=1e-4)


@pytest.mark.parametrize("az", [0.0, 30.0, 135.0, 270.0])
def test_reference_fringe_phase_increases_toward_light(az):
    """Phase on the reference plane is 2π (x cosφ + y sinφ)/p in the CONVENTIONS.md frame."""
    p = 3.2
    rig = SimulatedRig(background_plane((24, 28), 1.0), IDEAL, gain=0.5)
    phi = four_step_phase(rig, az, p)
    x, y = pixel_grid(24, 28, IDEAL.pixel_pitch_mm)
    u = np.array([np.cos(np.radians(az)), np.sin(np.radians(az))])
    expect = 2 * np.pi * (x * u[0] + y * u[1]) / p
    assert np.abs(wrap(phi - expect)).max() < 1e-3


def test_plate_phase_shift_is_minus_2pi_h_tan_theta_over_p():
    p, h = 6.4, 1.3
    dphi = plate_phase_shift(IDEAL, p, h)
    np.testing.assert_allclose(dphi, -2 * np.pi * h * np.tan(THETA) / p, atol=1e-3)


def test_projector_blur_reduces_fringe_contrast_as_gaussian():
    p, sigma = 0.6, 0.06
    o = replace(IDEAL, projector_blur_mm=sigma, pixel_pitch_mm=0.05)
    rig = SimulatedRig(background_plane((8, 64), 1.0), o, gain=0.5)
    frames = [rig.capture("fringe", 0.0, p, k * np.pi / 2).astype(np.float64) for k in range(4)]
    i1, i2, i3, i4 = frames
    mean = (i1 + i2 + i3 + i4) / 4
    amp = 0.5 * np.hypot(i4 - i2, i1 - i3)
    expect = np.exp(-2 * np.pi**2 * sigma**2 / p**2)
    np.testing.assert_allclose(amp / mean, expect, rtol=0.01)


def test_sphere_casts_shadow_of_analytic_length():
    """Light from +x: the shadow on the plane ends at x = −R tanθ − R/cosθ."""
    from acquisition.simulator.targets import sphere

    R = 5.0
    s = sphere(
        "ball",
        2 * R,
        0.1,
        albedo=0.85,
        rho_s=0.0,
        beta=0.2,
        background_reflectance=1.0,
        margin_mm=12.0,
    )
    rig = SimulatedRig(s, replace(IDEAL, pixel_pitch_mm=0.1, shadows=True), gain=1.0)
    img = rig.capture("white", 0.0).astype(np.float64) / FS
    H, W = img.shape
    x, _ = pixel_grid(H, W, 0.1)
    row = H // 2
    end = -R * np.tan(THETA) - R / np.cos(THETA)
    xs = x[row]
    lit_bg = 1.0 * np.cos(THETA)
    assert img[row, np.argmin(np.abs(xs - (end + 0.3)))] == 0.0  # inside the shadow
    assert img[row, np.argmin(np.abs(xs - (end - 0.3)))] == pytest.approx(lit_bg, rel=1e-4)


def test_ward_lobe_brightens_the_specular_direction():
    s = make_target("ballbearing", 0.2)
    rig = SimulatedRig(s, IDEAL, gain=1.0)
    img = rig.capture("white", 0.0).astype(np.float64) / FS
    L = light_direction(35.8, 0.0)
    Hh = (L + [0, 0, 1]) / np.linalg.norm(L + [0, 0, 1])
    nh = s.normals @ Hh
    obj = s.object_mask
    # brightest object pixel lies near the half vector, not near L (Lambertian peak)
    k = np.argmax(np.where(obj, img, -1))
    assert nh.reshape(-1)[k] > 0.99
    lam_only = 0.22 * np.clip(s.normals @ L, 0, None)
    assert img.reshape(-1)[k] > 2.0 * lam_only.reshape(-1)[k]


def test_noise_level_and_determinism():
    o = replace(IDEAL, noise_sigma=0.005, quantize=True)
    rig = SimulatedRig(background_plane((64, 64), 1.0), o, gain=0.5, seed=3)
    a = rig.capture("white", 0.0, frame_key=("white", 0.0)).astype(np.float64) / FS
    b = rig.capture("white", 0.0, frame_key=("white", 0.0)).astype(np.float64) / FS
    c = rig.capture("white", 0.0, frame_key=("white", 30.0)).astype(np.float64) / FS
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    assert np.std(a - c) / np.sqrt(2) == pytest.approx(0.005, rel=0.1)


def test_gamma_is_applied_to_stored_values():
    o = replace(IDEAL, gamma=2.2)
    rig = SimulatedRig(background_plane((8, 8), 1.0), o, gain=0.5)
    v = rig.capture("white", 0.0).astype(np.float64) / FS
    np.testing.assert_allclose(v, (0.5 * np.cos(THETA)) ** (1 / 2.2), rtol=1e-4)


def test_simulate_writes_a_valid_scan_with_truth(tmp_path):
    cfg = quick_config("flat", 0.5, n_periods=2, color=True)
    path = simulate(tmp_path / "scan", cfg)
    scan = load_scan(path)
    g = scan.geometry
    assert len(g.azimuths_deg) == 12 and g.polar_angle_deg == 35.8
    assert len(scan.select("fringe")) == 12 * 2 * 4
    assert len(scan.select("reference_fringe")) == 12 * 2 * 4
    assert len(scan.select("calibration_fringe")) == 12 * 2 * 4
    assert scan.calibration_height_mm == 2.0
    assert scan.phase_increases == "toward_light"
    for name in (
        "normals.png",
        "albedo.png",
        "mask.png",
        "result.json",
        "height.tif",
        "object_mask.png",
        "color.png",
        "lit_count.png",
    ):
        assert (path / "truth" / name).is_file(), name
    assert not (tmp_path / ".scan.partial").exists()


def test_fringe_periods_cover_the_depth_range():
    from acquisition.simulator import fringe_periods

    cfg = quick_config("mouseball")
    periods = fringe_periods(cfg, 22.7, 35.8)
    assert periods[0] == 0.6
    assert all(b == pytest.approx(2 * a) for a, b in zip(periods, periods[1:]))
    assert periods[-1] > 2 * 22.7 * np.tan(THETA)


def test_image_shape_and_tablet_size_options(tmp_path):
    """An explicit camera shape centres the target in it; the tablet takes its size."""
    s = make_target("tablet", 0.2, shape=(100, 140), tablet_size_mm=(20.0, 12.0))
    assert s.height.shape == (100, 140)
    x, y = pixel_grid(100, 140, 0.2)
    inside = s.object_mask
    assert np.abs(x[inside]).max() == pytest.approx(10.0, abs=0.2)
    assert np.abs(y[inside]).max() == pytest.approx(6.0, abs=0.2)
    assert s.info["size_mm"] == [20.0, 12.0]
    assert make_target("mouseball", 0.5, shape=(64, 80)).height.shape == (64, 80)
    with pytest.raises(ValueError, match="tablet_size_mm"):
        make_target("flat", 0.2, tablet_size_mm=(5.0, 5.0))
    cfg = quick_config(
        "tablet",
        0.5,
        image_shape=(48, 72),
        tablet_size_mm=(16.0, 10.0),
        n_azimuths=3,
        n_periods=2,
        n_dark=1,
        color=False,
    )
    scan = load_scan(simulate(tmp_path / "s", cfg))
    assert scan.geometry.shape == (48, 72)
    assert scan.periods("fringe") == (1.2, 0.6)
