"""The photometric drop rule in numpy, shared by the Lambertian and Ward references.

Observation k of a pixel is used when it is finite, I_k > 0, I_k >= shadow_fraction * max_k I_k
(the pixel's brightest finite observation, saturated ones included) and, with a saturation
level, I_k < saturation.  Evaluated in float32, as the kernels evaluate it, so that the
references agree with them exactly on which observations count.
"""

import numpy as np


def _drop_rule_reference(images32, shadow_fraction, saturation, mask=None):
    """(intensity, used) for a float32 (K, H, W) stack: intensity with non-finite values set to
    0, and the (K, H, W) bool mask of used observations (False outside the (H, W) ``mask``)."""
    finite = np.isfinite(images32)
    intensity = np.where(finite, images32, np.float32(0))
    brightest = np.maximum(intensity.max(axis=0), np.float32(0))
    threshold = np.float32(shadow_fraction) * brightest
    used = finite & (intensity > 0) & (intensity >= threshold[None])
    if saturation is not None:
        used &= intensity < np.float32(saturation)
    if mask is not None:
        used &= mask[None]
    return intensity, used
