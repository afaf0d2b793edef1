"""What reading one frame costs, per frame layout (issue 20).

    reliefscan bench --read-cost [--sizes 1.3,5] [--repeats 7] [--json F]
    python -m scripts.bench.read_cost [--sizes 1.3,5] [--repeats 7] [--json F]

Per size, a 16-bit frame like a fringe frame (a sine across the columns plus Gaussian
noise of 300 counts, as :mod:`scripts.bench.png_check` uses) is written in each layout a
scan may hold, and read back the way :meth:`acquisition.scan.Scan.read` reads it:

* ``png_deflate``: PNG at zlib level 3 (what most programs write), pre-check + libpng decode;
* ``png_stored``: PNG at level 0 (``ScanWriter``'s PNG default), the same path;
* ``tiff_read``: uncompressed TIFF read into memory and decoded by tifffile
  (:func:`acquisition.scan.imageio.read_image` without ``mapped``);
* ``tiff_map``: the same file memory-mapped after its header is checked
  (:func:`acquisition.scan.imageio.map_tiff`, what the reader does now) -- reported alone
  (``map_ms``) and with one pass over every sample (``ms``: the page faults that a
  consumer pays on first touch; the other layouts' figures include their whole decode).

Then the correction of the same frame (dark, response, flat-field, saturation) by the Taichi
pass the pipeline uses (:class:`kernels.corrections.CorrectFrame`) and by the numpy passes it
replaced (:func:`kernels.corrections.correct_frame_reference`), for a linear and a gamma 2.2
camera (``corrections`` in the JSON; CPU ms is the figure on a shared machine).

Files are read from the page cache (just written): the cost of the layout, not of the disk.
For each: the median and best of ``--repeats`` reads (wall ms) and the median CPU ms
(``time.process_time``, all threads), the file size, and that the samples equal the frame.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

LAYOUTS = ("png_deflate", "png_stored", "tiff_read", "tiff_map")
SIZES = {"1.3": (1024, 1280), "5": (2048, 2448), "20": (3648, 5472)}


def synthetic_frame(shape: tuple[int, int], seed: int = 0) -> np.ndarray:
    """A 16-bit fringe-like frame: sine across the columns + noise (300 counts)."""
    rng = np.random.default_rng(seed)
    cols = np.arange(shape[1])[None, :]
    img = 30000 + 20000 * np.sin(cols / 7.0) + rng.normal(0, 300, shape)
    return np.clip(img, 0, 65535).astype(np.uint16)


def _write(folder: Path, layout: str, frame: np.ndarray) -> Path:
    from acquisition.scan.imageio import write_png, write_tiff

    if layout == "png_deflate":
        return write_png(folder / "deflate.png", frame, compression=3, fsync=False)
    if layout == "png_stored":
        return write_png(folder / "stored.png", frame, compression=0, fsync=False)
    return write_tiff(folder / "frame.tif", frame, fsync=False)


def _reader(layout: str, path: Path):
    from acquisition.scan.imageio import map_tiff, read_image

    if layout == "tiff_map":

        def read():
            m = map_tiff(path)
            np.maximum.reduce(m, axis=None)  # touch every page
            return m

        return read
    return lambda: read_image(path)


def _time(fn, repeats: int) -> tuple[list[float], list[float]]:
    walls, cpus = [], []
    for _ in range(repeats):
        t, c = time.perf_counter(), time.process_time()
        fn()
        walls.append(1e3 * (time.perf_counter() - t))
        cpus.append(1e3 * (time.process_time() - c))
    return walls, cpus


def measure(shape: tuple[int, int], repeats: int = 7, folder: Path | None = None) -> dict:
    """Read costs of one frame size in every layout; a JSON-able dict."""
    from acquisition.scan.imageio import map_tiff

    frame = synthetic_frame(shape)
    out: dict = {
        "height": shape[0],
        "width": shape[1],
        "megapixels": shape[0] * shape[1] / 1e6,
        "layouts": {},
    }
    with tempfile.TemporaryDirectory(dir=folder) as tmp:
        for layout in LAYOUTS:
            path = _write(Path(tmp), layout, frame)
            read = _reader(layout, path)
            same = bool(np.array_equal(read(), frame))  # also the warm-up read
            walls, cpus = _time(read, repeats)
            entry = {
                "ms": statistics.median(walls),
                "ms_best": min(walls),
                "cpu_ms": statistics.median(cpus),
                "mb": path.stat().st_size / 1e6,
                "equal": same,
            }
            if layout == "tiff_map":
                mwalls, _ = _time(lambda p=path: map_tiff(p), repeats)
                entry["map_ms"] = statistics.median(mwalls)
            out["layouts"][layout] = entry
    return out


def measure_corrections(shape: tuple[int, int], repeats: int = 7) -> dict:
    """CPU / wall ms of one frame's correction: the Taichi pass and the numpy passes."""
    from acquisition.scan import Response
    from kernels.corrections import CorrectFrame, correct_frame_reference, count_table

    rng = np.random.default_rng(1)
    raw = synthetic_frame(shape)
    dark = rng.uniform(0, 0.02, shape).astype(np.float32)
    flat = rng.uniform(0.5, 2.0, shape).astype(np.float32)
    out: dict = {}
    for name, response in (("linear", Response("linear")), ("gamma", Response("gamma", 2.2))):
        k = CorrectFrame(count_table(65535, response.linearize, 65405), dark)
        plane = np.empty(shape, np.float32)
        k.launch(raw, flat, plane)  # compile / cache load, not timed
        ref = correct_frame_reference(raw, 65535, response.linearize, 65405, dark, flat)
        same = bool(np.array_equal(plane, ref, equal_nan=True))
        for label, fn in (
            ("taichi", lambda k=k, p=plane: k.launch(raw, flat, p)),
            (
                "numpy",
                lambda r=response: correct_frame_reference(
                    raw, 65535, r.linearize, 65405, dark, flat
                ),
            ),
        ):
            walls, cpus = _time(fn, repeats)
            out[f"{name}_{label}"] = {
                "ms": statistics.median(walls),
                "cpu_ms": statistics.median(cpus),
                "equal": same,
            }
    return out


def run(
    sizes=("1.3", "5"), repeats: int = 7, json_path: Path | None = None, quiet: bool = False
) -> dict:
    from scripts.bench.benchmarking import git_commit

    result = {
        "kind": "bench_read_cost",
        "repeats": repeats,
        "page_cache": "warm",
        "load_avg_before": list(os.getloadavg()),
        "git_commit": git_commit(),
        "sizes": {},
    }
    for s in sizes:
        shape = SIZES.get(s) or tuple(int(v) for v in s.split("x"))
        result["sizes"][s] = measure(shape, repeats)
        result["sizes"][s]["corrections"] = measure_corrections(shape, repeats)
    result["load_avg_after"] = list(os.getloadavg())
    if not quiet:
        print(format_table(result))
    if json_path is not None:
        from scripts.bench.benchmarking import write_json

        write_json(json_path, result)
    return result


def format_table(result: dict) -> str:
    lines = [
        "| frame | layout | MB | read ms (median / best) | CPU ms | map only ms |",
        "|---|---|---|---|---|---|",
    ]
    for r in result["sizes"].values():
        for layout, e in r["layouts"].items():
            extra = f"{e['map_ms']:.2f}" if "map_ms" in e else "—"
            lines.append(
                f"| {r['megapixels']:.1f} Mpx 16-bit | {layout} | {e['mb']:.1f} | "
                f"{e['ms']:.1f} / {e['ms_best']:.1f} | {e['cpu_ms']:.1f} | {extra} |"
                + ("" if e["equal"] else " (samples DIFFER)")
            )
    for r in result["sizes"].values():
        for name, e in r.get("corrections", {}).items():
            lines.append(
                f"| {r['megapixels']:.1f} Mpx | correct ({name}) | — | {e['ms']:.1f} | "
                f"{e['cpu_ms']:.1f} | — |" + ("" if e["equal"] else " (DIFFER)")
            )
    la = result["load_avg_before"]
    lines.append(
        f"(load average before: {la[0]:.2f}, {la[1]:.2f}, {la[2]:.2f}; "
        f"{result['repeats']} reads each, page cache warm)"
    )
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m scripts.bench.read_cost",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--sizes", default="1.3,5", help="1.3, 5, 20 (Mpx) or ROWSxCOLS, comma-separated"
    )
    p.add_argument("--repeats", type=int, default=7)
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args(argv)
    run(tuple(args.sizes.split(",")), max(1, args.repeats), args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())


__all__ = ["LAYOUTS", "format_table", "measure", "run", "synthetic_frame"]
