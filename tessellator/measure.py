"""The error meter: a two-sided Hausdorff estimate between NURBS surfaces and a mesh.

* **surface -> mesh**: ``samples`` points uniform by area on the surface (the
  reference study used 10,000) plus a dense parameter grid; each distance is
  the *exact* point-to-triangle distance (AABB tree, :mod:`tessellator.aabb`).
* **mesh -> surface**: every vertex, edge midpoint and triangle centroid is
  projected onto the surface by Newton iteration on ``|S(u, v) - q|^2``,
  seeded from the nearest of a dense set of surface samples. Each reported
  distance is ``|S(u*, v*) - q|`` for a surface point actually found, so it can
  only *over*-estimate the true distance of that point.

Both sides are sample maxima, so the Hausdorff *estimate* is a lower bound of
the true Hausdorff distance up to the sampling; the certified
``error_bound`` of a tessellation must be >= it, which the tests check.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from tessellator.aabb import build_aabb_tree, closest_points
from tessellator.evaluate import derivatives, grid_derivatives, grid_points
from tessellator.knots import span_params
from tessellator.mesh import Mesh
from tessellator.surface import NurbsSurface, as_surfaces

DEFAULT_SAMPLES = 10_000
DEFAULT_GRID = 200


@dataclass(frozen=True)
class DistanceStats:
    max: float
    mean: float
    p99: float
    points: int

    @classmethod
    def of(cls, d: np.ndarray) -> DistanceStats:
        if d.size == 0:
            return cls(0.0, 0.0, 0.0, 0)
        return cls(float(d.max()), float(d.mean()), float(np.percentile(d, 99)), int(d.size))


@dataclass(frozen=True)
class ErrorReport:
    """Two-sided Hausdorff estimate; ``hausdorff`` is the larger of the two maxima."""

    surface_to_mesh: DistanceStats
    mesh_to_surface: DistanceStats

    @property
    def hausdorff(self) -> float:
        return max(self.surface_to_mesh.max, self.mesh_to_surface.max)

    def to_dict(self) -> dict[str, Any]:
        return {
            "hausdorff": self.hausdorff,
            "surface_to_mesh": asdict(self.surface_to_mesh),
            "mesh_to_surface": asdict(self.mesh_to_surface),
        }


def _span_extent(surface: NurbsSurface, direction: str) -> np.ndarray:
    """Spatial size of each knot span: the longest control-polygon path across it.

    The span ``[U_i, U_{i+1}]`` is shaped by control points ``i - p .. i``; their
    polygon length (the longest over the other direction) bounds the span's arc
    length, so it says how many samples the span needs, whatever its parameter length.
    """
    pts = surface.control_points if direction == "u" else surface.control_points.transpose(1, 0, 2)
    knots = surface.knots_u if direction == "u" else surface.knots_v
    p = surface.degree_u if direction == "u" else surface.degree_v
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=-1).max(axis=1)  # (n - 1,)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    spans = np.arange(p, pts.shape[0])
    spans = spans[knots[spans] < knots[spans + 1]]
    return cum[spans] - cum[spans - p] + 1e-12


def _cell_params(breaks: np.ndarray, extent: np.ndarray, n: int, minimum: int = 4) -> np.ndarray:
    counts = np.maximum(minimum, np.round(n * extent / extent.sum())).astype(int)
    return span_params(breaks, counts)


def _cell_grid(surface: NurbsSurface, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Parameter grid of about ``n`` cells per direction, split per knot span.

    Every knot is a grid line; cells are shared between spans by their spatial
    size (:func:`_span_extent`), not their parameter length: a short span can
    carry a large piece of surface.
    """
    return (
        _cell_params(surface.breakpoints("u"), _span_extent(surface, "u"), n),
        _cell_params(surface.breakpoints("v"), _span_extent(surface, "v"), n),
    )


def area_samples(
    surface: NurbsSurface, n: int, rng: np.random.Generator, cells: int = 128
) -> tuple[np.ndarray, np.ndarray, float]:
    """``n`` parameter pairs distributed uniformly by surface area (to cell accuracy).

    Cells of a ``cells x cells`` parameter grid are drawn with probability
    proportional to ``|S_u x S_v|`` at their centre times their parameter area;
    the point is uniform inside the cell. Returns u, v and the estimated area.
    """
    u, v = _cell_grid(surface, cells)
    uc, vc = 0.5 * (u[1:] + u[:-1]), 0.5 * (v[1:] + v[:-1])
    d = grid_derivatives(surface, uc, vc, 1)
    density = np.linalg.norm(np.cross(d[(1, 0)], d[(0, 1)]), axis=-1)
    weight = density * np.outer(np.diff(u), np.diff(v))
    total = float(weight.sum())
    if n == 0 or total <= 0:
        return np.empty(0), np.empty(0), total
    pick = rng.choice(weight.size, size=n, p=(weight / total).ravel())
    iu, iv = np.unravel_index(pick, weight.shape)
    su = u[iu] + rng.random(n) * (u[iu + 1] - u[iu])
    sv = v[iv] + rng.random(n) * (v[iv + 1] - v[iv])
    return su, sv, total


def project(
    surface: NurbsSurface, queries: np.ndarray, u: np.ndarray, v: np.ndarray, iterations: int = 10
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Newton projection of ``queries`` onto the surface from seeds ``(u, v)``.

    Minimises ``f = |S - q|^2 / 2`` with the full Hessian where it is positive
    definite, else Gauss-Newton with damping; steps are clamped to the domain
    and only accepted if they reduce the distance.

    Returns (distance, u, v) with ``distance = |S(u, v) - q|`` at the best point found.
    """
    q = np.asarray(queries, float)
    u, v = u.copy(), v.copy()
    (ul, uh), (vl, vh) = surface.domain_u, surface.domain_v
    span = (uh - ul) + (vh - vl)
    d = derivatives(surface, u, v, 2)
    # a start where S_u x S_v vanishes (a pole) cannot turn towards the query: move it
    # a little into the domain first (the start is only a guess)
    n = np.linalg.norm(np.cross(d[(1, 0)], d[(0, 1)]), axis=1)
    stuck = n <= 1e-9 * (
        np.einsum("ij,ij->i", d[(1, 0)], d[(1, 0)])
        + np.einsum("ij,ij->i", d[(0, 1)], d[(0, 1)])
        + 1e-300
    )
    if np.any(stuck):
        u[stuck] += np.where(u[stuck] < 0.5 * (ul + uh), 1e-3, -1e-3) * (uh - ul)
        v[stuck] += np.where(v[stuck] < 0.5 * (vl + vh), 1e-3, -1e-3) * (vh - vl)
        d = derivatives(surface, u, v, 2)
    r = d[(0, 0)] - q
    dist = np.linalg.norm(r, axis=1)
    step = np.ones(q.shape[0])  # backtracking factor per point
    active = np.arange(q.shape[0])
    for _ in range(iterations * 2):
        if active.size == 0:
            break
        su, sv = d[(1, 0)][active], d[(0, 1)][active]
        ra = r[active]
        g0 = np.einsum("ij,ij->i", ra, su)
        g1 = np.einsum("ij,ij->i", ra, sv)
        a = np.einsum("ij,ij->i", su, su)
        b = np.einsum("ij,ij->i", su, sv)
        c = np.einsum("ij,ij->i", sv, sv)
        ha = a + np.einsum("ij,ij->i", ra, d[(2, 0)][active])
        hb = b + np.einsum("ij,ij->i", ra, d[(1, 1)][active])
        hc = c + np.einsum("ij,ij->i", ra, d[(0, 2)][active])
        det = ha * hc - hb * hb
        pd = (ha > 0) & (det > 1e-14 * (ha * hc + 1e-300))
        damp = 1e-9 * (a + c) + 1e-300
        ha, hb, hc = np.where(pd, ha, a + damp), np.where(pd, hb, b), np.where(pd, hc, c + damp)
        det = ha * hc - hb * hb
        alpha = step[active]
        du = -alpha * (hc * g0 - hb * g1) / det
        dv = -alpha * (ha * g1 - hb * g0) / det
        nu = np.clip(u[active] + du, ul, uh)
        nv = np.clip(v[active] + dv, vl, vh)
        nd = derivatives(surface, nu, nv, 2)
        nr = nd[(0, 0)] - q[active]
        ndist = np.linalg.norm(nr, axis=1)
        better = ndist < dist[active]
        idx = active[better]
        moved = np.abs(nu - u[active]) + np.abs(nv - v[active])
        u[idx], v[idx], dist[idx], r[idx] = nu[better], nv[better], ndist[better], nr[better]
        for key in d:
            d[key][idx] = nd[key][better]
        # accepted steps grow back to full Newton; rejected ones shrink and retry
        step[idx] = np.minimum(1.0, 2.0 * step[idx])
        step[active[~better]] *= 0.25
        keep = (moved > 1e-14 * span) & (dist[active] > 1e-15) & (step[active] > 1e-4)
        active = active[keep]
    return dist, u, v


def distance_to_surfaces(
    surfaces: list[NurbsSurface], queries: np.ndarray, seeds_per_side: int = 256
) -> np.ndarray:
    """(n,) distance of each query point to the nearest of ``surfaces`` (Newton projection)."""
    best = np.full(queries.shape[0], np.inf)
    seeds, owner, su, sv = [], [], [], []
    for k, s in enumerate(surfaces):
        u, v = _cell_grid(s, seeds_per_side)
        pts = grid_points(s, u, v).reshape(-1, 3)
        uu, vv = np.meshgrid(u, v, indexing="ij")
        # one seed per distinct point: a pole row would otherwise fill every k-nearest list
        _, first = np.unique(np.round(pts / (s.scale() * 1e-12)), axis=0, return_index=True)
        first.sort()
        seeds.append(pts[first])
        owner.append(np.full(first.size, k))
        su.append(uu.ravel()[first])
        sv.append(vv.ravel()[first])
    tree = cKDTree(np.concatenate(seeds))
    owner_all, su_all, sv_all = np.concatenate(owner), np.concatenate(su), np.concatenate(sv)

    def refine(which: np.ndarray, k: int) -> None:
        seed_d, nearest = tree.query(queries[which], k=k, workers=-1)
        seed_d, nearest = seed_d.reshape(len(which), k), nearest.reshape(len(which), k)
        best[which] = np.minimum(best[which], seed_d[:, 0])
        for col in range(k):
            for si, s in enumerate(surfaces):
                mine = np.nonzero(owner_all[nearest[:, col]] == si)[0]
                if mine.size == 0:
                    continue
                seed = nearest[mine, col]
                dist, _, _ = project(s, queries[which[mine]], su_all[seed], sv_all[seed])
                best[which[mine]] = np.minimum(best[which[mine]], dist)

    refine(np.arange(queries.shape[0]), 1)
    # Newton from the nearest seed can stall (e.g. a seed on a pole, where S_v = 0 and
    # no step turns towards the query): the worst points get more seeds until the
    # maximum, which is what the meter reports, no longer drops
    for _ in range(4):
        top = best.max() if best.size else 0.0
        worst = np.nonzero(best >= 0.5 * top)[0]
        if worst.size == 0 or top == 0.0:
            break
        if worst.size > max(1000, queries.shape[0] // 50):
            worst = worst[np.argsort(best[worst])[-max(1000, queries.shape[0] // 50) :]]
        refine(worst, 8)
        if best.max() >= 0.999 * top:
            break
    return best


def mesh_probe_points(mesh: Mesh) -> np.ndarray:
    """Vertices, unique edge midpoints and centroids of a mesh: (k, 3)."""
    f = mesh.faces
    edges = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    edges = np.unique(edges, axis=0)
    v = mesh.vertices
    return np.concatenate([v, 0.5 * (v[edges[:, 0]] + v[edges[:, 1]]), v[f].mean(axis=1)])


def measure(
    surface: Any,
    mesh: Mesh,
    samples: int = DEFAULT_SAMPLES,
    grid: int = DEFAULT_GRID,
    seed: int = 0,
) -> ErrorReport:
    """Two-sided Hausdorff estimate between surface(s) and ``mesh`` (see module docstring).

    Parameters
    ----------
    surface : a surface or a list of surfaces (a multi-patch object)
    mesh : Mesh (vertices and faces are used)
    samples : area-uniform random points on the surface (split by area between patches)
    grid : the dense parameter grid has ``grid x grid`` cells per surface (0 to skip)
    seed : random seed for the samples (the estimate is deterministic for a seed)
    """
    surfaces = as_surfaces(surface)
    rng = np.random.default_rng(seed)
    areas = [area_samples(s, 0, rng)[2] for s in surfaces]
    total = sum(areas) or 1.0
    pts = []
    for s, a in zip(surfaces, areas, strict=True):
        n = int(round(samples * a / total))
        u, v, _ = area_samples(s, n, rng)
        if n:
            pts.append(derivatives(s, u, v, 0)[(0, 0)])
        if grid > 0:
            gu, gv = _cell_grid(s, grid)
            pts.append(grid_points(s, gu, gv).reshape(-1, 3))
    surface_pts = np.concatenate(pts) if pts else np.empty((0, 3))
    tree = build_aabb_tree(mesh.vertices, mesh.faces)
    to_mesh, _, _ = closest_points(tree, surface_pts)
    to_surface = distance_to_surfaces(surfaces, mesh_probe_points(mesh))
    return ErrorReport(DistanceStats.of(to_mesh), DistanceStats.of(to_surface))


def load_mesh(path: str) -> Mesh:
    """Read a mesh file (anything trimesh reads) as a :class:`Mesh` (normals from the file)."""
    import trimesh

    tm = trimesh.load(path, force="mesh", process=False)
    if not isinstance(tm, trimesh.Trimesh) or tm.faces.shape[0] == 0:
        raise ValueError(f"{path}: no triangles found")
    return Mesh(
        np.asarray(tm.vertices, float),
        np.asarray(tm.faces, np.int64),
        np.asarray(tm.vertex_normals, float),
    )
