"""Placement contexts refer to their surfaces weakly: a build leaves no reference cycles
(their sample arrays are freed with the surface, no garbage collection lands in later
builds), and a context whose surface was dropped still works on an equal surface."""

import gc

import numpy as np
import pytest

from tessellator import STUDY_SHAPES, adaptive, tessellate
from tessellator.freeform import FREEFORM_SHAPES

SHAPES = {**STUDY_SHAPES, **FREEFORM_SHAPES}


@pytest.mark.parametrize("name", ["rational53", "unclamped", "sphere", "patches32"])
def test_a_build_leaves_no_reference_cycles(name):
    tessellate(SHAPES[name](), 0.01)  # kernels compiled, module caches filled
    gc.collect()
    gc.disable()
    gc.set_debug(gc.DEBUG_SAVEALL)  # what the collector finds stays in gc.garbage
    try:
        for _ in range(2):
            mesh = tessellate(SHAPES[name](), 0.01)
            assert mesh.stats["certified"]
            del mesh
        gc.collect()
        # only the tessellator's own objects: threads other tests left in this process
        # (servers, loops) may make garbage of their own meanwhile
        ours = [
            type(x).__name__ for x in gc.garbage if type(x).__module__.startswith("tessellator")
        ]
    finally:
        gc.set_debug(0)
        gc.garbage.clear()
        gc.enable()
    assert ours == []


def test_a_context_outlives_its_temporary_surface():
    kept = SHAPES["bicubic"]()
    ctx = adaptive.surface_context(SHAPES["bicubic"]())  # the surface is dropped here
    gc.collect()
    s = ctx.s  # an equal surface rebuilt from the same arrays
    assert s is ctx.s  # and kept
    assert (s.degree_u, s.degree_v, s.name) == (kept.degree_u, kept.degree_v, kept.name)
    for field in ("knots_u", "knots_v", "control_points", "weights"):
        np.testing.assert_array_equal(getattr(s, field), getattr(kept, field))
    u_lines, rows, collapsed = adaptive._RowBuilder(ctx, 0.01, 1.1).place()
    same = adaptive._RowBuilder(adaptive.surface_context(kept), 0.01, 1.1).place()
    np.testing.assert_array_equal(u_lines, same[0])
    for a, b in zip(rows, same[1], strict=True):
        np.testing.assert_array_equal(a, b)


def test_a_live_surface_is_its_context_surface():
    s = SHAPES["unclamped"]()
    ctx = adaptive.surface_context(s)
    assert ctx.s is s
    assert ctx.transposed().s is adaptive.transpose_of(s)
