"""The simulated rig against ``reliefscan simulate``: a scan of ``sim:TARGET`` must hold the
frames that simulating the same scene writes, bit for bit (shared by the capture and the
rig-fidelity tests)."""

import numpy as np

from acquisition.scan import load_scan


def assert_same_frames(a, b):
    """The scans in folders ``a`` and ``b`` list the same frames with the same pixels; returns
    both, loaded."""
    A, B = load_scan(a), load_scan(b)
    assert A.manifest["frames"] == B.manifest["frames"]
    for fa, fb in zip(A.frames, B.frames):
        np.testing.assert_array_equal(A.read(fa), B.read(fb), err_msg=fa.file)  # bit-identical
    return A, B


def simulate_and_scan(tmp_path, target, options, rig):
    """``reliefscan simulate TARGET tmp_path/sim OPTIONS`` and ``reliefscan scan --rig RIG
    tmp_path/scan``, both through the command line; returns the two scans, loaded, after
    :func:`assert_same_frames`."""
    from scripts import cli_scan
    from scripts.cli import main

    sim, scan = tmp_path / "sim", tmp_path / "scan"
    assert main(["simulate", target, str(sim), *options, "-q"]) == 0
    assert cli_scan.main(["--rig", rig, str(scan), "-q"]) == 0
    return assert_same_frames(sim, scan)
