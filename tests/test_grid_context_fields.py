"""The context values adaptive._grid_kernel derives from its samples (filled metric, all
normals defined, collapsed rows, closed rows and columns, the metric's square roots)
against the numpy route _Context used before (kept here): bitwise the same, NaN
included; and the placement grid of every context (transposed views too) against
_metric_roots of its metric."""

from __future__ import annotations

import numpy as np
import pytest

from tessellator import STUDY_SHAPES, adaptive
from tessellator.freeform import FREEFORM_SHAPES

SHAPES = {**STUDY_SHAPES, **FREEFORM_SHAPES}


def _numpy_route(samples, scale):
    """What _Context.__init__ computed from the kernel's 11 arrays in numpy."""
    pts, _, _, h_uu, h_vv, ok, *_, spread = samples[:11]
    filled_uu, filled_vv = adaptive._fill_undefined(h_uu, ok), adaptive._fill_undefined(h_vv, ok)
    return (
        filled_uu,
        filled_vv,
        bool(ok.all()),
        spread <= 1e-12 * scale,
        bool(np.abs(pts[0] - pts[-1]).max() <= 1e-9 * scale),
        bool(np.abs(pts[:, 0] - pts[:, -1]).max() <= 1e-9 * scale),
        np.where(filled_uu > 0, np.sqrt(np.maximum(filled_uu, 0.0)), 0.0),  # _metric_roots
        np.where(filled_vv > 0, np.sqrt(np.maximum(filled_vv, 0.0)), 0.0),
    )


def _check(samples, scale):
    want = _numpy_route(samples, scale)
    got = samples[11:]
    assert len(got) == len(want)
    for g, w in zip(got[:2], want[:2], strict=True):
        assert g.shape == w.shape and g.tobytes() == w.tobytes()
    assert got[2] == want[2]
    assert got[3].tobytes() == want[3].tobytes()
    assert got[4:6] == want[4:6]
    for g, w in zip(got[6:], want[6:], strict=True):
        assert g.shape == w.shape and g.tobytes() == w.tobytes()
    return want


def test_filled_rows_is_fill_undefined_with_nan_and_whole_rows_undefined():
    rng = np.random.default_rng(16)
    for trial in range(300):
        n, m = rng.integers(1, 9, 2)
        h = np.abs(rng.normal(size=(n, m)))
        h[rng.random((n, m)) < 0.1] = np.nan
        if trial % 3 == 0:
            h[rng.random((n, m)) < 0.3] = 0.0
        ok = rng.random((n, m)) < 0.6
        ok[rng.integers(n)] = False  # a whole row undefined (a pole)
        if ok.all():
            continue
        got = np.full_like(h, -1.0)
        adaptive._filled_rows(h, ok, got)
        assert got.tobytes() == adaptive._fill_undefined(h, ok).tobytes()


@pytest.mark.parametrize("name", sorted(SHAPES))
def test_derived_values_are_the_numpy_route(name):
    """On every shape (poles: undefined normals and collapsed rows; seams: closed rows
    or columns), on the fine grid and on the direction choice's grid."""
    s = SHAPES[name]()
    if isinstance(s, list):
        s = s[7]
    u_breaks, v_breaks, scale = adaptive.breaks_and_scale(s)
    closed = []
    for across in (4, 1):
        u = adaptive._fine_params(u_breaks, across * 16)
        v = adaptive._fine_params(v_breaks, 16)
        want = _check(adaptive.grid_samples(s, u, v, scale=scale), scale)
        closed.append(want[4:6])
    assert closed[0] == closed[1]
    if name == "torus":  # the checks can fail: a closed surface is closed both ways
        assert closed[0] == (True, True)
    if name in ("sphere", "bullet"):
        assert not want[2] and want[3].any()


@pytest.mark.parametrize("name", ["sphere", "torus", "bicubic", "unclamped"])
def test_reused_rows_give_the_values_of_the_whole_grid(name):
    """With the coarse rows' values handed in (_Context._reuse), the derived values are
    those of the whole grid."""
    s = SHAPES[name]()
    coarse = adaptive._Context(s, per_span=16, across=1)
    fine = adaptive._Context(s, coarse=coarse)
    samples = fine._reuse(coarse)
    assert samples is not None
    whole = adaptive.grid_samples(s, fine.u_fine, fine.v_fine, scale=fine.scale)
    for a, b in zip(samples, whole, strict=True):
        assert np.asarray(a).tobytes() == np.asarray(b).tobytes()
    _check(samples, fine.scale)


def test_a_nan_point_opens_a_closed_surface_as_numpy_max_does():
    """The torus is closed both ways; a NaN in a known corner point (handed in as a
    coarse row) makes both checks False, as ``np.abs(a - b).max() <= tol`` does."""
    s = SHAPES["torus"]()
    coarse = adaptive._Context(s, per_span=16, across=1)
    fine = adaptive._Context(s, coarse=coarse)
    assert (fine.closed_u, fine.closed_v) == (True, True)
    pts = coarse.pts.copy()
    pts[0, 0, 1] = np.nan
    have = (coarse.sqrt_e, coarse.sqrt_g, coarse._h_uu, coarse._h_vv, coarse._ok)
    samples = adaptive.grid_samples(
        s, fine.u_fine, fine.v_fine, pts, 4, (*have, coarse.k1, coarse.k2), fine.scale
    )
    assert _check(samples, fine.scale)[4:6] == (False, False)


@pytest.mark.parametrize("name", ["bicubic", "sphere", "bullet", "unclamped"])
def test_grid_roots_are_metric_roots_of_each_context_and_view(name):
    """_Context.grid() takes the kernel's roots (transposed for a view where every
    normal is defined, else its own): bitwise _metric_roots of that context's metric."""
    s = SHAPES[name]()
    for ctx in (adaptive._Context(s, per_span=16, across=1), adaptive.surface_context(s)):
        for c in (ctx, ctx.transposed()):
            roots = c.grid()[0][2:4]
            for got, h in zip(roots, (c.h_uu, c.h_vv), strict=True):
                want = np.ascontiguousarray(adaptive._metric_roots(np.ascontiguousarray(h)))
                assert got.flags.c_contiguous and got.tobytes() == want.tobytes()
