"""Projector calibration at acquisition (issue 13, item 3): the gray-ramp fit, the manifest's
optional ``projector`` section, pre-compensated patterns, the plan option and the command."""

import json

import numpy as np
import pytest

from acquisition.capture.plan import Plan, PlanError
from acquisition.capture.projector import measure_projector_response
from acquisition.capture.rig import open_rig
from acquisition.capture.run import ScanInterrupted, run_scan
from acquisition.devices import DeviceTimeout, Pattern
from acquisition.devices.projector_window import pattern_image
from acquisition.errors import ScanFormatError
from acquisition.reconstruction.calibration import (
    CalibrationError,
    load_projector_calibration,
    load_projector_response,
)
from acquisition.scan import load_scan
from acquisition.scan.projector_response import (
    ProjectorResponse,
    fit_projector_response,
    ramp_levels,
)

SPEC = "sim:flat,pitch=0.5,no_color,periods=2,azimuths=4,dark=2,projector_gamma=2.2"
META = {"date": "2000-01-01"}


def test_fit_recovers_a_known_response_from_an_exact_ramp():
    v = ramp_levels(17)
    assert v.size == 17 and v[0] == 0 and v[-1] == 1 and np.all(np.diff(v) > 0)
    true = ProjectorResponse("gamma", 2.4, 0.015)
    r, rms = fit_projector_response(v, 3.7 * true.irradiance(v))  # any camera scale
    assert r.gamma == pytest.approx(2.4, abs=1e-5) and r.black_level == pytest.approx(
        0.015, abs=1e-7
    )
    assert rms < 1e-8
    lut, _ = fit_projector_response(v, 3.7 * true.irradiance(v), kind="lut")
    np.testing.assert_allclose(lut.irradiance(v), true.irradiance(v), atol=1e-12)
    noisy = true.irradiance(v) + np.r_[0, 0.004, -0.004, np.zeros(14)]  # not monotone
    assert np.all(np.diff(fit_projector_response(v, noisy, kind="lut")[0].table) >= 0)
    with pytest.raises(ValueError, match="at least 17"):
        ramp_levels(9)
    with pytest.raises(ValueError, match="at least 17"):
        fit_projector_response(v[:9], true.irradiance(v[:9]))


def test_the_ramp_measures_the_simulated_projector():
    with open_rig(SPEC + ",fringe_black=0.03") as rig:
        exposure = rig.camera.exposure_ms
        cal = measure_projector_response(rig, levels=21)
        assert rig.camera.exposure_ms == exposure  # restored after the ramp
        assert rig.bench.scene == "lens_capped"
    assert len(cal.levels) == 21 and cal.pixels > 100
    assert cal.response.gamma == pytest.approx(2.2, abs=0.02)
    assert cal.response.black_level == pytest.approx(0.03, abs=0.001)
    np.testing.assert_allclose(
        cal.signal, ProjectorResponse("gamma", 2.2, 0.03).irradiance(cal.levels), atol=0.003
    )


def test_precompensated_simulated_fringes_lose_their_harmonics():
    with open_rig(SPEC.replace("pitch=0.5", "pitch=0.1"), open_devices=True) as rig:
        rig.set_scene("background")
        rig.stage.move_to(0.0)
        rows = []
        for comp in (None, ProjectorResponse("gamma", 2.2, 0.02)):
            rig.projector.precompensate(comp)
            rig.projector.show(Pattern("fringe", 2.4, 0.0, 0.0))
            img = rig.camera.capture(key=("reference_fringe", 0.0, 2.4, 0, 0)).astype(float)
            rows.append(img.mean(axis=0)[:96])  # 4 periods of 24 px
        ratios = [np.abs(np.fft.rfft(r))[8] / np.abs(np.fft.rfft(r))[4] for r in rows]
    assert ratios[0] > 0.2 and ratios[1] < 0.01  # B2/B1: 0.29 uncompensated, projector blur


def test_window_projector_drives_fringes_at_the_inverse_response():
    r = ProjectorResponse("gamma", 2.2, 0.02)
    p = Pattern("fringe", 1.0, 0.3)
    img = pattern_image(p, 64, 4, mm_per_pixel=0.05, response=r)[0, :, 0].astype(float)
    s = (np.arange(64) + 0.5) * 0.05
    t = 0.5 * (1 + np.cos(2 * np.pi * s / 1.0 + 0.3))
    np.testing.assert_array_equal(img, np.round(t ** (1 / 2.2) * 255))
    gray = pattern_image(Pattern("gray", level=0.5), 8, 4, mm_per_pixel=0.05, response=r)
    assert np.all(gray == 128)  # the ramp is never pre-compensated
    with pytest.raises(ValueError, match="level"):
        Pattern("gray")


@pytest.mark.slow
def test_scan_with_a_projector_calibration_records_it_and_old_scans_stay_valid(tmp_path):
    from scripts import cli_scan
    from scripts.cli import main

    cal = tmp_path / "projector.json"
    assert main(["calibrate-projector", "--rig", SPEC, str(cal), "-q"]) == 0
    assert load_projector_calibration(cal).response.gamma == pytest.approx(2.2, abs=0.02)
    assert main(["calibrate-projector", "--rig", SPEC, str(cal), "-q"]) == 2  # exists
    scan = tmp_path / "scan"
    assert cli_scan.main(["--rig", SPEC, str(scan), "--projector-calibration", str(cal), "-q"]) == 0
    s = load_scan(scan)
    assert s.projector_precompensated and s.projector_response == load_projector_response(cal)
    assert s.manifest["projector"]["source"] == str(cal)
    desc = s.metadata["acquisition"]["rig"]["projector"]
    assert desc["precompensation"] == s.projector_response.to_manifest()
    # the rig calibration carries the response on
    rig_cal = tmp_path / "rig.json"
    assert main(["calibrate", str(scan), str(rig_cal), "-q"]) == 0
    assert load_projector_response(rig_cal) == s.projector_response
    # an old scan (no projector section) is valid; a bad section names itself
    m = json.loads((scan / "scan.json").read_text())
    del m["projector"]
    (scan / "scan.json").write_text(json.dumps(m))
    assert load_scan(scan).projector_response is None
    m["projector"] = {"response": {"type": "gamma", "gamma": -2}, "precompensated": True}
    (scan / "scan.json").write_text(json.dumps(m))
    with pytest.raises(ScanFormatError, match="projector.response.gamma"):
        load_scan(scan)
    m["projector"] = {
        "response": {"type": "lut", "levels": [0, 0.6, 0.5, 1], "table": [0, 0.2, 0.3, 1]},
        "precompensated": False,
    }
    (scan / "scan.json").write_text(json.dumps(m))
    with pytest.raises(ScanFormatError, match="strictly increasing"):
        load_scan(scan)
    old = tmp_path / "old.json"
    old.write_text(json.dumps({**json.loads(rig_cal.read_text()), "projector": None}))
    with pytest.raises(CalibrationError, match="no projector response"):
        load_projector_response(old)


@pytest.mark.slow
def test_plan_ramp_measures_at_the_start_and_resume_keeps_it(tmp_path):
    plan = Plan(projector_calibration="ramp")
    folder = tmp_path / "scan"
    with open_rig(SPEC) as rig:
        real_capture = rig.camera.capture

        def flaky(*a, **kw):  # the camera fails at the object's fringes at 90°
            key = kw.get("key") or ()
            if key and key[0] == "fringe" and key[1] == 90.0:
                raise DeviceTimeout("simulated camera", "no frame")
            return real_capture(*a, **kw)

        rig.camera.capture = flaky
        with pytest.raises(ScanInterrupted):
            run_scan(rig, plan, folder, metadata=META)
    journal = json.loads((folder / "scan.json.partial").read_text())
    first = journal["projector"]
    assert first["source"] == "ramp at the start of the scan"
    assert first["response"]["gamma"] == pytest.approx(2.2, abs=0.02)
    with open_rig(SPEC) as rig:
        r = run_scan(rig, None, folder, resume=True, metadata=META)
    assert r.restored > 0
    s = load_scan(folder)
    assert s.manifest["projector"] == first  # the journal's response, not a new ramp
    with pytest.raises(PlanError, match="projector_calibration"):
        with open_rig(SPEC) as rig:
            run_scan(
                rig,
                Plan(projector_calibration=str(tmp_path / "missing.json")),
                tmp_path / "other",
                metadata=META,
            )
