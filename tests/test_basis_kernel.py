"""The compiled Cox-de Boor kernel (tessellator.basis.basis_derivatives) against
scipy's B-spline derivatives, on random clamped knot vectors (repeated knots too)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.interpolate import BSpline

from tessellator.basis import basis_derivatives, find_spans


@pytest.mark.parametrize("seed", range(4))
def test_basis_derivatives_match_scipy(seed):
    rng = np.random.default_rng(seed)
    for trial in range(40):
        p = int(rng.integers(1, 6))
        n = int(rng.integers(p + 1, p + 9))
        inner = np.sort(rng.uniform(0.0, 1.0, n - p - 1))
        if trial % 3 == 0:
            inner = np.round(inner * 4) / 4  # repeated knots, up to multiplicity n - p - 1
            inner = np.sort(inner)
            _, counts = np.unique(inner, return_counts=True)
            if counts.max(initial=0) > p:
                continue
        knots = np.concatenate([np.zeros(p + 1), inner, np.ones(p + 1)])
        u = np.concatenate([[0.0, 1.0, 0.5], rng.uniform(0.0, 1.0, 40)])
        spans = find_spans(knots, p, n, u)
        order = min(3, p + 1)
        ders = basis_derivatives(knots, p, spans, u, order)
        for r in range(p + 1):
            # N_{span - p + r} for every parameter, by scipy (one coefficient set to 1)
            for t in range(len(u)):
                coef = np.zeros(n)
                coef[spans[t] - p + r] = 1.0
                spline = BSpline(knots, coef, p, extrapolate=False)
                # at the right end, scipy's last interval is closed like ours
                x = min(u[t], np.nextafter(1.0, 0.0)) if u[t] == 1.0 else u[t]
                for k in range(order + 1):
                    want = spline(x, nu=k) if k <= p else 0.0
                    scale = 1.0 + abs(want)
                    assert abs(ders[t, k, r] - want) <= 1e-9 * scale * (10.0**k), (p, k, r, t)


def test_single_bezier_segment_shortcut_is_the_blossom_route():
    from tessellator.knots import _blossom, bezier_segments, nonempty_spans

    rng = np.random.default_rng(9)
    for p in (1, 2, 3, 5):
        knots = np.array([0.5] * (p + 1) + [2.0] * (p + 1))
        ctrl = rng.standard_normal((p + 1, 3, 4))
        segments, intervals = bezier_segments(knots, p, ctrl)
        spans = nonempty_spans(knots, p, p + 1)
        want = np.empty_like(segments)
        for k in range(p + 1):
            args = np.array([[0.5] * (p - k) + [2.0] * k])
            want[:, k] = _blossom(knots, p, spans, ctrl, args)
        assert np.array_equal(segments, want)
        assert np.array_equal(intervals, [[0.5, 2.0]])


@pytest.mark.parametrize("seed", range(3))
def test_find_spans_is_the_definition(seed):
    """The compiled span search against its definition, checked one knot at a time:
    the valid span containing the clamped parameter with ``knots[i] <= u < knots[i + 1]``,
    non-empty; the right end (and beyond) in the last non-empty span."""
    rng = np.random.default_rng(seed)
    for trial in range(60):
        p = int(rng.integers(1, 6))
        n = int(rng.integers(p + 1, p + 9))
        knots = np.sort(rng.uniform(-1.0, 2.0, n + p + 1))
        if trial % 2:
            knots = np.round(knots * 2) / 2  # repeated knots, empty spans
        lo, hi = knots[p], knots[n]
        if not lo < hi:
            continue
        u = np.concatenate([knots, [lo - 1.0, hi + 1.0], rng.uniform(lo - 0.5, hi + 0.5, 30)])
        spans = find_spans(knots, p, n, u)
        last = max(i for i in range(p, n) if knots[i] < knots[i + 1])
        for x, s in zip(u, spans, strict=True):
            x = min(max(x, lo), hi)
            want = last
            for i in range(p, n):
                if knots[i] <= x < knots[i + 1]:
                    want = i
            assert s == want, (trial, x, s, want)
        # any array shape, the same spans
        assert np.array_equal(find_spans(knots, p, n, u.reshape(-1, 1)).ravel(), spans)
