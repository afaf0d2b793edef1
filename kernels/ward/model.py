"""The Ward model (paper Eq. 4) in Taichi and numpy: values, slope derivatives, tables.

The model of one observation (reflectance-normalized intensity, CONVENTIONS.md frame, V = +z):

    I = (rho_L + rho_s exp(-tan^2 d / beta^2) / (4 beta^2 sqrt(cos_i cos_r))) cos_i

for cos_i = n.L > 0 (else 0); the lobe is 0 where n.H <= 0.  H = L + V (unnormalized),
tan^2 d = |H x n|^2 / (H.n)^2, cos_r = n_z; both cosines are clamped to >= MIN_COS inside the
square root.  The ``ti.func`` pieces (``_ward_value``, ``_slope_model``) are inlined into the
search and fit kernels; each has a numpy float64 twin (``_np_value``, ``_np_slope_model``).

Public: :func:`ward_intensity` (numpy), :func:`ward_terms` (Taichi) and
:func:`ward_terms_reference` (numpy) for D, S, tan^2 d; :func:`slope_model_terms` (Taichi) and
:func:`slope_model_reference` (numpy) for the model and its derivatives in slope coordinates.
"""

# No ``from __future__ import annotations``: Taichi reads the kernels' annotations as objects.
import numpy as np
import taichi as ti

from kernels import runtime
from kernels._checks import _as_real_array, _shape_str
from kernels._tifuncs import exp_nonpositive
from kernels.brdf import MIN_COS
from kernels.ward._checks import _check_unit_lights

__all__ = [
    "slope_model_reference",
    "slope_model_terms",
    "ward_intensity",
    "ward_terms",
    "ward_terms_reference",
]


# ----------------------------------------------------------------------------------------------
# Taichi
# ----------------------------------------------------------------------------------------------


@ti.func
def _ward_value(mx, my, mz, ib2, lx, ly, lz):
    """Eq. 4 pieces at the (not necessarily unit) normal m for the unit light L.

    Returns (D, S, tan^2 d): D = max(0, cos_i), S = the lobe times cos_i for rho_s = 1 (0 where
    cos_i <= 0 or m.H <= 0).  The model is I = rho_L D + rho_s S.
    """
    hx, hy, hz = lx, ly, lz + 1.0
    ir = 1.0 / ti.sqrt(mx * mx + my * my + mz * mz)
    ci = (mx * lx + my * ly + mz * lz) * ir
    cr = mz * ir
    mh = mx * hx + my * hy + mz * hz
    lit = ci > 0.0
    lobe = lit & (mh > 0.0)
    # tan^2 d = |H x m|^2 / (H.m)^2: scale free and without the cancellation of |H|^2 - (H.m)^2.
    cx = hy * mz - hz * my
    cy = hz * mx - hx * mz
    cz = hx * my - hy * mx
    imh = 1.0 / ti.select(lobe, mh, 1.0)
    tan2 = (cx * cx + cy * cy + cz * cz) * imh * imh
    spec = (
        exp_nonpositive(-tan2 * ib2)
        * (0.25 * ib2)
        / ti.sqrt(ti.max(ci, MIN_COS) * ti.max(cr, MIN_COS))
    )
    return ti.Vector(
        [ti.select(lit, ci, 0.0), ti.select(lobe, spec * ci, 0.0), ti.select(lobe, tan2, 0.0)]
    )


@ti.func
def _slope_model(p, q, a, rho_s, ib2, lx, ly, lz):
    """I = a D + rho_s S at n = (-p, -q, 1) / sqrt(1 + p^2 + q^2) and its slope derivatives.

    Returns (I, dI/dp, dI/dq, D, S, tan^2 d); dI/da = D, dI/d rho_s = S (0 outside the lobe).
    """
    hx, hy, hz = lx, ly, lz + 1.0
    ir2 = 1.0 / (1.0 + p * p + q * q)
    ir = ti.sqrt(ir2)
    ci = (lz - p * lx - q * ly) * ir
    cr = ir
    mh = hz - p * hx - q * hy
    lit = ci > 0.0
    lobe = lit & (mh > 0.0)
    cx = hy + hz * q  # H x m, m = (-p, -q, 1)
    cy = -hz * p - hx
    cz = hy * p - hx * q
    imh = 1.0 / ti.select(lobe, mh, 1.0)
    tan2 = (cx * cx + cy * cy + cz * cz) * imh * imh
    spec = (
        exp_nonpositive(-tan2 * ib2)
        * (0.25 * ib2)
        / ti.sqrt(ti.max(ci, MIN_COS) * ti.max(cr, MIN_COS))
    )
    dci_p = -(lx + ci * p * ir) * ir
    dci_q = -(ly + ci * q * ir) * ir
    # d tan^2 / dp from dm/dp = (-1, 0, 0): d(H x m)/dp = (0, -Hz, Hy), d(H.m)/dp = -Hx.
    dt_p = 2.0 * imh * imh * (cz * hy - cy * hz) + 2.0 * tan2 * hx * imh
    dt_q = 2.0 * imh * imh * (cx * hz - cz * hx) + 2.0 * tan2 * hy * imh
    # d log(spec): the clamped cosines are constants.
    gi = ti.select(ci > MIN_COS, 0.5 / ti.select(ci > MIN_COS, ci, 1.0), 0.0)
    gr = ti.select(cr > MIN_COS, 0.5 * ir2, 0.0)
    dls_p = -ib2 * dt_p - gi * dci_p + gr * p
    dls_q = -ib2 * dt_q - gi * dci_q + gr * q
    s = spec * ci
    d = ti.select(lit, ci, 0.0)
    i_model = a * d + rho_s * ti.select(lobe, s, 0.0)
    di_p = a * ti.select(lit, dci_p, 0.0) + rho_s * ti.select(lobe, s * dls_p + spec * dci_p, 0.0)
    di_q = a * ti.select(lit, dci_q, 0.0) + rho_s * ti.select(lobe, s * dls_q + spec * dci_q, 0.0)
    return ti.Vector([i_model, di_p, di_q, d, ti.select(lobe, s, 0.0), ti.select(lobe, tan2, 0.0)])


@ti.kernel
def _model_kernel(
    normals: ti.types.ndarray(dtype=ti.f32, ndim=2),
    lights: ti.types.ndarray(dtype=ti.f32, ndim=2),
    ib2: ti.f32,
    out_d: ti.types.ndarray(dtype=ti.f32, ndim=2),
    out_s: ti.types.ndarray(dtype=ti.f32, ndim=2),
    out_t: ti.types.ndarray(dtype=ti.f32, ndim=2),
):
    """D, S, tan^2 d of every (normal, light) pair, (N, K) each (the grid table, the tests)."""
    for u, k in ti.ndrange(normals.shape[0], lights.shape[0]):
        v = _ward_value(
            normals[u, 0],
            normals[u, 1],
            normals[u, 2],
            ib2,
            lights[k, 0],
            lights[k, 1],
            lights[k, 2],
        )
        out_d[u, k] = v[0]
        out_s[u, k] = v[1]
        out_t[u, k] = v[2]


@ti.kernel
def _slope_model_kernel(
    pqa: ti.types.ndarray(dtype=ti.f32, ndim=2),
    lights: ti.types.ndarray(dtype=ti.f32, ndim=2),
    rho_s: ti.f32,
    ib2: ti.f32,
    out: ti.types.ndarray(dtype=ti.f32, ndim=3),
):
    """_slope_model of every (pixel, light) pair: out (P, K, 6)."""
    for u, k in ti.ndrange(pqa.shape[0], lights.shape[0]):
        m = _slope_model(
            pqa[u, 0], pqa[u, 1], pqa[u, 2], rho_s, ib2, lights[k, 0], lights[k, 1], lights[k, 2]
        )
        for c in ti.static(range(6)):
            out[u, k, c] = m[c]


def _model_tables(directions, lights32, beta):
    """(D, S, tan^2) (N, K) float32 from the Taichi model at the given directions (N, 3)."""
    runtime.ensure_initialized()
    d32 = np.ascontiguousarray(directions, dtype=np.float32)
    n, k = d32.shape[0], lights32.shape[0]
    out = [np.empty((n, k), np.float32) for _ in range(3)]
    if n * k:
        _model_kernel(d32, lights32, np.float32(1.0 / (beta * beta)), *out)
    return out


# ----------------------------------------------------------------------------------------------
# numpy twins
# ----------------------------------------------------------------------------------------------


def _np_value(m, lights, ib2):
    """numpy float64 twin of _ward_value: m (..., 3), lights (K, 3) -> D, S, tan^2, (K, ...)."""
    m = np.asarray(m, np.float64)
    L = np.asarray(lights, np.float64)
    H = L + np.array([0.0, 0.0, 1.0])
    ir = 1.0 / np.linalg.norm(m, axis=-1)
    ci = np.einsum("kc,...c->k...", L, m) * ir
    cr = m[..., 2] * ir
    mh = np.einsum("kc,...c->k...", H, m)
    lit = ci > 0
    lobe = lit & (mh > 0)
    cross = np.cross(H.reshape((L.shape[0],) + (1,) * (m.ndim - 1) + (3,)), m)
    mh_safe = np.where(lobe, mh, 1.0)
    tan2 = np.sum(cross**2, axis=-1) / mh_safe**2
    spec = (
        np.exp(-tan2 * ib2)
        * (0.25 * ib2)
        / np.sqrt(np.maximum(ci, MIN_COS) * np.maximum(cr, MIN_COS))
    )
    return np.where(lit, ci, 0.0), np.where(lobe, spec * ci, 0.0), np.where(lobe, tan2, 0.0)


def _np_slope_model(p, q, a, rho_s, ib2, lights):
    """numpy float64 twin of _slope_model: p, q, a (P,) -> I, dI/dp, dI/dq, D, each (K, P)."""
    L = np.asarray(lights, np.float64)
    lx, ly, lz = (L[:, c, None] for c in range(3))
    hx, hy, hz = lx, ly, lz + 1.0
    ir2 = 1.0 / (1.0 + p * p + q * q)
    ir = np.sqrt(ir2)
    ci = (lz - p * lx - q * ly) * ir
    cr = ir
    mh = hz - p * hx - q * hy
    lit = ci > 0
    lobe = lit & (mh > 0)
    cx = hy + hz * q
    cy = -hz * p - hx
    cz = hy * p - hx * q
    imh = 1.0 / np.where(lobe, mh, 1.0)
    tan2 = (cx * cx + cy * cy + cz * cz) * imh * imh
    spec = (
        np.exp(-tan2 * ib2)
        * (0.25 * ib2)
        / np.sqrt(np.maximum(ci, MIN_COS) * np.maximum(cr, MIN_COS))
    )
    dci_p = -(lx + ci * p * ir) * ir
    dci_q = -(ly + ci * q * ir) * ir
    dt_p = 2.0 * imh * imh * (cz * hy - cy * hz) + 2.0 * tan2 * hx * imh
    dt_q = 2.0 * imh * imh * (cx * hz - cz * hx) + 2.0 * tan2 * hy * imh
    gi = np.where(ci > MIN_COS, 0.5 / np.where(ci > MIN_COS, ci, 1.0), 0.0)
    gr = np.where(cr > MIN_COS, 0.5 * ir2, 0.0)
    dls_p = -ib2 * dt_p - gi * dci_p + gr * p
    dls_q = -ib2 * dt_q - gi * dci_q + gr * q
    s = spec * ci
    d = np.where(lit, ci, 0.0)
    i_model = a * d + rho_s * np.where(lobe, s, 0.0)
    di_p = a * np.where(lit, dci_p, 0.0) + rho_s * np.where(lobe, s * dls_p + spec * dci_p, 0.0)
    di_q = a * np.where(lit, dci_q, 0.0) + rho_s * np.where(lobe, s * dls_q + spec * dci_q, 0.0)
    return i_model, di_p, di_q, d


def ward_intensity(normals, lights, rho_L, rho_s, beta) -> np.ndarray:
    """The model I = (rho_L + rho_s lobe) max(0, n.L) of Eq. 4 (numpy, float64).

    Parameters
    ----------
    normals : (..., 3) array_like
        Normals (need not be unit length; only their direction is used).
    lights : (K, 3) array_like
        Unit light directions (surface toward source).
    rho_L : float or (...) array_like
        Diffuse coefficient, global or per normal.
    rho_s, beta : float
        Specular coefficient and lobe width (beta > 0).

    Returns
    -------
    (K, ...) float64
        Reflectance-normalized intensities, as :func:`kernels.brdf.ward_shading` per light.

    Notes
    -----
    tan^2 d = |H x n|^2 / (H.n)^2 with H = L + V, which equals the (|H|^2 - (H.n)^2)/(H.n)^2 of
    kernels.brdf for unit n without its cancellation.
    """
    if not float(beta) > 0:
        raise ValueError(f"beta must be > 0, got {beta}")
    d, s, _ = _np_value(normals, lights, 1.0 / float(beta) ** 2)
    return np.asarray(rho_L, np.float64) * d + float(rho_s) * s


# ----------------------------------------------------------------------------------------------
# Public: the model's terms, Taichi and numpy
# ----------------------------------------------------------------------------------------------


def _check_directions(normals, name="normals") -> np.ndarray:
    a = _as_real_array(normals, name)
    if a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f"{name} must be (N, 3), got {_shape_str(a)}")
    return a


def _check_beta(beta) -> float:
    beta = float(beta)
    if not np.isfinite(beta) or beta <= 0:
        raise ValueError(f"beta must be a finite number > 0, got {beta}")
    return beta


def ward_terms(normals, lights, beta):
    """The model's terms D, S and tan^2 d for every (normal, light) pair, by the Taichi model.

    The functions the search and fit kernels inline (``_ward_value``), launched on their own:
    the grid table of the normal search, and the tests' check against
    :func:`kernels.brdf.ward_shading`.

    Parameters
    ----------
    normals : (N, 3) array_like
        Normals (need not be unit length; only their direction is used).
    lights : (K, 3) array_like
        Unit light directions (surface toward source).
    beta : float
        Lobe width, > 0.

    Returns
    -------
    D, S, tan2 : (N, K) float32 each
        D = max(0, cos_i); S = the lobe times cos_i for rho_s = 1 (0 where cos_i <= 0 or
        n.H <= 0); tan^2 d (0 outside the lobe).  The model is I = rho_L D + rho_s S.

    Raises
    ------
    ValueError
        ``normals`` not (N, 3), ``lights`` not unit (K, 3), ``beta`` not > 0.
    """
    normals = _check_directions(normals)
    lights32 = _check_unit_lights(lights)
    return _model_tables(normals, lights32, _check_beta(beta))


def ward_terms_reference(normals, lights, beta):
    """numpy float64 twin of :func:`ward_terms`, laid out light first.

    Parameters
    ----------
    normals : (..., 3) array_like
        Normals (any length).
    lights : (K, 3) array_like
        Unit light directions.
    beta : float
        Lobe width, > 0.

    Returns
    -------
    D, S, tan2 : (K, ...) float64 each
        As :func:`ward_terms` (transposed: the light axis first).
    """
    return _np_value(normals, lights, 1.0 / _check_beta(beta) ** 2)


def slope_model_terms(p, q, a, rho_s, beta, lights):
    """The model I = a D + rho_s S in slope coordinates and its derivatives, Taichi model.

    At n = (-p, -q, 1) / sqrt(1 + p^2 + q^2) (CONVENTIONS.md slopes), what the normal search's
    LM steps and the profiled fit's Schur reduction evaluate (``_slope_model``), launched on
    its own.  Inputs are rounded to float32 as the kernels get them.

    Parameters
    ----------
    p, q, a : (P,) array_like
        Slopes and the diffuse coefficient of P pixels.
    rho_s, beta : float
        Specular coefficient and lobe width (> 0).
    lights : (K, 3) array_like
        Unit light directions.

    Returns
    -------
    (P, K, 6) float32
        Per pixel and light: I, dI/dp, dI/dq, D, S, tan^2 d (dI/da = D, dI/d rho_s = S; S and
        tan^2 d are 0 outside the lobe).

    Raises
    ------
    ValueError
        p, q, a not 1-D of one length, ``lights`` not unit (K, 3), ``beta`` not > 0.
    """
    pqa = [_as_real_array(x, name) for x, name in ((p, "p"), (q, "q"), (a, "a"))]
    if any(x.ndim != 1 for x in pqa) or len({x.size for x in pqa}) != 1:
        raise ValueError(
            "p, q and a must be 1-D arrays of one length, got shapes "
            f"{_shape_str(p)}, {_shape_str(q)}, {_shape_str(a)}"
        )
    pqa = np.ascontiguousarray(np.stack(pqa, 1), dtype=np.float32)
    lights32 = _check_unit_lights(lights)
    beta = _check_beta(beta)
    runtime.ensure_initialized()
    out = np.empty((pqa.shape[0], lights32.shape[0], 6), np.float32)
    if out.size:
        _slope_model_kernel(
            pqa, lights32, float(np.float32(rho_s)), float(np.float32(1.0 / (beta * beta))), out
        )
    return out


def slope_model_reference(p, q, a, rho_s, beta, lights):
    """numpy float64 twin of :func:`slope_model_terms`: I, dI/dp, dI/dq, D, (K, P) each.

    Parameters as :func:`slope_model_terms` (p, q, a broadcast together); no float32 rounding.
    """
    return _np_slope_model(
        np.asarray(p, np.float64),
        np.asarray(q, np.float64),
        np.asarray(a, np.float64),
        float(rho_s),
        1.0 / _check_beta(beta) ** 2,
        lights,
    )
