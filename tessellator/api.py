"""The tessellator's front door: :func:`tessellate` for one surface or a multi-patch object."""

from __future__ import annotations

import itertools
import math
import os
import time
import weakref
from collections.abc import Callable
from concurrent.futures import Executor, ThreadPoolExecutor
from contextlib import AbstractContextManager, nullcontext
from dataclasses import dataclass
from typing import Any

import numba as nb
import numpy as np

from protocol.errors import UserError
from protocol.surface import MIN_RELATIVE_SPAN, too_close_knots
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
#: Multi-patch conformity refits insert a side's forced vertices in two halves
#: (fewer triangles than all at once, see ``_adaptive_mesh``) after independent first
#: builds (updates, SEQUENTIAL_FORCED False); after builds in turn, whose refits add a
#: few vertices a side, at once unless IN_TURN_STAGED (patches32 one- and two-sided at
#: eps 0.05-0.002: bitwise the same meshes with half the refit calls, ~2 ms less at eps
#: 0.01; six wobbled copies, tests/test_multi_direction.py, at 0.01 and 0.003: 8 of 12
#: the same, the others 2-18 triangles more, 56,252 against 56,210 in all)
STAGED_REFIT = True
IN_TURN_STAGED = False
#: First builds of a multi-patch object run patch by patch, each taking the vertices its
#: neighbours built before it have on their shared sides (``_build_in_turn``); False:
#: independent builds (in parallel), then conformity refits
SEQUENTIAL_FORCED = True
#: True: one-sided builds go from the patch expected densest to the sparsest
#: (``_density_proxy``); two-sided ones (and all with False) in the order of the surfaces.
#: The order moves the meshes a lot: patches32 one-sided has 1,774 triangles at eps 0.01
#: dense first (2,022 in order) with 13 refits (13), 8,828 at 0.002 (11,242) with 12
#: (32), all certified and closed (random orders: 1,942-2,380 at 0.01); two-sided it has
#: 1,594 at 0.01 (1,190 in order) and 5,930 at 0.002 (5,842), hence one-sided only
DENSE_FIRST = True
#: The conformity refits of one round run on the ``threads`` of :func:`tessellate`; False:
#: in turn. A refit is a row build, mostly Python holding the GIL: on 2 cores, patches32
#: at eps 0.01 took 112.6 ms in turn against 116.1 ms on 2 threads (medians of 15,
#: idle), 147 ms against 176 ms with the cores shared (of 21), bitwise the same mesh
PARALLEL_REFITS = False
#: Multi-patch objects: the Bezier nets of single clamped Bezier patches of one net shape
#: in one pass (:func:`adaptive.surface_patches_many`) instead of one surface at a time
BATCH_NETS = True
#: One-sided first builds of a single Bezier patch with forced boundary values take
#: their row direction from those values (:func:`forced_direction`) instead of
#: adaptive_rows' choice (a coarse sampling and a placement in each direction)
FORCED_DIRECTION = True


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


#: too_close_knots by the knot vector's bytes (the patches of a model share a few vectors)
_KNOT_GAPS: dict[bytes, float | None] = {}
_KNOT_GAPS_KEEP = 256


def check_knot_gaps(s: NurbsSurface, index: int | None = None) -> None:
    """The wire format's ``knots_gap`` rule for surfaces built in Python (which skip that
    validation): a 1e-16 span makes the sampled derivatives cancellation noise, and the
    adaptive placement then asks for millions of rows (memory runs out, not a bound)."""
    for name, knots in (("knots_u", s.knots_u), ("knots_v", s.knots_v)):
        key = np.ascontiguousarray(knots, dtype=np.float64).tobytes()
        if key in _KNOT_GAPS:
            gap = _KNOT_GAPS[key]
        else:
            if len(_KNOT_GAPS) >= _KNOT_GAPS_KEEP:
                _KNOT_GAPS.clear()
            gap = _KNOT_GAPS[key] = too_close_knots(knots)
        if gap is not None:
            where = f"surfaces[{index}].{name}" if index is not None else name
            raise TessellationError(
                f"{where}: distinct knots closer than {MIN_RELATIVE_SPAN:g} of the knot range "
                f"({gap:g}): merge them into one knot of higher multiplicity"
            )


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
    normals: dict[int, tuple[Any, np.ndarray]] | None = None,
) -> tuple[Mesh, dict[str, Any]]:
    """Adaptive rows per patch, conforming boundaries, one welded mesh.

    ``first`` maps a patch index to a function giving that patch's first result
    (an incremental update: unchanged patches keep theirs, changed ones refine
    their previous rows); the others are built from scratch. ``normals`` maps a
    patch index to ``(row mesh, its vertex normals)`` known from before (an update's
    unchanged patches, :attr:`AdaptiveParts.normals`): a patch whose final result
    is that very row mesh keeps them (the normals depend on the surface's Bezier
    nets, domain and the parameters only, all the same), the others are computed.
    Without ``first``, a multi-patch object's patches are built in turn, each around its earlier
    neighbours' boundary vertices (:func:`_build_in_turn`; sequential, but most of a
    build is Python holding the GIL, so threads gained little there), then
    :func:`_conform_boundaries` closes what is left on its thread pool.
    """
    pinned = len(surfaces) > 1  # two-sided: shared patch boundaries stay on the surface
    stacked = None  # the side tables of all patches as arrays, if one group had them all
    if pinned and BATCH_NETS:
        # the side tables from the same stacks (shared_sides and the conformity use them)
        stacked = _side_tables_many(surfaces, adaptive.surface_patches_many(surfaces))
    first = first or {}
    kernel = proof_threads(len(surfaces), threads)

    def rows(s: NurbsSurface, forced=None, transposed=None):
        return adaptive.adaptive_rows(
            s, eps, max_triangles, forced, transposed, two_sided, pinned, kernel
        )

    def build(s: NurbsSurface, forced=None, transposed=None):
        try:
            return rows(s, forced, transposed)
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
            # every other value first, then all: the first refit refines the rows next to
            # a side for half its new vertices before the rest arrive (all at once zips a
            # dense boundary row to a sparse one and ends with more triangles: patches32
            # has 4,676 at eps 0.01 this way, 4,792 all at once, 4,740 with the previous
            # round-by-round conformity; it costs about 10 % more time than all at once)
            if staged and any(len(v) > 1 for v in forced.values()):
                half = {k: v[::2] for k, v in forced.items()}
                previous = adaptive.with_forced(
                    s, *previous, half, eps, max_triangles, two_sided, pinned, kernel
                )
            return adaptive.with_forced(
                s, *previous, forced, eps, max_triangles, two_sided, pinned, kernel
            )
        except adaptive.OverBudget:
            return build(s, forced, previous[1])

    def build_in_direction(s: NurbsSurface, forced=None, transposed=None):
        # a direction from the neighbours (forced_direction) that does not fit the
        # budget or converge: adaptive_rows' own choice, which tries the other one too
        if transposed is not None:
            try:
                return rows(s, forced, transposed)
            except adaptive.OverBudget:  # NotConverged too
                pass
        return build(s, forced)

    staged = STAGED_REFIT
    with thread_pool(threads, len(surfaces)) as pool:
        if SEQUENTIAL_FORCED and len(surfaces) > 1 and not first:
            staged = STAGED_REFIT and IN_TURN_STAGED
            one_sided = not two_sided
            if one_sided and FORCED_DIRECTION:
                results = _build_in_turn(surfaces, build_in_direction, DENSE_FIRST, True)
            else:
                results = _build_in_turn(surfaces, build, DENSE_FIRST and one_sided)
        else:
            results = parallel_map(start, [(i,) for i in range(len(surfaces))], threads, pool)
        if len(surfaces) > 1:
            results = _conform_boundaries(
                surfaces, results, refit, threads=threads, pool=pool, stacked=stacked
            )
    v, f, border, bound = _joined(surfaces, [rm for rm, _ in results])
    details = [
        {
            "rows": rm.rows,
            "refinement_rounds": rm.rounds,
            "fill": rm.fill,
            "rows_along": "u" if transposed else "v",
        }
        for rm, transposed in results
    ]
    per_patch = _patch_normals(surfaces, results, normals or {})
    n = np.concatenate(per_patch)
    # v.max(0) - v.min(0) from a row per coordinate (numpy's reduction across the 3
    # columns costs ~30 ns a vertex: ~75 us for patches32's 1,321, ~6 us this way), the
    # ufuncs' reductions without ndarray.max's wrapper, and np.linalg.norm of a vector as
    # what it computes, sqrt(d.dot(d)) (the same bits, ~1.5 us less)
    xyz = np.ascontiguousarray(v.T)
    d = np.maximum.reduce(xyz, axis=1) - np.minimum.reduce(xyz, axis=1)
    scale = math.sqrt(d.dot(d)) or 1.0
    v, f, n = weld(v, f, n, border, WELD_TOLERANCE * scale)
    v, f, n = drop_unreferenced(v, f, n)
    n = fill_missing_normals(v, f, n)
    bound += WELD_TOLERANCE * scale  # welding moves vertices by at most this much
    extra = {"error_bound": bound, "certified": bound <= eps, "surfaces": details}
    mesh = Mesh(v, f, n)
    mesh.parts = AdaptiveParts(results, eps, two_sided, max_triangles, per_patch)
    return mesh, {**extra, "two_sided": two_sided}


def _joined(surfaces: list[NurbsSurface], meshes: list) -> tuple:
    """The row meshes of all patches as one: vertices (the positions the bounds were
    proven for), faces (offset per patch), which vertices lie on their patch's domain
    boundary (the weld's candidates) and the largest bound (0 if none; the builds
    accept only meshes whose bounds are all <= eps, so no NaN). Several patches in one
    pass each (the domains repeated per vertex): the same arrays as patch by patch."""
    if len(meshes) == 1:
        rm, s = meshes[0], surfaces[0]
        u, v = rm.params[:, 0], rm.params[:, 1]
        (u0, u1), (v0, v1) = s.domain_u, s.domain_v
        border = (u == u0) | (u == u1) | (v == v0) | (v == v1)
        bound = max(0.0, float(rm.bounds.max())) if len(rm.bounds) else 0.0
        return rm.vertices.copy(), rm.faces.copy(), border, bound  # copies, as joined
    counts = np.array([len(rm.params) for rm in meshes], np.int64)
    face_counts = np.array([len(rm.faces) for rm in meshes], np.int64)
    starts = np.zeros(len(meshes), np.int64)
    np.cumsum(counts[:-1], out=starts[1:])
    v = np.concatenate([rm.vertices for rm in meshes])
    f = np.concatenate([rm.faces for rm in meshes], dtype=np.int64)
    f += np.repeat(starts, face_counts)[:, None]  # (in place: a fresh array)
    # the parameters and the domains repeated per vertex a row each (u, w; u0, u1, v0,
    # v1): the comparisons run along contiguous rows, not down strided columns
    u, w = np.ascontiguousarray(np.concatenate([rm.params for rm in meshes]).T)
    sides = np.repeat(np.array([_domain(s) for s in surfaces]).T, counts, axis=1)
    border = (u == sides[0]) | (u == sides[1]) | (w == sides[2]) | (w == sides[3])
    bounds = np.concatenate([rm.bounds for rm in meshes])
    bound = max(0.0, float(bounds.max())) if len(bounds) else 0.0
    return v, f, border, bound


def _domain(s: NurbsSurface) -> np.ndarray:
    """(4,) ``u0, u1, v0, v1``: the side values of :func:`_side_table` where it is kept."""
    got = s._cache.get("side_table")
    return got[0] if got is not None else np.array([*s.domain_u, *s.domain_v])


def _patch_normals(
    surfaces: list[NurbsSurface], results: list, known: dict[int, tuple[Any, np.ndarray]]
) -> list[np.ndarray]:
    """Per patch, the vertex normals (n_i, 3) of its row mesh ``results[i][0]``: those
    of ``known[i]`` where it holds that same row mesh object, the others computed in
    one :func:`adaptive.vertex_normals_many` pass (bitwise per surface)."""
    out: list[np.ndarray | None] = [
        known[i][1] if i in known and known[i][0] is rm else None
        for i, (rm, _) in enumerate(results)
    ]
    todo = [i for i, got in enumerate(out) if got is None]
    if todo:
        computed = adaptive.vertex_normals_many(
            [surfaces[i] for i in todo], [results[i][0].params for i in todo]
        )
        at = 0
        for i in todo:  # views, as np.split gives (one surface: the whole array)
            size = len(results[i][0].params)
            out[i] = computed if len(todo) == 1 else computed[at : at + size]
            at += size
    return out


def _build_in_turn(
    surfaces: list[NurbsSurface], build, dense_first: bool = False, directions: bool = False
) -> list:
    """Every patch built from scratch in turn (``build(surface, forced)``), each with
    the boundary vertices that the patches built before it have on the sides it shares
    with them exactly (:func:`shared_sides`, mapped by parameter) forced onto those
    sides: its rows are placed around them from the start. A later patch only adds
    boundary vertices where its own density needs more, so the refits of
    :func:`_conform_boundaries` have little left to do, and a boundary carries about
    the vertices one side needs instead of the union of both sides' own placements
    (which the ring of patches then passed on around the object: patches32 at eps
    0.01 had 4,676 triangles that way, 2,190 this way, and a third of the proofs).
    ``directions``: ``build(surface, forced, transposed)`` with the row direction of
    :func:`forced_direction` (None: adaptive_rows chooses)."""
    partners = shared_sides(surfaces)
    n = len(surfaces)
    order = (
        np.argsort(-_density_proxy(surfaces), kind="stable").tolist() if dense_first else range(n)
    )
    results: list = [None] * n
    # per built patch whose values a later one asked for: its values on each side, flat
    # with node offsets (a patch all of whose partners were built before it has none)
    on_sides: list = [None] * n
    fixed = [_side_table(s)[0][None] for s in surfaces]  # (1, 4) side values
    one = np.zeros(1, bool)  # _boundary_values' "fresh": no vertex lists wanted
    none = np.empty((0, 3))  # (nor vertices)
    sizes = np.zeros(2, np.int64)  # one patch's params: [0, len]
    index = SIDE_INDEX
    for i in order:
        s = surfaces[i]
        forced: dict[str, list] = {}
        mapped: set[str] = set()  # sides with a part run backwards
        for side in SIDES:
            for j, side_j, reverse, total in partners.get((i, side), ()):
                if results[j] is None:  # not built before i
                    continue
                if on_sides[j] is None:
                    p = results[j][0].params
                    sizes[1] = len(p)
                    values, start = _boundary_values(p, sizes, fixed[j], one, none)[:2]
                    on_sides[j] = values, start.tolist()  # Python ints: quicker slices
                values, start = on_sides[j]
                m = index[side_j]
                t = values[start[m] : start[m + 1]]  # sorted, distinct
                if reverse:  # run backwards it stays sorted (non-decreasing after rounding)
                    t = (total - t)[::-1]
                    mapped.add(side)
                forced.setdefault(side, []).append(t)
        # one part as it is (sorted, distinct: _sorted_distinct would only copy it)
        sides = {
            k: v[0].copy() if len(v) == 1 and k not in mapped else _sorted_distinct(v)
            for k, v in forced.items()
        }
        if directions:
            results[i] = build(s, sides or None, forced_direction(s, sides))
        else:
            results[i] = build(s, sides or None)
    return results


def _sorted_distinct(parts: list[np.ndarray]) -> np.ndarray:
    """``np.unique(np.concatenate(parts))`` for parts that are each sorted: one part is
    only thinned of repeats (the same sorted distinct values; NaN-free parameters)."""
    t = parts[0] if len(parts) == 1 else np.sort(np.concatenate(parts))
    return adaptive.first_of_runs(t)  # a copy


def forced_direction(s: NurbsSurface, forced: dict[str, np.ndarray] | None) -> bool | None:
    """The row direction (``transposed`` of :func:`adaptive.adaptive_rows`) for a patch
    ``s`` built around ``forced`` boundary values, or None: adaptive_rows chooses (no
    forced values, or ``s`` is not a single Bezier patch).

    A forced v-value on a u-side ("u0", "u1") joins that side's boundary row when the
    rows run along v (``transposed`` False), but a forced u-value on a v-side becomes a
    whole new u-line there (the placement puts a line through it); with rows along u it
    is the other way round. So the rows run along the sides that carry more forced values
    (ties: along v). A heuristic: it moves triangle counts, never a bound. Measured
    (one-sided, against adaptive_rows' choice): patches32 342-1,770-8,756 triangles at
    eps 0.05-0.01-0.002 against 354-1,774-8,828, six wobbled copies 56,210 against 59,724
    in all (tests/test_multi_direction.py); on patches of several spans (split sphere,
    torus, bullet, hourglass) it lost up to 89 %, hence single Bezier patches only. It
    skips the choice's coarse sampling and two placements (10-14 ms of 50-85 ms)."""
    if not forced or not adaptive.single_bezier(s):
        return None
    on_u = on_v = 0
    for side, values in forced.items():  # keys: SIDES
        if side[0] == "u":
            on_u += len(values)
        else:
            on_v += len(values)
    return on_v > on_u


def _density_proxy(surfaces: list[NurbsSurface]) -> np.ndarray:
    """(n,) how densely each patch will be tessellated, roughly, for the build order of
    :func:`_build_in_turn` (a heuristic: it moves which patch goes first, never a
    bound): ``sqrt(D_uu D_vv) + D_uv`` with ``D_uu = p (p - 1) max |second u-difference
    of the control points|`` (the second derivative bound of a non-rational Bezier
    patch over its own span; the span lengths cancel in the cell count) and likewise
    D_vv, ``D_uv = p q max |mixed difference|``. On patches32 its rank correlation
    with the global method's predicted cells is 0.994, at a few microseconds a patch
    (the prediction: about 20 ms)."""
    out = np.empty(len(surfaces))
    # patches of one shape and degrees (most objects: patches32's 32) in one numpy pass
    groups: dict[tuple, list[int]] = {}
    for i, s in enumerate(surfaces):
        key = (s.control_points.shape, s.degree_u, s.degree_v)
        groups.setdefault(key, []).append(i)
    for (_, p, q), members in groups.items():
        nets = np.stack([surfaces[i].control_points for i in members])
        # the first differences once for all three (np.diff's steps: the same numbers)
        du = nets[:, 1:] - nets[:, :-1]
        dv = nets[:, :, 1:] - nets[:, :, :-1]
        d_uu = p * (p - 1) * _largest_norms(du[:, 1:] - du[:, :-1])
        d_vv = q * (q - 1) * _largest_norms(dv[:, :, 1:] - dv[:, :, :-1])
        d_uv = p * q * _largest_norms(du[:, :, 1:] - du[:, :, :-1])
        out[members] = np.sqrt(d_uu * d_vv) + d_uv
    return out


def _largest_norms(d: np.ndarray) -> np.ndarray:
    """(m,) the largest Euclidean norm of the vectors ``d[k]`` (m, ..., 3) (0 if none):
    the square root of the largest squared norm (sqrt is monotonic and correctly
    rounded: the same number as the largest root), the squares summed as
    ``sum(axis=-1)`` sums three, ``(x + y) + z``."""
    sq = d * d
    total = sq[..., 0] + sq[..., 1] + sq[..., 2]
    return np.sqrt(total.reshape(len(d), -1).max(axis=1, initial=0.0))


@dataclass(frozen=True)
class AdaptiveParts:
    """Per-patch row meshes behind an adaptive mesh (what :mod:`tessellator.incremental`
    starts from): ``results[i] = (RowMesh, rows_along_u)`` for patch i, and its vertex
    normals ``normals[i]`` (n_i, 3) before the weld (None: not kept)."""

    results: list
    eps: float
    two_sided: bool
    max_triangles: int
    normals: list | None = None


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
#: A side's position in :data:`SIDES`
SIDE_INDEX = {side: k for k, side in enumerate(SIDES)}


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

    Kept on the first surface object for the same list of surface objects (a
    tessellation asks twice: :func:`_build_in_turn`, :func:`_conform_boundaries`);
    callers must not change the returned dict.
    """
    key = tuple(id(s) for s in surfaces)
    hit = surfaces[0]._cache.get("shared_sides") if surfaces else None
    # ids identify objects only while they live: the weak references say they still do
    if hit is not None and hit[0] == key:
        if all(r() is s for r, s in zip(hit[1], surfaces, strict=True)):
            return hit[2]
    out, columns = _match_sides(surfaces)
    if surfaces:
        surfaces[0]._cache["shared_sides"] = (key, [weakref.ref(s) for s in surfaces], out)
        surfaces[0]._cache["shared_pairs"] = (out, columns)  # (see _shared_pairs)
    return out


def _shared_pairs(surfaces: list[NurbsSurface]) -> tuple[dict, tuple[np.ndarray, ...]]:
    """:func:`shared_sides` of ``surfaces`` and the :func:`_pair_columns` of its pairs
    ``(i, SIDE_INDEX[side], j, SIDE_INDEX[side_j], reversed, lo + hi)`` in its order
    (its items, each one's list), kept with the dict they were formed from (formed
    here only if :func:`shared_sides` did not form them with it)."""
    partners = shared_sides(surfaces)
    hit = surfaces[0]._cache.get("shared_pairs")
    if hit is not None and hit[0] is partners:
        return partners, hit[1]
    index = SIDE_INDEX
    pairs = [
        (i, index[side], j, index[side_j], reverse, total)
        for (i, side), found in partners.items()
        for j, side_j, reverse, total in found
    ]
    columns = _pair_columns(pairs)
    surfaces[0]._cache["shared_pairs"] = (partners, columns)
    return partners, columns


def carry_shared_sides(old: list[NurbsSurface], new: list[NurbsSurface]) -> bool:
    """Let :func:`shared_sides` of ``new`` answer with that of ``old`` (kept, or found
    once) when every side of every patch has bitwise the same Bezier nets, intervals
    and collapsed flag in both lists: :func:`_find_shared_sides` is a function of
    those bytes alone. An update that moves inner control points keeps every side
    (a patch whose Bezier nets are all unchanged keeps its sides), so it need not
    match the sides again. Returns whether it carried them."""
    if len(old) != len(new) or not new:
        return False
    for a, b in zip(old, new, strict=True):
        for x, y in zip(_side_geometry(a), _side_geometry(b), strict=True):
            if x[4] != y[4] or x[0].tobytes() != y[0].tobytes() or x[1].tobytes() != y[1].tobytes():
                return False
    found = shared_sides(old)
    refs = [weakref.ref(s) for s in new]
    new[0]._cache["shared_sides"] = (tuple(id(s) for s in new), refs, found)
    pairs = old[0]._cache.get("shared_pairs")
    if pairs is not None and pairs[0] is found:  # its columns: a function of the dict
        new[0]._cache["shared_pairs"] = pairs
    return True


def _find_shared_sides(surfaces: list[NurbsSurface]) -> dict[tuple[int, str], list[tuple]]:
    """:func:`shared_sides` without its cache (the bytes of :func:`_side_keys`)."""
    return _match_sides(surfaces)[0]


def _match_sides(surfaces: list[NurbsSurface]) -> tuple[dict, tuple[np.ndarray, ...]]:
    """:func:`_find_shared_sides` and the :func:`_pair_columns` of its pairs (see
    :func:`_shared_pairs`), from the same loop: the pairs' values are gathered flat as
    the dict's lists are formed (floats: the indices are small integers, exact)."""
    _side_tables_many(surfaces)
    keys: dict[bytes, list[tuple[int, str, int]]] = {}
    sides = []
    for i, s in enumerate(surfaces):
        for k, got in enumerate(_side_keys(s)):
            if got is None:  # collapsed
                continue
            sides.append((i, SIDES[k], k, got[2], got[0], got[1]))
            keys.setdefault(got[0], []).append((i, SIDES[k], k))
    out: dict[tuple[int, str], list[tuple]] = {}
    flat: list[float] = []  # per pair (i, k, j, m, reversed, lo + hi), in out's order
    none: list = []
    for i, side, k, total, key, back in sides:
        found = []
        for j, sj, m in keys[key]:
            if j != i:
                found.append((j, sj, False, total))
                flat += (i, k, j, m, 0.0, total)
        for j, sj, m in keys.get(back, none):
            if j != i:
                found.append((j, sj, True, total))
                flat += (i, k, j, m, 1.0, total)
        if found:
            out[(i, side)] = found
    return out, _flat_pair_columns(np.array(flat, np.float64))


class _RowSet:
    """A set of rows (n, c) for exact membership tests: ``contains(q)`` is True only
    for rows bitwise equal to a member (a 64-bit hash of the bits finds candidates,
    then the rows are compared; a hash collision can only give a False). The hashes
    are sorted at the first test (a set that is only grown, as the conformity's last
    round does, never sorts them)."""

    def __init__(self, points: np.ndarray, hashes: np.ndarray | None = None):
        self.points = np.ascontiguousarray(points, dtype=np.float64)
        # per row, in the points' order (``hashes``: their _row_hash, known already)
        self.row_hashes = _row_hash(self.points) if hashes is None else hashes
        self.order: np.ndarray | None = None  # argsort of row_hashes, once asked

    def contains(self, queries: np.ndarray, hashes: np.ndarray | None = None) -> np.ndarray:
        """(q,) bool per row of ``queries`` (q, c) (``hashes``: their _row_hash if known)."""
        q = np.ascontiguousarray(queries, dtype=np.float64)
        if len(self.row_hashes) == 0 or len(q) == 0:
            return np.zeros(len(q), bool)
        if self.order is None:
            self.order = np.argsort(self.row_hashes, kind="stable")
            self.hashes = self.row_hashes[self.order]
        h = _row_hash(q) if hashes is None else hashes
        k = np.minimum(np.searchsorted(self.hashes, h), len(self.hashes) - 1)
        hit = self.hashes[k] == h
        hit[hit] = np.all(self.points[self.order[k[hit]]] == q[hit], axis=1)
        return hit

    def union(self, points: np.ndarray, hashes: np.ndarray | None = None) -> _RowSet:
        """The set with the rows ``points`` added (``hashes``: their _row_hash if known;
        the members' own are not computed again)."""
        p = np.ascontiguousarray(points, dtype=np.float64)
        h = _row_hash(p) if hashes is None else hashes
        return _RowSet(np.concatenate([self.points, p]), np.concatenate([self.row_hashes, h]))


def _row_hash(points: np.ndarray) -> np.ndarray:
    """(n,) uint64 hash of the bit patterns of each row (n, c) (equal rows, equal hash;
    -0.0 and 0.0 differ, which only makes a membership test say False)."""
    bits = points.view(np.uint64)
    h = bits[:, 0] * _HASH_FIRST
    for c in range(1, bits.shape[1]):
        h ^= (bits[:, c] + np.uint64(_HASH_STEP + c)) * _HASH_MIX
        h ^= h >> np.uint64(29)
    return h ^ (h >> np.uint64(31))


#: :func:`_row_hash`'s constants (also :func:`_boundary_values`' compiled copy of it)
_HASH_FIRST = np.uint64(0x9E3779B97F4A7C15)
_HASH_STEP = 0x632BE59BD9B4E019
_HASH_MIX = np.uint64(0xBF58476D1CE4E5B9)


#: A boundary point of another patch this close to a side's end (times the search's
#: weld tolerance) is the side's corner vertex: not searched for (Newton would give the
#: end's parameter, or one the weld merges into the corner: 1e-3 leaves room for the
#: weld's scale, the mesh's box, being smaller than the largest control net's)
END_REACH = 1e-3

#: Sweeps of the exact-side closure in one conformity round (each passes every exactly
#: shared side's parameters to its partner and across each patch's lines); a closure
#: left open only costs another round
CLOSURE_SWEEPS = 16


def _conform_boundaries(
    surfaces, results, refit, rounds: int = 12, threads: int = 1, pool=None, stacked=None
):
    """Make patches that share boundary curves share their boundary vertices.

    A round gathers, for every boundary side, the parameters its vertices must have,
    refits every patch that lacks some (``refit(surface, forced, previous result)``:
    its rows with the forced vertices added, re-proven where they changed) and starts
    again until no side lacks a vertex: then the shared curves carry the same vertices
    from both sides and welding closes them without T-junctions.

    What a side must carry:

    * a side that is bitwise the same curve as a side of another patch
      (:func:`shared_sides`) carries the partner's parameters (mapped exactly), and
      that closes transitively in one round (:func:`_exact_closure`): a parameter
      forced onto a side that the refit turns into a whole new line (a u-line reaches
      both v-sides, in the patch's row direction) is on the opposite side too, and is
      passed on to that side's partner in the same round instead of the next;
    * any other boundary vertex of another patch that lies on the side (within the
      weld tolerance, found by Newton on the side curve). Each boundary vertex is
      looked up once (later rounds query only the vertices refits added); a point
      outside the side's control-hull box cannot lie on it, and a point bitwise one of
      the patch's own boundary vertices is one of its vertices already (the search
      could only add a second vertex at the same place, which welding merges anyway).
      Collapsed sides (poles) carry nothing: they are one point, which the patch has.

    Values within ``1e-12`` of the side's parameter span of a vertex it has are not
    forced again. Refits only add vertices, so the rounds end; ``rounds`` bounds them.

    The bookkeeping is arrays over the nodes ``4 i + k`` (side k of patch i): the
    values a side has are one flat array with node offsets (:func:`_boundary_values`),
    the side groups and the closure are compiled (:func:`_frames_kernel`,
    :func:`_closure_kernel`); the Python loops are over the patches a round refits.
    ``stacked``: the patches' :func:`_side_table` entries stacked, as
    :func:`_side_tables_many` returns them (None: gathered from the tables here).
    """
    n = len(surfaces)
    # the scale of breaks_and_scale where the builds kept it, else computed alone (an
    # update's unchanged patches are new objects that were not built)
    scale = max(
        got[2] if (got := s._cache.get("breaks_and_scale")) is not None else s.scale()
        for s in surfaces
    )
    tol = WELD_TOLERANCE * scale
    # the exact pairs' columns (once, with shared_sides): the covered flags, the frames
    _, columns = _shared_pairs(surfaces)
    # covered[i, k, j, m]: j's vertices on its side m reach side k of i by the exact transfer
    covered = np.zeros((n, 4, n, 4), bool)
    covered[columns[:4]] = True
    if stacked is None:  # (given: every surface has its table already)
        _side_tables_many(surfaces)
        tables = [_side_table(s) for s in surfaces]
        stacked = tuple(np.array([t[c] for t in tables]) for c in range(5))
    fixed = stacked[0]  # (n, 4) side values
    # node 4 i + k: side k of patch i; its parameter range and closeness
    lo = fixed[:, [2, 2, 0, 0]].ravel()
    hi = fixed[:, [3, 3, 1, 1]].ravel()
    close = np.repeat(1e-12 * np.maximum(fixed[:, 1] - fixed[:, 0], fixed[:, 3] - fixed[:, 2]), 4)
    side_lo = stacked[1] - tol  # (patches, 4, 3)
    side_hi = stacked[2] + tol
    # a collapsed side (a pole) is searched for nothing: every parameter gives its one
    # point, so another patch's pole vertex got an arbitrary parameter there, and in a
    # patch with rows along that side the refit made it a whole new line (patches32:
    # 2,004 triangles with those lines at eps 0.01, 1,976 without; 11,224 and 11,196
    # at 0.002); the patch has a vertex at the pole anyway, and welding merges the two
    pole = stacked[3]  # (patches, 4)
    side_lo[pole], side_hi[pole] = np.inf, -np.inf  # an empty box: no candidates
    pole_node = pole.ravel()  # node 4 i + k
    # the end points of every side (node 4 i + k: ends[4 i + k] (2, 3)), from the end
    # control points (a Bezier curve interpolates them)
    ends = stacked[4].reshape(4 * n, 2, 3)
    # refits keep each patch's row direction: its lines (a u-line reaches both v-sides)
    lines = [(i, (0, 1) if results[i][1] else (2, 3)) for i in range(n)]
    frames = _side_frames(n, None, lines, close, columns)
    forced: list[np.ndarray] = [np.empty(0)] * (4 * n)  # every value forced so far
    # every boundary vertex looked up so far, as rows (x, y, z, patch) (None: none yet)
    seen: _RowSet | None = None
    fresh = np.ones(n, bool)  # patches whose boundary vertices are new
    sizes = np.zeros(n + 1, np.int64)
    for _ in range(rounds):
        np.cumsum([len(r[0].params) for r in results], out=sizes[1:])
        params = np.concatenate([r[0].params for r in results])
        # boundary vertices lie on the surface (two-sided meshes of several patches
        # pin them there): the proven positions are the surface points
        vertices = np.concatenate([r[0].vertices for r in results])
        values, start, owner, bits, pts, rows, hashes = _boundary_values(
            params, sizes, fixed, fresh, vertices
        )
        have = _Nodes(values, start)
        if seen is None:  # the first round: every vertex is new
            seen = _RowSet(rows, hashes)
        else:
            unseen = ~seen.contains(rows, hashes)
            pts, owner, bits, rows = pts[unseen], owner[unseen], bits[unseen], rows[unseen]
            seen = seen.union(rows, hashes[unseen])
        extra = _search_sides(
            surfaces,
            pts,
            owner,
            bits,
            covered,
            side_lo,
            side_hi,
            seen,
            tol,
            have,
            lo,
            hi,
            close,
            ends,
        )
        if extra:
            keys = np.array(list(extra), np.int64)
            more = [extra[x] for x in keys]
            node = np.repeat(np.arange(4 * n), np.diff(start))
            node = np.concatenate([node, np.repeat(keys, [len(t) for t in more])])
            order = np.argsort(node, kind="stable")
            flat = np.concatenate([values, *more])[order]
            start = np.zeros(4 * n + 1, np.int64)
            np.cumsum(np.bincount(node, minlength=4 * n), out=start[1:])
        else:
            flat = values
        for x, t in _exact_closure_flat(flat, start, frames, lo, hi, close).items():
            extra[x] = np.concatenate([extra[x], t]) if x in extra else t
        rebuild = set()
        for x, t in extra.items():
            if pole_node[x]:  # the closure passes a line's value to both its ends
                continue
            if forced[x].size:  # asked for before (and not taken, e.g. on a pole row)
                t = t[_distance_to_sorted(t, forced[x]) > close[x]]
            if t.size:
                forced[x] = _sorted_distinct([forced[x], t])  # np.union1d (no NaN)
                rebuild.add(x // 4)
        if not rebuild:
            break
        rebuild = sorted(rebuild)
        args = [
            (
                surfaces[i],
                {SIDES[k]: forced[4 * i + k] for k in range(4) if forced[4 * i + k].size},
                results[i],
            )
            for i in rebuild
        ]
        # every refit of a round uses the boundaries from before it: independent (but
        # run in turn unless PARALLEL_REFITS: they are Python holding the GIL)
        workers = threads if PARALLEL_REFITS else 1
        for i, r in zip(rebuild, parallel_map(refit, args, workers, pool), strict=True):
            results[i] = r
        fresh = np.zeros(n, bool)
        fresh[rebuild] = True
    return results


class _Nodes:
    """Per-node value arrays kept flat: ``nodes[x]`` is ``values[start[x]:start[x + 1]]``."""

    def __init__(self, values: np.ndarray, start: np.ndarray):
        self.values, self.start = values, start

    def __getitem__(self, x: int) -> np.ndarray:
        return self.values[self.start[x] : self.start[x + 1]]

    def __len__(self) -> int:
        return len(self.start) - 1


@nb.njit(cache=True, nogil=True)
def _boundary_values(params, sizes, fixed, fresh, vertices):  # pragma: no cover - compiled
    """The boundary vertices of patches whose parameter pairs are
    ``params[sizes[i]:sizes[i + 1]]`` (the patches' params (n_i, 2) one after another):
    a pair is on side k of patch i (:data:`SIDES` order) when its u (k < 2) or v equals
    ``fixed[i, k]`` (the domain's ends, exactly). Returns the values along each side
    (node 4 i + k: v on the u-sides, u on the v-sides), sorted and distinct (the first of
    each run of equal values, as :func:`_sorted_distinct`), as one array with node
    offsets (4 n + 1,), and for the b vertices of the ``fresh`` patches on some side
    their patch (b,), their sides (b, 4) bool, their positions ``vertices[q]`` (b, 3)
    (``vertices`` (len(params), 3); read only for fresh patches: (0, 3) if none is),
    the rows (x, y, z, patch) (b, 4) the conformity looks up and their
    :func:`_row_hash` (the same operations on the same bits: the same hashes). (Repeats
    were only ever measured against: the conformity takes distances to a side's values,
    and its closure keeps a value only farther than its closeness from the one
    before.)"""
    n = len(sizes) - 1
    count = np.zeros(4 * n + 1, np.int64)
    boundary = 0
    for i in range(n):
        for q in range(sizes[i], sizes[i + 1]):
            on = False
            for k in range(4):
                if params[q, k // 2] == fixed[i, k]:
                    count[4 * i + k + 1] += 1
                    on = True
            if on and fresh[i]:
                boundary += 1
    start = np.cumsum(count)
    values = np.empty(start[-1])
    slot = start[:-1].copy()
    owner = np.empty(boundary, np.int64)
    bits = np.zeros((boundary, 4), np.bool_)
    pts = np.empty((boundary, 3))
    rows = np.empty((boundary, 4))
    b = 0
    for i in range(n):
        for q in range(sizes[i], sizes[i + 1]):
            on = False
            for k in range(4):
                if params[q, k // 2] == fixed[i, k]:
                    x = 4 * i + k
                    values[slot[x]] = params[q, 1 - k // 2]
                    slot[x] += 1
                    on = True
                    if fresh[i]:
                        bits[b, k] = True
            if on and fresh[i]:
                owner[b] = i
                for d in range(3):
                    pts[b, d] = rows[b, d] = vertices[q, d]
                rows[b, 3] = float(i)
                b += 1
    distinct = np.empty(4 * n + 1, np.int64)
    w = 0
    for x in range(4 * n):
        distinct[x] = w
        run = np.sort(values[start[x] : start[x + 1]])
        for z in range(len(run)):
            if z == 0 or run[z] != run[z - 1]:
                values[w] = run[z]
                w += 1
    distinct[4 * n] = w
    # _row_hash, row by row, with its constants (uint64 arithmetic wraps as numpy's does)
    word = rows.view(np.uint64)
    hashes = np.empty(boundary, np.uint64)
    for r in range(boundary):
        h = word[r, 0] * _HASH_FIRST
        for c in range(1, 4):
            h ^= (word[r, c] + np.uint64(_HASH_STEP + c)) * _HASH_MIX
            h ^= h >> np.uint64(29)
        hashes[r] = h ^ (h >> np.uint64(31))
    return values[:w], distinct, owner, bits, pts, rows, hashes


def _new_values(have: np.ndarray, t: np.ndarray, close: float) -> np.ndarray | None:
    """The distinct values of ``t`` farther than ``close`` from every value of the
    sorted ``have`` and from each other (sorted), or None if there are none."""
    if have.size and t.size:
        t = t[_distance_to_sorted(t, have) > close]
    if not t.size:
        return None
    t = np.unique(t)
    if t.size > 1:
        t = t[np.concatenate([[True], np.diff(t) > close])]
    return t


@dataclass(frozen=True)
class _SideFrames:
    """The boundary sides (node ``4 i + k``: side ``SIDES[k]`` of patch i) in groups
    whose parameters map onto each other exactly (:func:`_side_frames`).

    ``root[x]`` is the group's first node (-1: no group, or a group whose maps do not
    agree around some cycle: its ``edges`` are closed by sweeps); a parameter t of
    node x is ``sign[x] t + offset[x]`` on the root; ``close[x]`` is the group's
    largest closeness; ``edges`` ``(x, y, s, c)``: the value t of y is ``s t + c``
    on x."""

    root: np.ndarray
    sign: np.ndarray
    offset: np.ndarray
    close: np.ndarray
    edges: list


def _side_frames(
    n: int, pairs: list | None, lines: list, close: np.ndarray, columns: tuple | None = None
) -> _SideFrames:
    """Group the sides that :func:`_exact_closure` closes: exact partners (``pairs``,
    see :func:`_shared_pairs`; ``columns``: their :func:`_pair_columns` if known, then
    ``pairs`` is not read) and a patch's two line sides (``lines``).

    The walk is compiled (:func:`_frames_kernel`); this wrapper turns the lists into its
    directed edges, in the order the adjacency of each node lists them."""
    src, dst, sign, offset = _frame_edges(n, pairs, lines, columns)
    root, gsign, goffset, gclose, edges = _frames_kernel(
        4 * n, src, dst, sign, offset, np.ascontiguousarray(close, dtype=np.float64)
    )
    listed = [(int(x), int(y), float(s), float(c)) for x, y, s, c in zip(*edges, strict=True)]
    return _SideFrames(root, gsign, goffset, gclose, listed)


def _frame_edges(
    n: int, pairs: list | None, lines: list, columns: tuple | None = None
) -> tuple[np.ndarray, ...]:
    """The directed edges ``(src, dst, sign, offset)`` of the side graph: each exact
    pair both ways (t on src = sign t on dst + offset), then each patch's two line
    sides both ways (the identity), in that order (``columns``: the pairs'
    :func:`_pair_columns` if known, then ``pairs`` is not read)."""
    p = len(pairs) if columns is None else len(columns[0])
    src = np.empty(2 * p + 2 * len(lines), np.int64)
    dst = np.empty_like(src)
    sign = np.ones(len(src))
    offset = np.zeros(len(src))
    if p:
        i, k, j, m, reverse, total = _pair_columns(pairs) if columns is None else columns
        x, y = 4 * i + k, 4 * j + m
        s = np.where(reverse, -1.0, 1.0)
        c = np.where(reverse, total, 0.0)
        src[0 : 2 * p : 2], dst[0 : 2 * p : 2] = x, y
        src[1 : 2 * p : 2], dst[1 : 2 * p : 2] = y, x
        sign[0 : 2 * p : 2] = sign[1 : 2 * p : 2] = s
        offset[0 : 2 * p : 2] = offset[1 : 2 * p : 2] = c
    if lines:
        i = np.array([q for q, _ in lines], np.int64)
        a = np.array([ab[0] for _, ab in lines], np.int64)
        b = np.array([ab[1] for _, ab in lines], np.int64)
        src[2 * p :: 2], dst[2 * p :: 2] = 4 * i + a, 4 * i + b
        src[2 * p + 1 :: 2], dst[2 * p + 1 :: 2] = 4 * i + b, 4 * i + a
    return src, dst, sign, offset


def _pair_columns(pairs: list) -> tuple[np.ndarray, ...]:
    """The columns of the exact pairs ``(i, k, j, m, reversed, lo + hi)`` (see
    :func:`_conform_boundaries`): four int64 arrays, a bool one and a float64 one, from
    one conversion of the flattened list (the indices are small integers: exact in
    float64; ``np.fromiter`` of the flat values is the ``np.array`` of the tuples)."""
    return _flat_pair_columns(
        np.fromiter(itertools.chain.from_iterable(pairs), np.float64, 6 * len(pairs))
    )


def _flat_pair_columns(flat: np.ndarray) -> tuple[np.ndarray, ...]:
    """:func:`_pair_columns` of the pairs' values one after another (6 p,) float64."""
    table = flat.reshape(len(flat) // 6, 6)
    i, k, j, m = table[:, :4].astype(np.int64).T
    return i, k, j, m, table[:, 4] != 0.0, table[:, 5]


@nb.njit(cache=True, nogil=True)
def _frames_kernel(nodes, src, dst, esign, eoffset, close):  # pragma: no cover - compiled
    """The walk of :func:`_side_frames` over directed edges (``src[e]``, ``dst[e]``; t on
    src = ``esign[e]`` t on dst + ``eoffset[e]``): from each node in turn that has edges
    and no group, a depth-first walk (a stack; each node's edges in their order) gives
    every node it reaches the map to the start node; a group whose maps disagree around
    a cycle gets root -1 and lists its edges ``(x, y, s, c)`` (and its nodes start walks
    of their own later, as the Python walk did). Returns root, sign, offset, close and
    the edges as four arrays."""
    count = np.zeros(nodes + 1, np.int64)
    for e in range(len(src)):
        count[src[e] + 1] += 1
    first = np.cumsum(count)
    slot = first[:-1].copy()
    adj = np.empty(len(src), np.int64)
    for e in range(len(src)):
        adj[slot[src[e]]] = e
        slot[src[e]] += 1
    root = np.full(nodes, -1, np.int64)
    sign = np.ones(nodes)
    offset = np.zeros(nodes)
    group_close = close.copy()
    group = np.empty(nodes, np.int64)
    stack = np.empty(nodes, np.int64)
    ex = np.empty(0, np.int64)
    ey = np.empty(0, np.int64)
    es = np.empty(0)
    ec = np.empty(0)
    for start in range(nodes):
        if root[start] >= 0 or first[start + 1] == first[start]:
            continue
        size, depth, agree = 1, 1, True
        group[0] = stack[0] = start
        root[start] = start
        while depth:
            depth -= 1
            x = stack[depth]
            for a in range(first[x], first[x + 1]):
                e = adj[a]
                y, s, c = dst[e], esign[e], eoffset[e]
                sy, oy = sign[x] * s, sign[x] * c + offset[x]
                if root[y] < 0:
                    root[y], sign[y], offset[y] = start, sy, oy
                    group[size] = y
                    size += 1
                    stack[depth] = y
                    depth += 1
                elif sign[y] != sy or abs(offset[y] - oy) > close[y]:
                    agree = False
        if agree:
            top = close[group[0]]
            for g in range(1, size):
                top = max(top, close[group[g]])
            for g in range(size):
                group_close[group[g]] = top
        else:
            total = 0
            for g in range(size):
                root[group[g]] = -1
                total += first[group[g] + 1] - first[group[g]]
            at = len(ex)
            ex = np.concatenate((ex, np.empty(total, np.int64)))
            ey = np.concatenate((ey, np.empty(total, np.int64)))
            es = np.concatenate((es, np.empty(total)))
            ec = np.concatenate((ec, np.empty(total)))
            for g in range(size):
                x = group[g]
                for a in range(first[x], first[x + 1]):
                    e = adj[a]
                    ex[at], ey[at], es[at], ec[at] = x, dst[e], esign[e], eoffset[e]
                    at += 1
    return root, sign, offset, group_close, (ex, ey, es, ec)


def _exact_closure(
    have: list, extra: dict, frames: _SideFrames, lo: np.ndarray, hi: np.ndarray, close
) -> dict[int, np.ndarray]:
    """The values every exactly shared side lacks once it has its partner's values
    (mapped) and both line sides of each patch have the same values, transitively.

    ``have[x]`` (sorted) and ``extra[x]`` are the values node x has and gets anyway.
    Each group of :func:`_side_frames` at once: all its values on the root's parameter,
    distinct within the group's closeness, mapped back to every member and clipped to
    its range ``[lo[x], hi[x]]``, those not within ``close[x]`` of one it has are new;
    groups whose maps disagree by sweeps over their edges (at most
    :data:`CLOSURE_SWEEPS`). Returns ``{node: new values}``."""
    values = [np.concatenate([h, extra[x]]) if x in extra else h for x, h in enumerate(have)]
    start = np.zeros(len(values) + 1, np.int64)
    np.cumsum([len(v) for v in values], out=start[1:])
    flat = np.concatenate(values) if values else np.empty(0)
    return _exact_closure_flat(flat, start, frames, lo, hi, close)


def _exact_closure_flat(
    flat: np.ndarray, start: np.ndarray, frames: _SideFrames, lo, hi, close
) -> dict[int, np.ndarray]:
    """:func:`_exact_closure` of the values ``flat[start[x]:start[x + 1]]`` of each node
    x (what it has, then what it gets anyway): the groups in one compiled pass
    (:func:`_closure_kernel`), the disagreeing ones by sweeps."""
    got, got_start = _closure_kernel(
        flat, start, frames.root, frames.sign, frames.offset, frames.close, lo, hi, close
    )
    out: dict[int, np.ndarray] = {
        int(x): got[got_start[x] : got_start[x + 1]]
        for x in np.nonzero(got_start[1:] > got_start[:-1])[0]
    }
    if frames.edges:
        want = {x: flat[start[x] : start[x + 1]] for e in frames.edges for x in e[:2]}
        want = {x: np.unique(v) for x, v in want.items()}
        size = {x: len(v) for x, v in want.items()}
        for _ in range(CLOSURE_SWEEPS):
            grew = False
            for x, y, s, c in frames.edges:
                if want[y].size:
                    add = _new_values(want[x], np.clip(s * want[y] + c, lo[x], hi[x]), close[x])
                    if add is not None:
                        want[x] = np.union1d(want[x], add)
                        grew = True
            if not grew:
                break
        for x, v in want.items():
            if len(v) > size[x]:
                new = _new_values(np.sort(flat[start[x] : start[x + 1]]), v, close[x])
                if new is not None:
                    out[x] = new
    return out


@nb.njit(cache=True, nogil=True)
def _closure_kernel(flat, start, root, sign, offset, gclose, lo, hi, close):  # pragma: no cover
    """The agreeing groups of :func:`_exact_closure`: every value of a group's members
    on the root's parameter (``sign[x] t + offset[x]``), sorted (stable), those farther
    than the group's closeness from the previous one kept; each member gets each kept
    value mapped back (``sign[x] (t - offset[x])``), clipped to ``[lo[x], hi[x]]`` as
    ``np.clip`` does, if it is farther than ``close[x]`` from every value it has.
    Returns the new values (sorted per node) and their node offsets (nodes + 1,)."""
    nodes = len(start) - 1
    count = np.zeros(nodes + 1, np.int64)
    for x in range(nodes):
        if root[x] >= 0:
            count[root[x] + 1] += start[x + 1] - start[x]
    first = np.cumsum(count)
    mapped = np.empty(first[-1])
    slot = first[:-1].copy()
    for x in range(nodes):
        r = root[x]
        if r >= 0:
            for q in range(start[x], start[x + 1]):
                mapped[slot[r]] = sign[x] * flat[q] + offset[x]
                slot[r] += 1
    kept = np.empty(len(mapped))
    kept_first = np.zeros(nodes + 1, np.int64)
    m = 0
    for r in range(nodes):
        kept_first[r] = m
        seg = mapped[first[r] : first[r + 1]]
        order = np.argsort(seg, kind="mergesort")
        for z in range(len(seg)):
            v = seg[order[z]]
            if z == 0 or v - seg[order[z - 1]] > gclose[r]:
                kept[m] = v
                m += 1
    kept_first[nodes] = m
    total = 0
    for x in range(nodes):
        if root[x] >= 0:
            total += kept_first[root[x] + 1] - kept_first[root[x]]
    out = np.empty(total)
    out_start = np.zeros(nodes + 1, np.int64)
    w = 0
    for x in range(nodes):
        out_start[x] = w
        r = root[x]
        if r < 0:
            continue
        own = flat[start[x] : start[x + 1]]
        for z in range(1, len(own)):  # a node's own values come sorted unless extras joined
            if not own[z] >= own[z - 1]:  # (or a NaN: np.sort's order then)
                own = np.sort(own)
                break
        a = w
        for z in range(kept_first[r], kept_first[r + 1]):
            t = sign[x] * (kept[z] - offset[x])
            if not (t > lo[x] or np.isnan(t)):  # np.clip: max(t, lo) then min(., hi)
                t = lo[x]
            if not (t < hi[x] or np.isnan(t)):
                t = hi[x]
            k = np.searchsorted(own, t, side="right")
            if k > 0 and not (t - own[k - 1] > close[x]):
                continue
            if k < len(own) and not (own[k] - t > close[x]):
                continue
            out[w] = t
            w += 1
        if w - a > 1:
            seg = out[a:w].copy()
            out[a:w] = seg[np.argsort(seg, kind="mergesort")]
    out_start[nodes] = w
    return out[:w], out_start


def _search_sides(
    surfaces, pts, owner, bits, covered, side_lo, side_hi, seen, tol, have, lo, hi, close, ends
) -> dict[int, np.ndarray]:
    """The parameters ``{node 4 i + k: values}`` of the new boundary points ``pts``
    (p, 3) (of patch ``owner`` (p,), on its sides ``bits`` (p, 4)) that lie on side k
    of another patch i and are not within ``close`` of a value it has (``have``),
    except those the exact transfer brings (``covered``, see
    :func:`_conform_boundaries`), i's own vertices (``seen`` rows (x, y, z, i)) and
    points within ``END_REACH tol`` of the side's end points ``ends[4 i + k]`` (2, 3):
    those are i's corner vertex (every patch has its corners; with all sides shared
    exactly, neighbours' corners are most of what the search finds: patches32 gets the
    same meshes, bitwise, with 4 side searches instead of 10-12)."""
    out: dict[int, np.ndarray] = {}
    if not len(pts):
        return out
    # the corners go in the kernel (most candidates: patches32 at eps 0.01 has 882, 714 of
    # them corners), the piece boxes and the own vertices (a hash set) on what is left:
    # all are per (point, side) tests, so their order does not change the set
    triples = _side_candidates(pts, owner, bits, covered, side_lo, side_hi, ends, END_REACH * tol)
    if not len(triples):
        return out
    i_all, k_all, q_all = triples.T
    x_all = 4 * i_all + k_all  # non-decreasing: the kernel lists them by (i, k)
    # the Newton search keeps only points within tol of the side: one farther than
    # PIECE_REACH tol from every piece box is not (see _side_pieces), and a side none of
    # whose points is near needs no search (nor its samples, nor KD-tree); the boxes of
    # all sides with candidates in one pass, each point tested against its side's
    # (patches32: 168 candidates on 8 sides, none near; the own vertices then test none)
    cut = np.flatnonzero(x_all[1:] != x_all[:-1]) + 1
    at = np.concatenate([[0], cut, [len(x_all)]])
    lo_b, hi_b, box_start = _side_pieces_many(surfaces, x_all[at[:-1]].tolist())
    side_of = np.repeat(np.arange(len(at) - 1), np.diff(at))
    near = _near_boxes(
        pts[q_all], lo_b, hi_b, PIECE_REACH * tol, box_start[side_of], box_start[side_of + 1]
    )
    if not near.any():
        return out
    i_all, x_all, q_all = i_all[near], x_all[near], q_all[near]
    own = seen.contains(np.column_stack([pts[q_all], i_all.astype(float)]))
    x_all, q_all = x_all[~own], q_all[~own]
    for x in np.unique(x_all):
        i, k = divmod(int(x), 4)
        query = pts[q_all[x_all == x]]
        t = adaptive.boundary_side_params(surfaces[i], SIDES[k], query, tol)
        if t.size:
            add = _new_values(have[x], np.clip(t, lo[x], hi[x]), close[x])
            if add is not None:
                out[int(x)] = add
    return out


#: Pieces each Bezier segment of a side is cut into for the boxes that rule out points
#: before the Newton search (:func:`_side_pieces`)
SIDE_PIECES = 4
#: A point farther than this many weld tolerances from every piece box of a side is
#: not within one tolerance of the side: the boxes hold the exact curve, the evaluated
#: curve and the computed boxes are within rounding (~1e-16 of the object's size) of it,
#: and the tolerance is 1e-9 of that size
PIECE_REACH = 2.0


def _side_pieces(s: NurbsSurface, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Boxes ``lo, hi`` (b, 3) whose union holds side k (:data:`SIDES` order) of ``s``:
    each Bezier segment cut into :data:`SIDE_PIECES` pieces by de Casteljau in
    homogeneous coordinates, the box of each piece's control points (rational convex
    hull property; a box of all of space where a weight is not positive). Tighter than
    the side's one box of :func:`_side_geometry` (a quarter circle's box holds its
    centre, a pole of the neighbouring patches: patches32). Kept on the surface, side by
    side (a search asks for a few sides of a few patches: patches32 8 of 128), from the
    side's net (:func:`_side_net`, as in :func:`_side_geometry`); see
    :func:`_side_pieces_many`."""
    lo, hi, _ = _side_pieces_many([s], [k])
    return lo, hi


def _side_pieces_many(surfaces: list[NurbsSurface], nodes: list[int]) -> tuple[np.ndarray, ...]:
    """The :func:`_side_pieces` boxes of the sides ``nodes`` (node 4 i + k: side k of
    patch i) one after another, ``lo, hi`` (b, 3) and each side's offsets (len(nodes) + 1,);
    those not kept yet in one :func:`_piece_boxes` pass per net degree (its segments are
    cut one by one: the same boxes as side by side), then kept."""
    todo: dict[tuple, list] = {}
    for x in nodes:
        i, k = divmod(x, 4)
        cached = surfaces[i]._cache.setdefault("side_pieces", [None] * 4)
        if cached[k] is None:
            net = np.ascontiguousarray(_side_net(surfaces[i], SIDES[k])[0])
            todo.setdefault(net.shape[1:], []).append((cached, k, net))
    for group in todo.values():
        nets = group[0][2] if len(group) == 1 else np.concatenate([g[2] for g in group])
        lo, hi = _piece_boxes(nets, SIDE_PIECES)
        at = 0
        for cached, k, net in group:
            size = len(net) * SIDE_PIECES
            cached[k] = lo[at : at + size], hi[at : at + size]
            at += size
    boxes = [surfaces[x // 4]._cache["side_pieces"][x % 4] for x in nodes]
    start = np.zeros(len(boxes) + 1, np.int64)
    np.cumsum([len(b[0]) for b in boxes], out=start[1:])
    if len(boxes) == 1:
        return boxes[0][0], boxes[0][1], start
    return np.concatenate([b[0] for b in boxes]), np.concatenate([b[1] for b in boxes]), start


@nb.njit(cache=True, nogil=True)
def _piece_boxes(net, pieces):  # pragma: no cover - compiled
    """Boxes lo, hi (segments * pieces, 3) of the control points of the pieces of the
    homogeneous Bezier segments ``net`` (segments, degree + 1, 4), each segment cut at
    equal parameter steps (de Casteljau on what is left of it)."""
    segments, m = net.shape[0], net.shape[1]
    lo = np.empty((segments * pieces, 3))
    hi = np.empty((segments * pieces, 3))
    left = np.empty((m, 4))
    right = np.empty((m, 4))
    b = np.empty((m, 4))
    for g in range(segments):
        rest = net[g].copy()
        for p in range(pieces):
            if p < pieces - 1:
                f = 1.0 / (pieces - p)
                b[:] = rest
                left[0], right[m - 1] = b[0], b[m - 1]
                for r in range(1, m):
                    for j in range(m - r):
                        b[j] = (1.0 - f) * b[j] + f * b[j + 1]
                    left[r] = b[0]
                    right[m - 1 - r] = b[m - 1 - r]
            else:
                left[:] = rest
            box = g * pieces + p
            lo[box], hi[box] = np.inf, -np.inf
            bad = False
            for r in range(m):
                w = left[r, 3]
                if w <= 0:
                    bad = True
                for d in range(3):
                    lo[box, d] = min(lo[box, d], left[r, d] / w)
                    hi[box, d] = max(hi[box, d], left[r, d] / w)
            if bad:
                lo[box], hi[box] = -np.inf, np.inf
            rest[:] = right
    return lo, hi


@nb.njit(cache=True, nogil=True)
def _near_boxes(points, lo, hi, reach, first, last):  # pragma: no cover - compiled
    """(n,) bool: point q (n, 3) within ``reach`` of box ``lo[b], hi[b]`` (b, 3), some
    b in ``first[q] <= b < last[q]`` (n,) (per coordinate: a point farther than reach
    from a box in any coordinate is farther than reach from it)."""
    out = np.zeros(len(points), np.bool_)
    for q in range(len(points)):
        for b in range(first[q], last[q]):
            inside = True
            for d in range(3):
                if points[q, d] < lo[b, d] - reach or points[q, d] > hi[b, d] + reach:
                    inside = False
                    break
            if inside:
                out[q] = True
                break
    return out


@nb.njit(cache=True, nogil=True)
def _side_candidates(pts, owner, bits, covered, side_lo, side_hi, ends, reach):  # pragma: no cover
    """(c, 3) int64 triples (i, k, p): point p lies in the box of side k of patch i, is
    not i's own and not brought to (i, k) by the exact transfer (``covered[i, k, owner,
    m]`` for a side m of its owner that it is on, ``bits[p, m]``) and is farther than
    ``reach`` from both end points ``ends[4 i + k]`` (2, 3) of the side (the distance as
    ``np.linalg.norm``: ``sqrt((dx^2 + dy^2) + dz^2)``; a NaN one is not near); sorted
    by (i, k). Each box looks only at the points in its x-range (binary search on the
    sorted x; the other coordinates copied in that order: no gathers in the scan)."""
    n = side_lo.shape[0]
    order = np.argsort(pts[:, 0])
    xs = pts[order, 0]
    ys = pts[order, 1]
    zs = pts[order, 2]
    out = np.empty((64, 3), np.int64)
    m = 0
    for i in range(n):
        for k in range(4):
            lo, hi = side_lo[i, k], side_hi[i, k]
            first = np.searchsorted(xs, lo[0], side="left")
            last = np.searchsorted(xs, hi[0], side="right")
            e = ends[4 * i + k]
            for r in range(first, last):
                if ys[r] < lo[1] or ys[r] > hi[1] or zs[r] < lo[2] or zs[r] > hi[2]:
                    continue
                q = order[r]
                j = owner[q]
                if j == i:
                    continue
                brought = False
                for side in range(4):
                    if bits[q, side] and covered[i, k, j, side]:
                        brought = True
                if brought:
                    continue
                gap = np.inf
                for c in range(2):
                    dx, dy, dz = xs[r] - e[c, 0], ys[r] - e[c, 1], zs[r] - e[c, 2]
                    g = np.sqrt(dx * dx + dy * dy + dz * dz)
                    gap = np.nan if np.isnan(g) or np.isnan(gap) else min(gap, g)
                if gap <= reach:
                    continue
                if m == out.shape[0]:
                    grown = np.empty((2 * m, 3), np.int64)
                    grown[:m] = out
                    out = grown
                out[m, 0], out[m, 1], out[m, 2] = i, k, q
                m += 1
    return out[:m]


def _distance_to_sorted(x: np.ndarray, values: np.ndarray) -> np.ndarray:
    """(n,) distance of each x to the nearest entry of the sorted, non-empty ``values``."""
    k = np.searchsorted(values, x)
    left = values[np.maximum(k - 1, 0)]
    right = values[np.minimum(k, len(values) - 1)]
    return np.minimum(np.abs(x - left), np.abs(x - right))


def _side_geometry(s: NurbsSurface) -> list[tuple]:
    """Per side (:data:`SIDES` order): its contiguous homogeneous Bezier nets and
    intervals (:func:`_side_net`), the box of its control points (all of space if some
    weight is not positive) and whether they all coincide (collapsed); kept on the
    surface object (they depend on it only)."""
    cached = s._cache.get("side_geometry")
    if cached is None:
        _, lo, hi, collapsed, _ = _side_table(s)
        cached = []
        for k, side in enumerate(SIDES):
            net, iv = _side_net(s, side)
            cached.append(
                (np.ascontiguousarray(net), np.ascontiguousarray(iv), lo[k], hi[k], collapsed[k])
            )
        s._cache["side_geometry"] = cached
    return cached


def _side_keys(s: NurbsSurface) -> list[tuple[bytes, bytes, float] | None]:
    """Per side (:data:`SIDES` order) the bytes :func:`_find_shared_sides` matches and
    the sum of the interval ends: ``(nets + intervals, the same run backwards, lo +
    hi)`` (None for a collapsed side), from :func:`_side_geometry`; kept on the surface
    (or filled by :func:`_side_tables_many`)."""
    cached = s._cache.get("side_keys")
    if cached is None:
        cached = []
        for net, iv, _, _, collapsed in _side_geometry(s):
            if collapsed:
                cached.append(None)
                continue
            total = iv[0, 0] + iv[-1, 1]
            # the side run backwards: its nets reversed, its intervals mirrored (tobytes
            # of a reversed view is the bytes of its contiguous copy)
            back = net[::-1, ::-1].tobytes() + (total - iv)[::-1, ::-1].tobytes()
            cached.append((net.tobytes() + iv.tobytes(), back, float(total)))
        s._cache["side_keys"] = cached
    return cached


def _side_tables_many(
    surfaces: list[NurbsSurface], stacks: list[tuple] | None = None
) -> tuple[np.ndarray, ...] | None:
    """Fill :func:`_side_table` and :func:`_side_keys` of every
    surface that is one Bezier patch (:func:`adaptive.single_bezier`) and has none yet,
    for all patches of one net shape in numpy passes over their stacked nets (patches32:
    32 patches in ~0.2 ms instead of ~0.8 ms one surface at a time; :func:`_side_geometry`
    then forms its tuples from the table when asked). ``stacks``: what
    :func:`adaptive.surface_patches_many` returned for (some of) them, its groups'
    nets, intervals and knots as stacked there (the same numbers as stacking them
    again from the kept nets), used for the groups none of whose members has a table.

    The same values as the per-surface routes: the boxes are the running min / max of
    the same quotients ``w[d] / w[3]`` in the same order (``_side_boxes``), the side
    nets and intervals the same numbers in the same layout (so the same bytes), the
    mirrored intervals the same subtractions. Groups with a non-finite or non-positive
    weight, or a non-finite coordinate, take the per-surface route (NaN ordering and
    the weight rule stay ``_side_boxes``' own).

    Returns the tables of all ``surfaces`` stacked (``domain`` (n, 4), ``lo``, ``hi``
    (n, 4, 3), ``collapsed`` (n, 4), ``ends`` (n, 4, 2, 3): the arrays the surfaces'
    tables are views of) when one group filled them all, in order; else None."""
    given: list[tuple] = []
    done: set[int] = set()
    for members, *arrays in stacks or ():
        if not any("side_table" in s._cache for s in members):
            given.append((members, *arrays))
            done.update(id(s) for s in members)
    groups: dict[tuple, list[NurbsSurface]] = {}
    for s in surfaces:
        if id(s) in done or "side_table" in s._cache or not adaptive.single_bezier(s):
            continue
        shape = adaptive.surface_patches(s).nets.shape
        if s.control_points.shape[:2] == shape[2:4]:  # n = p + 1 (a valid surface)
            groups.setdefault(shape, []).append(s)
    for shape, members in groups.items():
        if shape[:2] != (1, 1):
            continue
        bps = [adaptive.surface_patches(s) for s in members]
        nets = np.stack([bp.nets[0, 0] for bp in bps])  # (K, p + 1, q + 1, 4)
        u_iv = np.stack([bp.u_intervals for bp in bps])  # (K, 1, 2)
        v_iv = np.stack([bp.v_intervals for bp in bps])
        ku = np.stack([s.knots_u for s in members])
        kv = np.stack([s.knots_v for s in members])
        given.append((members, nets, u_iv, v_iv, ku, kv))
    whole = None
    for members, nets, u_iv, v_iv, ku, kv in given:
        if not np.isfinite(nets).all() or not (nets[..., 3] > 0).all():
            continue
        count = len(members)
        # side nets (K, 1, m, 4) in SIDES order: the first / last row, column
        side_nets = [
            np.ascontiguousarray(nets[:, None, 0]),
            np.ascontiguousarray(nets[:, None, -1]),
            np.ascontiguousarray(nets[:, None, :, 0]),
            np.ascontiguousarray(nets[:, None, :, -1]),
        ]
        side_iv = [v_iv, v_iv, u_iv, u_iv]
        lo = np.empty((count, 4, 3))
        hi = np.empty((count, 4, 3))
        ends = np.empty((count, 4, 2, 3))
        fwd, back, totals = [], [], []
        for k in range(4):
            sn, iv = side_nets[k], side_iv[k]
            pts = sn[:, 0, :, :3] / sn[:, 0, :, 3:]
            # the kernel's running min / max: a tie (0.0 and -0.0) keeps the first one
            low, high = pts[:, 0].copy(), pts[:, 0].copy()
            for c in range(1, pts.shape[1]):
                x = pts[:, c]
                np.copyto(low, x, where=x < low)
                np.copyto(high, x, where=x > high)
            lo[:, k], hi[:, k] = low, high
            ends[:, k, 0], ends[:, k, 1] = pts[:, 0], pts[:, -1]
            total = iv[:, 0, 0] + iv[:, -1, 1]
            totals.append(total)
            rows = np.concatenate([sn.reshape(count, -1), iv.reshape(count, -1)], axis=1)
            mirrored = (total[:, None, None] - iv)[:, ::-1, ::-1]
            rows_back = np.concatenate(
                [sn[:, ::-1, ::-1].reshape(count, -1), mirrored.reshape(count, -1)], axis=1
            )
            fwd.append(_row_bytes(rows))
            back.append(_row_bytes(rows_back))
        collapsed = (lo == hi).all(axis=2)  # (K, 4)
        p, q = nets.shape[1] - 1, nets.shape[2] - 1
        # one Bezier patch: n = p + 1 control points, the domain [knots[p], knots[p + 1]]
        domain = np.column_stack([ku[:, p], ku[:, p + 1], kv[:, q], kv[:, q + 1]])
        domain = np.ascontiguousarray(domain, dtype=np.float64)
        flat = collapsed.tolist()
        totals = [t.tolist() for t in totals]
        for r, s in enumerate(members):
            s._cache["side_table"] = (domain[r], lo[r], hi[r], collapsed[r], ends[r])
            s._cache["side_keys"] = [
                None if flat[r][k] else (fwd[k][r], back[k][r], totals[k][r]) for k in range(4)
            ]
        if len(members) == len(surfaces) and all(
            a is b for a, b in zip(members, surfaces, strict=True)
        ):
            whole = (domain, lo, hi, collapsed, ends)
    return whole


def _row_bytes(rows: np.ndarray) -> list[bytes]:
    """The bytes of each row of a 2-D float array (as ``row.tobytes()``)."""
    data = np.ascontiguousarray(rows).tobytes()
    size = rows.shape[1] * rows.itemsize
    return [data[a : a + size] for a in range(0, len(data), size)]


def _side_table(s: NurbsSurface) -> tuple:
    """Per surface, what :func:`_conform_boundaries` needs of its four sides
    (:data:`SIDES` order), kept on the surface object: the domain's ends (4,) (the side
    values), the side boxes lo, hi (4, 3) and collapsed (4,) (:func:`_side_boxes`, as
    in :func:`_side_geometry`), and each side's end points (4, 2, 3) (its first and
    last control point)."""
    cached = s._cache.get("side_table")
    if cached is None:
        lo, hi, collapsed, ends = _side_boxes(adaptive.surface_patches(s).nets)
        domain = np.array([*s.domain_u, *s.domain_v], dtype=np.float64)
        cached = s._cache["side_table"] = (domain, lo, hi, collapsed, ends)
    return cached


@nb.njit(cache=True, nogil=True)
def _side_boxes(nets):  # pragma: no cover - compiled
    """Boxes (4, 3) lo, hi of the control points of the four boundary sides (SIDES
    order) of Bezier nets (s_u, s_v, p + 1, q + 1, 4), all of space where a weight is
    not positive, (4,) whether each side's control points all coincide, and (4, 2, 3)
    each side's end points (its first and last control point, which it interpolates)."""
    su, sv, pu, pv = nets.shape[0], nets.shape[1], nets.shape[2], nets.shape[3]
    lo = np.full((4, 3), np.inf)
    hi = np.full((4, 3), -np.inf)
    bad = np.zeros(4, np.bool_)
    for k in range(4):
        count = sv * pv if k < 2 else su * pu
        for c in range(count):
            if k < 2:  # u0 / u1: the first / last row of the first / last patch row
                a, b = (0, 0) if k == 0 else (su - 1, pu - 1)
                w = nets[a, c // pv, b, c % pv]
            else:  # v0 / v1: the first / last column of the first / last patch column
                a, b = (0, 0) if k == 2 else (sv - 1, pv - 1)
                w = nets[c // pu, a, c % pu, b]
            if w[3] <= 0:
                bad[k] = True
            for d in range(3):
                x = w[d] / w[3]
                lo[k, d] = min(lo[k, d], x)
                hi[k, d] = max(hi[k, d], x)
    collapsed = np.zeros(4, np.bool_)
    for k in range(4):
        collapsed[k] = lo[k, 0] == hi[k, 0] and lo[k, 1] == hi[k, 1] and lo[k, 2] == hi[k, 2]
        if bad[k]:
            lo[k, :] = -np.inf
            hi[k, :] = np.inf
    ends = np.empty((4, 2, 3))
    last_u, last_v = (su - 1, pu - 1), (sv - 1, pv - 1)
    for k in range(4):
        for e in range(2):
            # u0 / u1: v runs from the first to the last patch column; v0 / v1: u over rows
            a, b = (0, 0) if k == 0 or (k >= 2 and e == 0) else last_u
            c, d = (0, 0) if k == 2 or (k < 2 and e == 0) else last_v
            w = nets[a, c, b, d]
            for q in range(3):
                ends[k, e, q] = w[q] / w[3]
    return lo, hi, collapsed, ends


def _side_box(s: NurbsSurface, side: str, tol: float) -> tuple[np.ndarray, np.ndarray]:
    """A box containing boundary side ``side`` of ``s``, grown by ``tol``: the box of its
    Bezier control points (rational convex hull property; weights > 0), or all of
    space if some weight is not positive."""
    _, _, lo, hi, _ = _side_geometry(s)[SIDES.index(side)]
    return lo - tol, hi + tol


def parallel_map(
    fn: Callable[..., Any], args: list[tuple], threads: int, pool: Executor | None = None
) -> list[Any]:
    """``[fn(*a) for a in args]``, on up to ``threads`` threads (the kernels release the
    GIL); on ``pool`` if given (one pool for all the rounds of a tessellation)."""
    if threads <= 1 or len(args) <= 1:
        return [fn(*a) for a in args]
    if pool is not None:
        return list(pool.map(lambda a: fn(*a), args))
    with ThreadPoolExecutor(max_workers=min(threads, len(args))) as own:
        return list(own.map(lambda a: fn(*a), args))


def thread_pool(threads: int, tasks: int) -> AbstractContextManager[Executor | None]:
    """A pool of ``min(threads, tasks)`` threads for :func:`parallel_map`, or None (as a
    context) when that is one thread."""
    if min(threads, tasks) <= 1:
        return nullcontext(None)
    return ThreadPoolExecutor(max_workers=min(threads, tasks))


def proof_threads(patches: int, threads: int) -> int:
    """numba threads for the proof kernel of one patch: all ``threads`` for a one-patch
    object, 1 when ``threads`` already run the patches side by side (no nesting)."""
    return threads if patches <= 1 else 1


def default_threads() -> int:
    """Threads for the patches of a multi-patch object: the machine's cores (at most 8).

    The HTTP service passes ``threads=1``: its worker processes take one core each.
    Read once per process: ``os.cpu_count()`` reads sysfs, ~20-50 us, on every call.
    """
    global _DEFAULT_THREADS
    if _DEFAULT_THREADS is None:
        _DEFAULT_THREADS = max(1, min(8, os.cpu_count() or 1))
    return _DEFAULT_THREADS


_DEFAULT_THREADS: int | None = None


def _object_size(surfaces: list[NurbsSurface]) -> float:
    """The largest control-net box diagonal ``|ptp(points)|`` of the surfaces (Python's
    ``max`` over them in order, NaN included). All nets in one numpy pass: a row per
    coordinate, each surface's stretch of it reduced (``reduceat``), and the norms
    ``sqrt((dx dx + dy dy) + dz dz)``, the sum in the order of ``np.linalg.norm``'s
    ``sqrt(d.dot(d))`` for a 3-vector: the same values as one surface at a time."""
    nets = [s.control_points.reshape(-1, 3) for s in surfaces]
    if len(nets) == 1:
        xyz = np.ascontiguousarray(nets[0].T)
        dx, dy, dz = xyz.max(1) - xyz.min(1)
        return math.sqrt(dx * dx + dy * dy + dz * dz)
    xyz = np.ascontiguousarray(np.concatenate(nets).T)
    sizes = np.fromiter((len(p) for p in nets), np.intp, len(nets))
    starts = np.cumsum(sizes) - sizes
    dx, dy, dz = np.maximum.reduceat(xyz, starts, 1) - np.minimum.reduceat(xyz, starts, 1)
    return max(np.sqrt(dx * dx + dy * dy + dz * dz).tolist())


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
        service's one-core workers). The first builds of a multi-patch object run in
        turn (each around its built neighbours' boundary vertices), and so do the
        conformity refits unless :data:`PARALLEL_REFITS`: the threads serve the
        independent builds of an incremental update. The mesh does not depend on it.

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
    size = _object_size(surfaces)
    if size == 0.0:
        raise TessellationError(
            "control_points: all control points coincide; the surface is "
            "a single point and has no triangles"
        )
    for i, s in enumerate(surfaces):
        check_knot_gaps(s, i if len(surfaces) > 1 else None)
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
