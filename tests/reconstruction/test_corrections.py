"""Corrections upon acquisition (acquisition.reconstruction.corrections.Corrector): the mean dark frame, the
camera response's linearization, the flat-field and the NaN rules, against analytic values.

A tiny scan (8 x 10 px, the same frames at 3 azimuths) is written with known linear
intensities through a known response: a smooth, nonuniform illumination E, a dark level D, a
Lambertian background of reflectance rho_bg lit at polar theta (B = rho_bg E cos(theta) + D)
and an object frame of albedo rho facing the light (F = rho E + D).  The corrected object frame
must then read rho everywhere, whatever E (paper Section 2), up to the 16-bit quantization of
the stored values.  No Taichi.
"""

import numpy as np
import pytest

from acquisition.reconstruction.corrections import CorrectionConfig, Corrector
from acquisition.scan import Camera, Geometry, Response, ScanWriter, load_scan

H, W = 8, 10
AZ = (0.0, 120.0, 240.0)
POLAR_DEG = 35.0
RHO_BG = 0.9
GAMMA = 2.2
# 16-bit stored values: a linear value l is stored as round(fs l^(1/gamma)), so its relative
# error is at most gamma * 0.5 / (fs v) ~ 3e-5 at v ~ 0.5; the corrected ratio has three such
QUANT_REL = 2e-4
FLOAT32_ABS = 2e-6  # float32 arithmetic on values of order one


def _fields():
    rows, cols = np.indices((H, W), dtype=np.float64)
    illum = 0.45 + 0.03 * cols + 0.02 * rows  # smooth nonuniform irradiance
    dark = [0.010 + 0.001 * ((rows + cols) % 3), 0.012 + 0.001 * ((rows * cols) % 2)]
    return illum, dark


def _store(camera: Camera, linear: np.ndarray) -> np.ndarray:
    v = camera.response.encode(linear)
    return np.round(np.asarray(v, np.float64) * camera.full_scale).astype(camera.dtype)


def _write(folder, camera: Camera, frames: dict) -> object:
    geo = Geometry(
        pixel_pitch_mm=0.05, height=H, width=W, polar_angle_deg=POLAR_DEG, azimuths_deg=AZ
    )
    with ScanWriter(folder, geometry=geo, camera=camera, background_reflectance=RHO_BG) as w:
        for img in frames["dark"]:
            w.add_frame(img, "dark")
        for a in AZ:
            w.add_frame(frames["white"], "white", azimuth_deg=a)
            w.add_frame(frames["background_white"], "background_white", azimuth_deg=a)
    return load_scan(folder)


def _scene(camera: Camera, rho: np.ndarray | float = 0.6):
    illum, dark = _fields()
    d_mean = (dark[0] + dark[1]) / 2
    cos_t = np.cos(np.radians(POLAR_DEG))
    raw = {
        "dark": [_store(camera, d) for d in dark],
        "background_white": _store(camera, RHO_BG * illum * cos_t + d_mean),
        "white": _store(camera, rho * illum + d_mean),
    }
    return raw


def _lin(camera: Camera, raw: np.ndarray) -> np.ndarray:
    """The analytic linearization of stored values (float64)."""
    v = raw.astype(np.float64) / camera.full_scale
    if camera.response.kind == "gamma":
        return v**camera.response.gamma
    return v


@pytest.fixture
def gamma_camera():
    return Camera(16, Response("gamma", GAMMA))


def test_linear_is_the_response_applied_to_the_stored_values(tmp_path, gamma_camera):
    raw = _scene(gamma_camera)
    scan = _write(tmp_path / "s", gamma_camera, raw)
    with Corrector(scan, CorrectionConfig(read_workers=1)) as c:
        got = c.linear(scan.select("white", azimuth_deg=0.0)[0])
    assert got.dtype == np.float32 and got.shape == (H, W)
    np.testing.assert_allclose(got, _lin(gamma_camera, raw["white"]), rtol=1e-6, atol=0)


def test_lut_response_interpolates_its_table(tmp_path):
    table = (0.0, 0.1, 0.5, 1.0)  # entries at v = 0, 1/3, 2/3, 1
    camera = Camera(8, Response("lut", None, table))
    raw = np.array([0, 85, 170, 255, 42, 212], np.uint8)  # v = 0, 1/3, 2/3, 1, ~1/6, ~5/6
    v = raw / 255.0
    expect = np.interp(v, np.linspace(0, 1, 4), table)
    img = np.zeros((H, W), np.uint8)
    img.flat[: raw.size] = raw
    scan = _write(
        tmp_path / "s",
        camera,
        {"dark": [np.zeros((H, W), np.uint8)], "white": img, "background_white": img},
    )
    with Corrector(scan, CorrectionConfig(read_workers=1)) as c:
        got = c.linear(scan.select("white", azimuth_deg=0.0)[0]).ravel()[: raw.size]
    np.testing.assert_allclose(got, expect, rtol=0, atol=1e-6)


def test_dark_is_the_mean_of_the_linearized_dark_frames(tmp_path, gamma_camera):
    raw = _scene(gamma_camera)
    scan = _write(tmp_path / "s", gamma_camera, raw)
    with Corrector(scan, CorrectionConfig(read_workers=1)) as c:
        assert c.n_dark == 2
        expect = (_lin(gamma_camera, raw["dark"][0]) + _lin(gamma_camera, raw["dark"][1])) / 2
        np.testing.assert_allclose(c.dark, expect, rtol=1e-5, atol=0)


@pytest.mark.parametrize("workers", [1, 3])
def test_flat_field_leaves_the_albedo_whatever_the_illumination(tmp_path, gamma_camera, workers):
    """(F - D) / (B - D) * rho_bg cos(theta) = rho: the irradiance E cancels pixel by pixel."""
    rows, cols = np.indices((H, W))
    rho = 0.3 + 0.05 * ((rows + 2 * cols) % 7)  # a textured albedo
    raw = _scene(gamma_camera, rho)
    scan = _write(tmp_path / "s", gamma_camera, raw)
    cfg = CorrectionConfig(flatfield_sigma_px=0.0, read_workers=workers)
    with Corrector(scan, cfg) as c:
        white = scan.select("white", azimuth_deg=0.0)[0]
        c.prefetch([((white,), "background_white")])
        got = c.corrected(white)
        # against the formula on the stored values (exact up to float32)
        d = (_lin(gamma_camera, raw["dark"][0]) + _lin(gamma_camera, raw["dark"][1])) / 2
        b = _lin(gamma_camera, raw["background_white"]) - d
        f = _lin(gamma_camera, raw["white"]) - d
        formula = f / b * RHO_BG * np.cos(np.radians(POLAR_DEG))
        np.testing.assert_allclose(got, formula, rtol=1e-5, atol=FLOAT32_ABS)
        np.testing.assert_allclose(
            c.flat("background_white", 0.0), RHO_BG * np.cos(np.radians(POLAR_DEG)) / b, rtol=1e-5
        )
    # against the scene's truth (up to the quantization of the stored values)
    np.testing.assert_allclose(got, rho, rtol=QUANT_REL, atol=0)


def test_smoothing_a_uniform_background_changes_nothing(tmp_path, gamma_camera):
    """The flat-field's Gaussian blur of a uniform background (reflected borders) is the
    background itself: the corrected frame reads rho with or without it."""
    cos_t = np.cos(np.radians(POLAR_DEG))
    d = np.full((H, W), 0.01)
    raw = {
        "dark": [_store(gamma_camera, d)],
        "background_white": _store(gamma_camera, np.full((H, W), RHO_BG * 0.5 * cos_t) + d),
        "white": _store(gamma_camera, np.full((H, W), 0.7 * 0.5) + d),
    }
    scan = _write(tmp_path / "s", gamma_camera, raw)
    outs = []
    for sigma in (0.0, 2.0):
        with Corrector(scan, CorrectionConfig(flatfield_sigma_px=sigma, read_workers=1)) as c:
            outs.append(c.corrected(scan.select("white", azimuth_deg=0.0)[0]))
    np.testing.assert_allclose(outs[1], outs[0], rtol=1e-5, atol=0)
    np.testing.assert_allclose(outs[0], 0.7, rtol=QUANT_REL)


def test_saturated_and_unlit_pixels_are_nan(tmp_path, gamma_camera):
    raw = _scene(gamma_camera)
    fs = gamma_camera.full_scale
    white, back = raw["white"].copy(), raw["background_white"].copy()
    level = int(np.ceil(0.998 * fs))  # the first saturated count
    white[0, 0], white[0, 1] = level, level - 1  # saturated; just below
    d = _store(gamma_camera, np.full((H, W), 0.011))
    back[1, 2] = d[1, 2]  # background = dark: unlit
    scan = _write(
        tmp_path / "s",
        gamma_camera,
        {"dark": raw["dark"], "white": white, "background_white": back},
    )
    cfg = CorrectionConfig(flatfield_sigma_px=0.0, read_workers=1)
    with Corrector(scan, cfg) as c:
        got = c.corrected(scan.select("white", azimuth_deg=0.0)[0])
    nan = np.isnan(got)
    assert nan[0, 0] and not nan[0, 1]
    assert nan[1, 2]
    assert nan.sum() == 2  # nowhere else
