"""The tree's per-node frames against brute force on a mesh where no frame fits: a soup of
random triangles (any size, any orientation, slivers, shared corners for exact ties).

tests/test_haptic_queries.py checks the same queries on the sphere's pole fan, where the
mean-normal frames are the tight ones; here the frames are arbitrary and the boxes loose,
so a bound that only holds for smooth patches, or a tie rule that depends on the walk,
would show.
"""

from __future__ import annotations

import numpy as np
import pytest
from test_haptic_queries import (  # the brute force, computed as the kernels do
    _all_distances_sq,
    _all_sweeps,
    _node_bounds,
)

from operator_client import collision
from operator_client.collision import contact_triangles, sweep_sphere_tree
from operator_client.world import ObjectGeometry

RADIUS = 0.001


@pytest.fixture(scope="module")
def soup():
    """600 random triangles in a 20 mm cube: a third slivers, and fans of 8 around 30
    shared corners (equidistant from points near the corner)."""
    rng = np.random.default_rng(21)
    centres = rng.uniform(-0.01, 0.01, (600, 1, 3))
    size = rng.choice([0.3e-3, 1e-3, 4e-3], (600, 1, 1))
    corners = centres + size * rng.normal(size=(600, 3, 3))
    sliver = rng.uniform(0, 1, 600) < 0.33
    corners[sliver, 2] = corners[sliver, 0] + rng.uniform(0.01, 0.05, (sliver.sum(), 1)) * (
        corners[sliver, 1] - corners[sliver, 0]
    )
    # the fans: their other corners on the side of a direction w, so points on the far
    # side (along -w) are nearest to the shared corner in every triangle of the fan
    shared = rng.uniform(-0.01, 0.01, (30, 3))
    w = rng.normal(size=(30, 3))
    w /= np.linalg.norm(w, axis=1, keepdims=True)
    corners[:240, 0] = np.repeat(shared, 8, axis=0)
    for j in (1, 2):
        corners[:240, j] = corners[:240, 0] + 1e-3 * (
            3.0 * np.repeat(w, 8, axis=0) + rng.normal(size=(240, 3))
        )
    vertices = corners.reshape(-1, 3)
    faces = np.arange(vertices.shape[0]).reshape(-1, 3)
    g = ObjectGeometry.from_mesh(vertices, faces, None, 1.0)
    g.fans = (shared, w)  # (for the query points)
    return g


def _query_points(rng, g, n):
    """Points near the soup's shared corners (ties), near other corners, and anywhere in
    and around it."""
    tri = g.arrays["tri"]
    shared, w = g.fans
    a, b = n // 3, n // 3
    fan = rng.integers(0, len(shared), a)
    return np.vstack(
        [
            shared[fan] - w[fan] * rng.uniform(0.2e-3, 1.4e-3, (a, 1)),
            tri[rng.integers(0, tri.shape[0], b), 1] + rng.normal(0, 0.4e-3, (b, 3)),
            rng.uniform(-0.013, 0.013, (n - a - b, 3)),
        ]
    )


def test_node_boxes_in_any_frame_bound_every_triangle_under_them(soup):
    a = soup.arrays
    tri, nodes = a["tri"], a["nodes"]
    k = nodes.shape[0]
    # the triangles under each node (leaf order: a contiguous range)
    first, last = np.empty(k, np.int64), np.empty(k, np.int64)
    for n in range(k - 1, -1, -1):
        x, y = int(nodes[n, collision.N_A]), int(nodes[n, collision.N_B])
        if x < 0:
            first[n], last[n] = -1 - x, -1 - x + y - 1
        else:
            first[n], last[n] = min(first[x], first[y]), max(last[x], last[y])
    rng = np.random.default_rng(22)
    positive = 0
    for p in _query_points(rng, soup, 80):
        d2 = _all_distances_sq(p, tri)
        near = np.array([d2[f : e + 1].min() for f, e in zip(first, last, strict=True)])
        bound = _node_bounds(p, nodes)
        assert np.all(bound <= near), np.max(bound - near)
        positive += np.count_nonzero(bound > 0)
    assert positive > 0.5 * 80 * k  # and the bound is not trivially 0


def test_gather_and_sweep_match_brute_force_ties_by_index(soup):
    a = soup.arrays
    tri, fn, nodes, order = a["tri"], a["face_normals"], a["nodes"], a["order"]
    rng = np.random.default_rng(23)
    cap = 8
    buf = [np.empty(cap, np.int64), np.empty(cap), np.empty((cap, 3))]
    ties, hits = 0, 0
    points = _query_points(rng, soup, 300)
    for i, p in enumerate(points):
        d2 = _all_distances_sq(p, tri)
        radius = 1.5 * RADIUS
        found, _ = contact_triangles(p, radius, RADIUS, tri, fn, nodes, order, *buf)
        if d2.min() >= radius**2:
            assert found == 0, i
        else:
            nearest = np.flatnonzero(d2 == d2.min())
            ties += len(nearest) > 1
            assert buf[0][0] == nearest[0] and buf[1][0] == d2.min(), i
            # the overlapping ones: the cap nearest closer than RADIUS, ties by index
            want = sorted((d2[t], t) for t in np.flatnonzero(d2 < RADIUS**2))[:cap]
            got = [(buf[1][j], buf[0][j]) for j in range(found) if buf[1][j] < RADIUS**2]
            assert got == want, i
        d = rng.normal(0, 2e-3, 3)
        want_t, want_tri = _all_sweeps(p, d, RADIUS, tri, fn)
        got_t, got_tri, _ = sweep_sphere_tree(p, d, RADIUS, 1.0, tri, fn, nodes, order, 1 << 40)
        assert got_t == want_t and got_tri == want_tri, i
        hits += want_t < np.inf
    assert ties >= 20 and hits >= 100, (ties, hits)  # 33 and 243, measured
