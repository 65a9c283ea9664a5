"""Two-sided saddles: the vertices take the whole centre of the row triangle's error
range (two_sided.SADDLE_BOOST), the meshes stay certified, within eps by dense
sampling, and closed (edge count by brute force); and the theory the boost rests on."""

from __future__ import annotations

import numpy as np
import pytest

from tessellator import STUDY_SHAPES, measure, tessellate, two_sided
from tessellator.aabb import build_aabb_tree, closest_points
from tessellator.adaptive import adaptive_rows, surface_context
from tessellator.evaluate import normals, points
from tessellator.measure import project


def _error_range(corners: np.ndarray, k: tuple[float, float], n: int = 60) -> tuple[float, float]:
    """min and max of ``q - I q`` over a triangle for ``q = (k0 x^2 + k1 y^2) / 2``, on a
    barycentric lattice (corners (3, 2)); the interpolation error of a quadratic."""
    g = np.arange(n + 1) / n
    bary = np.array([(a, b, 1 - a - b) for a in g for b in g if a + b <= 1 + 1e-12])
    p = bary @ corners

    def q(z):
        return (k[0] * z[:, 0] ** 2 + k[1] * z[:, 1] ** 2) / 2

    e = q(p) - bary @ q(corners)
    return float(e.min()), float(e.max())


def _area(c: np.ndarray) -> float:
    a, b = c[1] - c[0], c[2] - c[0]
    return abs(a[0] * b[1] - a[1] * b[0]) / 2


def test_saddle_theory_full_centre_offset_beats_rows_along_asymptotic_lines():
    """Closed forms behind SADDLE_BOOST on the symmetric saddle (x^2 - y^2) / 2 (|K| = 1):
    the equilateral row triangle with an edge along a principal direction has error range
    [-3/8, 3/16] R^2, so with the whole centre as offset it fits the band [-1, 1] with
    area 4.62 per unit error, 4.14 with 0.65 of the centre, 3.46 with none. The best
    triangle of a row along an asymptotic direction (x = y), searched over a grid of
    apexes, stays near 4.0: sheared rows along asymptotic lines buy nothing here."""
    ang = np.radians([90.0, 210.0, 330.0])
    eq = np.stack([np.cos(ang), np.sin(ang)], 1)  # circumradius 1, the edge 1-2 along x
    lo, hi = _error_range(eq, (-1.0, 1.0))  # positive curvature across the row: hi 3/8
    lo, hi = sorted((-hi, -lo)) if hi > -lo else (lo, hi)
    assert (lo, hi) == pytest.approx((-3 / 8, 3 / 16), abs=1e-3)
    half, centre = (hi - lo) / 2, (hi + lo) / 2
    for fraction, want in ((1.0, 4.619), (0.65, 4.137), (0.0, 3.464)):
        worst = half + (1 - fraction) * abs(centre)
        assert _area(eq) / worst == pytest.approx(want, abs=2e-3)
    # rows along the asymptotic line x = y: corners 0, (t, t), apex anywhere
    best = 0.0
    d = np.array([1.0, 1.0]) / np.sqrt(2)
    for ax in np.linspace(-1.5, 1.5, 61):
        for ay in np.linspace(0.05, 1.5, 30):
            c = np.array([[0, 0], d, d * 0 + [ax, ay]])
            lo, hi = _error_range(c, (1.0, -1.0), n=24)
            best = max(best, _area(c) / max((hi - lo) / 2, 1e-12))
    assert 3.8 <= best <= 4.05  # 4.0 by a finer search; < 4.619 above


def test_torus_saddle_offset_is_the_whole_row_triangle_centre():
    """On the torus's inner equator (a symmetric saddle, k = +-2) the row model's sigma is
    -+1/3 of the half-width; boosted, a 0.65-offset candidate moves the vertices there by
    eps / 3, the centre itself. The outer equator (a bowl) keeps |sigma| = 1."""
    ctx = surface_context(STUDY_SHAPES["torus"]())
    sigma = ctx.sigma
    inner = np.argmin(np.abs(ctx.u_fine - 0.5))  # u = 0.5: the inner equator
    outer = np.argmin(np.abs(ctx.u_fine - 0.0))
    assert ctx.k1[inner].max() * ctx.k2[inner].max() < 0  # a saddle there
    np.testing.assert_allclose(np.abs(sigma[inner]), two_sided.SADDLE_BOOST / 3, rtol=0.03)
    np.testing.assert_allclose(0.65 * np.abs(sigma[inner]), 1 / 3, rtol=0.03)
    np.testing.assert_allclose(np.abs(sigma[outer]), 1.0, atol=1e-9)


def _edges_used_twice(faces: np.ndarray) -> bool:
    """Brute-force closedness: every undirected edge of the welded mesh lies in exactly
    two faces, once in each direction (consistent winding)."""
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    directed = {tuple(x) for x in e.tolist()}
    if len(directed) != len(e):
        return False  # an edge used twice in the same direction
    return all((b, a) in directed for a, b in directed)


@pytest.mark.parametrize("name,eps", [("torus", 0.02), ("hourglass", 0.02), ("torus", 0.005)])
def test_saddle_meshes_within_eps_by_dense_sampling_and_closed(name, eps):
    s = STUDY_SHAPES[name]()
    mesh = tessellate(s, eps, two_sided=True)
    bound = mesh.stats["error_bound"]
    assert mesh.stats["certified"] and bound <= eps
    # surface -> mesh: a dense parameter grid, exact distances to the triangles
    (u0, u1), (v0, v1) = s.domain_u, s.domain_v
    uu, vv = np.meshgrid(np.linspace(u0, u1, 181), np.linspace(v0, v1, 181), indexing="ij")
    dense = points(s, uu.ravel(), vv.ravel())
    tree = build_aabb_tree(mesh.vertices, mesh.faces)
    d, _, _ = closest_points(tree, dense)
    assert d.max() <= bound * (1 + 1e-9)
    # mesh -> surface: random points of every triangle against the dense profile (the
    # study shapes are surfaces of revolution about z: distance in the (rho, z) plane)
    rng = np.random.default_rng(7)
    lam = rng.dirichlet(np.ones(3), (len(mesh.faces), 2))
    pts = np.einsum("tki,tij->tkj", lam, mesh.vertices[mesh.faces]).reshape(-1, 3)
    assert _distance_to_revolved_profile(s, pts).max() <= bound + 1e-6
    assert measure(s, mesh, samples=3000, grid=80).hausdorff <= bound
    assert _edges_used_twice(mesh.faces)
    # the saddle vertices really sit off the surface (offset eps sigma, |sigma| about
    # SADDLE_BOOST / 3 on a symmetric saddle; less where the local sag cap cuts it: the
    # hourglass's squeezed meridians, 0.2 eps at eps 0.02 after the coarsening), never by
    # more than the largest offset fraction
    far = np.abs(_inner_offsets(s, mesh))
    assert far.size and far.max() >= 0.15 * eps
    assert far.max() <= max(c[0] for c in two_sided.CANDIDATES) * eps * (1 + 1e-6)


def _distance_to_revolved_profile(s, pts: np.ndarray) -> np.ndarray:
    """Distance of pts (n, 3) to a surface of revolution about z, from its profile (the
    v = 0 curve) as a 6,001-point polyline in the (rho, z) half-plane (chord error
    below 1e-6 here); independent of the tessellator and of Newton projection."""
    t = np.linspace(*s.domain_u, 6001)
    prof = points(s, t, np.full_like(t, s.domain_v[0]))
    a = np.column_stack([np.hypot(prof[:, 0], prof[:, 1]), prof[:, 2]])
    q = np.column_stack([np.hypot(pts[:, 0], pts[:, 1]), pts[:, 2]])
    out = np.full(len(q), np.inf)
    for lo in range(0, len(a) - 1, 500):  # segments in chunks (memory)
        p0, p1 = a[lo : lo + 500], a[lo + 1 : lo + 501]
        seg = p1 - p0
        w = np.clip(
            np.einsum("qsj,sj->qs", q[:, None, :] - p0[None], seg) / (seg * seg).sum(1), 0, 1
        )
        d = np.linalg.norm(q[:, None, :] - p0[None] - w[..., None] * seg[None], axis=2)
        out = np.minimum(out, d.min(axis=1))
    return out


def _inner_offsets(s, mesh) -> np.ndarray:
    """Signed offsets (along the outward normal) of the vertices whose foot lies where the
    surface is a saddle with |K| > 1 (the torus's inner side, the hourglass's waist)."""
    uu, vv = np.meshgrid(np.linspace(0, 1, 81), np.linspace(0, 1, 81), indexing="ij")
    dense = points(s, uu.ravel(), vv.ravel())
    k = np.argmin(((mesh.vertices[:, None, :] - dense[None]) ** 2).sum(-1), axis=1)
    d, u, v = project(s, mesh.vertices, uu.ravel()[k], vv.ravel()[k])
    ctx = surface_context(s)
    iu = np.clip(np.searchsorted(ctx.u_fine, u), 0, len(ctx.u_fine) - 1)
    iv = np.clip(np.searchsorted(ctx.v_fine, v), 0, len(ctx.v_fine) - 1)
    saddle = ctx.k1[iu, iv] * ctx.k2[iu, iv] < -1.0
    n = normals(s, u, v)
    return np.einsum("ij,ij->i", mesh.vertices - points(s, u, v), n)[saddle]


def test_saddle_offsets_follow_the_row_model_side():
    """The torus mesh built with the 0.65 candidate alone, rows along the rings: at the
    inner equator the ring bends towards the outward normal (k_row = +2), the tube circle
    away from it (-2), so the row triangle's error ``S - I S`` ranges over
    ``[-3/8, 3/16] R^2 |k|`` (:func:`row_offset_sign`): its centre is below the chord
    plane, and the vertices move by eps / 3 *against* the normal (into the tube)."""
    s = STUDY_SHAPES["torus"]()
    eps = 0.01
    keep = two_sided.CANDIDATES
    try:
        two_sided.CANDIDATES = ((0.65, 0.0, True, False, True),)
        rm, flip = adaptive_rows(s, eps, 10**6, transposed=False, two_sided=True)
    finally:
        two_sided.CANDIDATES = keep
    uv = rm.params
    inner = np.abs(uv[:, 0] - 0.5) <= 0.02
    foot = points(s, uv[inner, 0], uv[inner, 1])
    n = normals(s, uv[inner, 0], uv[inner, 1])
    delta = np.einsum("ij,ij->i", rm.vertices[inner] - foot, n)
    np.testing.assert_allclose(delta, -eps / 3, rtol=0.05)


# --- offsets capped by the local sag (two_sided.cap_offsets_by_local_sag) ---


def _paraboloid_rows(k_x: float, k_y: float, h: float, w: float, rows: int = 5, pts: int = 9):
    """Staggered rows on z = (k_x x^2 + k_y y^2) / 2 around the origin: row r at y = r w,
    points h apart along x, odd rows shifted by h / 2; exact unit normals."""
    out, starts = [], [0]
    for r in range(rows):
        x = (np.arange(pts) - pts // 2) * h + (h / 2 if r % 2 else 0.0)
        y = np.full_like(x, (r - rows // 2) * w)
        out.append(np.column_stack([x, y, (k_x * x**2 + k_y * y**2) / 2]))
        starts.append(starts[-1] + pts)
    p = np.concatenate(out)
    n = np.column_stack([-k_x * p[:, 0], -k_y * p[:, 1], np.ones(len(p))])
    return p, n / np.linalg.norm(n, axis=1)[:, None], np.array(starts)


def _centre_by_sampling(k_x, k_y, h, w):
    """Centre of ``S - I S`` over the row triangle (-h/2, 0), (h/2, 0), (0, w) of the
    quadratic, by dense random sampling (independent of the module's lattice)."""
    rng = np.random.default_rng(5)
    lam = rng.dirichlet(np.ones(3), 200_000)
    c = np.array([[-h / 2, 0], [h / 2, 0], [0, w]])
    p = lam @ c

    def q(z):
        return (k_x * z[:, 0] ** 2 + k_y * z[:, 1] ** 2) / 2

    e = q(p) - lam @ q(c)
    return (e.min() + e.max()) / 2


def test_offset_cap_is_the_local_row_triangle_centre_on_a_bowl():
    """A bowl z = (x^2 + y^2) / 2 with rows 0.2 apart: the centre of a row triangle's error
    is about -0.0031 (below the chord plane); an initial offset of -0.65 eps with eps 0.05
    is cut to SAG_CAP_SCALE times that centre at the middle vertex; eps 0.001 (offset
    smaller than the centre) is left alone."""
    h, w = 0.2, 0.2 * np.sqrt(3) / 2
    p, n, starts = _paraboloid_rows(1.0, 1.0, h, w)
    centre = _centre_by_sampling(1.0, 1.0, h, w)
    mid = starts[2] + 4  # the middle vertex (at the apex of the bowl)
    for eps, want in ((0.05, two_sided.SAG_CAP_SCALE * centre), (0.001, -0.65 * 0.001)):
        delta = np.full(len(p), -0.65 * eps)
        two_sided.cap_offsets_by_local_sag(p, n, delta, starts, 1.0)
        assert delta[mid] == pytest.approx(want, rel=0.03)
        assert np.all(delta <= 0) and np.all(delta >= -0.65 * eps)


def test_offset_cap_zeroes_offsets_on_a_plane_and_keeps_saddle_sides():
    """Flat rows: no sag, so every offset goes to 0 (it could only add error). A saddle
    whose row-model side disagrees with the local centre keeps its offset."""
    p, n, starts = _paraboloid_rows(0.0, 0.0, 0.2, 0.17)
    delta = np.full(len(p), 0.01)
    two_sided.cap_offsets_by_local_sag(p, n, delta, starts, 1.0)
    np.testing.assert_array_equal(delta, 0.0)
    p, n, starts = _paraboloid_rows(2.0, -2.0, 0.2, 0.17)  # row curvature +2: centre < 0
    delta = np.full(len(p), 0.003)  # the other side: left alone
    two_sided.cap_offsets_by_local_sag(p, n, delta, starts, 1.0)
    np.testing.assert_array_equal(delta, 0.003)


def test_offset_cap_gives_every_pole_copy_one_offset():
    """A row of copies of one point (a pole) next to ordinary rows: whatever the cap, all
    copies keep one offset (else the welded mesh would open at the pole), and the pole,
    which sees the bowl in one direction only, is not cut to nothing."""
    p, n, starts = _paraboloid_rows(1.0, 1.0, 0.2, 0.17, rows=3)
    p[: starts[1]] = p[0]
    # normals taken just off the pole differ by about 1e-7 from copy to copy
    rng = np.random.default_rng(2)
    n[: starts[1]] = n[0] + rng.normal(0, 1e-7, (starts[1], 3))
    delta = np.full(len(p), -0.03)
    two_sided.cap_offsets_by_local_sag(p, n, delta, starts, 1.0)
    assert np.ptp(delta[: starts[1]]) == 0.0
    assert delta[0] <= -0.003


def test_hourglass_caps_get_small_offsets_and_stay_certified():
    """The hourglass's nearly flat end caps: the cap cuts their vertices' offsets far below
    the 0.65 eps the curvature sign alone would give; the mesh stays certified, within
    its bound by the meter, and closed."""
    s = STUDY_SHAPES["hourglass"]()
    eps = 0.01
    mesh = tessellate(s, eps, two_sided=True)
    assert mesh.stats["certified"] and mesh.stats["error_bound"] <= eps
    assert measure(s, mesh, samples=3000, grid=80).hausdorff <= mesh.stats["error_bound"]
    assert _edges_used_twice(mesh.faces)
    near_top = mesh.vertices[:, 2] >= 0.995  # the cap z > 0.995 (radius < ~0.45)
    r = _distance_to_revolved_profile(s, mesh.vertices[near_top])
    assert near_top.sum() >= 5 and np.median(r) <= 0.2 * eps
