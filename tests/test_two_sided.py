"""Two-sided meshes (vertices off the surface): certified both ways, watertight, exact normals."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from strategies import nurbs_surfaces

from tessellator import STUDY_SHAPES, TessellationError, bezier_patches, measure, tessellate
from tessellator.aabb import build_aabb_tree, closest_points
from tessellator.certify import triangle_bounds
from tessellator.evaluate import normals, points
from tessellator.freeform import FREEFORM_SHAPES
from tessellator.measure import project


def _distance_to_surface(surface, pts):
    """Independent of the tessellator: Newton projection from the nearest of dense samples."""
    (u0, u1), (v0, v1) = surface.domain_u, surface.domain_v
    uu, vv = np.meshgrid(np.linspace(u0, u1, 200), np.linspace(v0, v1, 200), indexing="ij")
    dense = points(surface, uu.ravel(), vv.ravel())
    nearest = np.argmin(((pts[:, None, :] - dense[None, :, :]) ** 2).sum(-1), axis=1)
    d, _, _ = project(surface, pts, uu.ravel()[nearest], vv.ravel()[nearest])
    return d


@pytest.mark.parametrize("name", list(STUDY_SHAPES))
@pytest.mark.parametrize("eps", [0.05, 0.01])
def test_study_shapes_two_sided_measured_within_bound_within_eps(name, eps):
    s = STUDY_SHAPES[name]()
    mesh = tessellate(s, eps, two_sided=True)
    assert mesh.stats["two_sided"] and mesh.stats["certified"]
    report = measure(s, mesh)
    bound = mesh.stats["error_bound"]
    assert report.hausdorff <= bound <= eps
    # both halves of the Hausdorff distance are measured and covered
    assert report.surface_to_mesh.max <= bound and report.mesh_to_surface.max <= bound
    # the vertices really are off the surface (else this would test the inscribed mesh)
    off = _distance_to_surface(s, mesh.vertices[:: max(1, len(mesh.vertices) // 300)])
    assert off.max() >= 0.5 * eps
    tm = mesh.to_trimesh()
    assert tm.is_watertight and tm.is_winding_consistent
    assert tm.euler_number == (0 if name == "torus" else 2)
    assert mesh.stats["degenerate_triangles"] == 0


@pytest.mark.parametrize("name", ["bicubic", "rational53", "unclamped"])
def test_free_form_patches_two_sided_within_bound(name):
    s = FREEFORM_SHAPES[name]()
    eps = 0.01 * s.scale()
    mesh = tessellate(s, eps, two_sided=True)
    report = measure(s, mesh, samples=4000)
    assert report.hausdorff <= mesh.stats["error_bound"] <= eps


def test_multi_patch_two_sided_stays_closed():
    from tessellator.knots import split_surface

    halves = list(split_surface(STUDY_SHAPES["sphere"](), 0.5, "v"))
    mesh = tessellate(halves, 0.02, two_sided=True)
    tm = mesh.to_trimesh()
    assert tm.is_watertight and tm.euler_number == 2
    assert measure(halves, mesh).hausdorff <= mesh.stats["error_bound"] <= 0.02


@settings(max_examples=8)
@given(surface=nurbs_surfaces())
def test_two_sided_random_surfaces_measured_within_bound(surface):
    eps = 0.02 * surface.scale()
    try:
        mesh = tessellate(surface, eps, two_sided=True, max_triangles=60_000)
    except TessellationError:
        return  # over the budget: nothing to check (the one-sided test covers the budget)
    report = measure(surface, mesh, samples=2000, grid=60)
    assert report.hausdorff <= mesh.stats["error_bound"] * (1 + 1e-9) + 1e-12 * surface.scale()


def test_normals_are_the_exact_surface_normals_at_the_foot_points():
    s = STUDY_SHAPES["torus"]()
    mesh = tessellate(s, 0.02, two_sided=True)
    # every vertex lies on the normal line of its foot point: (V - S(x)) parallel to n(x)
    d, u, v = project(s, mesh.vertices, *_seeds(s, mesh.vertices))
    foot = points(s, u, v)
    n = normals(s, u, v)
    offset = mesh.vertices - foot
    tangential = offset - np.einsum("ij,ij->i", offset, n)[:, None] * n
    assert np.abs(tangential).max() <= 1e-6
    # the mesh normal is that exact normal
    assert np.abs(np.einsum("ij,ij->i", mesh.normals, n)).min() >= 1 - 1e-6


def _seeds(s, pts):
    (u0, u1), (v0, v1) = s.domain_u, s.domain_v
    uu, vv = np.meshgrid(np.linspace(u0, u1, 160), np.linspace(v0, v1, 160), indexing="ij")
    dense = points(s, uu.ravel(), vv.ravel())
    k = np.argmin(((pts[:, None, :] - dense[None, :, :]) ** 2).sum(-1), axis=1)
    return uu.ravel()[k], vv.ravel()[k]


@given(surface=nurbs_surfaces(), seed=st.integers(0, 2**31))
@settings(max_examples=6)
def test_bound_covers_both_directions_for_off_surface_corners(surface, seed):
    """The per-triangle theorem with arbitrary corners (not on S), with the centroid
    bubble and the sub-triangle split: surface -> flat triangle and back."""
    rng = np.random.default_rng(seed)
    bp = bezier_patches(surface)
    n = 5
    iu = rng.integers(0, bp.nets.shape[0], n)
    iv = rng.integers(0, bp.nets.shape[1], n)
    lo = np.stack([bp.u_intervals[iu, 0], bp.v_intervals[iv, 0]], 1)
    hi = np.stack([bp.u_intervals[iu, 1], bp.v_intervals[iv, 1]], 1)
    size = rng.uniform(0.05, 0.5, (n, 1))
    corner = lo + rng.random((n, 2)) * (hi - lo) * (1 - size)
    params = corner[:, None, :] + rng.random((n, 3, 2)) * size[:, :, None] * (hi - lo)[:, None, :]
    on = points(surface, params[..., 0].ravel(), params[..., 1].ravel()).reshape(-1, 3, 3)
    scale = np.linalg.norm(np.ptp(on, axis=1), axis=1)[:, None, None]
    corners = on + rng.normal(0, 0.05, on.shape) * scale  # vertices off the surface
    for kw in ({"bubble": True}, {"bubble": True, "split_above": 0.0}, {"split_above": 0.0}):
        bounds = triangle_bounds(bp, iu, iv, params, corners, **kw)
        for k in range(n):
            if not np.isfinite(bounds[k]):
                continue
            lam = rng.dirichlet(np.ones(3), 400)
            x = lam @ params[k]
            tree = build_aabb_tree(corners[k], np.array([[0, 1, 2]]))
            d, _, _ = closest_points(tree, points(surface, x[:, 0], x[:, 1]))
            assert d.max() <= bounds[k] * (1 + 1e-9) + 1e-12
            dense = points(surface, *(rng.dirichlet(np.ones(3), 4000) @ params[k]).T)
            spacing = np.linalg.norm(np.ptp(on[k], axis=0)) / 25
            flat = rng.dirichlet(np.ones(3), 300) @ corners[k]
            gap = np.linalg.norm(flat[:, None, :] - dense[None, :, :], axis=2).min(axis=1)
            assert gap.max() <= bounds[k] + spacing


def test_two_sided_is_refused_for_grid_methods():
    with pytest.raises(TessellationError, match="two_sided"):
        tessellate(STUDY_SHAPES["sphere"](), 0.05, method="global", two_sided=True)
