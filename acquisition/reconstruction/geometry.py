"""Light geometry from the scan itself: each azimuth's true φ and the rig's true polar angle θ.

A stage lands a few tenths of a degree off its target and a projector is rarely mounted at
exactly its nominal polar angle; the manifest records the nominal geometry.  The scan holds
the truth:

* **Azimuth.**  On the flat reference plane the projected phase is
  Φ = s · 2π (x cos φ + y sin φ) / p + Φ0 (SCAN_FORMAT.md §6): its gradient points along the
  light's true horizontal direction (s = +1, ``toward_light``; opposite for
  ``away_from_light``) and its length is 2π / p.  :func:`reference_fringe_direction` fits a
  plane to the reference-plane phase of the finest period: first the mean of the wrapped
  neighbour differences (any azimuth error; it needs more than 2 samples per period and, with
  a rippled phase, local slopes that never exceed π per sample), then a least-squares plane
  to the phase
  demodulated by that first estimate (no unwrapping needed; a periodic phase error such as a
  projector-gamma ripple averages out over the field instead of biasing the end points).
* **Polar angle.**  The calibration plate (known height h) gives c = h / Δφ, and
  c = −s p / (2π tan θ) (the geometric constant of :mod:`.calibration`); with p measured on
  the reference plane, θ = atan(−s p / (2π c)) per azimuth, pooled over the azimuths.

* **The object visit's azimuth.**  The stage's repeatability puts the object session a little
  off the reference-plane visit; the per-azimuth heights then carry a tilt across each light
  that the other azimuths do not share (:func:`visit_tilts`, :func:`correct_object_visit`,
  ``LightGeometryConfig.object_visit``): measured, removed from the heights, and given to
  photometric stereo (the object session's images).

Uncertainties: the azimuth's from the scatter of the four quadrants' fits (the formal
least-squares error ignores the correlation of the residuals), the polar angle's from the
scatter over the azimuths.  :class:`LightGeometryConfig` (``ReconstructConfig.light_geometry``)
sets the tolerances beyond which the reconstruction warns that the manifest's geometry is off.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .object_visit import VisitTilts, correct_object_visit, perpendicular_coordinate, visit_tilts

__all__ = [
    "LightGeometryConfig",
    "AzimuthEstimate",
    "LightGeometry",
    "reference_fringe_direction",
    "measure_azimuth",
    "polar_from_constants",
    "light_geometry",
    "VisitTilts",
    "visit_tilts",
    "perpendicular_coordinate",
    "correct_object_visit",
]


@dataclass(frozen=True)
class LightGeometryConfig:
    """Light directions measured from the scan (reference-plane fringes, calibration plate)."""

    measure: bool = True
    """Measure each azimuth's φ (reference-plane fringe direction) and θ (calibration
    constants), record them in result.json with uncertainties."""
    use_measured: bool = True
    """Photometric stereo uses the measured light directions (nominal where unmeasured)."""
    azimuth_tolerance_deg: float = 0.1
    """Warn when a measured azimuth differs from the manifest's by more than this."""
    polar_tolerance_deg: float = 0.2
    """Warn when the measured polar angle differs from the manifest's by more than this."""
    stride: int = 2
    """Use at least every stride-th row and column of the reference phase."""
    max_samples: int = 250_000
    """…and a larger stride where the frame has more pixels than stride² × this (5 Mpx:
    stride 5, 0.2 s per azimuth; the direction is still known to about 0.001°)."""
    object_visit: bool = True
    """Measure each azimuth's object-visit offset from the reference visit (the stage's
    repeatability between the two visits) from the per-azimuth heights' relative tilts
    (:func:`visit_tilts`), remove the tilt from each azimuth's height, and give photometric
    stereo the object visit's azimuths."""
    visit_max_samples: int = 40_000
    """Pixels (at most, about) the object-visit fit uses (its error at 40k pixels and 1 µm of
    height noise: about 0.0002°)."""


@dataclass(frozen=True)
class AzimuthEstimate:
    nominal_deg: float
    measured_deg: float
    uncertainty_deg: float
    period_mm: float
    """The period measured on the reference plane, 2π / |∇Φ|."""
    period_uncertainty_mm: float
    pixels: int
    nominal_period_mm: float = float("nan")
    """The nominal period it was measured on (the manifest's ``period_mm``)."""
    object_offset_deg: float | None = None
    """The object visit's azimuth minus the reference visit's (:func:`visit_tilts`), or None
    where unmeasured."""
    object_offset_uncertainty_deg: float | None = None

    @property
    def object_measured_deg(self) -> float:
        """The object visit's azimuth: the reference visit's plus the measured offset."""
        return (self.measured_deg + (self.object_offset_deg or 0.0)) % 360.0

    @property
    def period_scale(self) -> float:
        """Measured over nominal period (the projector's true magnification on the plane)."""
        return self.period_mm / self.nominal_period_mm

    @property
    def difference_deg(self) -> float:
        return _angle_diff(self.measured_deg, self.nominal_deg)

    def to_json(self) -> dict:
        return {
            "nominal_deg": self.nominal_deg,
            "measured_deg": self.measured_deg,
            "difference_deg": self.difference_deg,
            "uncertainty_deg": self.uncertainty_deg,
            "period_mm": self.period_mm,
            "period_uncertainty_mm": self.period_uncertainty_mm,
            "nominal_period_mm": self.nominal_period_mm,
            "pixels": self.pixels,
            "object_offset_deg": self.object_offset_deg,
            "object_offset_uncertainty_deg": self.object_offset_uncertainty_deg,
            "object_measured_deg": self.object_measured_deg
            if self.object_offset_deg is not None
            else None,
        }


def _angle_diff(a: float, b: float) -> float:
    """a − b in degrees, wrapped to (−180, 180]."""
    return -((b - a + 180.0) % 360.0 - 180.0)


def _wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


def _plane_fit(x, y, z):
    """Least squares z ≈ gx x + gy y + z0 on 1-D samples; returns (gx, gy, z0, rms)."""
    xm, ym, zm = x.mean(), y.mean(), z.mean()
    dx, dy, dz = x - xm, y - ym, z - zm
    dot = lambda a, b: float(np.einsum("i,i", a, b))  # noqa: E731 (BLAS dot threads badly here)
    sxx, syy, sxy = dot(dx, dx), dot(dy, dy), dot(dx, dy)
    sxz, syz = dot(dx, dz), dot(dy, dz)
    det = sxx * syy - sxy * sxy
    gx = (syy * sxz - sxy * syz) / det
    gy = (sxx * syz - sxy * sxz) / det
    res = dz - gx * dx - gy * dy
    return gx, gy, zm - gx * xm - gy * ym, float(np.sqrt(np.mean(res * res)))


def reference_fringe_direction(
    phase,
    period_mm: float,
    pixel_pitch_mm: float,
    phase_increases: str = "toward_light",
    nominal_deg: float = 0.0,
    valid=None,
    stride: int = 1,
) -> AzimuthEstimate:
    """The light's azimuth and the fringe period from a reference-plane phase.

    Parameters
    ----------
    phase : (H, W) array_like
        Wrapped phase of one period on the flat reference plane (NaN where unusable).
    period_mm : float
        The nominal period (a check: the fringes must span more than 2 pixels).
    pixel_pitch_mm : float
        χ.
    phase_increases : {"toward_light", "away_from_light"}
    nominal_deg : float
        The manifest's azimuth (recorded beside the measurement).
    valid : (H, W) bool, optional
        Pixels to use besides the finite ones.
    stride : int
        Use every stride-th row and column.

    Returns
    -------
    AzimuthEstimate

    Raises
    ------
    ValueError
        Too few usable pixels, or fringes finer than 2 pixels.
    """
    phase = np.asarray(phase)
    if phase.ndim != 2:
        raise ValueError(f"phase: expected (H, W), got shape {phase.shape}")
    if period_mm / pixel_pitch_mm <= 2.0 * stride:
        raise ValueError(
            f"period {period_mm} mm spans {period_mm / pixel_pitch_mm:.2f} px: "
            "the fringe direction needs more than 2 samples per period"
        )
    H, W = phase.shape
    phi = phase[::stride, ::stride].astype(np.float64)
    ok = np.isfinite(phi)
    if valid is not None:
        ok &= np.asarray(valid, bool)[::stride, ::stride]
    step = pixel_pitch_mm * stride
    # world x, y of the sampled pixel centres (kernels/CONVENTIONS.md: x = +col, y = −row, centre origin)
    cols = np.arange(0, W, stride, dtype=np.float64)
    rows = np.arange(0, H, stride, dtype=np.float64)
    xs = (cols + 0.5 - W / 2.0) * pixel_pitch_mm
    ys = (H / 2.0 - rows - 0.5) * pixel_pitch_mm
    # 1. mean wrapped neighbour differences: the gradient to a fraction of a percent
    with np.errstate(invalid="ignore"):
        dxp = _wrap(phi[:, 1:] - phi[:, :-1])
        dyp = _wrap(phi[:-1, :] - phi[1:, :])  # +y is up: row r−1 minus row r
    okx, oky = ok[:, 1:] & ok[:, :-1], ok[:-1, :] & ok[1:, :]
    if okx.sum() < 64 or oky.sum() < 64:
        raise ValueError(
            f"reference phase: {int(ok.sum())} usable pixels; too few to measure "
            "the fringe direction"
        )
    # (the mean, not the median: a phase-error ripple skews the differences' distribution,
    # while their mean telescopes to the end-to-end phase change)
    gx0 = float(np.mean(dxp[okx])) / step
    gy0 = float(np.mean(dyp[oky])) / step
    # 2. demodulate by that plane: a residual that varies by well under π; fit a plane to it
    X, Y = np.meshgrid(xs, ys)
    x, y = X[ok], Y[ok]
    psi = _wrap(phi[ok] - (gx0 * x + gy0 * y))
    psi = _wrap(psi - np.angle(np.mean(np.exp(1j * psi))))
    keep = np.ones(psi.size, bool)
    for _ in range(3):  # robust: drop glitches (order errors, a speck on the plane)
        gx1, gy1, z0, rms = _plane_fit(x[keep], y[keep], psi[keep])
        res = psi - (gx1 * x + gy1 * y + z0)
        mad = float(np.median(np.abs(res[keep]))) * 1.4826
        new = np.abs(res) <= max(5.0 * mad, 1e-6)
        if np.array_equal(new, keep):
            break
        keep = new
    gx, gy = gx0 + gx1, gy0 + gy1
    # 3. the same fit on the four quadrants: their scatter is the uncertainty
    quads = []
    xm, ym = np.median(x), np.median(y)
    for sx in (x < xm, x >= xm):
        for sy in (y < ym, y >= ym):
            sel = keep & sx & sy
            if sel.sum() >= 32:
                qx, qy, _, _ = _plane_fit(x[sel], y[sel], psi[sel])
                quads.append((gx0 + qx, gy0 + qy))
    s = 1.0 if phase_increases == "toward_light" else -1.0
    az = math.degrees(math.atan2(s * gy, s * gx))
    g = math.hypot(gx, gy)
    n = int(keep.sum())
    if len(quads) >= 3:
        q = np.array(quads)
        qaz = np.degrees(np.arctan2(s * q[:, 1], s * q[:, 0]))
        qaz = np.array([_angle_diff(a, az) for a in qaz])
        qp = 2 * np.pi / np.hypot(q[:, 0], q[:, 1])
        u_az = float(np.std(qaz, ddof=1) / np.sqrt(len(quads)))
        u_p = float(np.std(qp, ddof=1) / np.sqrt(len(quads)))
    else:
        u_az = u_p = float("nan")
    # formal least-squares errors, a floor under the quadrants' scatter
    spread = math.sqrt(np.var(x[keep]) + np.var(y[keep]))
    formal_g = rms / (spread * math.sqrt(max(n, 1) / 2.0))
    u_az = max(u_az if math.isfinite(u_az) else 0.0, math.degrees(formal_g / g))
    u_p = max(u_p if math.isfinite(u_p) else 0.0, 2 * np.pi / g**2 * formal_g)
    return AzimuthEstimate(
        nominal_deg=float(nominal_deg),
        measured_deg=float(az % 360.0),
        uncertainty_deg=float(u_az),
        period_mm=float(2 * np.pi / g),
        period_uncertainty_mm=float(u_p),
        pixels=n,
        nominal_period_mm=float(period_mm),
    )


MIN_SAMPLES_PER_PERIOD = 5.0
"""The fringe direction is measured on the finest period sampled at least this finely."""


def measure_azimuth(
    phases,
    periods_mm,
    pixel_pitch_mm: float,
    phase_increases: str,
    nominal_deg: float,
    stride: int = 1,
    max_samples: int | None = None,
) -> AzimuthEstimate | None:
    """:func:`reference_fringe_direction` of the finest period with at least
    :data:`MIN_SAMPLES_PER_PERIOD` samples per period (at ``stride``, else at stride 1).
    ``max_samples``: raise the stride until at most about this many pixels are used.

    ``phases``: the reference-plane wrapped phases, one per period of ``periods_mm`` (any
    order).  None when no period is coarse enough or the phase is unusable.
    """
    order = np.argsort(periods_mm)
    stride = max(1, int(stride))
    if max_samples:
        stride = max(stride, int(math.ceil(math.sqrt(np.asarray(phases[0]).size / max_samples))))
    for st in dict.fromkeys((stride, 1)):
        for i in order:
            if periods_mm[i] / (pixel_pitch_mm * st) >= MIN_SAMPLES_PER_PERIOD:
                try:
                    return reference_fringe_direction(
                        phases[i],
                        periods_mm[i],
                        pixel_pitch_mm,
                        phase_increases,
                        nominal_deg,
                        stride=st,
                    )
                except ValueError:
                    return None
    return None


def polar_from_constants(constants, periods_mm, phase_increases: str = "toward_light"):
    """θ from phase-to-height constants c = −s p / (2π tan θ), one per azimuth.

    Returns ``(theta_deg, uncertainty_deg, per_azimuth_deg)``: the mean over the azimuths
    and its standard error (their scatter / √K; NaN for fewer than 2 azimuths).
    """
    s = 1.0 if phase_increases == "toward_light" else -1.0
    c = np.asarray(constants, dtype=np.float64)
    p = np.asarray(periods_mm, dtype=np.float64)
    tan_t = -s * p / (2 * np.pi * c)
    if np.any(~np.isfinite(tan_t)) or np.any(tan_t <= 0):
        raise ValueError(
            f"phase-to-height constants {c.tolist()} do not fit phase_increases "
            f"{phase_increases!r} (their sign gives no polar angle in (0°, 90°))"
        )
    theta = np.degrees(np.arctan(tan_t))
    k = theta.size
    unc = float(np.std(theta, ddof=1) / np.sqrt(k)) if k >= 2 else float("nan")
    return float(theta.mean()), unc, theta.tolist()


@dataclass(frozen=True)
class LightGeometry:
    """The light directions measured from a scan, beside the manifest's."""

    azimuths: tuple[AzimuthEstimate, ...]
    polar_nominal_deg: float
    polar_measured_deg: float | None
    polar_uncertainty_deg: float | None
    polar_per_azimuth_deg: tuple[float, ...] | None
    polar_source: str
    """``calibration plate`` (the scan's), ``calibration file`` (its constants), or ``none``."""
    warnings: tuple[str, ...]

    @property
    def polar_deg(self) -> float:
        """The polar angle to use: measured if there is one, else the nominal."""
        return (
            self.polar_measured_deg
            if self.polar_measured_deg is not None
            else self.polar_nominal_deg
        )

    def light_directions(self) -> np.ndarray:
        """(A, 3) float64 L = (sin θ cos φ, sin θ sin φ, cos θ) with the measured φ, θ.

        φ is the object visit's (:attr:`AzimuthEstimate.object_measured_deg`: the photometric
        images are the object session's), the reference visit's where no offset was measured.
        """
        t = math.radians(self.polar_deg)
        p = np.radians([a.object_measured_deg for a in self.azimuths])
        return np.stack(
            [np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.full_like(p, math.cos(t))], axis=1
        )

    def to_json(self) -> dict:
        return {
            "azimuths": [a.to_json() for a in self.azimuths],
            "polar_angle": {
                "nominal_deg": self.polar_nominal_deg,
                "measured_deg": self.polar_measured_deg,
                "difference_deg": (
                    self.polar_measured_deg - self.polar_nominal_deg
                    if self.polar_measured_deg is not None
                    else None
                ),
                "uncertainty_deg": self.polar_uncertainty_deg,
                "per_azimuth_deg": list(self.polar_per_azimuth_deg)
                if self.polar_per_azimuth_deg is not None
                else None,
                "source": self.polar_source,
            },
            "max_azimuth_difference_deg": max(abs(a.difference_deg) for a in self.azimuths),
            "warnings": list(self.warnings),
        }


def light_geometry(
    azimuths: list[AzimuthEstimate],
    polar_nominal_deg: float,
    calibration,
    calibration_source: str,
    phase_increases: str,
    config: LightGeometryConfig = LightGeometryConfig(),
) -> LightGeometry:
    """Pool the per-azimuth estimates and the calibration constants into a LightGeometry.

    ``calibration``: the :class:`~acquisition.reconstruction.calibration.Calibration` the heights used (the
    scan's plate or a file), or None (θ is then not measured).
    """
    theta = unc = per = None
    source = "none"
    if calibration is not None and len(azimuths):
        try:
            c = [calibration.constant(a.nominal_deg) for a in azimuths]
            # c is of the finest period: its true period, by the measured magnification
            p = [calibration.finest_period_mm * a.period_scale for a in azimuths]
            theta, unc, per = polar_from_constants(c, p, phase_increases)
            per = tuple(per)
            source = "calibration plate" if calibration_source == "scan" else "calibration file"
        except (ValueError, LookupError):
            theta = unc = per = None
    warnings = []
    off = [a for a in azimuths if abs(a.difference_deg) > config.azimuth_tolerance_deg]
    if off:
        worst = max(off, key=lambda a: abs(a.difference_deg))
        warnings.append(
            f"{len(off)} of {len(azimuths)} azimuths differ from the manifest by more than "
            f"{config.azimuth_tolerance_deg:g}° (measured from the reference-plane fringes; "
            f"worst {worst.nominal_deg:g}° → {worst.measured_deg:.3f}° ± "
            f"{worst.uncertainty_deg:.3f}°)"
        )
    if theta is not None and abs(theta - polar_nominal_deg) > config.polar_tolerance_deg:
        warnings.append(
            f"the polar angle measured from the calibration constants, {theta:.3f}° ± "
            f"{unc if unc is not None and math.isfinite(unc) else float('nan'):.3f}°, differs "
            f"from the manifest's {polar_nominal_deg:g}° by more than "
            f"{config.polar_tolerance_deg:g}°"
        )
    return LightGeometry(
        tuple(azimuths), float(polar_nominal_deg), theta, unc, per, source, tuple(warnings)
    )
