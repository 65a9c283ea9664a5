"""The estimate rounds' incremental sizes (adaptive._grade_levels, _regrade, _resize and the
ranges _raise_corrections returns) against grading the whole field again: the old route
(adaptive._grade, _size_field) and a numpy grading written out here, bit for bit."""

from __future__ import annotations

import numpy as np
import pytest
from test_adaptive_fused import grade_stages_reference

from tessellator import adaptive
from tessellator.freeform import FREEFORM_SHAPES


def _levels(a, b, du, dv, rate, periodic):
    work = np.empty((2, 8) + a.shape)
    work[0, 0], work[1, 0] = a, b
    adaptive._grade_levels(work[0], work[1], rate * du, rate * dv, periodic)
    return work


def _decrease(levels, new, rate, du, dv, periodic):
    """_regrade of ``levels`` (8, nu, nv) to level 0 ``new`` (<= the old one)."""
    nu, nv = new.shape
    changed = new < levels[0]
    levels[7] = np.inf
    levels[7][changed] = new[changed]
    lo = np.where(changed.any(1), changed.argmax(1), nv).astype(np.int64)
    hi = np.where(changed.any(1), nv - changed[:, ::-1].argmax(1), 0).astype(np.int64)
    old6 = levels[6].copy()
    levels[0] = new
    adaptive._regrade(levels, levels[7], lo, hi, rate * du, rate * dv, periodic)
    return old6, lo, hi


@pytest.mark.parametrize("periodic", [False, True])
@pytest.mark.parametrize("seed", [1, 2, 3])
def test_regrade_is_grading_again(periodic, seed):
    """Random fields, decreased round after round at a few random samples (rows 0 and
    nu - 1, columns 0 and nv - 1 included): every stage equals grading the new field from
    scratch, the returned ranges hold every changed graded value, the scratch is inf."""
    rng = np.random.default_rng(seed)
    nu, nv, rate = 23, 17, 0.4
    h = rng.uniform(0.05, 1.0, (nu, nv))
    g = rng.uniform(0.05, 1.0, (nu, nv))
    du, dv = rng.uniform(0.01, 0.2, (nu - 1, nv)), rng.uniform(0.01, 0.2, (nu, nv - 1))
    work = _levels(h, g, du, dv, rate, periodic)
    want = grade_stages_reference(h, du, dv, rate, periodic)
    assert np.array_equal(work[0, :7], want)
    assert np.array_equal(work[1, 6], adaptive._grade(h, g, du, dv, rate, periodic)[1])
    total_changed = 0
    for step in range(12):
        for field, f in ((h, 0), (g, 1)):
            cells = rng.integers(0, [nu, nv], (rng.integers(1, 6), 2))
            if step == 0:
                cells = np.array([[0, 0], [nu - 1, nv - 1], [0, nv - 1], [nu - 1, 0]])
            for i, j in cells:
                field[i, j] *= rng.uniform(0.2, 0.95)
            old6, lo, hi = _decrease(work[f], field, rate, du, dv, periodic)
            want = grade_stages_reference(field, du, dv, rate, periodic)
            assert np.array_equal(work[f, :7], want)
            diff = old6 != work[f, 6]
            total_changed += diff.sum()
            cols = np.arange(nv)
            inside = (cols >= lo[:, None]) & (cols < hi[:, None])
            assert not (diff & ~inside).any()
            assert np.all(work[f, 7] == np.inf)
    assert np.array_equal(work[0, 6], adaptive._grade(h, g, du, dv, rate, periodic)[0])
    assert total_changed > 50  # the decreases did spread


def test_levels_of_a_graded_field_then_decreased():
    """A field at its grading's fixed point: the first pass changes nothing and ends the
    grading (every stage a copy), as _grade's early exit; decreases then regrade it."""
    rng = np.random.default_rng(9)
    h = rng.uniform(0.05, 1.0, (15, 11))
    du, dv = rng.uniform(0.01, 0.2, (14, 11)), rng.uniform(0.01, 0.2, (15, 10))
    for _ in range(60):
        h = grade_stages_reference(h, du, dv, 0.4, True)[-1]
    assert np.array_equal(grade_stages_reference(h, du, dv, 0.4, True)[-1], h)  # fixed point
    work = _levels(h, h.copy(), du, dv, 0.4, True)
    assert all(np.array_equal(work[0, k], h) for k in range(7))
    h[7, 0] *= 0.1
    _decrease(work[0], h, 0.4, du, dv, True)
    assert np.array_equal(work[0, :7], grade_stages_reference(h, du, dv, 0.4, True))
    assert work[0, 6, 7, -1] == h[7, 0]  # the periodic seam


def test_regrade_of_a_free_form_grid_after_raised_corrections():
    """bicubic's fine grid: corrections raised in boxes (_raise_corrections' ranges),
    _resize there, _regrade: the graded sizes of the whole-grid route (_graded_sizes)."""
    ctx = adaptive.surface_context(FREEFORM_SHAPES["bicubic"]())
    b = adaptive._RowBuilder(ctx, 0.01, 1.1)
    (se, sg, ruu, rvv, du, dv, u_fine, v_fine), _, consts = ctx.grid()
    scale, rate, periodic, stretch = consts[0], consts[1], consts[2], consts[4]
    nu, nv = se.shape
    work = np.empty((2, 8, nu, nv))
    work[0, 0], work[1, 0] = adaptive._size_field(
        se, sg, ruu, rvv, b.radius, scale, b.corr_u, b.corr_v, np.zeros((1, 1)), 0.0, stretch
    )
    su, sv = rate * du, rate * dv
    adaptive._grade_levels(work[0], work[1], su, sv, periodic)
    u_lines, rows, collapsed = b.place()
    params, xyz, faces, pu, pv, strip, fan = b.zip_rows(u_lines, rows, collapsed)
    rng = np.random.default_rng(4)
    for _ in range(3):
        pick = rng.choice(len(faces), 6, replace=False)
        along = rng.random(6) < 0.5
        factor = rng.uniform(1.1, 2.0, 6)
        before_u, before_v = b.corr_u.copy(), b.corr_v.copy()
        lo, hi = adaptive._raise_corrections(
            b.corr_u, b.corr_v, ctx.u_fine, ctx.v_fine, u_lines, params, faces[pick],
            strip[pick], along, factor, adaptive.SPREAD,
        )  # fmt: skip
        raised = (before_u != b.corr_u) | (before_v != b.corr_v)
        cols = np.arange(nv)
        assert raised.any()
        assert not (raised & ~((cols >= lo[:, None]) & (cols < hi[:, None]))).any()
        work[:, 7] = np.inf
        out = (work[0, 7], np.empty(nu, np.int64), np.empty(nu, np.int64))
        out += (work[1, 7], np.empty(nu, np.int64), np.empty(nu, np.int64))
        assert adaptive._resize(
            se, sg, ruu, rvv, b.radius, scale, b.corr_u, b.corr_v, stretch,
            work[0], work[1], lo, hi, out,
        )  # fmt: skip
        adaptive._regrade(work[0], out[0], out[1], out[2], su, sv, periodic)
        adaptive._regrade(work[1], out[3], out[4], out[5], su, sv, periodic)
        h_u, h_v = adaptive._size_field(
            se, sg, ruu, rvv, b.radius, scale, b.corr_u, b.corr_v, np.zeros((1, 1)), 0.0, stretch
        )
        assert np.array_equal(work[0, 0], h_u) and np.array_equal(work[1, 0], h_v)
        density_u, graded_v = adaptive._graded_sizes(
            se, sg, ruu, rvv, b.radius, scale, b.corr_u, b.corr_v, du, dv, rate, periodic,
            stretch,
        )  # fmt: skip
        assert np.array_equal(work[1, 6], graded_v)
        assert np.array_equal(adaptive._row_density(se, work[0, 6]), density_u)


def test_estimate_loop_ignores_what_its_scratch_held(monkeypatch):
    """The same rounds with a fresh scratch, a reused one full of junk and one of another
    shape (the loop allocates its own)."""
    ctx = adaptive.surface_context(FREEFORM_SHAPES["unclamped"]())
    results = []
    for case in ("fresh", "junk", "other shape"):
        b = adaptive._RowBuilder(ctx, 0.01, 1.1)
        if case == "fresh":
            monkeypatch.setattr(adaptive, "_WORK", {})
        elif case == "junk":
            adaptive._release(np.full((2, 8) + ctx.sqrt_e.shape, -1.0))
        else:
            monkeypatch.setattr(adaptive, "_workspace", lambda shape: np.empty((2, 8, 3, 3)))
        results.append((b._estimate_rounds(10**6), b.corr_u.copy(), b.corr_v.copy()))
    (rounds, (lines, rows, _), _), cu, cv = results[0]
    assert rounds >= 3
    for (r, (li, ro, _), _), u, v in results[1:]:
        assert r == rounds and np.array_equal(li, lines)
        assert all(np.array_equal(x, y) for x, y in zip(ro, rows, strict=True))
        assert np.array_equal(u, cu) and np.array_equal(v, cv)
