"""Fused compiled placement steps (adaptive._graded_sizes, _forced_row, _raise_corrections,
estimate.triangle_estimates on shared vertices) against the routes they replaced,
written out here in numpy: the same bits, on the free-form shapes' fine grids."""

from __future__ import annotations

import numpy as np
import pytest

from tessellator import adaptive
from tessellator.estimate import triangle_estimates
from tessellator.freeform import FREEFORM_SHAPES


def grade_stages_reference(h, du_len, dv_len, rate, periodic_v):
    """(7, nu, nv): ``h`` and the field after each stage of two full sweeps of
    ``h <= neighbour + rate * distance`` (numpy rows, no early exit): down u, up u, then
    along v both ways (and the periodic seam) row by row; twice."""
    h = h.copy()
    out = [h.copy()]
    nu, nv = h.shape
    for _ in range(2):
        for i in range(1, nu):
            h[i] = np.minimum(h[i], h[i - 1] + rate * du_len[i - 1])
        out.append(h.copy())
        for i in range(nu - 2, -1, -1):
            h[i] = np.minimum(h[i], h[i + 1] + rate * du_len[i])
        out.append(h.copy())
        for i in range(nu):
            for j in range(1, nv):
                h[i, j] = min(h[i, j], h[i, j - 1] + rate * dv_len[i, j - 1])
            for j in range(nv - 2, -1, -1):
                h[i, j] = min(h[i, j], h[i, j + 1] + rate * dv_len[i, j])
            if periodic_v:
                h[i, 0] = h[i, -1] = min(h[i, 0], h[i, -1])
        out.append(h.copy())
    return np.array(out)


def _grade_reference(h, du_len, dv_len, rate, periodic_v):
    """The graded field: the last stage of :func:`grade_stages_reference`."""
    return grade_stages_reference(h, du_len, dv_len, rate, periodic_v)[-1]


@pytest.mark.parametrize("periodic", [False, True])
def test_grade_second_pass_skips_only_rows_it_cannot_change(periodic):
    """_grade's second pass sweeps only rows next to (u) or at (v) values that decreased
    after the first pass's sweeps: fields that change in few rows (a few small sizes on
    a field graded already, along v only, along u only) and random ones, each the bits
    of two full sweeps (the reference has no early exit and skips nothing)."""
    rng = np.random.default_rng(11)
    nu, nv = 23, 9
    for trial in range(60):
        du, dv = rng.uniform(0.01, 0.2, (nu - 1, nv)), rng.uniform(0.01, 0.2, (nu, nv - 1))
        h = rng.uniform(0.01, 1.0, (nu, nv))
        if trial % 4:
            h = _grade_reference(h, du, dv, 0.4, periodic)
            for _ in range(trial % 4):  # small sizes at a few samples of a graded field
                h[rng.integers(nu), rng.integers(nv)] *= rng.uniform(0.01, 0.5)
        g = rng.uniform(0.5, 1.0) * np.ones((nu, nv))
        g[rng.integers(nu)] *= 0.1 + np.arange(nv) / nv  # one row ramped along v
        out, out_g = adaptive._grade(h, g, du, dv, 0.4, periodic)
        assert np.array_equal(out, _grade_reference(h, du, dv, 0.4, periodic))
        assert np.array_equal(out_g, _grade_reference(g, du, dv, 0.4, periodic))


def _builder(name: str, eps: float, transposed: bool = False) -> adaptive._RowBuilder:
    ctx = adaptive.surface_context(FREEFORM_SHAPES[name]())
    return adaptive._RowBuilder(ctx.transposed() if transposed else ctx, eps, 1.1)


@pytest.mark.parametrize("periodic", [False, True])
def test_grade_matches_two_full_sweeps(periodic):
    """Both fields graded in one loop, each as if graded alone (two full sweeps)."""
    rng = np.random.default_rng(3)
    h = rng.uniform(0.01, 1.0, (9, 7))
    h[4, 3] = 1e-4  # one small size: its influence needs both sweeps
    g = rng.uniform(0.01, 1.0, (9, 7))
    du, dv = rng.uniform(0.01, 0.1, (8, 7)), rng.uniform(0.01, 0.1, (9, 6))
    out, out_g = adaptive._grade(h, g, du, dv, 0.4, periodic)
    assert np.array_equal(out, _grade_reference(h, du, dv, 0.4, periodic))
    assert np.array_equal(out_g, _grade_reference(g, du, dv, 0.4, periodic))
    # two sweeps need not reach the fixed point; once there, the early exit's case
    for _ in range(50):
        again = _grade_reference(out, du, dv, 0.4, periodic)
        if np.array_equal(again, out):
            break
        out = again
    fixed = adaptive._grade(out, out.copy(), du, dv, 0.4, periodic)
    assert np.array_equal(fixed[0], out) and np.array_equal(fixed[1], out)
    # one field at its fixed point, the other not: each as if graded alone
    first, second = adaptive._grade(out, h, du, dv, 0.4, periodic)
    assert np.array_equal(first, out)
    assert np.array_equal(second, _grade_reference(h, du, dv, 0.4, periodic))
    assert not np.array_equal(out, h)


@pytest.mark.parametrize(("name", "transposed"), [("bicubic", False), ("unclamped", True)])
def test_graded_sizes_are_the_three_calls(name, transposed):
    b = _builder(name, 0.01, transposed)
    c = b.ctx
    rng = np.random.default_rng(5)
    b.corr_u = rng.uniform(1.0, 2.0, b.corr_u.shape)
    b.corr_v = rng.uniform(1.0, 2.0, b.corr_v.shape)
    roots = adaptive._metric_roots(c.h_uu), adaptive._metric_roots(c.h_vv)
    h_u, h_v = adaptive._size_field(
        c.sqrt_e, c.sqrt_g, *roots, b.radius, c.scale, b.corr_u, b.corr_v,
        np.zeros((1, 1)), 0.0, adaptive.MAX_STRETCH,
    )  # fmt: skip
    h_u = _grade_reference(h_u, c.du_len, c.dv_len, adaptive.GRADATION, c.closed_v)
    h_v = _grade_reference(h_v, c.du_len, c.dv_len, adaptive.GRADATION, c.closed_v)
    density_u = (c.sqrt_e / np.maximum(h_u, 1e-300)).max(axis=1)
    got_u, got_v = adaptive._graded_sizes(
        c.sqrt_e, c.sqrt_g, *roots, b.radius, c.scale, b.corr_u, b.corr_v,
        c.du_len, c.dv_len, adaptive.GRADATION, c.closed_v, adaptive.MAX_STRETCH,
    )  # fmt: skip
    assert np.array_equal(got_u, density_u)
    assert np.array_equal(got_v, h_v)
    # and _sizes (the two-sided route's) agrees with it
    assert np.array_equal(b._sizes()[1], h_v)


def _line_density(c, h_v: np.ndarray, u: float) -> np.ndarray:
    """The numpy route _forced_row replaced: (len(v_fine),) density along v of the row at
    ``u`` (``sqrt_g`` interpolated between the fine rows around u over the denser ``h_v``)."""
    k = min(max(int(np.searchsorted(c.u_fine, u)) - 1, 0), len(c.u_fine) - 2)
    t = (u - c.u_fine[k]) / (c.u_fine[k + 1] - c.u_fine[k])
    g = (1 - t) * c.sqrt_g[k] + t * c.sqrt_g[k + 1]
    return g / np.maximum(np.minimum(h_v[k], h_v[k + 1]), 1e-300)


def test_forced_row_is_constrained_line_density():
    b = _builder("bicubic", 0.01)
    c = b.ctx
    _, h_v = b._sizes()
    forced = np.array([0.013, 0.31, 0.5, 0.77])
    for u in (c.u_fine[0], 0.37, c.u_fine[-1]):
        want = adaptive._constrained(c.v_fine, _line_density(c, h_v, u), b.v_breaks, forced)
        xs, joined = adaptive._forced_union(c.v_fine, b.v_breaks, forced)
        got = adaptive._forced_row(
            c.u_fine, c.v_fine, c.sqrt_g, h_v, u, xs, joined, adaptive.FORCED_SLACK
        )
        assert np.array_equal(got, want)
        assert np.all(np.isin(forced, got))


def _correct_reference(b, u_lines, params, faces, strip, factor, along):
    """The numpy route of _RowBuilder._correct (before _raise_corrections)."""
    c, spread = b.ctx, adaptive.SPREAD
    corners = params[faces]
    iu0 = np.clip(np.searchsorted(c.u_fine, u_lines[strip]) - spread, 0, None)
    iu1 = np.searchsorted(c.u_fine, u_lines[strip + 1]) + spread
    iv0 = np.clip(np.searchsorted(c.v_fine, corners[:, :, 1].min(axis=1)) - spread, 0, None)
    iv1 = np.searchsorted(c.v_fine, corners[:, :, 1].max(axis=1)) + spread
    fu, fv = np.ones(b.corr_u.shape), np.ones(b.corr_v.shape)
    for k in range(len(faces)):
        target = fv if along[k] else fu
        box = target[iu0[k] : iu1[k], iv0[k] : iv1[k]]
        box[...] = np.maximum(box, factor[k])
    return b.corr_u * fu, b.corr_v * fv


def test_raise_corrections_is_the_numpy_route():
    b = _builder("rational53", 0.002)
    u_lines, rows, collapsed = b.place()
    params, xyz, faces, pu, pv, strip, fan = b.zip_rows(u_lines, rows, collapsed)
    rng = np.random.default_rng(7)
    pick = rng.choice(len(faces), 40, replace=False)
    bounds = rng.uniform(0.002, 0.02, 40)
    along = rng.random(40) < 0.5
    b.corr_u = rng.uniform(1.0, 1.5, b.corr_u.shape)
    want_u, want_v = _correct_reference(
        b, u_lines, params, faces[pick], strip[pick],
        np.minimum(np.sqrt(bounds / b.eps), 1e3) * adaptive.CORRECTION_MARGIN, along,
    )  # fmt: skip
    b._correct(u_lines, params, faces[pick], strip[pick], bounds, along)
    assert np.array_equal(b.corr_u, want_u)
    assert np.array_equal(b.corr_v, want_v)
    assert (want_u > 1.5).any() and (want_v > 1.0).any()  # both directions were raised


def test_estimates_on_shared_vertices_equal_gathered_corners():
    b = _builder("unclamped", 0.01)
    params, xyz, faces, pu, pv, strip, fan = b.zip_rows(*b.place())
    gathered = triangle_estimates(b.patches, pu, pv, params[faces], xyz[faces])
    shared = triangle_estimates(b.patches, pu, pv, params, xyz, faces=faces)
    assert np.array_equal(shared, gathered)
    assert np.all(gathered > 0)


def test_predicted_triangles_counts_the_zipper():
    b = _builder("bicubic", 0.01)
    u_lines, rows, collapsed = b.place()
    faces = b.zip_rows(u_lines, rows, collapsed)[2]
    sizes = np.array([len(r) for r in rows])
    assert adaptive.predicted_triangles(rows) == np.sum(sizes[:-1] + sizes[1:] - 2)
    assert adaptive.predicted_triangles(rows) == len(faces)  # no pole: exactly the zipper's
    assert adaptive.predicted_triangles(rows[:1]) == 0


def test_graded_sizes_cap_and_degenerate_samples():
    """Flat samples (h = 0: the cap at ``big``), sizes above the cap and collapsed
    directions (sqrt_e = 0): the same bits as _size_field's branches."""
    rng = np.random.default_rng(11)
    shape = (12, 9)
    sqrt_e, sqrt_g = rng.uniform(0.5, 2.0, shape), rng.uniform(0.5, 2.0, shape)
    h_uu, h_vv = rng.uniform(1e-4, 4.0, shape), rng.uniform(1e-4, 4.0, shape)
    h_uu[2, :4] = 0.0
    h_vv[5, 3:] = 0.0
    h_uu[7, 2] = 1e-12  # a size far above the cap
    sqrt_e[9, :] = 0.0  # a pole row
    corr = rng.uniform(1.0, 2.0, shape), rng.uniform(1.0, 2.0, shape)
    du, dv = rng.uniform(0.01, 0.1, (11, 9)), rng.uniform(0.01, 0.1, (12, 8))
    radius, big = 0.15, 3.0
    roots = adaptive._metric_roots(h_uu), adaptive._metric_roots(h_vv)
    h_u, h_v = adaptive._size_field(
        sqrt_e, sqrt_g, *roots, radius, big, *corr, np.zeros((1, 1)), 0.0, 1e6
    )
    assert np.any(h_u == big)  # the pole row
    assert np.sum(np.isclose(h_u * corr[0], big)) >= 4  # flat samples: the cap
    assert np.any(np.isclose(h_v * corr[1], big))
    h_u, h_v = _grade_reference(h_u, du, dv, 50.0, True), _grade_reference(h_v, du, dv, 50.0, True)
    got_u, got_v = adaptive._graded_sizes(
        sqrt_e, sqrt_g, *roots, radius, big, *corr, du, dv, 50.0, True, 1e6
    )
    assert np.array_equal(got_u, (sqrt_e / np.maximum(h_u, 1e-300)).max(axis=1))
    assert np.array_equal(got_v, h_v)
