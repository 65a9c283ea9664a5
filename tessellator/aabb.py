"""Axis-aligned bounding-box tree over a triangle mesh, queried by numba kernels.

The tree is built once per mesh and queried many times: by the error meter
(closest point for tens of thousands of samples) and by the haptic loop
(closest point / contact queries at 1 kHz). Kernels are ``nogil`` and cached
on disk, so a query holds no Python lock and costs no compile after the first run.

Layout (plain arrays, shareable through shared memory):

* ``box_lo, box_hi`` : (k, 3) float64 node boxes (padded by ``pad``)
* ``left, right`` : (k,) int64 child node indices, -1 at leaves
* ``start, count`` : (k,) int64 range of the node's triangles in ``order``
* ``order`` : (m,) int64 triangle indices, grouped by leaf
* ``triangles`` : (m, 3, 3) float64 corner coordinates, in original face order

Guarantee: :func:`closest_points` returns, for every query point, the exact
closest point of the mesh (up to float64 rounding): subtrees are skipped only
when their box is farther than the best distance found so far.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba as nb
import numpy as np

LEAF_SIZE = 4


@dataclass(frozen=True)
class AABBTree:
    box_lo: np.ndarray
    box_hi: np.ndarray
    left: np.ndarray
    right: np.ndarray
    start: np.ndarray
    count: np.ndarray
    order: np.ndarray
    triangles: np.ndarray

    @property
    def nodes(self) -> int:
        return int(self.left.shape[0])

    def arrays(self) -> tuple[np.ndarray, ...]:
        return (
            self.box_lo,
            self.box_hi,
            self.left,
            self.right,
            self.start,
            self.count,
            self.order,
            self.triangles,
        )


@nb.njit(cache=True, nogil=True)
def _build(tri, leaf_size, pad):  # pragma: no cover - compiled
    m = tri.shape[0]
    centroid = np.empty((m, 3))
    tlo = np.empty((m, 3))
    thi = np.empty((m, 3))
    for i in range(m):
        for k in range(3):
            a, b, c = tri[i, 0, k], tri[i, 1, k], tri[i, 2, k]
            centroid[i, k] = (a + b + c) / 3.0
            tlo[i, k] = min(a, min(b, c))
            thi[i, k] = max(a, max(b, c))
    order = np.arange(m)
    cap = 2 * m + 1  # a binary tree over m leaves-or-fewer has at most 2m - 1 nodes
    box_lo = np.empty((cap, 3))
    box_hi = np.empty((cap, 3))
    left = np.full(cap, -1, np.int64)
    right = np.full(cap, -1, np.int64)
    start = np.zeros(cap, np.int64)
    count = np.zeros(cap, np.int64)
    n_nodes = 1
    start[0], count[0] = 0, m
    stack = np.empty(cap, np.int64)
    top = 0
    stack[0] = 0
    top = 1
    while top > 0:
        top -= 1
        node = stack[top]
        s, c = start[node], count[node]
        for k in range(3):
            lo, hi = np.inf, -np.inf
            for j in range(s, s + c):
                t = order[j]
                lo = min(lo, tlo[t, k])
                hi = max(hi, thi[t, k])
            box_lo[node, k] = lo - pad
            box_hi[node, k] = hi + pad
        if c <= leaf_size:
            continue
        # split at the median centroid along the longest axis of the centroid box
        axis, ext = 0, -1.0
        for k in range(3):
            lo, hi = np.inf, -np.inf
            for j in range(s, s + c):
                v = centroid[order[j], k]
                lo = min(lo, v)
                hi = max(hi, v)
            if hi - lo > ext:
                ext, axis = hi - lo, k
        keys = np.empty(c)
        for j in range(c):
            keys[j] = centroid[order[s + j], axis]
        perm = np.argsort(keys, kind="mergesort")
        seg = order[s : s + c].copy()
        for j in range(c):
            order[s + j] = seg[perm[j]]
        half = c // 2
        l_node, r_node = n_nodes, n_nodes + 1
        n_nodes += 2
        left[node], right[node] = l_node, r_node
        start[l_node], count[l_node] = s, half
        start[r_node], count[r_node] = s + half, c - half
        stack[top] = l_node
        stack[top + 1] = r_node
        top += 2
    return (
        box_lo[:n_nodes],
        box_hi[:n_nodes],
        left[:n_nodes],
        right[:n_nodes],
        start[:n_nodes],
        count[:n_nodes],
        order,
    )


def build_aabb_tree(
    vertices: np.ndarray, faces: np.ndarray, leaf_size: int = LEAF_SIZE, pad: float = 0.0
) -> AABBTree:
    """Build the tree for a mesh.

    Parameters
    ----------
    vertices : (n, 3) float
    faces : (m, 3) int, m >= 1
    pad : float, every box is inflated by this much (e.g. a proxy radius)
    """
    tri = np.ascontiguousarray(np.asarray(vertices, np.float64)[np.asarray(faces)])
    if tri.shape[0] == 0:
        raise ValueError("faces: the mesh has no triangles")
    parts = _build(tri, int(leaf_size), float(pad))
    return AABBTree(*parts, tri)


@nb.njit(cache=True, nogil=True, inline="always")
def closest_point_on_triangle(p, a, b, c):  # pragma: no cover - compiled
    """Closest point to ``p`` on triangle ``abc`` (arrays of 3); see
    :func:`closest_point_on_triangle_xyz` for the algorithm and the return value."""
    return closest_point_on_triangle_xyz(
        p[0], p[1], p[2], a[0], a[1], a[2], b[0], b[1], b[2], c[0], c[1], c[2]
    )


@nb.njit(cache=True, nogil=True, inline="always")
def box_distance_sq(p, lo, hi):  # pragma: no cover - compiled
    d = 0.0
    for k in range(3):
        if p[k] < lo[k]:
            d += (lo[k] - p[k]) ** 2
        elif p[k] > hi[k]:
            d += (p[k] - hi[k]) ** 2
    return d


@nb.njit(cache=True, nogil=True)
def closest_point_single(
    p, box_lo, box_hi, left, right, start, count, order, tri, max_dist_sq
):  # pragma: no cover - compiled
    """Closest mesh point to ``p`` within ``sqrt(max_dist_sq)``; triangle -1 if none.

    Returns (distance_sq, x, y, z, triangle, region).
    """
    stack = np.empty(128, np.int64)
    top = 1
    stack[0] = 0
    best = max_dist_sq
    bx, by, bz = 0.0, 0.0, 0.0
    bt, br = -1, -1
    while top > 0:
        top -= 1
        node = stack[top]
        if box_distance_sq(p, box_lo[node], box_hi[node]) >= best:
            continue
        if left[node] < 0:
            for j in range(start[node], start[node] + count[node]):
                t = order[j]
                x, y, z, reg = closest_point_on_triangle(p, tri[t, 0], tri[t, 1], tri[t, 2])
                d = (x - p[0]) ** 2 + (y - p[1]) ** 2 + (z - p[2]) ** 2
                if d < best:
                    best, bx, by, bz, bt, br = d, x, y, z, t, reg
            continue
        l, r = left[node], right[node]
        dl = box_distance_sq(p, box_lo[l], box_hi[l])
        dr = box_distance_sq(p, box_lo[r], box_hi[r])
        # push the farther child first so the nearer one is searched first
        if dl < dr:
            stack[top], stack[top + 1] = r, l
        else:
            stack[top], stack[top + 1] = l, r
        top += 2
    return best, bx, by, bz, bt, br


@nb.njit(cache=True, nogil=True, parallel=True)
def _closest_points(
    points, box_lo, box_hi, left, right, start, count, order, tri
):  # pragma: no cover - compiled
    n = points.shape[0]
    dist = np.empty(n)
    closest = np.empty((n, 3))
    face = np.empty(n, np.int64)
    for i in nb.prange(n):
        d, x, y, z, t, _ = closest_point_single(
            points[i], box_lo, box_hi, left, right, start, count, order, tri, np.inf
        )
        dist[i] = np.sqrt(d)
        closest[i, 0], closest[i, 1], closest[i, 2] = x, y, z
        face[i] = t
    return dist, closest, face


def closest_points(tree: AABBTree, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exact closest mesh points.

    Parameters
    ----------
    points : (n, 3) float

    Returns
    -------
    distance : (n,) float
    closest : (n, 3) float
    face : (n,) int, index of the triangle that holds the closest point
    """
    pts = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
    return _closest_points(pts, *tree.arrays())


@nb.njit(cache=True, nogil=True)
def closest_point_on_triangle_xyz(
    px, py, pz, ax, ay, az, bx, by, bz, cx, cy, cz
):  # pragma: no cover - compiled
    """Closest point to ``p`` on triangle ``abc`` (Ericson, Real-Time Collision Detection 5.1.5).

    Scalar arguments: all six dot products are computed up front and no array views are made,
    which lets LLVM keep everything in registers; in a tight loop (the haptic
    kernels) it is several times faster than the array form.
    Returns (x, y, z, region) with region 0 inside, 1-3 at a vertex, 4-6 on an edge.
    """
    abx, aby, abz = bx - ax, by - ay, bz - az
    acx, acy, acz = cx - ax, cy - ay, cz - az
    apx, apy, apz = px - ax, py - ay, pz - az
    bpx, bpy, bpz = px - bx, py - by, pz - bz
    cpx, cpy, cpz = px - cx, py - cy, pz - cz
    d1 = abx * apx + aby * apy + abz * apz
    d2 = acx * apx + acy * apy + acz * apz
    d3 = abx * bpx + aby * bpy + abz * bpz
    d4 = acx * bpx + acy * bpy + acz * bpz
    d5 = abx * cpx + aby * cpy + abz * cpz
    d6 = acx * cpx + acy * cpy + acz * cpz
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    if d1 <= 0.0 and d2 <= 0.0:
        return ax, ay, az, 1
    if d3 >= 0.0 and d4 <= d3:
        return bx, by, bz, 2
    if vc <= 0.0 and d1 >= 0.0 and d3 <= 0.0:
        t = d1 / (d1 - d3) if d1 != d3 else 0.0  # equal only for a zero-length edge
        return ax + t * abx, ay + t * aby, az + t * abz, 4
    if d6 >= 0.0 and d5 <= d6:
        return cx, cy, cz, 3
    if vb <= 0.0 and d2 >= 0.0 and d6 <= 0.0:
        t = d2 / (d2 - d6) if d2 != d6 else 0.0
        return ax + t * acx, ay + t * acy, az + t * acz, 6
    if va <= 0.0 and (d4 - d3) >= 0.0 and (d5 - d6) >= 0.0:
        den = (d4 - d3) + (d5 - d6)
        t = (d4 - d3) / den if den != 0.0 else 0.0
        return bx + t * (cx - bx), by + t * (cy - by), bz + t * (cz - bz), 5
    denom = va + vb + vc
    if denom == 0.0:  # zero-area triangle: fall back to its first vertex
        return ax, ay, az, 1
    v = vb / denom
    w = vc / denom
    return ax + abx * v + acx * w, ay + aby * v + acy * w, az + abz * v + acz * w, 0


@nb.njit(cache=True, nogil=True)
def closest_point_on_mesh_triangle(p, tri, t):  # pragma: no cover - compiled
    """:func:`closest_point_on_triangle_xyz` for ``p (3,)`` and triangle ``t`` of
    ``tri (m, 3, 3)``. Returns (x, y, z, region)."""
    return closest_point_on_triangle_xyz(
        p[0],
        p[1],
        p[2],
        tri[t, 0, 0],
        tri[t, 0, 1],
        tri[t, 0, 2],
        tri[t, 1, 0],
        tri[t, 1, 1],
        tri[t, 1, 2],
        tri[t, 2, 0],
        tri[t, 2, 1],
        tri[t, 2, 2],
    )
