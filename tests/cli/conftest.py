"""Fixtures of the hostile-input tests (issue 14): tiny simulated scans built once for the package,
a fresh copy of them per case, and the guard that refusals come before any work."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from scripts.cli import main

from ._hostile_helpers import make_photos


@pytest.fixture(scope="package")
def base(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("hostile")


@pytest.fixture(scope="package")
def scan_fringes(base) -> Path:
    """A tiny simulated mouseball scan with fringes and calibration frames (built once)."""
    from acquisition.simulator import quick_config, simulate

    return simulate(
        base / "pristine" / "scan_fringes",
        quick_config(
            "mouseball", 0.5, n_azimuths=4, color=False, image_shape=(48, 48), n_periods=2, n_dark=2
        ),
        frame_format="png",
    )  # the hostile tests damage PNG frames (TIFF: test_tiff_map)


@pytest.fixture(scope="package")
def scan_ps(base) -> Path:
    """A tiny photometric-only scan (no fringes, no colour)."""
    from acquisition.simulator import quick_config, simulate

    return simulate(
        base / "pristine" / "scan_ps",
        quick_config(
            "mouseball",
            0.5,
            n_azimuths=4,
            color=False,
            fringes=False,
            image_shape=(48, 48),
            n_dark=2,
        ),
        frame_format="png",
    )


@pytest.fixture
def no_work(monkeypatch):
    """Refusals must come before any work: starting the compute runtime fails the case."""

    def started(*a, **k):
        raise AssertionError("the command started working before refusing")

    monkeypatch.setattr("scripts.cli_common.init_runtime", started)


@pytest.fixture
def work(tmp_path, scan_fringes, scan_ps):
    """A fresh copy of the scans (cases may try to destroy them) and a photo folder, with a
    sibling file that must survive too."""
    w = tmp_path / "w"
    w.mkdir()
    shutil.copytree(scan_fringes, w / "S")
    shutil.copytree(scan_ps, w / "SP")
    make_photos(w / "P")
    make_photos(w / "LP", lp=True)
    (w / "notes.txt").write_text("a sibling file of the scans that must survive\n")
    return w


@pytest.fixture(scope="package")
def reconstructed(base, scan_ps) -> Path:
    """One photometric-only reconstruction (Lambertian, the fastest), through the CLI."""
    out = base / "pristine" / "out_ps"
    assert main(["reconstruct", str(scan_ps), str(out), "--model", "lambertian", "-q"]) == 0
    return out
