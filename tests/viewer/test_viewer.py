"""``reliefscan view``: the offline viewer, driven in a real headless Chromium.

The page is opened from the disk (file://, the browser offline) in Debian's Chromium through
Playwright (the system browser, never a downloaded one) with a new empty profile.  Its canvas is
compared pixel for pixel with ``reliefscan render`` and with numpy references built from the
kernels; profiles are compared with ``height.tif``; the 3D tab's mesh with ``surface.ply``.

Without Playwright or Chromium (``apt-get install chromium chromium-driver``; .ci/run does it)
the browser tests skip and say so; the writer's own tests run anyway.
"""

import csv
import io
import json
import math
import os
import re
import shutil
import tempfile
from pathlib import Path

import numpy as np
import pytest
import tifffile

from acquisition.scan.imageio import read_image
from scripts.bench.viewer import launch_headless
from scripts.cli import main

from ._viewer_helpers import _maps, _normals, _tiny_out, _unpack

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
MATCH_MEAN_TOL = 0.02  # done-when: mean |page - render| <= 2 % of full scale
EXACT_MEAN_TOL = 0.004  # what the page reaches at level 0 (rounding only): 1 LSB is 0.39 %
SHADOW_TIE_FRACTION = 1e-3  # pixels off by > 2 LSB: shadow ties of the float32 march (as the
# kernel vs its float64 reference in test_render.py)
BACKGROUND = (32, 33, 36)  # the page's clear colour (0.125, 0.129, 0.141)
READY_MS = 120_000


def _browser_skip_reason() -> str | None:
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        return "playwright is not installed (pip install -e '.[test]')"
    if not os.path.exists(CHROMIUM):
        return (
            "Debian's chromium is not installed (apt-get install chromium chromium-driver; "
            ".ci/run installs it)"
        )
    return None


needs_browser = pytest.mark.skipif(
    _browser_skip_reason() is not None, reason=str(_browser_skip_reason())
)


# --- fixtures ------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def tablet_out(sims, tmp_path_factory):
    """A copy of the simulated tablet's reconstruction (0.05 mm, 560 x 400) with its viewer."""
    src = sims.out("tablet", 0.05)
    out = tmp_path_factory.mktemp("viewer") / "tablet_out"
    shutil.copytree(src, out)
    assert main(["view", str(out), "-q"]) == 0
    return out


@pytest.fixture(scope="module")
def browser():
    from playwright.sync_api import sync_playwright

    profile = tempfile.mkdtemp(prefix="reliefscan-chromium-")  # a new empty profile
    with sync_playwright() as p:
        ctx = launch_headless(
            p,
            profile,
            CHROMIUM,
            viewport={"width": 1200, "height": 860},
            device_scale_factor=1,
            accept_downloads=True,
        )
        try:
            yield ctx
        finally:
            ctx.close()
            shutil.rmtree(profile, ignore_errors=True)


class _Log:
    def __init__(self, page):
        self.console, self.errors, self.requests = [], [], []
        page.on("console", lambda m: self.console.append((m.type, m.text)))
        page.on("pageerror", lambda e: self.errors.append(str(e)))
        page.on("request", lambda r: self.requests.append(r.url))

    def console_errors(self):
        return [t for kind, t in self.console if kind == "error"]


def _wait_ready(page):
    page.wait_for_function(
        "() => window.reliefscanViewer && (window.reliefscanViewer.ready || "
        "window.reliefscanViewer.error)",
        timeout=READY_MS,
    )
    assert page.evaluate("() => window.reliefscanViewer.error") is None


def _open(browser, url, offline=True):
    browser.set_offline(offline)
    page = browser.new_page()
    log = _Log(page)
    page.goto(url)
    _wait_ready(page)
    return page, log


@pytest.fixture(scope="module")
def _module_page(browser, tablet_out):
    page, log = _open(browser, (tablet_out / "viewer" / "index.html").resolve().as_uri())
    yield page, log
    page.close()


@pytest.fixture
def viewer_page(_module_page):
    """The tablet's viewer, opened once per module; each test starts from the colour mode of
    the image tab with the pan tool (what it changes beyond that it sets itself)."""
    page, log = _module_page
    if page.evaluate("() => window.reliefscanViewer.state.tab") != "image":
        page.click("#tab-image")
    page.select_option("#mode", "color")
    page.check("input[name=tool][value=pan]")
    page.click("#measure-clear")
    if not page.is_checked("#shadows"):
        page.check("#shadows")
    _wait_ready(page)
    return page, log


def _set_light(page, theta, phi):
    """Through the page's own inputs (typed, then Enter)."""
    page.fill("#theta", str(theta))
    page.fill("#phi", str(phi))
    page.press("#phi", "Enter")
    _wait_ready(page)
    st = page.evaluate(
        "() => [window.reliefscanViewer.state.theta, window.reliefscanViewer.state.phi]"
    )
    assert st == pytest.approx([theta, phi % 360])


def _one_to_one(page):
    page.click("#zoom-1")
    _wait_ready(page)
    v = page.evaluate("() => window.reliefscanViewer.view")
    assert v["zoom"] == 1 and v["level"] == 0 and v["dpr"] == 1
    return v


def _image_shot(page, shape):
    """Screenshot of the image canvas where the image lies (one image pixel per pixel), RGB."""
    import cv2

    v = _one_to_one(page)
    box = page.locator("#gl").bounding_box()
    H, W = shape
    assert (
        v["ox"] >= 0
        and v["oy"] >= 0
        and v["ox"] + W <= box["width"]
        and v["oy"] + H <= box["height"]
    )
    png = page.screenshot(
        clip={"x": box["x"] + v["ox"], "y": box["y"] + v["oy"], "width": W, "height": H}
    )
    return cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)[..., ::-1].copy()


def _diff(a, b):
    d = np.abs(a.astype(np.float64) - b.astype(np.float64))
    return d.mean() / 255.0, float((d.max(axis=-1) > 2).mean())


def _render_cli(out, tmp_path, theta, phi):
    path = tmp_path / f"render_{theta}_{phi}.png"
    assert (
        main(
            [
                "render",
                str(out),
                "--azimuth",
                str(phi),
                "--elevation",
                str(90 - theta),
                "-o",
                str(path),
                "-q",
            ]
        )
        == 0
    )
    return read_image(path)


# --- the page against reliefscan render ----------------------------------------------------


@needs_browser
@pytest.mark.slow
def test_page_loads_offline_without_errors_or_network(viewer_page, tablet_out):
    page, log = viewer_page
    assert page.evaluate("() => window.reliefscanViewer.frames") >= 1
    assert log.errors == [] and log.console_errors() == []
    root = (tablet_out / "viewer").resolve().as_uri() + "/"
    assert log.requests and all(u.startswith(root) for u in log.requests), log.requests
    info = page.evaluate(
        "() => { const g = document.createElement('canvas').getContext('webgl2');"
        " return g && g.getParameter(g.VERSION); }"
    )
    assert info and "WebGL 2" in info


@needs_browser
@pytest.mark.slow
@pytest.mark.parametrize("theta, phi", [(78.0, 135.0), (45.0, 0.0), (30.0, 250.0)])
def test_relit_canvas_matches_reliefscan_render(viewer_page, tablet_out, tmp_path, theta, phi):
    page, log = viewer_page
    _set_light(page, theta, phi)
    shot = _image_shot(page, read_image(tablet_out / "mask.png").shape[:2])
    ref = _render_cli(tablet_out, tmp_path, theta, phi)
    mean, off = _diff(shot, ref)
    assert mean <= MATCH_MEAN_TOL
    assert mean <= EXACT_MEAN_TOL and off <= SHADOW_TIE_FRACTION, (mean, off)
    if theta == 78.0:  # the comparison can fail: the opposite light is far off
        wrong = _render_cli(tablet_out, tmp_path, theta, phi + 180.0)
        assert _diff(shot, wrong)[0] > 5 * MATCH_MEAN_TOL
    assert log.console_errors() == []


@needs_browser
@pytest.mark.slow
def test_modes_match_their_references(viewer_page, tablet_out):
    """shading without albedo, the all-sides composite, brightness, the normal map and the
    fitted Ward lobe, each against numpy from the kernels."""
    from kernels.brdf import ward_specular
    from kernels.frames import light_direction
    from kernels.relight import DEFAULT_AMBIENT as A
    from kernels.relight import RAKING_ELEVATION_DEG, render_relit, to_png8
    from kernels.shadows import cast_shadows

    page, log = viewer_page
    height, pitch, color, result = _maps(tablet_out)
    nrm = _normals(tablet_out, height, pitch)
    shape = height.shape
    theta, phi = 60.0, 300.0
    _set_light(page, theta, phi)
    el = 90.0 - theta
    base = render_relit(height, pitch, color, phi, el, normals=nrm)

    page.select_option("#mode", "shading")
    _wait_ready(page)
    ref = to_png8(render_relit(height, pitch, 1.0, phi, el, normals=nrm))
    assert _diff(_image_shot(page, shape), ref)[0] <= EXACT_MEAN_TOL

    page.fill("#raking-elevation", "30")
    page.press("#raking-elevation", "Enter")
    page.select_option("#mode", "allsides")
    _wait_ready(page)
    sides = [render_relit(height, pitch, color, phi + 45 * k, 30.0, normals=nrm) for k in range(8)]
    mean, off = _diff(_image_shot(page, shape), to_png8(np.mean(sides, axis=0)))
    assert mean <= EXACT_MEAN_TOL and off <= 8 * SHADOW_TIE_FRACTION, (mean, off)
    page.select_option("#mode", "color")
    page.fill("#raking-elevation", str(RAKING_ELEVATION_DEG))
    page.press("#raking-elevation", "Enter")
    page.fill("#brightness", "1")  # +1 EV: twice the linear light, then clipped
    page.dispatch_event("#brightness", "input")
    _wait_ready(page)
    assert _diff(_image_shot(page, shape), to_png8(2.0 * base))[0] <= EXACT_MEAN_TOL
    page.click("#reset-tone")
    _wait_ready(page)

    page.select_option("#mode", "normals")
    _wait_ready(page)
    codes = read_image(tablet_out / "normals.png").astype(np.float64) / 65535.0
    assert _diff(_image_shot(page, shape), np.round(codes * 255.0))[0] <= EXACT_MEAN_TOL

    ward = result["photometric"]["ward"]["params"]
    assert result["photometric"]["ward"]["lobe_observed"]
    page.select_option("#mode", "ward")
    _wait_ready(page)
    L = light_direction(theta, phi)
    n = nrm.astype(np.float64)
    ndl = np.clip(n @ L, 0.0, None)
    vis = cast_shadows(height, pitch, L)
    spec = ward_specular(n, L, ward["rho_s"], ward["beta"])
    ref = base + ((1 - A) * vis * ndl * spec)[..., None]
    shot = _image_shot(page, shape)
    mean, _ = _diff(shot, to_png8(ref))
    assert mean <= EXACT_MEAN_TOL
    assert _diff(shot, to_png8(base))[0] > 2 * mean  # the lobe is there
    assert log.console_errors() == []


@needs_browser
@pytest.mark.slow
def test_other_modes_render(viewer_page, tablet_out):
    page, log = viewer_page
    shape = read_image(tablet_out / "mask.png").shape[:2]
    _set_light(page, 45.0, 90.0)
    shots = {}
    for mode in ("color", "specular", "height"):
        page.select_option("#mode", mode)
        _wait_ready(page)
        shots[mode] = _image_shot(page, shape)
        assert shots[mode].std() > 5  # a picture, not a flat fill
    assert _diff(shots["specular"], shots["color"])[0] > 0.01
    assert _diff(shots["height"], shots["color"])[0] > 0.05
    assert page.locator("#legend").is_visible()
    ticks = page.locator("#legend-ticks").inner_text()
    assert "mm" in ticks
    assert log.console_errors() == []


@needs_browser
@pytest.mark.slow
def test_hemisphere_drag_sets_the_light(viewer_page):
    page, _ = viewer_page
    box = page.locator("#hemisphere").bounding_box()
    R = 180 / 2 - 14  # the widget's disk radius (canvas px = CSS px here)
    cx, cy = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
    theta, phi = 50.0, 120.0
    s = math.sin(math.radians(theta)) * R
    page.mouse.move(cx, cy)
    page.mouse.down()
    page.mouse.move(cx + s * math.cos(math.radians(phi)), cy - s * math.sin(math.radians(phi)))
    page.mouse.up()
    _wait_ready(page)
    st = page.evaluate(
        "() => [window.reliefscanViewer.state.theta, window.reliefscanViewer.state.phi]"
    )
    assert st[0] == pytest.approx(theta, abs=1.5) and st[1] == pytest.approx(phi, abs=1.5)
    assert float(page.input_value("#theta")) == pytest.approx(st[0], abs=0.01)
    page.click("#presets button[data-azimuth='225']")  # raking from SW at the raking elevation
    _wait_ready(page)
    st = page.evaluate(
        "() => [window.reliefscanViewer.state.theta, window.reliefscanViewer.state.phi]"
    )
    assert st == pytest.approx([90 - 12.0, 225.0])


@needs_browser
@pytest.mark.slow
def test_two_point_profile_is_height_tif(viewer_page, tablet_out, tmp_path):
    page, log = viewer_page
    height = tifffile.imread(tablet_out / "height.tif")
    pitch = json.loads((tablet_out / "result.json").read_text())["scan"]["pixel_pitch_mm"]
    page.click("#presets button[data-azimuth='135']")
    _wait_ready(page)
    v = _one_to_one(page)
    page.check("input[name=tool][value=measure]")
    box = page.locator("#gl").bounding_box()
    a, b = (30, 210), (330, 150)  # (col, row): from the background across the tablet's edge
    for c, r in (a, b):
        page.mouse.click(box["x"] + v["ox"] + c + 0.5, box["y"] + v["oy"] + r + 0.5)
    page.wait_for_function(
        "() => window.reliefscanViewer.measurement && "
        "window.reliefscanViewer.measurement.samples > 0"
    )
    m = page.evaluate("() => window.reliefscanViewer.measurement")
    assert m["a"] == list(a) and m["b"] == list(b)
    assert m["distance"] == pytest.approx(math.hypot(b[0] - a[0], b[1] - a[1]) * pitch, rel=1e-12)
    assert f"{m['distance']:.4f}" in page.inner_text("#measure-text")
    with page.expect_download() as dl:
        page.click("#profile-csv")
    rows = list(csv.DictReader(io.StringIO(Path(dl.value.path()).read_text())))
    n = max(abs(b[0] - a[0]), abs(b[1] - a[1])) + 1
    assert len(rows) == n
    cols = np.array([int(r["col"]) for r in rows])
    rws = np.array([int(r["row"]) for r in rows])
    assert (cols[0], rws[0]) == a and (cols[-1], rws[-1]) == b
    t = np.linspace(0.0, 1.0, n)  # every sample is the pixel nearest the line
    assert np.all(np.abs(cols - (a[0] + t * (b[0] - a[0]))) <= 0.5)
    assert np.all(np.abs(rws - (a[1] + t * (b[1] - a[1]))) <= 0.5)
    got = np.array([np.float32(r["height_mm"]) for r in rows])
    np.testing.assert_array_equal(got, height[rws, cols])  # the file's float32 values
    assert np.ptp(got) > 0.5  # it does cross the edge
    dist = np.array([float(r["distance_mm"]) for r in rows])
    np.testing.assert_allclose(dist, np.hypot(cols - a[0], rws - a[1]) * pitch, rtol=1e-7)
    H, W = height.shape
    np.testing.assert_allclose(
        [float(rows[0]["x_mm"]), float(rows[0]["y_mm"])],
        [(a[0] + 0.5 - W / 2) * pitch, (H / 2 - a[1] - 0.5) * pitch],
        rtol=1e-7,
    )
    # the screenshot for the README: the whole page with the measurement
    page.click("#zoom-fit")
    _wait_ready(page)
    shot = tmp_path / "viewer.png"
    page.screenshot(path=str(shot))
    target = os.environ.get("RELIEFSCAN_VIEWER_SCREENSHOT")
    if target:
        shutil.copyfile(shot, target)
    assert log.console_errors() == []


@needs_browser
@pytest.mark.slow
def test_3d_tab_renders_the_mesh_of_surface_ply(viewer_page, tablet_out):
    import cv2
    import trimesh

    page, log = viewer_page
    _set_light(page, 40.0, 0.0)
    page.click("#tab-3d")
    page.wait_for_function(
        "() => window.reliefscanViewer.mesh && window.reliefscanViewer.mesh.drawn > 0",
        timeout=READY_MS,
    )
    info = page.evaluate("() => window.reliefscanViewer.mesh")
    assert info["faces"] > 1000

    def shot():
        png = page.locator("#gl3d").screenshot()
        return cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)[..., ::-1].astype(int)

    lit_right = shot()
    covered = np.any(np.abs(lit_right - BACKGROUND) > 3, axis=-1).mean()
    assert covered > 0.25, covered  # the tablet fills a good part of the view
    _set_light(page, 40.0, 180.0)
    page.wait_for_function(f"() => window.reliefscanViewer.mesh.drawn > {info['drawn']}")
    assert np.abs(shot() - lit_right).mean() > 2  # the same light control relights the mesh
    # every vertex of the page's mesh is a vertex of surface.ply
    text = (tablet_out / "viewer" / "data" / "mesh.js").read_text()
    mesh = json.loads(re.fullmatch(r"RSV_MESH\((.*)\);\s*", text, re.S).group(1))
    verts = _unpack(mesh["p"], np.float32).reshape(-1, 3)
    assert len(verts) == mesh["vertices"] == info["vertices"]
    ply = np.asarray(trimesh.load(tablet_out / "surface.ply", process=False).vertices, np.float32)
    known = {tuple(v) for v in ply.tolist()}
    assert all(tuple(v) in known for v in verts.tolist())
    assert log.console_errors() == []


@needs_browser
@pytest.mark.slow
def test_tiled_levels_and_coarse_shadows(browser, tablet_out, tmp_path):
    """Levels finer than the whole-level limit are drawn from tiles (here forced with
    ?gmax=160 on a 560 x 400 scan with 128-pixel tiles): at 1:1 the colours and normals are the
    full-resolution ones, the cast shadows come from the coarser whole level."""
    out = tmp_path / "tiles_out"
    shutil.copytree(tablet_out, out, ignore=shutil.ignore_patterns("viewer"))
    assert main(["view", str(out), "--tile", "128", "-q"]) == 0
    manifest = (out / "viewer" / "data" / "manifest.js").read_text()
    assert len(json.loads(manifest.split("=", 1)[1].rstrip().rstrip(";"))["levels"]) == 4
    page, log = _open(browser, (out / "viewer" / "index.html").resolve().as_uri() + "?gmax=160")
    assert page.evaluate("() => window.reliefscanViewer.globalLevel") == 2
    theta, phi = 50.0, 30.0
    _set_light(page, theta, phi)
    shot = _image_shot(page, (400, 560))
    assert page.evaluate("() => window.reliefscanViewer.view.shadowLevel") == 2
    mean, _ = _diff(shot, _render_cli(out, tmp_path, theta, phi))
    assert mean <= MATCH_MEAN_TOL
    page.uncheck("#shadows")  # without shadows the tiles give render's exact shading
    _wait_ready(page)
    from kernels.relight import render_relit, to_png8

    height, pitch, color, _ = _maps(out)
    ref = to_png8(
        render_relit(
            height,
            pitch,
            color,
            phi,
            90 - theta,
            shadows=False,
            normals=_normals(out, height, pitch),
        )
    )
    assert _diff(_image_shot(page, (400, 560)), ref)[0] <= EXACT_MEAN_TOL
    assert log.console_errors() == [] and log.errors == []
    page.close()


@needs_browser
@pytest.mark.slow
def test_serve_on_loopback(browser, tablet_out):
    from acquisition.export.viewer import serve_viewer

    server = serve_viewer(tablet_out / "viewer").start()
    try:
        assert server.url.startswith("http://127.0.0.1:")
        page, log = _open(browser, server.url, offline=False)
        root = f"http://127.0.0.1:{server.port}/"
        assert log.requests and all(u.startswith(root) for u in log.requests), log.requests
        assert log.console_errors() == [] and log.errors == []
        page.close()
    finally:
        server.close()
        browser.set_offline(True)


@pytest.mark.slow
@needs_browser
def test_photometric_output_without_height(browser, tmp_path):
    """An output of photographs (normals and albedo, no height, no pitch): the page relights
    it from normals.png without shadows; height modes, shadows and the 3D tab are off."""
    from acquisition.export.outputs import decode_normals
    from kernels.relight import render_relit, to_png8

    out = _tiny_out(tmp_path / "out", shape=(60, 80), holes=False)
    (out / "height.tif").unlink()
    r = json.loads((out / "result.json").read_text())
    del r["scan"]
    (out / "result.json").write_text(json.dumps(r))
    assert main(["view", str(out), "-q"]) == 0
    page, log = _open(browser, (out / "viewer" / "index.html").resolve().as_uri())
    assert page.is_disabled("#tab-3d") and page.is_disabled("#shadows")
    assert page.is_disabled("#mode option[value=height]")
    theta, phi = 50.0, 200.0
    _set_light(page, theta, phi)
    n, valid = decode_normals(read_image(out / "normals.png"))
    albedo = read_image(out / "albedo.png").astype(np.float32) / 65535.0
    ref = render_relit(
        np.zeros(valid.shape, np.float32), 1.0, albedo, phi, 90 - theta, shadows=False, normals=n
    )
    assert _diff(_image_shot(page, valid.shape), to_png8(ref))[0] <= EXACT_MEAN_TOL
    assert "px" in page.inner_text("#scalebar-text")
    assert log.console_errors() == [] and log.errors == []
    page.close()
