"""The end-to-end benchmark's plumbing on a tiny scan (structure only; speed is for benchmarks)."""

import json

import pytest

from acquisition.scan import load_scan
from scripts.bench.reconstruct import (
    TARGET_PEAK_BYTES,
    TARGET_WALL_S,
    bench_scan_config,
    ensure_scan,
    run_end_to_end,
    settings_hash,
)


def test_bench_scan_config_is_the_5_mpx_scan():
    cfg = bench_scan_config()
    assert cfg.image_shape == (2048, 2448)
    assert cfg.n_azimuths == 12 and cfg.n_periods == 5 and cfg.color and cfg.fringes
    assert cfg.optics.pixel_pitch_mm == pytest.approx(0.0268)
    assert settings_hash(cfg) != settings_hash(bench_scan_config(quick=True))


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
