"""Certified adaptive tessellation: curvature-adapted rows, zipped together, each triangle proven.

Method ("adaptive rows")
------------------------
1. **Rows.** The parameter domain is cut by *u-lines* (every u-knot is one; more
   are placed by equidistributing a curvature metric, below), and every u-line
   carries its own *row* of points in v (every v-knot is one; more are placed by
   the metric *along that row*). Flat strips get few rows, flat stretches of a
   row few points, and rows that shrink towards a pole few points: the waste of
   one global step that the reference study reports disappears.
2. **Zipper.** Between two neighbouring rows, inside each v-knot interval, the
   points of both rows are joined by the classic zipper (advance on the side
   whose new diagonal is shorter in 3-D). Next to a collapsed row (a pole) the
   strip becomes a fan of triangles ``(P, B_j, B_j+1)``. The pieces tile the
   parameter domain, each lies inside one Bezier patch, every knot line (C^0
   creases included) is made of mesh edges, and neighbours share whole edges:
   no T-junctions by construction. A surface closed across its u boundary gets
   identical first and last rows, so its seam welds exactly.
3. **Proof per piece.** Each triangle gets the bound of
   :func:`tessellator.certify.triangle_bounds` and each fan cell that of
   :func:`tessellator.certify.fan_bounds`: ``|S - M| <= max_l |C_l| / W_l`` from
   the Bernstein coefficients of ``A - w M`` and ``w`` (rational convex hull
   property) for a map M of the piece onto its flat triangle (for triangles the
   quadratic edge reparametrisation, proven into and onto in
   :mod:`tessellator.certify`). So the two-sided Hausdorff distance is at most the
   largest bound (theorem in exact arithmetic, not sampling; see certify's note on
   floating point).
4. **Refine until proven.** Where a piece's bound exceeds eps by a factor r,
   the target size is divided by ``1.1 sqrt(r)`` over that piece's parameter
   box (along the row if its row edge is its long side, else across the strip;
   the bound shrinks as h^2), every row is placed again, zipped and re-proven
   (pieces that did not change keep their proof) until no piece fails.
5. **Candidates.** Rows along v and, on the transposed surface, rows along u are
   both built; the certified mesh with fewer triangles is kept.

Placement metric (an estimate only; the proof is step 3)
--------------------------------------------------------
An inscribed triangle of circumradius R on a surface of normal curvature kappa
deviates by about ``kappa R^2 / 2``. With the fundamental forms I, II and the
principal curvatures ``k_i`` (eigenvalues of ``I^-1 II``) the metric is
``H = I E diag(|k_i| + k_max / r^2) E^-1``; strips get height ``1.5 R`` and rows
spacing ``sqrt(3) R`` in H with ``R = sqrt(2 fill eps)``, so triangles are about
equilateral in H with about the target error. The resulting 3-D sizes are then
kept within ``MAX_STRETCH`` of each other (no slivers where one curvature
vanishes, e.g. cylinders; slivers are bad for haptic contact) and graded so that
sizes change by at most ``GRADATION`` times the distance (rings shrink smoothly
into a pole, a flat disk gets rings instead of one fan of needles).

Guarantee: ``stats["error_bound"]`` = the largest certified piece bound (plus the
vertex-welding tolerance) <= eps.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba as nb
import numpy as np

from tessellator.certify import fan_bounds, triangle_bounds
from tessellator.evaluate import grid_derivatives, normals, points
from tessellator.knots import bezier_patches, span_params
from tessellator.surface import NurbsSurface

MAX_STRETCH = 3.0
GRADATION = 0.4
CORRECTION_MARGIN = 1.1
SPREAD = 1  # fine samples beyond a failed piece that its correction also covers
FILL_FACTORS = (1.1,)
MAX_ROUNDS = 30
_SAMPLES_PER_SPAN = 24


@dataclass
class RowMesh:
    """A certified row tessellation in parameter space (before welding)."""

    params: np.ndarray  # (n, 2) vertex parameters
    faces: np.ndarray  # (m, 3) vertex indices, counter-clockwise in (u, v)
    bounds: np.ndarray  # (m,) certified bound per face
    rows: int
    rounds: int
    fill: float


class OverBudget(Exception):
    """No candidate mesh fits the triangle budget."""

    def __init__(self, triangles: int):
        super().__init__(triangles)
        self.triangles = triangles


def transpose(s: NurbsSurface) -> NurbsSurface:
    """The same surface with u and v swapped (its normal flips)."""
    return NurbsSurface(
        s.degree_v,
        s.degree_u,
        s.knots_v,
        s.knots_u,
        s.control_points.transpose(1, 0, 2).copy(),
        s.weights.T.copy(),
        s.name,
    )


def placement_metric(
    surface: NurbsSurface, u: np.ndarray, v: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Diagonal ``(H_uu, H_vv)`` of the placement metric on the grid ``u x v``.

    Both are (len(u), len(v)).

    Points where the normal is undefined (a collapsed boundary) take the largest
    value of their row.
    """
    d = grid_derivatives(surface, u, v, 2)
    su, sv = d[(1, 0)], d[(0, 1)]
    e = np.einsum("...i,...i", su, su)
    f = np.einsum("...i,...i", su, sv)
    g = np.einsum("...i,...i", sv, sv)
    n = np.cross(su, sv)
    length = np.linalg.norm(n, axis=-1)
    ok = length > 1e-9 * (e + g + 1e-300)
    n = n / np.where(ok, length, 1.0)[..., None]
    l2 = np.einsum("...i,...i", d[(2, 0)], n)
    m2 = np.einsum("...i,...i", d[(1, 1)], n)
    n2 = np.einsum("...i,...i", d[(0, 2)], n)
    det = np.where(ok, e * g - f * f, 1.0)
    # shape operator W = I^-1 II
    w11 = (g * l2 - f * m2) / det
    w12 = (g * m2 - f * n2) / det
    w21 = (e * m2 - f * l2) / det
    w22 = (e * n2 - f * m2) / det
    tr, dt = w11 + w22, w11 * w22 - w12 * w21
    disc = np.sqrt(np.maximum(tr * tr / 4 - dt, 0.0))
    k1, k2 = tr / 2 + disc, tr / 2 - disc
    kmax = np.maximum(np.abs(k1), np.abs(k2))
    a1 = np.abs(k1) + kmax / MAX_STRETCH**2
    a2 = np.abs(k2) + kmax / MAX_STRETCH**2
    # |W| = a1 P1 + a2 (Id - P1) with the spectral projector P1 = (W - k2) / (k1 - k2)
    split = (k1 - k2) > 1e-12 * (kmax + 1e-300)
    den = np.where(split, k1 - k2, 1.0)
    p11, p22 = (w11 - k2) / den, (w22 - k2) / den
    p12, p21 = w12 / den, w21 / den
    wa11 = np.where(split, a1 * p11 + a2 * (1 - p11), a1)
    wa12 = np.where(split, (a1 - a2) * p12, 0.0)
    wa21 = np.where(split, (a1 - a2) * p21, 0.0)
    wa22 = np.where(split, a1 * p22 + a2 * (1 - p22), a1)
    h_uu = np.abs(e * wa11 + f * wa21)
    h_vv = np.abs(f * wa12 + g * wa22)
    for h in (h_uu, h_vv):
        row_max = np.where(ok, h, 0.0).max(axis=1, keepdims=True)
        h[:] = np.where(ok, h, row_max)
    return h_uu, h_vv


@nb.njit(cache=True)
def _equidistribute(x, density, breaks, step):  # pragma: no cover - compiled
    """Points between consecutive breaks, ``integral(density) <= step`` between neighbours.

    x : (m,) sorted samples containing every break; density : (m,) >= 0 at them.
    """
    out = np.empty(x.shape[0] + breaks.shape[0] + 64 * breaks.shape[0])
    n = 0
    out[n] = breaks[0]
    n += 1
    start = 0
    for b in range(1, breaks.shape[0]):
        end = start
        while end + 1 < x.shape[0] and x[end + 1] <= breaks[b]:
            end += 1
        total = 0.0
        for k in range(start, end):
            total += 0.5 * (density[k] + density[k + 1]) * (x[k + 1] - x[k])
        count = 1
        if total > 0:
            count = max(1, int(math.ceil(total / step - 1e-9)))
        if n + count + 1 > out.shape[0]:
            bigger = np.empty(2 * (n + count + 1))
            bigger[:n] = out[:n]
            out = bigger
        # walk the cumulative integral and drop a point at every multiple of total / count
        target = total / count
        acc = 0.0
        k = start
        for i in range(1, count):
            want = i * target
            while k < end:
                piece = 0.5 * (density[k] + density[k + 1]) * (x[k + 1] - x[k])
                if acc + piece >= want and piece > 0:
                    break
                acc += piece
                k += 1
            if k >= end:
                out[n] = x[end]
            else:
                piece = 0.5 * (density[k] + density[k + 1]) * (x[k + 1] - x[k])
                out[n] = x[k] + (want - acc) / piece * (x[k + 1] - x[k])
            n += 1
        out[n] = breaks[b]
        n += 1
        start = end
    return out[:n]


def _constrained(
    x: np.ndarray, density: np.ndarray, breaks: np.ndarray, forced: np.ndarray
) -> np.ndarray:
    """:func:`_equidistribute` with extra values that must appear (they act as breaks)."""
    if len(forced) == 0:
        return _equidistribute(x, density, breaks, 1.0)
    extra = np.unique(np.clip(forced, breaks[0], breaks[-1]))
    xs = np.union1d(x, extra)
    return _equidistribute(xs, np.interp(xs, x, density), np.union1d(breaks, extra), 1.0)


@nb.njit(cache=True)
def _zip_all(offsets, v, xyz, collapsed, v_breaks):  # pragma: no cover - compiled
    """Zip every strip.

    Returns faces (m, 3), each face's v-interval (m,), strip (m,) and fan flag (m,).
    """
    n_rows = offsets.shape[0] - 1
    cap = 2 * (offsets[-1] + n_rows * v_breaks.shape[0])
    faces = np.empty((cap, 3), np.int64)
    interval = np.empty(cap, np.int64)
    strip = np.empty(cap, np.int64)
    fan = np.zeros(cap, np.bool_)
    m = 0
    for r in range(n_rows - 1):
        a0, a1 = offsets[r], offsets[r + 1]
        b0, b1 = offsets[r + 1], offsets[r + 2]
        ia, ib = a0, b0
        for k in range(v_breaks.shape[0] - 1):
            # the points of both rows inside [v_k, v_k+1]: contiguous, ends shared with neighbours
            ea = ia
            while ea + 1 < a1 and v[ea + 1] <= v_breaks[k + 1]:
                ea += 1
            eb = ib
            while eb + 1 < b1 and v[eb + 1] <= v_breaks[k + 1]:
                eb += 1
            if collapsed[r] or collapsed[r + 1]:
                low = collapsed[r]
                pole = ia if low else ib
                s0, s1 = (ib, eb) if low else (ia, ea)
                for j in range(s0, s1):
                    if low:
                        faces[m, 0], faces[m, 1], faces[m, 2] = pole, j, j + 1
                    else:
                        faces[m, 0], faces[m, 1], faces[m, 2] = j, pole, j + 1
                    interval[m], strip[m], fan[m] = k, r, True
                    m += 1
            else:
                i, j = ia, ib
                while i < ea or j < eb:
                    if i == ea:
                        adv_a = False
                    elif j == eb:
                        adv_a = True
                    else:
                        da = 0.0
                        db = 0.0
                        for c in range(3):
                            da += (xyz[i + 1, c] - xyz[j, c]) ** 2
                            db += (xyz[i, c] - xyz[j + 1, c]) ** 2
                        if abs(da - db) <= 1e-12 * (da + db):
                            adv_a = v[i + 1] <= v[j + 1]
                        else:
                            adv_a = da < db
                    if adv_a:
                        faces[m, 0], faces[m, 1], faces[m, 2] = i, j, i + 1
                        i += 1
                    else:
                        faces[m, 0], faces[m, 1], faces[m, 2] = i, j, j + 1
                        j += 1
                    interval[m], strip[m] = k, r
                    m += 1
            ia, ib = ea, eb
    return faces[:m], interval[:m], strip[:m], fan[:m]


class _Context:
    """What every candidate mesh of one surface orientation shares (fill-independent).

    A fine sample grid (24 samples per knot span in v, 96 in u) carries the
    placement metric, the first fundamental form and 3-D distances between
    neighbouring samples (for size gradation).
    """

    def __init__(self, surface: NurbsSurface):
        self.s = surface
        self.patches = bezier_patches(surface)
        self.u_breaks = surface.breakpoints("u")
        self.v_breaks = surface.breakpoints("v")
        self.v_fine = span_params(self.v_breaks, _SAMPLES_PER_SPAN)
        self.u_fine = span_params(self.u_breaks, 4 * _SAMPLES_PER_SPAN)
        self.scale = surface.scale()
        d = grid_derivatives(surface, self.u_fine, self.v_fine, 1)
        self.sqrt_e = np.linalg.norm(d[(1, 0)], axis=-1)
        self.sqrt_g = np.linalg.norm(d[(0, 1)], axis=-1)
        self.h_uu, self.h_vv = placement_metric(surface, self.u_fine, self.v_fine)
        pts = d[(0, 0)]
        self.du_len = np.linalg.norm(np.diff(pts, axis=0), axis=-1)
        self.dv_len = np.linalg.norm(np.diff(pts, axis=1), axis=-1)
        tiny = 1e-12 * self.scale
        self.fine_collapsed = np.ptp(pts, axis=1).max(axis=1) <= tiny
        # closed across the u boundary: first and last rows must be identical
        self.closed_u = bool(np.abs(pts[0] - pts[-1]).max() <= 1e-9 * self.scale)
        self.closed_v = bool(np.abs(pts[:, 0] - pts[:, -1]).max() <= 1e-9 * self.scale)

    def collapsed(self, u_lines: np.ndarray) -> np.ndarray:
        """(len(u_lines),) True where the whole row maps to one point (a pole)."""
        n = self.v_fine.size
        pts = points(self.s, np.repeat(u_lines, n), np.tile(self.v_fine, len(u_lines)))
        return np.ptp(pts.reshape(len(u_lines), n, 3), axis=1).max(axis=1) <= 1e-12 * self.scale


@nb.njit(cache=True)
def _grade(h, du_len, dv_len, rate, periodic_v):  # pragma: no cover - compiled
    """Limit size growth: ``h(x) <= h(y) + rate * |x - y|`` between grid neighbours (3-D)."""
    h = h.copy()
    nu, nv = h.shape
    for _ in range(2):
        for i in range(1, nu):
            for j in range(nv):
                h[i, j] = min(h[i, j], h[i - 1, j] + rate * du_len[i - 1, j])
        for i in range(nu - 2, -1, -1):
            for j in range(nv):
                h[i, j] = min(h[i, j], h[i + 1, j] + rate * du_len[i, j])
        for i in range(nu):
            for j in range(1, nv):
                h[i, j] = min(h[i, j], h[i, j - 1] + rate * dv_len[i, j - 1])
            for j in range(nv - 2, -1, -1):
                h[i, j] = min(h[i, j], h[i, j + 1] + rate * dv_len[i, j])
            if periodic_v:
                m = min(h[i, 0], h[i, nv - 1])
                h[i, 0] = m
                h[i, nv - 1] = m
    return h


class _RowBuilder:
    """Rows (u-lines with their v-points) of one surface; places, zips and proves them.

    Target 3-D edge lengths come from the placement metric (strip height
    ``1.5 R`` and row spacing ``sqrt(3) R`` in H), are kept within
    ``MAX_STRETCH`` of each other (no slivers), graded so neighbouring sizes
    differ by at most ``GRADATION`` times their distance (no abrupt jumps, e.g.
    rings shrinking smoothly into a pole), and divided by correction factors
    that failed proofs raise locally.
    """

    def __init__(
        self, ctx: _Context, eps: float, fill: float, forced: dict[str, np.ndarray] | None = None
    ):
        self.ctx = ctx
        self.forced = {k: np.asarray(v, float) for k, v in (forced or {}).items() if len(v)}
        self.s = ctx.s
        self.patches = ctx.patches
        self.u_breaks, self.v_breaks = ctx.u_breaks, ctx.v_breaks
        self.eps = eps
        self.fill = fill
        self.radius = math.sqrt(2.0 * eps * fill)
        self.corr_u = np.ones(ctx.h_uu.shape)
        self.corr_v = np.ones(ctx.h_vv.shape)

    def _sizes(self) -> tuple[np.ndarray, np.ndarray]:
        c = self.ctx
        big = c.scale
        with np.errstate(divide="ignore", invalid="ignore"):
            h_u = np.where(c.h_uu > 0, c.sqrt_e * 1.5 * self.radius / np.sqrt(c.h_uu), big)
            h_v = np.where(
                c.h_vv > 0, c.sqrt_g * math.sqrt(3.0) * self.radius / np.sqrt(c.h_vv), big
            )
        h_u = np.minimum(h_u, big) / self.corr_u
        h_v = np.minimum(h_v, big) / self.corr_v
        # where a parameter direction collapses (poles) the sizes mean nothing: let the
        # gradation below fill them in from the neighbours
        degenerate = np.minimum(c.sqrt_e, c.sqrt_g) <= 1e-9 * (c.sqrt_e + c.sqrt_g + 1e-300)
        h_u = np.where(degenerate, big, h_u)
        h_v = np.where(degenerate, big, h_v)
        h_u, h_v = np.minimum(h_u, MAX_STRETCH * h_v), np.minimum(h_v, MAX_STRETCH * h_u)
        h_u = _grade(h_u, c.du_len, c.dv_len, GRADATION, c.closed_v)
        h_v = _grade(h_v, c.du_len, c.dv_len, GRADATION, c.closed_v)
        return h_u, h_v

    def place(self) -> tuple[np.ndarray, list[np.ndarray], np.ndarray]:
        """u-lines, their rows of v-points and collapse flags from the current size field."""
        c = self.ctx
        h_u, h_v = self._sizes()
        density_u = (c.sqrt_e / np.maximum(h_u, 1e-300)).max(axis=1)
        u_lines = _constrained(
            c.u_fine,
            density_u,
            self.u_breaks,
            np.concatenate([self.forced.get("v0", []), self.forced.get("v1", [])]),
        )
        collapsed = c.collapsed(u_lines)
        # row densities at the u-lines, interpolated between fine rows (take the denser)
        k = np.clip(np.searchsorted(c.u_fine, u_lines) - 1, 0, len(c.u_fine) - 2)
        t = ((u_lines - c.u_fine[k]) / (c.u_fine[k + 1] - c.u_fine[k]))[:, None]
        sqrt_g = (1 - t) * c.sqrt_g[k] + t * c.sqrt_g[k + 1]
        hv = np.minimum(h_v[k], h_v[k + 1])
        density_v = sqrt_g / np.maximum(hv, 1e-300)
        rows = [
            self.v_breaks.copy() if col else _equidistribute(c.v_fine, dens, self.v_breaks, 1.0)
            for col, dens in zip(collapsed, density_v, strict=True)
        ]
        # points another patch put on this patch's first / last row
        for side, index in (("u0", 0), ("u1", -1)):
            if side in self.forced and not collapsed[index]:
                rows[index] = _constrained(
                    c.v_fine, density_v[index], self.v_breaks, self.forced[side]
                )
        self._sync_seam(rows)
        return u_lines, rows, collapsed

    def _sync_seam(self, rows: list[np.ndarray]) -> None:
        if self.ctx.closed_u and len(rows) > 1:
            # the same curve twice: give both the denser set (a union would put
            # near-duplicate points side by side and make slivers)
            dense = rows[0] if len(rows[0]) >= len(rows[-1]) else rows[-1]
            rows[0], rows[-1] = dense, dense.copy()

    def zip_rows(self, u_lines: np.ndarray, rows: list[np.ndarray], collapsed: np.ndarray):
        offsets = np.concatenate([[0], np.cumsum([len(r) for r in rows])]).astype(np.int64)
        v = np.concatenate(rows)
        u = np.repeat(u_lines, [len(r) for r in rows])
        xyz = points(self.s, u, v)
        faces, interval, strip, fan = _zip_all(offsets, v, xyz, collapsed, self.v_breaks)
        u_patch = np.minimum(
            np.searchsorted(self.u_breaks, u_lines[strip], side="right") - 1, len(self.u_breaks) - 2
        )
        return np.column_stack([u, v]), xyz, faces, u_patch, interval, strip, fan

    def prove(self, params, xyz, faces, u_patch, v_patch, strip, fan, u_lines, collapsed):
        bounds = np.empty(len(faces))
        tri = ~fan
        bounds[tri] = triangle_bounds(
            self.patches, u_patch[tri], v_patch[tri], params[faces[tri]], xyz[faces[tri]]
        )
        if fan.any():
            f = faces[fan]
            # fan face: (pole, j, j+1) if the pole row is below, else (j, pole, j+1)
            pole_low = collapsed[strip[fan]]
            pole_idx = np.where(pole_low, f[:, 0], f[:, 1])
            rim0 = np.where(pole_low, f[:, 1], f[:, 0])
            rim1 = f[:, 2]
            cells = np.stack(
                [
                    np.stack([u_lines[strip[fan]], u_lines[strip[fan] + 1]], 1),
                    np.stack([params[rim0, 1], params[rim1, 1]], 1),
                ],
                1,
            )
            bounds[fan] = fan_bounds(
                self.patches,
                u_patch[fan],
                v_patch[fan],
                cells,
                xyz[pole_idx],
                np.stack([xyz[rim0], xyz[rim1]], 1),
                pole_low,
            )
        return bounds

    def build(self, max_triangles: int) -> RowMesh:
        rounds = 0
        cache: tuple[np.ndarray, np.ndarray] | None = None
        while True:
            u_lines, rows, collapsed = self.place()
            count = predicted_triangles(rows)
            if count > max_triangles:  # checked before the zipper allocates anything
                raise OverBudget(count)
            params, xyz, faces, pu, pv, strip, fan = self.zip_rows(u_lines, rows, collapsed)
            keys = _piece_keys(params, faces, fan)
            bounds = np.empty(len(faces))
            known = np.zeros(len(faces), dtype=bool)
            if cache is not None:  # pieces unchanged since the last round keep their proof
                order = np.argsort(cache[0])
                pos = np.clip(np.searchsorted(cache[0][order], keys), 0, len(order) - 1)
                known = cache[0][order][pos] == keys
                bounds[known] = cache[1][order][pos][known]
            todo = ~known
            bounds[todo] = self.prove(
                params,
                xyz,
                faces[todo],
                pu[todo],
                pv[todo],
                strip[todo],
                fan[todo],
                u_lines,
                collapsed,
            )
            cache = (keys, bounds)
            bad = bounds > self.eps
            if not bad.any() or rounds >= MAX_ROUNDS:
                return RowMesh(params, faces, bounds, len(rows), rounds, self.fill)
            rounds += 1
            self._correct(u_lines, params, xyz, faces[bad], strip[bad], bounds[bad])

    def _correct(self, u_lines, params, xyz, faces, strip, bounds) -> None:
        """Raise the local density where proofs failed: along the row edge or across the strip."""
        c = self.ctx
        factor = np.minimum(np.sqrt(bounds / self.eps), 1e3) * CORRECTION_MARGIN
        corners = params[faces]  # (f, 3, 2)
        on_low = corners[:, :, 0] == u_lines[strip][:, None]
        # the two corners that share a row form the piece's row edge
        pair = np.where((on_low.sum(axis=1) == 2)[:, None], on_low, ~on_low)
        e = np.nonzero(pair)[1].reshape(-1, 2)
        a = xyz[np.take_along_axis(faces, e[:, :1], 1)[:, 0]]
        b = xyz[np.take_along_axis(faces, e[:, 1:], 1)[:, 0]]
        apex_i = 3 - e.sum(axis=1)
        apex = xyz[np.take_along_axis(faces, apex_i[:, None], 1)[:, 0]]
        ab = b - a
        t = np.clip(
            np.einsum("ij,ij->i", apex - a, ab) / np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-300),
            0,
            1,
        )
        height = np.linalg.norm(apex - (a + t[:, None] * ab), axis=1)
        along = np.linalg.norm(ab, axis=1) >= 1.15 * height
        iu0 = np.clip(np.searchsorted(c.u_fine, u_lines[strip]) - SPREAD, 0, None)
        iu1 = np.searchsorted(c.u_fine, u_lines[strip + 1]) + SPREAD
        iv0 = np.clip(np.searchsorted(c.v_fine, corners[:, :, 1].min(axis=1)) - SPREAD, 0, None)
        iv1 = np.searchsorted(c.v_fine, corners[:, :, 1].max(axis=1)) + SPREAD
        fu = np.ones(self.corr_u.shape)
        fv = np.ones(self.corr_v.shape)
        for k in range(len(faces)):
            target = fv if along[k] else fu
            region = target[iu0[k] : iu1[k], iv0[k] : iv1[k]]
            np.maximum(region, factor[k], out=region)
        self.corr_u *= fu
        self.corr_v *= fv


def _piece_keys(params: np.ndarray, faces: np.ndarray, fan: np.ndarray) -> np.ndarray:
    """Exact identity of each piece (its corner parameters and kind) as sortable bytes."""
    raw = np.concatenate([params[faces].reshape(len(faces), 6), fan[:, None].astype(float)], 1)
    return np.ascontiguousarray(raw).view(np.dtype((np.void, 56))).ravel()


def predicted_triangles(rows: list[np.ndarray]) -> int:
    """Triangles the zipper makes from these rows (an upper bound: pole strips make fewer)."""
    sizes = np.array([len(r) for r in rows])
    return int(np.sum(sizes[:-1] + sizes[1:] - 2))


_SWAP = {"u0": "v0", "u1": "v1", "v0": "u0", "v1": "u1"}


def adaptive_rows(
    surface: NurbsSurface,
    eps: float,
    max_triangles: int,
    forced: dict[str, np.ndarray] | None = None,
    transposed: bool | None = None,
) -> tuple[RowMesh, bool]:
    """The certified row mesh with fewer triangles over both row directions.

    ``forced`` lists parameters that must be vertices on the boundary sides
    ("u0", "u1": v-values on the rows u = u_min, u_max; "v0", "v1": u-values on
    the sides v = v_min, v_max); ``transposed`` pins the row direction. Returns
    the mesh (in the surface's own parameters and orientation) and whether its
    rows run along u. Raises :class:`OverBudget` when no candidate fits.
    """
    best: tuple[RowMesh, bool] | None = None
    over: OverBudget | None = None
    for flip in (False, True) if transposed is None else (transposed,):
        ctx = _Context(transpose(surface) if flip else surface)
        sides = {(_SWAP[k] if flip else k): v for k, v in (forced or {}).items()}
        for fill in FILL_FACTORS:
            # a candidate is abandoned as soon as it cannot beat the best one so far
            limit = max_triangles if best is None else min(max_triangles, len(best[0].faces))
            try:
                mesh = _RowBuilder(ctx, eps, fill, sides).build(limit)
            except OverBudget as exc:
                if best is None:
                    over = exc if over is None or exc.triangles < over.triangles else over
                continue
            if not np.all(mesh.bounds <= eps):
                continue
            if best is None or len(mesh.faces) < len(best[0].faces):
                best = (mesh, flip)
    if best is None:
        raise over if over is not None else OverBudget(max_triangles + 1)
    mesh, flip = best
    if flip:  # back to the surface's (u, v); swapping the axes flips the orientation
        mesh.params = mesh.params[:, ::-1].copy()
        mesh.faces = mesh.faces[:, [0, 2, 1]].copy()
    return mesh, flip


def boundary_side_params(
    surface: NurbsSurface, side: str, queries: np.ndarray, tol: float
) -> np.ndarray:
    """Parameters along one boundary side of the points of ``queries`` that lie on it.

    side : "u0", "u1" (rows u = u_min / u_max, parameter v) or "v0", "v1" (parameter u).
    Returns the parameters of the points within ``tol`` of that side (others dropped);
    each is refined by Newton's method on the side curve.
    """
    (u0, u1), (v0, v1) = surface.domain_u, surface.domain_v
    fixed = {"u0": u0, "u1": u1, "v0": v0, "v1": v1}[side]
    lo, hi = (v0, v1) if side[0] == "u" else (u0, u1)
    breaks = surface.breakpoints("v" if side[0] == "u" else "u")
    t = span_params(breaks, 64)

    def curve(x: np.ndarray, order: int):
        if side[0] == "u":
            return grid_derivatives(surface, np.array([fixed]), x, order), (0, 1)
        return grid_derivatives(surface, x, np.array([fixed]), order), (1, 0)

    d, key = curve(t, 0)
    pts = d[(0, 0)].reshape(-1, 3)
    from scipy.spatial import cKDTree

    spacing = np.linalg.norm(np.diff(pts, axis=0), axis=1).max() if len(pts) > 1 else 0.0
    dist, idx = cKDTree(pts).query(queries)
    cand = np.nonzero(dist <= spacing + tol)[0]
    if cand.size == 0:
        return np.empty(0)
    x = t[idx[cand]]
    q = queries[cand]
    for _ in range(8):
        d, key = curve(x, 2)
        p = d[(0, 0)].reshape(-1, 3)
        dp = d[key].reshape(-1, 3)
        ddp = d[(0, 2) if key == (0, 1) else (2, 0)].reshape(-1, 3)
        r = p - q
        g = np.einsum("ij,ij->i", r, dp)
        h = np.einsum("ij,ij->i", dp, dp) + np.einsum("ij,ij->i", r, ddp)
        x = np.clip(x - g / np.where(np.abs(h) > 1e-300, h, 1e-300), lo, hi)
    d, _ = curve(x, 0)
    final = np.linalg.norm(d[(0, 0)].reshape(-1, 3) - q, axis=1)
    return x[final <= tol]


def vertex_normals(surface: NurbsSurface, params: np.ndarray) -> np.ndarray:
    """(n, 3) exact unit normals at parameter pairs (pole-safe, see :func:`evaluate.normals`)."""
    return normals(surface, params[:, 0], params[:, 1])
