"""Certified adaptive tessellation: proofs hold, meshes are closed, crack-free and well shaped."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from strategies import nurbs_surfaces

from tessellator import STUDY_SHAPES, bezier_patches, measure, sphere, tessellate, torus
from tessellator.certify import fan_bounds, triangle_bounds
from tessellator.evaluate import points
from tessellator.knots import split_surface
from tessellator.surface import NurbsSurface


def tessellate_adaptive(surface, eps, **kw):
    return tessellate(surface, eps, method="adaptive", **kw)


def _random_triangles(rng, bp, n):
    iu = rng.integers(0, bp.nets.shape[0], n)
    iv = rng.integers(0, bp.nets.shape[1], n)
    lo = np.stack([bp.u_intervals[iu, 0], bp.v_intervals[iv, 0]], 1)
    hi = np.stack([bp.u_intervals[iu, 1], bp.v_intervals[iv, 1]], 1)
    size = rng.uniform(0.05, 0.6, (n, 1))
    corner = lo + rng.random((n, 2)) * (hi - lo) * (1 - size)
    params = corner[:, None, :] + rng.random((n, 3, 2)) * size[:, :, None] * (hi - lo)[:, None, :]
    return iu, iv, params


@given(nurbs_surfaces(), st.integers(0, 2**31))
@settings(max_examples=15)
def test_triangle_bound_covers_both_directions(surface, seed):
    """Every surface point over T lies within the bound of the flat triangle, and back."""
    rng = np.random.default_rng(seed)
    bp = bezier_patches(surface)
    iu, iv, params = _random_triangles(rng, bp, 6)
    corners = points(surface, params[..., 0].ravel(), params[..., 1].ravel()).reshape(-1, 3, 3)
    for reparam in (True, False):
        bounds = triangle_bounds(bp, iu, iv, params, corners, reparam)
        for k in range(len(bounds)):
            lam = rng.dirichlet(np.ones(3), 400)
            x = lam @ params[k]
            on_surface = points(surface, x[:, 0], x[:, 1])
            flat = lam @ corners[k]
            # surface -> flat triangle: distance to the triangle <= distance to its plane
            # projection only if inside; use the exact point-triangle distance
            from tessellator.aabb import build_aabb_tree, closest_points

            tree = build_aabb_tree(corners[k], np.array([[0, 1, 2]]))
            d, _, _ = closest_points(tree, on_surface)
            assert d.max() <= bounds[k] * (1 + 1e-9) + 1e-12
            # flat triangle -> surface: some sampled surface point is within bound + spacing
            dense = points(surface, *(rng.dirichlet(np.ones(3), 4000) @ params[k]).T)
            spacing = np.linalg.norm(np.ptp(corners[k], axis=0)) / 25
            gap = np.linalg.norm(flat[:, None, :] - dense[None, :, :], axis=2).min(axis=1)
            assert gap.max() <= bounds[k] + spacing


def test_fan_bound_covers_the_pole_cell():
    s = sphere()
    bp = bezier_patches(s)
    # the cell next to the north pole: u in [0, 0.05], v in [0.1, 0.2]
    cells = np.array([[[0.0, 0.05], [0.1, 0.2]]])
    pole = points(s, np.array([0.0]), np.array([0.1]))
    rim = points(s, np.array([0.05, 0.05]), np.array([0.1, 0.2]))[None]
    bound = fan_bounds(bp, np.array([0]), np.array([0]), cells, pole, rim, np.array([True]))[0]
    rng = np.random.default_rng(3)
    uv = rng.random((2000, 2)) * [0.05, 0.1] + [0.0, 0.1]
    from tessellator.aabb import build_aabb_tree, closest_points

    tri = np.concatenate([pole, rim[0]])
    d, _, _ = closest_points(build_aabb_tree(tri, np.array([[0, 1, 2]])), points(s, *uv.T))
    assert d.max() <= bound <= 2 * d.max()  # valid, and not loose by more than 2x


@pytest.mark.parametrize("name", list(STUDY_SHAPES))
@pytest.mark.parametrize("eps", [0.05, 0.01])
def test_study_shapes_closed_certified_tight_and_cheaper(name, eps):
    s = STUDY_SHAPES[name]()
    mesh = tessellate_adaptive(s, eps)
    tm = mesh.to_trimesh()
    assert tm.is_watertight and tm.is_winding_consistent
    assert tm.euler_number == (0 if name == "torus" else 2)
    assert tm.volume > 0
    assert mesh.stats["degenerate_triangles"] == 0
    report = measure(s, mesh)
    assert report.hausdorff <= mesh.stats["error_bound"] <= eps
    assert report.hausdorff >= 0.5 * eps  # the budget is used
    assert mesh.triangles < tessellate(s, eps, method="global").triangles
    face_n = tm.face_normals
    assert np.all(np.einsum("ij,ij->i", face_n, mesh.normals[mesh.faces].mean(axis=1)) > 0)


def _min_angles(v, f):
    tri = v[f]
    out = np.full(len(f), 180.0)
    for k in range(3):
        a = tri[:, (k + 1) % 3] - tri[:, k]
        b = tri[:, (k + 2) % 3] - tri[:, k]
        cos = np.einsum("ij,ij->i", a, b) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1))
        out = np.minimum(out, np.degrees(np.arccos(np.clip(cos, -1, 1))))
    return out


@pytest.mark.parametrize("name", list(STUDY_SHAPES))
def test_no_slivers_except_at_pole_fans(name):
    mesh = tessellate_adaptive(STUDY_SHAPES[name](), 0.005)
    v, f = mesh.vertices, mesh.faces
    pole = np.hypot(v[:, 0], v[:, 1]) < 1e-9  # the revolved shapes' poles lie on the z axis
    fan = pole[f].any(axis=1)
    assert _min_angles(v, f[~fan]).min() >= 5.0


def split_sphere_halves() -> list[NurbsSurface]:
    """The unit sphere as two patches meeting along two meridians (v = 0.5 and v = 0/1)."""
    return list(split_surface(sphere(), 0.5, "v"))


@pytest.mark.parametrize("eps", [0.05, 0.01])
def test_multi_patch_objects_are_crack_free(eps):
    halves = split_sphere_halves()
    mesh = tessellate_adaptive(halves, eps)
    tm = mesh.to_trimesh()
    # shared boundary vertices coincide (welded): closed, manifold, sphere topology
    assert tm.is_watertight and tm.euler_number == 2
    assert measure(halves, mesh).hausdorff <= mesh.stats["error_bound"] <= eps


def test_quartered_torus_is_crack_free():
    parts = []
    for half in split_surface(torus(), 0.5, "u"):
        parts += list(split_surface(half, 0.5, "v"))
    mesh = tessellate_adaptive(parts, 0.02)
    tm = mesh.to_trimesh()
    assert tm.is_watertight and tm.euler_number == 0
    assert measure(parts, mesh).hausdorff <= mesh.stats["error_bound"] <= 0.02


def test_split_surface_reproduces_both_halves():
    s = torus()
    a, b = split_surface(s, 0.3, "u")
    v = np.linspace(0, 1, 17)
    for part, (lo, hi) in ((a, (0, 0.3)), (b, (0.3, 1))):
        u = np.linspace(lo, hi, 13)
        uu, vv = np.meshgrid(u, v, indexing="ij")
        np.testing.assert_allclose(
            points(part, uu.ravel(), vv.ravel()), points(s, uu.ravel(), vv.ravel()), atol=1e-12
        )
