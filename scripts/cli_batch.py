"""``reliefscan batch``: reconstruct a collection of scans on Dask (embedded or a cluster).

Wired into the ``reliefscan`` command line by ``scripts/cli.py`` calling :func:`register`;
also runs alone as ``python -m scripts.cli_batch``.

    reliefscan batch COLLECTION OUTROOT [reconstruct options] [--force] [--retries N]
                     [--workers N | --scheduler tcp://HOST:PORT | --scheduler-file FILE]
                     [--viewer] [--no-thumbnails]

The work is :func:`acquisition.batch.batch`; this module only maps options.  Exit status: 0
when every item succeeded (now or in an earlier run), 2 when an item failed on bad input (or
the collection itself is bad), 1 when an item failed for an internal reason (a bug, or its
worker died more than --retries times).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from scripts import cli_common

DESCRIPTION = (
    "Reconstruct every scan of a collection (a CSV or TOML file listing scans, or a "
    "folder of scan folders) into OUTROOT/<object>/<face>/ with the options of "
    "reconstruct, on an embedded local Dask cluster sized from this machine's cores "
    "and memory, or on an existing Dask cluster (--scheduler).  Items already done "
    "(same inputs and configuration) are skipped; a bad scan fails alone.  Writes "
    "OUTROOT/collection.json, collection.csv and index.html (a sortable page with a "
    "relit thumbnail per item)."
)


def register(subparsers, common_parent: argparse.ArgumentParser | None = None):
    """Add the ``batch`` subcommand to ``subparsers`` (``common_parent``: shared options)."""
    from scripts import cli_optics
    from scripts.cli_common import POSITIVE_INT, number, preflight_args
    from scripts.cli_reconstruct import reconstruction_args

    b = cli_common.add_command(
        subparsers,
        "batch",
        common_parent,
        cmd_batch,
        help="reconstruct a collection of scans (local or Dask cluster)",
        description=DESCRIPTION,
    )
    b.add_argument(
        "collection",
        type=Path,
        help="collection: a .csv or .toml file (columns/keys path, object, face, any "
        "metadata) or a folder of scan folders",
    )
    b.add_argument("outroot", type=Path, help="output root: OUTROOT/<object>/<face>/ per item")
    g = b.add_argument_group("reconstruction (as reconstruct)")
    reconstruction_args(
        g,
        calibration_help="one phase-to-height calibration (reliefscan calibrate) for every scan",
    )
    preflight_args(g)
    cli_optics.add_reconstruct_args(b)
    c = b.add_argument_group("batch")
    c.add_argument(
        "--force", action="store_true", help="reconstruct every item, also those already done"
    )
    c.add_argument(
        "--retries",
        type=number(int, low=0, what="an integer >= 0"),
        default=2,
        metavar="N",
        help="run an item again at most N times when its worker died (default 2)",
    )
    c.add_argument(
        "--workers",
        type=POSITIVE_INT,
        default=None,
        metavar="N",
        help="worker processes of the embedded cluster (default: from the cores and "
        "the memory, at the largest scan's memory estimate)",
    )
    c.add_argument(
        "--scheduler",
        default=None,
        metavar="tcp://HOST:PORT",
        help="submit to this running Dask scheduler (dask scheduler / dask worker, "
        "dask-jobqueue) instead of an embedded cluster",
    )
    c.add_argument(
        "--scheduler-file",
        default=None,
        metavar="FILE",
        help="the scheduler's address from its --scheduler-file",
    )
    c.add_argument(
        "--dashboard-address",
        default="127.0.0.1:0",
        metavar="HOST:PORT",
        help="the embedded cluster's dashboard (default a free port on 127.0.0.1)",
    )
    c.add_argument(
        "--viewer",
        action="store_true",
        help="also build each item's relighting viewer (OUT/viewer, reliefscan view)",
    )
    c.add_argument(
        "--no-thumbnails",
        action="store_true",
        help="no relit thumbnails in OUTROOT/thumbnails for the report page",
    )
    c.add_argument(
        "--merge",
        action="store_true",
        help="then merge the faces of every object into OUTROOT/<object>/merged.ply "
        "(reliefscan merge; each face's pose from its 'pose' field, or its face "
        "name when that is a pose name such as obverse or right-edge)",
    )
    return b


def cmd_batch(args) -> int:
    from acquisition.batch import BatchOptions, batch, exit_status
    from acquisition.errors import ReliefscanError

    if args.scheduler and args.scheduler_file:
        raise ReliefscanError("--scheduler and --scheduler-file: give one")
    if args.workers is not None and (args.scheduler or args.scheduler_file):
        raise ReliefscanError(
            "--workers sizes the embedded cluster; an existing cluster "
            "(--scheduler) has its own workers"
        )
    if args.calibration is not None and not args.calibration.is_file():
        raise FileNotFoundError(2, "no such calibration file", str(args.calibration))
    command = " ".join(["reliefscan", *sys.argv[1:]])
    from scripts.cli_reconstruct import reconstruct_config

    options = BatchOptions(
        config=reconstruct_config(args),
        calibration=args.calibration,
        allow_partial=args.allow_partial,
        max_memory=args.max_memory,
        force=args.force,
        retries=args.retries,
        viewer=args.viewer,
        thumbnails=not args.no_thumbnails,
        scheduler=args.scheduler,
        scheduler_file=args.scheduler_file,
        workers=args.workers,
        dashboard_address=args.dashboard_address,
        arch=args.arch,
        cache_dir=args.cache_dir,
        command=command,
        merge=args.merge,
    )
    say = cli_common.stderr_log(args.quiet)
    records = batch(
        args.collection,
        args.outroot,
        options=options,
        progress=None if not args.quiet else False,
        log=say,
    )
    for r in records:
        if r["status"] not in ("ok", "skipped"):
            print(
                f"reliefscan: {r['key']}: {r['status']}"
                + (f" [{r['exit_class']}] {r['error']}" if r.get("error") else ""),
                file=sys.stderr,
            )
    for m in options.merges:
        if m["status"] == "failed":
            print(f"reliefscan: {m['object']}: merge failed: {m['error']}", file=sys.stderr)
    if not args.quiet:
        n = {
            s: sum(r["status"] == s for r in records)
            for s in ("ok", "skipped", "failed", "pending")
        }
        print(
            f"{len(records)} items: {n['ok']} reconstructed, {n['skipped']} already done, "
            f"{n['failed']} failed"
            + (f", {n['pending']} not run" if n["pending"] else "")
            + f"; report {Path(args.outroot) / 'index.html'}"
        )
    return exit_status(records, options.merges)


if __name__ == "__main__":  # pragma: no cover
    from scripts.cli import main

    sys.exit(main(["batch", *sys.argv[1:]]))
