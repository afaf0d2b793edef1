"""``reliefscan paper``: the paper's Section 4 experiments on the simulated rig, side by side.

Simulates the paper's four targets with the paper's rig (26.8 µm pitch, 35.8° polar angle, 12
azimuths 30° apart; :class:`~acquisition.simulator.scan.SimulationConfig` defaults), reconstructs
each with the default pipeline, evaluates it (:mod:`acquisition.evaluation`) and lines our
figures up with the published ones (Hahn, Baldwin & Duncan 2007, Section 4):

* mouseball (22.7 mm, Lambertian): structured light mean absolute height deviation 67 µm, std 85 µm,
  98 % within 0.2 mm; final surface 59 µm / 76 µm, 98 % within 0.2 mm; final normals' angular
  error mean 3.3°, std 4.8°;
* painted ball bearing (12.7 mm): the Lambertian component of its fitted BRDF ≈ 0.22; the
  Lambertian normals are grossly misshapen and the Ward fit restores them (reconstructed with the
  paper's single global BRDF, and once more with the Lambertian model for the comparison);
* flat block: height std over 2 × 2 mm 9 µm (structured light) and 2 µm (final);
* tablet: final wedge depths within ~50 µm of the structured-light groove depth.

The paper measured real hardware; the simulator is cleaner than that hardware (see the README),
so "ours" is expected to be better, and each row says whether it is at least as good.
"""

from __future__ import annotations

import shutil
import tempfile
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable

from ..errors import ReliefscanError
from ..simulator.targets import TARGETS  # the one list of simulated targets

PAPER_PITCH_MM = 0.0268

Message = Callable[[str], None]


@dataclass(frozen=True)
class Row:
    """One published figure and where ours is found in the evaluation of its target."""

    target: str
    quantity: str
    paper: float
    unit: str
    better: str  # "lower" | "higher" | "near": how ours compares with the paper's
    ours: Callable[[dict], float | None] = field(repr=False, compare=False)
    note: str = ""


def _get(d, *keys):
    for k in keys:
        if not isinstance(d, dict) or k not in d:
            return None
        d = d[k]
    return d


def _um(v):
    return None if v is None else 1000.0 * v


def _pct(v):
    return None if v is None else 100.0 * v


ROWS: tuple[Row, ...] = (
    Row(
        "mouseball",
        "structured light mean absolute height deviation",
        67,
        "µm",
        "lower",
        lambda e: _um(_get(e, "sphere", "structured_light", "deviation", "mean_abs_mm")),
    ),
    Row(
        "mouseball",
        "structured light height deviation std",
        85,
        "µm",
        "lower",
        lambda e: _um(_get(e, "sphere", "structured_light", "deviation", "std_mm")),
    ),
    Row(
        "mouseball",
        "structured light: share within 0.2 mm",
        98,
        "%",
        "higher",
        lambda e: _pct(_get(e, "sphere", "structured_light", "deviation", "within_0.2mm")),
    ),
    Row(
        "mouseball",
        "final surface mean absolute height deviation",
        59,
        "µm",
        "lower",
        lambda e: _um(_get(e, "sphere", "final", "deviation", "mean_abs_mm")),
    ),
    Row(
        "mouseball",
        "final surface height deviation std",
        76,
        "µm",
        "lower",
        lambda e: _um(_get(e, "sphere", "final", "deviation", "std_mm")),
    ),
    Row(
        "mouseball",
        "final surface: share within 0.2 mm",
        98,
        "%",
        "higher",
        lambda e: _pct(_get(e, "sphere", "final", "deviation", "within_0.2mm")),
    ),
    Row(
        "mouseball",
        "final normals angular error mean",
        3.3,
        "°",
        "lower",
        lambda e: _get(e, "sphere", "normals_top_half", "normals_deg", "mean"),
    ),
    Row(
        "mouseball",
        "final normals angular error std",
        4.8,
        "°",
        "lower",
        lambda e: _get(e, "sphere", "normals_top_half", "normals_deg", "std"),
    ),
    Row(
        "ballbearing",
        "Lambertian component ρ_L of the Ward BRDF",
        0.22,
        "",
        "near",
        lambda e: _get(e, "ward", "rho_L"),
        note="simulated truth 0.22",
    ),
    Row(
        "ballbearing",
        'Lambertian normals angular error mean ("grossly misshapen")',
        float("nan"),
        "°",
        "higher",
        lambda e: _get(e, "lambertian_normals", "mean"),
        note="paper: a figure, no number",
    ),
    Row(
        "ballbearing",
        'Ward normals angular error mean ("much improved")',
        float("nan"),
        "°",
        "lower",
        lambda e: _get(e, "regions_photometric", "object", "normals_deg", "mean"),
        note="paper: a figure, no number",
    ),
    Row(
        "flat",
        "structured light height std over 2 × 2 mm",
        9,
        "µm",
        "lower",
        lambda e: _um(_get(e, "block", "structured_light", "std_mm")),
    ),
    Row(
        "flat",
        "final surface height std over 2 × 2 mm",
        2,
        "µm",
        "lower",
        lambda e: _um(_get(e, "block", "final", "std_mm")),
    ),
    Row(
        "tablet",
        "largest final − structured-light wedge depth difference (absolute)",
        50,
        "µm",
        "lower",
        lambda e: _um(_get(e, "tablet", "wedge_summary", "final_minus_sl_mm", "max_abs")),
        note="paper: within ~50 µm",
    ),
    Row(
        "tablet",
        "largest final wedge depth error (absolute)",
        float("nan"),
        "µm",
        "lower",
        lambda e: _um(_get(e, "tablet", "wedge_summary", "final_error_mm", "max_abs")),
        note="needs the truth: simulator only",
    ),
    Row(
        "tablet",
        "final surface RMS height error",
        float("nan"),
        "µm",
        "lower",
        lambda e: _um(_get(e, "tablet", "rms_mm", "final")),
        note="needs the truth: simulator only",
    ),
)


def _verdict(row: Row, ours: float | None) -> bool | None:
    import math

    if ours is None or math.isnan(row.paper):
        return None
    if row.better == "lower":
        return ours <= row.paper
    if row.better == "higher":
        return ours >= row.paper
    return abs(ours - row.paper) <= 0.1 * abs(row.paper)


def run_paper(
    work_dir: str | Path | None = None,
    *,
    targets=TARGETS,
    pitch_mm: float = PAPER_PITCH_MM,
    seed: int = 0,
    keep: bool = False,
    message: Message | None = None,
) -> dict:
    """Simulate, reconstruct and evaluate the paper's targets; return the side-by-side report.

    Parameters
    ----------
    work_dir : folder for the scans and outputs (``TARGET/scan``, ``TARGET/out``); default a
        temporary folder, removed at the end unless ``keep``
    targets : which of :data:`TARGETS`
    pitch_mm : pixel pitch on the object (the paper's 26.8 µm; coarser is faster but is not the
        paper's rig, and the report says so)
    seed : simulation noise seed
    message : called with one line per step (progress)

    Returns
    -------
    dict with ``rows`` (target, quantity, unit, paper, ours, at_least_as_good, note),
    ``evaluations`` per target, ``timings_s`` and ``settings``.
    """
    from ..export.outputs import Maps
    from ..reconstruction.pipeline import (
        FusionConfig,
        PhotometricConfig,
        ReconstructConfig,
        reconstruct,
    )
    from ..simulator import quick_config, simulate
    from .metrics import evaluate

    unknown = [t for t in targets if t not in TARGETS]
    if unknown:
        raise ReliefscanError(
            f"unknown target(s) {', '.join(unknown)}; expected {', '.join(TARGETS)}"
        )
    say = message or (lambda s: None)
    temp = work_dir is None
    base = Path(tempfile.mkdtemp(prefix="reliefscan-paper-")) if temp else Path(work_dir)
    from .. import safety

    safety.check_output(base, partial=False, allow_nonempty=True)
    for target in targets:  # before any work: what would be replaced must be our own
        scan, out = base / target / "scan", base / target / "out"
        if not (scan / "scan.json").is_file():
            safety.check_output(scan, kinds=("simulated-scan",), overwrite=True)
        safety.check_output(out, [safety.Input(scan, "scan folder", whole=True)], overwrite=True)
    base.mkdir(parents=True, exist_ok=True)
    evaluations: dict[str, dict] = {}
    timings: dict[str, dict] = {}
    try:
        for target in targets:
            scan, out = base / target / "scan", base / target / "out"
            t = time.perf_counter()
            cfg = quick_config(target, pitch_mm, seed=seed)
            if not (scan / "scan.json").is_file():
                say(f"{target}: simulating at {1000 * pitch_mm:.1f} µm ...")
                simulate(scan, cfg, overwrite=True)
            t_sim = time.perf_counter() - t
            config = ReconstructConfig()
            if target == "ballbearing":  # the paper's method: one Ward BRDF over the object
                config = replace(
                    config, photometric=replace(config.photometric, ward_mode="global")
                )
            say(f"{target}: reconstructing ...")
            t = time.perf_counter()
            rec = reconstruct(scan, out, config, overwrite=True)
            t_rec = time.perf_counter() - t
            ev = evaluate(out, scan, report_dir=out / "evaluation")
            if target == "ballbearing":
                ward = rec.result.get("photometric", {}).get("ward", {})
                ev["ward"] = {"mode": ward.get("mode"), **ward.get("params", {})}
                say(f"{target}: reconstructing with the Lambertian model for comparison ...")
                lam_cfg = replace(
                    config,
                    photometric=PhotometricConfig(model="lambertian"),
                    fusion=FusionConfig(enabled=False),
                )
                lam = reconstruct(
                    scan, None, lam_cfg
                )  # no fusion: its normals are the photometric ones
                lam_ev = evaluate(Maps(lam.normals, lam.albedo, lam.mask, lam.result), scan)
                ev["lambertian_normals"] = lam_ev["regions"]["object"]["normals_deg"]
            timings[target] = {
                "simulate": t_sim,
                "reconstruct": t_rec,
                "reconstruct_stages": rec.result.get("timings_s", {}),
            }
            evaluations[target] = ev
            say(f"{target}: done ({t_sim:.0f} s simulate, {t_rec:.0f} s reconstruct)")
    finally:
        if temp and not keep:
            shutil.rmtree(base, ignore_errors=True)
    rows = []
    for row in ROWS:
        if row.target not in evaluations:
            continue
        ours = row.ours(evaluations[row.target])
        rows.append(
            {
                "target": row.target,
                "quantity": row.quantity,
                "unit": row.unit,
                "paper": None if row.paper != row.paper else row.paper,
                "ours": ours,
                "at_least_as_good": _verdict(row, ours),
                "note": row.note,
            }
        )
    return {
        "rows": rows,
        "evaluations": evaluations,
        "timings_s": timings,
        "settings": {
            "pixel_pitch_mm": pitch_mm,
            "paper_pitch": abs(pitch_mm - PAPER_PITCH_MM) < 1e-9,
            "seed": seed,
            "targets": list(targets),
            "work_dir": None if temp and not keep else str(base),
        },
    }


def _fmt(v, unit: str) -> str:
    if v is None:
        return "—"
    if unit == "%":
        return f"{v:.1f} %"
    if unit == "µm":
        return f"{v:.2f} µm" if v < 100 else f"{v:.0f} µm"
    if unit == "°":
        return f"{v:.3f}°"
    return f"{v:.4f}"


def markdown_table(report: dict) -> str:
    """The side-by-side table as GitHub markdown."""
    s = report["settings"]
    lines = [
        f"Simulated rig at {1000 * s['pixel_pitch_mm']:.1f} µm pitch"
        + ("" if s["paper_pitch"] else " (NOT the paper's 26.8 µm)")
        + ", 35.8° polar angle, 12 azimuths; "
        "paper: Hahn, Baldwin & Duncan 2007, Section 4 (real hardware).",
        "",
        "| target | quantity | paper | reliefscan | at least as good |",
        "|---|---|---|---|---|",
    ]
    for r in report["rows"]:
        paper = _fmt(r["paper"], r["unit"]) if r["paper"] is not None else "—"
        if r["note"]:
            paper = f"{paper} ({r['note']})" if r["paper"] is not None else r["note"]
        verdict = {True: "yes", False: "**no**", None: ""}[r["at_least_as_good"]]
        ours = _fmt(r["ours"], r["unit"])
        lines.append(f"| {r['target']} | {r['quantity']} | {paper} | {ours} | {verdict} |")
    return "\n".join(lines)
