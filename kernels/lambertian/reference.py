"""Plain numpy reference of the Lambertian solve, beside its kernel (:mod:`.kernel`)."""

import numpy as np

from kernels._drop_rule import _drop_rule_reference

from .solve import MIN_RELATIVE_DETERMINANT, LambertianResult, _prepare


def lambertian_stereo_reference(
    images, lights, *, shadow_fraction=0.1, saturation=None, min_observations=3, mask=None
) -> LambertianResult:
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
    a = p.lights.astype(np.float64)  # (K, 3)
    w = used.reshape(n_obs, -1).astype(np.float64)  # (K, P)
    wi = w * intensity.reshape(n_obs, -1)  # (K, P)
    outer = (a[:, :, None] * a[:, None, :]).reshape(n_obs, 9)
    m = (w.T @ outer).reshape(-1, 3, 3)  # (P, 3, 3)
    g = wi.T @ a  # (P, 3)

    trace = np.trace(m, axis1=1, axis2=2)
    det = np.linalg.det(m)
    well = 27.0 * det > MIN_RELATIVE_DETERMINANT * trace**3
    ok = (n_used.reshape(-1) >= p.min_observations) & well

    b = np.zeros((height * width, 3))
    b[ok] = np.linalg.solve(m[ok], g[ok][:, :, None])[:, :, 0]
    q = np.linalg.norm(b, axis=1)
    ok &= q > 0

    # RMS of I - b.L over the used observations.
    pred = b @ a.T  # (P, K)
    res = (intensity.reshape(n_obs, -1).T - pred) * w.T
    rss = np.sum(res**2, axis=1)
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
