"""``reliefscan batch`` on real Dask clusters: an embedded LocalCluster of two worker processes,
and a ``dask scheduler`` with two ``dask worker`` processes on the loopback interface, one of
which is killed while it holds an item.

The scans are tiny (flat block, 0.4 mm pitch, 4 azimuths, white frames only: 26 x 26 px) and
reconstructed Lambertian, so each item costs well under a second once a worker has loaded its
kernels; what is tested is the orchestration, checked against ``reconstruct`` run alone.
"""

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from acquisition.batch import BatchOptions, batch, exit_status, load_collection
from acquisition.batch.collection import CollectionError
from acquisition.reconstruction.pipeline import PhotometricConfig, ReconstructConfig, reconstruct
from scripts.cli import main

CFG = ReconstructConfig(photometric=PhotometricConfig(model="lambertian"))
GOOD = [f"t{i}" for i in range(1, 6)]
MAP_FILES = ("normals.png", "albedo.png", "mask.png")
IGNORED_KEYS = {"timings_s", "seconds", "batch", "path"}  # run-dependent, not result numbers


def _numbers(d):
    """result.json without its timings, paths and batch section."""
    if isinstance(d, dict):
        return {k: _numbers(v) for k, v in d.items() if k not in IGNORED_KEYS}
    if isinstance(d, list):
        return [_numbers(v) for v in d]
    return d


@pytest.fixture(scope="module")
def scans(tmp_path_factory):
    """Five good scans and one corrupt one (a white-background frame truncated to 200 bytes)."""
    from acquisition.simulator import quick_config, simulate
    base = tmp_path_factory.mktemp("collection")
    paths = {}
    for i, name in enumerate(GOOD):
        cfg = quick_config("flat", 0.4, fringes=False, color=False, n_azimuths=4, seed=i)
        # PNG frames: the corrupt one below is a truncated PNG, named in the report
        paths[name] = simulate(base / "scans" / name, cfg, frame_format="png")
    bad = base / "scans" / "bad"
    shutil.copytree(paths["t5"], bad)
    (bad / ".reliefscan-output.json").unlink()
    frame = bad / "frames" / "a090_background_white.png"
    with open(frame, "r+b") as f:
        f.truncate(200)
    paths["bad"] = bad
    return base, paths


@pytest.fixture(scope="module")
def references(scans, tmp_path_factory):
    """``reconstruct`` alone on every good scan (the Python API, as the CLI calls it)."""
    _, paths = scans
    root = tmp_path_factory.mktemp("alone")
    for name in GOOD:
        reconstruct(paths[name], root / name, CFG)
    return root


def _csv(base: Path, names, path="collection.csv") -> Path:
    lines = ["# object/face per tablet side; museum is free metadata", "path,object,face,museum"]
    lines += [f"scans/{n},{n},{'reverse' if n == 't2' else 'obverse'},BM {n}" for n in names]
    p = base / path
    p.write_text("\n".join(lines) + "\n")
    return p


def _face(name):
    return "reverse" if name == "t2" else "obverse"


def _assert_same_as_alone(out: Path, ref: Path):
    for f in MAP_FILES:
        assert (out / f).read_bytes() == (ref / f).read_bytes(), (out, f)
    a = json.loads((out / "result.json").read_text())
    b = json.loads((ref / "result.json").read_text())
    assert _numbers(a) == _numbers(b)
    assert a["batch"]["fingerprint"].startswith("v1:") and a["batch"]["config_hash"]


def _no_leftovers(outroot: Path):
    """Every item folder is complete; nothing temporary is left anywhere below OUTROOT."""
    hidden = [p for p in outroot.rglob(".*") if p.name != ".reliefscan-output.json"]
    assert hidden == []
    for obj in (p for p in outroot.iterdir() if p.is_dir() and p.name != "thumbnails"):
        for face in obj.iterdir():
            assert (face / "result.json").is_file() and (face / ".reliefscan-output.json").is_file()


@pytest.mark.slow  # a Dask cluster of worker processes, each starting Taichi
@pytest.mark.slow
def test_local_cluster_reconstructs_skips_and_redoes_only_the_touched_scan(
        scans, references, taichi_runtime, tmp_path):
    base, paths = scans
    coll = _csv(base, GOOD[:3] + ["bad"] + GOOD[3:])
    outroot = tmp_path / "outroot"
    opts = dict(config=CFG, workers=2, arch=taichi_runtime.arch,
                cache_dir=taichi_runtime.cache_dir)
    # the first pass through the Python API on a client of our own, which batch leaves open
    from distributed import Client, LocalCluster
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                      dashboard_address="127.0.0.1:0", memory_limit=0,
                      resources={"memory": 2e9}, silence_logs=50) as cluster, \
            Client(cluster) as client:
        records = batch(coll, outroot, client, progress=False,
                        **{k: v for k, v in opts.items() if k != "workers"})
        assert client.status == "running"
        assert client.submit(os.getpid, pure=False).result(timeout=60) in {
            r["pid"] for r in records if r["status"] == "ok"}
    by = {r["object"]: r for r in records}
    assert [r["object"] for r in records] == GOOD[:3] + ["bad"] + GOOD[3:]  # collection order
    assert {r["status"] for n, r in by.items() if n != "bad"} == {"ok"}
    assert len({r["pid"] for r in records if r["status"] == "ok"}) == 2  # two worker processes
    bad = by["bad"]
    assert bad["status"] == "failed" and bad["exit_class"] == "input" and bad["exit_status"] == 2
    assert "a090_background_white.png" in bad["error"] and "truncated" in bad["error"]
    assert not (outroot / "bad").exists()
    assert exit_status(records) == 2
    for name in GOOD:
        _assert_same_as_alone(outroot / name / _face(name), references / name)
        assert by[name]["metadata"] == {"museum": f"BM {name}"}
        assert by[name]["figures"]["valid_fraction"] == pytest.approx(1.0)
    _no_leftovers(outroot)
    # the report
    doc = json.loads((outroot / "collection.json").read_text())
    assert doc["counts"] == {"ok": 5, "skipped": 0, "failed": 1, "pending": 0}
    assert doc["cluster"] == "given client"
    rows = (outroot / "collection.csv").read_text().splitlines()
    assert rows[0].startswith("object,face,status,") and len(rows) == 7
    page = (outroot / "index.html").read_text()
    for name in GOOD:
        assert f'src="thumbnails/{name}/{_face(name)}.png"' in page
        assert (outroot / "thumbnails" / name / f"{_face(name)}.png").is_file()
    assert "truncated PNG" in page and "<script>" in page and "http" not in page.split("<table>")[1]

    # a second run (through the command line) does nothing: no cluster, nothing rewritten
    mtimes = {n: (outroot / n / _face(n) / "result.json").stat().st_mtime_ns for n in GOOD}
    assert main(["batch", str(coll), str(outroot), "--model", "lambertian", "-q",
                 "--workers", "2"]) == 2
    doc = json.loads((outroot / "collection.json").read_text())
    assert doc["cluster"] is None
    assert doc["counts"] == {"ok": 0, "skipped": 5, "failed": 1, "pending": 0}
    assert {n: (outroot / n / _face(n) / "result.json").stat().st_mtime_ns for n in GOOD} == mtimes

    # touching one frame of t2 redoes t2 alone; its worker is killed while it holds t2 (the
    # embedded scheduler gives up at the first death, batch submits it once more: --retries 1)
    frame = paths["t2"] / "frames" / "a000_white.png"
    st = frame.stat()
    os.utime(frame, ns=(st.st_atime_ns, st.st_mtime_ns + 5_000_000_000))
    old_fp = json.loads((outroot / "t2/reverse/result.json").read_text())["batch"]["fingerprint"]
    # old results that workers killed inside replace_folder left moved aside: the redone
    # item's (removed by its worker) and a skipped item's (removed at planning)
    for obj, face in (("t2", "reverse"), ("t1", "obverse")):
        shutil.copytree(outroot / obj / face, outroot / obj / f".{face}.old-0123456789ab")
    killed = _kill_holder_in_background(outroot)
    records = batch(coll, outroot, progress=False, retries=1, viewer=True, **opts)
    assert killed.get("item") == "t2"
    assert "local cluster: 2 worker" in json.loads(
        (outroot / "collection.json").read_text())["cluster"]  # the embedded cluster
    assert (outroot / "t2" / "reverse" / "viewer" / "index.html").is_file()  # --viewer
    assert 'href="t2/reverse/viewer/index.html"' in (outroot / "index.html").read_text()
    status = {r["object"]: r["status"] for r in records}
    assert status == {"t1": "skipped", "t2": "ok", "t3": "skipped", "bad": "failed",
                      "t4": "skipped", "t5": "skipped"}
    t2 = next(r for r in records if r["object"] == "t2")
    assert t2["previous"] == "stale" and t2["attempts"] == 2 and t2["pid"] != killed["pid"]
    new_fp = json.loads((outroot / "t2/reverse/result.json").read_text())["batch"]["fingerprint"]
    assert new_fp != old_fp
    _assert_same_as_alone(outroot / "t2" / "reverse", references / "t2")
    assert {n: (outroot / n / _face(n) / "result.json").stat().st_mtime_ns
            for n in GOOD if n != "t2"} == {n: m for n, m in mtimes.items() if n != "t2"}
    _no_leftovers(outroot)
    # --force plans every item again, the corrupt one too (planning only: no cluster)
    from acquisition.batch.engine import plan_items
    plan = plan_items(load_collection(coll), outroot, BatchOptions(**opts, force=True))
    assert sorted(plan.tasks) == list(range(6))
    plan = plan_items(load_collection(coll), outroot, BatchOptions(**opts))
    assert plan.tasks == {} and [r["status"] for r in plan.records].count("skipped") == 5


def _kill_holder_in_background(outroot: Path, pids=None, timeout: float = 120.0) -> dict:
    """Start a thread that SIGKILLs the first worker seen holding an item (its staging folder
    ``<object>/.<face>.batch-<pid>-<id>`` exists; only a pid in ``pids`` when given); the
    returned dict gets ``pid``, ``item``, ``staging`` when it did."""
    killed: dict = {}

    def watch():
        t = time.monotonic()
        while time.monotonic() - t < timeout and not killed:
            for p in outroot.glob("*/.*.batch-*"):
                pid = int(p.name.split(".batch-")[1].split("-")[0])
                if pids is None or pid in pids:
                    os.kill(pid, signal.SIGKILL)
                    killed.update(pid=pid, item=p.parent.name, staging=p)
                    return
            time.sleep(0.005)

    threading.Thread(target=watch, daemon=True).start()
    return killed


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_port(port: int, proc, timeout: float = 60.0):
    t = time.monotonic()
    while time.monotonic() - t < timeout:
        if proc.poll() is not None:
            raise AssertionError(f"dask scheduler exited with {proc.returncode}")
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.1)
    raise AssertionError("dask scheduler did not listen")


@pytest.mark.slow  # a Dask cluster of worker processes, each starting Taichi
@pytest.mark.slow
def test_external_scheduler_survives_a_worker_killed_while_holding_an_item(
        scans, references, taichi_runtime, tmp_path):
    base, paths = scans
    coll = _csv(base, GOOD, "cluster.csv")
    outroot = tmp_path / "outroot"
    port = _free_port()
    sfile = tmp_path / "scheduler.json"
    env = dict(os.environ, ENABLE_TAICHI_HEADER_PRINT="0", TI_SKIP_VERSION_CHECK="ON",
               RELIEFSCAN_CACHE_DIR=taichi_runtime.cache_dir)
    dask = [sys.executable, "-m", "distributed.cli.dask_scheduler"]
    logs = tmp_path / "logs"
    logs.mkdir()
    procs = []
    try:
        sched = subprocess.Popen(dask + ["--host", "127.0.0.1", "--port", str(port),
                                         "--no-dashboard", "--scheduler-file", str(sfile)],
                                 env=env,
                                 stdout=open(logs / "scheduler.log", "w"), stderr=subprocess.STDOUT)
        procs.append(sched)
        _wait_port(port, sched)
        addr = f"tcp://127.0.0.1:{port}"
        workers = []
        for k in range(2):  # no nanny: the worker process is the one we kill, and stays dead
            w = subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_worker",
                                  "--scheduler-file", str(sfile), "--nthreads", "1",
                                  "--no-nanny", "--no-dashboard", "--host", "127.0.0.1",
                                  "--resources", "memory=2e9", "--name", f"w{k}"], env=env,
                                 stdout=open(logs / f"worker{k}.log", "w"),
                                 stderr=subprocess.STDOUT)
            procs.append(w)
            workers.append(w)
        pids = {w.pid for w in workers}
        killed = _kill_holder_in_background(outroot, pids)
        rc = main(["batch", str(coll), str(outroot), "--scheduler", addr, "--model",
                   "lambertian", "--retries", "1", "-q"])
        assert killed, "no worker was seen holding an item"
        assert rc == 0
        records = json.loads((outroot / "collection.json").read_text())["items"]
        assert [r["status"] for r in records] == ["ok"] * 5
        victim = next(r for r in records if r["object"] == killed["item"])
        assert victim["pid"] != killed["pid"]  # finished on the surviving worker
        for name in GOOD:
            _assert_same_as_alone(outroot / name / _face(name), references / name)
        _no_leftovers(outroot)
        assert not killed["staging"].exists()
        assert json.loads(sfile.read_text())["address"] == addr
        # --scheduler-file: touching t3 redoes it alone, on the surviving worker
        mtimes = {n: (outroot / n / _face(n) / "result.json").stat().st_mtime_ns for n in GOOD}
        frame = paths["t3"] / "frames" / "a000_white.png"
        st = frame.stat()
        os.utime(frame, ns=(st.st_atime_ns, st.st_mtime_ns + 5_000_000_000))
        by_file = ["batch", str(coll), str(outroot), "--scheduler-file", str(sfile), "--model",
                   "lambertian", "-q"]
        assert main(by_file) == 0
        doc = json.loads((outroot / "collection.json").read_text())
        assert doc["cluster"] == f"scheduler {addr}"
        assert [r["status"] for r in doc["items"]] == ["skipped", "skipped", "ok", "skipped",
                                                       "skipped"]
        assert doc["items"][2]["pid"] in pids - {killed["pid"]}
        _assert_same_as_alone(outroot / "t3" / "obverse", references / "t3")
        assert {n: (outroot / n / _face(n) / "result.json").stat().st_mtime_ns
                for n in GOOD if n != "t3"} == {n: m for n, m in mtimes.items() if n != "t3"}
        # and once more by scheduler file: every item is done, nothing runs
        mtimes = {n: (outroot / n / _face(n) / "result.json").stat().st_mtime_ns for n in GOOD}
        assert main(by_file) == 0
        doc = json.loads((outroot / "collection.json").read_text())
        assert [r["status"] for r in doc["items"]] == ["skipped"] * 5 and doc["cluster"] is None
        assert {n: (outroot / n / _face(n) / "result.json").stat().st_mtime_ns
                for n in GOOD} == mtimes
        _no_leftovers(outroot)
    finally:
        for p in reversed(procs):
            if p.poll() is None:
                p.terminate()
        for p in procs:
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()


def test_collection_files_and_their_errors(tmp_path):
    scan = tmp_path / "scans" / "a"
    (scan).mkdir(parents=True)
    (scan / "scan.json").write_text("{}")
    toml = tmp_path / "c.toml"
    toml.write_text('[[scan]]\npath = "scans/a"\nobject = "K 1"\nface = "obverse"\n'
                    'period = "Ur III"\n[scan.extra]\nshelf = 4\n')
    c = load_collection(toml)
    assert c.kind == "toml" and c.items[0].scan == scan and c.items[0].key == "K 1/obverse"
    assert c.items[0].metadata == {"period": "Ur III", "extra": {"shelf": 4}}
    # folder: ROOT/<object>/scan.json and ROOT/<object>/<face>/scan.json
    (tmp_path / "scans" / "b" / "rev").mkdir(parents=True)
    (tmp_path / "scans" / "b" / "rev" / "scan.json").write_text("{}")
    c = load_collection(tmp_path / "scans")
    assert [i.key for i in c] == ["a/main", "b/rev"] and c.kind == "folder"
    # errors name the file, the line or table, and the field
    bad = {"nopath.csv": ("object,face\nx,y\n", "nopath.csv:1: the header"),
           "fields.csv": ("path,object\nscans/a,x\nscans/a,y,z\n", "fields.csv:3: 3 fields"),
           "name.csv": ("path,object\nscans/a,../up\n", "name.csv:2: field 'object'"),
           "twice.csv": ("path,object\nscans/a,x\n# comment\nscans/b/rev,x\n",
                         "twice.csv:4: object 'x', face 'main' is listed twice (first at"),
           "empty.csv": ("path\n", "a header but no scan rows"),
           "t.toml": ('[[scan]]\nobject = "x"\n', "t.toml [[scan]] #1: field 'path' is missing"),
           "u.toml": ('scans = 1\n', "unknown top-level key 'scans'"),
           "v.toml": ('[[scan]\n', "not valid TOML"),
           "w.toml": ('[[scan]]\npath = 3\n', "field 'path' must be a string"),
           "res.csv": ("path,object\nscans/a,thumbnails\n", "is a name batch writes"),
           "x.txt": ("", "unknown collection file type")}
    for name, (text, expected) in bad.items():
        (tmp_path / name).write_text(text)
        with pytest.raises(CollectionError) as e:
            load_collection(tmp_path / name)
        assert expected in str(e.value), (name, str(e.value))
    with pytest.raises(CollectionError, match="is a single scan"):
        load_collection(scan)


def _file(p: Path) -> Path:
    p.write_text("x")
    return p


def test_outroot_safety(scans, tmp_path):
    base, paths = scans
    coll = _csv(base, ["t1"], "one.csv")
    from acquisition.safety import OutputSafetyError
    for outroot, expected in ((paths["t1"] / "out", "lies inside the scan folder"),
                              (base, "contains the"),
                              (coll, "is the collection file"),
                              (_file(tmp_path / "afile"), "exists and is a file")):
        with pytest.raises(OutputSafetyError, match=expected):
            batch(coll, outroot, config=CFG, progress=False)
    foreign = tmp_path / "mine"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("a user's file")
    with pytest.raises(OutputSafetyError, match="not the output of an earlier reliefscan batch"):
        batch(coll, foreign, config=CFG, progress=False)
    assert main(["batch", str(coll), str(foreign), "-q"]) == 2
    # an item whose OUT is somebody else's folder fails alone, with the reason
    outroot = tmp_path / "outroot"
    (outroot / "t1" / "obverse").mkdir(parents=True)
    (outroot / "t1" / "obverse" / "notes.txt").write_text("not ours")
    from acquisition import safety
    safety.write_marker(outroot, "collection")
    records = batch(coll, outroot, options=BatchOptions(config=CFG), progress=False)
    assert records[0]["status"] == "failed" and records[0]["exit_class"] == "input"
    assert "was not written by reliefscan" in records[0]["error"]
    assert (outroot / "t1" / "obverse" / "notes.txt").read_text() == "not ours"


@pytest.mark.slow
def test_report_page_opens_offline_sorts_and_shows_thumbnails(scans, references, tmp_path):
    """index.html in headless Chromium (the system's, as tests/test_viewer.py drives it): every
    thumbnail loads, nothing but file:// is requested, a header click sorts by that column."""
    from tests.viewer.test_viewer import CHROMIUM, LAUNCH_ARGS, _browser_skip_reason
    if _browser_skip_reason():
        pytest.skip(_browser_skip_reason())
    from acquisition.batch.report import figures, thumbnail_path, write_report, write_thumbnail
    outroot = tmp_path / "outroot"
    records = []
    for k, name in enumerate(GOOD):
        out = outroot / name / "obverse"
        shutil.copytree(references / name, out)
        write_thumbnail(out, thumbnail_path(outroot, name, "obverse"))
        result = json.loads((out / "result.json").read_text())
        records.append({"object": name, "face": "obverse", "key": f"{name}/obverse",
                        "out": str(out), "out_rel": f"{name}/obverse", "status": "ok",
                        "seconds": 10.0 - k, "figures": figures(result)})
    records.append({"object": "bad", "face": "obverse", "key": "bad/obverse", "out": "x",
                    "out_rel": "bad/obverse", "status": "failed", "seconds": 0.5,
                    "exit_class": "input", "error": "frames/a090.png: truncated PNG"})
    write_report(outroot, records, {"collection": "demo.csv", "counts": {"ok": 5, "failed": 1},
                                    "seconds": 12.0, "finished": "now", "cluster": "test"})
    import tempfile

    from playwright.sync_api import sync_playwright
    profile = tempfile.mkdtemp(prefix="reliefscan-chromium-")
    try:
        with sync_playwright() as p:
            ctx = p.chromium.launch_persistent_context(
                profile, executable_path=CHROMIUM, headless=True, args=LAUNCH_ARGS,
                viewport={"width": 1400, "height": 900})
            page = ctx.new_page()
            requests, errors = [], []
            page.on("request", lambda r: requests.append(r.url))
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.goto((outroot / "index.html").as_uri())
            page.wait_for_load_state("load")
            assert page.evaluate("() => document.images.length") == 5
            # the thumbnails load lazily (a collection has hundreds): bring each into view
            for k in range(5):
                page.locator("img").nth(k).scroll_into_view_if_needed()
            page.wait_for_function("() => Array.from(document.images).every(i => i.complete "
                                   "&& i.naturalWidth > 0)", timeout=30_000)

            def column(i):
                return page.evaluate(f"() => Array.from(document.querySelector('tbody').rows)"
                                     f".map(r => r.cells[{i}].textContent)")
            names = page.evaluate("() => Array.from(document.querySelectorAll('th'))"
                                  ".map(h => h.textContent)")
            t = names.index("time s")
            page.click("th:has-text('time s')")
            times = [float(v) for v in column(t)]
            assert times == sorted(times) and times[0] == 0.5
            page.click("th:has-text('time s')")
            assert [float(v) for v in column(t)] == sorted(times, reverse=True)
            page.click("th:has-text('status')")
            assert column(names.index("status"))[0] == "failed"
            assert errors == [] and all(u.startswith("file://") for u in requests), requests
            ctx.close()
    finally:
        shutil.rmtree(profile, ignore_errors=True)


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
        assert r["items_per_hour_at_10GBps"] == pytest.approx(min(r["compute_items_per_hour"],
                                                                  18000))
    called = {}
    monkeypatch.setattr(bench_batch, "cmd", lambda args: called.setdefault("n", args.batch_scans)
                        and 0)
    assert main(["bench", "--batch", "--batch-scans", "3", "-q"]) == 0 and called == {"n": 3}


def test_batch_takes_every_option_of_reconstruct():
    """batch maps reconstruct's options through scripts/cli_reconstruct.reconstruct_config: an option
    added to reconstruct must be added to batch too (only the per-scan ones are not)."""
    from scripts.cli import build_parser
    sub = next(a for a in build_parser()._actions if a.dest == "command").choices
    per_scan = {"scan", "out", "overwrite", "rrd", "rerun_spawn", "help"}
    recon = {a.dest for a in sub["reconstruct"]._actions} - per_scan
    assert recon - {a.dest for a in sub["batch"]._actions} == set()


def test_old_results_moved_aside_by_a_killed_worker_are_removed_only_when_ours(tmp_path,
                                                                                monkeypatch):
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
    kept = [out.parent / ".obverse.old-0123456789abc",  # not replace_folder's naming
            out.parent / ".obverse.old-0123456789AB", out.parent / ".obverse.old-",
            out.parent / "obverse.old-0123456789ab", out.parent / ".reverse.old-0123456789ab",
            out.parent / ".obverse.batch-1-0123abcd"]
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
