"""Certified bounds must hold, and the tests must be sharp enough to notice a 10 % lie.

A bound that is much larger than the true error lets an optimistic mistake in it pass
unnoticed (the mistaken bound still holds). So every check here is made where the bound
is nearly attained:

* **Global spacing.** The rectangle theorem of :mod:`tessellator.global_spacing` is
  attained by ``S = (u^2 + v^2) / 2`` at a diagonal midpoint of every cell (the linear
  interpolant is ``(h_u^2 + h_v^2) / 8`` above it), likewise ``(a u^2 + b v^2) / 2`` and
  ``c u v`` for each term. Where the slope is small the Hausdorff distance equals that
  vertical gap up to ``cos(slope)``, so ``0.99 bound <= measured <= bound``.
* **Adaptive pieces.** Every triangle and every pole-fan piece of
  :func:`tessellator.adaptive.adaptive_rows` is checked against *its own* bound in both
  directions: every surface point over the piece is within the bound of the flat
  triangle (exact point-triangle distances of a dense parameter sample, by the
  independent reference), and every point of the flat triangle is within the bound of
  the surface (closed-form distances to the sphere, the bullet's arcs and lines, the
  hourglass's profile by scipy's B-spline). The Bernstein hull bound of degree
  ``n = p + q + 2`` is loose by about ``n / (n - 1)`` on a bump (0.83 of the bound is
  reached on the study shapes, 0.70 on pole fans), so the same surfaces degree-elevated
  to (6, 6) (identical geometry, n = 14) are checked too: there the bound is within 8 %
  of the true error, and a 10 % optimistic bound is a false certificate these tests see.
"""

from __future__ import annotations

import numpy as np
import pytest
from reference_geometry import (
    barycentric_lattice,
    distance_to_own_triangles,
    revolution_distance,
)
from scipy.interpolate import BSpline

from tessellator import bullet, elevate_degree, hourglass, measure, points, sphere, tessellate
from tessellator.adaptive import adaptive_rows, transpose
from tessellator.surface import NurbsSurface


# -- global spacing: the theorem is attained ----------------------------------------------
def quadratic_patch(a: float, b: float, c: float) -> NurbsSurface:
    """``S(u, v) = (u, v, a u^2 / 2 + b v^2 / 2 + c u v)`` on [0, 1]^2, one Bezier patch.

    Bernstein coefficients of degree 2: u -> (0, 1/2, 1), u^2 -> (0, 0, 1), u v -> U_i V_j.
    So ``|S_uu| = a``, ``|S_vv| = b``, ``|S_uv| = c`` everywhere.
    """
    lin = np.array([0.0, 0.5, 1.0])
    sq = np.array([0.0, 0.0, 1.0])
    ctrl = np.empty((3, 3, 3))
    ctrl[..., 0] = lin[:, None]
    ctrl[..., 1] = lin[None, :]
    ctrl[..., 2] = a / 2 * sq[:, None] + b / 2 * sq[None, :] + c * np.outer(lin, lin)
    knots = np.array([0, 0, 0, 1, 1, 1], float)
    return NurbsSurface(2, 2, knots, knots.copy(), ctrl, np.ones((3, 3)), "quadratic")


@pytest.mark.parametrize(("a", "b", "c"), [(1, 0, 0), (1, 1, 0), (1, 4, 0), (0, 0, 0.1)])
def test_quadratic_patch_is_the_closed_form(a, b, c):
    s = quadratic_patch(a, b, c)
    uv = np.random.default_rng(1).random((50, 2))
    want = np.column_stack([uv, a * uv[:, 0] ** 2 / 2 + b * uv[:, 1] ** 2 / 2 + c * uv.prod(1)])
    np.testing.assert_allclose(points(s, uv[:, 0], uv[:, 1]), want, atol=1e-15)


@pytest.mark.parametrize(
    ("a", "b", "c", "eps"),
    [
        (1, 1, 0, 0.0025),  # the theorem's own example: h = 0.1, bound = (h^2 + h^2) / 8
        (1, 1, 0, 0.0004),
        (1, 4, 0, 0.002),  # anisotropic: h_u / h_v = 2
        (0, 0, 0.1, 0.0005),  # the mixed term alone (small c: cells are long, slopes small)
    ],
)
def test_global_theorem_is_attained(a, b, c, eps):
    s = quadratic_patch(a, b, c)
    mesh = tessellate(s, eps, method="global")
    st = mesh.stats
    bound = st["error_bound"]
    assert st["certified"] and bound <= eps
    # the bound is the theorem's value at the actual steps (plus the weld tolerance)
    hu, hv = st["steps"][0]
    theorem = (a * hu**2 + 2 * c * hu * hv + b * hv**2) / 8
    assert theorem <= bound <= theorem * (1 + 1e-8) + 1e-8
    # exact vertical gap over the diagonal midpoint of the cell at the origin, and the
    # Euclidean distance of that surface point to the mesh (independent reference)
    mid = np.array([[hu / 2, hv / 2]])
    on_surface = points(s, mid[:, 0], mid[:, 1])
    tri = mesh.vertices[mesh.faces]
    near = np.linalg.norm(tri.mean(axis=1) - on_surface, axis=1).argsort()[:8]
    gap = distance_to_own_triangles(np.broadcast_to(on_surface, (8, 1, 3)), tri[near]).min()
    assert 0.99 * theorem <= gap <= theorem * (1 + 1e-9)
    report = measure(s, mesh)
    assert 0.99 * bound <= report.hausdorff <= bound
    assert 0.99 * bound <= report.surface_to_mesh.max <= bound
    assert 0.99 * bound <= report.mesh_to_surface.max <= bound


# -- adaptive: every piece against its own bound --------------------------------------------
def bullet_distance(p: np.ndarray, radius: float = 0.5, height: float = 1.0) -> np.ndarray:
    """Exact distance to :func:`tessellator.bullet`: revolved quarter circle (centre
    (0, height), from the nose to the side), side line and base line."""
    rho, z = np.hypot(p[:, 0], p[:, 1]), p[:, 2]
    # quarter arc: where the direction from its centre lies in the quadrant, radial gap
    dx, dz = rho, z - height
    in_quadrant = (dx >= 0) & (dz >= 0)
    ends = np.minimum(np.hypot(rho, z - height - radius), np.hypot(rho - radius, z - height))
    arc = np.where(in_quadrant, np.abs(np.hypot(dx, dz) - radius), ends)
    side = np.hypot(rho - radius, z - np.clip(z, 0, height))
    base = np.hypot(rho - np.clip(rho, 0, radius), z)
    return np.minimum(arc, np.minimum(side, base))


def hourglass_profile(samples: int = 40_001) -> tuple[np.ndarray, float]:
    """Dense points of :func:`tessellator.hourglass`'s profile, evaluated by scipy's
    B-spline, and the largest gap between the polyline and the curve (at chord midpoints)."""
    s = hourglass()
    profile = BSpline(s.knots_u, s.control_points[:, 0, [0, 2]], s.degree_u)
    t = np.linspace(0, 1, samples)
    pts = profile(t)
    mid = profile(0.5 * (t[1:] + t[:-1]))
    a, b = pts[:-1], pts[1:]
    cross = (b - a)[:, 0] * (mid - a)[:, 1] - (b - a)[:, 1] * (mid - a)[:, 0]
    return pts, float(np.max(np.abs(cross) / np.linalg.norm(b - a, axis=1)))


HOURGLASS_PROFILE, PROFILE_ERROR = hourglass_profile()


def hourglass_distance(p: np.ndarray) -> np.ndarray:
    """Distance to :func:`tessellator.hourglass` (within PROFILE_ERROR, about 1e-9)."""
    return revolution_distance(p, HOURGLASS_PROFILE)


SHAPES = {
    "sphere": (sphere, lambda p: np.abs(np.linalg.norm(p, axis=1) - 1)),
    "bullet": (bullet, bullet_distance),
    "hourglass": (hourglass, hourglass_distance),
}


def collapsed_rows(s: NurbsSurface, u: np.ndarray) -> np.ndarray:
    """(len(u),) True where the whole row S(u, .) is one point (a pole)."""
    v = np.linspace(*s.domain_v, 33)
    pts = points(s, np.repeat(u, len(v)), np.tile(v, len(u))).reshape(len(u), len(v), 3)
    return np.ptp(pts, axis=1).max(axis=1) <= 1e-12 * s.scale()


def piece_errors(s: NurbsSurface, params, faces, flipped: bool, exact_distance, n: int = 12):
    """Per piece: (is it a fan, largest surface->flat and flat->surface sampled distances).

    In the orientation the rows were built in (``flipped``: the transposed surface) a
    triangle's piece is its parameter triangle, and a fan face (pole, B_j, B_j+1) next to
    a collapsed row covers the parameter cell [u_pole, u_rim] x [v_j, v_j+1].
    """
    if flipped:
        s, params = transpose(s), params[:, ::-1]
    u_values = np.unique(params[:, 0])
    pole_row = dict(zip(u_values, collapsed_rows(s, u_values), strict=True))
    corner_pole = np.vectorize(pole_row.get)(params[faces][..., 0])
    fan = corner_pole.any(axis=1)
    assert np.all(corner_pole.sum(axis=1) <= 1)  # one pole corner per fan face
    tri = points(s, params[:, 0], params[:, 1])[faces]
    lattice = barycentric_lattice(n)
    to_flat = np.empty(len(faces))
    x = np.einsum("sk,fkd->fsd", lattice, params[faces[~fan]])
    on_surface = points(s, x[..., 0].ravel(), x[..., 1].ravel()).reshape(x.shape[:2] + (3,))
    to_flat[~fan] = distance_to_own_triangles(on_surface, tri[~fan]).max(axis=1)
    if fan.any():
        corners = params[faces[fan]]
        pole = corners[corner_pole[fan]]  # (f, 2)
        rim = corners[~corner_pole[fan]].reshape(-1, 2, 2)  # (B_j, B_j+1), v ascending
        t = np.linspace(0, 1, n + 1)
        tu, tv = (g.ravel() for g in np.meshgrid(t, t, indexing="ij"))
        u = pole[:, :1] + tu[None] * (rim[:, 0, :1] - pole[:, :1])
        v = rim[:, 0, 1:] + tv[None] * (rim[:, 1, 1:] - rim[:, 0, 1:])
        on_surface = points(s, u.ravel(), v.ravel()).reshape(u.shape + (3,))
        to_flat[fan] = distance_to_own_triangles(on_surface, tri[fan]).max(axis=1)
    flat = np.einsum("sk,fkd->fsd", lattice, tri)
    to_surface = exact_distance(flat.reshape(-1, 3)).reshape(flat.shape[:2]).max(axis=1)
    return fan, to_flat, to_surface


CASES = [  # shape, degree elevated to (6, 6)?, eps, lowest triangle / fan ratio reached
    ("sphere", False, 0.01, 0.82, 0.65),
    ("bullet", False, 0.02, 0.82, 0.65),
    ("hourglass", False, 0.02, 0.82, 0.65),
    ("sphere", True, 0.02, 0.915, 0.8),
    ("bullet", True, 0.02, 0.915, 0.8),
    ("hourglass", True, 0.02, 0.915, 0.8),
]


@pytest.mark.parametrize(("name", "elevated", "eps", "tri_ratio", "fan_ratio"), CASES)
def test_every_adaptive_piece_is_within_its_own_bound(name, elevated, eps, tri_ratio, fan_ratio):
    make, exact_distance = SHAPES[name]
    s = make()
    if elevated:
        s = elevate_degree(s, 6 - s.degree_u, 6 - s.degree_v)
    rm, flipped = adaptive_rows(s, eps, 200_000)
    assert np.all(rm.bounds <= eps)
    fan, to_flat, to_surface = piece_errors(s, rm.params, rm.faces, flipped, exact_distance)
    assert fan.sum() >= 8  # both poles (or the nose and the base centre) are fans
    assert PROFILE_ERROR < 1e-8
    slack = PROFILE_ERROR if name == "hourglass" else 1e-12
    worst = np.maximum(to_flat, to_surface)
    over = np.nonzero(worst > rm.bounds + slack)[0]
    assert over.size == 0, [(int(k), worst[k], rm.bounds[k], bool(fan[k])) for k in over[:5]]
    # sharp enough: somewhere the bound is nearly reached, so an optimistic one would show
    ratio = worst / rm.bounds
    assert ratio[~fan].max() >= tri_ratio, ratio[~fan].max()
    assert ratio[fan].max() >= fan_ratio, ratio[fan].max()


@pytest.mark.parametrize("name", list(SHAPES))
def test_adaptive_mesh_of_the_elevated_shapes_measures_within_its_bound(name):
    """The whole pipeline (rows, welding, the meter) on the sharp surfaces. (The piece
    nearest its bound is not the one with the largest bound, so the mesh's error is a
    smaller share of its bound than the best piece's: 0.82 here against 0.93.)"""
    s = SHAPES[name][0]()
    s = elevate_degree(s, 6 - s.degree_u, 6 - s.degree_v)
    mesh = tessellate(s, 0.02, method="adaptive")
    bound = mesh.stats["error_bound"]
    report = measure(s, mesh, samples=4000, grid=120)
    assert report.hausdorff <= bound <= 0.02
    assert report.hausdorff >= 0.75 * bound
