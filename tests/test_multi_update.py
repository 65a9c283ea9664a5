"""Goal 3 on a multi-patch object whose first build took its row directions from the
forced sides (api.forced_direction): a one-patch correction is a partial update that
redoes that patch only, stays closed, and its measured error (independent samples)
stays within the certified bound."""

from __future__ import annotations

from tessellator import tessellate
from tessellator.freeform import FREEFORM_SHAPES
from tessellator.incremental import after_control_points
from tessellator.measure import measure
from tessellator.surface import NurbsSurface


def test_patches32_one_patch_update_is_partial_closed_and_certified():
    eps = 0.02
    old = FREEFORM_SHAPES["patches32"]()
    mesh = tessellate(old, eps, threads=1)
    new = [
        NurbsSurface(
            s.degree_u, s.degree_v, s.knots_u, s.knots_v, s.control_points.copy(), s.weights
        )
        for s in old
    ]
    new[5].control_points[1, 1] += 0.04  # an interior control point: patch 5 only
    updated = after_control_points(old, mesh, new, threads=1)
    assert updated.stats["update"] == "partial" and updated.stats["patches_rebuilt"] == 1
    kept = [a[0] is b[0] for a, b in zip(updated.parts.results, mesh.parts.results, strict=True)]
    assert not kept[5] and sum(kept) >= 28  # neighbours may be refitted, the rest kept
    assert updated.to_trimesh().is_watertight
    assert updated.stats["certified"]
    assert measure(new, updated).hausdorff <= updated.stats["error_bound"] <= eps
