"""Two-sided meshes: vertices moved off the surface along the normal, certified both ways.

An inscribed mesh (every vertex on the surface) lies on one side of a convex
piece of surface, so only half of the tolerance band ``[-eps, +eps]`` is used.
Moving each vertex by ``delta = OFFSET * eps * sigma`` along the exact unit normal
(``sigma`` in [-1, 1] says on which side the surface bends, below) lets the flat
triangles straddle the surface: a triangle may then sag by about
``(1 + OFFSET) eps`` instead of ``eps``, i.e. about ``1 + OFFSET`` times the area.

Theorem (two-sided Hausdorff bound for vertices anywhere). Let parameter
triangles ``T`` tile the parameter domain D (they cover D), and for each T let
``F_T`` be its flat mesh triangle ``conv(V_0, V_1, V_2)`` with *arbitrary*
vertices ``V_k``. Let ``phi_T : T -> F_T`` be continuous with ``phi_T(T) = F_T``
(into and onto), and let ``b_T >= sup_{x in T} |S(x) - phi_T(x)|``. Then, with
``b = max_T b_T``, the two-sided Hausdorff distance between the surface S(D) and
the mesh (the union of the F_T) is at most b:

* surface -> mesh: a surface point ``S(x)`` has x in some T (the T cover D), and
  ``phi_T(x)`` is a mesh point (phi_T maps *into* F_T), so
  ``dist(S(x), mesh) <= |S(x) - phi_T(x)| <= b``;
* mesh -> surface: a mesh point y lies in some F_T, and ``y = phi_T(x)`` for
  some x in T (phi_T maps *onto* F_T), so ``dist(y, S) <= |phi_T(x) - S(x)| <= b``.

So a per-triangle bound on ``|S - phi_T|`` gives the surface -> mesh half only
if the parameter triangles cover the domain and phi_T lands in the flat
triangle, and the mesh -> surface half only if phi_T is onto the flat triangle.
Neither half needs ``V_k = S(x_k)``: the vertices may be anywhere.

What the proof machinery supplies (:mod:`tessellator.certify`): for a
triangle, ``phi_T = L o psi`` with L the affine map of T onto ``F_T`` (onto for any
vertices: an affine image of a triangle is the convex hull of the images of
its corners) and psi the quadratic edge reparametrisation of T. psi fixes the
corners and maps each edge onto itself monotonically (along an edge,
``g(s) = s (2 s - 1) + 4 s (1 - s) t`` has ``g' >= 0`` for ``t`` in [1/4, 3/4]) and T
into T, so its boundary map has degree 1 and psi is onto T (a missed interior
point would give a retraction of T onto its boundary). For a pole fan cell,
phi is the collapsed bilinear map ``(1 - s) P + s ((1 - t) B_j + t B_j+1)``, onto
the fan triangle for any P, B. The rational convex hull bound
``max_l |C_l| / W_l`` holds for any affine L, so it is ``b_T`` here unchanged.

Watertight: a vertex's position is computed once, from its parameters, and
shared by every triangle that uses it; copies of one surface point (a seam,
a pole) get identical positions (a pole row takes one normal and one offset),
so the mesh closes exactly where the inscribed one does. Vertices on C0 knot
lines (creases, where the normal jumps) and, for multi-patch objects, on
patch boundaries stay on the surface (offset 0), so shared boundaries still
conform. Normals are the exact surface normals at each vertex's parameters
(the normal of the surface point the vertex was moved from). The in-plane shifts
(:func:`in_plane_shift`) follow the same rules: copies take one shift, poles, creases
and pinned boundaries none.

``sigma = -(k1 + k2) / (|k1| + |k2|)`` from the principal curvatures (signed along
the normal ``S_u x S_v``): +1 / -1 where both bend the same way (the chord lies
on the side the surface bends towards, the offset goes the other way), 0 on
saddles with ``k1 = -k2`` and on flat pieces. It only places vertices; the
bound is always the proof's. With :data:`ROW_MODEL` (the default) sigma comes from
the interpolation error of the placement's row triangle instead
(:func:`row_offset_sign`): the same +-1 on bowls and cylinders, but about -+1/3 on a
symmetric saddle, signed by the curvature along the row (the row edge's sag dominates),
where the formula above gives 0; on the torus's inner half it even flips the side.
On saddles it is scaled by :data:`SADDLE_BOOST` (the vertices take the whole centre).

Placement for the wider band (:mod:`tessellator.adaptive` calls these for two-sided
meshes only; none of it is part of the certificate, every piece is proven as before):

* sizes grow by ``sqrt(1 + offset |sigma|)`` (a straddling piece may sag that much more);
* :func:`stagger_rows`: every other row shifted by half a step, so strips zip into
  near-equilateral triangles rather than split quads (about 1.3x the area per
  triangle at the same sag);
* :func:`limit_by_geodesic_curvature`: sizes capped so a mesh edge's in-plane bulge
  ``h^2 kappa_g / 8`` (kappa_g: geodesic curvature of the parameter line it follows)
  stays within a share of eps. The proof pairs each parameter triangle with its flat
  triangle, so that bulge counts as error even where the surface is flat (rings next
  to a pole, the rim of the bullet's base disk); with two-sided sizes it is what
  fails first there, and the refinement that follows is wasteful;
* :func:`limit_by_twist`: rows next to a pole that rows run into get points close to
  it (a zipper diagonal there curves within the surface by ``h_v dphi / 4``);
* :data:`CANDIDATES` (offset, bulge share, growing calibration, twist, stagger) x both row
  directions are built and the smallest certified mesh is kept
  (:data:`BOTH_DIRECTIONS`): the refinement after the first proofs reacts to these
  erratically;
* :func:`cap_offsets_by_local_sag`: where the triangles stay far smaller than the
  curvature allows (nearly flat caps, squeezed rows) the offset is cut to the centre of
  the local sag, estimated from the placed rows (an offset only adds error there);
* :func:`share_at_poles` and :func:`has_poor_triangles`: rows running into a pole give
  every copy of it one position, and a candidate with collinear triangles (rows zipped
  into a flat pole) or angles below :data:`MIN_ANGLE_DEG` is kept only if no other is
  free of them.

* :func:`in_plane_shift`: vertices also move within the tangent plane, by half the
  in-plane bulge of their row edges (a ring's geodesic curvature costs the proof its
  bulge even where the surface is flat; centring it halves that), with the same rules
  for poles, creases, seams and pinned boundaries as the offset. Measured (``mmt bench
  tessellate``, eps 0.05 ... 0.002): torus 512 -> 448 at eps 0.02, 968 -> 856, 1,872 ->
  1,584, 4,608 -> 4,576; bullet 416 -> 392, 1,736 -> 1,320 at 0.005 / 0.002; hourglass
  640 -> 568, 2,560 -> 2,344 at 0.02 / 0.005; the other rows and the sphere unchanged.

* :func:`select` and :func:`coarsen`: candidates are compared by their triangles after
  the weld (:func:`welded_triangles`), and the two smallest are coarsened: rows dropped or
  thinned one move at a time while every piece still proves <= eps (at coarse tolerances
  the knots fix most rows and whole rows or steps are the unit, so the refinement ends
  with pieces far below eps).

Measured (unit sphere, ``tessellate(sphere(), eps, two_sided=True)``): 104 / 256 / 576 /
1,152 / 2,752 triangles at eps 0.05 / 0.02 / 0.01 / 0.005 / 0.002, i.e. 1.12 / 1.07 /
1.20 / 1.20 / 1.14 times the inscribed lower bound ``4 pi / Omega_eq`` (the test
checks <= 1.5 with the meter).
"""

from __future__ import annotations

from dataclasses import replace
from functools import lru_cache

import numpy as np

from tessellator.bezier_eval import patch_points
from tessellator.certify import triangle_bounds

#: vertex offset as a fraction of eps (the proof needs room: every bound is >= the offset,
#: and near a vertex the tangential part of ``S - L o psi`` adds to it). Measured on the
#: study's four shapes at eps 0.01 and 0.002 (total triangles, one-sided 33,174): 0.8 ->
#: 35,150, 0.6 -> 31,914, 0.5 -> 29,922, 0.4 -> 31,246, 0.3 -> 30,872 (before staggered
#: rows; now the default where no candidate sets one, :data:`CANDIDATES` try 0.5 and 0.65).
OFFSET = 0.5
#: stagger every other row by half a step (:func:`stagger_rows`; two-sided placement only)
STAGGER = True
#: build both row directions and keep the smaller certified mesh (one-sided meshes build
#: the direction whose first placement is smaller; two-sided ones often prove better in
#: the other: on the unit sphere the meridian rows beat the latitude rings at eps <= 0.02)
BOTH_DIRECTIONS = True


def offset_sign(k1: np.ndarray, k2: np.ndarray, defined: np.ndarray) -> np.ndarray:
    """``sigma`` in [-1, 1] on a sample grid (see the module docstring); (nu, nv).

    Rows where no sample is defined (a pole) take the mean of the nearest row
    that has defined samples, so every copy of a pole gets the same value.
    """
    total = np.abs(k1) + np.abs(k2)
    scale = float(total.max()) if total.size else 0.0
    flat = total <= 1e-9 * scale + 1e-300
    sigma = np.where(flat | ~defined, 0.0, -(k1 + k2) / np.where(flat, 1.0, total))
    _fill_collapsed(sigma, defined)
    _fill_collapsed(sigma.T, defined.T)
    return sigma


def _fill_collapsed(sigma: np.ndarray, defined: np.ndarray) -> None:
    """Rows of ``sigma`` with no defined sample take the mean of the nearest row with
    some (in place). A pole is a collapsed row in one orientation and a collapsed
    column in the other; without this a pole's 0 would pull the offset of every
    triangle around it to about a third of the others'."""
    good_rows = np.nonzero(defined.any(axis=1))[0]
    if good_rows.size:
        for i in np.nonzero(~defined.any(axis=1))[0]:
            nearest = good_rows[np.argmin(np.abs(good_rows - i))]
            sigma[i, :] = sigma[nearest, defined[nearest]].mean()


def interpolate(grid: np.ndarray, u_fine: np.ndarray, v_fine: np.ndarray, uv: np.ndarray):
    """Bilinear interpolation of a sample grid (nu, nv) at parameters uv (m, 2)."""
    iu = np.clip(np.searchsorted(u_fine, uv[:, 0]) - 1, 0, len(u_fine) - 2)
    iv = np.clip(np.searchsorted(v_fine, uv[:, 1]) - 1, 0, len(v_fine) - 2)
    tu = np.clip((uv[:, 0] - u_fine[iu]) / (u_fine[iu + 1] - u_fine[iu]), 0, 1)
    tv = np.clip((uv[:, 1] - v_fine[iv]) / (v_fine[iv + 1] - v_fine[iv]), 0, 1)
    return (
        (1 - tu) * (1 - tv) * grid[iu, iv]
        + tu * (1 - tv) * grid[iu + 1, iv]
        + (1 - tu) * tv * grid[iu, iv + 1]
        + tu * tv * grid[iu + 1, iv + 1]
    )


def crease_values(surface, direction: str) -> np.ndarray:
    """Interior knot lines in ``direction`` across which the normal jumps (creases).

    Only knots of multiplicity >= degree can be creases (elsewhere the surface is
    C1); of those, a line counts as a crease if the unit normals just before and
    just after it (1e-9 of the span away, at 33 points along it) differ by more
    than 1e-4 anywhere. A double knot of the exact circle, for example, is C0 in
    its parametrisation but has a continuous normal, so it is no crease.
    """
    from tessellator.evaluate import normals

    knots = surface.knots_u if direction == "u" else surface.knots_v
    degree = surface.degree_u if direction == "u" else surface.degree_v
    lo, hi = surface.domain_u if direction == "u" else surface.domain_v
    olo, ohi = surface.domain_v if direction == "u" else surface.domain_u
    values, counts = np.unique(knots, return_counts=True)
    candidates = values[(counts >= degree) & (values > lo) & (values < hi)]
    out = []
    t = np.linspace(olo, ohi, 35)[1:-1]
    for x in candidates:
        step = 1e-9 * (hi - lo)
        sides = []
        for y in (x - step, x + step):
            uv = (np.full_like(t, y), t) if direction == "u" else (t, np.full_like(t, y))
            sides.append(normals(surface, *uv))
        ok = (np.linalg.norm(sides[0], axis=1) > 0.5) & (np.linalg.norm(sides[1], axis=1) > 0.5)
        if np.any(np.linalg.norm(sides[0] - sides[1], axis=1)[ok] > 1e-4):
            out.append(x)
    return np.asarray(out, float)


def stagger_rows(rows: list[np.ndarray], breaks: np.ndarray, collapsed: np.ndarray) -> None:
    """Shift every odd interior row by half a step, in place (staggered rows).

    rows : list of (k_i,) sorted v-values, each containing every break; breaks : (b,)
    the v-knots; collapsed : (len(rows),) bool, poles (left alone).

    Rows placed independently by the same density put their points side by side, and
    the zipper then splits quads into right triangles, whose circumradius (what the
    sag of a curved piece grows with) is half the quad's diagonal. With every other
    row shifted by half a step the strips zip into near-isosceles triangles, about
    equilateral where the metric's strip height and row spacing are: about 1.3 times
    the area per triangle at the same sag. A shifted row keeps its breaks (knot lines
    stay mesh edges), so each knot interval gets one more point; intervals with a
    single step are kept (shifting would double them). The first and last rows are
    never shifted (patch boundaries, seams, forced vertices). Placement only: every
    piece is proven as before.
    """
    for i in range(1, len(rows) - 1, 2):
        if not collapsed[i]:
            rows[i] = staggered(rows[i], breaks)


def staggered(row: np.ndarray, breaks: np.ndarray) -> np.ndarray:
    """One row shifted by half a step (:func:`stagger_rows`); row (k,), breaks (b,)."""
    mids = 0.5 * (row[1:] + row[:-1])
    interval = np.searchsorted(breaks, mids)
    steps = np.bincount(interval, minlength=len(breaks) + 1)
    single = steps[interval] < 2
    return np.union1d(breaks, mids[~single])


def share_at_poles(
    points: np.ndarray, normals: np.ndarray, delta: np.ndarray, offsets: np.ndarray, scale: float
) -> None:
    """Give every copy of a pole at the row ends one normal and one offset, in place.

    points : (n, 3) surface points of the row vertices (before the offset); normals :
    (n, 3); delta : (n,); offsets : (rows + 1,) start of each row in them.

    With rows running *into* a pole (the other orientation has a collapsed row there),
    the first (or last) point of every row is the same surface point; its normal is
    taken at a parameter nudged off the pole (:func:`tessellator.bezier_eval.patch_normals`),
    which differs from row to row by about 1e-7, so the moved copies would not weld.
    """
    for ends in (offsets[:-1], offsets[1:] - 1):
        if len(ends) > 1 and np.ptp(points[ends], axis=0).max() <= 1e-12 * scale:
            normals[ends] = normals[ends[0]]
            delta[ends] = delta[ends[0]]


#: a candidate mesh with a triangle of three distinct corners and a smaller angle (degrees)
#: is kept only if no candidate is free of such triangles (slivers are bad contact planes)
MIN_ANGLE_DEG = 5.0


def has_poor_triangles(vertices: np.ndarray, faces: np.ndarray) -> bool:
    """True if some triangle with three distinct corners has an angle below
    :data:`MIN_ANGLE_DEG` or no area (:func:`has_flat_triangles`).

    vertices : (n, 3); faces : (m, 3). Triangles with two coincident corners (copies of
    a pole, dropped by the weld) do not count.
    """
    if has_flat_triangles(vertices, faces):
        return True
    p = vertices[faces]
    e = np.stack([p[:, 1] - p[:, 0], p[:, 2] - p[:, 1], p[:, 0] - p[:, 2]], 1)
    length = np.linalg.norm(e, axis=2)
    distinct = length.min(axis=1) > 1e-12 * length.max(axis=1)
    if not distinct.any():
        return False
    e, length = e[distinct], length[distinct]
    # angle at each corner between the two edges leaving it
    cos = [
        -np.einsum("ij,ij->i", e[:, (k + 2) % 3], e[:, k]) / (length[:, (k + 2) % 3] * length[:, k])
        for k in range(3)
    ]
    return bool(np.max(cos) > np.cos(np.radians(MIN_ANGLE_DEG)))


def has_flat_triangles(vertices: np.ndarray, faces: np.ndarray) -> bool:
    """True if some triangle with three distinct corners has (almost) no area.

    vertices : (n, 3); faces : (m, 3). Rows running into a pole on a flat piece (the
    base disk of the bullet) can zip two points of one row with the pole, which lies on
    that row's straight line: a triangle of three collinear corners, which has no
    normal (a haptic contact plane needs one). Triangles with two coincident corners
    (two copies of the pole) are dropped by the weld and do not count. Same test as
    :func:`tessellator.mesh.triangle_quality`'s degenerate count (area^2 against
    1e-12 of the longest edge^2).
    """
    p = vertices[faces]
    e = np.stack([p[:, 1] - p[:, 0], p[:, 2] - p[:, 1], p[:, 0] - p[:, 2]], 1)
    length2 = np.einsum("tij,tij->ti", e, e)
    area2 = np.linalg.norm(np.cross(e[:, 0], -e[:, 2]), axis=1)
    longest2 = length2.max(axis=1)
    distinct = length2.min(axis=1) > 1e-24 * longest2
    return bool(np.any(distinct & (area2 <= 1e-12 * longest2)))


def line_curvatures(
    pts: np.ndarray, t_fine: np.ndarray, breaks: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Geodesic and normal curvature of the parameter lines along axis 1 of ``pts``.

    pts : (nu, nv, 3) surface points on the fine grid, the lines run along axis 1 at
    parameters t_fine (nv,), which contain the knots ``breaks``. Returns ``(kappa_g,
    kappa_n)``, both (nu, nv): the discrete curvature vector (turn of the unit tangent
    over the mean step) split into its part along the surface normal (kappa_n, signed
    along ``S_u x S_v`` estimated from the grid, the sign convention of the principal
    curvatures) and the length of the rest (kappa_g); 0 where the line collapses. At a
    knot the neighbour of smaller geodesic curvature is taken (the line may kink there;
    a kink is no curvature of either side).
    """
    d = np.diff(pts, axis=1)  # (nu, nv - 1, 3)
    length = np.linalg.norm(d, axis=2)
    tiny = length <= 1e-12 * (length.max() + 1e-300)
    unit = d / np.where(tiny, 1.0, length)[..., None]
    step = np.maximum(length[:, 1:] + length[:, :-1], 1e-300)[..., None]
    k = 2 * (unit[:, 1:] - unit[:, :-1]) / step
    across = np.gradient(pts, axis=0)[:, 1:-1]
    n = np.cross(across, unit[:, 1:] + unit[:, :-1])
    n_len = np.linalg.norm(n, axis=2)
    n = n / np.where(n_len > 0, n_len, 1.0)[..., None]
    kn = np.einsum("ijk,ijk->ij", k, n)
    kg = np.linalg.norm(k - kn[..., None] * n, axis=2)
    bad = tiny[:, 1:] | tiny[:, :-1] | (n_len <= 0)
    kg[bad], kn[bad] = 0.0, 0.0
    out_g, out_n = np.zeros(pts.shape[:2]), np.zeros(pts.shape[:2])
    out_g[:, 1:-1], out_n[:, 1:-1] = kg, kn
    for out in (out_g, out_n):
        out[:, 0], out[:, -1] = out[:, 1], out[:, -2]
    for b in np.nonzero(np.isin(t_fine, breaks))[0]:
        if 0 < b < len(t_fine) - 1:
            side = np.where(out_g[:, b - 1] <= out_g[:, b + 1], b - 1, b + 1)
            rows = np.arange(len(side))
            out_g[:, b], out_n[:, b] = out_g[rows, side], out_n[rows, side]
    return out_g, out_n


def geodesic_curvatures(pts: np.ndarray, t_fine: np.ndarray, breaks: np.ndarray) -> np.ndarray:
    """Geodesic curvature of the parameter lines along axis 1 of ``pts`` (nu, nv); see
    :func:`line_curvatures`."""
    return line_curvatures(pts, t_fine, breaks)[0]


def _barycentric_lattice(n: int) -> np.ndarray:
    """Barycentric coordinates (m, 3) of the lattice with n steps per edge of a triangle."""
    g = np.arange(n + 1) / n
    return np.array([(a, b, 1 - a - b) for a in g for b in g if a + b <= 1 + 1e-12])


@lru_cache(maxsize=1)
def _row_triangle_errors(n: int = 40) -> tuple[np.ndarray, np.ndarray]:
    """Interpolation errors of ``X^2 / 2`` and ``Y^2 / 2`` over an equilateral triangle
    (circumradius 1) with one edge along X, at barycentric lattice points; (m,) each.

    A row triangle of the placement is about equilateral in the metric with an edge
    along its row (X), both up and down (a reflection in X leaves both errors alone).
    """
    bary = _barycentric_lattice(n)
    ang = np.radians([90.0, 210.0, 330.0])
    corners = np.stack([np.cos(ang), np.sin(ang)], 1)
    p = bary @ corners
    return (
        p[:, 0] ** 2 / 2 - bary @ (corners[:, 0] ** 2 / 2),
        p[:, 1] ** 2 / 2 - bary @ (corners[:, 1] ** 2 / 2),
    )


@lru_cache(maxsize=4)
def _hull_points(xs: bytes, ys: bytes) -> np.ndarray:
    """Indices of the 2-D points (x, y) (given as the bytes of two float arrays) on or
    within 1e-12 (relative) of their convex hull's boundary: the max and min of any linear
    form ``a x + b y`` over all the points are taken among them (exactly the same values:
    the same products and sums, evaluated for a subset that holds every extreme)."""
    from scipy.spatial import ConvexHull

    p = np.column_stack([np.frombuffer(xs), np.frombuffer(ys)])
    hull = ConvexHull(p)
    # facet equations n . x + c <= 0 inside; keep points on (or next to) some facet
    gap = p @ hull.equations[:, :2].T + hull.equations[:, 2]
    size = np.abs(p).max()
    return np.nonzero((gap >= -1e-12 * size).any(axis=1))[0]


def row_offset_sign(
    k_row: np.ndarray, k_across: np.ndarray, kmax: np.ndarray, stretch: float
) -> np.ndarray:
    """``sigma = centre / half-width`` of a row triangle's interpolation error, any shape.

    k_row, k_across : normal curvatures along the row and across it (signed along the
    normal), kmax : the largest principal curvature magnitude, all (...); stretch : the
    placement's MAX_STRETCH. In the placement metric (``|k| + kmax / stretch^2`` per
    direction) the surface is ``(A X^2 + B Y^2) / 2`` over an equilateral triangle, with
    ``A = k_row / (|k_row| + kmax / stretch^2)`` and B likewise; its interpolation error
    ranges over ``[lo, hi]`` (:func:`_row_triangle_errors`). Moving the vertices by the
    centre ``(lo + hi) / 2`` leaves ``(hi - lo) / 2`` of the one-sided ``max(-lo, hi)``:
    with ``delta = offset eps sigma`` the sizes may grow by ``1 + offset |sigma|`` in
    area, exactly the placement's rule. +-1 where both bend the same way or one is flat
    (as :func:`offset_sign`), but about -+1/3 on a symmetric saddle (0 there in
    :func:`offset_sign`), with the sign of the row's own curvature: the row edge's sag
    dominates a row triangle's error.
    """
    e_x, e_y = _row_triangle_errors()
    on_hull = _hull_points(e_x.tobytes(), e_y.tobytes())
    e_x, e_y = e_x[on_hull], e_y[on_hull]  # the extremes of a linear form lie on the hull
    floor = kmax / stretch**2
    a = k_row / np.maximum(np.abs(k_row) + floor, 1e-300)
    b = k_across / np.maximum(np.abs(k_across) + floor, 1e-300)
    flat = np.ravel
    err = flat(a)[:, None] * e_x[None, :] + flat(b)[:, None] * e_y[None, :]
    lo, hi = err.min(axis=1), err.max(axis=1)
    half = (hi - lo) / 2
    sigma = np.where(half > 1e-12, (lo + hi) / 2 / np.where(half > 1e-12, half, 1.0), 0.0)
    return np.clip(sigma, -1.0, 1.0).reshape(np.shape(k_row))


def context_offset_sign(ctx, stretch: float) -> np.ndarray:
    """:func:`row_offset_sign` on a placement context's fine grid (rows along v), with
    poles filled as in :func:`offset_sign`; (nu, nv). Only used when
    :data:`ROW_MODEL` is set."""
    _, k_row = line_curvatures(ctx.pts, ctx.v_fine, ctx.v_breaks)
    k_across = ctx.k1 + ctx.k2 - k_row  # normal curvatures of orthogonal directions add up
    kmax = np.maximum(np.abs(ctx.k1), np.abs(ctx.k2))
    defined = ctx._ok
    sigma = np.where(defined, row_offset_sign(k_row, k_across, kmax, stretch), 0.0)
    saddle = defined & (ctx.k1 * ctx.k2 < 0)
    sigma = np.where(saddle, np.clip(SADDLE_BOOST * sigma, -1.0, 1.0), sigma)
    _fill_collapsed(sigma, defined)
    _fill_collapsed(sigma.T, defined.T)
    return sigma


#: offset side from the row-triangle error model (:func:`row_offset_sign`) instead of the
#: principal curvatures alone (:func:`offset_sign`)
ROW_MODEL = True

#: on saddles (``k1 k2 < 0``) the row-model sigma is multiplied by this (then clipped to
#: [-1, 1]): ``1 / 0.65`` makes the 0.65-offset candidates move a saddle vertex by the
#: whole centre of its row triangle's error range (``eps / 3`` on a symmetric saddle)
#: instead of 0.65 of it. The offset fraction below 1 leaves the proof room where the
#: offset is near eps (every bound is >= the offset); on a saddle the offset is at most
#: about a third of eps, far from that limit. Theory (constant Hessian, lattice of
#: congruent triangles, band [-eps, eps] shared by a constant offset): on a symmetric
#: saddle the equilateral row triangle with an edge along a principal direction has area
#: 4.62 eps / sqrt(|K|) when the offset is the full centre, 4.14 at 0.65 of it, 3.46 at
#: none (error range [-3/8, 3/16] R^2 |k|, see :func:`row_offset_sign`); 4.62 is also the
#: best over all triangle shapes (the inscribed optimum is 4.47, so on a saddle the band
#: buys at most 3 % over the best inscribed mesh); rows along an asymptotic direction
#: reach only 4.0. Measured (``mmt bench tessellate``, torus, eps 0.02 / 0.01 / 0.005,
#: before the sag cap and the new candidates): 608 -> 576, 1,152 -> 1,104, 2,160 -> 2,144
#: triangles; sphere, bullet and hourglass unchanged; boosts 1.3 / 1.75 / 2.0 were worse
#: on some rows.
SADDLE_BOOST = 1.0 / 0.65


#: default share of eps a parameter line's in-plane bulge may take (0: no limit;
#: :data:`CANDIDATES` sets it per candidate). The proof pairs
#: each parameter triangle with its flat triangle, so a mesh edge whose parameter line
#: curves *within* the surface (rings near a pole, the rim of a flat disk) costs its
#: bulge ``h^2 kappa_g / 8`` even where the surface is flat; two-sided sizes are larger,
#: so this is what first fails near poles without the limit.
GEODESIC = 0.0


def limit_by_geodesic_curvature(h_u, h_v, ctx, eps: float, share: float = GEODESIC):
    """Sizes (h_u, h_v) on the fine grid capped so ``h^2 kappa_g / 8 <= share eps``.

    h_u (across rows: the u-lines' spacing, bounded by the curvature of the lines
    along u) and h_v (along rows, by the curvature of the rows). Placement only.
    """
    if share <= 0:
        return h_u, h_v
    key = "_geodesic_curvatures"
    kg = getattr(ctx, key, None)
    if kg is None:
        kg_v = geodesic_curvatures(ctx.pts, ctx.v_fine, ctx.v_breaks)
        kg_u = geodesic_curvatures(ctx.pts.transpose(1, 0, 2), ctx.u_fine, ctx.u_breaks).T
        kg = (kg_u, kg_v)
        setattr(ctx, key, kg)
    kg_u, kg_v = kg
    limit = 8.0 * share * eps
    cap_u = np.sqrt(limit / np.maximum(kg_u, 1e-300))
    cap_v = np.sqrt(limit / np.maximum(kg_v, 1e-300))
    return np.minimum(h_u, cap_u), np.minimum(h_v, cap_v)


#: (offset, geodesic share, grow, twist) of the two-sided candidates tried per row
#: direction (each certified; the smallest mesh is kept); grow: the first calibration
#: may also enlarge the sizes (when the median proven-to-planned sag ratio is below
#: :data:`GROW_BELOW`), not only shrink them; twist: rows are also limited by the twist
#: bulge of the zipper's diagonals (:func:`limit_by_twist`, with the geodesic share).
#: The refinement after the first proofs reacts to all of these erratically (a changed
#: first placement can double or halve the refinement), so several are tried. Chosen as
#: the best 4 of 16 combinations (offset {0.5, 0.65, 0.8} x share {0, 0.5} x grow, and
#: twist for share 0.5) on the study's four shapes at eps 0.05, 0.02, 0.01, 0.005, 0.002
#: (geometric mean of triangles / one-sided adaptive: 0.634; best single one 0.701): fitted
#: to the shapes the goal is stated on. With the local sag cap (:data:`SAG_CAP`: an offset
#: never exceeds 1.25x its row triangle's error centre) larger nominal offsets pay off
#: where the triangles are as large as the curvature allows; re-chosen then among about
#: 30 four-candidate sets (offsets 0.5 ... 1.0, shares 0 / 0.25 / 0.5, twist) on the same
#: shapes and eps (``mmt bench tessellate``; rows with >= 35 % fewer triangles than
#: one-sided adaptive on the torus, bullet and hourglass: 6 -> 8 of 15, the sphere's
#: 1.07-1.20x the inscribed bound kept), and a fifth from the old set added (9 of 15; it
#: is mostly abandoned early, so it costs little): again fitted to those shapes. Fifth field:
#: staggered rows (:func:`stagger_rows`); third: "sag" calibrates by the chords' own sag
#: (:func:`calibration_ratio`). The sixth (sag calibration) was the best of 60 (offset 0.5
#: ... 1.0 x share/twist x stagger x calibration) on the torus at eps 0.01 after coarsening
#: (1,000 -> 960 triangles): fitted to that row.
CANDIDATES = (
    (0.9, 0.0, True, False, True),
    (0.65, 0.0, True, False, True),
    (0.5, 0.5, True, False, True),
    (0.8, 0.5, True, True, True),
    (0.65, 0.5, True, False, True),
    (0.65, 0.0, "sag", False, True),
)
#: a growing calibration acts only below this ratio (close to 1 it would only add noise)
GROW_BELOW = 0.98


def twist(ctx) -> np.ndarray:
    """``|S_uv|`` tangential part on a placement context's fine grid, in parameter units;
    (nu, nv), kept on the context.

    From the grid's mixed differences; where the normal is undefined (a pole) the
    nearest defined sample along v is taken (the mixed derivative itself is regular
    there: at a pole of a surface of revolution it is ``r'(v) phi'(u) e_phi``).
    """
    cached = getattr(ctx, "_twist", None)
    if cached is not None:
        return cached
    p = ctx.pts
    u, v = ctx.u_fine, ctx.v_fine
    mixed = np.zeros_like(p)
    du = (u[2:] - u[:-2])[:, None, None]
    dv = (v[2:] - v[:-2])[None, :, None]
    mixed[1:-1, 1:-1] = (p[2:, 2:] - p[2:, :-2] - p[:-2, 2:] + p[:-2, :-2]) / (du * dv)
    for axis in (0, 1):  # edges: copy the neighbouring line
        idx = [slice(None)] * 3
        for a, b in ((0, 1), (-1, -2)):
            idx[axis] = a
            src = list(idx)
            src[axis] = b
            mixed[tuple(idx)] = mixed[tuple(src)]
    n = np.cross(np.gradient(p, u, axis=0), np.gradient(p, v, axis=1))
    n_len = np.linalg.norm(n, axis=2)
    ok = n_len > 1e-12 * (n_len.max() + 1e-300)
    n = n / np.where(ok, n_len, 1.0)[..., None]
    tan = mixed - np.einsum("ijk,ijk->ij", mixed, n)[..., None] * n
    m = np.where(ok, np.linalg.norm(tan, axis=2), np.nan)
    for row in m:  # undefined samples: nearest defined one along the row
        bad = np.isnan(row)
        if bad.any() and not bad.all():
            good = np.nonzero(~bad)[0]
            row[bad] = row[good[np.abs(good[None, :] - np.nonzero(bad)[0][:, None]).argmin(1)]]
    m = np.nan_to_num(m)
    ctx._twist = m
    return m


def limit_by_twist(density_v, u_lines, k, t, ctx, eps: float, share: float):
    """Row densities (points per unit v; (rows, nv)) raised so a strip's diagonals bulge
    by at most ``share eps`` in the tangent plane.

    A zipper diagonal spans ``(du, dv)`` in parameters; its image curves within the
    surface by ``|S_uv,tan| du dv / 4`` (the twist term of the second derivative along
    it), which the per-triangle proof pays for. Next to a pole that rows run into it is
    ``h_v dphi / 4`` (dphi: the angle between neighbouring rows), linear in the step,
    and no limit on h_u or h_v alone sees it. du is the wider of the row's two strips;
    so ``dv <= 4 share eps / (|S_uv,tan| du)``. Placement only.
    """
    if share <= 0 or len(u_lines) < 2:
        return density_v
    m = twist(ctx)
    m_row = (1 - t) * m[k] + t * m[k + 1]
    gaps = np.diff(u_lines)
    du = np.maximum(np.concatenate([[gaps[0]], gaps]), np.concatenate([gaps, [gaps[-1]]]))
    return np.maximum(density_v, m_row * du[:, None] / (8.0 * share * eps))


#: vertex offsets capped by the centre of the local row triangle's error
#: (:func:`cap_offsets_by_local_sag`, called by the placement before
#: :func:`share_at_poles`). Measured (``mmt bench tessellate``, eps 0.05 ... 0.002, with
#: the four candidates then in use):
#: hourglass 1,456 -> 1,328 and 6,480 -> 6,000 triangles at eps 0.01 / 0.002, torus 256 ->
#: 216 and 1,104 -> 1,080 at 0.05 / 0.01, bullet 2,328 -> 2,272 at 0.002, a few rows up by
#: 1-5 %; the sphere unchanged. It also lets larger nominal offsets pay (:data:`CANDIDATES`)
SAG_CAP = True
#: the cap is this times the estimated centre: the estimate only sees the row neighbours
#: and the nearest points of the neighbouring rows (1.0 lost the sphere's 112 at eps 0.05:
#: 144; 1.5 lost the hourglass at eps 0.002: 7,664)
SAG_CAP_SCALE = 1.25


@lru_cache(maxsize=1)
def _row_triangle_parts(n: int = 12) -> tuple[np.ndarray, np.ndarray]:
    """Interpolation errors of ``X^2 / 2`` and ``Y^2 / 2`` over the row triangle with base
    (-1/2, 0)-(1/2, 0) and apex (0, 1), at barycentric lattice points; (m,) each. Over the
    triangle of base h and height w the error of ``(A X^2 + B Y^2) / 2`` is
    ``A h^2 e_x + B w^2 e_y``."""
    bary = _barycentric_lattice(n)
    corners = np.array([[-0.5, 0.0], [0.5, 0.0], [0.0, 1.0]])
    p = bary @ corners
    return (
        p[:, 0] ** 2 / 2 - bary @ (corners[:, 0] ** 2 / 2),
        p[:, 1] ** 2 / 2 - bary @ (corners[:, 1] ** 2 / 2),
    )


@lru_cache(maxsize=1)
def _centre_table(samples: int = 1441) -> tuple[np.ndarray, np.ndarray]:
    """Centre of ``cos(t) e_x + sin(t) e_y`` over the row triangle (:func:`_row_triangle_parts`)
    at ``samples`` angles t in [-pi, pi]; ``(t, centre)``, each (samples,)."""
    e_x, e_y = _row_triangle_parts()
    t = np.linspace(-np.pi, np.pi, samples)
    err = np.cos(t)[:, None] * e_x[None, :] + np.sin(t)[:, None] * e_y[None, :]
    return t, (err.max(axis=1) + err.min(axis=1)) / 2


def _row_triangle_centre(a_h2: np.ndarray, b_w2: np.ndarray) -> np.ndarray:
    """Centre of ``a_h2 e_x + b_w2 e_y`` over the row triangle, elementwise (n,): it is
    homogeneous of degree 1 in (a_h2, b_w2), so ``r c(t)`` with polar coordinates (r, t)
    of the pair and c tabulated (:func:`_centre_table`, linear between 0.25 degree steps)."""
    t, c = _centre_table()
    return np.hypot(a_h2, b_w2) * np.interp(np.arctan2(b_w2, a_h2), t, c)


def cap_offsets_by_local_sag(
    points: np.ndarray, normals: np.ndarray, delta: np.ndarray, offsets: np.ndarray, scale: float
) -> None:
    """Cap each vertex offset by the centre of the error of the row triangles around it,
    in place.

    points : (n, 3) surface points of the row vertices (before the offset); normals :
    (n, 3); delta : (n,) signed offsets along the normals; offsets : (rows + 1,) start of
    each row in them.

    ``delta = OFFSET eps sigma`` assumes the triangles are as large as the curvature
    allows (sag about eps). Where something else keeps them smaller (nearly flat end caps,
    rows squeezed by the stretch limit, the geodesic or twist limits, gradation) the sag is
    far below eps, and an offset of 0.65 eps only adds error: every bound is at least the
    offset. Here the surface's height over each vertex's tangent plane at its row
    neighbours (``n . (Q - P)``, which is ``k_row h^2 / 2`` to second order) and at the
    nearest points of the neighbouring rows (less the row curvature's share
    ``k_row dx^2 / 2`` of their offset dx along the row) gives the row triangle's curvature
    terms ``A h^2`` and ``B w^2`` (:func:`_row_triangle_parts`), hence the centre c of its
    interpolation error (the best offset for it). |delta| is capped at
    :data:`SAG_CAP_SCALE` |c| where c lies on the side of delta, at 0 where it lies on
    the other side, except on a local saddle (``A h^2`` and ``B w^2`` of opposite signs):
    there the row model decides and delta is left alone. A pole sees one direction only
    (its neighbours are copies of it along a collapsed row, or across rows running into
    it): the surface is taken as curved alike both ways there, and a row of copies gets
    the smallest cap of its copies. Placement only: every piece is proven for the offsets
    it ends up with.
    """
    rows = len(offsets) - 1
    if rows < 2 or len(points) == 0:
        return
    m = len(points)
    row = np.repeat(np.arange(rows), np.diff(offsets))
    # row neighbours: the next point of the same row (heights over each one's tangent plane)
    d = points[1:] - points[:-1]
    same_row = row[1:] == row[:-1]
    step = np.linalg.norm(d, axis=1)
    h, cnt, spacing = np.zeros(m), np.zeros(m), np.zeros(m)
    tangent = np.zeros((m, 3))
    w = same_row.astype(float)
    h[:-1] += w * np.einsum("ij,ij->i", d, normals[:-1])
    h[1:] += w * np.einsum("ij,ij->i", -d, normals[1:])
    cnt[:-1] += w
    cnt[1:] += w
    spacing[:-1] += w * step
    spacing[1:] += w * step
    tangent[:-1] += w[:, None] * d
    tangent[1:] += w[:, None] * d
    along = h / np.maximum(cnt, 1)
    spacing /= np.maximum(cnt, 1)
    tangent /= np.maximum(np.linalg.norm(tangent, axis=1), 1e-300)[:, None]
    # the nearest point of each neighbouring row, searched near the same fraction of the
    # row's length (rows follow one parameter direction): three candidates, nearest in 3-D
    arc = np.zeros(m)
    arc[1:] = np.cumsum(np.where(same_row, step, 0.0))
    first = offsets[:-1][row]
    last = (offsets[1:] - 1)[row]
    length = arc[last] - arc[first]
    frac = np.where(length > 0, (arc - arc[first]) / np.where(length > 0, length, 1.0), 0.0)
    key = 2.0 * row + frac  # sorted: rows are consecutive, fractions grow along a row
    hs, cnt = np.zeros(m), np.zeros(m)
    for side in (-1, 1):
        target = row + side
        ok = (target >= 0) & (target < rows)
        tq = np.clip(target, 0, rows - 1)
        k = np.searchsorted(key, 2.0 * tq + frac)
        lo, hi = offsets[:-1][tq], offsets[1:][tq] - 1
        cand = np.stack([np.clip(k + c, lo, hi) for c in (-1, 0, 1)], 1)
        dist = np.linalg.norm(points[cand] - points[:, None, :], axis=2)
        j = cand[np.arange(m), dist.argmin(axis=1)]
        d = points[j] - points
        # the neighbour's height less the row curvature's share of it (it sits dx along
        # the row as well as across: a staggered row's nearest point)
        dx = np.einsum("ij,ij->i", d, tangent)
        share = np.where(spacing > 0, (dx / np.where(spacing > 0, spacing, 1.0)) ** 2, 0)
        # a copy of the same point (rows running into a pole) tells nothing
        real = ok & (np.linalg.norm(d, axis=1) > 1e-12 * scale)
        hs += np.where(real, np.einsum("ij,ij->i", d, normals) - along * share, 0.0)
        cnt += real
    # a pole (a row of copies, or a row end next to copies only) sees one direction
    # only: take the surface as curved alike both ways there
    across = np.where(cnt > 0, hs / np.maximum(cnt, 1), along)
    along = np.where(spacing > 1e-12 * scale, along, across)
    centre = _row_triangle_centre(2 * along, 2 * across)
    # a local saddle whose centre the estimate puts on the other side keeps its offset
    # (the row model picks a saddle's side from the row's own curvature); elsewhere the
    # other side means no offset (a bowl's sign cannot be wrong by more than noise)
    opposite = np.sign(centre) * np.sign(delta) < 0
    saddle = along * across < 0
    cap = np.where(opposite, np.where(saddle, np.inf, 0.0), SAG_CAP_SCALE * np.abs(centre))
    # a pole row (copies of one point): one offset for every copy
    starts = offsets[:-1]
    extent = np.maximum.reduceat(points, starts) - np.minimum.reduceat(points, starts)
    pole = (np.diff(offsets) > 1) & (extent.max(axis=1) <= 1e-12 * scale)
    cap = np.where(pole[row], np.minimum.reduceat(cap, starts)[row], cap)
    np.copyto(delta, np.sign(delta) * np.minimum(np.abs(delta), cap))


#: after the candidates, the winning two-sided mesh is coarsened (:func:`coarsen`)
COARSEN = True
#: :func:`coarsen` tries at most ``COARSEN_PIECES / triangles`` moves per row, within
#: these (each move zips and proves the changed pieces; the torus at eps 0.01 goes 1,000
#: -> 976 with 3 per row, -> 960 with 9)
COARSEN_TRIALS = (1.0, 9.0)
COARSEN_PIECES = 9000
#: :func:`coarsen` descends once per entry: thinning a v-knot interval of every row
#: tried before (True) or after (False) the single-row moves
COLUMNS_FIRST = (True, False)
#: :func:`select` coarsens this many of the smallest candidates
COARSEN_TOP = 2
#: ... if they have at most this many welded triangles: above it the moves cost 3-5x the
#: candidates' time and gained <= 2 % on the study shapes (torus eps 0.002: 4,608 ->
#: 4,528 in 4.5 s instead of 1.0 s; hourglass 0.002: none in 6.1 s instead of 1.9 s)
COARSEN_MAX_TRIANGLES = 3000
#: a two-sided candidate is abandoned once its placement predicts more than this times the
#: smallest certified candidate's triangles (:func:`candidate_limit`): the calibration and
#: the coarsening may still bring it below
ABANDON_ABOVE = 1.25


def welded_triangles(vertices: np.ndarray, faces: np.ndarray) -> int:
    """Triangles left after the weld: those whose three corners are distinct points.

    vertices : (n, 3); faces : (m, 3). Rows running into a pole (meridians) zip two copies
    of the pole with a point of a row at either end of every strip; the weld drops those
    (copies of a pole get identical positions, :func:`share_at_poles`). Comparing raw face
    counts charged the meridian direction about two triangles per strip it does not have
    (the unit sphere at eps 0.01: 624 faces, 576 triangles).
    """
    p = vertices[faces]
    same = (
        np.all(p[:, 0] == p[:, 1], axis=1)
        | np.all(p[:, 1] == p[:, 2], axis=1)
        | np.all(p[:, 2] == p[:, 0], axis=1)
    )
    return int(np.count_nonzero(~same))


def candidate_limit(kept: list, max_triangles: int) -> int:
    """The triangle budget of the next two-sided candidate: :data:`ABANDON_ABOVE` times
    the smallest certified one in ``kept`` ((RowMesh, flip, builder) each), within
    ``max_triangles``."""
    if not kept:
        return max_triangles
    smallest = min(len(m.faces) for m, _, _ in kept)
    return min(max_triangles, int(ABANDON_ABOVE * smallest))


def select(kept: list, max_triangles: int) -> tuple:
    """``(mesh, flip)`` with the fewest welded triangles (:func:`welded_triangles`) among
    the certified two-sided candidates ``kept`` ((RowMesh, flip, builder) each, non-empty),
    the :data:`COARSEN_TOP` smallest first coarsened (:func:`coarsen`, if :data:`COARSEN`)
    when they have at most :data:`COARSEN_MAX_TRIANGLES`."""
    counts = [welded_triangles(m.vertices, m.faces) for m, _, _ in kept]
    order = np.argsort(counts, kind="stable")
    out = []
    for i, k in enumerate(order):
        mesh, flip, builder = kept[k]
        count = counts[k]
        if COARSEN and i < COARSEN_TOP and count <= COARSEN_MAX_TRIANGLES:
            mesh = coarsen(builder, mesh, max_triangles)
            count = welded_triangles(mesh.vertices, mesh.faces)
        out.append((count, i, mesh, flip))
    _, _, mesh, flip = min(out, key=lambda t: t[:2])
    return mesh, flip


def _thinned(row: np.ndarray, breaks: np.ndarray, only: int | None = None) -> np.ndarray | None:
    """``row`` with one step fewer in every knot interval that has two or more, the
    points redistributed like the old ones (the old points' index as a function of the
    parameter, resampled at m - 1 even steps); None if no interval has two steps.

    row : (k,) sorted v-values containing every break; breaks : (b,); only: thin knot
    interval ``only`` alone (the others kept)."""
    out = [breaks]
    changed = False
    where = np.searchsorted(row, breaks)
    for k, (a, b) in enumerate(zip(where[:-1], where[1:], strict=True)):
        m = b - a  # steps in this interval
        if only is not None and k != only:
            out.append(row[a + 1 : b])
        elif m >= 2:
            idx = np.arange(1, m - 1) * (m / (m - 1))
            out.append(np.interp(idx, np.arange(m + 1), row[a : b + 1]))
            changed = True
    return np.unique(np.concatenate(out)) if changed else None


def _even_row(breaks: np.ndarray, steps: int, shifted: bool) -> np.ndarray:
    """A row of ``steps`` even parameter steps in every knot interval (breaks (b,)); with
    ``shifted``, the midpoints of those steps instead (``steps + 1`` steps, the staggered
    row of :func:`stagger_rows`)."""
    t = (np.arange(steps) + 0.5) / steps if shifted else np.arange(1, steps) / steps
    inner = breaks[:-1, None] + np.diff(breaks)[:, None] * t[None, :]
    return np.union1d(breaks, inner.ravel())


def _thinned_column(builder, rows: list, collapsed: np.ndarray, k: int) -> list | None:
    """Every row with one step fewer in v-knot interval k (:func:`_thinned`), poles and
    rows that carry forced points left alone; None if no row changes. Rows that are
    copies of each other (a closed seam's first and last) stay copies."""
    breaks = builder.v_breaks
    out, changed = [], False
    for i, r in enumerate(rows):
        keep = collapsed[i] or (i == 0 and "u0" in builder.forced)
        keep = keep or (i == len(rows) - 1 and "u1" in builder.forced)
        thin = None if keep else _thinned(r, breaks, k)
        changed |= thin is not None
        out.append(r if thin is None else thin)
    return out if changed else None


def coarsen(builder, mesh, max_triangles: int):
    """The smaller of :func:`coarsen_once` with the column moves first and last (the
    greedy descent ends in different places: the hourglass at eps 0.005 gets 2,560
    triangles with them first, 2,704 last; the bullet at eps 0.05 80 first, 64 last)."""
    failed: set = set()  # (structure, move) pairs already rejected: not proven twice
    out = [coarsen_once(builder, mesh, max_triangles, first, failed) for first in COLUMNS_FIRST]
    return min(out, key=lambda m: welded_triangles(m.vertices, m.faces))


def coarsen_once(
    builder, mesh, max_triangles: int, columns_first: bool = True, failed: set | None = None
):
    """A certified mesh with fewer triangles than ``mesh`` (or ``mesh`` itself): rows
    removed or thinned one at a time while every piece still proves <= eps.

    builder : the :class:`tessellator.adaptive._RowBuilder` that built ``mesh`` (its
    proofs, offsets and zipper are used unchanged); mesh : its RowMesh. The refinement
    works in whole rows and steps: at coarse tolerances the knots fix most rows and a
    strip either fits or takes another row, so the placement often ends with pieces
    proven far below eps (the bullet at eps 0.05: rows at 0.5-0.7 eps). Each move is a
    full zip and proof of the changed structure (unchanged pieces keep their proofs
    through the builder's cache), accepted only if every piece proves <= eps and no
    triangle is poor (:func:`has_poor_triangles`); the first accepted move is kept (a
    greedy descent). Moves: for each v-knot interval, one step fewer there in every row
    (:func:`_thinned_column`: on a surface of revolution with rows along the profile,
    one ring fewer); for every row that is not a knot line, pole, boundary or forced
    line: drop the row; for every interior row: one step fewer in each knot interval
    (:func:`_thinned`), or even steps (:func:`_even_row`, plain or shifted) with fewer
    points. Single rows next to the strips that proved lowest are tried first; the
    column moves before them if ``columns_first``, else after; at most
    :data:`COARSEN_PIECES` / triangles (within :data:`COARSEN_TRIALS`) times the rows
    moves are tried. ``failed`` collects the
    (structure, move) pairs rejected (shared between descents: one that starts where
    another did skips what that one rejected). Placement only: the result is proven like
    any other.
    """
    failed = set() if failed is None else failed
    eps = builder.eps
    u_lines, rows, collapsed = mesh.structure
    rows = list(rows)
    fixed_u = np.concatenate(
        [builder.u_breaks, builder.forced.get("v0", []), builder.forced.get("v1", [])]
    )
    state = builder._round(u_lines, rows, collapsed, max_triangles, mesh.proofs)
    best = None
    tried: set = set()
    per_row = np.clip(COARSEN_PIECES / max(len(mesh.faces), 1), *COARSEN_TRIALS)
    budget = int(per_row * len(rows))
    while budget > 0:
        params, xyz, faces, strip, bounds, cache = state
        count = welded_triangles(xyz, faces)
        per_strip = np.zeros(len(rows))
        np.maximum.at(per_strip, strip, bounds)
        score = np.maximum(np.concatenate([[0.0], per_strip[:-1]]), per_strip)
        moves = []
        for i in np.argsort(score, kind="stable"):
            if i == 0 or i >= len(rows) - 1 or collapsed[i]:
                continue
            if not np.isin(u_lines[i], fixed_u):
                moves.append((i, "drop"))
            moves.append((i, "thin"))
            steps = int(np.diff(np.searchsorted(rows[i], builder.v_breaks)).max())
            for m in range(steps - 1, 0, -1):
                moves += [(i, ("even", m)), (i, ("shifted", m))]
        columns = [(-1, ("column", k)) for k in range(len(builder.v_breaks) - 1)]
        moves = columns + moves if columns_first else moves + columns
        accepted = False
        here = hash((u_lines.tobytes(), np.concatenate(rows).tobytes()))
        for i, move in moves:
            key = (move, float(u_lines[i]), len(rows[i]))
            if move[0] == "column":
                key = (move, sum(len(r) for r in rows))
            if key in tried or (here, key) in failed:
                continue
            if move[0] == "column":
                t_rows = _thinned_column(builder, rows, collapsed, move[1])
                if t_rows is None:
                    continue
                t_lines, t_collapsed = u_lines, collapsed
            elif move == "drop":
                t_lines = np.delete(u_lines, i)
                t_rows = rows[:i] + rows[i + 1 :]
                t_collapsed = np.delete(collapsed, i)
            else:
                thin = (
                    _thinned(rows[i], builder.v_breaks)
                    if move == "thin"
                    else _even_row(builder.v_breaks, *move[1:], shifted=move[0] == "shifted")
                )
                if thin is None or len(thin) >= len(rows[i]):
                    continue
                t_lines, t_collapsed = u_lines, collapsed
                t_rows = rows[:i] + [thin] + rows[i + 1 :]
            tried.add(key)
            budget -= 1
            trial = builder._round(t_lines, t_rows, t_collapsed, max_triangles, cache)
            t_xyz, t_faces, t_bounds = trial[1], trial[2], trial[4]
            if (
                t_bounds.max() <= eps
                and welded_triangles(t_xyz, t_faces) < count
                and not has_poor_triangles(t_xyz, t_faces)
            ):
                u_lines, rows, collapsed, state = t_lines, t_rows, t_collapsed, trial
                best = replace(
                    mesh,
                    params=trial[0],
                    faces=t_faces,
                    bounds=t_bounds,
                    rows=len(rows),
                    vertices=t_xyz,
                    structure=(u_lines, rows, collapsed),
                    proofs=trial[5],
                )
                accepted = True
                break
            failed.add((here, key))
            if budget <= 0:
                break
        if not accepted:
            break
    return best if best is not None else mesh


def calibration_ratio(builder, params, faces, patch_u, patch_v, quantile: float) -> float:
    """The ``quantile`` of the ratios of proven to planned sag of a sample of a two-sided
    placement's triangles.

    params : (n, 2) vertex parameters; faces : (m, 3) the sample; patch_u, patch_v : (m,).
    The size field plans every triangle to sag by ``(1 + offset |sigma|) eps`` between its
    on-surface corners (:func:`tessellator.adaptive._size_field`); the sag is the
    certified bound of the inscribed triangle (corners on the surface). The two-sided
    bound is ``max(d, sag - d)`` plus the proof's tangential part, about the offset d
    wherever the offset dominates: there ``(bound + d) / (eps + d)`` took the triangles
    as full although they sagged 1.3 eps of the 1.8 eps the band allows (the torus's
    outer half at eps 0.02: chord error range [-0.51, 0.81] eps). Placement only.
    """
    c = builder.ctx
    corners = params[faces]  # (m, 3, 2)
    on_surface = patch_points(builder.patches, corners.reshape(-1, 2)).reshape(-1, 3, 3)
    sag = triangle_bounds(
        builder.patches, patch_u, patch_v, corners, on_surface, threads=builder.threads
    )
    sigma = np.abs(interpolate(c.sigma, c.u_fine, c.v_fine, corners.reshape(-1, 2)))
    planned = (1.0 + builder.offset * sigma.reshape(-1, 3).mean(axis=1)) * builder.eps
    return float(np.quantile(sag / planned, quantile))


#: vertices also move within the tangent plane, by this share of the in-plane bulge of their
#: row edges (:func:`in_plane_shift`; 0: along the normal only)
IN_PLANE = 0.5


def in_plane_shift(builder, uv, points, normals, offsets, collapsed) -> np.ndarray:
    """Tangential vertex shifts (n, 3) that centre the in-plane error of the row edges.

    uv : (n, 2) vertex parameters; points : (n, 3) their surface points; normals : (n, 3)
    the normals the offsets are taken along (one per copy of a pole or seam point, as the
    offsets); offsets : (rows + 1,) start of each row; collapsed : (rows,) bool.

    The proof pairs each parameter triangle with its flat triangle (``phi = L o psi``), so
    a row edge whose parameter line curves *within* the surface (a ring with geodesic
    curvature ``kappa_g``: every ring of a flat disk, the top and bottom circles of a torus)
    costs its in-plane bulge ``b = kappa_g h^2 / 8`` even where the surface is flat: psi
    reparametrises along the edge, not across it. The normal offset cannot take it (it is
    tangential), but the same trick works in the plane: moving both ends of the edge by
    ``b / 2`` towards the bulge leaves ``b / 2`` at the ends and ``b / 2`` at the middle
    instead of ``0`` and ``b``. Each vertex moves by :data:`IN_PLANE` times the mean
    in-plane part of ``S(mid) - (P_i + P_i+1) / 2`` across its row edges (``S(mid)``: the
    surface at the edge's parameter midpoint; the parts along the normals' mean and along
    the edge are removed), projected on its tangent plane. Measured (torus, eps 0.02, the
    512-triangle mesh before this): the strip next to the tube's top circle proved 0.91 eps
    with a true two-sided error of 0.39 eps.

    Vertices that must stay where another copy or patch expects them do not move: poles
    (collapsed rows and row ends that are copies of one point), crease lines (the tangent
    plane jumps) and, for multi-patch objects (``builder.pinned``), the patch boundary;
    copies across a closed seam take the first copy's shift (identical positions: the
    mesh stays watertight). Placement only: every piece is proven for the vertices it
    ends up with (the theorem allows any vertices). Called by
    :meth:`tessellator.adaptive._RowBuilder._offset` (two-sided rows only), after the
    offsets: the vertex is ``S(x) + delta n + shift``. Its normal stays the exact normal at
    x; the vertex is no longer on that normal line, so the normal at its closest surface
    point differs by at most ``kappa_max 2 |V - S(x)| <= 2 kappa_max eps``. Cost: the
    coarsening zips the same rows many times, so each row's shifts are kept on the builder
    (with the shift a two-sided mesh takes 1.2-1.5x its time without, measured at load 3-4).
    """
    m = len(uv)
    if IN_PLANE <= 0 or m == 0:
        return np.zeros((m, 3))
    ctx, s = builder.ctx, builder.s
    # a row's shifts depend on the row alone: kept on the builder (the coarsening zips the
    # same rows again and again)
    cache = builder.__dict__.setdefault("_in_plane_rows", {})
    ends = zip(offsets[:-1], offsets[1:], strict=True)
    keys = [(float(uv[a, 0]), uv[a:b, 1].tobytes()) for a, b in ends]
    todo = [r for r, k in enumerate(keys) if k not in cache]
    if todo:
        pick = np.concatenate([np.arange(offsets[r], offsets[r + 1]) for r in todo])
        sizes = [offsets[r + 1] - offsets[r] for r in todo]
        sub = np.concatenate([[0], np.cumsum(sizes)])
        fresh = _row_shifts(builder, uv[pick], points[pick], normals[pick], sub)
        for j, r in enumerate(todo):
            cache[keys[r]] = fresh[sub[j] : sub[j + 1]]
    shift = np.concatenate([cache[k] for k in keys])
    keep = np.isin(uv[:, 0], ctx.creases_u) | np.isin(uv[:, 1], ctx.creases_v)
    if builder.pinned:
        (u0, u1), (v0, v1) = s.domain_u, s.domain_v
        keep |= (uv[:, 0] == u0) | (uv[:, 0] == u1) | (uv[:, 1] == v0) | (uv[:, 1] == v1)
    keep |= np.repeat(collapsed, np.diff(offsets))
    for ends in (offsets[:-1], offsets[1:] - 1):  # rows running into a pole
        if len(ends) > 1 and np.ptp(points[ends], axis=0).max() <= 1e-12 * ctx.scale:
            keep[ends] = True
    shift[keep] = 0.0
    if ctx.closed_v:
        shift[offsets[1:] - 1] = shift[offsets[:-1]]
    if (
        ctx.closed_u
        and len(offsets) > 2
        and np.array_equal(uv[offsets[-2] :, 1], uv[: offsets[1], 1])
    ):
        shift[offsets[-2] :] = shift[: offsets[1]]
    return shift


def _row_shifts(builder, uv, points, normals, offsets) -> np.ndarray:
    """:func:`in_plane_shift` of whole rows before the rules for copies, poles, creases and
    boundaries (the same arguments; a row's shifts depend on that row alone)."""
    m = len(uv)
    ctx = builder.ctx
    row = np.repeat(np.arange(len(offsets) - 1), np.diff(offsets))
    e = np.nonzero(row[1:] == row[:-1])[0]  # row edges (e, e + 1)
    mid = np.column_stack([uv[e, 0], 0.5 * (uv[e, 1] + uv[e + 1, 1])])
    bulge = patch_points(builder.patches, mid) - 0.5 * (points[e] + points[e + 1])
    axis = normals[e] + normals[e + 1]
    axis /= np.maximum(np.linalg.norm(axis, axis=1), 1e-300)[:, None]
    bulge -= np.einsum("ij,ij->i", bulge, axis)[:, None] * axis
    # and the part along the edge: psi reparametrises along it (an uneven speed costs nothing)
    chord = points[e + 1] - points[e]
    chord -= np.einsum("ij,ij->i", chord, axis)[:, None] * axis
    chord /= np.maximum(np.linalg.norm(chord, axis=1), 1e-300)[:, None]
    bulge -= np.einsum("ij,ij->i", bulge, chord)[:, None] * chord
    shift = np.zeros((m, 3))
    count = np.zeros(m)
    for end in (e, e + 1):
        np.add.at(shift, end, bulge)
        np.add.at(count, end, 1.0)
    if ctx.closed_v:  # a row's first and last points are one point: both its end edges
        first, last = offsets[:-1], offsets[1:] - 1
        both = shift[first] + shift[last]
        shift[first], shift[last] = both, both
        count[first] = count[last] = count[first] + count[last]
    shift *= IN_PLANE / np.maximum(count, 1.0)[:, None]
    shift -= np.einsum("ij,ij->i", shift, normals)[:, None] * normals
    return shift
