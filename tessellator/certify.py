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
   polynomials of degree n, hence exactly ``sum C_l B_l`` and ``sum W_l B_l``
   (unique coefficients: the degree-n Bernstein basis is a basis). For the affine
   map N has degree ``p + q + 1``. The kernel computes them exactly (in reals)
   from the control net (next item), not by collocation.
1b. *Coefficients by blossoming.* Let ``(s_k, r_k)`` be the local coordinates of
   T's corners and ``P_ij`` the homogeneous net. The degree-``d = p + q`` coefficient
   alpha of ``A o (s, r)`` (and of w) is its blossom at the corners,
   ``F(x_0^alpha_0, x_1^alpha_1, x_2^alpha_2)``; the blossom of a tensor polynomial
   of bidegree (p, q) read as total degree d is its tensor blossom symmetrised over
   which p of the d arguments go to s, so (``beta``, ``gamma``: multi-indices of
   degrees p and q)

       A_alpha = sum_{beta + gamma = alpha} prod_k C(alpha_k, beta_k) / C(d, p)
                 * sum_ij P_ij U_beta[i] V_gamma[j],

   ``U_beta[i]`` = coefficient of ``z^i`` in ``prod_k (1 - s_k + s_k z)^beta_k`` (the
   blossom of the Bernstein polynomial ``B_i^p`` at ``(s_0^beta_0, s_1^beta_1,
   s_2^beta_2)``), V likewise with the r_k. Then ``N = A - w M`` and w in degree n by
   the Bernstein product ``(f g)_nu = sum_{alpha + mu = nu} C(d; alpha) C(m; mu) /
   C(n; nu) f_alpha g_mu`` with M's degree-m coefficients (``g = 1``: degree
   elevation). Every weight here is >= 0 and, per target, they sum to 1 (the
   corners lie in the patch, so ``s_k, r_k`` are in [0, 1]; Vandermonde's identity):
   each coefficient is a convex combination of net entries (of ``P_ij`` for A and
   w, of ``P_ij - P_ij,w M_mu`` for N). :func:`restriction_tables` holds the
   weights; the tests compare the result with a collocation solve.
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

The bound is local and tends to 0 with the error itself: on triangles of size h
both are O(h^2) (N's Bernstein coefficients differ from its values by O(h^2)
times its second derivatives), so the bound stays within a fixed factor of
``max_T |S - M|`` (measured: 1.21 .. 1.25 for the affine map on a paraboloid,
1.02 .. 1.06 split once; ``tests/test_certify_blossom.py``). The quadratic map is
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
  the same A, w and psi have their own Bernstein coefficients, obtained from T's by
  de Casteljau subdivision (:func:`subdivision` of degrees d and m: exact float64
  matrices with convex rows); N and w on the sub-triangle follow as in 1b. The
  sub-triangles cover T, so the largest of their bounds bounds ``sup_T |S - L o
  psi|``. The hull gap shrinks about 4x. Where degree d is too high for exact
  matrices (``p + q > 24``; the wire format allows ``p, q <= 10``) T is not split:
  its own bound stands (valid, only looser).

Floating point: argued, not proven
----------------------------------
The theorem is in exact arithmetic. Every coefficient the kernel computes is a
convex combination (weights >= 0 summing to 1; each weight a constant of the
tables, rounded once, times blossomed basis values ``U_beta[i] V_gamma[j]``, each
a sum of at most ``K_p`` resp. ``K_q`` positive products of corner powers that
took at most ``p`` resp. ``q`` two-term recurrence steps of rounded ``1 - s_k``,
``s_k``) of net entries ``P_ij`` and of ``P_ij,w M_mu``, formed by sums of at most
``(p + 1) + (q + 1) + K_p + K_m`` terms. A sum of k terms in any order (also with
fused multiply-adds; the kernel is compiled without fast-math, so the order is the
source's) is within ``(k - 1) u sum |terms|`` of its exact value, and a positive
weight formed with j rounded operations is within ``j u`` of its exact value
(relatively). Counted per coefficient: ``3 (p + q) + 4 + K_p + K_q`` operations in
the basis values, 3 in the weight, ``(p + 1) + (q + 1) + K_p + K_m`` sums and 3 in
the product with M, at most ``4 (p + q) + 2 K_p + K_q + K_m + 12`` in all. So, with
``amax = sum_c max_ij |P_ij,c|`` (c = 1..3), ``wmax = max_ij |P_ij,w|`` and ``mmax
= sum_c max_mu |M_mu,c|``, every computed ``C_l`` is within ``rounding * (amax +
wmax mmax)`` of the exact coefficient for the computed corners and every ``W_l``
within ``rounding * wmax``, where ``rounding = ROUNDING + (5 (p + q) + 2 (K_p +
K_q) + K_m + 24) u`` (:func:`_rounding`: above that count for either order of p
and q; ``ROUNDING = 64 * 2.2e-16``, u = 2.2e-16 taken as the unit round-off, twice
the true one). The
kernel adds the first to every ``|C_l|``, subtracts the second from every
``W_l`` and multiplies the hull by ``1 + 8 u`` for its own few operations;
sub-triangle coefficients (exact convex matrices) carry the same allowance plus
``(K_d + 8) u``. What is not covered: the corners' local coordinates ``(x -
u0) / du`` are rounded (the bound is for the triangle with the rounded corners,
about ``u |x| / du`` of the parameter span away), and M's coefficients are
rounded combinations of the mesh vertices (``ROUNDING`` covers both at the usual
scales). The allowance is about 1e-14 of the object's size, below every tolerance
the tessellator accepts (``tessellator.api.MIN_RELATIVE_EPS = 1e-6`` of the size);
a bound that is rigorous in floating point would need interval arithmetic. (The
collocation route this replaces multiplied sampled values by the inverse
collocation matrix, norm 1.1e3 at n = 8 and 2e4 at n = 11, and needed an
allowance that much larger.) :func:`fan_bounds` evaluates and restricts by de
Casteljau too, with the allowance ``4 ROUNDING``.
"""

from __future__ import annotations

import math
from concurrent.futures import ThreadPoolExecutor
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


#: the four midpoint sub-triangles of the reference triangle (barycentric corners)
_SUBS = np.array(
    [
        [[1, 0, 0], [0.5, 0.5, 0], [0.5, 0, 0.5]],
        [[0.5, 0.5, 0], [0, 1, 0], [0, 0.5, 0.5]],
        [[0.5, 0, 0.5], [0, 0.5, 0.5], [0, 0, 1]],
        [[0.5, 0.5, 0], [0, 0.5, 0.5], [0.5, 0, 0.5]],
    ]
)
_ULP = float(np.finfo(float).eps)
#: compiled helpers called only from compiled code: no Python entry wrapper to build
_LEAF = {"no_cpython_wrapper": True, "no_cfunc_wrapper": True}


def _register_noalias() -> bool:
    """Make numba's internal ``noalias`` flag (LLVM ``noalias`` on every pointer argument;
    numba's parfors set it for their gufunc kernels) a decorator option; False where this
    numba has no such flag or option machinery (the kernels then run as before, only
    slower: internals may move between numba versions, so any failure here only turns
    the option off, it never stops the import)."""
    try:
        from numba.core import compiler, cpu
        from numba.core.options import TargetOptions

        if not hasattr(compiler.Flags, "noalias"):
            return False
        if not hasattr(cpu.CPUTargetOptions, "noalias"):
            cpu.CPUTargetOptions.noalias = TargetOptions.Mapping("noalias")
    except Exception:  # noqa: BLE001 - any numba-internal change: the option is off
        return False
    return True


#: :data:`_LEAF` for the lane kernels whose written array arguments never share memory
#: with another argument (each is its own allocation of :func:`_bounds_range` or
#: :func:`_flush_splits`; the inputs they only read may overlap, as nothing is written
#: through them): LLVM may then vectorise their lane loops without first comparing every written
#: array with every other one at run time (~30 comparisons a loop entry for 8 streams,
#: more than the loop's own work at a few lanes: 8 bicubic triangles 23.5 -> 16.6 us,
#: patches32's 38 calls -12 %). Not for helpers that get views of one array
#: (:func:`_bernstein_lanes` from :func:`_sampled_error`). The arithmetic is unchanged:
#: no fast-math, the same operations in the same order.
_DISTINCT = {**_LEAF, "noalias": True} if _register_noalias() else _LEAF
#: multinomials m! / (i! j! k!) of psi's degrees m <= 3, lattice order
_MULTINOMIAL = np.array(
    [[1, 0, 0, 0, 0, 0, 0, 0, 0, 0], [1, 1, 1, 0, 0, 0, 0, 0, 0, 0], [1, 2, 2, 1, 2, 1, 0, 0, 0, 0]]
    + [[1, 3, 3, 3, 6, 3, 1, 3, 3, 1]],
    dtype=np.float64,
)


def _multi_indices(deg: int) -> list[tuple[int, int, int]]:
    """Degree-``deg`` multi-indices in lattice order (:func:`lattice`)."""
    return [(i, j, deg - i - j) for i in range(deg, -1, -1) for j in range(deg - i, -1, -1)]


def _multinomial(a: tuple[int, int, int]) -> int:
    return factorial(sum(a)) // (factorial(a[0]) * factorial(a[1]) * factorial(a[2]))


def _pair_table(left: int, right: int, weight) -> tuple[np.ndarray, np.ndarray]:
    """``(weight (K_left, K_right), target (K_left, K_right) int)`` over the pairs of
    multi-indices of degrees left and right: target is the lattice index of their sum,
    weight ``weight(x, y, x + y)``."""
    position = {a: k for k, a in enumerate(_multi_indices(left + right))}
    xs, ys = _multi_indices(left), _multi_indices(right)
    weights = np.empty((len(xs), len(ys)))
    targets = np.empty((len(xs), len(ys)), np.int64)
    for i, x in enumerate(xs):
        for j, y in enumerate(ys):
            total = (x[0] + y[0], x[1] + y[1], x[2] + y[2])
            targets[i, j] = position[total]
            weights[i, j] = weight(x, y, total)
    return weights, targets


@lru_cache(maxsize=32)
def restriction_tables(p: int, q: int, m: int) -> tuple[np.ndarray, ...]:
    """Constant weights of the blossom restriction: degrees (p, q), psi of degree m.

    Returns ``(blossom_weight (K_p, K_q), blossom_target (K_p, K_q) int, product_weight
    (K_d, K_m), product_target (K_d, K_m) int)`` with ``d = p + q``, ``K_k = (k + 1)(k + 2)
    / 2``, indices in lattice order: the pair (beta, gamma) of u- and v-multi-indices
    adds ``prod_k C(beta_k + gamma_k, beta_k) / C(d, p)`` of its tensor blossom to the
    coefficient ``alpha = beta + gamma`` of degree d (the symmetrised blossom); the pair
    (alpha, mu) of degrees d and m adds ``C(d; alpha) C(m; mu) / C(d + m; alpha + mu)``
    (multinomials) of ``A_alpha - w_alpha M_mu`` to N's coefficient ``alpha + mu``
    (Bernstein product; with ``M = 1`` it is degree elevation). For every target both
    kinds of weights are >= 0 and sum to 1 (Vandermonde). Each weight is a ratio of
    integers below 2^53, rounded once.
    """
    d = p + q
    blossom_weight, blossom_target = _pair_table(
        p, q, lambda b, g, a: math.prod(map(math.comb, a, b)) / math.comb(d, p)
    )
    product_weight, product_target = _pair_table(
        d, m, lambda a, mu, nu: _multinomial(a) * _multinomial(mu) / _multinomial(nu)
    )
    return blossom_weight, blossom_target, product_weight, product_target


def _elevation(deg: int) -> np.ndarray:
    """(K_deg+1, K_deg) degree elevation deg -> deg + 1 of triangular Bernstein
    coefficients (lattice order): target ``a + e_k`` gains ``(a_k + 1) / (deg + 1)`` of a."""
    weight, target = _pair_table(deg, 1, lambda a, e, total: total[int(np.argmax(e))] / (deg + 1))
    out = np.zeros(((deg + 2) * (deg + 3) // 2, len(weight)))
    for x in range(len(weight)):
        for k in range(3):
            out[target[x, k], x] += weight[x, k]
    return out


#: psi's quadratic -> cubic elevation (the bubble is added to the cubic)
_ELEVATE_2_3 = _elevation(2)


def _rounding(p: int, q: int, m: int) -> float:
    """Relative rounding allowance of the coefficients (module docstring)."""
    chain = 5 * (p + q) + 2 * ((p + 1) * (p + 2) // 2 + (q + 1) * (q + 2) // 2)
    return ROUNDING + (chain + (m + 1) * (m + 2) // 2 + 24) * _ULP


def _subdivision_or_none(n: int) -> np.ndarray:
    """:func:`subdivision`, or a (4, 0, 0) placeholder where float64 cannot hold it
    exactly (the kernel then bounds the sub-triangles from the patch, as it always may)."""
    try:
        return subdivision(n)
    except ArithmeticError:
        return np.zeros((4, 0, 0))


#: :func:`_sparse_subdivision` without exact matrices (no sub-triangle rows)
_NO_SUBDIVISION = (np.zeros((4, 1), np.int64), np.zeros(0, np.int64), np.zeros(0))


@lru_cache(maxsize=32)
def _sparse_subdivision(n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`subdivision` (or its (4, 0, 0) placeholder) by rows: ``(rows (4, K + 1),
    cols, vals)``, row l of sub-triangle j holding ``vals[rows[j, l] : rows[j, l + 1]]``
    at columns ``cols[...]`` (its nonzeros: about a third of the matrix)."""
    dense = _subdivision_or_none(n)
    rows = np.zeros((4, dense.shape[1] + 1), np.int64)
    cols, vals = [], []
    for j in range(4):
        for l in range(dense.shape[1]):
            nonzero = np.nonzero(dense[j, l])[0]
            cols.append(nonzero)
            vals.append(dense[j, l, nonzero])
            rows[j, l + 1] = rows[j, l] + len(nonzero)
        if j < 3:
            rows[j + 1, 0] = rows[j, -1]
    flat_cols = np.concatenate(cols).astype(np.int64) if cols else np.zeros(0, np.int64)
    flat_vals = np.concatenate(vals) if vals else np.zeros(0)
    return rows, flat_cols, flat_vals


@nb.njit(cache=True, nogil=True, error_model="numpy", **_LEAF)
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


@nb.njit(cache=True, nogil=True, error_model="numpy", **_LEAF)
def _psi(
    count, tri, nets, local, lane_u, lane_v, params, corners, reparam, bubble, cu, cv, bu, bv,
    edge_t, quad, psi,
):  # pragma: no cover - compiled  # fmt: skip
    """``psi[lane, :K_m]``, lane < count: the Bernstein coefficients of the psi of
    triangle ``t = tri[lane]`` (parameter corners ``params[t]`` (3, 2), flat corners
    ``corners[t]`` (3, 3); degree 1, 2 or 3): row l is the barycentric point (in T) of
    coefficient l, lattice order. ``edge_t[:, lane]``: the edges' t (:func:`_edge_lanes`;
    with reparam); local: ``(u0, du, v0, dv)`` of the lane's patch. Scratch ``cu, cv, bu,
    bv, quad`` (binomials and basis values of :func:`_homogeneous`, the quadratic's
    coefficients). All lanes in one call, arrays one by one: a call per lane, a view or
    a tuple costs atomic reference counts, a few % of the proof."""
    u0, du, v0, dv = local
    for lane in range(count):
        t = tri[lane]
        for l in range(10):
            for c in range(3):
                psi[lane, l, c] = 0.0
        if not reparam:  # the identity, degree 1
            psi[lane, 0, 0] = psi[lane, 1, 1] = psi[lane, 2, 2] = 1.0
            continue
        # quadratic: vertices fixed; the coefficient of edge (k, l) is 2 psi(midpoint) -
        # (e_k + e_l) / 2 = (3/2 - 2 t) e_k + (2 t - 1/2) e_l (>= 0 for t in [1/4, 3/4])
        t0, t1, t2 = edge_t[0, lane], edge_t[1, lane], edge_t[2, lane]
        for l in range(6):
            for c in range(3):
                quad[l, c] = 0.0
        quad[0, 0] = quad[3, 1] = quad[5, 2] = 1.0
        quad[1, 0], quad[1, 1] = 1.5 - 2.0 * t0, 2.0 * t0 - 0.5  # (1, 1, 0): edge 01
        quad[4, 1], quad[4, 2] = 1.5 - 2.0 * t1, 2.0 * t1 - 0.5  # (0, 1, 1): edge 12
        quad[2, 2], quad[2, 0] = 1.5 - 2.0 * t2, 2.0 * t2 - 0.5  # (1, 0, 1): edge 20
        if not bubble:
            for l in range(6):
                for c in range(3):
                    psi[lane, l, c] = quad[l, c]
            continue
        # degree 3: the quadratic elevated, then the cubic centroid bubble 27 b0 b1 b2 beta =
        # 4.5 beta B_111: psi(centroid) moves to the barycentric coordinates of the surface
        # point over the centroid, projected on the triangle's plane; beta is scaled down
        # until psi's cubic Bernstein coefficients are >= 0
        for out in range(10):
            for c in range(3):
                acc = 0.0
                for l in range(6):
                    acc += _ELEVATE_2_3[out, l] * quad[l, c]
                psi[lane, out, c] = acc
        x = (params[t, 0, 0] + params[t, 1, 0] + params[t, 2, 0]) / 3.0
        y = (params[t, 0, 1] + params[t, 1, 1] + params[t, 2, 1]) / 3.0
        s = min(1.0, max(0.0, (x - u0[lane]) / du[lane]))
        r = min(1.0, max(0.0, (y - v0[lane]) / dv[lane]))
        hx, hy, hz, hw = _homogeneous(nets, lane_u[lane], lane_v[lane], s, r, cu, cv, bu, bv)
        e1x, e1y, e1z = (
            corners[t, 1, 0] - corners[t, 0, 0],
            corners[t, 1, 1] - corners[t, 0, 1],
            corners[t, 1, 2] - corners[t, 0, 2],
        )
        e2x, e2y, e2z = (
            corners[t, 2, 0] - corners[t, 0, 0],
            corners[t, 2, 1] - corners[t, 0, 1],
            corners[t, 2, 2] - corners[t, 0, 2],
        )
        dx, dy, dz = (
            hx / hw - corners[t, 0, 0],
            hy / hw - corners[t, 0, 1],
            hz / hw - corners[t, 0, 2],
        )
        a11 = e1x * e1x + e1y * e1y + e1z * e1z
        a12 = e1x * e2x + e1y * e2y + e1z * e2z
        a22 = e2x * e2x + e2y * e2y + e2z * e2z
        r1 = dx * e1x + dy * e1y + dz * e1z
        r2 = dx * e2x + dy * e2y + dz * e2z
        det = a11 * a22 - a12 * a12
        if det > 1e-12 * (a11 * a22 + 1e-300):
            l1 = (r1 * a22 - r2 * a12) / det
            l2 = (r2 * a11 - r1 * a12) / det
            # psi at the centroid without the bubble
            c0 = -1.0 / 9.0 + 4.0 / 9.0 * (1.0 - t0 + t2)
            c1 = -1.0 / 9.0 + 4.0 / 9.0 * (1.0 - t1 + t0)
            c2 = 1.0 - c0 - c1
            beta0, beta1, beta2 = 1.0 - l1 - l2 - c0, l1 - c1, l2 - c2
            scale = 1.0
            if psi[lane, 4, 0] + 4.5 * beta0 * scale < 0.0:
                scale = min(scale, psi[lane, 4, 0] / (-4.5 * beta0))
            if psi[lane, 4, 1] + 4.5 * beta1 * scale < 0.0:
                scale = min(scale, psi[lane, 4, 1] / (-4.5 * beta1))
            if psi[lane, 4, 2] + 4.5 * beta2 * scale < 0.0:
                scale = min(scale, psi[lane, 4, 2] / (-4.5 * beta2))
            scale *= 0.999  # stay strictly inside: the check below is exact in reals
            beta0, beta1 = beta0 * scale, beta1 * scale
            psi[lane, 4, 0] += 4.5 * beta0
            psi[lane, 4, 1] += 4.5 * beta1
            psi[lane, 4, 2] -= 4.5 * (beta0 + beta1)


@nb.njit(cache=True, nogil=True, error_model="numpy", **_LEAF)
def _bernstein_lanes(basis, t, deg, binom, count, run):  # pragma: no cover - compiled
    """``basis[i, k] = C(deg, i) t_k^i (1 - t_k)^(deg - i)`` for k < count (the order of
    :func:`_homogeneous`'s products: t^i by running products, then times C(deg, i)
    (1 - t)^(deg - i) from the top); ``run`` (>= count,) is scratch."""
    for k in range(count):
        basis[0, k] = 1.0
        run[k] = 1.0
    for i in range(1, deg + 1):
        for k in range(count):
            basis[i, k] = basis[i - 1, k] * t[k]
    for i in range(deg, -1, -1):
        for k in range(count):
            basis[i, k] *= binom[i] * run[k]
            run[k] *= 1.0 - t[k]


@nb.njit(cache=True, nogil=True, error_model="numpy", **_LEAF)
def _sampled_error(
    nets, iu, iv, u0, du, v0, dv, prm, cor, bary, cu, cv, psi, m, work
):  # pragma: no cover - compiled
    """``max_k |N / w|`` at T's lattice points: the true error there (a lower bound of the
    sup, for the estimate). A and w are evaluated at all points at once (basis rows,
    then one pass per control point: the sums of :func:`_homogeneous`, vectorised over
    the points: per point, this is ~10 % of a study shape's proof time slower); psi
    from its Bernstein coefficients (m <= 3)."""
    k_count = bary.shape[0]
    p = nets.shape[2] - 1
    q = nets.shape[3] - 1
    ss, rr, lxs, lys, lzs = work[0], work[1], work[2], work[3], work[4]
    hxs, hys, hzs, hws, run = work[5], work[6], work[7], work[8], work[9]
    basis_u = work[10 : 11 + p]
    basis_v = work[11 + p : 12 + p + q]
    powers = np.empty((3, 4))  # b_c^e, e <= m
    for k in range(k_count):
        b0, b1, b2 = bary[k, 0], bary[k, 1], bary[k, 2]
        x = b0 * prm[0, 0] + b1 * prm[1, 0] + b2 * prm[2, 0]
        y = b0 * prm[0, 1] + b1 * prm[1, 1] + b2 * prm[2, 1]
        ss[k] = min(1.0, max(0.0, (x - u0) / du))
        rr[k] = min(1.0, max(0.0, (y - v0) / dv))
        # psi(b): its Bernstein sum (degree m <= 3, lattice order, :data:`_MULTINOMIAL`)
        for c in range(3):
            powers[c, 0] = 1.0
            for e in range(m):
                powers[c, e + 1] = powers[c, e] * bary[k, c]
        g0 = g1 = g2 = 0.0
        l = 0
        for i in range(m, -1, -1):
            for j in range(m - i, -1, -1):
                c = _MULTINOMIAL[m, l] * powers[0, i] * powers[1, j] * powers[2, m - i - j]
                g0 += c * psi[l, 0]
                g1 += c * psi[l, 1]
                g2 += c * psi[l, 2]
                l += 1
        lxs[k] = g0 * cor[0, 0] + g1 * cor[1, 0] + g2 * cor[2, 0]
        lys[k] = g0 * cor[0, 1] + g1 * cor[1, 1] + g2 * cor[2, 1]
        lzs[k] = g0 * cor[0, 2] + g1 * cor[1, 2] + g2 * cor[2, 2]
    # Bernstein basis values at every point (as _homogeneous does per point)
    _bernstein_lanes(basis_u, ss, p, cu, k_count, run)
    _bernstein_lanes(basis_v, rr, q, cv, k_count, run)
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
    sampled = 0.0
    for k in range(k_count):
        hw = hws[k]
        if hw > 0.0:
            ex = hxs[k] - hw * lxs[k]
            ey = hys[k] - hw * lys[k]
            ez = hzs[k] - hw * lzs[k]
            sampled = max(sampled, np.sqrt(ex * ex + ey * ey + ez * ez) / hw)
    return sampled


_LANES = 64  # triangles per batched pass: the innermost loop of every batched sum
#: batches are padded to a multiple of this many lanes (copies of their last triangle,
#: whose results are not used): LLVM runs the lane loops 8 doubles a vector (AVX-512; 4
#: with AVX2) and the rest one lane at a time, which is slow (bicubic's 907 triangles in
#: 15 batches of 61 lanes: 1.12 us a triangle, in batches of 64: 0.83)
_VECTOR = 8


@nb.njit(cache=True, nogil=True, error_model="numpy", **_DISTINCT)
def _restrict_lanes(
    lanes, nets, lane_u, lane_v, corner_s, corner_r, blossom_weight, blossom_target, scratch, acoef
):  # pragma: no cover - compiled
    """``acoef[:, :, t]``, t < lanes: the degree-d coefficients of A and w on lane t's
    triangle (patch ``(lane_u[t], lane_v[t])``, whose net :func:`_setup_lanes` put in
    ``scratch[0][:, :, :, t]``; local corners ``corner_s[:, t], corner_r[:, t]``). The
    lane is the innermost axis of every scratch array, so every sum is a loop over the
    lanes and vectorises. scratch: ``(net, pw_u, pw_v, basis_u, basis_v, hh)``
    (shapes in :func:`_bounds_range`).

    Steps (exact in reals, see the module docstring): the corners' Bernstein powers;
    for each u-multi-index beta its blossomed basis ``U_beta`` and ``H_beta[j] = sum_i
    U_beta[i] P_ij``; A's and w's degree-d coefficient ``beta + gamma`` gains
    ``weight(beta, gamma) sum_j V_gamma[j] H_beta[j]`` (:func:`restriction_tables`).
    The four components of a sum are four statements of one lane loop (not a loop
    each: a quarter of the loop entries, one load of each basis value; the same
    operations in the same order per number; in-process A/B, both with
    :data:`_DISTINCT`: rational53's 118 triangles 249 -> 204 us, bicubic's 907 -10 %).
    """
    net, pw_u, pw_v, basis_u, basis_v, hh = scratch
    p = nets.shape[2] - 1
    q = nets.shape[3] - 1
    k_q = blossom_weight.shape[1]
    # Bernstein powers C(e, i) (1 - s_k)^(e - i) s_k^i of each corner, e <= degree, at
    # powers[k, e, i + 1]: columns 0 and e + 2 of row e stay 0, so one recurrence
    # covers the ends too (0 + x and 0 * y add nothing: the same numbers)
    for powers, corner, deg in ((pw_u, corner_s, p), (pw_v, corner_r, q)):
        for k in range(3):
            for e in range(deg + 1):
                for i in range(deg + 2):
                    for t in range(lanes):
                        powers[k, e, i, t] = 0.0
            for t in range(lanes):
                powers[k, 0, 1, t] = 1.0
            for e in range(1, deg + 1):
                for i in range(1, e + 2):
                    for t in range(lanes):
                        powers[k, e, i, t] = (1.0 - corner[k, t]) * powers[k, e - 1, i, t] + corner[
                            k, t
                        ] * powers[k, e - 1, i - 1, t]
    # blossomed v-bases of every gamma: coefficient j of prod_k (1 - r_k + r_k z)^gamma_k
    y = 0
    for g0 in range(q, -1, -1):
        for g1 in range(q - g0, -1, -1):
            _blossom_lanes(lanes, pw_v, g0, g1, q - g0 - g1, basis_v[y])
            y += 1
    for a in range(acoef.shape[0]):
        for c in range(4):
            for t in range(lanes):
                acoef[a, c, t] = 0.0
    x = 0
    for b0 in range(p, -1, -1):
        for b1 in range(p - b0, -1, -1):
            _blossom_lanes(lanes, pw_u, b0, b1, p - b0 - b1, basis_u)
            for j in range(q + 1):
                for t in range(lanes):
                    u = basis_u[0, t]
                    hh[j, 0, t] = u * net[0, j, 0, t]
                    hh[j, 1, t] = u * net[0, j, 1, t]
                    hh[j, 2, t] = u * net[0, j, 2, t]
                    hh[j, 3, t] = u * net[0, j, 3, t]
                for i in range(1, p + 1):
                    for t in range(lanes):
                        u = basis_u[i, t]
                        hh[j, 0, t] += u * net[i, j, 0, t]
                        hh[j, 1, t] += u * net[i, j, 1, t]
                        hh[j, 2, t] += u * net[i, j, 2, t]
                        hh[j, 3, t] += u * net[i, j, 3, t]
            for y in range(k_q):
                a = blossom_target[x, y]
                w = blossom_weight[x, y]
                for j in range(q + 1):
                    for t in range(lanes):
                        wv = w * basis_v[y, j, t]
                        acoef[a, 0, t] += wv * hh[j, 0, t]
                        acoef[a, 1, t] += wv * hh[j, 1, t]
                        acoef[a, 2, t] += wv * hh[j, 2, t]
                        acoef[a, 3, t] += wv * hh[j, 3, t]
            x += 1


@nb.njit(cache=True, nogil=True, error_model="numpy", **_DISTINCT)
def _hull_lanes(
    lanes,
    acoef,
    mcoef,
    amax,
    wmax,
    rounding,
    product_weight,
    product_target,
    ncoef,
    slack,
    bound,
):  # pragma: no cover - compiled
    """``bound[t]``, t < lanes: N = A - w M and w in degree n (the Bernstein product of
    ``acoef[:, :, t]``, degree d, with ``mcoef[:, :, t]``, degree m) and their hull
    ``max_l (|C_l| + slack) / (W_l - wslack)`` (inf if some ``W_l <= wslack``), with the
    allowance ``slack = rounding (amax + wmax mmax)``, ``wslack = rounding wmax``
    (module docstring; ``amax[t], wmax[t]``: the net's magnitudes, ``mmax`` M's)."""
    for l in range(ncoef.shape[0]):
        for c in range(4):
            for t in range(lanes):
                ncoef[l, c, t] = 0.0
    for a in range(product_weight.shape[0]):
        for mu in range(product_weight.shape[1]):
            nu = product_target[a, mu]
            om = product_weight[a, mu]
            for c in range(3):
                for t in range(lanes):
                    ncoef[nu, c, t] += om * (acoef[a, c, t] - acoef[a, 3, t] * mcoef[mu, c, t])
            for t in range(lanes):
                ncoef[nu, 3, t] += om * acoef[a, 3, t]
    for t in range(lanes):  # scalar per lane: a small loop, not worth vector code
        mmax = 0.0
        for c in range(3):
            top = 0.0  # M's largest |component c|
            for mu in range(mcoef.shape[0]):
                top = max(top, abs(mcoef[mu, c, t]))
            mmax += top
        slack[t] = rounding * (amax[t] + wmax[t] * mmax)
        bound[t] = 0.0
    for l in range(ncoef.shape[0]):
        for t in range(lanes):
            cw = ncoef[l, 3, t] - rounding * wmax[t]
            c0, c1, c2 = ncoef[l, 0, t], ncoef[l, 1, t], ncoef[l, 2, t]
            ratio = (np.sqrt(c0 * c0 + c1 * c1 + c2 * c2) + slack[t]) / cw
            bound[t] = max(bound[t], ratio if cw > 0.0 else np.inf)
    for t in range(lanes):  # the final factor covers the hull's own few roundings
        bound[t] *= 1.0 + 8 * 2.220446049250313e-16


@nb.njit(cache=True, nogil=True, error_model="numpy", **_DISTINCT)
def _blossom_lanes(lanes, powers, e0, e1, e2, out):  # pragma: no cover - compiled
    """``out[i, t]``, i <= e0 + e1 + e2: the coefficient of z^i in ``prod_k (1 - t_k +
    t_k z)^e_k`` (lane t), i.e. the blossom of the Bernstein polynomial B_i of degree
    e0 + e1 + e2 at (t_0^e0, t_1^e1, t_2^e2)."""
    for i in range(e0 + e1 + e2 + 1):
        for t in range(lanes):
            out[i, t] = 0.0
    for i0 in range(e0 + 1):
        for i1 in range(e1 + 1):
            for i2 in range(e2 + 1):
                for t in range(lanes):
                    out[i0 + i1 + i2, t] += (
                        powers[0, e0, i0 + 1, t]
                        * powers[1, e1, i1 + 1, t]
                        * powers[2, e2, i2 + 1, t]
                    )


@nb.njit(cache=True, nogil=True, error_model="numpy", **_DISTINCT)
def _edge_lanes(count, tri, params, corners, net, cu, cv, local, mid, edge_t):
    # pragma: no cover - compiled
    """``edge_t[e, lane]``, lane < count: the reparametrisation's t of edge e ``(k, l) =
    (e, e + 1 mod 3)`` of triangle ``tri[lane]``: where along the chord ``c_k c_l`` the
    surface point over the edge's parameter midpoint projects, clamped to [1/4, 3/4]
    (keeps psi inside T; 1/2 on a chord of length 0). The surface point is A / w of the
    lane's net ``net[:, :, :, lane]`` (the sums of :func:`_homogeneous`, in its order,
    one pass per term over the lanes). local: ``(u0, du, v0, dv)`` per lane; mid:
    scratch ``(ss, rr, run, basis_u (p + 1, lanes), basis_v (q + 1, lanes), h (4,
    lanes))``."""
    p = net.shape[0] - 1
    q = net.shape[1] - 1
    u0, du, v0, dv = local
    ss, rr, run, basis_u, basis_v, h = mid
    for e in range(3):
        k, l = e, (e + 1) % 3
        for lane in range(count):
            t = tri[lane]
            x = 0.5 * (params[t, k, 0] + params[t, l, 0])
            y = 0.5 * (params[t, k, 1] + params[t, l, 1])
            ss[lane] = min(1.0, max(0.0, (x - u0[lane]) / du[lane]))
            rr[lane] = min(1.0, max(0.0, (y - v0[lane]) / dv[lane]))
        _bernstein_lanes(basis_u, ss, p, cu, count, run)
        _bernstein_lanes(basis_v, rr, q, cv, count, run)
        for c in range(4):
            for lane in range(count):
                h[c, lane] = 0.0
        for i in range(p + 1):
            for j in range(q + 1):
                for lane in range(count):
                    b = basis_u[i, lane] * basis_v[j, lane]
                    h[0, lane] += b * net[i, j, 0, lane]
                    h[1, lane] += b * net[i, j, 1, lane]
                    h[2, lane] += b * net[i, j, 2, lane]
                    h[3, lane] += b * net[i, j, 3, lane]
        for lane in range(count):
            t = tri[lane]
            edge_t[e, lane] = 0.5
            ex = corners[t, l, 0] - corners[t, k, 0]
            ey = corners[t, l, 1] - corners[t, k, 1]
            ez = corners[t, l, 2] - corners[t, k, 2]
            ee = ex * ex + ey * ey + ez * ez
            if ee > 0.0:
                hw = h[3, lane]
                tt = (
                    (h[0, lane] / hw - corners[t, k, 0]) * ex
                    + (h[1, lane] / hw - corners[t, k, 1]) * ey
                    + (h[2, lane] / hw - corners[t, k, 2]) * ez
                ) / ee
                edge_t[e, lane] = min(0.75, max(0.25, tt))


@nb.njit(cache=True, nogil=True, error_model="numpy", **_LEAF)
def _setup_lanes(
    count, tri, nets, u_int, v_int, patch_u, patch_v, params, corners, reparam, bubble,
    patch_amax, patch_wmax, evaluation, psi, lanes, net, local, mid, edge_t,
):  # pragma: no cover - compiled  # fmt: skip
    """Lane ``e < count`` takes triangle ``tri[e]``: its patch's net (into ``net[:, :, :,
    e]``), local corners, the net's magnitudes, its psi (into ``psi[e]``; the edges'
    t by :func:`_edge_lanes`, for all lanes at once) and M's coefficients. lanes:
    ``(lane_u, lane_v, corner_s, corner_r, mcoef, amax, wmax)``; evaluation:
    :func:`_psi`'s scratch; local, mid, edge_t: :func:`_edge_lanes`'."""
    lane_u, lane_v, corner_s, corner_r, mcoef, amax, wmax = lanes
    u0, du, v0, dv = local
    cu, cv, bu, bv, quad = evaluation
    p = nets.shape[2] - 1
    q = nets.shape[3] - 1
    for lane in range(count):
        t = tri[lane]
        iu, iv = patch_u[t], patch_v[t]
        u0[lane], du[lane] = u_int[iu, 0], u_int[iu, 1] - u_int[iu, 0]
        v0[lane], dv[lane] = v_int[iv, 0], v_int[iv, 1] - v_int[iv, 0]
        lane_u[lane] = iu
        lane_v[lane] = iv
        amax[lane] = patch_amax[iu, iv]
        wmax[lane] = patch_wmax[iu, iv]
        for i in range(p + 1):  # lane by lane: a gather is no faster, and much more code
            for j in range(q + 1):
                for c in range(4):
                    net[i, j, c, lane] = nets[iu, iv, i, j, c]
        for k in range(3):
            corner_s[k, lane] = min(1.0, max(0.0, (params[t, k, 0] - u0[lane]) / du[lane]))
            corner_r[k, lane] = min(1.0, max(0.0, (params[t, k, 1] - v0[lane]) / dv[lane]))
    if reparam:  # (without, psi is the identity: no edge parameters)
        _edge_lanes(count, tri, params, corners, net, cu, cv, local, mid, edge_t)
    _psi(count, tri, nets, local, lane_u, lane_v, params, corners, reparam, bubble, cu, cv,
         bu, bv, edge_t, quad, psi)  # fmt: skip
    _flat_coefficients(count, psi, tri, corners, mcoef)


@nb.njit(cache=True, nogil=True, error_model="numpy", **_DISTINCT)
def _flat_coefficients(count, psi, tri, corners, mcoef):  # pragma: no cover - compiled
    """``mcoef[:, :, lane]``, lane < count: M's coefficients, the (K_m, 3) barycentric
    points ``psi[lane]`` mapped onto the flat triangle's corners ``corners[tri[lane]]``."""
    for lane in range(count):
        t = tri[lane]
        for mu in range(mcoef.shape[0]):
            for c in range(3):
                mcoef[mu, c, lane] = (
                    psi[lane, mu, 0] * corners[t, 0, c]
                    + psi[lane, mu, 1] * corners[t, 1, c]
                    + psi[lane, mu, 2] * corners[t, 2, c]
                )


@nb.njit(cache=True, nogil=True, error_model="numpy", **_DISTINCT)
def _split_lanes(
    part, subs, pend_tri, pend_a, pend_psi, corners, sub_rows, sub_cols, sub_vals, sub_psi,
    psi_sub, sub_a, sub_m,
):  # pragma: no cover - compiled  # fmt: skip
    """Lane e < subs: sub-triangle ``part`` of the pending triangle e (triangle
    ``pend_tri[e]``, its A and w ``pend_a[:, :, e]``, its psi ``pend_psi[e]``): its A and
    w are the sparse exact ``subdivision(d)`` rows of part times T's (one row pattern
    for every lane: a loop over the lanes), its psi ``subdivision(m)`` times T's, then
    M. Each coefficient is summed from 0 over the row's nonzeros in their order.
    ``pend_a`` and ``sub_a`` are (K_d, 4, subs) exactly: the four components of a row
    are one run of ``4 subs`` numbers, one loop per nonzero (not four: the loops' own
    cost was most of a small queue's time; 2520 nonzeros at d = 8)."""
    k_d = pend_a.shape[0]
    k_m = sub_m.shape[0]
    run = 4 * subs
    flat_in = pend_a.reshape((k_d, run))
    flat_out = sub_a.reshape((k_d, run))
    for l in range(k_d):  # the matrix's nonzeros only (row l of part)
        for f in range(run):
            flat_out[l, f] = 0.0
        for z in range(sub_rows[part, l], sub_rows[part, l + 1]):
            a = sub_cols[z]
            x = sub_vals[z]
            for f in range(run):
                flat_out[l, f] += x * flat_in[a, f]
    for e in range(subs):
        for mu in range(k_m):
            for c in range(3):
                x = 0.0
                for a in range(k_m):
                    x += sub_psi[part, mu, a] * pend_psi[e, a, c]
                psi_sub[e, mu, c] = x
    _flat_coefficients(subs, psi_sub, pend_tri, corners, sub_m)


@nb.njit(cache=True, nogil=True, error_model="numpy", **_LEAF)
def _flush_splits(
    out, pending, pend_tri, pend_a, pend_psi, pend_amax, pend_wmax, corners, sub_rows,
    sub_cols, sub_vals, sub_psi, psi_sub, sub_m, sub_rounding, product_weight,
    product_target, n_count,
):  # pragma: no cover - compiled  # fmt: skip
    """``out[pend_tri[e]]``, e < pending: the largest bound of the triangle's four midpoint
    sub-triangles (:func:`_split_lanes` per part, then one hull over all pending
    triangles of up to four parts at once, ``_LANES`` lanes at most: a hull's loops
    cost about as much per pass as per lane at a few lanes (rational53: 10 pending);
    part 0 sets the entry, parts 1-3 raise it, in that order). ``n_count``: K_n."""
    k_d = pend_a.shape[0]
    k_m = sub_m.shape[0]
    whole = pend_a
    if pending < pend_a.shape[2]:  # (K_d, 4, pending) for _split_lanes: a copy
        whole = np.empty((k_d, 4, pending))
        for a in range(k_d):
            for c in range(4):
                for e in range(pending):
                    whole[a, c, e] = pend_a[a, c, e]
    sub_a = np.empty((k_d, 4, pending))
    group = min(4, max(1, _LANES // pending))  # parts per hull
    width = group * pending
    acoef = np.empty((k_d, 4, width))  # the group's parts side by side (lane k pending + e)
    mcoef = np.empty((k_m, 3, width))
    amax = np.empty(width)
    wmax = np.empty(width)
    ncoef = np.empty((n_count, 4, width))
    slack = np.empty(width)
    bound = np.empty(width)
    for first in range(0, 4, group):
        parts = min(group, 4 - first)
        for k in range(parts):
            _split_lanes(
                first + k, pending, pend_tri, whole, pend_psi, corners, sub_rows, sub_cols,
                sub_vals, sub_psi, psi_sub, sub_a, sub_m,
            )  # fmt: skip
            off = k * pending
            for a in range(k_d):
                for c in range(4):
                    for e in range(pending):
                        acoef[a, c, off + e] = sub_a[a, c, e]
            for mu in range(k_m):
                for c in range(3):
                    for e in range(pending):
                        mcoef[mu, c, off + e] = sub_m[mu, c, e]
            for e in range(pending):
                amax[off + e] = pend_amax[e]
                wmax[off + e] = pend_wmax[e]
        _hull_lanes(
            parts * pending, acoef, mcoef, amax, wmax, sub_rounding, product_weight,
            product_target, ncoef, slack, bound,
        )  # fmt: skip
        for k in range(parts):
            for e in range(pending):
                t = pend_tri[e]
                if first + k == 0:
                    out[t] = bound[e]
                else:
                    out[t] = max(out[t], bound[k * pending + e])


@nb.njit(cache=True, nogil=True, error_model="numpy", **_LEAF)
def _binomials(n):  # pragma: no cover - compiled
    out = np.empty(n + 1)
    for i in range(n + 1):
        out[i] = 1.0
        for j in range(i):
            out[i] = out[i] * (n - j) / (j + 1)
    return out


@nb.njit(cache=True, nogil=True, error_model="numpy", **_LEAF)
def _net_magnitudes(nets):  # pragma: no cover - compiled
    """``(amax, wmax)`` (s_u, s_v) of the nets (s_u, s_v, p + 1, q + 1, 4): per patch
    ``sum_c max_ij |P_ij,c|`` over the three coordinates (summed in order c = 0, 1, 2)
    and ``max_ij |P_ij,w|``, the magnitudes of the rounding allowance (module
    docstring)."""
    amax = np.empty(nets.shape[:2])
    wmax = np.empty(nets.shape[:2])
    for iu in range(nets.shape[0]):
        for iv in range(nets.shape[1]):
            total = 0.0
            for c in range(3):
                top = 0.0
                for i in range(nets.shape[2]):
                    for j in range(nets.shape[3]):
                        top = max(top, abs(nets[iu, iv, i, j, c]))
                total += top
            top = 0.0
            for i in range(nets.shape[2]):
                for j in range(nets.shape[3]):
                    top = max(top, abs(nets[iu, iv, i, j, 3]))
            amax[iu, iv] = total
            wmax[iu, iv] = top
    return amax, wmax


@nb.njit(cache=True, nogil=True, error_model="numpy")
def _bounds_range(
    out, first, last, nets, u_int, v_int, patch_u, patch_v, params, corners, bary, rounding,
    reparam, bubble, split_above, estimate_above, tables,
):  # pragma: no cover - compiled  # fmt: skip
    """``out[t]`` for triangles ``first <= t < last`` (own scratch arrays), in batches of
    lanes (all at once up to ``2 _LANES``, else ``_LANES`` at a time; padded to whole
    vectors, :data:`_VECTOR`; every lane's numbers are the same in any batch): psi per
    triangle, the batched coefficients and hull; a failing triangle gets
    its estimate or its four midpoint sub-triangles, whose coefficients come from T's by
    the exact subdivision matrices and whose hulls are batched again (without exact
    matrices: not split, T's bound stands).

    The only compiled entry point (serial; threads run it on disjoint ranges, it holds
    no GIL), for compile time: every step is its own small compiled function without a
    Python wrapper, called from here only (numba compiles each once per signature, and
    LLVM optimises it alone and again linked in here); no ``inline="always"`` (it
    copies the callee's IR into every call site before typing) and no parallel variant
    (``parallel=True`` would compile the whole kernel a second time)."""
    blossom_weight, blossom_target, product_weight, product_target = tables[:4]
    sub_rows, sub_cols, sub_vals, sub_psi = tables[4:]
    patch_amax, patch_wmax = _net_magnitudes(nets)
    p = nets.shape[2] - 1
    q = nets.shape[3] - 1
    k_q = blossom_weight.shape[1]
    k_d = product_weight.shape[0]
    k_m = product_weight.shape[1]
    m = 1 if k_m == 3 else (2 if k_m == 6 else 3)
    # a call of up to 2 _LANES triangles in one batch: the loops' cost per pass (not per
    # lane) is paid once (rational53's 118: 64 + 54 lanes before; calls of 70 / 100
    # bicubic triangles: 14 / 18 % less time); larger calls in batches of _LANES (one
    # batch of 128 was no faster than two of 64: the scratch outgrows the cache)
    lanes = max(1, last - first if last - first <= 2 * _LANES else _LANES)
    lanes = -(-lanes // _VECTOR) * _VECTOR  # whole vectors (_VECTOR)
    # the scratch arrays' lane axis: not a multiple of 128 doubles (1 KiB rows put the
    # lane loops' many streams on the same cache sets: 128 bicubic triangles 109 us in
    # one batch of 128 lanes, 77 us with rows of 136)
    room = lanes + _VECTOR if lanes % 128 == 0 else lanes
    exact = sub_rows.shape[1] == k_d + 1
    sub_rounding = rounding + (k_d + 8) * 2.220446049250313e-16
    cu = _binomials(p)
    cv = _binomials(q)
    evaluation = (cu, cv, np.empty(p + 1), np.empty(q + 1), np.empty((6, 3)))
    psi = np.empty((lanes, 10, 3))  # psi of each lane's whole triangle
    psi_sub = np.empty((lanes, 10, 3))  # psi of each sub-triangle of a batch
    tri = np.empty(lanes, np.int64)
    lane = (
        np.empty(lanes, np.int64),  # lane_u
        np.empty(lanes, np.int64),  # lane_v
        np.empty((3, room)),  # corner_s
        np.empty((3, room)),  # corner_r
        np.empty((k_m, 3, room)),  # mcoef
        np.empty(lanes),  # amax
        np.empty(lanes),  # wmax
    )
    scratch = (
        np.empty((p + 1, q + 1, 4, room)),  # net
        np.empty((3, p + 1, p + 2, room)),  # pw_u (a zero column first)
        np.empty((3, q + 1, q + 2, room)),  # pw_v
        np.empty((p + 1, room)),  # basis_u
        np.empty((k_q, q + 1, room)),  # basis_v
        np.empty((q + 1, 4, room)),  # hh
    )
    local = (np.empty(lanes), np.empty(lanes), np.empty(lanes), np.empty(lanes))
    mid = (
        np.empty(lanes),  # ss
        np.empty(lanes),  # rr
        np.empty(lanes),  # run
        np.empty((p + 1, room)),  # basis_u
        np.empty((q + 1, room)),  # basis_v
        np.empty((4, room)),  # h
    )
    edge_t = np.empty((3, room))
    acoef = np.empty((k_d, 4, room))
    ncoef = np.empty((bary.shape[0], 4, room))
    bound = np.empty(lanes)
    slack = np.empty(lanes)
    work = np.empty((p + q + 12, bary.shape[0]))  # the estimate's samples
    sub_m = np.empty((k_m, 3, room))
    # triangles waiting to be split (collected over batches: their sub-triangles are
    # bounded a full batch at a time), with copies of their A, w, psi and magnitudes
    pend_tri = np.empty(lanes, np.int64)
    pend_a = np.empty((k_d, 4, room))
    pend_psi = np.empty((lanes, 10, 3))
    pend_amax = np.empty(lanes)
    pend_wmax = np.empty(lanes)
    pending = 0
    for start in range(first, last, lanes):
        count = min(lanes, last - start)
        width = min(lanes, -(-count // _VECTOR) * _VECTOR)  # count and the padding
        for e in range(width):
            tri[e] = start + min(e, count - 1)
        _setup_lanes(
            width, tri, nets, u_int, v_int, patch_u, patch_v, params, corners, reparam, bubble,
            patch_amax, patch_wmax, evaluation, psi, lane, scratch[0], local, mid, edge_t,
        )  # fmt: skip
        _restrict_lanes(
            width, nets, lane[0], lane[1], lane[2], lane[3], blossom_weight, blossom_target,
            scratch, acoef,
        )  # fmt: skip
        _hull_lanes(
            width, acoef, lane[4], lane[5], lane[6], rounding, product_weight, product_target,
            ncoef, slack, bound,
        )  # fmt: skip
        for e in range(count):
            t = start + e
            b = bound[e]
            out[t] = b
            if not b > split_above:
                continue
            if b < np.inf and estimate_above > 0.0 and b > estimate_above * split_above:
                # what the split below would give, about: the hull gap over the true
                # error shrinks about 4x; far above the limit, the estimate is returned
                # instead (the piece fails either way; only the size of its correction
                # depends on it). The estimate is at most b: at or below the limit, the
                # triangle is split without sampling.
                iu, iv = patch_u[t], patch_v[t]
                u0, du = u_int[iu, 0], u_int[iu, 1] - u_int[iu, 0]
                v0, dv = v_int[iv, 0], v_int[iv, 1] - v_int[iv, 0]
                sampled = _sampled_error(
                    nets, iu, iv, u0, du, v0, dv, params[t], corners[t], bary, cu, cv, psi[e],
                    m, work,
                )  # fmt: skip
                guess = sampled + 0.25 * (b - sampled)
                if guess > estimate_above * split_above:
                    out[t] = guess
                    continue
            if not exact:  # T's own bound stands: valid, only looser
                continue
            # tighter: the same function on the four midpoint sub-triangles (the hull
            # gap shrinks 4x); they cover T, so the largest of their bounds holds. Their
            # A and w are subdivision(d) @ T's, their psi subdivision(m) @ T's (exact,
            # convex): queued with copies of T's, bounded when a batch is full
            pend_tri[pending] = t
            for a in range(k_d):
                for c in range(4):
                    pend_a[a, c, pending] = acoef[a, c, e]
            for a in range(k_m):
                for c in range(3):
                    pend_psi[pending, a, c] = psi[e, a, c]
            pend_amax[pending] = lane[5][e]
            pend_wmax[pending] = lane[6][e]
            pending += 1
            if pending == lanes:
                _flush_splits(
                    out, pending, pend_tri, pend_a, pend_psi, pend_amax, pend_wmax, corners,
                    sub_rows, sub_cols, sub_vals, sub_psi, psi_sub, sub_m, sub_rounding,
                    product_weight, product_target, bary.shape[0],
                )  # fmt: skip
                pending = 0
    if pending > 0:
        _flush_splits(
            out, pending, pend_tri, pend_a, pend_psi, pend_amax, pend_wmax, corners, sub_rows,
            sub_cols, sub_vals, sub_psi, psi_sub, sub_m, sub_rounding, product_weight,
            product_target, bary.shape[0],
        )  # fmt: skip


#: batches smaller than this run on the calling thread: waking the thread pool costs
#: more than it saves (measured: 80 triangles, 0.65 ms serial against 2.4 ms on 2 threads);
#: on the shared 2-core machine (load ~4) 2 threads lost in wall *and* CPU time up to
#: 8192 triangles (hourglass proofs, median of 21: 1024: 2.6 ms serial / 12 ms on 2
#: threads; 8192: 35 / 40 ms, CPU 23 / 26 ms), so only very large batches go parallel
PARALLEL_MIN = 16384


_F64 = np.dtype(np.float64)
_I64 = np.dtype(np.int64)
_BOOL = np.dtype(np.bool_)


def _writable(array, dtype: np.dtype) -> np.ndarray:
    """C-contiguous, writable, of dtype (a copy only where needed): read-only or
    strided inputs would be new numba signatures, each a full compile of the kernel."""
    if type(array) is np.ndarray and array.dtype == dtype and array.flags.carray:
        # (carray: C-contiguous, writable and aligned; a dtype instance compares faster)
        return array  # what np.require returns here, without its ~1 us per array
    return np.require(array, dtype, ["C", "W"])


@lru_cache(maxsize=32)
def _degree_tables(p: int, q: int, m: int) -> tuple:
    """``(bary, rounding, tables)`` of degrees (p, q) and psi's degree m: the lattice of
    degree ``p + q + m``, :func:`_rounding` and the kernel's constant tables
    ``(blossom_weight, blossom_target, product_weight, product_target, sub_rows,
    sub_cols, sub_vals, sub_psi)`` (:func:`restriction_tables`,
    :func:`_sparse_subdivision` of degree p + q, :func:`subdivision` of degree m),
    formed once per degree instead of once per call."""
    bary, _, _ = lattice(p + q + m)
    tables = (*restriction_tables(p, q, m), *_sparse_subdivision(p + q), subdivision(m))
    return bary, _rounding(p, q, m), tables


def _kernel_args(patches, patch_u, patch_v, params, corners, reparam, bubble) -> tuple:
    """The kernels' arguments up to ``bubble``, and their last one: the degree-dependent
    tables of :func:`_degree_tables` (the net's magnitudes per patch, the rounding
    allowance's ``amax`` and ``wmax``, are formed in the kernel: nothing about the
    patches is kept between calls)."""
    p, q = patches.degree_u, patches.degree_v
    m = (2 if reparam else 1) + (1 if bubble else 0)
    bary, rounding, tables = _degree_tables(p, q, m)
    return (
        _writable(patches.nets, _F64),
        _writable(patches.u_intervals, _F64),
        _writable(patches.v_intervals, _F64),
        _writable(patch_u, _I64),
        _writable(patch_v, _I64),
        _writable(params, _F64),
        _writable(corners, _F64),
        bary,
        rounding,
        bool(reparam),
        bool(bubble),
    ), tables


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
    threads : at most this many threads (default: numba's setting,
        ``NUMBA_NUM_THREADS``), each running the serial kernel on a quarter of its
        share of the triangles; 1 or a batch under :data:`PARALLEL_MIN` runs serially

    Returns
    -------
    (T,) float, upper bounds by the module's theorem (in exact arithmetic; see its
    note on floating point), inf where the weight test fails; with ``estimate_above``,
    entries above ``estimate_above * split_above`` may be estimates (see above).
    """
    bubble = bool(bubble and reparam)
    if estimate_above and estimate_above < 1.0:
        raise ValueError(f"estimate_above: must be 0 or >= 1, got {estimate_above}")
    count = len(params)
    out = np.empty(count)
    if count == 0:  # no kernel call: its arguments and scratch cost ~7 us
        return out
    head, tables = _kernel_args(patches, patch_u, patch_v, params, corners, reparam, bubble)
    args = (*head, float(split_above), float(estimate_above), tables)
    limit = nb.config.NUMBA_NUM_THREADS
    if threads is not None:
        limit = min(threads, limit)
    if limit <= 1 or count < PARALLEL_MIN:
        _bounds_range(out, 0, count, *args)
        return out
    # the same compiled function on disjoint ranges in threads (it releases the GIL):
    # no second, parallel variant to compile
    step = -(-count // (4 * limit))
    with ThreadPoolExecutor(limit) as pool:
        done = [
            pool.submit(_bounds_range, out, first, min(count, first + step), *args)
            for first in range(0, count, step)
        ]
        for future in done:
            future.result()
    return out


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
    if cells.shape[0] == 0:
        out, reparams = np.empty(0), np.full((0, 2), 0.5)
    else:  # the cells' local coordinates and L's rows are formed in the kernel
        out, reparams = _fan_kernel(
            _writable(patches.nets, _F64),
            _writable(patches.u_intervals, _F64),
            _writable(patches.v_intervals, _F64),
            _writable(patch_u, _I64),
            _writable(patch_v, _I64),
            _writable(cells, _F64),
            _writable(pole, _F64),
            _writable(rim, _F64),
            _writable(pole_low, _BOOL),
            ROUNDING * 4,
            bool(reparam),
            float(split_above),
        )
    return (out, reparams) if return_reparam else out


@nb.njit(cache=True, nogil=True, error_model="numpy", **_LEAF)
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


@nb.njit(cache=True, nogil=True, error_model="numpy", **_LEAF)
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


@nb.njit(cache=True, nogil=True, error_model="numpy", **_LEAF)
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


@nb.njit(cache=True, nogil=True, error_model="numpy", **_LEAF)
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


@nb.njit(cache=True, nogil=True, error_model="numpy")
def _fan_kernel(
    nets, u_int, v_int, patch_u, patch_v, cells, pole, rim, pole_low, rounding, reparam,
    split_above,
):  # pragma: no cover - compiled  # fmt: skip
    """:func:`fan_bounds` per cell, returning ``(bounds, reparams)``: the cell's local
    coordinates in its patch (clamped to [0, 1]) and the bilinear L's rows (``lo`` at
    ``s = 0``, ``hi`` at ``s = 1``: the pole's row and the rim's, by ``pole_low``);
    restrict the patch to the cell (blossoms in u, then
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
    reparams = np.full((count, 2), 0.5)
    su = np.empty((count, 2))
    sv = np.empty((count, 2))
    lo = np.empty((count, 2, 3))  # L's Bernstein coefficients [i, j]: corner (s = i, t = j)
    hi = np.empty((count, 2, 3))
    for f in range(count):
        u0, v0 = u_int[patch_u[f], 0], v_int[patch_v[f], 0]
        du, dv = u_int[patch_u[f], 1] - u0, v_int[patch_v[f], 1] - v0
        for k in range(2):
            su[f, k] = min(1.0, max(0.0, (cells[f, 0, k] - u0) / du))
            sv[f, k] = min(1.0, max(0.0, (cells[f, 1, k] - v0) / dv))
            for d in range(3):
                lo[f, k, d] = pole[f, d] if pole_low[f] else rim[f, k, d]
                hi[f, k, d] = rim[f, k, d] if pole_low[f] else pole[f, d]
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
    return out, reparams
