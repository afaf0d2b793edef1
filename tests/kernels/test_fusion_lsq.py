"""Tests for the least-squares fusion (kernels.fusion.fuse_lsq and its pieces): analytic scenes
(a plane, a sphere, a paraboloid with a step), noise injected into one input at a time, the
Taichi kernels against their numpy / scipy.sparse references, error paths."""

import numpy as np
import pytest
from scipy.sparse.linalg import spsolve

from kernels.fusion import (
    LsqSolver,
    apply_operator_reference,
    frequency_bands,
    fuse_lsq,
    fuse_lsq_reference,
    normal_matrix_reference,
    push_pull_fill,
    push_pull_fill_reference,
    surface_normals,
    surface_normals_reference,
    unanchored_holes,
)
from kernels.relight import normals_from_height

CHI = 0.05  # mm, pixel pitch of the scenes
SOLVE_RTOL = 1e-4  # CG vs direct solve, relative to the solution's scale
APPLY_RTOL = 1e-5  # A x, float32 kernel vs float64 reference
EXACT_UM = 0.05  # exact inputs: fused height within this of the truth
KERNEL_REF_UM = 0.2  # fuse_lsq (float32 CG, tight tolerance) vs the float64 direct solve
NORMALS_ATOL = 1e-5  # unit-normal components, kernel vs reference
FILL_ATOL = 1e-5  # push-pull fill, kernel vs reference (mm)


# ----------------------------------------------------------------------------------------------
# Scenes
# ----------------------------------------------------------------------------------------------


def grid(shape, chi=CHI):
    """x = +col, y = -row (CONVENTIONS.md), mm, centred."""
    r, c = np.indices(shape, dtype=np.float64)
    return (c - shape[1] / 2) * chi, -(r - shape[0] / 2) * chi


def normals_from_slopes(gx, gy):
    n = np.stack([-gx, -gy, np.ones_like(gx)], axis=-1)
    return (n / np.linalg.norm(n, axis=-1, keepdims=True)).astype(np.float32)


def tilt_normals(n, sigma_deg, rng):
    """Normals perturbed by isotropic angular noise of sigma_deg per tangent direction."""
    n = n.astype(np.float64)
    a = np.cross(n, [0.0, 1.0, 0.0])
    a /= np.linalg.norm(a, axis=-1, keepdims=True)
    b = np.cross(n, a)
    s = np.radians(sigma_deg)
    m = (
        n
        + a * rng.normal(0, s, n.shape[:2])[..., None]
        + b * rng.normal(0, s, n.shape[:2])[..., None]
    )
    return (m / np.linalg.norm(m, axis=-1, keepdims=True)).astype(np.float32)


def angle_deg(a, b):
    a = a.astype(np.float64)
    b = b.astype(np.float64)
    return np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), np.sum(a * b, axis=-1)))


def rms_um(a, b, sel=None):
    d = np.asarray(a, np.float64) - np.asarray(b, np.float64)
    d = d[sel] if sel is not None else d
    return float(np.sqrt(np.mean(d**2)) * 1e3)


def band_rms_um(err, lo_px, hi_px):
    """RMS (um) of a map's DCT components with wavelength in [lo, hi) pixels (zero-mean)."""
    zeros = np.zeros(err.shape + (3,), np.float32)
    zeros[..., 2] = 1.0
    rep = frequency_bands(err, np.zeros_like(err), zeros, CHI)
    sel = [
        b for b in rep["bands"] if b["wavelength_px"][0] >= lo_px and b["wavelength_px"][1] <= hi_px
    ]
    return float(np.sqrt(sum(b["final_minus_sl_rms_mm"] ** 2 for b in sel)) * 1e3)


def sphere_scene(rng, shape=(128, 128), radius=5.0, sl_um=3.0, normal_deg=0.2):
    x, y = grid(shape)
    r2 = x * x + y * y
    cap = r2 < (0.55 * radius) ** 2
    z = np.sqrt(np.maximum(radius**2 - r2, 0.0))
    truth = np.where(cap, z - z[cap].min(), 0.0)
    gx = np.where(cap, -x / np.maximum(z, 1e-9), 0.0)
    gy = np.where(cap, -y / np.maximum(z, 1e-9), 0.0)
    n_true = normals_from_slopes(gx, gy)
    n = tilt_normals(n_true, normal_deg, rng)
    h_sl = (truth + rng.normal(0, sl_um * 1e-3, shape)).astype(np.float32)
    return truth, n_true, n, h_sl, cap


def step_scene(rng, shape=(96, 128), step_mm=0.3, sl_um=2.0):
    """A paraboloid with a vertical step at column 64: the normals do not see the step."""
    x, y = grid(shape)
    k = 0.2
    truth = k * (x * x + y * y)
    col = np.arange(shape[1])[None, :] * np.ones(shape)
    truth = truth + np.where(col >= 64, step_mm, 0.0)
    n_true = normals_from_slopes(2 * k * x, 2 * k * y)
    h_sl = (truth + rng.normal(0, sl_um * 1e-3, shape)).astype(np.float32)
    return truth, n_true, h_sl


def textured_scene(shape=(128, 128)):
    """Smooth bumps plus a fine texture (6 px period, 3 um): what the normals see best."""
    x, y = grid(shape)
    h = 0.2 * np.exp(-((x - 0.5) ** 2 + y**2) / 2.0) + 0.1 * np.exp(-((x + 1) ** 2 + (y - 1) ** 2))
    gx = -0.2 * (x - 0.5) * np.exp(-((x - 0.5) ** 2 + y**2) / 2.0) - 0.2 * (x + 1) * np.exp(
        -((x + 1) ** 2 + (y - 1) ** 2)
    )
    gy = -0.2 * y * np.exp(-((x - 0.5) ** 2 + y**2) / 2.0) - 0.2 * (y - 1) * np.exp(
        -((x + 1) ** 2 + (y - 1) ** 2)
    )
    w = 2 * np.pi / (6 * CHI)
    h = h + 0.003 * np.sin(w * x) * np.cos(w * y)
    gx = gx + 0.003 * w * np.cos(w * x) * np.cos(w * y)
    gy = gy - 0.003 * w * np.sin(w * x) * np.sin(w * y)
    return h, normals_from_slopes(gx, gy)


# ----------------------------------------------------------------------------------------------
# The solver
# ----------------------------------------------------------------------------------------------


def random_system(rng, shape=(61, 83)):
    wx = rng.uniform(0.5, 1.5, shape) * 1e3 * (rng.uniform(size=shape) > 0.05)
    wy = rng.uniform(0.5, 1.5, shape) * 1e3 * (rng.uniform(size=shape) > 0.05)
    mu = np.full(shape, 1.0)
    mu[10:30, 20:50] = 0.0  # a hole: no position term
    return wx, wy, mu


@pytest.mark.slow
def test_solver_matches_a_direct_sparse_solve():
    rng = np.random.default_rng(0)
    wx, wy, mu = random_system(rng)
    b = rng.normal(size=mu.shape)
    ref = spsolve(normal_matrix_reference(wx, wy, mu).tocsc(), b.ravel()).reshape(mu.shape)
    for levels in (None, 1):
        solver = LsqSolver(mu.shape, levels=levels)
        solver.set_weights(wx, wy, mu)
        res = solver.solve(b, tol=0.0, rtol=1e-7, max_iter=2000)
        assert res.converged
        assert np.abs(res.x - ref).max() <= SOLVE_RTOL * np.abs(ref).max()
        assert len(res.residuals) == res.iterations + 1 and len(res.steps) == res.iterations
    # multigrid earns its keep: far fewer iterations than Gauss-Seidel-preconditioned CG
    mg = LsqSolver(mu.shape)
    mg.set_weights(wx, wy, mu)
    gs = LsqSolver(mu.shape, levels=1)
    gs.set_weights(wx, wy, mu)
    assert (
        mg.solve(b, tol=0.0, rtol=1e-6).iterations * 3 < gs.solve(b, tol=0.0, rtol=1e-6).iterations
    )


@pytest.mark.slow  # the one-pixel-per-thread (GPU) driver's compile: ~4 s CPU; CI runs it
def test_solver_drivers_agree():
    """Runs of pixels per thread (the CPU driver) and one pixel per thread (the GPU one)."""
    rng = np.random.default_rng(11)
    wx, wy, mu = random_system(rng, (45, 70))
    b = rng.normal(size=mu.shape)
    out = []
    for per_pixel in (False, True):
        s = LsqSolver(mu.shape, per_pixel=per_pixel)
        s.set_weights(wx, wy, mu)
        out.append(s.solve(b, tol=0.0, rtol=1e-6))
    assert out[0].iterations == out[1].iterations
    np.testing.assert_allclose(out[0].x, out[1].x, rtol=1e-4, atol=1e-4 * np.abs(out[0].x).max())


def test_operator_and_preconditioner():
    rng = np.random.default_rng(1)
    wx, wy, mu = random_system(rng, (40, 57))
    solver = LsqSolver(mu.shape)
    solver.set_weights(wx, wy, mu)
    x = rng.normal(size=mu.shape)
    ax = (normal_matrix_reference(wx, wy, mu) @ x.ravel()).reshape(mu.shape)
    np.testing.assert_allclose(apply_operator_reference(x, wx, wy, mu), ax, rtol=1e-12, atol=1e-9)
    assert np.abs(solver.apply(x) - ax).max() <= APPLY_RTOL * np.abs(ax).max()
    # the V-cycle is a symmetric positive definite operator (conjugate gradients needs it)
    r1, r2 = rng.normal(size=mu.shape), rng.normal(size=mu.shape)
    z1, z2 = solver.precondition(r1), solver.precondition(r2)
    assert np.sum(r2 * z1) == pytest.approx(np.sum(r1 * z2), rel=1e-4)
    assert np.sum(r1 * z1) > 0 and np.sum(r2 * z2) > 0


def test_solver_errors():
    with pytest.raises(ValueError, match="shape"):
        LsqSolver((0, 5))
    s = LsqSolver((4, 5))
    with pytest.raises(ValueError, match="wx must be"):
        s.set_weights(np.ones((4, 4)), np.ones((4, 5)), np.ones((4, 5)))
    with pytest.raises(ValueError, match=">= 0"):
        s.set_weights(-np.ones((4, 5)), np.ones((4, 5)), np.ones((4, 5)))
    s.set_weights(np.ones((4, 5)), np.ones((4, 5)), np.ones((4, 5)))
    with pytest.raises(ValueError, match="finite"):
        s.solve(np.full((4, 5), np.nan))


# ----------------------------------------------------------------------------------------------
# Analytic scenes
# ----------------------------------------------------------------------------------------------


def test_plane_exact_inputs_give_the_plane():
    shape = (64, 80)
    x, y = grid(shape)
    truth = 0.3 * x - 0.2 * y + 1.0
    n = normals_from_slopes(np.full(shape, 0.3), np.full(shape, -0.2))
    res = fuse_lsq(
        n, truth.astype(np.float32), CHI, sl_uncertainty=np.full(shape, 0.002), tol_sl_fraction=1e-4
    )
    assert rms_um(res.height, truth) <= EXACT_UM
    assert angle_deg(res.normals, n).max() <= 0.01
    assert res.counts["creases"] == 0 and res.counts["steps"] == 0 and res.counts["unmeasured"] == 0


def test_plane_with_noisy_structured_light_is_flattened():
    rng = np.random.default_rng(2)
    shape = (64, 80)
    x, y = grid(shape)
    truth = 0.3 * x - 0.2 * y + 1.0
    n = normals_from_slopes(np.full(shape, 0.3), np.full(shape, -0.2))
    h_sl = (truth + rng.normal(0, 0.004, shape)).astype(np.float32)
    res = fuse_lsq(n, h_sl, CHI, sl_uncertainty=np.full(shape, 0.004))
    # the normals fix the shape; the structured light only the offset, averaged over the map
    assert rms_um(res.height, truth) <= 0.1 * rms_um(h_sl, truth)


def test_sphere_beats_both_inputs():
    rng = np.random.default_rng(3)
    truth, n_true, n, h_sl, cap = sphere_scene(rng)
    res = fuse_lsq(n, h_sl, CHI, sl_uncertainty=np.full(h_sl.shape, 0.003))
    inner = cap & (np.abs(np.indices(cap.shape) - 64).max(axis=0) < 60)
    assert rms_um(res.height, truth, inner) <= 0.3 * rms_um(h_sl, truth, inner)
    e_fused = angle_deg(res.normals, n_true)[inner].mean()
    e_photo = angle_deg(n, n_true)[inner].mean()
    assert e_fused <= e_photo  # the surface averages the normals' noise
    assert e_fused <= 1.25 * e_photo  # (the bar)
    assert 0.1 <= res.normal_sigma_deg / 0.2 / np.sqrt(2) <= 1.5  # the curl sees the noise


def test_paraboloid_with_a_step_keeps_the_step_sharp():
    rng = np.random.default_rng(4)
    truth, n, h_sl = step_scene(rng)
    res = fuse_lsq(n, h_sl, CHI, sl_uncertainty=np.full(h_sl.shape, 0.002))
    # the step is cut on the column edge 63 | 64 and nowhere else
    assert res.cut_x[:, 63].mean() >= 0.95
    cut_cols = np.nonzero(res.cut_x.any(axis=0))[0]
    assert set(cut_cols) <= {62, 63, 64}
    # no smearing: the height is right up to the step on both sides
    err = np.abs(res.height - truth) * 1e3
    assert err[:, :62].max() <= 5.0 and err[:, 65:].max() <= 5.0
    assert rms_um(res.height, truth) <= 0.5 * rms_um(h_sl, truth)
    # the final normals do not difference across the step: they are the true surface's (one
    # sided at the step and at the map's border, as the same operator on the truth gives)
    ideal = surface_normals(truth.astype(np.float32), CHI, res.cut_x, res.cut_y)
    assert angle_deg(ideal, n).max() <= 1.0  # one-sided differences of the paraboloid
    assert angle_deg(res.normals, ideal).max() <= 0.1
    # while central differences across the step would not
    assert angle_deg(normals_from_height(res.height, CHI), n).max() > 45


def test_noise_in_structured_light_only_is_suppressed_where_normals_own():
    rng = np.random.default_rng(5)
    truth, n = textured_scene()
    sigma = 0.005
    noise = rng.normal(0, sigma, truth.shape)
    unc = np.full(truth.shape, sigma)
    # exact normals, weighted as if 1 degree noisy: a crossover inside this small map
    clean = fuse_lsq(n, truth.astype(np.float32), CHI, sl_uncertainty=unc, normal_sigma_deg=1.0)
    noisy = fuse_lsq(
        n, (truth + noise).astype(np.float32), CHI, sl_uncertainty=unc, normal_sigma_deg=1.0
    )
    leak = noisy.height - clean.height  # what the structured light's noise leaves
    assert clean.crossover_px == pytest.approx(noisy.crossover_px)
    xo = noisy.crossover_px
    assert 16 < xo < 128
    # below the crossover the normals own the surface: the noise is suppressed there ...
    assert band_rms_um(leak, 1, xo / 2) <= 0.05 * band_rms_um(noise, 1, xo / 2)
    # ... and it passes only where the positions own the surface (long wavelengths)
    assert band_rms_um(leak, 2 * xo, 1e9) >= 0.5 * band_rms_um(noise, 2 * xo, 1e9)
    assert rms_um(leak, 0) <= 0.2 * sigma * 1e3
    # the fine texture (6 px) in the final normals is the normals', not the noise's
    d = angle_deg(noisy.normals, clean.normals)
    sl_own = angle_deg(normals_from_height(truth + noise, CHI), normals_from_height(truth, CHI))
    assert d.mean() <= 0.01 * sl_own.mean() and d.max() <= 0.3
    # the clean fusion is the integral of the exact normals: within the trapezoid model's
    # error of the 6 px texture (about 10 % of its slope) of the truth
    assert rms_um(clean.height, truth) <= 0.6


def test_noise_in_normals_only_is_suppressed_where_positions_own():
    rng = np.random.default_rng(6)
    truth, n_true = textured_scene()
    n = tilt_normals(n_true, 0.5, rng)
    h_sl = truth.astype(np.float32)  # exact positions, weighted as 1 um
    res = fuse_lsq(n, h_sl, CHI, sl_uncertainty=np.full(truth.shape, 0.001))
    err = res.height - truth
    xo = res.crossover_px
    assert 8 < xo < 64
    # integrating the noisy normals alone (final = truth: final - normals) drifts at every
    # scale; the fused surface keeps that drift where the normals own it and loses it where
    # the positions do
    alone = frequency_bands(truth, truth, n, CHI)["bands"]
    for b in alone:
        lo, hi = b["wavelength_px"]
        drift, fused = b["final_minus_normals_rms_mm"] * 1e3, band_rms_um(err, lo, hi)
        if hi <= xo / 2:
            assert fused >= 0.5 * drift, (lo, hi, fused, drift)
        if lo >= 2 * xo:
            assert fused <= 0.25 * drift, (lo, hi, fused, drift)
    assert rms_um(res.height, truth) <= 0.5
    # and the fused surface's normals are closer to the truth's own central differences than
    # the noisy normals that went in are to the truth
    ideal = normals_from_height(truth.astype(np.float32), CHI)
    assert (
        angle_deg(res.normals, ideal)[2:-2, 2:-2].mean()
        <= 0.8 * angle_deg(n, n_true)[2:-2, 2:-2].mean()
    )


def test_holes_and_islands():
    rng = np.random.default_rng(7)
    truth, n_true, n, h_sl, cap = sphere_scene(rng, normal_deg=0.05)
    h = h_sl.copy()
    h[50:60, 50:62] = np.nan  # a hole the normals bridge
    h[5:8, 5:8] = np.nan  # an island: no SL, normals unusable around it
    valid = np.ones(h.shape, bool)
    valid[4:9, 4:9] = False
    valid[6, 6] = True
    res = fuse_lsq(n, h, CHI, sl_uncertainty=np.full(h.shape, 0.003), valid=valid)
    assert np.isfinite(res.height[50:60, 50:62]).all()
    assert rms_um(res.height[50:60, 50:62], truth[50:60, 50:62]) <= 3.0
    assert np.isnan(res.height[5:8, 5:8]).all() and res.counts["unmeasured"] == 9
    assert (res.normals[5:8, 5:8] == 0).all()


# ----------------------------------------------------------------------------------------------
# Kernels vs references
# ----------------------------------------------------------------------------------------------


def groove_scene(rng, shape=(72, 90)):
    """A V groove (two creases), a step, holes and outlier normals: every code path."""
    x, y = grid(shape)
    truth = 0.05 * x + np.where(np.abs(x - 0.5) < 0.6, -0.4 * (0.6 - np.abs(x - 0.5)), 0.0)
    gx = 0.05 + np.where(np.abs(x - 0.5) < 0.6, 0.4 * np.sign(x - 0.5), 0.0)
    truth = truth + np.where(y > 0.8, 0.2, 0.0)
    n = tilt_normals(normals_from_slopes(gx, np.zeros(shape)), 0.1, rng)
    bad = rng.uniform(size=shape) < 0.01
    n[bad] = normals_from_slopes(np.full(bad.sum(), 0.5), np.full(bad.sum(), 0.3))
    h_sl = (truth + rng.normal(0, 0.002, shape)).astype(np.float32)
    h_sl[rng.uniform(size=shape) < 0.02] = np.nan
    h_sl[30:34, 10:14] = np.nan
    unc = np.full(shape, 0.002, np.float32) * rng.uniform(0.7, 1.3, shape).astype(np.float32)
    return n, h_sl, unc


@pytest.mark.parametrize("options", [{}, {"bias_window_px": 15, "robust_iterations": 2}])
def test_fuse_lsq_matches_the_reference(options):
    rng = np.random.default_rng(8)
    n, h_sl, unc = groove_scene(rng)
    valid = rng.uniform(size=h_sl.shape) > 0.01
    got = fuse_lsq(n, h_sl, CHI, sl_uncertainty=unc, valid=valid, tol_sl_fraction=1e-4, **options)
    ref = fuse_lsq_reference(n, h_sl, CHI, sl_uncertainty=unc, valid=valid, **options)
    for key in ("link_x", "link_y", "cut_x", "cut_y"):
        np.testing.assert_array_equal(getattr(got, key), ref[key], err_msg=key)
    assert got.counts["creases"] > 0 and got.counts["steps"] > 0
    np.testing.assert_array_equal(np.isnan(got.height), np.isnan(ref["height"]))
    fin = np.isfinite(got.height)
    assert np.abs(got.height - ref["height"])[fin].max() * 1e3 <= KERNEL_REF_UM
    assert got.normal_sigma_deg == pytest.approx(ref["normal_sigma_deg"], rel=1e-4)
    assert got.sl_noise_ratio == pytest.approx(ref["sl_noise_ratio"], rel=1e-2)
    assert np.abs(got.normals - ref["normals"])[fin].max() <= 1e-3


def test_surface_normals_kernel_and_reference():
    rng = np.random.default_rng(9)
    truth, _, h_sl = step_scene(rng)
    h = truth.astype(np.float32)
    h[10:12, 20:25] = np.nan
    # without cuts: the central differences of kernels.relight
    np.testing.assert_allclose(
        surface_normals(h, CHI), normals_from_height(h, CHI), atol=NORMALS_ATOL
    )
    np.testing.assert_allclose(
        surface_normals_reference(h, CHI), normals_from_height(h, CHI), atol=NORMALS_ATOL
    )
    cx = rng.uniform(size=h.shape) < 0.2
    cy = rng.uniform(size=h.shape) < 0.2
    fb = tilt_normals(normals_from_height(h, CHI), 1.0, rng)
    np.testing.assert_allclose(
        surface_normals(h, CHI, cx, cy, fb),
        surface_normals_reference(h, CHI, cx, cy, fb),
        atol=NORMALS_ATOL,
    )
    with pytest.raises(ValueError, match="cut_x"):
        surface_normals(h, CHI, np.zeros((3, 3), bool))


def test_push_pull_fill_and_unanchored_holes():
    rng = np.random.default_rng(10)
    v = rng.normal(size=(37, 53)).astype(np.float32)
    known = rng.uniform(size=v.shape) > 0.3
    known[5:20, 5:30] = False
    got, ref = push_pull_fill(v, known), push_pull_fill_reference(v, known)
    np.testing.assert_allclose(got, ref, atol=FILL_ATOL)
    np.testing.assert_array_equal(got[known], v[known])
    # a constant is filled with itself
    np.testing.assert_allclose(push_pull_fill(np.full(v.shape, 2.5), known), 2.5, atol=1e-6)
    # islands: a 2-pixel hole linked only to itself, a hole linked to a measured pixel
    has = np.ones((6, 6), bool)
    has[1, 1] = has[1, 2] = False
    has[4, 4] = False
    lx = np.zeros((6, 6), bool)
    ly = np.zeros((6, 6), bool)
    lx[1, 1] = True  # (1,1)-(1,2): hole to hole
    ly[3, 4] = True  # (3,4)-(4,4): measured to hole
    out = unanchored_holes(has, lx, ly)
    assert out[1, 1] and out[1, 2] and not out[4, 4] and out.sum() == 2


def test_frequency_bands_parseval_and_placement():
    shape = (64, 96)
    x, y = grid(shape)
    wave = 0.002 * np.cos(2 * np.pi * x / (10 * CHI))  # a 10 px wavelength
    flat = np.zeros(shape + (3,), np.float32)
    flat[..., 2] = 1.0
    rep = frequency_bands(wave, np.zeros(shape), flat, CHI)
    total = rep["total_rms_mm"]["final_minus_sl"]
    assert total == pytest.approx(np.sqrt(np.mean((wave - wave.mean()) ** 2)), rel=1e-5)
    assert np.sum([b["final_minus_sl_rms_mm"] ** 2 for b in rep["bands"]]) == pytest.approx(
        total**2
    )
    (peak,) = [b for b in rep["bands"] if b["final_minus_sl_rms_mm"] > 0.5 * total]
    assert peak["wavelength_px"] == [8.0, 16.0]
    # the integrated normals of the flat normals are flat: final - normals is the wave itself
    assert rep["total_rms_mm"]["final_minus_normals"] == pytest.approx(total, rel=1e-4)


def test_fuse_lsq_errors():
    n = normals_from_slopes(np.zeros((8, 9)), np.zeros((8, 9)))
    h = np.zeros((8, 9), np.float32)
    with pytest.raises(ValueError, match="unknown lsq option"):
        fuse_lsq(n, h, CHI, bogus=1)
    with pytest.raises(ValueError, match="h_sl must be"):
        fuse_lsq(n, h[:, :5], CHI)
    with pytest.raises(ValueError, match="no finite"):
        fuse_lsq(n, np.full((8, 9), np.nan), CHI)
    with pytest.raises(ValueError, match="crease_deg"):
        fuse_lsq(n, h, CHI, crease_deg=95.0)
    with pytest.raises(ValueError, match="bias_window_px must be odd"):
        fuse_lsq(n, h, CHI, bias_window_px=10)
    with pytest.raises(ValueError, match="normal_weight"):
        fuse_lsq(n, h, CHI, normal_weight=np.full((8, 9), 2.0))
    with pytest.raises(ValueError, match="pitch_mm"):
        fuse_lsq(n, h, -1.0)
