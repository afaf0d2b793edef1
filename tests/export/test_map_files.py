"""normals.png, albedo.png and mask.png: the same files whichever order their writes run in."""

import json
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from acquisition.export.outputs import map_jobs, read_maps, write_maps


def _maps(shape=(24, 31), seed=3):
    rng = np.random.default_rng(seed)
    n = rng.normal(size=(*shape, 3))
    n[..., 2] = np.abs(n[..., 2]) + 0.2
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    albedo = rng.uniform(0.0, 1.0, shape)
    mask = rng.uniform(size=shape) > 0.2
    return n.astype(np.float32), albedo.astype(np.float32), mask


def test_map_jobs_on_threads_write_what_write_maps_writes(tmp_path):
    normals, albedo, mask = _maps()
    result = {"kind": "test", "value": 1.5}
    a, b = tmp_path / "a", tmp_path / "b"
    a.mkdir()
    b.mkdir()
    write_maps(a, normals, albedo, mask, result)
    jobs = map_jobs(b, normals, albedo, mask)
    assert len(jobs) == 3
    with ThreadPoolExecutor(max_workers=2) as pool:  # reversed, two at a time
        for fut in [pool.submit(job) for job in reversed(jobs)]:
            fut.result()
    for name in ("normals.png", "albedo.png", "mask.png"):
        assert (a / name).read_bytes() == (b / name).read_bytes(), name
    assert not (b / "result.json").exists()  # map_jobs writes the images only
    assert json.loads((a / "result.json").read_text()) == result
    back = read_maps(a)
    assert np.array_equal(back.mask, mask)
    assert np.allclose(back.albedo[mask], albedo[mask], atol=1 / 65535)
    assert np.allclose(back.normals[mask], normals[mask], atol=1e-4)
