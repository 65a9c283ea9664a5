"""Rational surface evaluation: points, derivatives and exact normals.

Two layouts, one rational step:

* :func:`grid_derivatives` - tensor grid ``u x v`` by sparse basis matrices and
  two matrix products per homogeneous coordinate (the fast path: tessellation
  grids and dense sampling).
* :func:`derivatives` - scattered ``(u_j, v_j)`` pairs by local basis values and
  an einsum over each point's ``(p+1) x (q+1)`` control block (Newton iterations,
  random samples).

Both produce homogeneous derivatives ``A^{(k,l)}`` of ``S^w = (w x, w y, w z, w)``
and hand them to :func:`rational_derivatives` (Leibniz rule, P&T A4.4).
"""

from __future__ import annotations

from math import comb

import numpy as np

from tessellator.basis import basis_derivatives, basis_matrices, find_spans
from tessellator.surface import NurbsSurface

Derivs = dict[tuple[int, int], np.ndarray]


def _orders(order: int) -> list[tuple[int, int]]:
    return [(k, l) for k in range(order + 1) for l in range(order + 1 - k)]


def rational_derivatives(hom: Derivs, order: int) -> Derivs:
    """Derivatives of ``S = A / w`` from homogeneous derivatives.

    Parameters
    ----------
    hom : {(k, l): (..., 4) float} for all ``k + l <= order``

    Returns
    -------
    {(k, l): (..., 3) float}: ``d^{k+l} S / du^k dv^l``.
    """
    w = hom[(0, 0)][..., 3:4]
    out: Derivs = {}
    for k, l in _orders(order):
        v = hom[(k, l)][..., :3].copy()
        for j in range(1, l + 1):
            v -= comb(l, j) * hom[(0, j)][..., 3:4] * out[(k, l - j)]
        for i in range(1, k + 1):
            v -= comb(k, i) * hom[(i, 0)][..., 3:4] * out[(k - i, l)]
            for j in range(1, l + 1):
                v -= comb(k, i) * comb(l, j) * hom[(i, j)][..., 3:4] * out[(k - i, l - j)]
        out[(k, l)] = v / w
    return out


def grid_homogeneous(surface: NurbsSurface, u: np.ndarray, v: np.ndarray, order: int) -> Derivs:
    """Homogeneous derivatives on the tensor grid ``u x v``: {(k, l): (len(u), len(v), 4)}."""
    n_u, n_v = surface.shape
    bu = basis_matrices(surface.knots_u, surface.degree_u, n_u, u, order)
    bv = basis_matrices(surface.knots_v, surface.degree_v, n_v, v, order)
    pw = surface.homogeneous.reshape(n_u, n_v * 4)
    out: Derivs = {}
    for k in range(order + 1):
        rows = (bu[k] @ pw).reshape(len(u), n_v, 4).transpose(1, 0, 2).reshape(n_v, -1)
        for l in range(order + 1 - k):
            grid = (bv[l] @ rows).reshape(len(v), len(u), 4)
            out[(k, l)] = grid.transpose(1, 0, 2)
    return out


def grid_derivatives(surface: NurbsSurface, u: np.ndarray, v: np.ndarray, order: int = 0) -> Derivs:
    """Derivatives of S on the tensor grid: {(k, l): (len(u), len(v), 3)} for ``k + l <= order``."""
    return rational_derivatives(
        grid_homogeneous(surface, np.asarray(u, float), np.asarray(v, float), order), order
    )


def grid_points(surface: NurbsSurface, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """(len(u), len(v), 3) surface points on the tensor grid."""
    hom = grid_homogeneous(surface, np.asarray(u, float), np.asarray(v, float), 0)[(0, 0)]
    return hom[..., :3] / hom[..., 3:4]


_CHUNK = 65536


def derivatives(surface: NurbsSurface, u: np.ndarray, v: np.ndarray, order: int = 0) -> Derivs:
    """Derivatives of S at scattered parameters.

    Parameters
    ----------
    u, v : (m,) float, clamped into the valid spans

    Returns
    -------
    {(k, l): (m, 3) float} for ``k + l <= order``.
    """
    u = np.clip(np.asarray(u, float).ravel(), *surface.domain_u)
    v = np.clip(np.asarray(v, float).ravel(), *surface.domain_v)
    m = u.shape[0]
    out: Derivs = {key: np.empty((m, 3)) for key in _orders(order)}
    p, q = surface.degree_u, surface.degree_v
    n_u, n_v = surface.shape
    pw = surface.homogeneous
    ar_p, ar_q = np.arange(p + 1), np.arange(q + 1)
    for start in range(0, m, _CHUNK):
        sl = slice(start, min(start + _CHUNK, m))
        su = find_spans(surface.knots_u, p, n_u, u[sl])
        sv = find_spans(surface.knots_v, q, n_v, v[sl])
        nu = basis_derivatives(surface.knots_u, p, su, u[sl], order)
        nv = basis_derivatives(surface.knots_v, q, sv, v[sl], order)
        iu = (su[:, None] - p + ar_p)[:, :, None]
        iv = (sv[:, None] - q + ar_q)[:, None, :]
        block = pw[iu, iv]  # (c, p+1, q+1, 4)
        hom = {
            (k, l): np.einsum("ca,cb,cabd->cd", nu[:, k], nv[:, l], block, optimize=True)
            for k, l in _orders(order)
        }
        for key, val in rational_derivatives(hom, order).items():
            out[key][sl] = val
    return out


def points(surface: NurbsSurface, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """(m, 3) surface points at scattered parameters."""
    return derivatives(surface, u, v, 0)[(0, 0)]


def _unit_normals(su: np.ndarray, sv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit ``S_u x S_v`` and a mask of points where it is undefined."""
    n = np.cross(su, sv)
    length = np.linalg.norm(n, axis=-1)
    scale = np.einsum("...i,...i->...", su, su) + np.einsum("...i,...i->...", sv, sv)
    degenerate = length <= 1e-10 * scale + 1e-300
    safe = np.where(degenerate, 1.0, length)
    return n / safe[..., None], degenerate


def _nudged(values: np.ndarray, domain: tuple[float, float]) -> np.ndarray:
    lo, hi = domain
    step = 1e-7 * (hi - lo)
    return np.where(values < 0.5 * (lo + hi), values + step, values - step)


def normals(surface: NurbsSurface, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """(m, 3) exact unit normals ``S_u x S_v / |S_u x S_v|`` at scattered parameters.

    Where the normal is undefined by the cross product (a collapsed boundary, e.g.
    the pole of a revolved surface) it is taken at a parameter nudged by 1e-7 of
    the span towards the interior: on a surface that is smooth there this is the
    limit normal to about 1e-7 rad. Points whose nudged normal is still
    undefined get a zero vector.
    """
    u = np.asarray(u, float).ravel()
    v = np.asarray(v, float).ravel()
    d = derivatives(surface, u, v, 1)
    n, bad = _unit_normals(d[(1, 0)], d[(0, 1)])
    if np.any(bad):
        d2 = derivatives(
            surface, _nudged(u[bad], surface.domain_u), _nudged(v[bad], surface.domain_v), 1
        )
        n2, bad2 = _unit_normals(d2[(1, 0)], d2[(0, 1)])
        n2[bad2] = 0.0
        n[bad] = n2
    return n


def grid_normals(
    surface: NurbsSurface, u: np.ndarray, v: np.ndarray, first: Derivs | None = None
) -> np.ndarray:
    """(len(u), len(v), 3) exact unit normals on a tensor grid (see :func:`normals`).

    ``first`` may pass already computed grid derivatives containing (1, 0) and (0, 1).
    """
    d = first if first is not None else grid_derivatives(surface, u, v, 1)
    n, bad = _unit_normals(d[(1, 0)], d[(0, 1)])
    if np.any(bad):
        iu, iv = np.nonzero(bad)
        n[iu, iv] = normals(surface, np.asarray(u)[iu], np.asarray(v)[iv])
    return n
