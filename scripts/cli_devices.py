"""``reliefscan devices``: list the cameras, serial ports and displays attached.

Wired into the ``reliefscan`` command line by ``scripts/cli.py`` calling :func:`register`.

    reliefscan devices [--json] [--only genicam,opencv,serial,displays] [--probe]
"""

from __future__ import annotations

import argparse
import json

from scripts import cli_common
from scripts.cli_common import EXIT_OK

DESCRIPTION = (
    "List what a rig file can name: GenICam cameras (GigE Vision, USB3 Vision; "
    "through Aravis), OpenCV cameras, serial ports with their USB ids, and the "
    "displays the projector window can open on.  Finding GigE Vision cameras "
    "broadcasts a discovery request on the network interfaces and takes about a "
    "second."
)


def register(subparsers, common_parent: argparse.ArgumentParser | None = None):
    """Add the ``devices`` subcommand to ``subparsers``."""
    d = cli_common.add_command(
        subparsers,
        "devices",
        common_parent,
        cmd_devices,
        help="list attached cameras, serial ports and displays (for writing a rig file)",
        description=DESCRIPTION,
    )
    d.add_argument("--json", action="store_true", help="print the report as JSON")
    d.add_argument(
        "--only",
        default=None,
        metavar="KINDS",
        help="comma-separated subset of genicam,opencv,serial,displays",
    )
    d.add_argument(
        "--probe",
        action="store_true",
        help="open each OpenCV camera to read its frame size (and, where there is "
        "no /sys/class/video4linux, try camera indices 0-3)",
    )
    return d


def cmd_devices(args) -> int:
    from acquisition.devices.discovery import KINDS, discover, format_report

    kinds = KINDS if not args.only else tuple(k.strip() for k in args.only.split(",") if k.strip())
    report = discover(kinds, probe=args.probe)
    print(json.dumps(report, indent=2) if args.json else format_report(report))
    return EXIT_OK
