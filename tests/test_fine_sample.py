"""The placement sample kernel (adaptive._sample_into, a row of samples at a time)
against the kernel it replaced (one sample at a time), kept here verbatim as the
reference: bitwise the same outputs on every shape, on grids of odd sizes, with and
without known rows (the direction choice's rows, ``every`` > 0)."""

from __future__ import annotations

import math

import numba as nb
import numpy as np
import pytest

from tessellator import STUDY_SHAPES, adaptive
from tessellator.basis import _basis_derivatives, _find_spans
from tessellator.freeform import FREEFORM_SHAPES

SHAPES = {**STUDY_SHAPES, **FREEFORM_SHAPES}


@nb.njit(nogil=True)
def _sample_kernel_one_at_a_time(pw, first_u, first_v, bu, bv, stretch, known, every):
    """Per grid sample ``(u_i, v_j)``: the placement metric and what the placement needs.

    pw : (n_u, n_v, 4) homogeneous control points; first_u (nu,), first_v (nv,):
    first control index of each sample's span; bu (nu, 3, p+1), bv (nv, 3, q+1):
    basis functions and their first two derivatives. ``every > 0``: the points of the
    rows ``i every`` are ``known[i]``, those rows are not evaluated (:func:`grid_samples`).

    Returns the points, ``|S_u|``, ``|S_v|``, ``H_uu``, ``H_vv`` and "normal defined"
    (as :func:`_raw_metric`), and the principal curvatures ``k1 >= k2`` (signed
    along ``S_u x S_v``; 0 where the normal is undefined), in one pass.
    """
    nu, nv = first_u.shape[0], first_v.shape[0]
    p1, q1 = bu.shape[2], bv.shape[2]
    n_rows = pw.shape[0]
    # contract v first: t[j, r, l, :] = sum_b N_b^(l)(v_j) Pw[r, first_v[j] + b]
    # (laid out so that the p + 1 rows a sample needs are one contiguous block)
    t = np.zeros((nv, n_rows, 3, 4))
    for j in range(nv):
        for r in range(n_rows):
            for l in range(3):
                for b in range(q1):
                    c = bv[j, l, b]
                    for k in range(4):
                        t[j, r, l, k] += c * pw[r, first_v[j] + b, k]
    pts = np.empty((nu, nv, 3))
    sqrt_e = np.empty((nu, nv))
    sqrt_g = np.empty((nu, nv))
    h_uu = np.empty((nu, nv))
    h_vv = np.empty((nu, nv))
    ok = np.empty((nu, nv), np.bool_)
    k_hi = np.zeros((nu, nv))
    k_lo = np.zeros((nu, nv))
    inv_s2 = 1.0 / (stretch * stretch)
    for i in range(nu):
        if every > 0 and i % every == 0:
            pts[i] = known[i // every]
            continue
        for j in range(nv):
            # the six homogeneous values of derivative orders (k, l) = (0, 0), (1, 0),
            # (0, 1), (2, 0), (1, 1), (0, 2) (h<order><coordinate>): sums over the p + 1
            # rows, in row order; scalars, not a scratch array, so that they stay in registers
            h00 = h01 = h02 = h03 = 0.0
            h10 = h11 = h12 = h13 = 0.0
            h20 = h21 = h22 = h23 = 0.0
            h30 = h31 = h32 = h33 = 0.0
            h40 = h41 = h42 = h43 = 0.0
            h50 = h51 = h52 = h53 = 0.0
            for a in range(p1):
                r = first_u[i] + a
                b0, b1, b2 = bu[i, 0, a], bu[i, 1, a], bu[i, 2, a]
                t0, t1, t2 = t[j, r, 0, 0], t[j, r, 1, 0], t[j, r, 2, 0]
                h00 += b0 * t0
                h10 += b1 * t0
                h20 += b0 * t1
                h30 += b2 * t0
                h40 += b1 * t1
                h50 += b0 * t2
                t0, t1, t2 = t[j, r, 0, 1], t[j, r, 1, 1], t[j, r, 2, 1]
                h01 += b0 * t0
                h11 += b1 * t0
                h21 += b0 * t1
                h31 += b2 * t0
                h41 += b1 * t1
                h51 += b0 * t2
                t0, t1, t2 = t[j, r, 0, 2], t[j, r, 1, 2], t[j, r, 2, 2]
                h02 += b0 * t0
                h12 += b1 * t0
                h22 += b0 * t1
                h32 += b2 * t0
                h42 += b1 * t1
                h52 += b0 * t2
                t0, t1, t2 = t[j, r, 0, 3], t[j, r, 1, 3], t[j, r, 2, 3]
                h03 += b0 * t0
                h13 += b1 * t0
                h23 += b0 * t1
                h33 += b2 * t0
                h43 += b1 * t1
                h53 += b0 * t2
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
            pts[i, j, 0], pts[i, j, 1], pts[i, j, 2] = pt0, pt1, pt2
            e = su0 * su0 + su1 * su1 + su2 * su2
            f = su0 * sv0 + su1 * sv1 + su2 * sv2
            g = sv0 * sv0 + sv1 * sv1 + sv2 * sv2
            sqrt_e[i, j] = math.sqrt(e)
            sqrt_g[i, j] = math.sqrt(g)
            n0 = su1 * sv2 - su2 * sv1
            n1 = su2 * sv0 - su0 * sv2
            n2_ = su0 * sv1 - su1 * sv0
            length = math.sqrt(n0 * n0 + n1 * n1 + n2_ * n2_)
            good = length > 1e-9 * (e + g + 1e-300)
            ok[i, j] = good
            if not good:
                h_uu[i, j] = 0.0
                h_vv[i, j] = 0.0
                continue
            n0 /= length
            n1 /= length
            n2_ /= length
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
            k_hi[i, j] = k1
            k_lo[i, j] = k2
            kmax = max(abs(k1), abs(k2))
            a1 = abs(k1) + kmax * inv_s2
            a2 = abs(k2) + kmax * inv_s2
            if (k1 - k2) > 1e-12 * (kmax + 1e-300):
                den = k1 - k2
                p11 = (w11 - k2) / den
                p22 = (w22 - k2) / den
                wa11 = a1 * p11 + a2 * (1 - p11)
                wa12 = (a1 - a2) * w12 / den
                wa21 = (a1 - a2) * w21 / den
                wa22 = a1 * p22 + a2 * (1 - p22)
            else:
                wa11, wa12, wa21, wa22 = a1, 0.0, 0.0, a1
            h_uu[i, j] = abs(e * wa11 + f * wa21)
            h_vv[i, j] = abs(f * wa12 + g * wa22)
    du_len = np.empty((nu - 1, nv))
    dv_len = np.empty((nu, nv - 1))
    spread = np.zeros(nu)  # largest coordinate range along each row (0: a pole)
    for i in range(nu):
        for j in range(nv):
            if i + 1 < nu:
                du_len[i, j] = math.sqrt(
                    (pts[i + 1, j, 0] - pts[i, j, 0]) ** 2
                    + (pts[i + 1, j, 1] - pts[i, j, 1]) ** 2
                    + (pts[i + 1, j, 2] - pts[i, j, 2]) ** 2
                )
            if j + 1 < nv:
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
    return pts, sqrt_e, sqrt_g, h_uu, h_vv, ok, k_hi, k_lo, du_len, dv_len, spread


def _kernel_args(s, u, v):
    """The arguments :func:`adaptive._grid_kernel` hands the sample kernel."""
    n_u, n_v = s.shape
    ku = np.ascontiguousarray(s.knots_u, np.float64)
    kv = np.ascontiguousarray(s.knots_v, np.float64)
    p, q = s.degree_u, s.degree_v
    su, sv = _find_spans(ku, p, n_u, u), _find_spans(kv, q, n_v, v)
    bu = _basis_derivatives(ku, p, su, np.clip(u, ku[p], ku[n_u]), 2)
    bv = _basis_derivatives(kv, q, sv, np.clip(v, kv[q], kv[n_v]), 2)
    return np.ascontiguousarray(s.homogeneous), su - p, sv - q, bu, bv


def sample_in_blocks(pw, first_u, first_v, bu, bv, stretch, known, every):
    """adaptive._sample_into's outputs in the reference kernel's order: points,
    |S_u|, |S_v|, H_uu, H_vv, ok, k1, k2, the distances along u and v, the spreads."""
    fields = np.empty((6, first_u.shape[0], first_v.shape[0]))
    pts, ok, du_len, dv_len, spread = adaptive._sample_into(
        fields, pw, first_u, first_v, bu, bv, stretch, known, every
    )
    f = fields
    return pts, f[0], f[1], f[2], f[3], ok, f[4], f[5], du_len, dv_len, spread


def reference_and_blocks(args: tuple, every: int) -> tuple:
    """(want, got): the one-sample reference kernel and :func:`sample_in_blocks` on the
    kernel arguments ``args`` (:func:`_kernel_args`); with ``every > 0`` the points of
    every ``every``-th row are known (the reference's own) and not evaluated."""
    known = adaptive._NO_ROWS
    if every:
        known = _sample_kernel_one_at_a_time(*args, adaptive.MAX_STRETCH, adaptive._NO_ROWS, 0)[0][
            ::every
        ].copy()
    want = _sample_kernel_one_at_a_time(*args, adaptive.MAX_STRETCH, known, every)
    return want, sample_in_blocks(*args, adaptive.MAX_STRETCH, known, every)


def assert_same_samples(got, want, every: int, n_u: int, n_v: int) -> None:
    """Every output bitwise equal, but for the known rows of the (n_u, n_v) fields."""
    assert len(got) == len(want)
    for g, w in zip(got, want, strict=True):
        if every and g.ndim == 2 and g.shape == (n_u, n_v):
            # rows the kernel skips are the caller's to fill (_Context._reuse)
            g, w = np.delete(g, np.s_[::every], 0), np.delete(w, np.s_[::every], 0)
        assert g.dtype == w.dtype and g.shape == w.shape
        assert g.tobytes() == w.tobytes()


@pytest.mark.parametrize("name", sorted(SHAPES))
@pytest.mark.parametrize(("every", "n_v"), [(0, 18), (3, 18), (0, 43), (3, 43)])
def test_row_kernel_is_bitwise_the_one_sample_kernel(name, every, n_v):
    """Rows of 20 and 45 samples, one block each (tests/test_sample_blocks.py takes
    rows across block boundaries)."""
    assert 43 + 2 <= adaptive._SAMPLE_BLOCK
    s = SHAPES[name]()
    if isinstance(s, list):  # a multi-patch object: its first patch
        s = s[0]
    (u0, u1), (v0, v1) = s.domain_u, s.domain_v
    rng = np.random.default_rng(15)
    # the domain's ends (poles, seams) and random interior values, odd sizes
    u = np.sort(np.concatenate([[u0, u1], rng.uniform(u0, u1, 29)]))
    v = np.sort(np.concatenate([[v0, v1], rng.uniform(v0, v1, n_v)]))
    want, got = reference_and_blocks(_kernel_args(s, u, v), every)
    assert_same_samples(got, want, every, len(u), len(v))
