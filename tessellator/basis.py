"""B-spline basis functions, vectorised over parameters.

Everything here is Cox-de Boor (Piegl & Tiller, *The NURBS Book*, A2.1-A2.3)
written over numpy arrays of parameters instead of one parameter at a time.
"""

from __future__ import annotations

import numba as nb
import numpy as np
import scipy.sparse as sp


def find_spans(knots: np.ndarray, degree: int, n_ctrl: int, params: np.ndarray) -> np.ndarray:
    """Knot-span index of each parameter.

    Parameters
    ----------
    knots : (n_ctrl + degree + 1,) float
    params : (m,) float, clamped into the valid span ``[knots[degree], knots[n_ctrl]]``

    Returns
    -------
    spans : (m,) int, each ``i`` in ``[degree, n_ctrl - 1]`` with
        ``knots[i] <= u < knots[i + 1]`` and a non-empty span; the right end of
        the valid span maps to the last non-empty span.
    """
    return _find_spans(
        np.ascontiguousarray(knots, dtype=np.float64),
        int(degree),
        int(n_ctrl),
        np.ascontiguousarray(params, dtype=np.float64).reshape(-1),
    ).reshape(np.shape(params))


@nb.njit(cache=True, nogil=True)
def _find_spans(knots, p, n, params):  # pragma: no cover - compiled
    """:func:`find_spans` in one compiled pass (one call instead of a dozen numpy ones)."""
    lo, hi = knots[p], knots[n]
    last = p
    for i in range(p, n):  # the last non-empty span of the valid range
        if knots[i] < knots[i + 1]:
            last = i
    spans = np.empty(params.shape[0], np.int64)
    for t in range(params.shape[0]):
        x = min(max(params[t], lo), hi)
        s = np.searchsorted(knots, x, side="right") - 1
        s = min(max(s, p), n - 1)
        spans[t] = last if knots[s] == knots[s + 1] else s
    return spans


def basis_derivatives(
    knots: np.ndarray, degree: int, spans: np.ndarray, params: np.ndarray, order: int
) -> np.ndarray:
    """Non-zero basis functions and their derivatives (P&T A2.3, vectorised).

    Returns
    -------
    ders : (m, order + 1, degree + 1) float
        ``ders[j, k, r]`` is the k-th derivative of ``N_{span_j - degree + r}`` at ``params[j]``.
        Derivatives above ``degree`` are zero.
    """
    return _basis_derivatives(
        np.ascontiguousarray(knots, dtype=np.float64),
        int(degree),
        np.ascontiguousarray(spans, dtype=np.int64),
        np.ascontiguousarray(params, dtype=np.float64),
        int(order),
    )


@nb.njit(cache=True, nogil=True)
def _basis_derivatives(knots, p, spans, u, order):  # pragma: no cover - compiled
    """:func:`basis_derivatives`, one parameter at a time (P&T A2.3 as printed)."""
    m = u.shape[0]
    ders = np.zeros((m, order + 1, p + 1))
    left = np.empty(p + 1)
    right = np.empty(p + 1)
    ndu = np.empty((p + 1, p + 1))
    a = np.empty((2, p + 1))
    top = min(order, p)
    for t in range(m):
        x = u[t]
        span = spans[t]
        ndu[0, 0] = 1.0
        for j in range(1, p + 1):
            left[j] = x - knots[span + 1 - j]
            right[j] = knots[span + j] - x
            saved = 0.0
            for r in range(j):
                # lower triangle: knot differences, strictly positive on a non-empty span
                ndu[j, r] = right[r + 1] + left[j - r]
                temp = ndu[r, j - 1] / ndu[j, r]
                ndu[r, j] = saved + right[r + 1] * temp
                saved = left[j - r] * temp
            ndu[j, j] = saved
        for r in range(p + 1):
            ders[t, 0, r] = ndu[r, p]
        for r in range(p + 1):
            s1, s2 = 0, 1
            for c in range(p + 1):
                a[0, c] = 0.0
                a[1, c] = 0.0
            a[0, 0] = 1.0
            for k in range(1, top + 1):
                d = 0.0
                rk, pk = r - k, p - k
                if r >= k:
                    a[s2, 0] = a[s1, 0] / ndu[pk + 1, rk]
                    d = a[s2, 0] * ndu[rk, pk]
                j1 = 1 if rk >= -1 else -rk
                j2 = k - 1 if r - 1 <= pk else p - r
                for j in range(j1, j2 + 1):
                    a[s2, j] = (a[s1, j] - a[s1, j - 1]) / ndu[pk + 1, rk + j]
                    d += a[s2, j] * ndu[rk + j, pk]
                if r <= pk:
                    a[s2, k] = -a[s1, k - 1] / ndu[pk + 1, r]
                    d += a[s2, k] * ndu[r, pk]
                ders[t, k, r] = d
                s1, s2 = s2, s1
        factor = float(p)
        for k in range(1, top + 1):
            for r in range(p + 1):
                ders[t, k, r] *= factor
            factor *= p - k
    return ders


def basis_matrices(
    knots: np.ndarray, degree: int, n_ctrl: int, params: np.ndarray, order: int = 0
) -> list[sp.csr_matrix]:
    """Sparse basis matrices ``B_k`` with ``B_k[j, i] = N_i^{(k)}(params[j])``, k = 0..order.

    Each row has ``degree + 1`` non-zeros, so ``B_k @ P`` evaluates the k-th
    derivative of a spline with coefficients ``P`` at every parameter.
    """
    params = np.asarray(params, dtype=np.float64)
    spans = find_spans(knots, degree, n_ctrl, params)
    ders = basis_derivatives(
        knots, degree, spans, np.clip(params, knots[degree], knots[n_ctrl]), order
    )
    m = params.shape[0]
    rows = np.repeat(np.arange(m), degree + 1)
    cols = (spans[:, None] - degree + np.arange(degree + 1)[None, :]).ravel()
    return [
        sp.csr_matrix((ders[:, k, :].ravel(), (rows, cols)), shape=(m, n_ctrl))
        for k in range(order + 1)
    ]
