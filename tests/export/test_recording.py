"""Rerun recordings of a reconstruction (reconstruct --rrd) read back entity by entity."""

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from scripts.cli import main


@pytest.fixture(scope="module")
def flat_scan(tmp_path_factory):
    """A tiny flat-block scan with fringes (so structured light and fusion run) and colour."""
    from acquisition.simulator import quick_config, simulate

    return simulate(tmp_path_factory.mktemp("rec") / "scan", quick_config("flat", 0.4))


def _read(rrd: Path) -> dict:
    """entity path → {archetypes, rows, timelines: {name: [values]}, formats, meter, ...}."""
    from rerun.chunk import RrdReader

    entities: dict = {}
    for chunk in RrdReader(rrd).stream():
        rb = chunk.to_record_batch()
        e = entities.setdefault(
            chunk.entity_path.lstrip("/"),
            {"archetypes": set(), "rows": 0, "timelines": {}, "columns": {}},
        )
        e["rows"] += chunk.num_rows
        for name in chunk.timeline_names:
            e["timelines"].setdefault(name, []).extend(rb.column(name).to_pylist())
        for field in rb.schema:
            meta = field.metadata or {}
            arch = meta.get(b"rerun:archetype")
            if arch is not None:
                e["archetypes"].add(arch.decode().rsplit(".", 1)[-1])
                e["columns"].setdefault(field.name, []).extend(rb.column(field.name).to_pylist())
    return entities


def _image_size(e: dict, archetype: str) -> tuple[int, int, int | None]:
    (fmt,) = e["columns"][f"{archetype}:format"][-1]
    return fmt["height"], fmt["width"], fmt["color_model"]


@pytest.fixture(scope="module")
def recorded(flat_scan, tmp_path_factory):
    pytest.importorskip("rerun")
    pytest.importorskip("rerun.chunk")
    base = tmp_path_factory.mktemp("rec_out")
    out, rrd = base / "out", base / "scan.rrd"
    assert main(["reconstruct", str(flat_scan), str(out), "--rrd", str(rrd), "-q"]) == 0
    result = json.loads((out / "result.json").read_text())
    return _read(rrd), result


@pytest.mark.slow
def test_recording_holds_every_stage(recorded, flat_scan):
    entities, result = recorded
    manifest = json.loads((flat_scan / "scan.json").read_text())
    H, W = result["scan"]["image_size"]
    azimuths = result["scan"]["azimuths_deg"]

    def arch(path, name):
        assert path in entities, (path, sorted(entities))
        assert name in entities[path]["archetypes"], (path, entities[path]["archetypes"])
        return entities[path]

    for a in azimuths:
        e = arch(f"frames/white/az_{round(a):03d}", "Image")
        assert _image_size(e, "Image")[:2] == (H, W)
    for path, name in (
        ("photometric/lambertian/normals", "Image"),
        ("photometric/lambertian/albedo", "Image"),
        ("photometric/lambertian/valid", "SegmentationImage"),
        ("photometric/normals", "Image"),
        ("photometric/albedo", "Image"),
        ("structured_light/agreement", "SegmentationImage"),
        ("surface/normals", "Image"),
        ("surface/mask", "SegmentationImage"),
        ("surface/color", "Image"),
    ):
        assert _image_size(arch(path, name), name)[:2] == (H, W), path
    # normals and colour are RGB (color model 2), the photometric images grey
    assert _image_size(entities["surface/normals"], "Image")[2] == 2
    assert _image_size(entities["surface/color"], "Image")[2] == 2
    assert _image_size(entities["photometric/albedo"], "Image")[2] in (None, 1)
    for path in ("structured_light/height", "surface/height"):
        e = arch(path, "DepthImage")
        assert _image_size(e, "DepthImage")[:2] == (H, W)
        assert e["columns"]["DepthImage:meter"][-1] == [1000.0]
    lights = arch("photometric/lights", "Tensor")["columns"]["Tensor:data"][-1][0]
    assert lights["shape"] == [len(azimuths), 3]

    mesh = arch("surface/mesh", "Mesh3D")["columns"]
    n_vertices = len(mesh["Mesh3D:vertex_positions"][-1])
    assert 0 < n_vertices <= H * W
    assert len(mesh["Mesh3D:vertex_colors"][-1]) == n_vertices
    assert len(mesh["Mesh3D:triangle_indices"][-1]) > 0

    docs = {
        p: json.loads(arch(f"documents/{p}", "TextDocument")["columns"]["TextDocument:text"][-1][0])
        for p in ("scan.json", "result.json")
    }
    assert docs["scan.json"] == manifest
    assert docs["result.json"]["fusion"]["iterations"] == result["fusion"]["iterations"]


@pytest.mark.slow
def test_recording_holds_the_structured_light_per_azimuth_and_period(recorded):
    """Issue 13, item 6: per azimuth and period the wrapped phases, per azimuth the unwrapped
    phase, the modulation, the order errors, the height, where the height came from (the coarse
    fallback's level) and the phase-error curve."""
    entities, result = recorded
    H, W = result["scan"]["image_size"]
    sl = result["structured_light"]
    periods = [row["period_mm"] for row in sl["per_azimuth"][0]["steps"]]
    for az in sl["per_azimuth"]:
        base = f"structured_light/az_{round(az['azimuth_deg']):03d}"
        for p in periods:
            for name in (
                "object_phase",
                "reference_phase",
                "wrapped_difference",
                "unwrapped_difference",
                "modulation",
            ):
                e = entities[f"{base}/p{p:.3f}/{name}"]
                assert "Image" in e["archetypes"] and _image_size(e, "Image")[:2] == (H, W)
        for name, arch in (
            ("unwrapped", "Image"),
            ("modulation", "Image"),
            ("order_error", "SegmentationImage"),
            ("height", "DepthImage"),
        ):
            e = entities[f"{base}/{name}"]
            assert arch in e["archetypes"] and _image_size(e, arch)[:2] == (H, W), name
        if az.get("coarse_fallback_fraction") is not None:  # where each height came from
            e = entities[f"{base}/height_source"]
            assert "SegmentationImage" in e["archetypes"]
            assert _image_size(e, "SegmentationImage")[:2] == (H, W)
        curve = f"{base}/phase_error_curve"
        if az["phase_compensation"]["estimated"]:
            assert "LineStrips2D" in entities[curve]["archetypes"]
        else:
            assert curve not in entities


@pytest.mark.slow
def test_recording_series_follow_the_histories(recorded):
    entities, result = recorded
    history = result["fusion"]["history"]  # the default fusion (lsq): one row per
    assert len(history) == result["fusion"]["iterations"] > 0  # conjugate-gradient iteration
    for path, key in (("fusion/residual", "residual"), ("fusion/rms_update_mm", "rms_update_mm")):
        e = entities[path]
        assert "Scalars" in e["archetypes"]
        assert sorted(e["timelines"]["cg_iteration"]) == [h["cg_iteration"] for h in history]
        values = [v[0] for v in e["columns"]["Scalars:scalars"]]
        assert values == pytest.approx([h[key] for h in history])

    ward = result["photometric"]["ward"]
    ward_history = ward.get("history", [])
    for key in ("rho_L", "rho_s", "beta", "psi"):
        rows = [h for h in ward_history if h.get(key) is not None]
        path = f"photometric/ward/{key}"
        if not rows:
            assert path not in entities
            continue
        # a flat target may report no lobe: its single fit is still recorded
        assert sorted(entities[path]["timelines"]["iteration"]) == list(range(1, len(rows) + 1))
        assert [v[0] for v in entities[path]["columns"]["Scalars:scalars"]] == pytest.approx(
            [h[key] for h in rows]
        )


@pytest.mark.slow
def test_recording_of_the_paper_fusion_follows_its_sweeps(flat_scan, tmp_path):
    pytest.importorskip("rerun")
    pytest.importorskip("rerun.chunk")
    out, rrd = tmp_path / "out", tmp_path / "paper.rrd"
    assert (
        main(
            ["reconstruct", str(flat_scan), str(out), "--fusion", "paper", "--rrd", str(rrd), "-q"]
        )
        == 0
    )
    result = json.loads((out / "result.json").read_text())
    entities = _read(rrd)
    history = result["fusion"]["history"]
    assert result["fusion"]["method"] == "paper"
    assert len(history) == result["fusion"]["sweeps"] >= 10
    e = entities["fusion/mean_adjustment_mm"]
    assert sorted(e["timelines"]["sweep"]) == [h["sweep"] for h in history]
    values = [v[0] for v in e["columns"]["Scalars:scalars"]]
    assert values == pytest.approx([h["mean_adjustment_mm"] for h in history])
    energies = [h for h in history if h["energy"] is not None]
    assert len(entities["fusion/energy"]["timelines"]["sweep"]) == len(energies)


@pytest.mark.slow  # a fresh interpreter: Taichi started and a scan reconstructed there
def test_recording_off_imports_no_rerun(flat_scan, tmp_path):
    """A reconstruct without a recorder never imports rerun (fresh interpreter)."""
    root = Path(__file__).resolve().parents[2]
    from kernels import runtime

    cache = getattr(runtime.ensure_initialized(), "cache_dir", None)
    code = textwrap.dedent(f"""
        import sys
        sys.path.insert(0, {str(root)!r})
        from kernels import runtime
        runtime.init("cpu", cache_dir={str(cache) if cache else None!r})
        from acquisition.reconstruction.pipeline import reconstruct
        from acquisition.export.recording import Recorder
        reconstruct({str(flat_scan)!r}, None)
        rec = Recorder()
        assert not rec.enabled
        rec.image("x", None); rec.mesh("m", None, 1.0); rec.series("t", [{{"a": 1.0}}], {{"x": "a"}})
        rec.text("d", {{"a": 1}}); rec.close()
        bad = sorted(m for m in sys.modules if m.split(".")[0] in ("rerun", "rerun_bindings", "pyarrow"))
        assert not bad, bad
        print("ok")
    """)
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    assert r.stdout.strip().endswith("ok")


def test_cli_help_lists_the_recording_options(capsys):
    with pytest.raises(SystemExit):
        main(["reconstruct", "--help"])
    text = capsys.readouterr().out
    assert "--rrd" in text and "--rerun-spawn" in text
    with pytest.raises(SystemExit):
        main(["photometric", "--help"])
    assert "--rrd" in capsys.readouterr().out


def test_photometric_command_records(tmp_path):
    pytest.importorskip("rerun")
    pytest.importorskip("rerun.chunk")
    from tests.scan.test_photos import LIGHTS, _sphere_photos

    _sphere_photos(tmp_path / "p", LIGHTS, lp=True)
    rrd = tmp_path / "photos.rrd"
    assert (
        main(["photometric", str(tmp_path / "p"), str(tmp_path / "o"), "--rrd", str(rrd), "-q"])
        == 0
    )
    entities = _read(rrd)
    result = json.loads((tmp_path / "o" / "result.json").read_text())
    H, W = result["photos"]["image_size"]
    for path, name in (
        ("photometric/lambertian/normals", "Image"),
        ("photometric/lambertian/valid", "SegmentationImage"),
        ("photometric/normals", "Image"),
    ):
        assert name in entities[path]["archetypes"]
        assert _image_size(entities[path], name)[:2] == (H, W)
    assert "TextDocument" in entities["documents/result.json"]["archetypes"]
    assert "photometric/confidence" in entities  # 6 lights: no robust rounds, no rejected map
    assert "photometric/robust/rejected" not in entities
    assert entities["photometric/lights"]["columns"]["Tensor:data"][-1][0]["shape"] == [
        len(LIGHTS),
        3,
    ]


@pytest.mark.slow
def test_tablet_recording_inside_out_verifies_and_counts_iterations(tmp_path):
    """The issue's command: ``reconstruct S O --rrd O/rec.rrd`` on a tablet (Ward finds its lobe)."""
    pytest.importorskip("rerun")
    pytest.importorskip("rerun.chunk")
    import shutil

    from acquisition.simulator import quick_config, simulate

    scan = simulate(tmp_path / "S", quick_config("tablet", 0.4))
    out = tmp_path / "O"
    assert main(["reconstruct", str(scan), str(out), "--rrd", str(out / "rec.rrd"), "-q"]) == 0
    assert (out / "rec.rrd").is_file()
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".partial")]
    result = json.loads((out / "result.json").read_text())
    entities = _read(out / "rec.rrd")
    ward = result["photometric"]["ward"]
    assert ward["lobe_observed"]
    # one row per Ward iteration and per fusion (conjugate-gradient) iteration, as in result.json
    assert len(entities["photometric/ward/rho_s"]["timelines"]["iteration"]) == len(ward["history"])
    assert (
        len(entities["fusion/residual"]["timelines"]["cg_iteration"])
        == result["fusion"]["iterations"]
    )
    rerun_cli = shutil.which("rerun", path=str(Path(sys.executable).parent))
    if rerun_cli:
        v = subprocess.run(
            [rerun_cli, "rrd", "verify", str(out / "rec.rrd")],
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert v.returncode == 0, v.stderr


def test_failed_reconstruction_leaves_no_recording(tmp_path, capsys):
    pytest.importorskip("rerun")
    out = tmp_path / "O"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    assert (
        main(
            [
                "reconstruct",
                str(tmp_path / "missing"),
                str(out),
                "--rrd",
                str(out / "rec.rrd"),
                "-q",
            ]
        )
        == 2
    )
    assert sorted(p.name for p in out.iterdir()) == ["keep.txt"]
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".partial")]
