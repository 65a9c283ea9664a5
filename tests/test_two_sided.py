"""Two-sided meshes (vertices off the surface): certified both ways, watertight, exact normals."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from strategies import nurbs_surfaces

from tessellator import STUDY_SHAPES, TessellationError, bezier_patches, measure, tessellate
from tessellator.aabb import build_aabb_tree, closest_points
from tessellator.adaptive import adaptive_rows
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
    # the vertices really are off the surface (else this would test the inscribed mesh);
    # the local sag cap keeps each offset within 1.25x its row triangle's error centre
    # (the hourglass's largest at eps 0.05: 0.49 eps)
    off = _distance_to_surface(s, mesh.vertices[:: max(1, len(mesh.vertices) // 300)])
    assert off.max() >= 0.4 * eps
    tm = mesh.to_trimesh()
    assert tm.is_watertight and tm.is_winding_consistent
    assert tm.euler_number == (0 if name == "torus" else 2)
    assert mesh.stats["degenerate_triangles"] == 0
    # no slivers (a candidate with one is kept only if every candidate has one)
    assert mesh.stats["min_angle_deg"] >= 5.0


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


def test_normals_are_the_exact_surface_normals_at_the_vertex_parameters():
    """Each vertex's normal is the exact normal of the surface point S(x) it was moved from
    (its parameters x: the point the certificate pairs it with). The in-plane shift
    (two_sided.in_plane_shift) takes the vertex off that point's normal line, so against
    the normal at its closest surface point S(x') the angle is at most
    ``kappa_max |S(x) - S(x')| <= kappa_max 2 |V - S(x)| <= 2 kappa_max eps`` (as
    ``|S(x') - V| <= |S(x) - V| <= eps``); kappa_max = 2 on the torus (tube radius 0.5)."""
    eps = 0.02
    s = STUDY_SHAPES["torus"]()
    mesh = tessellate(s, eps, two_sided=True)
    rm, _ = adaptive_rows(STUDY_SHAPES["torus"](), eps, 10**6, two_sided=True)
    index = {tuple(p): i for i, p in enumerate(rm.vertices)}
    k = np.array([index[tuple(p)] for p in mesh.vertices])  # the same vertex, by position
    exact = normals(s, rm.params[k, 0], rm.params[k, 1])
    assert np.abs(np.einsum("ij,ij->i", mesh.normals, exact)).min() >= 1 - 1e-12
    d, u, v = project(s, mesh.vertices, *_seeds(s, mesh.vertices))
    foot = normals(s, u, v)
    angle = np.arccos(np.clip(np.abs(np.einsum("ij,ij->i", mesh.normals, foot)), 0, 1))
    assert angle.max() <= 2 * 2.0 * eps
    assert angle.max() >= 1e-3  # the vertices really left their normal lines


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


# --- the count goal, staggered rows, poles, and a broken claim caught by the meter ---

from tessellator import two_sided  # noqa: E402
from tessellator.mesh import Mesh, triangle_quality  # noqa: E402


def _sphere_lower_bound(eps: float) -> float:
    """4 pi / Omega_eq(theta), the inscribed-mesh bound, recomputed here from its
    definition (L'Huilier's theorem for the equilateral spherical triangle of
    circumradius theta, sin theta = sqrt(2 eps - eps^2)), not imported from the bench."""
    theta = np.arcsin(np.sqrt(2 * eps - eps * eps))
    # side a of the equilateral spherical triangle with circumradius theta:
    # tan(theta) = tan(a / 2) / cos(30 deg)... via the chord: sin(a/2) = sin(theta) cos(30 deg)
    a = 2 * np.arcsin(np.sin(theta) * np.cos(np.pi / 6))
    s = 1.5 * a
    t = np.tan(s / 2) * np.tan((s - a) / 2) ** 3
    omega = 4 * np.arctan(np.sqrt(t))
    return 4 * np.pi / omega


def test_lower_bound_helper_matches_the_asymptotic_constant():
    # N ~ 8 pi / (3 sqrt 3) / eps for small eps (research note §4.2); 93.1 at 0.05
    assert _sphere_lower_bound(1e-5) * 1e-5 == pytest.approx(8 * np.pi / (3 * np.sqrt(3)), 1e-3)
    assert _sphere_lower_bound(0.05) == pytest.approx(93.1, abs=0.1)


@pytest.mark.parametrize("eps", [0.05, 0.02, 0.01, 0.005, 0.002])
def test_two_sided_sphere_within_1_5_times_the_inscribed_lower_bound(eps):
    """Issue 15's count goal: a two-sided unit sphere uses at most 1.5x the fewest
    triangles any *inscribed* mesh within eps can have, and the meter agrees it is
    within its bound (so the saving is not bought with error)."""
    s = STUDY_SHAPES["sphere"]()
    mesh = tessellate(s, eps, two_sided=True)
    assert mesh.triangles <= 1.5 * _sphere_lower_bound(eps)
    report = measure(s, mesh, samples=3000, grid=80)
    assert report.hausdorff <= mesh.stats["error_bound"] <= eps
    tm = mesh.to_trimesh()
    assert tm.is_watertight and tm.euler_number == 2
    assert mesh.stats["degenerate_triangles"] == 0


@pytest.mark.parametrize("name", ["sphere", "torus", "bullet", "hourglass"])
def test_two_sided_is_below_one_sided_on_the_study_shapes_at_fine_eps(name):
    """Issue 15's goal at eps 0.005: the two-sided mesh has >= 35 % fewer triangles than
    the one-sided adaptive one (measured -37.1 % torus, -37.7 % hourglass, -55 % sphere,
    -73 % bullet)."""
    s = STUDY_SHAPES[name]()
    one = tessellate(s, 0.005).triangles
    two = tessellate(STUDY_SHAPES[name](), 0.005, two_sided=True).triangles
    assert two <= 0.65 * one


def test_stagger_rows_shifts_odd_interior_rows_by_half_a_step():
    breaks = np.array([0.0, 0.5, 1.0])
    row = np.array([0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 1.0])  # 5 steps, then a single step
    rows = [row.copy() for _ in range(5)]
    collapsed = np.array([False, False, False, True, False])
    two_sided.stagger_rows(rows, breaks, collapsed)
    for i in (0, 2, 4):  # even and boundary rows unchanged
        np.testing.assert_array_equal(rows[i], row)
    np.testing.assert_array_equal(rows[3], row)  # a pole is left alone
    # row 1: midpoints in the 5-step interval, its ends kept, the single step kept
    np.testing.assert_allclose(rows[1], [0.0, 0.05, 0.15, 0.25, 0.35, 0.45, 0.5, 1.0])
    assert set(breaks) <= set(rows[1])


def test_pole_copies_share_one_offset_in_both_row_directions():
    """Rows running into the pole (meridians) and rows around it (rings) both give every
    copy of a pole one position: the welded mesh is closed in either direction."""
    from tessellator.adaptive import adaptive_rows

    for transposed in (False, True):
        s = STUDY_SHAPES["sphere"]()
        rm, _ = adaptive_rows(s, 0.01, 10**6, transposed=transposed, two_sided=True)
        top = rm.vertices[rm.params[:, 0] == 0.0]  # u = 0: the north pole, every copy
        assert len(top) >= 1 and np.ptp(top, axis=0).max() == 0.0
        assert top[0, 2] >= 1.0 + 0.4 * 0.01  # moved outwards, off the surface


def test_sliver_detector():
    v = np.array([[0, 0, 0], [1, 0, 0], [0.5, 0.04, 0], [0.5, 0.5, 0], [0, 0, 0.0]])
    assert two_sided.has_poor_triangles(v, np.array([[0, 1, 2]]))  # about 4.6 degrees
    assert not two_sided.has_poor_triangles(v, np.array([[0, 1, 3]]))
    assert not two_sided.has_poor_triangles(v, np.array([[0, 4, 1]]))  # pole copies


def test_flat_triangle_detector():
    v = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [0, 1, 0], [0, 0, 0.0]])
    assert two_sided.has_flat_triangles(v, np.array([[0, 1, 2]]))  # collinear
    assert not two_sided.has_flat_triangles(v, np.array([[0, 1, 3]]))
    assert not two_sided.has_flat_triangles(v, np.array([[0, 4, 1]]))  # two copies of a point


def test_doubling_the_offsets_without_a_new_proof_is_caught_by_the_meter():
    """The broken claim on purpose: the certified mesh with every vertex moved twice as
    far off the surface (no new proof) is no longer within eps, and the independent
    meter says so. The certified one is within its bound."""
    s = STUDY_SHAPES["sphere"]()
    eps = 0.01
    mesh = tessellate(s, eps, two_sided=True)
    d, u, v = project(s, mesh.vertices, *_seeds(s, mesh.vertices))
    foot = points(s, u, v)
    assert np.abs(np.linalg.norm(mesh.vertices - foot, axis=1)).max() >= 0.5 * eps
    moved = Mesh(2 * mesh.vertices - foot, mesh.faces, mesh.normals, dict(mesh.stats))
    assert measure(s, mesh, samples=3000).hausdorff <= mesh.stats["error_bound"] <= eps
    assert measure(s, moved, samples=3000).hausdorff > eps
    assert triangle_quality(moved.vertices, moved.faces)["degenerate_triangles"] == 0


def test_geodesic_curvature_of_the_sphere_parameter_lines_closed_form():
    """Latitude circles at polar angle theta: kappa_g = cot(theta) (unit sphere);
    meridians are great circles: 0. Checked on a grid independent of the tessellator."""
    theta = np.linspace(0.2, np.pi - 0.2, 41)
    phi = np.linspace(0, 2 * np.pi, 721)
    t, p = np.meshgrid(theta, phi, indexing="ij")
    pts = np.stack([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)], -1)
    rings = two_sided.geodesic_curvatures(pts, phi, np.array([0.0, 2 * np.pi]))
    # interior lines (the normal at the first and last line comes from one-sided
    # differences: 1 % there, a placement estimate only)
    kg = np.abs(1 / np.tan(theta))[1:-1, None]
    assert np.abs(rings[1:-1, 1:-1] - kg).max() <= 1e-3 * kg.max()
    ends = np.abs(1 / np.tan(theta[[0, -1]]))[:, None]
    assert np.abs(rings[[0, -1], 1:-1] / ends - 1).max() <= 0.02
    meridians = two_sided.geodesic_curvatures(pts.transpose(1, 0, 2), theta, theta[[0, -1]])
    # 0 up to the grid normal's discretisation (the normal curvature is 1: < 1 % leaks)
    assert np.abs(meridians).max() <= 0.01


def test_row_offset_sign_centres_the_interpolation_error_of_a_row_triangle():
    """Closed forms: a bowl or a cylinder (one-signed error) -> -+1 (move the vertices the
    whole way), a symmetric saddle with its positive curvature along the row -> error in
    [-3/8, 3/16] -> centre / half-width = -1/3; against a dense random sample of the
    triangle for a skewed saddle."""
    big = 1e9  # stretch -> infinity: no metric floor, A and B are +-1 or 0
    k_row = np.array([1.0, -1.0, 1.0, 0.0, 1.0, -1.0])
    k_across = np.array([1.0, -1.0, 0.0, 1.0, -1.0, 1.0])
    sigma = two_sided.row_offset_sign(k_row, k_across, np.ones(6), big)
    np.testing.assert_allclose(sigma, [-1, 1, -1, -1, -1 / 3, 1 / 3], atol=1e-9)
    # skewed saddle with the metric floor, brute force
    rng = np.random.default_rng(3)
    lam = rng.dirichlet(np.ones(3), 200_000)
    ang = np.radians([90.0, 210.0, 330.0])
    corners = np.stack([np.cos(ang), np.sin(ang)], 1)
    p = lam @ corners
    kr, ka, kmax, stretch = 2.0, -0.7, 2.0, 3.0
    a = kr / (abs(kr) + kmax / stretch**2)
    b = ka / (abs(ka) + kmax / stretch**2)
    f = lambda q: (a * q[..., 0] ** 2 + b * q[..., 1] ** 2) / 2  # noqa: E731
    err = f(p) - lam @ f(corners)
    want = (err.min() + err.max()) / (err.max() - err.min())
    got = two_sided.row_offset_sign(np.array(kr), np.array(ka), np.array(kmax), stretch)
    assert abs(float(got) - want) <= 0.01


def test_twist_of_polar_coordinates_closed_form():
    """The plane in polar coordinates S(u, v) = v (cos u, sin u, 0): S_uv = (-sin u, cos u, 0),
    tangential, of length 1 everywhere, also at the pole v = 0 where the normal is
    undefined; the row limit then follows dv <= 8 share eps / (|S_uv| du)."""
    from types import SimpleNamespace

    u = np.linspace(0, 2 * np.pi, 65)
    v = np.linspace(0, 1, 33)
    uu, vv = np.meshgrid(u, v, indexing="ij")
    pts = np.stack([vv * np.cos(uu), vv * np.sin(uu), np.zeros_like(uu)], -1)
    ctx = SimpleNamespace(pts=pts, u_fine=u, v_fine=v)
    m = two_sided.twist(ctx)
    np.testing.assert_allclose(m, np.ones_like(m), rtol=2e-3)
    lines = np.array([0.0, 0.1, 0.3])
    k = np.array([0, 1, 4])
    t = np.zeros((3, 1))
    dens = two_sided.limit_by_twist(np.zeros((3, 33)), lines, k, t, ctx, 0.01, 0.5)
    np.testing.assert_allclose(dens[:, 5], np.array([0.1, 0.2, 0.2]) / (8 * 0.5 * 0.01), rtol=2e-3)


def test_thinned_and_even_rows_keep_the_breaks_and_drop_one_step_per_interval():
    breaks = np.array([0.0, 0.5, 1.0])
    row = np.array([0.0, 0.1, 0.3, 0.5, 0.75, 1.0])  # 3 steps, then 2 steps
    thin = two_sided._thinned(row, breaks)
    # 3 -> 2 steps: the old points' index resampled at 1.5 (between 0.1 and 0.3); 2 -> 1
    np.testing.assert_allclose(thin, [0.0, 0.2, 0.5, 1.0])
    assert two_sided._thinned(np.array([0.0, 0.5, 1.0]), breaks) is None  # nothing to drop
    np.testing.assert_allclose(
        two_sided._even_row(breaks, 2, shifted=False), [0, 0.25, 0.5, 0.75, 1.0]
    )
    np.testing.assert_allclose(
        two_sided._even_row(breaks, 2, shifted=True), [0, 0.125, 0.375, 0.5, 0.625, 0.875, 1.0]
    )


def test_coarsening_meets_the_goal_on_the_bullet_at_coarse_eps(monkeypatch):
    """Issue 15's goal on the row it missed by most (bullet, eps 0.05: no gain before):
    the coarsened two-sided mesh has >= 35 % fewer triangles than the one-sided adaptive
    one, stays certified, the meter agrees, and it is closed; without the coarsening the
    candidates alone give no gain there."""
    eps = 0.05
    one = tessellate(STUDY_SHAPES["bullet"](), eps).triangles
    s = STUDY_SHAPES["bullet"]()
    mesh = tessellate(s, eps, two_sided=True)
    assert mesh.triangles <= 0.65 * one
    assert mesh.stats["certified"]
    assert measure(s, mesh, samples=4000, grid=100).hausdorff <= mesh.stats["error_bound"] <= eps
    tm = mesh.to_trimesh()
    assert tm.is_watertight and tm.is_winding_consistent and tm.euler_number == 2
    assert mesh.stats["min_angle_deg"] >= two_sided.MIN_ANGLE_DEG
    monkeypatch.setattr(two_sided, "COARSEN", False)
    assert tessellate(STUDY_SHAPES["bullet"](), eps, two_sided=True).triangles > 0.65 * one


def test_welded_triangle_count_drops_the_pole_copies_like_trimesh():
    """Meridian rows zip two copies of a pole into a triangle at both ends of every strip;
    the count the candidates compare is the one after the weld (trimesh: merge vertices,
    drop degenerate faces)."""
    import trimesh

    from tessellator.adaptive import adaptive_rows

    rm, _ = adaptive_rows(STUDY_SHAPES["sphere"](), 0.02, 10**6, transposed=True, two_sided=True)
    tm = trimesh.Trimesh(rm.vertices, rm.faces, process=True)
    tm.update_faces(tm.nondegenerate_faces())
    count = two_sided.welded_triangles(rm.vertices, rm.faces)
    assert count == len(tm.faces) < len(rm.faces)


def test_column_thinning_keeps_poles_forced_rows_and_seam_copies():
    """One step fewer in one knot interval of every row: a pole row and a row carrying
    another patch's points stay as they are, identical rows (a closed seam) stay identical,
    and the other intervals are untouched."""
    from types import SimpleNamespace

    breaks = np.array([0.0, 0.5, 1.0])
    row = np.array([0.0, 0.1, 0.3, 0.5, 0.6, 0.8, 1.0])
    rows = [breaks.copy(), row.copy(), row.copy(), row.copy()]
    collapsed = np.array([True, False, False, False])
    builder = SimpleNamespace(v_breaks=breaks, forced={"u1": np.array([0.6])})
    out = two_sided._thinned_column(builder, rows, collapsed, 0)
    np.testing.assert_array_equal(out[0], breaks)  # the pole
    np.testing.assert_array_equal(out[3], row)  # forced points on the last row
    np.testing.assert_array_equal(out[1], out[2])
    np.testing.assert_allclose(out[1], [0.0, 0.2, 0.5, 0.6, 0.8, 1.0])
    assert two_sided._thinned_column(builder, [breaks, breaks], collapsed[:2], 1) is None
