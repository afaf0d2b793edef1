"""Hostile but fair inputs (issue 14): output safety and exit statuses.

Every case exits with its documented status, names the file or field at fault, and leaves every
input byte as it was (sha256 before and after).

Exit status contract (README): 0 success, 2 bad input or usage, 1 internal error.
The scans here are tiny (48 x 48 px, 4 azimuths) and built once per module.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from scripts.cli import main
from tests.photo_sets import sphere_normals

from ._hostile_helpers import SIM_RIG, digest, make_photos, refused, run, write_sphere_maps

# ------------------------------------------------------------------- 1. output safety (data loss)


def test_reconstruct_into_its_own_scan_with_overwrite_is_refused(work, no_work, capsys):
    before = digest(work)
    refused(capsys, work / "S", "reconstruct", work / "S", work / "S", "--overwrite", "-q")
    assert digest(work) == before


def test_reconstruct_into_the_scans_parent_with_overwrite_is_refused(work, no_work, capsys):
    before = digest(work)
    refused(capsys, work, "reconstruct", work / "S", work, "--overwrite", "-q")
    assert digest(work) == before


@pytest.mark.parametrize("overwrite", [False, True])
def test_reconstruct_into_a_folder_inside_the_scan_is_refused(work, no_work, capsys, overwrite):
    before = digest(work)
    out = work / "S" / "frames" / "out"
    refused(
        capsys, out, "reconstruct", work / "S", out, "-q", *(["--overwrite"] if overwrite else [])
    )
    assert digest(work) == before and not out.exists()


def test_reconstruct_through_a_symlink_to_the_scan_is_refused(work, no_work, capsys):
    (work / "link").symlink_to(work / "S")
    before = digest(work)
    refused(capsys, work / "link", "reconstruct", work / "S", work / "link", "--overwrite", "-q")
    refused(capsys, work / "link" / "o", "reconstruct", work / "S", work / "link" / "o", "-q")
    assert digest(work) == before


def test_reconstruct_into_the_folder_of_symlinked_frames_is_refused(
    work, no_work, capsys, tmp_path
):
    """The scan's frames/ is a link to a folder elsewhere: that folder is an input too."""
    elsewhere = tmp_path / "frames_store"
    shutil.move(str(work / "S" / "frames"), elsewhere)
    (work / "S" / "frames").symlink_to(elsewhere)
    before, before_store = digest(work), digest(elsewhere)
    refused(capsys, elsewhere, "reconstruct", work / "S", elsewhere, "--overwrite", "-q")
    refused(capsys, tmp_path, "reconstruct", work / "S", tmp_path, "--overwrite", "-q")
    assert digest(work) == before and digest(elsewhere) == before_store


def test_the_temporary_sibling_may_not_be_the_scan(work, no_work, capsys):
    """reconstruct writes OUT via .OUT.partial: a scan named so must not be removed."""
    shutil.move(str(work / "S"), work / ".o.partial")
    before = digest(work)
    refused(capsys, work / ".o.partial", "reconstruct", work / ".o.partial", work / "o", "-q")
    assert digest(work) == before and not (work / "o").exists()


def test_overwrite_refuses_a_folder_reliefscan_did_not_write(work, no_work, capsys):
    other = work / "mine"
    other.mkdir()
    (other / "thesis.tex").write_text("years of work\n")
    before = digest(work)
    err = refused(capsys, other, "reconstruct", work / "S", other, "--overwrite", "-q")
    assert ".reliefscan-output.json" in err
    assert digest(work) == before


def test_overwrite_refuses_a_reliefscan_scan_as_reconstruction_output(work, no_work, capsys):
    """A (simulated or captured) scan is reliefscan's, but not a reconstruction: kept."""
    before = digest(work)
    err = refused(capsys, work / "SP", "reconstruct", work / "S", work / "SP", "--overwrite", "-q")
    assert "simulated-scan" in err
    assert digest(work) == before


def test_simulate_over_a_foreign_folder_with_overwrite_is_refused(work, no_work, capsys):
    other = work / "mine"
    other.mkdir()
    (other / "data.csv").write_text("1,2,3\n")
    before = digest(work)
    refused(capsys, other, "simulate", "flat", other, "--pitch", "0.5", "--overwrite", "-q")
    refused(capsys, work, "simulate", "flat", work, "--pitch", "0.5", "--overwrite", "-q")
    assert digest(work) == before


def test_photometric_into_its_photo_folder_is_refused(work, no_work, capsys):
    before = digest(work)
    refused(capsys, work / "P", "photometric", work / "P", work / "P", "--overwrite", "-q")
    refused(capsys, work, "photometric", work / "P", work, "--overwrite", "-q")
    refused(capsys, work / "P" / "out", "photometric", work / "P", work / "P" / "out", "-q")
    assert digest(work) == before


def test_photometric_lp_file_outputs_that_hold_its_photographs_are_refused(work, no_work, capsys):
    lp = work / "LP" / "lights.lp"
    before = digest(work)
    refused(capsys, work / "LP", "photometric", lp, work / "LP", "--overwrite", "-q")
    refused(capsys, work, "photometric", lp, work, "--overwrite", "-q")
    refused(capsys, lp, "photometric", lp, lp, "--overwrite", "-q")
    assert digest(work) == before


def test_photometric_lp_listing_photographs_elsewhere_protects_them(
    work, no_work, capsys, tmp_path
):
    """A .lp file may list images in another folder: that folder is an input as well."""
    store = tmp_path / "store"
    make_photos(store, lp=True)
    (work / "sub").mkdir()
    lp = work / "sub" / "far.lp"  # lp.parent/../../store is tmp_path/store
    lines = (store / "lights.lp").read_text().splitlines()
    lp.write_text("\n".join([lines[0]] + [f"../../store/{ln}" for ln in lines[1:]]) + "\n")
    before = digest(store)
    refused(capsys, store, "photometric", lp, store, "--overwrite", "-q")
    assert digest(store) == before


def test_output_that_is_a_file_is_refused_before_any_work(work, no_work, capsys):
    f = work / "notes.txt"
    before = digest(work)
    err = refused(capsys, f, "reconstruct", work / "S", f, "--overwrite", "-q")
    assert "file" in err
    refused(capsys, f, "photometric", work / "P", f, "--overwrite", "-q")
    refused(capsys, f, "simulate", "flat", f, "--pitch", "0.5", "--overwrite", "-q")
    assert digest(work) == before


def test_output_below_a_file_is_refused_before_any_work(work, no_work, capsys):
    out = work / "notes.txt" / "out"
    before = digest(work)
    err = refused(capsys, out, "reconstruct", work / "S", out, "-q")
    assert str(work / "notes.txt") in err
    assert digest(work) == before


def test_read_only_parent_is_refused_before_any_work(work, no_work, capsys, monkeypatch):
    """A parent folder that cannot be written (simulated: the tests may run as root, whom
    chmod does not stop) is named before the computation starts."""
    from acquisition import safety

    ro = work / "ro"
    ro.mkdir()
    monkeypatch.setattr(safety, "_writable", lambda p: Path(p) != ro)
    err = refused(capsys, ro, "reconstruct", work / "S", ro / "out", "-q")
    assert "not writable" in err


@pytest.mark.skipif(os.name != "posix" or os.geteuid() == 0, reason="root ignores permissions")
def test_read_only_parent_really(work, no_work, capsys):
    ro = work / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        refused(capsys, ro, "reconstruct", work / "S", ro / "out", "-q")
    finally:
        ro.chmod(0o755)


def test_rrd_inside_the_scan_is_refused(work, no_work, capsys):
    before = digest(work)
    refused(
        capsys,
        work / "S",
        "reconstruct",
        work / "S",
        work / "o",
        "--rrd",
        work / "S" / "rec.rrd",
        "-q",
    )
    assert digest(work) == before and not (work / "o").exists()


def test_overwrite_replaces_a_marked_reconstruction(reconstructed, scan_ps, tmp_path, capsys):
    out = tmp_path / "o"
    shutil.copytree(reconstructed, out)
    marker = json.loads((out / ".reliefscan-output.json").read_text())
    assert marker["kind"] == "reconstruction" and marker["software"]["name"] == "reliefscan"
    assert "reconstruct" in marker["command"] and marker["run_id"]
    rc, err = run(capsys, "reconstruct", scan_ps, out, "--model", "lambertian", "--overwrite", "-q")
    assert rc == 0, err
    assert (out / "result.json").is_file() and (out / ".reliefscan-output.json").is_file()


def test_overwrite_replaces_a_legacy_reconstruction_only_when_all_names_are_ours(
    reconstructed, scan_ps, tmp_path, capsys
):
    out = tmp_path / "o"
    shutil.copytree(reconstructed, out)
    (out / ".reliefscan-output.json").unlink()  # as written before the marker existed
    (out / "notes.txt").write_text("mine\n")
    before = digest(out)
    err = refused(
        capsys, out, "reconstruct", scan_ps, out, "--model", "lambertian", "--overwrite", "-q"
    )
    assert digest(out) == before and "not written by reliefscan" in err
    (out / "notes.txt").unlink()
    rc, err = run(capsys, "reconstruct", scan_ps, out, "--model", "lambertian", "--overwrite", "-q")
    assert rc == 0, err
    assert (out / ".reliefscan-output.json").is_file()


def test_scan_overwrite_refuses_a_folder_that_is_not_a_reliefscan_scan(work, no_work, capsys):
    other = work / "mine"
    (other / "frames").mkdir(parents=True)
    (other / "frames" / "precious.png").write_bytes(b"not ours")
    (other / "scan.json").write_text("{}")
    before = digest(work)
    refused(capsys, other, "scan", "--rig", SIM_RIG, other, "--overwrite", "-q")
    # a simulated scan is reliefscan's, but not a captured scan: kept as well
    refused(capsys, work / "SP", "scan", "--rig", SIM_RIG, work / "SP", "--overwrite", "-q")
    assert digest(work) == before


def test_scan_into_the_folder_holding_its_rig_file_is_refused(work, no_work, capsys):
    rig = work / "rig.toml"
    rig.write_text('[simulator]\ntarget = "flat"\npitch = 1.0\n')
    before = digest(work)
    refused(capsys, [work, rig], "scan", "--rig", rig, work, "-q")
    assert digest(work) == before


def test_calibrate_projector_onto_its_own_rig_file_is_refused(work, capsys):
    rig = work / "rig.toml"
    rig.write_text('[simulator]\ntarget = "flat"\npitch = 1.0\n')
    before = digest(work)
    refused(capsys, rig, "calibrate-projector", "--rig", rig, rig, "--overwrite", "-q")
    assert digest(work) == before


def test_scan_writes_its_marker_and_overwrite_then_replaces_it(tmp_path, capsys):
    out = tmp_path / "scan"
    rc, err = run(capsys, "scan", "--rig", SIM_RIG, out, "-q")
    assert rc == 0, err
    assert json.loads((out / ".reliefscan-output.json").read_text())["kind"] == "scan"
    rc, err = run(capsys, "scan", "--rig", SIM_RIG, out, "-q", "--overwrite")
    assert rc == 0, err


def test_calibrate_outputs_are_checked_before_any_work(work, no_work, capsys):
    before = digest(work)
    refused(capsys, work / "S", "calibrate", work / "S", work / "S" / "cal.json", "-q")
    refused(
        capsys, work / "S", "calibrate", work / "S", work / "S" / "scan.json", "--overwrite", "-q"
    )
    (work / "cal.json").mkdir()
    refused(capsys, work / "cal.json", "calibrate", work / "S", work / "cal.json", "-q")
    (work / "cal.json").rmdir()
    # an existing file that is not a calibration is not replaced by --overwrite
    err = refused(
        capsys, work / "notes.txt", "calibrate", work / "S", work / "notes.txt", "--overwrite", "-q"
    )
    assert "not a reliefscan calibration" in err
    # the rig-maps folder beside it: a foreign folder of that name is not replaced
    (work / "cal.maps").mkdir()
    (work / "cal.maps" / "mine.txt").write_text("mine\n")
    before = digest(work)
    refused(
        capsys,
        work / "cal.maps",
        "calibrate",
        work / "S",
        work / "cal.json",
        "--maps",
        "--overwrite",
        "-q",
    )
    assert digest(work) == before and not (work / "cal.json").exists()


def _fake_output(folder: Path) -> Path:
    """A minimal fused output folder (height.tif, result.json, maps) for render/export/evaluate."""
    from acquisition.export.outputs import write_height

    _, inside = sphere_normals()
    folder.mkdir(parents=True)
    h = np.where(inside, 1.0, 0.0).astype(np.float32)
    write_sphere_maps(folder, scan={"pixel_pitch_mm": 0.5})
    write_height(folder, "height.tif", h, 0.5)
    return folder


def test_render_and_export_never_write_over_the_maps_they_read(work, capsys):
    out = _fake_output(work / "O")
    (work / "m.ply").mkdir()
    before = digest(work)
    refused(capsys, out / "height.tif", "render", out, "-o", out / "height.tif", "-q")
    refused(capsys, out / "albedo.png", "render", out, "-o", out / "albedo.png", "-q")
    refused(capsys, out, "render", out, "-o", out, "-q")
    refused(capsys, out, "export", out, out, "-q")
    refused(capsys, work / "m.ply", "export", out, work / "m.ply", "-q")
    refused(capsys, work / "notes.txt", "export", out, work / "notes.txt" / "m.ply", "-q")
    assert digest(work) == before


def test_evaluate_report_may_not_touch_the_truth_or_the_maps(work, capsys):
    out = _fake_output(work / "O")
    truth = work / "S" / "truth"
    before = digest(work)
    refused(capsys, truth, "evaluate", out, truth, "--report", truth, "-q")
    refused(capsys, truth, "evaluate", out, truth, "--report", truth / "sub", "-q")
    refused(capsys, out, "evaluate", out, truth, "--report", out, "-q")
    refused(
        capsys, work / "notes.txt", "evaluate", out, truth, "--report", work / "notes.txt", "-q"
    )
    assert digest(work) == before


def test_paper_and_bench_outputs_are_checked_before_any_work(work, no_work, capsys, monkeypatch):
    monkeypatch.setattr(
        "acquisition.evaluation.paper.run_paper", lambda *a, **k: pytest.fail("work started")
    )
    (work / "d.json").mkdir()
    refused(capsys, work / "d.json", "paper", "--json", work / "d.json", "-q")
    refused(capsys, work / "notes.txt", "paper", "--markdown", work / "notes.txt" / "t.md", "-q")
    monkeypatch.setattr("kernels.runtime.init", lambda *a, **k: pytest.fail("work started"))
    refused(capsys, work / "d.json", "bench", "--quick", "--json", work / "d.json", "-q")
    mine = work / "mine"
    mine.mkdir()
    (mine / "data.csv").write_text("1\n")
    before = digest(work)
    refused(capsys, mine, "bench", "--quick", "--end-to-end", "--scan-dir", mine, "-q")
    assert digest(work) == before


# ---------------------------------------------------------------------------- 6. exit statuses


@pytest.mark.parametrize(
    "exc",
    [
        ValueError("x must be > 0"),
        RuntimeError("kernel failed"),
        KeyError("k"),
        ZeroDivisionError("float division by zero"),
    ],
)
def test_an_exception_from_inside_the_code_is_an_internal_error(work, capsys, monkeypatch, exc):
    """README: 1 = internal error.  A ValueError/RuntimeError from our own code is a bug, not
    bad input (today these exit 2, "bad input")."""

    def boom(*a, **k):
        raise exc

    monkeypatch.setattr("acquisition.scan.load_scan", boom)
    rc, err = run(capsys, "validate", work / "S")
    assert rc == 1, err
    assert err.startswith("reliefscan: internal error: " + type(exc).__name__), err
    assert "--debug" in err and err.count("\n") == 1


def test_a_missing_path_from_the_os_is_bad_input_naming_the_path(work, capsys, monkeypatch):
    def gone(*a, **k):
        raise FileNotFoundError(2, "No such file or directory", str(work / "gone.png"))

    monkeypatch.setattr("acquisition.scan.load_scan", gone)
    refused(capsys, work / "gone.png", "validate", work / "S")


@pytest.mark.parametrize(
    "argv, field",
    [
        (["simulate", "flat", "{w}/x", "--pitch", "0"], "--pitch"),
        (["simulate", "flat", "{w}/x", "--azimuths", "0"], "--azimuths"),
        (["simulate", "flat", "{w}/x", "--pitch", "-1"], "--pitch"),
        (["reconstruct", "{w}/S", "{w}/o", "--shadow-fraction", "2"], "--shadow-fraction"),
        (["reconstruct", "{w}/S", "{w}/o", "--flatfield-sigma", "nan"], "--flatfield-sigma"),
        (["render", "{w}/S", "--ambient", "5"], "--ambient"),
        (["render", "{w}/S", "--azimuth", "inf"], "--azimuth"),
        (["export", "{w}/S", "{w}/m.ply", "--step", "0"], "--step"),
    ],
)
def test_option_values_out_of_range_are_usage_errors(work, no_work, capsys, argv, field):
    """Refused by the parser (exit 2, naming the option), not by a ZeroDivisionError or a
    ValueError deep inside (exit 1 today for --pitch 0 and --azimuths 0)."""
    before = digest(work)
    with pytest.raises(SystemExit) as e:
        main([a.format(w=work) for a in argv])
    assert e.value.code == 2
    assert field in capsys.readouterr().err
    assert digest(work) == before and not (work / "x").exists()
