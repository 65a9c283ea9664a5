"""Cheap *estimate* of each triangle's certified bound (not a bound; it only steers placement).

:func:`tessellator.certify.triangle_bounds` bounds ``|S - M|`` over a parameter
triangle, M the quadratic edge reparametrisation of the flat triangle (certify's
module docstring: ``M(x) = sum_i g_i(b(x)) c_i`` with each edge's ``t_kl`` the
projection of S at the edge's parameter midpoint onto the chord, clamped to
``[1/4, 3/4]``). Its bound exceeds ``sup |S - M|`` only by the Bernstein hull gap
(measured 1.01-1.4x, median 1.14, on the free-form shapes' placements), whereas the
surface's *normal* distance from the flat triangle underestimates ``|S - M|`` by up
to 4x where the parametrisation is uneven (the tangential offset counts in the
bound). So the estimate is ``max |S(x) - M(x)|`` over the sample points
:data:`SAMPLE_BARY` (edge midpoints, the centroid and the three points halfway
between it and the corners), the same M as the kernel's.

No guarantee: the estimate can be below or above the bound; callers calibrate
the ratio bound / estimate on proven triangles and only ever *prove* before
accepting a triangle (:mod:`tessellator.adaptive`).
"""

from __future__ import annotations

import numpy as np

from tessellator.bezier_eval import patch_points
from tessellator.knots import BezierPatches

#: barycentric sample points (s, 3): the three edge midpoints first (they also give t)
SAMPLE_BARY = np.array(
    [
        [0.5, 0.5, 0.0],
        [0.0, 0.5, 0.5],
        [0.5, 0.0, 0.5],
        [1 / 3, 1 / 3, 1 / 3],
        [2 / 3, 1 / 6, 1 / 6],
        [1 / 6, 2 / 3, 1 / 6],
        [1 / 6, 1 / 6, 2 / 3],
    ]
)
_EDGES = ((0, 1), (1, 2), (2, 0))


def triangle_estimates(
    patches: BezierPatches, params: np.ndarray, corners: np.ndarray
) -> np.ndarray:
    """(T,) estimated ``sup |S - M|`` of each triangle (module docstring; not a bound).

    Parameters
    ----------
    patches : the surface's Bezier patches
    params : (T, 3, 2) float, parameter corners (u, v) of each triangle
    corners : (T, 3, 3) float, the flat triangle's vertices
    """
    t_count = params.shape[0]
    if t_count == 0:
        return np.empty(0)
    uv = np.einsum("sc,tcd->std", SAMPLE_BARY, params)  # (s, T, 2)
    surf = patch_points(patches, uv.reshape(-1, 2)).reshape(len(SAMPLE_BARY), t_count, 3)
    # each edge's t: S at the edge's midpoint projected onto its chord, clamped (as certify)
    t = np.empty((3, t_count))
    for e, (k, l) in enumerate(_EDGES):
        chord = corners[:, l] - corners[:, k]
        along = np.einsum("tj,tj->t", surf[e] - corners[:, k], chord)
        t[e] = np.clip(along / np.maximum(np.einsum("tj,tj->t", chord, chord), 1e-300), 0.25, 0.75)
    b0, b1, b2 = (SAMPLE_BARY[:, i, None] for i in range(3))  # (s, 1) each
    t01, t12, t20 = t
    g0 = b0 * (2 * b0 - 1) + 4 * b0 * b1 * (1 - t01) + 4 * b2 * b0 * t20
    g1 = b1 * (2 * b1 - 1) + 4 * b0 * b1 * t01 + 4 * b1 * b2 * (1 - t12)
    g2 = b2 * (2 * b2 - 1) + 4 * b1 * b2 * t12 + 4 * b2 * b0 * (1 - t20)
    mapped = (
        g0[..., None] * corners[None, :, 0]
        + g1[..., None] * corners[None, :, 1]
        + g2[..., None] * corners[None, :, 2]
    )
    return np.sqrt(((surf - mapped) ** 2).sum(axis=2)).max(axis=0)
