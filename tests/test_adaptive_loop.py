"""The one-sided estimate rounds in one compiled call (adaptive._estimate_loop) against the
Python route they replaced, kept here as the reference: bit for bit the same placement.

The reference (:func:`_estimate_rounds_reference`) is the loop as it was written in
Python, on routes that are independent of the compiled ones: the numpy placement
(test_adaptive_fast's ``_place_numpy``), a numpy zip (``np.repeat`` + ``patch_points`` +
``np.searchsorted``), ``estimate.triangle_estimates``, ``np.quantile`` for the
calibration and the builder's own ``_correct``. Compared: rounds, the rescaled radius,
the u-lines, every row, the collapse flags, both correction fields, and the zip handed
to the first proof round (:meth:`_RowBuilder.zip_rows` of the returned placement).
Surfaces: the free-form shapes (both row directions), boundary values forced on all four
sides, and the sphere with its congruent spans switched off (poles: fan cells, which
get no estimate); also the budget error and the helpers (quantile, pole detection).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from test_adaptive_fast import _place_numpy  # the numpy placement (tests/ is on sys.path)

from tessellator import STUDY_SHAPES, adaptive
from tessellator.bezier_eval import patch_points
from tessellator.estimate import triangle_estimates
from tessellator.freeform import FREEFORM_SHAPES


def _zip_numpy(b: adaptive._RowBuilder, u_lines, rows, collapsed):
    """One-sided :meth:`adaptive._RowBuilder.zip_rows` as numpy calls around the zipper."""
    sizes = np.array([len(r) for r in rows], np.int64)
    offsets = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
    v = np.concatenate(rows)
    uv = np.column_stack([np.repeat(u_lines, sizes), v])
    xyz = patch_points(b.patches, uv)
    faces, interval, strip, fan = adaptive._zip_all(
        offsets, v, xyz, np.asarray(collapsed, bool), b.v_breaks
    )
    u_patch = np.minimum(
        np.searchsorted(b.u_breaks, u_lines[strip], side="right") - 1, len(b.u_breaks) - 2
    )
    return uv, xyz, faces, u_patch, interval, strip, fan


def _estimate_rounds_reference(b: adaptive._RowBuilder, max_triangles: int):
    """The Python estimate rounds (first placement included): ``(rounds, placement)``."""
    rounds = 0
    u_lines, rows, collapsed = _place_numpy(b)
    while True:
        count = adaptive.predicted_triangles(rows)
        if count > max_triangles:
            raise adaptive.OverBudget(count)
        params, xyz, faces, pu, pv, strip, fan = _zip_numpy(b, u_lines, rows, collapsed)
        pieces = len(faces)
        if fan.any():
            tri = ~fan
            if not tri.any():
                return rounds, (u_lines, rows, collapsed)
            pu, pv, faces, strip = pu[tri], pv[tri], faces[tri], strip[tri]
        predicted = adaptive.ESTIMATE_RATIO * triangle_estimates(
            b.patches, pu, pv, params, xyz, faces=faces
        )
        if rounds == 0:
            rounds = 1
            sag = float(np.quantile(predicted / b.eps, adaptive.CALIBRATION_QUANTILE))
            if sag > 1.0:
                b.radius /= math.sqrt(sag) * adaptive.CALIBRATION_MARGIN
                u_lines, rows, collapsed = _place_numpy(b)
                continue
        bad = predicted > b.eps
        if bad.sum() <= adaptive.ESTIMATE_FRACTION * pieces or rounds > adaptive.ESTIMATE_ROUNDS:
            return rounds, (u_lines, rows, collapsed)
        rounds += 1
        along, _, _ = adaptive._row_edges(u_lines, params, xyz, faces[bad], strip[bad])
        b._correct(u_lines, params, faces[bad], strip[bad], predicted[bad], along)
        u_lines, rows, collapsed = _place_numpy(b)


def _pair(surface, eps: float, transposed: bool, forced: bool, no_turn: bool = False):
    """Two identical builders of one context (one per route)."""
    ctx = adaptive.surface_context(surface)
    ctx = ctx.transposed() if transposed else ctx
    sides = {}
    if forced:
        (u0, u1), (v0, v1) = ctx.s.domain_u, ctx.s.domain_v
        rng = np.random.default_rng(7)
        sides = {"u0": rng.uniform(v0, v1, 5), "u1": rng.uniform(v0, v1, 3)}
        sides |= {"v0": rng.uniform(u0, u1, 4), "v1": rng.uniform(u0, u1, 2)}
    pair = [adaptive._RowBuilder(ctx, eps, 1.1, sides) for _ in range(2)]
    if no_turn:
        for b in pair:
            b.turn = 0
    assert all(b._estimated() for b in pair)
    return pair


CASES = [
    ("bicubic", 0.01, False, False),
    ("bicubic", 0.002, True, False),
    ("rational53", 0.01, False, False),
    ("rational53", 0.002, True, True),
    ("unclamped", 0.01, True, False),
    ("unclamped", 0.005, False, True),
]


def _assert_same(fast_builder, slow_builder, fast, slow):
    rounds, (u_lines, rows, collapsed), zipped = fast
    want_rounds, (want_lines, want_rows, want_collapsed) = slow
    assert rounds == want_rounds and rounds >= 1
    assert fast_builder.radius == slow_builder.radius
    np.testing.assert_array_equal(u_lines, want_lines)
    np.testing.assert_array_equal(collapsed, want_collapsed)
    assert len(rows) == len(want_rows)
    for got, want in zip(rows, want_rows, strict=True):
        np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(fast_builder.corr_u, slow_builder.corr_u)
    np.testing.assert_array_equal(fast_builder.corr_v, slow_builder.corr_v)
    again = _zip_numpy(slow_builder, want_lines, want_rows, want_collapsed)
    for got, want in zip(zipped, again, strict=True):
        np.testing.assert_array_equal(got, want)


@pytest.mark.parametrize(("name", "eps", "transposed", "forced"), CASES)
def test_compiled_estimate_rounds_are_the_python_route(name, eps, transposed, forced):
    fast_b, slow_b = _pair(FREEFORM_SHAPES[name](), eps, transposed, forced)
    fast = fast_b._estimate_rounds(10**6)
    slow = _estimate_rounds_reference(slow_b, 10**6)
    _assert_same(fast_b, slow_b, fast, slow)
    # the loop did what it is for: corrections raised somewhere, or the calibration alone
    assert fast_b.corr_v.max() > 1 or fast_b.corr_u.max() > 1 or fast[0] == 1


@pytest.mark.parametrize("name", ["bicubic", "rational53"])
def test_compiled_calibration_rescales_like_the_python_route(name):
    """A size field three times too coarse: the first prediction's median sag exceeds 1
    and the calibration rescales it (on the free-form shapes' own fields it never does:
    their median predicted sag is below 1 at every eps 0.05 ... 0.001)."""
    fast_b, slow_b = _pair(FREEFORM_SHAPES[name](), 0.01, False, False)
    start = fast_b.radius
    for b in (fast_b, slow_b):
        b.radius *= 3.0
    fast = fast_b._estimate_rounds(10**6)
    assert fast_b.radius < 3.0 * start  # rescaled
    _assert_same(fast_b, slow_b, fast, _estimate_rounds_reference(slow_b, 10**6))


def test_compiled_estimate_rounds_with_poles_skip_fans():
    """The sphere (its congruent spans switched off, so it is estimated): pole fans."""
    fast_b, slow_b = _pair(STUDY_SHAPES["sphere"](), 0.01, False, False, no_turn=True)
    fast = fast_b._estimate_rounds(10**6)
    assert fast[1][2].any() and fast[2][6].any()  # collapsed rows, fan cells
    _assert_same(fast_b, slow_b, fast, _estimate_rounds_reference(slow_b, 10**6))


def test_compiled_estimate_rounds_raise_over_budget_like_the_python_route():
    fast_b, slow_b = _pair(FREEFORM_SHAPES["bicubic"](), 0.002, False, False)
    with pytest.raises(adaptive.OverBudget) as want:
        _estimate_rounds_reference(slow_b, 500)
    with pytest.raises(adaptive.OverBudget) as got:
        fast_b._estimate_rounds(500)
    assert got.value.triangles == want.value.triangles > 500


def test_build_gives_the_mesh_of_the_python_estimate_rounds(monkeypatch):
    """The whole build: compiled rounds against the reference patched in (same mesh)."""
    s = FREEFORM_SHAPES["rational53"]()
    fast = adaptive._RowBuilder(adaptive.surface_context(s), 0.01, 1.1).build(10**6)

    def reference(self, max_triangles):
        rounds, placement = _estimate_rounds_reference(self, max_triangles)
        return rounds, placement, None

    monkeypatch.setattr(adaptive._RowBuilder, "_estimate_rounds", reference)
    slow = adaptive._RowBuilder(adaptive.surface_context(s), 0.01, 1.1).build(10**6)
    np.testing.assert_array_equal(fast.params, slow.params)
    np.testing.assert_array_equal(fast.faces, slow.faces)
    np.testing.assert_array_equal(fast.bounds, slow.bounds)
    assert fast.rounds == slow.rounds and np.all(fast.bounds <= 0.01)


@pytest.mark.parametrize("n", [1, 2, 3, 10, 11, 256, 257])
def test_quantile_is_numpys(n):
    rng = np.random.default_rng(n)
    x = rng.lognormal(0.0, 1.0, n)
    x[rng.integers(0, n)] = x[0]  # ties
    for q in (0.0, 0.25, 0.5, 0.7, 1.0):
        assert adaptive._quantile(x, q) == np.quantile(x, q)


@pytest.mark.parametrize("name", ["sphere", "hourglass", "bicubic"])
def test_line_collapsed_is_the_numpy_route(name):
    """Pole detection at u-lines on, next to and away from fine rows (numpy: evaluate
    every near line at every fine v, coordinate ranges against 1e-12 of the scale)."""
    c = adaptive.surface_context({**STUDY_SHAPES, **FREEFORM_SHAPES}[name]())
    lines = np.unique(np.concatenate([c.u_fine[:3], c.u_fine[-3:], c.u_fine[:2] + 1e-9]))
    lines = np.concatenate([lines, np.linspace(c.u_fine[0], c.u_fine[-1], 7)])
    k = np.clip(np.searchsorted(c.u_fine, lines), 0, len(c.u_fine) - 1)
    exact = c.u_fine[k] == lines
    want = np.where(exact, c.fine_collapsed[k], False)
    near = ~exact & (c.fine_collapsed[k] | c.fine_collapsed[np.maximum(k - 1, 0)])
    for i in np.nonzero(near)[0]:
        pts = patch_points(c.patches, np.column_stack([np.full(len(c.v_fine), lines[i]), c.v_fine]))
        want[i] = np.ptp(pts, axis=0).max() <= 1e-12 * c.scale
    np.testing.assert_array_equal(c.collapsed(lines), want)
    if name != "bicubic":
        assert want.any() and not want.all()  # poles found, and only there
