"""Four-frame phase-shift arithmetic shared by photometry and structured light.

Four frames of one fringe period, shifted by an equal but unknown step α
(Carré's assumption, paper Eq. 6), centred on the mean phase φ:

    I_k = a + b cos(φ + (2k − 5) α / 2),   k = 1 … 4

so that I1 − I4 = 2b sin φ sin(3α/2) and I2 − I3 = 2b sin φ sin(α/2), and
(I1 − I4)/(I2 − I3) = 1 + 2 cos α.  The fringe mean a is the image the
projector would make with a uniform pattern of the same average level: a
photometric observation under the same light direction as the white frame.
"""

import numpy as np


def carre_step(frames: np.ndarray, valid: np.ndarray | None = None) -> float:
    """Global phase step α (radians) of four phase-shifted frames.

    Parameters
    ----------
    frames : (4, H, W) float array
        The four frames in step order (NaN where unusable).
    valid : (H, W) bool, optional
        Pixels to use; default: all finite pixels.

    Returns
    -------
    float
        α in (0, π), from the least-squares fit of (I1 − I4) − (I2 − I3) =
        2 cos α · (I2 − I3) over the pixels (well-modulated pixels dominate
        the fit, which is what makes it robust to noise and shadows).

    Raises
    ------
    ValueError
        Wrong shape, or no modulation to fit.
    """
    f = np.asarray(frames, dtype=np.float64)
    if f.ndim != 3 or f.shape[0] != 4:
        raise ValueError(f"frames must be (4, H, W), got {f.shape}")
    d14 = f[0] - f[3]
    d23 = f[1] - f[2]
    ok = np.isfinite(d14) & np.isfinite(d23)
    if valid is not None:
        ok &= valid
    den = 2.0 * np.sum(d23[ok] ** 2)
    if not ok.any() or den <= 0:
        raise ValueError("no fringe modulation to estimate the phase step from")
    cos_a = float(np.sum((d14[ok] - d23[ok]) * d23[ok]) / den)
    return float(np.arccos(np.clip(cos_a, -0.999, 0.999)))


def fringe_mean_coefficients(step_rad: float) -> tuple[float, float, float]:
    """Weights (w14, w23, variance factor) of the fringe mean for a step α.

    a = w14 (I1 + I4) + w23 (I2 + I3); for α = 90° both weights are 1/4.  The
    variance factor is var(a)/σ² for independent frame noise σ.
    """
    c1, c3 = np.cos(step_rad / 2.0), np.cos(1.5 * step_rad)
    den = 2.0 * (c1 - c3)
    w14, w23 = c1 / den, -c3 / den
    return float(w14), float(w23), float(2.0 * (w14 ** 2 + w23 ** 2))


def fringe_mean(frames: np.ndarray, step_rad: float = np.pi / 2) -> np.ndarray:
    """Per-pixel fringe mean a of four frames with step α (exact for any α in (0, π)).

    Parameters
    ----------
    frames : (4, H, W) float array
    step_rad : float
        The phase step α, e.g. from :func:`carre_step`.

    Returns
    -------
    (H, W) float32
        a = [cos(α/2)(I1 + I4) − cos(3α/2)(I2 + I3)] / (2 (cos(α/2) − cos(3α/2))).
    """
    f = np.asarray(frames, dtype=np.float32)
    if f.ndim != 3 or f.shape[0] != 4:
        raise ValueError(f"frames must be (4, H, W), got {f.shape}")
    w14, w23, _ = fringe_mean_coefficients(step_rad)
    return (w14 * (f[0] + f[3]) + w23 * (f[1] + f[2])).astype(np.float32)
