"""Lambertian photometric stereo (paper Eq. 1-3): per-pixel least squares for albedo and normal.

Public functions and :class:`LambertianSolve` (the prepare/launch object) take and return numpy
arrays; the Taichi kernel is private.  :func:`lambertian_stereo_reference` is the numpy version.

Stack layout: ``images`` is ``(K, H, W)`` (one corrected image per light), ``lights`` is ``(K, 3)``
in the world frame of ``kernels/CONVENTIONS.md`` (x = +column, y = -row, z toward the camera),
pointing from the surface toward the source.  Outputs are per pixel, ``(H, W)`` or ``(H, W, 3)``.
"""

# No ``from __future__ import annotations``: Taichi reads the kernels' annotations as objects.
from dataclasses import dataclass

import numpy as np
import taichi as ti

from kernels import runtime
from kernels._checks import (_check_drop_rule, _check_image_stack, _check_light_matrix,
                             _check_output, _check_pixel_mask)
from kernels._drop_rule import _drop_rule_reference
from kernels._tifuncs import finite_or_zero, sym3_cofactors

__all__ = [
    "LambertianResult",
    "LambertianSolve",
    "MIN_RELATIVE_DETERMINANT",
    "lambertian_stereo",
    "lambertian_stereo_reference",
]

MIN_RELATIVE_DETERMINANT = 1e-4
"""A pixel's normal equations ``M = A^T A`` count as well conditioned when
``27 det(M) / trace(M)^3 > MIN_RELATIVE_DETERMINANT``.  The ratio is scale free and lies in [0, 1]
(AM-GM on the eigenvalues: 1 for an isotropic light set, 0 for coplanar lights).  Three adjacent
lights of the paper's ring (polar 35.8 deg, 30 deg apart) give 1.8e-3, so they stay valid."""


@dataclass(frozen=True)
class LambertianResult:
    """Per-pixel output of the Lambertian solve.  All arrays are ``(H, W)`` unless stated."""

    normals: np.ndarray
    """(H, W, 3) float32 unit normals (CONVENTIONS.md frame); (0, 0, 0) where invalid."""
    albedo: np.ndarray
    """(H, W) float32 albedo Q = |b| (relative to the lights' lengths); 0 where invalid."""
    n_used: np.ndarray
    """(H, W) int32 number of usable observations (0 outside ``mask``)."""
    valid: np.ndarray
    """(H, W) bool: inside mask, n_used >= min_observations, well conditioned, albedo > 0."""
    residual_rms: np.ndarray
    """(H, W) float32 RMS of I - Q n.L over the used observations; 0 where invalid."""


# ----------------------------------------------------------------------------------------------
# Taichi kernel
# ----------------------------------------------------------------------------------------------
# Two drivers share the per-pixel math below.  GPU backends run one thread per pixel
# (_solve_pixel).  On CPU backends a thread per pixel is scalar code behind an indirect call, so a
# thread takes a run of _LANES adjacent pixels of one row (_solve_lanes) and every pass over the
# observations ends in a dynamic loop over those pixels, which LLVM vectorizes with contiguous
# loads (a loop over k innermost would be vectorized across k, with gathers).

_LANES = 32
"""Pixels per thread on CPU backends (a few SIMD vectors of float32)."""


@ti.func
def _observation(images: ti.template(), k, i, j):
    """I_k at pixel (i, j), or 0 (never usable) when not finite."""
    return finite_or_zero(images[k, i, j])


@ti.func
def _usable(v, thr, has_saturation, saturation):
    """1.0 when observation v is used: lit (v > 0 and v >= thr) and not saturated, else 0.0."""
    unsaturated = (has_saturation == 0) | (v < saturation)
    return ti.select((v > 0.0) & (v >= thr) & unsaturated, 1.0, 0.0)


@ti.func
def _inverse_det(m00, m01, m02, m11, m12, m22, count, inside, min_observations, min_rel_det):
    """1 / det(M) where the pixel can be solved, else 0 (the validity flag).

    Solvable: inside the mask, enough observations, and 27 det(M) / trace(M)^3 > min_rel_det,
    tested without a division so that no inf or NaN appears in any lane.
    """
    det = sym3_cofactors(m00, m01, m02, m11, m12, m22)[6]
    trace = m00 + m11 + m22
    ok = (inside != 0) & (count >= min_observations) & \
        (27.0 * det > min_rel_det * (trace * trace * trace))
    return ti.select(ok, 1.0 / ti.select(ok, det, 1.0), 0.0)


@ti.func
def _solve3(m00, m01, m02, m11, m12, m22, x0, x1, x2, inv_det):
    """M^-1 x for the symmetric M, by cofactors (adj(M) x / det(M))."""
    c = sym3_cofactors(m00, m01, m02, m11, m12, m22)
    return ti.Vector([(c[0] * x0 + c[1] * x1 + c[2] * x2) * inv_det,
                      (c[1] * x0 + c[3] * x1 + c[4] * x2) * inv_det,
                      (c[2] * x0 + c[4] * x1 + c[5] * x2) * inv_det])


@ti.func
def _refined_rss(rss, d, e0, e1, e2, count):
    """Sum of squared residuals after the refinement step d, from the one before it."""
    # |r - A d|^2 = |r|^2 - d.(A^T r), because M d = A^T r.  Three observations fit exactly;
    # say so rather than return the rounding left by the subtraction.
    return ti.select(count > 3.0, ti.max(rss - (d[0] * e0 + d[1] * e1 + d[2] * e2), 0.0), 0.0)


@ti.func
def _finish(b, rss, count, inv_det):
    """Eq. 3: albedo Q = |b| and normal n = b / Q; zeros where invalid.

    Returns (n_x, n_y, n_z, Q, residual RMS, valid as 0.0 / 1.0).
    """
    q = b.norm()
    good = (inv_det != 0.0) & (q > 0.0)
    inv_q = 1.0 / ti.select(good, q, 1.0)
    rms = ti.sqrt(rss / ti.max(count, 1.0))
    return ti.Vector([ti.select(good, b[0] * inv_q, 0.0), ti.select(good, b[1] * inv_q, 0.0),
                      ti.select(good, b[2] * inv_q, 0.0), ti.select(good, q, 0.0),
                      ti.select(good, rms, 0.0), ti.select(good, 1.0, 0.0)])


@ti.func
def _inside(mask: ti.template(), use_mask, i, j):
    inside = 1
    if use_mask != 0:
        inside = ti.select(mask[i, j] != 0, 1, 0)
    return inside


@ti.func
def _solve_pixel(images: ti.template(), lights: ti.template(), mask: ti.template(), use_mask,
                 shadow_fraction, has_saturation, saturation, min_observations, min_rel_det,
                 normals: ti.template(), albedo: ti.template(), n_used: ti.template(),
                 valid: ti.template(), residual_rms: ti.template(), i, j):
    """One pixel, scalar code (GPU driver).  Same passes as _solve_lanes."""
    n_obs = images.shape[0]
    brightest = 0.0
    for k in range(n_obs):
        brightest = ti.max(brightest, _observation(images, k, i, j))
    thr = shadow_fraction * brightest

    # Normal equations M = A^T A (6 entries) and g = A^T I over the used rows (Eq. 2).
    m00, m01, m02, m11, m12, m22 = 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
    g0, g1, g2, count = 0.0, 0.0, 0.0, 0.0
    for k in range(n_obs):
        lx, ly, lz = lights[k, 0], lights[k, 1], lights[k, 2]
        v = _observation(images, k, i, j)
        w = _usable(v, thr, has_saturation, saturation)
        m00 += w * (lx * lx)
        m01 += w * (lx * ly)
        m02 += w * (lx * lz)
        m11 += w * (ly * ly)
        m12 += w * (ly * lz)
        m22 += w * (lz * lz)
        g0 += w * v * lx
        g1 += w * v * ly
        g2 += w * v * lz
        count += w
    inside = _inside(mask, use_mask, i, j)
    inv_det = _inverse_det(m00, m01, m02, m11, m12, m22, count, inside, min_observations,
                           min_rel_det)
    b = _solve3(m00, m01, m02, m11, m12, m22, g0, g1, g2, inv_det)

    # One step of iterative refinement, the residual taken against A itself: float32 normal
    # equations lose cond(A)^2 * eps, the refined solution only about cond(A) * eps.
    e0, e1, e2, rss = 0.0, 0.0, 0.0, 0.0
    for k in range(n_obs):
        lx, ly, lz = lights[k, 0], lights[k, 1], lights[k, 2]
        v = _observation(images, k, i, j)
        w = _usable(v, thr, has_saturation, saturation)
        r = w * (v - (b[0] * lx + b[1] * ly + b[2] * lz))
        e0 += r * lx
        e1 += r * ly
        e2 += r * lz
        rss += r * r
    d = _solve3(m00, m01, m02, m11, m12, m22, e0, e1, e2, inv_det)
    rss = _refined_rss(rss, d, e0, e1, e2, count)
    out = _finish(b + d, rss, count, inv_det)
    normals[i, j, 0] = out[0]
    normals[i, j, 1] = out[1]
    normals[i, j, 2] = out[2]
    albedo[i, j] = out[3]
    residual_rms[i, j] = out[4]
    valid[i, j] = ti.cast(out[5], ti.u8)
    n_used[i, j] = ti.select(inside != 0, ti.cast(count, ti.i32), 0)


@ti.func
def _solve_lanes(images: ti.template(), lights: ti.template(), mask: ti.template(), use_mask,
                 shadow_fraction, has_saturation, saturation, min_observations, min_rel_det,
                 normals: ti.template(), albedo: ti.template(), n_used: ti.template(),
                 valid: ti.template(), residual_rms: ti.template(), i, j0, n_lanes):
    """Pixels (i, j0) .. (i, j0 + n_lanes - 1), n_lanes <= _LANES (CPU driver).

    Same passes as _solve_pixel, with per-pixel state in small local arrays.
    """
    n_obs = images.shape[0]
    brightest = ti.Vector([0.0] * _LANES, dt=ti.f32)
    for k in range(n_obs):
        for t in range(n_lanes):
            brightest[t] = ti.max(brightest[t], _observation(images, k, i, j0 + t))

    m00 = ti.Vector([0.0] * _LANES, dt=ti.f32)
    m01 = ti.Vector([0.0] * _LANES, dt=ti.f32)
    m02 = ti.Vector([0.0] * _LANES, dt=ti.f32)
    m11 = ti.Vector([0.0] * _LANES, dt=ti.f32)
    m12 = ti.Vector([0.0] * _LANES, dt=ti.f32)
    m22 = ti.Vector([0.0] * _LANES, dt=ti.f32)
    g0 = ti.Vector([0.0] * _LANES, dt=ti.f32)
    g1 = ti.Vector([0.0] * _LANES, dt=ti.f32)
    g2 = ti.Vector([0.0] * _LANES, dt=ti.f32)
    count = ti.Vector([0.0] * _LANES, dt=ti.f32)
    for k in range(n_obs):
        lx, ly, lz = lights[k, 0], lights[k, 1], lights[k, 2]
        xx, xy, xz, yy, yz, zz = lx * lx, lx * ly, lx * lz, ly * ly, ly * lz, lz * lz
        for t in range(n_lanes):
            v = _observation(images, k, i, j0 + t)
            w = _usable(v, shadow_fraction * brightest[t], has_saturation, saturation)
            m00[t] += w * xx
            m01[t] += w * xy
            m02[t] += w * xz
            m11[t] += w * yy
            m12[t] += w * yz
            m22[t] += w * zz
            wv = w * v
            g0[t] += wv * lx
            g1[t] += wv * ly
            g2[t] += wv * lz
            count[t] += w

    # The mask test stays out of the loops below: a conditional load would keep LLVM from
    # vectorizing them.
    inside = ti.Vector([1] * _LANES, dt=ti.i32)
    if use_mask != 0:
        for t in range(n_lanes):
            inside[t] = ti.select(mask[i, j0 + t] != 0, 1, 0)
    b0 = ti.Vector([0.0] * _LANES, dt=ti.f32)
    b1 = ti.Vector([0.0] * _LANES, dt=ti.f32)
    b2 = ti.Vector([0.0] * _LANES, dt=ti.f32)
    inv_det = ti.Vector([0.0] * _LANES, dt=ti.f32)
    for t in range(n_lanes):
        inv = _inverse_det(m00[t], m01[t], m02[t], m11[t], m12[t], m22[t], count[t],
                           inside[t], min_observations, min_rel_det)
        b = _solve3(m00[t], m01[t], m02[t], m11[t], m12[t], m22[t], g0[t], g1[t], g2[t], inv)
        b0[t], b1[t], b2[t], inv_det[t] = b[0], b[1], b[2], inv

    # Iterative refinement and residual, as in _solve_pixel.
    e0 = ti.Vector([0.0] * _LANES, dt=ti.f32)
    e1 = ti.Vector([0.0] * _LANES, dt=ti.f32)
    e2 = ti.Vector([0.0] * _LANES, dt=ti.f32)
    rss = ti.Vector([0.0] * _LANES, dt=ti.f32)
    for k in range(n_obs):
        lx, ly, lz = lights[k, 0], lights[k, 1], lights[k, 2]
        for t in range(n_lanes):
            v = _observation(images, k, i, j0 + t)
            w = _usable(v, shadow_fraction * brightest[t], has_saturation, saturation)
            r = w * (v - (b0[t] * lx + b1[t] * ly + b2[t] * lz))
            e0[t] += r * lx
            e1[t] += r * ly
            e2[t] += r * lz
            rss[t] += r * r
    n_x = ti.Vector([0.0] * _LANES, dt=ti.f32)
    n_y = ti.Vector([0.0] * _LANES, dt=ti.f32)
    n_z = ti.Vector([0.0] * _LANES, dt=ti.f32)
    q = ti.Vector([0.0] * _LANES, dt=ti.f32)
    rms = ti.Vector([0.0] * _LANES, dt=ti.f32)
    good = ti.Vector([0.0] * _LANES, dt=ti.f32)
    for t in range(n_lanes):
        d = _solve3(m00[t], m01[t], m02[t], m11[t], m12[t], m22[t], e0[t], e1[t], e2[t],
                    inv_det[t])
        rss_t = _refined_rss(rss[t], d, e0[t], e1[t], e2[t], count[t])
        out = _finish(ti.Vector([b0[t], b1[t], b2[t]]) + d, rss_t, count[t], inv_det[t])
        n_x[t], n_y[t], n_z[t], q[t], rms[t], good[t] = \
            out[0], out[1], out[2], out[3], out[4], out[5]

    # One output array per loop: a loop storing to several arrays that may alias would need
    # more runtime overlap checks than LLVM allows, and stay scalar.
    for t in range(n_lanes):
        normals[i, j0 + t, 0] = n_x[t]
        normals[i, j0 + t, 1] = n_y[t]
        normals[i, j0 + t, 2] = n_z[t]
    for t in range(n_lanes):
        albedo[i, j0 + t] = q[t]
    for t in range(n_lanes):
        residual_rms[i, j0 + t] = rms[t]
    for t in range(n_lanes):
        valid[i, j0 + t] = ti.cast(good[t], ti.u8)
    for t in range(n_lanes):
        n_used[i, j0 + t] = ti.select(inside[t] != 0, ti.cast(count[t], ti.i32), 0)


@ti.kernel
def _lambertian_kernel(images: ti.types.ndarray(dtype=ti.f32, ndim=3),
                       lights: ti.types.ndarray(dtype=ti.f32, ndim=2),
                       mask: ti.types.ndarray(dtype=ti.u8, ndim=2),
                       use_mask: ti.i32, shadow_fraction: ti.f32, has_saturation: ti.i32,
                       saturation: ti.f32, min_observations: ti.i32, min_rel_det: ti.f32,
                       normals: ti.types.ndarray(dtype=ti.f32, ndim=3),
                       albedo: ti.types.ndarray(dtype=ti.f32, ndim=2),
                       n_used: ti.types.ndarray(dtype=ti.i32, ndim=2),
                       valid: ti.types.ndarray(dtype=ti.u8, ndim=2),
                       residual_rms: ti.types.ndarray(dtype=ti.f32, ndim=2),
                       per_pixel: ti.template()):
    height = images.shape[1]
    width = images.shape[2]
    if ti.static(per_pixel):
        for i, j in ti.ndrange(height, width):
            _solve_pixel(images, lights, mask, use_mask, shadow_fraction, has_saturation,
                         saturation, min_observations, min_rel_det, normals, albedo, n_used,
                         valid, residual_rms, i, j)
    else:
        for i, t in ti.ndrange(height, (width + _LANES - 1) // _LANES):
            j0 = t * _LANES
            _solve_lanes(images, lights, mask, use_mask, shadow_fraction, has_saturation,
                         saturation, min_observations, min_rel_det, normals, albedo, n_used,
                         valid, residual_rms, i, j0, ti.min(_LANES, width - j0))


# ----------------------------------------------------------------------------------------------
# Argument checks shared by the kernel wrapper and the reference
# ----------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class _Prepared:
    images: np.ndarray        # (K, H, W) float32, C-contiguous
    lights: np.ndarray        # (K, 3) float32, C-contiguous
    mask: np.ndarray | None   # (H, W) bool, C-contiguous, or None
    shadow_fraction: float    # exactly representable in float32
    saturation: float | None  # exactly representable in float32, or None
    min_observations: int


def _prepare(images, lights, shadow_fraction, saturation, min_observations, mask) -> _Prepared:
    images = _check_image_stack(images)
    n_obs, height, width = images.shape
    lights = _check_light_matrix(lights, n_obs)
    shadow_fraction, saturation = _check_drop_rule(shadow_fraction, saturation)
    if isinstance(min_observations, bool) or int(min_observations) != min_observations:
        raise ValueError(f"min_observations must be an integer, got {min_observations!r}")
    min_observations = int(min_observations)
    if min_observations < 3:
        raise ValueError("min_observations must be >= 3 (albedo and normal are three unknowns), "
                         f"got {min_observations}")
    if mask is not None:
        mask = _check_pixel_mask(mask, height, width, "mask")
    return _Prepared(images=images, lights=np.ascontiguousarray(lights, dtype=np.float32),
                     mask=mask, shadow_fraction=shadow_fraction, saturation=saturation,
                     min_observations=min_observations)


def _empty_result(height: int, width: int) -> LambertianResult:
    return LambertianResult(
        normals=np.empty((height, width, 3), np.float32),
        albedo=np.empty((height, width), np.float32),
        n_used=np.empty((height, width), np.int32),
        valid=np.empty((height, width), bool),
        residual_rms=np.empty((height, width), np.float32),
    )


_NO_MASK = np.ones((1, 1), np.uint8)


def _launch(p: _Prepared, out: LambertianResult, per_pixel: bool | None = None) -> None:
    """Run the kernel on prepared inputs, writing into preallocated ``out`` (no allocation).

    ``out`` arrays must be C-contiguous with the shapes and dtypes of :func:`_empty_result`.
    ``per_pixel`` picks the driver (default: one thread per pixel on GPU backends, pixel runs on
    CPU backends).
    """
    info = runtime.ensure_initialized()
    if p.images.shape[1] * p.images.shape[2] == 0:
        return
    if per_pixel is None:
        per_pixel = info.on_gpu
    mask = _NO_MASK if p.mask is None else p.mask.view(np.uint8)
    _lambertian_kernel(
        p.images, p.lights, mask, int(p.mask is not None), p.shadow_fraction,
        int(p.saturation is not None), 0.0 if p.saturation is None else p.saturation,
        p.min_observations, MIN_RELATIVE_DETERMINANT,
        out.normals, out.albedo, out.n_used, out.valid.view(np.uint8), out.residual_rms,
        bool(per_pixel))


_OUTPUT_LAYOUT = (("normals", (3,), np.float32), ("albedo", (), np.float32),
                  ("n_used", (), np.int32), ("valid", (), np.bool_),
                  ("residual_rms", (), np.float32))


class LambertianSolve:
    """The Lambertian solve prepared on one image stack: check and convert once, then launch.

    Construction checks the arguments and converts the stack and the lights to contiguous
    float32 once; :meth:`run` launches the kernel into preallocated outputs (no allocation, no
    conversion per launch).  :func:`lambertian_stereo` is the one-call version; the benchmarks
    time :meth:`run` to measure the bare kernel.

    Parameters
    ----------
    images, lights, shadow_fraction, saturation, min_observations, mask :
        As :func:`lambertian_stereo`.

    Attributes
    ----------
    shape : (int, int)
        (H, W).
    output : LambertianResult
        The preallocated result :meth:`run` fills by default and returns (allocated on first
        use; the next run overwrites it).

    Raises
    ------
    ValueError
        As :func:`lambertian_stereo`; :meth:`run` also for an ``out`` of the wrong layout.

    Examples
    --------
    >>> import numpy as np
    >>> from kernels.frames import light_direction
    >>> lights = light_direction(35.8, np.arange(0, 360, 30))
    >>> solve = LambertianSolve(np.broadcast_to(0.8 * lights[:, 2, None, None], (12, 4, 5)),
    ...                         lights)
    >>> res = solve.run()
    >>> bool(res.valid.all()), round(float(res.albedo[0, 0]), 5)
    (True, 0.8)
    """

    def __init__(self, images, lights, *, shadow_fraction=0.1, saturation=None,
                 min_observations=3, mask=None):
        self._prepared = _prepare(images, lights, shadow_fraction, saturation,
                                  min_observations, mask)
        self.shape = (self._prepared.images.shape[1], self._prepared.images.shape[2])
        self._output = None

    @property
    def output(self) -> LambertianResult:
        """The preallocated result :meth:`run` fills by default."""
        if self._output is None:
            self._output = self.new_output()
        return self._output

    def new_output(self) -> LambertianResult:
        """A freshly allocated result, for a caller that keeps several."""
        return _empty_result(*self.shape)

    def run(self, *, per_pixel=None, out=None) -> LambertianResult:
        """Launch the kernel; returns the filled result (``out``, or :attr:`output`).

        ``per_pixel`` picks the driver: None (default) one thread per pixel on GPU backends
        and runs of 32 adjacent pixels per thread on CPU backends; True or False forces one
        (the tests run both on the CPU).  ``out``: a result from :meth:`new_output`.
        """
        if out is None:
            out = self.output
        else:
            _check_output(out, LambertianResult, self.shape, _OUTPUT_LAYOUT)
        _launch(self._prepared, out, per_pixel=None if per_pixel is None else bool(per_pixel))
        return out


# ----------------------------------------------------------------------------------------------
# Public API
# ----------------------------------------------------------------------------------------------

def lambertian_stereo(images, lights, *, shadow_fraction=0.1, saturation=None,
                      min_observations=3, mask=None) -> LambertianResult:
    """Lambertian photometric stereo: albedo and normal per pixel by least squares (Taichi).

    Each pixel solves b = (A^T A)^{-1} A^T I over its usable observations, A being the rows of
    ``lights`` it uses, then Q = |b| and n = b / Q.

    Parameters
    ----------
    images : (K, H, W) array_like
        Corrected linear intensities, one image per light, K >= 3.  Converted to contiguous
        float32.  Non-finite values are ignored.
    lights : (K, 3) array_like
        Light directions from the surface toward the source, in the CONVENTIONS.md frame
        (x = +column, y = -row, z toward the camera).  Any directions; each pixel solves over its
        own usable subset.  Rows are normally unit vectors; a row's length acts as that light's
        relative irradiance, so the albedo is relative to it.
    shadow_fraction : float, optional
        Observation k of a pixel is shadowed, and dropped, when I_k <= 0 or
        I_k < shadow_fraction * max_k I_k (the pixel's brightest finite observation, computed in
        float32).  In [0, 1].  Default 0.1.
    saturation : float, optional
        When given, observations with I_k >= saturation are dropped.  Default None (no test).
    min_observations : int, optional
        Fewest usable observations for a valid pixel, >= 3.  Default 3.
    mask : (H, W) array_like of bool, optional
        Pixels to solve; pixels outside are invalid with n_used = 0.

    Returns
    -------
    LambertianResult
        ``normals`` (H, W, 3) float32, ``albedo`` (H, W) float32, ``n_used`` (H, W) int32,
        ``valid`` (H, W) bool, ``residual_rms`` (H, W) float32.  Invalid pixels carry zero
        normals, albedo and residual.

    Raises
    ------
    ValueError
        If ``images`` is not (K, H, W) with K >= 3, ``lights`` is not (K, 3) with the same K or
        is not finite, ``mask`` is not (H, W), or a scalar option is out of range.

    Notes
    -----
    The brightest observation, which sets the shadow threshold, is taken over all finite
    values, saturated ones included.  I_k <= 0 is always shadowed, so ``shadow_fraction=0``
    still drops unlit observations.  A valid pixel is inside ``mask``, has at least
    ``min_observations`` usable observations, well-conditioned normal equations
    (27 det(M) / trace(M)^3 > ``MIN_RELATIVE_DETERMINANT``, M = A^T A) and albedo > 0.

    One Taichi thread per pixel on GPU backends; on CPU backends a thread takes a run of 32
    adjacent pixels of a row, so that LLVM vectorizes across pixels (about 5x faster there).
    A^T A and A^T I are accumulated in float32 and the 3x3 system is solved by cofactors; one
    step of iterative refinement (residual taken against A, not A^T A) restores the accuracy
    that float32 normal equations lose on poorly conditioned light subsets (three adjacent
    lights of the paper's ring: 1e-4 rad without it, 2e-6 rad with it).  ``residual_rms`` is
    that of the refined solution; with exactly three observations it is 0 (exact fit).
    :func:`lambertian_stereo_reference` implements the same rule in numpy.

    References
    ----------
    .. [1] E. Hahn, J. Baldwin, P. Duncan, "Non-laser-based scanner for three-dimensional
       digitization of historical artifacts", Applied Optics 46 (2007), Eq. 1-3.
    .. [2] R. J. Woodham, "Photometric method for determining surface orientation from multiple
       images", Optical Engineering 19(1) (1980) 139-144.

    Examples
    --------
    >>> import numpy as np
    >>> th, ph = np.deg2rad(35.8), np.deg2rad(np.arange(0, 360, 30))
    >>> lights = np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph),
    ...                    np.full(12, np.cos(th))], axis=1)
    >>> images = np.broadcast_to(0.8 * lights[:, 2, None, None], (12, 4, 5))
    >>> res = lambertian_stereo(images, lights)
    >>> bool(res.valid.all()), round(float(res.albedo[0, 0]), 5)
    (True, 0.8)
    >>> bool(np.allclose(res.normals[0, 0], [0, 0, 1], atol=1e-6))
    True
    """
    return LambertianSolve(images, lights, shadow_fraction=shadow_fraction, saturation=saturation,
                           min_observations=min_observations, mask=mask).run()


def lambertian_stereo_reference(images, lights, *, shadow_fraction=0.1, saturation=None,
                                min_observations=3, mask=None) -> LambertianResult:
    """Plain numpy reference for :func:`lambertian_stereo` (same rule, float64 solve).

    Vectorized numpy: a (K, H, W) mask of used observations, batched normal equations and
    ``np.linalg.solve``.  Slow and memory hungry (several float64 copies of the stack); meant for
    tests and as the benchmark's baseline.  Parameters, returns and errors as
    :func:`lambertian_stereo`.

    Notes
    -----
    The drop rule is evaluated in float32 exactly as in the kernel, so ``n_used`` agrees
    exactly; the solve and the conditioning test run in float64.

    References
    ----------
    .. [1] Hahn, Baldwin & Duncan, Applied Optics 46 (2007), Eq. 1-3.
    .. [2] R. J. Woodham, Optical Engineering 19(1) (1980) 139-144.
    """
    p = _prepare(images, lights, shadow_fraction, saturation, min_observations, mask)
    images32 = p.images
    n_obs, height, width = images32.shape
    intensity, used = _drop_rule_reference(images32, p.shadow_fraction, p.saturation, p.mask)
    n_used = used.sum(axis=0).astype(np.int32)

    # Normal equations per pixel: M = sum_k w_k L_k L_k^T, g = sum_k w_k I_k L_k (Eq. 2).
    a = p.lights.astype(np.float64)                          # (K, 3)
    w = used.reshape(n_obs, -1).astype(np.float64)           # (K, P)
    wi = w * intensity.reshape(n_obs, -1)                    # (K, P)
    outer = (a[:, :, None] * a[:, None, :]).reshape(n_obs, 9)
    m = (w.T @ outer).reshape(-1, 3, 3)                      # (P, 3, 3)
    g = wi.T @ a                                             # (P, 3)

    trace = np.trace(m, axis1=1, axis2=2)
    det = np.linalg.det(m)
    well = 27.0 * det > MIN_RELATIVE_DETERMINANT * trace ** 3
    ok = (n_used.reshape(-1) >= p.min_observations) & well

    b = np.zeros((height * width, 3))
    b[ok] = np.linalg.solve(m[ok], g[ok][:, :, None])[:, :, 0]
    q = np.linalg.norm(b, axis=1)
    ok &= q > 0

    # RMS of I - b.L over the used observations.
    pred = b @ a.T                                           # (P, K)
    res = (intensity.reshape(n_obs, -1).T - pred) * w.T
    rss = np.sum(res ** 2, axis=1)
    rms = np.sqrt(rss / np.maximum(n_used.reshape(-1), 1))

    normals = np.zeros_like(b)
    normals[ok] = b[ok] / q[ok, None]
    return LambertianResult(
        normals=normals.reshape(height, width, 3).astype(np.float32),
        albedo=np.where(ok, q, 0.0).reshape(height, width).astype(np.float32),
        n_used=n_used,
        valid=ok.reshape(height, width),
        residual_rms=np.where(ok, rms, 0.0).reshape(height, width).astype(np.float32),
    )
