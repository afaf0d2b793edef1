"""Shared pytest fixtures for reliefscan."""

import os
import sys
from pathlib import Path

import pytest

# Let ``import kernels`` work from a plain checkout; harmless after ``pip install -e .``.
_ROOT = Path(__file__).resolve().parents[1]
if str(_ROOT) not in sys.path:
    sys.path.insert(0, str(_ROOT))


def _taichi_test_cache_dir(tmp_path_factory) -> Path:
    """A persistent kernel cache (reused across runs), or a temporary one if that fails."""
    env = os.environ.get("RELIEFSCAN_CACHE_DIR")
    cache = Path(env) if env else Path.home() / ".cache" / "reliefscan" / "taichi-tests"
    worker = os.environ.get("PYTEST_XDIST_WORKER")  # pytest -n N: one cache per worker
    if worker:
        cache = cache / worker
    try:
        cache.mkdir(parents=True, exist_ok=True)
        return cache
    except OSError:
        return tmp_path_factory.mktemp("taichi-cache")


@pytest.fixture(scope="session", autouse=True)
def taichi_runtime(tmp_path_factory):
    """Initialize Taichi once per session: the CPU backend, unless
    ``RELIEFSCAN_TEST_ARCH`` names another (``cuda`` on a machine with a GPU)."""
    from kernels import runtime

    arch = os.environ.get("RELIEFSCAN_TEST_ARCH", "cpu")
    return runtime.init(arch, cache_dir=_taichi_test_cache_dir(tmp_path_factory))


class _SimCache:
    """Simulated scans and their default reconstructions, made once per test session.

    Several test modules check different figures of the same scan (the done-when
    mouseball at 0.1 mm, the flat block at 0.05 mm, ...); simulating it once keeps the
    suite within its time budget.
    """

    def __init__(self, base: Path):
        self.base = base
        self._scans: dict = {}
        self._outs: dict = {}

    def scan(self, target: str, pitch: float, profile: str = "ideal", **overrides) -> Path:
        """A simulated scan; ``profile``: a rig profile (``ideal``, ``realistic``: projector
        gamma, camera blur, stage and polar errors), ``overrides`` on top of it."""
        from acquisition.simulator import quick_config, simulate

        key = (target, pitch, profile, tuple(sorted(overrides.items())))
        if key not in self._scans:
            name = f"{target}_{pitch}_{profile}_" + "_".join(
                f"{k}{v}" for k, v in sorted(overrides.items())
            )
            self._scans[key] = simulate(
                self.base / name, quick_config(target, pitch, profile=profile, **overrides)
            )
        return self._scans[key]

    def out(self, target: str, pitch: float, profile: str = "ideal", **overrides) -> Path:
        """OUT of ``reliefscan reconstruct`` with every default, through the command line."""
        from scripts.cli import main

        scan = self.scan(target, pitch, profile, **overrides)
        if scan not in self._outs:
            out = scan.parent / (scan.name + "_out")
            assert main(["reconstruct", str(scan), str(out), "-q"]) == 0
            self._outs[scan] = out
        return self._outs[scan]


@pytest.fixture(scope="session")
def sims(tmp_path_factory):
    return _SimCache(tmp_path_factory.mktemp("sims"))
