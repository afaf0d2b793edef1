"""The end-to-end benchmark's plumbing on a tiny scan (structure only; speed is for benchmarks)."""

import json

import pytest

from acquisition.scan import load_scan
from scripts.bench.reconstruct import (
    TARGET_PEAK_BYTES,
    TARGET_WALL_S,
    TARGETS_20MPX,
    bench_scan_config,
    default_scan_dir,
    ensure_scan,
    meets_targets,
    run_end_to_end,
    settings_hash,
)


def test_bench_scan_config_is_the_5_mpx_scan():
    cfg = bench_scan_config()
    assert cfg.image_shape == (2048, 2448)
    assert cfg.n_azimuths == 12 and cfg.n_periods == 5 and cfg.color and cfg.fringes
    assert cfg.optics.pixel_pitch_mm == pytest.approx(0.0268)
    assert settings_hash(cfg) != settings_hash(bench_scan_config(quick=True))


def test_bench_scan_20_mpx_is_the_same_field_at_twice_the_resolution(tmp_path, monkeypatch):
    five, twenty = bench_scan_config(), bench_scan_config(megapixels=20)
    assert twenty.image_shape == (4096, 4896)
    assert twenty.optics.pixel_pitch_mm == pytest.approx(five.optics.pixel_pitch_mm / 2)
    for n in (0, 1):  # the field in mm
        assert twenty.image_shape[n] * twenty.optics.pixel_pitch_mm == pytest.approx(
            five.image_shape[n] * five.optics.pixel_pitch_mm
        )
    assert (twenty.n_azimuths, twenty.n_periods) == (five.n_azimuths, five.n_periods)
    assert settings_hash(twenty) != settings_hash(five)
    monkeypatch.setenv("RELIEFSCAN_BENCH_SCAN_DIR", str(tmp_path))
    assert default_scan_dir() == tmp_path / "bench-scan-v2"
    assert default_scan_dir(megapixels=20) == tmp_path / "bench-scan-v2-20mpx"
    with pytest.raises(ValueError, match="7 Mpx: expected one of \\[5, 20\\]"):
        bench_scan_config(megapixels=7)


def test_targets_the_20_mpx_wall_bar_is_a_ratio_not_a_verdict():
    assert meets_targets(None, TARGET_WALL_S, TARGET_PEAK_BYTES) == {
        "meets_wall_target": True,
        "meets_memory_target": True,
    }
    assert meets_targets(None, TARGET_WALL_S + 0.1, TARGET_PEAK_BYTES + 1) == {
        "meets_wall_target": False,
        "meets_memory_target": False,
    }
    assert meets_targets(TARGETS_20MPX, 1e6, 10 * 10**9) == {
        "meets_wall_target": None,
        "meets_memory_target": True,
    }
    assert meets_targets(TARGETS_20MPX, 1.0, 10 * 10**9 + 1)["meets_memory_target"] is False


@pytest.mark.slow
def test_run_end_to_end_quick_reports_wall_memory_stages(tmp_path):
    res = run_end_to_end(tmp_path, quick=True, warmup=False, log=lambda *a: None)
    json.dumps(res)  # JSON-able
    assert res["quick"] is True
    assert res["targets"] == {"wall_s": TARGET_WALL_S, "peak_rss_bytes": TARGET_PEAK_BYTES}
    sc = res["scan"]
    assert sc["frames"] == len(load_scan(sc["path"]).frames) and sc["bytes"] > 0
    assert sc["by_role"]["fringe"]["frames"] > 0 and sc["by_role"]["red"]["frames"] > 0
    assert len(res["runs"]) == 1
    run = res["runs"][0]
    assert run["returncode"] == 0 and run["wall_s"] > 0 and run["peak_rss_bytes"] > 10**7
    for stage in (
        "corrections",
        "structured_light",
        "lambertian",
        "fusion",
        "color",
        "total",
        "write_outputs",
    ):
        assert run["timings_s"][stage] >= 0
    assert run["outputs"]["result.json"] > 0 and "height.tif" in run["outputs"]
    s = res["summary"]
    assert s["repeats"] == 1 and s["wall_s_median"] == run["wall_s"]
    assert isinstance(s["meets_wall_target"], bool) and isinstance(s["meets_memory_target"], bool)
    # the second call reuses the cached scan (manifest + settings hash)
    again, info = ensure_scan(sc["path"], quick=True)
    assert info["reused"] is True
