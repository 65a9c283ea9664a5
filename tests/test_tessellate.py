"""Global-spacing tessellation: certified bounds against measured error, mesh topology, budget."""

from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh
from hypothesis import given, settings
from strategies import nurbs_surfaces

from tessellator import (
    STUDY_SHAPES,
    Mesh,
    TessellationError,
    TriangleBudgetError,
    measure,
    sphere,
    tessellate,
)
from tessellator.aabb import build_aabb_tree, closest_points
from tessellator.evaluate import grid_points


def certified_mesh(
    surface, rel_eps: float, budget: int = 60_000, method: str = "global"
) -> tuple[Mesh, float]:
    """Tessellate at rel_eps of the surface size, or at the eps the budget error names."""
    eps = rel_eps * surface.scale()
    try:
        return tessellate(surface, eps, method=method, max_triangles=budget), eps
    except TriangleBudgetError as exc:
        eps = exc.smallest_eps
        mesh = tessellate(surface, eps, method=method, max_triangles=budget)  # it must fit
        return mesh, eps


@pytest.mark.parametrize("method", ["global", "adaptive"])
@settings(max_examples=25)
@given(surface=nurbs_surfaces())
def test_measured_error_never_exceeds_the_certified_bound(method, surface):
    """Random rational and non-rational surfaces, clamped and not: measured <= bound <= eps."""
    mesh, eps = certified_mesh(surface, 0.02, method=method)
    bound = mesh.stats["error_bound"]
    assert mesh.stats["certified"] and bound <= eps
    report = measure(surface, mesh, samples=2000, grid=60)
    assert report.hausdorff <= bound * (1 + 1e-9) + 1e-12 * surface.scale(), (report, bound)


@pytest.mark.parametrize("name", list(STUDY_SHAPES))
@pytest.mark.parametrize("eps", [0.05, 0.01])
def test_study_shapes_measured_within_bound_within_eps(name, eps):
    s = STUDY_SHAPES[name]()
    mesh = tessellate(s, eps, method="global")
    report = measure(s, mesh)
    assert report.hausdorff <= mesh.stats["error_bound"] <= eps
    assert report.surface_to_mesh.points >= 10_000


def exact_inscribed_sphere_error(mesh: Mesh) -> float:
    """Convex mesh, vertices on the unit sphere: 1 - distance of the mesh to the centre."""
    tree = build_aabb_tree(mesh.vertices, mesh.faces)
    # the farthest mesh point from the sphere is the mesh point nearest the centre
    d, _, _ = closest_points(tree, np.zeros((1, 3)))
    return 1.0 - float(d[0])


def test_meter_matches_the_exact_error_on_the_sphere():
    mesh = tessellate(sphere(), 0.01, method="global")
    report = measure(sphere(), mesh)
    # every face's worst point is its point nearest the centre; take the max over faces
    tri = mesh.vertices[mesh.faces]
    centroid_dir = tri.mean(axis=1)
    centroid_dir /= np.linalg.norm(centroid_dir, axis=1, keepdims=True)
    exact = exact_inscribed_sphere_error(mesh)
    assert exact > 0
    assert report.hausdorff <= exact * (1 + 1e-6)
    assert report.hausdorff >= 0.97 * exact  # centroids and midpoints find the worst spots


@pytest.mark.parametrize("name", list(STUDY_SHAPES))
def test_closed_shapes_are_watertight_with_outward_normals(name):
    s = STUDY_SHAPES[name]()
    mesh = tessellate(s, 0.01, method="global")
    tm = mesh.to_trimesh()
    assert tm.is_watertight and tm.is_winding_consistent
    assert tm.euler_number == (0 if name == "torus" else 2)
    assert tm.volume > 0  # outward orientation
    assert mesh.stats["degenerate_triangles"] == 0
    # exact normals: unit, and agreeing with the faces' orientation
    np.testing.assert_allclose(np.linalg.norm(mesh.normals, axis=1), 1.0, atol=1e-9)
    face_n = tm.face_normals
    vert_n = mesh.normals[mesh.faces].mean(axis=1)
    assert np.all(np.einsum("ij,ij->i", face_n, vert_n) > 0)


def test_poles_collapse_to_one_vertex_with_the_axis_normal():
    mesh = tessellate(sphere(), 0.05, method="global")
    poles = np.nonzero(np.abs(np.abs(mesh.vertices[:, 2]) - 1.0) < 1e-12)[0]
    assert len(poles) == 2
    np.testing.assert_allclose(np.abs(mesh.normals[poles, 2]), 1.0, atol=1e-9)
    tri = mesh.vertices[mesh.faces]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    assert area.min() > 1e-8


def test_c0_knot_lines_are_grid_lines():
    s = STUDY_SHAPES["bullet"]()  # crease between side and base at the doubled knot
    mesh = tessellate(s, 0.05, method="global")
    u_knot = s.breakpoints("u")[2]  # start of the base disk
    v = np.linspace(*s.domain_v, 200)
    crease = grid_points(s, np.array([u_knot]), v)[0]
    tree = build_aabb_tree(mesh.vertices, mesh.faces)
    d, _, _ = closest_points(tree, crease)
    # points on the crease line are on mesh edges: error is that of a chord, not of a cut corner
    assert d.max() <= mesh.stats["error_bound"]
    on_crease = np.abs(mesh.vertices[:, 2]) < 1e-12
    rim = on_crease & (np.hypot(mesh.vertices[:, 0], mesh.vertices[:, 1]) > 0.49)
    assert rim.sum() >= 8


def test_anisotropic_steps_and_paper_method_reporting():
    s = sphere()  # |S_vv| is 4x |S_uu|: the best cells are about twice as long in u
    g = tessellate(s, 0.002, method="global")
    p = tessellate(s, 0.002, method="paper")
    assert g.stats["certified"] and not p.stats["certified"]
    assert "not certified" in p.stats["note"]
    hu, hv = g.stats["steps"][0]
    d_uu, _, d_vv = g.stats["derivative_bounds"][0]
    assert math.isclose(hu / hv, math.sqrt(d_vv / d_uu), rel_tol=0.25)
    assert p.stats["steps"][0][0] == pytest.approx(p.stats["steps"][0][1], rel=0.2)


@pytest.mark.parametrize("method", ["global", "adaptive"])
def test_budget_is_checked_before_allocating_and_names_an_eps_that_fits(method):
    with pytest.raises(TriangleBudgetError) as info:
        tessellate(sphere(), 1e-5, method=method, max_triangles=100_000)
    err = info.value
    assert err.predicted > 100_000 and "eps that fits" in str(err)
    small = tessellate(sphere(), 0.01, method=method, max_triangles=1_000_000)
    with pytest.raises(TriangleBudgetError) as info:
        tessellate(sphere(), 0.01, method=method, max_triangles=small.triangles // 2)
    fits = tessellate(
        sphere(), info.value.smallest_eps, method=method, max_triangles=small.triangles // 2
    )
    assert fits.triangles <= small.triangles // 2


def test_degenerate_or_unresolvable_requests_are_refused():
    point = sphere()
    point = type(point)(
        2, 2, point.knots_u, point.knots_v, np.zeros_like(point.control_points), point.weights
    )
    with pytest.raises(TessellationError, match="coincide"):
        tessellate(point, 0.01)
    with pytest.raises(TessellationError, match="below 1e-06 of the object's size"):
        tessellate(sphere(), 1e-9)


@pytest.mark.parametrize("eps", [0, -1, float("nan"), float("inf"), "x", None])
def test_bad_eps_is_refused(eps):
    with pytest.raises(TessellationError, match="eps"):
        tessellate(sphere(), eps)


def test_bad_method_and_budget_are_refused():
    with pytest.raises(TessellationError, match="method"):
        tessellate(sphere(), 0.1, method="fancy")
    with pytest.raises(TessellationError, match="max_triangles"):
        tessellate(sphere(), 0.1, max_triangles=0)


def test_multi_patch_object_is_welded_into_one_mesh():
    # split the sphere into two patches along a knot: the halves share a boundary
    from tessellator.knots import bezier_patches
    from tessellator.surface import NurbsSurface

    s = sphere()
    bp = bezier_patches(s)
    halves = []
    for cols in ((0, 1), (2, 3)):
        nets = [bp.nets[:, c] for c in cols]
        # each half: 2 u-patches x 2 v-patches, joined back as a C0 B-spline
        pw = np.concatenate([np.concatenate([n[0], n[1][1:]], axis=0) for n in [nets]], axis=0)
        pw = np.concatenate(
            [
                np.concatenate([nets[0][0], nets[0][1][1:]], axis=0),
                np.concatenate([nets[1][0], nets[1][1][1:]], axis=0)[:, 1:],
            ],
            axis=1,
        )
        a, b = bp.v_intervals[cols[0], 0], bp.v_intervals[cols[1], 1]
        m = bp.v_intervals[cols[0], 1]
        halves.append(
            NurbsSurface.from_homogeneous(
                2, 2, [0, 0, 0, 0.5, 0.5, 1, 1, 1], [a, a, a, m, m, b, b, b], pw
            )
        )
    mesh = tessellate(halves, 0.01, method="global")
    tm = mesh.to_trimesh()
    assert tm.is_watertight and tm.euler_number == 2
    assert measure(halves, mesh).hausdorff <= mesh.stats["error_bound"]


@pytest.mark.parametrize("suffix", ["obj", "stl", "ply", "glb"])
def test_export_formats_reload_with_trimesh(tmp_path, suffix):
    mesh = tessellate(sphere(), 0.05)
    path = mesh.export(tmp_path / f"sphere.{suffix}")
    back = trimesh.load(path, force="mesh")
    assert len(back.faces) == mesh.triangles
    if suffix in ("obj", "ply", "glb"):
        assert len(back.vertices) == len(mesh.vertices)
    if suffix == "obj":
        text = path.read_text()
        assert "vn " in text and "error_bound" in text.splitlines()[0]
    with pytest.raises(ValueError, match="format"):
        mesh.export(tmp_path / "sphere.xyz")
