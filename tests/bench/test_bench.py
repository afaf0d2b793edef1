"""``reliefscan bench`` (scripts/bench/): a smoke run at a tiny size, the JSON layout, and
that every kernel and its numpy version compute the same thing on the benchmark inputs (so
that the speed-up compares like with like).  No test asserts a speed."""

import argparse
import json
import sys
import types

import numpy as np
import pytest

from scripts import bench

TINY = "48x64"  # rows x cols: every kernel, a fraction of a second each


def _parser():
    """``bench`` registered on a parser of our own, as scripts/cli.py will do."""
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--arch", default=None)
    common.add_argument("--cache-dir", default=None)
    common.add_argument("--debug", action="store_true")
    common.add_argument("-q", "--quiet", action="store_true")
    p = argparse.ArgumentParser(prog="reliefscan")
    sub = p.add_subparsers(dest="command", required=True)
    bench.register(sub, common)
    return p


def _run(argv):
    args = _parser().parse_args(["bench", *argv])
    assert args.func(args) == 0


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    path = tmp_path_factory.mktemp("bench") / "bench.json"
    _run(["--quick", "--sizes", TINY, "--json", str(path), "-q"])
    return json.loads(path.read_text())


@pytest.mark.slow  # the smoke run: every kernel of the suite, compiled and timed
def test_smoke_run_reports_every_kernel(smoke):
    assert smoke["arch"] == "cpu" and smoke["backend"]
    machine = smoke["machine"]
    for key in ("platform", "cpu_count", "python", "numpy", "taichi", "arch", "git_commit"):
        assert key in machine
    assert set(smoke["byte_models"]) == set(bench.KERNELS)
    entry = smoke["sizes"][TINY]
    assert (entry["height"], entry["width"]) == (48, 64)
    assert entry["copy"]["median_s"] > 0 and entry["copy"]["gb_per_s"] > 0
    assert set(entry["kernels"]) == set(bench.KERNELS)
    for name, r in entry["kernels"].items():
        assert "skipped" not in r, name
        assert r["bound"] in ("memory", "compute")
        for key in (
            "median_s",
            "min_s",
            "max_s",
            "mpx_per_s",
            "gb_per_s",
            "speedup_vs_numpy",
            "copy_gb_per_s",
            "fraction_of_copy_bandwidth",
            "first_call_s",
            "bytes_per_call",
            "numpy_pixels",
            "peak_rss_bytes",
        ):
            assert r[key] > 0, (name, key)
        assert r["min_s"] <= r["median_s"] <= r["max_s"]
        assert r["repeats"] == bench.QUICK_REPEATS
        assert r["compile_s"] == pytest.approx(r["first_call_s"] - r["median_s"])
        assert isinstance(r["meets_copy_target"], bool) == (r["bound"] == "memory")
        assert r["agreement"]["agrees"], (name, r["agreement"])
    # The expensive numpy versions run on a subset and say so.
    ward = entry["kernels"]["ward_search"]
    assert ward["numpy_scaled"] and ward["numpy_pixels"] < ward["valid_pixels"]
    assert smoke["settings"]["profile"] is False


@pytest.mark.slow
def test_numpy_and_kernel_agree_on_the_benchmark_inputs():
    """The check itself, called directly on every memory-bound kernel at a size where the
    inputs differ from the smoke run's (other shape, other seed)."""
    sc = bench.Scenes(40, 72, seed=5)
    for name, spec in bench.KERNELS.items():
        if spec.bound != "memory":
            continue
        case = spec.setup(sc)
        case.taichi()
        for _, fn, _ in case.numpy_parts:
            fn()
        got = case.check()
        assert got["agrees"] and got["compared"] > 0, (name, got)


def test_agreement_detects_a_difference():
    assert not bench.agreement(np.array([0.0, 1.0] * 1000), 1e-3)["agrees"]
    assert not bench.agreement(np.zeros(10), 1e-3, mismatches=5, compared_flags=10)["agrees"]
    assert bench.agreement(np.zeros(10), 0.0)["agrees"]


def test_sizes():
    assert bench.parse_sizes("0.3,1.3,5,20") == [
        ("0.3", 480, 640),
        ("1.3", 1024, 1280),
        ("5", 2048, 2448),
        ("20", 3648, 5472),
    ]
    ((label, rows, cols),) = bench.parse_sizes("0.01")
    assert label == "0.01" and rows % 8 == 0 and cols % 8 == 0
    assert abs(rows * cols / 1e4 - 1) < 0.2 and cols > rows
    assert bench.parse_sizes("64x96") == [("64x96", 64, 96)]
    for bad in ("", "abc", "-1", "4x"):
        with pytest.raises(ValueError):
            bench.parse_sizes(bad)
    with pytest.raises(ValueError, match="unknown"):
        bench.kernel_list("lambertian,nope")


def test_case_beyond_available_memory_is_skipped(monkeypatch):
    from scripts.bench import benchmarking

    monkeypatch.setattr(benchmarking, "mem_available_bytes", lambda: 10**5)
    res = bench.run_suite([("big", 64, 64)], ["carre"], 1, 1)
    assert "skipped" in res["big"] and "GB available" in res["big"]["skipped"]
    monkeypatch.setattr(benchmarking, "mem_available_bytes", lambda: 10**6)
    res = bench.run_suite([("big", 64, 64)], ["carre"], 1, 1)
    assert "estimated" in res["big"]["kernels"]["carre"]["skipped"]


def test_end_to_end_calls_bench_reconstruct(tmp_path, monkeypatch):
    calls = []

    def fake(
        work_dir,
        quick=False,
        *,
        repeats=1,
        scan_dir=None,
        calibration_file=False,
        log=print,
        megapixels=5,
    ):
        calls.append((work_dir, quick, repeats, scan_dir, calibration_file, megapixels))
        return {"total_s": 1.5, "mpx": 5.0}

    monkeypatch.setitem(
        sys.modules, "scripts.bench.reconstruct", types.SimpleNamespace(run_end_to_end=fake)
    )
    path = tmp_path / "e2e.json"
    _run(
        [
            "--quick",
            "--sizes",
            "16x32",
            "--kernels",
            "carre",
            "--end-to-end",
            "--work-dir",
            str(tmp_path / "work"),
            "--json",
            str(path),
            "-q",
            "--e2e-repeats",
            "2",
            "--calibration-file",
            "--scan-dir",
            str(tmp_path / "scan"),
        ]
    )
    assert calls == [(tmp_path / "work", True, 2, tmp_path / "scan", True, 5)]
    assert json.loads(path.read_text())["end_to_end"] == {"total_s": 1.5, "mpx": 5.0}
    e2e = ["--quick", "--sizes", "16x32", "--kernels", "carre", "--end-to-end", "-q"]
    _run([*e2e, "--work-dir", str(tmp_path / "w20"), "--e2e-megapixels", "20"])
    assert calls[-1][-1] == 20
    with pytest.raises(SystemExit):
        _run([*e2e, "--e2e-megapixels", "10"])


def test_profile_without_profiler_says_why(tmp_path):
    # The session's runtime was initialized without kernel_profiler (tests/conftest.py).
    path = tmp_path / "p.json"
    _run(
        [
            "--quick",
            "--sizes",
            "16x32",
            "--kernels",
            "unwrap",
            "--profile",
            "--json",
            str(path),
            "-q",
        ]
    )
    out = json.loads(path.read_text())
    assert out["settings"]["profile"] is False and "profile_unavailable" in out["settings"]


@pytest.mark.slow  # the smoke run: every kernel of the suite, compiled and timed
def test_table_lists_every_case(smoke, capsys):
    text = bench.format_table(smoke["sizes"])
    for name in bench.KERNELS:
        assert name in text
    assert "taichi copy" in text
