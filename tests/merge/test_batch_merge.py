"""``batch --merge``: the faces of each object of a collection merged (acquisition.batch.merging).

The faces are tiny truth-mode faces of the closed solid (``simulate-solid --truth-only``: the
maps a perfect reconstruction writes) standing where batch puts an item's output,
``OUTROOT/<object>/<face>/``; the collection names each face's pose in a ``pose`` column or
by its face name.  What is tested is the merge step of batch: which objects are merged, with
which poses, the skip on a second run, and the errors; the merge's accuracy is checked
against the solid's true poses.
"""

from pathlib import Path

import numpy as np
import pytest

from acquisition.batch import exit_status, load_collection
from acquisition.batch.merging import MODEL_NAME, merge_objects
from acquisition.merge import MergeConfig
from acquisition.simulator.solid import make_solid
from acquisition.simulator.solid_scan import pose_for, write_truth_face

PITCH = 0.15
FACES = {"obv": "obverse", "right": "right-edge", "top": "top-edge"}
CFG = MergeConfig(truth_samples=20_000)


def _records(collection, outroot: Path, status="skipped"):
    """Batch records of items already reconstructed (their output folders exist)."""
    return [
        {
            "object": it.object,
            "face": it.face,
            "key": it.key,
            "out": str(outroot / it.key),
            "metadata": it.metadata,
            "status": status,
            "fingerprint": f"fp-{it.key}",
        }
        for it in collection
    ]


@pytest.fixture(scope="module")
def outroot(tmp_path_factory):
    root = tmp_path_factory.mktemp("batchmerge")
    solid = make_solid(seed=2, size_mm=(16.0, 11.0, 6.0))
    mesh = solid.mesh(PITCH / 2)
    for face, pose in FACES.items():  # object t1: poses in a column, faces named freely
        write_truth_face(
            root / "out" / "t1" / face, solid, pose_for(pose, mesh[0]), PITCH, mesh=mesh
        )
    for pose in ("obverse", "right-edge"):  # object t2: faces named after their poses
        write_truth_face(
            root / "out" / "t2" / pose, solid, pose_for(pose, mesh[0]), PITCH, mesh=mesh
        )
    lines = ["path,object,face,pose"]
    lines += [f"scans/t1-{f},t1,{f},{p}" for f, p in FACES.items()]
    lines += [
        "scans/t2-obv,t2,obverse,",
        "scans/t2-right,t2,right-edge,",
        "scans/t3-obv,t3,obverse,obverse",
        "scans/t3-x,t3,x,",  # one pose missing
        "scans/t4,t4,obverse,obverse",
    ]  # a single face: nothing to merge
    (root / "collection.csv").write_text("\n".join(lines) + "\n")
    return root


@pytest.fixture(scope="module")
def first_run(outroot):
    col = load_collection(outroot / "collection.csv")
    recs = _records(col, outroot / "out")
    return recs, merge_objects(
        recs, outroot / "out", outroot, cfg_hash="h1", config=CFG, render=False
    )


@pytest.mark.slow  # a batch of simulated faces merged by Open3D
def test_batch_merges_each_object_from_its_declared_poses(outroot, first_run):
    recs, merges = first_run
    by = {m["object"]: m for m in merges}
    assert set(by) == {"t1", "t2", "t3"}  # t4 has one face
    for obj, n in (("t1", 3), ("t2", 2)):
        m = by[obj]
        assert m["status"] == "ok", m
        assert Path(m["model"]) == outroot / "out" / obj / MODEL_NAME and Path(m["model"]).is_file()
        assert len(m["faces"]) == n
        # named poses on exact maps: every face where it truly lay, to a few µm at 0.15 mm
        assert m["worst_pose_error_um"] < 10.0, m
        # three or two faces: the model also has the rims of the unseen sides (trimmed at 4 px)
        assert m["truth_rms_um"] < 50.0, m
    assert by["t1"]["poses"] == list(FACES.values())
    assert by["t2"]["poses"] == ["obverse", "right-edge"]  # from the face names
    assert by["t3"]["status"] == "failed" and "'pose'" in by["t3"]["error"]
    assert "x" in by["t3"]["error"]
    assert exit_status(recs, merges) == 2 and exit_status(recs) == 0


@pytest.mark.slow  # a second merge (~9 s CPU); the quick run keeps the first one above
def test_batch_merge_skips_an_unchanged_object_and_redoes_a_changed_one(outroot, first_run):
    recs = [r for r in first_run[0] if r["object"] in ("t1", "t2")]
    first = {m["object"]: m for m in first_run[1]}
    stamp = Path(first["t1"]["model"]).stat().st_mtime_ns
    again = {
        m["object"]: m
        for m in merge_objects(
            recs, outroot / "out", outroot, cfg_hash="h1", config=CFG, render=False
        )
    }
    assert again["t1"]["status"] == "skipped" and again["t2"]["status"] == "skipped"
    assert Path(again["t1"]["model"]).stat().st_mtime_ns == stamp
    assert np.isclose(again["t1"]["truth_rms_um"], first["t1"]["truth_rms_um"])
    # another configuration: merged again; a face reconstructed anew (status ok): merged again
    recs2 = [r for r in recs if r["object"] == "t2"]
    redo = merge_objects(recs2, outroot / "out", outroot, cfg_hash="h2", config=CFG, render=False)
    assert [m["status"] for m in redo] == ["ok"]
    recs2[0] = {**recs2[0], "status": "ok"}
    redo = merge_objects(recs2, outroot / "out", outroot, cfg_hash="h2", config=CFG, render=False)
    assert [m["status"] for m in redo] == ["ok"]
    assert [
        m["status"]
        for m in merge_objects(
            recs, outroot / "out", outroot, cfg_hash="h1", config=CFG, render=False
        )
    ] == ["skipped", "ok"]


def test_batch_merge_names_a_failed_face(outroot):
    col = load_collection(outroot / "collection.csv")
    recs = [r for r in _records(col, outroot / "out") if r["object"] == "t2"]
    recs[1]["status"] = "failed"
    (m,) = merge_objects(recs, outroot / "out", outroot, config=CFG, render=False)
    assert m["status"] == "failed" and "right-edge" in m["error"]


def test_batch_command_has_merge():
    import argparse

    from scripts import cli_batch

    p = argparse.ArgumentParser()
    sub = p.add_subparsers()
    cli_batch.register(sub)
    assert p.parse_args(["batch", "c.csv", "OUT", "--merge"]).merge
    assert not p.parse_args(["batch", "c.csv", "OUT"]).merge
