"""Conformity refits after first builds in turn insert their forced vertices at once
(api.IN_TURN_STAGED False), after independent builds in two halves (STAGED_REFIT):
the reference is the staged route, bitwise the same meshes on patches32."""

from __future__ import annotations

import numpy as np
import pytest

from tessellator import adaptive, api, tessellate
from tessellator.freeform import FREEFORM_SHAPES


def _counted(monkeypatch, staged_in_turn: bool, sequential: bool, eps, two_sided=False):
    """The mesh, the refits (all, and those with a side of several forced values: the
    staged ones) and the with_forced calls of one tessellation."""
    refits, several, calls = [], [], []
    original_map, original_forced = api.parallel_map, adaptive.with_forced

    def mapping(fn, args, *rest):
        if fn.__name__ == "refit":
            refits.extend(args)
            several.extend(a for a in args if any(len(v) > 1 for v in a[1].values()))
        return original_map(fn, args, *rest)

    def forced(*args, **kwargs):
        calls.append(1)
        return original_forced(*args, **kwargs)

    with monkeypatch.context() as m:
        m.setattr(api, "IN_TURN_STAGED", staged_in_turn)
        m.setattr(api, "SEQUENTIAL_FORCED", sequential)
        m.setattr(api, "parallel_map", mapping)
        m.setattr(adaptive, "with_forced", forced)
        mesh = tessellate(FREEFORM_SHAPES["patches32"](), eps, threads=1, two_sided=two_sided)
    return mesh, len(refits), len(several), len(calls)


@pytest.mark.parametrize("eps, two_sided", [(0.02, False), (0.05, True)])
def test_in_turn_refits_are_one_call_each_and_the_staged_meshes(eps, two_sided, monkeypatch):
    once, refits, several, calls = _counted(monkeypatch, False, True, eps, two_sided)
    staged, staged_refits, halves, staged_calls = _counted(monkeypatch, True, True, eps, two_sided)
    assert several > 0 and calls == refits  # no fallback to a build from scratch here
    assert staged_calls == staged_refits + halves
    for name in ("vertices", "faces", "normals"):
        np.testing.assert_array_equal(getattr(once, name), getattr(staged, name))
    assert once.stats["certified"] and once.to_trimesh().is_watertight


def test_independent_builds_keep_the_staged_refits(monkeypatch):
    mesh, refits, several, calls = _counted(monkeypatch, False, False, 0.05)
    assert several > 0 and calls == refits + several
    assert mesh.stats["certified"] and mesh.to_trimesh().is_watertight
