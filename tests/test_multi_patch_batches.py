"""Per-object batches of what multi-patch builds used to form one surface at a time
(api._side_tables_many, adaptive.surface_patches_many's breaks and scale,
api._sorted_distinct, the boundary values of api._build_in_turn): bitwise the
per-surface routes, which stay the reference here (and the fallback in the code)."""

from __future__ import annotations

import numpy as np
import pytest
from test_multi_direction import _wobbled  # patches32 wobbled (tests/ is on sys.path)

from tessellator import adaptive, api
from tessellator.freeform import FREEFORM_SHAPES
from tessellator.surface import NurbsSurface


def _signed_zeros() -> list[NurbsSurface]:
    """patches32 with some coordinates turned into -0.0 (ties of 0.0 and -0.0 in the
    boxes: the running min / max keeps the first, as the compiled kernels do), and one
    rational patch with uneven weights."""
    out = []
    for i, s in enumerate(FREEFORM_SHAPES["patches32"]()):
        cp = s.control_points.copy()
        cp[cp == 0.0] = -0.0 if i % 2 else 0.0
        cp[0, 0, 0] = -0.0 if i % 3 == 0 else cp[0, 0, 0]
        w = s.weights.copy()
        if i == 5:
            w = w * np.linspace(0.5, 2.0, w.size).reshape(w.shape)
        out.append(NurbsSurface(s.degree_u, s.degree_v, s.knots_u, s.knots_v, cp, w, s.name))
    return out


def _reference_side_table(s: NurbsSurface) -> tuple:
    """_side_table's per-surface route (the compiled _side_boxes)."""
    lo, hi, collapsed, ends = api._side_boxes(adaptive.surface_patches(s).nets)
    return np.array([*s.domain_u, *s.domain_v]), lo, hi, collapsed, ends


def _reference_keys(s: NurbsSurface) -> list:
    """The keys of the former _find_shared_sides, formed from _side_net per side."""
    out = []
    for k, side in enumerate(api.SIDES):
        net, iv = (np.ascontiguousarray(a) for a in api._side_net(s, side))
        if _reference_side_table(s)[3][k]:
            out.append(None)
            continue
        total = float(iv[0, 0] + iv[-1, 1])
        back = net[::-1, ::-1].tobytes() + (total - iv)[::-1, ::-1].tobytes()
        out.append((net.tobytes() + iv.tobytes(), back, total))
    return out


def _reference_shared(surfaces: list[NurbsSurface]) -> dict:
    """The former _find_shared_sides (one surface at a time)."""
    keys: dict[bytes, list] = {}
    sides = []
    for i, s in enumerate(surfaces):
        for k, got in enumerate(_reference_keys(s)):
            if got is not None:
                sides.append((i, api.SIDES[k], got))
                keys.setdefault(got[0], []).append((i, api.SIDES[k]))
    out = {}
    for i, side, (key, back, total) in sides:
        found = [(j, sj, False, total) for j, sj in keys[key] if j != i]
        found += [(j, sj, True, total) for j, sj in keys.get(back, ()) if j != i]
        if found:
            out[(i, side)] = found
    return out


def _same(a, b) -> bool:
    a, b = np.asarray(a), np.asarray(b)
    return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()


OBJECTS = {
    "patches32": lambda: FREEFORM_SHAPES["patches32"](),
    "wobbled": lambda: _wobbled(3),
    "signed_zeros": _signed_zeros,
}


@pytest.mark.parametrize("given", [False, True], ids=["stacked_here", "nets_stacks"])
@pytest.mark.parametrize("name", sorted(OBJECTS))
def test_batched_side_tables_and_keys_are_bitwise_the_per_surface_ones(name, given):
    # given: from surface_patches_many's stacks (as _adaptive_mesh), else stacked again
    surfaces = OBJECTS[name]()
    stacks = adaptive.surface_patches_many(surfaces)
    whole = api._side_tables_many(surfaces, stacks if given else None)
    assert all("side_table" in s._cache for s in surfaces)  # the batch did them all
    # all in one group: the stacked tables, as _conform_boundaries gathered them
    for c in range(5):
        want = np.array([s._cache["side_table"][c] for s in surfaces])
        assert _same(whole[c], want)
    assert api._side_tables_many(surfaces, stacks) is None  # all kept: nothing done
    for s in surfaces:
        got, want = s._cache["side_table"], _reference_side_table(s)
        assert all(_same(x, y) for x, y in zip(got, want, strict=True))
        assert s._cache["side_keys"] == _reference_keys(s)
        # side_geometry (formed later from the table) as from the kernel's table
        for k, entry in enumerate(api._side_geometry(s)):
            net, iv = api._side_net(s, api.SIDES[k])
            assert _same(entry[0], np.ascontiguousarray(net)) and entry[0].flags.c_contiguous
            assert _same(entry[1], np.ascontiguousarray(iv))
            assert _same(entry[2], want[1][k]) and _same(entry[3], want[2][k])
            assert bool(entry[4]) == bool(want[3][k])
    assert api._find_shared_sides(OBJECTS[name]()) == _reference_shared(OBJECTS[name]())


def test_shared_sides_keep_their_order():
    # the order of the pairs feeds the side frames and the closure: it must not move
    got = api._find_shared_sides(FREEFORM_SHAPES["patches32"]())
    want = _reference_shared(FREEFORM_SHAPES["patches32"]())
    assert list(got.items()) == list(want.items()) and len(got) == 120


def test_groups_the_batch_cannot_take_keep_the_per_surface_route():
    surfaces = FREEFORM_SHAPES["patches32"]()
    bad = surfaces[7]
    w = bad.weights.copy()
    w[1, 1] = -1.0  # a non-positive weight: _side_boxes' box of all of space
    surfaces[7] = NurbsSurface(
        bad.degree_u, bad.degree_v, bad.knots_u, bad.knots_v, bad.control_points, w
    )
    adaptive.surface_patches_many(surfaces)
    api._side_tables_many(surfaces)
    # the whole group (one net shape) was left to the per-surface route
    assert not any("side_table" in s._cache for s in surfaces)
    table = api._side_table(surfaces[7])
    assert _same(table[1], _reference_side_table(surfaces[7])[1])


@pytest.mark.parametrize("name", sorted(OBJECTS))
def test_batched_breaks_and_scale_are_bitwise_the_per_surface_ones(name):
    batched, single = OBJECTS[name](), OBJECTS[name]()
    adaptive.surface_patches_many(batched)
    for a, b in zip(batched, single, strict=True):
        assert "breaks_and_scale" in a._cache
        got, want = a._cache["breaks_and_scale"], adaptive.breaks_and_scale(b)
        assert _same(got[0], want[0]) and _same(got[1], want[1]) and got[2] == want[2]


def test_unsorted_or_nan_knots_are_not_taken_by_the_batch():
    surfaces = FREEFORM_SHAPES["patches32"]()
    s = surfaces[2]
    knots = s.knots_u.copy()
    knots[1] = 0.5  # knots[0] == knots[p] still (what the batch's clamped test sees)
    cp, w = s.control_points, s.weights
    surfaces[2] = NurbsSurface(s.degree_u, s.degree_v, knots, s.knots_v, cp, w)
    adaptive.surface_patches_many(surfaces)
    assert "breaks_and_scale" not in surfaces[2]._cache
    assert "breaks_and_scale" in surfaces[3]._cache
    u_breaks = adaptive.breaks_and_scale(surfaces[2])[0]
    np.testing.assert_array_equal(u_breaks, surfaces[2].breakpoints("u"))


def test_sorted_distinct_is_unique_of_the_sorted_parts():
    rng = np.random.default_rng(5)
    for _ in range(200):
        parts = []
        for _ in range(rng.integers(1, 4)):
            t = np.sort(rng.choice(np.linspace(0, 1, 9), rng.integers(0, 12)))
            if rng.random() < 0.5:  # a side run backwards, as _build_in_turn maps it
                t = (1.0 - t)[::-1]
            parts.append(t)
        got = api._sorted_distinct(parts)
        want = np.unique(np.concatenate(parts))
        assert _same(got, want)
        assert not np.shares_memory(got, parts[0])


def test_boundary_values_of_one_patch_are_its_side_values_sorted():
    # _build_in_turn's per-side values from _boundary_values: the former masks, sorted
    s = FREEFORM_SHAPES["patches32"]()[9]
    mesh, _ = adaptive.adaptive_rows(s, 0.01, 10**6)
    p = mesh.params
    fixed = api._side_table(s)[0]
    one = np.zeros(1, bool)
    values, start, *_ = api._boundary_values(
        p, np.array([0, len(p)]), fixed[None], one, np.empty((0, 3))
    )
    for k in range(4):
        want = np.sort(p[p[:, k // 2] == fixed[k], 1 - k // 2])
        assert _same(values[start[k] : start[k + 1]], want) and len(want) > 1


def _reference_size(surfaces: list[NurbsSurface]) -> float:
    """tessellate's former size: one np.linalg.norm of np.ptp per surface, Python's max."""
    return max(
        float(np.linalg.norm(np.ptp(s.control_points.reshape(-1, 3), axis=0))) for s in surfaces
    )


def test_object_size_is_the_per_surface_maximum_nan_and_order_included():
    objects = [FREEFORM_SHAPES["patches32"](), _wobbled(1), [FREEFORM_SHAPES["bicubic"]()]]
    mixed = FREEFORM_SHAPES["patches32"]()[:3] + [FREEFORM_SHAPES["rational53"]()]
    objects.append(mixed)
    s = mixed[1]
    cp = s.control_points.copy()
    cp[1, 2, 0] = np.nan
    nan_patch = NurbsSurface(s.degree_u, s.degree_v, s.knots_u, s.knots_v, cp, s.weights)
    objects.append([nan_patch, *mixed])  # NaN first: max keeps it
    objects.append([*mixed, nan_patch])  # NaN last: max ignores it
    for surfaces in objects:
        got, want = api._object_size(surfaces), _reference_size(surfaces)
        assert type(got) is float
        assert got == want or (np.isnan(got) and np.isnan(want))
    assert np.isnan(api._object_size(objects[-2]))
