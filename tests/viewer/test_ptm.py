"""``reliefscan export OUT FILE.ptm``: a PTM 1.2 LRGB file for RTIViewer (issue 17).

The file is parsed here by a reader written from the format's description (HP Labs' "PTM File
Format" 1.2, as RTIViewer reads it), not with the writer's code: header lines, then the six
coefficient bytes of every pixel, rows bottom to top, then the R, G, B bytes in the same order;
``a_i = (byte_i − bias_i) · scale_i``; the displayed byte is ``rgb · ℓ(lu, lv) / 255`` with
``ℓ = a0 lu² + a1 lv² + a2 lu lv + a3 lu + a4 lv + a5``.  Evaluated at light directions the fit
did not use, it must reproduce ``reliefscan render --no-shadows`` at that light (the 8-bit sRGB
PNG): mean |difference| over the object ≤ 4.5 % of full scale at each of 20 lights at elevations
20°–75°, ≤ 2.5 % averaged over them.  That is the biquadratic's own limit for a Lambertian surface
fitted under lights from 15° to 90° (measured on this surface: 0.4–4.0 % per light, 2.0 % mean; the
quantization to bytes adds < 0.05 %; a file read upside down is off by 7.4 %).  A hand-written
reconstruction folder (no simulation), so the module runs in seconds.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from acquisition.export.outputs import encode_normals, encode_unit, write_height
from acquisition.scan.imageio import read_image, write_json_atomic, write_png
from scripts.cli import main

PITCH = 0.1
SHAPE = (40, 56)
HELD_OUT = [(az, el) for el in (20.0, 30.0, 45.0, 60.0, 75.0) for az in (10.0, 100.0, 200.0, 290.0)]
"""Lights the fit does not use (its rings are at 15, 25, ..., 75, 90° with azimuth steps of
360°/n from 0 or half a step): 20 of them, every quadrant."""
TOLERANCE = 0.045
"""Largest mean |PTM − render| over the object at one held-out light, full scale 1."""
MEAN_TOLERANCE = 0.025
"""...and its mean over the 20 held-out lights."""


def _out(folder: Path, ward: bool = False) -> Path:
    """A reconstruction folder: a tilted plane with a bump and a pit, colour varying across
    the image (red grows to the right, blue to the bottom), one hole."""
    from acquisition import safety
    from kernels.relight import normals_from_height

    folder.mkdir(parents=True)
    r, c = np.mgrid[0 : SHAPE[0], 0 : SHAPE[1]]
    h = (
        0.02 * c
        + 0.4 * np.exp(-((r - 20) ** 2 + (c - 28) ** 2) / 60.0)
        - 0.15 * np.exp(-((r - 8) ** 2 + (c - 45) ** 2) / 10.0)
    ).astype(np.float32)
    h[3, 4] = np.nan
    n = normals_from_height(h, PITCH)
    valid = np.isfinite(h)
    col = np.stack([0.2 + 0.6 * c / SHAPE[1], 0.5 + 0.0 * c, 0.7 - 0.5 * r / SHAPE[0]], -1)
    write_png(folder / "normals.png", encode_normals(n, valid))
    write_png(folder / "color.png", encode_unit(np.where(valid[..., None], col, 0.0)))
    write_height(folder, "height.tif", h, PITCH)
    result = {
        "kind": "reconstruction",
        "software": {"name": "reliefscan"},
        "scan": {"pixel_pitch_mm": PITCH, "metadata": {}},
    }
    if ward:
        result["photometric"] = {
            "ward": {
                "lobe_observed": True,
                "mode": "global",
                "params": {"rho_s": 0.05, "beta": 0.25},
            }
        }
    write_json_atomic(folder / "result.json", result)
    safety.write_marker(folder, "reconstruction")
    return folder


def read_ptm(path: Path) -> dict:
    """An independent PTM 1.2 LRGB reader: header fields as written, arrays top row first."""
    data = path.read_bytes()
    lines, pos = [], 0
    for _ in range(6):
        end = data.index(b"\n", pos)
        lines.append(data[pos:end].decode("ascii"))
        pos = end + 1
    w, h = int(lines[2]), int(lines[3])
    scales = [float(t) for t in lines[4].split()]
    biases = [int(t) for t in lines[5].split()]
    body = np.frombuffer(data, np.uint8, offset=pos)
    assert body.size == 9 * w * h, (body.size, w, h)  # nothing before, between or after
    coef_bytes = body[: 6 * w * h].reshape(h, w, 6)[::-1]  # file rows: bottom first
    rgb = body[6 * w * h :].reshape(h, w, 3)[::-1]
    a = (coef_bytes.astype(np.float64) - np.asarray(biases, np.float64)) * np.asarray(scales)
    return {
        "lines": lines,
        "width": w,
        "height": h,
        "scales": scales,
        "biases": biases,
        "bytes": coef_bytes,
        "a": a,
        "rgb": rgb,
    }


def shown(ptm: dict, az: float, el: float, *, rtiviewer_ints: bool = False) -> np.ndarray:
    """What a PTM viewer displays at a light (azimuth from image right toward image up,
    elevation), in [0, 1]; ``rtiviewer_ints``: the coefficients truncated to integers first,
    as RTIViewer's loader stores them."""
    lum = _polynomial(ptm, az, el, rtiviewer_ints=rtiviewer_ints)
    return np.clip(ptm["rgb"] * lum[..., None] / 255.0, 0, 255) / 255.0


def _polynomial(ptm: dict, az: float, el: float, *, rtiviewer_ints: bool = False) -> np.ndarray:
    """The PTM's biquadratic luminance at a light, in coefficient units (0-255 is full).

    Parameters
    ----------
    ptm : dict
        The read PTM (its coefficients ``a``, (H, W, 6)).
    az, el : float
        The light's azimuth (from image right toward image up) and elevation, in degrees.
    rtiviewer_ints : bool
        Truncate the coefficients to integers first, as RTIViewer's loader stores them.

    Returns
    -------
    numpy.ndarray
        (H, W) luminance.
    """
    lu = np.cos(np.radians(el)) * np.cos(np.radians(az))
    lv = np.cos(np.radians(el)) * np.sin(np.radians(az))
    a = np.trunc(ptm["a"]) if rtiviewer_ints else ptm["a"]
    return (
        a[..., 0] * lu * lu
        + a[..., 1] * lv * lv
        + a[..., 2] * lu * lv
        + a[..., 3] * lu
        + a[..., 4] * lv
        + a[..., 5]
    )


def _render(out: Path, tmp: Path, az: float, el: float) -> np.ndarray:
    png = tmp / f"r_{az:g}_{el:g}.png"
    assert (
        main(
            [
                "render",
                str(out),
                "--azimuth",
                str(az),
                "--elevation",
                str(el),
                "--no-shadows",
                "-o",
                str(png),
                "-q",
            ]
        )
        == 0
    )
    return read_image(png).astype(np.float64) / 255.0


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    out = _out(tmp_path_factory.mktemp("ptm") / "out")
    assert main(["export", str(out), str(out / "tablet.ptm"), "-q"]) == 0
    return out, read_ptm(out / "tablet.ptm")


def test_the_default_lights(exported):
    from acquisition.export.viewer.ptm import FIT_LIGHTS, fit_lights

    lights = fit_lights()
    assert len(lights) == FIT_LIGHTS and len({tuple(x) for x in lights}) == FIT_LIGHTS
    assert not {tuple(x) for x in lights} & set(HELD_OUT)  # the held-out ones are held out


def test_header_fields_are_exact(exported):
    out, ptm = exported
    lines = ptm["lines"]
    assert lines[:4] == ["PTM_1.2", "PTM_FORMAT_LRGB", str(SHAPE[1]), str(SHAPE[0])]
    assert len(ptm["scales"]) == 6 and len(ptm["biases"]) == 6
    assert all(s > 0 for s in ptm["scales"]) and all(0 <= b <= 255 for b in ptm["biases"])
    # every coefficient's range is spread over the bytes: some pixel reaches 0 or 255
    assert all(
        ptm["bytes"][..., i].max() == 255 or ptm["bytes"][..., i].min() == 0 for i in range(6)
    )
    leftovers = [p for p in os.listdir(out) if p.startswith(".")]
    assert leftovers == [".reliefscan-output.json"], leftovers  # written atomically


def test_colour_bytes_are_the_srgb_colour_map_top_row_first(exported):
    out, ptm = exported
    from kernels.relight import to_png8

    color = read_image(out / "color.png").astype(np.float32) / 65535.0
    valid = np.isfinite(read_image(out / "height.tif"))
    assert np.array_equal(ptm["rgb"][valid], to_png8(color)[valid])
    assert not ptm["rgb"][~valid].any()
    # orientation: the file's first colour triple is the bottom-left pixel (blue lowest)
    raw = (out / "tablet.ptm").read_bytes()
    first = np.frombuffer(raw[-3 * SHAPE[0] * SHAPE[1] :][:3], np.uint8)
    assert np.array_equal(first, to_png8(color)[SHAPE[0] - 1, 0])
    assert ptm["rgb"][0, 0, 2] > ptm["rgb"][-1, 0, 2]  # blue falls toward the bottom


def test_evaluated_ptm_reproduces_render_at_held_out_lights(exported, tmp_path):
    out, ptm = exported
    valid = np.isfinite(read_image(out / "height.tif"))
    errors, flipped = {}, {}
    for az, el in HELD_OUT:
        ref = _render(out, tmp_path, az, el)
        err = float(np.mean(np.abs(shown(ptm, az, el) - ref)[valid]))
        errors[(az, el)] = err
        # RTIViewer keeps integer coefficients: at most 1/255 less per term
        ints = float(np.mean(np.abs(shown(ptm, az, el, rtiviewer_ints=True) - ref)[valid]))
        assert ints <= err + 0.01, (az, el, ints, err)
        # the test can tell a mirrored file: read with rows top first, v changes sign
        mirror = dict(ptm, a=ptm["a"][::-1], rgb=ptm["rgb"][::-1])
        flipped[(az, el)] = float(np.mean(np.abs(shown(mirror, az, el) - ref)[valid]))
    assert max(errors.values()) <= TOLERANCE, errors
    assert np.mean(list(errors.values())) <= MEAN_TOLERANCE, errors
    assert np.mean(list(flipped.values())) > 2 * np.mean(list(errors.values())), flipped


def test_the_reported_fit_is_what_a_reader_sees(exported):
    """fit_ptm's RMS (over its own lights, decoded bytes) equals the reader's, recomputed from
    independent renderings of the same maps: the exporter reports its real error."""
    out, ptm = exported
    from acquisition.export.viewer import load_maps
    from acquisition.export.viewer.ptm import fit_lights, fit_ptm
    from kernels.relight import render_relit, to_png8

    maps = load_maps(out)
    fit = fit_ptm(maps)[0]
    sq, n = 0.0, 0
    h = np.where(maps.valid, 0.0, np.nan)
    for az, el in fit_lights():
        ref = (
            to_png8(render_relit(h, PITCH, maps.rgb, az, el, shadows=False, normals=maps.normals))
            / 255.0
        )
        d = (ptm["rgb"] / 255.0 * shown_lum(ptm, az, el)[..., None] - ref)[maps.valid]
        sq += float(np.sum(d * d))
        n += d.size
    assert abs(np.sqrt(sq / n) - fit.rms) < 1e-6 and fit.rms < 0.03


def shown_lum(ptm, az, el):
    return _polynomial(ptm, az, el) / 255.0


def test_coefficient_bytes_decode_to_the_coefficients_within_half_a_step():
    """ptm_bytes/quantization alone, on known coefficients: a_i within scale_i / 2."""
    from acquisition.export.viewer.ptm import _quantize, ptm_bytes

    rng = np.random.default_rng(1)
    coef = rng.normal(0, 80, (5, 7, 6)) + np.array([0, 0, 0, 10, -5, 200])
    rgb = rng.integers(0, 256, (5, 7, 3)).astype(np.uint8)
    raw, scales, biases = _quantize(coef)
    path = Path(os.environ.get("TMPDIR", "/tmp")) / f"q{os.getpid()}.ptm"
    try:
        path.write_bytes(ptm_bytes(raw, rgb, scales, biases))
        ptm = read_ptm(path)
    finally:
        path.unlink()
    assert np.all(np.abs(ptm["a"] - coef) <= np.asarray(scales) / 2 + 1e-9)
    assert np.array_equal(ptm["rgb"], rgb) and ptm["biases"] == biases


def test_ward_option_adds_the_fitted_lobe(tmp_path):
    from acquisition.export.viewer import load_maps
    from kernels.brdf import ward_specular
    from kernels.frames import light_direction
    from kernels.relight import to_png8

    out = _out(tmp_path / "out", ward=True)
    assert main(["export", str(out), str(tmp_path / "w.ptm"), "--ward", "-q"]) == 0
    assert main(["export", str(out), str(tmp_path / "d.ptm"), "-q"]) == 0
    w, d = read_ptm(tmp_path / "w.ptm"), read_ptm(tmp_path / "d.ptm")
    maps = load_maps(out)
    v = maps.valid
    err_w, err_d = [], []
    for az, el in HELD_OUT:
        L = light_direction(90.0 - el, az)
        n = maps.normals.astype(np.float64)
        ndl = np.clip(n @ L, 0, None)
        lin = (
            maps.rgb * (0.1 + 0.9 * ndl)[..., None]
            + (0.9 * ndl * ward_specular(n, L, 0.05, 0.25))[..., None]
        )
        ref = to_png8(np.where(v[..., None], lin, 0).astype(np.float32)) / 255.0
        err_w.append(float(np.mean(np.abs(shown(w, az, el) - ref)[v])))
        err_d.append(float(np.mean(np.abs(shown(d, az, el) - ref)[v])))
    assert max(err_w) <= TOLERANCE + 0.01 and np.mean(err_w) < np.mean(err_d), (err_w, err_d)


def test_export_ptm_refusals(tmp_path, capsys):
    out = _out(tmp_path / "out")
    before = {p: p.read_bytes() for p in out.iterdir()}
    assert main(["export", str(out), str(tmp_path / "x.ptm"), "--ward"]) == 2
    assert "no fitted Ward lobe" in capsys.readouterr().err
    assert main(["export", str(out), str(tmp_path / "x.ptm"), "--step", "2"]) == 2
    assert "--step" in capsys.readouterr().err
    assert main(["export", str(out), str(tmp_path / "x.ply"), "--ward"]) == 2
    assert "PTM files only" in capsys.readouterr().err
    (tmp_path / "dir.ptm").mkdir()
    assert main(["export", str(out), str(tmp_path / "dir.ptm")]) == 2
    assert "dir.ptm" in capsys.readouterr().err
    assert main(["export", str(tmp_path / "nowhere"), str(tmp_path / "x.ptm")]) == 2
    assert "nowhere" in capsys.readouterr().err
    assert not (tmp_path / "x.ptm").exists() and not (tmp_path / "x.ply").exists()
    assert {p: p.read_bytes() for p in out.iterdir()} == before
