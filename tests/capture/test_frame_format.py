"""Frame files of an acquisition (issue 20): uncompressed TIFF by default, PNG on request, and
a resumed scan goes on in the kind it began with."""

import pytest

from acquisition.capture.rig import open_rig
from acquisition.capture.run import ScanInterrupted, run_scan
from acquisition.devices import DeviceTimeout
from acquisition.scan import load_scan
from scripts.cli import main

from .test_sequence import META, SPEC, TOTAL, _faulty_camera


def test_a_png_scan_resumes_as_png_and_the_default_is_tiff(tmp_path):
    out = tmp_path / "scan"
    with open_rig(SPEC) as rig:
        _faulty_camera(rig, 20, DeviceTimeout("simulated camera", "no frame", port="cam0"))
        with pytest.raises(ScanInterrupted):
            run_scan(rig, None, out, metadata=META, frame_format="png", fsync=False)
    with open_rig(SPEC) as rig:  # no frame_format: the kind of the frames already captured
        r = run_scan(rig, None, out, resume=True, fsync=False)
    assert r.restored == 19 and r.total == TOTAL
    scan = load_scan(out)
    assert all(f.file.endswith(".png") for f in scan.frames)
    with open_rig(SPEC) as rig:
        run_scan(rig, None, tmp_path / "tif", metadata=META, fsync=False)
    assert all(f.file.endswith(".tif") for f in load_scan(tmp_path / "tif").frames)


def test_simulate_command_writes_the_frame_format_asked_for(tmp_path):
    for fmt, ext in (("png", ".png"), (None, ".tif")):
        s = tmp_path / f"s_{fmt}"
        args = [
            "simulate",
            "flat",
            str(s),
            "--pitch",
            "1.0",
            "--azimuths",
            "3",
            "--no-fringes",
            "--no-color",
            "-q",
        ] + (["--frame-format", fmt] if fmt else [])
        assert main(args) == 0
        assert {f.file[-4:] for f in load_scan(s).frames} == {ext}
