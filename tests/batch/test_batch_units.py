"""``reliefscan batch`` without a cluster: collection files and their errors, the local
cluster's size, the scale-out table, the options shared with ``reconstruct`` and the cleanup
of what a killed worker set aside (split from ``test_batch.py``, which runs real clusters)."""

import shutil

import pytest

from acquisition.batch import load_collection
from acquisition.batch.collection import CollectionError
from scripts.cli import main


def test_collection_files_and_their_errors(tmp_path):
    scan = tmp_path / "scans" / "a"
    (scan).mkdir(parents=True)
    (scan / "scan.json").write_text("{}")
    toml = tmp_path / "c.toml"
    toml.write_text(
        '[[scan]]\npath = "scans/a"\nobject = "K 1"\nface = "obverse"\n'
        'period = "Ur III"\n[scan.extra]\nshelf = 4\n'
    )
    c = load_collection(toml)
    assert c.kind == "toml" and c.items[0].scan == scan and c.items[0].key == "K 1/obverse"
    assert c.items[0].metadata == {"period": "Ur III", "extra": {"shelf": 4}}
    # folder: ROOT/<object>/scan.json and ROOT/<object>/<face>/scan.json
    (tmp_path / "scans" / "b" / "rev").mkdir(parents=True)
    (tmp_path / "scans" / "b" / "rev" / "scan.json").write_text("{}")
    c = load_collection(tmp_path / "scans")
    assert [i.key for i in c] == ["a/main", "b/rev"] and c.kind == "folder"
    # errors name the file, the line or table, and the field
    bad = {
        "nopath.csv": ("object,face\nx,y\n", "nopath.csv:1: the header"),
        "fields.csv": ("path,object\nscans/a,x\nscans/a,y,z\n", "fields.csv:3: 3 fields"),
        "name.csv": ("path,object\nscans/a,../up\n", "name.csv:2: field 'object'"),
        "twice.csv": (
            "path,object\nscans/a,x\n# comment\nscans/b/rev,x\n",
            "twice.csv:4: object 'x', face 'main' is listed twice (first at",
        ),
        "empty.csv": ("path\n", "a header but no scan rows"),
        "t.toml": ('[[scan]]\nobject = "x"\n', "t.toml [[scan]] #1: field 'path' is missing"),
        "u.toml": ("scans = 1\n", "unknown top-level key 'scans'"),
        "v.toml": ("[[scan]\n", "not valid TOML"),
        "w.toml": ("[[scan]]\npath = 3\n", "field 'path' must be a string"),
        "res.csv": ("path,object\nscans/a,thumbnails\n", "is a name batch writes"),
        "x.txt": ("", "unknown collection file type"),
    }
    for name, (text, expected) in bad.items():
        (tmp_path / name).write_text(text)
        with pytest.raises(CollectionError) as e:
            load_collection(tmp_path / name)
        assert expected in str(e.value), (name, str(e.value))
    with pytest.raises(CollectionError, match="is a single scan"):
        load_collection(scan)


def test_local_cluster_size_from_cores_and_memory():
    from acquisition.batch.engine import WORKER_OVERHEAD_BYTES as O
    from acquisition.batch.engine import local_cluster_size

    G = 1 << 30
    assert local_cluster_size([G] * 8, cores=2, available=10 * G) == (2, 5 * G - O)
    assert local_cluster_size([G] * 8, cores=16, available=8 * G)[0] == 8 * G // (G + O)  # 7
    # a 5 Mpx scan (~2.6 GB) on 16 cores and 8 GB: memory allows 2 workers, not 16
    assert local_cluster_size([2.6e9] * 20, cores=16, available=8e9)[0] == 2
    n, share = local_cluster_size([6 * G], cores=2, available=10 * G)
    assert n == 1 and share == 10 * G - O
    assert local_cluster_size([G], cores=8, available=10 * G)[0] == 1  # one pending item
    assert local_cluster_size([G] * 8, cores=2, available=10 * G, workers=4)[0] == 4


def test_scale_out_table_and_bench_dispatch(monkeypatch):
    from scripts.bench import batch as bench_batch

    rows = bench_batch.scale_out(item_s=36.0, worker_start_s=100.0, item_bytes=2e9)
    assert [r["workers"] for r in rows] == list(bench_batch.SCALE_WORKERS)
    one = rows[0]
    assert one["compute_items_per_hour"] == pytest.approx(3600 / 37.0)
    for r in rows:  # storage bounds the rate: 1 GB/s reads 1800 items of 2 GB an hour
        assert r["items_per_hour_at_1GBps"] == pytest.approx(min(r["compute_items_per_hour"], 1800))
        assert r["items_per_hour_at_10GBps"] == pytest.approx(
            min(r["compute_items_per_hour"], 18000)
        )
    called = {}
    monkeypatch.setattr(
        bench_batch, "cmd", lambda args: called.setdefault("n", args.batch_scans) and 0
    )
    assert main(["bench", "--batch", "--batch-scans", "3", "-q"]) == 0 and called == {"n": 3}


def test_batch_takes_every_option_of_reconstruct():
    """batch maps reconstruct's options through scripts/cli_reconstruct.reconstruct_config: an option
    added to reconstruct must be added to batch too (only the per-scan ones are not)."""
    from scripts.cli import build_parser

    sub = next(a for a in build_parser()._actions if a.dest == "command").choices
    per_scan = {"scan", "out", "overwrite", "rrd", "rerun_spawn", "help"}
    recon = {a.dest for a in sub["reconstruct"]._actions} - per_scan
    assert recon - {a.dest for a in sub["batch"]._actions} == set()


def test_old_results_moved_aside_by_a_killed_worker_are_removed_only_when_ours(
    tmp_path, monkeypatch
):
    """A worker killed inside replace_folder leaves ``.<face>.old-<hex>``: remove_set_aside
    removes exactly those (even half-removed, marker gone), only beside an OUT that holds a
    reconstruction, only inside OUTROOT; nothing else, and never through a link."""
    from acquisition import safety
    from acquisition.batch.worker import remove_set_aside

    outroot = tmp_path / "outroot"
    out = outroot / "K1" / "obverse"
    out.mkdir(parents=True)
    killed_twice = out.parent / ".obverse.old-0123456789ab"  # half removed: no marker left
    killed_twice.mkdir()
    (killed_twice / "normals.png").write_bytes(b"x")
    whole = out.parent / ".obverse.old-fedcba987654"
    whole.mkdir()
    safety.write_marker(whole, "reconstruction")
    elsewhere = tmp_path / "precious"
    elsewhere.mkdir()
    (elsewhere / "keep.txt").write_text("keep")
    kept = [
        out.parent / ".obverse.old-0123456789abc",  # not replace_folder's naming
        out.parent / ".obverse.old-0123456789AB",
        out.parent / ".obverse.old-",
        out.parent / "obverse.old-0123456789ab",
        out.parent / ".reverse.old-0123456789ab",
        out.parent / ".obverse.batch-1-0123abcd",
    ]
    for p in kept:
        p.mkdir()
        (p / "f").write_text("f")
    link = out.parent / ".obverse.old-aaaaaaaaaaaa"
    link.symlink_to(elsewhere)
    a_file = out.parent / ".obverse.old-bbbbbbbbbbbb"
    a_file.write_text("a file")
    # OUT missing a result (killed between the two renames): the old copy is all there is
    assert remove_set_aside(out, outroot) == []
    (out / "result.json").write_text("{}")
    assert remove_set_aside(out, outroot) == []  # OUT not marked a reconstruction: kept
    safety.write_marker(out, "reconstruction")
    other_root = tmp_path / "other"
    other_root.mkdir()
    assert remove_set_aside(out, other_root) == []  # OUT is not OUTROOT/<object>/<face>
    assert killed_twice.is_dir() and whole.is_dir()
    assert remove_set_aside(out, outroot) == [killed_twice, whole]
    assert not killed_twice.exists() and not whole.exists()
    assert all((p / "f").read_text() == "f" for p in kept)
    assert link.is_symlink() and (elsewhere / "keep.txt").read_text() == "keep"
    assert a_file.read_text() == "a file" and (out / "result.json").is_file()
    # replace_folder names the folder it moves aside as set_aside_leftovers finds it
    new = out.parent / ".obverse.new"
    new.mkdir()
    safety.write_marker(new, "reconstruction")
    with monkeypatch.context() as m:  # killed before it removes the old OUT
        m.setattr(shutil, "rmtree", lambda *a, **k: None)
        safety.replace_folder(new, out, ("reconstruction",))
    (left,) = safety.set_aside_leftovers(out)
    assert (left / "result.json").is_file() and left.name.startswith(".obverse.old-")
    assert remove_set_aside(out, outroot) == [left] and not left.exists()
    # a killed replace_folder's leftover goes with the next replace_folder of that OUT (any
    # command's: the removal is in replace_folder itself); the near-miss names stay
    for name in (".obverse.new", ".obverse.newer"):
        (out.parent / name).mkdir()
        safety.write_marker(out.parent / name, "reconstruction")
    with monkeypatch.context() as m:
        m.setattr(shutil, "rmtree", lambda *a, **k: None)
        safety.replace_folder(out.parent / ".obverse.new", out, ("reconstruction",))
    assert len(safety.set_aside_leftovers(out)) == 1
    safety.replace_folder(out.parent / ".obverse.newer", out, ("reconstruction",))
    assert safety.set_aside_leftovers(out) == [] and (out / ".reliefscan-output.json").is_file()
    assert all((p / "f").read_text() == "f" for p in kept)
