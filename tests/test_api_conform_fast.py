"""The compiled conformity bookkeeping of multi-patch objects (tessellator.api:
_frames_kernel, _closure_kernel, _boundary_values, the side piece boxes) against
independent references: main's Python route before it (kept here verbatim, as the
reference), numpy per patch, dense samples of the side curves, brute-force box tests;
and whole tessellations bitwise the same as with main's route."""

from __future__ import annotations

import numpy as np
import pytest

from tessellator import adaptive, api, bezier_eval, tessellate
from tessellator.freeform import FREEFORM_SHAPES
from tessellator.knots import split_surface
from tessellator.shapes import sphere


# ---- main's route before the compiled bookkeeping (verbatim but for the names) -----------
def _old_conform_boundaries(
    surfaces, results, refit, rounds: int = 12, threads: int = 1, pool=None
):
    """Make patches that share boundary curves share their boundary vertices.

    A round gathers, for every boundary side, the parameters its vertices must have,
    refits every patch that lacks some (``refit(surface, forced, previous result)``:
    its rows with the forced vertices added, re-proven where they changed) and starts
    again until no side lacks a vertex: then the shared curves carry the same vertices
    from both sides and welding closes them without T-junctions.

    What a side must carry:

    * a side that is bitwise the same curve as a side of another patch
      (:func:`shared_sides`) carries the partner's parameters (mapped exactly), and
      that closes transitively in one round (:func:`_exact_closure`): a parameter
      forced onto a side that the refit turns into a whole new line (a u-line reaches
      both v-sides, in the patch's row direction) is on the opposite side too, and is
      passed on to that side's partner in the same round instead of the next;
    * any other boundary vertex of another patch that lies on the side (within the
      weld tolerance, found by Newton on the side curve). Each boundary vertex is
      looked up once (later rounds query only the vertices refits added); a point
      outside the side's control-hull box cannot lie on it, and a point bitwise one of
      the patch's own boundary vertices is one of its vertices already (the search
      could only add a second vertex at the same place, which welding merges anyway).
      Collapsed sides (poles) carry nothing: they are one point, which the patch has.

    Values within ``1e-12`` of the side's parameter span of a vertex it has are not
    forced again. Refits only add vertices, so the rounds end; ``rounds`` bounds them.
    """
    n = len(surfaces)
    scale = max(adaptive.breaks_and_scale(s)[2] for s in surfaces)
    tol = api.WELD_TOLERANCE * scale
    partners = api.shared_sides(surfaces)
    pairs = [
        (i, api.SIDES.index(side), j, api.SIDES.index(side_j), reverse, total)
        for (i, side), found in partners.items()
        for j, side_j, reverse, total in found
    ]
    # covered[i, k, j, m]: j's vertices on its side m reach side k of i by the exact transfer
    covered = np.zeros((n, 4, n, 4), bool)
    for i, k, j, m, _, _ in pairs:
        covered[i, k, j, m] = True
    fixed = np.array([[*s.domain_u, *s.domain_v] for s in surfaces])  # (n, 4) side values
    # node 4 i + k: side k of patch i; its parameter range and closeness
    lo = fixed[:, [2, 2, 0, 0]].ravel()
    hi = fixed[:, [3, 3, 1, 1]].ravel()
    close = np.repeat(1e-12 * np.maximum(fixed[:, 1] - fixed[:, 0], fixed[:, 3] - fixed[:, 2]), 4)
    geometry = [api._side_geometry(s) for s in surfaces]
    side_lo = np.array([[g[2] for g in row] for row in geometry]) - tol  # (patches, 4, 3)
    side_hi = np.array([[g[3] for g in row] for row in geometry]) + tol
    # a collapsed side (a pole) is searched for nothing: every parameter gives its one
    # point, so another patch's pole vertex got an arbitrary parameter there, and in a
    # patch with rows along that side the refit made it a whole new line (patches32:
    # 2,004 triangles with those lines at eps 0.01, 1,976 without; 11,224 and 11,196
    # at 0.002); the patch has a vertex at the pole anyway, and welding merges the two
    pole = np.array([[g[4] for g in row] for row in geometry], bool)  # (patches, 4)
    side_lo[pole], side_hi[pole] = np.inf, -np.inf  # an empty box: no candidates
    pole_node = pole.ravel()  # node 4 i + k
    # the end points of every side (node 4 i + k: ends[4 i + k] (2, 3)), from the end
    # control points (a Bezier curve interpolates them)
    ends = np.array(
        [
            [g[0][0, 0, :3] / g[0][0, 0, 3], g[0][-1, -1, :3] / g[0][-1, -1, 3]]
            for row in geometry
            for g in row
        ]
    )
    # refits keep each patch's row direction: its lines (a u-line reaches both v-sides)
    lines = [(i, (0, 1) if results[i][1] else (2, 3)) for i in range(n)]
    frames = _old_side_frames(n, pairs, lines, close)
    forced: list[np.ndarray] = [np.empty(0)] * (4 * n)  # every value forced so far
    have: list[np.ndarray] = [np.empty(0)] * (4 * n)  # the vertices' values
    # every boundary vertex looked up so far, as rows (x, y, z, patch)
    seen = api._RowSet(np.empty((0, 4)))
    fresh = list(range(n))  # patches whose boundary vertices are new
    for _ in range(rounds):
        pts, owner, bits = [], [], []
        for i in fresh:
            rm = results[i][0]
            p = rm.params
            on = p[:, [0, 0, 1, 1]] == fixed[i]  # (vertices, 4): on which side
            for k in range(4):
                have[4 * i + k] = np.sort(p[on[:, k], 1 - k // 2])
            on_any = on.any(axis=1)
            # boundary vertices lie on the surface (two-sided meshes of several patches
            # pin them there): the proven positions are the surface points
            pts.append(rm.vertices[on_any])
            owner.append(np.full(int(on_any.sum()), i))
            bits.append(on[on_any])
        pts, owner, bits = np.concatenate(pts), np.concatenate(owner), np.concatenate(bits)
        rows = np.column_stack([pts, owner.astype(float)])
        unseen = ~seen.contains(rows)
        pts, owner, bits, rows = pts[unseen], owner[unseen], bits[unseen], rows[unseen]
        seen = seen.union(rows)
        extra = api._search_sides(
            surfaces,
            pts,
            owner,
            bits,
            covered,
            side_lo,
            side_hi,
            seen,
            tol,
            have,
            lo,
            hi,
            close,
            ends,
        )
        for x, t in _old_exact_closure(have, extra, frames, lo, hi, close).items():
            extra[x] = np.concatenate([extra[x], t]) if x in extra else t
        rebuild = set()
        for x, t in extra.items():
            if pole_node[x]:  # the closure passes a line's value to both its ends
                continue
            if forced[x].size:  # asked for before (and not taken, e.g. on a pole row)
                t = t[api._distance_to_sorted(t, forced[x]) > close[x]]
            if t.size:
                forced[x] = np.union1d(forced[x], t)
                rebuild.add(x // 4)
        if not rebuild:
            break
        rebuild = sorted(rebuild)
        args = [
            (
                surfaces[i],
                {api.SIDES[k]: forced[4 * i + k] for k in range(4) if forced[4 * i + k].size},
                results[i],
            )
            for i in rebuild
        ]
        # every refit of a round uses the boundaries from before it: independent (but
        # run in turn unless api.PARALLEL_REFITS: they are Python holding the GIL)
        workers = threads if api.PARALLEL_REFITS else 1
        for i, r in zip(rebuild, api.parallel_map(refit, args, workers, pool), strict=True):
            results[i] = r
        fresh = rebuild
    return results


def _old_side_frames(n: int, pairs: list, lines: list, close: np.ndarray) -> api._SideFrames:
    """Group the sides that :func:`_exact_closure` closes: exact partners (``pairs``,
    see :func:`_conform_boundaries`) and a patch's two line sides (``lines``)."""
    adjacent: list[list[tuple]] = [[] for _ in range(4 * n)]
    for i, k, j, m, reverse, total in pairs:
        s, c = (-1.0, total) if reverse else (1.0, 0.0)
        # t on x = s t on y + c, and back: t on y = s t on x + c (s = -1 or c = 0)
        adjacent[4 * i + k].append((4 * j + m, s, c))
        adjacent[4 * j + m].append((4 * i + k, s, c))
    for i, (a, b) in lines:
        adjacent[4 * i + a].append((4 * i + b, 1.0, 0.0))
        adjacent[4 * i + b].append((4 * i + a, 1.0, 0.0))
    root = np.full(4 * n, -1)
    sign, offset = np.ones(4 * n), np.zeros(4 * n)
    group_close = close.copy()
    edges = []
    for start in range(4 * n):
        if root[start] >= 0 or not adjacent[start]:
            continue
        group, stack, agree = [start], [start], True
        root[start] = start
        while stack:
            x = stack.pop()
            for y, s, c in adjacent[x]:
                # t_root = sign_x t_x + offset_x, t_x = s t_y + c
                sy, oy = sign[x] * s, sign[x] * c + offset[x]
                if root[y] < 0:
                    root[y], sign[y], offset[y] = start, sy, oy
                    group.append(y)
                    stack.append(y)
                elif sign[y] != sy or abs(offset[y] - oy) > close[y]:
                    agree = False
        members = np.array(group)
        if agree:
            group_close[members] = close[members].max()
        else:
            root[members] = -1
            edges += [(x, y, s, c) for x in group for y, s, c in adjacent[x]]
    return api._SideFrames(root, sign, offset, group_close, edges)


def _old_exact_closure(
    have: list, extra: dict, frames: api._SideFrames, lo: np.ndarray, hi: np.ndarray, close
) -> dict[int, np.ndarray]:
    """The values every exactly shared side lacks once it has its partner's values
    (mapped) and both line sides of each patch have the same values, transitively.

    ``have[x]`` (sorted) and ``extra[x]`` are the values node x has and gets anyway.
    Each group of :func:`_side_frames` at once: all its values on the root's parameter,
    distinct within the group's closeness, mapped back to every member and clipped to
    its range ``[lo[x], hi[x]]``, those not within ``close[x]`` of one it has are new;
    groups whose maps disagree by sweeps over their edges (at most
    :data:`api.CLOSURE_SWEEPS`). Returns ``{node: new values}``."""
    values = [np.concatenate([h, extra[x]]) if x in extra else h for x, h in enumerate(have)]
    node = np.repeat(np.arange(len(values)), [len(v) for v in values])
    flat = np.concatenate(values)
    grouped = frames.root[node] >= 0
    node, flat = node[grouped], flat[grouped]
    out: dict[int, np.ndarray] = {}
    if node.size:
        group = frames.root[node]
        mapped = frames.sign[node] * flat + frames.offset[node]
        order = np.lexsort((mapped, group))
        group, mapped = group[order], mapped[order]
        first = np.ones(len(mapped), bool)
        first[1:] = (group[1:] != group[:-1]) | (np.diff(mapped) > frames.close[group[1:]])
        group, mapped = group[first], mapped[first]
        # every member of a group gets all the group's values
        members = np.nonzero(frames.root >= 0)[0]
        start = np.searchsorted(group, frames.root[members], side="left")
        count = np.searchsorted(group, frames.root[members], side="right") - start
        to = np.repeat(members, count)
        pick = np.repeat(start - np.cumsum(count) + count, count) + np.arange(count.sum())
        t = np.clip(frames.sign[to] * (mapped[pick] - frames.offset[to]), lo[to], hi[to])
        new = _old_not_near(node, flat, to, t, close)
        to, t = to[new], t[new]
        order = np.lexsort((t, to))
        to, t = to[order], t[order]
        if to.size:
            cuts = np.nonzero(np.diff(to))[0] + 1
            heads = to[np.concatenate([[0], cuts]).astype(int)]
            for x, part in zip(heads, np.split(t, cuts), strict=True):
                out[int(x)] = part
    if frames.edges:
        want = {x: values[x] for e in frames.edges for x in e[:2]}
        want = {x: np.unique(v) for x, v in want.items()}
        start = {x: len(v) for x, v in want.items()}
        for _ in range(api.CLOSURE_SWEEPS):
            grew = False
            for x, y, s, c in frames.edges:
                if want[y].size:
                    add = api._new_values(want[x], np.clip(s * want[y] + c, lo[x], hi[x]), close[x])
                    if add is not None:
                        want[x] = np.union1d(want[x], add)
                        grew = True
            if not grew:
                break
        for x, v in want.items():
            if len(v) > start[x]:
                got = api._new_values(np.sort(values[x]), v, close[x])
                if got is not None:
                    out[x] = got
    return out


def _old_not_near(
    node: np.ndarray, values: np.ndarray, to: np.ndarray, t: np.ndarray, close: np.ndarray
) -> np.ndarray:
    """(len(t),) bool: candidate ``t`` of node ``to`` is farther than ``close[to]`` from
    every value that node has (``values`` of ``node``)."""
    both_node = np.concatenate([node, to])
    both = np.concatenate([values, t])
    cand = np.concatenate([np.zeros(len(values), bool), np.ones(len(t), bool)])
    order = np.lexsort((both, both_node))
    bn, bv, bc = both_node[order], both[order], cand[order]
    idx = np.arange(len(bv))
    prev = np.maximum.accumulate(np.where(bc, -1, idx))
    nxt = np.minimum.accumulate(np.where(bc, len(bv), idx)[::-1])[::-1]
    p, q = np.maximum(prev, 0), np.minimum(nxt, len(bv) - 1)
    far_prev = (prev < 0) | (bn[p] != bn) | (bv - bv[p] > close[bn])
    far_next = (nxt >= len(bv)) | (bn[q] != bn) | (bv[q] - bv > close[bn])
    out = np.empty(len(bv), bool)
    out[order] = bc & far_prev & far_next
    return out[len(values) :]


# ---- whole tessellations: bitwise main's route -------------------------------------------
def _mesh(make, eps, monkeypatch, old: bool, sequential: bool = True, two_sided: bool = False):
    with monkeypatch.context() as m:
        m.setattr(api, "SEQUENTIAL_FORCED", sequential)
        if old:
            m.setattr(
                api,
                "_conform_boundaries",
                lambda s, r, f, rounds=12, threads=1, pool=None, **_: _old_conform_boundaries(
                    s, r, f, rounds, threads, pool
                ),
            )
        return tessellate(make(), eps, threads=1, two_sided=two_sided)


@pytest.mark.parametrize(
    "make, eps, sequential, two_sided",
    [
        (lambda: FREEFORM_SHAPES["patches32"](), 0.02, True, False),
        (lambda: FREEFORM_SHAPES["patches32"](), 0.02, False, False),  # more rounds
        (lambda: FREEFORM_SHAPES["patches32"](), 0.05, True, True),  # two-sided is slow
        (lambda: list(split_surface(sphere(), 0.5, "v")), 0.005, False, False),
    ],
    ids=["patches32", "patches32-independent", "patches32-two-sided", "split-sphere"],
)
def test_meshes_are_bitwise_mains_route(make, eps, sequential, two_sided, monkeypatch):
    new = _mesh(make, eps, monkeypatch, False, sequential, two_sided)
    old = _mesh(make, eps, monkeypatch, True, sequential, two_sided)
    for a in ("vertices", "faces", "normals"):
        np.testing.assert_array_equal(getattr(new, a), getattr(old, a))
    assert new.stats["certified"]


# ---- side groups and the closure against main's Python --------------------------------
def _random_sides(seed: int):
    """A random side graph: pairs (some reversed, some making cycles that disagree),
    lines, and values (dyadic ones, exact under t -> 1 - t, generic ones, values a
    hair apart, and values outside [0, 1] that get clipped)."""
    rng = np.random.default_rng(seed)
    n = int(rng.integers(2, 9))
    nodes = [(i, k) for i in range(n) for k in range(4)]
    pairs = []
    for _ in range(int(rng.integers(1, 3 * n))):
        a, b = rng.choice(len(nodes), 2, replace=False)
        (i, k), (j, m) = nodes[a], nodes[b]
        if i != j:
            total = 1.0 if rng.random() < 0.8 else 1.0 + 2.0 ** -int(rng.integers(3, 40))
            pairs.append((i, k, j, m, bool(rng.integers(2)), total))
    lines = [(i, (0, 1) if rng.integers(2) else (2, 3)) for i in range(n) if rng.integers(3)]
    have = []
    for _ in range(4 * n):
        v = [0.0, 1.0, *(rng.integers(1, 64, 3) / 64), *rng.uniform(0, 1, 2)]
        v.append(v[-1] + 1e-13)  # within close of another value
        have.append(np.unique(np.array(v)[: int(rng.integers(2, 9))]))
    extra = {
        int(x): rng.uniform(-0.1, 1.1, int(rng.integers(1, 4)))
        for x in rng.choice(4 * n, int(rng.integers(0, 4)), replace=False)
    }
    close = np.full(4 * n, 1e-12) * rng.uniform(0.5, 2.0, 4 * n)
    return n, pairs, lines, have, extra, np.zeros(4 * n), np.ones(4 * n), close


def _same_frames(a, b):
    np.testing.assert_array_equal(a.root, b.root)
    np.testing.assert_array_equal(a.sign, b.sign)
    np.testing.assert_array_equal(a.offset, b.offset)
    np.testing.assert_array_equal(a.close, b.close)
    assert a.edges == b.edges


@pytest.mark.parametrize("seed", range(40))
def test_frames_and_closure_are_mains_bitwise(seed):
    n, pairs, lines, have, extra, lo, hi, close = _random_sides(seed)
    frames = api._side_frames(n, pairs, lines, close)
    _same_frames(frames, _old_side_frames(n, pairs, lines, close))
    got = api._exact_closure(have, extra, frames, lo, hi, close)
    want = _old_exact_closure(have, extra, frames, lo, hi, close)
    assert sorted(got) == sorted(want)
    for x in want:
        np.testing.assert_array_equal(got[x], want[x])


def test_random_graphs_reach_both_closure_paths():
    """The seeds above cover agreeing groups, disagreeing ones (sweeps) and new values."""
    agreeing = disagreeing = found = 0
    for seed in range(40):
        n, pairs, lines, have, extra, lo, hi, close = _random_sides(seed)
        frames = _old_side_frames(n, pairs, lines, close)
        agreeing += int((frames.root >= 0).any())
        disagreeing += bool(frames.edges)
        found += bool(_old_exact_closure(have, extra, frames, lo, hi, close))
    assert agreeing > 10 and disagreeing > 5 and found > 10


def test_patches32_frames_are_mains():
    surfaces = FREEFORM_SHAPES["patches32"]()
    partners = api.shared_sides(surfaces)
    pairs = [
        (i, api.SIDES.index(side), j, api.SIDES.index(sj), rev, total)
        for (i, side), found in partners.items()
        for j, sj, rev, total in found
    ]
    close = np.full(128, 1e-12)
    lines = [(i, (0, 1) if i % 3 else (2, 3)) for i in range(32)]
    _same_frames(
        api._side_frames(32, pairs, lines, close), _old_side_frames(32, pairs, lines, close)
    )


# ---- boundary values against numpy per patch ----------------------------------------------
def test_boundary_values_match_numpy_per_patch():
    rng = np.random.default_rng(3)
    n = 5
    fixed = np.array([[0.0, 1.0, 0.0, 2.0]] * n)
    params, sizes = [], [0]
    for _ in range(n):
        p = rng.integers(0, 5, (int(rng.integers(0, 40)), 2)) / np.array([4.0, 2.0])
        params.append(p)
        sizes.append(sizes[-1] + len(p))
    fresh = rng.random(n) < 0.6
    flat = np.concatenate(params)
    vertices = rng.normal(size=(len(flat), 3))
    vertices[::5, 1] = -0.0  # the hash is of the bits: -0.0 is not 0.0
    got = api._boundary_values(flat, np.array(sizes), fixed, fresh, vertices)
    values, start, owner, bits, pts, found, hashes = got
    rows = []
    repeats = False
    for i, p in enumerate(params):
        on = p[:, [0, 0, 1, 1]] == fixed[i]
        for k in range(4):
            # sorted and distinct (the integer grid repeats values on a side)
            got = values[start[4 * i + k] : start[4 * i + k + 1]]
            want = np.unique(p[on[:, k], 1 - k // 2])
            assert got.tobytes() == want.tobytes()
            repeats |= len(want) < on[:, k].sum()
        if fresh[i]:
            q = np.nonzero(on.any(axis=1))[0]
            rows += [(sizes[i] + a, i, *on[a]) for a in q]
    want = np.array(rows).reshape(-1, 6)
    where = want[:, 0].astype(np.int64)
    np.testing.assert_array_equal(owner, want[:, 1])
    np.testing.assert_array_equal(bits, want[:, 2:].astype(bool))
    # the positions, the looked-up rows and their hashes: numpy's gather and _row_hash
    assert pts.tobytes() == vertices[where].tobytes()
    table = np.column_stack([vertices[where], owner.astype(float)])
    assert found.tobytes() == table.tobytes()
    assert hashes.tobytes() == api._row_hash(table).tobytes()
    assert len(where) and not fresh.all() and repeats


# ---- the side piece boxes against dense samples of the side curves ----------------------
def _side_samples(s, k: int, count: int = 400) -> np.ndarray:
    """Points of side k of s, evaluated on the surface (not from the boxes' nets)."""
    (u0, u1), (v0, v1) = s.domain_u, s.domain_v
    t = np.linspace(0.0, 1.0, count)
    uv = {
        0: np.column_stack([np.full(count, u0), v0 + t * (v1 - v0)]),
        1: np.column_stack([np.full(count, u1), v0 + t * (v1 - v0)]),
        2: np.column_stack([u0 + t * (u1 - u0), np.full(count, v0)]),
        3: np.column_stack([u0 + t * (u1 - u0), np.full(count, v1)]),
    }[k]
    return bezier_eval.patch_points(adaptive.surface_patches(s), uv)


def test_piece_boxes_hold_the_side_curves_and_are_tighter_than_the_side_box():
    shapes = FREEFORM_SHAPES["patches32"]() + list(split_surface(sphere(), 0.5, "v"))
    shapes += [FREEFORM_SHAPES[k]() for k in ("bicubic", "rational53", "unclamped")]
    tighter = 0
    for s in shapes:
        scale = adaptive.breaks_and_scale(s)[2]
        for k in range(4):
            lo, hi = api._side_pieces(s, k)
            pts = _side_samples(s, k)
            # every sample in some box, within rounding (1e-12 of the size, far below
            # the PIECE_REACH weld tolerances the search grants)
            inside = np.all(
                (pts[:, None] >= lo[None] - 1e-12 * scale)
                & (pts[:, None] <= hi[None] + 1e-12 * scale),
                axis=2,
            ).any(axis=1)
            assert inside.all(), (k, np.nonzero(~inside)[0][:5])
            _, _, box_lo, box_hi, _ = api._side_geometry(s)[k]
            assert np.all(lo >= box_lo - 1e-12 * scale) and np.all(hi <= box_hi + 1e-12 * scale)
            # the one box's centre off a curved side is in no piece box
            centre = (box_lo + box_hi) / 2
            tighter += not _near_any(centre[None], lo, hi, 0.0)[0]
    assert tighter >= 100  # of 164 sides (123 when written)


def test_pole_is_ruled_out_and_points_on_the_side_are_not():
    s = FREEFORM_SHAPES["patches32"]()[24]  # a quarter circle around the pole (0, 0, 0)
    lo, hi = api._side_pieces(s, 1)
    tol = api.WELD_TOLERANCE * adaptive.breaks_and_scale(s)[2]
    on = _side_samples(s, 1, 50)
    off = np.array([[0.0, 0.0, 0.0], on[25] * 0.9])
    assert _near_any(on, lo, hi, api.PIECE_REACH * tol).all()
    assert not _near_any(off, lo, hi, api.PIECE_REACH * tol).any()
    big_lo, big_hi = api._side_box(s, "u1", tol)
    assert np.all((off[0] >= big_lo) & (off[0] <= big_hi))  # in the side's one box


def _near_any(pts: np.ndarray, lo: np.ndarray, hi: np.ndarray, reach: float) -> np.ndarray:
    """_near_boxes with every box for every point."""
    n = len(pts)
    return api._near_boxes(pts, lo, hi, reach, np.zeros(n, np.int64), np.full(n, len(lo)))


def test_near_boxes_is_the_broadcast_test():
    rng = np.random.default_rng(8)
    pts = rng.uniform(-1, 1, (500, 3))
    lo = rng.uniform(-1, 0.6, (7, 3))
    hi = lo + rng.uniform(0, 0.5, (7, 3))
    # per point a range of the boxes (some empty)
    first = rng.integers(0, 7, 500)
    last = np.minimum(first + rng.integers(0, 4, 500), 7)
    for reach in (0.0, 0.05):
        want = np.all((pts[:, None] >= lo - reach) & (pts[:, None] <= hi + reach), axis=2)
        got = _near_any(pts, lo, hi, reach)
        np.testing.assert_array_equal(got, want.any(axis=1))
        assert got.any() and not got.all()
        ranged = np.arange(7) >= first[:, None]
        ranged &= np.arange(7) < last[:, None]
        got = api._near_boxes(pts, lo, hi, reach, first, last)
        np.testing.assert_array_equal(got, (want & ranged).any(axis=1))
        assert got.any() and not got.all()


def test_side_pieces_many_are_the_side_by_side_boxes():
    # several sides of patches32 and of a split sphere (sides of several segments), in
    # one pass each, against _piece_boxes of each side's own net (one side at a time)
    shapes = FREEFORM_SHAPES["patches32"]()[:6] + list(split_surface(sphere(), 0.5, "v"))
    nodes = [1, 2, 5, 9, 10, 15, 17, 20, 23, 24, 25, 27, 30]
    lo, hi, start = api._side_pieces_many(shapes, nodes)
    for r, x in enumerate(nodes):
        net = np.ascontiguousarray(api._side_net(shapes[x // 4], api.SIDES[x % 4])[0])
        want_lo, want_hi = api._piece_boxes(net, api.SIDE_PIECES)
        assert lo[start[r] : start[r + 1]].tobytes() == want_lo.tobytes()
        assert hi[start[r] : start[r + 1]].tobytes() == want_hi.tobytes()
    # kept: asked again (some kept, some not), the same boxes
    again = api._side_pieces_many(shapes, [3, 9, 24])
    assert again[0][again[2][1] : again[2][2]].tobytes() == lo[start[3] : start[4]].tobytes()


# ---- the weld's pairs against scipy's KD-tree ------------------------------------------
@pytest.mark.parametrize("seed", range(6))
def test_close_pairs_are_the_kd_tree_pairs(seed):
    from scipy.spatial import cKDTree

    from tessellator.mesh import close_pairs

    rng = np.random.default_rng(seed)
    tol = 1e-9 * 10.0 ** rng.integers(0, 8)
    base = rng.uniform(-1, 1, (400, 3))
    base[:100, 0] = 0.25  # a plane of equal x, a line of equal x and y (axis sweeps degrade)
    base[100:150, :2] = -0.5
    near = base[rng.integers(0, 400, 300)] + rng.uniform(-0.6, 0.6, (300, 3)) * tol
    # pairs a hair inside and outside the tolerance, along a generic direction
    d = rng.normal(size=(40, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    edge = base[:40] + d * tol * np.where(np.arange(40) % 2, 0.999999, 1.000001)[:, None]
    pts = np.concatenate([base, near, edge])
    want = cKDTree(pts).query_pairs(tol, output_type="ndarray")
    got = close_pairs(pts, tol)
    assert {tuple(p) for p in got.tolist()} == {tuple(p) for p in want.tolist()}
    assert len(got) == len({tuple(p) for p in got.tolist()}) and (got[:, 0] < got[:, 1]).all()
    assert len(want) > 300


# ---- updates keep the unchanged patches' normals --------------------------------------
def test_update_reuses_unchanged_normals_and_equals_computing_them_all(monkeypatch):
    from tessellator.incremental import after_control_points
    from tessellator.surface import NurbsSurface

    old = FREEFORM_SHAPES["patches32"]()
    mesh = tessellate(old, 0.02, threads=1)
    assert [len(n) for n in mesh.parts.normals] == [len(rm.params) for rm, _ in mesh.parts.results]

    def moved():
        new = [
            NurbsSurface(
                s.degree_u, s.degree_v, s.knots_u, s.knots_v, s.control_points.copy(), s.weights
            )
            for s in old
        ]
        # an inner control point: patch 5 changes, gains boundary vertices, and its
        # neighbours p10, p12, p13 are refitted (new row meshes: their normals computed)
        new[5].control_points[1, 1] += 0.1
        return new

    computed = []
    many = adaptive.vertex_normals_many

    def counting(surfaces, params):
        computed.append(len(surfaces))
        return many(surfaces, params)

    monkeypatch.setattr(adaptive, "vertex_normals_many", counting)
    kept = after_control_points(old, mesh, moved(), threads=1)
    # the reference: the same update with every patch's normals computed
    monkeypatch.setattr(api, "_patch_normals", lambda s, r, known: _all_normals(s, r))
    fresh = after_control_points(old, mesh, moved(), threads=1)
    assert kept.stats["update"] == fresh.stats["update"] == "partial"
    for a in ("vertices", "faces", "normals"):
        np.testing.assert_array_equal(getattr(kept, a), getattr(fresh, a))
    # patch 5 and the neighbours its new boundary vertices were refitted into, not all 32
    assert 4 <= computed[0] < 32
    pairs = zip(kept.parts.results, mesh.parts.results, strict=True)
    changed = [a[0] is not b[0] for a, b in pairs]
    assert computed[0] == sum(changed)


def _all_normals(surfaces, results):
    """Every patch's vertex normals, one surface at a time (adaptive.vertex_normals)."""
    pairs = zip(surfaces, results, strict=True)
    return [adaptive.vertex_normals(s, rm.params) for s, (rm, _) in pairs]


# ---- the dense-first build order (one-sided default) -------------------------------------
def test_density_proxy_ranks_patches_like_the_predicted_cells():
    from scipy.stats import spearmanr

    from tessellator import global_spacing
    from tessellator.bounds import derivative_bounds

    surfaces = FREEFORM_SHAPES["patches32"]()[:16]  # the predictions take ~20 ms a patch
    cells = [
        global_spacing.predicted_cells(s, 0.01, "global", derivative_bounds(s)) for s in surfaces
    ]
    assert spearmanr(api._density_proxy(surfaces), cells).statistic > 0.9


def test_dense_first_builds_are_closed_certified_and_need_fewer_triangles(monkeypatch):
    monkeypatch.setattr(api, "DENSE_FIRST", False)
    inorder = tessellate(FREEFORM_SHAPES["patches32"](), 0.02, threads=1)
    assert inorder.stats["certified"] and inorder.to_trimesh().is_watertight
    monkeypatch.setattr(api, "DENSE_FIRST", True)
    built = []
    rows = adaptive.adaptive_rows

    def recording(surface, *args, **kwargs):
        built.append(surface.name)
        return rows(surface, *args, **kwargs)

    monkeypatch.setattr(adaptive, "adaptive_rows", recording)
    surfaces = FREEFORM_SHAPES["patches32"]()
    dense = tessellate(surfaces, 0.02, threads=1)
    proxy = api._density_proxy(surfaces)
    names = [s.name for s in surfaces]
    assert [proxy[names.index(b)] for b in built] == sorted(proxy, reverse=True)
    assert dense.stats["certified"] and dense.to_trimesh().is_watertight
    assert dense.triangles < inorder.triangles


@pytest.mark.parametrize("two_sided", [False, True])
def test_dense_first_is_the_one_sided_order_only(monkeypatch, two_sided):
    # two-sided, dense first costs triangles on patches32 (1,594 against 1,190 at eps 0.01)
    seen = []

    def stop(surfaces, build, dense_first=False, directions=False):
        seen.append(dense_first)
        assert directions is (api.FORCED_DIRECTION and not two_sided)
        raise RuntimeError("stop")

    monkeypatch.setattr(api, "_build_in_turn", stop)
    with pytest.raises(RuntimeError, match="stop"):
        tessellate(FREEFORM_SHAPES["patches32"](), 0.02, threads=1, two_sided=two_sided)
    assert seen == [api.DENSE_FIRST and not two_sided] and (two_sided or seen == [True])


def _copies(surfaces):
    from tessellator.surface import NurbsSurface

    return [
        NurbsSurface(
            s.degree_u, s.degree_v, s.knots_u, s.knots_v, s.control_points.copy(), s.weights
        )
        for s in surfaces
    ]


def test_carried_shared_sides_are_the_ones_found_and_moved_sides_are_found_again():
    old = FREEFORM_SHAPES["patches32"]()
    inner = _copies(old)
    inner[5].control_points[1, 2] += 0.05  # inside the net: no side changes
    assert api.carry_shared_sides(old, inner)
    assert api.shared_sides(inner) is api.shared_sides(old)
    assert api.shared_sides(inner) == api._find_shared_sides(_copies(inner))
    side = _copies(old)
    side[5].control_points[0, 1] += 0.05  # on side u0: its partner no longer matches
    assert not api.carry_shared_sides(old, side)
    assert api.shared_sides(side) == api._find_shared_sides(_copies(side))
    assert api.shared_sides(side) != api.shared_sides(old)
    # a zero turned into -0.0 on a side compares equal but its bytes differ: not carried
    signed = _copies(old)
    net = signed[0].control_points
    k = np.argwhere(net[0] == 0.0)[0]
    net[0][tuple(k)] = -0.0
    assert not api.carry_shared_sides(old, signed)
