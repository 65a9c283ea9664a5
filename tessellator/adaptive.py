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
   (pieces that did not change keep their proof) until no piece fails. One-sided
   surfaces without congruent spans run these rounds on *estimates* of the bounds
   first (:mod:`tessellator.estimate`, ``_RowBuilder._estimate_rounds``) and prove
   only the placement they settle on; the returned bounds are proofs either way.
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
import weakref
from dataclasses import dataclass

import numba as nb
import numpy as np

from tessellator import two_sided
from tessellator import two_sided as _two_sided  # where a parameter shadows the name
from tessellator.basis import _basis_derivatives, _find_spans
from tessellator.bezier_eval import (
    _evaluate,
    eval_args,
    patch_first_derivatives,
    patch_normals,
    patch_normals_many,
)
from tessellator.certify import fan_bounds, triangle_bounds
from tessellator.estimate import SAMPLE_BARY, _estimates
from tessellator.evaluate import grid_derivatives
from tessellator.knots import BezierPatches, bezier_patches, span_params
from tessellator.surface import NurbsSurface

MAX_STRETCH = 3.0
GRADATION = 0.4
CORRECTION_MARGIN = 1.1
SPREAD = 1  # fine samples beyond a failed piece that its correction also covers
FILL_FACTORS = (1.1,)
MAX_ROUNDS = 30
GLOBAL_ROUNDS = 5  # rounds that place every row again; later rounds insert locally
CALIBRATE = True  # rescale the size field once after the first proofs
CALIBRATION_MARGIN = 1.05
CALIBRATION_QUANTILE = 0.5  # of the sample's proven-to-intended sag ratios
CALIBRATION_SAMPLE = 256  # triangles of the first placement whose proofs calibrate the sizes
#: a failing triangle whose split bound is estimated above this times eps is not split
#: (certify.triangle_bounds' estimate_above: it fails either way; measured within 5 %)
ESTIMATE_ABOVE = 1.15
LOCAL_FRACTION = 0.05  # ... or earlier, once at most this share of the pieces fails
#: one-sided, no congruent v-spans: the calibration and up to this many global rounds
#: are steered by *estimates* of the bounds (tessellator.estimate), and only the
#: placement they converge to is proven (_RowBuilder._estimate_rounds); 0: by proofs
ESTIMATE_ROUNDS = 10
#: predicted bound = this times the estimate. A piece passes when its bound, split into
#: four where the whole one exceeds eps (certify's split_above), is <= eps: the split
#: bound / estimate measured 1.001-1.04 (10th-90th percentile; 1.14-1.17 unsplit, the
#: Bernstein hull gap) on final bicubic, unclamped, rational53 and patches32 meshes;
#: 1.00-1.04 swept: 1.02 the fewest triangles
ESTIMATE_RATIO = 1.02
ESTIMATE_FRACTION = 0.003  # estimate rounds stop once at most this share is predicted to fail
#: after the estimate rounds: at most this many global rounds by proofs (the first proofs
#: fail rarely: each global round proves almost every piece again), and local insertion
#: (_insert) from the first round on once at most PROVEN_LOCAL_FRACTION or
#: PROVEN_LOCAL_COUNT pieces fail
PROVEN_GLOBAL_ROUNDS = 1
PROVEN_LOCAL_FRACTION = 0.03
PROVEN_LOCAL_COUNT = 8
_SAMPLES_PER_SPAN = 16  # fine samples per knot span along a row (4x as many across rows)
#: a sub-interval between forced values (other patches' boundary vertices) gets no
#: point of its own unless its density integral exceeds 1 + this (forced values are
#: breaks: rounding up 1.01 steps to 2 doubled the points next to a shared side;
#: patches32 at eps 0.002: 11,172 triangles, 11,956 with 1e-9)
FORCED_SLACK = 0.1
#: _sample_into takes a row in blocks of at most this many samples (its scratch rows
#: are this far apart; 32 and 128 measured 2-10 % slower on 65, 81 and 17 samples a row)
_SAMPLE_BLOCK = 64
_CHOICE_SAMPLES = 16  # per knot span, both directions: the grid that picks the row direction


@dataclass
class RowMesh:
    """A certified row tessellation in parameter space (before welding)."""

    params: np.ndarray  # (n, 2) vertex parameters
    faces: np.ndarray  # (m, 3) vertex indices, counter-clockwise in (u, v)
    bounds: np.ndarray  # (m,) certified bound per face
    rows: int
    rounds: int
    fill: float
    vertices: np.ndarray  # (n, 3) the positions the bounds were proven for
    # what an incremental update starts from (builder orientation, see incremental.py):
    structure: tuple | None = None  # (u_lines, rows, collapsed)
    proofs: tuple | None = None  # (keys, bounds, patch_u, patch_v, hashes) of every piece
    offset: float = 0.0  # two-sided vertex offset / (eps sigma) it was built with (0: one-sided)


class OverBudget(Exception):
    """No candidate mesh fits the triangle budget."""

    def __init__(self, triangles: int):
        super().__init__(triangles)
        self.triangles = triangles


class NotConverged(OverBudget):
    """Every candidate fit the budget but some piece was still unproven after
    :data:`MAX_ROUNDS` rounds. A subclass of :class:`OverBudget` so that callers
    that rebuild on either (incremental updates) keep doing so; callers that report
    to users catch it first: it is no budget problem."""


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
    surface: NurbsSurface, u: np.ndarray, v: np.ndarray, d: dict | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Diagonal ``(H_uu, H_vv)`` of the placement metric on the grid ``u x v``.

    Both are (len(u), len(v)). ``d`` may pass the grid derivatives up to order 2.

    Points where the normal is undefined (a collapsed boundary) take the largest
    value of their row.
    """
    h_uu, h_vv, ok = _raw_metric(grid_derivatives(surface, u, v, 2) if d is None else d)
    return _fill_undefined(h_uu, ok), _fill_undefined(h_vv, ok)


def _fill_undefined(h: np.ndarray, ok: np.ndarray) -> np.ndarray:
    """``h`` with its undefined entries replaced by the largest defined value of their row
    (``h`` itself where every entry is defined: most patches)."""
    if ok.all():
        return h
    row_max = np.where(ok, h, 0.0).max(axis=1, keepdims=True)
    return np.where(ok, h, row_max)


def _raw_metric(d: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(H_uu, H_vv, defined)`` from grid derivatives (see :func:`placement_metric`)."""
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
    return h_uu, h_vv, ok


_NO_ROWS = np.empty((0, 0, 3))  # grid_samples without known rows
_NO_VALUES = (*(np.empty((0, 0)),) * 4, np.empty((0, 0), np.bool_), *(np.empty((0, 0)),) * 2)


def grid_samples(
    surface: NurbsSurface,
    u: np.ndarray,
    v: np.ndarray,
    known_pts: np.ndarray = _NO_ROWS,
    every: int = 0,
    known_values: tuple = _NO_VALUES,
    scale: float = 1.0,
    columns: bool = False,
):
    """:func:`_sample_into` on the tensor grid ``u x v`` (basis values by Cox-de Boor),
    and what :class:`_Context` derives from its samples.

    One compiled call: span search, basis derivatives and the kernel (the same
    operations as :func:`find_spans` and :func:`basis_derivatives`, so bitwise the same).

    With ``every = k > 0``, the rows ``i k`` are known already: their points are
    ``known_pts[i]`` ((len(u) - 1) / k + 1, len(v), 3) and they are not evaluated; their
    per-sample outputs (``|S_u|`` ... ``k2``) are copied from ``known_values`` (those 7
    arrays of that coarse grid, :meth:`_Context._reuse`); the distances and spreads are
    computed from all points.

    Returns the kernel's 11 arrays, then ``H_uu``, ``H_vv`` with undefined entries filled
    (:func:`_fill_undefined`; the same arrays where every normal is defined), whether
    every normal is defined, the collapsed rows (``spread <= 1e-12 scale``) and whether
    the first and last rows and columns coincide (within ``1e-9 scale``, as
    ``np.abs(a - b).max() <= tol``), and :func:`_metric_roots` of both filled metrics;
    with ``columns``, then also the collapsed columns (len(v),): ``np.ptp(pts, axis=0)
    .max(axis=1) <= 1e-12 scale``, the collapsed rows of the transposed grid
    (:meth:`_Context.transposed`).
    """
    n_u, n_v = surface.shape
    pts, f, ok, du_len, dv_len, spread, collapsed, flags, across = _grid_kernel(
        np.ascontiguousarray(surface.knots_u, dtype=np.float64),
        surface.degree_u,
        n_u,
        np.ascontiguousarray(surface.knots_v, dtype=np.float64),
        surface.degree_v,
        n_v,
        np.ascontiguousarray(surface.homogeneous),
        np.ascontiguousarray(u, dtype=np.float64),
        np.ascontiguousarray(v, dtype=np.float64),
        MAX_STRETCH,
        np.ascontiguousarray(known_pts, dtype=np.float64),
        int(every),
        known_values,
        float(scale),
        bool(columns),
    )
    all_ok, closed_u, closed_v = flags
    h_uu, h_vv = (f[2], f[3]) if all_ok else (f[6], f[7])
    samples = (pts, f[0], f[1], f[2], f[3], ok, f[4], f[5], du_len, dv_len, spread)
    out = (*samples, h_uu, h_vv, all_ok, collapsed, closed_u, closed_v, f[8], f[9])
    return (*out, across) if columns else out


@nb.njit(cache=True, nogil=True)
def _grid_kernel(
    knots_u, p, n_u, knots_v, q, n_v, pw, u, v, stretch, known, every, known_values, scale, columns
):  # pragma: no cover
    """:func:`grid_samples` after the Python layer: spans, basis values, kernel, and the
    context's derived values (in numpy they cost more than the kernel on a patch's grid:
    ``np.ptp`` of the columns alone ~9 us on 17 x 17, 21 on 81 x 81). The collapsed
    columns only with ``columns`` (else None: no caller reads them, and an array handed
    back costs ~0.5 us to box)."""
    su = _find_spans(knots_u, p, n_u, u)
    sv = _find_spans(knots_v, q, n_v, v)
    cu = np.empty_like(u)  # parameters clamped into the valid spans (as np.clip)
    for i in range(u.shape[0]):
        cu[i] = min(max(u[i], knots_u[p]), knots_u[n_u])
    cv = np.empty_like(v)
    for j in range(v.shape[0]):
        cv[j] = min(max(v[j], knots_v[q]), knots_v[n_v])
    bu = _basis_derivatives(knots_u, p, su, cu, 2)
    bv = _basis_derivatives(knots_v, q, sv, cv, 2)
    nu, nv = u.shape[0], v.shape[0]
    # |S_u|, |S_v|, H_uu, H_vv, k1, k2, filled H_uu, H_vv (where some normal is undefined),
    # the roots of the filled ones: one array to hand back
    fields = np.empty((10, nu, nv))
    pts, ok, du_len, dv_len, spread = _sample_into(
        fields, pw, su - p, sv - q, bu, bv, stretch, known, every
    )
    if every > 0:  # the rows the kernel skipped: the known values of the same samples
        for i in range(0, nu, every):
            c = i // every
            for j in range(nv):
                fields[0, i, j] = known_values[0][c, j]
                fields[1, i, j] = known_values[1][c, j]
                fields[2, i, j] = known_values[2][c, j]
                fields[3, i, j] = known_values[3][c, j]
                ok[i, j] = known_values[4][c, j]
                fields[4, i, j] = known_values[5][c, j]
                fields[5, i, j] = known_values[6][c, j]
    all_ok = True
    for i in range(nu):
        for j in range(nv):
            all_ok = all_ok and ok[i, j]
    if all_ok:
        filled_uu, filled_vv = fields[2], fields[3]
    else:
        filled_uu, filled_vv = fields[6], fields[7]
        _filled_rows(fields[2], ok, filled_uu)
        _filled_rows(fields[3], ok, filled_vv)
    # _metric_roots of both (the same correctly rounded square roots), a row at a time
    roots_uu, roots_vv = fields[8], fields[9]
    for i in range(nu):
        for j in range(nv):
            x = filled_uu[i, j]
            roots_uu[i, j] = math.sqrt(x) if x > 0 else 0.0
        for j in range(nv):
            x = filled_vv[i, j]
            roots_vv[i, j] = math.sqrt(x) if x > 0 else 0.0
    fine_collapsed = spread <= 1e-12 * scale
    # the columns' coordinate ranges, as np.ptp (max - min, exact) and then the largest
    # of the three: a NaN anywhere in a column makes both NaN (False here)
    across = np.empty(nv if columns else 0, np.bool_)
    for j in range(across.shape[0]):
        keep = True
        for c in range(3):
            lo = hi = pts[0, j, c]
            for i in range(nu):
                x = pts[i, j, c]
                keep = keep and x == x
                lo, hi = min(lo, x), max(hi, x)
            keep = keep and hi - lo <= 1e-12 * scale
        across[j] = keep
    tol = 1e-9 * scale
    closed_u = closed_v = True
    for c in range(3):
        for j in range(nv):  # NaN compares False, as numpy's max of the differences
            closed_u = closed_u and abs(pts[0, j, c] - pts[nu - 1, j, c]) <= tol
        for i in range(nu):
            closed_v = closed_v and abs(pts[i, 0, c] - pts[i, nv - 1, c]) <= tol
    flags = (all_ok, closed_u, closed_v)
    return (
        pts,
        fields,
        ok,
        du_len,
        dv_len,
        spread,
        fine_collapsed,
        flags,
        (across if columns else None),
    )


@nb.njit(cache=True, nogil=True)
def _filled_rows(h, ok, out):  # pragma: no cover - compiled
    """:func:`_fill_undefined` into ``out`` (``h``'s shape): the largest of
    ``np.where(ok, h, 0.0)`` along each row, NaN if it holds one (numpy's max), where
    ``ok`` is False, else ``h``."""
    for i in range(h.shape[0]):
        top = h[i, 0] if ok[i, 0] else 0.0
        for j in range(1, h.shape[1]):
            x = h[i, j] if ok[i, j] else 0.0
            if x > top or x != x:
                top = x if top == top else top
        for j in range(h.shape[1]):
            out[i, j] = h[i, j] if ok[i, j] else top


@nb.njit(cache=True, nogil=True, error_model="numpy", inline="always")
def _sample_values(hs, j, inv_s2):  # pragma: no cover - compiled
    """Sample ``j`` of :func:`_sample_into`'s block from its homogeneous sums
    ``hs[(4 o + k) _SAMPLE_BLOCK + j]``: ``(point (3 values), |S_u|, |S_v|, 1.0 if the
    normal is defined else 0.0, k1, k2, H_uu, H_vv)``. Branch-free (selects, so that the
    caller's loop vectorizes): where the normal is undefined the curvature terms are
    computed from a unit length and discarded (0.0 returned, as before)."""
    n = _SAMPLE_BLOCK
    h00, h01, h02, h03 = hs[j], hs[n + j], hs[2 * n + j], hs[3 * n + j]
    h10, h11, h12, h13 = hs[4 * n + j], hs[5 * n + j], hs[6 * n + j], hs[7 * n + j]
    h20, h21, h22, h23 = hs[8 * n + j], hs[9 * n + j], hs[10 * n + j], hs[11 * n + j]
    h30, h31, h32, h33 = hs[12 * n + j], hs[13 * n + j], hs[14 * n + j], hs[15 * n + j]
    h40, h41, h42, h43 = hs[16 * n + j], hs[17 * n + j], hs[18 * n + j], hs[19 * n + j]
    h50, h51, h52, h53 = hs[20 * n + j], hs[21 * n + j], hs[22 * n + j], hs[23 * n + j]
    w = h03
    wu, wv = h13, h23
    wuu, wuv, wvv = h33, h43, h53
    pt0 = h00 / w
    pt1 = h01 / w
    pt2 = h02 / w
    su0 = (h10 - wu * pt0) / w
    sv0 = (h20 - wv * pt0) / w
    su1 = (h11 - wu * pt1) / w
    sv1 = (h21 - wv * pt1) / w
    su2 = (h12 - wu * pt2) / w
    sv2 = (h22 - wv * pt2) / w
    suu0 = (h30 - 2 * wu * su0 - wuu * pt0) / w
    suv0 = (h40 - wu * sv0 - wv * su0 - wuv * pt0) / w
    svv0 = (h50 - 2 * wv * sv0 - wvv * pt0) / w
    suu1 = (h31 - 2 * wu * su1 - wuu * pt1) / w
    suv1 = (h41 - wu * sv1 - wv * su1 - wuv * pt1) / w
    svv1 = (h51 - 2 * wv * sv1 - wvv * pt1) / w
    suu2 = (h32 - 2 * wu * su2 - wuu * pt2) / w
    suv2 = (h42 - wu * sv2 - wv * su2 - wuv * pt2) / w
    svv2 = (h52 - 2 * wv * sv2 - wvv * pt2) / w
    e = su0 * su0 + su1 * su1 + su2 * su2
    f = su0 * sv0 + su1 * sv1 + su2 * sv2
    g = sv0 * sv0 + sv1 * sv1 + sv2 * sv2
    n0 = su1 * sv2 - su2 * sv1
    n1 = su2 * sv0 - su0 * sv2
    n2_ = su0 * sv1 - su1 * sv0
    length = math.sqrt(n0 * n0 + n1 * n1 + n2_ * n2_)
    good = length > 1e-9 * (e + g + 1e-300)
    lsafe = length if good else 1.0
    n0 /= lsafe
    n1 /= lsafe
    n2_ /= lsafe
    l2 = suu0 * n0 + suu1 * n1 + suu2 * n2_
    m2 = suv0 * n0 + suv1 * n1 + suv2 * n2_
    nn2 = svv0 * n0 + svv1 * n1 + svv2 * n2_
    det = e * g - f * f
    w11 = (g * l2 - f * m2) / det
    w12 = (g * m2 - f * nn2) / det
    w21 = (e * m2 - f * l2) / det
    w22 = (e * nn2 - f * m2) / det
    tr = w11 + w22
    dt = w11 * w22 - w12 * w21
    disc = math.sqrt(max(tr * tr / 4 - dt, 0.0))
    k1 = tr / 2 + disc
    k2 = tr / 2 - disc
    kmax = max(abs(k1), abs(k2))
    a1 = abs(k1) + kmax * inv_s2
    a2 = abs(k2) + kmax * inv_s2
    split = (k1 - k2) > 1e-12 * (kmax + 1e-300)
    den = k1 - k2 if split else 1.0
    p11 = (w11 - k2) / den
    p22 = (w22 - k2) / den
    wa11 = a1 * p11 + a2 * (1 - p11) if split else a1
    wa12 = (a1 - a2) * w12 / den if split else 0.0
    wa21 = (a1 - a2) * w21 / den if split else 0.0
    wa22 = a1 * p22 + a2 * (1 - p22) if split else a1
    huu = abs(e * wa11 + f * wa21) if good else 0.0
    hvv = abs(f * wa12 + g * wa22) if good else 0.0
    return (
        pt0,
        pt1,
        pt2,
        math.sqrt(e),
        math.sqrt(g),
        1.0 if good else 0.0,
        k1 if good else 0.0,
        k2 if good else 0.0,
        huu,
        hvv,
    )


@nb.njit(cache=True, nogil=True, error_model="numpy")
def _sample_into(fields, pw, first_u, first_v, bu, bv, stretch, known, every):  # pragma: no cover
    """Per grid sample ``(u_i, v_j)``: the placement metric and what the placement needs.

    pw : (n_u, n_v, 4) homogeneous control points; first_u (nu,), first_v (nv,):
    first control index of each sample's span; bu (nu, 3, p+1), bv (nv, 3, q+1):
    basis functions and their first two derivatives. ``every > 0``: the points of the
    rows ``i every`` are ``known[i]``, those rows are not evaluated (:func:`grid_samples`).

    Writes ``|S_u|``, ``|S_v|``, ``H_uu``, ``H_vv`` (as :func:`_raw_metric`) and the
    principal curvatures ``k1 >= k2`` (signed along ``S_u x S_v``; 0 where the normal is
    undefined) into ``fields[0:6]`` ((>= 6, nu, nv): one array for the caller to return,
    each returned array costs ~1 us to hand to Python). Returns the points (nu, nv, 3),
    "normal defined" (nu, nv) bool, the distances between neighbouring samples along u
    and v and each row's spread."""
    nu, nv = first_u.shape[0], first_v.shape[0]
    p1, q1 = bu.shape[2], bv.shape[2]
    n_rows = pw.shape[0]
    # contract v first: t[r, l, k, j] = sum_b N_b^(l)(v_j) Pw[r, first_v[j] + b, k]
    # (laid out so that one coefficient's values along a whole row are contiguous)
    t = np.zeros((n_rows, 3, 4, nv))
    for j in range(nv):
        for r in range(n_rows):
            for l in range(3):
                for b in range(q1):
                    c = bv[j, l, b]
                    for k in range(4):
                        t[r, l, k, j] += c * pw[r, first_v[j] + b, k]
    pts = np.empty((nu, nv, 3))
    sqrt_e, sqrt_g, h_uu = fields[0], fields[1], fields[2]
    h_vv, k_hi, k_lo = fields[3], fields[4], fields[5]
    ok = np.empty((nu, nv), np.bool_)
    inv_s2 = 1.0 / (stretch * stretch)
    # a row in blocks of at most _SAMPLE_BLOCK samples (as equal as they come): hs[(4 o + k)
    # _SAMPLE_BLOCK + jj] the homogeneous value of derivative order o = (0, 0), (1, 0),
    # (0, 1), (2, 0), (1, 1), (0, 2) and coordinate k at (u_i, v_j0+jj), summed over the
    # p + 1 rows in row order (the same sums in the same order as one sample at a time),
    # res[c _SAMPLE_BLOCK + jj] the sample's outputs. One scratch array each, its rows a
    # compile-time distance apart: the compiler sees that the updates do not overlap and
    # vectorizes both loops (the same operations per value: bitwise the same results;
    # bicubic's 257 x 65 grid 105 -> 41 ns a sample, a patch's 65 x 17 122 -> 58)
    hs = np.empty(24 * _SAMPLE_BLOCK)
    res = np.empty(10 * _SAMPLE_BLOCK)
    n_blocks = (nv + _SAMPLE_BLOCK - 1) // _SAMPLE_BLOCK
    for i in range(nu):
        if every > 0 and i % every == 0:
            pts[i] = known[i // every]
            continue
        for block in range(n_blocks):
            j0 = block * nv // n_blocks
            m = (block + 1) * nv // n_blocks - j0
            for c in range(24):
                hs[c * _SAMPLE_BLOCK : c * _SAMPLE_BLOCK + m] = 0.0
            # two of the p + 1 rows a pass: hs += N_a x_a, then hs += N_a+1 x_a+1 (the same
            # additions in the same order, half the loads and stores of hs)
            for a in range(0, p1 - 1, 2):
                r = first_u[i] + a
                b0, b1, b2 = bu[i, 0, a], bu[i, 1, a], bu[i, 2, a]
                c0, c1, c2 = bu[i, 0, a + 1], bu[i, 1, a + 1], bu[i, 2, a + 1]
                for k in range(4):
                    for jj in range(m):
                        x0 = t[r, 0, k, j0 + jj]
                        x1 = t[r, 1, k, j0 + jj]
                        x2 = t[r, 2, k, j0 + jj]
                        y0 = t[r + 1, 0, k, j0 + jj]
                        y1 = t[r + 1, 1, k, j0 + jj]
                        y2 = t[r + 1, 2, k, j0 + jj]
                        o = k * _SAMPLE_BLOCK + jj
                        hs[o] = (hs[o] + b0 * x0) + c0 * y0
                        o = (4 + k) * _SAMPLE_BLOCK + jj
                        hs[o] = (hs[o] + b1 * x0) + c1 * y0
                        o = (8 + k) * _SAMPLE_BLOCK + jj
                        hs[o] = (hs[o] + b0 * x1) + c0 * y1
                        o = (12 + k) * _SAMPLE_BLOCK + jj
                        hs[o] = (hs[o] + b2 * x0) + c2 * y0
                        o = (16 + k) * _SAMPLE_BLOCK + jj
                        hs[o] = (hs[o] + b1 * x1) + c1 * y1
                        o = (20 + k) * _SAMPLE_BLOCK + jj
                        hs[o] = (hs[o] + b0 * x2) + c0 * y2
            if p1 % 2:
                a = p1 - 1
                r = first_u[i] + a
                b0, b1, b2 = bu[i, 0, a], bu[i, 1, a], bu[i, 2, a]
                for k in range(4):
                    for jj in range(m):
                        x0 = t[r, 0, k, j0 + jj]
                        x1 = t[r, 1, k, j0 + jj]
                        x2 = t[r, 2, k, j0 + jj]
                        hs[k * _SAMPLE_BLOCK + jj] += b0 * x0
                        hs[(4 + k) * _SAMPLE_BLOCK + jj] += b1 * x0
                        hs[(8 + k) * _SAMPLE_BLOCK + jj] += b0 * x1
                        hs[(12 + k) * _SAMPLE_BLOCK + jj] += b2 * x0
                        hs[(16 + k) * _SAMPLE_BLOCK + jj] += b1 * x1
                        hs[(20 + k) * _SAMPLE_BLOCK + jj] += b0 * x2
            for jj in range(m):
                out = _sample_values(hs, jj, inv_s2)
                for c in range(10):
                    res[c * _SAMPLE_BLOCK + jj] = out[c]
            for jj in range(m):
                j = j0 + jj
                pts[i, j, 0] = res[jj]
                pts[i, j, 1] = res[_SAMPLE_BLOCK + jj]
                pts[i, j, 2] = res[2 * _SAMPLE_BLOCK + jj]
                sqrt_e[i, j] = res[3 * _SAMPLE_BLOCK + jj]
                sqrt_g[i, j] = res[4 * _SAMPLE_BLOCK + jj]
                ok[i, j] = res[5 * _SAMPLE_BLOCK + jj] != 0.0
                k_hi[i, j] = res[6 * _SAMPLE_BLOCK + jj]
                k_lo[i, j] = res[7 * _SAMPLE_BLOCK + jj]
                h_uu[i, j] = res[8 * _SAMPLE_BLOCK + jj]
                h_vv[i, j] = res[9 * _SAMPLE_BLOCK + jj]
    du_len = np.empty((nu - 1, nv))
    dv_len = np.empty((nu, nv - 1))
    spread = np.zeros(nu)  # largest coordinate range along each row (0: a pole)
    for i in range(nu):  # one output a loop: they vectorize
        if i + 1 < nu:
            for j in range(nv):
                du_len[i, j] = math.sqrt(
                    (pts[i + 1, j, 0] - pts[i, j, 0]) ** 2
                    + (pts[i + 1, j, 1] - pts[i, j, 1]) ** 2
                    + (pts[i + 1, j, 2] - pts[i, j, 2]) ** 2
                )
        for j in range(nv - 1):
            dv_len[i, j] = math.sqrt(
                (pts[i, j + 1, 0] - pts[i, j, 0]) ** 2
                + (pts[i, j + 1, 1] - pts[i, j, 1]) ** 2
                + (pts[i, j + 1, 2] - pts[i, j, 2]) ** 2
            )
        for c in range(3):
            lo = hi = pts[i, 0, c]
            for j in range(nv):
                lo = min(lo, pts[i, j, c])
                hi = max(hi, pts[i, j, c])
            spread[i] = max(spread[i], hi - lo)
    return pts, ok, du_len, dv_len, spread


@nb.njit(cache=True, nogil=True)
def _equidistribute(x, density, breaks, step, slack=1e-9):  # pragma: no cover - compiled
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
            count = max(1, int(math.ceil(total / step - slack)))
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
    return _constrained_kernel(
        x, density, breaks, np.ascontiguousarray(forced, np.float64), FORCED_SLACK
    )


@nb.njit(cache=True, nogil=True)
def _constrained_kernel(x, density, breaks, forced, slack):  # pragma: no cover - compiled
    """:func:`_constrained` with values forced (sorted x and breaks): the forced values
    clipped to the breaks' range join both the samples (their density interpolated
    linearly) and the breaks (:func:`_forced_union`); numba's ``np.interp``, one call."""
    xs, joined = _forced_union(x, breaks, forced)
    return _equidistribute(xs, np.interp(xs, x, density), joined, 1.0, slack)


@nb.njit(cache=True, nogil=True, inline="always")
def _forced_union(x, breaks, forced):  # pragma: no cover - compiled
    """:func:`_constrained_kernel`'s samples and breaks with the forced values (clipped to
    the breaks' range) joined, ``(xs, joined)`` (numba's ``np.union1d``). They depend on
    the forced values alone: :func:`_estimate_loop` joins them once, not every round (the
    sorts cost more than the rest of the placement's row)."""
    extra = np.minimum(np.maximum(forced, breaks[0]), breaks[-1])
    return np.union1d(x, extra), np.union1d(breaks, extra)


@nb.njit(cache=True, nogil=True, inline="always")
def _forced_unions(grid, forced):  # pragma: no cover - compiled
    """:func:`_forced_union` of each forced set of :func:`_place_sized` (``forced``: the
    v-sides' u-values, side u0's v-values, u1's): ``(xs_u, joined_u, xs_0, joined_0, xs_1,
    joined_1)``, empty where nothing is forced."""
    u_breaks, v_breaks = grid[1][0], grid[1][1]
    u_fine, v_fine = grid[0][6], grid[0][7]
    none = (u_fine[:0], u_fine[:0])
    xs_u, joined_u = _forced_union(u_fine, u_breaks, forced[0]) if forced[0].shape[0] else none
    xs_0, joined_0 = _forced_union(v_fine, v_breaks, forced[1]) if forced[1].shape[0] else none
    xs_1, joined_1 = _forced_union(v_fine, v_breaks, forced[2]) if forced[2].shape[0] else none
    return xs_u, joined_u, xs_0, joined_0, xs_1, joined_1


@nb.njit(cache=True, nogil=True)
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


_FINE_PARAMS: dict[tuple[bytes, int], np.ndarray] = {}
_FINE_PARAMS_KEEP = 256  # distinct (breaks, count) pairs kept (a model's patches share a few)


def _fine_params(breaks: np.ndarray, count: int) -> np.ndarray:
    """:func:`span_params` ``(breaks, count)``, kept for the next context with the same
    breaks (patches of one model mostly share their knots). A writable copy each call:
    read-only arrays are another numba type, and compiled callers then get a second
    specialization (caches written with both gave ulp-different meshes)."""
    key = (np.ascontiguousarray(breaks, dtype=np.float64).tobytes(), int(count))
    out = _FINE_PARAMS.get(key)
    if out is None:
        if len(_FINE_PARAMS) >= _FINE_PARAMS_KEEP:
            _FINE_PARAMS.clear()
        out = _FINE_PARAMS[key] = span_params(breaks, count)
    return out.copy()


class _Context:
    """What every candidate mesh of one surface orientation shares (fill-independent).

    A fine sample grid (``per_span`` samples per knot span in v, ``across``
    times as many in u: rows need their u-lines placed more finely than their
    points) carries the placement metric, the first fundamental form and 3-D
    distances between neighbouring samples (for size gradation). With
    ``across = 1`` the same samples serve both row directions:
    :meth:`transposed` is the context of the transposed surface without
    evaluating anything again.

    The context refers to its surface weakly (:attr:`s`): the surface keeps the
    context in its cache, and a strong reference back would make a cycle that only
    the garbage collector frees, with the context's sample arrays (megabytes on
    fine grids) held until it runs (patches32 at eps 0.01: 978 objects in cycles a
    build, ~1 ms of collections in each later build).
    """

    def _refer(self, surface: NurbsSurface) -> None:
        self._surface = weakref.ref(surface)
        self._fields = (  # enough to rebuild an equal surface (arrays shared, not copied)
            surface.degree_u,
            surface.degree_v,
            surface.knots_u,
            surface.knots_v,
            surface.control_points,
            surface.weights,
            surface.name,
        )

    @property
    def s(self) -> NurbsSurface:
        """The surface this context samples: the object it was made from while that
        lives (contexts live in its cache), else an equal one rebuilt from the same
        arrays and kept (a context of ``surface_context(temporary)``)."""
        surface = self._surface()
        if surface is None:
            surface = NurbsSurface(*self._fields)
            self._surface = lambda: surface
        return surface

    def __init__(
        self,
        surface: NurbsSurface,
        _from: _Context | None = None,
        per_span: int = _SAMPLES_PER_SPAN,
        across: int = 4,
        coarse: _Context | None = None,
    ):
        if _from is not None:
            self._init_transposed(surface, _from)
            return
        self._refer(surface)
        self.patches = surface_patches(surface)
        if (
            coarse is not None
            and coarse.s is surface
            and len(coarse.v_fine) == (len(coarse.v_breaks) - 1) * per_span + 1
        ):
            # the same surface object: its breaks, scale and (per_span equal) v-samples
            self.u_breaks, self.v_breaks = coarse.u_breaks, coarse.v_breaks
            self.v_fine, self.scale = coarse.v_fine, coarse.scale
        else:
            self.u_breaks, self.v_breaks, self.scale = breaks_and_scale(surface)
            self.v_fine = _fine_params(self.v_breaks, per_span)
        self.u_fine = _fine_params(self.u_breaks, across * per_span)
        samples = None
        if coarse is not None:  # its rows are not evaluated again (bicubic: 2.9 -> 2.5 ms)
            samples = self._reuse(coarse, columns=True)
        if samples is None:
            samples = grid_samples(
                surface, self.u_fine, self.v_fine, scale=self.scale, columns=True
            )
        (
            self.pts,
            self.sqrt_e,
            self.sqrt_g,
            self._h_uu,
            self._h_vv,
            self._ok,
            self.k1,
            self.k2,
            self.du_len,
            self.dv_len,
            _,
            # most surfaces have a normal everywhere: h_uu is _h_uu (_fill_undefined)
            self.h_uu,
            self.h_vv,
            self.all_defined,
            self.fine_collapsed,
            # closed across the u boundary: first and last rows must be identical
            self.closed_u,
            self.closed_v,
            self._roots_uu,
            self._roots_vv,
            # the transposed view's collapsed rows (transposed)
            self._collapsed_columns,
        ) = samples

    def _reuse(self, coarse: _Context, columns: bool = False) -> tuple | None:
        """:func:`grid_samples` on this context's grid, taking the rows that ``coarse`` (a
        context of the same surface object) sampled already; None unless its grid is
        exactly every k-th row of this one with the same columns. Every sample depends
        only on its own (u, v) (the same operations, whichever rows are evaluated with
        it): the kernel skips the coarse rows (their points given, so that it computes the
        distances and spreads from all points as on the whole grid) and copies their other
        values in, so the result is bitwise what :func:`grid_samples` gives on the whole
        grid (``columns``: its column flags too)."""
        cu, u = coarse.u_fine, self.u_fine
        if coarse.s is not self.s:
            return None
        if coarse.v_fine is not self.v_fine and not np.array_equal(coarse.v_fine, self.v_fine):
            return None
        if len(cu) < 2 or (len(u) - 1) % (len(cu) - 1):
            return None
        k = (len(u) - 1) // (len(cu) - 1)
        if not np.array_equal(u[::k], cu):
            return None
        have = (coarse.sqrt_e, coarse.sqrt_g, coarse._h_uu, coarse._h_vv, coarse._ok)
        have = tuple(np.ascontiguousarray(a) for a in (*have, coarse.k1, coarse.k2))
        return grid_samples(self.s, u, self.v_fine, coarse.pts, k, have, self.scale, columns)

    #: whether this context is a transposed view (:meth:`transposed`) of another one's samples
    _view = False

    def _init_transposed(self, surface: NurbsSurface, c: _Context) -> None:
        self._refer(surface)
        self._view = True
        # transposed() passes transpose_of's surface, which keeps these transposed nets
        self.patches = surface._cache.get("bezier_patches")
        if self.patches is None:
            nets = c.patches.nets.transpose(1, 0, 3, 2, 4)
            self.patches = BezierPatches(
                np.ascontiguousarray(nets), c.patches.v_intervals, c.patches.u_intervals
            )
        bp = self.patches
        if (
            bp.u_intervals is c.patches.v_intervals
            and bp.v_intervals is c.patches.u_intervals
            and surface._cache.get("eval_args") is None
        ):
            # eval_args of the same intervals with u and v swapped: c's arrays in the other
            # order (the same values; c's are needed too, by the direction choice)
            ev = c.eval_args()
            surface._cache["eval_args"] = (bp, (bp.nets, ev[2], ev[1], ev[4], ev[3]))
        self.u_breaks, self.v_breaks = c.v_breaks, c.u_breaks
        self.u_fine, self.v_fine = c.v_fine, c.u_fine
        self.scale = c.scale
        self.sqrt_e, self.sqrt_g = c.sqrt_g.T, c.sqrt_e.T
        self._h_uu, self._h_vv, self._ok = c._h_vv.T, c._h_uu.T, c._ok.T
        # swapping u and v flips the normal, and with it the sign of the curvatures
        self.k1, self.k2 = -c.k2.T, -c.k1.T
        self.all_defined = c.all_defined
        if self.all_defined:
            self.h_uu, self.h_vv = self._h_uu, self._h_vv
        else:  # the largest value of each row here is that of a column there: filled anew
            self.h_uu = _fill_undefined(self._h_uu, self._ok)
            self.h_vv = _fill_undefined(self._h_vv, self._ok)
        self.pts = c.pts.transpose(1, 0, 2)
        self.du_len, self.dv_len = c.dv_len.T, c.du_len.T
        # the roots of the same values (elementwise); filled along the other axis here
        # where some normal is undefined: other values, computed by grid()
        self._roots_uu = c._roots_vv.T if self.all_defined else None
        self._roots_vv = c._roots_uu.T if self.all_defined else None
        # the coordinate ranges along this grid's rows are those along c's columns
        self.fine_collapsed, self._collapsed_columns = c._collapsed_columns, c.fine_collapsed
        self.closed_u, self.closed_v = c.closed_v, c.closed_u

    @property
    def sigma(self) -> np.ndarray:
        """Two-sided offset side ``sigma`` on the fine grid (:func:`two_sided.offset_sign`)."""
        if getattr(self, "_sigma", None) is None:
            if two_sided.ROW_MODEL:
                self._sigma = two_sided.context_offset_sign(self, MAX_STRETCH)
            else:
                self._sigma = two_sided.offset_sign(self.k1, self.k2, self._ok)
        return self._sigma

    @property
    def creases_u(self) -> np.ndarray:
        """u-values of crease lines (two-sided vertices on them stay on the surface)."""
        if getattr(self, "_creases_u", None) is None:
            self._creases_u = two_sided.crease_values(self.s, "u")
        return self._creases_u

    @property
    def creases_v(self) -> np.ndarray:
        if getattr(self, "_creases_v", None) is None:
            self._creases_v = two_sided.crease_values(self.s, "v")
        return self._creases_v

    def transposed(self) -> _Context:
        """The context of :func:`transpose` (surface) from the same samples, kept (the
        transposed surface is :func:`transpose_of`'s, with its Bezier nets)."""
        view = getattr(self, "_transposed", None)
        if view is None:
            view = self._transposed = _Context(transpose_of(self.s), _from=self)
        return view

    def collapsed(self, u_lines: np.ndarray) -> np.ndarray:
        """(len(u_lines),) True where the whole row maps to one point (a pole).

        Only u-lines next to a collapsed fine sample are evaluated (a row between two
        rows that are not single points is not one either in any surface we meet; if
        it were, it would be zipped instead of fanned and its proofs would say so);
        :func:`_line_collapsed`.
        """
        grid = self.grid()
        return _line_collapsed(
            grid[0][6],
            grid[0][7],
            grid[1][2],
            np.ascontiguousarray(u_lines, np.float64),
            grid[2][0],
            self.eval_args(),
        )

    def quarter_turn(self) -> int:
        """:func:`quarter_turn` of the patches and v-breaks, kept on the surface: every
        context of one surface object has its patches and v-breaks (the direction
        choice's and the placement's; bicubic: ~30 us a call)."""
        turn = self.s._cache.get("quarter_turn")
        if turn is None:
            turn = self.s._cache["quarter_turn"] = quarter_turn(self.patches, self.v_breaks)
        return turn

    def eval_args(self) -> tuple:
        """:func:`tessellator.bezier_eval.eval_args` of the patches, kept on the surface:
        the contexts of one surface object (the direction choice's coarse one and the
        fine one) have the same patches."""
        args = getattr(self, "_eval_args", None)
        if args is None:
            got = self.s._cache.get("eval_args")
            if got is None or got[0] is not self.patches:
                got = self.s._cache["eval_args"] = (self.patches, eval_args(self.patches))
            args = self._eval_args = got[1]
        return args

    def grid(self) -> tuple:
        """The fine grid as :func:`_place_kernel` takes it, kept (fill-independent):
        ``((sqrt_e, sqrt_g, roots_uu, roots_vv, du_len, dv_len, u_fine, v_fine), (u_breaks,
        v_breaks, fine_collapsed), (scale, GRADATION, closed_v, closed_u, MAX_STRETCH,
        FORCED_SLACK))``, every array C-contiguous (a transposed context's views are
        copied: the same values, and one compiled specialization for both directions);
        ``roots_*`` are :func:`_metric_roots` of h_uu, h_vv (from the sampling kernel,
        :func:`grid_samples`, where it computed them). The module constants are
        read when the grid is first made (they are fixed for a run)."""
        if getattr(self, "_grid", None) is None:
            fine = (
                self.sqrt_e,
                self.sqrt_g,
                _metric_roots(self.h_uu) if self._roots_uu is None else self._roots_uu,
                _metric_roots(self.h_vv) if self._roots_vv is None else self._roots_vv,
                self.du_len,
                self.dv_len,
                self.u_fine,
                self.v_fine,
            )
            if self._view:
                # a transposed view's samples are transposes (F-ordered): copied. Those of
                # a sampled context are the sampling kernel's C-contiguous float64 arrays
                # and _fine_params' copies, taken as they are (~2 us of calls less)
                fine = tuple(np.ascontiguousarray(a, np.float64) for a in fine)
            c, f8 = np.ascontiguousarray, np.float64
            self._grid = (
                fine,
                (c(self.u_breaks, f8), c(self.v_breaks, f8), c(self.fine_collapsed)),
                (
                    float(self.scale),
                    GRADATION,
                    bool(self.closed_v),
                    bool(self.closed_u),
                    MAX_STRETCH,
                    FORCED_SLACK,
                ),
            )
        return self._grid


@nb.njit(cache=True, nogil=True, error_model="numpy")
def _size_field(
    sqrt_e, sqrt_g, root_uu, root_vv, radius, big, corr_u, corr_v, sigma, offset, stretch
):  # pragma: no cover - compiled
    """Target 3-D sizes (h_u, h_v) on the fine grid before gradation, in one pass.

    Strip height ``1.5 R`` and row spacing ``sqrt(3) R`` in the metric, capped at the
    object's size, divided by the correction factors; two-sided (``offset`` > 0):
    times ``sqrt(1 + offset |sigma|)`` (a straddling triangle may sag by that much
    more); where a parameter direction collapses (poles) the sizes mean nothing and
    are set to ``big`` (the gradation fills them in from the neighbours); finally
    each is kept within ``stretch`` of the other (no slivers). ``root_uu``, ``root_vv``
    are :func:`_metric_roots` of the metric (0 where it is not positive: the quotient
    is ``inf``, which the cap at ``big`` replaces; numpy's error model, no branch).
    """
    nu, nv = sqrt_e.shape
    h_u = np.empty((nu, nv))
    h_v = np.empty((nu, nv))
    for i in range(nu):
        for j in range(nv):
            h_u[i, j], h_v[i, j] = _cell_sizes(
                sqrt_e[i, j],
                sqrt_g[i, j],
                root_uu[i, j],
                root_vv[i, j],
                radius,
                big,
                corr_u[i, j],
                corr_v[i, j],
                sigma[i, j] if offset > 0.0 else 0.0,
                offset,
                stretch,
            )
    return h_u, h_v


@nb.njit(cache=True, nogil=True, error_model="numpy", inline="always")
def _cell_sizes(se, sg, ruu, rvv, radius, big, cu, cv, sigma, offset, stretch):  # pragma: no cover
    """:func:`_size_field` at one fine sample: ``(h_u, h_v)``."""
    a = min(se * 1.5 * radius / ruu, big) / cu
    b = min(sg * math.sqrt(3.0) * radius / rvv, big) / cv
    if offset > 0.0:
        grow = math.sqrt(1.0 + offset * abs(sigma))
        a, b = a * grow, b * grow
    if min(se, sg) <= 1e-9 * (se + sg + 1e-300):
        a, b = big, big
    return min(a, stretch * b), min(b, stretch * a)


@nb.njit(cache=True, nogil=True)
def _row_density(sqrt_e, h_u):  # pragma: no cover - compiled
    """(nu,) largest ``sqrt_e / max(h_u, 1e-300)`` of each fine row (the u-line density)."""
    nu, nv = h_u.shape
    out = np.empty(nu)
    q = np.empty(nv)  # a row's quotients first (independent divisions), then their max
    for i in range(nu):
        out[i] = _row_max(sqrt_e, h_u, i, q)
    return out


@nb.njit(cache=True, nogil=True, inline="always")
def _row_max(sqrt_e, h_u, i, q):  # pragma: no cover - compiled
    """:func:`_row_density` of fine row i (``q``: (nv,) scratch)."""
    for j in range(q.shape[0]):
        q[j] = sqrt_e[i, j] / max(h_u[i, j], 1e-300)
    best = q[0]
    for j in range(1, q.shape[0]):
        best = max(best, q[j])
    return best


@nb.njit(cache=True, nogil=True, inline="always")
def _append(out, used, values):  # pragma: no cover - compiled
    """``out[:used]`` followed by ``values``, in ``out`` or a buffer twice the needed
    size; returns (buffer, new used length)."""
    if used + values.shape[0] > out.shape[0]:
        bigger = np.empty(2 * (used + values.shape[0]))
        bigger[:used] = out[:used]
        out = bigger
    out[used : used + values.shape[0]] = values
    return out, used + values.shape[0]


@nb.njit(cache=True, nogil=True)
def _place_rows(u_fine, v_fine, sqrt_g, h_v, u_lines, collapsed, v_breaks):  # pragma: no cover
    """The v-points of every u-line, concatenated, and each row's offset (len + 1,).

    A row's density along v is ``sqrt_g / max(h_v, 1e-300)`` with ``sqrt_g``
    interpolated linearly between the two fine rows around the u-line and ``h_v`` the
    smaller of theirs (the denser); its points equidistribute that density
    (:func:`_equidistribute`); a collapsed row is just the v-breaks. The same
    operations, in the same order, as the numpy route it replaced (so the same bits).
    """
    n = u_fine.shape[0]
    nv = v_fine.shape[0]
    offsets = np.zeros(u_lines.shape[0] + 1, np.int64)
    out = np.empty(64)
    used = 0
    dens = np.empty(nv)
    for r in range(u_lines.shape[0]):
        u = u_lines[r]
        k = min(max(np.searchsorted(u_fine, u) - 1, 0), n - 2)
        if collapsed[r]:
            row = v_breaks.copy()
        else:
            t = (u - u_fine[k]) / (u_fine[k + 1] - u_fine[k])
            for j in range(nv):
                g = (1 - t) * sqrt_g[k, j] + t * sqrt_g[k + 1, j]
                dens[j] = g / max(min(h_v[k, j], h_v[k + 1, j]), 1e-300)
            row = _equidistribute(v_fine, dens, v_breaks, 1.0)
        out, used = _append(out, used, row)
        offsets[r + 1] = used
    return out[:used].copy(), offsets


@nb.njit(cache=True, nogil=True)
def _grade(h_u, h_v, du_len, dv_len, rate, periodic_v):  # pragma: no cover - compiled
    """Limit size growth: ``h(x) <= h(y) + rate * |x - y|`` between grid neighbours (3-D),
    for both size fields (copies; :func:`_grade_in_place`)."""
    h_u, h_v = h_u.copy(), h_v.copy()
    _grade_in_place(h_u, h_v, du_len, dv_len, rate, periodic_v)
    return h_u, h_v


@nb.njit(cache=True, nogil=True, inline="always")
def _grade_in_place(a, b, du_len, dv_len, rate, periodic_v):  # pragma: no cover - compiled
    """:func:`_grade` on the fields ``a`` and ``b`` themselves: two passes of sweeps (down
    u, up u, then along v both ways and the periodic seam, row by row). Both fields are
    swept in one loop (each its own operations in its own order: as if graded one after
    the other), so that their dependency chains along v overlap in the pipeline.

    The second pass visits only what it could change (skipping the rest skips operations
    that leave every value as it is: the same bits). After the first pass's two u-sweeps
    every pair of u-neighbours meets its bound (``x <= fl(y + step)``; a sweep up keeps
    what the sweep down made: adding a step >= 0 never rounds below the value), and after
    a row's v-sweeps its v-neighbours do; only values that decreased since can break
    that. So the second pass sweeps a row in u only next to a row that changed since the
    first pass's u-sweeps (``dirty``), and along v only a row that changed after its own
    first v-sweeps (``redo``: the seam, or this pass's u-sweeps); a first pass that
    changed nothing ends the grading (nothing is dirty)."""
    nu, nv = a.shape
    dirty = np.zeros(nu, np.bool_)
    redo = np.zeros(nu, np.bool_)
    for second in (False, True):
        for i in range(1, nu):
            if second and not dirty[i - 1]:
                continue
            changed = False
            for j in range(nv):
                step = rate * du_len[i - 1, j]
                y = a[i, j]
                x = min(y, a[i - 1, j] + step)
                changed |= x != y
                a[i, j] = x
                y = b[i, j]
                x = min(y, b[i - 1, j] + step)
                changed |= x != y
                b[i, j] = x
            if changed and second:
                dirty[i] = redo[i] = True
        for i in range(nu - 2, -1, -1):
            if second and not dirty[i + 1]:
                continue
            changed = False
            for j in range(nv):
                step = rate * du_len[i, j]
                y = a[i, j]
                x = min(y, a[i + 1, j] + step)
                changed |= x != y
                a[i, j] = x
                y = b[i, j]
                x = min(y, b[i + 1, j] + step)
                changed |= x != y
                b[i, j] = x
            if changed and second:
                dirty[i] = redo[i] = True
        for i in range(nu):
            if second and not redo[i]:
                continue
            # along v: the running values stay in registers (the value just written or
            # kept: what [i, j -/+ 1] holds), the same operations as reading them back
            changed = False
            pa, pb = a[i, 0], b[i, 0]
            for j in range(1, nv):
                step = rate * dv_len[i, j - 1]
                x = pa + step
                pa = a[i, j]
                if x < pa:
                    a[i, j] = pa = x
                    changed = True
                x = pb + step
                pb = b[i, j]
                if x < pb:
                    b[i, j] = pb = x
                    changed = True
            pa, pb = a[i, nv - 1], b[i, nv - 1]
            for j in range(nv - 2, -1, -1):
                step = rate * dv_len[i, j]
                x = pa + step
                pa = a[i, j]
                if x < pa:
                    a[i, j] = pa = x
                    changed = True
                x = pb + step
                pb = b[i, j]
                if x < pb:
                    b[i, j] = pb = x
                    changed = True
            seam = False
            if periodic_v:
                for h in (a, b):
                    m = min(h[i, 0], h[i, nv - 1])
                    if m != h[i, 0] or m != h[i, nv - 1]:
                        seam = True
                    h[i, 0] = m
                    h[i, nv - 1] = m
            if not second:
                dirty[i] = changed or seam
                redo[i] = seam
        if not dirty.any():
            break


_NO_SIGMA = np.zeros((1, 1))  # one-sided: no offset, sigma is never read
_NO_WORK = np.empty((1, 8, 0, 0))  # _estimate_loop placing only: no scratch (work[0] valid)
# _estimate_loop regrades sparsely (_regrade) while at most this many values per sample
# decreased, else all again: _regrade costs ~6x more per value it visits, and the first
# correction rounds change most of the grid (measured on bicubic and unclamped at 0.01)
_REGRADE_SHARE = 0.1
# ... on fine grids of at least this many samples; on smaller ones (a patch of a model:
# 65 x 17) the stages' extra memory costs more than the sparse rounds save (measured on
# patches32: _grade_levels 16 us against 12 for grading in place; the loop 10 % slower)
_LEVELS_FROM = 4096
_LEVELS_UP_TO = 1 << 18  # ... and at most this many (their scratch: 128 bytes a sample)


@nb.njit(cache=True, nogil=True, error_model="numpy")
def _graded_sizes(
    sqrt_e,
    sqrt_g,
    root_uu,
    root_vv,
    radius,
    big,
    corr_u,
    corr_v,
    du_len,
    dv_len,
    rate,
    periodic,
    stretch,
):  # pragma: no cover - compiled
    """One-sided sizes in one call: :func:`_size_field` (no offset), then :func:`_grade`
    of both; returns the u-line density (:func:`_row_density` of the graded h_u) and the
    graded h_v (nu, nv). ``root_uu``, ``root_vv`` are :func:`_metric_roots`."""
    h_u, h_v = _size_field(
        sqrt_e, sqrt_g, root_uu, root_vv, radius, big, corr_u, corr_v, _NO_SIGMA, 0.0, stretch
    )
    _grade_in_place(h_u, h_v, du_len, dv_len, rate, periodic)
    return _row_density(sqrt_e, h_u), h_v


@nb.njit(cache=True, nogil=True)
def _grade_levels(la, lb, su, sv, periodic_v):  # pragma: no cover - compiled
    """:func:`_grade` of the fields ``la[0]``, ``lb[0]`` (both (7, nu, nv)) that keeps every
    stage: level ``3 p + 1`` is the field after pass p's sweep down u, ``3 p + 2`` after its
    sweep up u, ``3 p + 3`` after its sweeps along v (and the periodic seam), so level 6
    is the graded field. ``su``, ``sv``: ``rate * du_len``, ``rate * dv_len``. Each value
    gets the operations of :func:`_grade_in_place`, in the same order; as there, a first
    pass that changes nothing ends the grading (the second would change nothing either:
    its stages are copies); the stages are what :func:`_regrade` updates."""
    nu, nv = la.shape[1], la.shape[2]
    for p in range(2):
        s = 3 * p
        a0, a1, a2, a3 = la[s], la[s + 1], la[s + 2], la[s + 3]
        b0, b1, b2, b3 = lb[s], lb[s + 1], lb[s + 2], lb[s + 3]
        for j in range(nv):
            a1[0, j] = a0[0, j]
            b1[0, j] = b0[0, j]
        changed = False
        for i in range(1, nu):
            for j in range(nv):
                step = su[i - 1, j]
                x, y = a1[i - 1, j] + step, a0[i, j]
                changed |= x < y
                a1[i, j] = min(y, x)
                x, y = b1[i - 1, j] + step, b0[i, j]
                changed |= x < y
                b1[i, j] = min(y, x)
        for j in range(nv):
            a2[nu - 1, j] = a1[nu - 1, j]
            b2[nu - 1, j] = b1[nu - 1, j]
        for i in range(nu - 2, -1, -1):
            for j in range(nv):
                step = su[i, j]
                x, y = a2[i + 1, j] + step, a1[i, j]
                changed |= x < y
                a2[i, j] = min(y, x)
                x, y = b2[i + 1, j] + step, b1[i, j]
                changed |= x < y
                b2[i, j] = min(y, x)
        for i in range(nu):
            pa, pb = a2[i, 0], b2[i, 0]
            a3[i, 0], b3[i, 0] = pa, pb
            for j in range(1, nv):
                step = sv[i, j - 1]
                x, y = pa + step, a2[i, j]
                changed |= x < y
                pa = x if x < y else y
                a3[i, j] = pa
                x, y = pb + step, b2[i, j]
                changed |= x < y
                pb = x if x < y else y
                b3[i, j] = pb
            for j in range(nv - 2, -1, -1):
                step = sv[i, j]
                x, y = pa + step, a3[i, j]
                changed |= x < y
                pa = x if x < y else y
                a3[i, j] = pa
                x, y = pb + step, b3[i, j]
                changed |= x < y
                pb = x if x < y else y
                b3[i, j] = pb
            if periodic_v:
                m = min(a3[i, 0], a3[i, nv - 1])
                changed |= m != a3[i, 0] or m != a3[i, nv - 1]
                a3[i, 0] = a3[i, nv - 1] = m
                m = min(b3[i, 0], b3[i, nv - 1])
                changed |= m != b3[i, 0] or m != b3[i, nv - 1]
                b3[i, 0] = b3[i, nv - 1] = m
        if not changed:  # (pass 0: the input was graded; its stages are all copies)
            for k in range(s + 4, 7):
                for i in range(nu):
                    for j in range(nv):
                        la[k, i, j] = a3[i, j]
                        lb[k, i, j] = b3[i, j]
            break


@nb.njit(cache=True, nogil=True)
def _staged_sizes(
    grid, radius, corr_u, corr_v, la, lb, su, sv, change, raised, density_u, update
):  # pragma: no cover - compiled
    """:func:`_estimate_loop`'s sizes kept as grading stages (``la``, ``lb``: the fields'
    (8, nu, nv) levels; ``su``, ``sv``: the steps; ``change``: :func:`_resize`'s ``out``):
    ``update``: after corrections rose in the row ranges ``raised`` (and nothing else
    changed): :func:`_resize`, then :func:`_regrade` of both fields (or, when more than
    :data:`_REGRADE_SHARE` of the values changed, :func:`_grade_levels` of all); else all
    from scratch. ``density_u`` (nu,) becomes :func:`_row_density` of the graded h_u,
    ``lb[6]`` is the graded h_v. Returns False if an update found a size that grew (then
    the caller starts from scratch)."""
    (sqrt_e, sqrt_g, roots_uu, roots_vv, du_len, dv_len) = grid[0][:6]
    (scale, rate, closed_v, closed_u, stretch, slack) = grid[2]
    nu, nv = sqrt_e.shape
    ca, lo_a, hi_a, cb, lo_b, hi_b = change
    if update:
        count = _resize(
            sqrt_e, sqrt_g, roots_uu, roots_vv, radius, scale, corr_u, corr_v, stretch,
            la, lb, raised[0], raised[1], change,
        )  # fmt: skip
        if 0 <= count <= _REGRADE_SHARE * nu * nv:
            _regrade(la, ca, lo_a, hi_a, su, sv, closed_v)
            _regrade(lb, cb, lo_b, hi_b, su, sv, closed_v)
            q = np.empty(nv)
            for i in range(nu):  # the rows whose graded h_u changed
                if lo_a[i] < hi_a[i]:
                    density_u[i] = _row_max(sqrt_e, la[6], i, q)
            return True
        for i in range(nu):  # (loops: whole-array assignments compile slowly)
            for j in range(nv):
                ca[i, j] = cb[i, j] = np.inf
        if count < 0:
            return False
        # many changes: grading all again is faster (level 0 is the new one)
    else:
        h_u, h_v = _size_field(
            sqrt_e, sqrt_g, roots_uu, roots_vv, radius, scale, corr_u, corr_v,
            _NO_SIGMA, 0.0, stretch,
        )  # fmt: skip
        _start_levels(la, lb, h_u, h_v, du_len, dv_len, rate, su, sv)
    _grade_levels(la, lb, su, sv, closed_v)
    q = np.empty(nv)
    for i in range(nu):
        density_u[i] = _row_max(sqrt_e, la[6], i, q)
    return True


@nb.njit(cache=True, nogil=True)
def _start_levels(la, lb, h_u, h_v, du_len, dv_len, rate, su, sv):  # pragma: no cover
    """Level 0 of :func:`_grade_levels` (``h_u``, ``h_v``), ``inf`` in the changes (level 7,
    :func:`_regrade`'s scratch) and the steps ``su = rate * du_len``, ``sv = rate * dv_len``
    (loops: whole-array assignments in :func:`_estimate_loop` doubled its compile time)."""
    nu, nv = h_u.shape
    for i in range(nu):
        for j in range(nv):
            la[0, i, j], lb[0, i, j] = h_u[i, j], h_v[i, j]
            la[7, i, j] = lb[7, i, j] = np.inf
            if i + 1 < nu:
                su[i, j] = rate * du_len[i, j]
            if j + 1 < nv:
                sv[i, j] = rate * dv_len[i, j]


@nb.njit(cache=True, nogil=True)
def _regrade(levels, change, lo, hi, su, sv, periodic_v):  # pragma: no cover - compiled
    """:func:`_grade_levels`' stages of one field (``levels`` (7, nu, nv)) after its level 0
    *decreased* at some samples, updated in place without grading the whole field again.

    ``change`` (nu, nv) holds the new level-0 values where they decreased and ``inf``
    elsewhere; ``lo``, ``hi`` (nu,) bound each row's such columns (``lo >= hi``: none).
    Every grading step ``x <- min(x, y + step)`` commutes with an elementwise min (the
    rounded ``+`` is monotone), so grading ``min(old, change)`` gives at every stage
    ``min(old stage, change graded by the same steps)``, bit for bit; and a changed
    value not below the old stage's value there can become ``inf`` without changing that
    min then or later (the old stage already is that small). So ``change`` is graded
    alone, each value compared with the old stage as soon as it is final for it (after
    its sweep), kept (and written into the stage) only where it is smaller: it stays
    within the few samples whose sizes really change. On return the stages are those
    of grading the new level 0, ``lo``, ``hi`` bound each row's changed level-6 values
    and ``change`` is ``inf`` everywhere again."""
    nu, nv = change.shape
    row = np.empty(nv)
    for p in range(2):
        stage = levels[3 * p + 1]  # down u
        plo, phi = nv, 0  # the previous row's finite columns
        for i in range(nu):
            a, b = min(lo[i], plo), max(hi[i], phi)
            nlo, nhi = nv, 0
            if i == 0:
                a = b  # (row 0 has no step: its values are level 0's, kept below)
                for j in range(lo[0], hi[0]):
                    stage[0, j] = min(stage[0, j], change[0, j])
                nlo, nhi = lo[0], hi[0]
            for j in range(a, b):  # branch-free: the kept values are unpredictable
                x = min(change[i, j], change[i - 1, j] + su[i - 1, j])
                y = stage[i, j]
                keep = x < y
                stage[i, j] = x if keep else y
                change[i, j] = x if keep else np.inf
                nlo = min(nlo, j if keep else nv)
                nhi = j + 1 if keep else nhi
            lo[i], hi[i] = nlo, nhi
            plo, phi = nlo, nhi
        stage = levels[3 * p + 2]  # up u (written below: the sweeps along v compare with it)
        plo, phi = nv, 0
        for i in range(nu - 1, -1, -1):
            a, b = min(lo[i], plo), max(hi[i], phi)
            nlo, nhi = nv, 0
            if i == nu - 1:
                a = b  # (no step: the values of the stage before, kept)
                nlo, nhi = lo[i], hi[i]
            for j in range(a, b):
                x = min(change[i, j], change[i + 1, j] + su[i, j])
                keep = x < stage[i, j]
                change[i, j] = x if keep else np.inf
                nlo = min(nlo, j if keep else nv)
                nhi = j + 1 if keep else nhi
            lo[i], hi[i] = nlo, nhi
            plo, phi = nlo, nhi
        before, after = stage, levels[3 * p + 3]  # along v
        for i in range(nu):
            if lo[i] >= hi[i]:
                continue
            # a value not below the stage before these sweeps is not below the old one
            # after them either: dropped as soon as made, it ends its chain
            for j in range(lo[i], hi[i]):
                row[j] = change[i, j]
            x = np.inf
            first, last = nv, -1
            for j in range(lo[i], nv):
                x = x + (sv[i, j - 1] if j > lo[i] else 0.0)  # (inf: no chain)
                y = change[i, j]
                x = x if x < y else y
                x = x if x < before[i, j] else np.inf
                change[i, j] = x
                keep = x < np.inf
                first = min(first, j if keep else nv)
                last = j if keep else last
                if not keep and j >= hi[i]:
                    break
            x = np.inf
            lowest = first
            for j in range(last, -1, -1):
                x = x + (sv[i, j] if j < last else 0.0)
                y = change[i, j]
                x = x if x < y else y
                x = x if x < before[i, j] else np.inf
                change[i, j] = x
                keep = x < np.inf
                lowest = j if keep else lowest
                if not keep and j <= first:
                    break
            if periodic_v:
                m = min(change[i, 0], change[i, nv - 1])
                change[i, 0] = m
                change[i, nv - 1] = m
                if m < np.inf:
                    lowest, last = 0, nv - 1
            for j in range(lo[i], hi[i]):  # the up-u stage of the new field
                if row[j] < before[i, j]:
                    before[i, j] = row[j]
            nlo, nhi = nv, 0
            for j in range(lowest, last + 1):
                x = change[i, j]
                if x < after[i, j]:
                    after[i, j] = x
                    nlo, nhi = min(nlo, j), j + 1
                else:
                    change[i, j] = np.inf
            lo[i], hi[i] = nlo, nhi
    for i in range(nu):
        for j in range(lo[i], hi[i]):
            change[i, j] = np.inf


@nb.njit(cache=True, nogil=True, error_model="numpy")
def _resize(
    sqrt_e, sqrt_g, root_uu, root_vv, radius, big, corr_u, corr_v, stretch, la, lb, lo, hi, out
):  # pragma: no cover - compiled
    """Level 0 of :func:`_grade_levels` (:func:`_size_field`, one-sided) again at the
    samples ``lo[i] <= j < hi[i]`` of each row i, whose corrections rose (the other samples
    keep their sizes). ``out`` = (change_u, lo_u, hi_u, change_v, lo_v, hi_v): each
    field's decreased values and their columns per row, as :func:`_regrade` takes them.
    Returns how many values decreased, or -1 if a size grew (corrections only rise: never;
    the caller then sizes and grades the whole field again)."""
    ca, lo_a, hi_a, cb, lo_b, hi_b = out
    nu, nv = sqrt_e.shape
    ok = True
    count = 0
    for i in range(nu):
        lo_a[i], hi_a[i], lo_b[i], hi_b[i] = nv, 0, nv, 0
        for j in range(lo[i], hi[i]):
            h_u, h_v = _cell_sizes(
                sqrt_e[i, j],
                sqrt_g[i, j],
                root_uu[i, j],
                root_vv[i, j],
                radius,
                big,
                corr_u[i, j],
                corr_v[i, j],
                0.0,
                0.0,
                stretch,
            )
            ok = ok and h_u <= la[0, i, j] and h_v <= lb[0, i, j]
            if h_u < la[0, i, j]:
                la[0, i, j] = ca[i, j] = h_u
                lo_a[i], hi_a[i] = min(lo_a[i], j), j + 1
                count += 1
            if h_v < lb[0, i, j]:
                lb[0, i, j] = cb[i, j] = h_v
                lo_b[i], hi_b[i] = min(lo_b[i], j), j + 1
                count += 1
    return count if ok else -1


@nb.njit(cache=True, nogil=True)
def _metric_roots(h):  # pragma: no cover - compiled
    """(nu, nv) C-contiguous ``sqrt(h)`` where ``h > 0``, else 0 (:func:`_graded_sizes`'
    input; correctly rounded square roots: numpy's ``np.sqrt`` bits)."""
    nu, nv = h.shape
    out = np.empty((nu, nv))
    for i in range(nu):
        for j in range(nv):
            x = h[i, j]
            out[i, j] = math.sqrt(x) if x > 0 else 0.0
    return out


@nb.njit(cache=True, nogil=True)
def _forced_row(u_fine, v_fine, sqrt_g, h_v, u, xs, joined, slack):  # pragma: no cover
    """The v-points of the row at ``u`` with values forced in one call: :func:`_constrained`
    of the row's density along v (``sqrt_g`` interpolated between the fine rows around u
    over the denser ``h_v``, as :func:`_place_rows` makes it); ``xs``, ``joined``:
    :func:`_forced_union` of ``v_fine``, the v-breaks and the (non-empty) forced values."""
    n = u_fine.shape[0]
    k = min(max(np.searchsorted(u_fine, u) - 1, 0), n - 2)
    t = (u - u_fine[k]) / (u_fine[k + 1] - u_fine[k])
    dens = np.empty(v_fine.shape[0])
    for j in range(v_fine.shape[0]):
        g = (1 - t) * sqrt_g[k, j] + t * sqrt_g[k + 1, j]
        dens[j] = g / max(min(h_v[k, j], h_v[k + 1, j]), 1e-300)
    return _equidistribute(xs, np.interp(xs, v_fine, dens), joined, 1.0, slack)


@nb.njit(cache=True, nogil=True)
def _line_collapsed(u_fine, v_fine, fine_collapsed, u_lines, scale, ev):  # pragma: no cover
    """:meth:`_Context.collapsed` in one call (``ev``: :meth:`_Context.eval_args`):
    a u-line on a fine row takes its flag; one next to a collapsed fine sample is
    evaluated at every fine v and is collapsed where its points' largest coordinate range
    is <= 1e-12 scale (the numpy route's ``np.ptp``: max - min, exact)."""
    out = np.zeros(u_lines.shape[0], np.bool_)
    if not fine_collapsed.any():  # no pole anywhere (most patches): nothing to look up
        return out
    n, nv = u_fine.shape[0], v_fine.shape[0]
    uv = np.empty((nv, 2))
    uv[:, 1] = v_fine
    for r in range(u_lines.shape[0]):
        k = min(max(np.searchsorted(u_fine, u_lines[r]), 0), n - 1)
        if u_fine[k] == u_lines[r]:
            out[r] = fine_collapsed[k]
        elif fine_collapsed[k] or fine_collapsed[max(k - 1, 0)]:
            uv[:, 0] = u_lines[r]
            # order np.int64(0), not the literal 0: patch_points' compiled specialization
            pts = _evaluate(ev[0], ev[1], ev[2], ev[3], ev[4], uv, np.int64(0))[0]
            spread = 0.0
            for c in range(3):
                spread = max(spread, pts[:, c].max() - pts[:, c].min())
            out[r] = spread <= 1e-12 * scale
    return out


@nb.njit(cache=True, nogil=True)
def _with_end_rows(v, offsets, first, last):  # pragma: no cover - compiled
    """The flat rows ``(v, offsets)`` with the first and last row replaced."""
    n_rows = offsets.shape[0] - 1
    middle = v[offsets[1] : offsets[n_rows - 1]]
    out = np.empty(first.shape[0] + middle.shape[0] + last.shape[0])
    out[: first.shape[0]] = first
    out[first.shape[0] : first.shape[0] + middle.shape[0]] = middle
    out[first.shape[0] + middle.shape[0] :] = last
    new = offsets - offsets[1] + first.shape[0]
    new[0] = 0
    new[n_rows] = out.shape[0]
    return out, new


@nb.njit(cache=True, nogil=True, inline="always")
def _place_kernel(grid, ev, radius, corr_u, corr_v, forced, turn, quantum):  # pragma: no cover
    """One-sided placement (:meth:`_RowBuilder.place`): :func:`_graded_sizes`, then
    :func:`_place_sized`. Returns ``(u_lines, v, offsets, collapsed)``: row r is
    ``v[offsets[r]:offsets[r + 1]]``.

    grid : :meth:`_Context.grid`; ev : :meth:`_Context.eval_args`; forced : (the v-sides'
    u-values, side u0's v-values, u1's; empty: none; :func:`_forced_unions`)."""
    (sqrt_e, sqrt_g, roots_uu, roots_vv, du_len, dv_len, u_fine, v_fine) = grid[0]
    (scale, rate, closed_v, closed_u, stretch, slack) = grid[2]
    density_u, h_v = _graded_sizes(
        sqrt_e,
        sqrt_g,
        roots_uu,
        roots_vv,
        radius,
        scale,
        corr_u,
        corr_v,
        du_len,
        dv_len,
        rate,
        closed_v,
        stretch,
    )
    return _place_sized(grid, ev, density_u, h_v, _forced_unions(grid, forced), turn, quantum)


@nb.njit(cache=True, nogil=True, inline="always")
def _place_sized(grid, ev, density_u, h_v, unions, turn, quantum):  # pragma: no cover
    """One-sided placement from the graded sizes (``density_u``: :func:`_row_density` of
    the graded h_u; ``h_v``: the graded h_v; ``unions``: :func:`_forced_unions` of the
    forced values; inlined into :func:`_estimate_loop`, which
    places only, or then estimates: one compiled function, not two that each link the
    placement's kernels): the u-lines (:func:`_constrained` with the v-sides' forced
    values), :func:`_line_collapsed`, :func:`_place_rows`, congruent spans (``turn``:
    :func:`_periodic_kernel`), the u-sides' forced rows (:func:`_forced_row`) and the
    closed seam (:meth:`_RowBuilder._sync_seam`), in that order (:func:`_place_kernel`)."""
    (sqrt_e, sqrt_g, roots_uu, roots_vv, du_len, dv_len, u_fine, v_fine) = grid[0]
    (u_breaks, v_breaks, fine_collapsed) = grid[1]
    (scale, rate, closed_v, closed_u, stretch, slack) = grid[2]
    xs_u, joined_u, xs_0, joined_0, xs_1, joined_1 = unions
    if xs_u.shape[0] == 0:
        u_lines = _equidistribute(u_fine, density_u, u_breaks, 1.0)
    else:  # (_constrained_kernel, the union joined once)
        u_lines = _equidistribute(xs_u, np.interp(xs_u, u_fine, density_u), joined_u, 1.0, slack)
    collapsed = _line_collapsed(u_fine, v_fine, fine_collapsed, u_lines, scale, ev)
    v, offsets = _place_rows(u_fine, v_fine, sqrt_g, h_v, u_lines, collapsed, v_breaks)
    if turn != 0:
        v, offsets = _periodic_kernel(v, offsets, collapsed, v_breaks, quantum, False)
    n_rows = offsets.shape[0] - 1
    first = v[offsets[0] : offsets[1]]
    last = v[offsets[n_rows - 1] : offsets[n_rows]]
    changed = False
    if xs_0.shape[0] and not collapsed[0]:
        first = _forced_row(u_fine, v_fine, sqrt_g, h_v, u_lines[0], xs_0, joined_0, slack)
        changed = True
    if xs_1.shape[0] and not collapsed[n_rows - 1]:
        last = _forced_row(u_fine, v_fine, sqrt_g, h_v, u_lines[n_rows - 1], xs_1, joined_1, slack)
        changed = True
    if closed_u and n_rows > 1:
        # the same curve twice: both get the denser set (see _RowBuilder._sync_seam)
        dense = first if first.shape[0] >= last.shape[0] else last
        first, last = dense, dense
        changed = True
    if changed:
        v, offsets = _with_end_rows(v, offsets, first.copy(), last.copy())
    return u_lines, v, offsets, collapsed


@nb.njit(cache=True, nogil=True)
def _row_params(u_lines, v, offsets):  # pragma: no cover - compiled
    """(n, 2) parameters of the flat rows' points: ``(u_lines[r], v)`` along row r."""
    uv = np.empty((v.shape[0], 2))
    for r in range(u_lines.shape[0]):
        for i in range(offsets[r], offsets[r + 1]):
            uv[i, 0] = u_lines[r]
            uv[i, 1] = v[i]
    return uv


@nb.njit(cache=True, nogil=True)
def _strip_patches(u_breaks, u_lines, strip):  # pragma: no cover - compiled
    """(m,) the u-patch of each strip's pieces (the knot span its lower line starts)."""
    out = np.empty(strip.shape[0], np.int64)
    last = u_breaks.shape[0] - 2
    for f in range(strip.shape[0]):
        out[f] = min(np.searchsorted(u_breaks, u_lines[strip[f]], side="right") - 1, last)
    return out


@nb.njit(cache=True, nogil=True)
def _zip_kernel(u_lines, v, offsets, collapsed, ev, u_breaks, v_breaks):  # pragma: no cover
    """One-sided :meth:`_RowBuilder.zip_rows` of the flat rows in one call."""
    uv = _row_params(u_lines, v, offsets)
    xyz = _evaluate(ev[0], ev[1], ev[2], ev[3], ev[4], uv, np.int64(0))[0]  # (not a literal)
    faces, interval, strip, fan = _zip_all(offsets, v, xyz, collapsed, v_breaks)
    return uv, xyz, faces, _strip_patches(u_breaks, u_lines, strip), interval, strip, fan


@nb.njit(cache=True, nogil=True)
def _predicted_count(offsets):  # pragma: no cover - compiled
    """:func:`predicted_triangles` of the flat rows with these offsets."""
    n_rows = offsets.shape[0] - 1
    if n_rows < 2:
        return 0
    first, last = offsets[1] - offsets[0], offsets[n_rows] - offsets[n_rows - 1]
    return 2 * offsets[n_rows] - first - last - 2 * (n_rows - 1)


@nb.njit(cache=True, nogil=True)
def _quantile(x, q):  # pragma: no cover - compiled
    """``np.quantile(x, q)`` (its default "linear" method, the same operations)."""
    s = np.sort(x)
    virtual = (s.shape[0] - 1) * q
    below = int(math.floor(virtual))
    gamma = virtual - below
    a, b = s[below], s[min(below + 1, s.shape[0] - 1)]
    if gamma >= 0.5:
        return b - (b - a) * (1 - gamma)
    return a + (b - a) * gamma


@nb.njit(cache=True, nogil=True)
def _strip_starts(strip, n_strips):  # pragma: no cover - compiled
    """(n_strips + 1,) where each strip's pieces start in ``strip`` (ascending, as zipped)."""
    starts = np.zeros(n_strips + 1, np.int64)
    for f in range(strip.shape[0]):
        starts[strip[f] + 1] += 1
    for r in range(n_strips):
        starts[r + 1] += starts[r]
    return starts


@nb.njit(cache=True, nogil=True)
def _same_row(v, offsets, r, w, w_offsets, k):  # pragma: no cover - compiled
    """Whether row r of ``(v, offsets)`` holds exactly the values of row k of the other."""
    a0, a1, b0, b1 = offsets[r], offsets[r + 1], w_offsets[k], w_offsets[k + 1]
    if a1 - a0 != b1 - b0:
        return False
    for i in range(a1 - a0):
        if v[a0 + i] != w[b0 + i]:
            return False
    return True


@nb.njit(cache=True, nogil=True)
def _predictions(
    ev, pu, pv, uv, xyz, faces, bary, ratio, u_lines, v, offsets, collapsed, starts, kept
):  # pragma: no cover - compiled
    """``ratio * _estimates`` of every piece (no fans), the pieces of a strip whose two rows
    (u-values, v-points, collapse flags) ``kept`` (the previous round's placement, strip
    starts and predictions) has too taken from there: the zipper makes a strip's pieces
    from its two rows alone, in the same order, and an estimate depends only on its piece
    (estimate._estimates: not on the other pieces, their order or what its caches hold),
    so they are the same numbers."""
    k_lines, k_v, k_offsets, k_collapsed, k_starts, k_pred = kept
    n_strips = starts.shape[0] - 1
    source = np.full(n_strips, -1, np.int64)
    todo = np.ones(faces.shape[0], np.bool_)
    for r in range(n_strips):
        k = np.searchsorted(k_lines, u_lines[r])
        if (
            k + 1 >= k_lines.shape[0]
            or k_lines[k] != u_lines[r]
            or k_lines[k + 1] != u_lines[r + 1]
        ):
            continue
        if collapsed[r] != k_collapsed[k] or collapsed[r + 1] != k_collapsed[k + 1]:
            continue
        if not (
            _same_row(v, offsets, r, k_v, k_offsets, k)
            and _same_row(v, offsets, r + 1, k_v, k_offsets, k + 1)
        ):
            continue
        if starts[r + 1] - starts[r] != k_starts[k + 1] - k_starts[k]:
            continue
        source[r] = k
        todo[starts[r] : starts[r + 1]] = False
    out = np.empty(faces.shape[0])
    pick = np.nonzero(todo)[0]
    if pick.shape[0]:
        est = _estimates(ev[0], ev[1], ev[2], pu[pick], pv[pick], uv, xyz, faces[pick], bary)
        for i in range(pick.shape[0]):
            out[pick[i]] = ratio * est[i]
    for r in range(n_strips):
        k = source[r]
        if k >= 0:
            out[starts[r] : starts[r + 1]] = k_pred[k_starts[k] : k_starts[k + 1]]
    return out


@nb.njit(cache=True, nogil=True)
def _estimate_loop(
    grid, ev, radius, corr_u, corr_v, forced, eps, max_triangles, consts, bary, turn, quantum, work
):  # pragma: no cover - compiled
    """:meth:`_RowBuilder._estimate_rounds` in one call (one-sided, no congruent spans),
    from the first placement on: place (:func:`_place_kernel`), zip (:func:`_zip_kernel`),
    predict (:func:`tessellator.estimate._estimates` times the ratio), calibrate once
    (:func:`_quantile`), raise the corrections (:func:`_row_edges_kernel`,
    :func:`_raise_corrections`; ``corr_u``, ``corr_v`` in place) and place again until the
    loop stops, as the Python route (tests/test_adaptive_loop.py keeps it) does.

    consts : (ESTIMATE_RATIO, CALIBRATION_QUANTILE, CALIBRATION_MARGIN, ESTIMATE_FRACTION,
    ESTIMATE_ROUNDS (-1: the first placement only, :meth:`_RowBuilder.place`; -2: only its
    triangle count, the direction choice), CORRECTION_MARGIN, SPREAD); turn, quantum:
    :func:`_place_kernel`'s; work: (2, 8, nu, nv) scratch for the sizes' stages
    (:func:`_workspace`; another shape: allocated here; not read when placing only).
    Returns ``(over, rounds, radius, placement, zipped)``: ``over`` > 0 is the triangle
    count of a placement over ``max_triangles`` (the loop stopped there), ``placement``
    the last one's ``(u_lines, v, offsets, collapsed)`` and ``zipped`` its
    :func:`_zip_kernel` (what the proof round zips again). Both are None where no caller
    reads them (``zipped``: if ``over`` or placing only; ``placement``: if ``over`` or
    the count only): numba boxes each array it returns (~0.5-0.8 us): a direction
    choice's call on rational53 took ~14 us with all 11 of them, ~10 with none.
    """
    ratio, quantile, calibration_margin, fraction, max_rounds, margin, spread = consts
    u_breaks, v_breaks = grid[1][0], grid[1][1]
    u_fine, v_fine = grid[0][6], grid[0][7]
    rounds = 0
    # the last estimated round without fans: (u_lines, v, offsets, collapsed, strip starts,
    # predictions) (_predictions); empty: none
    none_kept = np.zeros(1, np.int64)
    kept = (u_fine[:0], u_fine[:0], none_kept, np.zeros(0, np.bool_), none_kept, u_fine[:0])
    # estimating, the sizes keep their grading's stages (_grade_levels): a round whose
    # corrections rose at a few samples updates them there (_resize, _regrade), the same
    # bits as sizing and grading the whole grid again (a new radius: all of it again)
    (sqrt_e, sqrt_g, roots_uu, roots_vv, du_len, dv_len) = grid[0][:6]
    (scale, rate, closed_v, closed_u, stretch, slack) = grid[2]
    nu, nv = sqrt_e.shape
    levels = False
    la = lb = work[0]  # (8, nu, nv): levels 0-6, then the changes (_regrade)
    su, sv = np.empty((0, 0)), np.empty((0, 0))
    change = (la[7], none_kept, none_kept, la[7], none_kept, none_kept)
    raised = (none_kept, none_kept)
    density_u = np.empty(0)
    staged = max_rounds >= 0 and _LEVELS_FROM <= nu * nv <= _LEVELS_UP_TO
    unions = _forced_unions(grid, forced)  # the same every round
    while True:
        if staged:
            if su.shape[0] == 0:
                if work.shape[0] < 2 or work.shape[2] != nu or work.shape[3] != nv:
                    work = np.empty((2, 8, nu, nv))
                la, lb = work[0], work[1]
                su, sv = np.empty((nu - 1, nv)), np.empty((nu, nv - 1))
                density_u = np.empty(nu)
                change = (
                    la[7],
                    np.empty(nu, np.int64),
                    np.empty(nu, np.int64),
                    lb[7],
                    np.empty(nu, np.int64),
                    np.empty(nu, np.int64),
                )
            if not _staged_sizes(
                grid, radius, corr_u, corr_v, la, lb, su, sv, change, raised, density_u, levels
            ):
                _staged_sizes(
                    grid, radius, corr_u, corr_v, la, lb, su, sv, change, raised, density_u, False
                )
            levels = True
            h_v = lb[6]
        else:
            density_u, h_v = _graded_sizes(
                sqrt_e, sqrt_g, roots_uu, roots_vv, radius, scale, corr_u, corr_v,
                du_len, dv_len, rate, closed_v, stretch,
            )  # fmt: skip
        u_lines, v, offsets, collapsed = _place_sized(
            grid, ev, density_u, h_v, unions, turn, quantum
        )
        count = _predicted_count(offsets)
        if count > max_triangles or max_rounds < -1:  # (checked before the zipper allocates)
            return (count if count > max_triangles else 0), rounds, radius, None, None
        placement = (u_lines, v, offsets, collapsed)
        if max_rounds < 0:
            return 0, rounds, radius, placement, None
        zipped = _zip_kernel(u_lines, v, offsets, collapsed, ev, u_breaks, v_breaks)
        uv, xyz, faces, pu, pv, strip, fan = zipped
        pieces = faces.shape[0]
        if fan.any():  # fan cells get no estimate
            tri = ~fan
            if not tri.any():
                return 0, rounds, radius, placement, zipped
            pu, pv, faces, strip = pu[tri], pv[tri], faces[tri], strip[tri]
            predicted = ratio * _estimates(ev[0], ev[1], ev[2], pu, pv, uv, xyz, faces, bary)
            kept = (u_lines[:0], v[:0], offsets[:1], collapsed[:0], offsets[:1], predicted[:0])
        else:
            # a strip whose two rows the last round placed alike has the same triangles
            # (the zipper sees only them): their predictions are taken, not estimated
            starts = _strip_starts(strip, offsets.shape[0] - 2)
            predicted = _predictions(
                ev,
                pu,
                pv,
                uv,
                xyz,
                faces,
                bary,
                ratio,
                u_lines,
                v,
                offsets,
                collapsed,
                starts,
                kept,
            )
            kept = (u_lines, v, offsets, collapsed, starts, predicted)
        if rounds == 0:
            rounds = 1
            sag = _quantile(predicted / eps, quantile)
            if sag > 1.0:  # else (finer than needed) keep the size field, as _calibrate
                radius /= math.sqrt(sag) * calibration_margin
                levels = False  # a new radius: every size changes
                continue
        bad = predicted > eps
        if bad.sum() <= fraction * pieces or rounds > max_rounds:
            return 0, rounds, radius, placement, zipped
        rounds += 1
        faces, strip, predicted = faces[bad], strip[bad], predicted[bad]
        along = _row_edges_kernel(u_lines, uv, xyz, faces, strip)[0]
        factor = np.minimum(np.sqrt(predicted / eps), 1e3) * margin
        raised = _raise_corrections(
            corr_u, corr_v, u_fine, v_fine, u_lines, uv, faces, strip, along, factor, spread
        )


_WORK: dict[tuple[int, int], list[np.ndarray]] = {}  # idle _workspace arrays by grid shape
_WORK_BYTES = 64 << 20  # idle ones kept at most (a grid's: 2 x 8 x its samples x 8 bytes)


def _workspace(shape: tuple[int, int]) -> np.ndarray:
    """(2, 8, nu, nv) scratch for :func:`_estimate_loop` on a fine grid of this shape: an
    idle one (:func:`_release`) or a new one. Fresh memory of that size costs more page
    faults than the loop's work (1.2 ms against 0.04 to fill it again, measured on
    257 x 65); each thread takes its own (``list.pop`` is atomic)."""
    try:
        return _WORK.get(shape, []).pop()
    except IndexError:
        return np.empty((2, 8) + tuple(shape))


def _release(work: np.ndarray) -> None:
    """Keep ``work`` (from :func:`_workspace`) for the next loop on its grid shape."""
    # (mostly the pool is empty here: its one array is this one, popped for the loop)
    kept = list(_WORK.values())
    if any(kept) and sum(a.nbytes for arrays in kept for a in arrays) > _WORK_BYTES:
        _WORK.clear()
    _WORK.setdefault(work.shape[2:], []).append(work)


class _RowBuilder:
    """Rows (u-lines with their v-points) of one surface; places, zips and proves them.

    Target 3-D edge lengths come from the placement metric (strip height
    ``1.5 R`` and row spacing ``sqrt(3) R`` in H), are kept within
    ``MAX_STRETCH`` of each other (no slivers), graded so neighbouring sizes
    differ by at most ``GRADATION`` times their distance (no abrupt jumps, e.g.
    rings shrinking smoothly into a pole), and divided by correction factors
    that failed proofs raise locally.
    """

    #: _place_kernel's forced values of a builder without any (the kernels only read them)
    _NO_FORCED = (np.empty(0), np.empty(0), np.empty(0))

    def __init__(
        self,
        ctx: _Context,
        eps: float,
        fill: float,
        forced: dict[str, np.ndarray] | None = None,
        two_sided: bool = False,
        pinned: bool = False,
        threads: int | None = None,
        offset: float | None = None,
        geodesic: float | None = None,
        grow: bool | str = False,
        twist: bool = False,
        stagger: bool = True,
    ):
        self.ctx = ctx
        # two-sided vertex offset as a fraction of eps sigma (None: two_sided.OFFSET) and
        # the share of eps for parameter lines' in-plane bulge (None: two_sided.GEODESIC)
        self.offset = (_two_sided.OFFSET if offset is None else offset) if two_sided else 0.0
        self.geodesic = _two_sided.GEODESIC if geodesic is None else geodesic
        # two-sided: the calibration may also enlarge sizes ("sag": by the chords' own sag)
        self.grow = grow if two_sided else False
        self.twist = twist and two_sided  # two-sided: rows limited by the diagonals' twist
        self.stagger = stagger and two_sided and _two_sided.STAGGER  # staggered rows
        self.threads = threads  # numba threads of the proof kernel (None: numba's setting)
        self.two_sided = two_sided
        self.pinned = pinned  # two-sided: boundary vertices stay on the surface
        self.forced = {k: np.asarray(v, float) for k, v in (forced or {}).items() if len(v)}
        self.s = ctx.s
        self.patches = ctx.patches
        self.u_breaks, self.v_breaks = ctx.u_breaks, ctx.v_breaks
        self.eps = eps
        self.fill = fill
        self.radius = math.sqrt(2.0 * eps * fill)
        # both in one allocation (np.empty and fill: less than np.ones; three builders a
        # build); h_uu and h_vv have the grid's shape, so each is a C-contiguous view
        corr = np.empty((2, *ctx.h_uu.shape))
        corr.fill(1.0)
        self.corr_u, self.corr_v = corr[0], corr[1]
        # one-sided, nothing forced: congruent v-spans share proofs (see _congruent_keys)
        self.turn = 0 if two_sided or self.forced else ctx.quarter_turn()
        self._congruent: tuple | None = None  # (keys, bounds, hashes) proven this build
        self._pending: tuple | None = None
        # _place_kernel's forced values: (v-sides' u-values, side u0's v-values, u1's)
        f = self.forced
        if not f:  # one shared triple of empty arrays
            self._forced_arrays = self._NO_FORCED
        else:  # (one side's values as they are: the kernels only read them)
            none = self._NO_FORCED[0]
            sides = [f[k] for k in ("v0", "v1") if k in f]
            v_sides = np.concatenate(sides) if len(sides) > 1 else sides[0] if sides else none
            self._forced_arrays = (
                np.ascontiguousarray(v_sides, np.float64),
                np.ascontiguousarray(f.get("u0", none), np.float64),
                np.ascontiguousarray(f.get("u1", none), np.float64),
            )

    def _sizes(self) -> tuple[np.ndarray, np.ndarray]:
        c = self.ctx
        sigma = c.sigma if self.two_sided else _NO_SIGMA
        h_u, h_v = _size_field(
            c.sqrt_e,
            c.sqrt_g,
            *c.grid()[0][2:4],
            self.radius,
            c.scale,
            self.corr_u,
            self.corr_v,
            sigma,
            self.offset,
            MAX_STRETCH,
        )
        if self.two_sided:  # two-sided only: one-sided sizes unchanged
            h_u, h_v = two_sided.limit_by_geodesic_curvature(h_u, h_v, c, self.eps, self.geodesic)
        h_u, h_v = _grade(h_u, h_v, c.du_len, c.dv_len, GRADATION, c.closed_v)
        return h_u, h_v

    def place(self) -> tuple[np.ndarray, list[np.ndarray], np.ndarray]:
        """u-lines, their rows of v-points and collapse flags from the current size field."""
        c = self.ctx
        if not self.two_sided:
            # one-sided: the same placement as the route below in one compiled call
            # (tests/test_adaptive_fast.py keeps that route for one-sided builders)
            u_lines, v, offsets, collapsed = self._loop(2**62, place_only=True)[3]
            return u_lines, _split_rows(v, offsets), collapsed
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
        if self.twist:  # two-sided only: one-sided rows unchanged
            density_v = two_sided.limit_by_twist(
                density_v, u_lines, k, t, c, self.eps, self.geodesic
            )
        rows = [
            self.v_breaks.copy() if col else _equidistribute(c.v_fine, dens, self.v_breaks, 1.0)
            for col, dens in zip(collapsed, density_v, strict=True)
        ]
        if self.stagger:  # two-sided only: one-sided rows unchanged
            two_sided.stagger_rows(rows, self.v_breaks, collapsed)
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
        v, offsets = _join_rows(rows)
        u_lines = np.ascontiguousarray(u_lines, np.float64)
        collapsed = np.ascontiguousarray(collapsed, np.bool_)
        ev = self.ctx.eval_args()
        if not self.two_sided:  # one compiled call: the same operations as below
            return _zip_kernel(u_lines, v, offsets, collapsed, ev, self.u_breaks, self.v_breaks)
        uv = _row_params(u_lines, v, offsets)
        xyz = self._offset(uv, _evaluate(*ev, uv, 0)[0], offsets, collapsed)
        faces, interval, strip, fan = _zip_all(offsets, v, xyz, collapsed, self.v_breaks)
        return uv, xyz, faces, _strip_patches(self.u_breaks, u_lines, strip), interval, strip, fan

    def _offset(self, uv, xyz, offsets, collapsed) -> np.ndarray:
        """Vertices moved by ``OFFSET eps sigma`` along the exact normal (:mod:`two_sided`)."""
        c, s = self.ctx, self.s
        sigma = two_sided.interpolate(c.sigma, c.u_fine, c.v_fine, uv)
        (u0, u1), (v0, v1) = s.domain_u, s.domain_v
        keep = np.isin(uv[:, 0], c.creases_u) | np.isin(uv[:, 1], c.creases_v)
        if self.pinned:
            keep |= (uv[:, 0] == u0) | (uv[:, 0] == u1) | (uv[:, 1] == v0) | (uv[:, 1] == v1)
        delta = np.where(keep, 0.0, self.offset * self.eps * sigma)
        n = patch_normals(self.patches, uv, s.domain_u, s.domain_v)
        for r in np.nonzero(collapsed)[0]:  # every copy of a pole: one normal, one offset
            n[offsets[r] : offsets[r + 1]] = n[offsets[r]]
            delta[offsets[r] : offsets[r + 1]] = delta[offsets[r]]
        if two_sided.SAG_CAP:  # offsets within the placed rows' local sag
            two_sided.cap_offsets_by_local_sag(xyz, n, delta, offsets, c.scale)
        two_sided.share_at_poles(xyz, n, delta, offsets, c.scale)  # rows running into a pole
        # copies across a closed seam take the first copy's normal and offset: identical
        # positions even where the seam is a crease (the normal differs on its two sides)
        if c.closed_v:
            first, last = offsets[:-1], offsets[1:] - 1
            n[last], delta[last] = n[first], delta[first]
        if (
            c.closed_u
            and len(offsets) > 2
            and np.array_equal(uv[offsets[-2] :, 1], uv[: offsets[1], 1])
        ):
            n[offsets[-2] :], delta[offsets[-2] :] = n[: offsets[1]], delta[: offsets[1]]
        self._delta = np.abs(delta)
        # within the tangent plane too: the rows' in-plane bulge centred (two_sided.py)
        shift = two_sided.in_plane_shift(self, uv, xyz, n, offsets, collapsed)
        return xyz + delta[:, None] * n + shift

    def prove(self, params, xyz, faces, u_patch, v_patch, strip, fan, u_lines, collapsed):
        has_fan = np.count_nonzero(fan) > 0  # (fan.any() through its wrapper: ~0.6 us more)
        if has_fan:
            tri = ~fan
            u_tri, v_tri, f_tri = u_patch[tri], v_patch[tri], faces[tri]
        else:  # most surfaces: no fan piece, no masks
            u_tri, v_tri, f_tri = u_patch, v_patch, faces
        got = triangle_bounds(
            self.patches,
            u_tri,
            v_tri,
            params[f_tri],
            xyz[f_tri],
            bubble=self.two_sided,
            split_above=self.eps,
            estimate_above=ESTIMATE_ABOVE,
            threads=self.threads,
        )
        if not has_fan:
            return got
        bounds = np.empty(len(faces))
        bounds[tri] = got
        f, s = faces[fan], strip[fan]
        # fan face: (pole, j, j+1) if the pole row is below, else (j, pole, j+1)
        pole_low = collapsed[s]
        pole_idx = np.where(pole_low, f[:, 0], f[:, 1])
        rim0 = np.where(pole_low, f[:, 1], f[:, 0])
        rim1 = f[:, 2]
        cells = np.stack(
            [
                np.stack([u_lines[s], u_lines[s + 1]], 1),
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
            # the reparametrised, split fan proof for two-sided rows only: one-sided
            # refinement ends with more triangles on it although every fan bound is
            # tighter (the 20 study rows at eps 0.05 ... 0.002: 47,816 against 47,120
            # with the bilinear map; sphere 0.01 +7 %, hourglass 0.002 +10 %), while
            # two-sided pole fans need it (hourglass 0.05: 288 -> 192 triangles)
            reparam=self.two_sided,
            split_above=self.eps if self.two_sided else np.inf,
        )
        return bounds

    def _round(self, u_lines, rows, collapsed, max_triangles, cache, zipped=None):
        """Zip the rows (unless ``zipped`` is their :meth:`zip_rows` already) and prove
        every piece that is not in ``cache`` (keys, bounds)."""
        count = predicted_triangles(rows)
        if count > max_triangles:  # checked before the zipper allocates anything
            raise OverBudget(count)
        if zipped is None:
            zipped = self.zip_rows(u_lines, rows, collapsed)
        params, xyz, faces, pu, pv, strip, fan = zipped
        keys, hashes = _piece_keys(params, xyz, faces, fan)
        if not self.turn and (cache is None or not len(cache[0])):
            # nothing known, nothing shared: every piece proven, no index arrays
            bounds = self.prove(params, xyz, faces, pu, pv, strip, fan, u_lines, collapsed)
            return params, xyz, faces, strip, bounds, (keys, bounds, pu, pv, hashes)
        bounds = np.empty(len(faces))
        known = np.zeros(len(faces), dtype=bool)
        if cache is not None and len(cache[0]):  # unchanged pieces keep their proof
            known, index = _lookup(cache[0], cache[4], keys, hashes)
            bounds[known] = cache[1][index[known]]
        todo = np.nonzero(~known)[0]
        if self.turn and todo.size:
            todo = self._share_congruent(params, xyz, faces, pu, pv, fan, todo, bounds)
        bounds[todo] = self.prove(
            params, xyz, faces[todo], pu[todo], pv[todo], strip[todo], fan[todo], u_lines, collapsed
        )
        if self.turn and self._pending is not None:
            members, reps, first, ckeys, chashes = self._pending
            bounds[members] = bounds[reps]
            self._congruent = _append_congruent(
                self._congruent, ckeys[first], bounds[members[first]], chashes[first]
            )
            self._pending = None
        return params, xyz, faces, strip, bounds, (keys, bounds, pu, pv, hashes)

    def _share_congruent(self, params, xyz, faces, pu, pv, fan, todo, bounds) -> np.ndarray:
        """Of the pieces ``todo``, those congruent (:func:`_congruent_keys`) to a piece
        proven earlier in this build take its bound; of the rest, one per congruence class
        is returned to be proven (the others copy its bound after the proof, see _round)."""
        ckeys, chashes = _congruent_keys(
            params, xyz, faces[todo], fan[todo], pu[todo], pv[todo], self.v_breaks, self.turn
        )
        if self._congruent is not None:
            hit, where = _lookup(self._congruent[0], self._congruent[2], ckeys, chashes)
            bounds[todo[hit]] = self._congruent[1][where[hit]]
            todo, ckeys, chashes = todo[~hit], ckeys[~hit], chashes[~hit]
        first_of = _first_of_each(ckeys, chashes)
        first = first_of == np.arange(len(todo))
        self._pending = (todo, todo[first_of], first, ckeys, chashes)
        return todo[first]

    def build(self, max_triangles: int, start: tuple | None = None, cache=None) -> RowMesh:
        """Place, zip and prove until every piece is proven.

        The first rounds place all rows again from the corrected size field (the
        bulk of the corrections); once few pieces fail (:data:`LOCAL_FRACTION`) or
        after :data:`GLOBAL_ROUNDS`, the rows are kept and each failing piece gets
        a point inserted locally (the midpoint of its row edge) or its strip split
        (a new row in the middle): only the strips around an insertion are zipped
        and proven again.

        ``start`` (u_lines, rows, collapsed) skips the placement and refines those
        rows locally from the first round; ``cache`` (keys, bounds, ...) lists pieces
        whose proofs still hold (an incremental update after a correction).
        """
        rounds = 0
        local = start is not None
        global_until = GLOBAL_ROUNDS
        local_fraction = LOCAL_FRACTION
        local_count = 0
        calibrate = CALIBRATE and not local
        zipped = None  # the first round's placement zipped already (by the estimate rounds)
        if calibrate and self._estimated():
            rounds, (u_lines, rows, collapsed), zipped = self._estimate_rounds(max_triangles)
            calibrate = False
            global_until = rounds + PROVEN_GLOBAL_ROUNDS
            local_fraction, local_count = PROVEN_LOCAL_FRACTION, PROVEN_LOCAL_COUNT
        else:
            u_lines, rows, collapsed = self.place() if start is None else start
        if calibrate:
            rescaled, sample = self._calibrate(u_lines, rows, collapsed, max_triangles)
            if rescaled:
                # the first placement only served to measure the size field's error
                rounds, calibrate = 1, False
                u_lines, rows, collapsed = self.place()
            elif sample is not None:
                # the same placement is zipped again below: its sampled pieces keep
                # their proofs (same corners, same surface: the same bounds)
                cache = sample
        while True:
            params, xyz, faces, strip, bounds, cache = self._round(
                u_lines, rows, collapsed, max_triangles, cache, zipped
            )
            zipped = None
            # all proven: the largest bound is <= eps (one reduction, no mask); a NaN
            # maximum takes the masks (NaN fails no test against eps, as before)
            top = bounds.max() if len(bounds) else -np.inf
            bad = None if top <= self.eps else bounds > self.eps
            failed = 0 if bad is None else np.count_nonzero(bad)  # (bad.sum(), once)
            if not failed or rounds >= MAX_ROUNDS:
                return RowMesh(
                    params,
                    faces,
                    bounds,
                    len(rows),
                    rounds,
                    self.fill,
                    xyz,
                    (u_lines, rows, collapsed),
                    cache,
                    self.offset,
                )
            rounds += 1
            along, row_of_edge, edge_v = _row_edges(u_lines, params, xyz, faces[bad], strip[bad])
            local = (
                local
                or rounds > global_until
                or failed <= local_fraction * len(faces)
                or failed <= local_count
            )
            if local:
                u_lines, rows, collapsed = self._insert(
                    u_lines, rows, collapsed, along, strip[bad], row_of_edge, edge_v
                )
            else:
                self._correct(u_lines, params, faces[bad], strip[bad], bounds[bad], along)
                u_lines, rows, collapsed = self.place()

    def _estimated(self) -> bool:
        """Whether the global rounds are steered by estimates (:meth:`_estimate_rounds`):
        one-sided surfaces without congruent v-spans (those share most proofs anyway)."""
        return ESTIMATE_ROUNDS > 0 and not self.two_sided and not self.turn

    def _estimate_rounds(self, max_triangles: int):
        """Calibration and global rounds steered by estimates, from the first placement;
        returns ``(rounds, placement, zipped)`` (``zipped``: :meth:`zip_rows` of it).

        Every round zips the whole placement and *predicts* each triangle's bound:
        :data:`ESTIMATE_RATIO` times its estimate
        (:func:`tessellator.estimate.triangle_estimates`, ~0.4 us against 3-6 us for a
        proof). The first placement rescales the size field by the median predicted
        to intended sag (as :meth:`_calibrate` does by proofs: only when that is above
        1); then every round raises the density where the prediction exceeds eps
        (:meth:`_correct`, as the proof rounds do) and places all rows again, until at
        most :data:`ESTIMATE_FRACTION` is predicted to fail or after
        :data:`ESTIMATE_ROUNDS`. Fan cells (poles) get no estimate (the proof rounds
        refine them). All in one compiled call (:func:`_estimate_loop`; the Python
        route it replaced is tests/test_adaptive_loop.py's reference); raises
        :class:`OverBudget` when a placement exceeds ``max_triangles``.

        Nothing here is a bound: the caller proves the returned placement piece by
        piece (:meth:`_round`) and refines what fails as without estimates.
        """
        over, rounds, self.radius, placement, zipped = self._loop(max_triangles)
        if over:
            raise OverBudget(over)
        u_lines, v, offsets, collapsed = placement
        return rounds, (u_lines, _split_rows(v, offsets), collapsed), zipped

    def _loop(
        self, max_triangles: int, place_only: bool = False, count_only: bool = False
    ) -> tuple:
        """:func:`_estimate_loop` on this builder's state: ``(over, rounds, radius,
        placement, zipped)`` (``place_only``: its first placement alone, congruent spans
        included; the estimate rounds have none). Placing only with ``max_triangles =
        -1``, the first value returned (``over``) is the placement's
        :func:`predicted_triangles` (any count is over -1); ``count_only`` (placing only)
        returns no placement, only that count."""
        place_only = place_only or count_only
        work = _NO_WORK if place_only else _workspace(self.ctx.sqrt_e.shape)
        out = _estimate_loop(
            self.ctx.grid(),
            self.ctx.eval_args(),
            self.radius,
            self.corr_u,
            self.corr_v,
            self._forced_arrays,
            float(self.eps),
            int(min(max_triangles, 2**62)),
            (
                ESTIMATE_RATIO,
                CALIBRATION_QUANTILE,
                CALIBRATION_MARGIN,
                ESTIMATE_FRACTION,
                (-2 if count_only else -1) if place_only else ESTIMATE_ROUNDS,
                CORRECTION_MARGIN,
                SPREAD,
            ),
            SAMPLE_BARY,
            int(self.turn) if place_only else 0,
            # congruent spans: offsets from a break are rounded to multiples of this (read
            # only with a turn)
            float(np.spacing(self.v_breaks[-1])) if place_only and self.turn else 0.0,
            work,
        )
        if not place_only:
            _release(work)
        return out

    def _calibrate(self, u_lines, rows, collapsed, max_triangles: int) -> tuple[bool, tuple | None]:
        """Rescale the size field once by the first placement's error.

        The metric's sag estimate is off by a shape-dependent factor: the whole size
        field is rescaled by the median ratio of proven to intended sag. The median
        comes from an evenly strided sample of :data:`CALIBRATION_SAMPLE` triangles
        (the rest of that placement is not proven).

        Returns ``(rescaled, sample)``: whether the size field changed, and the sample's
        proofs as a cache ``(keys, bounds, patch_u, patch_v, hashes)`` (None if nothing
        was proven): when the field is unchanged the same placement is zipped again
        and those pieces keep their proofs.
        """
        if predicted_triangles(rows) > max_triangles:
            raise OverBudget(predicted_triangles(rows))
        params, xyz, faces, pu, pv, strip, fan = self.zip_rows(u_lines, rows, collapsed)
        pick = np.nonzero(~fan)[0]
        if pick.size == 0:
            return False, None
        pick = pick[np.linspace(0, pick.size - 1, min(pick.size, CALIBRATION_SAMPLE)).astype(int)]
        bounds = self.prove(
            params, xyz, faces[pick], pu[pick], pv[pick], strip[pick], fan[pick], u_lines, collapsed
        )
        if self.grow == "sag":  # two-sided: the chords' own sag against the planned one
            ratio = _two_sided.calibration_ratio(
                self, params, faces[pick], pu[pick], pv[pick], CALIBRATION_QUANTILE
            )
        else:
            d = self._delta[faces[pick]].mean(axis=1) if self.two_sided else 0.0
            ratio = float(np.quantile((bounds + d) / (self.eps + d), CALIBRATION_QUANTILE))
        if ratio <= 1.0:
            if not (self.grow and ratio * CALIBRATION_MARGIN < _two_sided.GROW_BELOW):
                keys, hashes = _piece_keys(params, xyz, faces[pick], fan[pick])
                return False, (keys, bounds, pu[pick], pv[pick], hashes)
            self.radius /= math.sqrt(ratio * CALIBRATION_MARGIN)
            return True, None
        self.radius /= math.sqrt(ratio) * CALIBRATION_MARGIN
        return True, None

    def _insert(self, u_lines, rows, collapsed, along, strip, row_of_edge, edge_v):
        """Local refinement: row-edge midpoints into their rows, new rows splitting strips."""
        rows = list(rows)
        mid = 0.5 * (edge_v[:, 0] + edge_v[:, 1])
        for r in np.unique(row_of_edge[along]):
            if not collapsed[r]:
                rows[r] = np.union1d(rows[r], mid[along & (row_of_edge == r)])
        if self.turn:  # congruent spans stay congruent (the union of their points)
            rows = _periodic_rows(rows, collapsed, self.v_breaks, union=True)
        if self.ctx.closed_u and len(rows) > 1:  # the seam's two copies stay identical
            both = np.union1d(rows[0], rows[-1])
            rows[0], rows[-1] = both, both.copy()
        split = np.unique(strip[~along])
        if split.size:
            lines = list(u_lines)
            flags = list(collapsed)
            for k in split[::-1]:  # from the top: lower indices stay valid
                a, b = rows[k], rows[k + 1]
                if collapsed[k] or collapsed[k + 1]:
                    new = b if collapsed[k] else a
                else:
                    new = a if len(a) >= len(b) else b
                lines.insert(k + 1, 0.5 * (u_lines[k] + u_lines[k + 1]))
                rows.insert(k + 1, new.copy())
                flags.insert(k + 1, False)
            u_lines, collapsed = np.array(lines), np.array(flags)
        return u_lines, rows, collapsed

    def _correct(self, u_lines, params, faces, strip, bounds, along) -> None:
        """Raise the local density where proofs failed: along the row edge or across the strip."""
        c = self.ctx
        # the sag of a piece shrinks as h^2; a two-sided piece's bound is about its
        # sag minus its vertices' offset d, so h must shrink by sqrt((b + d) / (eps + d))
        d = self._delta[faces].mean(axis=1) if self.two_sided else 0.0
        factor = np.minimum(np.sqrt((bounds + d) / (self.eps + d)), 1e3) * CORRECTION_MARGIN
        _raise_corrections(
            self.corr_u,
            self.corr_v,
            c.u_fine,
            c.v_fine,
            np.ascontiguousarray(u_lines, np.float64),
            params,
            np.ascontiguousarray(faces, np.int64),
            np.ascontiguousarray(strip, np.int64),
            along,
            factor,
            SPREAD,
        )


@nb.njit(cache=True, nogil=True)
def _raise_regions(fu, fv, along, iu0, iu1, iv0, iv1, factor):  # pragma: no cover - compiled
    for k in range(along.shape[0]):
        target = fv if along[k] else fu
        for i in range(iu0[k], min(iu1[k], target.shape[0])):
            for j in range(iv0[k], min(iv1[k], target.shape[1])):
                target[i, j] = max(target[i, j], factor[k])


@nb.njit(cache=True, nogil=True)
def _raise_corrections(
    corr_u, corr_v, u_fine, v_fine, u_lines, params, faces, strip, along, factor, spread
):  # pragma: no cover - compiled
    """:meth:`_RowBuilder._correct`'s regions in one call: piece k covers the fine samples
    from its strip's lines and its corners' v-range widened by ``spread`` samples; each
    sample's factor is the largest of the pieces covering it (1 elsewhere), and
    ``corr_v`` (row edge the long side: ``along``) or ``corr_u`` is multiplied by it.
    Returns ``(lo, hi)`` (nu,): the columns ``lo[i] <= j < hi[i]`` of each fine row i hold
    every sample raised (``lo >= hi``: none; :func:`_resize` takes them)."""
    m = faces.shape[0]
    iu0 = np.empty(m, np.int64)
    iu1 = np.empty(m, np.int64)
    iv0 = np.empty(m, np.int64)
    iv1 = np.empty(m, np.int64)
    for k in range(m):
        lo = min(params[faces[k, 0], 1], params[faces[k, 1], 1], params[faces[k, 2], 1])
        hi = max(params[faces[k, 0], 1], params[faces[k, 1], 1], params[faces[k, 2], 1])
        iu0[k] = max(np.searchsorted(u_fine, u_lines[strip[k]]) - spread, 0)
        iu1[k] = np.searchsorted(u_fine, u_lines[strip[k] + 1]) + spread
        iv0[k] = max(np.searchsorted(v_fine, lo) - spread, 0)
        iv1[k] = np.searchsorted(v_fine, hi) + spread
    nu, nv = corr_u.shape
    lo = np.full(nu, nv, np.int64)
    hi = np.zeros(nu, np.int64)
    for k in range(m):
        if iv0[k] < min(iv1[k], nv):
            for i in range(iu0[k], min(iu1[k], nu)):
                lo[i] = min(lo[i], iv0[k])
                hi[i] = max(hi[i], min(iv1[k], nv))
    fu = np.ones(corr_u.shape)
    fv = np.ones(corr_v.shape)
    _raise_regions(fu, fv, along, iu0, iu1, iv0, iv1, factor)
    for i in range(nu):  # elsewhere the factors are 1 (x * 1 is x)
        for j in range(lo[i], hi[i]):
            corr_u[i, j] *= fu[i, j]
            corr_v[i, j] *= fv[i, j]
    return lo, hi


def _row_edges(u_lines, params, xyz, faces, strip):
    """Per piece: is its row edge its long side (``along``), that edge's row and its v-ends.

    The two corners of a piece that lie on the same row form its row edge; the
    third is the apex on the other row. ``along`` is True where the row edge is
    at least 1.15 times the apex height (refine along the row), False where the
    strip is too high (split the strip). Returns ``(along (f,) bool, row (f,) int,
    edge_v (f, 2) float)`` (:func:`_row_edges_kernel`, one pass over the pieces).
    """
    return _row_edges_kernel(
        np.ascontiguousarray(u_lines, np.float64),
        params,
        xyz,
        np.ascontiguousarray(faces, np.int64),
        np.ascontiguousarray(strip, np.int64),
    )


@nb.njit(cache=True, nogil=True)
def _row_edges_kernel(u_lines, params, xyz, faces, strip):  # pragma: no cover - compiled
    """:func:`_row_edges` per piece: the corners on the strip's lower row (u equal to
    ``u_lines[strip]``) form the row edge if there are two of them, else the two on the
    upper row do (every piece has corners on both rows); the apex is the third corner
    and its height over the row edge's segment (the projection clamped to it)."""
    m = faces.shape[0]
    along = np.empty(m, np.bool_)
    row = np.empty(m, np.int64)
    edge_v = np.empty((m, 2))
    for f in range(m):
        low = u_lines[strip[f]]
        count = 0
        for c in range(3):
            if params[faces[f, c], 0] == low:
                count += 1
        low_edge = count == 2
        ia = ib = apex = -1
        for c in range(3):
            on_edge = (params[faces[f, c], 0] == low) == low_edge
            if on_edge and ia < 0:
                ia = faces[f, c]
            elif on_edge:
                ib = faces[f, c]
            else:
                apex = faces[f, c]
        ab0 = xyz[ib, 0] - xyz[ia, 0]
        ab1 = xyz[ib, 1] - xyz[ia, 1]
        ab2 = xyz[ib, 2] - xyz[ia, 2]
        d0 = xyz[apex, 0] - xyz[ia, 0]
        d1 = xyz[apex, 1] - xyz[ia, 1]
        d2 = xyz[apex, 2] - xyz[ia, 2]
        length2 = ab0 * ab0 + ab1 * ab1 + ab2 * ab2
        t = min(1.0, max(0.0, (d0 * ab0 + d1 * ab1 + d2 * ab2) / max(length2, 1e-300)))
        h0 = xyz[apex, 0] - (xyz[ia, 0] + t * ab0)
        h1 = xyz[apex, 1] - (xyz[ia, 1] + t * ab1)
        h2 = xyz[apex, 2] - (xyz[ia, 2] + t * ab2)
        height = math.sqrt(h0 * h0 + h1 * h1 + h2 * h2)
        along[f] = math.sqrt(length2) >= 1.15 * height
        row[f] = strip[f] if low_edge else strip[f] + 1
        edge_v[f, 0] = params[ia, 1]
        edge_v[f, 1] = params[ib, 1]
    return along, row, edge_v


@nb.njit(cache=True, nogil=True)
def _piece_keys(params, xyz, faces, fan):  # pragma: no cover - compiled
    """Exact identity of each piece's proof inputs (corner parameters, corner positions,
    kind): ``(keys (m, 16) float, hashes (m,) uint64)``; with the surface over it
    unchanged, equal keys mean equal proofs. The hash only finds candidates
    (:func:`_lookup` compares the keys themselves)."""
    m = faces.shape[0]
    keys = np.empty((m, 16))
    for t in range(m):
        for c in range(3):
            i = faces[t, c]
            keys[t, 2 * c] = params[i, 0]
            keys[t, 2 * c + 1] = params[i, 1]
            for d in range(3):
                keys[t, 6 + 3 * c + d] = xyz[i, d]
        keys[t, 15] = 1.0 if fan[t] else 0.0
    return keys, _hash_rows(keys)


@nb.njit(cache=True, nogil=True)
def _hash_rows(keys):  # pragma: no cover - compiled
    """(m,) uint64 hash of each row's bits (FNV-1a with a shift mix)."""
    bits = keys.view(np.uint64)
    hashes = np.empty(keys.shape[0], np.uint64)
    for t in range(keys.shape[0]):
        h = np.uint64(1469598103934665603)
        for k in range(keys.shape[1]):
            h = (h ^ bits[t, k]) * np.uint64(1099511628211)
            h ^= h >> np.uint64(29)
        hashes[t] = h
    return hashes


@nb.njit(cache=True, nogil=True, inline="always")
def _find(slots, mask, table_keys, table_hashes, key, h):  # pragma: no cover - compiled
    """``(row, slot)``: the table row with this key and hash (-1 if none) and the slot
    where the probe stopped (linear probing from ``h & mask``)."""
    slot = h & mask
    while slots[slot] >= 0:
        c = slots[slot]
        if table_hashes[c] == h:
            same = True
            for k in range(key.shape[0]):
                if table_keys[c, k] != key[k]:
                    same = False
                    break
            if same:
                return c, slot
        slot = (slot + np.uint64(1)) & mask
    return -1, slot


@nb.njit(cache=True, nogil=True, inline="always")
def _empty_table(n):  # pragma: no cover - compiled
    size = 1
    while size < 2 * n + 1:
        size *= 2
    return np.full(size, -1, np.int64), np.uint64(size - 1)


@nb.njit(cache=True, nogil=True)
def _lookup(cache_keys, cache_hashes, keys, hashes):  # pragma: no cover - compiled
    """``(known (m,) bool, index (m,) into the cache)``: which pieces have a cached proof.

    An open-addressing table of the cache's hashes (linear probing); a query is known
    only where some cached entry has the same hash *and* the same key values.
    """
    slots, mask = _empty_table(cache_hashes.shape[0])
    for c in range(cache_hashes.shape[0]):
        h = cache_hashes[c] & mask
        while slots[h] >= 0:
            h = (h + np.uint64(1)) & mask
        slots[h] = c
    m = hashes.shape[0]
    known = np.zeros(m, np.bool_)
    index = np.zeros(m, np.int64)
    for t in range(m):
        c, _ = _find(slots, mask, cache_keys, cache_hashes, keys[t], hashes[t])
        if c >= 0:
            known[t] = True
            index[t] = c
    return known, index


def quarter_turn(patches: BezierPatches, v_breaks: np.ndarray) -> int:
    """+1 (-1) if each of the four v-spans' control nets is exactly the previous one's
    turned by +90 (-90) degrees about the z axis (a NURBS surface of revolution about z
    with the four-arc circle), 0 otherwise (or when the v-breaks are not ``k * step``,
    k = 0..4, which :func:`_congruent_keys` needs for its exact shifts).

    A quarter turn ``(x, y, z, w) -> (-y, x, z, w)`` is exact in floating point, so the
    comparison is exact too.
    """
    nets = patches.nets
    step = v_breaks[1] if len(v_breaks) == 5 else 0.0
    if nets.shape[1] != 4 or not np.array_equal(v_breaks, np.arange(5) * step) or step <= 0:
        return 0
    for turn in (1, -1):
        turned = nets[:, 0]
        for k in range(1, 4):
            x, y = turned[..., 0], turned[..., 1]
            turned = np.stack([-turn * y, turn * x, turned[..., 2], turned[..., 3]], -1)
            if not np.array_equal(nets[:, k], turned):
                break
        else:
            return turn
    return 0


def _periodic_rows(
    rows: list[np.ndarray], collapsed: np.ndarray, v_breaks: np.ndarray, union: bool
) -> list[np.ndarray]:
    """Every row (but collapsed ones) with every span holding the same offsets from its
    first break: those of the span with the most points (``union``: the union of the
    spans' offsets), snapped to multiples of the ulp of the last break (so that ``break +
    offset`` and ``point - break`` are exact) and merged where closer than 1e-9 of a span
    (congruent points of a symmetric surface differ by rounding only). A row for which
    that would not be exact stays as it is (:func:`_periodic_kernel`)."""
    sizes = np.array([len(r) for r in rows], np.int64)
    offsets = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
    v, out_offsets = _periodic_kernel(
        np.concatenate(rows),
        offsets,
        np.asarray(collapsed, np.bool_),
        np.ascontiguousarray(v_breaks, np.float64),
        float(np.spacing(v_breaks[-1])),
        union,
    )
    return np.split(v, out_offsets[1:-1])


@nb.njit(cache=True, nogil=True)
def _periodic_kernel(v, offsets, collapsed, v_breaks, quantum, union):  # pragma: no cover
    spans = v_breaks.shape[0] - 1
    step = v_breaks[1] - v_breaks[0]
    out = np.empty(v.shape[0] * spans + spans + 1)
    out_offsets = np.zeros(offsets.shape[0], np.int64)
    used = 0
    for r in range(offsets.shape[0] - 1):
        row = v[offsets[r] : offsets[r + 1]]
        new = row
        if not collapsed[r]:
            parts = np.empty(row.shape[0] * spans)
            n = 0
            best, best_n = -1, -1
            for k in range(spans):
                start = n
                for x in row:
                    if v_breaks[k] <= x <= v_breaks[k + 1]:
                        parts[n] = np.round((x - v_breaks[k]) / quantum) * quantum
                        n += 1
                if n - start > best_n:
                    best, best_n = start, n - start
            local = np.sort(parts[:n]) if union else np.sort(parts[best : best + best_n])
            keep = np.empty(local.shape[0], np.bool_)
            keep[0] = True
            for i in range(1, local.shape[0]):
                keep[i] = local[i] - local[i - 1] > 1e-9 * step
            local = local[keep]
            local[-1] = step  # near-equal values keep the first: the break wins
            ok = local[0] == 0.0 and local.shape[0] >= 2
            for i in range(1, local.shape[0]):
                ok = ok and local[i] > local[i - 1]
            if ok:
                m = local.shape[0] - 1
                new = np.empty(spans * m + 1)
                for k in range(spans):
                    for i in range(m):
                        x = v_breaks[k] + local[i]
                        ok = ok and x - v_breaks[k] == local[i]
                        new[k * m + i] = x
                new[spans * m] = v_breaks[spans]
                if not ok:
                    new = row
        out, used = _append(out, used, new)
        out_offsets[r + 1] = used
    return out[:used].copy(), out_offsets


@nb.njit(cache=True, nogil=True)
def _congruent_keys(params, xyz, faces, fan, u_patch, v_patch, v_breaks, turn):  # pragma: no cover
    """Keys ``(m, 17)`` and hashes ``(m,)`` equal for congruent pieces of a surface whose
    v-spans are quarter turns of each other (:func:`quarter_turn`).

    Per corner: u, ``v - v_breaks[k]`` (k the piece's v-span; exact: Sterbenz, as the
    breaks are ``k * step``) and the position turned back by k quarter turns (exact);
    then the kind and the patch row. Theorem: two pieces with equal keys have equal
    bounds in exact arithmetic. Their patches' nets are ``R^k`` of each other (R the
    quarter turn), their corners have the same local parameters and ``R^k``-turned
    positions, so ``A' = R^k A``, ``w' = w`` and ``M' = R^k M`` at every local point,
    ``N' = R^k N`` (R is linear and acts on the homogeneous xyz only), the Bernstein
    coefficients ``C'_l = R^k C_l`` have the same lengths and ``W'_l = W_l``: the same
    ``max |C_l| / W_l`` (:mod:`tessellator.certify`; the edge parameters t and the bubble
    are equivariant too; the fan bound likewise). In floating point the kernel rounds the
    two computations differently: they differ by its own rounding noise (measured
    <= 2e-14 on the unit-sized study shapes, 2e-12 of the bound), which its rounding
    allowance covers for either computation alike (:mod:`tessellator.certify`: the
    allowance holds for any order of the sums; floating point is not proven there).
    """
    m = faces.shape[0]
    keys = np.empty((m, 17))
    for t in range(m):
        k = v_patch[t]
        base = v_breaks[k]
        for c in range(3):
            i = faces[t, c]
            keys[t, 2 * c] = params[i, 0]
            keys[t, 2 * c + 1] = (params[i, 1] - base) + 0.0
            x, y = xyz[i, 0], xyz[i, 1]
            for _ in range(k):  # undo one quarter turn: R^-1 (x, y) = turn * (y, -x)
                x, y = turn * y, -turn * x
            keys[t, 6 + 3 * c] = x + 0.0  # + 0.0: -0.0 and 0.0 get one key
            keys[t, 7 + 3 * c] = y + 0.0
            keys[t, 8 + 3 * c] = xyz[i, 2] + 0.0
        keys[t, 15] = 1.0 if fan[t] else 0.0
        keys[t, 16] = float(u_patch[t])
    return keys, _hash_rows(keys)


@nb.njit(cache=True, nogil=True)
def _first_of_each(keys, hashes):  # pragma: no cover - compiled
    """(m,) index of the first row with the same key (hash table; keys compared in full)."""
    m = hashes.shape[0]
    slots, mask = _empty_table(m)
    first = np.empty(m, np.int64)
    for t in range(m):
        c, slot = _find(slots, mask, keys, hashes, keys[t], hashes[t])
        if c >= 0:
            first[t] = c
        else:
            first[t] = t
            slots[slot] = t
    return first


def _append_congruent(have: tuple | None, keys, bounds, hashes) -> tuple:
    """The build's congruence cache with these proven representatives added."""
    if have is None:
        return keys, bounds.copy(), hashes
    return (
        np.concatenate([have[0], keys]),
        np.concatenate([have[1], bounds]),
        np.concatenate([have[2], hashes]),
    )


def predicted_triangles(rows: list[np.ndarray]) -> int:
    """Triangles the zipper makes from these rows (an upper bound: pole strips make fewer)."""
    if len(rows) < 2:
        return 0
    # sum of (len(a) + len(b) - 2) over neighbouring rows a, b
    return 2 * sum(map(len, rows)) - len(rows[0]) - len(rows[-1]) - 2 * (len(rows) - 1)


def _split_rows(v: np.ndarray, offsets: np.ndarray) -> list[np.ndarray]:
    """Flat rows (``v`` and row offsets, as the compiled kernels keep them) as a list."""
    ends = offsets.tolist()
    return [v[a:b] for a, b in zip(ends[:-1], ends[1:], strict=True)]


def _join_rows(rows: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """``(v, offsets)``: the rows concatenated and each row's offset (len(rows) + 1,)."""
    sizes = np.fromiter(map(len, rows), np.int64, len(rows))
    offsets = np.zeros(len(rows) + 1, np.int64)
    np.cumsum(sizes, out=offsets[1:])
    return np.ascontiguousarray(np.concatenate(rows), np.float64), offsets


_SWAP = {"u0": "v0", "u1": "v1", "v0": "u0", "v1": "u1"}


def adaptive_rows(
    surface: NurbsSurface,
    eps: float,
    max_triangles: int,
    forced: dict[str, np.ndarray] | None = None,
    transposed: bool | None = None,
    two_sided: bool = False,
    pinned: bool = False,
    threads: int | None = None,
) -> tuple[RowMesh, bool]:
    """The certified row mesh in the row direction predicted to need fewer triangles.

    ``two_sided`` moves vertices off the surface (:mod:`tessellator.two_sided`);
    ``pinned`` keeps boundary vertices on it (multi-patch objects); ``threads``
    caps the proof kernel's numba threads (None: ``NUMBA_NUM_THREADS``).

    ``forced`` lists parameters that must be vertices on the boundary sides
    ("u0", "u1": v-values on the rows u = u_min, u_max; "v0", "v1": u-values on
    the sides v = v_min, v_max); ``transposed`` pins the row direction. Without
    it, both directions are *placed* (no zipping, no proof) and the one whose
    initial placement has fewer triangles is built; the other is built only if
    the first does not fit the budget. Returns the mesh (in the surface's own
    parameters and orientation) and whether its rows run along u. Raises
    :class:`OverBudget` when no candidate fits.
    """

    def context(flip: bool) -> _Context:
        return surface_context(transpose_of(surface) if flip else surface)

    def sides(flip: bool) -> dict[str, np.ndarray]:
        return {(_SWAP[k] if flip else k): v for k, v in (forced or {}).items()}

    if transposed is None:
        fill = min(FILL_FACTORS)
        coarse = surface._cache.get("adaptive_choice")
        if coarse is None:
            coarse = _Context(surface, per_span=_CHOICE_SAMPLES, across=1)
            surface._cache["adaptive_choice"] = coarse
        views = {False: coarse, True: coarse.transposed()}
        guess = {}
        for flip in (False, True):
            b = _RowBuilder(views[flip], eps, fill, sides(flip), two_sided, pinned)
            if two_sided:
                guess[flip] = predicted_triangles(b.place()[1])
            else:  # place()'s count from the kernel itself (its rows not split into a list)
                guess[flip] = int(b._loop(-1, count_only=True)[0])
        order = [True, False] if guess[True] < guess[False] else [False, True]  # ties: rows along v
    else:
        order = [transposed]
    best: tuple[RowMesh, bool] | None = None
    over: OverBudget | None = None
    flat: tuple[RowMesh, bool] | None = None
    kept: list[tuple[RowMesh, bool, _RowBuilder]] = []  # two-sided: certified candidates
    for flip in order:
        for fill, offset, geodesic, grow, twist, stagger in _candidates(two_sided):
            # a candidate is abandoned as soon as it cannot beat the best one so far
            limit = max_triangles if best is None else min(max_triangles, len(best[0].faces))
            if two_sided:
                limit = _two_sided.candidate_limit(kept, max_triangles)
            try:
                builder = _RowBuilder(
                    context(flip),
                    eps,
                    fill,
                    sides(flip),
                    two_sided,
                    pinned,
                    threads,
                    offset,
                    geodesic,
                    grow,
                    twist,
                    stagger,
                )
                mesh = builder.build(limit)
            except OverBudget as exc:
                if best is None:
                    over = exc if over is None or exc.triangles < over.triangles else over
                continue
            # every bound <= eps (np.all(bounds <= eps): a NaN maximum fails too)
            if len(mesh.bounds) and not mesh.bounds.max() <= eps:
                continue
            if two_sided and _two_sided.has_poor_triangles(mesh.vertices, mesh.faces):
                # collinear or sliver triangles: kept only if no candidate is free of them
                if flat is None or len(mesh.faces) < len(flat[0].faces):
                    flat = (mesh, flip)
                continue
            if two_sided:  # the proofs and coarsening decide among them (select, below)
                kept.append((mesh, flip, builder))
            elif best is None or len(mesh.faces) < len(best[0].faces):
                best = (mesh, flip)
        if best is not None and not (two_sided and _two_sided.BOTH_DIRECTIONS):
            break
    if kept:
        best = _two_sided.select(kept, max_triangles)
    best = best or flat
    if best is None:
        raise over if over is not None else NotConverged(max_triangles + 1)
    mesh, flip = best
    if flip:  # back to the surface's (u, v); swapping the axes flips the orientation
        mesh.params = mesh.params[:, ::-1].copy()
        mesh.faces = mesh.faces.take([0, 2, 1], axis=1)  # a new C-contiguous array
    return mesh, flip


def _candidates(two_sided: bool) -> list[tuple]:
    """(fill, two-sided offset, geodesic share, grow, twist, stagger) of every candidate
    mesh of one row direction; one-sided: the fill factors alone, two-sided: each also
    with every (offset, geodesic, grow, twist, stagger) of :data:`two_sided.CANDIDATES`
    (the proofs decide which needs fewer triangles)."""
    if not two_sided:
        return [(fill, None, None, False, False, False) for fill in FILL_FACTORS]
    return [(fill, *pair) for fill in FILL_FACTORS for pair in _two_sided.CANDIDATES]


def refine_previous(
    surface: NurbsSurface,
    previous: RowMesh,
    flip: bool,
    eps: float,
    max_triangles: int,
    changed: np.ndarray,
    two_sided: bool = False,
    pinned: bool = False,
    threads: int | None = None,
) -> tuple[RowMesh, bool]:
    """A certified row mesh of ``surface`` that starts from the rows of ``previous``.

    For a correction that changed some Bezier patches (``changed`` (s_u, s_v) bool,
    the knot vectors and degrees unchanged): pieces over unchanged patches whose
    corners did not move keep their proofs (their surface and vertices are the same),
    the others are proven again, and failing pieces are refined locally (points only
    get added: a flattened region keeps its density). Raises :class:`OverBudget`
    if the result does not fit or does not converge.
    """
    s = transpose_of(surface) if flip else surface
    chg = changed.T if flip else changed
    keys, bounds, pu, pv, hashes = previous.proofs
    keep = ~chg[pu, pv]
    cache = (keys[keep], bounds[keep], pu[keep], pv[keep], hashes[keep])
    u_lines, rows, collapsed = previous.structure
    builder = _RowBuilder(
        surface_context(s), eps, previous.fill, None, two_sided, pinned, threads, previous.offset
    )
    mesh = builder.build(max_triangles, start=(u_lines, list(rows), collapsed), cache=cache)
    return _proven_in_surface_order(mesh, eps, flip)


def _proven_in_surface_order(mesh: RowMesh, eps: float, flip: bool) -> tuple[RowMesh, bool]:
    """``(mesh, flip)`` in the surface's own (u, v) and orientation; raises
    :class:`NotConverged` unless every piece is proven within eps."""
    if not np.all(mesh.bounds <= eps):
        raise NotConverged(len(mesh.faces))
    if flip:  # swapping the axes flips the orientation
        mesh.params = mesh.params[:, ::-1].copy()
        mesh.faces = mesh.faces[:, [0, 2, 1]]  # a new array (fancy indexing)
    return mesh, flip


def transpose_of(surface: NurbsSurface) -> NurbsSurface:
    """:func:`transpose`, kept on the surface object (so its own caches are reused)."""
    t = surface._cache.get("transposed")
    if t is None:
        t = surface._cache["transposed"] = transpose(surface)
        # its homogeneous net: the same products w * P, transposed (one copy)
        t._cache["pw"] = np.ascontiguousarray(surface.homogeneous.transpose(1, 0, 2))
        bp = surface_patches(surface)  # the same Bezier nets with their axes swapped
        t._cache["bezier_patches"] = BezierPatches(
            np.ascontiguousarray(bp.nets.transpose(1, 0, 3, 2, 4)), bp.v_intervals, bp.u_intervals
        )
        # the same knot values (the axes swapped) and control points: the same breaks, scale
        u_breaks, v_breaks, scale = breaks_and_scale(surface)
        t._cache["breaks_and_scale"] = (v_breaks, u_breaks, scale)
    return t


def breaks_and_scale(surface: NurbsSurface) -> tuple[np.ndarray, np.ndarray, float]:
    """``surface.breakpoints("u")``, ``surface.breakpoints("v")`` and ``surface.scale()``,
    kept on the surface object (callers must not change the arrays)."""
    got = surface._cache.get("breaks_and_scale")
    if got is None:
        (u0, u1), (v0, v1) = surface.domain_u, surface.domain_v
        cp = surface.control_points
        u_breaks, v_breaks, lo, hi, plain = _breaks_and_box(
            np.ascontiguousarray(surface.knots_u, np.float64),
            u0,
            u1,
            np.ascontiguousarray(surface.knots_v, np.float64),
            v0,
            v1,
            np.ascontiguousarray(cp, np.float64).reshape(-1, 3),
        )
        if plain:  # the same values as the methods' numpy passes (~40 us less)
            # np.linalg.norm of a vector is sqrt(x.dot(x)): the same bits, ~1 us less
            d = hi - lo
            got = (u_breaks, v_breaks, math.sqrt(d.dot(d)) or 1.0)
        else:  # unsorted knots or a NaN: numpy's own rules
            got = (surface.breakpoints("u"), surface.breakpoints("v"), surface.scale())
        surface._cache["breaks_and_scale"] = got
    return got


@nb.njit(cache=True, nogil=True)
def _breaks_and_box(knots_u, u0, u1, knots_v, v0, v1, points):  # pragma: no cover - compiled
    """:meth:`NurbsSurface.breakpoints` of both directions and the control net's box
    (``bbox``) in one pass: for sorted knots the distinct values (the first of each run,
    as ``np.unique``) inside the span; ``plain`` False (use numpy) for unsorted knots or
    a NaN anywhere."""
    u_breaks, plain_u = _distinct_inside(knots_u, u0, u1)
    v_breaks, plain_v = _distinct_inside(knots_v, v0, v1)
    plain = plain_u and plain_v
    box_lo = points[0].copy()
    box_hi = points[0].copy()
    for i in range(points.shape[0]):
        for d in range(3):
            x = points[i, d]
            if x != x:
                plain = False
            box_lo[d] = min(box_lo[d], x)
            box_hi[d] = max(box_hi[d], x)
    return u_breaks, v_breaks, box_lo, box_hi, plain


@nb.njit(cache=True, nogil=True)
def _distinct_inside(knots, lo, hi):  # pragma: no cover - compiled
    """(distinct knots in [lo, hi], the first of each run; sorted and NaN-free)."""
    keep = np.empty(knots.shape[0])
    plain = True
    m = 0
    for i in range(knots.shape[0]):
        x = knots[i]
        if x != x or (i > 0 and not knots[i - 1] <= x):
            plain = False
        if (i == 0 or x != knots[i - 1]) and x >= lo and x <= hi:
            keep[m] = x
            m += 1
    return keep[:m].copy(), plain


def surface_patches(surface: NurbsSurface) -> BezierPatches:
    """:func:`bezier_patches` of ``surface``, kept on the surface object (normals and
    boundary curves need only these, not the whole placement context)."""
    bp = surface._cache.get("bezier_patches")
    if bp is None:
        bp = surface._cache["bezier_patches"] = bezier_patches(surface)
    return bp


def single_bezier(s: NurbsSurface) -> bool:
    """Whether ``s`` has one knot span in each direction (``2 (degree + 1)`` knots)."""
    return len(s.knots_u) == 2 * (s.degree_u + 1) and len(s.knots_v) == 2 * (s.degree_v + 1)


def surface_patches_many(surfaces: list[NurbsSurface]) -> list[tuple]:
    """Keep on each surface that is one clamped Bezier patch and has none yet its
    homogeneous control points and :func:`surface_patches`, for all patches of
    one net shape in one numpy pass: the same arrays (bitwise) as
    :attr:`NurbsSurface.homogeneous` and :func:`knots.bezier_patches` give one surface
    at a time (whose clamped one-segment path copies the homogeneous points), ~40 us
    a surface there (patches32: 32 of them in ~0.2 ms here; api.BATCH_NETS).

    Returns the stacks per net shape, ``(members, pw (K, p + 1, q + 1, 4), u_iv
    (K, 1, 2), v_iv, knots_u (K, 2 p + 2), knots_v)`` (member r's ``nets[0, 0]``,
    intervals and knots), for the side tables (``api._side_tables_many``): not
    stacked twice. The caller must not change them (the kept ``pw``, nets and
    intervals are views of them)."""
    out: list[tuple] = []
    groups: dict[tuple, list[NurbsSurface]] = {}
    for s in surfaces:
        p, q, ku, kv = s.degree_u, s.degree_v, s.knots_u, s.knots_v
        if "bezier_patches" in s._cache or "pw" in s._cache:
            continue
        if s.control_points.shape[:2] != (p + 1, q + 1) or not single_bezier(s):
            continue
        if not (ku[0] == ku[p] < ku[p + 1] == ku[-1] and kv[0] == kv[q] < kv[q + 1] == kv[-1]):
            continue
        groups.setdefault(s.control_points.shape, []).append(s)
    for members in groups.values():
        p, q = members[0].degree_u, members[0].degree_v  # one net shape: one degree pair
        points = np.stack([s.control_points for s in members])
        w = np.stack([s.weights for s in members])[..., None]
        pw = np.concatenate([points * w, w], axis=-1)
        ku = np.stack([s.knots_u for s in members])
        kv = np.stack([s.knots_v for s in members])
        u_iv = np.ascontiguousarray(ku[:, None, p : p + 2])  # (K, 1, 2) the span
        v_iv = np.ascontiguousarray(kv[:, None, q : q + 2])
        lo, hi, plain = _boxes_many(points, ku, kv, p, q)
        diagonal = hi - lo
        out.append((members, pw, u_iv, v_iv, ku, kv))
        for r, s in enumerate(members):
            s._cache["pw"] = pw[r]
            s._cache["bezier_patches"] = BezierPatches(
                np.ascontiguousarray(pw[r][None, None], dtype=np.float64), u_iv[r], v_iv[r]
            )
            if plain[r] and "breaks_and_scale" not in s._cache:
                # breaks_and_scale's plain route: the distinct knots of a clamped span
                # are its two ends; the scale is the box diagonal's norm (np.linalg.norm
                # of a vector is sqrt(x.dot(x)))
                d = diagonal[r]
                s._cache["breaks_and_scale"] = (
                    u_iv[r, 0].astype(np.float64),
                    v_iv[r, 0].astype(np.float64),
                    math.sqrt(d.dot(d)) or 1.0,
                )
    return out


def _boxes_many(
    points: np.ndarray, ku: np.ndarray, kv: np.ndarray, p: int, q: int
) -> tuple[np.ndarray, np.ndarray, list[bool]]:
    """The control-net boxes ``lo, hi`` (K, 3) of the stacked nets ``points`` (K, n_u,
    n_v, 3) of single Bezier patches (knots ``ku``, ``kv`` (K, 2 p + 2), (K, 2 q + 2))
    as :func:`_breaks_and_box` forms them (a running min / max over the points in
    order: a tie of 0.0 and -0.0 keeps the first, as numba's ``min``), and whether each
    takes its plain route: a NaN-free net and knots ``p + 1`` times the first value,
    then ``p + 1`` times the last (sorted, the domain's ends: the distinct knots inside
    it are those two)."""
    flat = points.reshape(len(points), -1, 3)
    lo, hi = flat.min(axis=1), flat.max(axis=1)
    # ties differ only in the sign of a zero: a zero min / max is the first zero (the
    # running min / max keeps the first of equal values)
    if (lo == 0).any() or (hi == 0).any():
        first = (flat == 0).argmax(axis=1)[:, None, :]
        zero = np.take_along_axis(flat, first, axis=1)[:, 0]
        lo = np.where(lo == 0, zero, lo)
        hi = np.where(hi == 0, zero, hi)
    plain = ~np.isnan(flat).any(axis=(1, 2))
    for k, n in ((ku, p + 1), (kv, q + 1)):
        plain &= (k[:, :n] == k[:, :1]).all(axis=1) & (k[:, n:] == k[:, -1:]).all(axis=1)
    return lo, hi, plain.tolist()


def surface_context(surface: NurbsSurface) -> _Context:
    """The placement context of ``surface``, kept on the surface object for later calls.

    It depends on the surface only (not on eps), so tessellating the same object
    again (another eps, a conformity rebuild, a budget search) skips the sampling.
    A new or corrected surface is a new object and gets a new context.
    """
    ctx = surface._cache.get("adaptive_context")
    if ctx is None:
        # the direction choice's coarse samples are rows of this grid: not sampled twice
        coarse = surface._cache.get("adaptive_choice")
        ctx = surface._cache["adaptive_context"] = _Context(surface, coarse=coarse)
    return ctx


def _side_curve(surface: NurbsSurface, side: str):
    """Samples of one boundary side curve, kept on the surface object (they depend on the
    surface only): ``(t, points, lo, hi, reach0, tree, curve)`` with the parameters t,
    their points, the points' box, the largest sample spacing, a KD-tree of the points
    and ``curve(x) -> (C(x), C'(x))``."""
    key = f"side_curve_{side}"
    cached = surface._cache.get(key)
    if cached is not None:
        return cached
    from scipy.spatial import cKDTree

    (u0, u1), (v0, v1) = surface.domain_u, surface.domain_v
    fixed = {"u0": u0, "u1": u1, "v0": v0, "v1": v1}[side]
    breaks = breaks_and_scale(surface)[1 if side[0] == "u" else 0]
    t = span_params(breaks, 64)
    patches = surface_patches(surface)
    along = 1 if side[0] == "u" else 0

    def curve(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        uv = np.empty((len(x), 2))
        uv[:, along] = x
        uv[:, 1 - along] = fixed
        p, du, dv = patch_first_derivatives(patches, uv)
        return p, (dv if along else du)

    pts, _ = curve(t)
    spacing = np.linalg.norm(np.diff(pts, axis=0), axis=1).max() if len(pts) > 1 else 0.0
    cached = (t, pts, pts.min(0), pts.max(0), spacing, cKDTree(pts), curve)
    surface._cache[key] = cached
    return cached


def boundary_side_params(
    surface: NurbsSurface, side: str, queries: np.ndarray, tol: float
) -> np.ndarray:
    """Parameters along one boundary side of the points of ``queries`` that lie on it.

    side : "u0", "u1" (rows u = u_min / u_max, parameter v) or "v0", "v1" (parameter u).
    Returns the parameters of the points within ``tol`` of that side (others dropped);
    each is refined by Newton's method on the side curve.
    """
    (u0, u1), (v0, v1) = surface.domain_u, surface.domain_v
    lo, hi = (v0, v1) if side[0] == "u" else (u0, u1)
    if len(queries) == 0:
        return np.empty(0)
    t, _, box_lo, box_hi, spacing, tree, curve = _side_curve(surface, side)
    # only points near the side's box can lie on it (most of the object is far away)
    reach = spacing + tol
    near = np.all((queries >= box_lo - reach) & (queries <= box_hi + reach), axis=1)
    if not near.any():
        return np.empty(0)
    sub = queries[near]
    dist, idx = tree.query(sub)
    cand = np.nonzero(dist <= reach)[0]
    if cand.size == 0:
        return np.empty(0)
    x = t[idx[cand]]
    q = sub[cand]
    for _ in range(12):  # Gauss-Newton on |C(x) - q|^2 (zero residual for points on C)
        p, dp = curve(x)
        g = np.einsum("ij,ij->i", p - q, dp)
        h = np.einsum("ij,ij->i", dp, dp)
        step = g / np.where(h > 1e-300, h, 1e-300)
        x = np.clip(x - step, lo, hi)
        if np.abs(step).max() <= 1e-15 * (hi - lo):  # converged to float resolution
            break
    final = np.linalg.norm(curve(x)[0] - q, axis=1)
    return x[final <= tol]


def with_forced(
    surface: NurbsSurface,
    previous: RowMesh,
    flip: bool,
    forced: dict[str, np.ndarray],
    eps: float,
    max_triangles: int,
    two_sided: bool = False,
    pinned: bool = False,
    threads: int | None = None,
) -> tuple[RowMesh, bool]:
    """``previous`` (built by :func:`adaptive_rows` in direction ``flip``) with the
    boundary vertices ``forced`` added (same keys as in :func:`adaptive_rows`).

    The rows are kept: a forced v-value joins its boundary row, a forced u-value on a
    ``v`` side becomes a new u-line (a copy of the denser neighbouring row, as a local
    strip split). Pieces whose corners did not move keep their proofs; new and failing
    pieces are proven and refined locally, as in the later rounds of
    :meth:`_RowBuilder.build`. Raises :class:`OverBudget` (also :class:`NotConverged`)
    like :func:`refine_previous`; callers then build from scratch.
    """
    s = transpose_of(surface) if flip else surface
    ctx = surface_context(s)
    side = {(_SWAP[k] if flip else k): np.asarray(v, float) for k, v in forced.items() if len(v)}
    u_lines, rows, collapsed = previous.structure
    rows = list(rows)
    (u0, u1), (v0, v1) = s.domain_u, s.domain_v
    # np.union1d and np.setdiff1d as their np.unique does it (a sort, then the first of
    # each run of equal values; parameters are never NaN, its one special case), without
    # their overhead (~20 and ~50 us a call; a refit has one or two)
    for key, index in (("u0", 0), ("u1", -1)):
        if key in side and not collapsed[index]:
            both = np.concatenate((rows[index], np.clip(side[key], v0, v1)))
            both.sort()
            rows[index] = first_of_runs(both)
    new_u = np.concatenate([side.get("v0", np.empty(0)), side.get("v1", np.empty(0))])
    if new_u.size:  # (refits of sides along the rows only, most of them, have none)
        new_u = np.clip(new_u, u0, u1)
        new_u.sort()
        new_u = first_of_runs(new_u)
        # not on a line already (u_lines is sorted: the nearest one at or above)
        at = np.minimum(np.searchsorted(u_lines, new_u), len(u_lines) - 1)
        new_u = new_u[u_lines[at] != new_u]
    if new_u.size:
        lines, flags = list(u_lines), list(collapsed)
        for u in new_u:
            k = int(np.searchsorted(lines, u)) - 1  # strip k: lines[k] < u < lines[k + 1]
            a, b = rows[k], rows[k + 1]
            if flags[k] or flags[k + 1]:
                row = b if flags[k] else a
            else:
                row = a if len(a) >= len(b) else b
            lines.insert(k + 1, float(u))
            rows.insert(k + 1, row.copy())
            flags.insert(k + 1, False)
        u_lines, collapsed = np.array(lines), np.array(flags)
    if ctx.closed_u and len(rows) > 1:  # the seam's two copies stay identical
        both = np.union1d(rows[0], rows[-1])
        rows[0], rows[-1] = both, both.copy()
    builder = _RowBuilder(
        ctx, eps, previous.fill, side, two_sided, pinned, threads, previous.offset
    )
    mesh = builder.build(max_triangles, start=(u_lines, rows, collapsed), cache=previous.proofs)
    return _proven_in_surface_order(mesh, eps, flip)


def first_of_runs(t: np.ndarray) -> np.ndarray:
    """``t`` (n,) float, sorted and NaN-free, without repeats: the first value of each run
    of equal ones (the step of ``np.unique`` after its sort, without its overhead); a
    copy."""
    keep = np.empty(len(t), bool)
    keep[:1] = True
    np.not_equal(t[1:], t[:-1], out=keep[1:])
    return t[keep]


def vertex_normals(surface: NurbsSurface, params: np.ndarray) -> np.ndarray:
    """(n, 3) exact unit normals at parameter pairs (pole-safe, see :func:`evaluate.normals`)."""
    return patch_normals(surface_patches(surface), params, surface.domain_u, surface.domain_v)


def vertex_normals_many(surfaces: list[NurbsSurface], params: list[np.ndarray]) -> np.ndarray:
    """(sum n_i, 3) :func:`vertex_normals` of every surface at its parameter pairs
    ``params[i]`` (n_i, 2), concatenated (bitwise the same; one compiled call for all).
    The domains are read off the Bezier patches' intervals: their first start and last
    end are the knots ``u_p``, ``u_n`` (the first and last non-empty spans of the valid
    range), the values ``domain_u`` gives, without its Python properties (~0.7 us a
    surface)."""
    items = []
    for s, p in zip(surfaces, params, strict=True):
        bp = surface_patches(s)
        u, v = bp.u_intervals, bp.v_intervals
        items.append((bp, p, (u[0, 0], u[-1, 1]), (v[0, 0], v[-1, 1])))
    return patch_normals_many(items)
