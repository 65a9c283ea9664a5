"""adaptive._predictions (the estimate rounds take a strip's predictions from the last
round when its two rows are placed alike) against estimating every piece: bitwise the
same predictions, with the previous placement equal, with some rows moved, with rows
inserted (strip indices shifted), and against nothing kept."""

from __future__ import annotations

import numpy as np
import pytest

from tessellator import adaptive
from tessellator.estimate import SAMPLE_BARY, _estimates
from tessellator.freeform import FREEFORM_SHAPES

RATIO = adaptive.ESTIMATE_RATIO


def _round(ctx, u_lines, v, offsets, collapsed):
    ev = ctx.eval_args()
    zipped = adaptive._zip_kernel(u_lines, v, offsets, collapsed, ev, ctx.u_breaks, ctx.v_breaks)
    uv, xyz, faces, pu, pv, strip, fan = zipped
    assert not fan.any()
    starts = adaptive._strip_starts(strip, len(offsets) - 2)
    return ev, uv, xyz, faces, pu, pv, starts


def _placement(name: str, eps: float):
    ctx = adaptive.surface_context(FREEFORM_SHAPES[name]())
    b = adaptive._RowBuilder(ctx, eps, 1.1)
    u_lines, rows, collapsed = b.place()
    return ctx, np.ascontiguousarray(u_lines), rows, np.ascontiguousarray(collapsed)


def _predict(ctx, u_lines, rows, collapsed, kept):
    v, offsets = adaptive._join_rows(rows)
    ev, uv, xyz, faces, pu, pv, starts = _round(ctx, u_lines, v, offsets, collapsed)
    got = adaptive._predictions(
        ev, pu, pv, uv, xyz, faces, SAMPLE_BARY, RATIO, u_lines, v, offsets, collapsed, starts, kept
    )
    want = RATIO * _estimates(ev[0], ev[1], ev[2], pu, pv, uv, xyz, faces, SAMPLE_BARY)
    return got, want, (u_lines, v, offsets, collapsed, starts, got)


def _nothing():
    e = np.zeros(0)
    return (e, e, np.zeros(1, np.int64), np.zeros(0, np.bool_), np.zeros(1, np.int64), e)


@pytest.mark.parametrize(("name", "eps"), [("bicubic", 0.01), ("unclamped", 0.002)])
def test_predictions_taken_from_the_last_round_are_the_estimates(name, eps):
    ctx, u_lines, rows, collapsed = _placement(name, eps)
    got, want, kept = _predict(ctx, u_lines, rows, collapsed, _nothing())
    assert got.tobytes() == want.tobytes()
    # the same placement again: every strip taken from the last round
    got, want, _ = _predict(ctx, u_lines, rows, collapsed, kept)
    assert got.tobytes() == want.tobytes()
    # every third row moved (one point more): their strips estimated again
    moved = [r if k % 3 else np.union1d(r, [0.5 * (r[0] + r[1])]) for k, r in enumerate(rows)]
    got, want, _ = _predict(ctx, u_lines, moved, collapsed, kept)
    assert got.tobytes() == want.tobytes()
    # every third row with a point moved (as many points): the zipper's pieces differ
    shifted = []
    for k, r in enumerate(rows):
        r = r.copy()
        if k % 3 == 1 and len(r) > 2:
            r[1] = 0.5 * (r[1] + r[2])
        shifted.append(r)
    got, want, _ = _predict(ctx, u_lines, shifted, collapsed, kept)
    assert got.tobytes() == want.tobytes()
    # a row inserted in the middle: later strips shift by one index
    k = len(rows) // 2
    lines = np.insert(u_lines, k + 1, 0.5 * (u_lines[k] + u_lines[k + 1]))
    more = rows[: k + 1] + [rows[k].copy()] + rows[k + 1 :]
    flags = np.insert(collapsed, k + 1, False)
    got, want, _ = _predict(ctx, lines, more, flags, kept)
    assert got.tobytes() == want.tobytes()


def test_a_strip_with_the_same_rows_is_taken_and_others_are_not():
    """The kept predictions are really used: poisoned, they show up exactly in the strips
    whose rows are unchanged."""
    ctx, u_lines, rows, collapsed = _placement("bicubic", 0.01)
    _, want, kept = _predict(ctx, u_lines, rows, collapsed, _nothing())
    poisoned = (*kept[:5], np.full_like(kept[5], -1.0))
    moved = [np.union1d(r, [0.5 * (r[0] + r[1])]) if k == 3 else r for k, r in enumerate(rows)]
    got, fresh, _ = _predict(ctx, u_lines, moved, collapsed, poisoned)
    v, offsets = adaptive._join_rows(moved)
    strip = np.repeat(
        np.arange(len(rows) - 1), np.diff(_round(ctx, u_lines, v, offsets, collapsed)[6])
    )
    touched = (strip == 2) | (strip == 3)  # the strips on both sides of row 3
    assert np.all(got[~touched] == -1.0)
    assert got[touched].tobytes() == fresh[touched].tobytes()
