"""The reconstruction's stage contract: settings checked before any frame is read, and the
frames the stages declare (for the read-ahead) are exactly the frames they read."""

import pytest

from acquisition.errors import ReliefscanError
from acquisition.reconstruction import colour, photometric
from acquisition.reconstruction.colour import ColourConfig
from acquisition.reconstruction.fusion import FusionConfig
from acquisition.reconstruction.photometric import PhotometricConfig
from acquisition.reconstruction.pipeline import ReconstructConfig, reconstruct
from acquisition.reconstruction.structured_light import frame_groups
from acquisition.scan import load_scan
from acquisition.scan.reader import Scan


@pytest.fixture
def reads(monkeypatch):
    """The indices of every frame read (Scan.read), in any thread."""
    seen: list = []
    original = Scan.read

    def read(self, frame):
        seen.append(frame if isinstance(frame, int) else frame.index)
        return original(self, frame)

    monkeypatch.setattr(Scan, "read", read)
    return seen


@pytest.mark.parametrize(
    "config, field",
    [
        (ReconstructConfig(fusion=FusionConfig(method="jacobi")), "fusion.method 'jacobi'"),
        (
            ReconstructConfig(photometric=PhotometricConfig(ward_mode="local")),
            "photometric.ward_mode 'local'",
        ),
        (
            ReconstructConfig(photometric=PhotometricConfig(model="phong")),
            "photometric.model 'phong'",
        ),
        (ReconstructConfig(colour=ColourConfig(enabled="no")), "colour.enabled 'no'"),
    ],
)
def test_bad_mode_fails_before_any_frame_is_read(sims, reads, tmp_path, config, field):
    scan = sims.scan("flat", 0.5)
    with pytest.raises(ReliefscanError, match=field.replace(".", r"\.")):
        reconstruct(scan, tmp_path / "out", config)
    assert reads == []
    assert not (tmp_path / "out").exists()


def test_declared_frames_are_the_frames_read(sims, reads):
    scan = load_scan(sims.scan("flat", 0.5))
    reconstruct(scan, None)
    declared = photometric.frames(scan, read_fringe_means=False)  # shared with the SL stage
    declared += frame_groups(scan) + colour.frames(scan)
    declared_idx = [f.index for frames, _ in declared for f in frames]
    # the corrections read the dark and background frames themselves (the flat fields)
    own = [f.index for f in scan.frames if f.role == "dark" or f.role.startswith("background")]
    assert len(declared_idx) == len(set(declared_idx))
    assert set(declared_idx).isdisjoint(own)
    assert sorted(set(reads)) == sorted(set(declared_idx) | set(own))


def test_old_module_paths_are_gone_and_the_viewer_assets_resolve():
    """Every module has one path: the pre-refactor ones do not import (no shims), and the
    viewer package, which moved under export/, still finds its assets."""
    import importlib
    from importlib import resources

    for old in ("pipeline", "structured", "outputs", "viewer", "scanformat", "sequence"):
        with pytest.raises(ModuleNotFoundError):
            importlib.import_module(f"acquisition.{old}")
    assert resources.files("acquisition.export.viewer").joinpath("assets", "viewer.js").is_file()


def test_colour_disabled_reads_no_colour_frame(sims):
    scan = load_scan(sims.scan("flat", 0.5))
    assert scan.has("red") and colour.frames(scan)
    off = ColourConfig(enabled=False)
    assert colour.frames(scan, off) == []

    class NoReads:  # the stage must not ask the corrector for any frame
        def __getattr__(self, name):
            raise AssertionError(f"colour stage used the corrector ({name}) while disabled")

    assert colour.colour(scan, NoReads(), None, None, off) == (None, None)
    assert ReconstructConfig(colour=off).to_dict()["colour"] == {"enabled": False}
