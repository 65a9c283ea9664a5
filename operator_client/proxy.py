"""Finger-proxy (god-object) rendering on triangle meshes, with friction and force shading.

The proxy is a sphere of radius ``r`` that follows the device position (the
*goal*) but never enters an object (Zilles & Salisbury 1995; Ruspini et al.
1997; CHAI3D's ``cAlgorithmFingerProxy``). Each tick (:func:`proxy_step`, one
numba call for all objects) iterates these stage kernels, each a function of
its own (tests/test_proxy_stages.py tests them one by one), until the proxy
stops moving or ``iterations`` is reached:

1. **Gather** (:func:`gather_constraints`): the constraint set is re-derived
   from the *closest features at the proxy's current position* after every
   move - the nearest triangle within ``r + reach`` (the *primary*
   contact, slot 0; a proxy that slid along a tangent plane off a convex
   surface is up to its last move above it) plus every triangle the proxy
   touches (closer than ``r + TOUCH gap``, which includes triangles a model
   update moved into it). Each is the plane ``n . x >= n . q + r + gap``
   through the closest point ``q``, ``n`` from ``q`` to the proxy (a face,
   edge or vertex contact alike). Planes of points the proxy has left are
   therefore dropped, never carried along: on a smooth non-convex (saddle)
   surface old planes would meet at a point that pins the proxy.
2. **Shade** (:func:`shade_goal`, per object): with the goal behind the
   primary plane, the goal is first projected onto the plane through the
   proxy whose normal is the interpolated vertex normal, then (step 3) onto
   the true plane - the two projections of Ruspini / CHAI3D.
3. **Project** (:func:`project_onto_constraints`, and :func:`settle_target`
   when the sweep of step 5 finds the target blocked): the exact
   minimum-distance point to the goal subject to the planes (active sets of
   at most 3: plane, edge line, vertex point); where that target lies inside
   the offset surface (a concave curve rising ahead of a tangent plane), the
   plane of the target's own closest feature is added and the goal projected
   again, up to ``SETTLE_ROUNDS`` times until the target moves less than
   ``STILL gap``, and the settled target is swept again: it lies on the
   offset surface, so one sweep covers a whole tick's travel instead of the
   ``sqrt(2 rho gap)`` a tangent plane allows.
4. **Friction** (:func:`friction_target`): with penetration depth
   ``|x - goal|`` and tangential travel ``|x - proxy|``, the proxy sticks
   while travel <= mu_s * depth; once slipping it trails ``x`` on the dynamic
   cone (mu_d * depth). A tick in which a slipping proxy does not move ends
   the slip, so restarting after a rest takes mu_s * N again.
5. **Sweep** (:func:`sweep_proxy`) the proxy sphere to that target against
   every mesh (exact continuous collision, :mod:`operator_client.collision`);
   on a hit it stops ``gap`` short, the constraints are gathered again where
   it stopped (plus the hit plane) and the next iteration goes on from there.
   A free move ends the tick (converged) unless the proxy has lifted off its
   primary surface; then the next iteration settles it back onto it.
6. **Force** (:func:`contact_force`) ``F = K (proxy - goal) - B (v . n) n``
   with K, B the mean of the touched objects' materials; the normal force
   never pulls (F . n >= 0).

Because the proxy only ever moves along swept segments that are free, it
cannot pass through a surface, whatever the speed or thickness of the
feature.

Units: metres, newtons, seconds (the world is in SI, see :mod:`operator_client.world`).
"""

from __future__ import annotations

import math
from collections import namedtuple

import numba as nb
import numpy as np
from numba import types

from operator_client.collision import (
    contact_triangles,
    object_arrays,
    shaded_normal,
    signed_clearance,
    sweep_sphere_tree,
)
from operator_client.world import (
    F_DAMPING,
    F_DYNAMIC,
    F_POS,
    F_PRESENT,
    F_SHADING,
    F_STATIC,
    F_STIFFNESS,
    World,
)
from protocol.errors import UserError
from tessellator.aabb import closest_point_on_mesh_triangle

MAX_CONSTRAINTS = 6  # planes kept per iteration (3 are enough for a point; more for fine meshes)
NEAR_MAX = 8  # triangles gathered per object per iteration
SETTLE_ROUNDS = 3  # re-projections of a target that lies inside the offset surface

# Multiples of the gap (named, so each tolerance says what it is for)
TOUCH = 2.0  # a plane whose residual is below TOUCH * gap is touched (active)
DUPLICATE = 0.5  # planes with one normal and offsets within DUPLICATE * gap are one plane
FEASIBLE = 0.25  # the projection's feasibility tolerance
STILL = 1e-3  # a proxy move shorter than STILL * gap is no move
REST = 2.0  # depenetrate puts the sphere at r + REST * gap from the surface
MIN_GLANCE = 0.05  # the stop-short distance along a glancing sweep uses cos >= this

# params
P_RADIUS = 0
P_GAP = 1
P_SHADE_COS = 2
P_HYSTERESIS = 3
P_ITERATIONS = 4
P_BUDGET = 5
P_VELOCITY_TAU = 6
P_NEAR = 7
N_PARAMS = 8

# io: state carried between ticks and outputs of the last tick
IO_PROXY = 0  # 3
IO_SLIPPING = 3
IO_FORCE = 4  # 3
IO_ACTIVE = 7  # active constraints
IO_DEPTH = 8  # |proxy - goal| when in contact, m
IO_NORMAL = 9  # 3, mean active constraint normal
IO_STIFFNESS = 12
IO_TESTS = 13  # triangle tests this tick
IO_OVER_BUDGET = 14  # 1 if the tick hit the test budget (the proxy then stays put)
IO_ITERATIONS = 15
IO_PREV_GOAL = 16  # 3
IO_VELOCITY = 19  # 3, filtered goal velocity
IO_HAS_PREV = 22
IO_PRIMARY = 23  # object of the primary contact, -1 if none
IO_SHADED = 24  # 1 if force shading bent the goal this tick
IO_CONSTRAINTS = 25  # planes considered in the last iteration
IO_CONVERGED = 26  # 1 if the proxy stopped moving before the iteration limit
IO_SIZE = 32

# constraint rows: cs (MAX_CONSTRAINTS, C_WIDTH) float64
C_N = 0  # 3, unit normal (world)
C_D = 3  # offset: the plane is n . x >= d
C_OBJ = 4  # object index
C_TRI = 5  # triangle index
C_Q = 6  # 3, closest point in the object's frame
C_WIDTH = 9

#: The arrays of one object (collision.object_arrays), by name instead of an 11-value unpack.
MeshView = namedtuple(
    "MeshView",
    ["tri", "fn", "cnr", "lo", "hi", "left", "right", "start", "count", "order", "nodes"],
)


_F2 = types.float64[:, ::1]
_F1 = types.float64[::1]
_f8 = types.float64
_i8 = types.int64


@nb.njit(cache=True, nogil=True)
def mesh_view(table, k):  # pragma: no cover - compiled
    """:class:`MeshView` of object ``k``."""
    tri, fn, cnr, lo, hi, left, right, start, count, order, nodes = object_arrays(table, k)
    return MeshView(tri, fn, cnr, lo, hi, left, right, start, count, order, nodes)


# explicit signatures: stop numba compiling a copy per literal argument (-1, 0, True)
@nb.njit((_F1, _F2, _i8, _F1), cache=True, nogil=True)
def _to_local(p, frames, k, out):  # pragma: no cover - compiled
    ex = p[0] - frames[k, 9]
    ey = p[1] - frames[k, 10]
    ez = p[2] - frames[k, 11]
    for j in range(3):
        out[j] = frames[k, j] * ex + frames[k, 3 + j] * ey + frames[k, 6 + j] * ez


@nb.njit((_F1, _F2, _i8, _F1), cache=True, nogil=True)
def _dir_to_local(d, frames, k, out):  # pragma: no cover - compiled
    for j in range(3):
        out[j] = frames[k, j] * d[0] + frames[k, 3 + j] * d[1] + frames[k, 6 + j] * d[2]


@nb.njit((_F2, _i8, _f8, _f8, _f8), cache=True, nogil=True)
def _rotate(frames, k, x, y, z):  # pragma: no cover - compiled
    return (
        frames[k, 0] * x + frames[k, 1] * y + frames[k, 2] * z,
        frames[k, 3] * x + frames[k, 4] * y + frames[k, 5] * z,
        frames[k, 6] * x + frames[k, 7] * y + frames[k, 8] * z,
    )


@nb.njit(cache=True, nogil=True)
def residual(cs, i, x0, x1, x2):  # pragma: no cover - compiled
    """``n_i . x - d_i`` (m): how far ``x`` is on the free side of plane ``i``."""
    return cs[i, 0] * x0 + cs[i, 1] * x1 + cs[i, 2] * x2 - cs[i, C_D]


@nb.njit(cache=True, nogil=True)
def add_plane(cs, nc, row, replace, dup, p):  # pragma: no cover - compiled
    """Insert constraint ``row (C_WIDTH,)`` into ``cs[:nc]`` unless it duplicates one
    (same normal, offset within ``dup``; ``replace`` then overwrites it). When full,
    ``replace`` evicts the plane farthest from ``p`` (never the primary, slot 0).
    Returns the new count."""
    slot = -1
    for j in range(nc):
        dot = cs[j, 0] * row[0] + cs[j, 1] * row[1] + cs[j, 2] * row[2]
        if dot > 1.0 - 1e-9 and abs(cs[j, C_D] - row[C_D]) < dup:
            if not replace:
                return nc
            slot = j
            break
    if slot < 0:
        if nc < cs.shape[0]:
            slot = nc
            nc += 1
        elif replace:
            worst = -np.inf
            for j in range(1, nc):
                res = residual(cs, j, p[0], p[1], p[2])
                if res > worst:
                    worst, slot = res, j
        else:
            return nc
    cs[slot, :] = row
    return nc


@nb.njit(cache=True, nogil=True)
def contact_row(x, frames, table, k, t, q, r, gap, row):  # pragma: no cover - compiled
    """Fill ``row`` with the plane of a sphere at ``x`` (world) touching triangle ``t`` of
    object ``k`` at local point ``q``: ``n`` from ``q`` towards ``x``, offset ``r + gap``."""
    m = mesh_view(table, k)
    xl = np.empty(3)
    _to_local(x, frames, k, xl)
    e0, e1, e2 = xl[0] - q[0], xl[1] - q[1], xl[2] - q[2]
    dist = math.sqrt(e0 * e0 + e1 * e1 + e2 * e2)
    if dist > 1e-9 * r:
        nl0, nl1, nl2 = e0 / dist, e1 / dist, e2 / dist
    else:
        nl0, nl1, nl2 = m.fn[t, 0], m.fn[t, 1], m.fn[t, 2]
    n0, n1, n2 = _rotate(frames, k, nl0, nl1, nl2)
    w0, w1, w2 = _rotate(frames, k, q[0], q[1], q[2])
    w0 += frames[k, 9]
    w1 += frames[k, 10]
    w2 += frames[k, 11]
    row[0], row[1], row[2] = n0, n1, n2
    row[C_D] = n0 * w0 + n1 * w1 + n2 * w2 + r + gap
    row[C_OBJ] = k
    row[C_TRI] = t
    row[C_Q], row[C_Q + 1], row[C_Q + 2] = q[0], q[1], q[2]


@nb.njit(cache=True, nogil=True)
def _near(m, pl, radius, overlap, buf_tri, buf_d2, buf_q):  # pragma: no cover - compiled
    """:func:`collision.contact_triangles` on mesh ``m``: the nearest triangle within
    ``radius`` of ``pl`` and the ones closer than ``overlap``."""
    return contact_triangles(
        pl,
        radius,
        overlap,
        m.tri,
        m.fn,
        m.nodes,
        m.order,
        buf_tri,
        buf_d2,
        buf_q,
    )


@nb.njit(cache=True, nogil=True)
def _signed_clearance(m, pl, r):  # pragma: no cover - compiled
    return signed_clearance(
        pl, r, m.tri, m.fn, m.cnr, m.lo, m.hi, m.left, m.right, m.start, m.count, m.order
    )


@nb.njit(cache=True, nogil=True)
def gather_constraints(p, table, frames, r, gap, reach, cs):  # pragma: no cover - compiled
    """Stage 1: the constraint set at proxy centre ``p`` (world, m), written to ``cs``.

    (:func:`_gather`, without its third result.) Returns (count, tests)."""
    nc, tests, _ = _gather(p, table, frames, r, gap, reach, cs)
    return nc, tests


@nb.njit(cache=True, nogil=True)
def _gather(p, table, frames, r, gap, reach, cs):  # pragma: no cover - compiled
    """Stage 1: the constraint set at proxy centre ``p`` (world, m), written to ``cs``.

    Slot 0 is the primary: the nearest triangle of any object within ``r + reach``.
    Then every triangle the sphere overlaps (closer than ``r``: a model update moved
    it into the proxy), at most ``NEAR_MAX`` per object, duplicates merged. Only
    planes that block are added later (swept hits, :func:`settle_target`): the
    planes of every *touching* triangle of a finely meshed convex surface would
    box the proxy in. Returns (count, tests, squared distance of the primary or inf).
    """
    buf_tri = np.empty(NEAR_MAX, np.int64)
    buf_d2 = np.empty(NEAR_MAX)
    buf_q = np.empty((NEAR_MAX, 3))
    pl = np.empty(3)
    q = np.empty(3)
    row = np.empty(C_WIDTH)
    primary = np.empty(C_WIDTH)
    nc = 0
    tests = 0
    best = np.inf
    overlap2 = r * r
    for k in range(table.shape[0]):
        if frames[k, F_PRESENT] == 0.0:
            continue
        m = mesh_view(table, k)
        _to_local(p, frames, k, pl)
        found, nt = _near(m, pl, r + max(reach, TOUCH * gap), r, buf_tri, buf_d2, buf_q)
        tests += nt
        for j in range(found):
            q[0], q[1], q[2] = buf_q[j, 0], buf_q[j, 1], buf_q[j, 2]
            if j == 0 and buf_d2[0] < best:
                best = buf_d2[0]
                contact_row(p, frames, table, k, buf_tri[0], q, r, gap, primary)
            if buf_d2[j] >= overlap2:
                break  # nearest first: the rest do not overlap either
            contact_row(p, frames, table, k, buf_tri[j], q, r, gap, row)
            # slot 0 is kept free for the primary
            nc = add_plane(cs[1:], nc, row, False, DUPLICATE * gap, p)
    if best == np.inf:
        return 0, tests, best
    # the primary goes first; a touching copy of it is removed
    for j in range(nc):
        dot = cs[1 + j, 0] * primary[0] + cs[1 + j, 1] * primary[1] + cs[1 + j, 2] * primary[2]
        if dot > 1.0 - 1e-9 and abs(cs[1 + j, C_D] - primary[C_D]) < DUPLICATE * gap:
            cs[1 + j, :] = cs[nc, :]
            nc -= 1
            break
    cs[0, :] = primary
    return nc + 1, tests, best


# the gather cache (ProxyRenderer.gather_cache): the last gather's result and its key
G_VALID = 0
G_P = 1  # 3, where it was gathered (world)
G_RADIUS = 4  # its search radius r + max(reach, TOUCH gap)
G_COUNT = 5
G_BEST = 6  # squared distance of its primary (inf: none)
G_CS = 8  # MAX_CONSTRAINTS * C_WIDTH, its constraint rows
G_FRAMES = G_CS + MAX_CONSTRAINTS * C_WIDTH  # K * G_FRAME_WIDTH, the frames' geometry columns
G_FRAME_WIDTH = F_PRESENT + 1  # rotation, translation, ..., present


def gather_cache_size(objects: int) -> int:
    """Length of the gather cache of a world of ``objects`` objects."""
    return G_FRAMES + objects * G_FRAME_WIDTH


@nb.njit(cache=True, nogil=True)
def _gather_key_matches(cache, ctable, table, frames):  # pragma: no cover - compiled
    """Whether the world's poses, presence and meshes are those the cache was filled with."""
    for k in range(table.shape[0]):
        for j in range(table.shape[1]):
            if ctable[k, j] != table[k, j]:
                return False
        base = G_FRAMES + k * G_FRAME_WIDTH
        for j in range(F_POS + 3):
            if cache[base + j] != frames[k, j]:
                return False
        if cache[base + F_PRESENT] != frames[k, F_PRESENT]:
            return False
    return True


@nb.njit(cache=True, nogil=True)
def gather_cached(p, table, frames, r, gap, reach, cs, cache, ctable):  # pragma: no cover
    """:func:`gather_constraints`, answered from the last gather when it was at the same
    ``p`` (bit for bit) with a search radius at least as large, on the same world (poses,
    presence and mesh rows equal): a tick starts where the last one ended, so its first
    gather is that last one again. The answer is exactly the one a new query would give:
    the primary is the nearest triangle (found with the smaller radius iff its distance is
    below it) and the overlapping triangles (closer than ``r``) do not depend on the
    radius. Every real gather refills the cache. Returns (count, tests); a reused answer
    counts no tests."""
    radius = r + max(reach, TOUCH * gap)
    if (
        cache[G_VALID] != 0.0
        and cache[G_P] == p[0]
        and cache[G_P + 1] == p[1]
        and cache[G_P + 2] == p[2]
        and radius <= cache[G_RADIUS]
        and cache.shape[0] == G_FRAMES + table.shape[0] * G_FRAME_WIDTH
        and _gather_key_matches(cache, ctable, table, frames)
    ):
        if not cache[G_BEST] < radius * radius:
            return 0, 0
        nc = int(cache[G_COUNT])
        for i in range(nc):
            for j in range(C_WIDTH):
                cs[i, j] = cache[G_CS + i * C_WIDTH + j]
        return nc, 0
    nc, tests, best = _gather(p, table, frames, r, gap, reach, cs)
    if cache.shape[0] == G_FRAMES + table.shape[0] * G_FRAME_WIDTH:
        cache[G_VALID] = 1.0
        cache[G_P], cache[G_P + 1], cache[G_P + 2] = p[0], p[1], p[2]
        cache[G_RADIUS] = radius
        cache[G_COUNT] = nc
        cache[G_BEST] = best
        for i in range(nc):
            for j in range(C_WIDTH):
                cache[G_CS + i * C_WIDTH + j] = cs[i, j]
        for k in range(table.shape[0]):
            for j in range(table.shape[1]):
                ctable[k, j] = table[k, j]
            base = G_FRAMES + k * G_FRAME_WIDTH
            for j in range(G_FRAME_WIDTH):
                cache[base + j] = frames[k, j]
    return nc, tests


@nb.njit(cache=True, nogil=True)
def shade_goal(goal, p, cs, nc, table, frames, cos_gate, gap):  # pragma: no cover - compiled
    """Stage 2: the goal bent by the primary contact's interpolated normal.

    Only when the proxy rests on the primary plane (residual <= TOUCH gap), the goal
    is behind it and the object is force-shaded. Returns (x0, x1, x2, shaded): the
    goal projected onto the plane through ``p`` with the shaded normal, or the goal
    itself with ``shaded`` False.
    """
    g0, g1, g2 = goal[0], goal[1], goal[2]
    if nc == 0 or residual(cs, 0, p[0], p[1], p[2]) > TOUCH * gap:
        return g0, g1, g2, False
    k0 = int(cs[0, C_OBJ])
    if frames[k0, F_SHADING] == 0.0 or residual(cs, 0, g0, g1, g2) >= 0.0:
        return g0, g1, g2, False
    m = mesh_view(table, k0)
    t0 = int(cs[0, C_TRI])
    q = np.empty(3)
    q[0], q[1], q[2] = cs[0, C_Q], cs[0, C_Q + 1], cs[0, C_Q + 2]
    sl0, sl1, sl2, share = shaded_normal(
        q,
        m.tri[t0, 0],
        m.tri[t0, 1],
        m.tri[t0, 2],
        m.fn[t0],
        m.cnr[t0, 0],
        m.cnr[t0, 1],
        m.cnr[t0, 2],
        cos_gate,
    )
    if share <= 0.0:
        return g0, g1, g2, False
    s0, s1, s2 = _rotate(frames, k0, sl0, sl1, sl2)
    f0, f1, f2 = _rotate(frames, k0, m.fn[t0, 0], m.fn[t0, 1], m.fn[t0, 2])
    if f0 * cs[0, 0] + f1 * cs[0, 1] + f2 * cs[0, 2] < 0.0:
        s0, s1, s2 = -s0, -s1, -s2  # touched from the back of the sheet
    if s0 * cs[0, 0] + s1 * cs[0, 1] + s2 * cs[0, 2] < cos_gate:
        return g0, g1, g2, False
    h = (p[0] - g0) * s0 + (p[1] - g1) * s1 + (p[2] - g2) * s2
    return g0 + h * s0, g1 + h * s1, g2 + h * s2, True


@nb.njit(cache=True, nogil=True)
def _feasible(x0, x1, x2, cs, nc, tol):  # pragma: no cover - compiled
    for k in range(nc):
        if residual(cs, k, x0, x1, x2) < -tol:
            return False
    return True


@nb.njit(cache=True, nogil=True)
def project_onto_constraints(g0, g1, g2, cs, nc, forced, tol):  # pragma: no cover - compiled
    """Stage 3a: closest point to ``g`` satisfying ``n_i . x >= d_i`` (within ``tol``), i < nc.

    Enumerates active sets of size 0-3 (plane, line, point); the feasible
    candidate nearest to ``g`` is the optimum of this convex problem. With
    ``forced >= 0`` plane ``forced`` is an equality. Returns (ok, x0, x1, x2).
    """
    best = np.inf
    b0, b1, b2 = g0, g1, g2
    if forced < 0 and _feasible(g0, g1, g2, cs, nc, tol):
        return True, g0, g1, g2
    # Fast exit (the common case): every feasible point is at least as far from g
    # as the most violated plane, so that plane's projection, if feasible, is optimal.
    worst, wi = -np.inf, -1
    for i in range(nc):
        if forced >= 0 and i != forced:
            continue
        s = -residual(cs, i, g0, g1, g2)
        if s > worst:
            worst, wi = s, i
    if wi >= 0 and (forced >= 0 or worst > 0.0):
        x0, x1, x2 = g0 + worst * cs[wi, 0], g1 + worst * cs[wi, 1], g2 + worst * cs[wi, 2]
        if _feasible(x0, x1, x2, cs, nc, tol):
            return True, x0, x1, x2
    for i in range(nc):
        if forced >= 0 and i != forced:
            continue
        s = -residual(cs, i, g0, g1, g2)
        x0, x1, x2 = g0 + s * cs[i, 0], g1 + s * cs[i, 1], g2 + s * cs[i, 2]
        if s * s < best and _feasible(x0, x1, x2, cs, nc, tol):
            best, b0, b1, b2 = s * s, x0, x1, x2
    for i in range(nc):
        for j in range(i + 1, nc):
            if forced >= 0 and forced != i and forced != j:
                continue
            c = cs[i, 0] * cs[j, 0] + cs[i, 1] * cs[j, 1] + cs[i, 2] * cs[j, 2]
            det = 1.0 - c * c
            if det < 1e-10:
                continue
            bi = -residual(cs, i, g0, g1, g2)
            bj = -residual(cs, j, g0, g1, g2)
            li = (bi - c * bj) / det
            lj = (bj - c * bi) / det
            x0 = g0 + li * cs[i, 0] + lj * cs[j, 0]
            x1 = g1 + li * cs[i, 1] + lj * cs[j, 1]
            x2 = g2 + li * cs[i, 2] + lj * cs[j, 2]
            dist = (x0 - g0) ** 2 + (x1 - g1) ** 2 + (x2 - g2) ** 2
            if dist < best and _feasible(x0, x1, x2, cs, nc, tol):
                best, b0, b1, b2 = dist, x0, x1, x2
    for i in range(nc):
        for j in range(i + 1, nc):
            for m in range(j + 1, nc):
                if forced >= 0 and forced != i and forced != j and forced != m:
                    continue
                # x = (d_i (n_j x n_m) + d_j (n_m x n_i) + d_m (n_i x n_j)) / det
                jm0 = cs[j, 1] * cs[m, 2] - cs[j, 2] * cs[m, 1]
                jm1 = cs[j, 2] * cs[m, 0] - cs[j, 0] * cs[m, 2]
                jm2 = cs[j, 0] * cs[m, 1] - cs[j, 1] * cs[m, 0]
                det = cs[i, 0] * jm0 + cs[i, 1] * jm1 + cs[i, 2] * jm2
                if abs(det) < 1e-6:
                    continue
                mi0 = cs[m, 1] * cs[i, 2] - cs[m, 2] * cs[i, 1]
                mi1 = cs[m, 2] * cs[i, 0] - cs[m, 0] * cs[i, 2]
                mi2 = cs[m, 0] * cs[i, 1] - cs[m, 1] * cs[i, 0]
                ij0 = cs[i, 1] * cs[j, 2] - cs[i, 2] * cs[j, 1]
                ij1 = cs[i, 2] * cs[j, 0] - cs[i, 0] * cs[j, 2]
                ij2 = cs[i, 0] * cs[j, 1] - cs[i, 1] * cs[j, 0]
                di, dj, dm = cs[i, C_D], cs[j, C_D], cs[m, C_D]
                x0 = (di * jm0 + dj * mi0 + dm * ij0) / det
                x1 = (di * jm1 + dj * mi1 + dm * ij1) / det
                x2 = (di * jm2 + dj * mi2 + dm * ij2) / det
                dist = (x0 - g0) ** 2 + (x1 - g1) ** 2 + (x2 - g2) ** 2
                if dist < best and _feasible(x0, x1, x2, cs, nc, tol):
                    best, b0, b1, b2 = dist, x0, x1, x2
    if best == np.inf:
        return False, g0, g1, g2
    return True, b0, b1, b2


@nb.njit(cache=True, nogil=True)
def closest_feature(x, table, frames, radius):  # pragma: no cover - compiled
    """Nearest triangle of any present object to ``x`` (world) within ``radius``.

    Returns (object, triangle, distance, qx, qy, qz, tests); object -1 if none. ``q``
    is the closest point in the object's frame.
    """
    buf_tri = np.empty(1, np.int64)
    buf_d2 = np.empty(1)
    buf_q = np.empty((1, 3))
    xl = np.empty(3)
    best_k, best_t, best = -1, -1, radius * radius
    q0, q1, q2 = 0.0, 0.0, 0.0
    tests = 0
    for k in range(table.shape[0]):
        if frames[k, F_PRESENT] == 0.0:
            continue
        m = mesh_view(table, k)
        _to_local(x, frames, k, xl)
        found, nt = _near(m, xl, math.sqrt(best), 0.0, buf_tri, buf_d2, buf_q)
        tests += nt
        if found > 0 and buf_d2[0] < best:
            best_k, best_t, best = k, buf_tri[0], buf_d2[0]
            q0, q1, q2 = buf_q[0, 0], buf_q[0, 1], buf_q[0, 2]
    return best_k, best_t, math.sqrt(best), q0, q1, q2, tests


@nb.njit(cache=True, nogil=True)
def settle_target(x0, x1, x2, goal, p, cs, nc, table, frames, r, gap):  # pragma: no cover
    """Stage 3b: push a target that lies inside the offset surface back onto it.

    While the nearest triangle to the target is closer than ``r + gap`` and the
    target is on the proxy's side of it, its plane (through its closest point,
    normal towards the target) joins ``cs`` and the goal is projected again; at most
    ``SETTLE_ROUNDS`` rounds, until the target moves less than ``STILL gap``.
    Returns (x0, x1, x2, count, tests).
    """
    tests = 0
    row = np.empty(C_WIDTH)
    xv = np.empty(3)
    ql = np.empty(3)
    pl = np.empty(3)
    for _ in range(SETTLE_ROUNDS):
        xv[0], xv[1], xv[2] = x0, x1, x2
        k, t, dist, q0, q1, q2, nt = closest_feature(xv, table, frames, r + gap - FEASIBLE * gap)
        tests += nt
        if k < 0:
            break
        # only a target on the proxy's side of that triangle (never through a sheet)
        m = mesh_view(table, k)
        _to_local(xv, frames, k, ql)
        _to_local(p, frames, k, pl)
        fx = m.fn[t, 0] * (ql[0] - q0) + m.fn[t, 1] * (ql[1] - q1) + m.fn[t, 2] * (ql[2] - q2)
        fp = m.fn[t, 0] * (pl[0] - q0) + m.fn[t, 1] * (pl[1] - q1) + m.fn[t, 2] * (pl[2] - q2)
        if fx * fp < 0.0:
            break
        ql[0], ql[1], ql[2] = q0, q1, q2
        contact_row(xv, frames, table, k, t, ql, r, gap, row)
        if nc < cs.shape[0]:
            cs[nc, :] = row
            nc += 1
        else:
            cs[nc - 1, :] = row  # full: the newest plane replaces the last one
        ok, y0, y1, y2 = project_onto_constraints(
            goal[0], goal[1], goal[2], cs, nc, -1, FEASIBLE * gap
        )
        if not ok:
            break
        moved = math.sqrt((y0 - x0) ** 2 + (y1 - x1) ** 2 + (y2 - x2) ** 2)
        x0, x1, x2 = y0, y1, y2
        if moved <= STILL * gap:
            break
    return x0, x1, x2, nc, tests


@nb.njit(cache=True, nogil=True)
def friction_target(x0, x1, x2, goal, p, slipping, mus, mud, hysteresis, gap):  # pragma: no cover
    """Stage 4: the friction cone of the primary contact.

    ``x`` is the frictionless target, ``p`` the proxy. Returns (t0, t1, t2, slipping):
    the proxy stays (sticks) while ``|x - p| <= mus * depth`` with ``depth = |x - goal|``;
    slipping, it trails ``x`` at ``mud * depth``; below ``hysteresis * mud * depth`` the
    slip ends.
    """
    if not (mus > 0.0 or mud > 0.0):
        return x0, x1, x2, slipping
    depth = math.sqrt((x0 - goal[0]) ** 2 + (x1 - goal[1]) ** 2 + (x2 - goal[2]) ** 2)
    if depth <= 0.0:
        return x0, x1, x2, slipping
    travel = math.sqrt((x0 - p[0]) ** 2 + (x1 - p[1]) ** 2 + (x2 - p[2]) ** 2)
    if slipping == 0.0:
        if travel <= mus * depth:
            return p[0], p[1], p[2], 0.0
        slipping = 1.0
    limit = mud * depth
    if travel < hysteresis * limit:
        slipping = 0.0
    # (a proxy resting on the cone's edge has travel == limit up to rounding)
    if travel <= limit + STILL * gap:
        return p[0], p[1], p[2], slipping
    f = limit / travel
    return x0 + (p[0] - x0) * f, x1 + (p[1] - x1) * f, x2 + (p[2] - x2) * f, slipping


@nb.njit(cache=True, nogil=True)
def sweep_proxy(p, d, table, frames, r, budget):  # pragma: no cover - compiled
    """Stage 5: first contact of the sphere at ``p`` moving by ``d`` (world, m).

    Returns (fraction in [0, 1], object, triangle, tests); object -1 if the move is free.
    Stops early (object -2) once ``budget`` triangle tests are spent.
    """
    pl = np.empty(3)
    dl = np.empty(3)
    best = 1.0
    best_k = -1
    best_t = -1
    tests = 0
    for k in range(table.shape[0]):
        if frames[k, F_PRESENT] == 0.0:
            continue
        m = mesh_view(table, k)
        _to_local(p, frames, k, pl)
        _dir_to_local(d, frames, k, dl)
        th, tt, nt = sweep_sphere_tree(
            pl,
            dl,
            r,
            best,
            m.tri,
            m.fn,
            m.nodes,
            m.order,
            budget - tests,
        )
        tests += nt
        if tests > budget:
            return best, -2, -1, tests
        if tt >= 0 and th < best:
            best, best_k, best_t = th, k, tt
    return best, best_k, best_t, tests


@nb.njit(cache=True, nogil=True)
def advance_to_hit(p, d, frac, k, t, table, frames, r, gap, row):  # pragma: no cover
    """Move ``p`` (in place) along ``d`` to ``gap`` (along the contact normal) short of the
    hit at ``frac``; fills ``row`` with the hit's plane."""
    m = mesh_view(table, k)
    pl = np.empty(3)
    dl = np.empty(3)
    qv = np.empty(3)
    _to_local(p, frames, k, pl)
    _dir_to_local(d, frames, k, dl)
    for j in range(3):
        qv[j] = pl[j] + frac * dl[j]
    c0, c1, c2, _ = closest_point_on_mesh_triangle(qv, m.tri, t)
    length = math.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])
    e0, e1, e2 = qv[0] - c0, qv[1] - c1, qv[2] - c2
    el = math.sqrt(e0 * e0 + e1 * e1 + e2 * e2)
    if el > 1e-9 * r:
        nl0, nl1, nl2 = e0 / el, e1 / el, e2 / el
    else:
        nl0, nl1, nl2 = m.fn[t, 0], m.fn[t, 1], m.fn[t, 2]
    n0, n1, n2 = _rotate(frames, k, nl0, nl1, nl2)
    cosang = -(d[0] * n0 + d[1] * n1 + d[2] * n2) / length
    back = gap / (length * max(cosang, MIN_GLANCE))
    tp = max(0.0, frac - back)
    for j in range(3):
        p[j] += tp * d[j]
    # the plane's normal is the one at the hit (from the contact towards the hit centre)
    w0, w1, w2 = _rotate(frames, k, c0, c1, c2)
    w0 += frames[k, 9]
    w1 += frames[k, 10]
    w2 += frames[k, 11]
    row[0], row[1], row[2] = n0, n1, n2
    row[C_D] = n0 * w0 + n1 * w1 + n2 * w2 + r + gap
    row[C_OBJ] = k
    row[C_TRI] = t
    row[C_Q], row[C_Q + 1], row[C_Q + 2] = c0, c1, c2


@nb.njit(cache=True, nogil=True)
def contact_force(p, goal, v, cs, nc, frames, gap, mask, out):  # pragma: no cover - compiled
    """Stage 6: ``out[:3]`` = force (N), ``out[3:6]`` = mean active normal; marks touched
    objects in ``mask``. Active: planes the proxy rests on (residual <= TOUCH gap) with
    the goal behind (``mask`` is cleared first). Returns (active planes, stiffness, depth)."""
    nact = 0
    kobj = 0
    ksum = 0.0
    bsum = 0.0
    m0, m1, m2 = 0.0, 0.0, 0.0
    for k in range(mask.shape[0]):
        mask[k] = 0
    for i in range(nc):
        if residual(cs, i, p[0], p[1], p[2]) <= TOUCH * gap and (
            residual(cs, i, goal[0], goal[1], goal[2]) < 0.0
        ):
            nact += 1
            m0 += cs[i, 0]
            m1 += cs[i, 1]
            m2 += cs[i, 2]
            k = int(cs[i, C_OBJ])
            if mask[k] == 0:
                mask[k] = 1
                kobj += 1
                ksum += frames[k, F_STIFFNESS]
                bsum += frames[k, F_DAMPING]
    for j in range(6):
        out[j] = 0.0
    if nact == 0:
        return 0, 0.0, 0.0
    stiffness = ksum / kobj
    damping = bsum / kobj
    f0 = stiffness * (p[0] - goal[0])
    f1 = stiffness * (p[1] - goal[1])
    f2 = stiffness * (p[2] - goal[2])
    fm = math.sqrt(f0 * f0 + f1 * f1 + f2 * f2)
    depth = fm / stiffness if stiffness > 0.0 else 0.0
    if fm > 0.0 and damping > 0.0:
        u0, u1, u2 = f0 / fm, f1 / fm, f2 / fm
        fd = -damping * (v[0] * u0 + v[1] * u1 + v[2] * u2)
        total = max(fm + fd, 0.0)  # damping may soften the push, never turn it into a pull
        f0, f1, f2 = u0 * total, u1 * total, u2 * total
    out[0], out[1], out[2] = f0, f1, f2
    ml = math.sqrt(m0 * m0 + m1 * m1 + m2 * m2)
    if ml > 0.0:
        out[3], out[4], out[5] = m0 / ml, m1 / ml, m2 / ml
    return nact, stiffness, depth


@nb.njit(cache=True, nogil=True)
def goal_velocity(goal, vel_in, use_vel, dt, io, tau):  # pragma: no cover - compiled
    """The device velocity for damping (given, or a low-passed finite difference of the
    goals); updates the filter state in ``io``. Returns (v0, v1, v2)."""
    if use_vel:
        v0, v1, v2 = vel_in[0], vel_in[1], vel_in[2]
    elif io[IO_HAS_PREV] != 0.0 and dt > 0.0:
        alpha = dt / (dt + tau)
        v0 = io[IO_VELOCITY] + alpha * ((goal[0] - io[IO_PREV_GOAL]) / dt - io[IO_VELOCITY])
        v1 = io[IO_VELOCITY + 1] + alpha * (
            (goal[1] - io[IO_PREV_GOAL + 1]) / dt - io[IO_VELOCITY + 1]
        )
        v2 = io[IO_VELOCITY + 2] + alpha * (
            (goal[2] - io[IO_PREV_GOAL + 2]) / dt - io[IO_VELOCITY + 2]
        )
    else:
        v0, v1, v2 = 0.0, 0.0, 0.0
    io[IO_VELOCITY], io[IO_VELOCITY + 1], io[IO_VELOCITY + 2] = v0, v1, v2
    io[IO_PREV_GOAL], io[IO_PREV_GOAL + 1], io[IO_PREV_GOAL + 2] = goal[0], goal[1], goal[2]
    io[IO_HAS_PREV] = 1.0
    return v0, v1, v2


@nb.njit(cache=True, nogil=True)
def proxy_step(
    goal, vel_in, use_vel, dt, io, table, frames, params, mask, cache, ctable
):  # pragma: no cover - compiled
    """One haptic tick (see the module docstring). Reads/writes ``io``; ``mask[k]`` = 1
    for objects in contact afterwards.

    goal, vel_in : (3,) device position (m) and velocity (m/s, used if ``use_vel``)
    io : (IO_SIZE,) state + outputs; table, frames : the world tables; params : (N_PARAMS,)
    cache, ctable : the gather cache (:func:`gather_cached`; length 0: none)
    """
    r = params[P_RADIUS]
    gap = params[P_GAP]
    near = params[P_NEAR]
    cos_gate = params[P_SHADE_COS]
    hysteresis = params[P_HYSTERESIS]
    iterations = int(params[P_ITERATIONS])
    budget = int(params[P_BUDGET])
    v = np.empty(3)
    v[0], v[1], v[2] = goal_velocity(goal, vel_in, use_vel, dt, io, params[P_VELOCITY_TAU])
    p = np.empty(3)
    p[0], p[1], p[2] = io[IO_PROXY], io[IO_PROXY + 1], io[IO_PROXY + 2]
    start0, start1, start2 = p[0], p[1], p[2]
    cs = np.empty((MAX_CONSTRAINTS, C_WIDTH))
    row = np.empty(C_WIDTH)
    d = np.empty(3)
    slipping = io[IO_SLIPPING]
    shaded = 0.0
    tests = 0
    over = 0
    converged = 0
    nc, nt = gather_cached(p, table, frames, r, gap, near, cs, cache, ctable)
    tests += nt
    it = 0
    while it < iterations:
        it += 1
        x0, x1, x2, bent = shade_goal(goal, p, cs, nc, table, frames, cos_gate, gap)
        forced = 0 if bent else -1
        ok, x0, x1, x2 = project_onto_constraints(x0, x1, x2, cs, nc, forced, FEASIBLE * gap)
        if not ok and bent:
            bent = False
            ok, x0, x1, x2 = project_onto_constraints(
                goal[0], goal[1], goal[2], cs, nc, -1, FEASIBLE * gap
            )
        if not ok:
            break  # no consistent target: stay put this tick
        if bent:
            shaded = 1.0
        # friction and the sweep; a target the sweep finds inside the surface (concave
        # ahead) is settled onto the offset surface once and swept again (the settle
        # query is only paid where it is needed)
        slip_before = slipping
        settled = False
        still = False
        tx, ty, tz, length = x0, x1, x2, 0.0
        frac, hit_k, hit_t = 1.0, -1, -1
        while True:
            if nc > 0 and residual(cs, 0, p[0], p[1], p[2]) <= TOUCH * gap:
                k0 = int(cs[0, C_OBJ])
                mus, mud = frames[k0, F_STATIC], frames[k0, F_DYNAMIC]
                tx, ty, tz, slipping = friction_target(
                    x0, x1, x2, goal, p, slip_before, mus, mud, hysteresis, gap
                )
            else:  # (a lifted proxy keeps its slip state; losing contact ends it, below)
                tx, ty, tz = x0, x1, x2
            d[0], d[1], d[2] = tx - p[0], ty - p[1], tz - p[2]
            length = math.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])
            if length <= STILL * gap:
                still = True
                break
            frac, hit_k, hit_t, nt = sweep_proxy(p, d, table, frames, r, budget - tests)
            tests += nt
            if hit_k < 0 or settled:
                break
            settled = True
            y0, y1, y2, nc, nt = settle_target(x0, x1, x2, goal, p, cs, nc, table, frames, r, gap)
            tests += nt
            if (y0 - x0) ** 2 + (y1 - x1) ** 2 + (y2 - x2) ** 2 <= (STILL * gap) ** 2:
                break
            x0, x1, x2 = y0, y1, y2
        if still:
            converged = 1
            break
        if hit_k == -2:
            over = 1
            break
        reach = near
        if hit_k >= 0:
            advance_to_hit(p, d, frac, hit_k, hit_t, table, frames, r, gap, row)
        else:
            p[0], p[1], p[2] = tx, ty, tz
            # a slide along a tangent plane lifts the proxy off a convex surface by at
            # most the distance moved: look that far for the primary
            reach = max(near, length)
        # re-derive the constraints where the proxy now is: planes it left are dropped
        nc, nt = gather_cached(p, table, frames, r, gap, reach, cs, cache, ctable)
        tests += nt
        if hit_k >= 0:
            nc = add_plane(cs, nc, row, False, DUPLICATE * gap, p)
        elif nc == 0 or residual(cs, 0, p[0], p[1], p[2]) <= TOUCH * gap:
            converged = 1  # free space, or resting on the surface: done
            break
        # else: lifted off a convex surface; the next iteration settles back onto it

    if slipping != 0.0:  # a slipping proxy that did not move this tick has stopped: it sticks
        moved = (p[0] - start0) ** 2 + (p[1] - start1) ** 2 + (p[2] - start2) ** 2
        if moved <= (STILL * gap) ** 2:
            slipping = 0.0
    out = np.empty(6)
    nact, stiffness, depth = contact_force(p, goal, v, cs, nc, frames, gap, mask, out)
    if nact == 0:
        slipping = 0.0
    io[IO_PROXY], io[IO_PROXY + 1], io[IO_PROXY + 2] = p[0], p[1], p[2]
    io[IO_SLIPPING] = slipping
    io[IO_FORCE], io[IO_FORCE + 1], io[IO_FORCE + 2] = out[0], out[1], out[2]
    io[IO_ACTIVE] = nact
    io[IO_DEPTH] = depth
    io[IO_NORMAL], io[IO_NORMAL + 1], io[IO_NORMAL + 2] = out[3], out[4], out[5]
    io[IO_STIFFNESS] = stiffness
    io[IO_TESTS] = tests
    io[IO_OVER_BUDGET] = over
    io[IO_ITERATIONS] = it
    io[IO_PRIMARY] = cs[0, C_OBJ] if nc > 0 else -1
    io[IO_SHADED] = shaded
    io[IO_CONSTRAINTS] = nc
    io[IO_CONVERGED] = converged


@nb.njit(cache=True, nogil=True)
def depenetrate(p, table, frames, r, gap, rounds):  # pragma: no cover - compiled
    """Move the sphere at ``p`` (in place) out of every object it overlaps or is inside.

    For each object the closest point and the side of its interpolated vertex
    normal decide (see :func:`collision.signed_clearance`); the sphere is put
    ``r + REST gap`` from that point on the outside. Repeats up to ``rounds``
    times (leaving one object may enter another). Returns the number of moves.
    """
    pl = np.empty(3)
    moves = 0
    for _ in range(rounds):
        moved = False
        for k in range(table.shape[0]):
            if frames[k, F_PRESENT] == 0.0:
                continue
            m = mesh_view(table, k)
            _to_local(p, frames, k, pl)
            c, q0, q1, q2, o0, o1, o2 = _signed_clearance(m, pl, r)
            if c >= gap:
                continue
            x0 = q0 + (r + REST * gap) * o0
            x1 = q1 + (r + REST * gap) * o1
            x2 = q2 + (r + REST * gap) * o2
            w0, w1, w2 = _rotate(frames, k, x0, x1, x2)
            p[0] = w0 + frames[k, 9]
            p[1] = w1 + frames[k, 10]
            p[2] = w2 + frames[k, 11]
            moved = True
            moves += 1
        if not moved:
            break
    return moves


@nb.njit(cache=True, nogil=True)
def clearances(p, table, frames, r, out):  # pragma: no cover - compiled
    """Signed clearance of the sphere at ``p`` from every object (``inf`` if absent)."""
    pl = np.empty(3)
    for k in range(table.shape[0]):
        if frames[k, F_PRESENT] == 0.0:
            out[k] = np.inf
            continue
        _to_local(p, frames, k, pl)
        out[k] = _signed_clearance(mesh_view(table, k), pl, r)[0]


def check_step_inputs(
    device_position: np.ndarray, dt: float, device_velocity: np.ndarray | None = None
) -> tuple[np.ndarray, float, np.ndarray | None]:
    """Validated ``(goal (3,) m, dt s, velocity (3,) m/s or None)`` for a renderer tick.

    Raises :class:`protocol.errors.UserError` (a ``ValueError``) naming the field when a
    value is not finite, has the wrong shape, or ``dt <= 0``; nothing is changed then, so a
    NaN from a device never reaches the renderer's state (its velocity filter, the proxy).
    """
    goal = np.ascontiguousarray(device_position, np.float64).reshape(-1)
    if goal.shape != (3,) or not (
        math.isfinite(goal[0]) and math.isfinite(goal[1]) and math.isfinite(goal[2])
    ):
        raise UserError(f"device_position: must be 3 finite numbers (m), got {goal!r}")
    dt = float(dt)
    if not (math.isfinite(dt) and dt > 0.0):
        raise UserError(f"dt: must be a finite number > 0 s, got {dt!r}")
    if device_velocity is not None:
        device_velocity = np.ascontiguousarray(device_velocity, np.float64).reshape(-1)
        if device_velocity.shape != (3,) or not np.all(np.isfinite(device_velocity)):
            raise UserError(
                f"device_velocity: must be 3 finite numbers (m/s), got {device_velocity!r}"
            )
    return goal, dt, device_velocity


class ProxyRenderer:
    """Tick-steppable finger-proxy renderer over a :class:`World`.

    ``step(device_position, dt) -> force`` runs one tick in virtual time: no
    clock is read, so tests drive it deterministically.

    Parameters
    ----------
    world : World (SI)
    radius : proxy radius, m
    gap : how far outside ``radius`` the proxy is kept, m (default 1e-4 radius)
    iterations : max iterations (gather, project, sweep) per tick; a tick stops as soon as
        the proxy has converged (usually 1-2), saddles take up to ~10
    shading_angle : vertex normals further than this (rad) from the face normal
        are not interpolated (CHAI3D's 0.75 rad)
    friction_hysteresis : slip stops below this fraction of the dynamic cone
    budget : max triangle tests per tick; past it the proxy stays put that tick
    velocity_tau : time constant (s) of the finite-difference velocity filter
    """

    def __init__(
        self,
        world: World,
        radius: float = 0.001,
        *,
        gap: float | None = None,
        iterations: int = 16,
        shading_angle: float = 0.75,
        friction_hysteresis: float = 0.6,
        budget: int = 20_000,
        velocity_tau: float = 0.002,
    ) -> None:
        if not (math.isfinite(radius) and radius > 0):
            raise ValueError(f"radius: must be > 0 m, got {radius!r}")
        if not 1 <= iterations <= 16:
            raise ValueError(f"iterations: must be in 1..16, got {iterations!r}")
        self.world = world
        self.radius = float(radius)
        self.gap = float(gap if gap is not None else 1e-4 * radius)
        self.params = np.zeros(N_PARAMS)
        self.params[P_RADIUS] = self.radius
        self.params[P_GAP] = self.gap
        self.params[P_SHADE_COS] = math.cos(shading_angle)
        self.params[P_HYSTERESIS] = friction_hysteresis
        self.params[P_ITERATIONS] = iterations
        self.params[P_BUDGET] = budget
        self.params[P_VELOCITY_TAU] = velocity_tau
        # a proxy a little above a curved surface (after sliding along a tangent plane)
        # still starts from its nearest contact, instead of a discovery sweep into the mesh
        self.params[P_NEAR] = max(3.0 * self.gap, 0.05 * self.radius)
        self.io = np.zeros(IO_SIZE)
        self.mask = np.zeros(len(world), np.int64)
        # the last gather and its key (world poses and meshes), see gather_cached
        self.gather_cache = np.zeros(gather_cache_size(len(world)))
        self.gather_table = np.zeros(world.table.shape, np.int64)
        self._no_velocity = np.zeros(3)
        self.initialized = False

    # -- state --------------------------------------------------------------
    @property
    def proxy(self) -> np.ndarray:
        """(3,) proxy centre, m (a copy)."""
        return self.io[IO_PROXY : IO_PROXY + 3].copy()

    @property
    def force(self) -> np.ndarray:
        """(3,) force of the last tick, N (a copy)."""
        return self.io[IO_FORCE : IO_FORCE + 3].copy()

    @property
    def in_contact(self) -> bool:
        return self.io[IO_ACTIVE] > 0

    def touching(self, k: int) -> bool:
        """Whether object ``k`` was in contact in the last tick."""
        return bool(self.mask[k])

    def snapshot(self) -> tuple[np.ndarray, np.ndarray]:
        return self.io.copy(), self.mask.copy()

    def restore(self, snap: tuple[np.ndarray, np.ndarray]) -> None:
        self.io[:] = snap[0]
        self.mask[:] = snap[1]

    def reset(self, position: np.ndarray) -> None:
        """Put the proxy at ``position`` (pushed out of any object) with no contact."""
        p = np.array(position, dtype=np.float64).reshape(3)
        if not np.all(np.isfinite(p)):
            raise ValueError("position: must be finite")
        self.io[:] = 0.0
        self.gather_cache[G_VALID] = 0.0
        self.io[IO_PRIMARY] = -1
        self.io[IO_PROXY : IO_PROXY + 3] = p
        self.mask[:] = 0
        self.depenetrate()
        self.initialized = True

    def depenetrate(self) -> int:
        """Push the proxy out of any object it overlaps (after a model update)."""
        self.gather_cache[G_VALID] = 0.0  # (after a mesh swap: a new mesh may reuse an address)
        p = self.io[IO_PROXY : IO_PROXY + 3].copy()
        moves = depenetrate(p, self.world.table, self.world.frames, self.radius, self.gap, 4)
        self.io[IO_PROXY : IO_PROXY + 3] = p
        return int(moves)

    def clearances(self, position: np.ndarray | None = None) -> np.ndarray:
        """(K,) signed clearance of the proxy sphere (at ``position``) from each object, m."""
        p = self.proxy if position is None else np.ascontiguousarray(position, np.float64)
        out = np.empty(len(self.world))
        clearances(p, self.world.table, self.world.frames, self.radius, out)
        return out

    # -- the tick -------------------------------------------------------------
    def step(
        self, device_position: np.ndarray, dt: float, device_velocity: np.ndarray | None = None
    ) -> np.ndarray:
        """One tick: move the proxy towards ``device_position`` (m); returns the force (N).

        ``device_velocity`` (m/s) feeds the damping; without it a filtered finite
        difference of the positions is used. The returned array is a view that
        the next call overwrites. A non-finite position or velocity, or ``dt <= 0``,
        raises :class:`protocol.errors.UserError` and leaves the state as it was.
        """
        goal, dt, device_velocity = check_step_inputs(device_position, dt, device_velocity)
        return self.step_unchecked(goal, dt, device_velocity)

    def step_unchecked(
        self, goal: np.ndarray, dt: float, velocity: np.ndarray | None = None
    ) -> np.ndarray:
        """:meth:`step` for inputs :func:`check_step_inputs` already returned (the model
        updater checks once per tick)."""
        if not self.initialized:
            self.reset(goal)
        use = velocity is not None
        proxy_step(
            goal,
            velocity if use else self._no_velocity,
            use,
            dt,
            self.io,
            self.world.table,
            self.world.frames,
            self.params,
            self.mask,
            self.gather_cache,
            self.gather_table,
        )
        return self.io[IO_FORCE : IO_FORCE + 3]
