"""Fusion of photometric normals and structured-light height (paper Section 3C, Eq. 9-15).

Public functions take and return numpy arrays; the Taichi kernels, their device buffers and the
launch helpers are private.

Frame (CONVENTIONS.md): arrays are ``[row, col]``; x = +col, y = -row (up in the image), z toward the
camera, heights increase toward the camera.  Maps are ``(H, W)``, normals ``(H, W, 3)``.

Conventions fixed here (the paper's Eq. 12 and 14 are written for a frame whose signs we do not
share; the derivation is in :func:`fusion_energy` and :func:`fusion_sweep`):

* Photometric slopes (Eq. 15): ``S_P = (-n_x / n_z, -n_y / n_z) = (dh/dx, dh/dy)``.
* Surface slopes (Eq. 14, denominator 2 chi): ``S_x[r, c] = (h[r, c+1] - h[r, c-1]) / (2 chi)``,
  ``S_y[r, c] = (h[r-1, c] - h[r+1, c]) / (2 chi)`` (dh/dy with y up).  Both S and S_P are
  +grad h, so dS = S - S_P (Eq. 13) is the slope error of the current surface.
* Eq. 12 in this frame: ``dh_P = (chi/4) [dS_x[r, c+1] - dS_x[r, c-1] + dS_y[r-1, c] -
  dS_y[r+1, c]]`` = (chi^2 / 2) x central-difference divergence of dS (x+1 -> col+1,
  y+1 -> row-1).  The paper's bracket, ``dS_x(x-1) - dS_x(x+1) + dS_y(y-1) - dS_y(y+1)``, is
  this rule when S and S_P are both -grad h, as its Eq. 14 is (dS changes sign); with both
  +grad h, as here, the literal bracket would climb the slope error instead of descending it.
  ``tests/test_fusion.py`` checks that a sweep lowers the energy of :func:`fusion_energy`.
* Slope terms exist only where the central difference lies inside the map and the pixel's normal
  is usable (zero-flux, i.e. natural Neumann, border: no replicate padding, which would halve the
  border slopes and bias the fixed point).
"""

# No ``from __future__ import annotations``: Taichi reads the kernels' annotations as objects.
import time
from dataclasses import dataclass

import numpy as np
import taichi as ti

from kernels import runtime

from ._common import (
    _GPU_BACKENDS,
    METHODS,
    _check_int,
    _check_map,
    _check_median_size,
    _check_method,
    _check_normals,
    _check_omega,
    _check_pitch,
)
from .fried import FriedStart
from .median import median_filter_sl
from .paper_kernels import (
    _ACTIVE,
    _HAS_SL,
    _LINK_E,
    _LINK_N,
    _LINK_S,
    _LINK_W,
    _OWN_X,
    _OWN_Y,
    _PAD,
    _energy_kernel,
    _sweep_kernel,
)
from .slopes import photometric_slopes

__all__ = [
    "DEFAULT_OMEGA",
    "FusionResult",
    "METHODS",
    "SweepProblem",
    "SweepResult",
    "SweepSolver",
    "fuse_height",
    "fusion_sweep",
    "sweep_problem",
]

DEFAULT_OMEGA = 1.6
"""Over-relaxation factor of ``method="sor"``.  Measured: the fewest sweeps to a tight tolerance
at 1.6-1.7 on the benchmark scene (2448 x 2048) and the test sphere (256 x 256); 1.5-1.8 cost
at most ~1.5x more sweeps.  The structured-light term keeps the problem well conditioned, so the
classical near-2 optimum of a bare Poisson problem does not apply."""

# ----------------------------------------------------------------------------------------------
# Results
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SweepResult:
    """One sweep of :func:`fusion_sweep` / :func:`fusion_sweep_reference`."""

    height: np.ndarray
    """(H, W) float32 h_{n+1}."""
    mean_adjustment_mm: float
    """Mean |h_{n+1} - h_n| over the active pixels (those with a slope link or a structured-light
    height), mm."""


@dataclass(frozen=True)
class FusionResult:
    """Output of :func:`fuse_height`.  Maps are ``(H, W)`` float32, mm."""

    height: np.ndarray
    """Fused height h_n after the last sweep."""
    h0: np.ndarray
    """Initial guess: block Fried integration (:func:`fried_block_start`)."""
    h_sl_filtered: np.ndarray
    """Median-filtered structured-light height (NaN in holes), the h_SL of Eq. 10."""
    sweeps: int
    """Number of sweeps performed (a sor sweep = one red and one black half-sweep)."""
    history: tuple
    """One dict per sweep n = 1..sweeps: ``{"sweep": n, "mean_adjustment_mm": mean |h_n -
    h_(n-1)|, "energy": E(h_n)}`` (E of :func:`fusion_energy`; None for sweeps skipped by
    ``energy_every``)."""
    converged: bool
    """The stop rule (mean adjustment < tol after >= min_sweeps) was met within max_sweeps."""
    method: str
    """``paper`` or ``sor``."""
    seconds: float
    """Wall time of the sweeps (device set-up and h0 excluded; see ``seconds_total``)."""
    seconds_total: float
    """Wall time of the whole call (median filter, h0, set-up, sweeps, read-back)."""
    tol_mm: float
    """Stop threshold on the mean adjustment, mm."""
    energy_start: float
    """E(h0)."""
    omega: float | None
    """Over-relaxation factor (sor), else None."""


# ----------------------------------------------------------------------------------------------
# Steps 3-4: the energy, the sweeps and their numpy references
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SweepProblem:
    """Checked inputs of the paper's sweep (:func:`sweep_problem`), float32, C-contiguous."""

    slopes: np.ndarray  # (H, W, 2) S_P, 0 where not usable
    usable: np.ndarray  # (H, W) bool
    h_sl: np.ndarray  # (H, W) float32, NaN in holes
    chi: float


def sweep_problem(normals, h_sl, pitch_mm, valid=None) -> SweepProblem:
    """Check and convert the inputs of a sweep: slopes S_P (Eq. 15), usable normals, h_SL.

    ``normals`` (H, W, 3), ``h_sl`` (H, W) mm (NaN in holes; already median filtered for
    Eq. 10), ``pitch_mm`` chi, ``valid`` (H, W) bool or None.  Raises ValueError on bad shapes.
    """
    n = _check_normals(normals)
    hsl = _check_map(h_sl, "h_sl", n.shape[:2])
    chi = _check_pitch(pitch_mm)
    slopes, usable = photometric_slopes(n, valid)
    hsl = np.where(np.isfinite(hsl), hsl, np.float32(np.nan)).astype(np.float32)
    return SweepProblem(slopes=slopes, usable=usable, h_sl=hsl, chi=chi)


def _slope_weights(usable: np.ndarray):
    """Where the x and y slope terms exist: usable normal and the central difference inside."""
    wx = usable.copy()
    wx[:, 0] = wx[:, -1] = False
    wy = usable.copy()
    wy[0, :] = wy[-1, :] = False
    return wx, wy


def _links_np(wx: np.ndarray, wy: np.ndarray):
    """Link weights (E, W, N, S) per pixel, float64 (see the flag bits)."""
    px = np.pad(wx.astype(np.float64), 1)
    py = np.pad(wy.astype(np.float64), 1)
    return px[1:-1, 2:], px[1:-1, :-2], py[:-2, 1:-1], py[2:, 1:-1]


class SweepSolver:
    """Prepare/launch object of the paper's sweep: device buffers allocated once from
    ``h_start`` (H, W) and a :class:`SweepProblem`; :meth:`sweep` launches one sweep,
    :meth:`energy` evaluates E of :func:`~kernels.fusion.fusion_energy`, :meth:`height` reads
    h back.

    ``per_pixel``: one thread per pixel (the GPU driver) or runs of pixels per thread (the CPU
    driver); default by backend.  All buffers are padded by ``_PAD`` pixels (halo zero, never
    written), so the stencils need no border tests: absent links have weight 0.

    Example
    -------
    >>> solver = SweepSolver(h0, sweep_problem(normals, h_sl_filtered, chi, valid))
    >>> for _ in range(10):
    ...     total_mm, _ = solver.sweep("paper")
    >>> h = solver.height()
    """

    def __init__(self, h_start: np.ndarray, p: SweepProblem, per_pixel: bool | None = None):
        info = runtime.ensure_initialized()
        # One thread per pixel on GPU backends, runs of _LANES pixels on CPU backends (the tests
        # run both on the CPU).
        self.per_pixel = info.backend in _GPU_BACKENDS if per_pixel is None else bool(per_pixel)
        self.shape = h_start.shape
        height, width = self.shape
        chi = p.chi
        self.inv_chi2 = float(1.0 / (chi * chi))
        self.inv_2chi = float(0.5 / chi)

        wx, wy = _slope_weights(p.usable)
        le, lw, ln, ls = _links_np(wx, wy)
        has = np.isfinite(p.h_sl)
        flags = (le * _LINK_E + lw * _LINK_W + ln * _LINK_N + ls * _LINK_S).astype(np.uint8)
        flags |= np.where(has, _HAS_SL, 0).astype(np.uint8)
        flags |= np.where(wx, _OWN_X, 0).astype(np.uint8)
        flags |= np.where(wy, _OWN_Y, 0).astype(np.uint8)
        self.n_active = int(np.count_nonzero(flags & _ACTIVE))
        # b = -(chi/4) div(w S_P): the constant part of dh_P (see _dh_p).
        spx = np.pad(np.where(wx, p.slopes[..., 0].astype(np.float64), 0.0), 1)
        spy = np.pad(np.where(wy, p.slopes[..., 1].astype(np.float64), 0.0), 1)
        b = (chi / 4) * (-spx[1:-1, 2:] + spx[1:-1, :-2] - spy[:-2, 1:-1] + spy[2:, 1:-1])

        def dev(a, dtype, ti_dtype):
            padded = np.zeros((height + 2 * _PAD, width + 2 * _PAD), dtype)
            padded[_PAD:-_PAD, _PAD:-_PAD] = a
            arr = ti.ndarray(dtype=ti_dtype, shape=padded.shape)
            arr.from_numpy(padded)
            return arr

        self.flags = dev(flags, np.uint8, ti.u8)
        self.b = dev(b, np.float32, ti.f32)
        self.hsl = dev(np.where(has, p.h_sl, 0), np.float32, ti.f32)
        self.sx = dev(spx[1:-1, 1:-1], np.float32, ti.f32)
        self.sy = dev(spy[1:-1, 1:-1], np.float32, ti.f32)
        self.h = dev(h_start, np.float32, ti.f32)
        self.h_next = dev(h_start, np.float32, ti.f32)

    def _launch(self, src, dst, sor: bool, omega: float, colour: int, with_energy: bool):
        return _sweep_kernel(
            src,
            self.b,
            self.hsl,
            self.flags,
            self.sx,
            self.sy,
            dst,
            self.inv_chi2,
            self.inv_2chi,
            omega,
            colour,
            sor,
            with_energy,
            self.per_pixel,
        )

    def sweep(self, method: str, omega: float = DEFAULT_OMEGA, with_energy: bool = False):
        """One sweep.  Returns (sum |adjustment| in mm, E of the input or None)."""
        if method == "paper":
            out = self._launch(self.h, self.h_next, False, 0.0, 0, with_energy)
            self.h, self.h_next = self.h_next, self.h
            total = float(out[0])
        else:
            # Red into h_next (black copied), then black back into h: no buffer is read and
            # written by the same launch.
            out = self._launch(self.h, self.h_next, True, omega, 0, with_energy)
            out2 = self._launch(self.h_next, self.h, True, omega, 1, False)
            total = float(out[0]) + float(out2[0])
        energy = float(out[1] + out[2]) if with_energy else None
        return total, energy

    def energy(self) -> float:
        """E(h) of the current height (dimensionless)."""
        out = _energy_kernel(
            self.h,
            self.hsl,
            self.flags,
            self.sx,
            self.sy,
            self.inv_2chi,
            self.inv_chi2,
            self.per_pixel,
        )
        return float(out[0] + out[1])

    def height(self) -> np.ndarray:
        """The current height (H, W) float32, mm (a copy)."""
        return np.ascontiguousarray(self.h.to_numpy()[_PAD:-_PAD, _PAD:-_PAD])


def fusion_sweep(
    height, normals, h_sl, pitch_mm, valid=None, *, method="paper", omega=DEFAULT_OMEGA
) -> SweepResult:
    """One fusion sweep h_n -> h_(n+1) (Taichi kernel).

    Parameters
    ----------
    height : (H, W) array_like
        h_n, mm.
    normals : (H, W, 3) array_like
        Photometric normals (CONVENTIONS.md frame), giving S_P of Eq. 15.
    h_sl : (H, W) array_like
        Structured-light height h_SL of Eq. 10 (already median filtered), mm, NaN in holes.
    pitch_mm : float
        chi, mm.
    valid : (H, W) array_like of bool, optional
        Usable normals (see :func:`photometric_slopes`).
    method : {"paper", "sor"}
        ``paper``: Eq. 9 at every pixel from h_n (Jacobi).  ``sor``: one red and one black
        half-sweep of nonlinear SOR (see Notes).
    omega : float
        Over-relaxation factor of ``sor``, in (0, 2).

    Returns
    -------
    SweepResult

    Raises
    ------
    ValueError
        Bad shapes, pitch, method or omega.

    Notes
    -----
    ``paper``: with dh_SL = h_SL - h_n (Eq. 10), lambda = min((dh_SL / chi)^2 / 2, 1/2), 0 in
    holes (Eq. 11, with |dh_SL|), dh_P of Eq. 12 in our frame (module notes),
    h_(n+1) = h_n + (1 - lambda) dh_P + lambda dh_SL (Eq. 9), all pixels from h_n.  Only the
    slope terms inside the map count (zero-flux border).

    ``sor``: pixels are coloured (r // 2 + c // 2) mod 2; the stencil of Eq. 12-14 couples a
    pixel only to (r, c +- 2) and (r +- 2, c), always of the other colour, so a colour is
    updated in parallel as a Gauss-Seidel step (red from h_n, then black from the new red).
    Each pixel takes an over-relaxed Newton step on the energy E of :func:`fusion_energy` in
    its own height, h += omega G / K, with

    * G = dh_P + lambda / (1 - lambda) dh_SL = -(chi^2 / 4) dE/dh (G = 0 exactly where the
      paper's step (1 - lambda) G is 0, so both methods have the same fixed points);
    * K = n_links / 8 + max kappa, the largest curvature (chi^2 / 4) d2E/dh2 between h and the
      plain step h + omega G / K_0 (K_0 the curvature at h), with the structured-light part
      kappa(q) = (6 q - q^2) / (2 - q)^2 for q = (dh_SL / chi)^2 < 1, 1 beyond, 0 in holes.

    K majorizes the curvature along the step, so each update lowers E for any omega in (0, 2)
    and the sweep is monotone in E like the paper's; without the safeguard, steps that push
    |dh_SL| up toward chi (where kappa reaches 5) overshoot, and omega > ~1.8 oscillates.
    """
    method = _check_method(method)
    omega = _check_omega(omega)
    p = sweep_problem(normals, h_sl, pitch_mm, valid)
    h = _check_map(height, "height", p.usable.shape)
    solver = SweepSolver(h, p)
    total, _ = solver.sweep(method, omega)
    mean = total / solver.n_active if solver.n_active else 0.0
    return SweepResult(height=solver.height(), mean_adjustment_mm=mean)


# ----------------------------------------------------------------------------------------------
# The whole fusion
# ----------------------------------------------------------------------------------------------


def fuse_height(
    normals,
    h_sl,
    pitch_mm,
    valid=None,
    *,
    method="paper",
    min_sweeps=10,
    max_sweeps=2000,
    tol=None,
    median_size=5,
    block=4,
    omega=DEFAULT_OMEGA,
    energy_every=1,
) -> FusionResult:
    """Fuse photometric normals and structured-light height into one surface (Eq. 9-15).

    Parameters
    ----------
    normals : (H, W, 3) array_like
        Photometric normals (CONVENTIONS.md frame: x = +col, y = -row, z toward the camera).
    h_sl : (H, W) array_like
        Structured-light height, mm, NaN in holes.
    pitch_mm : float
        chi, the lateral sampling on the object, mm.
    valid : (H, W) array_like of bool, optional
        Pixels whose normal may be used (also needs n_z > :data:`MIN_NORMAL_Z`).  Default: all.
    method : {"paper", "sor"}
        The paper's Jacobi sweep, or red-black nonlinear SOR on the same energy (faster).
    min_sweeps : int
        Sweeps before the stop rule may end the loop (paper: 10).
    max_sweeps : int
        Cap on the sweeps, >= max(min_sweeps, 1).
    tol : float, optional
        Stop when the mean |adjustment| of a sweep is below this, mm.  Default chi / 100 (the
        paper's).  Float32 heights put a floor near 1e-7 |h| under the adjustments.
    median_size : int
        Window of the structured-light median filter (:func:`median_filter_sl`); 1 = none.
    block : int
        Block side of the Fried start (:func:`fried_block_start`).
    omega : float
        Over-relaxation factor of ``sor``.
    energy_every : int
        Record E(h_n) in the history every this many sweeps (and after the last); 0: only after
        the last.  Computing it costs about half a paper sweep on a CPU.

    Returns
    -------
    FusionResult

    Raises
    ------
    ValueError
        Bad shapes or options, or ``h_sl`` without a finite value.

    Notes
    -----
    The paper's method is a preconditioned gradient descent on the convex energy E of
    :func:`fusion_energy`; ``sor`` is a nonlinear Gauss-Seidel on E with over-relaxation
    (:func:`fusion_sweep`).  "The same surface" is the minimizer of E, which both approach; the
    stop rule (mean adjustment < tol after ``min_sweeps``) is the same for both.  A Jacobi
    sweep's adjustment is small when the error is smooth, so the paper's rule stops it farther
    from the minimizer than SOR, which converges in far fewer sweeps.  Pixels with neither a
    slope link nor structured light keep h0 and do not count in the mean adjustment.

    Measured on the 256 x 256 test sphere (chi = 0.1 mm): with the paper's rule both stop after
    10 sweeps, the paper's at 9.4 um RMS from the truth (structured light: 31 um), SOR's at
    8.8 um, which is the minimizer's error (paper: 2.6 um RMS from the minimizer, SOR: 0.16 um);
    to come within 0.01 um of the minimizer the paper's sweep needs ~350 sweeps, SOR 19.
    ``scripts/bench/fusion.py`` measures the 2448 x 2048 case.

    References
    ----------
    .. [1] Hahn, Baldwin & Duncan, Applied Optics 46 (2007), Section 3C, Eq. 9-15.
    """
    t_all = time.perf_counter()
    method = _check_method(method)
    omega = _check_omega(omega)
    min_sweeps = _check_int(min_sweeps, "min_sweeps", 0)
    max_sweeps = _check_int(max_sweeps, "max_sweeps", max(min_sweeps, 1))
    median_size = _check_median_size(median_size)
    block = _check_int(block, "block", 2)
    energy_every = _check_int(energy_every, "energy_every", 0)
    p = sweep_problem(normals, h_sl, pitch_mm, valid)
    chi = p.chi
    if tol is None:
        tol = chi / 100
    tol = float(tol)
    if not (np.isfinite(tol) and tol > 0):
        raise ValueError(f"tol must be positive and finite, got {tol}")
    if not np.isfinite(p.h_sl).any():
        raise ValueError("h_sl has no finite value")

    h_sl_f = median_filter_sl(p.h_sl, median_size)
    h0 = FriedStart(
        normals, h_sl_f, chi, block, valid=valid, slopes=p.slopes, usable=p.usable
    ).solve()
    pf = SweepProblem(slopes=p.slopes, usable=p.usable, h_sl=h_sl_f, chi=chi)
    solver = SweepSolver(h0, pf)
    n_active = max(solver.n_active, 1)

    def wants_energy(n):  # record E(h_n)?
        return energy_every > 0 and n % energy_every == 0

    history = []
    energy_start = None if wants_energy(0) else solver.energy()  # else from the first sweep
    converged = False
    runtime.sync()
    t0 = time.perf_counter()
    for n in range(1, max_sweeps + 1):
        total, e_prev = solver.sweep(method, omega, with_energy=wants_energy(n - 1))
        if e_prev is not None:  # E(h_(n-1)), computed by this sweep
            if n == 1:
                energy_start = e_prev
            else:
                history[-1]["energy"] = e_prev
        mean = total / n_active
        history.append({"sweep": n, "mean_adjustment_mm": mean, "energy": None})
        if n >= min_sweeps and mean < tol:
            converged = True
            break
    history[-1]["energy"] = solver.energy()
    runtime.sync()
    seconds = time.perf_counter() - t0
    height = solver.height()
    return FusionResult(
        height=height,
        h0=h0,
        h_sl_filtered=h_sl_f,
        sweeps=len(history),
        history=tuple(history),
        converged=converged,
        method=method,
        seconds=seconds,
        seconds_total=time.perf_counter() - t_all,
        tol_mm=tol,
        energy_start=energy_start,
        omega=omega if method == "sor" else None,
    )
