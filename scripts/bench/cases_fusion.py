"""The benchmark cases of the fusion and colour kernels (Fried start, the paper's sweep, the
least-squares fusion, the colour map)."""

import math

import numpy as np

from scripts.bench.common import (
    N_AZIMUTHS,
    NUMPY_MAX_PIXELS,
    Case,
    Last,
    Scenes,
    agreement,
    crop_rows,
    fusion_scene,
    nan_pattern_diff,
    reference_case,
)


def setup_fried(sc: Scenes) -> Case:
    from kernels import fusion
    from scripts.bench.fusion import PAPER_PITCH_MM

    normals, h_sl_f, valid = fusion_scene(sc)
    start = fusion.FriedStart(normals, h_sl_f, PAPER_PITCH_MM, 4, valid=valid)
    last = Last()

    def check():
        d, mism, n = nan_pattern_diff(last["taichi"], last["numpy"])
        return agreement(d, 1e-4, mism, n, "mm")

    # Block-wise with a propagation of block means across holes: a crop would change the
    # result, so the numpy version always runs on the whole frame.
    return reference_case(
        sc,
        last,
        last.keep("taichi", start.solve),
        "FriedStart.solve_reference",
        start.solve_reference,
        check=check,
        timed=(
            "fusion.FriedStart.solve: the block-solve kernel and the host's block-mean pass, "
            "on prepared slopes (fried_block_start minus its checks)"
        ),
        numpy_timed="fusion.FriedStart.solve_reference on the same prepared inputs",
        extra={"block": 4, "pitch_mm": PAPER_PITCH_MM},
    )


def setup_fusion_sweep(sc: Scenes) -> Case:
    from kernels import fusion
    from scripts.bench.fusion import PAPER_PITCH_MM

    normals, h_sl_f, valid = fusion_scene(sc)
    chi = PAPER_PITCH_MM
    h0 = fusion.fried_block_start(normals, h_sl_f, chi, valid=valid)
    problem = fusion.sweep_problem(normals, h_sl_f, chi, valid)
    solver = fusion.SweepSolver(h0, problem)
    last = Last()

    def check():
        once = fusion.SweepSolver(h0, problem)
        once.sweep("paper")
        d, mism, n = nan_pattern_diff(once.height(), last["numpy"].height)
        return agreement(d, 1e-4, mism, n, "mm")

    return reference_case(
        sc,
        last,
        lambda: solver.sweep("paper"),
        "fusion_sweep_reference",
        lambda: fusion.fusion_sweep_reference(h0, normals, h_sl_f, chi, valid, method="paper"),
        check=check,
        timed="fusion.SweepSolver.sweep('paper'): one Jacobi sweep on device buffers",
        numpy_timed=(
            "fusion_sweep_reference(method='paper'), its per-call set-up (slopes "
            "from the normals) included"
        ),
        extra={"method": "paper", "pitch_mm": chi},
    )


LSQ_NUMPY_PIXELS = 60_000
"""Pixels (a top crop) the direct sparse solve of the lsq reference works on."""


def setup_fusion_lsq(sc: Scenes) -> Case:
    from kernels import fusion
    from scripts.bench import fusion as bench_fusion
    from scripts.bench.fusion import PAPER_PITCH_MM, SYNTHETIC_SL_SIGMA_MM

    def build():
        _, normals, h_sl, valid = bench_fusion.synthetic_scene(sc.height, sc.width, seed=sc.seed)
        return normals, h_sl, valid, np.full(h_sl.shape, SYNTHETIC_SL_SIGMA_MM, np.float32)

    normals, h_sl, valid, unc = sc.get("fusion_lsq", build)
    chi = PAPER_PITCH_MM
    h, w = sc.height, sc.width
    rows = crop_rows(h, w, LSQ_NUMPY_PIXELS)
    crop = (slice(0, rows), slice(None))
    last = Last()

    def check():
        # the same crop through the Taichi path, solved tightly, against the direct solve
        got = fusion.fuse_lsq(
            normals[crop],
            h_sl[crop],
            chi,
            sl_uncertainty=unc[crop],
            valid=valid[crop],
            tol_sl_fraction=1e-4,
        )
        d, mism, n = nan_pattern_diff(got.height, last["numpy"]["height"])
        return agreement(d, 2e-4, mism, n, "mm")

    return reference_case(
        sc,
        last,
        last.keep(
            "taichi", lambda: fusion.fuse_lsq(normals, h_sl, chi, sl_uncertainty=unc, valid=valid)
        ),
        "fuse_lsq_reference (scipy spsolve, top crop; time scaled by area, "
        "which flatters a direct solve)",
        lambda: fusion.fuse_lsq_reference(
            normals[crop], h_sl[crop], chi, sl_uncertainty=unc[crop], valid=valid[crop]
        ),
        rows=rows,
        check=check,
        timed=(
            "fusion.fuse_lsq: the whole least-squares fusion (terms, weights, multigrid-CG "
            "solves, reweighting, surface normals), default options"
        ),
        numpy_timed="fusion.fuse_lsq_reference on a top crop (direct sparse solves)",
        extra={"pitch_mm": chi, "numpy_rows": rows},
    )


def synthetic_color_stacks(n_azimuths: int, height: int, width: int, seed: int = 3):
    """Albedo (H, W) and red, green, blue (A, H, W) float32 stacks for :func:`color_map`:
    a clay-like chromaticity varying over the frame, Lambertian shading per azimuth, 0.5 %
    noise and 1 % dropped (NaN) observations."""
    rng = np.random.default_rng(seed)
    rows = np.arange(height, dtype=np.float32)[:, None]
    cols = np.arange(width, dtype=np.float32)[None, :]
    albedo = (0.5 + 0.3 * np.sin(cols / 200.0) * np.cos(rows / 170.0)).astype(np.float32)
    chroma = [
        np.float32(c) * (1 + 0.2 * np.sin(cols / (90.0 + 40 * i) + rows / 130.0))
        for i, c in enumerate((1.2, 1.0, 0.8))
    ]
    stacks = []
    for tint in chroma:
        stack = np.empty((n_azimuths, height, width), np.float32)
        for a in range(n_azimuths):
            shade = np.float32(0.6 + 0.3 * math.cos(2 * math.pi * a / n_azimuths))
            stack[a] = albedo * tint * shade
        stack += rng.normal(0, 0.005, stack.shape).astype(np.float32)
        stack[rng.uniform(size=stack.shape) < 0.01] = np.nan
        stacks.append(stack)
    return albedo, stacks[0], stacks[1], stacks[2]


def setup_color(sc: Scenes) -> Case:
    from kernels import color

    h, w = sc.height, sc.width
    albedo, red, green, blue = synthetic_color_stacks(N_AZIMUTHS, h, w, seed=sc.seed + 3)
    reference = getattr(color, "color_map_reference", None)
    last = Last()
    if reference is None:
        # kernels/color.py is numpy itself: the "numpy version" is the implementation.
        def check():
            out = last["taichi"]
            return agreement(np.zeros(1), 0.0, unit="(numpy is the implementation)") | {
                "finite": bool(np.isfinite(out).all())
            }

        return Case(
            taichi=last.keep("taichi", lambda: color.color_map(albedo, red, green, blue)),
            numpy_parts=[],
            numpy_pixels=h * w,
            check=check,
            timed=f"color.color_map over {N_AZIMUTHS} azimuths (numpy: there is no Taichi kernel)",
            numpy_timed="none: the implementation is numpy, speed-up 1 by definition",
            extra={"azimuths": N_AZIMUTHS, "implementation": "numpy"},
        )
    rows = crop_rows(h, w, NUMPY_MAX_PIXELS)

    def check():
        got, ref = last["taichi"], last["numpy"]
        d, mism, n = nan_pattern_diff(got[:rows], ref)
        return agreement(d, 1e-5, mism, n, "reflectance")

    return reference_case(
        sc,
        last,
        last.keep("taichi", lambda: color.color_map(albedo, red, green, blue)),
        "color_map_reference",
        lambda: reference(albedo[:rows], red[:, :rows], green[:, :rows], blue[:, :rows]),
        rows=rows,
        check=check,
        timed=f"color.color_map over {N_AZIMUTHS} azimuths",
        extra={"azimuths": N_AZIMUTHS},
    )
