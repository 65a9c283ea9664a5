"""Finger-proxy rendering, driven tick by tick in virtual time (no clock is read)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from operator_client import collision
from operator_client.meshes import box, plate
from operator_client.proxy import IO_OVER_BUDGET, IO_SHADED, ProxyRenderer
from operator_client.world import Material, Pose, World
from tessellator import sphere, tessellate, torus
from tessellator.aabb import build_aabb_tree, closest_points

DT = 0.001
R = 0.025  # sphere radius in metres (1 model unit = 25 mm)
RADIUS = 0.001  # proxy radius


def box_clearance(p: np.ndarray, half: np.ndarray, center=(0.0, 0.0, 0.0)) -> float:
    """Signed distance from the point to an axis-aligned box (negative inside)."""
    q = np.abs(np.asarray(p) - center) - half
    return float(np.linalg.norm(np.maximum(q, 0.0)) + min(q.max(), 0.0))


def settle(renderer: ProxyRenderer, goal, ticks: int = 40) -> np.ndarray:
    for _ in range(ticks):
        f = renderer.step(np.asarray(goal, float), DT)
    return f.copy()


@pytest.fixture(scope="module")
def coarse_sphere():
    mesh = tessellate(sphere(), 0.05, "global")  # 432 triangles, facets up to 11.6 deg off
    return mesh


def directions(n: int, seed: int = 1) -> np.ndarray:
    u = np.random.default_rng(seed).normal(size=(n, 3))
    return u / np.linalg.norm(u, axis=1, keepdims=True)


def test_proxy_rests_on_sphere_mesh_within_tolerance():
    mesh = tessellate(sphere(), 0.01, "global")
    bound = mesh.stats["error_bound"] * R  # certified Hausdorff bound, metres
    world = World.from_meshes([mesh], metres=R)
    for u in directions(30):
        r = ProxyRenderer(world, RADIUS)
        r.reset(u * (R + 0.005))
        force = settle(r, u * (R - 0.003))
        surface_point = r.proxy - (RADIUS + r.gap) * r.proxy / np.linalg.norm(r.proxy)
        # the contact point lies on the mesh, the mesh lies within `bound` of the sphere
        assert abs(np.linalg.norm(surface_point) - R) <= bound + 1e-9
        assert r.in_contact and np.linalg.norm(force) > 1.0
        # and the proxy is outside the mesh by its radius
        assert r.clearances()[0] >= -1e-9


def test_force_magnitude_is_stiffness_times_penetration():
    world = World.from_meshes([box((0.05, 0.05, 0.01))], Material(800.0))
    r = ProxyRenderer(world, RADIUS)
    r.reset([0, 0, 0.02])
    f = settle(r, [0.0, 0.0, 0.011 - 0.002])  # 2 mm below where the proxy rests
    assert f == pytest.approx([0, 0, 800.0 * (0.002 + r.gap)], abs=1e-9)


@pytest.mark.parametrize("shading", [False, True])
def test_force_direction_is_surface_normal(coarse_sphere, shading):
    """Without shading the force is the facet normal (within the facet angle of the
    exact normal); with force shading it is close to the exact NURBS normal."""
    world = World.from_meshes([coarse_sphere], Material(1000.0, force_shading=shading), metres=R)
    angles = []
    for u in directions(40):
        r = ProxyRenderer(world, RADIUS)
        r.reset(u * (R + 0.005))
        f = settle(r, u * (R - 0.003))
        exact = r.proxy / np.linalg.norm(r.proxy)  # sphere normal where the proxy is
        angles.append(np.degrees(np.arccos(np.clip(f @ exact / np.linalg.norm(f), -1, 1))))
    angles = np.array(angles)
    # how far this mesh's facets are from the exact normals at their corners
    tri = coarse_sphere.vertices[coarse_sphere.faces]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    fn /= np.linalg.norm(fn, axis=1, keepdims=True)
    exact = tri / np.linalg.norm(tri, axis=2, keepdims=True)
    facet_error = np.degrees(np.arccos(np.clip(np.einsum("ij,ikj->ik", fn, exact), -1, 1))).max()
    if shading:
        assert angles.max() < 1.0
    else:
        # the force follows the facets, visibly off the exact normal (what shading removes)
        assert 2.0 < angles.mean() and angles.max() <= facet_error + 0.5


def test_shading_is_per_object_and_off_for_flat_faces():
    cube = box((0.01, 0.01, 0.01), divisions=2)
    world = World.from_meshes([cube], Material(1000.0, force_shading=True))
    r = ProxyRenderer(world, RADIUS)
    r.reset([0.003, 0.002, 0.02])
    f = settle(r, [0.004, 0.002, 0.009])
    assert f[0] == pytest.approx(0.0, abs=1e-6) and f[1] == pytest.approx(0.0, abs=1e-6)
    assert r.io[IO_SHADED] == 0.0  # flat faces: the shading stage had nothing to bend


def _stroke_cube_paths():
    top = 0.01 - 0.003
    paths = []
    # across the top and over the +x edge at 1 m/s (1 mm per tick), then down the side
    p = [np.array([-0.008, 0, 0.02 - 0.0005 * i]) for i in range(26)]
    p += [np.array([-0.008 + 0.001 * i, 0, top]) for i in range(40)]
    p += [np.array([0.032 - 0.001 * i, 0, top - 0.0005 * i]) for i in range(60)]
    paths.append(p)
    # diagonally over a corner vertex at 2 m/s
    paths.append([np.array([-0.02 + 0.0014 * i, -0.02 + 0.0014 * i, top]) for i in range(40)])
    # straight through the cube at 5 m/s (5 mm per tick, the cube is 20 mm)
    paths.append([np.array([0.003, 0.002, 0.03 - 0.005 * i]) for i in range(20)])
    return paths


@pytest.mark.parametrize("path", range(3))
def test_no_pop_through_cube_edges_at_speed(path):
    half = np.array([0.01, 0.01, 0.01])
    world = World.from_meshes([box(half, divisions=3)])
    r = ProxyRenderer(world, RADIUS)
    goals = _stroke_cube_paths()[path]
    r.reset(goals[0] + [0, 0, 0.02])
    for g in goals:
        r.step(g, DT)
        assert box_clearance(r.proxy, half) >= RADIUS - 1e-9


def test_no_pop_through_thin_plate():
    thickness = 0.0002  # 0.2 mm, a tenth of the proxy's diameter
    half = np.array([0.02, 0.02, thickness / 2])
    world = World.from_meshes([plate(0.04, thickness)])
    r = ProxyRenderer(world, RADIUS)
    r.reset([0.0, 0.0, 0.01])
    # plunge through at 2 m/s while drifting sideways, then far below the plate
    for i in range(40):
        g = np.array([0.0005 * i, 0.0003 * i, 0.01 - 0.002 * i])
        r.step(g, DT)
        assert box_clearance(r.proxy, half) >= RADIUS - 1e-9
        assert r.proxy[2] > 0.0  # still on the top side
    assert np.linalg.norm(r.force) > 8.0  # held on top, far from the goal
    # fast lateral stroke under the surface and past the edge: the proxy wraps around
    for i in range(80):
        r.step(np.array([0.001 * i, 0.0, -0.002]), DT)
        assert box_clearance(r.proxy, half) >= RADIUS - 1e-9
    assert np.linalg.norm(r.force) == 0.0  # free below the plate, having gone round the edge


def test_no_sticking_in_concave_corners():
    half = 0.02
    room = box((half, half, half), inward=True, divisions=2)  # we are inside the box
    world = World.from_meshes([room])
    r = ProxyRenderer(world, RADIUS)
    r.reset([0, 0, 0])
    wall = half - RADIUS - r.gap
    # into the floor/wall edge (two planes)
    goal = np.array([0.025, 0.0, -0.025])
    f = settle(r, goal)
    assert r.proxy == pytest.approx([wall, 0, -wall], abs=1e-6)
    assert f == pytest.approx(1000.0 * (np.array([wall, 0, -wall]) - goal), abs=1e-3)
    # slide out of the corner along the floor: the proxy follows, no stale wall constraint
    for i in range(40):
        r.step(np.array([0.025 - 0.001 * i, 0.0, -0.025]), DT)
    assert r.proxy[0] == pytest.approx(-0.014, abs=1e-6)
    assert r.force[0] == pytest.approx(0.0, abs=1e-9)
    # into a vertex (three planes), along the edge line, then out into free space
    settle(r, [0.03, 0.03, -0.03])
    assert r.proxy == pytest.approx([wall, wall, -wall], abs=1e-6)
    for i in range(40):
        r.step(np.array([0.03, 0.03 - 0.002 * i, -0.03]), DT)
    assert r.proxy == pytest.approx([wall, -wall, -wall], abs=1e-6)
    settle(r, [0.0, 0.0, 0.0], ticks=3)
    assert r.proxy == pytest.approx([0, 0, 0], abs=1e-12) and not r.in_contact


def test_v_groove_slide_along_the_crease():
    """Two slopes meeting at a concave crease: pushing down and along it slides freely."""
    a = box((0.05, 0.05, 0.01), center=(0, 0, -0.01))
    rot = Pose.from_quaternion([np.cos(np.pi / 8), np.sin(np.pi / 8), 0, 0], [0, 0.0, 0.0])
    rot2 = Pose.from_quaternion([np.cos(np.pi / 8), -np.sin(np.pi / 8), 0, 0], [0, 0.0, 0.0])
    world = World.from_meshes([a, a], poses=[rot, rot2])
    r = ProxyRenderer(world, RADIUS)
    r.reset([0, 0, 0.02])
    settle(r, [0.0, 0.0, -0.005])
    y0 = r.proxy[1]
    for i in range(30):
        r.step(np.array([0.001 * i, 0.0, -0.005]), DT)
    assert r.proxy[0] == pytest.approx(0.029, abs=1e-6)  # slid along x without sticking
    assert r.proxy[1] == pytest.approx(y0, abs=1e-6)
    assert min(r.clearances()) >= -1e-9


def test_friction_holds_below_static_coefficient_and_slips_above():
    mu_s, mu_d = 0.5, 0.3
    world = World.from_meshes(
        [box((0.05, 0.05, 0.01), divisions=4)], Material(1000.0, 0.0, mu_s, mu_d)
    )
    r = ProxyRenderer(world, RADIUS)
    r.reset([0, 0, 0.02])
    rest = 0.01 + RADIUS + r.gap
    depth = 0.002
    settle(r, [0, 0, rest - depth], ticks=10)
    x0 = r.proxy[0]
    # tangential pull of 0.9 mu_s * depth: the proxy holds, the tangential force grows
    f = settle(r, [0.9 * mu_s * depth, 0, rest - depth], ticks=10)
    assert r.proxy[0] == x0
    assert abs(f[0]) / f[2] == pytest.approx(0.9 * mu_s, rel=1e-6)
    # beyond the static cone it slips and trails on the dynamic cone
    f = settle(r, [3 * mu_s * depth, 0, rest - depth], ticks=10)
    assert r.proxy[0] > x0
    assert abs(f[0]) / f[2] == pytest.approx(mu_d, rel=1e-6)


def test_frictionless_surface_has_no_tangential_force():
    world = World.from_meshes([box((0.05, 0.05, 0.01))])
    r = ProxyRenderer(world, RADIUS)
    r.reset([0, 0, 0.02])
    settle(r, [0, 0, 0.009])
    f = settle(r, [0.004, 0.001, 0.009], ticks=5)
    assert f[0] == pytest.approx(0, abs=1e-9) and f[1] == pytest.approx(0, abs=1e-9)


def test_objects_have_their_own_pose_and_material():
    soft, hard = Material(200.0), Material(2000.0)
    cube = box((0.01, 0.01, 0.01))
    poses = [Pose(translation=np.array([-0.02, 0, 0])), Pose(translation=np.array([0.02, 0, 0]))]
    world = World.from_meshes([cube, cube], [soft, hard], poses)
    r = ProxyRenderer(world, RADIUS)
    r.reset([-0.02, 0, 0.03])
    f_soft = settle(r, [-0.02, 0, 0.011 - 0.002])
    r.reset([0.02, 0, 0.03])
    f_hard = settle(r, [0.02, 0, 0.011 - 0.002])
    assert f_soft[2] == pytest.approx(200 * (0.002 + r.gap))
    assert f_hard[2] == pytest.approx(2000 * (0.002 + r.gap))
    assert r.touching(1) and not r.touching(0)


def test_rotated_object_contact_normal():
    angle = np.pi / 6
    q = [np.cos(angle / 2), 0, np.sin(angle / 2), 0]  # 30 degrees about y
    world = World.from_meshes([box((0.05, 0.05, 0.01))], poses=[Pose.from_quaternion(q, [0, 0, 0])])
    normal = np.array([np.sin(angle), 0, np.cos(angle)])
    r = ProxyRenderer(world, RADIUS)
    r.reset(normal * 0.03)
    f = settle(r, normal * 0.008)
    assert f / np.linalg.norm(f) == pytest.approx(normal, abs=1e-9)


def test_budget_exhausted_keeps_the_proxy_still():
    mesh = tessellate(sphere(), 0.002, "global")
    world = World.from_meshes([mesh], metres=R)
    r = ProxyRenderer(world, RADIUS, budget=5)
    r.reset([0, 0, R + 0.01])
    before = r.proxy
    r.step(np.array([0.0, 0.0, 0.0]), DT)  # a long sweep through many triangles
    assert r.io[IO_OVER_BUDGET] == 1.0  # over budget
    assert np.array_equal(r.proxy, before)
    assert r.clearances()[0] > 0


def test_sweep_primitive_matches_dense_sampling():
    """The tree sweep returns the earliest impact over all triangles of the mesh."""
    mesh = tessellate(torus(), 0.05, "global")
    world = World.from_meshes([mesh], metres=1.0)
    tri = world.objects[0].geometry.arrays["tri"]
    tree = build_aabb_tree(tri.reshape(-1, 3), np.arange(tri.shape[0] * 3).reshape(-1, 3))
    rng = np.random.default_rng(3)
    radius = 0.1
    s = np.linspace(0, 1, 4001)
    checked = 0
    for _ in range(60):
        p0, p1 = rng.uniform(-2, 2, 3), rng.uniform(-2, 2, 3)
        d, _, _ = closest_points(tree, p0 + s[:, None] * (p1 - p0))
        if d[0] < radius:
            continue  # starts overlapping: covered by the proxy tests
        t, _ = collision.sweep_sphere(world.table, 0, p0, p1, radius)
        inside = np.nonzero(d < radius)[0]
        if inside.size == 0:
            assert t == np.inf or d.min() < radius + 1e-3  # a graze between two samples
        else:
            assert s[inside[0] - 1] - 1e-9 <= t <= s[inside[0]] + 1e-9
            checked += 1
    assert checked >= 10


@settings(max_examples=15, deadline=None)
@given(st.integers(0, 10_000))
def test_proxy_never_inside_along_random_trajectories(seed):
    rng = np.random.default_rng(seed)
    mesh = _torus_mesh()
    world = World.from_meshes(
        [mesh, box((0.04, 0.04, 0.005), center=(0, 0, -0.018))],
        [Material(800.0, 0.5, 0.3, 0.2), Material(500.0)],
        metres=1.0,
    )
    r = ProxyRenderer(world, RADIUS)
    r.reset([0, 0, 0.05])
    goal = np.array([0.0, 0.0, 0.05])
    for _ in range(300):
        goal = np.clip(goal + rng.normal(scale=0.002, size=3), -0.05, 0.05)  # up to ~6 m/s
        r.step(goal, DT)
        assert min(r.clearances()) >= -1e-9
        assert np.all(np.isfinite(r.force))


_TORUS = None


def _torus_mesh():
    global _TORUS
    if _TORUS is None:
        m = tessellate(torus(), 0.02, "global")
        m.vertices = m.vertices * 0.012  # 12 mm: a tube of 6 mm radius
        _TORUS = m
    return _TORUS


def test_stroke_over_a_fine_sphere_with_friction_never_pulls():
    """Regression: on a finely meshed convex surface the proxy must slide and let go when
    the hand lifts; a proxy boxed in by nearby facets' planes would drag the hand."""
    from operator_client.devices.sim import SimDevice, stroke

    mesh = tessellate(sphere(), 0.0005, "global")  # ~40k triangles
    world = World.from_meshes([mesh], Material(800.0, 0.5, 0.2, 0.15), metres=0.0125)
    r = ProxyRenderer(world, RADIUS)
    script = stroke([0.0, 0.0, 0.0125], length=0.015, depth=0.006, speed=0.04)
    dev = SimDevice(script, seed=2)
    touched = 0
    for _ in range(int(script.duration * 1000) + 300):
        state = dev.read()
        f = r.step(state.position, DT, state.velocity)
        dev.set_force(f)
        outside = np.linalg.norm(state.position) - (0.0125 + RADIUS)
        if outside > 2e-4:
            assert np.linalg.norm(f) == 0.0, (outside, f)
        touched += r.in_contact
    assert touched > 500  # it did press and slide
    assert dev.position[0] > 0.007  # the hand got across


def test_scalar_closest_point_matches_the_array_form():
    """tessellator.aabb.closest_point_on_mesh_triangle (the kernels' fast form) equals
    closest_point_on_triangle, including triangles with a zero-length edge."""
    from tessellator.aabb import closest_point_on_mesh_triangle, closest_point_on_triangle

    rng = np.random.default_rng(5)
    tri = rng.normal(size=(500, 3, 3))
    tri[::25, 1] = tri[::25, 0]
    for t in range(500):
        p = rng.normal(size=3) * 2
        a = closest_point_on_triangle(p, tri[t, 0], tri[t, 1], tri[t, 2])
        b = closest_point_on_mesh_triangle(p, tri, t)
        assert np.allclose(a[:3], b[:3]) and a[3] == b[3]
