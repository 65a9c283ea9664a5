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
:data:`SAMPLE_BARY` (the edge midpoints and the centroid), the same M as the
kernel's. On the final meshes of bicubic, unclamped and rational53 the bound split
in four (what a triangle near eps gets: certify's ``split_above``) is 1.001-1.05
times the estimate (10th-90th percentile; three more interior points, halfway
between centroid and corners, changed no percentile by more than 0.03 and cost
75 % more).

Guarantee: the estimate is a *lower* bound of certify's bound of the same triangle
(that bound covers ``|S - M|`` everywhere on the triangle, the estimate samples it;
up to rounding), never an upper bound: :mod:`tessellator.adaptive` uses it only to
steer placement (times ``ESTIMATE_RATIO``) and proves every triangle it returns.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from tessellator.bezier_eval import _bernstein
from tessellator.knots import BezierPatches

#: barycentric sample points (s, 3): the three edge midpoints first (they also give t)
SAMPLE_BARY = np.array(
    [
        [0.5, 0.5, 0.0],
        [0.0, 0.5, 0.5],
        [0.5, 0.0, 0.5],
        [1 / 3, 1 / 3, 1 / 3],
    ]
)

#: u-contractions of the net kept by :func:`_estimates` (a ring; a strip of triangles
#: between two rows u = const needs 4 in a patch: its upper row, the diagonals' midpoint
#: and the centroids' two u values; its lower row's edges the strip below evaluated)
_SLOTS = 8


def triangle_estimates(
    patches: BezierPatches,
    patch_u: np.ndarray,
    patch_v: np.ndarray,
    params: np.ndarray,
    corners: np.ndarray,
    faces: np.ndarray | None = None,
) -> np.ndarray:
    """(T,) estimated ``sup |S - M|`` of each triangle (module docstring; not a bound).

    Parameters
    ----------
    patches : the surface's Bezier patches
    patch_u, patch_v : (T,) int, the patch that contains each triangle
    params : (T, 3, 2) float, parameter corners (u, v) of each triangle
    corners : (T, 3, 3) float, the flat triangle's vertices
    faces : (T, 3) int or None; if given, ``params`` (n, 2) and ``corners`` (n, 3) are
        per vertex and each triangle's corners are these rows (no gathered copies; the
        same numbers as ``params[faces], corners[faces]``)
    """
    if faces is None:
        params = np.ascontiguousarray(params, np.float64).reshape(-1, 2)
        corners = np.ascontiguousarray(corners, np.float64).reshape(-1, 3)
        faces = np.arange(len(params), dtype=np.int64).reshape(-1, 3)
    return _estimates(
        np.ascontiguousarray(patches.nets),
        np.ascontiguousarray(patches.u_intervals),
        np.ascontiguousarray(patches.v_intervals),
        np.ascontiguousarray(patch_u, np.int64),
        np.ascontiguousarray(patch_v, np.int64),
        np.ascontiguousarray(params, np.float64),
        np.ascontiguousarray(corners, np.float64),
        np.ascontiguousarray(faces, np.int64),
        SAMPLE_BARY,
    )


@nb.njit(cache=True, nogil=True)
def _estimates(nets, u_int, v_int, patch_u, patch_v, uv, xyz, faces, bary):  # pragma: no cover
    """:func:`triangle_estimates` in one pass: per triangle (corners ``faces[f]`` of the
    vertices ``uv`` (n, 2), ``xyz`` (n, 3)), S at the sample points (the first three:
    edge midpoints), each edge's clamped t, then ``max |S - M|``.

    An edge midpoint's S depends only on the edge's two vertices and the patch (its
    parameters ``0.5 a + 0.5 b``: the same sum in either order), so a triangle takes it
    from a neighbour that evaluated it in the same patch: edges between consecutive
    vertices (a row's edges) from a table by their lower vertex, others (the zipper's
    diagonals) from the previous triangle (~35 % fewer evaluations).

    Each evaluation sums the homogeneous net over u first, ``N_j = sum_i B_i(u) P_ij``
    ((q + 1, 4) numbers, kept in a ring of :data:`_SLOTS` by (u, patch): the samples of
    triangles between two rows u = const take a few u values), then over v, ``S = sum_j
    B_j(v) N_j``: a degree-q Bernstein and 4 (q + 1) multiply-adds where the u-value is
    kept. The value depends only on (u, v, patch), not on what the ring holds; it is the
    plain double sum's up to rounding (tests/test_fine_estimate.py keeps that kernel:
    within 1e-12 of the surface's size)."""
    p = nets.shape[2] - 1
    q = nets.shape[3] - 1
    m = faces.shape[0]
    n_s = bary.shape[0]
    params = np.empty((3, 2))
    corners = np.empty((3, 3))
    bu = np.empty(p + 1)
    bv = np.empty(q + 1)
    surf = np.empty((n_s, 3))
    t = np.empty(3)
    out = np.empty(m)
    # the first three samples are the midpoints of edges (0, 1), (1, 2), (2, 0)?
    shared = n_s >= 3
    for s in range(min(n_s, 3)):
        for a in range(3):
            want = 0.5 if a == s or a == (s + 1) % 3 else 0.0
            shared = shared and bary[s, a] == want
    n_vert = uv.shape[0] if shared else 0
    row_pt = np.empty((n_vert, 3))  # S at the midpoint of edge (k, k + 1) ...
    row_patch = np.full((n_vert, 2), -1, np.int64)  # ... evaluated in this patch
    prev_edges = np.full((3, 4), -1, np.int64)  # the previous triangle's (lo, hi, iu, iv)
    prev_pt = np.empty((3, 3))
    cur_edges = np.empty((3, 4), np.int64)
    ring = np.empty((_SLOTS, q + 1, 4))  # the net summed over i at ring_u (patch ring_patch)
    ring_u = np.zeros(_SLOTS)
    ring_patch = np.full((_SLOTS, 2), -1, np.int64)  # (-1: empty)
    fill = 0  # the slot a new u takes (the oldest)
    for f in range(m):
        for a in range(3):
            params[a, 0], params[a, 1] = uv[faces[f, a], 0], uv[faces[f, a], 1]
            for d in range(3):
                corners[a, d] = xyz[faces[f, a], d]
        iu, iv = patch_u[f], patch_v[f]
        u0, hu = u_int[iu, 0], u_int[iu, 1] - u_int[iu, 0]
        v0, hv = v_int[iv, 0], v_int[iv, 1] - v_int[iv, 0]
        lo = hi = -1
        for s in range(n_s):
            if shared and s < 3:
                ka, kb = faces[f, s], faces[f, (s + 1) % 3]
                lo, hi = min(ka, kb), max(ka, kb)
                cur_edges[s, 0], cur_edges[s, 1], cur_edges[s, 2], cur_edges[s, 3] = lo, hi, iu, iv
                if hi == lo + 1 and row_patch[lo, 0] == iu and row_patch[lo, 1] == iv:
                    for d in range(3):
                        surf[s, d] = row_pt[lo, d]
                    continue
                found = False
                for e in range(3):
                    if (
                        prev_edges[e, 0] == lo
                        and prev_edges[e, 1] == hi
                        and prev_edges[e, 2] == iu
                        and prev_edges[e, 3] == iv
                    ):
                        for d in range(3):
                            surf[s, d] = prev_pt[e, d]
                        found = True
                        break
                if found:
                    continue
            u = bary[s, 0] * params[0, 0] + bary[s, 1] * params[1, 0]
            u += bary[s, 2] * params[2, 0]
            v = bary[s, 0] * params[0, 1] + bary[s, 1] * params[1, 1]
            v += bary[s, 2] * params[2, 1]
            w = -1  # the ring's slot of (u, iu, iv)
            for c in range(_SLOTS):
                if ring_u[c] == u and ring_patch[c, 0] == iu and ring_patch[c, 1] == iv:
                    w = c
                    break
            if w < 0:
                w = fill
                fill = (fill + 1) % _SLOTS
                ring_u[w], ring_patch[w, 0], ring_patch[w, 1] = u, iu, iv
                _bernstein(p, min(1.0, max(0.0, (u - u0) / hu)), bu)
                for j in range(q + 1):
                    a0 = a1 = a2 = a3 = 0.0
                    for i in range(p + 1):
                        a0 += bu[i] * nets[iu, iv, i, j, 0]
                        a1 += bu[i] * nets[iu, iv, i, j, 1]
                        a2 += bu[i] * nets[iu, iv, i, j, 2]
                        a3 += bu[i] * nets[iu, iv, i, j, 3]
                    ring[w, j, 0], ring[w, j, 1], ring[w, j, 2], ring[w, j, 3] = a0, a1, a2, a3
            _bernstein(q, min(1.0, max(0.0, (v - v0) / hv)), bv)
            a0 = a1 = a2 = a3 = 0.0
            for j in range(q + 1):
                a0 += bv[j] * ring[w, j, 0]
                a1 += bv[j] * ring[w, j, 1]
                a2 += bv[j] * ring[w, j, 2]
                a3 += bv[j] * ring[w, j, 3]
            surf[s, 0], surf[s, 1], surf[s, 2] = a0 / a3, a1 / a3, a2 / a3
            if shared and s < 3 and hi == lo + 1:
                row_pt[lo, 0], row_pt[lo, 1], row_pt[lo, 2] = surf[s, 0], surf[s, 1], surf[s, 2]
                row_patch[lo, 0], row_patch[lo, 1] = iu, iv
        if shared:
            for e in range(3):
                for c in range(4):
                    prev_edges[e, c] = cur_edges[e, c]
                for d in range(3):
                    prev_pt[e, d] = surf[e, d]
        for e in range(3):  # edges (0, 1), (1, 2), (2, 0)
            k, l = e, (e + 1) % 3
            along = 0.0
            length2 = 0.0
            for d in range(3):
                chord = corners[l, d] - corners[k, d]
                along += (surf[e, d] - corners[k, d]) * chord
                length2 += chord * chord
            t[e] = min(0.75, max(0.25, along / max(length2, 1e-300)))
        best = 0.0
        for s in range(n_s):
            b0, b1, b2 = bary[s, 0], bary[s, 1], bary[s, 2]
            g0 = b0 * (2 * b0 - 1) + 4 * b0 * b1 * (1 - t[0]) + 4 * b2 * b0 * t[2]
            g1 = b1 * (2 * b1 - 1) + 4 * b0 * b1 * t[0] + 4 * b1 * b2 * (1 - t[1])
            g2 = b2 * (2 * b2 - 1) + 4 * b1 * b2 * t[1] + 4 * b2 * b0 * (1 - t[2])
            dist2 = 0.0
            for d in range(3):
                r = surf[s, d] - (g0 * corners[0, d] + g1 * corners[1, d])
                r -= g2 * corners[2, d]
                dist2 += r * r
            best = max(best, dist2)
        out[f] = math.sqrt(best)
    return out
