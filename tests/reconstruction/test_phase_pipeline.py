"""The structured-light stage's phase estimators, step check and compensation over whole scans
(issue 13, items 2, 4 and 6).

* A scan written here frame by frame through a projector gamma of 2.2 (the simulator has no
  projector response yet): a dome over the flat reference plane, 3 azimuths, 4 periods; its
  heights with and without the reference-plane compensation against the truth.
* Scans of the simulated rig: 6 phase steps per period (a plan), a projected step that is not
  the nominal one (reported), the Carré option, rig maps of another estimator (refused).
"""

import json

import numpy as np
import pytest

from acquisition.errors import ReliefscanError
from acquisition.reconstruction.pipeline import (
    FusionConfig,
    PhotometricConfig,
    ReconstructConfig,
    reconstruct,
)
from acquisition.reconstruction.structured_light import StructuredLightConfig
from acquisition.simulator.gamma_scan import write_gamma_scan
from scripts.cli import main

GAMMA = 2.2
PITCH = 0.05
THETA = 35.8
PERIODS = (4.8, 2.4, 1.2, 0.6)
SHAPE = (120, 160)
AZIMUTHS = (20.0, 140.0, 260.0)
LEVEL = 0.8  # white level, fraction of full scale
NOISE = 0.0001  # of full scale: the phase noise (~3e-4 rad) far below the ripple
DOME_MM = 0.4
RIPPLE_REDUCTION = 0.2  # height error RMS with compensation / without, at most (see below)


def _dome():
    rows, cols = np.mgrid[0 : SHAPE[0], 0 : SHAPE[1]].astype(np.float64)
    r2 = ((cols - 85) / 55.0) ** 2 + ((rows - 58) / 45.0) ** 2
    return DOME_MM * np.clip(1 - r2, 0, None) ** 2, rows, cols


@pytest.fixture(scope="module")
def gamma_scan(tmp_path_factory):
    """A scan whose fringe frames went through a projector response v ** 2.2 (no black level)."""
    h, rows, cols = _dome()
    return write_gamma_scan(
        tmp_path_factory.mktemp("gamma") / "scan",
        h,
        0.6 + 0.25 * np.sin(cols / 17.0) * np.cos(rows / 13.0),
        pitch_mm=PITCH,
        polar_angle_deg=THETA,
        azimuths_deg=AZIMUTHS,
        periods_mm=PERIODS,
        gamma=GAMMA,
        level=LEVEL,
        noise=NOISE,
        name="gamma dome",
    )


def _run(scan, **structured):
    cfg = ReconstructConfig(
        photometric=PhotometricConfig(model="lambertian"),
        structured=StructuredLightConfig(**structured),
        fusion=FusionConfig(enabled=False),
    )
    return reconstruct(scan, None, cfg)


@pytest.mark.slow  # a scan simulated and reconstructed
def test_gamma_ripple_compensated_over_a_scan(gamma_scan):
    truth, _, _ = _dome()
    inner = np.zeros(SHAPE, bool)
    inner[10:-10, 10:-10] = True
    errs = {}
    for comp in (False, True):
        rec = _run(gamma_scan, compensation=comp)
        h = rec.structured.height
        ok = inner & np.isfinite(h)
        assert ok.mean() > 0.95 * inner.mean()
        errs[comp] = float(np.sqrt(np.mean((h - truth)[ok] ** 2)))
        r = rec.result["structured_light"]
        assert r["estimator"] == "lsq" and r["step_warnings"] == []
        for az in r["per_azimuth"]:
            pc = az["phase_compensation"]
            if comp:
                # the reference plane's ripple: the 4-step's (B5 - B3) / B1 = 0.0104 rad
                # amplitude; what remains after (cross-validated) under a tenth of it
                assert pc["estimated"] and 0.005 < pc["before_rms_rad"] < 0.01
                assert pc["after_rms_rad"] < 0.1 * pc["before_rms_rad"]
            else:
                assert not pc["estimated"] and pc["reason"] == "off"
            judged = [row for row in az["steps"] if row["far_from_nominal"] is not None]
            assert len(judged) >= 2  # the coarse periods have too few fringes
            for row in judged:  # 6.7 to 13 fringes across 160 px, B2/B1 = 0.29: within 0.5
                assert abs(row["measured_step_deg"] - 90.0) < 0.5
        if comp:
            assert r["phase_ripple_rad"]["azimuths_compensated"] == len(AZIMUTHS)
        # the guard: the fringe means' ripple against the white frame is tiny for 4 steps
        fm = rec.result["photometric"]["fringe_means"]
        assert all(f["used"] and f["ripple_rms_before"] < 0.003 for f in fm)
    # the height error is the ripple (the noise is small): c (B5 - B3) / B1 ~ 1.4 um per
    # azimuth, partly averaged over the three; compensation removes most of it
    assert errs[False] > 0.0004, errs
    assert errs[True] < RIPPLE_REDUCTION * errs[False], errs


@pytest.mark.slow
def test_carre_option_runs_and_is_reported(gamma_scan, tmp_path):
    out = tmp_path / "out"
    assert (
        main(
            [
                "reconstruct",
                str(gamma_scan),
                str(out),
                "--phase-estimator",
                "carre",
                "--model",
                "lambertian",
                "-q",
            ]
        )
        == 0
    )
    r = json.loads((out / "result.json").read_text())
    assert r["config"]["structured"]["estimator"] == "carre"
    sl = r["structured_light"]
    assert sl["estimator"] == "carre"
    # Carré estimates its own step: the gamma's second harmonic drags it off 90 degrees
    steps = [row["estimator_step_deg"] for az in sl["per_azimuth"] for row in az["steps"]]
    assert max(abs(s - 90.0) for s in steps) > 1.0


# ----------------------------------------------------------------------------------------------
# The simulated rig: N steps, a wrong step, rig maps
# ----------------------------------------------------------------------------------------------


@pytest.mark.slow
def test_six_step_scan_of_the_simulated_rig(tmp_path):
    from acquisition.capture.plan import Plan
    from acquisition.capture.rig import open_rig
    from acquisition.capture.run import run_scan

    scan = tmp_path / "scan"
    with open_rig("sim:flat,pitch=0.2,no_color,azimuths=4,dark=2") as rig:
        run_scan(rig, Plan(steps=6), scan, metadata={"date": "2000-01-01"})
    rec = _run(scan)
    r = rec.result["structured_light"]
    assert r["step_warnings"] == []
    for az in r["per_azimuth"]:
        for row in az["steps"]:
            assert row["nominal_step_deg"] == pytest.approx(60.0)
            if row["far_from_nominal"] is not None:
                assert len(row["frame_steps_deg"]) == 6
                assert abs(row["measured_step_deg"] - 60.0) < 0.2
            else:
                assert row["step_check"].startswith("not measured")
    h = rec.structured.height
    H, W = h.shape
    c = int(round(1.0 / 0.2))
    centre = h[H // 2 - c : H // 2 + c, W // 2 - c : W // 2 + c]
    assert np.isfinite(centre).all() and abs(float(centre.mean()) - 1.0) < 0.005
    with pytest.raises(ReliefscanError, match="carre estimator takes 4 phase steps"):
        _run(scan, estimator="carre")


@pytest.mark.slow
def test_a_step_far_from_the_nominal_one_is_reported(sims):
    scan = sims.scan("flat", 0.2, true_step_deg=84.0)  # projected 84, recorded as 90
    rec = _run(scan)
    sl = rec.result["structured_light"]
    warns = sl["step_warnings"]
    judged = [
        row
        for az in sl["per_azimuth"]
        for row in az["steps"]
        if row["far_from_nominal"] is not None
    ]
    assert len(judged) >= 2 * len(sl["per_azimuth"]) and len(warns) == len(judged)
    for w in warns:
        assert w["nominal_step_deg"] == 90.0 and abs(w["measured_step_deg"] - 84.0) < 0.3
        assert w["far_from_nominal"]


@pytest.mark.slow
def test_rig_maps_of_another_estimator_are_refused(sims, tmp_path):
    scan = sims.scan("flat", 0.4)
    cal = tmp_path / "cal.json"
    assert main(["calibrate", str(scan), str(cal), "--maps", "-q"]) == 0
    assert json.loads(cal.read_text())["maps"]["estimator"] == "lsq"
    assert (
        main(
            [
                "reconstruct",
                str(scan),
                str(tmp_path / "ok"),
                "--calibration",
                str(cal),
                "--phase-estimator",
                "four_step",
                "--model",
                "lambertian",
                "-q",
            ]
        )
        == 0
    )
    rc = main(
        [
            "reconstruct",
            str(scan),
            str(tmp_path / "bad"),
            "--calibration",
            str(cal),
            "--phase-estimator",
            "carre",
            "-q",
        ]
    )
    assert rc != 0 and not (tmp_path / "bad").exists()
