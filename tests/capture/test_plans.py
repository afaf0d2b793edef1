"""Scan plans (built-in, fields, TOML, errors), ``reliefscan scan``'s command line and the
scripted sessions (split from ``test_sequence.py``, which keeps the capture sequence and the
interrupted-and-resumed scans)."""

import json
from pathlib import Path

import numpy as np
import pytest

from acquisition.capture.plan import BUILTIN_PLAN, Plan, PlanError, load_plan, resolve_plan
from acquisition.capture.rig import open_rig
from acquisition.capture.sequence import build_sequence
from acquisition.scan import PARTIAL_NAME, load_scan
from scripts import cli_scan

from .test_sequence import SPEC, TOTAL, _scan

# ----------------------------------------------------------------------------- plans


def test_builtin_plan_is_the_papers_scan():
    rig = open_rig("sim:flat,pitch=0.5", open_devices=False)
    rig.default_plan = None  # a rig without plan defaults: the built-in plan
    plan = resolve_plan(None, rig)
    assert plan.periods_mm == (4.8, 2.4, 1.2, 0.6) and plan.phase_step_deg == 90.0
    assert plan.azimuths_deg == tuple(float(a) for a in range(0, 360, 30))
    seq = build_sequence(plan)
    assert len(seq) == 16 + 12 * (4 + 16) + 12 * (4 + 16 + 16)
    assert [c.index for c in seq] == list(range(len(seq)))
    roles = [c.role for c in seq]
    assert roles[:17] == ["dark"] * 16 + ["white"]
    assert roles[17:20] == ["red", "green", "blue"]
    first_fringes = [(c.period_mm, c.step_index) for c in seq[20:36]]
    assert first_fringes == [(p, k) for p in (4.8, 2.4, 1.2, 0.6) for k in range(4)]
    assert seq[21].pattern.phase_rad == pytest.approx(np.pi / 2)
    # "scene" order: background at every azimuth, then the calibration plate: 3 scene changes
    scenes = [c.scene for c in seq]
    changes = [b for a, b in zip(scenes, scenes[1:]) if a != b]
    assert changes == ["background", "calibration"]
    assert roles[-1] == "calibration_fringe" and seq[-1].azimuth_deg == 330.0


def test_azimuth_order_alternates_background_and_plate():
    rig = open_rig(SPEC, open_devices=False)
    seq = build_sequence(resolve_plan(None, rig))
    scenes = [c.scene for c in seq if c.scene != "object"]
    assert scenes == (["background"] * 9 + ["calibration"] * 8) * 4
    assert len(seq) == TOTAL


def test_plan_fields_override_the_rigs_defaults():
    rig = open_rig(SPEC, open_devices=False)
    p = resolve_plan(Plan(n_azimuths=3, colors=True, finest_period_mm=1.0, n_periods=3), rig)
    assert p.azimuths_deg == (0.0, 120.0, 240.0) and p.periods_mm == (4.0, 2.0, 1.0)
    assert p.colors and p.n_dark == 4  # the rest from the rig's plan
    assert resolve_plan(Plan(periods_mm=()), rig).periods_mm == ()


def test_plan_with_six_phase_steps(tmp_path):
    rig = open_rig(SPEC, open_devices=False)
    p = resolve_plan(Plan(steps=6), rig)
    assert p.steps == 6 and p.nominal_step_deg == pytest.approx(60.0) == p.phase_step_deg
    seq = build_sequence(p)
    fr = [c for c in seq if c.role == "fringe" and c.azimuth_deg == p.azimuths_deg[0]]
    assert [(c.period_mm, c.step_index) for c in fr] == [
        (q, k) for q in p.periods_mm for k in range(6)
    ]
    assert fr[1].pattern.phase_rad == pytest.approx(np.pi / 3)
    # a nominal step the plan sets is kept
    assert resolve_plan(Plan(steps=5, nominal_step_deg=72.0), rig).nominal_step_deg == 72.0
    r = _scan(tmp_path / "scan", plan=Plan(steps=3))
    scan = load_scan(tmp_path / "scan")
    assert scan.phase_steps("reference_fringe") == 3 and r.total == 4 + 4 * (1 + 6) + 4 * 13


def test_plan_toml(tmp_path):
    path = tmp_path / "plan.toml"
    path.write_text(
        "azimuths_deg = [0, 90, 180, 270]\nperiods_mm = [2.4, 1.2]\n"
        'averaging = 2\ncalibration_order = "azimuth"\n'
        '[exposure_ms]\nwhite = 20\ndefault = 10\n[metadata]\nobject = "YBC 1"\n'
    )
    plan = load_plan(path)
    assert plan.azimuths_deg == (0, 90, 180, 270) and plan.periods_mm == (2.4, 1.2)
    assert plan.exposure_ms == {"white": 20.0, "default": 10.0}
    assert plan.metadata == {"object": "YBC 1"} and plan.averaging == 2
    assert Plan.from_dict(plan.to_dict()) == Plan(**{**plan.__dict__, "metadata": None})


@pytest.mark.parametrize(
    "text, message",
    [
        ("n_drak = 3", "did you mean 'n_dark'"),
        ("steps = 2", "expected 3 to 32 phase steps"),
        ("azimuths_deg = [0, 90]", "at least 3"),
        ("azimuths_deg = [0, 90, 180]\nn_azimuths = 4", "not both"),
        ("periods_mm = [1.2, 1.2]", "appears twice"),
        ('calibration_order = "random"', "calibration_order"),
        ("[exposure_ms]\nultraviolet = 3", "unknown light"),
        ("colors = 1", "colors"),
        ("n_dark = ", "invalid TOML"),
    ],
)
def test_plan_errors_are_clear(tmp_path, text, message):
    path = tmp_path / "plan.toml"
    path.write_text(text + "\n")
    exc = pytest.raises(PlanError, load_plan, path).value
    assert message in str(exc) and str(path) in str(exc)


# ----------------------------------------------------------------------------- the command line


def test_scan_subcommand_registers_on_a_parser(capsys):
    import argparse

    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--arch", default=None)
    common.add_argument("-q", "--quiet", action="store_true")
    p = argparse.ArgumentParser(prog="reliefscan")
    sub = p.add_subparsers(dest="command", required=True)
    cli_scan.register(sub, common)
    args = p.parse_args(["scan", "--rig", "sim:flat", "out", "--resume", "--plan", "p.toml"])
    assert args.func is cli_scan.cmd_scan and args.resume and args.plan == Path("p.toml")
    with pytest.raises(SystemExit):
        p.parse_args(["scan", "--help"])
    out = capsys.readouterr().out
    for opt in ("--rig", "--resume", "--plan", "--overwrite", "--arch"):
        assert opt in out


def test_cli_errors_are_one_line(tmp_path, capsys):
    out = tmp_path / "scan"
    assert cli_scan.main(["--rig", SPEC, str(out), "--resume", "--overwrite"]) == 2
    assert cli_scan.main(["--rig", "sim:moon", str(out)]) == 2
    (out / "frames").mkdir(parents=True)
    (out / PARTIAL_NAME).write_text(json.dumps({"frames": []}))
    assert cli_scan.main(["--rig", SPEC, str(out), "-q"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 3 and all(e.startswith("reliefscan: error:") for e in err)
    assert "exclude" in err[0] and "moon" in err[1] and "--resume" in err[2]


def test_cli_plan_file_and_overwrite(tmp_path):
    plan = tmp_path / "plan.toml"
    plan.write_text("n_dark = 2\nperiods_mm = []\n")
    out = tmp_path / "scan"
    args = ["--rig", SPEC, str(out), "--plan", str(plan), "-q", "--object", "YBC 7"]
    assert cli_scan.main(args) == 0
    scan = load_scan(out)
    assert len(scan.frames) == 2 + 4 + 4 and not scan.has("fringe")
    assert scan.metadata["object"] == "YBC 7"
    assert cli_scan.main(args) == 2  # complete scan there
    assert cli_scan.main(args + ["--resume"]) == 0  # nothing to do
    assert cli_scan.main(["--rig", SPEC, str(out), "-q", "--overwrite"]) == 0
    assert len(load_scan(out).frames) == TOTAL


# ----------------------------------------------------------------------------- scripted sessions


@pytest.mark.slow
def test_scan_objects_scans_and_reconstructs_each(tmp_path):
    from scripts.scan_objects import scan_objects

    frames, stages = [], []
    spec = "sim:{name},pitch=0.5,no_color,azimuths=4,dark=4,no_fringes"
    summaries = scan_objects(
        spec,
        ["flat", "mouseball"],
        tmp_path,
        frame_progress=lambda *a: frames.append(a[:3]),
        object_progress=lambda *a: stages.append(a[2:]),
    )
    assert [s["name"] for s in summaries] == ["flat", "mouseball"]
    for name in ("flat", "mouseball"):
        assert load_scan(tmp_path / name / "scan").metadata["object"] == name
        assert (tmp_path / name / "reconstruction" / "result.json").exists()
    assert ("flat", "reconstruct") in stages and stages[-1] == ("mouseball", "done")
    assert frames[-1] == ("mouseball", 4 + 8, 4 + 8)
    again = scan_objects(spec, ["flat", "mouseball"], tmp_path)
    assert all(s["skipped"] for s in again)


def test_builtin_plan_constant_is_complete():
    # every field but the alternatives and optional settings has a built-in default
    unset = {k for k, v in BUILTIN_PLAN.__dict__.items() if v is None}
    assert unset == {
        "azimuths_deg",
        "n_azimuths",
        "periods_mm",
        "phase_step_deg",
        "gain",
        "elevation_mm",
        "projector_calibration",
    }
