"""adaptive.with_forced merges a side's forced values into its row and keeps the new
u-lines off the old ones with a sort and a thinning of repeats (np.unique's own way)
instead of np.union1d / np.setdiff1d: against the old route kept here, bitwise the same
refits, with repeats, values already on the rows and lines, and values off the domain."""

from __future__ import annotations

import numpy as np
import pytest

from tessellator import adaptive
from tessellator.freeform import FREEFORM_SHAPES
from tessellator.shapes import torus


def _old_with_forced(surface, previous, flip, forced, eps, max_triangles, two_sided, pinned):
    """adaptive.with_forced as it was (np.union1d, np.setdiff1d)."""
    s = adaptive.transpose_of(surface) if flip else surface
    ctx = adaptive.surface_context(s)
    swap = adaptive._SWAP
    side = {(swap[k] if flip else k): np.asarray(v, float) for k, v in forced.items() if len(v)}
    u_lines, rows, collapsed = previous.structure
    rows = list(rows)
    (u0, u1), (v0, v1) = s.domain_u, s.domain_v
    for key, index in (("u0", 0), ("u1", -1)):
        if key in side and not collapsed[index]:
            rows[index] = np.union1d(rows[index], np.clip(side[key], v0, v1))
    new_u = np.concatenate([side.get("v0", np.empty(0)), side.get("v1", np.empty(0))])
    if new_u.size:
        new_u = np.setdiff1d(np.clip(new_u, u0, u1), u_lines)
    if new_u.size:
        lines, flags = list(u_lines), list(collapsed)
        for u in new_u:
            k = int(np.searchsorted(lines, u)) - 1
            a, b = rows[k], rows[k + 1]
            if flags[k] or flags[k + 1]:
                row = b if flags[k] else a
            else:
                row = a if len(a) >= len(b) else b
            lines.insert(k + 1, float(u))
            rows.insert(k + 1, row.copy())
            flags.insert(k + 1, False)
        u_lines, collapsed = np.array(lines), np.array(flags)
    if ctx.closed_u and len(rows) > 1:
        both = np.union1d(rows[0], rows[-1])
        rows[0], rows[-1] = both, both.copy()
    builder = adaptive._RowBuilder(
        ctx, eps, previous.fill, side, two_sided, pinned, 1, previous.offset
    )
    mesh = builder.build(max_triangles, start=(u_lines, rows, collapsed), cache=previous.proofs)
    return adaptive._proven_in_surface_order(mesh, eps, flip)


def _forced_sets(s, mesh, flip, rng):
    """Forced values per side in surface orientation: fresh ones with repeats, some
    equal to row values or u-lines already there, some outside the domain (clipped)."""
    u_lines, rows, _ = mesh.structure
    (a, b), (c, d) = (s.domain_v, s.domain_u) if flip else (s.domain_u, s.domain_v)
    on_row = rows[0][1:-1][:3]  # values the row u0 has (builder orientation)
    on_line = u_lines[1:-1][:2]  # u-values that are lines already
    fresh_v = rng.uniform(c, d, 4)
    fresh_u = rng.uniform(a, b, 3)
    row_side = np.concatenate([fresh_v, fresh_v[:2], on_row, [d + 1.0]])
    line_side = np.concatenate([fresh_u, fresh_u[:1], on_line, [a - 1.0]])
    # builder keys u0 / v0 / v1 in surface orientation
    key = {k: (adaptive._SWAP[k] if flip else k) for k in ("u0", "u1", "v0", "v1")}
    yield {key["u0"]: row_side}
    yield {key["u0"]: row_side, key["u1"]: np.sort(fresh_v), key["v0"]: line_side}
    yield {key["v0"]: line_side, key["v1"]: np.concatenate([on_line, fresh_u[::-1]])}
    yield {key["v1"]: on_line.copy()}  # all on lines already: no new line


def _same(x, y) -> bool:
    x, y = np.asarray(x), np.asarray(y)
    return x.dtype == y.dtype and x.shape == y.shape and x.tobytes() == y.tobytes()


@pytest.mark.parametrize(
    "make, index, eps",
    [
        (lambda: FREEFORM_SHAPES["patches32"](), 5, 0.02),
        (lambda: FREEFORM_SHAPES["patches32"](), 24, 0.02),  # a side at a pole
        (lambda: [torus()], 0, 0.05),  # closed in u, several spans
    ],
)
def test_refits_are_the_old_route_bitwise(make, index, eps):
    rng = np.random.default_rng(index)
    s = make()[index]
    mesh, flip = adaptive.adaptive_rows(s, eps, 10**6, None, None, False, True, 1)
    checked = 0
    for forced in _forced_sets(s, mesh, flip, rng):
        got, got_flip = adaptive.with_forced(s, mesh, flip, forced, eps, 10**6, False, True, 1)
        want, want_flip = _old_with_forced(s, mesh, flip, forced, eps, 10**6, False, True)
        assert got_flip == want_flip
        for name in ("params", "faces", "bounds", "vertices"):
            assert _same(getattr(got, name), getattr(want, name)), name
        for x, y in zip(got.structure[1], want.structure[1], strict=True):
            assert _same(x, y)
        assert _same(got.structure[0], want.structure[0])
        checked += len(got.params) > len(mesh.params)
    assert checked >= 3  # the refits added vertices
