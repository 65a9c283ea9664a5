"""Two-sided meshes: vertices shifted within the tangent plane (two_sided.in_plane_shift)."""

from __future__ import annotations

import numpy as np

from tessellator import STUDY_SHAPES, adaptive, measure, tessellate, two_sided
from tessellator.bezier_eval import patch_normals, patch_points
from tessellator.evaluate import normals, points
from tessellator.shapes import revolve


def _flat_annulus():
    """The plane z = 0 between radii 0.2 and 1, revolved (rings of geodesic curvature 1/r)."""
    profile = np.array([[1.0, 0.0], [0.2, 0.0]])
    return revolve(profile, np.ones(2), np.array([0.0, 0.0, 1.0, 1.0]), 1, "annulus")


def _rows_on(surface, u_lines, steps):
    ctx = adaptive.surface_context(surface)
    builder = adaptive._RowBuilder(ctx, 0.01, min(adaptive.FILL_FACTORS), {}, two_sided=True)
    rows = [two_sided._even_row(ctx.v_breaks, steps, shifted=False) for _ in u_lines]
    offsets = np.concatenate([[0], np.cumsum([len(r) for r in rows])])
    uv = np.column_stack([np.repeat(u_lines, [len(r) for r in rows]), np.concatenate(rows)])
    s = surface
    return builder, uv, patch_points(ctx.patches, uv), offsets, (s.domain_u, s.domain_v)


def test_in_plane_shift_halves_the_ring_bulge_on_a_flat_disk():
    """On a plane every ring edge's error is in-plane: its arc bulges out of the chord by
    ``r (1 - cos(dphi / 2))`` (closed form). Each vertex moves radially outwards, within the
    plane, by about half of that; the arc then leaves the shifted chord by little more than
    half the bulge (sampled), where it left the unshifted one by the whole bulge."""
    s = _flat_annulus()
    u_lines = np.array([0.25, 0.6])
    builder, uv, pts, offsets, (du, dv) = _rows_on(s, u_lines, 3)
    n = patch_normals(builder.patches, uv, du, dv)
    shift = two_sided.in_plane_shift(builder, uv, pts, n, offsets, np.zeros(len(u_lines), bool))
    assert np.abs(shift[:, 2]).max() <= 1e-15  # within the plane
    radius = np.hypot(pts[:, 0], pts[:, 1])
    outwards = np.einsum("ij,ij->i", shift[:, :2], pts[:, :2]) / radius
    # radial up to the tiny sideways part two unequal edges leave
    np.testing.assert_allclose(outwards, np.linalg.norm(shift, axis=1), rtol=1e-3)
    angle = np.arctan2(pts[:, 1], pts[:, 0])
    for r in range(len(u_lines)):
        sl = slice(offsets[r], offsets[r + 1])
        steps = np.abs(np.diff(np.unwrap(angle[sl])))
        # the mean bulge of a vertex's two edges, from the closed form
        bulge = radius[sl][0] * (1 - np.cos(steps / 2))
        left, right = np.concatenate([[bulge[-1]], bulge]), np.concatenate([bulge, [bulge[0]]])
        want = 0.5 * 0.5 * (left + right)
        # the estimate takes the surface at the edge's parameter midpoint, which on the
        # rational circle lies a little off the arc's midpoint (3.6 % less here)
        np.testing.assert_allclose(outwards[sl], want, rtol=0.05)
    # one ring edge, sampled: the arc against the chord of the moved vertices
    i = offsets[0] + 1
    v = np.linspace(uv[i, 1], uv[i + 1, 1], 201)
    arc = points(s, np.full_like(v, u_lines[0]), v)[:, :2]

    def worst(a, b):
        t = np.clip(((arc - a) @ (b - a)) / ((b - a) @ (b - a)), 0, 1)
        return np.linalg.norm(arc - (a + t[:, None] * (b - a)), axis=1).max()

    plain = worst(pts[i, :2], pts[i + 1, :2])
    moved = worst(pts[i, :2] + shift[i, :2], pts[i + 1, :2] + shift[i + 1, :2])
    assert abs(plain - _bulge_of(pts, i)) <= 0.01 * plain
    assert moved <= 0.6 * plain  # 0.56 here: the shift is 3.6 % short of half the bulge
    assert np.linalg.norm(shift[i]) <= 0.52 * plain


def _bulge_of(pts, i):
    """The closed-form bulge of the ring edge (i, i + 1) of a flat ring about the z axis."""
    r = np.hypot(*pts[i, :2])
    dphi = abs(np.arctan2(pts[i + 1, 1], pts[i + 1, 0]) - np.arctan2(pts[i, 1], pts[i, 0]))
    return r * (1 - np.cos(dphi / 2))


def _tangential(surface, rm):
    """(n,) length of the part of ``vertex - S(params)`` within the tangent plane."""
    d = rm.vertices - points(surface, rm.params[:, 0], rm.params[:, 1])
    nrm = normals(surface, rm.params[:, 0], rm.params[:, 1])
    return np.linalg.norm(d - np.einsum("ij,ij->i", d, nrm)[:, None] * nrm, axis=1)


def _edge_counts(vertices, faces):
    """Undirected edge use counts after welding coincident vertices (watertight: all 2)."""
    _, ids = np.unique(vertices, axis=0, return_inverse=True)
    f = ids.ravel()[faces]
    f = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 2] != f[:, 0])]
    e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    return np.unique(e, axis=0, return_counts=True)[1]


def test_torus_at_eps_0_02_meets_the_goal_with_shifted_vertices():
    """Issue 15's goal on the torus at eps 0.02 (missed before: 512 / 720): >= 35 % fewer
    triangles than the one-sided adaptive mesh of the same run, certified, the meter within
    the bound, closed across both seams (every edge used twice after the weld), and the
    vertices really shifted within the tangent plane (up to 0.2 eps and more)."""
    eps = 0.02
    one = tessellate(STUDY_SHAPES["torus"](), eps).triangles
    s = STUDY_SHAPES["torus"]()
    mesh = tessellate(s, eps, two_sided=True)
    assert mesh.triangles <= 0.65 * one
    assert mesh.stats["certified"]
    assert measure(s, mesh, samples=4000, grid=100).hausdorff <= mesh.stats["error_bound"] <= eps
    counts = _edge_counts(mesh.vertices, mesh.faces)
    assert np.all(counts == 2)
    rm, _ = adaptive.adaptive_rows(STUDY_SHAPES["torus"](), eps, 10**6, two_sided=True)
    assert _tangential(s, rm).max() >= 0.2 * eps
    assert np.all(_edge_counts(rm.vertices, rm.faces) == 2)


def test_poles_and_creases_get_no_in_plane_shift():
    """The bullet's side-to-base joint is a crease (the normal jumps; the nose-to-side joint
    is tangent continuous) and its ends poles: those vertices move along their normal only,
    while others do move within the plane."""
    s = STUDY_SHAPES["bullet"]()
    rm, flip = adaptive.adaptive_rows(s, 0.02, 10**6, two_sided=True)
    tangential = _tangential(s, rm)
    creases = two_sided.crease_values(s, "u")
    assert creases.size == 1
    on_crease = np.isin(rm.params[:, 0], creases)
    pole = np.isin(rm.params[:, 0], s.domain_u)
    assert on_crease.any() and pole.any()
    # (a pole's normal is taken 1e-7 of the span off it: its offset leans by ~1e-5 rad)
    assert tangential[on_crease].max() <= 1e-12
    assert tangential[pole].max() <= 1e-5 * 0.02
    assert tangential.max() >= 0.05 * 0.02
