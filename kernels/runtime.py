"""The one place where Taichi is initialized.

Nothing in reliefscan calls ``ti.init`` at import time.  Every public kernel
wrapper calls :func:`ensure_initialized` first, which initializes Taichi once
with the settings given to :func:`init` (or the defaults / environment).

Environment variables (read only when no explicit :func:`init` call was made):

``RELIEFSCAN_ARCH``
    ``cpu`` (default), ``cuda``, ``vulkan`` or ``auto``.
``RELIEFSCAN_CACHE_DIR``
    Folder for Taichi's offline kernel cache (default
    ``~/.cache/reliefscan/taichi``).  Compiled kernels are reused across runs.
"""

from __future__ import annotations

import contextlib
import io
import os
from dataclasses import dataclass
from pathlib import Path

ARCHES = ("cpu", "cuda", "vulkan", "auto")

GPU_BACKENDS = ("cuda", "vulkan", "metal", "opengl", "gles", "amdgpu", "dx11", "dx12")
"""Taichi backends that run on a GPU: kernels take one pixel per thread there (and runs of
adjacent pixels per thread, for LLVM to vectorize, on the CPU backends)."""

_state: "RuntimeInfo | None" = None


@dataclass(frozen=True)
class RuntimeInfo:
    """What Taichi was initialized with."""

    arch: str
    """The arch that was requested (cpu | cuda | vulkan | auto)."""
    backend: str
    """The backend Taichi actually runs on (e.g. ``x64``, ``cuda``)."""
    cache_dir: str
    """Offline cache folder."""
    taichi_version: str

    @property
    def on_gpu(self) -> bool:
        """The backend is one of :data:`GPU_BACKENDS`."""
        return self.backend in GPU_BACKENDS


def default_cache_dir() -> Path:
    env = os.environ.get("RELIEFSCAN_CACHE_DIR")
    if env:
        return Path(env)
    return Path.home() / ".cache" / "reliefscan" / "taichi"


def init(
    arch: str | None = None,
    cache_dir: str | os.PathLike | None = None,
    debug: bool = False,
    kernel_profiler: bool = False,
) -> RuntimeInfo:
    """Initialize Taichi once.

    Parameters
    ----------
    arch : {"cpu", "cuda", "vulkan", "auto"}, optional
        Backend.  ``auto`` lets Taichi pick a GPU if one works, else the CPU.
        Default: ``$RELIEFSCAN_ARCH`` or ``cpu``.
    cache_dir : path, optional
        Offline cache folder.  Default: :func:`default_cache_dir`.
    debug : bool
        Taichi debug mode (bounds checks); slow.
    kernel_profiler : bool
        Enable Taichi's kernel profiler.

    Returns
    -------
    RuntimeInfo

    Raises
    ------
    ValueError
        Unknown arch.
    RuntimeError
        Taichi was already initialized with a different arch, or the requested
        arch is not available on this machine.
    """
    global _state
    arch = (arch or os.environ.get("RELIEFSCAN_ARCH") or "cpu").lower()
    if arch not in ARCHES:
        raise ValueError(f"unknown arch {arch!r}; expected one of {', '.join(ARCHES)}")
    cache = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    if _state is not None:
        if arch != _state.arch:
            raise RuntimeError(
                f"Taichi already initialized with arch={_state.arch}; cannot switch to {arch} "
                "in the same process"
            )
        return _state

    import taichi as ti

    cache.mkdir(parents=True, exist_ok=True)
    ti_arch = {"cpu": ti.cpu, "cuda": ti.cuda, "vulkan": ti.vulkan, "auto": None}[arch]
    kwargs = dict(
        offline_cache=True,
        offline_cache_file_path=str(cache),
        log_level=ti.WARN,
        debug=debug,
        kernel_profiler=kernel_profiler,
        default_fp=ti.f32,
    )
    # ti.init prints "[Taichi] Starting on arch=..." to stdout unconditionally;
    # keep stdout clean for scripts that parse our output (RuntimeInfo says it).
    with contextlib.redirect_stdout(io.StringIO()):
        if ti_arch is None:
            ti.init(**kwargs)  # Taichi tries GPU backends, falls back to CPU
        else:
            ti.init(arch=ti_arch, **kwargs)
    backend = str(ti.lang.impl.current_cfg().arch).split(".")[-1]
    if arch in ("cuda", "vulkan") and backend != arch:
        # Taichi silently falls back to the CPU when the GPU arch is missing;
        # a user who asked for a GPU must hear about it.
        ti.reset()
        raise RuntimeError(
            f"arch {arch} was requested but is not available here (Taichi fell back to {backend})"
        )
    _state = RuntimeInfo(
        arch=arch,
        backend=backend,
        cache_dir=str(cache),
        taichi_version=".".join(map(str, ti.__version__)),
    )
    return _state


def ensure_initialized() -> RuntimeInfo:
    """Initialize with defaults unless :func:`init` was already called."""
    return _state if _state is not None else init()


def info() -> RuntimeInfo | None:
    """The current runtime, or None before initialization."""
    return _state


def sync() -> None:
    """Wait for all launched kernels (for timing on asynchronous GPU backends)."""
    if _state is not None:
        import taichi as ti

        ti.sync()
