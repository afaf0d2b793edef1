"""``reliefscan bench``: the per-kernel benchmark suite (not a test).

Wired into the ``reliefscan`` command line by ``scripts/cli.py`` calling :func:`register`; also
runs alone as ``python -m scripts.bench``.  The package's modules: ``common`` (sizes, constants,
agreement, scenes), ``cases`` / ``cases_fusion`` (one ``setup_*`` per kernel), ``specs`` (the
:data:`KERNELS` table), ``suite`` (timing), ``command`` (options, table, JSON); and the
stand-alone benchmarks, each also ``python -m scripts.bench.NAME``: ``lambertian``, ``ward``,
``structured_light``, ``fusion``, ``phase_stage``, ``phase_ripple``, ``phase_real``,
``reconstruct`` (end to end), ``viewer``, ``batch``, ``png_check``, ``read_cost``; ``benchmarking`` holds
the timing and machine-info helpers they share.

    reliefscan bench [--sizes 0.3,1.3,5] [--kernels lambertian,carre,...] [--repeats 5]
                     [--numpy-repeats 3] [--quick] [--profile] [--end-to-end [--work-dir DIR]]
                     [--json FILE] [--arch cpu|cuda|...]

For every size (camera-like frames: 0.3 Mpx = 640 x 480, 1.3 = 1280 x 1024, 5 = 2448 x 2048,
20 = 5472 x 3648; any other Mpx value gets a 4:3 frame, ``HxW`` an exact one) and every kernel,
on synthetic inputs built by the ``scripts/bench/*.py`` scene builders:

* one warm-up call (compile or offline-cache load: ``first_call_s``, ``compile_s`` = first call
  minus the median), then ``--repeats`` timed calls with ``runtime.sync()`` inside the timed
  region, interleaved round by round with the numpy version of the same math and with a Taichi
  copy of a (12, H, W) float32 stack (the bandwidth yardstick), so that a slow spell of a shared
  machine hits all three alike;
* median / min / max, Mpx/s, effective GB/s (the bytes the kernel must read and write per call,
  :data:`KERNELS` ``bytes_model``, over the median), the speed-up over numpy (expensive numpy
  versions run on ``numpy_pixels`` of the pixels and are scaled per pixel), the fraction of the
  copy's bandwidth (target >= 50 % for the memory-bound kernels), the peak RSS of one call, and
  whether the kernel and its numpy version agree on these inputs.

A case whose estimated memory exceeds the available memory (``MemAvailable``) is skipped with
the reason.  Results go to a table on stdout (progress on stderr) and, with ``--json``, to a
JSON file with the machine, versions, commit and arch.
"""

from scripts.bench.command import (
    DESCRIPTION,
    cmd_bench,
    format_table,
    kernel_list,
    main,
    register,
)
from scripts.bench.common import (
    QUICK_REPEATS,
    QUICK_SIZES,
    Scenes,
    agreement,
    parse_sizes,
)
from scripts.bench.specs import KERNELS, KernelSpec
from scripts.bench.suite import run_case, run_suite

__all__ = [
    "DESCRIPTION",
    "KERNELS",
    "KernelSpec",
    "QUICK_REPEATS",
    "QUICK_SIZES",
    "Scenes",
    "agreement",
    "cmd_bench",
    "format_table",
    "kernel_list",
    "main",
    "parse_sizes",
    "register",
    "run_case",
    "run_suite",
]
