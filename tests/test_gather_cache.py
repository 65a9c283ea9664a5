"""The gather cache (proxy.gather_cached) against fresh gathers (proxy.gather_constraints).

A cached answer must be exactly the one a new query gives: same count, same rows, for a
smaller or equal search radius at the same point; any other query, and any query after
the world's poses, presence or meshes changed, is a real gather.
"""

from __future__ import annotations

import numpy as np

from operator_client.meshes import box
from operator_client.proxy import (
    C_WIDTH,
    MAX_CONSTRAINTS,
    ProxyRenderer,
    gather_cached,
    gather_constraints,
)
from operator_client.world import Material, Pose, World
from tessellator import sphere, tessellate

R = 0.001
GAP = 1e-7


def _world() -> World:
    ball = tessellate(sphere(), 0.004, method="global")
    return World.from_meshes(
        [ball, box((0.01, 0.01, 0.01), (0.04, 0.0, 0.0))],
        Material(800.0),
        metres=0.025,
    )


def _fresh(p, world, reach):
    cs = np.zeros((MAX_CONSTRAINTS, C_WIDTH))
    nc, tests = gather_constraints(p, world.table, world.frames, R, GAP, reach, cs)
    return nc, cs[:nc].copy(), tests


def _cached(p, world, reach, r: ProxyRenderer):
    cs = np.zeros((MAX_CONSTRAINTS, C_WIDTH))
    nc, tests = gather_cached(
        p, world.table, world.frames, R, GAP, reach, cs, r.gather_cache, r.gather_table
    )
    return nc, cs[:nc].copy(), tests


def test_cached_answers_equal_fresh_gathers_near_the_surface():
    world = _world()
    r = ProxyRenderer(world, R)
    rng = np.random.default_rng(7)
    reused = 0
    for _ in range(300):
        u = rng.normal(size=3)
        # points 0.9 .. 1.3 mm from the 25 mm sphere: overlapping, touching, near, clear
        p = u / np.linalg.norm(u) * (0.025 + rng.uniform(0.0009, 0.0013))
        first = rng.uniform(0.0, 4e-4)
        nc0, cs0, t0 = _cached(p, world, first, r)  # fills the cache
        fresh = _fresh(p, world, first)
        assert nc0 == fresh[0] and np.array_equal(cs0, fresh[1]) and t0 == fresh[2]
        for reach in (first, 0.5 * first, rng.uniform(0.0, first), 0.0):
            nc, cs, tests = _cached(p, world, reach, r)
            ref_nc, ref_cs, _ = _fresh(p, world, reach)
            assert nc == ref_nc
            np.testing.assert_array_equal(cs, ref_cs)
            reused += tests == 0
        # a larger radius is a real query, and its answer is right
        nc, cs, tests = _cached(p, world, first + 3e-4, r)
        ref_nc, ref_cs, ref_tests = _fresh(p, world, first + 3e-4)
        assert (nc, tests) == (ref_nc, ref_tests)
        np.testing.assert_array_equal(cs, ref_cs)
    assert reused == 4 * 300


def test_a_moved_or_changed_world_is_gathered_again():
    world = _world()
    r = ProxyRenderer(world, R)
    p = np.array([0.0, 0.0, 0.025 + R + 2e-5])
    nc, cs, tests = _cached(p, world, 1e-4, r)
    assert nc >= 1 and tests > 0
    assert _cached(p, world, 1e-4, r)[2] == 0  # reused
    world.set_pose(0, Pose(translation=np.array([0.0, 0.0, 5e-5])))  # the sphere moves up
    nc, cs, tests = _cached(p, world, 1e-4, r)
    ref = _fresh(p, world, 1e-4)
    assert tests > 0 and nc == ref[0]
    np.testing.assert_array_equal(cs, ref[1])
    world.set_geometry(0, None)  # the mesh is removed
    assert _cached(p, world, 1e-4, r)[0] == 0
    # a different point is a real query
    assert _cached(p + 1e-9, world, 1e-4, r)[2] == _fresh(p + 1e-9, world, 1e-4)[2]


def test_reset_and_depenetrate_invalidate():
    world = _world()
    r = ProxyRenderer(world, R)
    p = np.array([0.0, 0.0, 0.025 + R + 2e-5])
    _cached(p, world, 1e-4, r)
    r.reset(p)
    assert _cached(p, world, 1e-4, r)[2] > 0
    r.depenetrate()
    assert _cached(p, world, 1e-4, r)[2] > 0
