"""Certified error bound of one flat triangle against the rational patch above it.

What runs by default (``triangle_bounds(..., reparam=True)``, used by
:mod:`tessellator.adaptive`) is the *quadratic reparametrisation* below; the
affine map is its special case ``t = 1/2`` (``reparam=False``).

Setting
-------
A parameter triangle ``T = (x0, x1, x2)`` lies inside one rational Bezier patch
``S = A / w`` of bidegree ``(p, q)`` (``A``: 3 components, ``w``: the weight).
``b = (b0, b1, b2)`` are the barycentric coordinates of ``x`` in T (affine in x,
``b_i >= 0`` on T, ``sum b_i = 1``). The flat triangle is ``F = conv(c0, c1, c2)``
with the mesh vertices ``c_i`` (usually ``S(x_i)``; the theorem does not need it).
Each edge ``(k, l)`` in ``(0, 1), (1, 2), (2, 0)`` gets a number ``t_kl`` in
``[1/4, 3/4]``; the kernel takes the projection of ``S`` at the edge's parameter
midpoint onto the chord ``c_k c_l``, clamped to that interval, but any values in
it will do. The map ``g`` is quadratic Lagrange interpolation on the simplex
that fixes the vertices and sends the midpoint of edge ``(k, l)`` to
``(1 - t_kl) e_k + t_kl e_l``::

    g0 = b0 (2 b0 - 1) + 4 b0 b1 (1 - t01) + 4 b2 b0 t20
    g1 = b1 (2 b1 - 1) + 4 b0 b1 t01       + 4 b1 b2 (1 - t12)
    g2 = b2 (2 b2 - 1) + 4 b1 b2 t12       + 4 b2 b0 (1 - t20)

and the mesh point paired with ``x`` is ``M(x) = sum_i g_i(b(x)) c_i``. With every
``t = 1/2``, ``g = b`` and ``M`` is the affine map L of T onto F.

Theorem
-------
Let ``n = p + q + 2`` (``p + q + 1`` for the affine map) and write, in the
triangular Bernstein basis of degree n on T (``B_l >= 0``, ``sum_l B_l = 1``,
``K = (n + 1)(n + 2) / 2`` functions), ``N = A - w M = sum_l C_l B_l`` and
``w = sum_l W_l B_l``. If every ``W_l > 0``, then

    |S(x) - M(x)| <= max_l |C_l| / W_l =: bound(T)     for every x in T,

and the Hausdorff distance between the surface piece ``S(T)`` and ``F`` is at most
``bound(T)``. If the parameter triangles tile the domain, the two-sided
Hausdorff distance between surface and mesh is at most ``max_T bound(T)``.

Proof
-----
1. *Degrees.* ``b`` and the patch's local coordinates are affine in ``x``, so A
   and w have total degree ``<= p + q`` on T and M (quadratic in b) degree 2:
   ``N`` has degree ``<= p + q + 2 = n`` and w degree ``<= n``. Both are exactly
   polynomials of degree n, hence exactly ``sum C_l B_l`` and ``sum W_l B_l``, and
   the coefficients are the solution of the collocation system at the K lattice
   points ``b = (i, j, k) / n`` (unisolvent for degree n, so the matrix is
   invertible; :func:`lattice`). For the affine map N has degree ``p + q + 1``.
2. *Convex hull.* For x in T, ``w(x) = sum W_l B_l(x) > 0`` and
   ``S - M = N / w = sum_l lambda_l C_l / W_l`` with
   ``lambda_l = W_l B_l / sum_m W_m B_m >= 0``, ``sum lambda_l = 1``: a convex
   combination of the points ``C_l / W_l``, so its length is at most their largest.
3. *M maps T into F.* ``sum g_i = 2 (sum b_i)^2 - 1 = 1``, and, using
   ``b0 = 1 - b1 - b2``, ``g0 = b0 (1 + (2 - 4 t01) b1 + (4 t20 - 2) b2)``. For
   ``t`` in ``[1/4, 3/4]``, ``|2 - 4 t| <= 1``, so ``g0 >= b0 (1 - b1 - b2) = b0^2 >= 0``;
   likewise ``g1 >= b1^2`` and ``g2 >= b2^2``. So ``g(b)`` is a barycentric point and
   ``M(x)`` lies in F. (This is why t is clamped: ``[1/4, 3/4]`` is exactly where
   ``|2 - 4 t| <= 1``; at ``t01 = 0.9``, ``b = (0.05, 0.95, 0)`` gives ``g0 < 0``.)
4. *M maps T onto F.* Every term of ``g_k`` has the factor ``b_k``, so g maps each
   edge of the simplex into itself and fixes the vertices; on an edge,
   ``(1 - s) g + s id`` stays on that edge, so ``g`` restricted to the boundary is
   homotopic to the identity of the boundary, which winds once around every
   interior point y. If some interior y were not in ``g(simplex)``, g would map
   the simplex into the simplex minus y and its boundary loop would be
   null-homotopic there: a contradiction. Boundary points are hit edge by edge
   (intermediate values). So ``M(T) = F``.
5. *Hausdorff.* By 3 every ``S(x)`` has the point ``M(x)`` of F within
   ``bound(T)`` (2); by 4 every point of F is some ``M(x)``, within ``bound(T)``
   of ``S(x)``. The surface and the mesh are the unions of the ``S(T)`` and of the
   F; a point of either union lies in one piece and is within ``bound(T)`` of the
   matching piece. (Neighbouring triangles need not use the same ``t`` on their
   shared edge.) QED.

The bound is local and converges to ``max_T |S - M|`` as T shrinks (Bernstein
coefficients converge to function values at O(h^2)). The quadratic map is
tighter than the affine one because it pairs ``x`` with a flat point near the
projection of ``S(x)`` along each edge, so a non-uniform parametrisation's
tangential offset does not count as error. If some ``W_l <= 0`` (a large
triangle over a strongly varying weight) the bound is infinite and the caller
must refine.

Variants used by the kernel (each keeps the theorem):

* ``L o psi`` instead of L, psi a polynomial map of the reference triangle into
  and onto itself that fixes the corners: the quadratic edge reparametrisation
  (degree ``n = p + q + 2``) and, with ``bubble``, the cubic centroid bubble
  ``27 b0 b1 b2 beta`` on top (``n = p + q + 3``; beta is scaled so that psi's
  cubic Bernstein coefficients stay >= 0, i.e. psi stays inside T). ``N = A - w
  L o psi`` is still a polynomial of degree n, so ``|S - L o psi| <= max_l |C_l| /
  W_l``; psi onto T makes ``L o psi`` onto the flat triangle, which the
  mesh -> surface half of the Hausdorff bound needs (:mod:`tessellator.two_sided`).
* Subdivision (``split_above``): on each of the four midpoint sub-triangles of T
  the same N and w have their own Bernstein coefficients, obtained from T's by
  de Casteljau subdivision (:func:`subdivision`: exact float64 matrices with convex
  rows); the sub-triangles cover T, so the largest of their bounds bounds
  ``sup_T |S - L o psi|``. The hull gap shrinks about 4x.

Floating point: not proven
--------------------------
The theorem is in exact arithmetic. The kernel evaluates A, w and M at the
lattice points in float64, multiplies by the float64 inverse of the collocation
matrix, adds ``rounding * |inverse|_inf * m`` to every ``|C_l|`` (``m``: the
largest ``max_i |A_i| + |w| max_i |M_i|`` over the samples) and subtracts
``ROUNDING * |inverse|_inf * max |w|`` from every ``W_l``, with
``rounding = ROUNDING + (K + 8) u`` (``ROUNDING = 64 * 2.2e-16``; the ``(K + 8) u``
term, u the unit round-off, covers the K-term sums of the inverse multiplication
computed in any order, as the kernel lets the compiler reorder and fuse them);
sub-triangle coefficients (convex combinations of T's) carry T's allowance plus
``(K + 8) u`` of the largest coefficient for their own sums.
That allowance is an engineering margin, not part of
the proof: it assumes every sample is within ``ROUNDING * m`` of its exact value,
which is not shown (``m`` uses computed values, which can be smaller than the
sum of the Bernstein terms when a large patch's control points cancel near T;
the inverse matrix, the lattice points, ``t`` and ``g`` are rounded too). It is
about 1e-14 of the object's size, below every tolerance the tessellator accepts
(``tessellator.api.MIN_RELATIVE_EPS = 1e-6`` of the size); a bound that is
rigorous in floating point would need interval arithmetic. :func:`fan_bounds`
has the same status.
"""

from __future__ import annotations

import math
from functools import lru_cache
from math import factorial

import numba as nb
import numpy as np

from tessellator.knots import BezierPatches

#: unit round-off multiple covering evaluation and collocation rounding per sample
ROUNDING = 64 * np.finfo(float).eps


@lru_cache(maxsize=32)
def lattice(n: int) -> tuple[np.ndarray, np.ndarray, float]:
    """Barycentric lattice of degree n, inverse collocation matrix and its inf-norm.

    Returns ``(bary (K, 3), inverse (K, K), norm)`` with K = (n+1)(n+2)/2; row l
    of ``inverse @ values`` is the coefficient of ``B_l`` (same index order as bary).
    """
    idx = np.array([(i, j, n - i - j) for i in range(n, -1, -1) for j in range(n - i, -1, -1)])
    bary = idx / n
    coef = np.array(
        [factorial(n) / (factorial(a) * factorial(b) * factorial(c)) for a, b, c in idx]
    )
    with np.errstate(invalid="ignore"):
        # 0 ** 0 = 1 as the Bernstein polynomials need
        powers = np.prod(
            np.where(idx[None, :, :] == 0, 1.0, bary[:, None, :] ** idx[None, :, :]), axis=2
        )
    colloc = powers * coef[None, :]
    inverse = np.linalg.inv(colloc)
    return bary, inverse, float(np.abs(inverse).sum(axis=1).max())


@lru_cache(maxsize=32)
def subdivision(n: int) -> np.ndarray:
    """Midpoint-subdivision matrices of the degree-n triangular Bernstein basis.

    Returns (4, K, K): row l of ``subdivision(n)[j]`` holds the weights that turn the
    coefficients on T (index order of :func:`lattice`) into coefficient l on the
    sub-triangle ``_SUBS[j]`` (the blossom at its corners, i.e. de Casteljau
    subdivision). Every weight is a dyadic rational ``k / 2^n`` (the corners'
    barycentric coordinates are 0, 1/2 or 1), so the matrices are computed as
    ``inverse @ basis`` (values of the basis on the sub-triangle's lattice, then the
    collocation inverse) and rounded to the nearest multiple of ``2^-n``: exact as
    long as the float error stays below ``2^-(n+1)``, which is checked (it is below
    1e-9 of that for every degree the tessellator uses). The rows are convex weights.
    """
    bary, inverse, _ = lattice(n)
    idx = np.rint(bary * n).astype(int)
    coef = np.array(
        [factorial(n) / (factorial(a) * factorial(b) * factorial(c)) for a, b, c in idx]
    )
    out = np.empty((4, len(idx), len(idx)))
    grid = float(2**n)
    for j, corners in enumerate(_SUBS):
        points = bary @ corners  # the sub-triangle's lattice in T's barycentrics
        with np.errstate(invalid="ignore"):
            powers = np.prod(
                np.where(idx[None, :, :] == 0, 1.0, points[:, None, :] ** idx[None, :, :]), axis=2
            )
        scaled = (inverse @ (powers * coef[None, :])) * grid
        exact = np.rint(scaled)
        if np.abs(scaled - exact).max() > 0.25 or np.any(exact < 0):
            raise ArithmeticError(f"subdivision: degree {n} is too high for float64")
        out[j] = exact / grid
    if np.any(out.sum(axis=2) != 1.0):
        raise ArithmeticError(f"subdivision: degree {n} rows do not sum to 1")
    return out


def _subdivision_or_none(n: int) -> np.ndarray:
    """:func:`subdivision`, or a (4, 0, 0) placeholder where float64 cannot hold it
    exactly (the kernel then re-collocates on each sub-triangle, as it always may)."""
    try:
        return subdivision(n)
    except ArithmeticError:
        return np.zeros((4, 0, 0))


@nb.njit(cache=True, nogil=True, inline="always")
def _homogeneous(nets, iu, iv, s, r, cu, cv, bu, bv):  # pragma: no cover - compiled
    """A and w of patch (iu, iv) at local (s, r) in [0, 1]^2 (Bernstein sums)."""
    p = bu.shape[0] - 1
    q = bv.shape[0] - 1
    a, b = 1.0, 1.0
    for i in range(p + 1):  # s^i and (1 - s)^(p - i) by running products
        bu[i] = a
        a *= s
    for i in range(p, -1, -1):
        bu[i] *= cu[i] * b
        b *= 1.0 - s
    a, b = 1.0, 1.0
    for j in range(q + 1):
        bv[j] = a
        a *= r
    for j in range(q, -1, -1):
        bv[j] *= cv[j] * b
        b *= 1.0 - r
    hx = hy = hz = hw = 0.0
    for i in range(p + 1):
        for j in range(q + 1):
            c = bu[i] * bv[j]
            hx += c * nets[iu, iv, i, j, 0]
            hy += c * nets[iu, iv, i, j, 1]
            hz += c * nets[iu, iv, i, j, 2]
            hw += c * nets[iu, iv, i, j, 3]
    return hx, hy, hz, hw


_FAST = {"reassoc", "contract", "nsz"}  # reorder sums, fuse multiply-adds: see ROUNDING
_CHUNK = 64  # triangles per parallel task (each task has its own scratch arrays)
_WHOLE = np.eye(3)
#: the four midpoint sub-triangles of the reference triangle (barycentric corners)
_SUBS = np.array(
    [
        [[1, 0, 0], [0.5, 0.5, 0], [0.5, 0, 0.5]],
        [[0.5, 0.5, 0], [0, 1, 0], [0, 0.5, 0.5]],
        [[0.5, 0, 0.5], [0, 0.5, 0.5], [0, 0, 1]],
        [[0.5, 0.5, 0], [0, 0.5, 0.5], [0.5, 0, 0.5]],
    ]
)


@nb.njit(cache=True, nogil=True, fastmath=_FAST)
def _bound_one(
    nets,
    u_int,
    v_int,
    iu,
    iv,
    prm,
    cor,
    bary,
    inverse,
    inv_norm,
    rounding,
    reparam,
    bubble,
    split_above,
    estimate_above,
    subdivision,
    cu,
    cv,
    bu,
    bv,
    values,
    edge_t,
    coef,
    work,
):  # pragma: no cover - compiled
    """The bound of one triangle (see :func:`triangle_bounds`); scratch arrays passed in."""
    u0, du = u_int[iu, 0], u_int[iu, 1] - u_int[iu, 0]
    v0, dv = v_int[iv, 0], v_int[iv, 1] - v_int[iv, 0]
    # reparametrisation psi: where along each edge the surface point over the
    # parameter midpoint projects, clamped to [1/4, 3/4] (keeps psi inside T)
    for e in range(3):
        k, l = e, (e + 1) % 3
        edge_t[e] = 0.5
        if reparam:
            x = 0.5 * (prm[k, 0] + prm[l, 0])
            y = 0.5 * (prm[k, 1] + prm[l, 1])
            s = min(1.0, max(0.0, (x - u0) / du))
            r = min(1.0, max(0.0, (y - v0) / dv))
            hx, hy, hz, hw = _homogeneous(nets, iu, iv, s, r, cu, cv, bu, bv)
            ex = cor[l, 0] - cor[k, 0]
            ey = cor[l, 1] - cor[k, 1]
            ez = cor[l, 2] - cor[k, 2]
            ee = ex * ex + ey * ey + ez * ez
            if ee > 0.0:
                tt = (
                    (hx / hw - cor[k, 0]) * ex
                    + (hy / hw - cor[k, 1]) * ey
                    + (hz / hw - cor[k, 2]) * ez
                ) / ee
                edge_t[e] = min(0.75, max(0.25, tt))
    # cubic centroid bubble 27 b0 b1 b2 beta: psi(centroid) moves to the barycentric
    # coordinates of the surface point over the centroid, projected on the triangle's
    # plane; beta is scaled down until psi's cubic Bernstein coefficients are >= 0
    beta0 = beta1 = beta2 = 0.0
    if bubble:
        x = (prm[0, 0] + prm[1, 0] + prm[2, 0]) / 3.0
        y = (prm[0, 1] + prm[1, 1] + prm[2, 1]) / 3.0
        s = min(1.0, max(0.0, (x - u0) / du))
        r = min(1.0, max(0.0, (y - v0) / dv))
        hx, hy, hz, hw = _homogeneous(nets, iu, iv, s, r, cu, cv, bu, bv)
        e1x, e1y, e1z = cor[1, 0] - cor[0, 0], cor[1, 1] - cor[0, 1], cor[1, 2] - cor[0, 2]
        e2x, e2y, e2z = cor[2, 0] - cor[0, 0], cor[2, 1] - cor[0, 1], cor[2, 2] - cor[0, 2]
        dx, dy, dz = hx / hw - cor[0, 0], hy / hw - cor[0, 1], hz / hw - cor[0, 2]
        a11 = e1x * e1x + e1y * e1y + e1z * e1z
        a12 = e1x * e2x + e1y * e2y + e1z * e2z
        a22 = e2x * e2x + e2y * e2y + e2z * e2z
        r1 = dx * e1x + dy * e1y + dz * e1z
        r2 = dx * e2x + dy * e2y + dz * e2z
        det = a11 * a22 - a12 * a12
        if det > 1e-12 * (a11 * a22 + 1e-300):
            l1 = (r1 * a22 - r2 * a12) / det
            l2 = (r2 * a11 - r1 * a12) / det
            t0, t1, t2 = edge_t[0], edge_t[1], edge_t[2]
            # psi at the centroid without the bubble, and psi's cubic B_111 coefficients
            c0 = -1.0 / 9.0 + 4.0 / 9.0 * (1.0 - t0 + t2)
            c1 = -1.0 / 9.0 + 4.0 / 9.0 * (1.0 - t1 + t0)
            c2 = 1.0 - c0 - c1
            beta0, beta1, beta2 = 1.0 - l1 - l2 - c0, l1 - c1, l2 - c2
            m0 = ((3.0 - 4.0 * t0) + (4.0 * t2 - 1.0)) / 6.0
            m1 = ((4.0 * t0 - 1.0) + (3.0 - 4.0 * t1)) / 6.0
            m2 = ((4.0 * t1 - 1.0) + (3.0 - 4.0 * t2)) / 6.0
            scale = 1.0
            for beta, m in ((beta0, m0), (beta1, m1), (beta2, m2)):
                if m + 4.5 * beta * scale < 0.0:
                    scale = min(scale, m / (-4.5 * beta))
            scale *= 0.999  # stay strictly inside: the check below is exact in reals
            beta0, beta1, beta2 = beta0 * scale, beta1 * scale, -(beta0 + beta1) * scale
    worst, sampled, slack, wslack = _hull(
        nets,
        iu,
        iv,
        u0,
        du,
        v0,
        dv,
        prm,
        cor,
        bary,
        inverse,
        inv_norm,
        rounding,
        cu,
        cv,
        bu,
        bv,
        values,
        edge_t,
        bubble,
        beta0,
        beta1,
        beta2,
        _WHOLE,
        coef,
        work,
    )
    if worst > split_above:
        if worst < np.inf and estimate_above > 0.0:
            # what the split below would give, about: the hull gap over the true error
            # shrinks about 4x; far above the limit, the estimate is returned instead
            # (the piece fails either way; only the size of its correction depends on it)
            guess = sampled + 0.25 * (worst - sampled)
            if guess > estimate_above * split_above:
                return guess
        # tighter: the same function on the four midpoint sub-triangles (the hull gap
        # shrinks 4x); the sub-triangles cover T, so the largest of their bounds holds
        if subdivision.shape[1] == coef.shape[1]:  # from T's coefficients
            return _split_hull(coef, subdivision, slack, wslack)
        worst = 0.0  # no exact matrices at this degree: collocation on each sub-triangle
        for j in range(4):
            worst = max(
                worst,
                _hull(
                    nets,
                    iu,
                    iv,
                    u0,
                    du,
                    v0,
                    dv,
                    prm,
                    cor,
                    bary,
                    inverse,
                    inv_norm,
                    rounding,
                    cu,
                    cv,
                    bu,
                    bv,
                    values,
                    edge_t,
                    bubble,
                    beta0,
                    beta1,
                    beta2,
                    _SUBS[j],
                    coef,
                    work,
                )[0],
            )
    return worst


@nb.njit(cache=True, nogil=True, fastmath=_FAST)
def _hull(
    nets,
    iu,
    iv,
    u0,
    du,
    v0,
    dv,
    prm,
    cor,
    bary,
    inverse,
    inv_norm,
    rounding,
    cu,
    cv,
    bu,
    bv,
    values,
    edge_t,
    bubble,
    beta0,
    beta1,
    beta2,
    sub,
    coef,
    work,
):  # pragma: no cover - compiled
    """``max_l |C_l| / W_l`` of ``N = A - w L o psi`` on the sub-triangle ``sub`` of T,
    ``max_k |N / w|`` at its lattice points (the true error there, a lower bound) and
    the rounding allowances of the coefficients (on ``|C_l|`` and on ``W_l``).

    sub : (3, 3) barycentric coordinates (in T) of the sub-triangle's corners;
    coef : (4, K) scratch, filled with the Bernstein coefficients of N and w;
    work : (p + q + 12, K) scratch. A and w are evaluated at all K lattice points at
    once (basis rows, then one pass per control point over the points: the same sums
    in the same order as :func:`_homogeneous`, laid out so that they vectorise).
    """
    k_count = bary.shape[0]
    p = nets.shape[2] - 1
    q = nets.shape[3] - 1
    ss, rr, lxs, lys, lzs = work[0], work[1], work[2], work[3], work[4]
    hxs, hys, hzs, hws, run = work[5], work[6], work[7], work[8], work[9]
    basis_u = work[10 : 11 + p]
    basis_v = work[11 + p : 12 + p + q]
    for k in range(k_count):
        b0 = bary[k, 0] * sub[0, 0] + bary[k, 1] * sub[1, 0] + bary[k, 2] * sub[2, 0]
        b1 = bary[k, 0] * sub[0, 1] + bary[k, 1] * sub[1, 1] + bary[k, 2] * sub[2, 1]
        b2 = bary[k, 0] * sub[0, 2] + bary[k, 1] * sub[1, 2] + bary[k, 2] * sub[2, 2]
        x = b0 * prm[0, 0] + b1 * prm[1, 0] + b2 * prm[2, 0]
        y = b0 * prm[0, 1] + b1 * prm[1, 1] + b2 * prm[2, 1]
        ss[k] = min(1.0, max(0.0, (x - u0) / du))
        rr[k] = min(1.0, max(0.0, (y - v0) / dv))
        # psi(b): quadratic map of the reference triangle, vertices fixed, edge
        # midpoints sent to (1 - t) e_k + t e_l
        g0 = b0 * (2 * b0 - 1) + 4 * b0 * b1 * (1 - edge_t[0]) + 4 * b2 * b0 * edge_t[2]
        g1 = b1 * (2 * b1 - 1) + 4 * b0 * b1 * edge_t[0] + 4 * b1 * b2 * (1 - edge_t[1])
        g2 = b2 * (2 * b2 - 1) + 4 * b1 * b2 * edge_t[1] + 4 * b2 * b0 * (1 - edge_t[2])
        if bubble:
            cube = 27.0 * b0 * b1 * b2
            g0 += cube * beta0
            g1 += cube * beta1
            g2 += cube * beta2
        lxs[k] = g0 * cor[0, 0] + g1 * cor[1, 0] + g2 * cor[2, 0]
        lys[k] = g0 * cor[0, 1] + g1 * cor[1, 1] + g2 * cor[2, 1]
        lzs[k] = g0 * cor[0, 2] + g1 * cor[1, 2] + g2 * cor[2, 2]
    # Bernstein basis values at every point: s^i by running products, then times
    # C(p, i) (1 - s)^(p - i) from the top (as _homogeneous does per point)
    for basis, t, deg, binom in ((basis_u, ss, p, cu), (basis_v, rr, q, cv)):
        for k in range(k_count):
            basis[0, k] = 1.0
            run[k] = 1.0
        for i in range(1, deg + 1):
            for k in range(k_count):
                basis[i, k] = basis[i - 1, k] * t[k]
        for i in range(deg, -1, -1):
            for k in range(k_count):
                basis[i, k] *= binom[i] * run[k]
                run[k] *= 1.0 - t[k]
    for k in range(k_count):
        hxs[k] = hys[k] = hzs[k] = hws[k] = 0.0
    for i in range(p + 1):
        for j in range(q + 1):
            px = nets[iu, iv, i, j, 0]
            py = nets[iu, iv, i, j, 1]
            pz = nets[iu, iv, i, j, 2]
            pw = nets[iu, iv, i, j, 3]
            for k in range(k_count):
                c = basis_u[i, k] * basis_v[j, k]
                hxs[k] += c * px
                hys[k] += c * py
                hzs[k] += c * pz
                hws[k] += c * pw
    magnitude = 0.0
    wmax = 0.0
    sampled = 0.0
    for k in range(k_count):
        hx, hy, hz, hw = hxs[k], hys[k], hzs[k], hws[k]
        lx, ly, lz = lxs[k], lys[k], lzs[k]
        values[0, k] = hx - hw * lx
        values[1, k] = hy - hw * ly
        values[2, k] = hz - hw * lz
        values[3, k] = hw
        if hw > 0.0:  # the true error at this lattice point (a lower bound of the sup)
            sampled = max(
                sampled,
                np.sqrt(values[0, k] ** 2 + values[1, k] ** 2 + values[2, k] ** 2) / hw,
            )
        m = max(abs(hx), abs(hy), abs(hz)) + abs(hw) * max(abs(lx), abs(ly), abs(lz))
        magnitude = max(magnitude, m)
        wmax = max(wmax, abs(hw))
    slack = rounding * inv_norm * magnitude
    wslack = rounding * inv_norm * wmax
    worst = 0.0
    for l in range(k_count):
        c0 = c1 = c2 = cw = 0.0
        for k in range(k_count):
            a = inverse[l, k]
            c0 += a * values[0, k]
            c1 += a * values[1, k]
            c2 += a * values[2, k]
            cw += a * values[3, k]
        coef[0, l] = c0
        coef[1, l] = c1
        coef[2, l] = c2
        coef[3, l] = cw
        cw -= wslack
        if cw <= 0.0:
            worst = np.inf
        elif worst < np.inf:
            worst = max(worst, (np.sqrt(c0 * c0 + c1 * c1 + c2 * c2) + slack) / cw)
    return worst, sampled, slack, wslack


@nb.njit(cache=True, nogil=True, fastmath=_FAST)
def _split_hull(coef, subdivision, slack, wslack):  # pragma: no cover - compiled
    """``max_l |C_l| / W_l`` over the four midpoint sub-triangles, from T's coefficients.

    coef : (4, K) Bernstein coefficients of N (3 components) and w on T;
    subdivision : (4, K, K) the exact midpoint-subdivision matrices (:func:`subdivision`),
    so ``subdivision[j] @ coef[c]`` are the coefficients on sub-triangle j. Their rows
    are convex weights (de Casteljau), so the coefficients' own error (``slack``,
    ``wslack``) carries over unamplified; the K-term sums add ``(K + 8) u`` of the
    largest coefficient.
    """
    k_count = coef.shape[1]
    cmax = 0.0
    wcmax = 0.0
    for l in range(k_count):
        cmax = max(cmax, np.sqrt(coef[0, l] ** 2 + coef[1, l] ** 2 + coef[2, l] ** 2))
        wcmax = max(wcmax, abs(coef[3, l]))
    sums = (k_count + 8) * 2.220446049250313e-16
    slack = slack + sums * cmax
    wslack = wslack + sums * wcmax
    worst = 0.0
    for j in range(4):
        for l in range(k_count):
            c0 = c1 = c2 = cw = 0.0
            for m in range(k_count):
                a = subdivision[j, l, m]
                c0 += a * coef[0, m]
                c1 += a * coef[1, m]
                c2 += a * coef[2, m]
                cw += a * coef[3, m]
            cw -= wslack
            if cw <= 0.0:
                return np.inf
            worst = max(worst, (np.sqrt(c0 * c0 + c1 * c1 + c2 * c2) + slack) / cw)
    return worst


@nb.njit(cache=True, nogil=True, inline="always")
def _binomials(n):  # pragma: no cover - compiled
    out = np.empty(n + 1)
    for i in range(n + 1):
        out[i] = 1.0
        for j in range(i):
            out[i] = out[i] * (n - j) / (j + 1)
    return out


@nb.njit(cache=True, nogil=True, inline="always")
def _bounds_range(
    out,
    first,
    last,
    nets,
    u_int,
    v_int,
    patch_u,
    patch_v,
    params,
    corners,
    bary,
    inverse,
    inv_norm,
    rounding,
    reparam,
    bubble,
    split_above,
    estimate_above,
    subdivision,
):  # pragma: no cover - compiled
    """``out[t]`` for triangles ``first <= t < last`` (own scratch arrays)."""
    p = nets.shape[2] - 1
    q = nets.shape[3] - 1
    cu = _binomials(p)
    cv = _binomials(q)
    bu = np.empty(p + 1)
    bv = np.empty(q + 1)
    values = np.empty((4, bary.shape[0]))
    coef = np.empty((4, bary.shape[0]))
    edge_t = np.empty(3)
    work = np.empty((p + q + 12, bary.shape[0]))
    for t in range(first, last):
        out[t] = _bound_one(
            nets,
            u_int,
            v_int,
            patch_u[t],
            patch_v[t],
            params[t],
            corners[t],
            bary,
            inverse,
            inv_norm,
            rounding,
            reparam,
            bubble,
            split_above,
            estimate_above,
            subdivision,
            cu,
            cv,
            bu,
            bv,
            values,
            edge_t,
            coef,
            work,
        )


@nb.njit(cache=True, nogil=True, parallel=True)
def _bounds_parallel(
    nets,
    u_int,
    v_int,
    patch_u,
    patch_v,
    params,
    corners,
    bary,
    inverse,
    inv_norm,
    rounding,
    reparam,
    bubble,
    split_above,
    estimate_above,
    subdivision,
):  # pragma: no cover - compiled
    n = params.shape[0]
    out = np.empty(n)
    chunks = (n + _CHUNK - 1) // _CHUNK
    for c in nb.prange(chunks):
        _bounds_range(
            out,
            c * _CHUNK,
            min(n, (c + 1) * _CHUNK),
            nets,
            u_int,
            v_int,
            patch_u,
            patch_v,
            params,
            corners,
            bary,
            inverse,
            inv_norm,
            rounding,
            reparam,
            bubble,
            split_above,
            estimate_above,
            subdivision,
        )
    return out


@nb.njit(cache=True, nogil=True)
def _bounds_serial(
    nets,
    u_int,
    v_int,
    patch_u,
    patch_v,
    params,
    corners,
    bary,
    inverse,
    inv_norm,
    rounding,
    reparam,
    bubble,
    split_above,
    estimate_above,
    subdivision,
):  # pragma: no cover - compiled
    out = np.empty(params.shape[0])
    _bounds_range(
        out,
        0,
        params.shape[0],
        nets,
        u_int,
        v_int,
        patch_u,
        patch_v,
        params,
        corners,
        bary,
        inverse,
        inv_norm,
        rounding,
        reparam,
        bubble,
        split_above,
        estimate_above,
        subdivision,
    )
    return out


#: batches smaller than this run on the calling thread: waking the thread pool costs
#: more than it saves (measured: 80 triangles, 0.65 ms serial against 2.4 ms on 2 threads);
#: on the shared 2-core machine (load ~4) 2 threads lost in wall *and* CPU time up to
#: 8192 triangles (hourglass proofs, median of 21: 1024: 2.6 ms serial / 12 ms on 2
#: threads; 8192: 35 / 40 ms, CPU 23 / 26 ms), so only very large batches go parallel
PARALLEL_MIN = 16384


def triangle_bounds(
    patches: BezierPatches,
    patch_u: np.ndarray,
    patch_v: np.ndarray,
    params: np.ndarray,
    corners: np.ndarray,
    reparam: bool = True,
    bubble: bool = False,
    split_above: float = np.inf,
    estimate_above: float = 0.0,
    threads: int | None = None,
) -> np.ndarray:
    """Certified ``max |S - M|`` over each parameter triangle (see module docstring).

    Parameters
    ----------
    patches : the surface's Bezier patches
    patch_u, patch_v : (T,) int, the patch that contains each triangle
    params : (T, 3, 2) float, parameter corners (u, v) of each triangle
    corners : (T, 3, 3) float, the flat triangle's vertices (usually ``S`` at the corners)
    reparam : use the quadratic edge reparametrisation psi (tighter); False: affine L
    bubble : add the cubic centroid bubble to psi (tighter still where the vertices are
        off the surface: the tangential part of ``S - L o psi`` shrinks in the interior)
    split_above : where the bound exceeds this, bound the same ``S - L o psi`` on the
        four midpoint sub-triangles instead and take the largest (tighter, 4x the work)
    estimate_above : > 0: a triangle whose split bound is *estimated* (sampled error
        plus a quarter of the whole triangle's hull gap) above ``estimate_above *
        split_above`` is not split; its entry is that estimate, not a bound (it is
        only ever > ``split_above``: such a triangle fails a test against
        ``split_above`` either way). 0 (default): every entry is a bound.
    threads : at most this many numba threads (default: numba's setting,
        ``NUMBA_NUM_THREADS``); 1 or a batch under :data:`PARALLEL_MIN` runs serially

    Returns
    -------
    (T,) float, upper bounds by the module's theorem (in exact arithmetic; see its
    note on floating point), inf where the weight test fails; with ``estimate_above``,
    entries above ``estimate_above * split_above`` may be estimates (see above).
    """
    bubble = bool(bubble and reparam)
    n = patches.degree_u + patches.degree_v + (2 if reparam else 1) + (1 if bubble else 0)
    bary, inverse, inv_norm = lattice(n)
    if estimate_above and estimate_above < 1.0:
        raise ValueError(f"estimate_above: must be 0 or >= 1, got {estimate_above}")
    # per-sample rounding plus the reordered K-term sums (module docstring)
    rounding = ROUNDING + (bary.shape[0] + 8) * np.finfo(float).eps
    args = (
        np.ascontiguousarray(patches.nets),
        np.ascontiguousarray(patches.u_intervals),
        np.ascontiguousarray(patches.v_intervals),
        np.ascontiguousarray(patch_u, np.int64),
        np.ascontiguousarray(patch_v, np.int64),
        np.ascontiguousarray(params, np.float64),
        np.ascontiguousarray(corners, np.float64),
        bary,
        inverse,
        inv_norm,
        rounding,
        reparam,
        bubble,
        float(split_above),
        float(estimate_above),
        _subdivision_or_none(n),
    )
    limit = nb.config.NUMBA_NUM_THREADS
    if threads is not None:
        limit = min(threads, limit)
    if limit <= 1 or len(params) < PARALLEL_MIN:
        return _bounds_serial(*args)
    previous = nb.get_num_threads()
    nb.set_num_threads(limit)
    try:
        return _bounds_parallel(*args)
    finally:
        nb.set_num_threads(previous)


def fan_bounds(
    patches: BezierPatches,
    patch_u: np.ndarray,
    patch_v: np.ndarray,
    cells: np.ndarray,
    pole: np.ndarray,
    rim: np.ndarray,
    pole_low: np.ndarray,
    reparam: bool = True,
    split_above: float = np.inf,
    return_reparam: bool = False,
) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """Certified error of pole-fan triangles, one parameter *rectangle* each.

    Setting. Next to a collapsed row (a pole P) the parameter cell
    ``[u_a, u_b] x [v_j, v_j+1]``, in local coordinates ``(a, b)`` in ``[0, 1]^2``
    (a along u, b along v), lies in one rational patch ``S = A / w`` of bidegree
    ``(p, q)`` and is paired with the flat fan triangle ``F = (P, B_j, B_j+1)`` by
    ``M = L o phi``, where L is the collapsed bilinear map with corners
    ``L(0, 0), L(0, 1), L(1, 0), L(1, 1)`` = (P, P, B_j, B_j+1) if the pole row is at
    ``a = 0`` (``pole_low``), else (B_j, B_j+1, P, P), and ``phi(a, b) = (sigma(a),
    tau(b))`` with quadratics ``sigma(a) = 2 c_s a (1 - a) + a^2`` and
    ``tau(b) = 2 c_t b (1 - b) + b^2`` (Bernstein coefficients ``(0, c, 1)``), where
    ``c_s, c_t`` are *any* numbers in ``[0, 1]``. The kernel picks
    ``tau(1/2) = 1/4 + c_t / 2`` as the projection of S over the rim edge's middle
    (``a`` at the rim, ``b = 1/2``) onto the chord ``B_j B_j+1`` and ``sigma(1/2)``
    from the projection of ``S(1/2, 1/2)`` onto the radial line from P towards
    ``L(rim, tau(1/2))``, both clamped to ``[1/4, 3/4]`` (i.e. ``c`` in ``[0, 1]``).
    ``reparam=False`` is ``c_s = c_t = 1/2``, ``phi = id`` (the plain bilinear L).

    Theorem. Write ``N = A - w M`` and w in the tensor Bernstein basis of degree
    ``(p + 2, q + 2)`` on the cell (``(p + 1, q + 1)`` without reparam):
    ``N = sum N_ij B_ij``, ``w = sum W_ij B_ij``. If every ``W_ij > 0`` then

        |S(x) - M(x)| <= max_ij |N_ij| / W_ij =: bound      for every x in the cell,

    ``M`` maps the cell into *and onto* F, so the Hausdorff distance between the
    surface piece over the cell and F is at most ``bound``; with the triangle
    proofs (:mod:`tessellator.certify`) the cells tile the domain, so the two-sided
    Hausdorff bound of the mesh is the largest piece bound.

    Proof. (1) Degrees: A, w have degree ``(p, q)`` in ``(a, b)`` (the cell is an
    affine image of a sub-rectangle of the patch; its net is the patch net
    restricted by blossoming); ``L o phi`` has degree ``(2, 2)`` (L bilinear, sigma
    and tau quadratic), so N has degree ``(p + 2, q + 2)`` and its coefficients are
    exactly the Bernstein product/elevation sums the kernel forms. (2) Convex hull:
    ``S - M = N / w = sum lambda_ij N_ij / W_ij`` with ``lambda_ij = W_ij B_ij / w
    >= 0`` summing to 1. (3) Into: sigma's Bernstein coefficients ``0, c_s, 1`` lie
    in ``[0, 1]``, so ``sigma([0, 1])`` is in ``[0, 1]``, same for tau; so phi maps
    the square into itself and L (corner weights ``(1 - s)(1 - t), ...`` >= 0, summing
    to 1, on two coincident corners P) maps the square into ``conv(P, B_j, B_j+1) =
    F``. (This is why c is clamped: at ``c_t = 1.4``, ``tau(0.9) > 1`` and
    ``M`` leaves F past ``B_j+1``.) (4) Onto: sigma and tau are continuous with
    ``sigma(0) = 0, sigma(1) = 1`` (same for tau), so by intermediate values each maps
    ``[0, 1]`` onto ``[0, 1]`` and phi maps the square onto the square; L maps the
    square onto F (the segment ``s -> (1 - s) P + s Q`` sweeps every point of F, for
    ``Q = (1 - t) B_j + t B_j+1`` running over the rim edge). (5) Hausdorff: by (3)
    every ``S(x)`` has ``M(x)`` in F within ``bound``; by (4) every point of F is some
    ``M(x)`` within ``bound`` of ``S(x)``. QED. Neighbouring cells need not agree on
    their shared edge's tau: each piece's own pairing suffices.

    Why phi: the bilinear L pairs ``S(a, b)`` with the flat point at the *same*
    parameter fractions, so a non-uniform speed along the meridian (a) or the rim (b)
    counts as error although the flat point closest to ``S`` is elsewhere in F;
    ``sigma, tau`` move the pairing to the projection at the cell's middle. The
    bound is O(h^2) and so is its hull gap: on random pole cells of the sphere,
    bullet and hourglass (tests/test_certify_fan.py) it stays about 4/3 of the
    sampled ``sup |S - M|`` as cells shrink, and the 2x2 split below brings it to
    1.00-1.02 of it; it is at most the bilinear bound on every cell measured
    (median ratio 0.93-0.97 on the sphere and bullet, 0.04-0.44 on the hourglass,
    whose meridian speed vanishes at the poles).
    (An affine map would send half of every pole cell onto a segment, whose
    parametric distance is about half the rim chord however fine the mesh.)

    Subdivision (``split_above``): where the bound exceeds it, the same ``N`` and
    ``w`` are restricted (de Casteljau, convex combinations) to the four half-by-half
    sub-cells, which cover the cell: the largest sub-cell bound bounds ``sup |S - M|``
    too, and M is unchanged (same into/onto).

    Floating point (not proven, as for triangles): ``rounding = 4 * ROUNDING`` times
    ``max |A| + max |G| max |w|`` (G: the Bernstein coefficients of ``L o phi``) is
    added to every ``|N_ij|`` and ``rounding * max |w|`` subtracted from every
    ``W_ij``; sub-cell coefficients add another ``rounding * max |N|`` (their de
    Casteljau sums are convex, ``<= 2 (p + q + 4) u`` relative error).

    Parameters
    ----------
    cells : (F, 2, 2) float, ``[[u_a, u_b], [v_j, v_j1]]`` per cell
    pole : (F, 3) float, P; rim : (F, 2, 3) float, (B_j, B_j+1)
    pole_low : (F,) bool, True if the pole row is at ``u_a``
    reparam : use ``phi`` (default); False: the bilinear L
    split_above : bound the four sub-cells instead where the bound exceeds this
    return_reparam : also return ``(F, 2)`` float ``(c_s, c_t)`` (for tests)

    Returns
    -------
    (F,) float bounds (inf where a weight coefficient is not positive), and with
    ``return_reparam`` the ``(c_s, c_t)`` used.
    """
    count = cells.shape[0]
    u0, u1 = patches.u_intervals[patch_u, 0], patches.u_intervals[patch_u, 1]
    v0, v1 = patches.v_intervals[patch_v, 0], patches.v_intervals[patch_v, 1]
    su = (cells[:, 0] - u0[:, None]) / (u1 - u0)[:, None]
    sv = (cells[:, 1] - v0[:, None]) / (v1 - v0)[:, None]
    # bilinear L in Bernstein form: coefficient [i, j] is the corner (s = i, t = j)
    lo = np.where(pole_low[:, None, None], pole[:, None, :], rim)  # row at s = 0
    hi = np.where(pole_low[:, None, None], rim, pole[:, None, :])  # row at s = 1
    reparams = np.full((count, 2), 0.5)
    out = (
        np.empty(0)
        if count == 0
        else _fan_kernel(
            np.ascontiguousarray(patches.nets),
            np.ascontiguousarray(patch_u, np.int64),
            np.ascontiguousarray(patch_v, np.int64),
            np.ascontiguousarray(np.clip(su, 0, 1)),
            np.ascontiguousarray(np.clip(sv, 0, 1)),
            np.ascontiguousarray(lo, np.float64),
            np.ascontiguousarray(hi, np.float64),
            np.ascontiguousarray(pole_low, np.bool_),
            ROUNDING * 4,
            bool(reparam),
            float(split_above),
            reparams,
        )
    )
    return (out, reparams) if return_reparam else out


@nb.njit(cache=True, nogil=True)
def _restrict_1d(c, a, b, out, work):  # pragma: no cover - compiled
    """Degree-m Bernstein coefficients ``c`` (m + 1,) on [0, 1] restricted to [a, b]:
    ``out[i]`` = the blossom ``P(a^(m - i), b^i)`` (de Casteljau)."""
    m = c.shape[0] - 1
    for i in range(m + 1):
        for k in range(m + 1):
            work[k] = c[k]
        for r in range(1, m + 1):
            t = a if r <= m - i else b
            for k in range(m + 1 - r):
                work[k] = (1.0 - t) * work[k] + t * work[k + 1]
        out[i] = work[0]


@nb.njit(cache=True, nogil=True)
def _restrict_2d(net, a0, a1, b0, b1, out, col_in, col_out, work):  # pragma: no cover
    """Tensor net (m + 1, n + 1, d) restricted to ``[a0, a1] x [b0, b1]`` into out."""
    m, n, dims = net.shape[0] - 1, net.shape[1] - 1, net.shape[2]
    for j in range(n + 1):  # along the first index
        for d in range(dims):
            for i in range(m + 1):
                col_in[i] = net[i, j, d]
            _restrict_1d(col_in[: m + 1], a0, a1, col_out[: m + 1], work[: m + 1])
            for i in range(m + 1):
                out[i, j, d] = col_out[i]
    for i in range(m + 1):  # then along the second
        for d in range(dims):
            for j in range(n + 1):
                col_in[j] = out[i, j, d]
            _restrict_1d(col_in[: n + 1], b0, b1, col_out[: n + 1], work[: n + 1])
            for j in range(n + 1):
                out[i, j, d] = col_out[j]


@nb.njit(cache=True, nogil=True)
def _net_point(net, a, b, col_in, col_out, work):  # pragma: no cover - compiled
    """S = A / w of a tensor net (m + 1, n + 1, 4) at local (a, b) (de Casteljau)."""
    m, n = net.shape[0] - 1, net.shape[1] - 1
    h = np.zeros(4)
    for d in range(4):
        for j in range(n + 1):
            for i in range(m + 1):
                col_in[i] = net[i, j, d]
            _restrict_1d(col_in[: m + 1], a, a, col_out[: m + 1], work[: m + 1])
            work[m + 1 + j] = col_out[0]
        for j in range(n + 1):
            col_in[j] = work[m + 1 + j]
        _restrict_1d(col_in[: n + 1], b, b, col_out[: n + 1], work[: n + 1])
        h[d] = col_out[0]
    return h[0] / h[3], h[1] / h[3], h[2] / h[3]


@nb.njit(cache=True, nogil=True)
def _hull_ratio(coef, slack, wslack):  # pragma: no cover - compiled
    """max |N_ij| / W_ij of a tensor net (.., .., 4) = (N, W), with the allowances."""
    worst = 0.0
    for i in range(coef.shape[0]):
        for j in range(coef.shape[1]):
            ww = coef[i, j, 3] - wslack
            if ww <= 0.0:
                return np.inf
            n0, n1, n2 = coef[i, j, 0], coef[i, j, 1], coef[i, j, 2]
            worst = max(worst, (math.sqrt(n0 * n0 + n1 * n1 + n2 * n2) + slack) / ww)
    return worst


@nb.njit(cache=True, nogil=True)
def _fan_kernel(
    nets, patch_u, patch_v, su, sv, lo, hi, pole_low, rounding, reparam, split_above, reparams
):  # pragma: no cover - compiled
    """:func:`fan_bounds` per cell: restrict the patch to the cell (blossoms in u, then
    v), pick ``c_s, c_t`` (written to ``reparams``), form G = the degree-(r, r)
    Bernstein coefficients of ``L o phi`` (r = 2, or 1 without reparam), then
    ``N = A - w G`` and ``W = w`` at degree ``(p + r, q + r)`` by the tensor Bernstein
    product (weights ``C(p, i - k) C(r, k) / C(p + r, i)`` per direction) and
    ``max |N_ij| / W_ij`` with the allowances of :func:`fan_bounds`; optionally the
    same on the four sub-cells."""
    count = patch_u.shape[0]
    p = nets.shape[2] - 1
    q = nets.shape[3] - 1
    r = 2 if reparam else 1
    out = np.empty(count)
    big = max(p, q) + r + 1
    binom = np.zeros((big + 1, big + 1))  # Pascal's triangle
    for n in range(big + 1):
        binom[n, 0] = 1.0
        for k in range(1, n + 1):
            binom[n, k] = binom[n - 1, k - 1] + binom[n - 1, k]
    net = np.empty((p + 1, q + 1, 4))
    col_in = np.empty(2 * big + 2)
    col_out = np.empty(2 * big + 2)
    work = np.empty(2 * big + 2)
    g = np.empty((r + 1, r + 1, 3))
    shape_s = np.empty((2, r + 1))  # Bernstein coefficients of 1 - sigma and sigma
    shape_t = np.empty((2, r + 1))
    coef = np.empty((p + r + 1, q + r + 1, 4))
    sub = np.empty((p + r + 1, q + r + 1, 4))
    for f in range(count):
        iu, iv = patch_u[f], patch_v[f]
        _restrict_2d(
            nets[iu, iv], su[f, 0], su[f, 1], sv[f, 0], sv[f, 1], net, col_in, col_out, work
        )
        cs = ct = 0.5
        if reparam:
            rim_a = 1.0 if pole_low[f] else 0.0
            b0 = hi[f, 0] if pole_low[f] else lo[f, 0]
            b1 = hi[f, 1] if pole_low[f] else lo[f, 1]
            pp = lo[f, 0] if pole_low[f] else hi[f, 0]
            # tau: the rim-edge midpoint's surface point projected on the chord
            x, y, z = _net_point(net, rim_a, 0.5, col_in, col_out, work)
            ex, ey, ez = b1[0] - b0[0], b1[1] - b0[1], b1[2] - b0[2]
            ee = ex * ex + ey * ey + ez * ez
            tm = 0.5
            if ee > 0.0:
                tm = ((x - b0[0]) * ex + (y - b0[1]) * ey + (z - b0[2]) * ez) / ee
                tm = min(0.75, max(0.25, tm))
            # sigma: the middle's surface point projected on the radial line P -> Q
            x, y, z = _net_point(net, 0.5, 0.5, col_in, col_out, work)
            dx = (1.0 - tm) * b0[0] + tm * b1[0] - pp[0]
            dy = (1.0 - tm) * b0[1] + tm * b1[1] - pp[1]
            dz = (1.0 - tm) * b0[2] + tm * b1[2] - pp[2]
            dd = dx * dx + dy * dy + dz * dz
            sm = 0.5
            if dd > 0.0:
                sm = ((x - pp[0]) * dx + (y - pp[1]) * dy + (z - pp[2]) * dz) / dd
                sm = min(0.75, max(0.25, sm))  # measured from the pole
            if not pole_low[f]:
                sm = 1.0 - sm
            cs = 2.0 * sm - 0.5  # sigma(1/2) = 1/4 + c / 2; in [0, 1] by the clamps
            ct = 2.0 * tm - 0.5
            shape_s[0, 0], shape_s[0, 1], shape_s[0, 2] = 1.0, 1.0 - cs, 0.0
            shape_s[1, 0], shape_s[1, 1], shape_s[1, 2] = 0.0, cs, 1.0
            shape_t[0, 0], shape_t[0, 1], shape_t[0, 2] = 1.0, 1.0 - ct, 0.0
            shape_t[1, 0], shape_t[1, 1], shape_t[1, 2] = 0.0, ct, 1.0
        else:
            shape_s[0, 0], shape_s[0, 1], shape_s[1, 0], shape_s[1, 1] = 1.0, 0.0, 0.0, 1.0
            shape_t[0, 0], shape_t[0, 1], shape_t[1, 0], shape_t[1, 1] = 1.0, 0.0, 0.0, 1.0
        reparams[f, 0], reparams[f, 1] = cs, ct
        gmax = 0.0
        for i in range(r + 1):
            for j in range(r + 1):
                for d in range(3):
                    v = 0.0
                    for k in range(2):
                        row = lo[f] if k == 0 else hi[f]
                        for m in range(2):
                            v += shape_s[k, i] * shape_t[m, j] * row[m, d]
                    g[i, j, d] = v
                    gmax = max(gmax, abs(v))
        amax = 0.0
        wmax = 0.0
        for i in range(p + 1):
            for j in range(q + 1):
                for d in range(3):
                    amax = max(amax, abs(net[i, j, d]))
                wmax = max(wmax, abs(net[i, j, 3]))
        slack = rounding * (amax + gmax * wmax)
        wslack = rounding * wmax
        for i in range(p + r + 1):
            for j in range(q + r + 1):
                n0 = n1 = n2 = ww = 0.0
                for k in range(max(0, i - p), min(r, i) + 1):
                    fa = binom[p, i - k] * binom[r, k] / binom[p + r, i]
                    for m in range(max(0, j - q), min(r, j) + 1):
                        c = fa * binom[q, j - m] * binom[r, m] / binom[q + r, j]
                        w = net[i - k, j - m, 3]
                        n0 += c * (net[i - k, j - m, 0] - w * g[k, m, 0])
                        n1 += c * (net[i - k, j - m, 1] - w * g[k, m, 1])
                        n2 += c * (net[i - k, j - m, 2] - w * g[k, m, 2])
                        ww += c * w
                coef[i, j, 0], coef[i, j, 1], coef[i, j, 2], coef[i, j, 3] = n0, n1, n2, ww
        worst = _hull_ratio(coef, slack, wslack)
        if worst > split_above and worst < np.inf:
            nmax = 0.0
            for i in range(p + r + 1):
                for j in range(q + r + 1):
                    for d in range(3):
                        nmax = max(nmax, abs(coef[i, j, d]))
            worst = 0.0
            for k in range(4):
                a0 = 0.5 * (k // 2)
                c0 = 0.5 * (k % 2)
                _restrict_2d(coef, a0, a0 + 0.5, c0, c0 + 0.5, sub, col_in, col_out, work)
                worst = max(worst, _hull_ratio(sub, slack + rounding * nmax, wslack))
        out[f] = worst
    return out
