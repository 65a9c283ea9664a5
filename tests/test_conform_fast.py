"""Exact shared-side matching of multi-patch objects (the conformity shortcut of
tessellator.api._conform_boundaries) against evaluation and the Newton search."""

from __future__ import annotations

import numpy as np
import pytest
from reference_geometry import on_side, side_param

from tessellator import api, measure, tessellate
from tessellator.evaluate import points
from tessellator.freeform import FREEFORM_SHAPES
from tessellator.knots import split_surface
from tessellator.shapes import bullet, sphere
from tessellator.surface import NurbsSurface


def _side_points(s: NurbsSurface, side: str, t: np.ndarray) -> np.ndarray:
    (u0, u1), (v0, v1) = s.domain_u, s.domain_v
    fixed = {"u0": u0, "u1": u1, "v0": v0, "v1": v1}[side]
    if side[0] == "u":
        return points(s, np.full_like(t, fixed), t)
    return points(s, t, np.full_like(t, fixed))


def _check_pairs(surfaces, pairs):
    rng = np.random.default_rng(3)
    for (i, side), found in pairs.items():
        si = surfaces[i]
        lo, hi = si.domain_v if side[0] == "u" else si.domain_u
        for j, side_j, reverse, total in found:
            sj = surfaces[j]
            t = rng.uniform(*(sj.domain_v if side_j[0] == "u" else sj.domain_u), 50)
            mapped = total - t if reverse else t
            assert np.all((mapped >= lo) & (mapped <= hi))
            np.testing.assert_allclose(
                _side_points(si, side, mapped), _side_points(sj, side_j, t), atol=1e-12
            )


def test_patches32_sides_pair_up_exactly():
    surfaces = FREEFORM_SHAPES["patches32"]()
    pairs = api.shared_sides(surfaces)
    # 8 rings of 4 patches: each patch meets its ring neighbours on its two v-sides
    # (32 x 2 entries), and the 7 x 4 joints between rings are listed from both
    # sides; the top and bottom rings' pole sides are collapsed (never listed)
    assert sum(len(f) for f in pairs.values()) == 32 * 2 + 2 * 7 * 4
    assert all(len(f) == 1 for f in pairs.values())
    _check_pairs(surfaces, pairs)


def test_split_sphere_matches_cut_and_seam_and_a_moved_point_breaks_the_match():
    halves = list(split_surface(sphere(), 0.5, "v"))
    pairs = api.shared_sides(halves)
    assert {k for k in pairs} == {(0, "v0"), (0, "v1"), (1, "v0"), (1, "v1")}
    _check_pairs(halves, pairs)
    cp = halves[1].control_points.copy()
    cp[2, -1] += 1e-13  # one control point of the v1 side, off by less than the weld tol
    moved = NurbsSurface(
        halves[1].degree_u,
        halves[1].degree_v,
        halves[1].knots_u,
        halves[1].knots_v,
        cp,
        halves[1].weights,
    )
    assert {k for k in api.shared_sides([halves[0], moved])} == {(0, "v1"), (1, "v0")}


def _side_sets(mesh_parts, surfaces, pairs):
    """For every shared pair: i's parameters on its side and j's mapped onto it."""
    out = []
    for (i, side), found in pairs.items():
        pi = mesh_parts.results[i][0].params
        mine = np.sort(side_param(pi[on_side(surfaces[i], pi, side)], side))
        for j, side_j, reverse, total in found:
            pj = mesh_parts.results[j][0].params
            t = side_param(pj[on_side(surfaces[j], pj, side_j)], side_j)
            out.append((mine, np.sort(total - t if reverse else t)))
    return out


@pytest.mark.parametrize("eps", [0.02, 0.005])
def test_shortcut_conforms_like_the_search(eps, monkeypatch):
    # both conformity paths from independently built patches (first builds that take
    # their neighbours' vertices in turn use the exact pairs too: not comparable)
    monkeypatch.setattr(api, "SEQUENTIAL_FORCED", False)
    surfaces = FREEFORM_SHAPES["patches32"]()
    fast = tessellate(surfaces, eps, threads=1)
    pairs = api.shared_sides(surfaces)
    for mine, theirs in _side_sets(fast.parts, surfaces, pairs):
        assert len(mine) == len(theirs)
        np.testing.assert_allclose(mine, theirs, atol=1e-12)
    tm = fast.to_trimesh()
    assert tm.is_watertight and tm.euler_number == 2
    assert measure(surfaces, fast).hausdorff <= fast.stats["error_bound"] <= eps
    # the Newton search alone (no exact pairs) gives a closed mesh too; it brings the
    # vertices in over more rounds (no closure across exact partners), so the refits
    # insert them in other steps and the counts differ a little
    monkeypatch.setattr(api, "shared_sides", lambda s: {})
    slow = tessellate(FREEFORM_SHAPES["patches32"](), eps, threads=1)
    assert slow.to_trimesh().is_watertight
    assert abs(fast.triangles - slow.triangles) <= 0.05 * slow.triangles


def _reversed_u(s: NurbsSurface) -> NurbsSurface:
    """The same surface with u running backwards (its v-side curves are reversed)."""
    lo, hi = s.knots_u[0], s.knots_u[-1]
    return NurbsSurface(
        s.degree_u,
        s.degree_v,
        (lo + hi - s.knots_u)[::-1],
        s.knots_v,
        s.control_points[::-1].copy(),
        s.weights[::-1].copy(),
    )


def test_reversed_sides_map_backwards_and_conform():
    # the bullet is not symmetric along its profile: t and lo + hi - t differ
    halves = list(split_surface(bullet(), 0.5, "v"))
    halves[1] = _reversed_u(halves[1])
    pairs = api.shared_sides(halves)
    assert pairs and all(f[2] for found in pairs.values() for f in found)  # all reversed
    _check_pairs(halves, pairs)
    mesh = tessellate(halves, 0.01, threads=1)
    for mine, theirs in _side_sets(mesh.parts, halves, pairs):
        np.testing.assert_allclose(mine, theirs, atol=1e-12)
    tm = mesh.to_trimesh()
    assert tm.is_watertight and tm.euler_number == 2
