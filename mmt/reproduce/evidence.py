"""Evidence for the places where the reference study's error bound is not rigorous.

Two separate flaws (``../shared/research/tessellation.md`` §2.2):

1. **lambda used as the grid step.** The study's ``lambda = 3 sqrt(eps / (D1 + 2 D2 + D3))``
   bounds a triangle's *hypotenuse*; the study then uses it as the grid step (its
   eqs. 5-6, ``n_u = ceil(max u / lambda) + 1``), so the legs are lambda and the
   hypotenuse is sqrt(2) lambda. The sharp rectangle theorem
   (:mod:`tessellator.global_spacing`) gives ``(D1 + 2 D2 + D3) h^2 / 8`` at step h,
   i.e. ``9/8 eps`` at ``h = lambda``, and the bound is attained:
   :func:`paper_step_worst_case` builds the surface that attains it and measures the
   mesh of ``method="paper"`` on it.
2. **Control nets of a rational surface.** The derivative control nets exist for the
   polynomial (homogeneous) surface ``(w x, w y, w z, w)``, not for ``S = A / w``;
   maxima over nets of homogeneous or weight-free points are not bounds of
   ``|S_uu|`` etc. :func:`control_net_bounds` computes those maxima per Bezier patch
   and :func:`sampled_second_derivatives` the suprema sampled on a dense grid
   (exact rational derivatives), so the two can be compared; :func:`naive_paper_mesh`
   builds the study's grid with the net values in place of the bounds.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from tessellator import (
    DerivativeBounds,
    Mesh,
    NurbsSurface,
    bezier_patches,
    derivative_bounds,
    grid_derivatives,
    measure,
    tessellate,
)
from tessellator.global_spacing import grid_vertices, plan_grid
from tessellator.mesh import grid_faces

#: net variants of :func:`control_net_bounds`
NET_VARIANTS = ("homogeneous", "weights_ignored")


def quadratic_bowl(curvature: float, half_width: float) -> NurbsSurface:
    """``S(u, v) = (u, v, c (u^2 + v^2))`` on ``[-L, L]^2`` as one biquadratic Bezier patch.

    Its second derivatives are constant: ``S_uu = S_vv = (0, 0, 2c)``, ``S_uv = 0``,
    so every bound is exact (``D1 = D3 = 2c``, ``D2 = 0``). ``u`` is linear in the
    Bernstein parameter (controls ``-L, 0, L``) and ``u^2`` has controls
    ``L^2, -L^2, L^2``.
    """
    c, half = float(curvature), float(half_width)
    a = np.array([-half, 0.0, half])
    sq = np.array([half * half, -half * half, half * half])
    ctrl = np.empty((3, 3, 3))
    ctrl[:, :, 0] = a[:, None]
    ctrl[:, :, 1] = a[None, :]
    ctrl[:, :, 2] = c * (sq[:, None] + sq[None, :])
    knots = np.array([-half, -half, -half, half, half, half])
    return NurbsSurface(2, 2, knots, knots.copy(), ctrl, np.ones((3, 3)), "quadratic_bowl")


def paper_step_worst_case(eps: float = 0.01, curvature: float = 1.0, cells: int = 21) -> dict:
    """The study's step on the surface that attains the rectangle theorem.

    The bowl :func:`quadratic_bowl` with ``D1 + 2 D2 + D3 = 4c`` gets the paper's step
    ``h = lambda = 3 sqrt(eps / 4c)``; its domain is ``cells * h`` wide with ``cells``
    odd, so one grid cell is centred on the apex. All four corners of that cell sit
    at height ``c h^2 / 2`` and the flat cell lies ``c h^2 / 2 = 9/8 eps`` above the
    apex ``S(0, 0) = 0`` (closed form). The function returns that value, the
    tessellator's own bound for the mesh and the meter's measurement, and the same
    three for the certified ``global`` method.
    """
    if cells % 2 != 1:
        raise ValueError(f"cells: must be odd (a cell centred on the apex), got {cells}")
    # the tessellator's certified D's are exact here up to its safety factor 1 + 1e-9;
    # the width is a hair under ``cells`` steps so that rounding cannot add a cell
    total = derivative_bounds(quadratic_bowl(curvature, 1.0)).total
    step = 3.0 * math.sqrt(eps / total)
    surface = quadratic_bowl(curvature, 0.5 * cells * step * (1.0 - 1e-9))
    step = cells * step * (1.0 - 1e-9) / cells
    out: dict[str, Any] = {
        "eps": eps,
        "curvature": curvature,
        "lambda": step,
        "closed_form_error": curvature * step * step / 2.0,
    }
    for method in ("paper", "global"):
        mesh = tessellate(surface, eps, method)
        report = measure(surface, mesh)
        out[method] = {
            "triangles": mesh.triangles,
            "step": float(max(mesh.stats["steps"][0])),
            "error_bound": float(mesh.stats["error_bound"]),
            "measured_error": report.hausdorff,
            "certified": bool(mesh.stats["certified"]),
        }
    return out


def control_net_bounds(surface: NurbsSurface, variant: str = "homogeneous") -> np.ndarray:
    """Maxima of ``|S_uu|, |S_uv|, |S_vv|`` over derivative control nets, per the study.

    Every Bezier patch (degrees p, q on ``[a, b] x [c, d]``) has the derivative nets
    ``p (p-1) / (b-a)^2 * Delta_u^2 B``, ``p q / ((b-a)(d-c)) * Delta_u Delta_v B`` and
    ``q (q-1) / (d-c)^2 * Delta_v^2 B``. ``variant`` picks B: ``"homogeneous"`` the
    ``(w x, w y, w z)`` part of the homogeneous net, ``"weights_ignored"`` the
    control points as if the surface were not rational. Neither is a bound of the
    rational surface's derivatives (compare :func:`sampled_second_derivatives`).

    Returns (3,) float: ``[D1, D2, D3]``.
    """
    if variant not in NET_VARIANTS:
        raise ValueError(f"variant: choose from {', '.join(NET_VARIANTS)}, got {variant!r}")
    bp = bezier_patches(surface)
    p, q = bp.degree_u, bp.degree_v
    out = np.zeros(3)
    for i, (ua, ub) in enumerate(bp.u_intervals):
        for j, (va, vb) in enumerate(bp.v_intervals):
            net = bp.nets[i, j]
            b = net[..., :3] if variant == "homogeneous" else net[..., :3] / net[..., 3:]
            hu, hv = ub - ua, vb - va
            nets = []
            if p > 1:
                nets.append(p * (p - 1) / hu**2 * (b[2:] - 2 * b[1:-1] + b[:-2]))
            else:
                nets.append(np.zeros((1, 1, 3)))
            nets.append(p * q / (hu * hv) * (b[1:, 1:] - b[1:, :-1] - b[:-1, 1:] + b[:-1, :-1]))
            if q > 1:
                nets.append(q * (q - 1) / hv**2 * (b[:, 2:] - 2 * b[:, 1:-1] + b[:, :-2]))
            else:
                nets.append(np.zeros((1, 1, 3)))
            out = np.maximum(out, [float(np.linalg.norm(n, axis=-1).max()) for n in nets])
    return out


def sampled_second_derivatives(surface: NurbsSurface, n: int = 801) -> np.ndarray:
    """``[max |S_uu|, max |S_uv|, max |S_vv|]`` over an ``n x n`` parameter grid (exact
    rational derivatives): a lower estimate of the suprema, (3,) float."""
    u = np.linspace(*surface.domain_u, n)
    v = np.linspace(*surface.domain_v, n)
    d = grid_derivatives(surface, u, v, 2)
    return np.array([float(np.linalg.norm(d[k], axis=-1).max()) for k in ((2, 0), (1, 1), (0, 2))])


def naive_paper_mesh(surface: NurbsSurface, eps: float, d: np.ndarray) -> Mesh:
    """The study's grid (its step, per knot span) with ``d = [D1, D2, D3]`` taken as the
    bounds: what an implementation using :func:`control_net_bounds` would build."""
    bounds = DerivativeBounds(float(d[0]), float(d[1]), float(d[2]), np.zeros((1, 1, 3)), 1)
    plan = plan_grid(surface, eps, "paper", bounds)
    pts, nrm = grid_vertices(surface, plan)
    rows, cols = pts.shape[:2]
    faces = grid_faces(rows, cols, pts)
    return Mesh(pts.reshape(-1, 3), faces, nrm.reshape(-1, 3), {"step": plan.step_u})


def rational_net_evidence(surface: NurbsSurface, eps: float, samples: int = 10_000) -> dict:
    """Net maxima, sampled suprema and certified bounds of one surface, and the
    measured error of the study's grid built from each net variant."""
    sampled = sampled_second_derivatives(surface)
    certified = derivative_bounds(surface)
    out: dict[str, Any] = {
        "shape": surface.name,
        "eps": eps,
        "sampled": sampled.tolist(),
        "certified": [certified.d_uu, certified.d_uv, certified.d_vv],
    }
    for variant in NET_VARIANTS:
        d = control_net_bounds(surface, variant)
        mesh = naive_paper_mesh(surface, eps, d)
        out[variant] = {
            "bounds": d.tolist(),
            "under": [bool(a < b * (1 - 1e-9)) for a, b in zip(d, sampled, strict=True)],
            "sum_ratio": float((d[0] + 2 * d[1] + d[2]) / (sampled @ [1, 2, 1])),
            "triangles": mesh.triangles,
            "measured_error": measure(surface, mesh, samples=samples).hausdorff,
        }
    return out
