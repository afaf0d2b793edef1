"""How kernel work is shared out over the CPU's cores.

Two cases, both measured on the 2-core machine (README, Photometric stereo on photographs):

- **Small Taichi loops.**  Taichi's CPU backend (1.7) hands a thread ``CPU_SPLIT`` consecutive
  iterations of a parallel loop at a time, whatever ``ti.loop_config`` says: a loop over 64
  heavy iterations runs on one thread, one over 700 on two for 188 of them.  A Ward search on
  15 k pixels in runs of 32 (470 work items) or a BRDF fit on 4096 pixels (8 items) therefore
  ran on one core.  :func:`spread_plan` (host) and :func:`spread_item` (inside the kernel)
  interleave the items so that every thread gets a share.
- **Numpy between launches.**  Numpy's sorts and element-wise loops release the GIL, so
  :func:`for_columns` runs a per-pixel numpy step on contiguous column ranges in a few threads;
  each column's result is the one a single call on all columns gives.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor

import taichi as ti

from kernels import runtime

__all__ = [
    "CPU_SPLIT",
    "MIN_COLUMNS",
    "SPREAD_MAX_CHUNKS",
    "column_slices",
    "for_columns",
    "spread_item",
    "spread_plan",
]

CPU_SPLIT = 512
"""Consecutive iterations of a parallel loop that Taichi's CPU backend gives one thread."""

SPREAD_MAX_CHUNKS = 8
"""From this many CPU_SPLIT-chunks per thread on, :func:`spread_plan` launches the loop as it is
(one iteration per item, in order: a thread's last chunk idles it for at most 1/8 of its time,
and a 5 Mpx map's runs are read in memory order)."""

MIN_COLUMNS = 4096
""":func:`for_columns` runs fewer columns than this in the calling thread (the threads'
overhead would cost more than they save)."""

_pool: ThreadPoolExecutor | None = None


def _cpu_threads() -> int:
    """CPU cores this process may run on."""
    try:
        return max(len(os.sched_getaffinity(0)), 1)
    except (AttributeError, OSError):  # not Linux
        return max(os.cpu_count() or 1, 1)


def spread_plan(n_items: int) -> tuple[int, int]:
    """How to launch a parallel loop over ``n_items`` costly work items so that every CPU thread
    gets a share: (iterations, chunks) for a loop ``for it in range(iterations)`` whose body
    takes item ``spread_item(it, chunks)`` and skips items >= ``n_items``.

    On the CPU: ``chunks`` is a multiple of Taichi's thread count, chunk c (iterations
    c CPU_SPLIT ... (c + 1) CPU_SPLIT - 1) takes the items c, c + chunks, c + 2 chunks, ...,
    so the chunks' shares differ by at most one item (and at most CPU_SPLIT x threads
    iterations are empty).  From SPREAD_MAX_CHUNKS chunks per thread on, and on a GPU backend:
    (n_items, 0), one iteration per item.
    """
    n_items = max(int(n_items), 0)
    if runtime.ensure_initialized().on_gpu or n_items == 0:
        return n_items, 0
    threads = max(int(ti.lang.impl.current_cfg().cpu_max_num_threads), 1)
    if n_items >= SPREAD_MAX_CHUNKS * CPU_SPLIT * threads:
        return n_items, 0  # enough chunks to balance as they are, and memory read in order
    chunks = threads * -(-n_items // (CPU_SPLIT * threads))
    return CPU_SPLIT * chunks, chunks


@ti.func
def spread_item(it, chunks):
    """The work item of iteration ``it`` of a loop launched as :func:`spread_plan` says (with
    ``chunks`` = 0, ``it`` itself)."""
    return ti.select(chunks > 0, (it % CPU_SPLIT) * chunks + it // CPU_SPLIT, it)


def column_slices(n_columns: int, min_columns: int = MIN_COLUMNS) -> list[slice]:
    """Contiguous column ranges covering ``range(n_columns)``: one per core, or one in all when
    there are fewer than ``min_columns`` columns (or one core)."""
    n = max(int(n_columns), 0)
    parts = min(_cpu_threads(), max(n // max(int(min_columns), 1), 1))
    edges = [round(i * n / parts) for i in range(parts + 1)]
    return [slice(a, b) for a, b in zip(edges[:-1], edges[1:]) if b > a] or [slice(0, 0)]


def for_columns(fn, n_columns: int, min_columns: int = MIN_COLUMNS) -> None:
    """``fn(cols)`` for each of :func:`column_slices` ``(n_columns, min_columns)``,
    concurrently on a shared thread pool (the last range in the calling thread).  ``fn``
    writes its columns' results into arrays the caller holds; an exception in any range is
    raised here, after every range has finished."""
    global _pool
    parts = column_slices(n_columns, min_columns)
    if len(parts) == 1:
        fn(parts[0])
        return
    if _pool is None:
        _pool = ThreadPoolExecutor(max_workers=_cpu_threads() - 1, thread_name_prefix="kernels")
    futures = [_pool.submit(fn, cols) for cols in parts[:-1]]
    try:
        fn(parts[-1])
    finally:
        errors = [f.exception() for f in futures]
    for e in errors:
        if e is not None:
            raise e
