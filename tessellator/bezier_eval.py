"""Points and first derivatives at scattered parameters from a surface's Bezier patches (numba).

:func:`tessellator.evaluate.derivatives` evaluates the B-spline form with numpy
(span search, Cox-de Boor, einsum); the tessellator's inner loops evaluate the
same surface thousands of times per call, so they use its Bezier patches
(:func:`tessellator.knots.bezier_patches`) and one compiled loop instead. Both
give the same values to rounding (the Bezier patches are the B-spline's pieces).
"""

from __future__ import annotations

import math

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


def eval_args(patches: BezierPatches) -> tuple:
    """The patches' arrays as the compiled evaluator takes them: ``(nets, u_intervals,
    v_intervals, u_breaks, v_breaks)`` (callers that evaluate the same patches many
    times keep this tuple)."""
    u_breaks = np.concatenate([patches.u_intervals[:, 0], patches.u_intervals[-1:, 1]])
    v_breaks = np.concatenate([patches.v_intervals[:, 0], patches.v_intervals[-1:, 1]])
    return (
        patches.nets,
        np.ascontiguousarray(patches.u_intervals),
        np.ascontiguousarray(patches.v_intervals),
        u_breaks,
        v_breaks,
    )


def _args(patches: BezierPatches, params: np.ndarray):
    return (*eval_args(patches), np.ascontiguousarray(params, np.float64).reshape(-1, 2))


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
    """
    return patch_normals_many([(patches, params, domain_u, domain_v)])


def patch_normals_many(
    items: list[tuple[BezierPatches, np.ndarray, tuple[float, float], tuple[float, float]]],
) -> np.ndarray:
    """:func:`patch_normals` of several surfaces at once: ``items`` are its arguments
    ``(patches, params (m_i, 2), domain_u, domain_v)``; returns (sum m_i, 3), each
    surface's normals in turn. One compiled call for all (:func:`_normals_kernel`: per
    surface the evaluator's derivatives, :func:`_unit_kernel` and the nudge, the
    operations of one :func:`patch_normals` each: bitwise the same) instead of two or
    three calls a surface (~20 us each, most of patches32's normals)."""
    if not items:
        return np.empty((0, 3))
    f8 = np.float64
    params = [np.reshape(p, (-1, 2)) for _, p, _, _ in items]
    nets = np.concatenate([bp.nets.ravel() for bp, _, _, _ in items], dtype=f8)
    sizes = np.array(
        [(*bp.nets.shape[:4], len(p)) for (bp, _, _, _), p in zip(items, params, strict=True)],
        np.int64,
    )
    spans = np.concatenate(
        [
            x
            for bp, _, du, dv in items
            for x in (bp.u_intervals.ravel(), bp.v_intervals.ravel(), du, dv)
        ],
        dtype=f8,
    )
    return _normals_kernel(nets, sizes, spans, np.concatenate(params, dtype=f8))


@nb.njit(cache=True, nogil=True)
def _normals_kernel(nets, sizes, spans, params):  # pragma: no cover - compiled
    """:func:`patch_normals_many` after the Python layer. Surface k has ``sizes[k] =
    (s_u, s_v, p + 1, q + 1, m)``; its nets are the next ``4 s_u s_v (p + 1) (q + 1)``
    values of ``nets`` (C order), its u then v intervals and its domain ``u0, u1, v0,
    v1`` the next ``2 (s_u + s_v) + 4`` of ``spans``, its parameters the next ``m``
    rows of ``params``. Per surface: :func:`_evaluate` with the arguments
    :func:`eval_args` forms, :func:`_unit_kernel`, and for the degenerate rows the same
    at parameters nudged 1e-7 of the span inwards (still degenerate: 0)."""
    out = np.empty((params.shape[0], 3))
    first = np.int64(1)  # not the literal 1: patch_first_derivatives' specialization
    at_net = at_iv = at_p = 0
    for k in range(sizes.shape[0]):
        s_u, s_v, p1, q1, m = sizes[k, 0], sizes[k, 1], sizes[k, 2], sizes[k, 3], sizes[k, 4]
        size = s_u * s_v * p1 * q1 * 4
        net = nets[at_net : at_net + size].reshape((s_u, s_v, p1, q1, 4))
        u_int = spans[at_iv : at_iv + 2 * s_u].reshape((s_u, 2))
        v_int = spans[at_iv + 2 * s_u : at_iv + 2 * (s_u + s_v)].reshape((s_v, 2))
        domain = spans[at_iv + 2 * (s_u + s_v) : at_iv + 2 * (s_u + s_v) + 4]
        at_net += size
        at_iv += 2 * (s_u + s_v) + 4
        u_breaks = np.empty(s_u + 1)
        u_breaks[:s_u] = u_int[:, 0]
        u_breaks[s_u] = u_int[s_u - 1, 1]
        v_breaks = np.empty(s_v + 1)
        v_breaks[:s_v] = v_int[:, 0]
        v_breaks[s_v] = v_int[s_v - 1, 1]
        here = params[at_p : at_p + m]
        _, du, dv = _evaluate(net, u_int, v_int, u_breaks, v_breaks, here, first)
        n, bad = _unit_kernel(du, dv)
        count = 0
        for i in range(m):
            count += bad[i]
        if count:
            moved = np.empty((count, 2))
            j = 0
            for i in range(m):
                if bad[i]:
                    for axis in range(2):
                        lo, hi = domain[2 * axis], domain[2 * axis + 1]
                        step = 1e-7 * (hi - lo)
                        x = here[i, axis]
                        moved[j, axis] = x + step if x < 0.5 * (lo + hi) else x - step
                    j += 1
            _, du, dv = _evaluate(net, u_int, v_int, u_breaks, v_breaks, moved, first)
            n2, bad2 = _unit_kernel(du, dv)
            j = 0
            for i in range(m):
                if bad[i]:
                    for d in range(3):
                        n[i, d] = 0.0 if bad2[j] else n2[j, d]
                    j += 1
        out[at_p : at_p + m] = n
        at_p += m
    return out


@nb.njit(cache=True, nogil=True)
def _unit_kernel(su, sv):  # pragma: no cover - compiled
    """Unit normals ``su x sv / |su x sv|`` (m, 3) and "degenerate" (m,) bool: ``|su x sv|
    <= 1e-10 (|su|^2 + |sv|^2) + 1e-300`` (those rows are left as the cross product).

    Bitwise numpy's ``np.cross``, ``np.linalg.norm(axis=-1)`` and ``einsum("ij,ij->i")``
    route (the same products, summed in the same order), which cost ~90 us on a hundred
    rows in small passes.
    """
    m = su.shape[0]
    n = np.empty((m, 3))
    degenerate = np.empty(m, np.bool_)
    for i in range(m):
        a0, a1, a2 = su[i, 0], su[i, 1], su[i, 2]
        b0, b1, b2 = sv[i, 0], sv[i, 1], sv[i, 2]
        c0 = a1 * b2 - a2 * b1
        c1 = a2 * b0 - a0 * b2
        c2 = a0 * b1 - a1 * b0
        length = math.sqrt(c0 * c0 + c1 * c1 + c2 * c2)
        scale = (a0 * a0 + a1 * a1 + a2 * a2) + (b0 * b0 + b1 * b1 + b2 * b2)
        bad = length <= 1e-10 * scale + 1e-300
        degenerate[i] = bad
        if bad:
            length = 1.0
        n[i, 0] = c0 / length
        n[i, 1] = c1 / length
        n[i, 2] = c2 / length
    return n, degenerate
