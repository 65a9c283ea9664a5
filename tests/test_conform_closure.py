"""The one-round conformity of multi-patch objects (tessellator.api._conform_boundaries:
exact-side closure, box candidates in numba, one thread pool) against independent
references: the previous round-by-round conformity kept here verbatim, a pure-Python
fixpoint of the side transfers, a numpy box test, and brute-force watertightness."""

from __future__ import annotations

import numpy as np
import pytest
from reference_geometry import on_side, side_param
from test_adaptive_fast import _fresh_bounds  # fresh proofs, no cache

from tessellator import adaptive, api, measure, tessellate
from tessellator.api import (
    SIDES,
    WELD_TOLERANCE,
    _distance_to_sorted,
    _RowSet,
    _side_box,
    shared_sides,
)
from tessellator.freeform import FREEFORM_SHAPES
from tessellator.knots import split_surface
from tessellator.shapes import sphere
from tessellator.surface import NurbsSurface


# ---- the previous conformity (main before the closure), the reference -----------------
def _side_values(s: NurbsSurface, params: np.ndarray, side: str) -> np.ndarray:
    (u0, u1), (v0, v1) = s.domain_u, s.domain_v
    if side[0] == "u":
        return params[params[:, 0] == (u0 if side == "u0" else u1), 1]
    return params[params[:, 1] == (v0 if side == "v0" else v1), 0]


def _old_conform_boundaries(surfaces, results, refit, rounds: int = 12, threads: int = 1):
    """Make patches that share boundary curves share their boundary vertices.

    Every boundary vertex of one patch that lies on a boundary side of another
    (within the weld tolerance, found by Newton on the side curve) becomes a
    forced vertex of that side, and the patch is refitted with it
    (``refit(surface, forced, previous result)``: its rows with the forced vertices
    added, re-proven where they changed), until no side gains a vertex: then the
    shared curves carry the same vertices from both sides and welding closes them
    without T-junctions. Every boundary vertex is looked up once: after the first
    round only the vertices that refitted patches gained are new (the ones seen
    before are in the forced sets already, and refits only add vertices).

    Shortcuts skip the search where its answer is known: a side that is bitwise the
    same curve as a side of another patch (:func:`shared_sides`) takes that patch's
    vertices on it by their parameters (mapped exactly); a point outside a side's
    control-hull box cannot lie on it; and a point that is bitwise one of the patch's
    own boundary vertices is one of its vertices already (the search could only add a
    second vertex at the same place, e.g. another parameter of a collapsed pole side,
    which welding merges anyway). Every other point still goes through the search.
    """
    scale = max(s.scale() for s in surfaces)
    tol = WELD_TOLERANCE * scale
    partners = shared_sides(surfaces)
    n = len(surfaces)
    boxes = [[_side_box(s, side, tol) for side in SIDES] for s in surfaces]
    side_lo = np.array([[b[0] for b in row] for row in boxes])  # (patches, 4, 3)
    side_hi = np.array([[b[1] for b in row] for row in boxes])
    forced: list[dict[str, np.ndarray]] = [{} for _ in surfaces]
    boundary: list[np.ndarray] = [np.empty((0, 3))] * len(surfaces)
    new: list[np.ndarray] = [np.empty((0, 3))] * len(surfaces)  # not yet looked up
    new_params: list[np.ndarray] = [np.empty((0, 2))] * len(surfaces)
    seen: list[_RowSet] = [_RowSet(np.empty((0, 3)))] * len(surfaces)
    fresh = list(range(len(surfaces)))  # patches whose boundary vertices are new
    for _ in range(rounds):
        for i in fresh:
            s, rm = surfaces[i], results[i][0]
            (u0, u1), (v0, v1) = s.domain_u, s.domain_v
            p = rm.params
            on = (p[:, 0] == u0) | (p[:, 0] == u1) | (p[:, 1] == v0) | (p[:, 1] == v1)
            # boundary vertices lie on the surface (two-sided meshes of several patches
            # pin them there): the proven positions are the surface points
            boundary[i] = rm.vertices[on]
            unseen = ~seen[i].contains(boundary[i])
            new[i], new_params[i] = boundary[i][unseen], p[on][unseen]
            seen[i] = seen[i].union(new[i])
        # every new vertex of the round in one array: position, owner, and on which of
        # its owner's sides it lies (bit k: SIDES[k])
        pts = np.concatenate([new[j] for j in fresh])
        owner = np.repeat(fresh, [len(new[j]) for j in fresh])
        bits = np.concatenate(
            [
                sum(on_side(surfaces[j], new_params[j], side) << k for k, side in enumerate(SIDES))
                for j in fresh
            ]
        ).astype(np.int64)
        # (patches, 4, points): which new points lie in each side's control hull box
        # (only those can be on the side)
        inbox = np.all(
            (pts[None, None] >= side_lo[:, :, None]) & (pts[None, None] <= side_hi[:, :, None]),
            axis=3,
        )
        # sides with anything to look at: another patch's point in the box, or a fresh
        # exact partner (a point in neither can give the side nothing)
        others_in_box = np.any(inbox & (owner[None, None, :] != np.arange(n)[:, None, None]), 2)
        fresh_set = set(fresh)
        rebuild = []
        for i, s in enumerate(surfaces):
            span = max(s.domain_u[1] - s.domain_u[0], s.domain_v[1] - s.domain_v[0])
            grew = False
            mine_i = owner == i
            for k, side in enumerate(SIDES):
                if not others_in_box[i, k] and not any(
                    m[0] in fresh_set for m in partners.get((i, side), [])
                ):
                    continue
                found = []
                # points the exact transfer covers are not searched again
                skip = mine_i.copy()
                for j, side_j, reverse, total in partners.get((i, side), []):
                    if j not in fresh_set:
                        continue
                    on_j = on_side(surfaces[j], new_params[j], side_j)
                    t = side_param(new_params[j][on_j], side_j)
                    found.append(total - t if reverse else t)
                    skip |= (owner == j) & ((bits >> SIDES.index(side_j)) & 1).astype(bool)
                cand = inbox[i, k] & ~skip
                if cand.any():
                    others = pts[cand]
                    others = others[~seen[i].contains(others)]  # own: vertices already
                    if len(others):
                        found.append(adaptive.boundary_side_params(s, side, others, tol))
                t = np.concatenate(found) if found else np.empty(0)
                if not t.size:
                    continue
                lo_t, hi_t = s.domain_v if side[0] == "u" else s.domain_u
                t = np.clip(t, lo_t, hi_t)
                have = np.concatenate(
                    [_side_values(s, results[i][0].params, side), forced[i].get(side, np.empty(0))]
                )
                if have.size:
                    t = t[_distance_to_sorted(t, np.sort(have)) > 1e-12 * span]
                if t.size:
                    forced[i][side] = np.unique(np.concatenate([forced[i].get(side, []), t]))
                    grew = True
            if grew:
                rebuild.append(i)
        if not rebuild:
            break
        # every refit of a round uses the boundaries from before it: independent
        redone = api.parallel_map(
            refit, [(surfaces[i], forced[i], results[i]) for i in rebuild], threads
        )
        for i, r in zip(rebuild, redone, strict=True):
            results[i] = r
        fresh = rebuild
    return results


def _closed_and_oriented(faces: np.ndarray) -> bool:
    """Brute force: every directed edge occurs once and its reverse once (each edge is
    shared by exactly two triangles, consistently oriented: no boundary, no T-junction)."""
    edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]).tolist()
    directed = {tuple(e) for e in edges}
    return len(directed) == len(edges) and all((b, a) in directed for a, b in directed)


def _shared_sides_equal(surfaces, parts) -> bool:
    """Every exactly shared side carries the same parameters from both patches."""
    for (i, side), found in shared_sides(surfaces).items():
        pi = parts.results[i][0].params
        mine = np.sort(side_param(pi[on_side(surfaces[i], pi, side)], side))
        for j, side_j, reverse, total in found:
            pj = parts.results[j][0].params
            t = side_param(pj[on_side(surfaces[j], pj, side_j)], side_j)
            theirs = np.sort(total - t if reverse else t)
            if len(mine) != len(theirs) or not np.allclose(mine, theirs, atol=1e-12, rtol=0):
                return False
    return True


def _run(surfaces, eps, monkeypatch, old: bool, threads: int = 1):
    """The mesh and its number of refit rounds (the previous path: main's)."""
    rounds = []
    original = api.parallel_map

    def counting(fn, args, *rest):
        rounds.append(fn.__name__ == "refit")
        return original(fn, args, *rest)

    with monkeypatch.context() as m:
        m.setattr(api, "parallel_map", counting)
        # the closure is compared on independently built patches (the path of updates;
        # first builds take their neighbours' vertices in turn and need few refits)
        m.setattr(api, "SEQUENTIAL_FORCED", False)
        if old:
            m.setattr(api, "STAGED_REFIT", False)
            m.setattr(
                api,
                "_conform_boundaries",
                lambda s, r, f, rounds=12, threads=1, pool=None, **_: _old_conform_boundaries(
                    s, r, f, rounds, threads
                ),
            )
        mesh = tessellate(surfaces, eps, threads=threads)
    return mesh, sum(rounds)


@pytest.mark.parametrize(
    "make, eps",
    [
        (lambda: FREEFORM_SHAPES["patches32"](), 0.02),
        (lambda: list(split_surface(sphere(), 0.5, "v")), 0.005),
    ],
    ids=["patches32", "split-sphere"],
)
def test_closure_conforms_like_the_round_by_round_path(make, eps, monkeypatch):
    new, new_rounds = _run(make(), eps, monkeypatch, old=False)
    old, old_rounds = _run(make(), eps, monkeypatch, old=True)
    surfaces = make()
    for mesh in (new, old):
        assert _closed_and_oriented(mesh.faces)
        assert _shared_sides_equal(surfaces, mesh.parts)
        assert measure(surfaces, mesh).hausdorff <= mesh.stats["error_bound"] <= eps
    # not more triangles than the previous path, and fewer refit rounds (the closure
    # brings in one round what rounds used to pass on side by side)
    assert new.triangles <= old.triangles
    assert new_rounds < old_rounds or new_rounds == old_rounds == 0


def test_threads_give_the_same_mesh():
    one = tessellate(FREEFORM_SHAPES["patches32"](), 0.02, threads=1)
    two = tessellate(FREEFORM_SHAPES["patches32"](), 0.02, threads=2)
    np.testing.assert_array_equal(one.faces, two.faces)
    np.testing.assert_array_equal(one.vertices, two.vertices)


# ---- the closure against a pure-Python fixpoint -----------------------------------------
def _reference_closure(have, pairs, lines, lo, hi, close):
    """Every value passed along every edge until nothing changes (the definition)."""
    want = {x: list(v) for x, v in enumerate(have)}
    edges = []
    for i, k, j, m, reverse, total in pairs:
        s, c = (-1.0, total) if reverse else (1.0, 0.0)
        edges += [(4 * i + k, 4 * j + m, s, c), (4 * j + m, 4 * i + k, s, c)]
    for i, (a, b) in lines:
        edges += [(4 * i + a, 4 * i + b, 1.0, 0.0), (4 * i + b, 4 * i + a, 1.0, 0.0)]
    changed = True
    while changed:
        changed = False
        for x, y, s, c in edges:
            for t in list(want[y]):
                value = min(max(s * t + c, lo[x]), hi[x])
                if all(abs(value - w) > close[x] for w in want[x]):
                    want[x].append(value)
                    changed = True
    return {x: np.sort(v) for x, v in want.items()}


@pytest.mark.parametrize("seed", range(12))
def test_exact_closure_is_the_fixpoint_of_the_transfers(seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(2, 7))
    nodes = [(i, k) for i in range(n) for k in range(4)]
    pairs = []
    for _ in range(int(rng.integers(1, 2 * n))):
        a, b = rng.choice(len(nodes), 2, replace=False)
        (i, k), (j, m) = nodes[a], nodes[b]
        if i != j:
            pairs.append((i, k, j, m, bool(rng.integers(2)), 1.0))
    lines = [(i, (0, 1) if rng.integers(2) else (2, 3)) for i in range(n) if rng.integers(2)]
    # dyadic values (exact under t -> 1 - t) and generic ones, the ends always present
    have = []
    for _ in range(4 * n):
        v = np.concatenate([[0.0, 1.0], rng.integers(1, 64, 3) / 64, rng.uniform(0, 1, 2)])
        have.append(np.unique(v[: int(rng.integers(2, 8))]))
    lo, hi = np.zeros(4 * n), np.ones(4 * n)
    close = np.full(4 * n, 1e-12)
    frames = api._side_frames(n, pairs, lines, close)
    out = api._exact_closure(have, {}, frames, lo, hi, close)
    expected = _reference_closure(have, pairs, lines, lo, hi, close)
    for x in range(4 * n):
        got = np.sort(np.concatenate([have[x], out.get(x, np.empty(0))]))
        assert len(got) == len(expected[x]), (seed, x)
        np.testing.assert_allclose(got, expected[x], atol=1e-12, rtol=0)


def test_exact_closure_takes_extra_values_and_handles_disagreeing_cycles():
    # three sides in a cycle of three reversals: t -> 1 - t around it disagrees with the
    # identity, so the group is closed by sweeps; node 1 also gets a searched value
    pairs = [(0, 0, 1, 0, True, 1.0), (1, 0, 2, 0, True, 1.0), (2, 0, 0, 0, True, 1.0)]
    have = [np.array([0.0, 0.25, 1.0])] + [np.array([0.0, 1.0])] * 11
    close = np.full(12, 1e-12)
    frames = api._side_frames(3, pairs, [], close)
    assert frames.root[0] == -1 and frames.edges
    out = api._exact_closure(have, {4: np.array([0.5])}, frames, np.zeros(12), np.ones(12), close)
    for x in (0, 4, 8):
        got = np.sort(np.concatenate([have[x], out.get(x, np.empty(0)), [0.5] if x == 4 else []]))
        np.testing.assert_array_equal(got, [0.0, 0.25, 0.5, 0.75, 1.0])


def test_side_candidates_match_the_broadcast_box_test():
    rng = np.random.default_rng(5)
    n, p = 5, 300
    pts = rng.uniform(-1, 1, (p, 3))
    owner = rng.integers(0, n, p)
    bits = rng.random((p, 4)) < 0.3
    covered = rng.random((n, 4, n, 4)) < 0.2
    side_lo = rng.uniform(-1, 0.5, (n, 4, 3))
    side_hi = side_lo + rng.uniform(0, 1.5, (n, 4, 3))
    side_lo[0, 1], side_hi[0, 1] = -np.inf, np.inf  # a side with a non-positive weight
    inbox = np.all(
        (pts[None, None] >= side_lo[:, :, None]) & (pts[None, None] <= side_hi[:, :, None]), axis=3
    )
    inbox &= owner[None, None, :] != np.arange(n)[:, None, None]
    inbox &= ~np.any(covered[:, :, owner, :] & bits[None, None], axis=3)
    # side ends: random, and for every other side one at (near) a candidate of it, the
    # other end exactly at another (corners within reach)
    ends = rng.uniform(-1, 1, (4 * n, 2, 3))
    reach = 2e-4
    for x in range(0, 4 * n, 2):
        q = np.nonzero(inbox.reshape(4 * n, p)[x])[0]
        if len(q) > 1:
            ends[x, 0], ends[x, 1] = pts[q[0]] + [1e-4, 0, 0], pts[q[-1]]
    triples = api._side_candidates(pts, owner, bits, covered, side_lo, side_hi, ends, reach)
    got = np.zeros((n, 4, p), bool)
    got[tuple(triples.T)] = True
    assert len(np.unique(triples, axis=0)) == len(triples)  # each once
    # the search's corner test as it was (numpy, after the kernel): not near either end
    gap = np.linalg.norm(pts[None, :, None] - ends[:, None], axis=3).min(axis=2)
    corner = (gap <= reach).reshape(n, 4, p)
    assert (inbox & corner).any()
    inbox &= ~corner
    np.testing.assert_array_equal(got, inbox)
    assert (np.diff(triples[:, 0] * 4 + triples[:, 1]) >= 0).all()  # sorted by (i, k)
    assert got.any() and not got.all()


def _numpy_side_box(s, side):
    net, _ = api._side_net(s, side)
    w = net[..., 3]
    xyz = (net[..., :3] / w[..., None]).reshape(-1, 3)
    lo, hi = xyz.min(0), xyz.max(0)
    if np.any(w <= 0):
        lo, hi = np.full(3, -np.inf), np.full(3, np.inf)
    return lo, hi, bool(np.ptp(xyz, axis=0).max() == 0.0)


def test_side_boxes_match_numpy_on_rational_split_and_pole_surfaces():
    shapes = FREEFORM_SHAPES["patches32"]() + list(split_surface(sphere(), 0.5, "v"))
    shapes += [FREEFORM_SHAPES[k]() for k in ("bicubic", "rational53", "unclamped")]
    collapsed = 0
    for s in shapes:
        for k, side in enumerate(SIDES):
            lo, hi, flat = _numpy_side_box(s, side)
            _, _, got_lo, got_hi, got_flat = api._side_geometry(s)[k]
            np.testing.assert_array_equal(got_lo, lo)
            np.testing.assert_array_equal(got_hi, hi)
            assert got_flat == flat
            collapsed += flat
    assert collapsed >= 8  # the poles of patches32's end rings and the sphere's


@pytest.mark.parametrize(
    "make, eps, ratio",
    [
        (lambda: FREEFORM_SHAPES["patches32"](), 0.02, 0.6),
        (lambda: list(split_surface(sphere(), 0.5, "v")), 0.005, 1.03),
    ],
    ids=["patches32", "split-sphere"],
)
def test_builds_in_turn_conform_with_fewer_triangles_and_refits(make, eps, ratio, monkeypatch):
    """Patches built in turn around their earlier neighbours' boundary vertices: closed,
    every exactly shared side carries the same parameters from both patches, the
    measured error is within the bound and eps, and at most ``ratio`` times the
    triangles (and no more refits, but 2) of independent builds followed by conformity refits.
    patches32: 958 against 2,110 (the independent builds' boundary vertices are
    passed on around each ring of patches); the two congruent sphere halves built
    independently happen to conform at once (2,552), the second one built around the
    first one's vertices gets 2 % more (2,604)."""
    calls = []
    original = adaptive.with_forced

    def counting(*args, **kwargs):
        calls.append(1)
        return original(*args, **kwargs)

    monkeypatch.setattr(adaptive, "with_forced", counting)
    meshes, refits = {}, {}
    for turn in (True, False):
        calls.clear()
        with monkeypatch.context() as m:
            m.setattr(api, "SEQUENTIAL_FORCED", turn)
            meshes[turn] = tessellate(make(), eps, threads=1)
        refits[turn] = len(calls)
    surfaces = make()
    mesh = meshes[True]
    assert _closed_and_oriented(mesh.faces)
    assert _shared_sides_equal(surfaces, mesh.parts)
    assert measure(surfaces, mesh).hausdorff <= mesh.stats["error_bound"] <= eps
    # every patch's stored bounds are its triangles' bounds proven afresh (no cache)
    for s, (rm, flip) in zip(surfaces, mesh.parts.results, strict=True):
        tri, fresh = _fresh_bounds(None, rm, eps, adaptive.surface_patches(s), flip)
        np.testing.assert_allclose(rm.bounds[tri], fresh, rtol=1e-9, atol=0)
        assert np.all(rm.bounds <= eps)
    assert mesh.triangles <= ratio * meshes[False].triangles
    # (the sphere halves: 2 refits, the first half takes the second one's additions)
    assert refits[True] <= max(refits[False], 2)
