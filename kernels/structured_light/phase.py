"""Phase estimators for N phase-shifted frames of one (azimuth, period), Taichi kernels with
numpy references, and the harmonic-robust estimate of the phase steps actually projected.

Frames k = 0..N-1: ``I_k = A + B cos(Phi + delta_k)``, ``delta_k = k delta`` for equal steps.
Every estimator returns ``Phi``, the phase of frame 0, wrapped to (-pi, pi].

Estimators (:data:`ESTIMATORS`):

``"lsq"``
    N-step least squares with the known steps (N >= 3): A, B cos Phi, B sin Phi are linear in
    the frames.  For N equal steps of 2 pi / N it is the discrete Fourier transform's first bin,
    blind to the harmonics 2 .. N - 2 of a nonlinear projector; for four 90-degree steps it is
    exactly the textbook ``atan2(I_3 - I_1, I_0 - I_2)``.  The default.
``"four_step"``
    That textbook formula itself (four frames, 90 degrees): the known-step 4-step algorithm.
``"carre"``
    Carré's formula (paper Eq. 6), four frames, any unknown step (:mod:`.carre`).

With a digital projector the step is known; on real frames with a second harmonic of 0.2
Carré costs 20-30x in phase error (README, "Phase estimators on real frames").  The residual
harmonic ripple of a known-step estimator (the 3rd and 5th harmonics at 4x the fringe frequency
for four steps) is removed by :mod:`.compensation`, estimated on the reference plane.
"""

# No ``from __future__ import annotations``: Taichi reads the kernels' annotations as objects.
import math

import numpy as np
import taichi as ti

from kernels._checks import _as_real_array, _check_saturation, _shape_str
from kernels._tifuncs import is_finite, lane_span, store_run

from ._common import LANES, PI32, TWO_PI, atan2, nan_where, per_pixel_driver
from .carre import (
    PHASE_OUTPUTS,
    CarreKernel,
    PhaseResult,
    carre_phase_reference,
    empty_result,
    reference_result,
    reference_saturated,
)

ESTIMATORS = ("lsq", "four_step", "carre")
"""The phase estimators of :func:`estimate_phase` (module docstring)."""

DEFAULT_ESTIMATOR = "lsq"
"""The pipeline's default: the most accurate on the real board and on the simulator."""

MAX_FRAMES = 32
"""Most frames per (azimuth, period) the kernels are compiled for."""

MAX_CONDITION = 1.0e3
"""Steps whose least-squares design matrix is worse conditioned than this are refused."""


# ----------------------------------------------------------------------------------------------
# Least-squares weights
# ----------------------------------------------------------------------------------------------


def lsq_weights(n_frames: int, step_rad=None, steps_rad=None) -> np.ndarray:
    """(3, N) float64 weights W with (A, B cos Phi, B sin Phi) = W @ (I_0 .. I_{N-1}).

    The least-squares solution of ``I_k = A + C cos(delta_k) - S sin(delta_k)`` (C = B cos Phi,
    S = B sin Phi) for known steps: ``steps_rad`` (delta_k, one per frame) or equal steps
    ``delta_k = k step_rad`` (default ``step_rad`` = 2 pi / N, N equal steps over a period).

    Raises
    ------
    ValueError
        Fewer than 3 frames, steps not finite, or steps that do not determine the phase
        (e.g. 180 degrees; condition number above :data:`MAX_CONDITION`).
    """
    n = int(n_frames)
    if n < 3:
        raise ValueError(f"least squares needs at least 3 phase steps, got {n}")
    if steps_rad is not None:
        deltas = np.asarray(steps_rad, dtype=np.float64)
        if deltas.shape != (n,):
            raise ValueError(
                f"steps_rad must be ({n},), one step per frame, got {_shape_str(deltas)}"
            )
    else:
        step = TWO_PI / n if step_rad is None else float(step_rad)
        deltas = step * np.arange(n, dtype=np.float64)
    if not np.all(np.isfinite(deltas)):
        raise ValueError(f"phase steps must be finite, got {deltas.tolist()}")
    m = np.stack([np.ones(n), np.cos(deltas), -np.sin(deltas)], axis=1)
    cond = np.linalg.cond(m)
    if not cond < MAX_CONDITION:
        raise ValueError(
            f"phase steps {np.degrees(deltas).round(3).tolist()} deg do not "
            f"determine the phase (condition number {cond:.3g})"
        )
    w = np.linalg.pinv(m)
    # pinv's rounding residue (~1e-17) on weights that are exactly 0 (e.g. I_1 in B cos Phi for
    # 90-degree steps) would give a zero-modulation pixel an arbitrary phase: drop it
    w[np.abs(w) < 1e-12 * np.abs(w).max()] = 0.0
    return w


def mean_variance_factor(weights: np.ndarray) -> float:
    """var(A) / sigma^2 of the fringe mean row of :func:`lsq_weights` (independent noise)."""
    return float(np.sum(np.asarray(weights)[0] ** 2))


# ----------------------------------------------------------------------------------------------
# Taichi kernels
# ----------------------------------------------------------------------------------------------


@ti.func
def _lsq_math(
    frames: ti.template(),
    i,
    j,
    wa,
    wc,
    ws,
    n: ti.template(),
    four: ti.template(),
    has_saturation,
    saturation,
):
    """(Phi, B, A, B / A, flag) of one pixel; flag 0 ok, 1 saturated, 2 not finite."""
    ok = True
    sat = False
    a = 0.0
    c = 0.0
    s = 0.0
    if ti.static(four):
        v0 = frames[0, i, j]
        v1 = frames[1, i, j]
        v2 = frames[2, i, j]
        v3 = frames[3, i, j]
        ok = is_finite(v0) & is_finite(v1) & is_finite(v2) & is_finite(v3)
        v0 = ti.select(ok, v0, 0.0)
        v1 = ti.select(ok, v1, 0.0)
        v2 = ti.select(ok, v2, 0.0)
        v3 = ti.select(ok, v3, 0.0)
        sat = (v0 >= saturation) | (v1 >= saturation) | (v2 >= saturation) | (v3 >= saturation)
        c = 0.5 * (v0 - v2)  # B cos Phi
        s = 0.5 * (v3 - v1)  # B sin Phi
        a = 0.25 * ((v0 + v1) + (v2 + v3))
    else:
        for k in ti.static(range(n)):
            v = frames[k, i, j]
            fin = is_finite(v)
            ok = ok & fin
            v = ti.select(fin, v, 0.0)
            sat = sat | (v >= saturation)
            a += wa[k] * v
            c += wc[k] * v
            s += ws[k] * v
    # zero the sums of a non-finite pixel so that no NaN or inf enters the arithmetic
    a = ti.select(ok, a, 0.0)
    c = ti.select(ok, c, 0.0)
    s = ti.select(ok, s, 0.0)
    phi = atan2(s, c)
    phi = ti.select(phi <= -PI32, phi + 2.0 * PI32, phi)
    b = ti.sqrt(c * c + s * s)
    q = ti.select(a > 0.0, b / ti.select(a > 0.0, a, 1.0), 0.0)
    sat = (has_saturation != 0) & sat
    flag = ti.select(ok, ti.select(sat, 1.0, 0.0), 2.0)
    return phi, b, a, q, flag


@ti.func
def _load_weights(weights: ti.template(), n: ti.template()):
    wa = ti.Vector.zero(ti.f32, n)
    wc = ti.Vector.zero(ti.f32, n)
    ws = ti.Vector.zero(ti.f32, n)
    for k in ti.static(range(n)):
        wa[k] = weights[0, k]
        wc[k] = weights[1, k]
        ws[k] = weights[2, k]
    return wa, wc, ws


@ti.func
def _store_runs(out: ti.template(), i, j0, m, vals, enabled: ti.template()):
    """out[i, j0 + u] = vals[u] for u < m, in its own loop (which vectorizes)."""
    if ti.static(enabled):
        store_run(out, i, j0, m, vals)


@ti.kernel
def _lsq_kernel(
    frames: ti.types.ndarray(dtype=ti.f32, ndim=3),
    weights: ti.types.ndarray(dtype=ti.f32, ndim=2),
    has_saturation: ti.i32,
    saturation: ti.f32,
    phase: ti.types.ndarray(dtype=ti.f32, ndim=2),
    modulation: ti.types.ndarray(dtype=ti.f32, ndim=2),
    mean: ti.types.ndarray(dtype=ti.f32, ndim=2),
    ratio: ti.types.ndarray(dtype=ti.f32, ndim=2),
    saturated: ti.types.ndarray(dtype=ti.u8, ndim=2),
    n: ti.template(),
    four: ti.template(),
    per_pixel: ti.template(),
    want_mod: ti.template(),
    want_mean: ti.template(),
    want_ratio: ti.template(),
    want_sat: ti.template(),
):
    height = frames.shape[1]
    width = frames.shape[2]
    if ti.static(per_pixel):
        for i, j in ti.ndrange(height, width):
            wa, wc, ws = _load_weights(weights, n)
            phi, b, a, q, flag = _lsq_math(
                frames, i, j, wa, wc, ws, n, four, has_saturation, saturation
            )
            bad = flag > 1.5
            phase[i, j] = nan_where(bad, phi)
            if ti.static(want_mod):
                modulation[i, j] = nan_where(bad, b)
            if ti.static(want_mean):
                mean[i, j] = nan_where(bad, a)
            if ti.static(want_ratio):
                ratio[i, j] = nan_where(bad, q)
            if ti.static(want_sat):
                saturated[i, j] = ti.cast(ti.select(flag > 0.5, 1, 0), ti.u8)
    else:
        # runs of LANES pixels, results (NaN applied) in local arrays, one plain store loop per
        # output (see carre._carre_kernel: a store inside the math loop would keep it scalar)
        for i, t in ti.ndrange(height, (width + LANES - 1) // LANES):
            wa, wc, ws = _load_weights(weights, n)
            j0, m = lane_span(t, LANES, width)
            zero = ti.Vector([0.0] * LANES, dt=ti.f32)
            phi, b, a, q, flag = zero, zero, zero, zero, zero
            for u in range(m):
                pu, bu, au, qu, fu = _lsq_math(
                    frames, i, j0 + u, wa, wc, ws, n, four, has_saturation, saturation
                )
                bad = fu > 1.5
                phi[u] = nan_where(bad, pu)
                if ti.static(want_mod):
                    b[u] = nan_where(bad, bu)
                if ti.static(want_mean):
                    a[u] = nan_where(bad, au)
                if ti.static(want_ratio):
                    q[u] = nan_where(bad, qu)
                if ti.static(want_sat):
                    flag[u] = fu
            _store_runs(phase, i, j0, m, phi, True)
            _store_runs(modulation, i, j0, m, b, want_mod)
            _store_runs(mean, i, j0, m, a, want_mean)
            _store_runs(ratio, i, j0, m, q, want_ratio)
            if ti.static(want_sat):
                for u in range(m):
                    saturated[i, j0 + u] = ti.cast(ti.select(flag[u] > 0.5, 1, 0), ti.u8)


# ----------------------------------------------------------------------------------------------
# Prepared kernel objects
# ----------------------------------------------------------------------------------------------

_DUMMY_F32 = np.zeros((1, 1), np.float32)
_DUMMY_U8 = np.zeros((1, 1), np.uint8)


def check_outputs(outputs) -> tuple:
    """``outputs`` as a tuple in :data:`PHASE_OUTPUTS` order (None: all of them)."""
    if outputs is None:
        return PHASE_OUTPUTS
    names = tuple(outputs)
    unknown = [o for o in names if o not in PHASE_OUTPUTS]
    if unknown or "phase" not in names:
        raise ValueError(
            f"outputs must include 'phase' and name only "
            f"{', '.join(PHASE_OUTPUTS)}; got {list(names)!r}"
        )
    return tuple(o for o in PHASE_OUTPUTS if o in names)


def check_estimator(estimator: str) -> str:
    if estimator not in ESTIMATORS:
        raise ValueError(f"estimator must be one of {', '.join(ESTIMATORS)}, got {estimator!r}")
    return estimator


def _check_frames(frames, min_frames: int = 3) -> np.ndarray:
    frames = _as_real_array(frames, "frames")
    if frames.ndim != 3 or not min_frames <= frames.shape[0] <= MAX_FRAMES:
        raise ValueError(
            f"frames must be (N, H, W) with {min_frames} <= N <= {MAX_FRAMES} "
            f"phase steps of one azimuth and period, got {_shape_str(frames)}"
        )
    return np.ascontiguousarray(frames, dtype=np.float32)


class LsqKernel:
    """N-step least-squares (or textbook 4-step) phase, prepared once, launched into
    preallocated outputs.

    Parameters
    ----------
    frames : (N, H, W) array_like
        The frames k = 0..N-1 (3 <= N <= :data:`MAX_FRAMES`), converted once to contiguous
        float32 (``self.frames``).
    step_rad : float, optional
        Equal known step delta (default 2 pi / N).
    steps_rad : (N,) array_like, optional
        Known per-frame steps delta_k instead (e.g. from :func:`estimate_phase_steps`).
    saturation : float, optional
        Level at or above which a frame counts as saturated.
    four_step : bool
        The textbook formula ``atan2(I_3 - I_1, I_0 - I_2)`` (N = 4, 90 degrees only).
    outputs : sequence of str, optional
        The outputs to compute, a subset of :data:`PHASE_OUTPUTS` that includes ``"phase"``
        (default all); the others are None in ``out`` and cost nothing.
    per_pixel : bool, optional
        Force the driver (default by backend, as :class:`CarreKernel`).

    Attributes
    ----------
    out : PhaseResult
        The outputs every :meth:`launch` writes (allocated once).
    weights : (3, N) float32
        :func:`lsq_weights` of the steps.
    """

    def __init__(
        self,
        frames,
        *,
        step_rad=None,
        steps_rad=None,
        saturation=None,
        four_step=False,
        outputs=None,
        per_pixel=None,
    ):
        self.frames = _check_frames(frames, 4 if four_step else 3)
        self.outputs = check_outputs(outputs)
        n = self.frames.shape[0]
        if step_rad is not None and steps_rad is not None:
            raise ValueError("give step_rad or steps_rad, not both")
        if four_step:
            if n != 4:
                raise ValueError(f"the four_step estimator takes 4 frames, got {n}")
            if steps_rad is not None or (
                step_rad is not None and abs(float(step_rad) - math.pi / 2) > 1e-6
            ):
                raise ValueError(
                    "the four_step estimator assumes a 90-degree step; use "
                    "estimator 'lsq' for another known step"
                )
            step_rad = math.pi / 2
        w = lsq_weights(n, step_rad, steps_rad)
        self.weights = np.ascontiguousarray(w, dtype=np.float32)
        self.mean_variance_factor = mean_variance_factor(w)
        self.four_step = bool(four_step)
        self.saturation = _check_saturation(saturation)
        self.per_pixel = per_pixel
        step = (
            (TWO_PI / n if step_rad is None else float(step_rad))
            if steps_rad is None
            else float(np.polyfit(np.arange(n), np.asarray(steps_rad, np.float64), 1)[0])
        )
        self.out = empty_result(
            self.frames.shape[1],
            self.frames.shape[2],
            step,
            "four_step" if four_step else "lsq",
            self.outputs,
        )

    def launch(self) -> PhaseResult:
        """Run the kernel into ``out`` and return it."""
        per_pixel = per_pixel_driver(self.per_pixel)
        n, h, w = self.frames.shape
        if h * w == 0:
            return self.out
        o = self.out
        want = [name in self.outputs for name in PHASE_OUTPUTS[1:]]
        _lsq_kernel(
            self.frames,
            self.weights,
            int(self.saturation is not None),
            0.0 if self.saturation is None else self.saturation,
            o.phase,
            *(
                _DUMMY_F32 if getattr(o, name) is None else getattr(o, name)
                for name in ("modulation", "mean", "ratio")
            ),
            _DUMMY_U8 if o.saturated is None else o.saturated.view(np.uint8),
            n,
            self.four_step,
            bool(per_pixel),
            *want,
        )
        return self.out


class PhaseKernel:
    """Any estimator of :data:`ESTIMATORS` behind one prepare/launch object.

    ``PhaseKernel(frames, estimator=..., step_rad=..., steps_rad=..., saturation=...,
    outputs=..., per_pixel=...)`` builds a :class:`LsqKernel` or a :class:`CarreKernel`
    (``kernel``); :meth:`launch` runs it and returns the shared ``out``.  For ``"carre"`` a
    missing ``step_rad`` is estimated from the frames at each launch, and every output is
    computed whatever ``outputs`` says.
    """

    def __init__(
        self,
        frames,
        *,
        estimator=DEFAULT_ESTIMATOR,
        step_rad=None,
        steps_rad=None,
        saturation=None,
        outputs=None,
        per_pixel=None,
    ):
        self.estimator = check_estimator(estimator)
        if estimator == "carre":
            if steps_rad is not None:
                raise ValueError("Carré's formula takes one equal step, not steps_rad")
            self.kernel = CarreKernel(
                frames, step_rad=step_rad, saturation=saturation, per_pixel=per_pixel
            )
        else:
            self.kernel = LsqKernel(
                frames,
                step_rad=step_rad,
                steps_rad=steps_rad,
                saturation=saturation,
                four_step=estimator == "four_step",
                outputs=outputs,
                per_pixel=per_pixel,
            )

    @property
    def out(self) -> PhaseResult:
        return self.kernel.out

    def launch(self) -> PhaseResult:
        return self.kernel.launch()


def estimate_phase(
    frames,
    *,
    estimator=DEFAULT_ESTIMATOR,
    step_rad=None,
    steps_rad=None,
    saturation=None,
    outputs=None,
) -> PhaseResult:
    """Wrapped phase, modulation and mean of N frames of one (azimuth, period) (Taichi).

    Parameters
    ----------
    frames : (N, H, W) array_like
        Corrected linear frames k = 0..N-1, I_k = A + B cos(Phi + delta_k); converted to
        contiguous float32.  ``"four_step"`` and ``"carre"`` take N = 4.
    estimator : {"lsq", "four_step", "carre"}
        See the module docstring.  Default :data:`DEFAULT_ESTIMATOR`.
    step_rad : float, optional
        The (known, equal) step delta.  ``"lsq"``: default 2 pi / N; ``"four_step"``: 90
        degrees only; ``"carre"``: default estimated from the frames.
    steps_rad : (N,) array_like, optional
        ``"lsq"`` only: known per-frame steps delta_k (e.g. :func:`estimate_phase_steps`).
    saturation : float, optional
        Level at or above which a frame counts as saturated.
    outputs : sequence of str, optional
        ``"lsq"`` and ``"four_step"``: the fields to compute (with ``"phase"``; default all,
        see :data:`PHASE_OUTPUTS`); the others are None.

    Returns
    -------
    PhaseResult
        ``phase`` Phi of frame 0 in (-pi, pi], ``modulation`` B, ``mean`` A, ``ratio`` B / A,
        ``saturated``, all (H, W) float32 / bool; ``step_rad`` and ``estimator`` used.

    Raises
    ------
    ValueError
        Unknown estimator, frames of the wrong shape or dtype, or steps it cannot use.

    Notes
    -----
    Least squares with N equal steps of 2 pi / N: phase error ~ sigma sqrt(2 / N) / B for
    frame noise sigma; harmonics 2 .. N - 2 cancel exactly, harmonics N - 1 and N + 1 alias
    into a ripple at N times the fringe frequency (for four steps of 90 degrees: the 3rd and
    5th, with amplitude ~ |B3 - B5| / B1).  With 4 frames nothing per pixel can tell that
    ripple from the phase (it commutes with the 90-degree shift): the reference plane can
    (:func:`estimate_phase_error`).

    CPU backends run a thread per run of 32 pixels with a branch-free atan2 (max error
    4e-7 rad), GPU backends a thread per pixel; compiled once per N.
    :func:`estimate_phase_reference` is the numpy reference.

    References
    ----------
    .. [1] J. H. Bruning et al., "Digital wavefront measuring interferometer for testing optical
       surfaces and lenses", Applied Optics 13 (1974) 2693-2703 (N-step least squares).
    .. [2] C. Zuo et al., "Phase shifting algorithms for fringe projection profilometry: a
       review", Optics and Lasers in Engineering 109 (2018) 23-59.

    Examples
    --------
    >>> import numpy as np
    >>> phi = np.linspace(-3, 3, 12).reshape(3, 4)
    >>> k = np.arange(6).reshape(6, 1, 1)
    >>> frames = 0.5 + 0.3 * np.cos(phi + k * 2 * np.pi / 6)
    >>> res = estimate_phase(frames)                     # six steps of 60 degrees
    >>> bool(np.allclose(res.phase, phi, atol=1e-5)), bool(np.allclose(res.modulation, 0.3))
    (True, True)
    """
    return PhaseKernel(
        frames,
        estimator=estimator,
        step_rad=step_rad,
        steps_rad=steps_rad,
        saturation=saturation,
        outputs=outputs,
    ).launch()


def estimate_phase_reference(
    frames, *, estimator=DEFAULT_ESTIMATOR, step_rad=None, steps_rad=None, saturation=None
) -> PhaseResult:
    """Plain numpy reference for :func:`estimate_phase` (float32, ``np.arctan2``).

    Parameters, returns and errors as :func:`estimate_phase`.
    """
    check_estimator(estimator)
    if estimator == "carre":
        if steps_rad is not None:
            raise ValueError("Carré's formula takes one equal step, not steps_rad")
        return carre_phase_reference(frames, step_rad=step_rad, saturation=saturation)
    # the same checks and weights as the kernel
    k = LsqKernel(
        frames,
        step_rad=step_rad,
        steps_rad=steps_rad,
        saturation=saturation,
        four_step=estimator == "four_step",
    )
    f = k.frames
    finite, saturated = reference_saturated(f, k.saturation)
    x = np.where(finite, f, np.float32(0))
    if estimator == "four_step":
        c = np.float32(0.5) * (x[0] - x[2])
        s = np.float32(0.5) * (x[3] - x[1])
        a = np.float32(0.25) * ((x[0] + x[1]) + (x[2] + x[3]))
    else:
        a, c, s = (np.tensordot(k.weights[r], x, axes=(0, 0)).astype(np.float32) for r in range(3))
    b = np.hypot(c, s)
    return reference_result(finite, saturated, np.arctan2(s, c), b, a, k.out.step_rad, estimator)


def four_step_phase(frames, *, saturation=None) -> PhaseResult:
    """The textbook known-step 4-step phase, ``atan2(I_3 - I_1, I_0 - I_2)`` (Taichi).

    ``estimate_phase(frames, estimator="four_step")``; see :func:`estimate_phase`.
    """
    return estimate_phase(frames, estimator="four_step", saturation=saturation)


def lsq_phase(frames, *, step_rad=None, steps_rad=None, saturation=None) -> PhaseResult:
    """N-step least-squares phase with known steps (Taichi).

    ``estimate_phase(frames, estimator="lsq", ...)``; see :func:`estimate_phase`.
    """
    return estimate_phase(
        frames, estimator="lsq", step_rad=step_rad, steps_rad=steps_rad, saturation=saturation
    )
