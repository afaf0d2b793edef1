"""``reliefscan`` command line: a thin layer over the acquisition/kernels API.

Each subcommand lives in its own module with a ``register(sub, common)`` function that adds
its parsers; :data:`COMMANDS` lists those modules in the order ``--help`` shows them, so a new
command module is registered by adding one line.  :func:`main` is the one entry point
(``reliefscan = scripts.cli:main``); every command runs under
:func:`scripts.cli_common.run_command`, the one error handler.

Exit status: 0 success, 2 bad input or usage (one-line reason on stderr),
1 unexpected internal error, 130 Ctrl-C.  ``--debug`` shows tracebacks.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from scripts import cli_common
from scripts.cli_common import EXIT_INPUT, EXIT_INTERNAL, EXIT_OK, run_command

__all__ = [
    "COMMANDS",
    "EXIT_INPUT",
    "EXIT_INTERNAL",
    "EXIT_OK",
    "build_parser",
    "main",
    "run_command",
]

COMMANDS = (
    "scripts.cli_simulate",  # simulate
    "scripts.cli_reconstruct",  # reconstruct, calibrate, photometric
    "scripts.cli_export",  # render, export
    "scripts.cli_evaluate",  # validate, evaluate, paper
    "scripts.cli_scan",  # scan, calibrate-projector
    "scripts.cli_devices",  # devices
    "scripts.cli_optics",  # calibrate-camera
    "scripts.bench",  # bench
    "scripts.cli_view",  # view
    "scripts.cli_batch",  # batch
    "scripts.cli_merge",  # merge, simulate-solid, render-mesh
)
"""The modules whose ``register(subparsers, common_parent)`` adds the subcommands, in order."""


def build_parser() -> argparse.ArgumentParser:
    """The ``reliefscan`` parser: every module of :data:`COMMANDS` registered on it."""
    from acquisition import __version__

    common = cli_common.common_parser()
    p = argparse.ArgumentParser(
        prog="reliefscan",
        description="Non-laser 3D relief scanner: photometric stereo + structured light "
        "(Hahn, Baldwin & Duncan, Applied Optics 2007).",
    )
    p.add_argument("--version", action="version", version=f"reliefscan {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in COMMANDS:
        importlib.import_module(name).register(sub, common)
    return p


def main(argv: list[str] | None = None) -> int:
    """Parse ``argv`` (default ``sys.argv[1:]``) and run the command; its exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    from acquisition import safety

    safety.set_command(sys.argv[1:] if argv is None else argv)
    return run_command(args)


if __name__ == "__main__":
    sys.exit(main())
