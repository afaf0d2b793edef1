"""Sparse solver of the least-squares fusion: multigrid-preconditioned conjugate gradients (Taichi).

The system is ``A h = b`` with ``A = L_w + diag(mu)``: ``L_w`` the weighted graph Laplacian of
the 4-neighbour pixel grid (edge weights ``wx`` between (r, c) and (r, c+1), ``wy`` between
(r, c) and (r+1, c)), ``mu >= 0`` a diagonal.  It is the normal matrix of any energy
``sum_e w_e (h_q - h_p - d_e)^2 + sum_p mu_p (h_p - t_p)^2`` (:mod:`.lsq`); it is symmetric,
and positive definite when every connected part of the grid has some ``mu > 0``.

The preconditioner is one V-cycle of aggregation multigrid: level l+1 has one unknown per 2 x 2
block of level l, piecewise-constant prolongation P and the Galerkin operator P^T A P (coarse
edge weight = sum of the two fine edges between two blocks, coarse mu = sum of the four), so
cuts (zero weights) and holes (mu = 0) carry over to every level without special cases; a
red-black Gauss-Seidel smoother, red then black before the coarse correction and black then
red after it, keeps the V-cycle symmetric as conjugate gradients needs.  Piecewise-constant
prolongation makes the coarse operator about twice as stiff as the fine one on smooth error;
the coarse correction may be scaled by :data:`COARSE_SCALE` (1: none, see there).

Device arrays are padded by one pixel (halo of zero weights), so stencils need no border
tests.  On CPU backends a thread takes a run of :data:`~kernels.fusion._common._LANES` pixels
of a row (vectorized loops); on GPU backends one pixel.

References
----------
.. [1] W. L. Briggs, V. E. Henson, S. F. McCormick, *A Multigrid Tutorial*, 2nd ed., SIAM 2000
   (V-cycle, Galerkin coarse operators, red-black Gauss-Seidel).
.. [2] Y. Notay, "Aggregation-based algebraic multigrid for convection-diffusion equations",
   SIAM J. Sci. Comput. 34 (2012): plain aggregation and the scaling of its coarse correction.
"""

# No ``from __future__ import annotations``: Taichi reads the kernels' annotations as objects.
import math
import time
from dataclasses import dataclass

import numpy as np
import taichi as ti

from kernels import runtime

from ._common import _GPU_BACKENDS, _LANES
from .multigrid_kernels import DIRECT_MAX as _DIRECT_MAX
from .multigrid_kernels import (
    _cg_update_kernel,
    _coarse_weights_kernel,
    _coarsest_kernel,
    _diag_kernel,
    _direct_kernel,
    _direction_apply_kernel,
    _dot_kernel,
    _fill_kernel,
    _gs_kernel,
    _presmooth_restrict_kernel,
    _prolong_black_kernel,
    _red_kernel,
    _residual_kernel,
)

__all__ = ["COARSE_SCALE", "LsqSolver", "SolveResult", "apply_operator_reference"]

COARSE_SCALE = 1.0
"""Scale of the coarse-grid correction (piecewise-constant prolongation; see module notes).
Over-correction (1.4-1.8) saves a third of the iterations on a random Laplacian, but on the
fusion problems, whose creases cut the grid into strips that 2 x 2 blocks straddle, it
overshoots: measured on the 1.25 Mpx synthetic tablet, 1.0 / 1.3 / 1.6 / 2.0 took 7 / 12 /
16 / 19 iterations to the same tolerance."""

# Coarsening goes on until a level has at most _DIRECT_MAX (64) pixels; that level is solved
# exactly (Gaussian elimination in float64, one serial thread): the smooth modes that only the
# position terms hold, the map's piston above all, must be solved exactly somewhere.

_COARSE_SWEEPS = 100
"""Gauss-Seidel sweeps (each way) on the coarsest level (at most a few hundred unknowns,
one serial thread)."""

_SERIAL_MAX = 4096
"""The coarsest level is solved by the serial kernel up to this many pixels."""


# ----------------------------------------------------------------------------------------------
# Host side
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SolveResult:
    """Output of :meth:`LsqSolver.solve`."""

    x: np.ndarray
    """(H, W) float32 solution."""
    iterations: int
    """Conjugate-gradient iterations run."""
    residuals: tuple
    """|b - A x| after each iteration (index 0: the start), float."""
    steps: tuple
    """RMS update of x of each iteration (units of x)."""
    converged: bool
    """The residual fell below the tolerance within ``max_iter``."""
    seconds: float
    """Wall time of the iterations (device synchronized)."""


class _Level:
    """Arrays of one level: interior rounded up to even sides (a dead row / column of zero
    weights, mu and right-hand side, where x stays 0), plus the one-pixel halo.  Taichi
    ndarrays are zero-filled on creation."""

    def __init__(self, h, w):
        self.h, self.w = h + h % 2, w + w % 2
        shape = (self.h + 2, self.w + 2)
        self.wx, self.wy, self.mu, self.dinv, self.x, self.f = (
            ti.ndarray(dtype=ti.f32, shape=shape) for _ in range(6)
        )


def _padded(a: np.ndarray, lv: "_Level") -> np.ndarray:
    out = np.zeros((lv.h + 2, lv.w + 2), np.float32)
    out[1 : 1 + a.shape[0], 1 : 1 + a.shape[1]] = a
    return out


class LsqSolver:
    """Prepare/launch object of the sparse solve: ``(L_w + diag(mu)) x = b`` on an (H, W) grid.

    Parameters
    ----------
    shape : (H, W)
        Grid size.  Device arrays (about 12 floats per pixel on the fine level, 1/3 more on
        the coarse ones) are allocated once.
    levels : int, optional
        Multigrid levels including the fine one (default: coarsen until a level has at most
        64 pixels, solved exactly).  ``levels=1`` is symmetric Gauss-Seidel-preconditioned CG.
    coarse_scale : float
        Scale of the coarse correction (:data:`COARSE_SCALE`).
    per_pixel : bool, optional
        One thread per pixel (GPU driver) instead of runs of pixels; default by backend.

    Notes
    -----
    Weights: ``wx[r, c]`` of the edge (r, c)-(r, c+1) (the last column is ignored),
    ``wy[r, c]`` of the edge (r, c)-(r+1, c) (the last row is ignored), and the diagonal
    ``mu``, all >= 0.  Either :meth:`set_weights` from numpy, or kernels write the padded
    device arrays of :attr:`buffers` (pixel (r, c) at [r + 1, c + 1]) and call
    :meth:`rebuild`.  The same holds for the right-hand side and the start (``b``, ``x``
    buffers; :meth:`solve` with ``b=None, x0=None`` uses them as they are).  The operator
    must be positive definite (each connected part of the grid needs some ``mu > 0``); a pixel
    with no weight at all keeps its start value.

    Example
    -------
    >>> solver = LsqSolver((H, W))
    >>> solver.set_weights(wx, wy, mu)
    >>> res = solver.solve(b, x0, tol=1e-5)
    >>> res.x, res.iterations
    """

    def __init__(self, shape, *, levels=None, coarse_scale=COARSE_SCALE, per_pixel=None):
        info = runtime.ensure_initialized()
        gpu = info.backend in _GPU_BACKENDS if per_pixel is None else bool(per_pixel)
        self.lanes = 1 if gpu else _LANES
        shape = tuple(int(n) for n in shape)
        if len(shape) != 2 or min(shape) < 1:
            raise ValueError(f"shape must be (H, W) with H, W >= 1, got {shape}")
        self.shape = shape
        self.coarse_scale = float(coarse_scale)
        h, w = self.shape
        self.levels = [_Level(h, w)]
        max_levels = 64 if levels is None else int(levels)
        if max_levels < 1:
            raise ValueError(f"levels must be >= 1, got {levels}")
        while len(self.levels) < max_levels:
            last = self.levels[-1]
            if last.h * last.w <= _DIRECT_MAX:
                break
            nxt = _Level(max(last.h // 2, 1), max(last.w // 2, 1))
            if nxt.h * nxt.w >= last.h * last.w:
                break
            self.levels.append(nxt)
        self._dense = ti.ndarray(dtype=ti.f64, shape=(_DIRECT_MAX, _DIRECT_MAX + 1))
        fine = self.levels[0]
        self.r, self.p, self.p_old, self.b, self.xs = (
            ti.ndarray(dtype=ti.f32, shape=(fine.h + 2, fine.w + 2)) for _ in range(5)
        )
        self._terms = None  # t, dx, dy of the energy form (see buffers)

    @property
    def buffers(self) -> dict:
        """The fine level's padded device arrays: ``wx``, ``wy``, ``mu`` (weights), ``b``
        (right-hand side, consumed by :meth:`solve`), ``x`` (start, then solution), ``dinv``
        (1 / diagonal; :meth:`rebuild` recomputes it unless told not to) and, for
        :meth:`solve` with ``energy=True``, ``t``, ``dx``, ``dy`` (allocated on first use)."""
        fine = self.levels[0]
        if self._terms is None:
            self._terms = tuple(
                ti.ndarray(dtype=ti.f32, shape=(fine.h + 2, fine.w + 2)) for _ in range(3)
            )
        t, dx, dy = self._terms
        return {
            "wx": fine.wx,
            "wy": fine.wy,
            "mu": fine.mu,
            "dinv": fine.dinv,
            "b": self.b,
            "x": self.xs,
            "t": t,
            "dx": dx,
            "dy": dy,
        }

    def set_weights(self, wx, wy, mu) -> None:
        """Load the weights from (H, W) arrays and :meth:`rebuild`."""
        h, w = self.shape
        wx = np.array(wx, np.float32, copy=True)
        wy = np.array(wy, np.float32, copy=True)
        mu = np.asarray(mu, np.float32)
        for name, a in (("wx", wx), ("wy", wy), ("mu", mu)):
            if a.shape != self.shape:
                raise ValueError(f"{name} must be (H, W) = {self.shape}, got {a.shape}")
            if not np.all(np.isfinite(a)) or (a < 0).any():
                raise ValueError(f"{name} must be finite and >= 0")
        wx[:, w - 1] = 0.0
        wy[h - 1, :] = 0.0
        fine = self.levels[0]
        fine.wx.from_numpy(_padded(wx, fine))
        fine.wy.from_numpy(_padded(wy, fine))
        fine.mu.from_numpy(_padded(mu, fine))
        self.rebuild()

    def rebuild(self, with_diagonal: bool = True) -> None:
        """Recompute the diagonal (unless the caller wrote ``dinv``, ``with_diagonal=False``)
        and the coarse operators from the fine weights."""
        fine = self.levels[0]
        if with_diagonal:
            _diag_kernel(fine.wx, fine.wy, fine.mu, fine.dinv)
        for a, b in zip(self.levels[:-1], self.levels[1:]):
            _coarse_weights_kernel(a.wx, a.wy, a.mu, b.wx, b.wy, b.mu)
            _diag_kernel(b.wx, b.wy, b.mu, b.dinv)

    # -- the preconditioner ----------------------------------------------------------------

    def _smooth(self, lv: _Level, f, order, first_from_zero: bool) -> None:
        for k, colour in enumerate(order):
            _gs_kernel(
                lv.x, f, lv.wx, lv.wy, lv.dinv, colour, first_from_zero and k == 0, self.lanes
            )

    def _vcycle(self, k: int, f=None, with_dot: bool = False):
        """Approximate solve of A_k x = f on level k from x = 0, into ``levels[k].x``
        (``f``: the right-hand side, default ``levels[k].f``).  ``with_dot``: return f . x.

        Smoothing: red from 0, black; coarse correction; black, red (symmetric).  The first
        three steps are formed on the fly by two fused kernels, which store no fine x."""
        lv = self.levels[k]
        f = lv.f if f is None else f
        if k == len(self.levels) - 1:
            if lv.h * lv.w <= _DIRECT_MAX:
                _direct_kernel(lv.x, f, lv.wx, lv.wy, lv.mu, self._dense)
            elif lv.h * lv.w <= _SERIAL_MAX:
                _coarsest_kernel(lv.x, f, lv.wx, lv.wy, lv.dinv, _COARSE_SWEEPS)
            else:  # a one-level solver: one symmetric sweep
                self._smooth(lv, f, (0, 1, 1, 0), True)
            return _dot_kernel(f, lv.x, self.lanes) if with_dot else None
        nxt = self.levels[k + 1]
        _presmooth_restrict_kernel(f, lv.dinv, lv.wx, lv.wy, nxt.f, self.lanes)
        self._vcycle(k + 1)
        _prolong_black_kernel(lv.x, f, lv.dinv, lv.wx, lv.wy, nxt.x, self.coarse_scale, self.lanes)
        dot = _red_kernel(lv.x, f, lv.wx, lv.wy, lv.dinv, self.lanes)
        return dot if with_dot else None

    def precondition(self, r) -> np.ndarray:
        """z = M r (one V-cycle) for an (H, W) array ``r``; for tests (symmetry, definiteness)."""
        fine = self.levels[0]
        self.r.from_numpy(_padded(np.asarray(r, np.float32), fine))
        self._vcycle(0, self.r)
        return self._crop(fine.x)

    def apply(self, x) -> np.ndarray:
        """A x for an (H, W) array ``x`` (Taichi)."""
        fine = self.levels[0]
        self.p_old.from_numpy(_padded(np.asarray(x, np.float32), fine))
        _direction_apply_kernel(
            self.p_old, self.p_old, 0.0, fine.wx, fine.wy, fine.mu, self.p, self.r, self.lanes
        )
        return self._crop(self.r)

    def _crop(self, a) -> np.ndarray:
        h, w = self.shape
        return a.to_numpy()[1 : 1 + h, 1 : 1 + w].copy()

    def solution(self) -> np.ndarray:
        """The current x (H, W) float32 (a copy)."""
        return self._crop(self.xs)

    # -- conjugate gradients -------------------------------------------------------------

    def solve(
        self, b=None, x0=None, *, tol=1e-5, rtol=0.0, max_iter=200, energy=False
    ) -> SolveResult:
        """Preconditioned conjugate gradients.

        ``b`` (H, W): the right-hand side (None: the ``b`` buffer as filled); ``x0``: the
        start (None: the ``x`` buffer as filled, e.g. the last solution).  ``energy=True``:
        the system is the normal equations of ``sum w (x_q - x_p - d)^2 + sum mu (x - t)^2``
        with ``t``, ``dx``, ``dy`` in :attr:`buffers`, and the start residual is formed from
        those terms (precise where the normal weights dwarf mu; ``b`` is not used).  Stops after an
        iteration whose update of x has an RMS (over the H x W pixels) below ``tol`` (units
        of x), or whose residual ``|b - A x|`` is below ``rtol |b - A x0|``, or after
        ``max_iter`` iterations.  With the multigrid preconditioner the update of an
        iteration is close to the remaining error, so ``tol`` bounds the error in x; a
        residual norm mixes the heavily and the lightly weighted terms and says little about
        x.  Returns a :class:`SolveResult` (residual and update histories included).
        """
        fine = self.levels[0]
        lanes = self.lanes
        for name, a in (("b", b), ("x0", x0)):
            if a is not None:
                a = np.asarray(a, np.float32)
                if a.shape != self.shape:
                    raise ValueError(f"{name} must be (H, W) = {self.shape}, got {a.shape}")
                if not np.all(np.isfinite(a)):
                    raise ValueError(f"{name} must be finite")
                (self.b if name == "b" else self.xs).from_numpy(_padded(a, fine))
        n_px = float(self.shape[0] * self.shape[1])
        xs = self.xs
        runtime.sync()
        t0 = time.perf_counter()
        if energy:
            t, dx, dy = self._terms
            b_in = t  # not read
        else:
            b_in = t = dx = dy = self.b  # t, dx, dy not read
        weights = (fine.wx, fine.wy, fine.mu)
        rr = _residual_kernel(xs, b_in, t, dx, dy, *weights, self.r, bool(energy), lanes)
        res0 = math.sqrt(max(rr, 0.0))
        history = [res0]
        steps = []
        converged = res0 == 0.0
        it = 0
        rz = 0.0
        _fill_kernel(self.p, 0.0)  # the first direction is z: p_old = 0
        while not converged and it < max_iter:
            rz_new = self._vcycle(0, self.r, with_dot=True)  # z = M r in fine.x, r . z
            beta = rz_new / rz if it > 0 else 0.0
            self.p, self.p_old = self.p_old, self.p
            pq = _direction_apply_kernel(
                fine.x, self.p_old, beta, fine.wx, fine.wy, fine.mu, self.p, self.b, lanes
            )
            rz = rz_new
            if not pq > 0.0:
                converged = rz == 0.0
                break  # the operator is singular on p (or rounding); stop here
            out = _cg_update_kernel(xs, self.r, self.p, self.b, rz / pq, lanes)
            it += 1
            history.append(math.sqrt(max(float(out[0]), 0.0)))
            steps.append(math.sqrt(max(float(out[1]), 0.0) / n_px))
            converged = steps[-1] < tol or history[-1] <= rtol * res0
        runtime.sync()
        seconds = time.perf_counter() - t0
        return SolveResult(
            x=self.solution(),
            iterations=it,
            residuals=tuple(history),
            steps=tuple(steps),
            converged=converged,
            seconds=seconds,
        )


def apply_operator_reference(x, wx, wy, mu) -> np.ndarray:
    """numpy reference of ``A x`` (float64), same conventions as :class:`LsqSolver`."""
    x = np.asarray(x, np.float64)
    wx = np.array(wx, np.float64, copy=True)
    wy = np.array(wy, np.float64, copy=True)
    wx[:, -1] = 0.0
    wy[-1, :] = 0.0
    out = np.asarray(mu, np.float64) * x
    dxx = wx[:, :-1] * (x[:, :-1] - x[:, 1:])
    out[:, :-1] += dxx
    out[:, 1:] -= dxx
    dyy = wy[:-1, :] * (x[:-1, :] - x[1:, :])
    out[:-1, :] += dyy
    out[1:, :] -= dyy
    return out
