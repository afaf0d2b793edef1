"""What the benchmark modules share: sizes, constants, the agreement of a kernel and its
numpy version, the :class:`Case` record and the shared synthetic scenes."""

import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from acquisition.errors import InputValueError

NAMED_SIZES = {"0.3": (480, 640), "1.3": (1024, 1280), "5": (2048, 2448), "20": (3648, 5472)}
"""Mpx label -> (rows, columns) of a common camera sensor."""
DEFAULT_SIZES = "0.3,1.3,5"
QUICK_SIZES = "0.01"
QUICK_REPEATS = 2

N_LIGHTS = 12  # K: photometric images per scan (the paper's ring)
N_LEVELS = 5  # L: fringe periods unwrapped per azimuth
N_AZIMUTHS = 12  # A: azimuths (the simulator's default), for selection and colour
COPY_PLANES = 12  # the copy yardstick moves a (COPY_PLANES, H, W) float32 stack
TARGET_FRACTION_OF_COPY = 0.5
NUMPY_MAX_PIXELS = 5_100_000  # cheap numpy versions: the whole frame up to 5 Mpx, else a crop
WARD_SEARCH_NUMPY_PIXELS = 2048  # valid pixels the numpy Ward search runs on
WARD_FIT_NUMPY_PIXELS = 20_000  # fitted pixels the numpy Ward fit runs on
MEMORY_SAFETY = 0.85  # use at most this fraction of MemAvailable
AGREE_MISMATCH_FRACTION = 1e-3  # flags (valid, saturated, holes) may differ at this fraction
AGREE_QUANTILE = 99.9  # values must agree within the tolerance at this percentile


# ----------------------------------------------------------------------------------------------
# Sizes
# ----------------------------------------------------------------------------------------------


def parse_sizes(text: str) -> list:
    """``"0.3,1.3,5"`` or ``"480x640"`` items -> [(label, rows, cols)].

    Named Mpx values get the camera shapes of :data:`NAMED_SIZES`; other values a 4:3 frame of
    about that many pixels (sides multiples of 8, at least 16).
    """
    sizes = []
    for item in (t.strip() for t in str(text).split(",")):
        if not item:
            continue
        if "x" in item.lower():
            try:
                rows, cols = (int(v) for v in item.lower().split("x"))
            except ValueError:
                raise InputValueError(f"--sizes: {item!r} is not ROWSxCOLS") from None
            if rows < 8 or cols < 8:
                raise InputValueError(f"--sizes: {item!r} is smaller than 8 x 8")
            sizes.append((f"{rows}x{cols}", rows, cols))
            continue
        try:
            mpx = float(item)
        except ValueError:
            raise InputValueError(
                f"--sizes: {item!r} is neither a number of Mpx nor ROWSxCOLS"
            ) from None
        if not (math.isfinite(mpx) and mpx > 0):
            raise InputValueError(f"--sizes: {item!r} must be a positive number of Mpx")
        named = next((k for k in NAMED_SIZES if abs(float(k) - mpx) < 1e-9), None)
        if named is not None:
            sizes.append((named, *NAMED_SIZES[named]))
            continue
        cols = max(16, 8 * round(math.sqrt(mpx * 1e6 * 4 / 3) / 8))
        rows = max(16, 8 * round(cols * 3 / 4 / 8))
        sizes.append((f"{mpx:g}", rows, cols))
    if not sizes:
        raise InputValueError("--sizes: no size given")
    return sizes


def crop_rows(height: int, width: int, max_pixels: int) -> int:
    """Rows of a top crop with at most ``max_pixels`` pixels (at least one row)."""
    return max(1, min(height, max_pixels // width))


# ----------------------------------------------------------------------------------------------
# Agreement of a kernel and its numpy version
# ----------------------------------------------------------------------------------------------


def agreement(diff, tolerance, mismatches=0, compared_flags=1, unit=""):
    """Summary of |kernel - numpy| over the compared pixels and of the flag mismatches."""
    diff = np.asarray(diff, np.float64).ravel()
    diff = diff[np.isfinite(diff)]
    q = float(np.percentile(diff, AGREE_QUANTILE)) if diff.size else 0.0
    frac = mismatches / max(compared_flags, 1)
    return {
        "compared": int(diff.size),
        "max_abs_diff": float(diff.max()) if diff.size else 0.0,
        f"p{AGREE_QUANTILE:g}_abs_diff": q,
        "tolerance": tolerance,
        "unit": unit,
        "flag_mismatch_fraction": frac,
        "agrees": bool(q <= tolerance and frac <= AGREE_MISMATCH_FRACTION and diff.size > 0),
    }


def nan_pattern_diff(a, b):
    """(|a - b| where both finite, number of pixels finite in one only, pixels)."""
    fa, fb = np.isfinite(a), np.isfinite(b)
    both = fa & fb
    return np.abs(a[both].astype(np.float64) - b[both]), int(np.sum(fa != fb)), a.size


# ----------------------------------------------------------------------------------------------
# The cases
# ----------------------------------------------------------------------------------------------


@dataclass
class Case:
    """One kernel set up at one size, ready to time."""

    taichi: Callable[[], object]
    """The timed call (the kernel; its result kept for the agreement check)."""
    numpy_parts: list
    """[(label, fn, scale)]: the numpy version; its full-frame time is sum(scale x median)."""
    numpy_pixels: int
    """Pixels the numpy version works on (the frame's, or fewer when scaled)."""
    check: Callable[[], dict]
    """Agreement of the last results (after timing)."""
    timed: str
    numpy_timed: str
    extra: dict = field(default_factory=dict)


class Last:
    """Keeps the last result of each call for the agreement check."""

    def __init__(self):
        self.values = {}

    def keep(self, key, fn):
        def run():
            self.values[key] = fn()

        return run

    def __getitem__(self, key):
        return self.values[key]


def reference_case(
    sc, last: Last, taichi, label: str, reference, *, rows=None, numpy_timed=None, **fields
) -> Case:
    """A :class:`Case` whose numpy version is the one call ``reference`` (named ``label``; its
    result kept as ``last["numpy"]``) on the top ``rows`` rows of the frame (default all), its
    time scaled to the whole frame.

    ``numpy_timed`` defaults to ``label``; ``fields``: the Case's ``check``, ``timed`` and
    ``extra``.
    """
    rows = sc.height if rows is None else rows
    return Case(
        taichi=taichi,
        numpy_parts=[(label, last.keep("numpy", reference), sc.height / rows)],
        numpy_pixels=rows * sc.width,
        numpy_timed=label if numpy_timed is None else numpy_timed,
        **fields,
    )


class Scenes:
    """Synthetic scenes of one size, shared by the kernels that use the same one."""

    def __init__(self, height, width, seed):
        self.height, self.width, self.seed = height, width, seed
        self._cache = {}

    def get(self, name, build):
        if name not in self._cache:
            self._cache[name] = build()
        return self._cache[name]

    def drop(self, name):
        self._cache.pop(name, None)


def ward_scene(sc: Scenes):
    from kernels import lambertian
    from scripts.bench import ward as bench_ward

    def build():
        images, _, lights = bench_ward.relief_scene(sc.height, N_LIGHTS, sc.seed, width=sc.width)
        return images, lights, lambertian.lambertian_stereo(images, lights)

    return sc.get("ward", build)


def fusion_scene(sc: Scenes):
    from kernels import fusion
    from scripts.bench import fusion as bench_fusion

    def build():
        _, normals, h_sl, valid = bench_fusion.synthetic_scene(sc.height, sc.width, seed=sc.seed)
        return normals, fusion.median_filter_sl(h_sl, 5), valid

    return sc.get("fusion", build)
