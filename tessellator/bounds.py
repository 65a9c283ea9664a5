"""Certified bounds on the second derivatives of a *rational* surface.

Theorem (quotient rule in polynomial form). On a rational Bezier patch
``S = A / w`` over ``[0, 1]^2`` (local parameters s, t; ``A`` and ``w`` the
homogeneous numerator and weight polynomials), the functions

    N_ss = w^2 A_ss - 2 w w_s A_s + 2 w_s^2 A - w w_ss A            = w^3 S_ss
    N_st = w^2 A_st - w w_s A_t - w w_t A_s + 2 w_s w_t A - w w_st A = w^3 S_st
    N_tt = w^2 A_tt - 2 w w_t A_t + 2 w_t^2 A - w w_tt A            = w^3 S_tt

are *polynomials* (degree ``3p-2`` or ``3p-1`` in s, similarly in t), so their
exact Bernstein coefficients follow from products and derivatives of the
patch's own control net (:mod:`tessellator.bezier`). By the convex hull
property, for every (s, t) in the patch

    |S_ss| <= max_k |N_ss,k| / min(w^3),   min(w^3) >= max(min_k (w^3)_k, (min_k w_k)^3) > 0,

and, writing ``N_ss`` with the degree of ``w^3`` (exact degree elevation) so that
``S_ss = sum_k B_k N_k / sum_k B_k W_k`` with all ``W_k > 0``, ``S_ss`` is a convex
combination of the ratios ``N_k / W_k`` (the rational convex hull property), hence

    |S_ss| <= max_k |N_ss,k| / W_k.

Both bounds are valid; the smaller is used. The same holds for S_st, S_tt.
A patch on the parameter box ``h_u x h_v`` has
``S_uu = S_ss / h_u^2``, ``S_uv = S_st / (h_u h_v)``, ``S_vv = S_tt / h_v^2``.

Unlike bounding the homogeneous derivative nets alone (which *underestimates*
on the NURBS sphere: 18.7 vs the true 43.9 for |S_uu|), this is a valid upper
bound for every rational patch with positive weights. It converges to the
true supremum as patches are subdivided (Bernstein coefficients, and so the
ratios, converge to function values at O(h^2)), so :func:`derivative_bounds`
subdivides each Bezier patch until the bound stops improving.

Floating point: the coefficients are exact in real arithmetic; computed in
float64 after moving the origin to each patch's centre they carry a relative
rounding error near 1e-14, covered by the safety factor ``1 + 1e-9``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tessellator import bezier
from tessellator.knots import bezier_patches
from tessellator.surface import NurbsSurface

SAFETY = 1.0 + 1e-9


def local_second_derivative_bounds(nets: np.ndarray) -> np.ndarray:
    """Bounds on ``|S_ss|, |S_st|, |S_tt|`` over each unit-square patch.

    Parameters
    ----------
    nets : (..., p + 1, q + 1, 4) homogeneous Bezier control nets

    Returns
    -------
    (..., 3) upper bounds in the patch's local parameters (divide by ``h_u^2``,
    ``h_u h_v`` and ``h_v^2`` for the surface's own parameters).
    """
    w = nets[..., 3:4]
    # move the origin to each patch's centre: same polynomials, less cancellation
    pts = nets[..., :3] / w
    centre = 0.5 * (pts.min(axis=(-3, -2), keepdims=True) + pts.max(axis=(-3, -2), keepdims=True))
    a = nets[..., :3] - w * centre
    d = bezier.derivative
    a_s, a_t = d(a, 0), d(a, 1)
    a_ss, a_st, a_tt = d(a_s, 0), d(a_s, 1), d(a_t, 1)
    w_s, w_t = d(w, 0), d(w, 1)
    w_ss, w_st, w_tt = d(w_s, 0), d(w_s, 1), d(w_t, 1)
    mul = bezier.product
    ww = mul(w, w)
    n_ss = bezier.add(
        (1, mul(ww, a_ss)),
        (-2, mul(mul(w, w_s), a_s)),
        (2, mul(mul(w_s, w_s), a)),
        (-1, mul(mul(w, w_ss), a)),
    )
    n_st = bezier.add(
        (1, mul(ww, a_st)),
        (-1, mul(mul(w, w_s), a_t)),
        (-1, mul(mul(w, w_t), a_s)),
        (2, mul(mul(w_s, w_t), a)),
        (-1, mul(mul(w, w_st), a)),
    )
    n_tt = bezier.add(
        (1, mul(ww, a_tt)),
        (-2, mul(mul(w, w_t), a_t)),
        (2, mul(mul(w_t, w_t), a)),
        (-1, mul(mul(w, w_tt), a)),
    )
    w3 = mul(ww, w)
    lower = np.maximum(bezier.min_value(w3), bezier.min_value(w) ** 3)
    m, n = bezier.degree(w3)
    bounds = []
    for num in (n_ss, n_st, n_tt):
        # two valid bounds; keep the smaller: hull of N over min of w^3, and the
        # rational hull max_k |N_k| / W_k (N and w^3 written with equal degree)
        plain = bezier.max_norm(num) / lower
        ratio = np.linalg.norm(bezier.elevate(num, m, n), axis=-1) / w3[..., 0]
        bounds.append(np.minimum(plain, ratio.max(axis=(-2, -1))))
    return np.stack(bounds, axis=-1) * SAFETY


@dataclass(frozen=True)
class DerivativeBounds:
    """Certified bounds ``D1 >= sup|S_uu|``, ``D2 >= sup|S_uv|``, ``D3 >= sup|S_vv|``.

    ``per_patch`` holds the same three bounds for every Bezier patch
    (s_u, s_v, 3); ``subdivisions`` is the final split count per patch side.
    """

    d_uu: float
    d_uv: float
    d_vv: float
    per_patch: np.ndarray
    subdivisions: int

    @property
    def total(self) -> float:
        """``D1 + 2 D2 + D3`` (the paper's denominator)."""
        return self.d_uu + 2 * self.d_uv + self.d_vv


def derivative_bounds(
    surface: NurbsSurface, max_subdivisions: int = 16, tolerance: float = 0.01
) -> DerivativeBounds:
    """Certified second-derivative bounds of the whole surface (see module docstring).

    Each Bezier patch is split into ``k x k`` sub-patches, k = 1, 2, 4, ...,
    until the largest bound improves by less than ``tolerance`` (relative) or
    ``k`` reaches ``max_subdivisions``. Every level's result is a valid bound;
    the smallest per patch is kept.
    """
    bp = bezier_patches(surface)
    hu = bp.u_intervals[:, 1] - bp.u_intervals[:, 0]
    hv = bp.v_intervals[:, 1] - bp.v_intervals[:, 0]
    scale = np.stack(
        np.broadcast_arrays(1.0 / hu[:, None] ** 2, 1.0 / np.outer(hu, hv), 1.0 / hv[None, :] ** 2),
        axis=-1,
    )
    best = None
    k, used = 1, 1
    while True:
        sub = bezier.subdivide(bp.nets, k, k) if k > 1 else bp.nets[:, :, None, None]
        local = local_second_derivative_bounds(sub)  # (su, sv, k, k, 3)
        level = local.max(axis=(2, 3)) * scale * np.array([k * k, k * k, k * k])
        if best is None:
            best = level
        else:
            previous = best.max()
            best = np.minimum(best, level)
            used = k
            if previous - best.max() <= tolerance * previous:
                break
        if k >= max_subdivisions:
            break
        k *= 2
    d = best.reshape(-1, 3).max(axis=0)
    return DerivativeBounds(float(d[0]), float(d[1]), float(d[2]), best, used)
