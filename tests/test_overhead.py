"""The orchestration shortcuts of multi-patch tessellation (branch ``overhead``): each
one against the route it replaces, bitwise, and the meshes against brute-force checks."""

from __future__ import annotations

import numpy as np
import pytest

from tessellator import adaptive, api, tessellate
from tessellator.bezier_eval import patch_normals, patch_normals_many
from tessellator.evaluate import normals
from tessellator.freeform import FREEFORM_SHAPES
from tessellator.shapes import sphere, torus


def _surfaces():
    return [sphere(), torus(), FREEFORM_SHAPES["bicubic"](), FREEFORM_SHAPES["rational53"]()] + (
        FREEFORM_SHAPES["patches32"]()[:8]  # the top pole ring and the ring below it
    )


def _params(s, rng, n=600):
    (u0, u1), (v0, v1) = s.domain_u, s.domain_v
    p = np.column_stack([rng.uniform(u0, u1, n), rng.uniform(v0, v1, n)])
    q = n // 6  # on every boundary side (poles among them) and at the corners
    p[:q, 0], p[q : 2 * q, 0], p[2 * q : 3 * q, 1], p[3 * q : 4 * q, 1] = u0, u1, v0, v1
    p[4 * q : 4 * q + 4] = [[u0, v0], [u0, v1], [u1, v0], [u1, v1]]
    return p


def test_batched_normals_are_bitwise_each_surfaces_own_and_the_bspline_normals():
    rng = np.random.default_rng(3)
    surfaces = _surfaces()
    items = [(adaptive.surface_patches(s), _params(s, rng)) for s in surfaces]
    items = [(bp, p, s.domain_u, s.domain_v) for (bp, p), s in zip(items, surfaces, strict=True)]
    batched = patch_normals_many(items)
    alone = np.concatenate([patch_normals(*item) for item in items])
    np.testing.assert_array_equal(batched.view(np.uint64), alone.view(np.uint64))
    nudged = 0
    for (bp, p, _, _), s in zip(items, surfaces, strict=True):
        got = patch_normals(bp, p, s.domain_u, s.domain_v)
        # independent: the B-spline form's normals (Cox-de Boor, numpy), same pole rule
        np.testing.assert_allclose(got, normals(s, p[:, 0], p[:, 1]), atol=1e-7)
        np.testing.assert_allclose(np.linalg.norm(got, axis=1), 1.0, atol=1e-12)
        nudged += int(np.sum(p[:, 0] == s.domain_u[0]))
    assert nudged > 0
    assert patch_normals_many([]).shape == (0, 3)


def test_shared_sides_cache_is_per_list_of_surface_objects():
    surfaces = FREEFORM_SHAPES["patches32"]()
    first = api.shared_sides(surfaces)
    assert api.shared_sides(surfaces) is first  # same objects: the kept answer
    assert first == api._find_shared_sides(surfaces)
    # another list starting with the same object is answered afresh
    fewer = surfaces[:2]
    assert api.shared_sides(fewer) == api._find_shared_sides(fewer)
    pairs = api.shared_sides(fewer).items()
    assert all(i < 2 and j < 2 for (i, _), found in pairs for j, *_ in found)
    # equal but new objects: the same answer, computed again
    again = FREEFORM_SHAPES["patches32"]()
    assert api.shared_sides(again) is not first
    assert api.shared_sides(again) == first
    # an entry whose ids match but whose objects are others (ids of dead objects are
    # reused) is not taken: the weak references name the objects it was made for
    again = FREEFORM_SHAPES["patches32"]()
    _, refs, _ = surfaces[0]._cache["shared_sides"]
    again[0]._cache["shared_sides"] = (tuple(id(s) for s in again), refs, {})
    assert api.shared_sides(again) == first


def _edge_counts_ok(faces: np.ndarray) -> bool:
    """Brute force: every undirected edge is used by exactly two triangles, once in each
    direction (closed, consistently oriented, no T-junction)."""
    count: dict[tuple[int, int], int] = {}
    for a, b, c in faces.tolist():
        for e in ((a, b), (b, c), (c, a)):
            count[e] = count.get(e, 0) + 1
    return all(n == 1 and count.get((b, a)) == 1 for (a, b), n in count.items())


@pytest.mark.parametrize("eps", [0.02])
def test_patches32_mesh_is_watertight_and_certified(eps):
    surfaces = FREEFORM_SHAPES["patches32"]()
    mesh = tessellate(surfaces, eps, threads=1)
    assert _edge_counts_ok(mesh.faces)
    assert mesh.stats["certified"] and mesh.stats["error_bound"] <= eps
    # every vertex has a unit normal (the pole vertices' normals are nudged off the pole)
    assert np.all(np.abs(np.linalg.norm(mesh.normals, axis=1) - 1.0) < 1e-9)


def test_refits_in_turn_give_bitwise_the_mesh_of_refits_on_threads(monkeypatch):
    """The conformity refits of a round are independent: in turn (the default) or on
    the pool (the previous route), the same mesh, bit for bit."""
    calls = []
    original = api.parallel_map

    def spy(fn, args, threads, pool=None):
        calls.append((fn.__name__, threads, pool is not None))
        return original(fn, args, threads, pool)

    monkeypatch.setattr(api, "parallel_map", spy)
    meshes = {}
    for parallel in (False, True):
        monkeypatch.setattr(api, "PARALLEL_REFITS", parallel)
        calls.clear()
        meshes[parallel] = tessellate(FREEFORM_SHAPES["patches32"](), 0.02, threads=2)
        refits = [c for c in calls if c[0] == "refit"]
        assert refits and all(c[1] == (2 if parallel else 1) and c[2] for c in refits)
    for name in ("vertices", "faces", "normals"):
        a, b = getattr(meshes[False], name), getattr(meshes[True], name)
        assert a.tobytes() == b.tobytes(), name
