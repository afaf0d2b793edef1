"""The Ward normal search (paper Section 3A): per-pixel normals with the BRDF fixed.

:class:`WardSearch` is the prepare/launch object (usable observations, padding and outputs
allocated once; a grid table per BRDF; then launches); :func:`ward_normal_search` is the one-call
version.  The kernel is in :mod:`kernels.ward.search_kernel`, the numpy reference
(:func:`kernels.ward.reference.ward_normal_search_reference`) in :mod:`kernels.ward.reference`.
"""

import math
from dataclasses import dataclass

import numpy as np

from kernels import runtime
from kernels._checks import _check_drop_rule, _check_image_stack, _check_output, _check_pixel_mask
from kernels.parallel import spread_plan
from kernels.ward._checks import (
    _check_brdf,
    _check_lights,
    _check_mode,
    _check_normals,
    _check_observations,
    _check_steps,
)
from kernels.ward.constants import GN_STEPS, GRID_SIZE, MAX_TILT_DEG
from kernels.ward.grid import _grid_directions
from kernels.ward.model import _model_tables
from kernels.ward.observations import _lanes, _pad_columns, _pad_lights, _padded_k, _prepare_obs
from kernels.ward.results import WardNormals
from kernels.ward.search_kernel import _search_kernel

__all__ = ["WardSearch", "ward_normal_search"]

_OUTPUT_LAYOUT = (
    ("normals", (3,), np.float32),
    ("albedo", (), np.float32),
    ("psi", (), np.float32),
)
"""The arrays of a WardNormals the kernel writes (``run(out=...)`` checks them)."""


def _max_slope() -> float:
    return float(np.float32(math.tan(math.radians(MAX_TILT_DEG))))


@dataclass(frozen=True)
class _SearchPlan:
    """Everything the search kernel needs besides the pixels (built once per BRDF)."""

    grid_pq: np.ndarray  # (G, 2) float32 slopes of the grid directions
    tab_a: np.ndarray  # (G, K) float32: I_model (global) or D (per_pixel)
    tab_b: np.ndarray  # (G, K) float32: rho_s S (per_pixel; unused in global)
    lights: np.ndarray  # (K, 3) float32; K, tab_a and tab_b padded to a multiple of _K_BLOCK
    rho_L: float
    rho_s: float
    ib2: float
    per_pixel: bool
    n_steps: int


def _search_plan(directions, lights32, rho_L, rho_s, beta, per_pixel, n_steps) -> _SearchPlan:
    d, s, _ = _model_tables(directions, lights32, beta)
    r32, s32 = np.float32(rho_L), np.float32(rho_s)
    if per_pixel:
        tab_a, tab_b = d, (s32 * s).astype(np.float32)
    else:
        tab_a, tab_b = (r32 * d + s32 * s).astype(np.float32), np.zeros((1, 1), np.float32)
    g32 = directions.astype(np.float32)
    grid_pq = np.ascontiguousarray(-g32[:, :2] / g32[:, 2:3], dtype=np.float32)
    kp = _padded_k(lights32.shape[0])
    return _SearchPlan(
        grid_pq,
        _pad_columns(tab_a, kp),
        _pad_columns(tab_b, kp) if per_pixel else tab_b,
        _pad_lights(lights32),
        float(r32),
        float(s32),
        float(np.float32(1.0 / (beta * beta))),
        per_pixel,
        n_steps,
    )


def _launch_search(
    obs, valid, start, plan: _SearchPlan, out: WardNormals, lanes=None, use_grid=True
) -> None:
    """Run the search kernel into the preallocated ``out`` (normals, albedo, psi).

    obs comes from _prepare_obs (padded), plan from _search_plan.  ``use_grid=False``: LM
    from the start normals only (the fit's profile).
    """
    runtime.ensure_initialized()
    if start.shape[0] * start.shape[1] == 0:
        return
    n_lanes = int(lanes if lanes is not None else _lanes())
    iterations, chunks = spread_plan(start.shape[0] * -(-start.shape[1] // n_lanes))
    _search_kernel(
        obs,
        valid.view(np.uint8),
        start,
        plan.lights,
        plan.grid_pq,
        plan.tab_a,
        plan.tab_b,
        plan.tab_a.shape[0] if use_grid else 0,
        plan.rho_L,
        plan.rho_s,
        plan.ib2,
        plan.n_steps,
        _max_slope(),
        out.normals,
        out.albedo,
        out.psi,
        iterations,
        chunks,
        bool(plan.per_pixel),
        n_lanes,
    )


@dataclass(frozen=True)
class _SearchInputs:
    """A normal search's checked inputs (:func:`_search_inputs`)."""

    per_pixel: bool
    images32: np.ndarray  # (K, H, W) float32
    lights32: np.ndarray  # (K, 3) float32
    start: np.ndarray  # (H, W, 3) float32 start normals
    valid: np.ndarray  # (H, W) bool
    shadow_fraction: float
    saturation: float | None
    directions: np.ndarray  # (G, 3) grid directions
    n_steps: int


def _search_inputs(
    mode, images, lights, init_normals, valid, shadow_fraction, saturation, grid, gn_steps
) -> _SearchInputs:
    """The checks of every normal search's entry point (the search, its reference, the
    alternation): the observations (:func:`_check_observations`), the grid, the LM steps."""
    checked = _check_observations(
        mode,
        images,
        lights,
        init_normals,
        valid,
        shadow_fraction,
        saturation,
        normals_name="init_normals",
    )
    return _SearchInputs(*checked, _grid_directions(grid), _check_steps(gn_steps))


def _empty_normals(height, width, n_used, valid) -> WardNormals:
    return WardNormals(
        normals=np.empty((height, width, 3), np.float32),
        albedo=np.empty((height, width), np.float32),
        psi=np.empty((height, width), np.float32),
        n_used=n_used,
        valid=valid,
    )


def ward_normal_search(
    images,
    lights,
    init_normals,
    valid,
    rho_L,
    rho_s,
    beta,
    *,
    mode="global",
    shadow_fraction=0.1,
    saturation=None,
    grid=GRID_SIZE,
    gn_steps=GN_STEPS,
) -> WardNormals:
    """Per-pixel normal that minimizes psi_p = sum_k (I_k - I_model(n, L_k))^2, BRDF fixed (Taichi).

    The "Ward normal search" of the paper (Section 3A): a coarse grid over the upper hemisphere,
    the start normal as one more candidate, then Levenberg-Marquardt steps in slope coordinates
    (p, q) = (-n_x/n_z, -n_y/n_z) from the best candidate, keeping a step only when it lowers
    psi.

    Parameters
    ----------
    images : (K, H, W) array_like
        Corrected reflectance-normalized intensities, K >= 3.  Non-finite values are ignored.
    lights : (K, 3) array_like
        Unit light directions (surface toward source), CONVENTIONS.md frame.  Any directions.
    init_normals : (H, W, 3) array_like
        Start normals (e.g. the Lambertian step's); used as a candidate where finite with
        n_z > 1e-3 |n|, ignored elsewhere.
    valid : (H, W) array_like of bool
        Pixels to search.
    rho_L : float or None
        Lambertian coefficient (``global`` mode); ignored in ``per_pixel`` mode.
    rho_s, beta : float
        Specular coefficient (>= 0) and lobe width (> 0).
    mode : {"global", "per_pixel"}
        ``per_pixel``: the diffuse coefficient a >= 0 is a per-pixel unknown, solved in closed
        form for every grid candidate and refined jointly with (p, q).
    shadow_fraction, saturation :
        The Lambertian step's drop rule (:func:`kernels.lambertian.lambertian_stereo`):
        observation k is unusable when not finite, I_k <= 0, I_k < shadow_fraction * max_k I_k,
        or I_k >= saturation.
    grid : int or (G, 3) array_like
        Number of Fibonacci directions on the cap tilt <= GRID_MAX_TILT_DEG
        (:func:`hemisphere_grid`), or explicit directions (n_z > 0).  Default GRID_SIZE.
    gn_steps : int
        LM steps after the grid.  Default GN_STEPS.

    Returns
    -------
    WardNormals
        ``normals`` (H, W, 3) f32, ``albedo`` (H, W) f32 (rho_L or the per-pixel a), ``psi``
        (H, W) f32, ``n_used`` (H, W) i32, ``valid`` (H, W) bool.  Invalid pixels are zero.

    Raises
    ------
    ValueError
        Bad shapes (images not (K, H, W) with K >= 3, lights not unit (K, 3), init_normals not
        (H, W, 3), valid not (H, W)), an unknown mode, or an option out of range.

    Notes
    -----
    Usable observations are fixed by the measurement (the drop rule), never by the candidate:
    an observation the candidate predicts in attached shadow (n.L <= 0) but that is lit stays in
    psi with residual I_k.  Dropping it would let psi fall by turning the normal away from the
    light, a degenerate objective.  Shadowed observations (dropped by the rule) add nothing,
    whatever the candidate predicts.

    The grid costs G * K multiply-adds per pixel against a (G, K) table of the model that does
    not depend on the pixel (``global``); in ``per_pixel`` mode the tables are D = max(0, n.L)
    and rho_s S and each candidate's a is max(0, sum w D (I - rho_s S) / sum w D^2).  Slopes
    are kept within tan(MAX_TILT_DEG).  The LM damping starts at 1e-3 (Marquardt, relative to
    diag(J^T J)), x0.2 after a kept step, x10 after a rejected one.  On CPU backends a thread
    takes 32 adjacent pixels of a row, so that LLVM vectorizes every pass across pixels (one
    pixel per thread on GPU backends).  :func:`ward_normal_search_reference` is the same
    search in numpy float64.

    A pixel whose psi has several minima can be left in a wrong one when the grid misses the
    right one's basin: GRID_SIZE = 640 leaves none on the tests' noise-free Ward sphere; a
    narrower lobe needs a finer grid (``grid``).

    References
    ----------
    .. [1] E. Hahn, J. Baldwin, P. Duncan, Applied Optics 46 (2007), Section 3A, Eq. 4-5.
    .. [2] D. B. Goldman et al., "Shape and spatially-varying BRDFs from photometric stereo",
       ICCV 2005.
    """
    inputs = _search_inputs(
        mode, images, lights, init_normals, valid, shadow_fraction, saturation, grid, gn_steps
    )
    rho_L, rho_s, beta = _check_brdf(rho_L, rho_s, beta, inputs.per_pixel)
    search = WardSearch._from_checked(inputs)
    search._set_brdf(rho_L, rho_s, beta)
    return search._launch(inputs.start)


class WardSearch:
    """The Ward normal search prepared on one image stack: prepare once, then launch.

    Construction checks the inputs, applies the drop rule (a Taichi kernel) and lays the usable
    observations out for the search kernel, once, and allocates the outputs.
    :meth:`set_brdf` builds the grid table of a BRDF (a (G, K) table of the model, per BRDF);
    :meth:`run` launches the search kernel from given start normals into the preallocated
    outputs.  Nothing is allocated per launch.  :func:`ward_normal_search` is the one-call
    version; :func:`kernels.ward.ward_photometric_stereo` and the benchmarks use this object.

    Parameters
    ----------
    images : (K, H, W) array_like
        Corrected reflectance-normalized intensities, K >= 3.  Non-finite values are ignored.
    lights : (K, 3) array_like
        Unit light directions (surface toward source), CONVENTIONS.md frame.
    valid : (H, W) array_like of bool
        Pixels to search.
    mode, shadow_fraction, saturation, grid, gn_steps :
        As :func:`ward_normal_search`.

    Attributes
    ----------
    shape : (int, int)
        (H, W).
    mode : str
        ``global`` or ``per_pixel``.
    n_used : (H, W) int32
        Usable observations per pixel (0 outside ``valid``).
    valid : (H, W) bool
        Input ``valid`` and n_used >= MIN_OBSERVATIONS: the pixels the search writes.
    output : WardNormals
        The preallocated result that :meth:`run` fills (unless given ``out``) and returns: the
        next run overwrites it.
    brdf : (float, float, float) or None
        (rho_L, rho_s, beta) of the last :meth:`set_brdf`.

    Raises
    ------
    ValueError
        As :func:`ward_normal_search`, when constructed, in :meth:`set_brdf` (a bad BRDF) or in
        :meth:`run` (bad start normals or output).

    Examples
    --------
    >>> search = WardSearch(images, lights, lam.valid)          # doctest: +SKIP
    >>> result = search.set_brdf(0.22, 0.15, 0.25).run(lam.normals)  # doctest: +SKIP
    >>> result.normals.shape                                     # doctest: +SKIP
    (H, W, 3)
    """

    def __init__(
        self,
        images,
        lights,
        valid,
        *,
        mode="global",
        shadow_fraction=0.1,
        saturation=None,
        grid=GRID_SIZE,
        gn_steps=GN_STEPS,
    ):
        per_pixel = _check_mode(mode)
        images32 = _check_image_stack(images)
        n_obs, height, width = images32.shape
        lights32 = _check_lights(lights, n_obs)
        valid = _check_pixel_mask(valid, height, width, "valid")
        shadow_fraction, saturation = _check_drop_rule(shadow_fraction, saturation)
        directions = _grid_directions(grid)
        n_steps = _check_steps(gn_steps)
        self._setup(
            per_pixel, images32, lights32, valid, shadow_fraction, saturation, directions, n_steps
        )

    @classmethod
    def _from_checked(cls, inputs: _SearchInputs) -> "WardSearch":
        """From inputs already checked (by :func:`_search_inputs`)."""
        self = cls.__new__(cls)
        self._setup(
            inputs.per_pixel,
            inputs.images32,
            inputs.lights32,
            inputs.valid,
            inputs.shadow_fraction,
            inputs.saturation,
            inputs.directions,
            inputs.n_steps,
        )
        return self

    def _setup(
        self, per_pixel, images32, lights32, valid, shadow_fraction, saturation, directions, n_steps
    ):
        runtime.ensure_initialized()
        self._per_pixel = bool(per_pixel)
        self._lights32 = lights32
        self._directions = directions
        self._n_steps = n_steps
        self._obs, self.n_used, self.valid = _prepare_obs(
            images32, valid, shadow_fraction, saturation
        )
        self.shape = (images32.shape[1], images32.shape[2])
        self.mode = "per_pixel" if per_pixel else "global"
        self._output = None
        self.brdf = None
        self._plan = None

    @property
    def output(self) -> WardNormals:
        """The preallocated result :meth:`run` fills by default (allocated on first use)."""
        if self._output is None:
            self._output = self.new_output()
        return self._output

    def new_output(self) -> WardNormals:
        """A freshly allocated result (normals, albedo, psi), for a caller keeping several;
        ``n_used`` and ``valid`` are this search's."""
        return _empty_normals(self.shape[0], self.shape[1], self.n_used, self.valid)

    def set_brdf(self, rho_L, rho_s, beta) -> "WardSearch":
        """Fix the BRDF of the following runs: rho_L (``global`` mode; ignored per pixel),
        rho_s >= 0, beta > 0.  Builds the grid's (G, K) model table.  Returns ``self``."""
        self._set_brdf(*_check_brdf(rho_L, rho_s, beta, self._per_pixel))
        return self

    def _set_brdf(self, rho_L, rho_s, beta):
        self._plan = _search_plan(
            self._directions, self._lights32, rho_L, rho_s, beta, self._per_pixel, self._n_steps
        )
        self.brdf = (rho_L, rho_s, beta)

    def run(self, init_normals, *, use_grid=True, lanes=None, out=None) -> WardNormals:
        """Launch the search from ``init_normals`` (H, W, 3) with the BRDF of :meth:`set_brdf`.

        ``use_grid=False`` skips the grid: LM steps from the start normals only (what the
        alternation's warm searches do).  ``lanes``: pixels per thread (default: CPU_LANES on
        CPU backends, 1 on GPU backends; the tests run both drivers on the CPU).  ``out``: a
        result from :meth:`new_output` to fill instead of :attr:`output`.  Returns the filled
        result (invalid pixels zero).
        """
        if self._plan is None:
            raise RuntimeError("WardSearch.run: call set_brdf(rho_L, rho_s, beta) first")
        start = _check_normals(init_normals, self.shape[0], self.shape[1], "init_normals")
        if lanes is not None and (isinstance(lanes, bool) or int(lanes) != lanes or int(lanes) < 1):
            raise ValueError(f"lanes must be a positive integer or None, got {lanes!r}")
        if out is not None:
            _check_output(out, WardNormals, self.shape, _OUTPUT_LAYOUT)
        if np.may_share_memory(start, (self.output if out is None else out).normals):
            start = start.copy()  # the kernel reads the start while writing the normals
        return self._launch(start, use_grid=bool(use_grid), lanes=lanes, out=out)

    def _launch(self, start, use_grid=True, lanes=None, out=None) -> WardNormals:
        out = self.output if out is None else out
        _launch_search(
            self._obs, self.valid, start, self._plan, out, lanes=lanes, use_grid=use_grid
        )
        return out
