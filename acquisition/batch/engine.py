"""The batch engine: plan a collection, run its items on Dask distributed, collect the records.

* **Plan** (in the calling process): every item's scan is loaded (manifest and frame headers;
  an invalid or missing scan becomes a failed item here), its output checked against the
  output-safety rules, its input fingerprint computed and compared with ``OUT/result.json``
  (:func:`~acquisition.batch.fingerprint.done_state`): done items are skipped (unless
  ``force``; an old result that a killed worker left moved aside beside one is removed),
  the rest get their memory estimate
  (:func:`acquisition.reconstruction.preflight.reconstruct_memory_bytes`).
* **Cluster**: a given ``client``; or ``scheduler`` (``tcp://HOST:PORT``) / ``scheduler_file``
  (an existing cluster: ``dask scheduler`` + ``dask worker``, dask-jobqueue); or an embedded
  :class:`distributed.LocalCluster` of worker *processes* (one thread each: a reconstruction
  uses every core through Taichi, and processes keep Taichi's state apart), as many as the cores
  allow and as the memory allows at the largest item's estimate (:func:`local_cluster_size`).
  Every local worker declares the resource ``memory`` (its share of the available memory, in
  bytes) and every task requests its item's estimate, so the scheduler never runs more items
  on a worker than fit; external workers declare it with ``dask worker --resources memory=BYTES``.
* **Run**: one task per item (:func:`acquisition.batch.worker.run_item`, never raising); a task
  whose worker died (``KilledWorker``) is submitted again, at most ``retries`` times (the
  embedded scheduler is configured to give up on the first death, so ``retries`` is exact;
  an external scheduler first applies its own ``distributed.scheduler.allowed-failures``).
"""

from __future__ import annotations

import os
import sys
from contextlib import ExitStack
from dataclasses import dataclass, field
from pathlib import Path

__all__ = ["Plan", "plan_items", "local_cluster_size", "run_tasks", "WORKER_OVERHEAD_BYTES"]

WORKER_OVERHEAD_BYTES = 150 << 20
"""A Dask worker process's own memory beyond the reconstruction (its event loop, the
scheduler's messages): added to the largest estimate when sizing the local cluster."""


@dataclass
class Plan:
    """The records of every item (in collection order) and the tasks still to run."""

    records: list = field(default_factory=list)
    tasks: dict = field(default_factory=dict)  # record index -> task dict
    estimates: dict = field(default_factory=dict)  # record index -> bytes


def _base_record(item, out: Path, outroot: Path) -> dict:
    return {
        "object": item.object,
        "face": item.face,
        "key": item.key,
        "scan": str(item.scan),
        "out": str(out),
        "out_rel": os.path.relpath(out, outroot),
        "metadata": item.metadata,
        "source": item.source,
        "status": "pending",
        "error": None,
        "exit_class": None,
        "exit_status": None,
        "attempts": 0,
        "seconds": None,
        "warnings": [],
    }


def plan_items(collection, outroot: Path, options) -> Plan:
    """Load, check, fingerprint and estimate every item (see the module notes)."""
    from acquisition import safety
    from acquisition.reconstruction.preflight import reconstruct_memory_bytes
    from acquisition.scan import load_scan

    from .fingerprint import done_state, folder_fingerprint, scan_fingerprint
    from .worker import error_text, exit_class_of, remove_set_aside

    plan = Plan()
    previous = _previous_records(outroot)
    cal_inputs = safety.calibration_inputs(options.calibration) if options.calibration else []
    for item in collection:
        out = outroot / item.object / item.face
        rec = _base_record(item, out, outroot)
        rec["config_hash"] = options.config_hash
        plan.records.append(rec)
        i = len(plan.records) - 1
        try:
            try:
                scan = load_scan(item.scan)
            except Exception:
                rec["fingerprint"] = folder_fingerprint(item.scan)
                if _failed_before(previous.get(item.key), rec, options):
                    continue
                raise
            fp = scan_fingerprint(scan)
            rec["fingerprint"] = fp
            if _failed_before(previous.get(item.key), rec, options):
                continue
            state, result = done_state(out, fp, options.config_hash)
            if state == "done" and not options.force:
                rec.update(status="skipped", result=result, exit_status=0)
                remove_set_aside(out, outroot)  # left by a worker killed in replace_folder
                continue
            rec["previous"] = state
            safety.check_output(
                out,
                safety.scan_inputs(scan) + cal_inputs,
                kinds=("reconstruction",),
                overwrite=True,
            )
            est = reconstruct_memory_bytes(scan)
            rec["memory_estimate_bytes"] = est
            if options.max_memory is not None and est > options.max_memory:
                from acquisition.reconstruction.preflight import PreflightError, format_bytes

                raise PreflightError(
                    f"{item.scan}: needs about {format_bytes(est)} of memory, more than "
                    f"--max-memory {format_bytes(options.max_memory)}"
                )
        except Exception as e:  # noqa: BLE001 - a bad item is recorded, the rest go on
            cls, code = exit_class_of(e)
            rec.update(status="failed", error=error_text(e), exit_class=cls, exit_status=code)
            continue
        plan.estimates[i] = est
        plan.tasks[i] = options.task(item.scan, out, outroot)
    return plan


def _previous_records(outroot: Path) -> dict:
    """The records of the last run's OUTROOT/collection.json by item key ({} if none)."""
    import json

    try:
        doc = json.loads((outroot / "collection.json").read_text(encoding="utf-8"))
        return {r["key"]: r for r in doc.get("items", ()) if isinstance(r, dict) and "key" in r}
    except (OSError, ValueError, AttributeError, TypeError, KeyError):
        return {}


def _failed_before(prev: dict | None, rec: dict, options) -> bool:
    """Copy the earlier failure into ``rec`` (and return True) when the item failed on bad
    input before with the same fingerprint and configuration: running it again would fail
    again.  Failures of other classes (internal, worker lost, resources) are retried."""
    if (
        options.force
        or not prev
        or prev.get("status") != "failed"
        or prev.get("exit_class") != "input"
        or rec.get("fingerprint") is None
        or prev.get("fingerprint") != rec["fingerprint"]
        or prev.get("config_hash") != options.config_hash
    ):
        return False
    rec.update(
        status="failed",
        error=prev.get("error"),
        exit_class="input",
        exit_status=prev.get("exit_status", 2),
        seconds=prev.get("seconds"),
        previous="failed (unchanged since; not run again: fix the scan or use --force)",
    )
    return True


def local_cluster_size(
    estimates, cores: int | None = None, available: int | None = None, workers: int | None = None
) -> tuple[int, int]:
    """(number of workers, memory resource per worker in bytes) of the embedded cluster.

    As many workers as cores and pending items, fewer when ``workers × (largest estimate +
    WORKER_OVERHEAD_BYTES)`` would exceed the available memory (``MemAvailable``); at least
    one.  ``workers`` overrides the count.  Every worker declares an equal share of the
    available memory (less its overhead) as its ``memory`` resource.
    """
    from acquisition.reconstruction.preflight import available_memory_bytes

    if cores is None:
        try:
            cores = len(os.sched_getaffinity(0))
        except AttributeError:
            cores = os.cpu_count() or 1
    if available is None:
        available = available_memory_bytes() or (8 << 30)
    need = max(estimates, default=0) + WORKER_OVERHEAD_BYTES
    if workers is None:
        workers = max(1, min(cores, max(1, len(estimates)), available // need))
    share = max(available // workers - WORKER_OVERHEAD_BYTES, max(estimates, default=1))
    return int(workers), int(share)


def _connect(stack: ExitStack, options, estimates, log):
    """A Client: the given one, one to an existing scheduler, or to a new LocalCluster."""
    import dask
    from distributed import Client, LocalCluster

    if options.client is not None:
        return options.client, "given client"
    if options.scheduler or options.scheduler_file:
        from acquisition.errors import ReliefscanError

        where = options.scheduler or f"the scheduler file {options.scheduler_file}"
        try:
            client = stack.enter_context(
                Client(
                    address=options.scheduler,
                    scheduler_file=options.scheduler_file,
                    timeout=options.connect_timeout,
                )
            )
        except (OSError, ValueError, TimeoutError) as e:
            raise ReliefscanError(
                f"cannot reach the Dask scheduler at {where} within "
                f"{options.connect_timeout:g} s: {' '.join(str(e).split())}"
            ) from None
        if options.wait_for_workers:
            try:
                client.wait_for_workers(1, timeout=options.connect_timeout)
            except (TimeoutError, OSError) as e:
                raise ReliefscanError(
                    f"no Dask worker joined the scheduler at {where} within "
                    f"{options.connect_timeout:g} s ({type(e).__name__})"
                ) from None
        return client, f"scheduler {client.scheduler.address}"
    n, share = local_cluster_size(list(estimates.values()), workers=options.workers)
    # the scheduler runs in this process: give up on a task at the first worker death, so
    # that our own resubmission (at most --retries) is the only retry
    stack.enter_context(dask.config.set({"distributed.scheduler.allowed-failures": 0}))
    cluster = stack.enter_context(
        LocalCluster(
            n_workers=n,
            threads_per_worker=1,
            processes=True,
            host="127.0.0.1",
            dashboard_address=options.dashboard_address,
            memory_limit=0,
            resources={"memory": share},
            silence_logs=50,
        )
    )
    client = stack.enter_context(Client(cluster))
    from acquisition.reconstruction.preflight import format_bytes

    return client, f"local cluster: {n} worker process(es), {format_bytes(share)} each"


def _worker_memory(client) -> list[float] | None:
    """The ``memory`` resource of every worker, or None when none declares one."""
    info = (
        client.scheduler_info(n_workers=-1) if _takes_n_workers(client) else client.scheduler_info()
    )
    mem = [w.get("resources", {}).get("memory") for w in info.get("workers", {}).values()]
    mem = [m for m in mem if m is not None]
    return mem or None


def _takes_n_workers(client) -> bool:
    import inspect

    try:
        return "n_workers" in inspect.signature(client.scheduler_info).parameters
    except (TypeError, ValueError):
        return False


def _dashboard(client) -> str | None:
    try:
        link = client.dashboard_link
    except Exception:  # noqa: BLE001 - no dashboard (bokeh missing)
        return None
    return link or None


def run_tasks(plan: Plan, options, log=None, on_record=None) -> dict:
    """Run the plan's tasks on a cluster; fills ``plan.records`` in place.

    Returns the run's facts (cluster description, dashboard link, workers).
    """
    from distributed import as_completed

    from .worker import run_item

    log = log or (lambda s: print(s, file=sys.stderr))
    facts = {"cluster": None, "dashboard": None}
    if not plan.tasks:
        return facts
    with ExitStack() as stack:
        client, what = _connect(stack, options, plan.estimates, log)
        facts["cluster"] = what
        facts["dashboard"] = _dashboard(client)
        log(
            f"reliefscan batch: {len(plan.tasks)} item(s) to run on {what}"
            + (f"; dashboard {facts['dashboard']}" if facts["dashboard"] else "")
        )
        mem = _worker_memory(client)
        if mem is None:
            log(
                "reliefscan batch: warning: no worker declares a 'memory' resource (dask worker "
                "--resources memory=BYTES): items are scheduled by count only"
            )
        futures = {}
        from acquisition.reconstruction.preflight import format_bytes

        for i, task in plan.tasks.items():
            est = plan.estimates[i]
            if mem is not None and est > max(mem):
                plan.records[i].update(
                    status="failed",
                    exit_class="resources",
                    exit_status=2,
                    error=f"needs about {format_bytes(est)} of memory; the largest worker "
                    f"offers {format_bytes(max(mem))} (its 'memory' resource)",
                )
                if on_record:
                    on_record(plan.records[i])
                continue
            futures[_submit(client, run_item, task, est if mem else None)] = i
            plan.records[i]["attempts"] = 1
            plan.records[i]["status"] = "queued"
        pending = as_completed(list(futures))
        for fut in pending:
            i = futures.pop(fut)
            rec = plan.records[i]
            try:
                out = fut.result()
            except Exception as e:  # noqa: BLE001 - worker death, lost scheduler, ...
                name = type(e).__name__
                if name == "KilledWorker" and rec["attempts"] <= options.retries:
                    log(
                        f"reliefscan batch: {rec['key']}: its worker died; retrying "
                        f"(attempt {rec['attempts'] + 1} of {options.retries + 1})"
                    )
                    rec["attempts"] += 1
                    nf = _submit(
                        client, run_item, plan.tasks[i], plan.estimates[i] if mem else None
                    )
                    futures[nf] = i
                    pending.add(nf)
                    continue
                cls = "worker-lost" if name == "KilledWorker" else "internal"
                rec.update(
                    status="failed",
                    exit_class=cls,
                    exit_status=1,
                    error=f"{name}: {' '.join(str(e).split())[:500]}"
                    + (f" (after {rec['attempts']} attempt(s))" if cls == "worker-lost" else ""),
                )
            else:
                warnings = rec["warnings"] + out.pop("warnings", [])
                rec.update(out)
                rec["warnings"] = warnings
                if rec["status"] == "ok":
                    rec["exit_status"] = 0
            finally:
                fut.release()
            if on_record:
                on_record(rec)
    return facts


def _submit(client, fn, task, memory):
    kw = {
        "pure": False,
        "key": f"reliefscan-batch-{Path(task['out']).parent.name}-"
        f"{Path(task['out']).name}-{os.urandom(4).hex()}",
    }
    if memory is not None:
        kw["resources"] = {"memory": memory}
    return client.submit(fn, task, **kw)
