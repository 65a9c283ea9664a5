"""The error meter on meshes whose distances to the unit sphere are known in closed form.

Each half of :func:`tessellator.measure` is checked on its own against the exact
one-sided Hausdorff distance, so a mistake in one half cannot hide behind the
other (the reported ``hausdorff`` is only their maximum).

Closed forms (Q a convex polyhedron containing the origin; the sphere S is the unit sphere):

* **mesh -> surface.** A mesh point x is ``| |x| - 1 |`` from S. On the boundary of
  Q, ``|x|`` takes every value between the distance of the origin to the boundary
  (``h_min``, the nearest face plane) and the circumradius R (the farthest vertex),
  so ``max = max(|R - 1|, |1 - h_min|)``.
* **surface -> mesh** for a *regular* polyhedron (all face planes at the inradius r,
  faces regular): a sphere point s outside Q is at most ``1 - r`` from Q (the ray
  from the origin meets the boundary at radius >= r), attained at the face centres
  when r < 1; a point s inside Q is ``min_f (r - s.n_f) = r (1 - 1 / rho(s))`` from the
  boundary (rho the radial function of Q), largest at the vertex directions (rho = R)
  when R > 1. So ``max = max(1 - r if r < 1, r (1 - 1/R) if R > 1)``.
* **surface -> mesh** for an inscribed convex mesh shrunk by ``1 + delta <= 1`` (all
  of Q inside the ball): ``max = 1 - (1 + delta) h_min``, attained at the sphere point
  over the nearest face plane's foot, provided that foot lies in its face (checked).

Tolerances: the meter's mesh -> surface distances come from Newton projection run to
convergence, and its surface -> mesh distances are exact point-triangle distances, so
where the worst points are among the meter's samples both agree with the closed form
to float rounding (1e-12). Where the polyhedron is rotated off the sampling grid the
surface -> mesh maximum is only approached by samples: it falls off as ``theta^2 / 2``
(smooth maximum over a face) or ``<= theta`` (the distance is 1-Lipschitz) with the
angular gap theta <= 0.02 rad of the meter's 200 x 200 parameter grid on the sphere.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from reference_geometry import (
    IN_OVER_CIRCUM,
    geodesic_sphere,
    plane_distances,
    polyhedron,
    rotation,
)

from tessellator import Mesh, measure, sphere, tessellate
from tessellator.knots import split_surface

SPHERE = sphere()
HALVES = list(split_surface(sphere(), 0.5, "v"))
EXACT = 1e-12  # float rounding of distances between points of size ~1
GRID_GAP = 0.02  # rad: largest angular distance from a sphere point to the meter's grid


def mesh_of(vertices: np.ndarray, faces: np.ndarray) -> Mesh:
    return Mesh(vertices, faces, vertices / np.linalg.norm(vertices, axis=1, keepdims=True))


def regular_closed_forms(name: str, circumradius: float) -> tuple[float, float, str]:
    """(surface -> mesh, mesh -> surface, where the surface -> mesh maximum is attained)."""
    big_r = circumradius
    r = IN_OVER_CIRCUM[name] * big_r
    outside = 1 - r if r < 1 else 0.0  # at the face centres
    inside = r * (1 - 1 / big_r) if big_r > 1 else 0.0  # at the vertex directions
    to_mesh = max(outside, inside)
    to_surface = max(abs(big_r - 1), abs(1 - r))
    return to_mesh, to_surface, "faces" if outside >= inside else "vertices"


def test_reference_polyhedra_are_what_the_closed_forms_assume():
    for name in IN_OVER_CIRCUM:
        v, f = polyhedron(name, 1.0, 3, rotation(0))
        n, h = plane_distances(v, f)
        assert len(f) == {"octahedron": 8, "icosahedron": 20}[name] * 9
        np.testing.assert_allclose(np.linalg.norm(v, axis=1).max(), 1.0, atol=1e-15)
        np.testing.assert_allclose(h, IN_OVER_CIRCUM[name], atol=1e-14)  # flat split faces
        assert np.all(np.einsum("ij,kj->ik", v, n) <= h[None] + 1e-12)  # convex


# (name, circumradius, split, rotation seed or None): aligned octahedra put their vertices
# on the poles and the equator's knots, which are grid points of the meter, so where the
# surface -> mesh maximum is at the vertex directions it is sampled exactly.
# The sphere is measured as one patch, and as two halves (the meter's multi-patch path).
ONE, TWO = [SPHERE], HALVES
POLYHEDRA = [
    ("octahedron", 1.0, 1, None, ONE),  # inscribed: both halves 1 - 1/sqrt(3)
    ("octahedron", 1.5, 3, None, ONE),  # crossing the sphere: the halves differ (0.289 / 0.5)
    ("octahedron", 1.5, 3, None, TWO),
    ("octahedron", math.sqrt(3), 2, None, ONE),  # circumscribed: 1 - 1/sqrt(3) / sqrt(3) - 1
    ("octahedron", 1.2, 2, 11, ONE),  # crossing, rotated
    ("octahedron", 1.2, 2, 11, TWO),
    ("icosahedron", 1.0, 2, 12, ONE),  # inscribed, rotated
    ("icosahedron", 1.0, 2, 12, TWO),
    ("icosahedron", 1 / IN_OVER_CIRCUM["icosahedron"], 3, 13, ONE),  # circumscribed, rotated
    ("icosahedron", 1.15, 1, 14, ONE),  # crossing, rotated
]


@pytest.mark.parametrize(
    ("name", "radius", "split", "seed", "surfaces"),
    POLYHEDRA,
    ids=[
        f"{n}-R{r:.4g}-split{k}-{'aligned' if seed is None else 'rotated'}-{len(p)}-patch"
        for n, r, k, seed, p in POLYHEDRA
    ],
)
def test_each_half_of_the_meter_matches_the_regular_polyhedron_closed_form(
    name, radius, split, seed, surfaces
):
    v, f = polyhedron(name, radius, split, None if seed is None else rotation(seed))
    to_mesh, to_surface, where = regular_closed_forms(name, radius)
    report = measure(surfaces, mesh_of(v, f))
    # mesh -> surface: the worst points (vertices, face centres) are among the probes
    assert report.mesh_to_surface.max == pytest.approx(to_surface, abs=EXACT)
    # surface -> mesh: never above the exact maximum (every sample's distance is exact)
    assert report.surface_to_mesh.max <= to_mesh + EXACT
    if seed is None and where == "vertices":  # the poles and the equator's knots: sampled
        assert report.surface_to_mesh.max == pytest.approx(to_mesh, abs=EXACT)
    elif where == "faces":  # a smooth maximum: off by theta^2 / 2 at most
        assert report.surface_to_mesh.max >= to_mesh - GRID_GAP**2 / 2
    else:  # the vertex directions are a cone-shaped maximum: off by theta at most
        assert report.surface_to_mesh.max >= to_mesh - GRID_GAP
    assert report.hausdorff == max(report.surface_to_mesh.max, report.mesh_to_surface.max)
    assert report.mesh_to_surface.points == len(v) + 3 * len(f) // 2 + len(f)  # closed mesh


def _geodesic_case(level: int, delta: float, seed: int):
    """Geodesic sphere scaled by 1 + delta and rotated; its nearest face plane's distance."""
    v, f = geodesic_sphere(level)
    n, h = plane_distances(v, f)
    assert np.all(np.einsum("ij,kj->ik", v, n) <= h[None] + 1e-12)  # convex
    k = int(np.argmin(h))
    # where the origin's foot on the nearest face plane lies in that face (barycentric)
    foot = np.linalg.lstsq(v[f[k]].T, h[k] * n[k], rcond=None)[0]
    assert np.all(foot > 0) and foot.sum() == pytest.approx(1.0)
    return v * (1 + delta) @ rotation(seed).T, f, (1 + delta) * h[k], foot


GEODESIC = [(4, 0.0, ONE), (4, 0.0, TWO), (4, -0.01, ONE), (5, -0.002, ONE), (5, 0.002, TWO)]


@pytest.mark.parametrize(
    ("level", "delta", "surfaces"),
    GEODESIC,
    ids=[f"level{k}-delta{d:g}-{len(p)}-patch" for k, d, p in GEODESIC],
)
def test_inscribed_geodesic_sphere_scaled_by_one_plus_delta(level, delta, surfaces):
    """Vertices on (or, scaled, near) the sphere, many small faces like a real tessellation.

    At these levels the nearest faces are equilateral (the origin's foot is their
    centroid, one of the meter's probes), so both halves must be exact."""
    v, f, h_min, foot = _geodesic_case(level, delta, seed=21 + level)
    np.testing.assert_allclose(foot, 1 / 3, atol=1e-12)
    # both halves are 1 - (1 + delta) h_min while the vertices are not the farthest mesh
    # points (delta < 1 - (1 + delta) h_min: 0.002 < 0.0095 at level 5)
    closed = 1 - h_min
    assert delta < closed
    report = measure(surfaces, mesh_of(v, f))
    assert report.mesh_to_surface.max == pytest.approx(closed, abs=EXACT)
    assert closed - GRID_GAP**2 / 2 <= report.surface_to_mesh.max <= closed + EXACT


def test_mesh_to_surface_is_exact_on_its_probes_and_below_the_true_maximum():
    """Level 3: the nearest faces are not equilateral, their worst point (the foot of the
    origin) is no probe. The meter reports the exact maximum over its documented probes
    (vertices, edge midpoints, centroids: ``1 - |q|`` each) and stays below the truth."""
    v, f, h_min, foot = _geodesic_case(3, 0.0, seed=24)
    assert np.abs(foot - 1 / 3).max() > 1e-3
    edges = np.unique(
        np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), 1), axis=0
    )
    probes = np.concatenate([v, v[edges].mean(axis=1), v[f].mean(axis=1)])
    on_probes = float(np.max(1 - np.linalg.norm(probes, axis=1)))
    report = measure(SPHERE, mesh_of(v, f))
    assert report.mesh_to_surface.max == pytest.approx(on_probes, abs=EXACT)
    assert on_probes < 1 - h_min


@pytest.mark.parametrize("seed", [31, 32])
def test_tessellation_vertices_scaled_by_one_plus_delta(seed):
    """The tessellator's own sphere mesh, blown up by 1 + delta: every vertex is exactly
    delta from the sphere and nothing else is farther (delta > 1 - (1 + delta) min |x|),
    so mesh -> surface is delta; every sphere point lies inside, within delta of the mesh
    (the ray from the origin meets it at radius <= 1 + delta)."""
    mesh = tessellate(SPHERE, 0.01, method="global")
    delta = 0.05
    v = mesh.vertices * (1 + delta) @ rotation(seed).T
    report = measure(SPHERE, mesh_of(v, mesh.faces))
    assert report.mesh_to_surface.max == pytest.approx(delta, abs=EXACT)
    # the poles are vertices too: rotated, they sit at generic points near the sphere's poles
    assert report.surface_to_mesh.max <= delta + EXACT
    assert report.surface_to_mesh.max >= delta - 0.01 - GRID_GAP  # the chord sag, the grid gap


def test_mean_and_percentile_are_of_the_same_samples():
    v, f = polyhedron("octahedron", 1.5, 3)
    report = measure(SPHERE, mesh_of(v, f))
    for half in (report.surface_to_mesh, report.mesh_to_surface):
        assert 0 < half.mean <= half.p99 <= half.max
    assert report.surface_to_mesh.points >= 10_000 + 200 * 200


def torus_distance(p: np.ndarray, major: float = 1.0, minor: float = 0.5) -> np.ndarray:
    """Exact distance to the torus of :func:`tessellator.torus`: ``| |(rho - R, z)| - r |``."""
    return np.abs(np.hypot(np.hypot(p[:, 0], p[:, 1]) - major, p[:, 2]) - minor)


def hard_queries(rng: np.random.Generator) -> np.ndarray:
    """Points everywhere: a box around both shapes, near the surfaces, and the awkward
    places (the torus axis and centre, where the nearest points form a circle; the
    sphere's poles and its centre's neighbourhood; exactly on the surfaces)."""
    box = rng.uniform(-2, 2, size=(1500, 3))
    axis = np.column_stack([rng.normal(size=(50, 2)) * 1e-6, rng.uniform(-1, 1, 50)])
    direction = rng.normal(size=(400, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    shells = direction * rng.uniform(0.9, 1.1, size=(400, 1))
    poles = np.array([[0, 0, 1.3], [0, 0, -0.7], [1e-7, 0, 1.0], [0, -1e-5, -1.2]])
    return np.concatenate([box, axis, shells, poles])


SEAM_DEG = 3.0  # two seed spacings of the meter (256 cells per direction: 1.4 degrees)
#: Newton's tolerance per query: on the axis of a shape of revolution S_v vanishes and the
#: iteration converges only linearly into the pole (2e-10 seen); elsewhere it is ~1e-16
NEWTON = 1e-9


def exact_distance_and_seam(shape: str, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Closed-form distance to the shape and whether the nearest surface point lies within
    ``SEAM_DEG`` of a closed parameter seam (v = 0 = 1 at azimuth 0; the torus also closes
    in u, on its outer equator)."""
    azimuth = np.degrees(np.arctan2(q[:, 1], q[:, 0]))
    near_seam = np.abs(azimuth) < SEAM_DEG
    if shape == "sphere":
        return np.abs(np.linalg.norm(q, axis=1) - 1), near_seam
    tube = np.degrees(np.arctan2(q[:, 2], np.hypot(q[:, 0], q[:, 1]) - 1.0))
    return torus_distance(q), near_seam | (np.abs(tube) < SEAM_DEG)


def _meter_distances(shape: str, q: np.ndarray) -> np.ndarray:
    from tessellator import torus
    from tessellator.measure import distance_to_surfaces

    return distance_to_surfaces([SPHERE if shape == "sphere" else torus()], q)


@pytest.mark.parametrize("shape", ["sphere", "torus"])
def test_distance_to_surfaces_is_exact_for_every_query_away_from_seams(shape):
    """The meter's mesh -> surface half point by point: Newton must converge everywhere,
    never report less than the true distance, and get the maximum exactly."""
    q = hard_queries(np.random.default_rng(41))
    want, near_seam = exact_distance_and_seam(shape, q)
    got = _meter_distances(shape, q)
    assert np.all(got >= want - EXACT)  # a surface point actually found
    np.testing.assert_allclose(got[~near_seam], want[~near_seam], rtol=0, atol=NEWTON)
    assert got.max() == pytest.approx(want.max(), abs=NEWTON)
    # next to a seam the distances may be over-estimated (see the xfail below), but little
    np.testing.assert_allclose(got[near_seam], want[near_seam], rtol=1e-2, atol=NEWTON)


@pytest.mark.xfail(
    strict=True,
    reason="meter: Newton steps are clamped to the parameter domain and never wrap across "
    "a closed seam, so a query whose nearest seed is across the seam from its nearest "
    "surface point keeps an over-estimate (up to 1.9e-4 at distance 0.058 here); only the "
    "worst points are re-seeded, so max is right but mean and p99 can be high",
)
@pytest.mark.parametrize("shape", ["sphere", "torus"])
def test_distance_to_surfaces_is_exact_next_to_a_closed_seam(shape):
    q = hard_queries(np.random.default_rng(41))
    want, near_seam = exact_distance_and_seam(shape, q)
    got = _meter_distances(shape, q)
    np.testing.assert_allclose(got[near_seam], want[near_seam], rtol=0, atol=NEWTON)


def test_torus_mesh_stats_are_those_of_the_exact_probe_distances():
    """A torus mesh with displaced vertices: the max of mesh -> surface equals that of the
    closed-form distances of the documented probes; mean and p99 may only be over-estimated
    a little, by the probes next to the seams (the xfail above: 0.06 % on the mean here)."""
    from tessellator import torus

    mesh = tessellate(torus(), 0.01, method="global")
    rng = np.random.default_rng(42)
    v = mesh.vertices + rng.normal(size=mesh.vertices.shape) * 0.02
    f = mesh.faces
    edges = np.unique(
        np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), 1), axis=0
    )
    probes = np.concatenate([v, v[edges].mean(axis=1), v[f].mean(axis=1)])
    exact = torus_distance(probes)
    half = measure(torus(), mesh_of(v, f)).mesh_to_surface
    assert half.points == len(probes)
    assert half.max == pytest.approx(exact.max(), abs=NEWTON)
    for got, want in ((half.mean, exact.mean()), (half.p99, np.percentile(exact, 99))):
        assert want - EXACT <= got <= want * (1 + 2e-3)


def test_surface_samples_are_uniform_by_area():
    """Archimedes: on the unit sphere z is uniform on [-1, 1] for area-uniform points, and
    so is the longitude on [-pi, pi]; both by the Kolmogorov-Smirnov distance (fixed seed,
    20,000 points: the 0.1 % critical value is 1.95 / sqrt(n) = 0.014)."""
    from scipy.stats import kstest

    from tessellator import points
    from tessellator.measure import area_samples

    u, v, area = area_samples(SPHERE, 20_000, np.random.default_rng(43))
    assert area == pytest.approx(4 * np.pi, rel=1e-3)
    p = points(SPHERE, u, v)
    assert kstest(p[:, 2], "uniform", args=(-1, 2)).statistic < 0.014
    assert (
        kstest(np.arctan2(p[:, 1], p[:, 0]), "uniform", args=(-np.pi, 2 * np.pi)).statistic < 0.014
    )
