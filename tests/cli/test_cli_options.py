"""Command-line options that map onto the simulator and the rig calibration."""

import json

import pytest

from scripts.cli import main


@pytest.mark.slow
def test_simulate_shape_tablet_size_periods_and_calibrate_maps(tmp_path, capsys):
    scan = tmp_path / "s"
    assert (
        main(
            [
                "simulate",
                "tablet",
                str(scan),
                "--pitch",
                "0.25",
                "--shape",
                "72x100",
                "--tablet-size",
                "18x10",
                "--periods",
                "3",
                "--no-color",
                "-q",
            ]
        )
        == 0
    )
    m = json.loads((scan / "scan.json").read_text())
    assert (m["geometry"]["image_height"], m["geometry"]["image_width"]) == (72, 100)
    assert sorted({f["period_mm"] for f in m["frames"] if "period_mm" in f}) == [0.6, 1.2, 2.4]
    truth = json.loads((scan / "truth" / "result.json").read_text())
    assert truth["object"]["size_mm"] == [18.0, 10.0]

    cal = tmp_path / "rig.json"
    assert main(["calibrate", str(scan), str(cal), "--maps", "-q"]) == 0
    assert cal.is_file() and (tmp_path / "rig.maps").is_dir()
    out = tmp_path / "o"
    assert main(["reconstruct", str(scan), str(out), "--calibration", str(cal), "-q"]) == 0
    res = json.loads((out / "result.json").read_text())
    assert res["structured_light"]["calibration_source"] == "file+maps"


def test_simulate_rejects_a_bad_shape(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["simulate", "tablet", str(tmp_path / "bad"), "--shape", "72"])
    assert exc.value.code == 2 and "ROWSxCOLS" in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()
