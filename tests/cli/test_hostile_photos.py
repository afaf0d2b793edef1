"""Hostile but fair inputs (issue 14): the Zaber driver, photographs, --images and evaluate's
object check.

Every case exits with its documented status, names the file or field at fault, and leaves every
input byte as it was (sha256 before and after).

Exit status contract (README): 0 success, 2 bad input or usage, 1 internal error.
The scans here are tiny (48 x 48 px, 4 azimuths) and built once per module.
"""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

from acquisition.scan.imageio import write_png
from tests.photo_sets import sphere_normals

from ._hostile_helpers import LIGHTS, digest, make_photos, refused, run, write_sphere_maps

# ------------------------------------------------------------------------- 4. the Zaber driver


@pytest.fixture
def zaber_factory():
    pytest.importorskip("serial", reason="the stage drivers need pyserial (extra 'stage')")
    if not hasattr(os, "openpty"):
        pytest.skip("emulated controllers need a POSIX pseudo-terminal")
    from tests.emulators import ZaberEmulator

    emus = []

    def make(**kw):
        emu = ZaberEmulator(move_s=0.03, **kw).start()
        emus.append(emu)
        return emu

    yield make
    for e in emus:
        e.stop()


def _stage(emu, **kw):
    from acquisition.devices.zaber import ZaberRotationStage

    return ZaberRotationStage(
        emu.port,
        steps_per_unit=1000,
        timeout_s=0.2,
        move_timeout_s=0.6,
        poll_s=0.01,
        retries=0,
        **kw,
    )


def test_zaber_rejection_without_a_message_id_is_reported_verbatim(zaber_factory):
    """Today: the id-less ``RJ ... BADCOMMAND`` is dropped as late: "no reply within 0.2 s"."""
    from acquisition.devices import DeviceError, DeviceTimeout

    emu = zaber_factory(reply_ids="not_on_rejection")
    with _stage(emu) as stage:
        exc = pytest.raises(DeviceError, stage._command, "frobnicate").value
        assert not isinstance(exc, DeviceTimeout), str(exc)
        text = str(exc)
        assert "RJ IDLE -- BADCOMMAND" in text and "the device replied RJ BADCOMMAND" in text
        assert "frobnicate" in text and emu.port in text
        assert stage.ids_ignored  # and it carries on without ids
        stage.move_to(45.0)
        assert stage.position_deg() == pytest.approx(45.0)


def test_zaber_device_that_never_echoes_ids_is_heard(zaber_factory):
    emu = zaber_factory(reply_ids="never")
    with _stage(emu) as stage:  # opening queries the position: answered without an id
        assert stage.ids_ignored
        stage.move_to(30.0)
        assert stage.position_deg() == pytest.approx(30.0)
    assert not any(len(c.split()) > 2 and c.split()[2].isdigit() for c in emu.received[1:])


def test_zaber_rejection_reason_words_are_verbatim(zaber_factory):
    from acquisition.devices import DeviceError

    emu = zaber_factory()
    with _stage(emu) as stage:
        exc = pytest.raises(DeviceError, stage._command, "move abs -5").value
        assert "RJ BADDATA" in str(exc) and "BADDATA" == exc.rejection


# ------------------------------------------- 5. JPEG photographs, --images, evaluate's object check


def test_an_lp_file_of_8bit_jpeg_photographs_is_accepted(work, capsys):
    """The usual RTI capture (and photos.py's own docstring example): refused today."""
    lp_dir = make_photos(work / "J", lp=True, bits=8, ext=".jpg")
    rc, err = run(
        capsys, "photometric", lp_dir / "lights.lp", work / "o", "-q", "--model", "lambertian"
    )
    assert rc == 0, err
    r = json.loads((work / "o" / "result.json").read_text())
    assert r["photos"]["response"] == "srgb"  # auto: JPEG is sRGB-encoded camera output
    rc, err = run(
        capsys,
        "photometric",
        lp_dir,
        work / "o2",
        "-q",
        "--model",
        "lambertian",
        "--response",
        "linear",
    )
    assert rc == 0, err
    assert json.loads((work / "o2" / "result.json").read_text())["photos"]["response"] == "linear"


def test_srgb_response_recovers_the_normals_of_an_srgb_encodedsphere_normals(tmp_path):
    """Photographs encoded with the sRGB curve: with --response srgb the Lambertian normals
    match the sphere's (linear data would bend them)."""
    from acquisition.evaluation.figures import angular_error_deg
    from acquisition.reconstruction.pipeline import (
        PhotometricConfig,
        ReconstructConfig,
        reconstruct_photos,
    )

    n, inside = sphere_normals(48, 48)
    folder = tmp_path / "srgb"
    folder.mkdir()
    lines = [str(len(LIGHTS))]
    for k, L in enumerate(LIGHTS):
        L = np.asarray(L, float) / np.linalg.norm(L)
        lin = np.clip(0.8 * n @ L, 0, 1)
        enc = np.where(lin <= 0.0031308, 12.92 * lin, 1.055 * lin ** (1 / 2.4) - 0.055)
        write_png(folder / f"i{k}.png", np.round(enc * 65535).astype(np.uint16))
        lines.append(f"i{k}.png {L[0]} {L[1]} {L[2]}")
    (folder / "l.lp").write_text("\n".join(lines) + "\n")
    write_png(folder / "mask.png", np.where(inside, 255, 0).astype(np.uint8))
    cfg = ReconstructConfig(photometric=PhotometricConfig(model="lambertian", shadow_fraction=0.0))
    good = reconstruct_photos(folder / "l.lp", None, cfg, response="srgb")
    bad = reconstruct_photos(folder / "l.lp", None, cfg, response="linear")
    sel = good.mask & bad.mask & inside & (n[..., 2] > 0.5)
    e_good = angular_error_deg(good.normals, n)[sel].mean()
    e_bad = angular_error_deg(bad.normals, n)[sel].mean()
    assert e_good < 0.5 and e_bad > 3 * e_good, (e_good, e_bad)


def test_a_truncated_jpeg_is_named(work, capsys):
    lp_dir = make_photos(work / "J", lp=True, bits=8, ext=".jpg")
    f = lp_dir / "img_003.jpg"
    f.write_bytes(f.read_bytes()[:200])
    refused(capsys, f, "photometric", lp_dir, work / "o", "-q")


@pytest.mark.parametrize(
    "spec, numbers", [("2-5", [2, 3, 4, 5]), ("1,3,5-6", [1, 3, 5, 6]), ("6,1-3", [1, 2, 3, 6])]
)
def test_images_selects_a_subset_numbered_from_one(work, capsys, spec, numbers):
    rc, err = run(
        capsys,
        "photometric",
        work / "P",
        work / "o",
        "-q",
        "--model",
        "lambertian",
        "--images",
        spec,
    )
    assert rc == 0, err
    r = json.loads((work / "o" / "result.json").read_text())
    assert r["photos"]["image_numbers"] == numbers and r["photos"]["images"] == len(numbers)
    assert r["photos"]["selection"] == spec


@pytest.mark.parametrize(
    "spec, why",
    [
        ("0-3", "1 <= FIRST"),
        ("4-2", "1 <= FIRST"),
        ("1-7", "has 6 images"),
        ("a-b", "not an image number"),
        ("1,2", "at least 3"),
        ("1--3", "not an image number"),
    ],
)
def test_bad_image_selections_are_refused_naming_the_option(work, no_work, capsys, spec, why):
    err = refused(capsys, "--images", "photometric", work / "P", work / "o", "-q", "--images", spec)
    assert why in err and not (work / "o").exists()


def test_evaluate_refuses_another_objects_truth_unless_forced(work, capsys, tmp_path):
    """Today: DiLiGenT cat's normals scored against ball's truth without a word."""
    from acquisition.evaluation.figures import EvaluationError
    from acquisition.evaluation.metrics import evaluate

    scipy_io = pytest.importorskip("scipy.io")
    n, inside = sphere_normals()
    truths = {}
    for name in ("ballPNG", "catPNG"):
        t = tmp_path / name
        t.mkdir()
        scipy_io.savemat(str(t / "Normal_gt.mat"), {"Normal_gt": np.where(inside[..., None], n, 0)})
        write_png(t / "mask.png", np.where(inside, 255, 0).astype(np.uint8))
        truths[name] = t
    out = tmp_path / "out"
    out.mkdir()
    write_sphere_maps(out, photos={"path": str(truths["catPNG"]), "image_size": [32, 32]})
    assert evaluate(out, truths["catPNG"])["mean_deg"] < 0.1
    before = digest(tmp_path)
    err = refused(
        capsys,
        [out / "result.json", "catPNG", "ballPNG", "--force"],
        "evaluate",
        out,
        truths["ballPNG"],
        "--no-report",
    )
    assert digest(tmp_path) == before
    rc, err = run(capsys, "evaluate", out, truths["ballPNG"], "--no-report", "--force")
    assert rc == 0, err
    # sizes must match, --force or not
    r = json.loads((out / "result.json").read_text())
    r["photos"]["image_size"] = [64, 64]
    (out / "result.json").write_text(json.dumps(r))
    with pytest.raises(EvaluationError, match="image size"):
        evaluate(out, truths["catPNG"], force=True)


def test_evaluate_refuses_a_simulated_truth_of_another_target(work, capsys, reconstructed):
    """A mouseball reconstruction against a flat block's truth of the same size."""
    from acquisition.simulator import quick_config, simulate

    flat = simulate(
        work / "F",
        quick_config("flat", 0.5, n_azimuths=4, color=False, fringes=False, image_shape=(48, 48)),
    )
    err = refused(
        capsys,
        [reconstructed / "result.json", "simulated mouseball", "flat"],
        "evaluate",
        reconstructed,
        flat,
        "--no-report",
    )
    assert "--force" in err
    rc, err = run(capsys, "evaluate", reconstructed, flat, "--no-report", "--force")
    assert rc == 0, err


def _first_light(line: str):
    """Damage that writes ``line`` for the first light (0.3 0.1 0.9) in light_directions.txt."""

    def damage(p):
        lights = p / "light_directions.txt"
        lights.write_text(lights.read_text().replace("0.3 0.1 0.9", line))

    return damage


PHOTO_CASES = {
    # name: (damage to the DiLiGenT folder P, text the message must hold)
    "NaN light": (_first_light("nan 0.1 0.9"), "finite"),
    "light below the object": (_first_light("0.3 0.1 -0.9"), "z <= 0"),
    "two numbers": (_first_light("0.3 0.1"), "light_directions.txt:1"),
    "more names than lights": (
        lambda p: (p / "filenames.txt").write_text(
            (p / "filenames.txt").read_text() + "img_000.png\n"
        ),
        "7 images but 6 light directions",
    ),
    "missing image": (lambda p: (p / "img_003.png").unlink(), "img_003.png"),
    "image of another size": (
        lambda p: write_png(p / "img_004.png", np.zeros((16, 16), np.uint16)),
        "img_004.png",
    ),
    "zero intensity": (
        lambda p: (p / "light_intensities.txt").write_text("\n".join(["1 1 1"] * 5 + ["0 1 1"])),
        "light_intensities.txt:6",
    ),
    "binary light file": (
        lambda p: (p / "light_directions.txt").write_bytes(b"\xff\xd8\xff\x00"),
        "not UTF-8",
    ),
    "mask of another size": (
        lambda p: write_png(p / "mask.png", np.zeros((8, 8), np.uint8)),
        "mask.png",
    ),
    "float TIFF photo": (
        lambda p: __import__("acquisition.scan.imageio", fromlist=["x"]).write_tiff_float32(
            p / "img_001.png", np.zeros((32, 32), np.float32)
        ),
        "img_001.png",
    ),
    "corrupt PNG photo": (
        lambda p: (p / "img_002.png").write_bytes((p / "img_002.png").read_bytes()[:60]),
        "img_002.png",
    ),
    "neither layout": (lambda p: (p / "light_directions.txt").unlink(), "one .lp file"),
}


@pytest.mark.parametrize("case", sorted(PHOTO_CASES))
def test_broken_photo_sets_are_refused_naming_the_file(work, capsys, case):
    damage, expect = PHOTO_CASES[case]
    damage(work / "P")
    before = digest(work)
    refused(capsys, expect, "photometric", work / "P", work / "o", "-q")
    assert digest(work) == before and not (work / "o").exists()


LP_CASES = {
    "count too large": (lambda t: "9" + t[1:], "header says 9 images"),
    "not a number": (lambda t: t.replace("0.3", "x", 1), "not a number"),
    "no count": (lambda t: t.split("\n", 1)[1], "expected the number of images"),
    "missing photograph": (lambda t: t.replace("img_000.png", "gone.png"), "gone.png"),
}


@pytest.mark.parametrize("case", sorted(LP_CASES))
def test_broken_lp_files_are_refused_naming_the_line(work, capsys, case):
    change, expect = LP_CASES[case]
    lp = work / "LP" / "lights.lp"
    lp.write_text(change(lp.read_text()))
    before = digest(work)
    refused(capsys, expect, "photometric", lp, work / "o", "-q")
    assert digest(work) == before and not (work / "o").exists()
