"""Before/after checks of the end-to-end run (issue 20): same frames, same outputs.

    python -m scripts.bench.e2e_compare convert SCAN OUT --frame-format png|tiff
    python -m scripts.bench.e2e_compare compare OUT_A OUT_B [--rtol 1e-5] [--atol 1e-6]

``convert`` rewrites a scan's frames in another layout (PNG stored, or uncompressed TIFF),
sample for sample, with the same manifest otherwise (and its truth/ folder), so that old and
new code can be run on the same frames in the layout each writes by default.

``compare`` checks that two reconstructions of the same frames agree: every number in their
result.json (except timings, timelines, CPU seconds, software versions, paths and the
config's new keys) within ``rtol`` relative / ``atol`` absolute, every string and bool
equal, and every float map (height.tif, sl_height.tif, ...) equal within the same
tolerance, NaN where the other is NaN; integer maps (PNG) within one count.  It prints each
difference and exits 1 if any is beyond tolerance.
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import sys
from pathlib import Path

import numpy as np

IGNORED_KEYS = {
    "timings_s",
    "timeline",
    "cpu_s",
    "software",
    "runtime",
    "seconds",
    "path",
    "source_scan",
    "scan",
    "created",
    "date",
    "elapsed_s",
}
"""result.json keys whose values depend on the run, not on the numbers (anywhere in the tree)."""


def convert(scan: Path, out: Path, frame_format: str) -> Path:
    """``scan``'s frames rewritten as ``frame_format`` into ``out`` (a new folder)."""
    from acquisition.scan import load_scan
    from acquisition.scan.imageio import write_json_atomic, write_png, write_tiff

    src = load_scan(scan)
    if out.exists():
        raise SystemExit(f"{out} exists")
    (out / "frames").mkdir(parents=True)
    manifest = json.loads((scan / "scan.json").read_text())
    ext = ".png" if frame_format == "png" else ".tif"
    for entry, frame in zip(manifest["frames"], src.frames):
        raw = np.array(src.read(frame))
        name = str(Path(entry["file"]).with_suffix(ext))
        entry["file"] = name
        if frame_format == "png":
            write_png(out / name, raw, compression=0, fsync=False)
        else:
            write_tiff(out / name, raw, fsync=False)
    write_json_atomic(out / "scan.json", manifest, fsync=False)
    for extra in ("truth", ".reliefscan-output.json", "bench_settings.json"):
        p = scan / extra
        if p.is_dir():
            shutil.copytree(p, out / extra)
        elif p.is_file():
            shutil.copy2(p, out / extra)
    return out


def _walk(a, b, path: str, rtol: float, atol: float, diffs: list, worst: list) -> None:
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b)):
            if k in IGNORED_KEYS:
                continue
            if k not in a or k not in b:
                if path.startswith("config"):
                    continue  # a setting one version has and the other has not
                diffs.append(f"{path}.{k}: only in {'A' if k in a else 'B'}")
                continue
            _walk(a[k], b[k], f"{path}.{k}" if path else k, rtol, atol, diffs, worst)
    elif isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            diffs.append(f"{path}: {len(a)} vs {len(b)} items")
            return
        for i, (x, y) in enumerate(zip(a, b)):
            _walk(x, y, f"{path}[{i}]", rtol, atol, diffs, worst)
    elif isinstance(a, bool) or isinstance(b, bool) or isinstance(a, str) or a is None:
        if a != b:
            diffs.append(f"{path}: {a!r} vs {b!r}")
    elif isinstance(a, (int, float)) and isinstance(b, (int, float)):
        if math.isnan(a) and math.isnan(b):
            return
        d = abs(a - b)
        worst.append((d / max(abs(a), abs(b), 1e-30), path))
        if not d <= atol + rtol * max(abs(a), abs(b)):
            diffs.append(f"{path}: {a!r} vs {b!r} (relative {d / max(abs(a), abs(b)):.2e})")
    elif a != b:
        diffs.append(f"{path}: {a!r} vs {b!r}")


def compare(out_a: Path, out_b: Path, rtol: float = 1e-5, atol: float = 1e-6) -> list[str]:
    """Differences beyond tolerance between two reconstructions (empty: they agree)."""
    from acquisition.scan.imageio import read_image

    diffs: list[str] = []
    worst: list = []
    ra = json.loads((out_a / "result.json").read_text())
    rb = json.loads((out_b / "result.json").read_text())
    _walk(ra, rb, "", rtol, atol, diffs, worst)
    worst.sort(reverse=True)
    print(
        f"result.json: {len(worst)} numbers compared; largest relative differences: "
        + ", ".join(f"{p} {d:.1e}" for d, p in worst[:3])
    )
    names = sorted(
        {p.name for p in out_a.iterdir() if p.suffix in (".tif", ".png")}
        | {p.name for p in out_b.iterdir() if p.suffix in (".tif", ".png")}
    )
    for name in names:
        if not (out_a / name).is_file() or not (out_b / name).is_file():
            diffs.append(f"{name}: only in {'A' if (out_a / name).is_file() else 'B'}")
            continue
        a, b = read_image(out_a / name), read_image(out_b / name)
        if a.shape != b.shape:
            diffs.append(f"{name}: shape {a.shape} vs {b.shape}")
            continue
        if np.issubdtype(a.dtype, np.floating):
            na, nb = np.isnan(a), np.isnan(b)
            if (na != nb).any():
                diffs.append(f"{name}: NaN at {int((na != nb).sum())} pixels in one only")
            ok = ~(na | nb)
            d = np.abs(a[ok].astype(np.float64) - b[ok])
            tol = atol + rtol * np.maximum(np.abs(a[ok]), np.abs(b[ok]))
            bad = int((d > tol).sum())
            print(f"{name}: max |A - B| {float(d.max()) if d.size else 0.0:.3g}")
            if bad:
                diffs.append(f"{name}: {bad} pixels beyond tolerance (max {float(d.max()):.3g})")
        else:
            d = np.abs(a.astype(np.int64) - b.astype(np.int64))
            print(f"{name}: max |A - B| {int(d.max())} counts")
            if d.max() > 1:
                diffs.append(f"{name}: {int((d > 1).sum())} pixels differ by more than one count")
    return diffs


def main(argv=None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m scripts.bench.e2e_compare",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = p.add_subparsers(dest="what", required=True)
    c = sub.add_parser("convert")
    c.add_argument("scan", type=Path)
    c.add_argument("out", type=Path)
    c.add_argument("--frame-format", choices=["png", "tiff"], required=True)
    k = sub.add_parser("compare")
    k.add_argument("a", type=Path)
    k.add_argument("b", type=Path)
    k.add_argument("--rtol", type=float, default=1e-5)
    k.add_argument("--atol", type=float, default=1e-6)
    args = p.parse_args(argv)
    if args.what == "convert":
        print(convert(args.scan, args.out, args.frame_format))
        return 0
    diffs = compare(args.a, args.b, args.rtol, args.atol)
    for d in diffs:
        print("DIFFERENT", d)
    print("same within tolerance" if not diffs else f"{len(diffs)} differences")
    return 1 if diffs else 0


if __name__ == "__main__":
    sys.exit(main())
