"""acquisition.reconstruction.optics: the camera PSF from a slanted edge, its calibration file, and the
compensation in the reconstruction (config, Corrector, result.json, command line)."""

import json
import math

import numpy as np
import pytest
from scipy.stats import norm

from acquisition.reconstruction.corrections import CorrectionConfig, Corrector
from acquisition.reconstruction.optics import (
    CameraCalibration,
    CameraPSF,
    OpticsError,
    calibrate_camera_from_frames,
    camera_psf_option,
    load_camera_calibration,
    measure_slanted_edge,
    noise_sigma,
    restore_photometric,
)

# --- the slanted edge -------------------------------------------------------------------------


def analytic_edge(shape, angle_deg, sigma, lo=0.1, hi=0.8, sub=12):
    """A straight edge through the frame's centre seen by a Gaussian lens of σ px and square
    pixels: each pixel the mean, over sub² points of its area, of Φ(distance / σ)."""
    H, W = shape
    q = (np.arange(sub) + 0.5) / sub - 0.5
    rows = np.arange(H)[:, None, None, None] + q[None, None, :, None] + 0.5 - H / 2
    cols = np.arange(W)[None, :, None, None] + q[None, None, None, :] + 0.5 - W / 2
    a = math.radians(angle_deg)
    d = cols * math.cos(a) - rows * math.sin(a)  # signed distance to the edge
    return lo + (hi - lo) * norm.cdf(d / sigma).mean(axis=(2, 3))


# two of the six (angle, sigma) cases in the quick run; the other four are slow (CI runs them)
@pytest.mark.parametrize(
    "angle, sigma",
    [
        (5.0, 0.4),
        (-8.0, 0.7),
        *[
            pytest.param(a, s, marks=pytest.mark.slow)
            for a, s in ((5.0, 0.7), (5.0, 1.0), (-8.0, 0.4), (-8.0, 1.0))
        ],
    ],
)
def test_slanted_edge_recovers_the_psf(sigma, angle):
    img = analytic_edge((96, 80), angle, sigma)
    m = measure_slanted_edge(img)
    assert m.psf.sigma_px == pytest.approx(sigma, abs=0.005)
    assert m.orientation == "vertical"
    assert abs(abs(m.edge_angle_deg) - abs(angle)) < 0.02
    assert m.dark_level == pytest.approx(0.1, abs=2e-3)
    assert m.bright_level == pytest.approx(0.8, abs=2e-3)
    # the same edge turned by 90 degrees, dark and bright swapped
    m2 = measure_slanted_edge(0.9 - img.T)
    assert m2.orientation == "horizontal"
    assert m2.psf.sigma_px == pytest.approx(sigma, abs=0.005)


def test_slanted_edge_with_noise_states_its_uncertainty():
    rng = np.random.default_rng(4)
    img = analytic_edge((128, 128), 5.0, 0.7) + 0.005 * rng.standard_normal((128, 128))
    m = measure_slanted_edge(img)
    assert m.psf.sigma_uncertainty_px < 0.01
    assert abs(m.psf.sigma_px - 0.7) < 4 * m.psf.sigma_uncertainty_px
    assert m.mtf50_cycles_per_px == pytest.approx(0.247, abs=0.003)


def test_slanted_edge_errors():
    with pytest.raises(OpticsError, match="slant"):
        measure_slanted_edge(analytic_edge((64, 64), 0.0, 0.7))
    with pytest.raises(OpticsError, match="contrast"):
        measure_slanted_edge(
            np.full((64, 64), 0.5) + 1e-3 * np.random.default_rng(1).standard_normal((64, 64))
        )
    img = analytic_edge((64, 64), 5.0, 0.7)
    img[3, 3] = np.nan
    with pytest.raises(OpticsError, match="non-finite"):
        measure_slanted_edge(img)
    with pytest.raises(OpticsError, match="16 x 16"):
        measure_slanted_edge(np.zeros((8, 40)))


def test_simulated_edge_frame_gives_the_simulated_psf():
    """The simulator's slanted-edge card (continuous scene, lens, pixel aperture; the rig's
    camera noise) measures the PSF σ it was rendered with."""
    from acquisition.simulator import quick_config
    from acquisition.simulator.edge import render_slanted_edge

    for sigma in (0.5, 0.7):
        cfg = quick_config(
            "tablet", 0.05, image_shape=(128, 128), profile="realistic", psf_sigma_px=sigma
        )
        edge, darks = render_slanted_edge(cfg)
        assert edge.dtype == np.uint16 and len(darks) == 8
        cal = calibrate_camera_from_frames(edge, darks, 65535)
        assert cal.psf.sigma_px == pytest.approx(sigma, abs=0.01)


# --- the calibration file and the option ------------------------------------------------------


def test_camera_calibration_file(tmp_path):
    cal = CameraCalibration(
        psf=CameraPSF(0.69, 0.002), edge=None, source="edge.png", date="2024-01-01"
    )
    path = cal.save(tmp_path / "camera.json")
    back = load_camera_calibration(path)
    assert back.psf == cal.psf and back.source == "edge.png"
    assert camera_psf_option(str(path)) == (0.69, f"camera calibration {path}")
    assert camera_psf_option("0.8") == (0.8, "declared (--camera-psf)")
    with pytest.raises(OpticsError, match="σ in pixels"):
        camera_psf_option("7")
    with pytest.raises(OpticsError, match="not found"):
        camera_psf_option(str(tmp_path / "missing.json"))
    bad = tmp_path / "bad.json"
    bad.write_text(
        json.dumps(
            {
                "format": "reliefscan-camera-calibration",
                "format_version": 1,
                "psf": {"kind": "gaussian"},
            }
        )
    )
    with pytest.raises(OpticsError, match="psf: malformed"):
        load_camera_calibration(bad)
    bad.write_text(json.dumps({"format": "reliefscan-calibration"}))
    with pytest.raises(OpticsError, match="format"):
        load_camera_calibration(bad)


def test_noise_sigma_of_structured_images():
    rng = np.random.default_rng(0)
    rows, cols = np.mgrid[:120, :140]
    img = 0.3 + 0.002 * cols + 0.2 * (rows > 60) + 0.01 * rng.standard_normal((120, 140))
    stack = np.stack([img, 0.5 * img + 0.01 * rng.standard_normal(img.shape)])
    stack[0, 5, 5] = np.nan
    assert noise_sigma(stack) == pytest.approx(0.01, rel=0.1)


def test_config_errors_name_the_field():
    with pytest.raises(ValueError, match="photometric_deconvolution"):
        restore_photometric(
            np.zeros((3, 8, 8), np.float32), CorrectionConfig(photometric_deconvolution="lucy")
        )
    with pytest.raises(ValueError, match="camera_psf_sigma_px"):
        restore_photometric(
            np.zeros((3, 8, 8), np.float32), CorrectionConfig(camera_psf_sigma_px=-1)
        )


def test_default_config_restores_nothing():
    images = np.random.default_rng(0).random((3, 16, 16)).astype(np.float32)
    before = images.copy()
    out, report = restore_photometric(images, CorrectionConfig())
    assert out is images and report is None
    np.testing.assert_array_equal(images, before)


# --- in the reconstruction --------------------------------------------------------------------


@pytest.fixture(scope="module")
def blurred_tablet(sims):
    """A tablet field at 0.1 mm, 96 x 96 px, camera PSF σ 0.7 px (no colour frames)."""
    return sims.scan("tablet", 0.1, image_shape=(96, 96), psf_sigma_px=0.7, color=False)


def test_corrector_restores_fringe_frames_on_request(blurred_tablet):
    from acquisition.scan import load_scan
    from kernels.deconvolution import filter_stack

    scan = load_scan(blurred_tablet)
    frames = scan.select("fringe", azimuth_deg=0.0, period_mm=scan.periods("fringe")[-1])
    with Corrector(scan) as plain:
        assert plain.restorer is None
        raw = plain.corrected_stack(frames)
    cfg = CorrectionConfig(camera_psf_sigma_px=0.7, fringe_deconvolution="wiener")
    with Corrector(scan, cfg) as c:
        np.testing.assert_array_equal(c.corrected_stack(frames, restore=False), raw)
        restored = c.corrected_stack(frames)
        np.testing.assert_array_equal(restored, filter_stack(raw, c.restorer.filter))
        white = scan.select("white", azimuth_deg=0.0)[0]
        np.testing.assert_array_equal(c.corrected(white), plain_white(scan, white))


def plain_white(scan, frame):
    with Corrector(scan) as c:
        return c.corrected(frame)


PS_GAIN = 0.3
"""The compensated photometric normals' mean error is below this fraction of the
uncompensated one on the blurred tablet (measured: 0.83° against 3.8°)."""


@pytest.mark.slow
def test_compensation_from_a_camera_calibration(blurred_tablet, tmp_path):
    """calibrate-camera on the simulated rig's slanted edge, then reconstruct --camera-psf:
    the photometric normals' mean error drops from ~3.8° to under 1.1°, and result.json says
    which PSF was used and where it came from."""
    from acquisition.evaluation.metrics import evaluate
    from scripts.cli import main

    cam = tmp_path / "camera.json"
    assert (
        main(
            [
                "calibrate-camera",
                str(cam),
                "--rig",
                "sim:tablet,pitch=0.1,shape=96x96,psf_sigma_px=0.7,no_color",
                "-q",
            ]
        )
        == 0
    )
    assert load_camera_calibration(cam).psf.sigma_px == pytest.approx(0.7, abs=0.01)
    outs = {}
    for name, extra in (("plain", []), ("tv", ["--camera-psf", str(cam)])):
        out = tmp_path / name
        assert (
            main(["reconstruct", str(blurred_tablet), str(out), "-q", "--fusion", "sor"] + extra)
            == 0
        )
        rep = evaluate(out, blurred_tablet, report_dir=None)
        outs[name] = (
            rep["regions_photometric"]["object"]["normals_deg"]["mean"],
            json.loads((out / "result.json").read_text()),
        )
    (e_plain, r_plain), (e_tv, r_tv) = outs["plain"], outs["tv"]
    assert e_plain > 3.0
    assert e_tv < 1.1 and e_tv < PS_GAIN * e_plain
    assert r_plain["optics"]["camera_psf"] is None
    psf = r_tv["optics"]["camera_psf"]
    assert psf["sigma_px"] == pytest.approx(0.7, abs=0.01) and str(cam) in psf["source"]
    pd = r_tv["optics"]["photometric_deconvolution"]
    assert pd["method"] == "tv" and pd["iterations"] == 300
    assert 0.001 < pd["images_noise_sigma"] < 0.01
    assert r_tv["config"]["corrections"]["camera_psf_sigma_px"] == psf["sigma_px"]


def test_reconstruct_refuses_a_bad_camera_psf(blurred_tablet, tmp_path, capsys):
    from scripts.cli import main

    assert (
        main(
            [
                "reconstruct",
                str(blurred_tablet),
                str(tmp_path / "o"),
                "-q",
                "--camera-psf",
                str(tmp_path / "nope.json"),
            ]
        )
        == 2
    )
    assert "camera calibration file not found" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_calibrate_camera_from_frame_files(tmp_path, capsys):
    """The real-rig path: an edge frame and dark frames as PNG files."""
    from acquisition.scan.imageio import write_png
    from acquisition.simulator import quick_config
    from acquisition.simulator.edge import render_slanted_edge
    from scripts.cli import main

    cfg = quick_config("tablet", 0.05, image_shape=(96, 120), psf_sigma_px=0.6)
    edge, darks = render_slanted_edge(cfg, angle_deg=-6.0)
    write_png(tmp_path / "edge.png", edge)
    args = ["calibrate-camera", str(tmp_path / "cam.json"), "--edge", str(tmp_path / "edge.png")]
    for k, d in enumerate(darks[:4]):
        write_png(tmp_path / f"dark{k}.png", d)
        args += ["--dark", str(tmp_path / f"dark{k}.png")]
    assert main(args) == 0
    assert "camera PSF Gaussian sigma 0.59" in capsys.readouterr().out
    cal = load_camera_calibration(tmp_path / "cam.json")
    assert cal.psf.sigma_px == pytest.approx(0.6, abs=0.01) and "edge.png" in cal.source
    assert main(args) == 2  # exists: refused without --overwrite
    assert "exists" in capsys.readouterr().err
    write_png(tmp_path / "flat.png", np.full((64, 64), 30000, np.uint16))
    assert (
        main(["calibrate-camera", str(tmp_path / "c2.json"), "--edge", str(tmp_path / "flat.png")])
        == 2
    )
    assert not (tmp_path / "c2.json").exists()
