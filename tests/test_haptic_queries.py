"""The haptic mesh queries against brute force: the exact capsule-box cull of the sweep,
the gather's nearest-or-overlapping query, the packed tree and the leaf-ordered triangles.

The meshes include a global-grid sphere with its pole fan (116 slivers meet at the pole),
the case these queries were made faster for: every check runs on queries that slide just
above the surface there, where a loose cull or prune would let through (and a wrong one
would drop) the most triangles.
"""

from __future__ import annotations

import numba as nb
import numpy as np
import pytest

from operator_client import collision
from operator_client.collision import (
    NODE_WIDTH,
    contact_triangles,
    near_triangles,
    pack_nodes,
    segment_box_distance_sq,
    sweep_sphere_tree,
    sweep_sphere_triangle,
)
from operator_client.world import ObjectGeometry, World
from tessellator import sphere, tessellate, torus
from tessellator.aabb import box_distance_sq, closest_point_on_mesh_triangle

R = 0.025  # m per model unit
RADIUS = 0.001  # proxy radius, m
GAP = 1e-4 * RADIUS


@nb.njit(cache=True)
def _segment_box(p0, d, t_end, lo, hi):
    return segment_box_distance_sq(p0, d, t_end, lo[0], lo[1], lo[2], hi[0], hi[1], hi[2])


@nb.njit(cache=True)
def _all_distances(p, tri):
    """Distance from ``p`` to every triangle (brute force)."""
    out = np.empty(tri.shape[0])
    for t in range(tri.shape[0]):
        x, y, z, _ = closest_point_on_mesh_triangle(p, tri, t)
        out[t] = np.sqrt((x - p[0]) ** 2 + (y - p[1]) ** 2 + (z - p[2]) ** 2)
    return out


@nb.njit(cache=True)
def _all_distances_sq(p, tri):
    """Squared distance from ``p`` to every triangle, computed as the kernels do."""
    out = np.empty(tri.shape[0])
    for t in range(tri.shape[0]):
        x, y, z, _ = closest_point_on_mesh_triangle(p, tri, t)
        out[t] = (x - p[0]) ** 2 + (y - p[1]) ** 2 + (z - p[2]) ** 2
    return out


@nb.njit(cache=True)
def _all_sweeps(p0, d, r, tri, fn):
    """Earliest impact over every triangle, one by one (brute force); of equal times the
    smallest triangle index."""
    best, best_t = np.inf, -1
    for t in range(tri.shape[0]):
        th = sweep_sphere_triangle(p0, d, r, tri, fn, t, 1.0)
        if th < best:
            best, best_t = th, t
    return best, best_t


@pytest.fixture(scope="module")
def pole_sphere():
    """A 10k-triangle global-grid sphere (radius 25 mm) and its geometry."""
    mesh = tessellate(sphere(), 0.002, "global")
    world = World.from_meshes([mesh], metres=R)
    return world.objects[0].geometry


def _near_surface(rng, n, spread):
    """Points ``RADIUS + [0, 30] gap`` outside the sphere, within ``spread`` rad of the pole
    (+z); and the tangent directions there."""
    theta = spread * np.sqrt(rng.uniform(0, 1, n))
    phi = rng.uniform(0, 2 * np.pi, n)
    u = np.column_stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)])
    height = RADIUS + rng.uniform(0, 30, n) * GAP
    tangent = np.cross(u, rng.normal(size=(n, 3)))
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    return u * (R + height[:, None]), u, tangent


def test_segment_box_distance_matches_dense_sampling():
    """Exact to rounding: never above the sampled minimum, and below it by no more than
    the sampling step (the distance is 1-Lipschitz along the segment)."""
    rng = np.random.default_rng(11)
    samples = np.linspace(0.0, 1.0, 4001)
    for i in range(400):
        lo = rng.uniform(-1, 1, 3)
        hi = lo + rng.uniform(0, 1, 3) * (rng.uniform(0, 1, 3) > 0.15)  # some flat boxes
        p0 = rng.uniform(-2, 2, 3)
        d = rng.uniform(-2, 2, 3) * (rng.uniform(0, 1, 3) > 0.2)  # some axis-parallel
        t_end = rng.uniform(0, 1.5)
        x = p0 + (t_end * samples)[:, None] * d
        sampled = np.sqrt((((x - np.clip(x, lo, hi)) ** 2).sum(axis=1)).min())
        got = np.sqrt(_segment_box(p0, d, t_end, lo, hi))
        step = t_end * np.linalg.norm(d) / (len(samples) - 1)
        assert got <= sampled + 1e-12, i
        assert got >= sampled - 0.5 * step - 1e-12, i


def test_segment_box_distance_closed_forms():
    lo, hi = np.zeros(3), np.ones(3)
    # passing over the top face at height 0.5: the distance is 0.5
    p0, d = np.array([-1.0, 0.5, 1.5]), np.array([3.0, 0.0, 0.0])
    assert _segment_box(p0, d, 1.0, lo, hi) == pytest.approx(0.25, abs=1e-15)
    # stopping short of the box: the end point is nearest
    assert _segment_box(p0, d, 0.25, lo, hi) == pytest.approx(0.25**2 + 0.5**2, abs=1e-15)
    # through the box: 0
    assert _segment_box(np.array([-1.0, 0.5, 0.5]), d, 1.0, lo, hi) == 0.0
    # past the corner (1, 1) on the line x + y = 3: squared distance 1/2
    p0, d = np.array([3.0, 0.0, 0.5]), np.array([-3.0, 3.0, 0.0])
    assert _segment_box(p0, d, 1.0, lo, hi) == pytest.approx(0.5, abs=1e-15)
    # a point (no motion)
    assert _segment_box(np.array([2.0, 2.0, 2.0]), np.zeros(3), 1.0, lo, hi) == 3.0


def test_sweep_with_the_exact_cull_finds_the_earliest_impact_of_every_triangle(pole_sphere):
    """Slides just above the pole fan (tangential, and dipping into the surface), and
    sweeps from farther out: the tree's answer is the brute-force earliest impact."""
    a = pole_sphere.arrays
    tri, fn, nodes, order = a["tri"], a["face_normals"], a["nodes"], a["order"]
    rng = np.random.default_rng(12)
    p, u, tangent = _near_surface(rng, 300, 0.15)
    length = rng.uniform(0.0, 0.6e-3, 300)
    dip = rng.uniform(-0.02, 0.01, 300)  # slightly into the surface, or away from it
    hits = 0
    for i in range(300):
        d = length[i] * (tangent[i] + dip[i] * u[i])
        if i % 5 == 0:  # from 2 mm out, aimed at the sphere
            p0 = u[i] * (R + 2e-3)
            d = -u[i] * 3e-3 + tangent[i] * 1e-3
        else:
            p0 = p[i]
        want, want_t = _all_sweeps(p0, d, RADIUS, tri, fn)
        got, t, tests = sweep_sphere_tree(p0, d, RADIUS, 1.0, tri, fn, nodes, order, 1 << 40)
        assert got == want and t == want_t, i
        if want < np.inf:
            hits += 1
            assert sweep_sphere_triangle(p0, d, RADIUS, tri, fn, t, 1.0) == want
    assert hits >= 60


def test_contact_triangles_match_brute_force_and_near_triangles(pole_sphere):
    """Entry 0 is the nearest triangle; the entries closer than ``overlap`` are the
    nearest such triangles, in the order near_triangles lists them; ties (a fan's shared
    vertex) by triangle index, as brute force, whatever order the tree is walked in."""
    a = pole_sphere.arrays
    tri, fn, nodes, order = a["tri"], a["face_normals"], a["nodes"], a["order"]
    tree = (a["box_lo"], a["box_hi"], a["left"], a["right"], a["start"], a["count"], order)
    rng = np.random.default_rng(13)
    p, u, _ = _near_surface(rng, 200, 0.1)
    # and some the sphere overlaps by up to 0.2 mm, so that the overlap list is long
    p[::4] -= u[::4] * rng.uniform(0, 0.2e-3, (50, 1))
    cap = 8
    buf = [np.empty(cap, np.int64), np.empty(cap), np.empty((cap, 3))]
    ref = [np.empty(cap, np.int64), np.empty(cap), np.empty((cap, 3))]
    overlapping = 0
    ties = 0
    for i in range(200):
        radius = RADIUS + 0.05e-3
        dist = _all_distances(p[i], tri)
        found, _ = contact_triangles(p[i], radius, RADIUS, tri, fn, nodes, order, *buf)
        assert found >= 1
        assert np.sqrt(buf[1][0]) == pytest.approx(dist.min(), rel=1e-12)
        assert dist[buf[0][0]] == pytest.approx(dist.min(), rel=1e-12)
        d2 = _all_distances_sq(p[i], tri)
        assert buf[0][0] == np.flatnonzero(d2 == d2.min())[0] and buf[1][0] == d2.min()
        ties += np.count_nonzero(d2 == d2.min()) > 1
        np.testing.assert_allclose(np.linalg.norm(buf[2][0] - p[i]), dist.min(), rtol=1e-12)
        # the overlapping ones: the nearest `cap` triangles closer than RADIUS
        mine = [j for j in range(found) if buf[1][j] < RADIUS**2]
        want = np.sort(dist[dist < RADIUS])[:cap]
        np.testing.assert_allclose(np.sqrt(buf[1][mine]), want, rtol=1e-12)
        overlapping += len(mine) > 1
        # and exactly what near_triangles gives (the query the gather used before)
        ref_found, _ = near_triangles(p[i], radius, tri, fn, *tree, *ref)
        assert ref[0][0] == buf[0][0] and ref[1][0] == buf[1][0]
        theirs = [j for j in range(ref_found) if ref[1][j] < RADIUS**2]
        assert list(ref[0][theirs]) == list(buf[0][mine])
    assert overlapping >= 30
    assert ties >= 5  # the tie rule is exercised
    # nothing within the radius: none found
    far = np.array([0.0, 0.0, R + 3 * RADIUS])
    assert contact_triangles(far, 1.5 * RADIUS, RADIUS, tri, fn, nodes, order, *buf)[0] == 0


@nb.njit(cache=True)
def _node_coords_all(x, nodes):
    """``x (n, 3)`` in every node's frame: ``(k, n, 3)``."""
    out = np.empty((nodes.shape[0], x.shape[0], 3))
    for node in range(nodes.shape[0]):
        for i in range(x.shape[0]):
            out[node, i, 0], out[node, i, 1], out[node, i, 2] = collision._node_coords(
                x[i, 0], x[i, 1], x[i, 2], nodes, node
            )
    return out


def test_packed_nodes_are_the_tree_one_pair_of_cache_lines_per_node(pole_sphere):
    a = pole_sphere.arrays
    nodes = a["nodes"]
    assert nodes.shape == (a["left"].shape[0], NODE_WIDTH) and nodes.flags.c_contiguous
    assert nodes.ctypes.data % 128 == 0 and NODE_WIDTH * 8 == 128
    leaf = a["left"] < 0
    np.testing.assert_array_equal(nodes[~leaf, 6], a["left"][~leaf])
    np.testing.assert_array_equal(nodes[~leaf, 7], a["right"][~leaf])
    np.testing.assert_array_equal(nodes[leaf, 6], -1 - a["start"][leaf])
    np.testing.assert_array_equal(nodes[leaf, 7], a["count"][leaf])
    # every frame is orthonormal
    u, v = nodes[:, collision.N_U : collision.N_U + 3], nodes[:, collision.N_V : collision.N_V + 3]
    np.testing.assert_allclose(np.linalg.norm(u, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(v, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(np.einsum("ij,ij->i", u, v), 0.0, atol=1e-12)
    # each box holds the vertices under its node, in its frame, and is never larger than
    # the axis-aligned box (the world frame is one of the two candidates)
    first, last = _subtree_triangles(nodes)
    vol = lambda lo, hi: np.prod(hi - lo + 1e-3 * (hi - lo).max(axis=1, keepdims=True), axis=1)  # noqa: E731
    for node in range(0, nodes.shape[0], 7):
        x = a["tri"][a["order"][first[node] : last[node] + 1]].reshape(-1, 3)
        s = _node_coords_all(x, nodes[node : node + 1])[0]
        assert np.all(s >= nodes[node, 0:3]) and np.all(s <= nodes[node, 3:6]), node
    obb = vol(nodes[:, 0:3], nodes[:, 3:6])
    aabb = vol(a["box_lo"], a["box_hi"])
    assert np.all(obb <= aabb * (1 + 1e-6))
    # near the pole the grid's fans are tilted: most small boxes are in their own frames
    tilted = np.abs(u[:, 0] - 1.0) > 1e-9
    assert np.mean(tilted[(last - first) < 16]) > 0.5
    # built from the six arrays when a geometry is made from arrays without it
    rest = {k: v for k, v in a.items() if k != "nodes"}
    again = ObjectGeometry(rest)
    np.testing.assert_array_equal(again.arrays["nodes"], nodes)
    tree = ("box_lo", "box_hi", "left", "right", "start", "count", "tri", "face_normals", "order")
    np.testing.assert_array_equal(pack_nodes(*(a[k] for k in tree)), nodes)


def test_triangles_are_stored_in_leaf_order_with_their_own_normals():
    """The geometry's triangles are the mesh's faces (none lost, none repeated) in the
    tree's leaf order, each with its face normal and the mesh's normals at its corners."""
    mesh = tessellate(torus(), 0.01, "global")
    g = ObjectGeometry.from_mesh(mesh.vertices, mesh.faces, mesh.normals, 2.0)
    a = g.arrays
    np.testing.assert_array_equal(a["order"], np.arange(len(a["order"])))
    assert a["tri"].shape[0] == mesh.triangles
    want = np.sort((2.0 * mesh.vertices[mesh.faces]).reshape(-1, 9), axis=0)
    np.testing.assert_array_equal(np.sort(a["tri"].reshape(-1, 9), axis=0), want)
    # every leaf box holds its triangles
    leaf = np.nonzero(a["left"] < 0)[0]
    for node in leaf[:: max(1, len(leaf) // 200)]:
        ts = a["tri"][a["start"][node] : a["start"][node] + a["count"][node]]
        assert np.all(ts >= a["box_lo"][node] - 1e-15) and np.all(ts <= a["box_hi"][node])
    # face normals: unit, perpendicular to the edges, counter-clockwise
    e1, e2 = a["tri"][:, 1] - a["tri"][:, 0], a["tri"][:, 2] - a["tri"][:, 0]
    cross = np.cross(e1, e2)
    np.testing.assert_allclose(a["face_normals"], cross / np.linalg.norm(cross, axis=1)[:, None])
    # corner normals: the mesh's normal at that corner's vertex
    by_point = {tuple(2.0 * v): n for v, n in zip(mesh.vertices, mesh.normals, strict=True)}
    for t in range(0, a["tri"].shape[0], 97):
        for c in range(3):
            n = by_point[tuple(a["tri"][t, c])]
            np.testing.assert_allclose(a["corner_normals"][t, c], n / np.linalg.norm(n))
    # and the table row points at these arrays
    assert g.row[collision.ARRAY_FIELDS.index("nodes")] == a["nodes"].ctypes.data


@nb.njit(cache=True)
def _node_bounds(p, nodes):
    out = np.empty(nodes.shape[0])
    for n in range(nodes.shape[0]):
        out[n] = collision._node_distance_sq(p, nodes, n)
    return out


@nb.njit(cache=True)
def _aabb_bounds(p, lo, hi):
    out = np.empty(lo.shape[0])
    for n in range(lo.shape[0]):
        out[n] = box_distance_sq(p, lo[n], hi[n])
    return out


@nb.njit(cache=True)
def _capsule_nodes(p0, d, r, nodes):
    out = np.empty(nodes.shape[0], np.bool_)
    for n in range(nodes.shape[0]):
        out[n] = collision._capsule_may_touch_node(p0, d, 1.0, r, nodes, n)
    return out


def _subtree_triangles(nodes):
    """``first, last (k,)``: the triangles under each node are ``first..last`` (leaf order),
    checked to be contiguous."""
    k = nodes.shape[0]
    first, last, size = np.empty(k, np.int64), np.empty(k, np.int64), np.empty(k, np.int64)
    for n in range(k - 1, -1, -1):  # children have larger indices than parents (checked)
        a, b = int(nodes[n, 6]), int(nodes[n, 7])
        if a < 0:
            first[n], last[n], size[n] = -1 - a, -1 - a + b - 1, b
        else:
            assert a > n and b > n
            first[n], last[n] = min(first[a], first[b]), max(last[a], last[b])
            size[n] = size[a] + size[b]
    assert np.array_equal(last - first + 1, size)
    return first, last


def test_node_box_is_a_lower_bound_of_every_triangle_under_it(pole_sphere):
    """Brute force over every node and triangle: the distance to a node's box (in its
    frame) never exceeds the distance to a triangle under the node (points just above the
    pole fan and farther out); it is a real bound (positive for most small nodes 2 mm
    out), and just above the surface it separates far more nodes than axis-aligned
    boxes do (the reason for the frames: on the 1M-triangle sphere's slivers 5-20x fewer
    triangles were tested, measured)."""
    a = pole_sphere.arrays
    tri, nodes = a["tri"], a["nodes"]
    assert np.array_equal(a["order"], np.arange(tri.shape[0]))
    first, last = _subtree_triangles(nodes)
    rng = np.random.default_rng(5)
    p, u, _ = _near_surface(rng, 60, 0.2)
    p = np.vstack([p, u[:20] * (R + 2e-3)])
    small = (last - first) < 16
    positive = 0
    kept, kept_aabb = 0, 0
    leaf = a["left"] < 0
    for i in range(p.shape[0]):
        dist = _all_distances(p[i], tri)
        # the nearest triangle under each node: a running minimum over leaf order
        near = np.array([dist[f : l + 1].min() for f, l in zip(first, last, strict=True)])
        bound = np.sqrt(_node_bounds(p[i], nodes))
        assert np.all(bound <= near), (i, np.max(bound - near))
        if i >= 60:
            positive += np.mean(bound[small] > 0.5 * near[small])
        else:  # what a gather at the nearest distance keeps
            limit = dist.min()
            kept += np.count_nonzero(leaf & (bound <= limit))
            aabb = np.sqrt(_aabb_bounds(p[i], a["box_lo"], a["box_hi"]))
            kept_aabb += np.count_nonzero(leaf & (aabb <= limit))
    assert positive / 20 > 0.5
    # leaves a gather at the nearest distance opens: 380 vs 644 (measured)
    assert kept < 0.75 * kept_aabb, (kept, kept_aabb)


def test_capsule_node_cull_keeps_every_node_with_a_triangle_in_reach(pole_sphere):
    """A node is culled (its box in its frame) only if no triangle under it comes within r
    of the segment (brute force: distances from 65 points along it, which can only
    overestimate the segment's distance); and the cull does reject nodes."""
    a = pole_sphere.arrays
    tri, nodes = a["tri"], a["nodes"]
    first, last = _subtree_triangles(nodes)
    rng = np.random.default_rng(8)
    p, u, tangent = _near_surface(rng, 40, 0.15)
    culled = 0
    for i in range(40):
        d = rng.uniform(0.1e-3, 0.6e-3) * (tangent[i] + rng.uniform(-0.02, 0.01) * u[i])
        dist = np.min([_all_distances(p[i] + s * d, tri) for s in np.linspace(0, 1, 65)], axis=0)
        near = np.array([dist[f : l + 1].min() for f, l in zip(first, last, strict=True)])
        keep = _capsule_nodes(p[i], d, RADIUS, nodes)
        assert np.all(keep[near <= RADIUS]), i
        culled += np.count_nonzero(~keep)
    assert culled > 0
