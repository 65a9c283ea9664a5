"""The direction choice's shortcuts against the routes they replaced (kept here): the
placement count from the kernel (``_RowBuilder._loop(-1, place_only=True)``) against
``predicted_triangles`` of ``place()``'s rows; the transposed views' collapsed rows
(from ``_grid_kernel``'s column flags) against ``np.ptp`` of the points; the quarter
turn kept on the surface against :func:`adaptive.quarter_turn` of each context."""

from __future__ import annotations

import numpy as np
import pytest

from tessellator import STUDY_SHAPES, adaptive
from tessellator.freeform import FREEFORM_SHAPES

SHAPES = {**STUDY_SHAPES, **FREEFORM_SHAPES}


def _surface(name: str):
    s = SHAPES[name]()
    return s[7] if isinstance(s, list) else s


def _contexts(s):
    """The choice's coarse context, the placement context and their transposed views."""
    coarse = adaptive._Context(s, per_span=adaptive._CHOICE_SAMPLES, across=1)
    fine = adaptive._Context(s, coarse=coarse)
    return [coarse, coarse.transposed(), fine, fine.transposed()]


@pytest.mark.parametrize("name", sorted(SHAPES))
def test_transposed_collapsed_rows_are_the_ptp_of_the_columns(name):
    """Poles (sphere, bullet) collapse rows of one direction: each view's flags are the
    numpy route's ``np.ptp(pts, axis=1).max(axis=1) <= 1e-12 scale`` of its own points."""
    for c in _contexts(_surface(name)):
        want = np.ptp(c.pts, axis=1).max(axis=1) <= 1e-12 * c.scale
        assert c.fine_collapsed.dtype == np.bool_
        assert c.fine_collapsed.tobytes() == want.tobytes()
        # a view of a view: the original rows again
        assert c.transposed().transposed().fine_collapsed.tobytes() == c.fine_collapsed.tobytes()


def test_column_flags_treat_nan_and_inf_as_numpy():
    """The transposed sphere's poles are columns: collapsed; a NaN in one, or every
    point infinite in the other (inf - inf), is not (numpy: NaN <= tol is False)."""
    s = adaptive.transpose_of(_surface("sphere"))
    c = adaptive._Context(s, per_span=adaptive._CHOICE_SAMPLES, across=1)
    pts = c.pts.copy()
    pole = np.nonzero(np.ptp(pts, axis=0).max(axis=1) <= 1e-12 * c.scale)[0]
    assert len(pole) == 2
    assert c.transposed().fine_collapsed[pole].all()  # the view's rows: the flags
    pts[3, pole[0], 2] = np.nan
    pts[:, pole[1], 0] = np.inf
    have = (c.sqrt_e, c.sqrt_g, c._h_uu, c._h_vv, c._ok, c.k1, c.k2)
    have = tuple(np.ascontiguousarray(a) for a in have)
    # every row known: the kernel takes these points as they are
    got = adaptive.grid_samples(s, c.u_fine, c.v_fine, pts, 1, have, c.scale, True)[-1]
    with np.errstate(invalid="ignore"):
        want = np.ptp(pts, axis=0).max(axis=1) <= 1e-12 * c.scale
    assert not want.any() and got.tobytes() == want.tobytes()


@pytest.mark.parametrize("name", ["sphere", "torus", "bicubic", "rational53", "unclamped"])
@pytest.mark.parametrize("forced", [False, True])
def test_choice_count_is_predicted_triangles_of_the_placed_rows(name, forced):
    s = _surface(name)
    coarse = adaptive._Context(s, per_span=adaptive._CHOICE_SAMPLES, across=1)
    for view in (coarse, coarse.transposed()):
        sides = {}
        if forced:
            (u0, u1), (v0, v1) = view.s.domain_u, view.s.domain_v
            rng = np.random.default_rng(3)
            sides = {"u0": rng.uniform(v0, v1, 4), "v1": rng.uniform(u0, u1, 3)}
        b = adaptive._RowBuilder(view, 0.01, min(adaptive.FILL_FACTORS), sides)
        count = b._loop(-1, place_only=True)[0]
        assert count == adaptive.predicted_triangles(b.place()[1]) > 0


@pytest.mark.parametrize("name", ["sphere", "torus", "bicubic", "rational53"])
def test_quarter_turn_kept_on_the_surface_is_each_contexts_own(name):
    """Contexts of one surface object share the kept value: it is each one's own."""
    s = _surface(name)
    turns = []
    for c in _contexts(s):
        turns.append(c.quarter_turn())
        assert turns[-1] == adaptive.quarter_turn(c.patches, c.v_breaks)
    if name == "sphere":  # a surface of revolution about z: a turn one way
        assert turns[0] != 0
