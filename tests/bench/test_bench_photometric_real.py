"""bench --photometric-real: option parsing, the table, a missing folder (no timed run here)."""

from pathlib import Path

import pytest

from scripts.bench.photometric_real import PUBLISHED_DEG, format_table, run, verdict
from scripts.cli import build_parser


def test_option_parses_folder_and_objects(tmp_path):
    args = build_parser().parse_args(
        ["bench", "--photometric-real", str(tmp_path), "--photo-objects", "catPNG"]
    )
    assert args.photometric_real == Path(tmp_path) and args.photo_objects == "catPNG"
    args = build_parser().parse_args(["bench", "--photometric-real"])
    assert args.photometric_real is True


def test_table_shows_stages_cpu_and_published_means():
    stage = {"wall_s": 2.0, "cpu_s": 3.0, "cpu_percent": 150.0}
    row = {
        "object": "catPNG",
        "mean_deg": 4.996,
        "process": {"wall_s": 7.5, "cpu_percent": 180.0},
        "stages": {"load_photos": stage, "ward": stage},
        "published_deg": PUBLISHED_DEG["catPNG"],
    }
    table = format_table([row])
    assert "| catPNG | 5.00° | 7.50 s | 180 % |" in table
    assert "2.00 s / 150 %" in table and "| - |" in table  # lambertian, robust absent
    assert table.rstrip().endswith("8.41° / 6.16° / 6.12° |")


def test_missing_folder_is_a_clear_error(tmp_path):
    with pytest.raises(SystemExit, match="no DiLiGenT folder"):
        run(tmp_path / "nowhere", quiet=True)


def test_verdict_states_the_done_when_figures():
    rows = [
        {"object": "ballPNG", "mean_deg": 1.05, "process": {"wall_s": 7.2}},
        {"object": "catPNG", "mean_deg": 4.69, "process": {"wall_s": 9.5}},
    ]
    text = verdict(rows, (0.3, 0.2, 0.1))
    assert "done-when ballPNG: wall 7.20 s <= 8 s, mean error 1.05° <= 1.8°" in text
    assert "done-when catPNG: wall 9.50 s > 8 s, mean error 4.69° <= 5.0°" in text
    assert "load average" not in text
    assert "load average 15.7" in verdict(rows, (15.66, 15.2, 14.8))
