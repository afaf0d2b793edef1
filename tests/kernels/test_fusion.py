"""Tests for kernels.fusion: kernels vs numpy references, Fried start on analytic surfaces,
fusion of a sphere cap and a flat block, paper vs SOR, error paths."""

import numpy as np
import pytest
from scipy.ndimage import gaussian_filter

from kernels import fusion
from kernels.fusion import (
    FusionResult,
    fried_block_start,
    fried_block_start_reference,
    fuse_height,
    fusion_energy,
    fusion_sweep,
    fusion_sweep_reference,
    median_filter_sl,
    median_filter_sl_reference,
)

# Kernel vs numpy reference (float32 kernel vs float64 reference, heights ~0.1-1 mm).
SWEEP_ATOL_MM = 1e-6
SWEEP_RTOL = 1e-5  # also for the mean adjustment
ENERGY_RTOL = 1e-5  # Taichi energy (float32 terms, float64 sums) vs numpy float64
MEDIAN_RTOL = 1e-6
FRIED_KERNEL_ATOL_MM = 1e-6  # Taichi (float32 solve) vs numpy (float64) Fried start
DRIVER_ATOL_MM = 1e-6  # CPU pixel-run driver vs one-pixel-per-thread (GPU) driver
# Fried start on exact quadratic data (float32 output of heights up to ~5 mm).
FRIED_ATOL_MM = 2e-6
# Energy must not rise from one sweep to the next by more than rounding.
ENERGY_MONOTONE_RTOL = 1e-6
# Sphere cap: the faster method's error may exceed the paper's by at most this fraction.
SAME_ERROR_RTOL = 0.05
# Flat block: fused std over the centre at most this fraction of the structured light's.
FLAT_STD_RATIO = 0.2

SPHERE_N, SPHERE_PITCH, SPHERE_R, SPHERE_POLAR_DEG = 256, 0.1, 11.0, 60.0
SL_NOISE_MM, SL_BLUR_PX = 0.030, 2.0


# ----------------------------------------------------------------------------------------------
# Scene builders
# ----------------------------------------------------------------------------------------------


def grid(shape, pitch):
    """x = +col, y = -row (CONVENTIONS.md), in mm."""
    r, c = np.indices(shape, dtype=np.float64)
    return c * pitch, -r * pitch


def normals_from_slopes(gx, gy):
    """Unit normals of a surface with slopes (dh/dx, dh/dy): n ~ (-gx, -gy, 1)."""
    n = np.stack([-gx, -gy, np.ones_like(gx)], axis=-1)
    return n / np.linalg.norm(n, axis=-1, keepdims=True)


def sphere_cap_scene(seed=0):
    """256 x 256 at chi = 0.1 mm, R = 11 mm, cap within 60 deg of the top; structured light
    blurred (2 px) with 30 um noise, NaN outside the cap and in six 7 x 7 holes."""
    n_px, chi, rad = SPHERE_N, SPHERE_PITCH, SPHERE_R
    r, c = np.indices((n_px, n_px), dtype=np.float64)
    x = (c - n_px / 2 + 0.5) * chi
    y = -(r - n_px / 2 + 0.5) * chi
    rho2 = x * x + y * y
    sin_cap = np.sin(np.deg2rad(SPHERE_POLAR_DEG))
    cap = rho2 < (rad * sin_cap) ** 2
    z = np.sqrt(np.maximum(rad * rad - rho2, 0.0))
    truth = z - rad * np.cos(np.deg2rad(SPHERE_POLAR_DEG))
    normals = np.stack([x, y, z], axis=-1) / rad
    rng = np.random.default_rng(seed)
    h_sl = gaussian_filter(truth, SL_BLUR_PX) + rng.normal(0, SL_NOISE_MM, truth.shape)
    holes = np.zeros(truth.shape, bool)
    for _ in range(6):
        i, j = rng.integers(80, 176, 2)
        holes[i - 3 : i + 4, j - 3 : j + 4] = True
    h_sl = np.where(cap & ~holes, h_sl, np.nan).astype(np.float32)
    inner = cap & (rho2 < (rad * np.sin(np.deg2rad(SPHERE_POLAR_DEG - 2))) ** 2)
    return dict(
        truth=truth,
        normals=normals.astype(np.float32),
        h_sl=h_sl,
        valid=cap,
        holes=holes & inner,
        inner=inner,
        pitch=chi,
    )


def rms_um(a, b, mask):
    return float(np.sqrt(np.mean((np.asarray(a, np.float64) - b)[mask] ** 2)) * 1e3)


def random_problem(rng, shape=(37, 71), pitch=0.1):
    """Random normals (some invalid), height and structured light with holes; |dh_SL| spans
    both branches of Eq. 11."""
    n = rng.normal(size=shape + (3,))
    n[..., 2] = np.abs(n[..., 2]) + 0.3
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    n[rng.uniform(size=shape) < 0.03, 2] = 0.01  # too steep: not usable
    valid = rng.uniform(size=shape) > 0.1
    h = (1.0 + rng.normal(scale=0.05, size=shape)).astype(np.float32)
    h_sl = (h + rng.normal(scale=pitch, size=shape)).astype(np.float32)
    h_sl[rng.uniform(size=shape) < 0.1] = np.nan
    return h, n.astype(np.float32), h_sl, valid, pitch


@pytest.fixture(scope="module")
def sphere():
    return sphere_cap_scene()


@pytest.fixture(scope="module")
def sphere_runs(sphere):
    """Both methods with the paper's stop rule, and with a tight tolerance (chi / 10^4)."""
    s = sphere
    args = (s["normals"], s["h_sl"], s["pitch"], s["valid"])
    tight = s["pitch"] / 1e4
    return {
        "paper": fuse_height(*args, method="paper"),
        "sor": fuse_height(*args, method="sor"),
        "paper tight": fuse_height(*args, method="paper", tol=tight, max_sweeps=3000),
        "sor tight": fuse_height(*args, method="sor", tol=tight, max_sweeps=3000),
    }


# ----------------------------------------------------------------------------------------------
# Kernels vs references
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("method", fusion.METHODS)
@pytest.mark.parametrize("seed", [0, 1])
def test_sweep_kernel_matches_reference(method, seed):
    h, n, h_sl, valid, chi = random_problem(np.random.default_rng(seed))
    got = fusion_sweep(h, n, h_sl, chi, valid, method=method)
    ref = fusion_sweep_reference(h, n, h_sl, chi, valid, method=method)
    assert got.height.dtype == np.float32 and got.height.shape == h.shape
    np.testing.assert_allclose(got.height, ref.height, rtol=SWEEP_RTOL, atol=SWEEP_ATOL_MM)
    assert got.mean_adjustment_mm == pytest.approx(ref.mean_adjustment_mm, rel=SWEEP_RTOL)
    assert np.abs(got.height - h).max() > 1e-3  # the sweep did something


@pytest.mark.slow  # the one-pixel-per-thread (GPU) driver's compile: ~2 s CPU; CI runs it
@pytest.mark.parametrize("method", fusion.METHODS)
def test_sweep_drivers_agree(method):
    """The CPU pixel-run driver and the one-pixel-per-thread (GPU) driver, both on the CPU."""
    h, n, h_sl, valid, chi = random_problem(np.random.default_rng(2), shape=(29, 83))
    p = fusion.sweep_problem(n, h_sl, chi, valid)
    out = []
    for per_pixel in (False, True):
        solver = fusion.SweepSolver(h, p, per_pixel=per_pixel)
        total, energy = solver.sweep(method, fusion.DEFAULT_OMEGA, with_energy=True)
        out.append((solver.height(), total, energy, solver.energy()))
    np.testing.assert_allclose(out[0][0], out[1][0], atol=DRIVER_ATOL_MM)
    for a, b in zip(out[0][1:], out[1][1:]):
        assert a == pytest.approx(b, rel=ENERGY_RTOL)


def test_energy_kernel_matches_reference():
    h, n, h_sl, valid, chi = random_problem(np.random.default_rng(3))
    p = fusion.sweep_problem(n, h_sl, chi, valid)
    solver = fusion.SweepSolver(h, p)
    assert solver.energy() == pytest.approx(fusion_energy(h, n, h_sl, chi, valid), rel=ENERGY_RTOL)
    _, e_in = solver.sweep("paper", with_energy=True)  # E of the sweep's input
    assert e_in == pytest.approx(fusion_energy(h, n, h_sl, chi, valid), rel=ENERGY_RTOL)


def test_energy_small_residuals_no_cancellation():
    """Phi ~ e^4 / (8 chi^2) for tiny e: the kernel's log-free form keeps float32 accuracy."""
    chi = 0.1
    shape = (8, 40)
    h = np.zeros(shape, np.float32)
    n = np.zeros(shape + (3,), np.float32)
    n[..., 2] = 1
    e = np.linspace(1e-4, 1.5, shape[1]) * chi  # |e| / chi from 1e-4 to 1.5
    h_sl = np.broadcast_to(e, shape).astype(np.float32)
    p = fusion.sweep_problem(n, h_sl, chi, None)
    got = fusion.SweepSolver(h, p).energy()
    ref = fusion_energy(h, n, h_sl, chi)
    assert got == pytest.approx(ref, rel=ENERGY_RTOL)
    tiny = np.full(shape, 1e-3 * chi, np.float32)  # x = 5e-7
    got = fusion.SweepSolver(h, fusion.sweep_problem(n, tiny, chi, None)).energy()
    assert got == pytest.approx(4 * shape[0] * shape[1] * (5e-7**2 / 2), rel=1e-4)


def test_median_filter_matches_reference():
    rng = np.random.default_rng(4)
    h = rng.normal(size=(33, 47)).astype(np.float32)
    h[rng.uniform(size=h.shape) < 0.2] = np.nan
    h[5:12, 8:15] = np.nan  # a hole bigger than the window
    for size in (3, 5):
        got = median_filter_sl(h, size)
        ref = median_filter_sl_reference(h, size)
        assert np.array_equal(np.isnan(got), np.isnan(h))  # holes neither filled nor spread
        np.testing.assert_allclose(got[~np.isnan(h)], ref[~np.isnan(h)], rtol=MEDIAN_RTOL)
    np.testing.assert_array_equal(median_filter_sl(h, 1), h)


def test_median_filter_removes_outlier_keeps_plane():
    x, y = grid((20, 20), 0.1)
    plane = (0.2 * x + 0.1 * y).astype(np.float32)
    h = plane.copy()
    h[10, 10] = 5.0
    got = median_filter_sl(h, 5)
    assert abs(got[10, 10] - plane[10, 10]) < 0.05
    # Away from the edges the median of a plane's window is the plane.
    np.testing.assert_allclose(
        got[2:-2, 2:-2][h[2:-2, 2:-2] != 5.0], plane[2:-2, 2:-2][h[2:-2, 2:-2] != 5.0], atol=1e-6
    )


# ----------------------------------------------------------------------------------------------
# Fried block start
# ----------------------------------------------------------------------------------------------

QUADRATICS = {
    # name: (h, dh/dx, dh/dy) as functions of (x, y)
    "plane": (
        lambda x, y: 0.3 * x - 0.2 * y + 1.0,
        lambda x, y: 0.3 + 0 * x,
        lambda x, y: -0.2 + 0 * x,
    ),
    "paraboloid": (
        lambda x, y: 2.0 - 0.04 * ((x - 2) ** 2 + (y + 1.5) ** 2),
        lambda x, y: -0.08 * (x - 2),
        lambda x, y: -0.08 * (y + 1.5),
    ),
    "quadratic with xy": (
        lambda x, y: 0.05 * (x - 2) ** 2 + 0.08 * (y + 1.5) ** 2 + 0.02 * x * y,
        lambda x, y: 0.1 * (x - 2) + 0.02 * y,
        lambda x, y: 0.16 * (y + 1.5) + 0.02 * x,
    ),
}


FRIED = {"kernel": fried_block_start, "reference": fried_block_start_reference}


@pytest.mark.parametrize("impl", list(FRIED))
@pytest.mark.parametrize("name", list(QUADRATICS))
@pytest.mark.parametrize("shape", [(32, 40), (30, 41)])  # whole and shifted last blocks
def test_fried_start_exact_on_quadratics(impl, name, shape):
    f, fx, fy = QUADRATICS[name]
    x, y = grid(shape, 0.1)
    truth = f(x, y)
    n = normals_from_slopes(fx(x, y), fy(x, y))
    h0 = FRIED[impl](n, truth.astype(np.float32), 0.1)
    assert h0.dtype == np.float32 and h0.shape == shape
    np.testing.assert_allclose(h0, truth, atol=FRIED_ATOL_MM)


@pytest.mark.parametrize(
    "shape, block", [((30, 41), 4), ((32, 40), 4), ((13, 22), 3), ((5, 7), 4), ((2, 9), 4)]
)
def test_fried_kernel_matches_reference(shape, block):
    """Random normals (some unusable) and structured light with holes, whole empty blocks."""
    rng = np.random.default_rng(7)
    n = np.dstack([rng.normal(0, 0.3, shape), rng.normal(0, 0.3, shape), np.ones(shape)])
    valid = rng.uniform(size=shape) > 0.1
    h_sl = (1.0 + rng.normal(0, 0.05, shape)).astype(np.float32)
    h_sl[rng.uniform(size=shape) < 0.3] = np.nan
    h_sl[:8, :8] = np.nan
    h_sl[-1, -1] = 1.0
    got = fried_block_start(n, h_sl, 0.1, block, valid=valid)
    ref = fried_block_start_reference(n, h_sl, 0.1, block, valid=valid)
    np.testing.assert_allclose(got, ref, atol=FRIED_KERNEL_ATOL_MM)


@pytest.mark.parametrize("name", ["plane", "paraboloid"])
def test_fried_start_fills_structured_light_holes_from_normals(name):
    """Blocks without structured light get their mean carried from neighbours by the slopes."""
    f, fx, fy = QUADRATICS[name]
    x, y = grid((40, 44), 0.1)
    truth = f(x, y)
    n = normals_from_slopes(fx(x, y), fy(x, y))
    h_sl = truth.astype(np.float32)
    h_sl[6:30, 10:27] = np.nan  # whole blocks and partial blocks without data
    h_sl[0:3, 0:3] = np.nan  # a corner block with a few pixels left
    h0 = fried_block_start(n, h_sl, 0.1)
    np.testing.assert_allclose(h0, truth, atol=FRIED_ATOL_MM)


def test_fried_start_ignores_unusable_normals_and_thin_maps():
    x, y = grid((3, 17), 0.1)
    truth = 0.3 * x - 0.2 * y
    n = normals_from_slopes(0.3 + 0 * x, -0.2 + 0 * x)
    valid = np.ones(truth.shape, bool)
    valid[1, 5] = False
    n[1, 5] = np.nan  # masked out: must not poison its blocks
    h0 = fried_block_start(n, truth.astype(np.float32), 0.1, valid=valid)
    np.testing.assert_allclose(h0, truth, atol=FRIED_ATOL_MM)
    row = fried_block_start(n[:1], truth[:1].astype(np.float32), 0.1)  # one-pixel-thin map
    np.testing.assert_allclose(row, truth[:1], atol=FRIED_ATOL_MM)


# ----------------------------------------------------------------------------------------------
# Fusion
# ----------------------------------------------------------------------------------------------


def test_exact_surface_is_a_fixed_point():
    """Exact normals and exact structured light: the true surface does not move (border
    included, thanks to the zero-flux border)."""
    f, fx, fy = QUADRATICS["paraboloid"]
    x, y = grid((24, 30), 0.1)
    truth = f(x, y).astype(np.float32)
    # Central differences are exact on a quadratic, so S(truth) = S_P exactly.
    n = normals_from_slopes(fx(x, y), fy(x, y))
    for method in fusion.METHODS:
        res = fusion_sweep(truth, n, truth, 0.1, method=method)
        assert res.mean_adjustment_mm < 1e-6
        np.testing.assert_allclose(res.height, truth, atol=2e-6)


def test_sweep_descends_the_energy():
    """One paper sweep from a perturbed surface lowers E and moves toward the truth."""
    rng = np.random.default_rng(5)
    f, fx, fy = QUADRATICS["paraboloid"]
    x, y = grid((40, 40), 0.1)
    truth = f(x, y)
    n = normals_from_slopes(fx(x, y), fy(x, y))
    h_sl = (truth + rng.normal(0, 0.02, truth.shape)).astype(np.float32)
    h = (truth + gaussian_filter(rng.normal(0, 0.2, truth.shape), 3)).astype(np.float32)
    e0 = fusion_energy(h, n, h_sl, 0.1)
    for method in fusion.METHODS:
        e1 = fusion_energy(fusion_sweep(h, n, h_sl, 0.1, method=method).height, n, h_sl, 0.1)
        assert e1 < e0


def test_sphere_cap_fusion_paper(sphere, sphere_runs):
    s = sphere
    res = sphere_runs["paper"]
    assert isinstance(res, FusionResult) and res.method == "paper" and res.omega is None
    for a in (res.height, res.h0, res.h_sl_filtered):
        assert a.shape == s["truth"].shape and a.dtype == np.float32
    assert np.all(np.isfinite(res.height))
    # Converged with the chi/100 rule, after at least ten sweeps; history recorded.
    assert res.converged and res.tol_mm == pytest.approx(s["pitch"] / 100)
    assert 10 <= res.sweeps < 2000 and len(res.history) == res.sweeps
    assert [h["sweep"] for h in res.history] == list(range(1, res.sweeps + 1))
    assert res.history[-1]["mean_adjustment_mm"] < res.tol_mm
    assert all(h["mean_adjustment_mm"] >= res.tol_mm for h in res.history[9:-1])
    # The energy falls monotonically, and the recorded values are E of the iterates.
    energies = [res.energy_start] + [h["energy"] for h in res.history]
    assert all(b <= a * (1 + ENERGY_MONOTONE_RTOL) for a, b in zip(energies, energies[1:]))
    assert energies[-1] < 0.5 * energies[0]
    assert res.energy_start == pytest.approx(
        fusion_energy(res.h0, s["normals"], res.h_sl_filtered, s["pitch"], s["valid"]),
        rel=ENERGY_RTOL,
    )
    assert res.history[-1]["energy"] == pytest.approx(
        fusion_energy(res.height, s["normals"], res.h_sl_filtered, s["pitch"], s["valid"]),
        rel=ENERGY_RTOL,
    )
    # Closer to the truth than the structured light and than the start.
    finite = np.isfinite(s["h_sl"]) & s["inner"]
    sl_rms = rms_um(s["h_sl"], s["truth"], finite)
    fused_rms = rms_um(res.height, s["truth"], s["inner"])
    assert fused_rms < 0.5 * sl_rms
    assert fused_rms < rms_um(res.h0, s["truth"], s["inner"])
    # Holes filled from the normals, about as well as the rest.
    assert s["holes"].sum() > 100
    assert np.all(np.isnan(s["h_sl"][s["holes"]]))
    assert rms_um(res.height, s["truth"], s["holes"]) < 0.5 * sl_rms


def test_sphere_cap_sor_same_surface_fewer_sweeps(sphere, sphere_runs):
    s = sphere
    paper, sor = sphere_runs["paper"], sphere_runs["sor"]
    assert sor.method == "sor" and sor.omega == fusion.DEFAULT_OMEGA and sor.converged
    energies = [sor.energy_start] + [h["energy"] for h in sor.history]
    assert all(b <= a * (1 + ENERGY_MONOTONE_RTOL) for a, b in zip(energies, energies[1:]))
    err = {k: rms_um(r.height, s["truth"], s["inner"]) for k, r in sphere_runs.items()}
    # With the paper's rule: at least as good a surface, no more sweeps, lower energy.
    assert err["sor"] <= (1 + SAME_ERROR_RTOL) * err["paper"]
    assert sor.sweeps <= paper.sweeps
    assert sor.history[-1]["energy"] <= paper.history[-1]["energy"]
    assert rms_um(sor.height, s["truth"], s["holes"]) <= (1 + SAME_ERROR_RTOL) * rms_um(
        paper.height, s["truth"], s["holes"]
    )
    # Run to a tight tolerance, both reach the same surface (the minimizer of E); SOR in far
    # fewer sweeps.  (Time is reported by the benchmark, not asserted here.)
    pt, st = sphere_runs["paper tight"], sphere_runs["sor tight"]
    assert pt.converged and st.converged
    assert abs(err["sor tight"] - err["paper tight"]) <= SAME_ERROR_RTOL * err["paper tight"]
    assert st.sweeps * 2 < pt.sweeps
    assert rms_um(st.height, pt.height, s["valid"]) * 1e-3 < s["pitch"] / 100
    assert st.history[-1]["energy"] == pytest.approx(pt.history[-1]["energy"], rel=1e-3)


def test_flat_block_noise():
    """2.6 x 2.6 mm flat block at the paper's pitch, structured-light noise 5 um, exact
    normals: the fused surface is far flatter than the structured light."""
    rng = np.random.default_rng(6)
    chi = 0.0268
    shape = (96, 96)
    n = np.zeros(shape + (3,), np.float32)
    n[..., 2] = 1
    h_sl = (1.0 + rng.normal(0, 0.005, shape)).astype(np.float32)
    res = fuse_height(n, h_sl, chi)
    centre = (slice(8, -8), slice(8, -8))
    assert res.converged
    assert np.std(res.height[centre]) < FLAT_STD_RATIO * np.std(h_sl[centre])
    assert abs(np.mean(res.height[centre]) - 1.0) < 0.002


def test_energy_every_and_caps(sphere):
    s = sphere
    args = (s["normals"], s["h_sl"], s["pitch"], s["valid"])
    res = fuse_height(*args, energy_every=3, min_sweeps=7, max_sweeps=7)
    assert res.sweeps == 7
    assert res.converged == (res.history[-1]["mean_adjustment_mm"] < res.tol_mm)
    capped = fuse_height(*args, tol=1e-9, max_sweeps=12)
    assert capped.sweeps == 12 and not capped.converged
    assert [h["energy"] is not None for h in res.history] == [
        False,
        False,
        True,
        False,
        False,
        True,
        True,
    ]
    full = fuse_height(*args, min_sweeps=7, max_sweeps=7)
    np.testing.assert_array_equal(res.height, full.height)
    assert res.history[2]["energy"] == pytest.approx(full.history[2]["energy"], rel=1e-9)
    none = fuse_height(*args, energy_every=0, min_sweeps=3, max_sweeps=3)
    assert [h["energy"] is None for h in none.history] == [True, True, False]
    assert none.energy_start == pytest.approx(full.energy_start, rel=1e-9)


# ----------------------------------------------------------------------------------------------
# Error paths
# ----------------------------------------------------------------------------------------------


def _ok_inputs():
    n = np.zeros((8, 9, 3), np.float32)
    n[..., 2] = 1
    return n, np.zeros((8, 9), np.float32)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (
            dict(
                normals=np.zeros((8, 9)),
            ),
            "normals",
        ),
        (
            dict(
                normals=np.zeros((8, 9, 2)),
            ),
            "normals",
        ),
        (dict(h_sl=np.zeros((8, 8))), "h_sl"),
        (dict(h_sl=np.zeros((8, 9, 1))), "h_sl"),
        (dict(h_sl=np.full((8, 9), np.nan)), "finite"),
        (dict(pitch_mm=0.0), "pitch"),
        (dict(pitch_mm=-1.0), "pitch"),
        (dict(pitch_mm=np.nan), "pitch"),
        (dict(pitch_mm="a"), "pitch"),
        (dict(valid=np.ones((9, 8), bool)), "valid"),
        (dict(method="multigrid"), "method"),
        (dict(min_sweeps=-1), "min_sweeps"),
        (dict(min_sweeps=20, max_sweeps=10), "max_sweeps"),
        (dict(max_sweeps=0, min_sweeps=0), "max_sweeps"),
        (dict(min_sweeps=2.5), "min_sweeps"),
        (dict(tol=0.0), "tol"),
        (dict(tol=np.inf), "tol"),
        (dict(median_size=4), "median_size"),
        (dict(median_size=11), "median_size"),
        (dict(block=1), "block"),
        (dict(omega=2.0), "omega"),
        (dict(omega=0.0), "omega"),
        (dict(energy_every=-1), "energy_every"),
    ],
)
def test_fuse_height_errors(kwargs, match):
    n, h_sl = _ok_inputs()
    args = dict(normals=n, h_sl=h_sl, pitch_mm=0.1)
    args.update({k: v for k, v in kwargs.items() if k in args})
    options = {k: v for k, v in kwargs.items() if k not in args}
    with pytest.raises(ValueError, match=match):
        fuse_height(args["normals"], args["h_sl"], args["pitch_mm"], **options)


def test_other_functions_errors():
    n, h_sl = _ok_inputs()
    with pytest.raises(ValueError, match="h_sl"):
        median_filter_sl(np.zeros((3, 4, 2)))
    with pytest.raises(ValueError, match="h_sl"):
        median_filter_sl(np.zeros((0, 4)))
    with pytest.raises(ValueError, match="median_size"):
        median_filter_sl(h_sl, 2)
    with pytest.raises(ValueError, match="h_sl"):
        median_filter_sl_reference(np.array(["a"]))
    with pytest.raises(ValueError, match="h_sl_filtered"):
        fried_block_start(n, h_sl[:, :5], 0.1)
    with pytest.raises(ValueError, match="finite"):
        fried_block_start(n, np.full_like(h_sl, np.nan), 0.1)
    with pytest.raises(ValueError, match="block"):
        fried_block_start(n, h_sl, 0.1, block=1)
    for fn in (fusion_sweep, fusion_sweep_reference):
        with pytest.raises(ValueError, match="height"):
            fn(h_sl[:4], n, h_sl, 0.1)
        with pytest.raises(ValueError, match="method"):
            fn(h_sl, n, h_sl, 0.1, method="cg")
        with pytest.raises(ValueError, match="omega"):
            fn(h_sl, n, h_sl, 0.1, method="sor", omega=2.5)
        with pytest.raises(ValueError, match="valid"):
            fn(h_sl, n, h_sl, 0.1, valid=np.ones((2, 2), bool))
    with pytest.raises(ValueError, match="normals"):
        fusion_energy(h_sl, n[..., :2], h_sl, 0.1)
    with pytest.raises(ValueError, match="normals"):
        fusion.photometric_slopes(np.zeros((4, 4, 3), dtype=complex))
