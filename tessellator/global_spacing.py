"""Global-spacing tessellation: one parameter step pair ``(h_u, h_v)`` for the whole surface.

Theorem (linear interpolation on a rectangle split by a diagonal; sharp
constant, cf. Waldron, SIAM J. Numer. Anal. 1998). Let S be C^2 on a cell
``[u0, u0 + h_u] x [v0, v0 + h_v]`` with ``|S_uu| <= D1``, ``|S_uv| <= D2``,
``|S_vv| <= D3`` there, and let L be the piecewise-linear interpolant of S at
the cell corners on the two triangles cut by either diagonal. Then

    max |S(u, v) - L(u, v)| <= (D1 h_u^2 + 2 D2 h_u h_v + D3 h_v^2) / 8.

Proof: for x in a triangle with barycentric weights l_i at corners p_i,
``L(x) - S(x) = sum_i l_i * int_0^1 (1 - t) D^2S(x + t (p_i - x))[p_i - x]^2 dt``
(the gradient terms cancel because ``sum_i l_i (p_i - x) = 0``). Projecting on
the error direction and bounding the Hessian terms gives
``|L - S| <= 1/2 * (D1 Var_u + 2 D2 sqrt(Var_u Var_v) + D3 Var_v)`` with the
barycentric variances ``Var_u <= h_u^2 / 4``, ``Var_v <= h_v^2 / 4`` (each
coordinate takes only two values on a right triangle). It is attained by
``S = (u^2 + v^2) / 2`` at the diagonal midpoint.

Consequences used here:

* Every surface point ``S(u, v)`` lies within the bound of the mesh point
  ``L(u, v)`` and vice versa, so the **two-sided Hausdorff distance** between
  surface and mesh is at most the bound.
* Cells never straddle a knot (each knot span is divided on its own), so S is a
  polynomial-over-polynomial, C-infinity, inside every cell; C^0 knot lines are
  grid lines. ``D1, D2, D3`` come from :func:`tessellator.bounds.derivative_bounds`
  (rigorous for rational patches).
* Collapsing the zero-length edges at a pole to one vertex removes only
  triangles whose image is a segment already on the mesh, so the bound holds.

``method="paper"`` uses the reference study's step ``h = 3 sqrt(eps / (D1 + 2 D2 + D3))``
in both directions. That formula bounds a triangle's *hypotenuse*; used as the
grid step the theorem above only gives ``9/8 eps`` in the worst case, so those
meshes are reported as **not certified** (their ``error_bound`` is the theorem's
value at the paper's step, which can exceed eps).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from tessellator.bounds import DerivativeBounds, derivative_bounds
from tessellator.evaluate import grid_derivatives, grid_normals
from tessellator.knots import span_params
from tessellator.surface import NurbsSurface


@dataclass(frozen=True)
class GridPlan:
    """Where the grid lines go and what the theorem guarantees for them."""

    u: np.ndarray  # (n_u,) grid parameters, every knot included
    v: np.ndarray  # (n_v,)
    step_u: float  # largest actual step
    step_v: float
    error_bound: float
    bounds: DerivativeBounds

    @property
    def cells(self) -> int:
        return (len(self.u) - 1) * (len(self.v) - 1)


def rectangle_bound(bounds: DerivativeBounds, hu: float, hv: float) -> float:
    """``(D1 hu^2 + 2 D2 hu hv + D3 hv^2) / 8``, the sharp rectangle error bound."""
    return (bounds.d_uu * hu * hu + 2 * bounds.d_uv * hu * hv + bounds.d_vv * hv * hv) / 8.0


def _spans(surface: NurbsSurface, direction: str) -> np.ndarray:
    return np.diff(surface.breakpoints(direction))


def _count(lengths: np.ndarray, h: float) -> np.ndarray:
    """Intervals per knot span for a step of at most ``h`` (one per span if h is infinite)."""
    if not math.isfinite(h):
        return np.ones(lengths.shape, dtype=np.int64)
    return np.maximum(1, np.ceil(lengths / h - 1e-12)).astype(np.int64)


def _actual_step(lengths: np.ndarray, h: float) -> float:
    return float(np.max(lengths / _count(lengths, h)))


def _max_hv(b: DerivativeBounds, hu: float, eps: float) -> float:
    """Largest ``hv`` with ``rectangle_bound(hu, hv) <= eps`` (inf if unconstrained, 0 if none)."""
    budget = 8.0 * eps - b.d_uu * hu * hu
    if budget <= 0:
        return 0.0
    if b.d_vv > 0:
        lin = b.d_uv * hu
        return (-lin + math.sqrt(lin * lin + b.d_vv * budget)) / b.d_vv
    if b.d_uv > 0:
        return budget / (2.0 * b.d_uv * hu)
    return math.inf


def choose_steps(
    b: DerivativeBounds, lu: np.ndarray, lv: np.ndarray, eps: float
) -> tuple[float, float]:
    """Anisotropic steps with ``rectangle_bound <= eps`` and (nearly) fewest cells.

    Scans ``h_u`` over a geometric ladder (ratio 1.02), takes for each the
    largest admissible ``h_v`` given the *actual* u-step after rounding span
    counts up, and keeps the pair with the fewest cells.
    """
    top_u = float(lu.max())
    if b.d_uu > 0:
        top_u = min(top_u, math.sqrt(8.0 * eps / b.d_uu))
    best = (math.inf, top_u, math.inf)
    for k in range(400):
        hu = top_u * 1.02 ** (-k)
        hu_act = _actual_step(lu, hu)
        hv = _max_hv(b, hu_act, eps)
        if hv <= 0:
            continue
        cells = int(_count(lu, hu).sum()) * int(_count(lv, hv).sum())
        if cells < best[0]:
            best = (cells, hu, hv)
    return best[1], best[2]


def plan_grid(
    surface: NurbsSurface,
    eps: float,
    method: str = "global",
    bounds: DerivativeBounds | None = None,
) -> GridPlan:
    """Grid parameters for ``method`` in {"global", "paper"} at tolerance ``eps``."""
    b = bounds or derivative_bounds(surface)
    lu, lv = _spans(surface, "u"), _spans(surface, "v")
    if method == "paper":
        total = b.total
        hu = hv = 3.0 * math.sqrt(eps / total) if total > 0 else math.inf
    elif method == "global":
        hu, hv = choose_steps(b, lu, lv, eps)
    else:
        raise ValueError(f"unknown grid method {method!r}")
    u = span_params(surface.breakpoints("u"), _count(lu, hu))
    v = span_params(surface.breakpoints("v"), _count(lv, hv))
    su, sv = _actual_step(lu, hu), _actual_step(lv, hv)
    return GridPlan(u, v, su, sv, rectangle_bound(b, su, sv), b)


def predicted_cells(
    surface: NurbsSurface, eps: float, method: str, bounds: DerivativeBounds
) -> int:
    """Cells of the grid :func:`plan_grid` would build, without building it."""
    lu, lv = _spans(surface, "u"), _spans(surface, "v")
    if method == "paper":
        hu = hv = 3.0 * math.sqrt(eps / bounds.total) if bounds.total > 0 else math.inf
    else:
        hu, hv = choose_steps(bounds, lu, lv, eps)
    return int(_count(lu, hu).sum()) * int(_count(lv, hv).sum())


def grid_vertices(surface: NurbsSurface, plan: GridPlan) -> tuple[np.ndarray, np.ndarray]:
    """(n_u, n_v, 3) points and exact unit normals on the plan's grid."""
    d = grid_derivatives(surface, plan.u, plan.v, 1)
    return d[(0, 0)], grid_normals(surface, plan.u, plan.v, first=d)
