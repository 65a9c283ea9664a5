"""The row direction of a multi-patch object's first builds from the forced sides
(tessellator.api.forced_direction) against adaptive_rows' own choice (the reference:
api.FORCED_DIRECTION False): closed, certified meshes with no more triangles in all,
the choice kept where the rule does not apply, and its fallback when a pinned
direction fails."""

from __future__ import annotations

import numpy as np
import pytest

from tessellator import adaptive, api, tessellate
from tessellator.freeform import FREEFORM_SHAPES
from tessellator.knots import split_surface
from tessellator.shapes import torus
from tessellator.surface import NurbsSurface


def _wobbled(seed: int, amp: float = 0.05) -> list[NurbsSurface]:
    """patches32 with every control point moved by a fixed function of itself: shared
    boundary control points stay bitwise shared (and the poles single points), so the
    object stays closed, but the patches and their densities change."""
    rng = np.random.default_rng(seed)
    k, phase = rng.uniform(1, 4, (3, 3)), rng.uniform(0, 6, 3)
    return [
        NurbsSurface(
            s.degree_u,
            s.degree_v,
            s.knots_u,
            s.knots_v,
            s.control_points + amp * np.sin(s.control_points @ k + phase),
            s.weights,
            s.name,
        )
        for s in FREEFORM_SHAPES["patches32"]()
    ]


def _mesh(surfaces, eps, monkeypatch, rule: bool, two_sided: bool = False):
    with monkeypatch.context() as m:
        m.setattr(api, "FORCED_DIRECTION", rule)
        return tessellate(surfaces, eps, threads=1, two_sided=two_sided)


def _recording(monkeypatch):
    """adaptive_rows recording each call's (surface name, transposed argument, result)."""
    calls = []
    rows = adaptive.adaptive_rows

    def recording(surface, eps, budget, forced=None, transposed=None, *args, **kwargs):
        out = rows(surface, eps, budget, forced, transposed, *args, **kwargs)
        calls.append((surface.name, transposed, out[1], forced))
        return out

    monkeypatch.setattr(adaptive, "adaptive_rows", recording)
    return calls


def test_rule_counts_the_values_on_each_kind_of_side():
    s = FREEFORM_SHAPES["patches32"]()[0]
    three, two = np.arange(3.0), np.arange(2.0)
    assert api.forced_direction(s, None) is None
    assert api.forced_direction(s, {}) is None
    assert api.forced_direction(s, {"u0": three}) is False  # rows along v: u0 is a row
    assert api.forced_direction(s, {"v1": three}) is True
    assert api.forced_direction(s, {"u0": two, "v0": two, "v1": two}) is True
    assert api.forced_direction(s, {"u0": two, "u1": two, "v1": three}) is False
    assert api.forced_direction(s, {"u1": two, "v0": two}) is False  # a tie: along v
    # several knot spans: adaptive_rows chooses
    assert not adaptive.single_bezier(torus())
    assert api.forced_direction(torus(), {"v1": three}) is None


@pytest.mark.parametrize("eps", [0.05, 0.02])
def test_patches32_is_closed_certified_and_has_no_more_triangles(eps, monkeypatch):
    choice = _mesh(FREEFORM_SHAPES["patches32"](), eps, monkeypatch, False)
    calls = _recording(monkeypatch)
    rule = _mesh(FREEFORM_SHAPES["patches32"](), eps, monkeypatch, True)
    for m in (choice, rule):
        assert m.stats["certified"] and m.stats["error_bound"] <= eps
        assert m.to_trimesh().is_watertight
    assert rule.triangles <= choice.triangles  # 342 < 354 at 0.05, 854 < 862 at 0.02
    # every patch with forced values got the rule's direction, the others chose
    assert len(calls) == 32
    for _, transposed, flip, forced in calls:
        if forced:
            assert transposed is api.forced_direction(FREEFORM_SHAPES["patches32"]()[0], forced)
            assert flip is transposed
        else:
            assert transposed is None


def test_wobbled_copies_need_fewer_triangles_in_all(monkeypatch):
    # the rule against the choice on objects it was not tuned on (each row moves both
    # ways: the build order and forced values pass a change on around the object)
    totals = {False: 0, True: 0}
    for seed in range(3):
        for rule in (False, True):
            m = _mesh(_wobbled(seed), 0.02, monkeypatch, rule)
            assert m.stats["certified"] and m.to_trimesh().is_watertight
            totals[rule] += m.triangles
    assert totals[True] < totals[False]


@pytest.mark.parametrize("two_sided", [False, True])
def test_several_spans_and_two_sided_keep_the_choice_bitwise(two_sided, monkeypatch):
    def split():
        return [q for p in split_surface(torus(), 0.5, "u") for q in split_surface(p, 0.5, "v")]

    eps = 0.05 if two_sided else 0.01
    if two_sided:
        surfaces, other = FREEFORM_SHAPES["patches32"](), FREEFORM_SHAPES["patches32"]()
    else:
        surfaces, other = split(), split()
    a = _mesh(surfaces, eps, monkeypatch, True, two_sided)
    b = _mesh(other, eps, monkeypatch, False, two_sided)
    for name in ("vertices", "faces", "normals"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))


def test_a_pinned_direction_that_fails_falls_back_to_the_choice(monkeypatch):
    rows = adaptive.adaptive_rows

    def failing(surface, eps, budget, forced=None, transposed=None, *args, **kwargs):
        if transposed is not None:
            raise adaptive.NotConverged(budget + 1)
        return rows(surface, eps, budget, forced, transposed, *args, **kwargs)

    choice = _mesh(FREEFORM_SHAPES["patches32"](), 0.05, monkeypatch, False)
    monkeypatch.setattr(adaptive, "adaptive_rows", failing)
    fallback = _mesh(FREEFORM_SHAPES["patches32"](), 0.05, monkeypatch, True)
    for name in ("vertices", "faces", "normals"):
        np.testing.assert_array_equal(getattr(fallback, name), getattr(choice, name))
