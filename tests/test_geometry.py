"""NURBS evaluation, knot operations and certified derivative bounds."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from strategies import make_surface, nurbs_surfaces

from tessellator import (
    STUDY_SHAPES,
    bezier_patches,
    derivative_bounds,
    derivatives,
    elevate_degree,
    grid_derivatives,
    grid_points,
    insert_knot,
    normals,
    refine_knots,
    sphere,
    torus,
)
from tessellator.basis import basis_matrices
from tessellator.bezier import product, restrict
from tessellator.surface import NurbsSurface


def sample_params(s: NurbsSurface, n: int = 23) -> tuple[np.ndarray, np.ndarray]:
    return np.linspace(*s.domain_u, n), np.linspace(*s.domain_v, n + 4)


def test_sphere_points_lie_on_the_unit_sphere_and_normals_point_out():
    s = sphere()
    u, v = sample_params(s, 101)
    pts = grid_points(s, u, v)
    np.testing.assert_allclose(np.linalg.norm(pts, axis=-1), 1.0, atol=1e-14)
    uu, vv = np.meshgrid(u, v, indexing="ij")
    n = normals(s, uu.ravel(), vv.ravel())
    np.testing.assert_allclose(n, pts.reshape(-1, 3), atol=1e-6)  # poles included


def test_torus_points_satisfy_the_implicit_equation():
    s = torus(1.0, 0.5)
    u, v = sample_params(s, 51)
    p = grid_points(s, u, v)
    rho = np.hypot(p[..., 0], p[..., 1])
    np.testing.assert_allclose((rho - 1.0) ** 2 + p[..., 2] ** 2, 0.25, atol=1e-14)


@given(nurbs_surfaces())
def test_basis_functions_are_a_partition_of_unity(surface):
    u = np.linspace(*surface.domain_u, 37)
    b = basis_matrices(surface.knots_u, surface.degree_u, surface.shape[0], u, 2)
    np.testing.assert_allclose(np.asarray(b[0].sum(axis=1)).ravel(), 1.0, atol=1e-12)
    np.testing.assert_allclose(np.asarray(b[1].sum(axis=1)).ravel(), 0.0, atol=1e-8)
    assert np.asarray(b[0].todense()).min() >= -1e-15


@given(nurbs_surfaces())
def test_grid_and_scattered_evaluation_agree(surface):
    u, v = sample_params(surface, 11)
    grid = grid_derivatives(surface, u, v, 2)
    uu, vv = np.meshgrid(u, v, indexing="ij")
    scattered = derivatives(surface, uu.ravel(), vv.ravel(), 2)
    for key, values in grid.items():
        np.testing.assert_allclose(
            scattered[key].reshape(values.shape),
            values,
            rtol=1e-9,
            atol=1e-9 * (1 + np.abs(values).max()),
        )


@given(nurbs_surfaces(), st.floats(0.05, 0.95), st.floats(0.05, 0.95))
def test_derivatives_match_finite_differences(surface, a, b):
    (u0, u1), (v0, v1) = surface.domain_u, surface.domain_v
    # a point away from knots: derivatives are one-sided at knots of low continuity
    u = u0 + a * (u1 - u0)
    v = v0 + b * (v1 - v0)
    ku, kv = np.unique(surface.knots_u), np.unique(surface.knots_v)
    h = 1e-6 * max(u1 - u0, v1 - v0)
    if np.min(np.abs(ku - u)) < 10 * h or np.min(np.abs(kv - v)) < 10 * h:
        return
    d = derivatives(surface, np.array([u]), np.array([v]), 2)
    du = derivatives(surface, np.array([u + h, u - h]), np.array([v, v]), 1)
    dv = derivatives(surface, np.array([u, u]), np.array([v + h, v - h]), 1)
    scale = 1 + np.abs(d[(1, 0)]).max() + np.abs(d[(0, 1)]).max()
    np.testing.assert_allclose(
        d[(1, 0)][0], (du[(0, 0)][0] - du[(0, 0)][1]) / (2 * h), atol=1e-4 * scale
    )
    np.testing.assert_allclose(
        d[(0, 1)][0], (dv[(0, 0)][0] - dv[(0, 0)][1]) / (2 * h), atol=1e-4 * scale
    )
    scale2 = 1 + max(np.abs(d[k]).max() for k in ((2, 0), (1, 1), (0, 2)))
    np.testing.assert_allclose(
        d[(2, 0)][0], (du[(1, 0)][0] - du[(1, 0)][1]) / (2 * h), atol=1e-3 * scale2
    )
    np.testing.assert_allclose(
        d[(1, 1)][0], (du[(0, 1)][0] - du[(0, 1)][1]) / (2 * h), atol=1e-3 * scale2
    )
    np.testing.assert_allclose(
        d[(0, 2)][0], (dv[(0, 1)][0] - dv[(0, 1)][1]) / (2 * h), atol=1e-3 * scale2
    )


def assert_same_surface(a: NurbsSurface, b: NurbsSurface, tol: float = 1e-12) -> None:
    u, v = sample_params(a, 29)
    pa, pb = grid_points(a, u, v), grid_points(b, u, v)
    assert np.abs(pa - pb).max() <= tol * (1 + np.abs(pa).max())


@given(nurbs_surfaces(), st.floats(0, 1), st.integers(1, 3), st.sampled_from("uv"))
def test_knot_insertion_leaves_the_surface_unchanged(surface, where, times, direction):
    lo, hi = surface.domain_u if direction == "u" else surface.domain_v
    value = lo + where * (hi - lo)
    p = surface.degree_u if direction == "u" else surface.degree_v
    knots = surface.knots_u if direction == "u" else surface.knots_v
    times = min(times, p - int(np.sum(knots == value)))
    if times <= 0:
        return
    refined = insert_knot(surface, value, direction, times)
    n_before = surface.shape[0 if direction == "u" else 1]
    assert refined.shape[0 if direction == "u" else 1] == n_before + times
    assert_same_surface(surface, refined)


@given(nurbs_surfaces(), st.lists(st.floats(0, 1), min_size=1, max_size=6))
def test_knot_refinement_leaves_the_surface_unchanged(surface, where):
    lo, hi = surface.domain_v
    # lo + 1.0 * (hi - lo) can round one ulp past hi: keep the knots inside the domain
    values = [min(hi, lo + w * (hi - lo)) for w in where]
    # keep multiplicities within the degree
    q = surface.degree_v
    allowed = []
    for x in values:
        if np.sum(surface.knots_v == x) + allowed.count(x) < q:
            allowed.append(x)
    refined = refine_knots(surface, allowed, "v")
    assert_same_surface(surface, refined)


def test_knot_insertion_at_the_end_of_an_unclamped_span():
    s = make_surface(7, rational=True, clamped=False)
    hi = s.domain_u[1]
    assert_same_surface(s, insert_knot(s, hi, "u", 1))
    lo = s.domain_v[0]
    assert_same_surface(s, insert_knot(s, lo, "v", 1))


@given(nurbs_surfaces())
def test_bezier_extraction_reproduces_the_surface(surface):
    bp = bezier_patches(surface)
    p, q = bp.degree_u, bp.degree_v
    assert p == surface.degree_u and q == surface.degree_v
    rng = np.random.default_rng(0)
    for iu in range(bp.nets.shape[0]):
        for iv in range(bp.nets.shape[1]):
            (a, b), (c, d) = bp.u_intervals[iu], bp.v_intervals[iv]
            s, t = rng.random(5), rng.random(5)
            # de Casteljau-free check: restrict the patch to the point (a degenerate box)
            values = np.array(
                [
                    restrict(bp.nets[iu, iv], (si, si), (ti, ti))[0, 0]
                    for si, ti in zip(s, t, strict=True)
                ]
            )
            expected = derivatives(surface, a + s * (b - a), c + t * (d - c), 0)[(0, 0)]
            got = values[:, :3] / values[:, 3:4]
            assert np.abs(got - expected).max() <= 1e-12 * (1 + np.abs(expected).max())


@given(nurbs_surfaces(max_degree=3), st.integers(0, 2), st.integers(0, 2))
def test_degree_elevation_leaves_the_surface_unchanged(surface, du, dv):
    elevated = elevate_degree(surface, du, dv)
    assert elevated.degree_u == surface.degree_u + du
    assert elevated.degree_v == surface.degree_v + dv
    assert_same_surface(surface, elevated)


def test_bernstein_product_is_exact():
    rng = np.random.default_rng(1)
    a = rng.normal(size=(3, 2, 1))
    b = rng.normal(size=(2, 4, 3))
    ab = product(a, b)
    for s, t in ((0.3, 0.7), (0.9, 0.1)):
        va = restrict(a, (s, s), (t, t))[0, 0]
        vb = restrict(b, (s, s), (t, t))[0, 0]
        np.testing.assert_allclose(restrict(ab, (s, s), (t, t))[0, 0], va * vb, atol=1e-12)


@given(nurbs_surfaces())
def test_derivative_bounds_are_upper_bounds(surface):
    b = derivative_bounds(surface)
    bp = bezier_patches(surface)
    # sample densely inside every Bezier patch (derivatives jump across knots)
    worst = np.zeros(3)
    for a, c in bp.u_intervals:
        for e, f in bp.v_intervals:
            u = np.linspace(a, c, 15)[1:-1] if c > a else np.array([a])
            v = np.linspace(e, f, 15)[1:-1] if f > e else np.array([e])
            d = grid_derivatives(surface, u, v, 2)
            for k, key in enumerate(((2, 0), (1, 1), (0, 2))):
                worst[k] = max(worst[k], np.linalg.norm(d[key], axis=-1).max())
    bounds = np.array([b.d_uu, b.d_uv, b.d_vv])
    assert np.all(worst <= bounds * (1 + 1e-9) + 1e-12), (worst, bounds)


@pytest.mark.parametrize("name", list(STUDY_SHAPES))
def test_derivative_bounds_are_tight_on_the_study_shapes(name):
    s = STUDY_SHAPES[name]()
    b = derivative_bounds(s)
    u, v = sample_params(s, 400)
    d = grid_derivatives(s, u, v, 2)
    sup = np.array([np.linalg.norm(d[k], axis=-1).max() for k in ((2, 0), (1, 1), (0, 2))])
    bounds = np.array([b.d_uu, b.d_uv, b.d_vv])
    assert np.all(bounds >= sup * (1 - 1e-9))
    # the homogeneous nets alone would underestimate the sphere; ours is within 2 %
    assert np.all(bounds <= 1.02 * sup), (bounds, sup)
