"""Tensor-product Bernstein polynomials on ``[0, 1]^2``, batched.

A polynomial patch is an array ``(..., m + 1, n + 1, c)``: Bernstein
coefficients of degree ``(m, n)`` with ``c`` components, batched over the
leading axes. These are the operations the certified bounds are built from:

* :func:`derivative` - exact derivative in Bernstein form (degree drops by one);
* :func:`product` - exact product (degrees add);
* :func:`elevate` / :func:`add` - common degree, then sum;
* :func:`split_matrices` / :func:`subdivide` - exact restriction to sub-squares.

The guarantee everything rests on is the **convex hull property**: a Bernstein
polynomial is a convex combination of its coefficients, so for every (s, t) in
the unit square ``|f(s, t)| <= max_k |b_k|`` (any norm), and
``min_k b_k <= f <= max_k b_k`` for scalars.
"""

from __future__ import annotations

from functools import lru_cache
from math import comb

import numpy as np


def degree(poly: np.ndarray) -> tuple[int, int]:
    return poly.shape[-3] - 1, poly.shape[-2] - 1


def derivative(poly: np.ndarray, axis: int) -> np.ndarray:
    """d/ds (axis 0) or d/dt (axis 1) on the unit square, in Bernstein form.

    The derivative of a degree-0 direction is the zero polynomial of degree 0.
    """
    ax = poly.ndim - 3 + axis
    m = poly.shape[ax] - 1
    if m == 0:
        return np.zeros_like(poly)
    hi = np.take(poly, np.arange(1, m + 1), axis=ax)
    lo = np.take(poly, np.arange(0, m), axis=ax)
    return m * (hi - lo)


@lru_cache(maxsize=256)
def _elevation_matrix(m: int, r: int) -> np.ndarray:
    e = np.zeros((m + r + 1, m + 1))
    for i in range(m + r + 1):
        for j in range(max(0, i - r), min(m, i) + 1):
            e[i, j] = comb(m, j) * comb(r, i - j) / comb(m + r, i)
    return e


def elevate(poly: np.ndarray, m: int, n: int) -> np.ndarray:
    """The same polynomial written with degree ``(m, n)`` (at least its own)."""
    pm, pn = degree(poly)
    out = poly
    if m > pm:
        out = np.einsum("ij,...jkc->...ikc", _elevation_matrix(pm, m - pm), out)
    if n > pn:
        out = np.einsum("ij,...kjc->...kic", _elevation_matrix(pn, n - pn), out)
    return out


def add(*terms: tuple[float, np.ndarray]) -> np.ndarray:
    """``sum(c * poly)`` over ``(c, poly)`` pairs, after elevating to a common degree."""
    m = max(degree(p)[0] for _, p in terms)
    n = max(degree(p)[1] for _, p in terms)
    return sum(c * elevate(p, m, n) for c, p in terms)


@lru_cache(maxsize=256)
def _binomials(m: int) -> np.ndarray:
    return np.array([comb(m, i) for i in range(m + 1)], dtype=float)


def product(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Exact product of two patches; components broadcast (e.g. scalar ``c=1`` times vector).

    In the scaled basis ``C(m, i) s^i (1-s)^(m-i)`` a product is a convolution
    of coefficient arrays; the result is divided back by ``C(m1 + m2, k)``.
    """
    (m1, n1), (m2, n2) = degree(a), degree(b)
    sa = a * _binomials(m1)[:, None, None] * _binomials(n1)[None, :, None]
    sb = b * _binomials(m2)[:, None, None] * _binomials(n2)[None, :, None]
    lead = np.broadcast_shapes(a.shape[:-3], b.shape[:-3])
    comp = np.broadcast_shapes(a.shape[-1:], b.shape[-1:])
    out = np.zeros(lead + (m1 + m2 + 1, n1 + n2 + 1) + comp)
    for i in range(m1 + 1):
        for j in range(n1 + 1):
            out[..., i : i + m2 + 1, j : j + n2 + 1, :] += sa[..., i : i + 1, j : j + 1, :] * sb
    out /= _binomials(m1 + m2)[:, None, None] * _binomials(n1 + n2)[None, :, None]
    return out


@lru_cache(maxsize=256)
def split_matrices(m: int, k: int) -> np.ndarray:
    """(k, m + 1, m + 1) matrices mapping Bernstein coefficients on [0, 1] to
    those on each ``[j / k, (j + 1) / k]`` (exact restriction)."""
    mats = np.empty((k, m + 1, m + 1))
    for j in range(k):
        a, b = j / k, (j + 1) / k
        mats[j] = _restriction_matrix(m, a, b)
    return mats


def _restriction_matrix(m: int, a: float, b: float) -> np.ndarray:
    """Matrix R with coeffs on [a, b] = R @ coeffs on [0, 1] (blossoming)."""
    # Column j is the restriction of the j-th Bernstein polynomial: apply de
    # Casteljau blossoms P(a^(m-i), b^i) to the unit coefficient vector.
    eye = np.eye(m + 1)
    out = np.empty((m + 1, m + 1))
    for i in range(m + 1):
        args = [a] * (m - i) + [b] * i
        d = eye.copy()
        for r, t in enumerate(args, start=1):
            d[: m + 1 - r] = (1.0 - t) * d[: m + 1 - r] + t * d[1 : m + 2 - r]
        out[i] = d[0]
    return out


def restrict(poly: np.ndarray, su: tuple[float, float], sv: tuple[float, float]) -> np.ndarray:
    """Bernstein coefficients of ``poly`` restricted to ``[su0, su1] x [sv0, sv1]``."""
    m, n = degree(poly)
    ru = _restriction_matrix(m, *su)
    rv = _restriction_matrix(n, *sv)
    return np.einsum("ij,...jkc,lk->...ilc", ru, poly, rv)


def subdivide(poly: np.ndarray, ku: int, kv: int) -> np.ndarray:
    """Split every patch into ``ku x kv`` equal sub-patches.

    (..., m+1, n+1, c) -> (..., ku, kv, m+1, n+1, c); sub-patch (i, j) covers
    ``[i/ku, (i+1)/ku] x [j/kv, (j+1)/kv]``.
    """
    m, n = degree(poly)
    mu = split_matrices(m, ku)
    mv = split_matrices(n, kv)
    return np.einsum("aij,...jkc,blk->...abilc", mu, poly, mv)


def max_norm(poly: np.ndarray) -> np.ndarray:
    """Upper bound of ``|f|`` (Euclidean over components) on the square: (...,)."""
    return np.sqrt(np.max(np.sum(poly * poly, axis=-1), axis=(-2, -1)))


def min_value(poly: np.ndarray) -> np.ndarray:
    """Lower bound of a scalar patch (c = 1) on the square: (...,)."""
    return np.min(poly[..., 0], axis=(-2, -1))


def restriction_matrices(m: int, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N, m + 1, m + 1) matrices restricting degree-m Bernstein coefficients on [0, 1]
    to each ``[a_k, b_k]`` (blossoms ``P(a^(m-i), b^i)``, batched)."""
    a = np.asarray(a, float)
    b = np.asarray(b, float)
    out = np.empty((a.size, m + 1, m + 1))
    for i in range(m + 1):
        d = np.broadcast_to(np.eye(m + 1), (a.size, m + 1, m + 1)).copy()
        for r in range(1, m + 1):
            t = (a if r <= m - i else b)[:, None, None]
            d[:, : m + 1 - r] = (1.0 - t) * d[:, : m + 1 - r] + t * d[:, 1 : m + 2 - r]
        out[:, i] = d[:, 0]
    return out


def restrict_many(polys: np.ndarray, su: np.ndarray, sv: np.ndarray) -> np.ndarray:
    """Restrict patch k of ``polys`` (N, m+1, n+1, c) to ``su[k] x sv[k]`` (intervals in [0, 1])."""
    m, n = degree(polys)
    ru = restriction_matrices(m, su[:, 0], su[:, 1])
    rv = restriction_matrices(n, sv[:, 0], sv[:, 1])
    return np.einsum("nij,njkc,nlk->nilc", ru, polys, rv)
