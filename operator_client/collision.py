"""Mesh queries the finger-proxy needs, as numba kernels on :mod:`tessellator.aabb` trees.

* :func:`sweep_sphere_triangle` - exact time of impact of a moving sphere on a
  triangle (the Minkowski sum of triangle and ball: two offset faces, three
  edge cylinders, three vertex spheres, as CHAI3D's ``cTriangleArray``).
* :func:`sweep_sphere_tree` - the earliest impact over a whole mesh.
* :func:`near_triangles` - the triangles within a radius of a point, nearest first.
* :func:`contact_triangles` - the nearest triangle and the ones closer than a radius.
* :func:`shaded_normal` - interpolated vertex normal at a point of a triangle.

All work on the plain arrays of one object's :class:`ObjectGeometry` (local
frame, metres). A haptic tick must not pay Python's per-argument cost for
every object, so the per-object arrays are passed to kernels as a row of raw
addresses (:func:`geometry_row`, one row of the world's table) and turned back
into arrays by :func:`object_arrays`; the :class:`operator_client.world.World` keeps the
arrays alive for as long as their addresses are in its table.

Guarantees of the sweep: if the sphere at ``p0`` is at distance >= r from every
triangle, the returned time ``t`` is the first time the sphere touches the mesh
(up to float rounding), so placing the sphere at any ``t' < t`` keeps it out.
A sphere that already overlaps a triangle is stopped (t = 0) only if it moves
towards that triangle, so a proxy pushed slightly inside can always leave.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np
from numba import types
from numba.extending import intrinsic

from tessellator.aabb import (
    box_distance_sq,
    closest_point_on_mesh_triangle,
    closest_point_on_triangle_xyz,
    closest_point_single,
)

#: Columns of a geometry-table row: addresses of these arrays, then m and nodes.
ARRAY_FIELDS = (
    "tri",  # (m, 3, 3) f8 corners
    "face_normals",  # (m, 3) f8 unit face normals
    "corner_normals",  # (m, 3, 3) f8 unit vertex normals at each corner
    "box_lo",  # (k, 3) f8
    "box_hi",  # (k, 3) f8
    "left",  # (k,) i8
    "right",  # (k,) i8
    "start",  # (k,) i8
    "count",  # (k,) i8
    "order",  # (m,) i8
    "nodes",  # (k, NODE_WIDTH) f8, the tree packed one node per 128-byte pair of lines (pack_nodes)
)
TABLE_TRIANGLES = len(ARRAY_FIELDS)
TABLE_NODES = TABLE_TRIANGLES + 1
TABLE_WIDTH = TABLE_NODES + 1
#: a packed node: its box in the node's own orthonormal frame ``(u, v, n)``: lo (3), hi (3)
#: (the min and max of ``u . x``, ``v . x``, ``n . x`` over its vertices ``x``), then left
#: and right child, or for a leaf ``-1 - start`` and ``count`` (as floats, exact below
#: 2**53); on the second cache line the frame's axes ``u`` (3) and ``v`` (3) (``n = u x v``),
#: then padding. The frame is the node's mean-normal frame or the world axes, whichever
#: gives the smaller box (:func:`node_frames`): an axis-aligned box of a tilted patch of
#: slivers reaches far towards a proxy sliding above it, a box in the patch's frame does not.
NODE_WIDTH = 16
N_LO, N_HI, N_A, N_B = 0, 3, 6, 7
N_U, N_V = 8, 11
#: relative widening of a node's box offsets (times the largest vertex coordinate of the
#: node: 25 pm on a 25 mm object), far above the rounding of the offsets and of the queries
SLAB_MARGIN = 1e-9
STACK_SIZE = 128  # tree depth is ~log2(m / 4) < 24 for 20M triangles; both children pushed


@intrinsic
def _address_as_pointer(typingctx, address):  # pragma: no cover - compiled
    """int64 address -> void pointer (for ``numba.carray``)."""
    if not isinstance(address, types.Integer):
        return None

    def codegen(context, builder, signature, args):
        return builder.inttoptr(args[0], context.get_value_type(types.voidptr))

    return types.voidptr(address), codegen


@nb.njit((types.int64[:, ::1], types.int64), cache=True, nogil=True)
def object_arrays(table, k):  # pragma: no cover - compiled
    """The arrays of object ``k`` from its geometry-table row (see ``ARRAY_FIELDS``)."""
    row = table[k]
    m, n = row[TABLE_TRIANGLES], row[TABLE_NODES]
    tri = nb.carray(_address_as_pointer(row[0]), (m, 3, 3), np.float64)
    fn = nb.carray(_address_as_pointer(row[1]), (m, 3), np.float64)
    cn = nb.carray(_address_as_pointer(row[2]), (m, 3, 3), np.float64)
    lo = nb.carray(_address_as_pointer(row[3]), (n, 3), np.float64)
    hi = nb.carray(_address_as_pointer(row[4]), (n, 3), np.float64)
    left = nb.carray(_address_as_pointer(row[5]), (n,), np.int64)
    right = nb.carray(_address_as_pointer(row[6]), (n,), np.int64)
    start = nb.carray(_address_as_pointer(row[7]), (n,), np.int64)
    count = nb.carray(_address_as_pointer(row[8]), (n,), np.int64)
    order = nb.carray(_address_as_pointer(row[9]), (m,), np.int64)
    nodes = nb.carray(_address_as_pointer(row[10]), (n, NODE_WIDTH), np.float64)
    return tri, fn, cn, lo, hi, left, right, start, count, order, nodes


@nb.njit(cache=True, nogil=True, inline="always")
def _edge_hit(px, py, pz, dx, dy, dz, dd, r, reach2, ux, uy, uz, vx, vy, vz):  # pragma: no cover
    """Entry time into the (capless) cylinder of radius r around segment uv; inf if none.

    Works with the unnormalised edge (no square root unless there is a hit);
    ``reach2 = (r + |d|)^2`` rejects edges the segment cannot reach.
    """
    ex, ey, ez = vx - ux, vy - uy, vz - uz
    ee = ex * ex + ey * ey + ez * ez
    if ee <= 0.0:
        return np.inf
    mx, my, mz = px - ux, py - uy, pz - uz
    me = mx * ex + my * ey + mz * ez
    de = dx * ex + dy * ey + dz * ez
    mm = mx * mx + my * my + mz * mz
    # squared distance to the edge's line, times ee: must be reachable and not inside
    qc = mm * ee - me * me
    if qc > reach2 * ee or qc < r * r * ee:
        return np.inf  # out of reach, or already inside the infinite cylinder (ends decide)
    qb = (mx * dx + my * dy + mz * dz) * ee - me * de
    if qb >= 0.0:
        return np.inf  # moving away from the axis
    qa = dd * ee - de * de
    if qa <= 1e-30 * dd * ee:
        return np.inf  # moving along the edge: the end spheres decide
    qc -= r * r * ee
    disc = qb * qb - qa * qc
    if disc < 0.0:
        return np.inf
    t = (-qb - math.sqrt(disc)) / qa
    if t < 0.0:
        return np.inf
    along = me + t * de
    if 0.0 <= along <= ee:
        return t
    return np.inf


@nb.njit(cache=True, nogil=True, inline="always")
def _vertex_hit(px, py, pz, dx, dy, dz, dd, r, reach2, vx, vy, vz):  # pragma: no cover
    """Entry time into the sphere of radius r around v; inf if none."""
    mx, my, mz = px - vx, py - vy, pz - vz
    mm = mx * mx + my * my + mz * mz
    if mm > reach2 or mm < r * r:
        return np.inf  # out of reach, or already overlapping (handled by the caller)
    qb = mx * dx + my * dy + mz * dz
    if qb >= 0.0:
        return np.inf  # moving away
    disc = qb * qb - dd * (mm - r * r)
    if disc < 0.0:
        return np.inf
    t = (-qb - math.sqrt(disc)) / dd
    return t if t >= 0.0 else np.inf


@nb.njit(cache=True, nogil=True, inline="always")
def _box_distance_sq_xyz(px, py, pz, ax, ay, az, bx, by, bz, cx, cy, cz):  # pragma: no cover
    """Squared distance from p to the bounding box of triangle abc (a lower bound)."""
    dist = 0.0
    lo, hi = min(ax, min(bx, cx)), max(ax, max(bx, cx))
    dist += (lo - px) ** 2 if px < lo else ((px - hi) ** 2 if px > hi else 0.0)
    lo, hi = min(ay, min(by, cy)), max(ay, max(by, cy))
    dist += (lo - py) ** 2 if py < lo else ((py - hi) ** 2 if py > hi else 0.0)
    lo, hi = min(az, min(bz, cz)), max(az, max(bz, cz))
    dist += (lo - pz) ** 2 if pz < lo else ((pz - hi) ** 2 if pz > hi else 0.0)
    return dist


#: relative margin of sweep_sphere_triangle's convexity rejection (1e-9 r = 1 pm at r = 1 mm,
#: orders of magnitude above the rounding of the bound)
CONVEX_MARGIN = 1e-9


@nb.njit(cache=True, nogil=True)
def sweep_sphere_triangle(p0, d, r, tri, fn, t, t_max):  # pragma: no cover - compiled
    """First time ``s`` in [0, t_max) at which the sphere ``p0 + s d`` of radius ``r``
    touches triangle ``t`` of ``tri (m, 3, 3)`` (unit normals ``fn (m, 3)``); ``inf``
    if it does not.

    A sphere already closer than ``r`` returns 0 if it moves towards the
    triangle's closest point and ``inf`` otherwise (the distance to a convex set
    is convex along a line, so it can only grow then).
    """
    px, py, pz = p0[0], p0[1], p0[2]
    dx, dy, dz = d[0], d[1], d[2]
    ax, ay, az = tri[t, 0, 0], tri[t, 0, 1], tri[t, 0, 2]
    bx, by, bz = tri[t, 1, 0], tri[t, 1, 1], tri[t, 1, 2]
    cx, cy, cz = tri[t, 2, 0], tri[t, 2, 1], tri[t, 2, 2]
    nx, ny, nz = fn[t, 0], fn[t, 1], fn[t, 2]
    s0 = (px - ax) * nx + (py - ay) * ny + (pz - az) * nz
    sd = dx * nx + dy * ny + dz * nz
    s1 = s0 + t_max * sd
    if (s0 >= r and s1 >= r) or (s0 <= -r and s1 <= -r):
        return np.inf  # never enters the slab |plane distance| < r
    if abs(s0) < r:
        # the closest point q: the overlap case, and a convexity bound that rejects most
        # triangles of a fan under a sliding sphere without the edge and vertex tests
        qx, qy, qz, _ = closest_point_on_triangle_xyz(
            px, py, pz, ax, ay, az, bx, by, bz, cx, cy, cz
        )
        ex, ey, ez = px - qx, py - qy, pz - qz
        e2 = ex * ex + ey * ey + ez * ez
        if e2 < r * r:
            if ex * dx + ey * dy + ez * dz < 0.0:
                return 0.0
            return np.inf
        # the distance from p + s d to the (convex) triangle is a convex function of s, so
        # it is above its tangent at 0: dist(s) >= |e| + s (d . e) / |e|. Clear of r over
        # [0, t_max] (with a margin far above rounding) means no contact at all.
        dist0 = math.sqrt(e2)
        slope = (ex * dx + ey * dy + ez * dz) / dist0
        if dist0 + t_max * min(slope, 0.0) > r * (1.0 + CONVEX_MARGIN):
            return np.inf
    # the two faces offset by +-r: if hit inside the triangle, that is the entry
    if (s0 >= r and sd < 0.0) or (s0 <= -r and sd > 0.0):
        side = 1.0 if s0 > 0.0 else -1.0
        s = (side * r - s0) / sd
        if 0.0 <= s < t_max:
            x = px + s * dx - side * r * nx
            y = py + s * dy - side * r * ny
            z = pz + s * dz - side * r * nz
            # same side of all three edges (edge x (point - edge start) . n >= 0)
            e0 = (
                ((by - ay) * (z - az) - (bz - az) * (y - ay)) * nx
                + ((bz - az) * (x - ax) - (bx - ax) * (z - az)) * ny
                + ((bx - ax) * (y - ay) - (by - ay) * (x - ax)) * nz
            )
            e1 = (
                ((cy - by) * (z - bz) - (cz - bz) * (y - by)) * nx
                + ((cz - bz) * (x - bx) - (cx - bx) * (z - bz)) * ny
                + ((cx - bx) * (y - by) - (cy - by) * (x - bx)) * nz
            )
            e2 = (
                ((ay - cy) * (z - cz) - (az - cz) * (y - cy)) * nx
                + ((az - cz) * (x - cx) - (ax - cx) * (z - cz)) * ny
                + ((ax - cx) * (y - cy) - (ay - cy) * (x - cx)) * nz
            )
            if e0 >= 0.0 and e1 >= 0.0 and e2 >= 0.0:
                return s
    dd = dx * dx + dy * dy + dz * dz
    if dd <= 0.0:
        return np.inf
    reach = r + t_max * math.sqrt(dd)
    reach2 = reach * reach
    best = _edge_hit(px, py, pz, dx, dy, dz, dd, r, reach2, ax, ay, az, bx, by, bz)
    best = min(best, _edge_hit(px, py, pz, dx, dy, dz, dd, r, reach2, bx, by, bz, cx, cy, cz))
    best = min(best, _edge_hit(px, py, pz, dx, dy, dz, dd, r, reach2, cx, cy, cz, ax, ay, az))
    best = min(best, _vertex_hit(px, py, pz, dx, dy, dz, dd, r, reach2, ax, ay, az))
    best = min(best, _vertex_hit(px, py, pz, dx, dy, dz, dd, r, reach2, bx, by, bz))
    best = min(best, _vertex_hit(px, py, pz, dx, dy, dz, dd, r, reach2, cx, cy, cz))
    return best if best < t_max else np.inf


@nb.njit(cache=True, nogil=True, inline="always")
def _node_coords(x, y, z, nodes, node):  # pragma: no cover - compiled
    """``(u . x, v . x, n . x)``: the vector ``(x, y, z)`` in the frame of packed node
    ``node`` (``n = u x v``), the coordinates its box is given in."""
    ux, uy, uz = nodes[node, N_U], nodes[node, N_U + 1], nodes[node, N_U + 2]
    vx, vy, vz = nodes[node, N_V], nodes[node, N_V + 1], nodes[node, N_V + 2]
    nx, ny, nz = uy * vz - uz * vy, uz * vx - ux * vz, ux * vy - uy * vx
    return (
        ux * x + uy * y + uz * z,
        vx * x + vy * y + vz * z,
        nx * x + ny * y + nz * z,
    )


@nb.njit(cache=True, nogil=True, inline="always")
def _slab_entry(p0, d, nodes, node, r, t_max):  # pragma: no cover - compiled
    """Entry time in [0, t_max] of the segment ``p0 + t d`` into the box of packed node
    ``node`` (in its frame) inflated by ``r``; inf if it misses. (The inflated box holds
    every point within ``r`` of the box, so no contact under the node comes earlier.)"""
    pu, pv, pn = _node_coords(p0[0], p0[1], p0[2], nodes, node)
    du, dv, dn = _node_coords(d[0], d[1], d[2], nodes, node)
    t0, t1 = 0.0, t_max
    for k, pk, dk in ((0, pu, du), (1, pv, dv), (2, pn, dn)):
        blo = nodes[node, N_LO + k] - r
        bhi = nodes[node, N_HI + k] + r
        if dk == 0.0:
            if pk < blo or pk > bhi:
                return np.inf
        else:
            inv = 1.0 / dk
            ta = (blo - pk) * inv
            tb = (bhi - pk) * inv
            if ta > tb:
                ta, tb = tb, ta
            t0 = max(t0, ta)
            t1 = min(t1, tb)
            if t0 > t1:
                return np.inf
    return t0


#: relative margin of the capsule-box cull: a box is skipped only when its distance from the
#: segment is above ``r (1 + CAPSULE_MARGIN)`` (1 pm at r = 1 mm, far above the rounding)
CAPSULE_MARGIN = 1e-9


@nb.njit(cache=True, nogil=True, inline="always")
def _box_excess_slope(px, py, pz, dx, dy, dz, s, lx, ly, lz, hx, hy, hz):  # pragma: no cover
    """Half the derivative in ``s`` of the squared distance from ``p + s d`` to the box:
    ``sum_k e_k d_k`` with ``e_k`` the point's excess over the box along axis k."""
    g = 0.0
    for c, dc, lo, hi in (
        (px + s * dx, dx, lx, hx),
        (py + s * dy, dy, ly, hy),
        (pz + s * dz, dz, lz, hz),
    ):
        g += (min(c - lo, 0.0) + max(c - hi, 0.0)) * dc  # (branch-free: both are 0 inside)
    return g


@nb.njit(cache=True, nogil=True, inline="always")
def _point_box_distance_sq(x, y, z, lx, ly, lz, hx, hy, hz):  # pragma: no cover - compiled
    """Squared distance from ``(x, y, z)`` to the box (branch-free: a box test's
    branches are unpredictable, and mispredictions cost more than the arithmetic)."""
    dist = 0.0
    for c, lo, hi in ((x, lx, hx), (y, ly, hy), (z, lz, hz)):
        e = max(max(lo - c, c - hi), 0.0)
        dist += e * e
    return dist


@nb.njit(cache=True, nogil=True, inline="always")
def segment_box_distance_sq(p0, d, t_end, lx, ly, lz, hx, hy, hz):  # pragma: no cover - compiled
    """:func:`segment_box_distance_sq_xyz` of the segment ``p0 + [0, t_end] d``."""
    return segment_box_distance_sq_xyz(
        p0[0], p0[1], p0[2], d[0], d[1], d[2], t_end, lx, ly, lz, hx, hy, hz
    )


@nb.njit(cache=True, nogil=True, inline="always")
def segment_box_distance_sq_xyz(
    px, py, pz, dx, dy, dz, t_end, lx, ly, lz, hx, hy, hz
):  # pragma: no cover - compiled
    """Squared distance from the segment ``p0 + [0, t_end] d`` to the box
    ``[lx, hx] x [ly, hy] x [lz, hz]`` (exact up to rounding).

    ``f(s) = |p0 + s d - box|^2`` is convex and piecewise quadratic in ``s``; its
    pieces meet where a coordinate crosses a face plane (at most 6 knots). ``f'`` is
    nondecreasing, so the minimum lies between the last knot with ``f' < 0`` and the
    first with ``f' >= 0`` (no knot between them: ``f'`` is linear there), at the
    root of ``f'``. Cost: at most 8 evaluations of ``f'``, no sort.
    """
    a, b = 0.0, t_end
    ga = _box_excess_slope(px, py, pz, dx, dy, dz, a, lx, ly, lz, hx, hy, hz)
    if ga >= 0.0:  # moving away from (or along) the box from the start: the start is nearest
        return _point_box_distance_sq(px, py, pz, lx, ly, lz, hx, hy, hz)
    gb = _box_excess_slope(px, py, pz, dx, dy, dz, b, lx, ly, lz, hx, hy, hz)
    if gb <= 0.0:  # still approaching at the end: the end is nearest
        return _point_box_distance_sq(px + b * dx, py + b * dy, pz + b * dz, lx, ly, lz, hx, hy, hz)
    for pc, dc, lo, hi in ((px, dx, lx, hx), (py, dy, ly, hy), (pz, dz, lz, hz)):
        if dc == 0.0:
            continue
        inv = 1.0 / dc
        for bound in (lo, hi):
            s = (bound - pc) * inv
            if a < s < b:
                gs = _box_excess_slope(px, py, pz, dx, dy, dz, s, lx, ly, lz, hx, hy, hz)
                if gs < 0.0:
                    a, ga = s, gs
                else:
                    b, gb = s, gs
    s = a + (b - a) * (-ga / (gb - ga))
    return _point_box_distance_sq(px + s * dx, py + s * dy, pz + s * dz, lx, ly, lz, hx, hy, hz)


@nb.njit(cache=True, nogil=True, inline="always")
def _capsule_may_touch_bounds(
    px, py, pz, dx, dy, dz, t_end, r, lx, ly, lz, hx, hy, hz
):  # pragma: no cover - compiled
    """False only if the capsule (segment ``p + [0, t_end] d``, radius r) misses the
    box ``[lx, hx] x [ly, hy] x [lz, hz]`` (all in one orthonormal frame).

    A box within r of the start is touched (the cheap, common case under a resting
    proxy); the others are decided by the exact segment-box distance
    (:func:`segment_box_distance_sq_xyz`) against ``r`` with a margin ``CAPSULE_MARGIN``.
    (This was a cover of the capsule by at most 8 balls of radius ``r + piece / 2``: a
    sliding sweep of 0.3 mm then tested every box within ~0.4 mm of its path, up to
    20x more triangles than touch the capsule on the dense fans near a pole. Putting
    the ball cover before the exact test as a quick reject measured slower.)
    """
    limit = r * (1.0 + CAPSULE_MARGIN)
    limit2 = limit * limit
    if _point_box_distance_sq(px, py, pz, lx, ly, lz, hx, hy, hz) <= limit2:
        return True
    return (
        segment_box_distance_sq_xyz(px, py, pz, dx, dy, dz, t_end, lx, ly, lz, hx, hy, hz) <= limit2
    )


@nb.njit(cache=True, nogil=True, inline="always")
def _capsule_may_touch_node(p0, d, t_end, r, nodes, node):  # pragma: no cover - compiled
    """:func:`_capsule_may_touch_bounds` for the box of packed node ``node``, in its frame
    (distances are the same in every orthonormal frame)."""
    pu, pv, pn = _node_coords(p0[0], p0[1], p0[2], nodes, node)
    du, dv, dn = _node_coords(d[0], d[1], d[2], nodes, node)
    return _capsule_may_touch_bounds(
        pu,
        pv,
        pn,
        du,
        dv,
        dn,
        t_end,
        r,
        nodes[node, N_LO],
        nodes[node, N_LO + 1],
        nodes[node, N_LO + 2],
        nodes[node, N_HI],
        nodes[node, N_HI + 1],
        nodes[node, N_HI + 2],
    )


@nb.njit(cache=True, nogil=True, inline="always")
def _triangle_box(tri, t):  # pragma: no cover - compiled
    """The bounding box of triangle ``t``: (x, y, z) lows, then (x, y, z) highs."""
    return (
        min(tri[t, 0, 0], min(tri[t, 1, 0], tri[t, 2, 0])),
        min(tri[t, 0, 1], min(tri[t, 1, 1], tri[t, 2, 1])),
        min(tri[t, 0, 2], min(tri[t, 1, 2], tri[t, 2, 2])),
        max(tri[t, 0, 0], max(tri[t, 1, 0], tri[t, 2, 0])),
        max(tri[t, 0, 1], max(tri[t, 1, 1], tri[t, 2, 1])),
        max(tri[t, 0, 2], max(tri[t, 1, 2], tri[t, 2, 2])),
    )


@nb.njit(cache=True, nogil=True, inline="always")
def _capsule_may_touch_triangle(p0, d, t_end, r, tri, t):  # pragma: no cover - compiled
    """:func:`_capsule_may_touch_bounds` for the bounding box of triangle ``t``."""
    x0, y0, z0, x1, y1, z1 = _triangle_box(tri, t)
    return _capsule_may_touch_bounds(
        p0[0], p0[1], p0[2], d[0], d[1], d[2], t_end, r, x0, y0, z0, x1, y1, z1
    )


@nb.njit(cache=True, nogil=True)
def sweep_sphere_tree(p0, d, r, t_max, tri, fn, nodes, order, budget):  # pragma: no cover
    """Earliest impact of the sphere ``p0 + t d`` (radius ``r``, ``t`` in [0, t_max)) on
    the mesh ``tri, fn`` with the packed tree ``nodes, order`` (:func:`pack_nodes`).

    Children are visited in order of entry time, so the first hit is found
    early and prunes everything behind it. Of triangles hit at the same time the one of
    smallest index is returned, whatever the walk's order. Returns (t, triangle, tests):
    ``t = inf`` and triangle -1 if nothing is hit; ``tests`` triangle tests were
    done. Stops early (returning tests > budget) if more than ``budget``
    triangles would be tested; the caller must then not move the sphere.
    """
    stack = np.empty(STACK_SIZE, np.int64)
    entry = np.empty(STACK_SIZE)
    best = t_max
    best_tri = -1
    # what is still searched: times before the best hit, and for a tie with it, at it
    cut = best
    tests = 0
    t_root = _slab_entry(p0, d, nodes, 0, r, best)
    if t_root == np.inf:
        return np.inf, -1, 0
    stack[0] = 0
    entry[0] = t_root
    top = 1
    while top > 0:
        top -= 1
        node = stack[top]
        if entry[top] >= cut:
            continue  # entered only after the best hit so far
        if not _capsule_may_touch_node(p0, d, cut, r, nodes, node):
            continue
        a, b = int(nodes[node, N_A]), int(nodes[node, N_B])
        if a < 0:  # a leaf: triangles order[-1 - a : -1 - a + b]
            for j in range(-1 - a, -1 - a + b):
                t = order[j]
                tests += 1
                if not _capsule_may_touch_triangle(p0, d, cut, r, tri, t):
                    continue
                th = sweep_sphere_triangle(p0, d, r, tri, fn, t, cut)
                if th < best or (th == best and t < best_tri):
                    best, best_tri = th, t
                    cut = np.nextafter(best, np.inf)
            if tests > budget:
                return best, best_tri, tests
            continue
        ta = _slab_entry(p0, d, nodes, a, r, cut)
        tb = _slab_entry(p0, d, nodes, b, r, cut)
        if ta > tb:
            a, b, ta, tb = b, a, tb, ta
        # push the later child first, so the earlier one is searched first
        if tb < cut:
            stack[top], entry[top] = b, tb
            top += 1
        if ta < cut:
            stack[top], entry[top] = a, ta
            top += 1
    if best_tri < 0:
        return np.inf, -1, tests
    return best, best_tri, tests


@nb.njit(cache=True, nogil=True, inline="always")
def _insert_nearest(out_d2, out_tri, out_q, found, cap, dist2, t, x, y, z):  # pragma: no cover
    """Insert triangle ``t`` at squared distance ``dist2`` (closest point ``x, y, z``) into
    the buffers ``out_d2 (cap,)``, ``out_tri (cap,)``, ``out_q (cap, 3)`` kept sorted by
    distance and, at equal distance, by triangle index (so the result does not depend on
    the order the tree is walked in), the first ``found`` filled; when full the last falls
    off (or ``t`` is not inserted, if it would be last). Returns the new ``found``."""
    i = found if found < cap else cap - 1
    if found == cap and (out_d2[i] < dist2 or (out_d2[i] == dist2 and out_tri[i] < t)):
        return found
    while i > 0 and (out_d2[i - 1] > dist2 or (out_d2[i - 1] == dist2 and out_tri[i - 1] > t)):
        out_d2[i] = out_d2[i - 1]
        out_tri[i] = out_tri[i - 1]
        out_q[i, 0] = out_q[i - 1, 0]
        out_q[i, 1] = out_q[i - 1, 1]
        out_q[i, 2] = out_q[i - 1, 2]
        i -= 1
    out_d2[i] = dist2
    out_tri[i] = t
    out_q[i, 0], out_q[i, 1], out_q[i, 2] = x, y, z
    return found + 1 if found < cap else found


@nb.njit(cache=True, nogil=True)
def near_triangles(
    p, radius, tri, fn, lo, hi, left, right, start, count, order, out_tri, out_d2, out_q
):  # pragma: no cover - compiled
    """Triangles closer than ``radius`` to ``p``, nearest first.

    Fills ``out_tri (n,)``, ``out_d2 (n,)`` (squared distances) and ``out_q (n, 3)``
    (closest points) with at most ``n = len(out_tri)`` nearest; returns
    (found, tests).
    """
    cap = out_tri.shape[0]
    stack = np.empty(STACK_SIZE, np.int64)
    stack[0] = 0
    top = 1
    found = 0
    tests = 0
    r2 = radius * radius
    while top > 0:
        top -= 1
        node = stack[top]
        limit = r2 if found < cap else out_d2[cap - 1]
        # (prunes and rejects are strict: a triangle as near as the last one kept may
        # still come first by index)
        if box_distance_sq(p, lo[node], hi[node]) > limit:
            continue
        if left[node] < 0:
            for j in range(start[node], start[node] + count[node]):
                t = order[j]
                tests += 1
                s = (
                    (p[0] - tri[t, 0, 0]) * fn[t, 0]
                    + (p[1] - tri[t, 0, 1]) * fn[t, 1]
                    + (p[2] - tri[t, 0, 2]) * fn[t, 2]
                )
                limit = r2 if found < cap else out_d2[cap - 1]
                if s * s > limit:
                    continue  # the plane alone is too far
                x, y, z, _ = closest_point_on_mesh_triangle(p, tri, t)
                dist2 = (x - p[0]) ** 2 + (y - p[1]) ** 2 + (z - p[2]) ** 2
                if dist2 > limit or dist2 >= r2:
                    continue
                found = _insert_nearest(out_d2, out_tri, out_q, found, cap, dist2, t, x, y, z)
            continue
        l, rr = left[node], right[node]
        # nearer child on top of the stack: the buffer fills with near triangles first
        if box_distance_sq(p, lo[l], hi[l]) <= box_distance_sq(p, lo[rr], hi[rr]):
            stack[top], stack[top + 1] = rr, l
        else:
            stack[top], stack[top + 1] = l, rr
        top += 2
    return found, tests


@nb.njit(cache=True, nogil=True, inline="always")
def _node_distance_sq(p, nodes, node):  # pragma: no cover - compiled
    """Squared distance from ``p`` to the box of packed node ``node`` in its frame (branch-free):
    a lower bound of the squared distance from ``p`` to every triangle under the node.

    Why: every vertex of the node's triangles lies in the box (its offsets along the
    frame's axes are within the box's, widened by ``SLAB_MARGIN``, far above the rounding
    of the dot products), so every point of them (convex combinations) does, and the
    distance to a box in an orthonormal frame is the root of the summed squared excesses.
    """
    su, sv, sn = _node_coords(p[0], p[1], p[2], nodes, node)
    dist = 0.0
    for k, s in ((0, su), (1, sv), (2, sn)):
        e = max(max(nodes[node, N_LO + k] - s, s - nodes[node, N_HI + k]), 0.0)
        dist += e * e
    return dist


@nb.njit(cache=True, nogil=True, inline="always")
def _triangle_box_distance_sq(p, tri, t):  # pragma: no cover - compiled
    """Squared distance from ``p`` to the bounding box of triangle ``t`` (a lower bound of
    its distance, much cheaper than the closest point)."""
    x0, y0, z0, x1, y1, z1 = _triangle_box(tri, t)
    return _point_box_distance_sq(p[0], p[1], p[2], x0, y0, z0, x1, y1, z1)


@nb.njit(cache=True, nogil=True)
def contact_triangles(
    p, radius, overlap, tri, fn, nodes, order, out_tri, out_d2, out_q
):  # pragma: no cover - compiled
    """The nearest triangle closer than ``radius`` to ``p``, and the triangles closer than
    ``overlap``, nearest first: the finger-proxy's gather (its primary contact and the
    triangles the sphere overlaps).

    Fills ``out_tri (n,)``, ``out_d2 (n,)`` (squared distances), ``out_q (n, 3)``
    (closest points); returns (found, tests). Guarantee: entry 0 is the nearest
    triangle within ``radius`` and the entries closer than ``overlap`` are the (at
    most ``n``) nearest such triangles, exactly those :func:`near_triangles` lists
    first, ties by triangle index. Entries at or beyond ``overlap`` other
    than entry 0 may be missing (the prune below does not look for them).

    The difference to :func:`near_triangles` is the prune: a subtree is skipped once
    it is farther than both the nearest triangle so far and ``overlap`` (instead of
    the ``n``-th nearest), which a fan of equidistant slivers under the proxy does
    not otherwise reach; and each node's box distance is computed once (kept on the
    stack with the node).
    """
    cap = out_tri.shape[0]
    stack = np.empty(STACK_SIZE, np.int64)
    stack_d2 = np.empty(STACK_SIZE)
    found = 0
    tests = 0
    r2 = radius * radius
    o2 = overlap * overlap
    limit = r2
    stack[0] = 0
    stack_d2[0] = _node_distance_sq(p, nodes, 0)
    top = 1
    while top > 0:
        top -= 1
        node = stack[top]
        # (prunes and rejects are strict: a triangle exactly as near as the nearest so far
        # still comes first if its index is smaller, see _insert_nearest)
        if stack_d2[top] > limit:
            continue
        a, b = int(nodes[node, N_A]), int(nodes[node, N_B])
        if a < 0:  # a leaf: triangles order[-1 - a : -1 - a + b]
            for j in range(-1 - a, -1 - a + b):
                t = order[j]
                tests += 1
                s = (
                    (p[0] - tri[t, 0, 0]) * fn[t, 0]
                    + (p[1] - tri[t, 0, 1]) * fn[t, 1]
                    + (p[2] - tri[t, 0, 2]) * fn[t, 2]
                )
                if s * s > limit:
                    continue  # the plane alone is too far
                if _triangle_box_distance_sq(p, tri, t) > limit * (1.0 + 1e-12):
                    continue  # its box is (a margin far above the rounding of both)
                x, y, z, _ = closest_point_on_mesh_triangle(p, tri, t)
                dist2 = (x - p[0]) ** 2 + (y - p[1]) ** 2 + (z - p[2]) ** 2
                if dist2 > limit or dist2 >= r2:
                    continue
                found = _insert_nearest(out_d2, out_tri, out_q, found, cap, dist2, t, x, y, z)
                # still wanted: a nearer triangle, and overlapping ones while there is room
                want = max(o2, out_d2[0])
                if found == cap:
                    want = min(want, out_d2[cap - 1])
                limit = min(limit, want)
            continue
        da = _node_distance_sq(p, nodes, a)
        db = _node_distance_sq(p, nodes, b)
        if da > db:
            a, b, da, db = b, a, db, da
        # the nearer child on top of the stack (searched first). (Boxes in the nodes' own
        # frames: on a tilted patch of slivers near a pole, axis-aligned boxes let 5-20x
        # more triangles through, measured, and a plane slab alone separated nothing.)
        if db <= limit:
            stack[top], stack_d2[top] = b, db
            top += 1
        if da <= limit:
            stack[top], stack_d2[top] = a, da
            top += 1
    return found, tests


@nb.njit(cache=True, nogil=True)
def shaded_normal(q, a, b, c, fn, ca, cb, cc, cos_gate):  # pragma: no cover - compiled
    """Force-shading normal at point ``q`` of triangle ``abc``.

    Barycentric (sub-area) blend of the corner normals ``ca, cb, cc``, each
    replaced by the face normal ``fn`` when it is more than ``acos(cos_gate)``
    away from it, so a sharp edge is not smoothed. (CHAI3D gates whole
    triangles at 0.75 rad instead, which makes the normal jump at the gate.)

    Returns (nx, ny, nz, shaded): the unit normal and the share of the blend
    that came from (ungated) vertex normals; 0 means the face is flat shaded.
    """
    w0, w1, w2 = 0.0, 0.0, 0.0
    for i in range(3):
        u = b if i == 0 else (c if i == 1 else a)
        v = c if i == 0 else (a if i == 1 else b)
        ux, uy, uz = u[0] - q[0], u[1] - q[1], u[2] - q[2]
        vx, vy, vz = v[0] - q[0], v[1] - q[1], v[2] - q[2]
        cx = uy * vz - uz * vy
        cy = uz * vx - ux * vz
        cz = ux * vy - uy * vx
        wi = max(0.0, cx * fn[0] + cy * fn[1] + cz * fn[2])  # twice the sub-area opposite i
        if i == 0:
            w0 = wi
        elif i == 1:
            w1 = wi
        else:
            w2 = wi
    total = w0 + w1 + w2
    if total <= 0.0:
        return fn[0], fn[1], fn[2], 0.0
    nx, ny, nz, shaded = 0.0, 0.0, 0.0, 0.0
    for i in range(3):
        cn = ca if i == 0 else (cb if i == 1 else cc)
        wi = (w0 if i == 0 else (w1 if i == 1 else w2)) / total
        dot = cn[0] * fn[0] + cn[1] * fn[1] + cn[2] * fn[2]
        if dot >= cos_gate:
            nx += wi * cn[0]
            ny += wi * cn[1]
            nz += wi * cn[2]
            if dot < 1.0 - 1e-12:
                shaded += wi
        else:
            nx += wi * fn[0]
            ny += wi * fn[1]
            nz += wi * fn[2]
    length = math.sqrt(nx * nx + ny * ny + nz * nz)
    if length <= 0.0:
        return fn[0], fn[1], fn[2], 0.0
    return nx / length, ny / length, nz / length, shaded


@nb.njit(cache=True, nogil=True)
def signed_clearance(
    p, r, tri, fn, cn, lo, hi, left, right, start, count, order
):  # pragma: no cover - compiled
    """Clearance of a sphere at ``p`` from one mesh.

    Returns (clearance, qx, qy, qz, ox, oy, oz): distance from the sphere to the
    mesh (negative if overlapping, and below ``-r`` if the centre is behind the
    surface, i.e. inside the solid), the closest mesh point and the outward
    direction at it (from ``q`` towards where the sphere centre should be).
    Inside/outside is the side of the closest point's interpolated vertex
    normal, so a closed mesh with outward normals is treated as a solid.
    """
    d2, qx, qy, qz, t, _ = closest_point_single(
        p, lo, hi, left, right, start, count, order, tri, np.inf
    )
    if t < 0:
        return np.inf, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0
    q = np.empty(3)
    q[0], q[1], q[2] = qx, qy, qz
    nx, ny, nz, _ = shaded_normal(
        q, tri[t, 0], tri[t, 1], tri[t, 2], fn[t], cn[t, 0], cn[t, 1], cn[t, 2], -2.0
    )
    ex, ey, ez = p[0] - qx, p[1] - qy, p[2] - qz
    dist = math.sqrt(d2)
    side = ex * nx + ey * ny + ez * nz
    if side < 0.0:
        return -dist - r, qx, qy, qz, nx, ny, nz
    if dist > 0.0:
        return dist - r, qx, qy, qz, ex / dist, ey / dist, ez / dist
    return -r, qx, qy, qz, nx, ny, nz


@nb.njit(cache=True, nogil=True, inline="always")
def _frame_of_normal(nx, ny, nz):  # pragma: no cover - compiled
    """Axes ``u, v`` of an orthonormal frame ``(u, v, n)`` for the unit ``n`` (Duff et
    al. 2017, branch-free but for the sign); ``n = (0, 0, 1)`` gives the world axes."""
    sign = 1.0 if nz >= 0.0 else -1.0
    a = -1.0 / (sign + nz)
    b = nx * ny * a
    return 1.0 + sign * nx * nx * a, sign * b, -sign * nx, b, sign + ny * ny * a, -ny


@nb.njit(cache=True, nogil=True)
def _subtree_box(
    nodes, node, left, right, start, count, tri, order, stack, lo, hi
):  # pragma: no cover - compiled
    """Min and max over the vertices under ``node`` of their coordinates in the frame
    stored in ``nodes[node]``, into ``lo, hi (3,)``."""
    for c in range(3):
        lo[c], hi[c] = np.inf, -np.inf
    stack[0] = node
    top = 1
    while top > 0:
        top -= 1
        x = stack[top]
        if left[x] >= 0:
            stack[top], stack[top + 1] = left[x], right[x]
            top += 2
            continue
        for j in range(start[x], start[x] + count[x]):
            t = order[j]
            for w in range(3):
                s0, s1, s2 = _node_coords(tri[t, w, 0], tri[t, w, 1], tri[t, w, 2], nodes, node)
                lo[0], hi[0] = min(lo[0], s0), max(hi[0], s0)
                lo[1], hi[1] = min(lo[1], s1), max(hi[1], s1)
                lo[2], hi[2] = min(lo[2], s2), max(hi[2], s2)


@nb.njit(cache=True, nogil=True)
def node_frames(lo, hi, left, right, start, count, tri, fn, order, nodes):  # pragma: no cover
    """Each node's frame and its box in it, into ``nodes (k, NODE_WIDTH)`` (columns
    ``N_U, N_V`` and ``N_LO, N_HI``; the children columns are left as they are).
    ``lo, hi (k, 3)`` are the nodes' axis-aligned boxes (any boxes holding their vertices).

    The frame is the one of the node's mean normal (the normalised sum of the face
    normals ``fn (m, 3)`` under it, :func:`_frame_of_normal`) or the world axes, whichever
    gives the box of smaller volume (each extent padded by 1e-3 of the largest, so flat
    boxes compare by area). The box's offsets are widened outwards by ``SLAB_MARGIN``
    times the largest vertex coordinate under the node. Any orthonormal frame gives a
    valid box (:func:`_node_distance_sq`); the mean-normal one is thin for a patch of a
    smooth surface, where the axis-aligned box of a tilted patch is not.
    """
    k = left.shape[0]
    sums = np.zeros((k, 3))
    big = np.zeros(k)
    # post-order: children before parents (a node's sum is its children's)
    post = np.empty(k, np.int64)
    stack = np.empty(STACK_SIZE, np.int64)
    stack[0] = 0
    top = 1
    n_post = 0
    while top > 0:
        top -= 1
        node = stack[top]
        post[n_post] = node
        n_post += 1
        if left[node] >= 0:
            stack[top], stack[top + 1] = left[node], right[node]
            top += 2
    for i in range(n_post - 1, -1, -1):
        node = post[i]
        if left[node] < 0:
            for j in range(start[node], start[node] + count[node]):
                t = order[j]
                for c in range(3):
                    sums[node, c] += fn[t, c]
                    for v in range(3):
                        big[node] = max(big[node], abs(tri[t, v, c]))
        else:
            a, b = left[node], right[node]
            for c in range(3):
                sums[node, c] = sums[a, c] + sums[b, c]
            big[node] = max(big[a], big[b])
    lo_w, hi_w = np.empty(3), np.empty(3)
    lo_n, hi_n = np.empty(3), np.empty(3)
    for i in range(n_post):
        node = post[i]
        # the world axes: the tree's own box
        lo_w[:] = lo[node]
        hi_w[:] = hi[node]
        use_world = True
        length = math.sqrt(sums[node, 0] ** 2 + sums[node, 1] ** 2 + sums[node, 2] ** 2)
        if length > 0.0:
            ux, uy, uz, vx, vy, vz = _frame_of_normal(
                sums[node, 0] / length, sums[node, 1] / length, sums[node, 2] / length
            )
            nodes[node, N_U], nodes[node, N_U + 1], nodes[node, N_U + 2] = ux, uy, uz
            nodes[node, N_V], nodes[node, N_V + 1], nodes[node, N_V + 2] = vx, vy, vz
            _subtree_box(nodes, node, left, right, start, count, tri, order, stack, lo_n, hi_n)
            pad = 1e-3 * max(
                max(hi_w[0] - lo_w[0], max(hi_w[1] - lo_w[1], hi_w[2] - lo_w[2])),
                max(hi_n[0] - lo_n[0], max(hi_n[1] - lo_n[1], hi_n[2] - lo_n[2])),
            )
            vol_w, vol_n = 1.0, 1.0
            for c in range(3):
                vol_w *= hi_w[c] - lo_w[c] + pad
                vol_n *= hi_n[c] - lo_n[c] + pad
            use_world = vol_w <= vol_n
        if use_world:
            nodes[node, N_U], nodes[node, N_U + 1], nodes[node, N_U + 2] = 1.0, 0.0, 0.0
            nodes[node, N_V], nodes[node, N_V + 1], nodes[node, N_V + 2] = 0.0, 1.0, 0.0
            lo_n[:] = lo_w
            hi_n[:] = hi_w
        margin = SLAB_MARGIN * big[node]
        for c in range(3):
            nodes[node, N_LO + c] = lo_n[c] - margin
            nodes[node, N_HI + c] = hi_n[c] + margin


def pack_nodes(
    lo: np.ndarray,
    hi: np.ndarray,
    left: np.ndarray,
    right: np.ndarray,
    start: np.ndarray,
    count: np.ndarray,
    tri: np.ndarray,
    fn: np.ndarray,
    order: np.ndarray,
) -> np.ndarray:
    """The tree's nodes packed for the haptic queries: ``(k, NODE_WIDTH)`` float64, one
    node per row and each row on its own 128-byte pair of cache lines (the node's box in
    its own frame, then left and right child, or for a leaf ``-1 - start`` and ``count``;
    on the second line the frame's axes, :func:`node_frames`).

    A query visits a few dozen nodes; with the six arrays of the tree each visit
    touched up to six cache lines, most of them cold in a tick's first query in a new
    part of a big mesh. ``lo, hi (k, 3)`` the axis-aligned boxes (kept where the world
    frame gives the smaller box), ``left, right, start, count (k,)`` int,
    ``tri (m, 3, 3)``, ``fn (m, 3)``, ``order (m,)`` int.
    """
    k = lo.shape[0]
    # over-allocate by one row and start at the first 128-byte boundary
    raw = np.zeros((k + 1) * NODE_WIDTH, np.float64)
    skip = (-raw.ctypes.data % (NODE_WIDTH * 8)) // 8
    nodes = raw[skip : skip + k * NODE_WIDTH].reshape(k, NODE_WIDTH)
    leaf = np.asarray(left) < 0
    nodes[:, N_A] = np.where(leaf, -1 - np.asarray(start), left)
    nodes[:, N_B] = np.where(leaf, count, right)
    node_frames(
        np.ascontiguousarray(lo, np.float64),
        np.ascontiguousarray(hi, np.float64),
        np.ascontiguousarray(left, np.int64),
        np.ascontiguousarray(right, np.int64),
        np.ascontiguousarray(start, np.int64),
        np.ascontiguousarray(count, np.int64),
        np.ascontiguousarray(tri, np.float64),
        np.ascontiguousarray(fn, np.float64),
        np.ascontiguousarray(order, np.int64),
        nodes,
    )
    return nodes


def geometry_row(arrays: dict[str, np.ndarray]) -> np.ndarray:
    """The geometry-table row (int64, ``TABLE_WIDTH``) of one object's arrays.

    Every array must be C-contiguous with the dtype the kernels expect; the
    caller must keep ``arrays`` alive while the row is in use.
    """
    row = np.zeros(TABLE_WIDTH, np.int64)
    for i, key in enumerate(ARRAY_FIELDS):
        arr = arrays[key]
        want = np.int64 if key in ("left", "right", "start", "count", "order") else np.float64
        if arr.dtype != want or not arr.flags.c_contiguous:
            raise ValueError(f"{key}: must be a C-contiguous {np.dtype(want)} array")
        row[i] = arr.ctypes.data
    row[TABLE_TRIANGLES] = arrays["tri"].shape[0]
    row[TABLE_NODES] = arrays["left"].shape[0]
    return row


@nb.njit(cache=True, nogil=True)
def _sweep_one(table, k, p0, d, r, t_max, budget):  # pragma: no cover - compiled
    tri, fn, cn, lo, hi, left, right, start, count, order, nodes = object_arrays(table, k)
    return sweep_sphere_tree(p0, d, r, t_max, tri, fn, nodes, order, budget)


@nb.njit(cache=True, nogil=True)
def _clearance_one(table, k, p, r):  # pragma: no cover - compiled
    tri, fn, cn, lo, hi, left, right, start, count, order, _ = object_arrays(table, k)
    return signed_clearance(p, r, tri, fn, cn, lo, hi, left, right, start, count, order)


def sweep_sphere(
    table: np.ndarray, k: int, p0: np.ndarray, p1: np.ndarray, radius: float
) -> tuple[float, int]:
    """Python entry: first impact ``t`` in [0, 1) of the sphere moving ``p0 -> p1``
    (object ``k``'s local frame) and the triangle hit (``inf, -1`` if none)."""
    p0 = np.ascontiguousarray(p0, np.float64)
    d = np.ascontiguousarray(p1, np.float64) - p0
    t, tri, _ = _sweep_one(table, int(k), p0, d, float(radius), 1.0, 1 << 62)
    return float(t), int(tri)


def clearance(table: np.ndarray, k: int, p: np.ndarray, radius: float) -> tuple[float, np.ndarray]:
    """Python entry: signed clearance of a sphere from object ``k`` (local frame) and the
    outward direction at the closest point (see :func:`signed_clearance`)."""
    c, qx, qy, qz, ox, oy, oz = _clearance_one(
        table, int(k), np.ascontiguousarray(p, np.float64), float(radius)
    )
    return float(c), np.array([ox, oy, oz])
