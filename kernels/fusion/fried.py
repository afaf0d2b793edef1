"""Fried block integration of the normals: the initial guess h0 of the paper's fusion (Section 3C)."""

# No ``from __future__ import annotations``: Taichi reads the kernels' annotations as objects.
import warnings
from dataclasses import dataclass

import numpy as np
import taichi as ti

from kernels import runtime

from ._common import _check_int, _check_map, _check_normals, _check_pitch, _is_finite
from .slopes import photometric_slopes

__all__ = ["FriedStart", "fried_block_start", "fried_block_start_reference"]


@ti.kernel
def _fried_kernel(
    slopes: ti.types.ndarray(dtype=ti.f32, ndim=3),
    usable: ti.types.ndarray(dtype=ti.u8, ndim=2),
    hsl: ti.types.ndarray(dtype=ti.f32, ndim=2),
    rows: ti.types.ndarray(dtype=ti.i32, ndim=1),
    cols: ti.types.ndarray(dtype=ti.i32, ndim=1),
    owner_r: ti.types.ndarray(dtype=ti.i32, ndim=1),
    owner_c: ti.types.ndarray(dtype=ti.i32, ndim=1),
    solve: ti.types.ndarray(dtype=ti.f32, ndim=2),
    chi: ti.f32,
    shape_px: ti.types.ndarray(dtype=ti.f32, ndim=2),
    stats: ti.types.ndarray(dtype=ti.f64, ndim=3),
    bh: ti.template(),
    bw: ti.template(),
):
    """One thread per block: the Fried solve (see :func:`_fried_matrix` for the layout of the
    slope vector), the block's zero-mean shape into the pixels it owns, and its statistics."""
    for a, b in ti.ndrange(rows.shape[0], cols.shape[0]):
        r0, c0 = rows[a], cols[b]
        s = ti.Vector([0.0] * (2 * bh * bw), dt=ti.f32)  # (S_Px, S_Py) per pixel
        u = ti.Vector([0.0] * (bh * bw), dt=ti.f32)
        for k in ti.static(range(bh * bw)):
            w = ti.cast(usable[r0 + k // bw, c0 + k % bw] != 0, ti.f32)
            u[k] = w
            s[2 * k] = w * slopes[r0 + k // bw, c0 + k % bw, 0]
            s[2 * k + 1] = w * slopes[r0 + k // bw, c0 + k % bw, 1]
        n_c = ti.static((bh - 1) * (bw - 1))
        n_g = ti.static(2 * n_c + bh * (bw - 1) + (bh - 1) * bw)
        g = ti.Vector([0.0] * n_g, dt=ti.f32)
        for k in ti.static(range(n_c)):
            p00 = (k // (bw - 1)) * bw + k % (bw - 1)
            cu = ti.max(u[p00] + u[p00 + 1] + u[p00 + bw] + u[p00 + bw + 1], 1.0)
            g[k] = (
                (s[2 * p00] + s[2 * p00 + 2] + s[2 * p00 + 2 * bw] + s[2 * p00 + 2 * bw + 2])
                * chi
                / cu
            )
            g[n_c + k] = (
                (
                    s[2 * p00 + 1]
                    + s[2 * p00 + 3]
                    + s[2 * p00 + 2 * bw + 1]
                    + s[2 * p00 + 2 * bw + 3]
                )
                * chi
                / cu
            )
        for k in ti.static(range(bh * (bw - 1))):
            p = (k // (bw - 1)) * bw + k % (bw - 1)
            g[2 * n_c + k] = (s[2 * p] + s[2 * p + 2]) * chi / ti.max(u[p] + u[p + 1], 1.0)
        for k in ti.static(range((bh - 1) * bw)):
            g[2 * n_c + bh * (bw - 1) + k] = (
                (s[2 * k + 1] + s[2 * k + 2 * bw + 1]) * chi / ti.max(u[k] + u[k + bw], 1.0)
            )
        shape = ti.Vector([0.0] * (bh * bw), dt=ti.f32)
        for k in ti.static(range(bh * bw)):
            acc = 0.0
            for m in ti.static(range(n_g)):
                acc += solve[k, m] * g[m]
            shape[k] = acc
        mean = shape.sum() / (bh * bw)
        cnt, res = ti.f64(0.0), ti.f64(0.0)
        sum_x, sum_y, n_used = ti.f64(0.0), ti.f64(0.0), ti.f64(0.0)
        for k in ti.static(range(bh * bw)):
            r, c = r0 + k // bw, c0 + k % bw
            v = shape[k] - mean
            z = hsl[r, c]
            fin = _is_finite(z)
            cnt += ti.select(fin, 1.0, 0.0)
            res += ti.select(fin, ti.cast(z, ti.f64) - ti.cast(v, ti.f64), 0.0)
            sum_x += s[2 * k]
            sum_y += s[2 * k + 1]
            n_used += u[k]
            if owner_r[r] == a and owner_c[c] == b:
                shape_px[r, c] = v
        stats[a, b, 0] = cnt
        stats[a, b, 1] = res
        stats[a, b, 2] = sum_x
        stats[a, b, 3] = sum_y
        stats[a, b, 4] = n_used


# ----------------------------------------------------------------------------------------------
# Step 2: Fried block start
# ----------------------------------------------------------------------------------------------

_FRIED_CACHE: dict = {}


def _fried_matrix(bh: int, bw: int) -> np.ndarray:
    """Block solve matrix M (bh*bw, n_f + n_s): block heights = M @ [g_f; g_s] (zero mean).

    g_f: the Fried cell slopes times chi, x then y, cells (r, c) row-major; cell (r, c) spans
    pixels (r..r+1, c..c+1) and, with y up = -row, models
    g_x = [(h[r, c+1] - h[r, c]) + (h[r+1, c+1] - h[r+1, c])] / 2 and
    g_y = [(h[r, c] - h[r+1, c]) + (h[r, c+1] - h[r+1, c+1])] / 2.
    g_s: Southwell edge differences, h[r, c+1] - h[r, c] (row-major over (bh, bw-1)) then
    h[r, c] - h[r+1, c] (over (bh-1, bw)).  They only fix the Fried model's waffle mode
    (-1)^(r+c), which no Fried cell sees: M = [(I - w u^T A_s) P, w u^T] with P = pinv(A_f),
    w the waffle mode without its mean and u = A_s w / |A_s w|^2 (the Fried least-squares
    solution closest to the edge differences).  Blocks one pixel thin use the edge differences
    alone.
    """
    key = (bh, bw)
    if key in _FRIED_CACHE:
        return _FRIED_CACHE[key]
    npx = bh * bw
    nc = (bh - 1) * (bw - 1)
    a_f = np.zeros((2 * nc, npx))
    k = 0
    for r in range(bh - 1):
        for c in range(bw - 1):
            p00, p01 = r * bw + c, r * bw + c + 1
            p10, p11 = (r + 1) * bw + c, (r + 1) * bw + c + 1
            a_f[k, [p01, p11]] = 0.5
            a_f[k, [p00, p10]] = -0.5
            a_f[nc + k, [p00, p01]] = 0.5
            a_f[nc + k, [p10, p11]] = -0.5
            k += 1
    n_h, n_v = bh * (bw - 1), (bh - 1) * bw
    a_s = np.zeros((n_h + n_v, npx))
    k = 0
    for r in range(bh):
        for c in range(bw - 1):
            a_s[k, r * bw + c + 1], a_s[k, r * bw + c] = 1.0, -1.0
            k += 1
    for r in range(bh - 1):
        for c in range(bw):
            a_s[k, r * bw + c], a_s[k, (r + 1) * bw + c] = 1.0, -1.0
            k += 1
    if nc:
        p_f = np.linalg.pinv(a_f)
        rr, cc = np.divmod(np.arange(npx), bw)
        w = (-1.0) ** (rr + cc)
        w -= w.mean()
        aw = a_s @ w
        u = aw / (aw @ aw)
        m = np.concatenate([(np.eye(npx) - np.outer(w, u @ a_s)) @ p_f, np.outer(w, u)], axis=1)
    else:
        m = np.concatenate(
            [np.zeros((npx, 0)), np.linalg.pinv(a_s) if len(a_s) else np.zeros((npx, 0))], axis=1
        )
    _FRIED_CACHE[key] = m
    return m


def _block_origins(n: int, b: int) -> np.ndarray:
    """Block starts along one axis: 0, b, 2b, ...; a last partial block is shifted back to end at
    the edge (it overlaps its neighbour, which it overwrites)."""
    starts = list(range(0, n - b + 1, b))
    if starts[-1] + b < n:
        starts.append(n - b)
    return np.asarray(starts)


def _fill_block_means(
    means: np.ndarray,
    slope_x: np.ndarray,
    slope_y: np.ndarray,
    centre_x: np.ndarray,
    centre_y: np.ndarray,
) -> np.ndarray:
    """Give empty (NaN) blocks a mean height from their finite 8-neighbours, repeated until all
    are filled (a hole of blocks fills from its rim inward).

    Each neighbour A predicts mean_A + the mean of the two blocks' mean slopes times the step
    between their centres (the normals carry the height across the hole); the block takes the
    average of the predictions.  ``means``, ``slope_*`` are (nbr, nbc); ``centre_x`` (nbc,) and
    ``centre_y`` (nbr,) are the block centres in mm (y up).
    """
    m = means.copy()
    nbr, nbc = m.shape
    cx = np.broadcast_to(centre_x[None, :], m.shape)
    cy = np.broadcast_to(centre_y[:, None], m.shape)

    def shifted(a, di, dj, fill):
        return np.pad(a, 1, constant_values=fill)[1 + di : 1 + di + nbr, 1 + dj : 1 + dj + nbc]

    while np.isnan(m).any():
        total = np.zeros_like(m)
        count = np.zeros_like(m)
        for di in (-1, 0, 1):
            for dj in (-1, 0, 1):
                if di == 0 and dj == 0:
                    continue
                nb = shifted(m, di, dj, np.nan)
                ok = np.isfinite(nb)
                gx = 0.5 * (slope_x + shifted(slope_x, di, dj, 0.0))
                gy = 0.5 * (slope_y + shifted(slope_y, di, dj, 0.0))
                step = gx * (cx - shifted(cx, di, dj, 0.0)) + gy * (cy - shifted(cy, di, dj, 0.0))
                total += np.where(ok, nb + step, 0)
                count += ok
        fill = np.isnan(m) & (count > 0)
        m[fill] = total[fill] / count[fill]
    return m


def fried_block_start(normals, h_sl_filtered, pitch_mm, block=4, *, valid=None) -> np.ndarray:
    """Initial guess h0: block-wise Fried integration of the normals, centred on structured light.

    Parameters
    ----------
    normals : (H, W, 3) array_like
        Photometric normals (CONVENTIONS.md frame).
    h_sl_filtered : (H, W) array_like
        Median-filtered structured-light height, mm, NaN in holes.
    pitch_mm : float
        Lateral sampling chi, mm.
    block : int, optional
        Block side, >= 2.  Default 4 (the paper's).
    valid : (H, W) array_like of bool, optional
        Pixels whose normal may be used (see :func:`photometric_slopes`).

    Returns
    -------
    (H, W) float32
        h0, mm.

    Raises
    ------
    ValueError
        Bad shapes, ``pitch_mm`` not positive, ``block`` < 2, or no finite structured light.

    Notes
    -----
    Discretization (Fried 1977): heights live on the pixels, the slopes of Eq. 15 at the pixels
    too.  Each 2x2 cell (r..r+1, c..c+1) gets the slope g = mean of S_P over its usable corners
    (0 if none), and the Fried model g_x = [h(r, c+1) - h(r, c) + h(r+1, c+1) - h(r+1, c)] /
    (2 chi), g_y = [h(r, c) - h(r+1, c) + h(r, c+1) - h(r+1, c+1)] / (2 chi) (y up).  Per block
    of block x block pixels the heights are the least-squares solution of the Fried model (a
    fixed matrix for all blocks).  The model does not see piston or the waffle mode (-1)^(r+c);
    piston is set so that the block's mean over its pixels with structured light equals the mean
    of ``h_sl_filtered`` there (the block's mean is its structured-light mean when the block has
    no hole), and the waffle amplitude is the one that best fits the Southwell edge
    differences h(r, c+1) - h(r, c) = chi (S_Px(r, c) + S_Px(r, c+1)) / 2 (and likewise in y).
    Blocks without structured light take the means of their neighbours carried over by the
    blocks' mean slopes, propagated inward.  Blocks tile from the top-left; a partial last block
    row/column is shifted back to end at the edge and owns the overlap with its neighbour.
    Exact (to rounding) for any quadratic surface with exact slopes and exact structured light,
    holes included: the corner average is then the exact cell-centre slope, the edge average
    the exact difference quotient, and the mean slopes of two blocks carry the exact difference
    of their means.

    One Taichi thread per block solves it (float32, sums in float64); the block-mean
    propagation runs on the host over the small block grid.
    :func:`fried_block_start_reference` is the numpy version (float64).

    References
    ----------
    .. [1] D. L. Fried, "Least-square fitting a wave-front distortion estimate to an array of
       phase-difference measurements", JOSA 67(3) (1977) 370-375.
    .. [2] Hahn, Baldwin & Duncan, Applied Optics 46 (2007), Section 3C.
    """
    return _fried_start(_fried_prepare(normals, h_sl_filtered, pitch_mm, block, valid))


class FriedStart:
    """Prepare/launch object of the Fried block start: inputs checked and laid out once,
    :meth:`solve` runs the Taichi kernel, :meth:`solve_reference` the numpy reference.

    Same parameters as :func:`fried_block_start`; ``slopes, usable`` of
    :func:`~kernels.fusion.photometric_slopes` may be passed when already known.

    Example
    -------
    >>> start = FriedStart(normals, h_sl_filtered, chi, block=4, valid=valid)
    >>> h0 = start.solve()
    """

    def __init__(
        self, normals, h_sl_filtered, pitch_mm, block=4, *, valid=None, slopes=None, usable=None
    ):
        self.prep = _fried_prepare(normals, h_sl_filtered, pitch_mm, block, valid, slopes, usable)

    def solve(self) -> np.ndarray:
        """h0 (H, W) float32, mm (Taichi)."""
        return _fried_start(self.prep)

    def solve_reference(self) -> np.ndarray:
        """h0 (H, W) float32, mm (numpy, float64 inside)."""
        return _fried_start_reference(self.prep)


def _fried_start(prep: "_FriedPrep") -> np.ndarray:
    """The Taichi path of :func:`fried_block_start` on checked inputs."""
    if prep.bh < 2 or prep.bw < 2:  # a map one pixel thin: no Fried cells
        return _fried_start_reference(prep)
    runtime.ensure_initialized()
    nbr, nbc = len(prep.rows), len(prep.cols)
    shape_px = np.zeros(prep.hsl.shape, np.float32)
    stats = np.zeros((nbr, nbc, 5), np.float64)
    with warnings.catch_warnings():
        # The per-block solve is unrolled on purpose (a fixed 16 x 42 matrix for 4 x 4 blocks).
        warnings.filterwarnings("ignore", message=".*unrolling", category=SyntaxWarning)
        _fried_kernel(
            prep.slopes,
            prep.usable.view(np.uint8),
            prep.hsl,
            prep.rows.astype(np.int32),
            prep.cols.astype(np.int32),
            prep.owner_r.astype(np.int32),
            prep.owner_c.astype(np.int32),
            _fried_matrix(prep.bh, prep.bw).astype(np.float32),
            prep.chi,
            shape_px,
            stats,
            prep.bh,
            prep.bw,
        )
    return _finish_h0(prep, shape_px, stats)


def fried_block_start_reference(
    normals, h_sl_filtered, pitch_mm, block=4, *, valid=None
) -> np.ndarray:
    """numpy reference of :func:`fried_block_start` (float64; same parameters, result, errors)."""
    return _fried_start_reference(_fried_prepare(normals, h_sl_filtered, pitch_mm, block, valid))


def _fried_start_reference(prep: "_FriedPrep") -> np.ndarray:
    chi, bh, bw, rows, cols = prep.chi, prep.bh, prep.bw, prep.rows, prep.cols
    nbr, nbc = len(rows), len(cols)
    # Cell slopes: mean over the usable corners; edge slopes: mean over the usable ends.
    s = np.where(prep.usable[..., None], prep.slopes.astype(np.float64), 0.0)
    u = prep.usable.astype(np.float64)
    cs = s[:-1, :-1] + s[:-1, 1:] + s[1:, :-1] + s[1:, 1:]
    cu = u[:-1, :-1] + u[:-1, 1:] + u[1:, :-1] + u[1:, 1:]
    cell = cs / np.maximum(cu, 1.0)[..., None] * chi  # (H-1, W-1, 2), mm
    edge_h = (s[:, :-1, 0] + s[:, 1:, 0]) / np.maximum(u[:, :-1] + u[:, 1:], 1.0) * chi
    edge_v = (s[:-1, :, 1] + s[1:, :, 1]) / np.maximum(u[:-1, :] + u[1:, :], 1.0) * chi

    def gather(a, nr, nc):
        """(nbr, nbc, nr * nc): the nr x nc sub-array of ``a`` at every block's origin."""
        ri = rows[:, None, None, None] + np.arange(nr)[None, None, :, None]
        ci = cols[None, :, None, None] + np.arange(nc)[None, None, None, :]
        return a[ri, ci].reshape(nbr, nbc, nr * nc)

    parts = []
    if bh > 1 and bw > 1:
        parts += [gather(cell[..., 0], bh - 1, bw - 1), gather(cell[..., 1], bh - 1, bw - 1)]
    if bw > 1:
        parts.append(gather(edge_h, bh, bw - 1))
    if bh > 1:
        parts.append(gather(edge_v, bh - 1, bw))
    if parts:
        shape = np.concatenate(parts, axis=2) @ _fried_matrix(bh, bw).T  # (nbr, nbc, bh*bw)
    else:
        shape = np.zeros((nbr, nbc, 1))
    shape -= shape.mean(axis=2, keepdims=True)

    finite = np.isfinite(prep.hsl)
    ok = gather(finite, bh, bw)
    vals = gather(np.where(finite, prep.hsl.astype(np.float64), 0.0), bh, bw)
    stats = np.stack(
        [
            ok.sum(axis=2),
            np.where(ok, vals - shape, 0.0).sum(axis=2),
            gather(s[..., 0], bh, bw).sum(axis=2),
            gather(s[..., 1], bh, bw).sum(axis=2),
            gather(u, bh, bw).sum(axis=2),
        ],
        axis=2,
    )

    # Assemble in order, so that a shifted last block overwrites (owns) the overlap.
    blocks = shape.reshape(nbr, nbc, bh, bw)
    shape_px = np.empty(prep.hsl.shape, np.float64)
    last_c = nbc - 1
    col_idx = cols[:last_c, None] + np.arange(bw)[None, :]  # (last_c, bw), disjoint
    for a, r0 in enumerate(rows):
        shape_px[r0 : r0 + bh, col_idx] = blocks[a, :last_c].transpose(1, 0, 2)
        c0 = cols[last_c]
        shape_px[r0 : r0 + bh, c0 : c0 + bw] = blocks[a, last_c]
    return _finish_h0(prep, shape_px, stats)


@dataclass(frozen=True)
class _FriedPrep:
    slopes: np.ndarray  # (H, W, 2) float32, 0 where not usable
    usable: np.ndarray  # (H, W) bool
    hsl: np.ndarray  # (H, W) float32, NaN in holes
    chi: float
    bh: int  # block shape (block, clipped to the map)
    bw: int
    rows: np.ndarray  # block origins
    cols: np.ndarray
    owner_r: np.ndarray  # (H,) block row owning each pixel row
    owner_c: np.ndarray  # (W,)


def _fried_prepare(
    normals, h_sl_filtered, pitch_mm, block, valid, slopes=None, usable=None
) -> _FriedPrep:
    """Checked inputs of the Fried start (``slopes, usable`` of :func:`photometric_slopes` may
    be passed in when already known)."""
    n = _check_normals(normals)
    height, width = n.shape[:2]
    hsl = _check_map(h_sl_filtered, "h_sl_filtered", (height, width))
    chi = _check_pitch(pitch_mm)
    block = _check_int(block, "block", 2)
    if slopes is None:
        slopes, usable = photometric_slopes(n, valid)
    finite = np.isfinite(hsl)
    if not finite.any():
        raise ValueError(
            "h_sl_filtered has no finite value: the block means need structured light somewhere"
        )
    bh, bw = min(block, height), min(block, width)
    rows, cols = _block_origins(height, bh), _block_origins(width, bw)
    return _FriedPrep(
        slopes=slopes,
        usable=usable,
        hsl=np.where(finite, hsl, np.float32(np.nan)),
        chi=chi,
        bh=bh,
        bw=bw,
        rows=rows,
        cols=cols,
        owner_r=np.searchsorted(rows, np.arange(height), side="right") - 1,
        owner_c=np.searchsorted(cols, np.arange(width), side="right") - 1,
    )


def _finish_h0(prep: _FriedPrep, shape_px: np.ndarray, stats: np.ndarray) -> np.ndarray:
    """h0 = block shape + block offset.  ``stats`` (nbr, nbc, 5): count of finite structured
    light, sum of (h_SL - shape) over it, sums of S_Px and S_Py and count of usable normals."""
    cnt, res, sum_x, sum_y, n_used = np.moveaxis(stats, 2, 0)
    with np.errstate(invalid="ignore", divide="ignore"):
        means = np.where(cnt > 0, res / cnt, np.nan)
    n_used = np.maximum(n_used, 1)
    means = _fill_block_means(
        means,
        sum_x / n_used,
        sum_y / n_used,
        (prep.cols + (prep.bw - 1) / 2) * prep.chi,
        -(prep.rows + (prep.bh - 1) / 2) * prep.chi,
    )
    h0 = shape_px + means[prep.owner_r[:, None], prep.owner_c[None, :]]
    return h0.astype(np.float32)
