"""The tessellator's front door: :func:`tessellate` for one surface or a multi-patch object."""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from protocol.errors import UserError
from protocol.tessellation import DEFAULT_METHOD, METHOD_NAMES, check_method
from tessellator import adaptive, global_spacing
from tessellator.bounds import derivative_bounds
from tessellator.mesh import (
    Mesh,
    boundary_mask,
    drop_unreferenced,
    fill_missing_normals,
    grid_faces,
    triangle_quality,
    weld,
)
from tessellator.surface import NurbsSurface, as_surfaces

DEFAULT_MAX_TRIANGLES = 5_000_000
#: Relative distance (to the object's size) under which boundary vertices are welded.
WELD_TOLERANCE = 1e-9
#: Smallest eps relative to the object's size (1000 x the weld tolerance).
MIN_RELATIVE_EPS = 1e-6


class TessellationError(UserError):
    """Bad tessellation arguments; the message names the argument and the limit."""


class TriangleBudgetError(TessellationError):
    """The mesh would exceed the triangle budget; ``smallest_eps`` would fit."""

    def __init__(
        self, predicted: int, budget: int, eps: float, smallest_eps: float, about: bool = False
    ) -> None:
        self.predicted, self.budget, self.smallest_eps = predicted, budget, smallest_eps
        more = "at least" if about else "exactly"
        fits = "a safe eps that fits" if about else "the smallest eps that fits"
        super().__init__(
            f"eps: {eps:g} needs {more} {predicted:,} triangles, over the budget of "
            f"{budget:,} (max_triangles); {fits} is {smallest_eps:.4g}"
        )


class AdaptiveNotConverged(TessellationError):
    """The adaptive method could not prove every piece within its rounds (no budget
    problem: the global method, which certifies by construction, is the fallback)."""


def check_eps(eps: Any) -> float:
    try:
        value = float(eps)
    except (TypeError, ValueError):
        raise TessellationError(f"eps: must be a number, got {eps!r}") from None
    if not math.isfinite(value) or value <= 0:
        raise TessellationError(f"eps: must be a finite number > 0, got {eps!r}")
    return value


def smallest_fitting_eps(count: Callable[[float], int], eps: float, budget: int) -> float:
    """Smallest tolerance whose predicted triangle count fits ``budget`` (bisection in log eps).

    ``count`` must be non-increasing in eps; the returned value is verified to fit.
    """
    hi = eps
    while count(hi) > budget:
        hi *= 4.0
        if hi > 1e12:
            return math.inf
    lo = eps
    for _ in range(60):
        mid = math.sqrt(lo * hi)
        if count(mid) > budget:
            lo = mid
        else:
            hi = mid
        if hi / lo < 1.0005:
            break
    # report 4 significant digits, rounded up so that the printed value fits
    digits = 10 ** (math.floor(math.log10(hi)) - 3)
    rounded = math.ceil(hi / digits) * digits
    return rounded if count(rounded) <= budget else hi


def _grid_mesh(
    surfaces: list[NurbsSurface], eps: float, method: str, max_triangles: int
) -> tuple[Mesh, dict[str, Any]]:
    bounds = [derivative_bounds(s) for s in surfaces]

    def predicted(e: float) -> int:
        return 2 * sum(
            global_spacing.predicted_cells(s, e, method, b)
            for s, b in zip(surfaces, bounds, strict=True)
        )

    need = predicted(eps)
    if need > max_triangles:
        raise TriangleBudgetError(
            need, max_triangles, eps, smallest_fitting_eps(predicted, eps, max_triangles)
        )
    verts, faces, norms, border = [], [], [], []
    offset = 0
    plans = []
    for s, b in zip(surfaces, bounds, strict=True):
        plan = global_spacing.plan_grid(s, eps, method, b)
        pts, nrm = global_spacing.grid_vertices(s, plan)
        rows, cols = pts.shape[:2]
        verts.append(pts.reshape(-1, 3))
        norms.append(nrm.reshape(-1, 3))
        faces.append(grid_faces(rows, cols, pts, offset))
        border.append(boundary_mask(rows, cols))
        offset += rows * cols
        plans.append(plan)
    v, f, n = np.concatenate(verts), np.concatenate(faces), np.concatenate(norms)
    scale = float(np.linalg.norm(v.max(0) - v.min(0))) or 1.0
    v, f, n = weld(v, f, n, np.concatenate(border), WELD_TOLERANCE * scale)
    n = fill_missing_normals(v, f, n)
    bound = max(p.error_bound for p in plans) + WELD_TOLERANCE * scale
    extra = {
        "error_bound": bound,
        "certified": method == "global" and bound <= eps,
        "derivative_bounds": [[b.d_uu, b.d_uv, b.d_vv] for b in bounds],
        "steps": [[p.step_u, p.step_v] for p in plans],
    }
    if method == "paper":
        extra["note"] = (
            "paper's step 3*sqrt(eps/(D1+2D2+D3)) used as grid step: "
            "not certified; error_bound is the rectangle theorem at that step"
        )
    return Mesh(v, f, n), extra


def _adaptive_mesh(
    surfaces: list[NurbsSurface],
    eps: float,
    max_triangles: int,
    two_sided: bool = False,
    threads: int = 1,
    first: dict[int, Callable[[], Any]] | None = None,
) -> tuple[Mesh, dict[str, Any]]:
    """Adaptive rows per patch, conforming boundaries, one welded mesh.

    ``first`` maps a patch index to a function giving that patch's first result
    (an incremental update: unchanged patches keep theirs, changed ones refine
    their previous rows); the others are built from scratch.
    """
    pinned = len(surfaces) > 1  # two-sided: shared patch boundaries stay on the surface
    first = first or {}
    kernel = proof_threads(len(surfaces), threads)

    def build(s: NurbsSurface, forced=None, transposed=None):
        try:
            return adaptive.adaptive_rows(
                s, eps, max_triangles, forced, transposed, two_sided, pinned, kernel
            )
        except adaptive.NotConverged:
            raise AdaptiveNotConverged(
                f"eps: the adaptive method left pieces unproven after {adaptive.MAX_ROUNDS} "
                f"refinement rounds at eps {eps:g}; method 'global' certifies by construction"
            ) from None
        except adaptive.OverBudget as exc:
            # the adaptive count is only known by building it; the global-spacing count
            # is exact and cheap, and adaptive meshes have fewer triangles in practice
            bounds = [derivative_bounds(t) for t in surfaces]

            def estimate(e: float) -> int:
                return 2 * sum(
                    global_spacing.predicted_cells(t, e, "global", b)
                    for t, b in zip(surfaces, bounds, strict=True)
                )

            raise TriangleBudgetError(
                exc.triangles,
                max_triangles,
                eps,
                smallest_fitting_eps(estimate, eps, max_triangles),
                about=True,
            ) from None

    def start(i: int):
        return first[i]() if i in first else build(surfaces[i])

    def refit(s: NurbsSurface, forced, previous):
        # the previous rows with the new boundary vertices; from scratch if that fails
        try:
            return adaptive.with_forced(
                s, *previous, forced, eps, max_triangles, two_sided, pinned, kernel
            )
        except adaptive.OverBudget:
            return build(s, forced, previous[1])

    results = parallel_map(start, [(i,) for i in range(len(surfaces))], threads)
    if len(surfaces) > 1:
        results = _conform_boundaries(surfaces, results, refit, threads=threads)
    verts, faces, norms, border = [], [], [], []
    offset, bound, details = 0, 0.0, []
    for s, (rm, transposed) in zip(surfaces, results, strict=True):
        u, v = rm.params[:, 0], rm.params[:, 1]
        (u0, u1), (v0, v1) = s.domain_u, s.domain_v
        verts.append(rm.vertices)  # the positions the bounds were proven for
        norms.append(adaptive.vertex_normals(s, rm.params))
        faces.append(rm.faces + offset)
        border.append((u == u0) | (u == u1) | (v == v0) | (v == v1))
        offset += len(u)
        bound = max(bound, float(rm.bounds.max()))
        details.append(
            {
                "rows": rm.rows,
                "refinement_rounds": rm.rounds,
                "fill": rm.fill,
                "rows_along": "u" if transposed else "v",
            }
        )
    v, f, n = np.concatenate(verts), np.concatenate(faces), np.concatenate(norms)
    scale = float(np.linalg.norm(v.max(0) - v.min(0))) or 1.0
    v, f, n = weld(v, f, n, np.concatenate(border), WELD_TOLERANCE * scale)
    v, f, n = drop_unreferenced(v, f, n)
    n = fill_missing_normals(v, f, n)
    bound += WELD_TOLERANCE * scale  # welding moves vertices by at most this much
    extra = {"error_bound": bound, "certified": bound <= eps, "surfaces": details}
    mesh = Mesh(v, f, n)
    mesh.parts = AdaptiveParts(results, eps, two_sided, max_triangles)
    return mesh, {**extra, "two_sided": two_sided}


@dataclass(frozen=True)
class AdaptiveParts:
    """Per-patch row meshes behind an adaptive mesh (what :mod:`tessellator.incremental`
    starts from): ``results[i] = (RowMesh, rows_along_u)`` for patch i."""

    results: list
    eps: float
    two_sided: bool
    max_triangles: int


#: The tessellation methods: name -> builder ``(surfaces, eps, max_triangles) -> (Mesh, stats)``.
#: The names are the wire contract :data:`protocol.tessellation.METHOD_NAMES`.
BUILDERS: dict[str, Callable[[list[NurbsSurface], float, int], tuple[Mesh, dict[str, Any]]]] = {
    "adaptive": _adaptive_mesh,
    "global": lambda surfaces, eps, budget: _grid_mesh(surfaces, eps, "global", budget),
    "paper": lambda surfaces, eps, budget: _grid_mesh(surfaces, eps, "paper", budget),
}
#: The method names, in the order users see them (``METHODS[0]`` is the default).
METHODS = tuple(BUILDERS)
if METHODS != METHOD_NAMES or METHODS[0] != DEFAULT_METHOD:
    raise ImportError(
        f"tessellator.api: METHODS {METHODS} must equal protocol.tessellation.METHOD_NAMES "
        f"{METHOD_NAMES} and start with DEFAULT_METHOD {DEFAULT_METHOD!r}"
    )

SIDES = ("u0", "u1", "v0", "v1")


def _side_values(s: NurbsSurface, params: np.ndarray, side: str) -> np.ndarray:
    (u0, u1), (v0, v1) = s.domain_u, s.domain_v
    if side[0] == "u":
        return params[params[:, 0] == (u0 if side == "u0" else u1), 1]
    return params[params[:, 1] == (v0 if side == "v0" else v1), 0]


def _side_net(s: NurbsSurface, side: str) -> tuple[np.ndarray, np.ndarray]:
    """The homogeneous Bezier nets ``(segments, degree + 1, 4)`` of one boundary side
    curve of ``s`` and their parameter intervals ``(segments, 2)`` (the side's own
    parameter: v on the u-sides, u on the v-sides)."""
    bp = adaptive.surface_patches(s)
    nets = bp.nets
    if side == "u0":
        return nets[0, :, 0], bp.v_intervals
    if side == "u1":
        return nets[-1, :, -1], bp.v_intervals
    if side == "v0":
        return nets[:, 0, :, 0], bp.u_intervals
    return nets[:, -1, :, -1], bp.u_intervals


def shared_sides(surfaces: list[NurbsSurface]) -> dict[tuple[int, str], list[tuple]]:
    """Boundary sides that are *the same curve* on two patches, found exactly.

    Returns ``{(i, side): [(j, side_j, reversed, lo + hi), ...]}``: side ``side`` of
    patch i and side ``side_j`` of patch j have bitwise identical homogeneous Bezier
    nets over identical parameter intervals, in the same order (``reversed`` False:
    parameter t on j is t on i) or in the opposite order (True: t on j is
    ``lo + hi - t`` on i, with ``lo + hi`` the sum of the interval ends, and the
    mirrored intervals are checked to be exactly j's). So every point of j's side is
    the point of i's side at the mapped parameter (exact arithmetic). Sides whose
    control points all coincide (collapsed, a pole) are never listed: every parameter
    gives the same point there.
    """
    keys: dict[bytes, list[tuple[int, str]]] = {}
    nets: dict[tuple[int, str], tuple[np.ndarray, np.ndarray]] = {}
    for i, s in enumerate(surfaces):
        for side in SIDES:
            net, iv = _side_net(s, side)
            xyz = net[..., :3] / net[..., 3:]
            if np.ptp(xyz.reshape(-1, 3), axis=0).max() == 0.0:
                continue  # collapsed
            net = np.ascontiguousarray(net)
            nets[(i, side)] = (net, np.ascontiguousarray(iv))
            keys.setdefault(net.tobytes() + iv.tobytes(), []).append((i, side))
    out: dict[tuple[int, str], list[tuple]] = {}
    for (i, side), (net, iv) in nets.items():
        total = float(iv[0, 0] + iv[-1, 1])
        mirrored = np.ascontiguousarray((total - iv)[::-1, ::-1])
        rev = np.ascontiguousarray(net[::-1, ::-1])
        same = keys.get(net.tobytes() + iv.tobytes(), [])
        backwards = keys.get(rev.tobytes() + mirrored.tobytes(), [])
        found = [(j, sj, False, total) for j, sj in same]
        found += [(j, sj, True, total) for j, sj in backwards]
        found = [f for f in found if f[0] != i]
        if found:
            out[(i, side)] = found
    return out


class _RowSet:
    """A set of points (n, 3) for exact membership tests: ``contains(q)`` is True only
    for rows bitwise equal to a member (a 64-bit hash of the bits finds candidates,
    then the rows are compared; a hash collision can only give a False)."""

    def __init__(self, points: np.ndarray):
        self.points = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
        h = _row_hash(self.points)
        self.order = np.argsort(h, kind="stable")
        self.hashes = h[self.order]

    def contains(self, queries: np.ndarray) -> np.ndarray:
        q = np.ascontiguousarray(queries, dtype=np.float64).reshape(-1, 3)
        if len(self.hashes) == 0 or len(q) == 0:
            return np.zeros(len(q), bool)
        h = _row_hash(q)
        k = np.minimum(np.searchsorted(self.hashes, h), len(self.hashes) - 1)
        hit = self.hashes[k] == h
        hit[hit] = np.all(self.points[self.order[k[hit]]] == q[hit], axis=1)
        return hit

    def union(self, points: np.ndarray) -> _RowSet:
        return _RowSet(np.concatenate([self.points, points]))


def _row_hash(points: np.ndarray) -> np.ndarray:
    """(n,) uint64 hash of the bit patterns of each row (n, 3) (equal rows, equal hash;
    -0.0 and 0.0 differ, which only makes a membership test say False)."""
    bits = points.view(np.uint64)
    h = bits[:, 0] * np.uint64(0x9E3779B97F4A7C15)
    h ^= (bits[:, 1] + np.uint64(0x632BE59BD9B4E019)) * np.uint64(0xBF58476D1CE4E5B9)
    h ^= (bits[:, 2] + np.uint64(0x94D049BB133111EB)) * np.uint64(0x94D049BB133111EB)
    return h ^ (h >> np.uint64(31))


def _conform_boundaries(surfaces, results, refit, rounds: int = 12, threads: int = 1):
    """Make patches that share boundary curves share their boundary vertices.

    Every boundary vertex of one patch that lies on a boundary side of another
    (within the weld tolerance, found by Newton on the side curve) becomes a
    forced vertex of that side, and the patch is refitted with it
    (``refit(surface, forced, previous result)``: its rows with the forced vertices
    added, re-proven where they changed), until no side gains a vertex: then the
    shared curves carry the same vertices from both sides and welding closes them
    without T-junctions. Every boundary vertex is looked up once: after the first
    round only the vertices that refitted patches gained are new (the ones seen
    before are in the forced sets already, and refits only add vertices).

    Shortcuts skip the search where its answer is known: a side that is bitwise the
    same curve as a side of another patch (:func:`shared_sides`) takes that patch's
    vertices on it by their parameters (mapped exactly); a point outside a side's
    control-hull box cannot lie on it; and a point that is bitwise one of the patch's
    own boundary vertices is one of its vertices already (the search could only add a
    second vertex at the same place, e.g. another parameter of a collapsed pole side,
    which welding merges anyway). Every other point still goes through the search.
    """
    scale = max(s.scale() for s in surfaces)
    tol = WELD_TOLERANCE * scale
    partners = shared_sides(surfaces)
    n = len(surfaces)
    boxes = [[_side_box(s, side, tol) for side in SIDES] for s in surfaces]
    side_lo = np.array([[b[0] for b in row] for row in boxes])  # (patches, 4, 3)
    side_hi = np.array([[b[1] for b in row] for row in boxes])
    forced: list[dict[str, np.ndarray]] = [{} for _ in surfaces]
    boundary: list[np.ndarray] = [np.empty((0, 3))] * len(surfaces)
    new: list[np.ndarray] = [np.empty((0, 3))] * len(surfaces)  # not yet looked up
    new_params: list[np.ndarray] = [np.empty((0, 2))] * len(surfaces)
    seen: list[_RowSet] = [_RowSet(np.empty((0, 3)))] * len(surfaces)
    fresh = list(range(len(surfaces)))  # patches whose boundary vertices are new
    for _ in range(rounds):
        for i in fresh:
            s, rm = surfaces[i], results[i][0]
            (u0, u1), (v0, v1) = s.domain_u, s.domain_v
            p = rm.params
            on = (p[:, 0] == u0) | (p[:, 0] == u1) | (p[:, 1] == v0) | (p[:, 1] == v1)
            # boundary vertices lie on the surface (two-sided meshes of several patches
            # pin them there): the proven positions are the surface points
            boundary[i] = rm.vertices[on]
            unseen = ~seen[i].contains(boundary[i])
            new[i], new_params[i] = boundary[i][unseen], p[on][unseen]
            seen[i] = seen[i].union(new[i])
        # every new vertex of the round in one array: position, owner, and on which of
        # its owner's sides it lies (bit k: SIDES[k])
        pts = np.concatenate([new[j] for j in fresh])
        owner = np.repeat(fresh, [len(new[j]) for j in fresh])
        bits = np.concatenate(
            [
                sum(_on_side(surfaces[j], new_params[j], side) << k for k, side in enumerate(SIDES))
                for j in fresh
            ]
        ).astype(np.int64)
        # (patches, 4, points): which new points lie in each side's control hull box
        # (only those can be on the side)
        inbox = np.all(
            (pts[None, None] >= side_lo[:, :, None]) & (pts[None, None] <= side_hi[:, :, None]),
            axis=3,
        )
        # sides with anything to look at: another patch's point in the box, or a fresh
        # exact partner (a point in neither can give the side nothing)
        others_in_box = np.any(inbox & (owner[None, None, :] != np.arange(n)[:, None, None]), 2)
        fresh_set = set(fresh)
        rebuild = []
        for i, s in enumerate(surfaces):
            span = max(s.domain_u[1] - s.domain_u[0], s.domain_v[1] - s.domain_v[0])
            grew = False
            mine_i = owner == i
            for k, side in enumerate(SIDES):
                if not others_in_box[i, k] and not any(
                    m[0] in fresh_set for m in partners.get((i, side), [])
                ):
                    continue
                found = []
                # points the exact transfer covers are not searched again
                skip = mine_i.copy()
                for j, side_j, reverse, total in partners.get((i, side), []):
                    if j not in fresh_set:
                        continue
                    on_j = _on_side(surfaces[j], new_params[j], side_j)
                    t = _side_param(new_params[j][on_j], side_j)
                    found.append(total - t if reverse else t)
                    skip |= (owner == j) & ((bits >> SIDES.index(side_j)) & 1).astype(bool)
                cand = inbox[i, k] & ~skip
                if cand.any():
                    others = pts[cand]
                    others = others[~seen[i].contains(others)]  # own: vertices already
                    if len(others):
                        found.append(adaptive.boundary_side_params(s, side, others, tol))
                t = np.concatenate(found) if found else np.empty(0)
                if not t.size:
                    continue
                lo_t, hi_t = s.domain_v if side[0] == "u" else s.domain_u
                t = np.clip(t, lo_t, hi_t)
                have = np.concatenate(
                    [_side_values(s, results[i][0].params, side), forced[i].get(side, np.empty(0))]
                )
                if have.size:
                    t = t[_distance_to_sorted(t, np.sort(have)) > 1e-12 * span]
                if t.size:
                    forced[i][side] = np.unique(np.concatenate([forced[i].get(side, []), t]))
                    grew = True
            if grew:
                rebuild.append(i)
        if not rebuild:
            break
        # every refit of a round uses the boundaries from before it: independent
        redone = parallel_map(
            refit, [(surfaces[i], forced[i], results[i]) for i in rebuild], threads
        )
        for i, r in zip(rebuild, redone, strict=True):
            results[i] = r
        fresh = rebuild
    return results


def _distance_to_sorted(x: np.ndarray, values: np.ndarray) -> np.ndarray:
    """(n,) distance of each x to the nearest entry of the sorted, non-empty ``values``."""
    k = np.searchsorted(values, x)
    left = values[np.maximum(k - 1, 0)]
    right = values[np.minimum(k, len(values) - 1)]
    return np.minimum(np.abs(x - left), np.abs(x - right))


def _side_box(s: NurbsSurface, side: str, tol: float) -> tuple[np.ndarray, np.ndarray]:
    """A box containing boundary side ``side`` of ``s``, grown by ``tol``: the box of its
    Bezier control points (rational convex hull property; weights > 0), or all of
    space if some weight is not positive."""
    net, _ = _side_net(s, side)
    w = net[..., 3]
    if np.any(w <= 0):
        return np.full(3, -np.inf), np.full(3, np.inf)
    xyz = (net[..., :3] / w[..., None]).reshape(-1, 3)
    return xyz.min(0) - tol, xyz.max(0) + tol


def _on_side(s: NurbsSurface, params: np.ndarray, side: str) -> np.ndarray:
    """(n,) bool: which parameter pairs (n, 2) lie on boundary side ``side`` of ``s``."""
    (u0, u1), (v0, v1) = s.domain_u, s.domain_v
    fixed = {"u0": u0, "u1": u1, "v0": v0, "v1": v1}[side]
    return params[:, 0 if side[0] == "u" else 1] == fixed


def _side_param(params: np.ndarray, side: str) -> np.ndarray:
    """The parameter along side ``side`` of parameter pairs (n, 2) on it."""
    return params[:, 1] if side[0] == "u" else params[:, 0]


def parallel_map(fn: Callable[..., Any], args: list[tuple], threads: int) -> list[Any]:
    """``[fn(*a) for a in args]``, on up to ``threads`` threads (the kernels release the GIL)."""
    if threads <= 1 or len(args) <= 1:
        return [fn(*a) for a in args]
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(max_workers=min(threads, len(args))) as pool:
        return list(pool.map(lambda a: fn(*a), args))


def proof_threads(patches: int, threads: int) -> int:
    """numba threads for the proof kernel of one patch: all ``threads`` for a one-patch
    object, 1 when ``threads`` already run the patches side by side (no nesting)."""
    return threads if patches <= 1 else 1


def default_threads() -> int:
    """Threads for the patches of a multi-patch object: the machine's cores (at most 8).

    The HTTP service passes ``threads=1``: its worker processes take one core each.
    """
    return max(1, min(8, os.cpu_count() or 1))


def tessellate(
    surface: Any,
    eps: float,
    method: str = DEFAULT_METHOD,
    max_triangles: int = DEFAULT_MAX_TRIANGLES,
    measure: bool = False,
    two_sided: bool = False,
    threads: int | None = None,
) -> Mesh:
    """Tessellate a NURBS surface (or a list of surfaces, into one mesh) to tolerance ``eps``.

    Parameters
    ----------
    surface : NurbsSurface, protocol.SurfaceModel, wire-format dict, or a list of them
    eps : float > 0, the tolerance in model units
    method : "adaptive" (certified adaptive rows, :mod:`tessellator.adaptive`), "global"
        (certified global spacing, :mod:`tessellator.global_spacing`) or "paper" (the
        study's step, not certified)
    max_triangles : int, budget checked before any mesh array is allocated
    measure : also run :func:`tessellator.measure.measure` and add ``measured_error``
    two_sided : adaptive only: move vertices off the surface along the normal so the
        triangles straddle it (about half the triangles; the bound stays two-sided and
        certified, see :mod:`tessellator.two_sided`)
    threads : patches of a multi-patch object tessellated in parallel on this many
        threads, or a one-patch object's proofs on this many numba threads (default
        :func:`default_threads`, capped by ``NUMBA_NUM_THREADS``; 1 = sequential: the
        service's one-core workers)

    Returns
    -------
    Mesh whose ``stats["error_bound"]`` bounds the two-sided Hausdorff distance
    to the surface by theorem (``stats["certified"]`` says whether it is <= eps).

    Raises
    ------
    TessellationError (bad eps / method), TriangleBudgetError (over budget).
    """
    eps = check_eps(eps)
    try:
        check_method(method)
    except ValueError as exc:
        raise TessellationError(f"method: {exc}") from None
    if not isinstance(max_triangles, int) or max_triangles < 1:
        raise TessellationError(f"max_triangles: must be a positive integer, got {max_triangles!r}")
    surfaces = as_surfaces(surface)
    size = max(
        float(np.linalg.norm(np.ptp(s.control_points.reshape(-1, 3), axis=0))) for s in surfaces
    )
    if size == 0.0:
        raise TessellationError(
            "control_points: all control points coincide; the surface is "
            "a single point and has no triangles"
        )
    if eps < MIN_RELATIVE_EPS * size:
        raise TessellationError(
            f"eps: {eps:g} is below {MIN_RELATIVE_EPS:g} of the object's size "
            f"({size:g}); float64 geometry cannot certify that"
        )
    if two_sided and method != "adaptive":
        raise TessellationError(
            f"two_sided: only the adaptive method moves vertices off the surface, got {method!r}"
        )
    threads = default_threads() if threads is None else threads
    if not isinstance(threads, int) or threads < 1:
        raise TessellationError(f"threads: must be a positive integer, got {threads!r}")
    start = time.perf_counter()
    if method == "adaptive":
        mesh, extra = _adaptive_mesh(surfaces, eps, max_triangles, bool(two_sided), threads)
    else:
        mesh, extra = BUILDERS[method](surfaces, eps, max_triangles)
    return finish(mesh, extra, surfaces, method, eps, time.perf_counter() - start, measure)


def finish(
    mesh: Mesh,
    extra: dict[str, Any],
    surfaces: list[NurbsSurface],
    method: str,
    eps: float,
    seconds: float,
    measure: bool = False,
) -> Mesh:
    """Attach the statistics every tessellation reports (and the measured error)."""
    mesh.stats = {
        "method": method,
        "eps": eps,
        "triangles": mesh.triangles,
        "vertices": int(mesh.vertices.shape[0]),
        **extra,
        "seconds": seconds,
        **triangle_quality(mesh.vertices, mesh.faces),
    }
    if measure:
        from tessellator.measure import measure as measure_error

        report = measure_error(surfaces, mesh)
        mesh.stats["measured_error"] = report.hausdorff
        mesh.stats["measure"] = report.to_dict()
    return mesh
