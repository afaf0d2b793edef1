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
