"""Scan a list of objects and reconstruct each: an example of a scripted session.

::

    python -m scripts.scan_objects --rig rig.toml --out session/ YBC_1234 YBC_1235
    python -m scripts.scan_objects --rig "sim:{name},pitch=0.5,no_color,periods=2" \\
        --out demo/ tablet mouseball flat

Each object gets ``OUT/NAME/scan`` (format v1) and ``OUT/NAME/reconstruction``.
``{name}`` in ``--rig`` is replaced by the object's name (one simulated target
per object); otherwise one rig serves all objects.  Run it again after an
interruption: finished objects are skipped, an interrupted scan is resumed, and
the rest follow.  On a real rig the operator is asked (at the terminal) to put
each object, the background and the calibration plate in place.

The same in Python::

    from acquisition.capture.rig import open_rig
    from acquisition.capture.run import run_scan
    from acquisition.reconstruction.pipeline import reconstruct

    with open_rig("rig.toml") as rig:
        for name in ["YBC_1234", "YBC_1235"]:
            run_scan(rig, None, f"session/{name}/scan", resume=True,
                     metadata={"object": name},
                     progress=lambda done, total, cap: print(f"{name}: {done}/{total}"))
            reconstruct(f"session/{name}/scan", f"session/{name}/reconstruction")
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path
from typing import Callable

ObjectProgress = Callable[[int, int, str, str], None]


def scan_objects(
    rig_source: str,
    names: list[str],
    out: str | os.PathLike,
    *,
    plan=None,
    reconstruct: bool = True,
    frame_progress=None,
    object_progress: ObjectProgress | None = None,
    operator=None,
) -> list[dict]:
    """Scan (resumably) and reconstruct each object; return one summary dict per object.

    Parameters
    ----------
    rig_source : str
        Rig file or ``sim:`` spec; ``{name}`` is replaced by the object's name
        (and the rig then reopened per object).
    names : list of str
        Object names (folder names under ``out``).
    out : path
        Session folder.
    plan : Plan, optional
    reconstruct : bool
        Run :func:`acquisition.reconstruction.pipeline.reconstruct` after each scan.
    frame_progress : callable, optional
        ``frame_progress(name, done, total, capture)`` per frame.
    object_progress : callable, optional
        ``object_progress(i, n, name, stage)`` with stage ``scan``, ``reconstruct``,
        ``done`` or ``skipped``.
    operator : callable, optional
        ``operator(scene, message)`` for a real rig (default: ask at the terminal).
    """
    from acquisition.capture.rig import open_rig
    from acquisition.capture.run import run_scan
    from acquisition.capture.sequence import console_operator

    out = Path(out)
    per_object = "{name}" in rig_source
    shared = None if per_object else open_rig(rig_source)
    summaries = []
    try:
        for i, name in enumerate(names):
            scan_dir, rec_dir = out / name / "scan", out / name / "reconstruction"
            report = object_progress or (lambda *a: None)
            if (rec_dir / "result.json").exists() or (
                not reconstruct and (scan_dir / "scan.json").exists()
            ):
                report(i, len(names), name, "skipped")
                summaries.append({"name": name, "skipped": True})
                continue
            rig = open_rig(rig_source.replace("{name}", name)) if per_object else shared
            try:
                report(i, len(names), name, "scan")

                def ask(scene, message, name=name):
                    if scene == "object":
                        message = f"Object {name!r}: {message}"
                    (operator or console_operator)(scene, message)

                t = time.perf_counter()
                result = run_scan(
                    rig,
                    plan,
                    scan_dir,
                    resume=True,
                    metadata={"object": name},
                    operator=ask if rig.needs_operator else None,
                    progress=(lambda d, n, c, name=name: frame_progress(name, d, n, c))
                    if frame_progress
                    else None,
                )
                summary = {
                    "name": name,
                    "scan": str(scan_dir),
                    "frames": result.total,
                    "restored": result.restored,
                    "scan_s": time.perf_counter() - t,
                }
            finally:
                if per_object:
                    rig.close()
            if reconstruct:
                from acquisition.reconstruction.pipeline import reconstruct as run_reconstruct

                report(i, len(names), name, "reconstruct")
                t = time.perf_counter()
                run_reconstruct(scan_dir, rec_dir, overwrite=True)
                summary.update(reconstruction=str(rec_dir), reconstruct_s=time.perf_counter() - t)
            report(i, len(names), name, "done")
            summaries.append(summary)
    finally:
        if shared is not None:
            shared.close()
    return summaries


def main(argv: list[str] | None = None) -> int:
    os.environ.setdefault("ENABLE_TAICHI_HEADER_PRINT", "0")
    os.environ.setdefault("TI_SKIP_VERSION_CHECK", "ON")
    p = argparse.ArgumentParser(prog="scan_objects", description=__doc__.split("::")[0].strip())
    p.add_argument("names", nargs="+", help="object names (one folder each)")
    p.add_argument("--rig", required=True, help="rig TOML or sim:TARGET spec ({name} = object)")
    p.add_argument("--out", required=True, type=Path, help="session folder")
    p.add_argument("--plan", type=Path, default=None, help="plan TOML")
    p.add_argument("--no-reconstruct", action="store_true", help="scan only")
    p.add_argument("--arch", default=None, help="Taichi backend (default cpu)")
    p.add_argument("-q", "--quiet", action="store_true")
    args = p.parse_args(argv)

    from acquisition.capture.plan import load_plan
    from acquisition.errors import ReliefscanError
    from kernels import runtime

    runtime.init(args.arch)

    def on_object(i, n, name, stage):
        if not args.quiet:
            print(f"[{i + 1}/{n}] {name}: {stage}", file=sys.stderr, flush=True)

    last = {}

    def on_frame(name, done, total, cap):
        # a line every 10% (progress bars belong to terminals; this works in logs too)
        step = max(1, total // 10)
        if not args.quiet and (done == total or done // step != last.get(name, -1)):
            last[name] = done // step
            print(f"      {name}: frame {done}/{total} ({cap.label})", file=sys.stderr, flush=True)

    try:
        plan = load_plan(args.plan) if args.plan else None
        summaries = scan_objects(
            args.rig,
            args.names,
            args.out,
            plan=plan,
            reconstruct=not args.no_reconstruct,
            frame_progress=on_frame,
            object_progress=on_object,
        )
    except KeyboardInterrupt:
        print("scan_objects: interrupted; run the same command again to continue", file=sys.stderr)
        return 130
    except ReliefscanError as exc:
        print(f"scan_objects: error: {str(exc).splitlines()[0]}", file=sys.stderr)
        print("run the same command again to continue", file=sys.stderr)
        return 2
    if not args.quiet:
        for s in summaries:
            if s.get("skipped"):
                print(f"{s['name']}: already done")
            else:
                print(
                    f"{s['name']}: {s['frames']} frames in {s['scan']}"
                    + (
                        f", reconstruction in {s['reconstruction']}"
                        if "reconstruction" in s
                        else ""
                    )
                )
    return 0


if __name__ == "__main__":
    sys.exit(main())
