"""The corrections' Taichi pass (kernels.corrections, issue 20) against the numpy computation
it replaces (``Corrector.corrected_reference``, per pixel, no table): equal bit for bit, NaN
where the numpy path gives NaN, for linear, gamma and LUT responses, 8-, 12- and 16-bit
cameras, TIFF (mapped) and PNG (decoded) frames, read ahead (corrected on the worker thread by
the same table in numpy) or on demand (the kernel)."""

import numpy as np
import pytest

from acquisition.reconstruction.corrections import CorrectionConfig, Corrector
from acquisition.scan import Camera, Geometry, Response, ScanWriter, load_scan
from kernels.corrections import CorrectFrame, correct_frame_reference, count_table

H, W = 24, 31
AZ = (0.0, 120.0, 240.0)


def _scan(folder, camera: Camera, frame_format: str, seed: int = 0):
    rng = np.random.default_rng(seed)
    fs = camera.full_scale
    geo = Geometry(pixel_pitch_mm=0.05, height=H, width=W, polar_angle_deg=35.0, azimuths_deg=AZ)

    def img(lo, hi):
        a = rng.integers(int(lo * fs), int(hi * fs), (H, W), endpoint=True)
        a[0, :3] = fs  # saturated pixels in every frame
        return a.astype(camera.dtype)

    with ScanWriter(
        folder,
        geometry=geo,
        camera=camera,
        frame_format=frame_format,
        fsync=False,
        background_reflectance=0.9,
    ) as w:
        for _ in range(3):
            w.add_frame(img(0.0, 0.03), "dark")
        for a in AZ:
            w.add_frame(img(0.05, 1.0), "white", azimuth_deg=a)
            bg = img(0.3, 0.9)
            bg[12:, 20:] = 0  # an unlit corner of the background: NaN flat
            w.add_frame(bg, "background_white", azimuth_deg=a)
    return load_scan(folder)


CAMERAS = {
    "linear16": Camera(16),
    "gamma12": Camera(12, Response("gamma", 2.2)),
    "lut16": Camera(16, Response("lut", None, (0.0, 0.02, 0.1, 0.3, 0.55, 0.8, 1.0))),
    "gamma8": Camera(8, Response("gamma", 1.8)),
}


def _same(a: np.ndarray, b: np.ndarray) -> None:
    assert a.dtype == b.dtype == np.float32
    np.testing.assert_array_equal(np.isnan(a), np.isnan(b))
    np.testing.assert_array_equal(a, b)  # NaN == NaN here; every finite value bit for bit


@pytest.mark.parametrize("fmt", ["tiff", "png"])
@pytest.mark.parametrize("name", list(CAMERAS))
def test_kernel_correction_equals_the_numpy_computation(tmp_path, name, fmt):
    scan = _scan(tmp_path / "s", CAMERAS[name], fmt)
    whites = scan.select("white")
    with Corrector(scan, CorrectionConfig(read_workers=2)) as c:
        c.prefetch([((f,), "background_white") for f in whites])  # read ahead
        for f in whites:
            got = c.corrected(f)
            _same(got, c.corrected_reference(f))
            assert np.isnan(got[0, :3]).all() and np.isnan(got[20, 28])
        for f in whites[::-1]:  # on demand, out of order
            _same(c.corrected(f), c.corrected_reference(f))
        t = c.timeline.to_json()
        assert t["frames_read"] == 2 * len(whites)
        assert t["groups_read_ahead"] == len(whites) and t["groups_read_on_demand"] == len(whites)


def test_table_equals_the_response_per_count_and_is_nan_from_saturation():
    r = Response("gamma", 2.2)
    fs, sat = 4095, 4087
    t = count_table(fs, r.linearize, sat)
    assert t.shape == (1 << 16,) and t.dtype == np.float32
    v = np.arange(fs + 1).astype(np.float32) / np.float32(fs)
    np.testing.assert_array_equal(t[:sat], r.linearize(v)[:sat])
    assert np.isnan(t[sat:]).all()  # from the saturation level, and beyond full scale


def test_kernel_equals_the_reference_function_on_random_frames():
    rng = np.random.default_rng(3)
    r = Response("gamma", 2.4)
    raw = rng.integers(0, 65536, (17, 40)).astype(np.uint16)
    dark = rng.uniform(0, 0.02, raw.shape).astype(np.float32)
    flat = rng.uniform(0.5, 2.0, raw.shape).astype(np.float32)
    flat[3, 4] = np.nan
    k = CorrectFrame(count_table(65535, r.linearize, 65400), dark)
    ref = correct_frame_reference(raw, 65535, r.linearize, 65400, dark, flat)
    for run in (k.launch, k.apply_on_host):  # the kernel, and its numpy on a reader thread
        _same(run(raw, flat, np.empty(raw.shape, np.float32)), ref)
        with pytest.raises(ValueError, match="expected"):
            run(raw[:, :-1], flat, np.empty(raw.shape, np.float32))
        with pytest.raises(ValueError, match="dtype"):
            run(raw.astype(np.int32), flat, np.empty(raw.shape, np.float32))


@pytest.mark.parametrize("name", list(CAMERAS))
def test_linear_by_table_equals_the_response_applied_per_pixel(tmp_path, name):
    """``Corrector.linear`` (darks, backgrounds) gathers from a table: the same values as the
    response's linearize on raw / full scale, bit for bit."""
    scan = _scan(tmp_path / "s", CAMERAS[name], "tiff")
    with Corrector(scan, CorrectionConfig(read_workers=1)) as c:
        for f in scan.select("dark") + scan.select("background_white"):
            want = scan.camera.response.linearize(scan.read_normalized(f))
            got = c.linear(f)
            assert got.dtype == np.float32
            np.testing.assert_array_equal(got, want)
