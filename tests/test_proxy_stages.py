"""The stage kernels of operator_client.proxy, one at a time, against closed forms."""

from __future__ import annotations

import math

import numba as nb
import numpy as np
import pytest
from scipy.optimize import minimize

from operator_client.meshes import box
from operator_client.proxy import (
    C_D,
    C_OBJ,
    C_WIDTH,
    MAX_CONSTRAINTS,
    STILL,
    advance_to_hit,
    contact_force,
    friction_target,
    gather_constraints,
    project_onto_constraints,
    residual,
    settle_target,
    shade_goal,
    sweep_proxy,
)
from operator_client.world import Material, World
from tessellator import sphere, tessellate

R = 0.001  # proxy radius
GAP = 1e-7
TOP = 0.01  # box top face, z


@pytest.fixture(scope="module")
def slab():
    return World.from_meshes([box((0.02, 0.02, TOP), divisions=2)], Material(1000.0, 2.0))


def planes(*rows) -> tuple[np.ndarray, int]:
    cs = np.zeros((MAX_CONSTRAINTS, C_WIDTH))
    for i, (n, d) in enumerate(rows):
        n = np.asarray(n, float) / np.linalg.norm(n)
        cs[i, :3], cs[i, C_D] = n, d
    return cs, len(rows)


def test_gather_takes_the_nearest_feature_within_reach(slab):
    cs = np.zeros((MAX_CONSTRAINTS, C_WIDTH))
    p = np.array([0.003, 0.002, TOP + R + GAP])
    nc, tests = gather_constraints(p, slab.table, slab.frames, R, GAP, 3 * GAP, cs)
    assert nc == 1 and tests > 0
    assert cs[0, :3] == pytest.approx([0, 0, 1]) and cs[0, C_D] == pytest.approx(TOP + R + GAP)
    lifted = p + [0, 0, 3e-5]
    assert gather_constraints(lifted, slab.table, slab.frames, R, GAP, 2e-5, cs)[0] == 0
    assert gather_constraints(lifted, slab.table, slab.frames, R, GAP, 5e-5, cs)[0] == 1
    # a proxy a model update left overlapping the surface: the plane is violated
    inside = np.array([0.003, 0.002, TOP + 0.5 * R])
    nc, _ = gather_constraints(inside, slab.table, slab.frames, R, GAP, 3 * GAP, cs)
    assert nc >= 1 and residual(cs, 0, *inside) == pytest.approx(-0.5 * R - GAP)


def test_shade_bends_the_goal_onto_the_shaded_plane_through_the_proxy():
    mesh = tessellate(sphere(), 0.05, "global")
    for shading in (True, False):
        world = World.from_meshes([mesh], Material(1000.0, force_shading=shading), metres=0.025)
        cs = np.zeros((MAX_CONSTRAINTS, C_WIDTH))
        u = np.array([0.3, 0.2, 0.93])
        u /= np.linalg.norm(u)
        p = u * (0.025 + R)
        nc, _ = gather_constraints(p, world.table, world.frames, R, GAP, 0.002, cs)
        assert nc == 1
        p = p + (cs[0, C_D] - cs[0, :3] @ p) * cs[0, :3]  # rest exactly on the primary plane
        goal = u * (0.025 - 0.002) + np.array([0.0005, 0, 0])
        x0, x1, x2, bent = shade_goal(goal, p, cs, nc, world.table, world.frames, 0.73, GAP)
        x = np.array([x0, x1, x2])
        assert bent == shading
        if not shading:
            assert np.array_equal(x, goal)
            continue
        s = (x - goal) / np.linalg.norm(x - goal)  # the shaded normal
        assert (x - p) @ s == pytest.approx(0.0, abs=1e-12)  # the plane goes through p
        assert 0.0 < np.degrees(np.arccos(s @ cs[0, :3])) < 12.0  # bent, by under a facet


def test_projection_is_the_constrained_minimum():
    rng = np.random.default_rng(4)
    for _ in range(40):
        n = rng.integers(1, 5)
        rows = [(rng.normal(size=3), rng.normal() * 0.01) for _ in range(n)]
        cs, nc = planes(*rows)
        g = rng.normal(size=3) * 0.02
        ok, *x = project_onto_constraints(*g, cs, nc, -1, 1e-12)
        cons = [
            {"type": "ineq", "fun": (lambda y, i=i, c=cs: c[i, :3] @ y - c[i, C_D])}
            for i in range(nc)
        ]
        ref = minimize(
            lambda y, g=g: np.sum((y - g) ** 2),
            g,
            constraints=cons,
            method="SLSQP",
            options={"ftol": 1e-16, "maxiter": 500},
        )
        if not ok:
            continue  # (an infeasible draw; SLSQP would report the same)
        assert np.all([residual(cs, i, *x) >= -1e-9 for i in range(nc)])
        assert np.linalg.norm(np.array(x) - g) <= np.linalg.norm(ref.x - g) + 1e-7


def test_settle_moves_a_target_inside_a_concave_surface_onto_the_offset_surface():
    # inside of a hollow sphere (radius 12.5 mm, normals inward): a concave bowl
    mesh = tessellate(sphere(), 0.002, "global")
    mesh.normals = -mesh.normals
    mesh.faces = mesh.faces[:, ::-1].copy()
    world = World.from_meshes([mesh], Material(1000.0), metres=0.0125)
    cs = np.zeros((MAX_CONSTRAINTS, C_WIDTH))
    p = np.array([0.0, 0.0, -(0.0125 - R - GAP)])
    p = p * 0.99999  # just inside the offset surface, on the free side
    nc, _ = gather_constraints(p, world.table, world.frames, R, GAP, 5e-5, cs)
    goal = np.array([0.004, 0.0, -0.0125 - 0.001])  # 4 mm along, 1 mm into the wall
    ok, *x = project_onto_constraints(*goal, cs, nc, -1, 0.25 * GAP)
    centre_dist = np.linalg.norm(x)
    assert centre_dist > 0.0125 - R  # the tangent-plane target is inside the wall's offset
    y0, y1, y2, nc2, tests = settle_target(*x, goal, p, cs, nc, world.table, world.frames, R, GAP)
    y = np.array([y0, y1, y2])
    assert nc2 > nc and tests > 0
    # on the offset surface of the mesh (which is within eps of the sphere), not inside it
    bound = 0.002 * 0.0125
    assert 0.0125 - R - bound - 1e-6 <= np.linalg.norm(y) <= 0.0125 - R + 1e-6
    assert y[0] > 0.003  # and still most of the way along


def test_friction_cone_closed_form():
    goal = np.array([0.0, 0.0, 0.0])
    p = np.array([0.0, 0.0, 0.002])
    depth = 0.002
    # inside the static cone: stick
    x = np.array([0.9 * 0.5 * depth, 0.0, 0.002])
    t0, t1, t2, slip = friction_target(*x, goal, p, 0.0, 0.5, 0.3, 0.6, GAP)
    assert (t0, t1, t2) == tuple(p) and slip == 0.0
    # outside: slip, trail on the dynamic cone (travel measured from x, depth |x - goal|)
    x = np.array([3 * 0.5 * depth, 0.0, 0.002])
    t0, t1, t2, slip = friction_target(*x, goal, p, 0.0, 0.5, 0.3, 0.6, GAP)
    depth_x = np.linalg.norm(x - goal)
    assert slip == 1.0 and np.linalg.norm(x - [t0, t1, t2]) == pytest.approx(0.3 * depth_x)
    # slipping, the goal back inside the dynamic cone: the proxy stays
    x = np.array([0.2 * depth, 0.0, 0.002])
    assert friction_target(*x, goal, p, 1.0, 0.5, 0.3, 0.6, GAP)[:3] == tuple(p)
    # frictionless: the target itself
    assert friction_target(*x, goal, p, 0.0, 0.0, 0.0, 0.6, GAP)[:3] == tuple(x)


def test_sweep_and_advance_stop_gap_short_of_the_surface(slab):
    p = np.array([0.001, 0.002, TOP + R + 0.005])
    d = np.array([0.0, 0.0, -0.01])
    frac, k, t, tests = sweep_proxy(p, d, slab.table, slab.frames, R, 10_000)
    assert k == 0 and frac == pytest.approx(0.5, abs=1e-12) and tests > 0
    row = np.empty(C_WIDTH)
    advance_to_hit(p, d, frac, k, t, slab.table, slab.frames, R, GAP, row)
    assert p[2] == pytest.approx(TOP + R + GAP, abs=1e-12)
    assert row[:3] == pytest.approx([0, 0, 1]) and row[C_D] == pytest.approx(TOP + R + GAP)
    assert row[C_OBJ] == 0
    free = sweep_proxy(p, np.array([0.003, 0.0, 0.0]), slab.table, slab.frames, R, 10_000)
    assert free[1] == -1 and free[0] == 1.0
    assert sweep_proxy(p, d, slab.table, slab.frames, R, 0)[1] == -2  # budget spent


def test_contact_force_is_spring_plus_damping_and_never_pulls(slab):
    cs, nc = planes(((0, 0, 1), TOP + R + GAP))
    p = np.array([0.0, 0.0, TOP + R + GAP])
    goal = np.array([0.0, 0.0, TOP + R + GAP - 0.002])
    mask = np.zeros(1, np.int64)
    out = np.empty(6)
    v = np.array([0.0, 0.0, -0.1])  # pressing in: damping adds
    nact, k, depth = contact_force(p, goal, v, cs, nc, slab.frames, GAP, mask, out)
    assert nact == 1 and k == 1000.0 and depth == pytest.approx(0.002)
    assert out[:3] == pytest.approx([0, 0, 1000.0 * 0.002 + 2.0 * 0.1])
    assert mask[0] == 1 and out[3:] == pytest.approx([0, 0, 1])
    v = np.array([0.0, 0.0, 10.0])  # pulling out fast: damping may cancel, never pull
    contact_force(p, goal, v, cs, nc, slab.frames, GAP, mask, out)
    assert out[2] == 0.0
    above = goal + [0, 0, 0.003]  # goal in front of the plane: no contact
    assert contact_force(p, above, v, cs, nc, slab.frames, GAP, mask, out)[0] == 0
    assert STILL < 1.0


def test_sweep_triangle_convexity_rejection_keeps_every_contact():
    """sweep_sphere_triangle rejects a triangle when the tangent bound of the (convex)
    distance along the path stays above r; on grazing slides over a fan of slivers (the
    pole case it is for) the first contact must still be found: against the exact
    distance sampled densely along the path and refined by bisection."""
    from operator_client.collision import sweep_sphere_triangle
    from tessellator.aabb import closest_point_on_triangle_xyz

    rng = np.random.default_rng(11)
    r = 1e-3
    n = 400
    # a fan of n slivers around the origin, tilted like the pole of a 25 mm sphere
    ang = np.linspace(0.0, 2 * np.pi, n + 1)
    rim = 1.5e-4
    drop = rim * rim / (2 * 0.025)
    tri = np.zeros((n, 3, 3))
    tri[:, 1] = np.c_[rim * np.cos(ang[:-1]), rim * np.sin(ang[:-1]), -np.full(n, drop)]
    tri[:, 2] = np.c_[rim * np.cos(ang[1:]), rim * np.sin(ang[1:]), -np.full(n, drop)]
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    fn = np.ascontiguousarray(cross / np.linalg.norm(cross, axis=1, keepdims=True))
    tri = np.ascontiguousarray(tri)

    @nb.njit
    def distances(tri, t, p0, d, s):  # exact distance at p0 + s d, for each s
        out = np.empty(s.shape[0])
        a, b, c = tri[t, 0], tri[t, 1], tri[t, 2]
        for i in range(s.shape[0]):
            x, y, z = p0[0] + s[i] * d[0], p0[1] + s[i] * d[1], p0[2] + s[i] * d[2]
            q0, q1, q2, _ = closest_point_on_triangle_xyz(
                x, y, z, a[0], a[1], a[2], b[0], b[1], b[2], c[0], c[1], c[2]
            )
            out[i] = math.sqrt((x - q0) ** 2 + (y - q1) ** 2 + (z - q2) ** 2)
        return out

    def dist(t, p):
        return distances(tri, t, p, np.zeros(3), np.zeros(1))[0]

    s = np.linspace(0.0, 1.0, 201)
    hits = rejected = 0
    for _ in range(60):
        # a sphere resting 0-2 um above the fan, sliding 20-80 um nearly tangentially
        foot = rng.uniform(-1.2e-4, 1.2e-4, 2)
        p0 = np.array([foot[0], foot[1], r + rng.uniform(0.0, 1e-6)])
        u = rng.normal(size=2)
        u /= np.linalg.norm(u)
        d = np.r_[u * rng.uniform(2e-5, 8e-5), rng.uniform(-3e-6, 1e-6)]
        for t in range(n):
            if dist(t, p0) < r:
                continue  # overlapping at the start: the caller's case, not this one
            got = sweep_sphere_triangle(p0, d, r, tri, fn, t, 1.0)
            ds = distances(tri, t, p0, d, s)
            below = np.nonzero(ds < r - 1e-12)[0]
            if below.size == 0:
                assert got == np.inf or ds.min() < r + 1e-9  # no contact, or a graze
                rejected += got == np.inf
                continue
            lo, hi = s[below[0] - 1], s[below[0]]
            for _ in range(40):
                mid = 0.5 * (lo + hi)
                lo, hi = (lo, mid) if dist(t, p0 + mid * d) < r else (mid, hi)
            assert abs(got - hi) < 1e-6, (t, got, hi)
            hits += 1
    assert hits >= 50 and rejected >= 1000
    # and beside single random triangles: edge and vertex contacts from within the slab
    edge_hits = 0
    for _ in range(1500):
        one = np.ascontiguousarray(rng.uniform(-1e-3, 1e-3, (1, 3, 3)))
        c = np.cross(one[0, 1] - one[0, 0], one[0, 2] - one[0, 0])
        if np.linalg.norm(c) < 1e-8:
            continue
        one_fn = np.ascontiguousarray((c / np.linalg.norm(c))[None])
        e = rng.integers(3)
        a, b = one[0, e], one[0, (e + 1) % 3]
        m = a + rng.uniform(0, 1) * (b - a)  # a point of an edge
        away = rng.normal(size=3)
        away /= np.linalg.norm(away)
        p0 = m + away * (r + rng.uniform(0.0, 3e-5))
        if abs((p0 - one[0, 0]) @ one_fn[0]) >= r or distances(one, 0, p0, p0 * 0, s[:1])[0] < r:
            continue  # only starts beside the triangle, within its slab, clear of it
        d = -away * rng.uniform(1e-5, 6e-5) + rng.normal(size=3) * 2e-5
        got = sweep_sphere_triangle(p0, d, r, one, one_fn, 0, 1.0)
        ds = distances(one, 0, p0, d, s)
        below = np.nonzero(ds < r - 1e-12)[0]
        if below.size == 0:
            assert got == np.inf or ds.min() < r + 1e-9
            continue
        lo, hi = s[below[0] - 1], s[below[0]]
        for _ in range(40):
            mid = 0.5 * (lo + hi)
            lo, hi = (lo, mid) if distances(one, 0, p0, d, np.array([mid]))[0] < r else (mid, hi)
        assert abs(got - hi) < 1e-6, (got, hi)
        edge_hits += 1
    assert edge_hits >= 100
