"""The Lambertian solve's public API: :class:`LambertianSolve` (the prepare/launch object),
:func:`lambertian_stereo` (the one-call version) and their result :class:`LambertianResult`.
"""

from dataclasses import dataclass

import numpy as np

from kernels import runtime
from kernels._checks import (
    _check_drop_rule,
    _check_image_stack,
    _check_light_matrix,
    _check_output,
    _check_pixel_mask,
)

from .kernel import _LANES, _lambertian_kernel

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
# Argument checks shared by the kernel wrapper and the reference
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Prepared:
    images: np.ndarray  # (K, H, W) float32, C-contiguous
    lights: np.ndarray  # (K, 3) float32, C-contiguous
    mask: np.ndarray | None  # (H, W) bool, C-contiguous, or None
    shadow_fraction: float  # exactly representable in float32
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
        raise ValueError(
            "min_observations must be >= 3 (albedo and normal are three unknowns), "
            f"got {min_observations}"
        )
    if mask is not None:
        mask = _check_pixel_mask(mask, height, width, "mask")
    return _Prepared(
        images=images,
        lights=np.ascontiguousarray(lights, dtype=np.float32),
        mask=mask,
        shadow_fraction=shadow_fraction,
        saturation=saturation,
        min_observations=min_observations,
    )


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
        p.images,
        p.lights,
        mask,
        int(p.mask is not None),
        p.shadow_fraction,
        int(p.saturation is not None),
        0.0 if p.saturation is None else p.saturation,
        p.min_observations,
        MIN_RELATIVE_DETERMINANT,
        out.normals,
        out.albedo,
        out.n_used,
        out.valid.view(np.uint8),
        out.residual_rms,
        1 if per_pixel else _LANES,
    )


_OUTPUT_LAYOUT = (
    ("normals", (3,), np.float32),
    ("albedo", (), np.float32),
    ("n_used", (), np.int32),
    ("valid", (), np.bool_),
    ("residual_rms", (), np.float32),
)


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

    def __init__(
        self, images, lights, *, shadow_fraction=0.1, saturation=None, min_observations=3, mask=None
    ):
        self._prepared = _prepare(
            images, lights, shadow_fraction, saturation, min_observations, mask
        )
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


def lambertian_stereo(
    images, lights, *, shadow_fraction=0.1, saturation=None, min_observations=3, mask=None
) -> LambertianResult:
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
    >>> from kernels.frames import light_direction
    >>> lights = light_direction(35.8, np.arange(0, 360, 30))
    >>> images = np.broadcast_to(0.8 * lights[:, 2, None, None], (12, 4, 5))
    >>> res = lambertian_stereo(images, lights)
    >>> bool(res.valid.all()), round(float(res.albedo[0, 0]), 5)
    (True, 0.8)
    >>> bool(np.allclose(res.normals[0, 0], [0, 0, 1], atol=1e-6))
    True
    """
    return LambertianSolve(
        images,
        lights,
        shadow_fraction=shadow_fraction,
        saturation=saturation,
        min_observations=min_observations,
        mask=mask,
    ).run()
