"""Collapsed boundary sides (poles) get no forced vertices in the conformity rounds.

Every parameter of a collapsed side gives its one point, so another patch's pole
vertex found on it got an arbitrary parameter, which a patch with rows along that
side turned into a whole new line. Checked on patches32 (whose end rings have eight
pole sides) against the sides' control points (independent of the search) and by
edge counting on the welded mesh.
"""

from __future__ import annotations

from collections import Counter

import numpy as np

from tessellator import adaptive, api, bezier_eval, tessellate
from tessellator.freeform import FREEFORM_SHAPES


def _pole_sides(s) -> set[str]:
    """Sides whose control points all coincide (numpy, not the compiled side boxes)."""
    net = s.control_points
    rows = {"u0": net[0], "u1": net[-1], "v0": net[:, 0], "v1": net[:, -1]}
    return {k: r for k, r in rows.items() if np.all(r == r[0])}.keys()


def test_pole_sides_get_no_forced_values_and_the_mesh_is_closed(monkeypatch):
    surfaces = FREEFORM_SHAPES["patches32"]()
    poles = {id(s): set(_pole_sides(s)) for s in surfaces}
    assert sum(len(p) for p in poles.values()) == 8  # the top and bottom rings' poles
    node_is_pole = np.array([side in poles[id(s)] for s in surfaces for side in api.SIDES])
    forced, searched = [], []
    with_forced, adaptive_rows, search = (
        adaptive.with_forced,
        adaptive.adaptive_rows,
        api._search_sides,
    )

    def record_refit(surface, previous, flip, sides, *args, **kwargs):
        forced.append((surface, sides))
        return with_forced(surface, previous, flip, sides, *args, **kwargs)

    def record_build(surface, eps, budget, sides=None, *args, **kwargs):
        forced.append((surface, sides or {}))
        return adaptive_rows(surface, eps, budget, sides, *args, **kwargs)

    def record_search(*args):
        out = search(*args)
        searched.append(list(out))
        return out

    monkeypatch.setattr(adaptive, "with_forced", record_refit)
    monkeypatch.setattr(adaptive, "adaptive_rows", record_build)
    monkeypatch.setattr(api, "_search_sides", record_search)
    mesh = tessellate(surfaces, 0.01, threads=1)
    assert any(s for _, s in forced[32:])  # conformity refits happened
    for s, sides in forced:
        assert not any(len(sides.get(side, ())) for side in poles[id(s)])
    found = np.array([x for call in searched for x in call], int)
    # searched in every round, nothing on a pole (patches32: nothing at all, every side
    # that is not a pole is exactly shared)
    assert searched and not node_is_pole[found].any()
    assert mesh.stats["certified"] and mesh.stats["error_bound"] <= 0.01
    # watertight: every edge in exactly two triangles, once in each direction
    edges = np.concatenate([mesh.faces[:, [0, 1]], mesh.faces[:, [1, 2]], mesh.faces[:, [2, 0]]])
    directed = Counter(map(tuple, edges.tolist()))
    assert max(directed.values()) == 1
    assert all((b, a) in directed for a, b in directed)
    # (no absolute triangle count: it moves with every change to the proofs, e.g. 1,976 with
    # the reparametrised one-sided fan proof, 2,022 with the bilinear one)


def test_corner_points_are_not_searched_and_the_mesh_is_the_same(monkeypatch):
    """Points at a side's end are its corner vertex: skipping them changes nothing
    (bitwise, against END_REACH = 0: every candidate searched by Newton) but the
    number of side searches; a point inside a side is still found."""
    calls = []
    search = adaptive.boundary_side_params

    def counting(*args):
        calls.append(args[1])
        return search(*args)

    monkeypatch.setattr(adaptive, "boundary_side_params", counting)
    # in surface order some corner points reach the Newton search past the side boxes
    # (dense first, the boxes rule out every one, with END_REACH 0 too)
    monkeypatch.setattr(api, "DENSE_FIRST", False)
    meshes, searches = [], []
    for reach in (0.0, api.END_REACH):
        calls.clear()
        monkeypatch.setattr(api, "END_REACH", reach)
        meshes.append(tessellate(FREEFORM_SHAPES["patches32"](), 0.02, threads=1))
        searches.append(len(calls))
    for a in ("vertices", "faces", "normals"):
        np.testing.assert_array_equal(getattr(meshes[0], a), getattr(meshes[1], a))
    assert searches[1] < searches[0]
    # one surface, its side v0 split in two patches' worth: a point at the side's
    # middle is found, one at its end (within END_REACH tol) is not
    s = FREEFORM_SHAPES["bicubic"]()
    (u0, u1), (v0, _) = s.domain_u, s.domain_v
    mid, end = bezier_eval.patch_points(
        adaptive.surface_patches(s), np.array([[(u0 + u1) / 2, v0], [u0, v0]])
    )
    geometry = api._side_geometry(s)
    lo, hi = api._side_box(s, "v0", 1e-9)
    net = geometry[2][0]
    ends = np.zeros((4, 2, 3))
    ends[2] = [net[0, 0, :3] / net[0, 0, 3], net[-1, -1, :3] / net[-1, -1, 3]]
    side_lo = np.full((2, 4, 3), np.inf)
    side_hi = np.full((2, 4, 3), -np.inf)
    side_lo[0, 2], side_hi[0, 2] = lo, hi
    pts = np.array([mid, end + 1e-14])
    got = api._search_sides(
        [s, s],
        pts,
        np.array([1, 1]),
        np.zeros((2, 4), bool),
        np.zeros((2, 4, 2, 4), bool),
        side_lo,
        side_hi,
        api._RowSet(np.empty((0, 4))),
        1e-9,
        [np.array([u0, u1])] * 8,
        np.full(8, u0),
        np.full(8, u1),
        np.full(8, 1e-12),
        np.concatenate([ends, np.zeros((4, 2, 3))]),
    )
    assert list(got) == [2]
    np.testing.assert_allclose(got[2], [(u0 + u1) / 2], atol=1e-12)
