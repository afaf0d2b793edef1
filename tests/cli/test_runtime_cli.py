"""The Taichi runtime module and the command line's contract (help, exit codes)."""

import subprocess
import sys

import pytest

from acquisition.errors import ScanFormatError
from kernels import runtime
from scripts.cli import build_parser, main

COMMANDS = [
    "simulate",
    "scan",
    "reconstruct",
    "calibrate",
    "photometric",
    "render",
    "export",
    "validate",
    "evaluate",
]


def test_runtime_is_initialized_once_and_refuses_to_switch_arch():
    info = runtime.info()
    assert info is not None  # the session fixture initialized it
    assert runtime.ensure_initialized() is info
    assert runtime.init(info.arch) is info
    other = "vulkan" if info.arch != "vulkan" else "cpu"
    with pytest.raises(RuntimeError, match="already initialized"):
        runtime.init(other)


def test_runtime_rejects_unknown_arch():
    with pytest.raises(ValueError, match="unknown arch 'tpu'"):
        runtime.init("tpu")


def test_importing_the_packages_does_not_initialize_taichi():
    code = (
        "import kernels.lambertian, kernels.shadows, acquisition.reconstruction.pipeline, scripts.cli;"
        "from kernels import runtime; import sys; sys.exit(0 if runtime.info() is None else 3)"
    )
    assert subprocess.run([sys.executable, "-c", code]).returncode == 0


@pytest.mark.parametrize("command", COMMANDS)
def test_every_command_has_help(command, capsys):
    with pytest.raises(SystemExit) as e:
        main([command, "--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    assert "--arch" in out and "--debug" in out


def test_top_level_help_lists_commands():
    text = build_parser().format_help()
    for c in COMMANDS:
        assert c in text


def test_missing_scan_folder_is_a_one_line_error(tmp_path, capsys):
    assert main(["reconstruct", str(tmp_path / "nope"), str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("reliefscan: error:") and err.count("\n") == 1
    assert "nope" in err
    assert not (tmp_path / "out").exists()


def test_debug_shows_the_traceback(tmp_path):
    """--debug re-raises the bad-input error itself (the one the exit status 2 reports)."""
    with pytest.raises(ScanFormatError, match="nope"):
        main(["reconstruct", str(tmp_path / "nope"), str(tmp_path / "out"), "--debug"])
