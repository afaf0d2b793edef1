"""The camera's optics: its point spread, measured from a slanted edge, and compensated.

A camera lens blurs the image by a point spread function (PSF) of a fraction of a pixel to a
pixel.  Photometric stereo suffers most: where the surface normal changes within a pixel or two
(wedge creases, silhouettes, shadow edges) the blurred images mix facets lit differently, and
the normals there are wrong by degrees (issue 13; README, rig fidelity).  Everything the blur
does is linear in the image, so knowing the PSF it can be undone up to the noise.

Where the PSF comes from (``CorrectionConfig.camera_psf_sigma_px`` and ``_source``):

* **a camera calibration** (the default path): ``reliefscan calibrate-camera`` measures the
  edge-spread function of a frame of a slanted straight edge (ISO 12233 style: a knife edge or
  a printed black/white edge a few degrees off the pixel columns, under the projector's white
  light) and fits the pixel-integrated Gaussian PSF to it (:func:`measure_slanted_edge`).  The
  PSF belongs to the lens, its aperture and focus, so a lab measures it once per rig setup,
  as it does the phase-to-height calibration.
* declared on the command line (``reconstruct --camera-psf SIGMA``);
* **the scan itself**, when its calibration plate carries a printed slanted edge (the
  manifest's ``calibration_object.edge_regions_px``; :mod:`.scan_psf`, on by default when no
  PSF is declared): the mean of the plate's phase-shifted frames is a uniformly lit edge
  frame in every scan.  Without such a print the scan cannot give it: a tablet field holds no
  sharp albedo or silhouette edge, and the reference-plane fringes cannot tell the camera's
  blur from the projector's (on the flat plane both act as convolutions in the same plane, so
  the fringes' modulation over the periods measures only σ_cam² + σ_proj² for Gaussians),
  while photometric stereo needs the camera's alone.

How it is compensated (:func:`restore_photometric`, :class:`FrameRestorer`):

* the photometric images (one per azimuth, after the fringe means are averaged in) are
  restored jointly by a total-variation deconvolution (:func:`kernels.deconvolution.
  tv_deconvolve`) whose weight follows the images' own noise level (:func:`noise_sigma`):
  it restores the creases the linear inverse would trade against noise;
* the fringe frames (object, reference plane, calibration plate) are restored by a linear
  Wiener-type filter before the phase is estimated (default with a PSF; the phase at creases
  and silhouettes, and the fine fringes' modulation on steep flanks); the structured-light
  height is also computed from the frames as captured and kept where both agree within
  ``fringe_restoration_select_k`` combined uncertainties (:func:`select_restored_heights`):
  the blur does not move a locally linear phase, and the filter's noise gain (~3) would
  only add noise there.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from ..errors import ReliefscanError
from ..scan.imageio import write_json_atomic
from .calibration import read_document

CAMERA_CALIBRATION_FORMAT = "reliefscan-camera-calibration"
PHOTOMETRIC_METHODS = ("tv", "wiener", "off")
FRINGE_METHODS = ("off", "wiener")
FRINGE_ROLES = ("fringe", "reference_fringe", "calibration_fringe")
"""Frame roles the fringe restoration applies to (all three, so that their phases stay
comparable)."""


class OpticsError(ReliefscanError):
    """A camera calibration that is missing or malformed, or an edge frame that cannot be
    measured."""


# ----------------------------------------------------------------------------------------------
# The PSF and its calibration file
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class CameraPSF:
    """The camera's point spread: a Gaussian of ``sigma_px`` camera pixels, integrated over
    square pixels (:func:`kernels.deconvolution.gaussian_psf_taps`)."""

    sigma_px: float
    sigma_uncertainty_px: float | None = None
    kind: str = "gaussian"

    def __post_init__(self):
        if self.kind != "gaussian":
            raise ValueError(f"camera PSF kind {self.kind!r}: expected 'gaussian'")
        if not (isinstance(self.sigma_px, (int, float)) and 0.0 <= self.sigma_px <= 5.0):
            raise ValueError(f"camera PSF sigma_px {self.sigma_px!r}: expected 0 <= σ <= 5 px")

    def to_json(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class EdgeMeasurement:
    """What :func:`measure_slanted_edge` found in an edge frame."""

    psf: CameraPSF
    edge_angle_deg: float
    """Angle of the edge from the pixel columns (near-vertical edge) or rows, degrees, in the
    image's [row, col] frame: positive when a near-vertical edge moves to larger columns down
    the rows (a near-horizontal one to larger rows along the columns)."""
    orientation: str
    """``vertical`` or ``horizontal``: which pixel axis the edge runs near."""
    dark_level: float
    bright_level: float
    residual_rms: float
    """RMS residual of the ESF fit relative to the edge contrast."""
    samples: int
    rows_used: int
    mtf50_cycles_per_px: float
    """Frequency at which the fitted model's MTF (lens × pixel aperture) falls to 0.5."""
    esf: dict = field(default_factory=dict, compare=False)
    """The binned edge-spread function (distance px → mean level), for inspection."""

    def to_json(self) -> dict:
        d = asdict(self)
        d["psf"] = self.psf.to_json()
        return d


@dataclass(frozen=True)
class CameraCalibration:
    """A camera PSF measured by ``reliefscan calibrate-camera`` (its JSON file)."""

    psf: CameraPSF
    edge: EdgeMeasurement | None
    source: str = ""
    """The frames it was measured from (files, or the simulated rig spec)."""
    date: str = ""

    def to_json(self) -> dict:
        return {
            "format": CAMERA_CALIBRATION_FORMAT,
            "format_version": 1,
            "psf": self.psf.to_json(),
            "edge": self.edge.to_json() if self.edge is not None else None,
            "source": self.source,
            "date": self.date,
        }

    def save(self, path: str | Path) -> Path:
        return write_json_atomic(Path(path), self.to_json())


def load_camera_calibration(path: str | Path) -> CameraCalibration:
    """Read a ``reliefscan calibrate-camera`` file.

    Raises
    ------
    OpticsError
        Missing file, not JSON, wrong format or a malformed PSF (the message names the field).
    """
    path = Path(path)
    d = read_document(path, "camera calibration", CAMERA_CALIBRATION_FORMAT, OpticsError)
    try:
        p = d["psf"]
        psf = CameraPSF(
            sigma_px=float(p["sigma_px"]),
            kind=str(p.get("kind", "gaussian")),
            sigma_uncertainty_px=(
                float(p["sigma_uncertainty_px"])
                if p.get("sigma_uncertainty_px") is not None
                else None
            ),
        )
    except (KeyError, TypeError, ValueError) as e:
        raise OpticsError(
            f"{path}: psf: malformed ({type(e).__name__}: {e}); expected "
            "{'kind': 'gaussian', 'sigma_px': σ}"
        ) from None
    return CameraCalibration(
        psf=psf, edge=None, source=str(d.get("source", "")), date=str(d.get("date", ""))
    )


def camera_psf_option(text: str) -> tuple[float, str]:
    """``reconstruct --camera-psf`` → (σ px, source): a camera calibration file, or a number
    (a declared Gaussian σ in pixels; 0 = none)."""
    try:
        sigma = float(text)
    except ValueError:
        cal = load_camera_calibration(text)
        return cal.psf.sigma_px, f"camera calibration {text}"
    if not (0.0 <= sigma <= 5.0):
        raise OpticsError(
            f"--camera-psf {text!r}: expected a σ in pixels in [0, 5] or a "
            "camera calibration file (reliefscan calibrate-camera)"
        )
    return sigma, "declared (--camera-psf)"


# ----------------------------------------------------------------------------------------------
# The slanted edge (ISO 12233 style)
# ----------------------------------------------------------------------------------------------

_APERTURE_SUBSAMPLES = 16
"""Quadrature points per side of the pixel aperture in the ESF model."""


def _edge_model(d: np.ndarray, sigma: float, angle_rad: float) -> np.ndarray:
    """ESF of a straight edge at signed distance ``d`` (px, across the edge) through a Gaussian
    lens PSF of σ px and a square pixel aperture: E_s[Φ((d − s)/σ)], s the position of a point of
    the pixel projected onto the edge normal (pixel tilted by the edge angle)."""
    from scipy.special import ndtr

    q = (np.arange(_APERTURE_SUBSAMPLES) + 0.5) / _APERTURE_SUBSAMPLES - 0.5
    s = (q[:, None] * math.cos(angle_rad) - q[None, :] * math.sin(angle_rad)).ravel()
    return ndtr((d[:, None] - s[None, :]) / max(sigma, 1e-6)).mean(axis=1)


def measure_slanted_edge(
    image: np.ndarray,
    *,
    max_distance_px: float = 8.0,
    bin_px: float = 0.25,
    name: str = "edge frame",
) -> EdgeMeasurement:
    """The camera PSF from one linear image of a slanted straight edge.

    Parameters
    ----------
    image : (H, W) float array
        Linear, dark-subtracted intensities; a dark and a bright region separated by a straight
        edge 2–20° off the pixel columns or rows (ISO 12233 recommends about 5°), crossing the
        whole frame (or region of interest).
    max_distance_px : float
        Pixels within this distance of the edge are fitted.
    bin_px : float
        Bin width of the reported ESF (the fit uses every pixel, not the bins).

    Returns
    -------
    EdgeMeasurement
        σ of the pixel-integrated Gaussian PSF whose edge-spread function fits the pixels, with
        its standard error.

    Raises
    ------
    OpticsError
        No edge, too little contrast, an edge too close to a pixel axis (its sub-pixel phases
        would not be sampled) or too steep.

    Notes
    -----
    Method: per row (column, for a near-horizontal edge) the edge position is the centroid of
    the absolute derivative around its maximum; a straight line is fitted to the positions
    (one pass of outlier rejection).  Every pixel's signed distance to that line samples the
    ESF at a sub-pixel position (the slant spreads them over a pixel).  The model
    ``dark + (bright − dark) · ESF(d − d0)``, ESF the edge through the Gaussian and the square
    pixel aperture, is fitted by least squares over (dark, bright, d0, σ).
    """
    from scipy.optimize import least_squares

    img = np.asarray(image, dtype=np.float64)
    if img.ndim != 2 or min(img.shape) < 16:
        raise OpticsError(
            f"{name}: expected an (H, W) image of at least 16 x 16 pixels, got shape {img.shape}"
        )
    if not np.all(np.isfinite(img)):
        raise OpticsError(f"{name}: has non-finite pixels (saturated or unlit?)")
    gx = np.abs(np.diff(img, axis=1)).mean()
    gy = np.abs(np.diff(img, axis=0)).mean()
    orientation = "vertical" if gx >= gy else "horizontal"
    a = img if orientation == "vertical" else img.T  # the edge now runs near the columns
    n_rows, n_cols = a.shape
    lo0, hi0 = np.percentile(a, 5), np.percentile(a, 95)
    contrast = hi0 - lo0
    if not contrast > 10.0 * noise_sigma(a):
        raise OpticsError(
            f"{name}: no edge with enough contrast (5-95 % levels {lo0:.4g} to {hi0:.4g})"
        )
    # edge position per row: centroid of |d/dx| within ±4 px of its maximum
    d = np.abs(np.diff(a, axis=1))
    pos = np.full(n_rows, np.nan)
    for i in range(n_rows):
        j = int(np.argmax(d[i]))
        lo, hi = max(0, j - 4), min(d.shape[1], j + 5)
        w = d[i, lo:hi]
        if w.sum() > 0.3 * contrast:
            pos[i] = float(np.sum(w * (np.arange(lo, hi) + 0.5)) / w.sum())
    rows = np.flatnonzero(np.isfinite(pos))
    if rows.size < 16:
        raise OpticsError(f"{name}: the edge was found in only {rows.size} rows (need 16)")
    for _ in range(2):  # fit, reject rows more than 3 robust σ off, refit
        coef = np.polyfit(rows, pos[rows], 1)
        res = pos[rows] - np.polyval(coef, rows)
        mad = 1.4826 * np.median(np.abs(res - np.median(res))) + 1e-6
        keep = np.abs(res) <= max(3 * mad, 0.05)
        rows = rows[keep]
    slope, icpt = np.polyfit(rows, pos[rows], 1)
    angle = math.atan(slope)
    if abs(math.degrees(angle)) < 1.0 or abs(slope) * rows.size < 2.0:
        raise OpticsError(
            f"{name}: the edge is {math.degrees(angle):.2f}° off the pixel "
            f"{'columns' if orientation == 'vertical' else 'rows'}; slant it by "
            "2-20° (ISO 12233: about 5°) so that its sub-pixel positions are sampled"
        )
    if abs(math.degrees(angle)) > 30.0:
        raise OpticsError(
            f"{name}: the edge is {math.degrees(angle):.1f}° off the pixel axes; expected 2-20°"
        )
    cos_a = math.cos(angle)
    jj = np.arange(n_cols) + 0.5
    dist = (jj[None, :] - np.polyval([slope, icpt], rows)[:, None]) * cos_a  # ⊥ distance
    vals = a[rows]
    sel = np.abs(dist) <= max_distance_px
    dist, vals = dist[sel], vals[sel]
    # the dark side is where the values are low
    flip = np.mean(vals[dist < -2]) > np.mean(vals[dist > 2]) if np.any(dist < -2) else False
    if flip:
        dist = -dist

    def resid(p):
        lo_, hi_, d0, log_s = p
        return lo_ + (hi_ - lo_) * _edge_model(dist - d0, math.exp(log_s), angle) - vals

    start = [
        np.median(vals[dist < -3]) if np.any(dist < -3) else lo0,
        np.median(vals[dist > 3]) if np.any(dist > 3) else hi0,
        0.0,
        math.log(0.7),
    ]
    fit = least_squares(
        resid,
        start,
        x_scale=[contrast, contrast, 0.1, 0.1],
        bounds=([-np.inf, -np.inf, -2.0, math.log(0.02)], [np.inf, np.inf, 2.0, math.log(5.0)]),
    )
    lo_, hi_, d0, log_s = fit.x
    sigma = math.exp(log_s)
    r = fit.fun
    dof = max(1, r.size - 4)
    s2 = float(np.sum(r**2) / dof)
    try:
        cov = np.linalg.inv(fit.jac.T @ fit.jac) * s2
        sigma_err = sigma * math.sqrt(max(cov[3, 3], 0.0))  # d σ = σ d log σ
    except np.linalg.LinAlgError:
        sigma_err = float("nan")
    # binned ESF for the record
    edges = np.arange(-max_distance_px, max_distance_px + bin_px, bin_px)
    idx = np.digitize(dist - d0, edges) - 1
    centres, means = [], []
    for b in range(edges.size - 1):
        m = idx == b
        if m.any():
            centres.append(round(float(edges[b] + bin_px / 2), 4))
            means.append(float(vals[m].mean()))
    mtf50 = _mtf50(sigma)
    return EdgeMeasurement(
        psf=CameraPSF(sigma_px=float(sigma), sigma_uncertainty_px=float(sigma_err)),
        edge_angle_deg=float(math.degrees(angle)),
        orientation=orientation,
        dark_level=float(lo_),
        bright_level=float(hi_),
        residual_rms=float(math.sqrt(np.mean(r**2)) / max(abs(hi_ - lo_), 1e-12)),
        samples=int(vals.size),
        rows_used=int(rows.size),
        mtf50_cycles_per_px=mtf50,
        esf={"distance_px": centres, "level": means},
    )


def _mtf50(sigma_px: float) -> float:
    """Frequency (cycles/px) where exp(−2π²σ²f²)·|sinc f| (lens × pixel aperture) is 0.5."""
    f = np.linspace(0.0, 1.0, 20001)
    mtf = np.exp(-2.0 * (np.pi * sigma_px * f) ** 2) * np.abs(np.sinc(f))
    below = np.flatnonzero(mtf < 0.5)
    return float(f[below[0]]) if below.size else float("nan")


def linear_frame(
    raw: np.ndarray, full_scale: int, gamma: float | None = None, dark: np.ndarray | None = None
) -> np.ndarray:
    """Raw counts → linear, dark-subtracted float64 (stored = linear^(1/γ) when γ is given)."""
    v = np.asarray(raw, dtype=np.float64) / float(full_scale)
    if gamma:
        v = v ** float(gamma)
    if dark is not None:
        v = v - dark
    return v


def calibrate_camera_from_frames(
    edge_raw: np.ndarray,
    dark_raw: list,
    full_scale: int,
    gamma: float | None = None,
    source: str = "",
    name: str = "edge frame",
) -> CameraCalibration:
    """A :class:`CameraCalibration` from a raw edge frame and raw dark frames (averaged)."""
    dark = None
    if dark_raw:
        dark = np.mean([linear_frame(d, full_scale, gamma) for d in dark_raw], axis=0)
        if dark.shape != np.shape(edge_raw):
            raise OpticsError(
                f"dark frames {dark.shape} and the {name} {np.shape(edge_raw)} differ in size"
            )
    sat = np.asarray(edge_raw) >= full_scale
    if sat.mean() > 0.001:
        raise OpticsError(
            f"{name}: {100 * sat.mean():.1f} % of the pixels are saturated; lower the exposure"
        )
    m = measure_slanted_edge(linear_frame(edge_raw, full_scale, gamma, dark), name=name)
    return CameraCalibration(psf=m.psf, edge=m, source=source, date=time.strftime("%Y-%m-%d"))


# ----------------------------------------------------------------------------------------------
# Compensation
# ----------------------------------------------------------------------------------------------

_LAPLACE = np.array([[1.0, -2.0, 1.0], [-2.0, 4.0, -2.0], [1.0, -2.0, 1.0]])


def noise_sigma(images: np.ndarray) -> float:
    """Robust estimate of the white noise σ of an image stack (K, H, W): the median absolute
    response to a 3×3 mask that cancels planes (Immerkær's), / (0.6745 ‖mask‖₂), median over
    the images; non-finite pixels and their neighbours are left out.  Image structure biases it
    upward a little (about +10 % on the simulated tablet's photometric images)."""
    from scipy import ndimage

    stack = np.asarray(images, dtype=np.float64)
    if stack.ndim == 2:
        stack = stack[None]
    out = []
    for img in stack:
        ok = np.isfinite(img)
        r = ndimage.correlate(np.where(ok, img, 0.0), _LAPLACE, mode="reflect")
        ok = ndimage.binary_erosion(ok, np.ones((3, 3), bool), border_value=1)
        if ok.sum() >= 16:
            out.append(float(np.median(np.abs(r[ok]))) / (0.6745 * 6.0))
    if not out:
        raise ValueError("noise_sigma: no finite 3 x 3 neighbourhood in the images")
    return float(np.median(out))


def _psf_taps(config):
    from kernels.deconvolution import gaussian_psf_taps

    return gaussian_psf_taps(config.camera_psf_sigma_px)


def check_config(config) -> None:
    """ValueError naming the CorrectionConfig field that is out of range."""
    problems = []
    if not (0.0 <= float(config.camera_psf_sigma_px) <= 5.0):
        problems.append(
            f"camera_psf_sigma_px {config.camera_psf_sigma_px!r}: expected 0 <= σ <= 5 px"
        )
    if config.photometric_deconvolution not in PHOTOMETRIC_METHODS:
        problems.append(
            f"photometric_deconvolution {config.photometric_deconvolution!r}: "
            f"expected one of {', '.join(PHOTOMETRIC_METHODS)}"
        )
    if config.fringe_deconvolution not in FRINGE_METHODS:
        problems.append(
            f"fringe_deconvolution {config.fringe_deconvolution!r}: expected one "
            f"of {', '.join(FRINGE_METHODS)}"
        )
    if not (float(config.tv_weight) >= 0):
        problems.append(f"tv_weight {config.tv_weight!r}: expected >= 0")
    if not (int(config.tv_iterations) >= 1):
        problems.append(f"tv_iterations {config.tv_iterations!r}: expected >= 1")
    if not (0.0 <= float(config.camera_psf_min_px) <= 5.0):
        problems.append(f"camera_psf_min_px {config.camera_psf_min_px!r}: expected 0 <= σ <= 5 px")
    for name in ("photometric_wiener_regularization", "fringe_wiener_regularization"):
        if not (float(getattr(config, name)) > 0):
            problems.append(f"{name} {getattr(config, name)!r}: expected > 0")
    if problems:
        raise ValueError("CorrectionConfig: " + "; ".join(problems))


class FrameRestorer:
    """The linear restoration of fringe frames inside
    :class:`~acquisition.reconstruction.corrections.Corrector`
    (``CorrectionConfig.fringe_deconvolution = "wiener"``)."""

    def __init__(self, config):
        from kernels.deconvolution import wiener_filter

        self.filter = wiener_filter(_psf_taps(config), config.fringe_wiener_regularization)
        self.roles = frozenset(FRINGE_ROLES)

    @staticmethod
    def from_config(config) -> "FrameRestorer | None":
        check_config(config)
        if config.camera_psf_sigma_px <= 0 or config.fringe_deconvolution == "off":
            return None
        return FrameRestorer(config)

    def applies(self, frames) -> bool:
        return bool(frames) and all(f.role in self.roles for f in frames)

    def restore(self, stack: np.ndarray) -> np.ndarray:
        """(K, H, W) float32 → restored, NaN kept (Taichi kernel on the calling thread)."""
        from kernels.deconvolution import filter_stack

        return filter_stack(stack, self.filter)

    def report(self) -> dict:
        f = self.filter
        return {
            "method": "wiener",
            "roles": sorted(self.roles),
            **f.design,
            "noise_gain": f.noise_gain,
        }


def restoring_fringes(config) -> bool:
    """The Corrector restores fringe frames (so the photometric stage must read its fringe
    means from unrestored frames)."""
    return config.camera_psf_sigma_px > 0 and config.fringe_deconvolution != "off"


def restore_photometric(images: np.ndarray, config) -> tuple[np.ndarray, dict | None]:
    """Deconvolve the photometric images (K, H, W) of one scan by the camera PSF, in place.

    Returns (images, report for result.json), or (images, None) without a camera PSF.
    """
    check_config(config)
    if config.camera_psf_sigma_px <= 0 or config.photometric_deconvolution == "off":
        return images, None
    from kernels.deconvolution import filter_stack, tv_deconvolve, wiener_filter

    taps = _psf_taps(config)
    t = time.perf_counter()
    sigma = noise_sigma(images)
    rep = {"method": config.photometric_deconvolution, "images_noise_sigma": sigma}
    if config.photometric_deconvolution == "tv":
        weight = config.tv_weight * sigma
        images[...] = tv_deconvolve(images, taps, weight, config.tv_iterations)
        rep.update(
            {
                "tv_weight": float(weight),
                "tv_weight_per_noise_sigma": config.tv_weight,
                "iterations": int(config.tv_iterations),
            }
        )
    else:
        filt = wiener_filter(taps, config.photometric_wiener_regularization)
        images[...] = filter_stack(images, filt)
        rep.update({**filt.design, "noise_gain": filt.noise_gain})
    rep["seconds"] = time.perf_counter() - t
    return images, rep


def optics_report(config, restorer: FrameRestorer | None, photometric: dict | None) -> dict:
    """result.json's ``optics`` entry: the PSF used, its source, and what was restored."""
    psf = None
    if config.camera_psf_sigma_px > 0:
        psf = {
            "kind": "gaussian",
            "sigma_px": float(config.camera_psf_sigma_px),
            "pixel_integrated": True,
            "source": config.camera_psf_source or "declared",
        }
    return {
        "camera_psf": psf,
        "photometric_deconvolution": photometric,
        "fringe_deconvolution": restorer.report() if restorer is not None else None,
    }


def select_restored_heights(restored, plain, k: float):
    """Per pixel, the structured-light height from restored fringe frames where it differs
    from the as-captured one by more than ``k`` combined uncertainties, else the as-captured.

    The camera's blur leaves the phase of a fringe whose phase is locally linear unchanged
    (it lowers its modulation only), so where the two agree the restoration has only added
    its noise (its noise gain, ~3 at σ 0.7 px); where they differ (creases, silhouettes,
    albedo edges) the blur moved the phase and the restored height is the better one.  A
    hole of the restored result stays a hole (the as-captured height there is the blur's
    mix of the object and what lies beside it).

    Returns (result, report): ``restored`` with height, uncertainty and agreement count
    combined, and the fraction of valid pixels that kept the restored height.
    """
    from dataclasses import replace

    hr, hp = restored.height, plain.height
    with np.errstate(invalid="ignore"):
        tol = k * np.sqrt(np.square(restored.uncertainty) + np.square(plain.uncertainty))
        keep_plain = np.isfinite(hr) & np.isfinite(hp) & (np.abs(hr - hp) <= tol)
    out = replace(
        restored,
        height=np.where(keep_plain, hp, hr).astype(np.float32),
        uncertainty=np.where(keep_plain, plain.uncertainty, restored.uncertainty).astype(
            np.float32
        ),
        n_agree=np.where(keep_plain, plain.n_agree, restored.n_agree),
    )
    valid = int(np.count_nonzero(np.isfinite(hr)))
    return out, {
        "select_k": float(k),
        "restored_fraction": float(1.0 - np.count_nonzero(keep_plain) / max(1, valid)),
    }
