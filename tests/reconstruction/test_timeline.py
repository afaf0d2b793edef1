"""The run's timeline in result.json (issue 20): stages in order without overlap, inside the
run's total, with the frames' reading (read ahead by workers, waited for by the stages)."""

import json


def test_result_json_has_an_ordered_timeline_of_the_stages_and_the_reading(sims):
    out = sims.out("tablet", 0.4, n_azimuths=4, n_dark=2)
    result = json.loads((out / "result.json").read_text())
    tl = result["timeline"]
    names = [s[0] for s in tl["stages"]]
    assert names[:3] == ["load_scan", "taichi_init", "dark_frames"]
    for stage in ("photometric_frames", "structured_light", "photometric", "fusion", "color"):
        assert stage in names
    last = 0.0
    for name, a, b in tl["stages"]:
        assert last - 1e-3 <= a <= b <= tl["total_s"] + 1e-3, (name, a, b)
        last = b
    assert abs(tl["total_s"] - result["timings_s"]["total"]) < 0.05
    assert 0 <= tl["outside_stages_s"] <= tl["total_s"]
    r = tl["reading"]
    scan = json.loads((out.parent / out.name.removesuffix("_out") / "scan.json").read_text())
    # every frame once, but the darks and backgrounds (the dark frame and the flat-fields,
    # made from them apart): all read ahead, as the stages announced them
    once = [
        f for f in scan["frames"] if f["role"] != "dark" and not f["role"].startswith("background_")
    ]
    assert r["frames_read"] == len(once)
    assert r["groups_read_ahead"] > 0 and r["groups_read_on_demand"] == 0
    assert all(a <= b for a, b, _, _ in r["reads"]) and r["wait_s"] >= 0 and r["correct_s"] > 0
    assert tl["cpu_s"] > 0
