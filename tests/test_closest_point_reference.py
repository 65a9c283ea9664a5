"""The project's closest-point routines against an independent reference.

The error meter (surface -> mesh), the adaptive tests and the haptic proxy all measure
distances with :mod:`tessellator.aabb`; here that code is checked against
:func:`reference_geometry.closest_on_triangle` (the three cases written from the
definition), which is itself checked against brute force over dense barycentric
samples. Random triangles (fixed seeds) include needles, near-degenerate slivers and
zero-length edges; query points are drawn so that every Voronoi region of a triangle
(inside, three edges, three vertices, in front of and behind the plane) is hit.
"""

from __future__ import annotations

import numpy as np
import pytest
from reference_geometry import (
    EDGE_AB,
    EDGE_BC,
    EDGE_CA,
    FACE,
    VERTEX_A,
    VERTEX_B,
    VERTEX_C,
    closest_on_triangle,
    distance_to_own_triangles,
    distance_to_triangles,
    sampled_distance,
)

from operator_client.collision import near_triangles
from tessellator.aabb import (
    build_aabb_tree,
    closest_point_on_mesh_triangle,
    closest_point_on_triangle,
    closest_point_on_triangle_xyz,
    closest_point_single,
    closest_points,
)

EDGE_ENDS = {
    EDGE_AB: (VERTEX_A, VERTEX_B),
    EDGE_BC: (VERTEX_B, VERTEX_C),
    EDGE_CA: (VERTEX_C, VERTEX_A),
}


def random_triangle(rng: np.random.Generator, kind: str) -> np.ndarray:
    """(3, 3) corners: a generic triangle, a needle, an obtuse sliver or a zero-length edge."""
    a, b, c = rng.normal(size=(3, 3))
    if kind == "needle":
        c = a + (b - a) * rng.uniform(0.2, 0.8) + rng.normal(size=3) * 1e-3
    elif kind == "obtuse":
        c = 0.5 * (a + b) + rng.normal(size=3) * 0.05
    elif kind == "repeated-vertex":
        c = b.copy()
    elif kind == "scaled":
        scale = 10.0 ** rng.uniform(-4, 3)
        a, b, c = a * scale, b * scale, c * scale
    return np.stack([a, b, c])


def query_points(rng: np.random.Generator, tri: np.ndarray, n: int) -> np.ndarray:
    """Points near the triangle in every region: barycentric combinations with weights in
    [-1, 2] (outside past edges and corners) lifted off the plane by up to the size."""
    size = np.linalg.norm(np.ptp(tri, axis=0))
    w = rng.uniform(-1.0, 2.0, size=(n, 2))
    w = np.column_stack([w, 1.0 - w.sum(axis=1)])  # affine weights: any point of the plane
    normal = np.cross(tri[1] - tri[0], tri[2] - tri[0])
    norm = np.linalg.norm(normal)
    normal = normal / norm if norm > 0 else np.zeros(3)
    lift = rng.uniform(-1, 1, size=(n, 1)) * size
    lift[: n // 8] = 0.0  # points in the plane itself
    return w @ tri + lift * normal + rng.normal(size=(n, 3)) * 1e-3 * size


KINDS = ["generic", "needle", "obtuse", "repeated-vertex", "scaled"]


@pytest.mark.parametrize("kind", KINDS)
def test_reference_agrees_with_brute_force_over_barycentric_samples(kind):
    rng = np.random.default_rng(KINDS.index(kind))
    for _ in range(6):
        tri = random_triangle(rng, kind)
        p = query_points(rng, tri, 300)
        d, q, _ = closest_on_triangle(p, *tri)
        size = np.linalg.norm(np.ptp(tri, axis=0))
        brute, cover = sampled_distance(p, *tri)
        rounding = 1e-12 * size
        assert np.all(brute >= d - rounding), "a sample is nearer than the reference"
        assert np.all(brute <= d + cover + rounding), "the reference misses nearer points"
        # the returned point is on the triangle and at the returned distance
        np.testing.assert_allclose(np.linalg.norm(q - p, axis=1), d, rtol=1e-12, atol=rounding)
        on, cover = sampled_distance(q, *tri)
        assert np.all(on <= cover + rounding)


def _project_routines(p: np.ndarray, tri: np.ndarray) -> dict[str, tuple[np.ndarray, int]]:
    a, b, c = tri
    out = {}
    x = closest_point_on_triangle(p, a, b, c)
    out["closest_point_on_triangle"] = (np.array(x[:3]), x[3])
    x = closest_point_on_triangle_xyz(*p, *a, *b, *c)
    out["closest_point_on_triangle_xyz"] = (np.array(x[:3]), x[3])
    x = closest_point_on_mesh_triangle(p, tri[None], 0)
    out["closest_point_on_mesh_triangle"] = (np.array(x[:3]), x[3])
    return out


@pytest.mark.parametrize("kind", KINDS)
def test_triangle_routines_match_the_reference_in_every_region(kind):
    rng = np.random.default_rng(100 + KINDS.index(kind))
    seen: set[int] = set()
    for _ in range(8):
        tri = random_triangle(rng, kind)
        size = np.linalg.norm(np.ptp(tri, axis=0))
        pts = query_points(rng, tri, 120)
        d_ref, q_ref, region_ref = closest_on_triangle(pts, *tri)
        for p, d, q, reg in zip(pts, d_ref, q_ref, region_ref, strict=True):
            for name, (x, region) in _project_routines(p, tri).items():
                got = np.linalg.norm(x - p)
                # the distance is what matters, and the point must be the closest one
                # (unique for a non-degenerate triangle: distance^2 is strictly convex)
                assert got == pytest.approx(d, rel=1e-9, abs=1e-12 * size), (name, p, tri)
                if kind != "repeated-vertex":
                    assert np.linalg.norm(x - q) <= 1e-7 * size, (name, p, tri)
                    # the region code names the case (or a neighbour on a shared boundary)
                    if reg in EDGE_ENDS:
                        assert region in (reg, *EDGE_ENDS[reg]), (name, reg, region)
                    elif reg != FACE:
                        assert region == reg or region in [
                            e for e, ends in EDGE_ENDS.items() if reg in ends
                        ], (name, reg, region)
                    else:
                        assert region in (FACE, EDGE_AB, EDGE_BC, EDGE_CA), (name, region)
                    seen.add(int(reg))
    if kind == "generic":
        assert seen == set(range(7)), seen  # every case of the routine was exercised


def test_every_case_is_hit_exactly_on_a_right_triangle():
    """Hand-made points with known answers: one per region, on and off the plane."""
    tri = np.array([[0.0, 0.0, 0.0], [2.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    cases = [  # (point, closest, region)
        ((0.5, 0.25, 0.3), (0.5, 0.25, 0.0), FACE),
        ((-1.0, -1.0, 0.5), (0.0, 0.0, 0.0), VERTEX_A),
        ((3.0, -0.5, -0.2), (2.0, 0.0, 0.0), VERTEX_B),
        ((-0.5, 2.0, 0.0), (0.0, 1.0, 0.0), VERTEX_C),
        ((1.0, -3.0, 1.0), (1.0, 0.0, 0.0), EDGE_AB),
        ((-2.0, 0.5, -1.0), (0.0, 0.5, 0.0), EDGE_CA),
        # edge bc: x + 2y = 2; the point (1, 0.5) + t (1, 2) projects back onto (1, 0.5)
        ((1.5, 1.5, 0.7), (1.0, 0.5, 0.0), EDGE_BC),
    ]
    for p, closest, region in cases:
        p = np.array(p)
        d_ref, q_ref, r_ref = closest_on_triangle(p[None], *tri)
        np.testing.assert_allclose(q_ref[0], closest, atol=1e-15)
        assert r_ref[0] == region
        for name, (x, reg) in _project_routines(p, tri).items():
            np.testing.assert_allclose(x, closest, atol=1e-15, err_msg=name)
            assert reg == region, (name, reg, region)


def random_mesh(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    """A soup of n small random triangles in the unit cube (some sharing vertices)."""
    centres = rng.uniform(0, 1, size=(n, 1, 3))
    tri = centres + rng.normal(size=(n, 3, 3)) * 0.08
    tri[::7, 2] = tri[::7, 1]  # zero-length edges
    return tri.reshape(-1, 3), np.arange(3 * n).reshape(n, 3)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_tree_queries_find_the_nearest_triangle_of_the_whole_mesh(seed):
    rng = np.random.default_rng(200 + seed)
    v, f = random_mesh(rng, 300)
    tree = build_aabb_tree(v, f)
    pts = rng.uniform(-0.3, 1.3, size=(1500, 3))
    d_ref, _ = distance_to_triangles(pts, v[f])
    d, closest, face = closest_points(tree, pts)
    np.testing.assert_allclose(d, d_ref, rtol=1e-12, atol=1e-15)
    # the closest point lies on the named face at the named distance
    d_face = np.array(
        [closest_on_triangle(p[None], *v[f[k]])[0][0] for p, k in zip(pts, face, strict=True)]
    )
    np.testing.assert_allclose(d_face, d_ref, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(np.linalg.norm(closest - pts, axis=1), d_ref, rtol=1e-12)
    # with a search radius: the nearest triangle inside it, or none
    for p, want in zip(pts[:200], d_ref[:200], strict=True):
        for radius in (0.5 * want, 2.0 * want + 1e-9):
            d2, *_, t, _ = closest_point_single(p, *tree.arrays(), radius * radius)
            if want < radius:
                assert t >= 0 and np.sqrt(d2) == pytest.approx(want, rel=1e-12)
            else:
                assert t == -1


@pytest.mark.parametrize("seed", [0, 1])
def test_near_triangles_lists_every_triangle_within_the_radius_nearest_first(seed):
    """The proxy's neighbourhood query (operator_client.collision.near_triangles)."""
    rng = np.random.default_rng(300 + seed)
    v, f = random_mesh(rng, 200)
    keep = np.linalg.norm(np.cross(v[f][:, 1] - v[f][:, 0], v[f][:, 2] - v[f][:, 0]), axis=1) > 0
    f = f[keep]  # the proxy's meshes have no zero-area faces (their normals are defined)
    tri = np.ascontiguousarray(v[f])
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    fn /= np.linalg.norm(fn, axis=1, keepdims=True)
    tree = build_aabb_tree(v, f)
    arrays = tree.arrays()[:-1]
    for p in rng.uniform(0, 1, size=(60, 3)):
        all_d = distance_to_own_triangles(np.broadcast_to(p, (len(tri), 1, 3)), tri)[:, 0]
        for radius, cap in ((0.15, 64), (0.3, 8)):
            out_t = np.empty(cap, np.int64)
            out_d2 = np.empty(cap)
            out_q = np.empty((cap, 3))
            found, _ = near_triangles(p, radius, tri, fn, *arrays, out_t, out_d2, out_q)
            want = np.argsort(all_d)
            want = want[all_d[want] < radius][:cap]
            assert found == len(want)
            np.testing.assert_allclose(np.sqrt(out_d2[:found]), all_d[want], rtol=1e-12)
            np.testing.assert_allclose(all_d[out_t[:found]], all_d[want], rtol=1e-12)
            q_dist = np.linalg.norm(out_q[:found] - p, axis=1)
            np.testing.assert_allclose(q_dist, all_d[want], rtol=1e-12)


def test_vectorised_reference_matches_the_per_triangle_reference():
    """:func:`distance_to_own_triangles` (used by the per-piece tests) is the same case
    analysis vectorised over triangles."""
    rng = np.random.default_rng(400)
    tri = np.stack([random_triangle(rng, kind) for kind in KINDS[:3] * 20])
    pts = np.stack([query_points(rng, t, 50) for t in tri])
    got = distance_to_own_triangles(pts, tri)
    want = np.stack([closest_on_triangle(p, *t)[0] for p, t in zip(pts, tri, strict=True)])
    np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-12)
