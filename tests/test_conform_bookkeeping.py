"""The conformity bookkeeping: ``api._RowSet`` with hashes handed
in (a union hashes only the rows it adds) against a Python set of the rows' bytes,
``api._pair_columns`` against the per-column conversion it replaced (and
``api._shared_pairs``' columns, formed with the dict, against those of the dict), and
``adaptive.with_forced`` with values on row sides only (no v-side values, which it no
longer takes a set difference for): the lines kept, the row taking the values."""

from __future__ import annotations

import numpy as np

from tessellator import adaptive, api
from tessellator.freeform import patches32
from tessellator.surface import NurbsSurface


def _bytes_set(rows: np.ndarray) -> set[bytes]:
    return {np.ascontiguousarray(r).tobytes() for r in rows}


def test_row_set_with_known_hashes_is_exact_membership():
    rng = np.random.default_rng(3)
    pool = rng.integers(0, 4, size=(60, 4)).astype(float)  # many exact repeats
    pool[::7, 2] = -0.0  # -0.0 and 0.0 differ bitwise: a member only of its own bits
    seen = api._RowSet(np.empty((0, 4)))
    members: set[bytes] = set()
    for _ in range(6):
        rows = pool[rng.integers(0, len(pool), 25)]
        hashes = api._row_hash(rows)
        got = seen.contains(rows, hashes)
        want = np.array([r.tobytes() in members for r in rows])
        assert np.array_equal(got, want)
        assert np.array_equal(seen.contains(rows), want)  # hashes computed inside
        seen = seen.union(rows[~got], hashes[~got])
        members |= _bytes_set(rows)
        # the kept per-row hashes are those of the members, in the members' order
        assert np.array_equal(seen.row_hashes, api._row_hash(seen.points))
    assert _bytes_set(seen.points) == members
    # a union without hashes equals one with them
    other = api._RowSet(pool[:10]).union(pool[10:20])
    assert np.array_equal(other.row_hashes, api._RowSet(pool[:20]).row_hashes)


def test_pair_columns_are_the_per_column_arrays():
    surfaces = patches32()
    partners = api.shared_sides(surfaces)
    pairs = [
        (i, api.SIDES.index(side), j, api.SIDES.index(side_j), reverse, total)
        for (i, side), found in partners.items()
        for j, side_j, reverse, total in found
    ]
    # patches32's sides all run the same way: reversed pairs (a mirrored interval sum) too
    pairs += [(3, 1, 7, 2, True, 1.5), (30, 3, 2, 0, True, 0.1 + 0.2)]
    got = api._pair_columns(pairs)
    want = [np.array(c) for c in zip(*pairs, strict=True)]
    for g, w in zip(got, want, strict=True):
        assert g.dtype == w.dtype or (g.dtype == np.int64 and w.dtype.kind == "i")
        assert np.array_equal(g, w)
    assert got[5].tobytes() == want[5].astype(np.float64).tobytes()


def _columns_of_dict(partners: dict) -> list[np.ndarray]:
    """The per-column arrays of the pairs of a shared_sides dict, in its order."""
    pairs = [
        (i, api.SIDES.index(side), j, api.SIDES.index(side_j), reverse, total)
        for (i, side), found in partners.items()
        for j, side_j, reverse, total in found
    ]
    return [np.array(c) for c in zip(*pairs, strict=True)]


def _same_columns(got: tuple, want: list[np.ndarray]) -> None:
    assert len(got) == len(want) == 6
    for g, w in zip(got, want, strict=True):
        assert np.array_equal(g, w)
    assert got[4].dtype == np.bool_ and got[5].tobytes() == want[5].tobytes()


def test_shared_pairs_are_the_columns_of_the_dict():
    # patches32 (forward pairs only) and the same patches with every third one's v
    # direction reversed (38 of its 120 pairs reversed: mirrored interval sums)
    flipped = []
    for k, s in enumerate(patches32()):
        if k % 3 == 1:
            s = NurbsSurface(
                degree_u=s.degree_u,
                degree_v=s.degree_v,
                knots_u=s.knots_u,
                knots_v=(s.knots_v[-1] + s.knots_v[0] - s.knots_v)[::-1].copy(),
                control_points=s.control_points[:, ::-1].copy(),
                weights=s.weights[:, ::-1].copy(),
            )
        flipped.append(s)
    reversed_pairs = 0
    for surfaces in (patches32(), flipped):
        partners, got = api._shared_pairs(surfaces)  # formed with the dict
        assert partners is api.shared_sides(surfaces)
        assert partners == api._find_shared_sides(surfaces)
        _same_columns(got, _columns_of_dict(partners))
        reversed_pairs += int(got[4].sum())
        del surfaces[0]._cache["shared_pairs"]  # formed from the dict
        _same_columns(api._shared_pairs(surfaces)[1], _columns_of_dict(partners))
    assert reversed_pairs > 0


def test_refit_on_row_sides_only_keeps_the_lines_and_takes_the_values():
    s = patches32()[5]
    eps = 0.05
    mesh, flip = adaptive.adaptive_rows(s, eps, 10**6, None, False, False, True, 1)
    u_lines, rows, _ = mesh.structure
    # values between the first row's vertices (builder orientation: that row is side u0)
    new = 0.5 * (rows[0][:-1] + rows[0][1:])[:2]
    key = adaptive._SWAP["u0"] if flip else "u0"
    for forced in ({key: new}, {key: new, ("u0" if flip else "v0"): np.empty(0)}):
        got, got_flip = adaptive.with_forced(s, mesh, flip, forced, eps, 10**6, False, True, 1)
        assert got_flip == flip
        lines, got_rows, _ = got.structure
        assert np.array_equal(lines, u_lines)  # no v-side values: no new u-line
        assert np.array_equal(got_rows[0], np.union1d(rows[0], new))
        assert got.bounds.max() <= eps
