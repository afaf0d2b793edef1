"""``reliefscan bench --read-cost`` on a tiny frame: every layout reads back the frame's own
samples (the figures themselves are measured, not tested)."""

from scripts.bench.read_cost import LAYOUTS, format_table, measure


def test_every_layout_reads_back_the_same_samples(tmp_path):
    r = measure((24, 40), repeats=1, folder=tmp_path)
    assert set(r["layouts"]) == set(LAYOUTS)
    assert all(e["equal"] for e in r["layouts"].values())
    assert r["layouts"]["tiff_map"]["map_ms"] >= 0
    # stored PNG and TIFF hold the raw samples; deflate makes the noisy frame no larger
    assert r["layouts"]["tiff_read"]["mb"] >= 24 * 40 * 2 / 1e6
    table = format_table({"sizes": {"tiny": r}, "repeats": 1, "load_avg_before": [0, 0, 0]})
    assert table.count("\n") == 2 + len(LAYOUTS)


def test_correction_costs_compare_equal_passes():
    from scripts.bench.read_cost import measure_corrections

    r = measure_corrections((16, 24), repeats=1)
    assert set(r) == {"linear_taichi", "linear_numpy", "gamma_taichi", "gamma_numpy"}
    assert all(e["equal"] for e in r.values())  # the Taichi pass equals the numpy passes
