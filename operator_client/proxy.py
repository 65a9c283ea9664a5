"""Finger-proxy (god-object) rendering on triangle meshes, with friction and force shading.

The proxy is a sphere of radius ``r`` that follows the device position (the
*goal*) but never enters an object (Zilles & Salisbury 1995; Ruspini et al.
1997; CHAI3D's ``cAlgorithmFingerProxy``). Each tick (:func:`proxy_step`, one
numba call for all objects):

1. **Constraints.** A tick starts from the proxy's *nearest* contact only
   (if it rests on a surface): the plane ``n . x >= n . q + r + gap`` through
   the closest point ``q``, ``n`` from ``q`` to the proxy (a face, edge or
   vertex contact alike). Further planes come only from swept hits during the
   tick, i.e. only planes that really block the motion are used: the planes of
   every nearby triangle would box a proxy in on a finely meshed convex
   surface. Triangles the proxy *overlaps* (a model update moved a surface
   into it) are constraints from the start too, so the projection pushes it out.
2. **Force shading** (per object): with the goal behind the primary plane, the
   goal is first projected onto the plane through the proxy whose normal is
   the interpolated vertex normal, then (step 3) onto the true plane - the
   two projections of Ruspini / CHAI3D. At rest the force is then along the
   shaded normal, so a coarse mesh feels smooth (Morgenbesser & Srinivasan).
3. **Project** the goal onto the constraint set: the exact minimum-distance
   point of ``|x - goal|`` subject to the planes (enumerating active sets of
   at most 3 planes: plane, edge line, vertex point).
4. **Friction cone**: with penetration depth ``|x - goal|`` and tangential
   travel ``|x - proxy|``, the proxy sticks while travel <= mu_s * depth;
   once slipping it trails ``x`` on the dynamic cone (mu_d * depth) and
   sticks again as soon as it stops (the goal is inside the dynamic cone),
   so restarting after a rest takes mu_s * N again.
5. **Sweep** the proxy sphere to that target against every mesh (exact
   continuous collision, :mod:`operator_client.collision`); on a hit, stop
   ``gap`` short of it, add the new plane and repeat (at most ``iterations``
   times per tick, so the work per tick is bounded).
6. **Force** ``F = K (proxy - goal) - B (v . n) n`` with K, B the mean of the
   touched objects' materials; the normal force never pulls (F . n >= 0).

Because the proxy only ever moves along swept segments that are free, it
cannot pass through a surface, whatever the speed or thickness of the
feature; constraints are found afresh every tick, so none goes stale and the
proxy does not stick in concave corners.

Units: metres, newtons, seconds (the world is in SI, see :mod:`operator_client.world`).
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np
from numba import types

from operator_client.collision import (
    near_triangles,
    object_arrays,
    shaded_normal,
    signed_clearance,
    sweep_sphere_tree,
)
from operator_client.world import (
    F_DAMPING,
    F_DYNAMIC,
    F_PRESENT,
    F_SHADING,
    F_STATIC,
    F_STIFFNESS,
    World,
)
from protocol.errors import UserError
from tessellator.aabb import closest_point_on_mesh_triangle

MAX_CONSTRAINTS = 6  # planes kept per tick (3 are enough for a point; more for fine meshes)
NEAR_MAX = 8  # triangles gathered per object per tick
STILL = 1e-3  # of the gap: a proxy move shorter than this is no move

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
IO_CONSTRAINTS = 25  # planes considered this tick
IO_SIZE = 32


_F2 = types.float64[:, ::1]
_F1 = types.float64[::1]
_I1 = types.int64[::1]
_f8 = types.float64
_i8 = types.int64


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


@nb.njit(
    (
        _F2,
        _F1,
        _I1,
        _I1,
        _F2,
        _i8,
        _f8,
        _f8,
        _f8,
        _f8,
        _i8,
        _i8,
        _f8,
        _f8,
        _f8,
        _F1,
        types.boolean,
        _f8,
    ),
    cache=True,
    nogil=True,
)
def _add_plane(
    cn, cd, cobj, ctri, cq, nc, n0, n1, n2, d, k, t, q0, q1, q2, p, replace, dup
):  # pragma: no cover - compiled
    """Insert a plane unless it duplicates one (then optionally overwrite it).

    When full, a swept hit replaces the plane farthest from the proxy (never
    the primary). Returns the new count.
    """
    slot = -1
    for j in range(nc):
        dot = cn[j, 0] * n0 + cn[j, 1] * n1 + cn[j, 2] * n2
        if dot > 1.0 - 1e-9 and abs(cd[j] - d) < dup:
            if not replace:
                return nc
            slot = j
            break
    if slot < 0:
        if nc < cn.shape[0]:
            slot = nc
            nc += 1
        elif replace:
            worst = -np.inf
            for j in range(1, nc):
                res = cn[j, 0] * p[0] + cn[j, 1] * p[1] + cn[j, 2] * p[2] - cd[j]
                if res > worst:
                    worst, slot = res, j
        else:
            return nc
    cn[slot, 0], cn[slot, 1], cn[slot, 2] = n0, n1, n2
    cd[slot] = d
    cobj[slot] = k
    ctri[slot] = t
    cq[slot, 0], cq[slot, 1], cq[slot, 2] = q0, q1, q2
    return nc


@nb.njit((_f8, _f8, _f8, _F2, _F1, _i8, _f8), cache=True, nogil=True)
def _feasible(x0, x1, x2, cn, cd, nc, tol):  # pragma: no cover - compiled
    for k in range(nc):
        if cn[k, 0] * x0 + cn[k, 1] * x1 + cn[k, 2] * x2 < cd[k] - tol:
            return False
    return True


@nb.njit((_f8, _f8, _f8, _F2, _F1, _i8, _i8, _f8), cache=True, nogil=True)
def project_onto_constraints(g0, g1, g2, cn, cd, nc, forced, tol):  # pragma: no cover - compiled
    """Closest point to ``g`` satisfying ``cn[i] . x >= cd[i]`` (within ``tol``), i < nc.

    Enumerates active sets of size 0-3 (plane, line, point); the feasible
    candidate nearest to ``g`` is the optimum of this convex problem. With
    ``forced >= 0`` plane ``forced`` is an equality. Returns (ok, x0, x1, x2).
    """
    best = np.inf
    b0, b1, b2 = g0, g1, g2
    if forced < 0 and _feasible(g0, g1, g2, cn, cd, nc, tol):
        return True, g0, g1, g2
    # Fast exit (the common case): every feasible point is at least as far from g
    # as the most violated plane, so that plane's projection, if feasible, is optimal.
    worst, wi = -np.inf, -1
    for i in range(nc):
        if forced >= 0 and i != forced:
            continue
        s = cd[i] - (cn[i, 0] * g0 + cn[i, 1] * g1 + cn[i, 2] * g2)
        if s > worst:
            worst, wi = s, i
    if wi >= 0 and (forced >= 0 or worst > 0.0):
        x0, x1, x2 = g0 + worst * cn[wi, 0], g1 + worst * cn[wi, 1], g2 + worst * cn[wi, 2]
        if _feasible(x0, x1, x2, cn, cd, nc, tol):
            return True, x0, x1, x2
    for i in range(nc):
        if forced >= 0 and i != forced:
            continue
        s = cd[i] - (cn[i, 0] * g0 + cn[i, 1] * g1 + cn[i, 2] * g2)
        x0, x1, x2 = g0 + s * cn[i, 0], g1 + s * cn[i, 1], g2 + s * cn[i, 2]
        if s * s < best and _feasible(x0, x1, x2, cn, cd, nc, tol):
            best, b0, b1, b2 = s * s, x0, x1, x2
    for i in range(nc):
        for j in range(i + 1, nc):
            if forced >= 0 and forced != i and forced != j:
                continue
            c = cn[i, 0] * cn[j, 0] + cn[i, 1] * cn[j, 1] + cn[i, 2] * cn[j, 2]
            det = 1.0 - c * c
            if det < 1e-10:
                continue
            bi = cd[i] - (cn[i, 0] * g0 + cn[i, 1] * g1 + cn[i, 2] * g2)
            bj = cd[j] - (cn[j, 0] * g0 + cn[j, 1] * g1 + cn[j, 2] * g2)
            li = (bi - c * bj) / det
            lj = (bj - c * bi) / det
            x0 = g0 + li * cn[i, 0] + lj * cn[j, 0]
            x1 = g1 + li * cn[i, 1] + lj * cn[j, 1]
            x2 = g2 + li * cn[i, 2] + lj * cn[j, 2]
            dist = (x0 - g0) ** 2 + (x1 - g1) ** 2 + (x2 - g2) ** 2
            if dist < best and _feasible(x0, x1, x2, cn, cd, nc, tol):
                best, b0, b1, b2 = dist, x0, x1, x2
    for i in range(nc):
        for j in range(i + 1, nc):
            for m in range(j + 1, nc):
                if forced >= 0 and forced != i and forced != j and forced != m:
                    continue
                # x = (d_i (n_j x n_m) + d_j (n_m x n_i) + d_m (n_i x n_j)) / det
                jm0 = cn[j, 1] * cn[m, 2] - cn[j, 2] * cn[m, 1]
                jm1 = cn[j, 2] * cn[m, 0] - cn[j, 0] * cn[m, 2]
                jm2 = cn[j, 0] * cn[m, 1] - cn[j, 1] * cn[m, 0]
                det = cn[i, 0] * jm0 + cn[i, 1] * jm1 + cn[i, 2] * jm2
                if abs(det) < 1e-6:
                    continue
                mi0 = cn[m, 1] * cn[i, 2] - cn[m, 2] * cn[i, 1]
                mi1 = cn[m, 2] * cn[i, 0] - cn[m, 0] * cn[i, 2]
                mi2 = cn[m, 0] * cn[i, 1] - cn[m, 1] * cn[i, 0]
                ij0 = cn[i, 1] * cn[j, 2] - cn[i, 2] * cn[j, 1]
                ij1 = cn[i, 2] * cn[j, 0] - cn[i, 0] * cn[j, 2]
                ij2 = cn[i, 0] * cn[j, 1] - cn[i, 1] * cn[j, 0]
                x0 = (cd[i] * jm0 + cd[j] * mi0 + cd[m] * ij0) / det
                x1 = (cd[i] * jm1 + cd[j] * mi1 + cd[m] * ij1) / det
                x2 = (cd[i] * jm2 + cd[j] * mi2 + cd[m] * ij2) / det
                dist = (x0 - g0) ** 2 + (x1 - g1) ** 2 + (x2 - g2) ** 2
                if dist < best and _feasible(x0, x1, x2, cn, cd, nc, tol):
                    best, b0, b1, b2 = dist, x0, x1, x2
    if best == np.inf:
        return False, g0, g1, g2
    return True, b0, b1, b2


@nb.njit(cache=True, nogil=True)
def _contact_plane(p, frames, table, k, t, q, r, gap):  # pragma: no cover - compiled
    """World plane (n0, n1, n2, d) of the proxy at ``p`` touching triangle ``t`` of object
    ``k`` at local point ``q``: ``n`` from ``q`` to the proxy, offset ``r + gap``."""
    tri, fn, cnr, lo, hi, left, right, start, count, order = object_arrays(table, k)
    pl = np.empty(3)
    _to_local(p, frames, k, pl)
    e0, e1, e2 = pl[0] - q[0], pl[1] - q[1], pl[2] - q[2]
    dist = math.sqrt(e0 * e0 + e1 * e1 + e2 * e2)
    if dist > 1e-9 * r:
        nl0, nl1, nl2 = e0 / dist, e1 / dist, e2 / dist
    else:
        nl0, nl1, nl2 = fn[t, 0], fn[t, 1], fn[t, 2]
    n0, n1, n2 = _rotate(frames, k, nl0, nl1, nl2)
    w0, w1, w2 = _rotate(frames, k, q[0], q[1], q[2])
    w0 += frames[k, 9]
    w1 += frames[k, 10]
    w2 += frames[k, 11]
    return n0, n1, n2, n0 * w0 + n1 * w1 + n2 * w2 + r + gap


@nb.njit(cache=True, nogil=True)
def proxy_step(goal, vel_in, use_vel, dt, io, table, frames, params, mask):  # pragma: no cover
    """One haptic tick (see the module docstring). Reads/writes ``io``; ``mask[k]`` = 1
    for objects in contact afterwards.

    goal, vel_in : (3,) device position (m) and velocity (m/s, used if ``use_vel``)
    io : (IO_SIZE,) state + outputs; table, frames : the world tables; params : (N_PARAMS,)
    """
    r = params[P_RADIUS]
    gap = params[P_GAP]
    near = params[P_NEAR]
    cos_gate = params[P_SHADE_COS]
    hysteresis = params[P_HYSTERESIS]
    iterations = int(params[P_ITERATIONS])
    budget = int(params[P_BUDGET])
    tol = 0.25 * gap
    nobj = table.shape[0]

    # goal velocity (for damping): given, or a low-passed finite difference
    if use_vel:
        v0, v1, v2 = vel_in[0], vel_in[1], vel_in[2]
    elif io[IO_HAS_PREV] != 0.0 and dt > 0.0:
        alpha = dt / (dt + params[P_VELOCITY_TAU])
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

    p = np.empty(3)
    p[0], p[1], p[2] = io[IO_PROXY], io[IO_PROXY + 1], io[IO_PROXY + 2]
    g0, g1, g2 = goal[0], goal[1], goal[2]
    cn = np.empty((MAX_CONSTRAINTS, 3))
    cd = np.empty(MAX_CONSTRAINTS)
    cobj = np.empty(MAX_CONSTRAINTS, np.int64)
    ctri = np.empty(MAX_CONSTRAINTS, np.int64)
    cq = np.empty((MAX_CONSTRAINTS, 3))
    one_tri = np.empty(1, np.int64)
    one_d2 = np.empty(1)
    one_q = np.empty((1, 3))
    buf_tri = np.empty(NEAR_MAX, np.int64)
    buf_d2 = np.empty(NEAR_MAX)
    buf_q = np.empty((NEAR_MAX, 3))
    pl = np.empty(3)
    dl = np.empty(3)
    qv = np.empty(3)
    dv = np.empty(3)
    nc = 0
    tests = 0
    over = 0
    for k in range(nobj):
        mask[k] = 0

    # 1. the nearest contact, and any triangle the proxy overlaps, constrain from the start
    nearest_d2 = np.inf
    nearest_k = -1
    nearest_t = -1
    nq = np.empty(3)
    overlaps = False
    for k in range(nobj):
        if frames[k, F_PRESENT] == 0.0:
            continue
        tri, fn, cnr, lo, hi, left, right, start, count, order = object_arrays(table, k)
        _to_local(p, frames, k, pl)
        found, nt = near_triangles(
            pl,
            r + near,
            tri,
            fn,
            lo,
            hi,
            left,
            right,
            start,
            count,
            order,
            one_tri,
            one_d2,
            one_q,
        )
        tests += nt
        if found > 0 and one_d2[0] < nearest_d2:
            nearest_d2, nearest_k, nearest_t = one_d2[0], k, one_tri[0]
            nq[0], nq[1], nq[2] = one_q[0, 0], one_q[0, 1], one_q[0, 2]
        if found > 0 and one_d2[0] < r * r:
            overlaps = True
    if nearest_k >= 0:
        n0, n1, n2, d = _contact_plane(p, frames, table, nearest_k, nearest_t, nq, r, gap)
        nc = _add_plane(
            cn,
            cd,
            cobj,
            ctri,
            cq,
            nc,
            n0,
            n1,
            n2,
            d,
            nearest_k,
            nearest_t,
            nq[0],
            nq[1],
            nq[2],
            p,
            False,
            0.5 * gap,
        )
    if overlaps:  # rare: only right after a model update
        for k in range(nobj):
            if frames[k, F_PRESENT] == 0.0:
                continue
            tri, fn, cnr, lo, hi, left, right, start, count, order = object_arrays(table, k)
            _to_local(p, frames, k, pl)
            found, nt = near_triangles(
                pl, r, tri, fn, lo, hi, left, right, start, count, order, buf_tri, buf_d2, buf_q
            )
            tests += nt
            for j in range(found):
                nq[0], nq[1], nq[2] = buf_q[j, 0], buf_q[j, 1], buf_q[j, 2]
                n0, n1, n2, d = _contact_plane(p, frames, table, k, buf_tri[j], nq, r, gap)
                nc = _add_plane(
                    cn,
                    cd,
                    cobj,
                    ctri,
                    cq,
                    nc,
                    n0,
                    n1,
                    n2,
                    d,
                    k,
                    buf_tri[j],
                    nq[0],
                    nq[1],
                    nq[2],
                    p,
                    False,
                    0.5 * gap,
                )

    slipping = io[IO_SLIPPING]
    shaded = 0.0
    it = 0
    while it < iterations:
        it += 1
        # 2. force shading: bend the goal with the primary contact's interpolated normal
        x0, x1, x2 = g0, g1, g2
        forced = -1
        # friction and shading act only while the proxy really rests on the primary
        # plane (it may start a little above it, see `near`)
        touching = nc > 0 and cn[0, 0] * p[0] + cn[0, 1] * p[1] + cn[0, 2] * p[2] - cd[0] <= (
            2.0 * gap
        )
        if touching:
            k0 = cobj[0]
            behind = cn[0, 0] * g0 + cn[0, 1] * g1 + cn[0, 2] * g2 < cd[0]
            if frames[k0, F_SHADING] != 0.0 and behind:
                tri, fn, cnr, lo, hi, left, right, start, count, order = object_arrays(table, k0)
                t0 = ctri[0]
                qv[0], qv[1], qv[2] = cq[0, 0], cq[0, 1], cq[0, 2]
                sl0, sl1, sl2, share = shaded_normal(
                    qv,
                    tri[t0, 0],
                    tri[t0, 1],
                    tri[t0, 2],
                    fn[t0],
                    cnr[t0, 0],
                    cnr[t0, 1],
                    cnr[t0, 2],
                    cos_gate,
                )
                if share > 0.0:
                    s0, s1, s2 = _rotate(frames, k0, sl0, sl1, sl2)
                    f0, f1, f2 = _rotate(frames, k0, fn[t0, 0], fn[t0, 1], fn[t0, 2])
                    if f0 * cn[0, 0] + f1 * cn[0, 1] + f2 * cn[0, 2] < 0.0:
                        s0, s1, s2 = -s0, -s1, -s2  # touched from the back of the sheet
                    if s0 * cn[0, 0] + s1 * cn[0, 1] + s2 * cn[0, 2] >= cos_gate:
                        h = (p[0] - g0) * s0 + (p[1] - g1) * s1 + (p[2] - g2) * s2
                        x0, x1, x2 = g0 + h * s0, g1 + h * s1, g2 + h * s2
                        forced = 0
        # 3. project onto the constraints
        ok, x0, x1, x2 = project_onto_constraints(x0, x1, x2, cn, cd, nc, forced, tol)
        if not ok and forced >= 0:
            forced = -1
            ok, x0, x1, x2 = project_onto_constraints(g0, g1, g2, cn, cd, nc, -1, tol)
        if not ok:
            break  # no consistent target: stay put this tick
        if forced >= 0:
            shaded = 1.0
        # 4. friction cone of the primary contact
        tx, ty, tz = x0, x1, x2
        if touching:
            k0 = cobj[0]
            mus = frames[k0, F_STATIC]
            mud = frames[k0, F_DYNAMIC]
            depth = math.sqrt((x0 - g0) ** 2 + (x1 - g1) ** 2 + (x2 - g2) ** 2)
            if (mus > 0.0 or mud > 0.0) and depth > 0.0:
                travel = math.sqrt((x0 - p[0]) ** 2 + (x1 - p[1]) ** 2 + (x2 - p[2]) ** 2)
                if slipping == 0.0:
                    if travel <= mus * depth:
                        tx, ty, tz = p[0], p[1], p[2]
                    else:
                        slipping = 1.0
                if slipping != 0.0:
                    limit = mud * depth
                    # (a proxy resting on the cone's edge has travel == limit up to rounding)
                    if travel > limit + STILL * gap:
                        f = limit / travel
                        tx = x0 + (p[0] - x0) * f
                        ty = x1 + (p[1] - x1) * f
                        tz = x2 + (p[2] - x2) * f
                    else:  # inside the dynamic cone: the proxy stops, and sticks again
                        tx, ty, tz = p[0], p[1], p[2]
                        slipping = 0.0
                    if travel < hysteresis * limit:
                        slipping = 0.0
        else:
            slipping = 0.0
        # 5. sweep the proxy towards the target
        d0, d1, d2 = tx - p[0], ty - p[1], tz - p[2]
        length = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
        if length <= STILL * gap:
            break
        dv[0], dv[1], dv[2] = d0, d1, d2
        best = 1.0
        best_k = -1
        best_t = -1
        for k in range(nobj):
            if frames[k, F_PRESENT] == 0.0:
                continue
            tri, fn, cnr, lo, hi, left, right, start, count, order = object_arrays(table, k)
            _to_local(p, frames, k, pl)
            _dir_to_local(dv, frames, k, dl)
            th, tt, nt = sweep_sphere_tree(
                pl,
                dl,
                r,
                best,
                tri,
                fn,
                lo,
                hi,
                left,
                right,
                start,
                count,
                order,
                budget - tests,
            )
            tests += nt
            if tests > budget:
                over = 1
                break
            if tt >= 0 and th < best:
                best, best_k, best_t = th, k, tt
        if over:
            break
        if best_k < 0:
            p[0], p[1], p[2] = tx, ty, tz
            break
        # contact at the hit: closest point and normal in the object's frame
        tri, fn, cnr, lo, hi, left, right, start, count, order = object_arrays(table, best_k)
        _to_local(p, frames, best_k, pl)
        _dir_to_local(dv, frames, best_k, dl)
        for j in range(3):
            qv[j] = pl[j] + best * dl[j]
        c0, c1, c2, _ = closest_point_on_mesh_triangle(qv, tri, best_t)
        e0, e1, e2 = qv[0] - c0, qv[1] - c1, qv[2] - c2
        el = math.sqrt(e0 * e0 + e1 * e1 + e2 * e2)
        if el > 1e-9 * r:
            nl0, nl1, nl2 = e0 / el, e1 / el, e2 / el
        else:
            nl0, nl1, nl2 = fn[best_t, 0], fn[best_t, 1], fn[best_t, 2]
        n0, n1, n2 = _rotate(frames, best_k, nl0, nl1, nl2)
        w0, w1, w2 = _rotate(frames, best_k, c0, c1, c2)
        w0 += frames[best_k, 9]
        w1 += frames[best_k, 10]
        w2 += frames[best_k, 11]
        # stop `gap` (measured along the normal) short of the contact
        cosang = -(d0 * n0 + d1 * n1 + d2 * n2) / length
        back = gap / (length * max(cosang, 0.05))
        tp = max(0.0, best - back)
        p[0] += tp * d0
        p[1] += tp * d1
        p[2] += tp * d2
        d = n0 * w0 + n1 * w1 + n2 * w2 + r + gap
        nc = _add_plane(
            cn,
            cd,
            cobj,
            ctri,
            cq,
            nc,
            n0,
            n1,
            n2,
            d,
            best_k,
            best_t,
            c0,
            c1,
            c2,
            p,
            True,
            0.5 * gap,
        )

    # 6. force from the active constraints (touching and with the goal behind them)
    nact = 0
    kobj = 0
    ksum = 0.0
    bsum = 0.0
    m0, m1, m2 = 0.0, 0.0, 0.0
    for i in range(nc):
        res = cn[i, 0] * p[0] + cn[i, 1] * p[1] + cn[i, 2] * p[2] - cd[i]
        behind = cn[i, 0] * g0 + cn[i, 1] * g1 + cn[i, 2] * g2 < cd[i]
        if res <= 2.0 * gap and behind:
            nact += 1
            m0 += cn[i, 0]
            m1 += cn[i, 1]
            m2 += cn[i, 2]
            k = cobj[i]
            if mask[k] == 0:
                mask[k] = 1
                kobj += 1
                ksum += frames[k, F_STIFFNESS]
                bsum += frames[k, F_DAMPING]
    f0, f1, f2 = 0.0, 0.0, 0.0
    depth = 0.0
    stiffness = 0.0
    if nact > 0:
        stiffness = ksum / kobj
        damping = bsum / kobj
        f0 = stiffness * (p[0] - g0)
        f1 = stiffness * (p[1] - g1)
        f2 = stiffness * (p[2] - g2)
        fm = math.sqrt(f0 * f0 + f1 * f1 + f2 * f2)
        depth = fm / stiffness if stiffness > 0.0 else 0.0
        if fm > 0.0 and damping > 0.0:
            u0, u1, u2 = f0 / fm, f1 / fm, f2 / fm
            fd = -damping * (v0 * u0 + v1 * u1 + v2 * u2)
            total = max(fm + fd, 0.0)  # damping may soften the push, never turn it into a pull
            f0, f1, f2 = u0 * total, u1 * total, u2 * total
        ml = math.sqrt(m0 * m0 + m1 * m1 + m2 * m2)
        if ml > 0.0:
            m0, m1, m2 = m0 / ml, m1 / ml, m2 / ml
    else:
        slipping = 0.0
    io[IO_PROXY], io[IO_PROXY + 1], io[IO_PROXY + 2] = p[0], p[1], p[2]
    io[IO_SLIPPING] = slipping
    io[IO_FORCE], io[IO_FORCE + 1], io[IO_FORCE + 2] = f0, f1, f2
    io[IO_ACTIVE] = nact
    io[IO_DEPTH] = depth
    io[IO_NORMAL], io[IO_NORMAL + 1], io[IO_NORMAL + 2] = m0, m1, m2
    io[IO_STIFFNESS] = stiffness
    io[IO_TESTS] = tests
    io[IO_OVER_BUDGET] = over
    io[IO_ITERATIONS] = it
    io[IO_PRIMARY] = cobj[0] if nc > 0 else -1
    io[IO_SHADED] = shaded
    io[IO_CONSTRAINTS] = nc


@nb.njit(cache=True, nogil=True)
def depenetrate(p, table, frames, r, gap, rounds):  # pragma: no cover - compiled
    """Move the sphere at ``p`` (in place) out of every object it overlaps or is inside.

    For each object the closest point and the side of its interpolated vertex
    normal decide (see :func:`collision.signed_clearance`); the sphere is put
    ``r + 2 gap`` from that point on the outside. Repeats up to ``rounds``
    times (leaving one object may enter another). Returns the number of moves.
    """
    pl = np.empty(3)
    moves = 0
    for _ in range(rounds):
        moved = False
        for k in range(table.shape[0]):
            if frames[k, F_PRESENT] == 0.0:
                continue
            tri, fn, cnr, lo, hi, left, right, start, count, order = object_arrays(table, k)
            _to_local(p, frames, k, pl)
            c, q0, q1, q2, o0, o1, o2 = signed_clearance(
                pl, r, tri, fn, cnr, lo, hi, left, right, start, count, order
            )
            if c >= gap:
                continue
            x0 = q0 + (r + 2.0 * gap) * o0
            x1 = q1 + (r + 2.0 * gap) * o1
            x2 = q2 + (r + 2.0 * gap) * o2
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
        tri, fn, cnr, lo, hi, left, right, start, count, order = object_arrays(table, k)
        _to_local(p, frames, k, pl)
        out[k] = signed_clearance(pl, r, tri, fn, cnr, lo, hi, left, right, start, count, order)[0]


def check_step_inputs(
    device_position: np.ndarray, dt: float, device_velocity: np.ndarray | None = None
) -> tuple[np.ndarray, float, np.ndarray | None]:
    """Validated ``(goal (3,) m, dt s, velocity (3,) m/s or None)`` for a renderer tick.

    Raises :class:`protocol.errors.UserError` (a ``ValueError``) naming the field when a
    value is not finite, has the wrong shape, or ``dt <= 0``; nothing is changed then, so a
    NaN from a device never reaches the renderer's state (its velocity filter, the proxy).
    """
    goal = np.ascontiguousarray(device_position, np.float64).reshape(-1)
    if goal.shape != (3,) or not np.all(np.isfinite(goal)):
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
    iterations : max sweeps per tick (bounds the work per tick)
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
        iterations: int = 4,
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
        self.io[IO_PRIMARY] = -1
        self.io[IO_PROXY : IO_PROXY + 3] = p
        self.mask[:] = 0
        self.depenetrate()
        self.initialized = True

    def depenetrate(self) -> int:
        """Push the proxy out of any object it overlaps (after a model update)."""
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
        if not self.initialized:
            self.reset(goal)
        if device_velocity is None:
            proxy_step(
                goal,
                self._no_velocity,
                False,
                float(dt),
                self.io,
                self.world.table,
                self.world.frames,
                self.params,
                self.mask,
            )
        else:
            proxy_step(
                goal,
                device_velocity,
                True,
                float(dt),
                self.io,
                self.world.table,
                self.world.frames,
                self.params,
                self.mask,
            )
        return self.io[IO_FORCE : IO_FORCE + 3]
