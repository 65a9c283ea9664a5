"""Re-tessellation after corrections: same mesh, scaled mesh, only changed patches redone."""

from __future__ import annotations

import numpy as np
import pytest

from tessellator import measure, sphere, tessellate, torus
from tessellator.incremental import (
    after_control_points,
    after_material,
    after_pose,
    after_scale,
    apply_correction,
    changed_patches,
    scale_surfaces,
)
from tessellator.knots import split_surface
from tessellator.mesh import Mesh
from tessellator.surface import NurbsSurface


def moved(s: NurbsSurface, index, delta) -> NurbsSurface:
    cp = s.control_points.copy()
    cp[index] += delta
    return NurbsSurface(s.degree_u, s.degree_v, s.knots_u, s.knots_v, cp, s.weights, s.name)


def test_pose_and_material_keep_the_mesh():
    mesh = tessellate(sphere(), 0.05)
    assert after_pose(mesh) is mesh and after_material(mesh) is mesh
    surfaces, same = apply_correction(sphere(), mesh, "pose")
    assert same is mesh


def test_uniform_scale_scales_mesh_and_bound():
    s = torus()
    mesh = tessellate(s, 0.02)
    big = after_scale(mesh, 2.5)
    np.testing.assert_allclose(big.vertices, mesh.vertices * 2.5)
    np.testing.assert_array_equal(big.faces, mesh.faces)
    assert big.stats["error_bound"] == pytest.approx(2.5 * mesh.stats["error_bound"])
    assert big.stats["eps"] == pytest.approx(0.05)
    scaled = scale_surfaces([s], 2.5)
    assert measure(scaled, big).hausdorff <= big.stats["error_bound"]
    with pytest.raises(ValueError, match="scale"):
        after_scale(mesh, -1.0)


def test_changed_patches_names_only_the_touched_bezier_patches():
    s = sphere()
    # P[1, 1] is interior to the first u- and v-segments (double knots): one Bezier patch
    d = changed_patches(s, moved(s, (1, 1), [0.05, 0.0, 0.0]))
    assert d.shape == (2, 4) and d.sum() == 1 and d[0, 0]
    other = NurbsSurface(2, 2, s.knots_u, np.linspace(0, 1, 12), s.control_points, s.weights)
    assert changed_patches(s, other) is None


@pytest.mark.parametrize("two_sided", [False, True])
def test_control_point_change_is_certified_and_closed(two_sided):
    s = sphere()
    eps = 0.01
    mesh = tessellate(s, eps, two_sided=two_sided)
    t = moved(s, (1, 1), [0.06, 0.06, 0.03])
    new = after_control_points(s, mesh, t)
    assert new.stats["update"] == "partial"
    report = measure(t, new)
    assert report.hausdorff <= new.stats["error_bound"] <= eps
    tm = new.to_trimesh()
    assert tm.is_watertight and tm.euler_number == 2
    # the moved surface really is different: the old mesh no longer fits it
    assert measure(t, mesh).hausdorff > eps


def test_multi_patch_change_redoes_only_the_touched_patch_and_stays_conforming():
    parts = []
    for half in split_surface(torus(), 0.5, "u"):
        parts += list(split_surface(half, 0.5, "v"))
    eps = 0.02
    mesh = tessellate(parts, eps)
    changed = list(parts)
    changed[1] = moved(parts[1], (2, 2), [0.0, 0.0, 0.05])  # an interior point of patch 1
    new = after_control_points(parts, mesh, changed)
    assert new.stats["update"] == "partial" and new.stats["patches_rebuilt"] == 1
    # untouched patches kept their row meshes (the same objects)
    for i in (0, 2, 3):
        assert new.parts.results[i][0] is mesh.parts.results[i][0]
    tm = new.to_trimesh()
    assert tm.is_watertight and tm.euler_number == 0
    assert measure(changed, new).hausdorff <= new.stats["error_bound"] <= eps


def test_unchanged_surfaces_give_the_previous_mesh_and_foreign_meshes_a_full_rebuild():
    s = sphere()
    mesh = tessellate(s, 0.05)
    assert after_control_points(s, mesh, sphere()) is mesh
    bare = Mesh(mesh.vertices, mesh.faces, mesh.normals, dict(mesh.stats))  # e.g. from a file
    t = moved(s, (1, 1), [0.05, 0.0, 0.0])
    full = after_control_points(s, bare, t)
    assert full.stats["update"] == "full"
    assert measure(t, full).hausdorff <= full.stats["error_bound"] <= 0.05
