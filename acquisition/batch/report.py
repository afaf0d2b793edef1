"""The collection report: ``OUTROOT/collection.json``, ``collection.csv`` and ``index.html``.

One record per item (see :func:`acquisition.batch.batch`): its status (``ok``: reconstructed
now; ``skipped``: already done, its figures read from its ``result.json``; ``failed``; ``pending``
when the run was interrupted before it), timings, the key figures of its ``result.json``
(:func:`figures`) and its error.  ``index.html`` is a static page (no script or style from
anywhere else: it opens from the disk, offline) with a relit thumbnail, the figures and links
to each item's output folder and viewer; a click on a column header sorts by it.
"""

from __future__ import annotations

import csv
import html
import io
import math
import os
import time
from pathlib import Path

import numpy as np

from kernels.frames import light_direction

__all__ = [
    "figures",
    "write_thumbnail",
    "write_report",
    "CSV_COLUMNS",
    "THUMBNAIL_SIDE",
    "thumbnail_path",
]

THUMBNAIL_SIDE = 192
"""The longer side of a thumbnail, in pixels."""
THUMBNAIL_LIGHT = (45.0, 35.0)
"""(azimuth, elevation) in degrees of the thumbnail's light: from the upper right, low enough
for the relief to throw shadows."""

CSV_COLUMNS = (
    "object",
    "face",
    "status",
    "exit_class",
    "exit_status",
    "attempts",
    "seconds",
    "reconstruct_s",
    "valid_fraction",
    "sl_hole_fraction",
    "brdf_model",
    "ward_rho_s",
    "ward_beta",
    "albedo_median",
    "residual_rms_median",
    "fusion_normal_sigma_deg",
    "image_width",
    "image_height",
    "pixel_pitch_mm",
    "scan",
    "out",
    "error",
)


def _num(v):
    return (
        float(v)
        if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
        else None
    )


def figures(result: dict | None) -> dict:
    """The key figures of a reconstruction's result.json (None where a figure does not apply)."""
    r = result or {}
    ph = r.get("photometric") or {}
    sl = r.get("structured_light") or {}
    fu = r.get("fusion") or {}
    ward = ph.get("ward") or {}
    params = ward.get("params") or {}
    lobe = bool(ward.get("lobe_observed"))
    size = (r.get("scan") or {}).get("image_size") or [None, None]
    return {
        "valid_fraction": _num(
            (r.get("checks") or {}).get("valid_fraction_of_object", ph.get("valid_fraction"))
        ),
        "sl_hole_fraction": _num(sl.get("hole_fraction")),
        "brdf_model": ph.get("model"),
        "ward_rho_s": _num(params.get("rho_s")) if lobe else None,
        "ward_beta": _num(params.get("beta")) if lobe else None,
        "albedo_median": _num((ph.get("albedo") or {}).get("median")),
        "residual_rms_median": _num(ph.get("residual_rms_median")),
        "fusion_normal_sigma_deg": _num(fu.get("normal_sigma_deg")),
        "reconstruct_s": _num((r.get("timings_s") or {}).get("total")),
        "image_height": size[0],
        "image_width": size[1],
        "pixel_pitch_mm": _num((r.get("scan") or {}).get("pixel_pitch_mm")),
    }


def thumbnail_path(outroot: Path, obj: str, face: str) -> Path:
    return Path(outroot) / "thumbnails" / obj / f"{face}.png"


def _shade(normals: np.ndarray, albedo: np.ndarray, valid: np.ndarray) -> np.ndarray:
    az, el = THUMBNAIL_LIGHT
    light = light_direction(90.0 - el, az)
    shade = np.clip(normals @ light, 0.0, None)
    a = albedo if albedo.ndim == 3 else albedo[..., None]
    img = a * (0.1 + 0.9 * shade[..., None])
    img[~valid] = 0.0
    return img if img.shape[-1] == 3 else np.repeat(img, 3, axis=-1)


def write_thumbnail(out: Path, path: Path) -> Path:
    """A relit thumbnail of the reconstruction ``out``: the fused surface rendered with cast
    shadows (:func:`kernels.relight.render_relit` with :func:`acquisition.export.render.output_normals`,
    as ``reliefscan render``) when there is a height map, else the normal map shaded under the
    same light; scaled to :data:`THUMBNAIL_SIDE`, written atomically as an 8-bit sRGB PNG."""
    import cv2

    from acquisition.export.outputs import decode_normals
    from acquisition.scan.imageio import read_image, write_png
    from kernels.relight import render_relit, to_png8

    out = Path(out)
    if (out / "height.tif").is_file():
        from acquisition.export.render import _load, output_normals

        height, pitch, color, _ = _load(out)
        img = render_relit(
            height,
            pitch,
            color,
            THUMBNAIL_LIGHT[0],
            THUMBNAIL_LIGHT[1],
            normals=output_normals(out, height, pitch),
        )
    else:
        normals, valid = decode_normals(read_image(out / "normals.png"))
        albedo = read_image(out / "albedo.png").astype(np.float32) / 65535.0
        img = _shade(normals, albedo, valid)
    h, w = img.shape[:2]
    s = THUMBNAIL_SIDE / max(h, w)
    size = (max(1, round(w * s)), max(1, round(h * s)))
    img = cv2.resize(
        np.ascontiguousarray(img, dtype=np.float32),
        size,
        interpolation=cv2.INTER_AREA if s < 1 else cv2.INTER_NEAREST,
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    return write_png(path, to_png8(np.clip(img, 0.0, 1.0)), fsync=False)


def _row(rec: dict) -> dict:
    row = {k: rec.get(k) for k in CSV_COLUMNS}
    row.update({k: v for k, v in (rec.get("figures") or {}).items() if k in CSV_COLUMNS})
    return row


def _csv_text(records) -> str:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=CSV_COLUMNS, lineterminator="\n")
    w.writeheader()
    for rec in records:
        w.writerow(
            {
                k: ("" if v is None else f"{v:.6g}" if isinstance(v, float) else v)
                for k, v in _row(rec).items()
            }
        )
    return buf.getvalue()


_CSS = """
body{font:14px/1.4 system-ui,sans-serif;margin:1.5em;color:#222;background:#fafafa}
h1{font-size:1.4em;margin:0 0 .3em}p.sum{margin:.2em 0 1em;color:#444}
table{border-collapse:collapse;background:#fff}
th,td{border:1px solid #ddd;padding:4px 8px;text-align:left;vertical-align:middle}
th{background:#eee;cursor:pointer;user-select:none;white-space:nowrap;position:sticky;top:0}
th.asc::after{content:" \\25B2"}th.desc::after{content:" \\25BC"}
td.n{text-align:right;font-variant-numeric:tabular-nums}
td.err{max-width:32em;color:#a00;font-size:12px}
img{display:block;max-width:192px;max-height:192px;image-rendering:auto}
.ok{color:#070}.skipped{color:#555}.failed{color:#b00;font-weight:bold}.pending{color:#a60}
"""

_JS = """
document.querySelectorAll('th[data-k]').forEach(function(th,ci){
 th.addEventListener('click',function(){
  var tb=document.querySelector('tbody'),rows=Array.from(tb.rows),
      num=th.dataset.t==='n',asc=!th.classList.contains('asc');
  document.querySelectorAll('th').forEach(function(h){h.classList.remove('asc','desc')});
  th.classList.add(asc?'asc':'desc');
  var i=th.cellIndex;
  rows.sort(function(a,b){
   var x=a.cells[i].dataset.v,y=b.cells[i].dataset.v;
   if(num){x=x===''?NaN:+x;y=y===''?NaN:+y;
    if(isNaN(x)&&isNaN(y))return 0;if(isNaN(x))return 1;if(isNaN(y))return -1;
    return asc?x-y:y-x}
   return asc?x.localeCompare(y):y.localeCompare(x)});
  rows.forEach(function(r){tb.appendChild(r)});
 });
});
"""

_COLUMNS = (  # (key, header, numeric, format)
    ("object", "object", False, None),
    ("face", "face", False, None),
    ("status", "status", False, None),
    ("valid_fraction", "valid %", True, lambda v: f"{100 * v:.1f}"),
    ("sl_hole_fraction", "SL holes %", True, lambda v: f"{100 * v:.2f}"),
    ("brdf_model", "BRDF", False, None),
    ("ward_rho_s", "Ward ρs", True, lambda v: f"{v:.3g}"),
    ("ward_beta", "Ward β", True, lambda v: f"{v:.3g}"),
    ("albedo_median", "albedo", True, lambda v: f"{v:.3f}"),
    ("residual_rms_median", "PS residual", True, lambda v: f"{v:.2g}"),
    ("fusion_normal_sigma_deg", "normal σ °", True, lambda v: f"{v:.3g}"),
    ("seconds", "time s", True, lambda v: f"{v:.1f}"),
)


def _cell(value, numeric: bool, fmt) -> str:
    if value is None or value == "":
        return f'<td{" class=n" if numeric else ""} data-v="">–</td>'
    shown = fmt(value) if fmt else str(value)
    cls = (
        " class=n"
        if numeric
        else (
            f' class="{html.escape(str(value))}"'
            if value in ("ok", "skipped", "failed", "pending")
            else ""
        )
    )
    return f'<td{cls} data-v="{html.escape(str(value))}">{html.escape(shown)}</td>'


def _html(records, summary: dict, outroot: Path) -> str:
    head = (
        ["<th>thumbnail</th>"]
        + [
            f'<th data-k="{k}" data-t="{"n" if n else "s"}">{html.escape(h)}</th>'
            for k, h, n, _ in _COLUMNS
        ]
        + ["<th>links</th>", '<th data-k="error" data-t="s">error</th>']
    )
    body = []
    for rec in records:
        row = _row(rec)
        row["seconds"] = rec.get("seconds")
        thumb = rec.get("thumbnail_rel")
        img = (
            f'<img src="{html.escape(thumb)}" alt="{html.escape(rec["key"])}" loading="lazy">'
            if thumb and (outroot / thumb).is_file()
            else ""
        )
        cells = [f"<td>{img}</td>"] + [_cell(row.get(k), n, f) for k, _, n, f in _COLUMNS]
        links = []
        if rec.get("status") in ("ok", "skipped"):
            links.append(f'<a href="{html.escape(rec["out_rel"])}/">output</a>')
        if rec.get("viewer_rel"):
            links.append(f'<a href="{html.escape(rec["viewer_rel"])}">viewer</a>')
        cells.append(f"<td>{' · '.join(links)}</td>")
        err = rec.get("error") or ""
        if rec.get("exit_class"):
            err = f"[{rec['exit_class']}] {err}"
        cells.append(f'<td class=err data-v="{html.escape(err)}">{html.escape(err)}</td>')
        body.append("<tr>" + "".join(cells) + "</tr>")
    counts = ", ".join(f"{v} {k}" for k, v in summary["counts"].items() if v)
    return (
        "<!DOCTYPE html>\n<html lang=en><head><meta charset=utf-8>"
        f"<title>reliefscan batch: {html.escape(summary['collection'])}</title>"
        f"<style>{_CSS}</style></head><body>"
        f"<h1>{html.escape(Path(summary['collection']).name)}</h1>"
        f"<p class=sum>{len(records)} items: {html.escape(counts)}. Run finished "
        f"{html.escape(summary['finished'])} in {summary['seconds']:.1f} s on "
        f"{html.escape(str(summary.get('cluster') or 'no cluster (nothing to run)'))}. "
        "Click a column header to sort.</p>"
        f"<table><thead><tr>{''.join(head)}</tr></thead><tbody>\n"
        + "\n".join(body)
        + f"\n</tbody></table><script>{_JS}</script></body></html>\n"
    )


def write_report(outroot: Path, records: list, summary: dict) -> dict:
    """Write collection.json, collection.csv and index.html into ``outroot`` (each atomically);
    returns their paths."""
    from acquisition.export.outputs import json_safe
    from acquisition.scan.imageio import write_bytes_atomic, write_json_atomic

    outroot = Path(outroot)
    for rec in records:
        thumb = thumbnail_path(outroot, rec["object"], rec["face"])
        rec["thumbnail_rel"] = (
            os.path.relpath(thumb, outroot)
            if rec.get("status") in ("ok", "skipped") and thumb.is_file()
            else None
        )
        viewer = Path(rec["out"]) / "viewer" / "index.html"
        rec["viewer_rel"] = (
            os.path.relpath(viewer, outroot)
            if rec.get("status") in ("ok", "skipped") and viewer.is_file()
            else None
        )
    doc = {
        "format": "reliefscan-collection-report",
        "format_version": 1,
        **summary,
        "written": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "items": [{k: v for k, v in rec.items() if k != "result"} for rec in records],
    }
    paths = {
        "json": outroot / "collection.json",
        "csv": outroot / "collection.csv",
        "html": outroot / "index.html",
    }
    write_json_atomic(paths["json"], json_safe(doc), fsync=False)
    write_bytes_atomic(paths["csv"], _csv_text(records).encode(), fsync=False)
    write_bytes_atomic(paths["html"], _html(records, summary, outroot).encode(), fsync=False)
    return paths
