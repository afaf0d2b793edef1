"""The camera PSF measured from the scan itself (acquisition.reconstruction.scan_psf): the
simulated calibration plate's printed slanted edges, the manifest field that names them, the
measurement against the simulator's true PSF, and its use by the reconstruction."""

import json
import math

import numpy as np
import pytest

from acquisition.reconstruction.corrections import CorrectionConfig, Corrector
from acquisition.reconstruction.scan_psf import SOURCE, measure_scan_psf
from acquisition.simulator.plate_target import PlateEdgeTarget

# --- the printed target -----------------------------------------------------------------------


def test_printed_square_has_its_area_and_one_edge_per_window():
    """The pixel-averaged print holds L² px of dark area (analytic, any rotation) and each
    named window is crossed by exactly one side of the square, 5° off a pixel axis."""
    t = PlateEdgeTarget((200, 240), 0.05, 5.0)
    pr = t.pixel_reflectance()
    dark_area = np.sum(1.0 - pr) / (1.0 - t.relative_reflectance)
    assert dark_area == pytest.approx(t.side_px**2, rel=2e-3)
    for r0, r1, c0, c1 in t.regions():
        w = pr[r0:r1, c0:c1]
        vertical = (r1 - r0) > (c1 - c0)
        lines = w if vertical else w.T
        # every line across the edge goes from one level to the other exactly once
        dark = lines < 0.5 * (1 + t.relative_reflectance)
        crossings = np.count_nonzero(np.diff(dark.astype(int), axis=1), axis=1)
        assert np.all(crossings == 1)
        pos = np.argmax(np.diff(dark.astype(int), axis=1) != 0, axis=1)
        slope = np.polyfit(np.arange(pos.size), pos, 1)[0]
        assert abs(math.degrees(math.atan(abs(slope))) - 5.0) < 1.0


def test_a_field_too_small_for_the_print_is_refused():
    with pytest.raises(ValueError, match="does not fit"):
        PlateEdgeTarget((64, 64), 0.05, 5.0)
    with pytest.raises(ValueError, match="at least 27 px"):
        PlateEdgeTarget((200, 200), 0.5, 5.0)


# --- the measurement against the simulator's truth --------------------------------------------


def _plate_scan(tmp_path, sigma, **extra):
    """A small flat scan at 0.1 mm (3 azimuths, one period, no colour) with the print."""
    from acquisition.simulator import quick_config, simulate

    cfg = quick_config(
        "flat",
        0.1,
        profile="ideal",
        psf_sigma_px=sigma,
        n_azimuths=3,
        n_periods=1,
        color=False,
        plate_edge_target_mm=5.0,
        **extra,
    )
    return simulate(tmp_path / f"s{sigma}", cfg)


@pytest.fixture(scope="module")
def blurred_plate(tmp_path_factory):
    return _plate_scan(tmp_path_factory.mktemp("plate"), 0.7)


def test_measured_psf_matches_the_simulated_one(blurred_plate):
    _check_measurement(blurred_plate, 0.7)


@pytest.mark.slow
@pytest.mark.parametrize("sigma", [0.4, 1.0])
def test_measured_psf_matches_the_simulated_one_over_the_range(tmp_path, sigma):
    _check_measurement(_plate_scan(tmp_path, sigma), sigma)


def _check_measurement(path, sigma):
    """σ from the plate's four edges within 0.02 px (and 4 of its stated uncertainties, floored
    at 0.005 px) of the true σ; the manifest names the windows, the truth the target."""
    from acquisition.scan import load_scan

    scan = load_scan(path)
    truth = json.loads((scan.path / "truth" / "result.json").read_text())["rig"]
    assert [list(r) for r in scan.calibration_edge_regions] == truth["plate_edge_target"][
        "regions_px"
    ]
    with Corrector(scan) as c:
        m = measure_scan_psf(scan, c)
    assert len(m["windows"]) == 4 and not m["failed"]
    assert abs(m["sigma_px"] - sigma) < 0.02
    assert abs(m["sigma_px"] - sigma) < 4 * max(m["sigma_uncertainty_px"], 0.005)
    assert {w["orientation"] for w in m["windows"]} == {"vertical", "horizontal"}
    assert m["frames_averaged"] == 3 * 4


def test_sharp_camera_measures_no_psf_and_is_not_compensated(tmp_path):
    """A camera without blur: σ under 0.15 px, so the reconstruction keeps its frames as
    captured (today's figures on a sharp rig)."""
    from acquisition.reconstruction.pipeline import ReconstructConfig, _measure_camera_psf, _Run
    from acquisition.scan import load_scan

    scan = load_scan(_plate_scan(tmp_path, 0.0))
    config = ReconstructConfig()
    run = _Run(None, None, None, False)
    with Corrector(scan, config.corrections) as c:
        out = _measure_camera_psf(scan, config, c, run)
        assert c.restorer is None
    assert out is config
    assert run.psf_measured["sigma_px"] < 0.15 and run.psf_measured["compensated"] is False


def test_blurred_camera_switches_the_compensation_on(blurred_plate):
    """σ 0.7: the measured PSF becomes the corrections' PSF (source: the scan), and with
    fringe restoration asked for, the Corrector restores fringe frames with it."""
    from acquisition.reconstruction.pipeline import ReconstructConfig, _measure_camera_psf, _Run
    from acquisition.scan import load_scan

    scan = load_scan(blurred_plate)
    config = ReconstructConfig(corrections=CorrectionConfig(fringe_deconvolution="wiener"))
    run = _Run(None, None, None, False)
    with Corrector(scan, config.corrections) as c:
        out = _measure_camera_psf(scan, config, c, run)
        assert c.restorer is not None and c.config is out.corrections
    assert out.corrections.camera_psf_sigma_px == pytest.approx(0.7, abs=0.02)
    assert out.corrections.camera_psf_source == SOURCE and run.psf_measured["compensated"]
    # a declared PSF (also --camera-psf 0) wins: nothing is measured
    declared = ReconstructConfig(corrections=CorrectionConfig(camera_psf_source="declared"))
    run2 = _Run(None, None, None, False)
    with Corrector(scan, declared.corrections) as c:
        assert _measure_camera_psf(scan, declared, c, run2) is declared
    assert run2.psf_measured is None


# --- the manifest field -----------------------------------------------------------------------


def test_edge_regions_outside_the_frame_are_named(tmp_path):
    from acquisition.scan.validation import manifest_problems

    scan = _plate_scan(tmp_path, 0.0)
    m = json.loads((scan / "scan.json").read_text())
    H = m["geometry"]["image_height"]
    assert manifest_problems(m, scan) == []
    m["calibration_object"]["edge_regions_px"] = [[0, H + 1, 0, 20], [5, 10, 0, 30]]
    problems = manifest_problems(m, scan)
    assert any("edge_regions_px[0]" in p and f"<= {H}" in p for p in problems)
    assert any("edge_regions_px[1]" in p and "16 x 16" in p for p in problems)
    m["calibration_object"]["edge_regions_px"] = [[0, 20, 0]]
    assert any("edge_regions_px" in p for p in manifest_problems(m, scan))


# --- restored fringe frames: kept only where the blur moved the phase -------------------------


def test_selection_keeps_the_as_captured_height_where_both_agree():
    """Where the restored and the as-captured heights agree within k combined uncertainties the
    as-captured one (less noisy) is kept, elsewhere the restored one; restored holes stay."""
    from acquisition.reconstruction.optics import select_restored_heights
    from acquisition.reconstruction.structured_light import StructuredLightResult

    def result(h, u, n):
        return StructuredLightResult(
            height=np.array(h, np.float32),
            n_agree=np.array(n, np.int32),
            uncertainty=np.array(u, np.float32),
            per_azimuth=(),
            calibration=None,
            calibration_source="geometry",
        )

    u = 0.001
    restored = result([1.000, 1.010, np.nan, 2.0], [u, u, u, u], [9, 9, 0, 8])
    plain = result([1.002, 1.000, 1.0, np.nan], [u, u, u, u], [7, 7, 7, 0])
    out, rep = select_restored_heights(restored, plain, 3.0)
    # 0.002 <= 3·√2·0.001 = 0.0042: as captured; 0.010 > 0.0042: restored
    np.testing.assert_allclose(out.height[[0, 1, 3]], [1.002, 1.010, 2.0], rtol=0, atol=1e-6)
    assert np.isnan(out.height[2])
    np.testing.assert_array_equal(out.n_agree, [7, 9, 0, 8])
    assert rep["restored_fraction"] == pytest.approx(2 / 3)


@pytest.mark.slow
def test_scan_on_the_simulated_rig_records_the_print_as_simulate_does(blurred_plate, tmp_path):
    """``reliefscan scan --rig sim:...`` with the print writes the same edge windows (and the
    same plate frames) as ``reliefscan simulate``; a rig file names them in
    ``[calibration_object]`` and a malformed list is refused naming the key."""
    from acquisition.capture.rig import open_rig
    from acquisition.devices.errors import RigConfigError
    from acquisition.scan import load_scan
    from scripts import cli_scan

    out = tmp_path / "scan"
    assert (
        cli_scan.main(
            [
                "--rig",
                "sim:flat,pitch=0.1,azimuths=3,periods=1,no_color,"
                "psf_sigma_px=0.7,plate_edge_target_mm=5",
                str(out),
                "-q",
            ]
        )
        == 0
    )
    A, B = load_scan(blurred_plate), load_scan(out)
    assert B.manifest["calibration_object"] == A.manifest["calibration_object"]
    fa = A.select("calibration_fringe")[0]
    np.testing.assert_array_equal(A.read(fa), B.read(B.select("calibration_fringe")[0]))
    from tests.devices.test_devices import RIG_TOML

    rig_file = tmp_path / "rig.toml"
    text = RIG_TOML.format(camera="x", port="/dev/null")
    rig_file.write_text(
        text.replace("height_mm = 2.0", "height_mm = 2.0\nedge_regions_px = [[10, 40, 5, 30]]")
    )
    assert open_rig(str(rig_file), open_devices=False).calibration_edge_regions == (
        (10, 40, 5, 30),
    )
    rig_file.write_text(
        text.replace("height_mm = 2.0", "height_mm = 2.0\nedge_regions_px = [[1, 2, 3]]")
    )
    with pytest.raises(RigConfigError, match="edge_regions_px"):
        open_rig(str(rig_file), open_devices=False)
