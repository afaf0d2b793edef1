"""The benchmark cases of the photometric and structured-light kernels: each ``setup_*``
builds its inputs at one size and returns a :class:`~scripts.bench.common.Case`."""

import numpy as np

from scripts.bench.common import (
    N_AZIMUTHS,
    N_LEVELS,
    N_LIGHTS,
    NUMPY_MAX_PIXELS,
    WARD_FIT_NUMPY_PIXELS,
    WARD_SEARCH_NUMPY_PIXELS,
    Case,
    Last,
    Scenes,
    agreement,
    crop_rows,
    nan_pattern_diff,
    reference_case,
    ward_scene,
)


def setup_lambertian(sc: Scenes) -> Case:
    from kernels import lambertian
    from scripts.bench import lambertian as bench_lambertian

    h, w = sc.height, sc.width
    images, lights = bench_lambertian.synthetic_stack(N_LIGHTS, h, w, sc.seed)
    solve = lambertian.LambertianSolve(images, lights)
    out = solve.output
    rows = crop_rows(h, w, NUMPY_MAX_PIXELS)
    last = Last()

    def check():
        ref = last["numpy"]
        valid = out.valid[:rows]
        both = valid & ref.valid
        diff = np.abs(out.normals[:rows][both] - ref.normals[both]).max(axis=-1)
        return agreement(diff, 1e-4, int(np.sum(valid != ref.valid)), valid.size, "normal")

    return reference_case(
        sc,
        last,
        lambda: solve.run(),
        "lambertian_stereo_reference",
        lambda: lambertian.lambertian_stereo_reference(images[:, :rows], lights),
        rows=rows,
        check=check,
        timed="LambertianSolve.run: the kernel on prepared inputs into preallocated outputs",
    )


def _setup_ward_search(sc: Scenes, mode: str) -> Case:
    from kernels import ward
    from scripts.bench.ward import BALLBEARING

    images, lights, lam = ward_scene(sc)
    h = sc.height
    n_valid = int(lam.valid.sum())
    # A band of rows in the middle holding about WARD_SEARCH_NUMPY_PIXELS valid pixels.
    n_rows = min(h, max(1, -(-WARD_SEARCH_NUMPY_PIXELS * h // max(n_valid, 1))))
    r0 = max(0, (h - n_rows) // 2)
    band = slice(r0, r0 + n_rows)
    band_valid = int(lam.valid[band].sum())
    last = Last()

    def search():
        return ward.ward_normal_search(
            images, lights, lam.normals, lam.valid, *BALLBEARING, mode=mode
        )

    def reference():
        return ward.ward_normal_search_reference(
            images[:, band], lights, lam.normals[band], lam.valid[band], *BALLBEARING, mode=mode
        )

    def check():
        got, ref = last["taichi"], last["numpy"]
        v = got.valid[band]
        both = v & ref.valid
        a, b = got.normals[band][both].astype(np.float64), ref.normals[both].astype(np.float64)
        angle = np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), np.sum(a * b, axis=-1))
        return agreement(angle, 1e-3, int(np.sum(v != ref.valid)), v.size, "rad")

    return Case(
        taichi=last.keep("taichi", search),
        numpy_parts=[
            (
                "ward_normal_search_reference",
                last.keep("numpy", reference),
                n_valid / max(band_valid, 1),
            )
        ],
        numpy_pixels=band_valid,
        check=check,
        timed=f"ward_normal_search (mode={mode}; drop rule, grid table, kernel)",
        numpy_timed=(
            f"ward_normal_search_reference on {n_rows} middle rows, scaled by valid pixels"
        ),
        extra={
            "mode": mode,
            "valid_pixels": n_valid,
            "grid": ward.GRID_SIZE,
            "gn_steps": ward.GN_STEPS,
            "brdf": list(BALLBEARING),
        },
    )


def setup_ward_search(sc: Scenes) -> Case:
    return _setup_ward_search(sc, "global")


def setup_ward_search_per_pixel(sc: Scenes) -> Case:
    return _setup_ward_search(sc, "per_pixel")


def setup_ward_fit(sc: Scenes) -> Case:
    from kernels import ward

    images, lights, lam = ward_scene(sc)
    h, w = sc.height, sc.width
    images32 = np.ascontiguousarray(images, np.float32)
    # The fitted pixels and the reduction count of fit_ward_brdf, found as it does (once,
    # untimed), so that the numpy time can be scaled per pixel and per reduction.
    full = ward.WardFitProblem.from_images(images32, lights, lam.normals, lam.valid)
    full.fit()
    n_fit = full.n_pixels
    pick = np.round(np.linspace(0, n_fit - 1, min(WARD_FIT_NUMPY_PIXELS, n_fit))).astype(np.int64)
    obs_sub, normals_sub = full.observations[:, pick], full.normals[pick]
    taichi_sub = ward.WardFitProblem(obs_sub, normals_sub, lights).fit()
    probe = ward.WardFitProblemReference(obs_sub, normals_sub, lights)
    probe.fit()
    rows = crop_rows(h, w, NUMPY_MAX_PIXELS)
    last = Last()

    def numpy_fit():
        return ward.WardFitProblemReference(obs_sub, normals_sub, lights).fit()

    def check():
        got = last["numpy_fit"]
        ours = np.array([taichi_sub.rho_L, taichi_sub.rho_s, taichi_sub.beta])
        theirs = np.array([got.rho_L, got.rho_s, got.beta])
        out = agreement(
            np.abs(ours - theirs) / np.maximum(np.abs(theirs), 1e-12),
            1e-3,
            unit="relative (rho_L, rho_s, beta)",
        )
        out["note"] = (
            f"Taichi and numpy reductions under the same LM (WardFitProblem.fit, "
            f"WardFitProblemReference.fit) on the same {pick.size} fitted pixels"
        )
        return out

    scale_fit = (n_fit * full.evaluations) / (pick.size * probe.evaluations)
    return Case(
        taichi=lambda: ward.fit_ward_brdf(images, lights, lam.normals, lam.valid),
        numpy_parts=[
            (
                "drop rule (ward.usable_observations_reference)",
                lambda: ward.usable_observations_reference(images32[:, :rows], lam.valid[:rows]),
                h / rows,
            ),
            ("LM fit, numpy reductions", last.keep("numpy_fit", numpy_fit), scale_fit),
        ],
        numpy_pixels=int(pick.size),
        check=check,
        timed=(
            f"fit_ward_brdf (mode=global; drop rule over the frame, then the LM fit on "
            f"{n_fit} fitted pixels)"
        ),
        numpy_timed=(
            f"the drop rule in numpy on {rows * w} pixels (scaled to the frame) + "
            f"the same LM with numpy float64 reductions (WardFitProblemReference) on "
            f"{pick.size} of the fitted pixels, scaled by fitted pixels x reductions "
            f"({n_fit} x {full.evaluations} / {pick.size} x {probe.evaluations})"
        ),
        extra={
            "fitted_pixels": int(n_fit),
            "reductions": full.evaluations,
            "numpy_reductions": probe.evaluations,
        },
    )


def setup_carre(sc: Scenes) -> Case:
    from kernels import structured_light as sl
    from scripts.bench.structured_light import NOMINAL_STEP, synthetic_frames

    h, w = sc.height, sc.width
    frames = sc.get("frames", lambda: synthetic_frames(h, w, seed=sc.seed))
    kernel = sl.CarreKernel(frames, step_rad=NOMINAL_STEP, saturation=1.0)
    out = kernel.out
    rows = crop_rows(h, w, NUMPY_MAX_PIXELS)
    last = Last()

    def check():
        ref = last["numpy"]
        ok = np.isfinite(ref.phase) & np.isfinite(out.phase[:rows])
        d = np.abs(np.angle(np.exp(1j * (out.phase[:rows][ok].astype(np.float64) - ref.phase[ok]))))
        mism = int(np.sum(out.saturated[:rows] != ref.saturated))
        return agreement(d, 1e-4, mism, ref.saturated.size, "rad (wrapped)")

    return reference_case(
        sc,
        last,
        kernel.launch,
        "carre_phase_reference",
        lambda: sl.carre_phase_reference(frames[:, :rows], step_rad=NOMINAL_STEP, saturation=1.0),
        rows=rows,
        check=check,
        timed="structured_light.CarreKernel.launch: the kernel on prepared frames, step given",
        numpy_timed="carre_phase_reference, step given",
    )


def _one_liner(frames):
    """The numpy one-liner the phase kernels are measured against (issue 13)."""
    return np.arctan2(frames[3] - frames[1], frames[0] - frames[2])


def _setup_known_step(sc: Scenes, estimator: str, outputs) -> Case:
    from kernels import structured_light as sl
    from scripts.bench.structured_light import synthetic_frames

    h, w = sc.height, sc.width
    frames = sc.get("frames", lambda: synthetic_frames(h, w, seed=sc.seed))
    kernel = sl.PhaseKernel(frames, estimator=estimator, outputs=outputs)
    out = kernel.out
    last = Last()

    def check():
        ref = last["numpy"]
        ok = np.isfinite(ref) & np.isfinite(out.phase)
        d = np.abs(np.angle(np.exp(1j * (out.phase[ok].astype(np.float64) - ref[ok]))))
        return agreement(d, 1e-4, 0, 1, "rad (wrapped)")

    names = ", ".join(outputs)
    return reference_case(
        sc,
        last,
        kernel.launch,
        "atan2(I3 - I1, I0 - I2)",
        lambda: _one_liner(frames),
        check=check,
        timed=f"structured_light.PhaseKernel(estimator={estimator!r}, outputs=({names})).launch",
        numpy_timed="the numpy one-liner np.arctan2(I3 - I1, I0 - I2) (phase only)",
        extra={"outputs": list(outputs)},
    )


def setup_four_step(sc: Scenes) -> Case:
    return _setup_known_step(sc, "four_step", ("phase",))


def setup_lsq(sc: Scenes) -> Case:
    return _setup_known_step(sc, "lsq", ("phase", "modulation", "mean"))


def setup_unwrap(sc: Scenes) -> Case:
    from kernels import structured_light as sl
    from scripts.bench.structured_light import synthetic_wrapped

    h, w = sc.height, sc.width
    wrapped, periods = synthetic_wrapped(N_LEVELS, h, w, seed=sc.seed + 1)
    kernel = sl.UnwrapKernel(wrapped, periods)
    out = kernel.out
    rows = crop_rows(h, w, NUMPY_MAX_PIXELS)
    last = Last()

    def check():
        ref = last["numpy"]
        d, mism, n = nan_pattern_diff(out.unwrapped[:rows], ref.unwrapped)
        mism += int(np.sum(out.order_error[:rows] != ref.order_error))
        return agreement(d, 1e-4, mism, 2 * n, "rad")

    return reference_case(
        sc,
        last,
        kernel.launch,
        "unwrap_phase_reference",
        lambda: sl.unwrap_phase_reference(wrapped[:, :rows], periods),
        rows=rows,
        check=check,
        timed=f"structured_light.UnwrapKernel.launch: the kernel on {N_LEVELS} prepared levels",
        extra={"levels": N_LEVELS},
    )


def setup_select(sc: Scenes) -> Case:
    from kernels import structured_light as sl
    from scripts.bench.structured_light import synthetic_azimuth_heights

    h, w = sc.height, sc.width
    heights, modulation = synthetic_azimuth_heights(N_AZIMUTHS, h, w, seed=sc.seed + 2)
    rows = crop_rows(h, w, NUMPY_MAX_PIXELS)
    last = Last()

    def check():
        got, ref = last["taichi"], last["numpy"]
        d, mism, n = nan_pattern_diff(got.height[:rows], ref.height)
        mism += int(np.sum(got.n_agree[:rows] != ref.n_agree))
        return agreement(d, 1e-5, mism, 2 * n, "mm")

    return reference_case(
        sc,
        last,
        last.keep("taichi", lambda: sl.select_height(heights, modulation)),
        "select_height_reference",
        lambda: sl.select_height_reference(heights[:, :rows], modulation[:, :rows]),
        rows=rows,
        check=check,
        timed=f"select_height over {N_AZIMUTHS} azimuths (checks, output allocation, kernel)",
        extra={"azimuths": N_AZIMUTHS},
    )
