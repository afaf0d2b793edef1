"""``reliefscan view``: the viewer writer's own tests, without a browser (tiles, pyramid levels,
output safety, ``view --serve``, help and errors).  The browser tests are in test_viewer.py."""

import json
import re
from pathlib import Path

import numpy as np
import pytest
import tifffile

from acquisition.scan.imageio import read_image, write_png
from scripts.cli import main

from ._viewer_helpers import _read_tile, _tiny_out, _unpack


def test_writer_tiles_hold_the_maps_exactly(tmp_path):
    from kernels.relight import to_png8

    out = _tiny_out(tmp_path / "out")
    assert main(["view", str(out), "--tile", "64", "-q"]) == 0
    h = tifffile.imread(out / "height.tif")
    ch = _read_tile(out, "L0/0_0")
    got_h = _unpack(ch["h"], np.float32).reshape(h.shape)
    np.testing.assert_array_equal(np.isnan(got_h), np.isnan(h))
    np.testing.assert_array_equal(got_h[np.isfinite(h)], h[np.isfinite(h)])
    c = _unpack(ch["c"], np.uint8).reshape(h.shape + (4,))
    assert np.array_equal(c[..., 3] == 255, np.isfinite(h))
    alb = read_image(out / "albedo.png").astype(np.float32) / 65535
    np.testing.assert_array_equal(c[..., 0][np.isfinite(h)], to_png8(alb)[np.isfinite(h)])
    nxy = _unpack(ch["n"], np.int16).reshape(h.shape + (2,)) / 32767.0
    from acquisition.export.outputs import decode_normals

    n, valid = decode_normals(read_image(out / "normals.png"))
    np.testing.assert_allclose(nxy[valid], n[valid][:, :2], atol=2e-5)
    marker = json.loads((out / "viewer" / ".reliefscan-output.json").read_text())
    assert marker["kind"] == "viewer"
    for name in (
        "index.html",
        "assets/viewer.js",
        "assets/viewer.css",
        "data/manifest.js",
        "data/mesh.js",
    ):
        assert (out / "viewer" / name).is_file(), name


def test_pyramid_levels_are_block_means(tmp_path):
    from acquisition.export.viewer import build_levels, load_maps

    out = _tiny_out(tmp_path / "out", shape=(37, 70))
    maps = load_maps(out)
    levels = build_levels(maps, 16)
    assert [lv[1].shape for lv in levels] == [(37, 70), (19, 35), (10, 18), (5, 9)]
    h0, h1 = levels[0][3], levels[1][3]
    block = h0[2:4, 6:8]
    assert h1[1, 3] == pytest.approx(np.nanmean(block), rel=1e-6)
    hole_block = h0[2:4, 4:6]  # (3, 4) is a hole: the mean of the other three
    assert h1[1, 2] == pytest.approx(np.nanmean(hole_block), rel=1e-6)
    assert h1[18, 0] == pytest.approx(h0[36, 0:2].mean(), rel=1e-6)  # odd edge: one row
    n1 = levels[1][2]
    np.testing.assert_allclose(np.linalg.norm(n1, axis=-1), 1.0, atol=1e-6)


def test_view_is_as_safe_as_every_output(tmp_path):
    out = _tiny_out(tmp_path / "out")
    assert main(["view", str(out), "-q"]) == 0
    assert main(["view", str(out), "-q"]) == 2  # exists: needs --overwrite
    assert main(["view", str(out), "-q", "--overwrite"]) == 0
    assert not list(tmp_path.glob("out/.viewer.*"))  # no temporary left behind
    other = _tiny_out(tmp_path / "other")
    (other / "viewer").mkdir()
    (other / "viewer" / "notes.txt").write_text("mine")  # a user's folder
    assert main(["view", str(other), "-q", "--overwrite"]) == 2
    assert (other / "viewer" / "notes.txt").read_text() == "mine"
    broken = _tiny_out(tmp_path / "broken")
    (broken / "normals.png").unlink()
    assert main(["view", str(broken), "-q"]) == 2
    assert not (broken / "viewer").exists()
    wrong = _tiny_out(tmp_path / "wrong")
    write_png(wrong / "albedo.png", np.zeros((5, 5), np.uint16))
    from acquisition.errors import ReliefscanError
    from acquisition.export.viewer import write_viewer

    with pytest.raises(ReliefscanError, match="albedo.png: 5x5 pixels"):
        write_viewer(wrong)
    assert not (wrong / "viewer").exists() and not (wrong / ".viewer.partial").exists()
    assert main(["view", str(tmp_path / "missing"), "-q"]) == 2


def test_view_serve_command_serves_only_the_viewer_on_loopback(tmp_path):
    import subprocess
    import sys
    import urllib.error
    import urllib.request

    out = _tiny_out(tmp_path / "out")
    assert main(["view", str(out), "-q"]) == 0
    proc = subprocess.Popen(
        [sys.executable, "-m", "scripts.cli", "view", str(out), "--serve", "--no-build"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=Path(__file__).resolve().parents[2],
    )
    try:
        line = proc.stdout.readline()
        url = re.search(r"(http://127\.0\.0\.1:\d+)/index\.html", line)
        assert url, line + proc.stderr.read() if proc.poll() is not None else line
        root = url.group(1)
        with urllib.request.urlopen(root + "/index.html", timeout=30) as r:
            assert r.status == 200 and b"assets/viewer.js" in r.read()
        with urllib.request.urlopen(root + "/data/manifest.js", timeout=30) as r:
            assert r.headers["Content-Type"].startswith("text/javascript")
        for path in ("/../result.json", "/%2e%2e/result.json", "/data/"):  # nothing outside,
            # no folder listings
            with pytest.raises(urllib.error.HTTPError) as e:
                urllib.request.urlopen(root + path, timeout=30)
            assert e.value.code == 404
    finally:
        proc.terminate()
        proc.wait(timeout=30)


def test_view_help_and_errors(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        main(["view", "--help"])
    assert e.value.code == 0
    text = capsys.readouterr().out
    for opt in ("--open", "--serve", "--overwrite", "--tile", "--mesh-vertices", "--arch"):
        assert opt in text
    assert main(["view", str(tmp_path / "nope")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("reliefscan: error:") and err.count("\n") == 1 and "nope" in err
    out = _tiny_out(tmp_path / "out")
    assert main(["view", str(out), "--tile", "100"]) == 2
    assert "--tile 100" in capsys.readouterr().err
