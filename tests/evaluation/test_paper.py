"""``reliefscan paper``: the paper's figures beside ours, on a coarse simulated rig (fast)."""

import json
import math

import pytest

from acquisition.evaluation.paper import ROWS, markdown_table, run_paper
from scripts.cli import main


@pytest.fixture(scope="module")
def coarse(tmp_path_factory):
    work = tmp_path_factory.mktemp("paper")
    return run_paper(work, targets=("mouseball", "flat"), pitch_mm=0.25), work


@pytest.mark.slow
def test_rows_are_the_evaluations_figures(coarse):
    report, work = coarse
    rows = {r["quantity"]: r for r in report["rows"]}
    assert {r["target"] for r in report["rows"]} == {"mouseball", "flat"}
    assert len(rows) == sum(r.target in ("mouseball", "flat") for r in ROWS)
    sph = report["evaluations"]["mouseball"]["sphere"]
    assert rows["structured light mean absolute height deviation"]["ours"] == pytest.approx(
        1000 * sph["structured_light"]["deviation"]["mean_abs_mm"]
    )
    assert rows["final normals angular error std"]["ours"] == pytest.approx(
        sph["normals_top_half"]["normals_deg"]["std"]
    )
    blk = report["evaluations"]["flat"]["block"]
    assert rows["final surface height std over 2 × 2 mm"]["ours"] == pytest.approx(
        1000 * blk["final"]["std_mm"]
    )
    # the verdict follows the comparison, for every row with a published number
    for r in report["rows"]:
        if r["paper"] is not None:
            assert r["at_least_as_good"] is not None
            if "share within" in r["quantity"]:
                assert r["at_least_as_good"] == (r["ours"] >= r["paper"])
            elif r["unit"] in ("µm", "°"):
                assert r["at_least_as_good"] == (r["ours"] <= r["paper"])
    # the outputs stay in the work dir, with their evaluation files
    assert (work / "mouseball" / "out" / "evaluation" / "evaluation.json").is_file()


@pytest.mark.slow
def test_markdown_table_says_when_the_rig_is_not_the_papers(coarse):
    report, _ = coarse
    md = markdown_table(report)
    assert "NOT the paper's 26.8 µm" in md
    lines = [ln for ln in md.splitlines() if ln.startswith("| ")]
    assert len(lines) == 1 + len(report["rows"])
    for ln in lines:
        assert ln.count("|") == 6  # five columns: no stray pipes inside a cell


@pytest.mark.slow
def test_paper_cli_json_and_errors(tmp_path, capsys):
    assert (
        main(
            [
                "paper",
                "--targets",
                "flat",
                "--pitch",
                "0.25",
                "--work-dir",
                str(tmp_path / "w"),
                "--json",
                str(tmp_path / "p.json"),
                "--markdown",
                str(tmp_path / "p.md"),
                "-q",
            ]
        )
        == 0
    )
    out = capsys.readouterr().out
    assert "| flat |" in out
    rep = json.loads((tmp_path / "p.json").read_text())
    assert rep["settings"]["pixel_pitch_mm"] == 0.25 and not rep["settings"]["paper_pitch"]
    assert all(math.isfinite(r["ours"]) for r in rep["rows"])
    assert (tmp_path / "p.md").read_text().strip() == out.strip()
    assert main(["paper", "--targets", "teapot", "-q"]) == 2
    assert "teapot" in capsys.readouterr().err
