"""Benchmark of the viewer on a 20 Mpx reconstruction (a command, not a test).

    python -m scripts.bench.viewer [--work-dir D] [--shape 3648x5472] [--repeats 3] [--json FILE]

1. Synthesises an output folder of ``--shape`` pixels at the paper's pitch (26.8 µm) from the
   simulator's tablet surface, scaled to fill the field (a large tablet: the truth maps of the
   simulator written in the reconstruction layout: normals.png, albedo.png, color.png,
   mask.png, height.tif, result.json with the Ward lobe; no surface.ply).  Kept in the work
   folder and reused.
2. Times ``reliefscan view`` on it (writing OUT/viewer).
3. Opens the page from file:// in headless Chromium (the system's, through Playwright, a new
   empty profile, offline) ``--repeats`` times and reports, per open: the time from the start
   of navigation until the first complete picture of the initial (whole-image) view with cast
   shadows is drawn and the GPU has finished it (the page reads a pixel back then:
   ``open_s``, what "opens in <= 3 s" means here), until every
   whole level is loaded, and then the time of a light change at that view (polar 45° to 78°,
   raking), the frame rate while the light is dragged there (``drag_fit_fps``), of zooming to
   1:1 in the centre (level-0 tiles load) and of a light change there (to 60°), each until the
   frame is complete and read back.

The browser renders with SwiftShader (the CPU) on a machine without a GPU: frame times are the
CPU's, a GPU is much faster.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

PAPER_PITCH_MM = 0.0268
#: Chromium's flags here and in the viewer tests: headless, offline, nothing in the background
LAUNCH_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]


def synthesize(out: Path, shape: tuple[int, int], pitch: float = PAPER_PITCH_MM) -> Path:
    """A reconstruction-layout folder of the simulator's tablet at ``shape`` pixels."""
    import numpy as np

    from acquisition import safety
    from acquisition.export.outputs import encode_normals, encode_unit, write_height
    from acquisition.scan.imageio import write_json_atomic, write_png
    from acquisition.simulator.targets import tablet

    H, W = shape
    tmp = out.parent / f".{out.name}.partial"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    s = tablet(pitch, shape=(H, W), size_mm=(W * pitch - 4.0, H * pitch - 4.0))
    valid = np.ones((H, W), bool)
    write_height(tmp, "height.tif", s.height, pitch)
    write_png(tmp / "normals.png", encode_normals(s.normals, valid))
    write_png(tmp / "albedo.png", encode_unit(s.albedo))
    write_png(tmp / "mask.png", np.full((H, W), 255, np.uint8))
    write_png(tmp / "color.png", encode_unit(s.albedo[..., None] * s.tint))
    result = {
        "kind": "reconstruction",
        "software": {"name": "reliefscan"},
        "scan": {
            "pixel_pitch_mm": pitch,
            "polar_angle_deg": 35.8,
            "metadata": {"object": f"synthetic tablet {W}x{H} (benchmark)"},
        },
        "photometric": {
            "ward": {
                "lobe_observed": True,
                "mode": "per_pixel",
                "params": {"rho_s": 0.03, "beta": float(s.beta)},
            }
        },
    }
    write_json_atomic(tmp / "result.json", result)
    safety.write_marker(tmp, "reconstruction", command="python -m scripts.bench.viewer")
    if out.exists():
        shutil.rmtree(out)
    os.rename(tmp, out)
    return out


def launch_headless(playwright, profile, executable, **options):
    """A persistent headless Chromium context with :data:`LAUNCH_ARGS`.

    Parameters
    ----------
    playwright : playwright.sync_api.Playwright
        The running Playwright.
    profile : str or Path
        The profile folder (a new empty one).
    executable : str
        The Chromium binary (the system's).
    **options
        Further options of ``launch_persistent_context`` (viewport and the like).

    Returns
    -------
    playwright.sync_api.BrowserContext
    """
    return playwright.chromium.launch_persistent_context(
        profile, executable_path=executable, headless=True, args=LAUNCH_ARGS, **options
    )


def _chromium() -> str:
    path = shutil.which("chromium") or "/usr/bin/chromium"
    if not os.path.exists(path):
        raise SystemExit("bench_viewer: Debian's chromium is needed (apt-get install chromium)")
    return path


def measure(index: Path, repeats: int) -> list[dict]:
    from playwright.sync_api import sync_playwright

    ready = (
        "() => window.reliefscanViewer && (window.reliefscanViewer.ready || "
        "window.reliefscanViewer.error)"
    )
    runs = []
    with sync_playwright() as p:
        for _ in range(repeats):
            profile = tempfile.mkdtemp(prefix="reliefscan-bench-")
            ctx = launch_headless(
                p,
                profile,
                _chromium(),
                viewport={"width": 1600, "height": 1000},
                device_scale_factor=1,
            )
            try:
                ctx.set_offline(True)
                page = ctx.new_page()
                errors = []
                page.on(
                    "console",
                    lambda m, errors=errors: errors.append(m.text) if m.type == "error" else None,
                )
                page.goto(index.resolve().as_uri(), wait_until="commit")
                page.wait_for_function(ready, timeout=600_000, polling=20)
                t = page.evaluate("() => window.reliefscanViewer.timing")
                r = {
                    "open_s": t["firstPicture"] / 1000.0,
                    "first_ready_s": t["firstReady"] / 1000.0,
                    "view": page.evaluate("() => window.reliefscanViewer.view"),
                }
                page.wait_for_function(
                    "() => window.reliefscanViewer.levelsComplete", timeout=600_000, polling=50
                )
                r["all_whole_levels_s"] = (
                    page.evaluate("() => window.reliefscanViewer.timing.levelsComplete") / 1000.0
                )

                def timed(action, page=page) -> float:
                    t0 = time.perf_counter()
                    action()
                    page.wait_for_function(ready, timeout=600_000, polling=20)
                    page.evaluate("() => window.reliefscanViewer.sync()")
                    return time.perf_counter() - t0

                def light(theta, page=page):  # one change (the polar angle, azimuth 0): a frame
                    def act():
                        page.fill("#theta", str(theta))
                        page.press("#theta", "Enter")

                    return act

                r["light_change_fit_s"] = timed(light(78))
                r["drag_fit_fps"] = drag_fps(page)
                r["zoom_1to1_s"] = timed(lambda page=page: page.click("#zoom-1"))
                r["view_1to1"] = page.evaluate("() => window.reliefscanViewer.view")
                r["light_change_1to1_s"] = timed(light(60))
                r["console_errors"] = errors
                runs.append(r)
            finally:
                ctx.close()
                shutil.rmtree(profile, ignore_errors=True)
    return runs


def drag_fps(page, moves: int = 20) -> float:
    """Frames per second while the light is dragged round the hemisphere widget (the page
    draws at half resolution meanwhile); each move waits for the frame it caused."""
    import math

    box = page.locator("#hemisphere").bounding_box()
    cx, cy = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
    page.mouse.move(cx + 60, cy)
    page.mouse.down()
    f0 = page.evaluate("() => window.reliefscanViewer.frames")
    t0 = time.perf_counter()
    for k in range(moves):
        a = math.radians(9 * k)
        page.mouse.move(cx + 60 * math.cos(a), cy - 60 * math.sin(a))
        page.evaluate(
            "() => new Promise(r => requestAnimationFrame(() => requestAnimationFrame(r)))"
        )
    dt = time.perf_counter() - t0
    frames = page.evaluate("() => window.reliefscanViewer.frames") - f0
    page.mouse.up()
    page.wait_for_function("() => window.reliefscanViewer.ready", timeout=600_000)
    return frames / dt


def _shape(text: str) -> tuple[int, int]:
    h, w = (int(v) for v in text.lower().split("x"))
    return h, w


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m scripts.bench.viewer", description=__doc__.split("\n\n")[0]
    )
    ap.add_argument(
        "--work-dir", type=Path, default=Path(tempfile.gettempdir()) / "reliefscan-bench-viewer"
    )
    ap.add_argument(
        "--shape", type=_shape, default=(3648, 5472), help="ROWSxCOLS (default 3648x5472)"
    )
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    from acquisition.export.viewer import write_viewer

    H, W = args.shape
    out = args.work_dir / f"out_{H}x{W}"
    report = {
        "shape": [H, W],
        "megapixels": H * W / 1e6,
        "machine": platform.machine(),
        "cpus": os.cpu_count(),
        "python": platform.python_version(),
    }
    if not (out / "height.tif").is_file():
        t = time.perf_counter()
        synthesize(out, (H, W))
        report["synthesize_s"] = time.perf_counter() - t
    t = time.perf_counter()
    index = write_viewer(out, overwrite=True)
    report["write_viewer_s"] = time.perf_counter() - t
    files = [f for f in (out / "viewer").rglob("*") if f.is_file()]
    report["viewer_files"] = len(files)
    report["viewer_mb"] = sum(f.stat().st_size for f in files) / 1e6
    try:
        report["chromium"] = subprocess.run(
            [_chromium(), "--version"], capture_output=True, text=True, timeout=60
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        report["chromium"] = None
    runs = measure(index, args.repeats)
    report["runs"] = runs
    for k in (
        "open_s",
        "all_whole_levels_s",
        "light_change_fit_s",
        "drag_fit_fps",
        "zoom_1to1_s",
        "light_change_1to1_s",
    ):
        report[f"median_{k}"] = statistics.median(r[k] for r in runs)
    print(json.dumps({k: v for k, v in report.items() if k != "runs"}, indent=1))
    if args.json:
        args.json.write_text(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
