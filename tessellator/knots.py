"""Knot operations: insertion, refinement, Bezier extraction, degree elevation.

All work on homogeneous control points ``(w x, w y, w z, w)``, so they are
exact for rational surfaces, and all preserve the surface on its valid span
(checked to 1e-12 by the tests).

Bezier extraction uses blossoms: the Bezier points of the polynomial piece on a
non-empty span ``[U_i, U_{i+1}]`` are ``b_k = P(U_i^{p-k}, U_{i+1}^k)`` (the
blossom with ``p-k`` copies of ``U_i`` and ``k`` copies of ``U_{i+1}``), each
computed by de Boor's recurrence on that span's ``p+1`` control points. This is
local and vectorised over spans, so it costs ``O(p^3)`` per span instead of
the global knot insertions it replaces, and it works unchanged for unclamped
knot vectors.
"""

from __future__ import annotations

from dataclasses import dataclass
from math import comb

import numba as nb
import numpy as np

from protocol.surface import MIN_RELATIVE_SPAN
from tessellator.basis import find_spans
from tessellator.surface import NurbsSurface


# -- curves (control points along axis 0, anything trailing) ------------------
def _blossom(
    knots: np.ndarray, degree: int, spans: np.ndarray, ctrl: np.ndarray, args: np.ndarray
) -> np.ndarray:
    """Blossom of the piece on each span at ``args``.

    spans : (s,) int; ctrl : (n, ...); args : (s, degree) float.
    Returns (s, ...) values ``b_span(args[0], ..., args[degree-1])``.
    """
    flat = np.ascontiguousarray(ctrl.reshape(ctrl.shape[0], -1), dtype=np.float64)
    out = _blossom_kernel(
        np.ascontiguousarray(knots, np.float64),
        degree,
        np.ascontiguousarray(spans, np.int64),
        flat,
        np.ascontiguousarray(args, np.float64),
    )
    return out.reshape((len(spans),) + ctrl.shape[1:])


@nb.njit(cache=True, nogil=True)
def _blossom_kernel(knots, p, spans, ctrl, args):  # pragma: no cover - compiled
    """:func:`_blossom` on (n, m) control values: de Casteljau-de Boor per span."""
    s, m = spans.shape[0], ctrl.shape[1]
    out = np.empty((s, m))
    d = np.empty((p + 1, m))
    for k in range(s):
        span = spans[k]
        for j in range(p + 1):
            for c in range(m):
                d[j, c] = ctrl[span - p + j, c]
        for r in range(1, p + 1):
            for j in range(p, r - 1, -1):
                lo = knots[span - p + j]
                hi = knots[span + j + 1 - r]
                alpha = (args[k, r - 1] - lo) / (hi - lo)
                for c in range(m):
                    d[j, c] = (1.0 - alpha) * d[j - 1, c] + alpha * d[j, c]
        for c in range(m):
            out[k, c] = d[p, c]
    return out


def span_params(breaks: np.ndarray, counts: int | np.ndarray) -> np.ndarray:
    """Parameters that cut every knot span into equal cells: the one knot-span sampler.

    Parameters
    ----------
    breaks : (k + 1,) float, increasing: the distinct knots of one direction
        (:meth:`NurbsSurface.breakpoints`)
    counts : int or (k,) int >= 1, cells per span (one number for every span)

    Returns
    -------
    (sum(counts) + 1,) float, increasing. Every break is included exactly, so no
    cell straddles a knot (the surface is polynomial on every cell).
    """
    per_span = np.broadcast_to(np.asarray(counts, dtype=np.int64), (len(breaks) - 1,))
    parts = [
        np.linspace(a, b, n + 1)[:-1]
        for a, b, n in zip(breaks[:-1], breaks[1:], per_span, strict=True)
    ]
    return np.concatenate(parts + [breaks[-1:]])


def nonempty_spans(knots: np.ndarray, degree: int, n_ctrl: int) -> np.ndarray:
    """Indices ``i`` of the non-empty spans ``[knots[i], knots[i+1]]`` in the valid range."""
    i = np.arange(degree, n_ctrl)
    return i[knots[i] < knots[i + 1]]


def bezier_segments(
    knots: np.ndarray, degree: int, ctrl: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Split a spline at every interior knot into Bezier segments.

    Parameters
    ----------
    ctrl : (n, ...) control points (homogeneous for rational curves)

    Returns
    -------
    segments : (s, degree + 1, ...) Bezier control points, one segment per non-empty span
    intervals : (s, 2) the parameter interval of each segment
    """
    p = degree
    n = ctrl.shape[0]
    if n == p + 1 and knots[0] == knots[p] < knots[p + 1] == knots[-1]:
        # already one clamped Bezier segment: its control points (the blossoms below
        # would weigh them by exactly 0 and 1 and return them unchanged)
        return ctrl[None].astype(np.float64, copy=True), np.array([[knots[p], knots[p + 1]]])
    spans = nonempty_spans(knots, p, n)
    a, b = knots[spans], knots[spans + 1]
    out = np.empty((spans.size, p + 1) + ctrl.shape[1:])
    for k in range(p + 1):
        args = np.concatenate([np.repeat(a[:, None], p - k, 1), np.repeat(b[:, None], k, 1)], 1)
        out[:, k] = _blossom(knots, p, spans, ctrl, args)
    return out, np.stack([a, b], axis=1)


def insert_knot_curve(
    knots: np.ndarray, degree: int, ctrl: np.ndarray, u: float, times: int = 1
) -> tuple[np.ndarray, np.ndarray]:
    """Boehm's knot insertion (P&T A5.1), ``times`` copies of ``u``.

    ``u`` must lie in the valid span; the total multiplicity may not exceed ``degree``.
    Returns the new knot vector and control points.
    """
    p = degree
    n = ctrl.shape[0]
    lo, hi = knots[p], knots[n]
    if not lo <= u <= hi:
        raise ValueError(f"knot {u} lies outside the valid span [{lo}, {hi}]")
    k = int(find_spans(knots, p, n, np.array([u]))[0])
    # multiplicity of u among knots[..k]; zero when u is the right end of span k
    s = int(np.sum(knots[: k + 1] == u))
    if s + times > p:
        raise ValueError(f"inserting knot {u} {times} time(s) exceeds multiplicity {p}")
    if times <= 0:
        return knots.copy(), ctrl.copy()
    new_knots = np.concatenate([knots[: k + 1], np.full(times, u), knots[k + 1 :]])
    q = np.empty((n + times,) + ctrl.shape[1:])
    q[: k - p + 1] = ctrl[: k - p + 1]
    q[k - s + times :] = ctrl[k - s :]
    r = ctrl[k - p : k - s + 1].copy()
    last = k - p
    for j in range(1, times + 1):
        last = k - p + j
        for i in range(p - j - s + 1):
            alpha = (u - knots[last + i]) / (knots[i + k + 1] - knots[last + i])
            r[i] = alpha * r[i + 1] + (1.0 - alpha) * r[i]
        q[last] = r[0]
        q[k + times - j - s] = r[p - j - s]
    for i in range(last + 1, k - s):
        q[i] = r[i - last]
    return new_knots, q


def elevate_bezier(segments: np.ndarray, times: int, axis: int = 1) -> np.ndarray:
    """Raise the degree of Bezier control points along ``axis`` by ``times`` (exact)."""
    if times == 0:
        return segments
    b = np.moveaxis(segments, axis, 0)
    p = b.shape[0] - 1
    out = np.zeros((p + times + 1,) + b.shape[1:])
    for i in range(p + times + 1):
        for j in range(max(0, i - times), min(p, i) + 1):
            out[i] += comb(p, j) * comb(times, i - j) / comb(p + times, i) * b[j]
    return np.moveaxis(out, 0, axis)


# -- surfaces -----------------------------------------------------------------
def _direction_data(surface: NurbsSurface, direction: str):
    if direction not in ("u", "v"):
        raise ValueError(f"direction must be 'u' or 'v', got {direction!r}")
    if direction == "u":
        return surface.knots_u, surface.degree_u, surface.homogeneous
    return surface.knots_v, surface.degree_v, surface.homogeneous.transpose(1, 0, 2)


def _rebuild(
    surface: NurbsSurface,
    direction: str,
    knots: np.ndarray,
    pw: np.ndarray,
    degree: int | None = None,
) -> NurbsSurface:
    if direction == "u":
        return NurbsSurface.from_homogeneous(
            degree or surface.degree_u, surface.degree_v, knots, surface.knots_v, pw, surface.name
        )
    return NurbsSurface.from_homogeneous(
        surface.degree_u,
        degree or surface.degree_v,
        surface.knots_u,
        knots,
        pw.transpose(1, 0, 2),
        surface.name,
    )


#: A new knot this close to an existing one (relative to the knot vector's range) is
#: that knot: the wire format refuses distinct knots this close (``knots_gap``), and a
#: split must not make them either. 5/6 is 1 ulp from ``linspace(0, 1, 7)[5]``; the
#: 1e-16 span it left made the sampled derivatives cancellation noise (the adaptive
#: placement then asked for 2.5e7 lines). Moving a knot by this much moves the
#: surface by about ``KNOT_SNAP`` times its control net's size.
KNOT_SNAP = MIN_RELATIVE_SPAN


def snap_knot(knots: np.ndarray, value: float) -> float:
    """``value``, or the existing knot within ``KNOT_SNAP`` of the range of it."""
    value = float(value)
    i = int(np.argmin(np.abs(knots - value)))
    if abs(knots[i] - value) <= KNOT_SNAP * max(float(knots[-1] - knots[0]), 1e-300):
        return float(knots[i])
    return value


def insert_knot(
    surface: NurbsSurface, value: float, direction: str = "u", times: int = 1
) -> NurbsSurface:
    """The same surface with knot ``value`` inserted ``times`` times in ``direction``
    (a value within :data:`KNOT_SNAP` of an existing knot is that knot)."""
    knots, p, pw = _direction_data(surface, direction)
    new_knots, new_pw = insert_knot_curve(knots, p, pw, snap_knot(knots, value), times)
    return _rebuild(surface, direction, new_knots, new_pw)


def refine_knots(
    surface: NurbsSurface, values: np.ndarray | list[float], direction: str = "u"
) -> NurbsSurface:
    """Knot refinement: insert every value of ``values`` (repeats allowed) in ``direction``.

    Implemented as successive Boehm insertions: ``O(r n)`` for ``r`` new knots.
    """
    knots, p, pw = _direction_data(surface, direction)
    for value in np.sort(np.asarray(values, dtype=float)):
        knots, pw = insert_knot_curve(knots, p, pw, snap_knot(knots, value), 1)
    return _rebuild(surface, direction, knots, pw)


@dataclass(frozen=True)
class BezierPatches:
    """A surface split at every interior knot into rational Bezier patches.

    Attributes
    ----------
    nets : (s_u, s_v, p + 1, q + 1, 4) homogeneous control nets
    u_intervals : (s_u, 2) parameter interval of each patch row
    v_intervals : (s_v, 2) parameter interval of each patch column
    """

    nets: np.ndarray
    u_intervals: np.ndarray
    v_intervals: np.ndarray

    @property
    def degree_u(self) -> int:
        return self.nets.shape[2] - 1

    @property
    def degree_v(self) -> int:
        return self.nets.shape[3] - 1


def bezier_patches(surface: NurbsSurface) -> BezierPatches:
    """Bezier extraction of a surface: split at every interior knot in u and v.

    A surface that is one clamped Bezier patch (``p + 1`` by ``q + 1`` control points,
    knots ``a^(p+1) b^(p+1)`` with ``a < b``, the same in v) is its own net: the
    homogeneous points copied once, the bits :func:`_extracted` gives (its one-segment
    path copies them twice and transposes them back; ~8 us a surface)."""
    p, q, ku, kv = surface.degree_u, surface.degree_v, surface.knots_u, surface.knots_v
    if (
        surface.control_points.shape[:2] == (p + 1, q + 1)
        and len(ku) == 2 * (p + 1)
        and len(kv) == 2 * (q + 1)
        and ku[0] == ku[p] < ku[p + 1] == ku[-1]
        and kv[0] == kv[q] < kv[q + 1] == kv[-1]
    ):
        return BezierPatches(
            surface.homogeneous[None, None].copy(),
            np.array([[ku[p], ku[p + 1]]]),
            np.array([[kv[q], kv[q + 1]]]),
        )
    return _extracted(surface)


def _extracted(surface: NurbsSurface) -> BezierPatches:
    """:func:`bezier_patches` by knot insertion in u, then in v (any surface)."""
    pw = surface.homogeneous  # (n_u, n_v, 4)
    seg_u, iu = bezier_segments(surface.knots_u, surface.degree_u, pw)  # (su, p+1, n_v, 4)
    moved = np.moveaxis(seg_u, 2, 0)  # (n_v, su, p+1, 4)
    seg_v, iv = bezier_segments(surface.knots_v, surface.degree_v, moved)  # (sv, q+1, su, p+1, 4)
    nets = np.transpose(seg_v, (2, 0, 3, 1, 4))  # (su, sv, p+1, q+1, 4)
    return BezierPatches(np.ascontiguousarray(nets), iu, iv)


def _assemble(
    segments: np.ndarray, intervals: np.ndarray, degree: int, share: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Join Bezier segments (s, degree+1, ...) into one clamped spline.

    ``share[i]`` says whether segment ``i`` and ``i + 1`` meet continuously (then
    they share their common control point and the knot gets multiplicity
    ``degree``; otherwise ``degree + 1``).
    """
    p = degree
    knots = [intervals[0, 0]] * (p + 1)
    ctrl = [segments[0]]
    for i in range(1, segments.shape[0]):
        mult = p if share[i - 1] else p + 1
        knots += [intervals[i, 0]] * mult
        ctrl.append(segments[i][1:] if share[i - 1] else segments[i])
    knots += [intervals[-1, 1]] * (p + 1)
    return np.asarray(knots), np.concatenate(ctrl, axis=0)


def elevate_degree(surface: NurbsSurface, du: int = 0, dv: int = 0) -> NurbsSurface:
    """The same surface with degrees raised by ``du`` in u and ``dv`` in v.

    Works through Bezier extraction: each segment is elevated exactly, and the
    segments are joined again with interior knots of multiplicity equal to the
    new degree (one more at knots where the original was discontinuous). The
    result is clamped to the valid span.
    """
    out = surface
    for direction, times in (("u", du), ("v", dv)):
        if times < 0:
            raise ValueError(f"degree elevation must be >= 0, got {times}")
        if times == 0:
            continue
        knots, p, pw = _direction_data(out, direction)
        segs, intervals = bezier_segments(knots, p, pw)
        mult = {
            float(v): int(c) for v, c in zip(*np.unique(knots, return_counts=True), strict=True)
        }
        share = np.array([mult[float(b)] <= p for b in intervals[:-1, 1]], dtype=bool)
        elevated = elevate_bezier(segs, times, axis=1)
        new_knots, new_pw = _assemble(elevated, intervals, p + times, share)
        out = _rebuild(out, direction, new_knots, new_pw, degree=p + times)
    return out


def split_surface(
    surface: NurbsSurface, value: float, direction: str = "u"
) -> tuple[NurbsSurface, NurbsSurface]:
    """Cut a surface along the parameter line ``direction = value`` into two surfaces.

    The knot is raised to multiplicity ``degree`` (the curve then passes through
    one control row, shared by both parts); the parts are clamped at the cut and
    together are exactly the original surface. ``value`` must lie strictly inside
    the valid span; within :data:`KNOT_SNAP` of an existing knot it is that knot.
    """
    knots, p, _ = _direction_data(surface, direction)
    lo, hi = surface.domain_u if direction == "u" else surface.domain_v
    value = snap_knot(knots, value)
    if not lo < value < hi:
        raise ValueError(f"split value {value} must lie inside ({lo}, {hi})")
    have = int(np.sum(knots == value))
    s = insert_knot(surface, value, direction, p - have) if have < p else surface
    knots, p, pw = _direction_data(s, direction)
    k = int(np.searchsorted(knots, value, side="left"))
    left_knots = np.concatenate([knots[: k + p], [value]])
    right_knots = np.concatenate([[value], knots[k:]])
    return (
        _rebuild(s, direction, left_knots, pw[:k]),
        _rebuild(s, direction, right_knots, pw[k - 1 :]),
    )
