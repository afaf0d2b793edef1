"""Collections at scale: reconstruct many scans on Dask distributed (``reliefscan batch``).

    from acquisition.batch import batch
    records = batch("collection.csv", "OUTROOT")             # embedded LocalCluster
    records = batch("collection.toml", "OUTROOT", client=c)  # your own dask Client

Each item (a scan of the collection, :mod:`.collection`) is reconstructed into
``OUTROOT/<object>/<face>/`` by one Dask task (:mod:`.worker`), its output written atomically;
an item is done when its ``result.json`` carries the input fingerprint and configuration hash
of this run (:mod:`.fingerprint`) and is then skipped (``force`` redoes it).  A bad scan fails
alone (its record holds the error and exit class); a task whose worker died is retried.
``OUTROOT/collection.json``, ``collection.csv`` and ``index.html`` report every item
(:mod:`.report`).  The engine and cluster sizing are in :mod:`.engine`.

Output safety (:mod:`acquisition.safety`): OUTROOT must not be, contain or lie inside an input
(a scan, the collection file, the calibration); it must be absent, empty or an OUTROOT of an
earlier batch (it holds the marker of kind ``collection``).  An item's OUT is replaced only when
it is a reconstruction reliefscan wrote.
"""

from __future__ import annotations

import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from .collection import Collection, CollectionError, Item, load_collection

__all__ = [
    "batch",
    "BatchOptions",
    "Collection",
    "CollectionError",
    "Item",
    "load_collection",
    "exit_status",
    "OUTROOT_KIND",
]

OUTROOT_KIND = "collection"
"""The marker kind of an OUTROOT."""


@dataclass
class BatchOptions:
    """Everything a batch run needs besides the collection and OUTROOT (see :func:`batch`)."""

    config: object = None
    calibration: Path | None = None
    allow_partial: bool = False
    max_memory: int | None = None
    force: bool = False
    retries: int = 2
    viewer: bool = False
    thumbnails: bool = True
    client: object = None
    scheduler: str | None = None
    scheduler_file: str | None = None
    workers: int | None = None
    dashboard_address: str | None = "127.0.0.1:0"
    connect_timeout: float = 30.0
    wait_for_workers: bool = True
    arch: str | None = None
    cache_dir: str | None = None
    command: str | None = None
    merge: bool = False
    """After the reconstructions, merge the faces of every object (:mod:`.merging`)."""
    merge_config: object = None
    """:class:`acquisition.merge.MergeConfig` of those merges (None: its defaults)."""
    config_hash: str = field(default="", init=False)
    merges: list = field(default_factory=list, init=False)
    """Filled by :func:`batch` with one record per merged object (:func:`.merging.merge_objects`)."""

    def __post_init__(self):
        from acquisition.reconstruction.pipeline import ReconstructConfig

        from .fingerprint import config_hash

        if self.config is None:
            self.config = ReconstructConfig()
        if self.calibration is not None:
            self.calibration = Path(os.path.abspath(self.calibration))
        if not (isinstance(self.retries, int) and self.retries >= 0):
            raise ValueError(f"retries {self.retries!r}: expected an integer >= 0")
        self.config_hash = config_hash(
            self.config.to_dict(), allow_partial=self.allow_partial, calibration=self.calibration
        )

    def task(self, scan: Path, out: Path, outroot: Path) -> dict:
        """The payload of one item's task (:func:`acquisition.batch.worker.run_item`)."""
        from .report import thumbnail_path

        thumb = thumbnail_path(outroot, out.parent.name, out.name) if self.thumbnails else None
        return {
            "scan": str(scan),
            "out": str(out),
            "config": self.config,
            "calibration": str(self.calibration) if self.calibration else None,
            "allow_partial": self.allow_partial,
            "max_memory": self.max_memory,
            "viewer": self.viewer,
            "config_hash": self.config_hash,
            "arch": self.arch,
            "cache_dir": self.cache_dir,
            "command": self.command,
            "thumbnail": str(thumb) if thumb else None,
        }


def _check_outroot(outroot: Path, collection: Collection, options: BatchOptions) -> None:
    """OUTROOT: not an input, and absent, empty or an earlier batch's (see the module notes)."""
    from acquisition import safety

    inputs = [
        safety.Input(
            collection.source,
            "collection " + ("folder" if collection.kind == "folder" else "file"),
            whole=collection.kind == "folder",
        )
    ]
    inputs += [safety.Input(it.scan, f"scan folder of {it.key}", whole=True) for it in collection]
    if options.calibration is not None:
        inputs += safety.calibration_inputs(options.calibration)
    safety.check_output(outroot, inputs, partial=False, allow_nonempty=True)
    if outroot.is_dir() and os.listdir(outroot):
        kind, _ = safety.folder_kind(outroot)
        if kind != OUTROOT_KIND:
            raise safety.OutputSafetyError(
                outroot,
                f"exists, is not empty and is not the output of an earlier reliefscan "
                f"batch (no {safety.MARKER_NAME} of kind {OUTROOT_KIND!r}"
                + (f"; it is a {kind} folder" if kind else "")
                + "): choose an empty or new OUTROOT",
            )


def exit_status(records, merges=()) -> int:
    """0 when every item succeeded (reconstructed now or already done) and every merge of
    ``merges`` (:attr:`BatchOptions.merges`) too; else 1 when an item failed for an internal
    reason (a bug, a worker lost more than ``retries`` times), else 2 (bad input: a corrupt
    scan, an unsafe output, not enough memory, an object whose faces could not be merged)."""
    failed = [r for r in records if r["status"] not in ("ok", "skipped")]
    if not failed:
        return 2 if any(m["status"] == "failed" for m in merges) else 0
    return 1 if any(r.get("exit_status") == 1 or r["status"] == "pending" for r in failed) else 2


def batch(
    collection,
    outroot,
    client=None,
    *,
    options: BatchOptions | None = None,
    progress: bool | None = None,
    log=None,
    **kwargs,
) -> list[dict]:
    """Reconstruct every item of a collection into ``OUTROOT/<object>/<face>/``.

    Parameters
    ----------
    collection : Collection or path
        A :class:`Collection` or a ``.csv`` / ``.toml`` file or folder (:func:`load_collection`).
    outroot : path
        The output root (created; see the module notes for what it may be).
    client : distributed.Client, optional
        Run on this client's cluster.  Default: ``scheduler`` / ``scheduler_file`` if given
        (an existing cluster), else an embedded LocalCluster sized from this machine.
    options : BatchOptions, optional
        All options at once; or give its fields as keyword arguments: ``config``
        (ReconstructConfig), ``calibration``, ``allow_partial``, ``max_memory``, ``force``,
        ``retries``, ``viewer``, ``thumbnails``, ``scheduler``, ``scheduler_file``,
        ``workers``, ``arch``, ``cache_dir``.
    progress : bool, optional
        A tqdm bar over the items on stderr (default: when stderr is a terminal).
    log : callable, optional
        Receives one-line messages (default: print to stderr).

    Returns
    -------
    list of dict
        One record per item, in collection order: ``object``, ``face``, ``scan``, ``out``,
        ``status`` (``ok``, ``skipped``, ``failed``, ``pending`` if interrupted), ``error``,
        ``exit_class`` (``input``, ``internal``, ``resources``, ``worker-lost``),
        ``exit_status``, ``attempts``, ``seconds``, ``figures`` (:func:`.report.figures`),
        ``result`` (the item's result.json), ``fingerprint``, ``host``, ``pid`` ...
        The same records (without ``result``) are in ``OUTROOT/collection.json``.
    """
    from acquisition import safety

    from .engine import plan_items, run_tasks
    from .report import figures, write_report

    if options is None:
        options = BatchOptions(client=client, **kwargs)
    elif client is not None or kwargs:
        raise TypeError("give either options= or client/keyword options, not both")
    log = log or (lambda s: print(s, file=sys.stderr, flush=True))
    if not isinstance(collection, Collection):
        collection = load_collection(collection)
    outroot = Path(os.path.abspath(outroot))
    _check_outroot(outroot, collection, options)
    outroot.mkdir(parents=True, exist_ok=True)
    if safety.read_marker(outroot) is None:
        safety.write_marker(outroot, OUTROOT_KIND, command=options.command)
    t0 = time.perf_counter()
    plan = plan_items(collection, outroot, options)
    bar = _bar(len(plan.records), progress)
    done = [r for r in plan.records if r["status"] in ("skipped", "failed")]
    bar.update(len(done))
    facts = {}
    try:
        facts = run_tasks(plan, options, log=log, on_record=lambda r: bar.update(1))
        if options.merge:
            from .merging import merge_objects

            base = collection.source if collection.kind == "folder" else collection.source.parent
            options.merges = merge_objects(
                plan.records,
                outroot,
                base,
                cfg_hash=options.config_hash,
                force=options.force,
                config=options.merge_config,
                log=log,
            )
    finally:
        bar.close()
        for rec in plan.records:
            if rec["status"] in ("ok", "skipped"):
                rec["figures"] = figures(rec.get("result"))
        counts = {
            s: sum(r["status"] == s for r in plan.records)
            for s in ("ok", "skipped", "failed", "pending", "queued")
        }
        counts["pending"] += counts.pop("queued")
        for rec in plan.records:
            if rec["status"] == "queued":
                rec["status"] = "pending"
        summary = {
            "collection": str(collection.source),
            "outroot": str(outroot),
            "items": len(plan.records),
            "counts": counts,
            "config_hash": options.config_hash,
            "calibration": str(options.calibration) if options.calibration else None,
            "cluster": facts.get("cluster"),
            "dashboard": facts.get("dashboard"),
            "seconds": time.perf_counter() - t0,
            "finished": time.strftime("%Y-%m-%d %H:%M:%S %Z"),
            "merges": options.merges if options.merge else None,
            "exit_status": exit_status(plan.records, options.merges),
        }
        write_report(outroot, plan.records, summary)
    return plan.records


def _bar(total: int, progress: bool | None):
    from tqdm import tqdm

    return tqdm(
        total=total,
        desc="batch",
        unit="item",
        file=sys.stderr,
        dynamic_ncols=True,
        disable=None if progress is None else not progress,
    )
