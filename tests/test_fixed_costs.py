"""The per-call fixed costs around the adaptive row builds (statistics, contexts,
normals) against the routes they replace: numpy's own functions, sampling from scratch."""

from __future__ import annotations

import numpy as np
import pytest

from tessellator.mesh import _order_stats, triangle_quality


@pytest.mark.parametrize("seed", range(6))
def test_order_stats_equal_numpy_median_percentile_max_bitwise(seed):
    rng = np.random.default_rng(seed)
    for n in [*range(1, 40), 99, 100, 101, 199, 200, 201, 1000, 1001]:
        x = rng.lognormal(0.3, 0.5, n)
        if seed % 2:  # ties (a mesh of equal triangles has many equal aspect ratios)
            x = np.round(x, 1)
        want = (np.median(x), np.percentile(x, 99), x.max())
        got = _order_stats(x.copy())
        assert [float(w).hex() for w in want] == [g.hex() for g in got], n


def test_order_stats_with_nan_follow_numpy():
    x = np.array([1.0, np.nan, 2.0, 3.0])
    got = _order_stats(x.copy())
    assert all(np.isnan(g) for g in got[:2])


def test_triangle_quality_equals_numpy_statistics_on_a_random_mesh():
    rng = np.random.default_rng(3)
    vertices = rng.normal(size=(60, 3))
    faces = rng.integers(0, 60, size=(301, 3))
    faces = faces[(faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2])]
    faces = faces[faces[:, 0] != faces[:, 2]]
    stats = triangle_quality(vertices, faces)
    tri = vertices[faces]
    e = [tri[:, (k + 1) % 3] - tri[:, k] for k in range(3)]
    length = np.stack([np.linalg.norm(x, axis=1) for x in e], 1)
    area2 = np.linalg.norm(np.cross(e[0], -e[2]), axis=1)
    longest = length.max(1)
    aspect = longest**2 / area2 * np.sqrt(3) / 2
    assert stats["aspect_ratio_p50"] == pytest.approx(np.median(aspect), rel=1e-12)
    assert stats["aspect_ratio_p99"] == pytest.approx(np.percentile(aspect, 99), rel=1e-12)
    assert stats["aspect_ratio_max"] == pytest.approx(aspect.max(), rel=1e-12)


def _unit_numpy(su, sv):
    """The previous route of ``bezier_eval._unit`` (numpy passes), kept as the reference."""
    n = np.cross(su, sv)
    length = np.linalg.norm(n, axis=-1)
    scale = np.einsum("ij,ij->i", su, su) + np.einsum("ij,ij->i", sv, sv)
    degenerate = length <= 1e-10 * scale + 1e-300
    return n / np.where(degenerate, 1.0, length)[:, None], degenerate


@pytest.mark.parametrize("seed", range(4))
def test_unit_normals_kernel_is_bitwise_the_numpy_route(seed):
    from tessellator.bezier_eval import _unit_kernel

    rng = np.random.default_rng(seed)
    for m in (0, 1, 7, 1000):
        su = rng.normal(size=(m, 3)) * 10.0 ** rng.integers(-8, 8, size=(m, 1))
        sv = rng.normal(size=(m, 3)) * 10.0 ** rng.integers(-8, 8, size=(m, 1))
        sv[::5] = 2.0 * su[::5]  # parallel: degenerate
        sv[1::9] = 0.0  # a collapsed side: S_v = 0
        want, want_bad = _unit_numpy(su, sv)
        got, got_bad = _unit_kernel(su, sv)
        assert got.tobytes() == want.tobytes()
        np.testing.assert_array_equal(got_bad, want_bad)
        assert m < 5 or got_bad.any()


@pytest.mark.parametrize("name", ["rational53", "sphere", "bullet"])
def test_vertex_normals_are_the_numpy_route_with_the_pole_nudge(name):
    """Normals at a grid that includes the boundary (poles of the sphere and bullet)
    equal the numpy route of the same rule (``bezier_eval.patch_normals`` docstring)."""
    from tessellator import STUDY_SHAPES, adaptive
    from tessellator.freeform import FREEFORM_SHAPES

    s = {**STUDY_SHAPES, **FREEFORM_SHAPES}[name]()
    (u0, u1), (v0, v1) = s.domain_u, s.domain_v
    uu, vv = np.meshgrid(np.linspace(u0, u1, 13), np.linspace(v0, v1, 11), indexing="ij")
    params = np.stack([uu.ravel(), vv.ravel()], 1)
    got = adaptive.vertex_normals(s, params)
    want, nudged = _normals_numpy(s, params)
    assert nudged == (name != "rational53")  # the poles take the nudge
    assert got.tobytes() == want.tobytes()


def _normals_numpy(s, params):
    """The normals of ``patch_normals``' rule by the route it replaced: the evaluator's
    derivatives of one surface, :func:`_unit_numpy`, the nudged parameters in numpy;
    and whether any row took the nudge."""
    from tessellator import adaptive
    from tessellator.bezier_eval import patch_first_derivatives

    patches = adaptive.surface_patches(s)
    _, du, dv = patch_first_derivatives(patches, params)
    want, bad = _unit_numpy(du, dv)
    if bad.any():
        moved = params[bad].copy()
        for axis, (lo, hi) in enumerate((s.domain_u, s.domain_v)):
            x = moved[:, axis]
            moved[:, axis] = np.where(
                x < 0.5 * (lo + hi), x + 1e-7 * (hi - lo), x - 1e-7 * (hi - lo)
            )
        _, du2, dv2 = patch_first_derivatives(patches, moved)
        n2, bad2 = _unit_numpy(du2, dv2)
        n2[bad2] = 0.0
        want[bad] = n2
    return want, bool(bad.any())


def test_batched_normals_are_bitwise_the_numpy_route_of_each_surface():
    """One compiled call for several surfaces (nets of different shapes and spans, a
    pole and a collapsed side among them, rows on every side) against each surface's
    numpy route."""
    from tessellator import STUDY_SHAPES, adaptive
    from tessellator.freeform import FREEFORM_SHAPES

    shapes = {**STUDY_SHAPES, **FREEFORM_SHAPES}
    surfaces = [shapes[k]() for k in ("sphere", "rational53", "torus", "bullet")]
    surfaces += shapes["patches32"]()[:6]
    rng = np.random.default_rng(5)
    params = []
    for s in surfaces:
        (u0, u1), (v0, v1) = s.domain_u, s.domain_v
        p = np.column_stack([rng.uniform(u0, u1, 90), rng.uniform(v0, v1, 90)])
        p[:10, 0], p[10:20, 0], p[20:30, 1], p[30:40, 1] = u0, u1, v0, v1
        params.append(p)
    got = adaptive.vertex_normals_many(surfaces, params)
    pairs = [_normals_numpy(s, p) for s, p in zip(surfaces, params, strict=True)]
    assert got.tobytes() == np.concatenate([n for n, _ in pairs]).tobytes()
    assert sum(nudged for _, nudged in pairs) >= 3
    assert adaptive.vertex_normals_many([], []).shape == (0, 3)


def test_the_patch_intervals_span_the_domain_exactly():
    """vertex_normals_many reads the domains off the Bezier patches' intervals."""
    from tessellator import STUDY_SHAPES, adaptive
    from tessellator.freeform import FREEFORM_SHAPES

    batched = FREEFORM_SHAPES["patches32"]()
    adaptive.surface_patches_many(batched)  # the one-pass route of multi-patch objects
    shapes = {**STUDY_SHAPES, **FREEFORM_SHAPES}
    for s in [*(shapes[k]() for k in sorted(shapes) if k != "patches32"), *batched]:
        bp = adaptive.surface_patches(s)
        ends = (bp.u_intervals[0, 0], bp.u_intervals[-1, 1], *bp.v_intervals[[0, -1], [0, 1]])
        assert [float(x).hex() for x in ends] == [x.hex() for x in (*s.domain_u, *s.domain_v)]


def _quality_per_triangle(vertices, faces):
    """The former quality kernel's per-triangle values in numpy (its operations in its
    order): the largest cosine, the aspect ratio and "degenerate" of each triangle."""
    e = [vertices[faces[:, (k + 1) % 3]] - vertices[faces[:, k]] for k in range(3)]
    length = [np.sqrt(x[:, 0] ** 2 + x[:, 1] ** 2 + x[:, 2] ** 2) for x in e]
    a, b = e[0], -e[2]
    cx = a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1]
    cy = a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2]
    cz = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    area2 = np.sqrt(cx * cx + cy * cy + cz * cz)
    longest = np.maximum(np.maximum(length[0], length[1]), length[2])
    best = np.full(len(faces), -1.0)
    for k in range(3):
        j = (k + 2) % 3
        dot = -(e[j][:, 0] * e[k][:, 0] + e[j][:, 1] * e[k][:, 1] + e[j][:, 2] * e[k][:, 2])
        best = np.maximum(best, dot / np.maximum(length[j] * length[k], 1e-300))
    aspect = longest * longest / np.maximum(area2, 1e-300) * (np.sqrt(3.0) / 2.0)
    return best, aspect, area2 <= 1e-12 * longest * longest


def _quality_numpy(vertices, faces):
    """triangle_quality's statistics by numpy's own functions."""
    best, aspect, degenerate = _quality_per_triangle(vertices, faces)
    good = ~degenerate
    if not good.any():
        zero = dict.fromkeys(("min_angle_deg", "aspect_ratio_p50", "aspect_ratio_p99"), 0.0)
        return {**zero, "aspect_ratio_max": 0.0, "degenerate_triangles": int(degenerate.sum())}
    ok = aspect[good]
    return {
        "min_angle_deg": float(np.degrees(np.arccos(np.clip(best[good].max(), -1, 1)))),
        "aspect_ratio_p50": float(np.median(ok)),
        "aspect_ratio_p99": float(np.percentile(ok, 99)),
        "aspect_ratio_max": float(ok.max()),
        "degenerate_triangles": int(degenerate.sum()),
    }


def test_triangle_quality_is_bitwise_numpys_statistics_of_the_kept_triangles():
    from tessellator import STUDY_SHAPES, tessellate

    rng = np.random.default_rng(7)
    vertices = rng.normal(size=(80, 3))
    vertices[5] = 0.5 * (vertices[6] + vertices[7])
    faces = rng.integers(0, 80, size=(400, 3))
    faces[:15, 2] = faces[:15, 1]  # zero area: left out of the statistics
    faces[15] = [5, 6, 7]  # collinear
    mesh = tessellate(STUDY_SHAPES["sphere"](), 0.05)
    cases = [(vertices, faces), (vertices, faces[:16]), (vertices, faces[14:17])]
    for v, f in [*cases, (mesh.vertices, mesh.faces)]:
        got, want = triangle_quality(v, f), _quality_numpy(v, f)
        assert repr(got) == repr(want)
        assert type(got["degenerate_triangles"]) is int
    assert triangle_quality(vertices, faces[:16])["degenerate_triangles"] == 16


def test_missing_normals_are_the_rows_shorter_than_a_half_by_numpys_norm():
    from tessellator.mesh import fill_missing_normals

    rng = np.random.default_rng(1)
    vertices = rng.normal(size=(200, 3))
    faces = rng.integers(0, 200, size=(500, 3))
    normals = rng.normal(size=(200, 3))
    # lengths a hair either side of the threshold, and undefined (zero) rows
    normals *= (0.5 + rng.uniform(-1e-15, 1e-15, (200, 1))) / np.linalg.norm(
        normals, axis=1, keepdims=True
    )
    normals[::7] = 0.0
    got = fill_missing_normals(vertices, faces, normals)
    bad = np.linalg.norm(normals, axis=1) < 0.5
    assert 0 < bad.sum() < 150
    np.testing.assert_array_equal(got[~bad], normals[~bad])
    assert not np.array_equal(got[bad], normals[bad])
    np.testing.assert_allclose(np.linalg.norm(got[bad], axis=1), 1.0)


@pytest.mark.parametrize("name", ["bicubic", "sphere", "bullet"])
def test_transposed_view_is_bitwise_the_context_of_the_transposed_surface_arrays(name):
    """The transposed view's filled metric and pole rows are those computed from its own
    (transposed) arrays by the previous route (fill per row, ``np.ptp`` along its rows);
    the sphere and bullet have poles (undefined normals, collapsed rows)."""
    from tessellator import STUDY_SHAPES, adaptive
    from tessellator.freeform import FREEFORM_SHAPES

    s = {**STUDY_SHAPES, **FREEFORM_SHAPES}[name]()
    for ctx in (adaptive._Context(s, per_span=16, across=1), adaptive.surface_context(s)):
        view = ctx.transposed()
        want_uu = adaptive._fill_undefined(view._h_uu, view._ok)
        want_vv = adaptive._fill_undefined(view._h_vv, view._ok)
        collapsed = np.ptp(view.pts, axis=1).max(axis=1) <= 1e-12 * view.scale
        assert view.h_uu.tobytes() == np.ascontiguousarray(want_uu).tobytes()
        assert view.h_vv.tobytes() == np.ascontiguousarray(want_vv).tobytes()
        np.testing.assert_array_equal(view.fine_collapsed, collapsed)
        assert ctx.all_defined == bool(ctx._ok.all()) == (name == "bicubic")
        assert ctx.h_uu.tobytes() == adaptive._fill_undefined(ctx._h_uu, ctx._ok).tobytes()
        assert (name == "bicubic") or collapsed.any() or ctx.fine_collapsed.any()


def test_default_threads_reads_the_core_count_once(monkeypatch):
    import os

    from tessellator import api

    calls = []

    def count():
        calls.append(1)
        return 3

    monkeypatch.setattr(api, "_DEFAULT_THREADS", None)
    monkeypatch.setattr(os, "cpu_count", count)
    assert [api.default_threads() for _ in range(3)] == [3, 3, 3]
    assert len(calls) == 1
    monkeypatch.setattr(api, "_DEFAULT_THREADS", None)
    monkeypatch.setattr(os, "cpu_count", lambda: 64)
    assert api.default_threads() == 8  # capped
    monkeypatch.setattr(api, "_DEFAULT_THREADS", None)
    monkeypatch.setattr(os, "cpu_count", lambda: None)
    assert api.default_threads() == 1


def test_breaks_and_scale_equal_the_surface_methods_bitwise():
    """The compiled breaks-and-box pass against ``NurbsSurface.breakpoints`` and
    ``scale`` (numpy) on every study and free-form shape, on random clamped and
    unclamped knot vectors with repeats, and on unsorted knots (numpy's route)."""
    from tessellator import STUDY_SHAPES, adaptive
    from tessellator.freeform import FREEFORM_SHAPES
    from tessellator.surface import NurbsSurface, as_surfaces

    def check(s):
        got = adaptive.breaks_and_scale(s)
        want = (s.breakpoints("u"), s.breakpoints("v"), s.scale())
        assert got[0].tobytes() == want[0].tobytes() and got[1].tobytes() == want[1].tobytes()
        assert got[2].hex() == want[2].hex()

    for make in {**STUDY_SHAPES, **FREEFORM_SHAPES}.values():
        for s in as_surfaces(make()):
            check(s)
    rng = np.random.default_rng(7)
    built = 0
    for trial in range(40):
        p, q = int(rng.integers(1, 4)), int(rng.integers(1, 4))
        n_u, n_v = p + 1 + int(rng.integers(0, 5)), q + 1 + int(rng.integers(0, 5))
        knots = []
        for deg, n in ((p, n_u), (q, n_v)):
            k = np.sort(np.round(rng.uniform(-1, 2, n + deg + 1), 1))  # repeats
            if trial % 2:  # clamped
                k[: deg + 1], k[-deg - 1 :] = k[deg], k[-deg - 1]
            knots.append(k)
        cp = rng.normal(size=(n_u, n_v, 3)) * 10.0 ** rng.integers(-3, 3)
        try:
            s = NurbsSurface(p, q, knots[0], knots[1], cp, np.ones((n_u, n_v)))
        except Exception:  # e.g. an empty span: not a surface
            continue
        check(s)
        built += 1
    assert built >= 20
    # unsorted knots or a NaN: the pass says so (numpy's route is taken)
    one = np.array([0.0, 1.0])
    box = np.zeros((2, 3))
    assert not adaptive._breaks_and_box(np.array([0.0, 2.0, 1.0]), 0.0, 2.0, one, 0.0, 1.0, box)[4]
    assert not adaptive._breaks_and_box(one, 0.0, 1.0, one, 0.0, 1.0, box + np.nan)[4]
    assert adaptive._breaks_and_box(one, 0.0, 1.0, one, 0.0, 1.0, box)[4]
