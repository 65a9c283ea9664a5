"""Points and first derivatives at scattered parameters from a surface's Bezier patches (numba).

:func:`tessellator.evaluate.derivatives` evaluates the B-spline form with numpy
(span search, Cox-de Boor, einsum); the tessellator's inner loops evaluate the
same surface thousands of times per call, so they use its Bezier patches
(:func:`tessellator.knots.bezier_patches`) and one compiled loop instead. Both
give the same values to rounding (the Bezier patches are the B-spline's pieces).
"""

from __future__ import annotations

import numba as nb
import numpy as np

from tessellator.knots import BezierPatches


@nb.njit(cache=True, nogil=True, inline="always")
def _bernstein(n, t, out):  # pragma: no cover - compiled
    """Degree-n Bernstein values at t into out[: n + 1] (running products)."""
    a = 1.0
    for i in range(n + 1):
        out[i] = a
        a *= t
    b = 1.0
    c = 1.0
    for i in range(n, -1, -1):
        out[i] *= b
        b *= 1.0 - t
    for i in range(n + 1):  # binomials C(n, i)
        out[i] *= c
        c = c * (n - i) / (i + 1)


@nb.njit(cache=True, nogil=True, inline="always")
def _bernstein_d(n, t, out, dout, low):  # pragma: no cover - compiled
    """Values and derivatives: ``d/dt B_i^n = n (B_{i-1}^{n-1} - B_i^{n-1})``."""
    _bernstein(n, t, out)
    if n == 0:
        dout[0] = 0.0
        return
    _bernstein(n - 1, t, low)
    for i in range(n + 1):
        left = low[i - 1] if i > 0 else 0.0
        right = low[i] if i < n else 0.0
        dout[i] = n * (left - right)


@nb.njit(cache=True, nogil=True)
def _evaluate(nets, u_int, v_int, u_breaks, v_breaks, params, order):  # pragma: no cover
    p = nets.shape[2] - 1
    q = nets.shape[3] - 1
    m = params.shape[0]
    pts = np.empty((m, 3))
    du = np.empty((m, 3))
    dv = np.empty((m, 3))
    bu = np.empty(p + 1)
    dbu = np.empty(p + 1)
    bv = np.empty(q + 1)
    dbv = np.empty(q + 1)
    low_u = np.empty(p + 1)
    low_v = np.empty(q + 1)
    nu = u_breaks.shape[0] - 1
    nv = v_breaks.shape[0] - 1
    for k in range(m):
        u, v = params[k, 0], params[k, 1]
        iu = min(max(np.searchsorted(u_breaks, u, side="right") - 1, 0), nu - 1)
        iv = min(max(np.searchsorted(v_breaks, v, side="right") - 1, 0), nv - 1)
        hu = u_int[iu, 1] - u_int[iu, 0]
        hv = v_int[iv, 1] - v_int[iv, 0]
        s = min(1.0, max(0.0, (u - u_int[iu, 0]) / hu))
        r = min(1.0, max(0.0, (v - v_int[iv, 0]) / hv))
        if order > 0:
            _bernstein_d(p, s, bu, dbu, low_u)
            _bernstein_d(q, r, bv, dbv, low_v)
        else:
            _bernstein(p, s, bu)
            _bernstein(q, r, bv)
        a0 = a1 = a2 = a3 = 0.0
        x0 = x1 = x2 = x3 = 0.0
        y0 = y1 = y2 = y3 = 0.0
        for i in range(p + 1):
            for j in range(q + 1):
                c = bu[i] * bv[j]
                n0 = nets[iu, iv, i, j, 0]
                n1 = nets[iu, iv, i, j, 1]
                n2 = nets[iu, iv, i, j, 2]
                n3 = nets[iu, iv, i, j, 3]
                a0 += c * n0
                a1 += c * n1
                a2 += c * n2
                a3 += c * n3
                if order > 0:
                    cu = dbu[i] * bv[j] / hu
                    cv = bu[i] * dbv[j] / hv
                    x0 += cu * n0
                    x1 += cu * n1
                    x2 += cu * n2
                    x3 += cu * n3
                    y0 += cv * n0
                    y1 += cv * n1
                    y2 += cv * n2
                    y3 += cv * n3
        pts[k, 0] = a0 / a3
        pts[k, 1] = a1 / a3
        pts[k, 2] = a2 / a3
        if order > 0:  # quotient rule: S_u = (A_u - w_u S) / w
            du[k, 0] = (x0 - x3 * pts[k, 0]) / a3
            du[k, 1] = (x1 - x3 * pts[k, 1]) / a3
            du[k, 2] = (x2 - x3 * pts[k, 2]) / a3
            dv[k, 0] = (y0 - y3 * pts[k, 0]) / a3
            dv[k, 1] = (y1 - y3 * pts[k, 1]) / a3
            dv[k, 2] = (y2 - y3 * pts[k, 2]) / a3
    return pts, du, dv


def _args(patches: BezierPatches, params: np.ndarray):
    u_breaks = np.concatenate([patches.u_intervals[:, 0], patches.u_intervals[-1:, 1]])
    v_breaks = np.concatenate([patches.v_intervals[:, 0], patches.v_intervals[-1:, 1]])
    return (
        patches.nets,
        np.ascontiguousarray(patches.u_intervals),
        np.ascontiguousarray(patches.v_intervals),
        u_breaks,
        v_breaks,
        np.ascontiguousarray(params, np.float64).reshape(-1, 2),
    )


def patch_points(patches: BezierPatches, params: np.ndarray) -> np.ndarray:
    """(m, 3) surface points at parameters ``params`` (m, 2)."""
    return _evaluate(*_args(patches, params), 0)[0]


def patch_first_derivatives(
    patches: BezierPatches, params: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points, ``S_u`` and ``S_v`` (each (m, 3)) at parameters ``params`` (m, 2)."""
    return _evaluate(*_args(patches, params), 1)


def patch_normals(
    patches: BezierPatches,
    params: np.ndarray,
    domain_u: tuple[float, float],
    domain_v: tuple[float, float],
) -> np.ndarray:
    """(m, 3) exact unit normals ``S_u x S_v / |S_u x S_v|`` (pole-safe).

    Same rule as :func:`tessellator.evaluate.normals`: where the cross product
    vanishes (a collapsed boundary) the normal is taken at a parameter nudged by
    1e-7 of the span towards the interior; still undefined gives a zero vector.
    One compiled call (:func:`_normals_kernel`): bitwise the previous numpy route
    (np.cross, np.linalg.norm; kept in tests/test_overhead.py) except that the
    degeneracy threshold's scale ``|S_u|^2 + |S_v|^2`` is summed in index order
    (numpy's einsum pairs the terms its own way): an ulp of a threshold 1e-10 of it.
    """
    nets, u_int, v_int, u_breaks, v_breaks, uv = _args(patches, params)
    (u0, u1), (v0, v1) = domain_u, domain_v
    return _normals_kernel(nets, u_int, v_int, u_breaks, v_breaks, uv, u0, u1, v0, v1)


@nb.njit(cache=True, nogil=True)
def _unit_normal(du, dv, out):  # pragma: no cover - compiled
    """``du x dv / |du x dv|`` into ``out`` (3,); returns False (and out unnormalised)
    where ``|du x dv| <= 1e-10 (|du|^2 + |dv|^2) + 1e-300`` (undefined)."""
    # the operations of np.cross and np.linalg.norm (squares summed in index order)
    out[0] = du[1] * dv[2] - du[2] * dv[1]
    out[1] = du[2] * dv[0] - du[0] * dv[2]
    out[2] = du[0] * dv[1] - du[1] * dv[0]
    length = np.sqrt(out[0] * out[0] + out[1] * out[1] + out[2] * out[2])
    scale = du[0] * du[0] + du[1] * du[1] + du[2] * du[2]
    scale += dv[0] * dv[0] + dv[1] * dv[1] + dv[2] * dv[2]
    if length <= 1e-10 * scale + 1e-300:
        return False
    for d in range(3):
        out[d] = out[d] / length
    return True


@nb.njit(cache=True, nogil=True)
def _normals_kernel(
    nets, u_int, v_int, u_breaks, v_breaks, params, u_lo, u_hi, v_lo, v_hi
):  # pragma: no cover - compiled
    """:func:`patch_normals` after the Python layer."""
    m = params.shape[0]
    _, du, dv = _evaluate(nets, u_int, v_int, u_breaks, v_breaks, params, 1)
    out = np.empty((m, 3))
    moved = np.empty((1, 2))
    step_u, step_v = 1e-7 * (u_hi - u_lo), 1e-7 * (v_hi - v_lo)
    mid_u, mid_v = 0.5 * (u_lo + u_hi), 0.5 * (v_lo + v_hi)
    for k in range(m):
        if _unit_normal(du[k], dv[k], out[k]):
            continue
        u, v = params[k, 0], params[k, 1]
        moved[0, 0] = u + step_u if u < mid_u else u - step_u
        moved[0, 1] = v + step_v if v < mid_v else v - step_v
        _, du2, dv2 = _evaluate(nets, u_int, v_int, u_breaks, v_breaks, moved, 1)
        if not _unit_normal(du2[0], dv2[0], out[k]):
            out[k, 0] = out[k, 1] = out[k, 2] = 0.0
    return out
