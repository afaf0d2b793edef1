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
from acquisition.reconstruction.pipeline import PhotometricConfig, ReconstructConfig, reconstruct
from scripts.cli import main

CFG = ReconstructConfig(photometric=PhotometricConfig(model="lambertian"))
GOOD = [f"t{i}" for i in range(1, 6)]
MAP_FILES = ("normals.png", "albedo.png", "mask.png")
IGNORED_KEYS = {
    "timings_s",
    "seconds",
    "batch",
    "path",
    "timeline",
}  # run-dependent, not result numbers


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
    scans, references, taichi_runtime, tmp_path
):
    base, paths = scans
    coll = _csv(base, GOOD[:3] + ["bad"] + GOOD[3:])
    outroot = tmp_path / "outroot"
    opts = dict(config=CFG, workers=2, arch=taichi_runtime.arch, cache_dir=taichi_runtime.cache_dir)
    # the first pass through the Python API on a client of our own, which batch leaves open
    from distributed import Client, LocalCluster

    with (
        LocalCluster(
            n_workers=2,
            threads_per_worker=1,
            processes=True,
            host="127.0.0.1",
            dashboard_address="127.0.0.1:0",
            memory_limit=0,
            resources={"memory": 2e9},
            silence_logs=50,
        ) as cluster,
        Client(cluster) as client,
    ):
        records = batch(
            coll,
            outroot,
            client,
            progress=False,
            **{k: v for k, v in opts.items() if k != "workers"},
        )
        assert client.status == "running"
        assert client.submit(os.getpid, pure=False).result(timeout=60) in {
            r["pid"] for r in records if r["status"] == "ok"
        }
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
    assert (
        main(["batch", str(coll), str(outroot), "--model", "lambertian", "-q", "--workers", "2"])
        == 2
    )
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
    assert (
        "local cluster: 2 worker"
        in json.loads((outroot / "collection.json").read_text())["cluster"]
    )  # the embedded cluster
    assert (outroot / "t2" / "reverse" / "viewer" / "index.html").is_file()  # --viewer
    assert 'href="t2/reverse/viewer/index.html"' in (outroot / "index.html").read_text()
    status = {r["object"]: r["status"] for r in records}
    assert status == {
        "t1": "skipped",
        "t2": "ok",
        "t3": "skipped",
        "bad": "failed",
        "t4": "skipped",
        "t5": "skipped",
    }
    t2 = next(r for r in records if r["object"] == "t2")
    assert t2["previous"] == "stale" and t2["attempts"] == 2 and t2["pid"] != killed["pid"]
    new_fp = json.loads((outroot / "t2/reverse/result.json").read_text())["batch"]["fingerprint"]
    assert new_fp != old_fp
    _assert_same_as_alone(outroot / "t2" / "reverse", references / "t2")
    assert {
        n: (outroot / n / _face(n) / "result.json").stat().st_mtime_ns for n in GOOD if n != "t2"
    } == {n: m for n, m in mtimes.items() if n != "t2"}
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
    scans, references, taichi_runtime, tmp_path
):
    base, paths = scans
    coll = _csv(base, GOOD, "cluster.csv")
    outroot = tmp_path / "outroot"
    port = _free_port()
    sfile = tmp_path / "scheduler.json"
    env = dict(
        os.environ,
        ENABLE_TAICHI_HEADER_PRINT="0",
        TI_SKIP_VERSION_CHECK="ON",
        RELIEFSCAN_CACHE_DIR=taichi_runtime.cache_dir,
    )
    dask = [sys.executable, "-m", "distributed.cli.dask_scheduler"]
    logs = tmp_path / "logs"
    logs.mkdir()
    procs = []
    try:
        sched = subprocess.Popen(
            dask
            + [
                "--host",
                "127.0.0.1",
                "--port",
                str(port),
                "--no-dashboard",
                "--scheduler-file",
                str(sfile),
            ],
            env=env,
            stdout=open(logs / "scheduler.log", "w"),
            stderr=subprocess.STDOUT,
        )
        procs.append(sched)
        _wait_port(port, sched)
        addr = f"tcp://127.0.0.1:{port}"
        workers = []
        for k in range(2):  # no nanny: the worker process is the one we kill, and stays dead
            w = subprocess.Popen(
                [
                    sys.executable,
                    "-m",
                    "distributed.cli.dask_worker",
                    "--scheduler-file",
                    str(sfile),
                    "--nthreads",
                    "1",
                    "--no-nanny",
                    "--no-dashboard",
                    "--host",
                    "127.0.0.1",
                    "--resources",
                    "memory=2e9",
                    "--name",
                    f"w{k}",
                ],
                env=env,
                stdout=open(logs / f"worker{k}.log", "w"),
                stderr=subprocess.STDOUT,
            )
            procs.append(w)
            workers.append(w)
        pids = {w.pid for w in workers}
        killed = _kill_holder_in_background(outroot, pids)
        rc = main(
            [
                "batch",
                str(coll),
                str(outroot),
                "--scheduler",
                addr,
                "--model",
                "lambertian",
                "--retries",
                "1",
                "-q",
            ]
        )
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
        by_file = [
            "batch",
            str(coll),
            str(outroot),
            "--scheduler-file",
            str(sfile),
            "--model",
            "lambertian",
            "-q",
        ]
        assert main(by_file) == 0
        doc = json.loads((outroot / "collection.json").read_text())
        assert doc["cluster"] == f"scheduler {addr}"
        assert [r["status"] for r in doc["items"]] == [
            "skipped",
            "skipped",
            "ok",
            "skipped",
            "skipped",
        ]
        assert doc["items"][2]["pid"] in pids - {killed["pid"]}
        _assert_same_as_alone(outroot / "t3" / "obverse", references / "t3")
        assert {
            n: (outroot / n / _face(n) / "result.json").stat().st_mtime_ns
            for n in GOOD
            if n != "t3"
        } == {n: m for n, m in mtimes.items() if n != "t3"}
        # and once more by scheduler file: every item is done, nothing runs
        mtimes = {n: (outroot / n / _face(n) / "result.json").stat().st_mtime_ns for n in GOOD}
        assert main(by_file) == 0
        doc = json.loads((outroot / "collection.json").read_text())
        assert [r["status"] for r in doc["items"]] == ["skipped"] * 5 and doc["cluster"] is None
        assert {
            n: (outroot / n / _face(n) / "result.json").stat().st_mtime_ns for n in GOOD
        } == mtimes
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


def _file(p: Path) -> Path:
    p.write_text("x")
    return p


def test_outroot_safety(scans, tmp_path):
    base, paths = scans
    coll = _csv(base, ["t1"], "one.csv")
    from acquisition.safety import OutputSafetyError

    for outroot, expected in (
        (paths["t1"] / "out", "lies inside the scan folder"),
        (base, "contains the"),
        (coll, "is the collection file"),
        (_file(tmp_path / "afile"), "exists and is a file"),
    ):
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
    from tests.viewer.test_viewer import CHROMIUM, _browser_skip_reason, launch_headless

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
        records.append(
            {
                "object": name,
                "face": "obverse",
                "key": f"{name}/obverse",
                "out": str(out),
                "out_rel": f"{name}/obverse",
                "status": "ok",
                "seconds": 10.0 - k,
                "figures": figures(result),
            }
        )
    records.append(
        {
            "object": "bad",
            "face": "obverse",
            "key": "bad/obverse",
            "out": "x",
            "out_rel": "bad/obverse",
            "status": "failed",
            "seconds": 0.5,
            "exit_class": "input",
            "error": "frames/a090.png: truncated PNG",
        }
    )
    write_report(
        outroot,
        records,
        {
            "collection": "demo.csv",
            "counts": {"ok": 5, "failed": 1},
            "seconds": 12.0,
            "finished": "now",
            "cluster": "test",
        },
    )
    import tempfile

    from playwright.sync_api import sync_playwright

    profile = tempfile.mkdtemp(prefix="reliefscan-chromium-")
    try:
        with sync_playwright() as p:
            ctx = launch_headless(p, profile, CHROMIUM, viewport={"width": 1400, "height": 900})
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
            page.wait_for_function(
                "() => Array.from(document.images).every(i => i.complete && i.naturalWidth > 0)",
                timeout=30_000,
            )

            def column(i):
                return page.evaluate(
                    f"() => Array.from(document.querySelector('tbody').rows)"
                    f".map(r => r.cells[{i}].textContent)"
                )

            names = page.evaluate(
                "() => Array.from(document.querySelectorAll('th')).map(h => h.textContent)"
            )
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
