"""kernels.parallel: the interleaved launch of small Taichi loops and the threaded numpy
columns, against exact counts and a single-call reference."""

import numpy as np
import pytest
import taichi as ti

from kernels import runtime
from kernels.parallel import (
    CPU_SPLIT,
    SPREAD_MAX_CHUNKS,
    column_slices,
    for_columns,
    spread_item,
    spread_plan,
)


@ti.kernel
def _visit(
    n_items: ti.i32,
    iterations: ti.i32,
    chunks: ti.i32,
    visits: ti.types.ndarray(dtype=ti.i32, ndim=1),
    owner: ti.types.ndarray(dtype=ti.i32, ndim=1),
):
    for it in range(iterations):
        item = spread_item(it, chunks)
        if item < n_items:
            ti.atomic_add(visits[item], 1)
            owner[item] = it // CPU_SPLIT


@pytest.mark.parametrize("n", [1, 7, 64, 470, 511, 512, 513, 1024, 3000, 8191, 8192, 20000])
def test_spread_visits_every_item_once_and_balances_the_chunks(n):
    runtime.ensure_initialized()
    iterations, chunks = spread_plan(n)
    assert iterations >= n
    visits = np.zeros(n, np.int32)
    owner = np.full(n, -1, np.int32)
    _visit(n, iterations, chunks, visits, owner)
    assert np.array_equal(visits, np.ones(n, np.int32))  # each item exactly once
    threads = ti.lang.impl.current_cfg().cpu_max_num_threads
    if not runtime.info().on_gpu:  # interleaved below SPREAD_MAX_CHUNKS chunks per thread
        assert (chunks > 0) == (n < SPREAD_MAX_CHUNKS * CPU_SPLIT * threads)
    if chunks:  # the CPU backend: the chunks are a multiple of the threads, their shares even
        assert chunks % threads == 0 and iterations == CPU_SPLIT * chunks
        share = np.bincount(owner, minlength=chunks)
        assert share.max() - share.min() <= 1
        if n >= threads:  # every thread's chunks hold work
            assert np.count_nonzero(share) >= threads


def test_spread_plan_of_nothing():
    runtime.ensure_initialized()
    assert spread_plan(0) == (0, 0)


@pytest.mark.parametrize("n, min_columns", [(0, 16), (5, 16), (4095, 4096), (10001, 16)])
def test_column_slices_cover_the_columns_once(n, min_columns):
    parts = column_slices(n, min_columns)
    covered = np.concatenate([np.arange(n)[s] for s in parts]) if n else np.array([])
    assert np.array_equal(covered, np.arange(n))
    if n < 2 * min_columns:
        assert len(parts) == 1


def test_for_columns_equals_one_call_on_all_columns():
    rng = np.random.default_rng(3)
    a = rng.normal(size=(40, 9001)).astype(np.float32)
    out = np.empty_like(a)

    def fn(cols):
        out[:, cols] = np.sort(np.abs(a[:, cols]), axis=0) * 2 + 1

    for_columns(fn, a.shape[1], min_columns=1000)
    assert np.array_equal(out, np.sort(np.abs(a), axis=0) * 2 + 1)


def test_for_columns_raises_the_error_of_any_range():
    seen = []

    def fn(cols):
        seen.append(cols)
        if cols.start == 0:
            raise ValueError("first range failed")

    with pytest.raises(ValueError, match="first range failed"):
        for_columns(fn, 100, min_columns=10)
    assert sum(s.stop - s.start for s in seen) == 100  # every range ran
