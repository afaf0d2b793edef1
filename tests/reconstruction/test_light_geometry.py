"""Light geometry from the scan (issue 13, item 5): azimuths from the reference-plane fringe
direction, the polar angle from the calibration constants, used by photometric stereo."""

import json
import math

import numpy as np
import pytest

from acquisition.reconstruction.geometry import (
    AzimuthEstimate,
    LightGeometryConfig,
    light_geometry,
    measure_azimuth,
    polar_from_constants,
    reference_fringe_direction,
)
from acquisition.simulator.targets import pixel_grid


def _plane_phase(shape, pitch, azimuth_deg, period, sign=1.0, ripple=0.0, noise=0.0, seed=0):
    H, W = shape
    x, y = pixel_grid(H, W, pitch)
    a = math.radians(azimuth_deg)
    psi = sign * 2 * np.pi * (x * math.cos(a) + y * math.sin(a)) / period + 0.7
    # a projector-gamma-like phase error: a ripple at 4× the fringe frequency
    psi = (
        psi + ripple * np.sin(4 * psi) + noise * np.random.default_rng(seed).standard_normal(shape)
    )
    return np.angle(np.exp(1j * psi))


@pytest.mark.parametrize("azimuth", [0.0, 30.3, 89.8, 181.0, 299.75])
def test_fringe_direction_recovers_a_known_azimuth_despite_ripple_and_noise(azimuth):
    phi = _plane_phase((180, 200), 0.05, azimuth, 0.6, ripple=0.1, noise=0.02)
    est = reference_fringe_direction(phi, 0.6, 0.05, "toward_light", nominal_deg=round(azimuth))
    assert (
        est.measured_deg == pytest.approx(azimuth % 360, abs=2e-3)
        or abs(est.measured_deg - 360 - azimuth) < 2e-3
    )
    assert est.period_mm == pytest.approx(0.6, rel=1e-4)
    assert est.uncertainty_deg < 2e-3
    assert est.difference_deg == pytest.approx(azimuth - round(azimuth), abs=2e-3)


def test_fringe_direction_follows_phase_increases_and_skips_invalid_pixels():
    phi = _plane_phase((120, 120), 0.05, 60.0, 0.6, sign=-1.0)
    valid = np.ones(phi.shape, bool)
    phi[40:60, 40:90] = np.nan  # a shadow or a speck on the reference plane
    phi[10:20, 10:20] = 2.5  # garbage the robust fit drops
    est = reference_fringe_direction(phi, 0.6, 0.05, "away_from_light", 60.0, valid=valid)
    assert est.measured_deg == pytest.approx(60.0, abs=2e-3)
    with pytest.raises(ValueError, match="samples per period"):
        reference_fringe_direction(phi, 0.6, 0.4, "toward_light")


def test_measure_azimuth_takes_the_finest_resolvable_period():
    periods = [4.8, 2.4, 1.2, 0.6]  # coarsest first, as the scan lists them
    phases = [_plane_phase((60, 60), 0.2, 45.2, p) for p in periods]
    est = measure_azimuth(phases, periods, 0.2, "toward_light", 45.0, stride=2)
    assert est.nominal_period_mm == 2.4  # 0.6 and 1.2 have < 5 samples per period at stride 2
    assert est.measured_deg == pytest.approx(45.2, abs=1e-3)
    assert est.period_scale == pytest.approx(1.0, abs=1e-5)
    assert measure_azimuth(phases[3:], periods[3:], 0.2, "toward_light", 45.0) is None


def test_polar_angle_from_analytic_constants():
    theta = 36.3
    p = np.full(12, 0.6)
    c = -p / (2 * np.pi * math.tan(math.radians(theta)))
    t, u, per = polar_from_constants(c, p, "toward_light")
    assert t == pytest.approx(theta, abs=1e-9) and u == pytest.approx(0.0, abs=1e-9)
    t2, _, _ = polar_from_constants(-c, p, "away_from_light")
    assert t2 == pytest.approx(theta, abs=1e-9)
    with pytest.raises(ValueError, match="phase_increases"):
        polar_from_constants(-c, p, "toward_light")


class _Cal:
    finest_period_mm = 0.6

    def __init__(self, theta):
        self.c = -0.6 / (2 * np.pi * math.tan(math.radians(theta)))

    def constant(self, azimuth_deg):
        return self.c


def _est(nominal, measured):
    return AzimuthEstimate(nominal, measured, 0.001, 0.6, 1e-5, 1000, 0.6)


def test_light_geometry_warns_beyond_the_tolerances_and_gives_the_light_directions():
    az = [_est(0.0, 0.05), _est(120.0, 120.3), _est(240.0, 239.99)]
    lg = light_geometry(az, 35.8, _Cal(36.3), "scan", "toward_light")
    assert lg.polar_measured_deg == pytest.approx(36.3) and lg.polar_source == "calibration plate"
    assert len(lg.warnings) == 2
    assert "1 of 3 azimuths" in lg.warnings[0] and "120.300" in lg.warnings[0]
    assert "polar angle" in lg.warnings[1]
    L = lg.light_directions()
    t = math.radians(36.3)
    np.testing.assert_allclose(
        L[1],
        [
            math.sin(t) * math.cos(math.radians(120.3)),
            math.sin(t) * math.sin(math.radians(120.3)),
            math.cos(t),
        ],
    )
    quiet = light_geometry(
        az, 36.2, _Cal(36.3), "file", "toward_light", LightGeometryConfig(azimuth_tolerance_deg=0.5)
    )
    assert quiet.warnings == () and quiet.polar_source == "calibration file"
    none = light_geometry(az, 35.8, None, "geometry", "toward_light")
    assert none.polar_measured_deg is None and none.polar_deg == 35.8
    assert json.dumps(lg.to_json())


@pytest.mark.slow
def test_reconstruct_measures_the_simulated_rig_geometry(sims, capsys):
    """A known stage error and polar error, recovered from the scan and used for the normals."""
    from scripts.cli import main

    over = dict(
        n_azimuths=6,
        color=False,
        stage_zero_offset_deg=0.15,
        stage_offset_sigma_deg=0.1,
        polar_error_deg=0.6,
    )
    scan = sims.scan("mouseball", 0.25, **over)
    truth = json.loads((scan / "truth" / "result.json").read_text())["rig"]
    out = scan.parent / (scan.name + "_lg")
    assert main(["reconstruct", str(scan), str(out), "-q"]) == 0
    err = capsys.readouterr().err
    assert "warning" in err and "polar angle" in err
    res = json.loads((out / "result.json").read_text())
    lg = res["structured_light"]["light_geometry"]
    measured = np.array([a["measured_deg"] for a in lg["azimuths"]])
    true_ref = np.array(truth["azimuths_true_deg"]["background"])
    assert np.abs(measured - true_ref).max() < 0.01  # no repeatability: every visit agrees
    assert lg["polar_angle"]["measured_deg"] == pytest.approx(36.4, abs=0.05)
    assert res["photometric"]["light_directions"]["source"] == "measured"
    assert len(res["warnings"]) == 2
    # photometric stereo with the measured directions beats the nominal ones
    nominal = scan.parent / (scan.name + "_lg_nominal")
    assert main(["reconstruct", str(scan), str(nominal), "-q", "--light-geometry", "nominal"]) == 0
    from acquisition.evaluation.metrics import evaluate

    e_meas = evaluate(out, scan / "truth")["regions_photometric"]["object"]["normals_deg"]
    e_nom = evaluate(nominal, scan / "truth")["regions_photometric"]["object"]["normals_deg"]
    assert e_meas["mean"] < 0.5 * e_nom["mean"], (e_meas, e_nom)


@pytest.mark.slow
def test_realistic_profile_light_geometry_within_the_bars(sims):
    """The realistic rig: azimuths within 0.05° of the true reference-plane azimuths, the polar
    angle within 0.1° (the projector response uncorrected, which biases it most)."""
    out = sims.out("flat", 0.1, "realistic", n_azimuths=6, color=False)
    scan = sims.scan("flat", 0.1, "realistic", n_azimuths=6, color=False)
    truth = json.loads((scan / "truth" / "result.json").read_text())["rig"]
    lg = json.loads((out / "result.json").read_text())["structured_light"]["light_geometry"]
    measured = np.array([a["measured_deg"] for a in lg["azimuths"]])
    err = (measured - np.array(truth["azimuths_true_deg"]["background"]) + 180) % 360 - 180
    assert np.abs(err).max() < 0.05
    assert np.all([a["uncertainty_deg"] < 0.05 for a in lg["azimuths"]])
    assert abs(lg["polar_angle"]["measured_deg"] - truth["polar_angle_true_deg"]) < 0.1
    # the object visit's azimuths (the stage's repeatability since the reference visit),
    # from the per-azimuth heights' tilts: what photometric stereo uses
    obj = np.array([a["object_measured_deg"] for a in lg["azimuths"]])
    true_obj = np.array(truth["azimuths_true_deg"]["object"])
    err_obj = (obj - true_obj + 180) % 360 - 180
    print(
        "object-visit azimuth errors",
        err_obj,
        "reference-visit azimuths against the object visit",
        (measured - true_obj + 180) % 360 - 180,
    )
    assert np.abs(err_obj).max() < 0.01
