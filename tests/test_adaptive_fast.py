"""The adaptive builder's shortcuts give the meshes of the slow routes they replace.

* calibration sample reuse: when the calibration keeps the size field, the first
  round zips the same placement again and the sampled pieces keep their proofs; the
  mesh (parameters, faces, bounds) is the one built without the reuse, with fewer
  proofs.
* round cache: pieces a later round zips with the same corners keep their proof; the
  mesh is the one built proving every piece of every round, and every kept bound is
  the bound a fresh proof of that triangle gives.
* congruent spans: on a surface of revolution whose four v-spans are exact quarter
  turns of each other, congruent pieces share one proof; fresh proofs of every piece
  agree with the shared bounds (to rounding) and are within eps; sharing saves proofs
  and costs at most 10 % more triangles (the measured chaotic spread is 6.6 %).
* context reuse: the full placement context takes the direction choice's coarse rows;
  its arrays are bitwise those sampled from scratch; the kept sample parameters are
  bitwise span_params' (copies).
"""

from __future__ import annotations

import numpy as np
import pytest

from tessellator import STUDY_SHAPES, adaptive, certify, measure
from tessellator.freeform import FREEFORM_SHAPES


def _counting(monkeypatch) -> list[int]:
    """Triangles proven per call of the proof kernel (a spy on adaptive's import)."""
    counts: list[int] = []
    real = adaptive.triangle_bounds

    def spy(*args, **kw):
        counts.append(len(args[3]))
        return real(*args, **kw)

    monkeypatch.setattr(adaptive, "triangle_bounds", spy)
    return counts


@pytest.mark.parametrize(("shape", "eps"), [("rational53", 0.01), ("rational53", 0.002)])
def test_calibration_sample_keeps_its_proofs(shape, eps, monkeypatch):
    # the calibration by proofs (two-sided and congruent-span builds; one-sided free-form
    # builds calibrate by estimates, tests/test_adaptive_rounds.py)
    monkeypatch.setattr(adaptive, "ESTIMATE_ROUNDS", 0)
    counts = _counting(monkeypatch)
    kept = []
    real_calibrate = adaptive._RowBuilder._calibrate

    def watched(self, *args):
        rescaled, sample = real_calibrate(self, *args)
        kept.append(sample is not None)
        return rescaled, sample

    monkeypatch.setattr(adaptive._RowBuilder, "_calibrate", watched)
    fast, flip = adaptive.adaptive_rows(FREEFORM_SHAPES[shape](), eps, 10**6)
    fast_proofs = sum(counts)
    assert kept == [True]  # this case keeps the size field: the reuse happens

    def without_reuse(self, *args):
        return real_calibrate(self, *args)[0], None

    monkeypatch.setattr(adaptive._RowBuilder, "_calibrate", without_reuse)
    counts.clear()
    slow, flip_slow = adaptive.adaptive_rows(FREEFORM_SHAPES[shape](), eps, 10**6)
    assert flip == flip_slow
    np.testing.assert_array_equal(fast.params, slow.params)
    np.testing.assert_array_equal(fast.faces, slow.faces)
    np.testing.assert_array_equal(fast.bounds, slow.bounds)
    assert fast_proofs < sum(counts)
    assert np.all(fast.bounds <= eps)


def test_reused_calibration_mesh_is_certified_by_the_meter():
    from tessellator import tessellate

    s = FREEFORM_SHAPES["rational53"]()
    mesh = tessellate(s, 0.01)
    assert mesh.stats["certified"]
    assert measure(s, mesh, samples=4000).hausdorff <= mesh.stats["error_bound"]


def _row_edges_numpy(u_lines, params, xyz, faces, strip):
    """The numpy route :func:`adaptive._row_edges` replaced (kept as the reference)."""
    corners = params[faces]
    on_low = corners[:, :, 0] == u_lines[strip][:, None]
    low_edge = on_low.sum(axis=1) == 2
    pair = np.where(low_edge[:, None], on_low, ~on_low)
    e = np.nonzero(pair)[1].reshape(-1, 2)
    ia = np.take_along_axis(faces, e[:, :1], 1)[:, 0]
    ib = np.take_along_axis(faces, e[:, 1:], 1)[:, 0]
    apex_i = 3 - e.sum(axis=1)
    apex = xyz[np.take_along_axis(faces, apex_i[:, None], 1)[:, 0]]
    a, b = xyz[ia], xyz[ib]
    ab = b - a
    t = np.clip(
        np.einsum("ij,ij->i", apex - a, ab) / np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-300),
        0,
        1,
    )
    height = np.linalg.norm(apex - (a + t[:, None] * ab), axis=1)
    along = np.linalg.norm(ab, axis=1) >= 1.15 * height
    row = np.where(low_edge, strip, strip + 1)
    return along, row, np.stack([params[ia, 1], params[ib, 1]], 1)


@pytest.mark.parametrize(("shape", "eps"), [("sphere", 0.01), ("hourglass", 0.002)])
def test_row_edges_kernel_matches_the_numpy_route(shape, eps):
    """Every piece of a placement (fans at the sphere's poles included)."""
    from tessellator import STUDY_SHAPES

    b = adaptive._RowBuilder(adaptive.surface_context(STUDY_SHAPES[shape]()), eps, 1.1)
    u_lines, rows, collapsed = b.place()
    params, xyz, faces, _, _, strip, fan = b.zip_rows(u_lines, rows, collapsed)
    assert fan.any()  # pole fans are pieces too
    fast = adaptive._row_edges(u_lines, params, xyz, faces, strip)
    slow = _row_edges_numpy(u_lines, params, xyz, faces, strip)
    for got, want in zip(fast, slow, strict=True):
        np.testing.assert_array_equal(got, want)
    assert 0 < fast[0].sum() < len(faces)  # both refinement kinds occur


def _place_numpy(b: adaptive._RowBuilder):
    """The numpy route of :meth:`adaptive._RowBuilder.place` (one-sided) that the compiled
    passes replaced (kept as the reference)."""
    c = b.ctx
    h_u, h_v = b._sizes()
    density_u = (c.sqrt_e / np.maximum(h_u, 1e-300)).max(axis=1)
    forced_u = np.concatenate([b.forced.get("v0", []), b.forced.get("v1", [])])
    u_lines = adaptive._constrained(c.u_fine, density_u, b.u_breaks, forced_u)
    collapsed = c.collapsed(u_lines)
    k = np.clip(np.searchsorted(c.u_fine, u_lines) - 1, 0, len(c.u_fine) - 2)
    t = ((u_lines - c.u_fine[k]) / (c.u_fine[k + 1] - c.u_fine[k]))[:, None]
    sqrt_g = (1 - t) * c.sqrt_g[k] + t * c.sqrt_g[k + 1]
    hv = np.minimum(h_v[k], h_v[k + 1])
    density_v = sqrt_g / np.maximum(hv, 1e-300)
    rows = [
        b.v_breaks.copy() if col else adaptive._equidistribute(c.v_fine, d, b.v_breaks, 1.0)
        for col, d in zip(collapsed, density_v, strict=True)
    ]
    for side, index in (("u0", 0), ("u1", -1)):
        if side in b.forced and not collapsed[index]:
            rows[index] = adaptive._constrained(
                c.v_fine, density_v[index], b.v_breaks, b.forced[side]
            )
    b._sync_seam(rows)
    return u_lines, rows, collapsed


@pytest.mark.parametrize("shape", ["sphere", "torus", "hourglass", "bicubic", "unclamped"])
@pytest.mark.parametrize("forced", [False, True])
def test_compiled_placement_matches_the_numpy_route(shape, forced):
    """Bit for bit, on the first placement and after a correction (a raised region);
    also with boundary vertices forced onto all four sides (other patches' vertices)."""
    from tessellator import STUDY_SHAPES

    surfaces = {**STUDY_SHAPES, **FREEFORM_SHAPES}
    for eps in (0.01, 0.002):
        ctx = adaptive.surface_context(surfaces[shape]())
        sides = {}
        if forced:
            (u0, u1), (v0, v1) = ctx.s.domain_u, ctx.s.domain_v
            rng = np.random.default_rng(1)
            sides = {"u0": rng.uniform(v0, v1, 5), "u1": rng.uniform(v0, v1, 3)}
            sides |= {"v0": rng.uniform(u0, u1, 4), "v1": rng.uniform(u0, u1, 2)}
        b = adaptive._RowBuilder(ctx, eps, 1.1, sides)
        b.turn = 0  # the numpy route has no periodic spans (tested on their own)
        for _ in range(2):
            fast = b.place()
            slow = _place_numpy(b)
            np.testing.assert_array_equal(fast[0], slow[0])
            np.testing.assert_array_equal(fast[2], slow[2])
            assert len(fast[1]) == len(slow[1])
            for got, want in zip(fast[1], slow[1], strict=True):
                np.testing.assert_array_equal(got, want)
            # a correction: denser rows in one corner of the fine grid
            b.corr_v[: b.corr_v.shape[0] // 3, : b.corr_v.shape[1] // 2] *= 1.7
            b.corr_u[b.corr_u.shape[0] // 2 :, :] *= 1.3


def _no_cache(cache_keys, cache_hashes, keys, hashes):
    """:func:`adaptive._lookup` that knows nothing: every piece of every round is proven."""
    return np.zeros(len(keys), dtype=bool), np.zeros(len(keys), dtype=np.int64)


@pytest.mark.parametrize(("shape", "eps"), [("sphere", 0.002), ("hourglass", 0.01)])
def test_round_cache_gives_the_uncached_mesh_with_fewer_proofs(shape, eps, monkeypatch):
    """Pieces a later round zips with the same corners keep their proof (same surface, same
    corners: the same bound). The mesh is the one built proving every piece of every round,
    with fewer proofs, and every kept bound equals a fresh proof of its triangle."""
    from tessellator import STUDY_SHAPES

    counts = _counting(monkeypatch)
    monkeypatch.setattr(adaptive, "quarter_turn", lambda *args: 0)  # this cache alone
    # proven global rounds (without congruent spans the rounds would run on estimates and
    # prove only their last placement: nothing left for this cache to keep)
    monkeypatch.setattr(adaptive, "ESTIMATE_ROUNDS", 0)
    builder = adaptive._RowBuilder(adaptive.surface_context(STUDY_SHAPES[shape]()), eps, 1.1)
    fast = builder.build(10**6)
    fast_proofs = sum(counts)
    assert fast.rounds >= 2  # rounds after the first: the cache is used
    monkeypatch.setattr(adaptive, "_lookup", _no_cache)
    counts.clear()
    builder = adaptive._RowBuilder(adaptive.surface_context(STUDY_SHAPES[shape]()), eps, 1.1)
    slow = builder.build(10**6)
    np.testing.assert_array_equal(fast.params, slow.params)
    np.testing.assert_array_equal(fast.faces, slow.faces)
    np.testing.assert_array_equal(fast.bounds, slow.bounds)
    assert fast_proofs < 0.8 * sum(counts)
    # independent of either build's bookkeeping: prove the final triangles afresh
    tri, fresh = _fresh_bounds(builder, fast, eps)
    np.testing.assert_array_equal(fast.bounds[tri], fresh)
    assert np.all(fast.bounds <= eps)


def _fresh_bounds(builder, mesh, eps, patches=None, flip=False):
    """Every non-fan piece of ``mesh`` proven afresh (no cache, no sharing); ``patches``
    (default the builder's) and ``flip``: a mesh returned in its surface's (u, v) after
    a transposed build (its proofs keep the builder's patch indices)."""
    keys, _, pu, pv, _ = mesh.proofs
    tri = keys[:, 15] == 0.0
    corners = mesh.faces[tri]
    iu, iv = (pv, pu) if flip else (pu, pv)
    return tri, certify.triangle_bounds(
        builder.patches if patches is None else patches,
        iu[tri],
        iv[tri],
        mesh.params[corners],
        mesh.vertices[corners],
        split_above=eps,
        estimate_above=adaptive.ESTIMATE_ABOVE,
        threads=1,
    )


def test_quarter_turn_finds_the_study_shapes_and_nothing_else():
    from types import SimpleNamespace

    from tessellator import STUDY_SHAPES

    for name in ("sphere", "torus", "hourglass", "bullet"):
        ctx = adaptive.surface_context(STUDY_SHAPES[name]())
        assert adaptive.quarter_turn(ctx.patches, ctx.v_breaks) != 0, name
        nets = ctx.patches.nets.copy()
        nets[0, 2, 1, 1, 0] += 1e-9  # one control point of the third span moved
        assert adaptive.quarter_turn(SimpleNamespace(nets=nets), ctx.v_breaks) == 0
        assert adaptive.quarter_turn(ctx.patches, ctx.v_breaks * 1.1 + 0.1) == 0
    for name in ("rational53", "bicubic"):
        ctx = adaptive.surface_context(FREEFORM_SHAPES[name]())
        assert adaptive.quarter_turn(ctx.patches, ctx.v_breaks) == 0, name


@pytest.mark.parametrize(
    ("shape", "eps"), [("sphere", 0.002), ("hourglass", 0.01), ("torus", 0.01)]
)
def test_congruent_pieces_share_proofs_that_fresh_proofs_confirm(shape, eps, monkeypatch):
    from tessellator import STUDY_SHAPES

    counts = _counting(monkeypatch)
    builder = adaptive._RowBuilder(adaptive.surface_context(STUDY_SHAPES[shape]()), eps, 1.1)
    assert builder.turn != 0
    mesh = builder.build(10**6)
    shared_proofs = sum(counts)
    # the rows are exactly periodic: every span has the same offsets from its break
    b = builder.v_breaks
    u_lines, rows, collapsed = mesh.structure
    for row, col in zip(rows, collapsed, strict=True):
        if not col:
            local = [row[(row >= b[k]) & (row < b[k + 1])] - b[k] for k in range(4)]
            for part in local[1:]:
                np.testing.assert_array_equal(part, local[0])
    # the claim itself: every piece's bound, shared or not, is the bound a fresh proof of
    # that very piece gives (the kernel's own rounding, inside its allowance, differs
    # between congruent copies), and every one is within eps: the mesh is certified
    tri, fresh = _fresh_bounds(builder, mesh, eps)
    assert tri.sum() > 0.9 * len(tri)  # (fan pieces have their own, unshared proof)
    np.testing.assert_allclose(mesh.bounds[tri], fresh, rtol=0, atol=1e-12 * builder.ctx.scale)
    assert np.all(fresh <= eps)
    assert np.all(mesh.bounds <= eps)
    monkeypatch.setattr(adaptive, "quarter_turn", lambda *args: 0)
    monkeypatch.setattr(adaptive, "ESTIMATE_ROUNDS", 0)  # the same rounds, only unshared
    counts.clear()
    plain = adaptive._RowBuilder(adaptive.surface_context(STUDY_SHAPES[shape]()), eps, 1.1)
    unshared = plain.build(10**6)
    assert shared_proofs < 0.5 * sum(counts)  # the sharing happens, and saves proofs
    # and costs few triangles. Refinement is chaotic: eps * (1 + d), d = +-1e-7 .. 1e-3,
    # moved the unshared torus (eps 0.01) between 1,404 and 1,510 triangles (shared:
    # 1,432 .. 1,496), the ratio between 0.99 and 1.066 (torus eps 0.005: 0.94 .. 1.05;
    # sphere, hourglass: 1.000 +- 0.001), so 1.02 failed on 1e-7 changes of a bound;
    # 1.10 is above that spread and fails on real extra points (doubled rows: ~1.5-2x)
    assert len(mesh.faces) <= 1.10 * len(unshared.faces)


def test_shared_proofs_mesh_is_certified_by_the_meter():
    from tessellator import STUDY_SHAPES, tessellate

    s = STUDY_SHAPES["hourglass"]()
    mesh = tessellate(s, 0.01)
    assert mesh.stats["certified"]
    assert measure(s, mesh, samples=4000).hausdorff <= mesh.stats["error_bound"]


@pytest.mark.parametrize("name", ["bicubic", "rational53", "sphere", "hourglass"])
def test_full_context_from_the_choice_grid_is_bitwise_the_sampled_one(name):
    """The placement context that takes every 4th row from the direction choice's coarse
    grid (``_Context._reuse``) holds bitwise the arrays of one sampled from scratch."""
    make = {**STUDY_SHAPES, **FREEFORM_SHAPES}[name]
    s = make()
    s._cache["adaptive_choice"] = adaptive._Context(s, per_span=16, across=1)
    reused = adaptive.surface_context(s)
    fresh = adaptive._Context(make())
    fields = ("pts", "sqrt_e", "sqrt_g", "_h_uu", "_h_vv", "_ok", "k1", "k2", "du_len")
    for field in fields + ("dv_len", "fine_collapsed", "h_uu", "h_vv"):
        np.testing.assert_array_equal(getattr(reused, field), getattr(fresh, field), field)


def test_kept_fine_params_are_span_params_and_read_only():
    """The contexts' kept sample parameters (``_fine_params``) are bitwise
    :func:`span_params` of the same breaks and count, and writable copies (the kept
    array is not changed through them)."""
    from tessellator.knots import span_params

    rng = np.random.default_rng(4)
    for _ in range(50):
        digits = int(rng.integers(1, 9))
        breaks = np.unique(np.round(rng.uniform(-2, 5, rng.integers(2, 7)), digits))
        if len(breaks) < 2:
            continue
        count = int(rng.integers(1, 70))
        got = adaptive._fine_params(breaks, count)
        assert got.tobytes() == span_params(breaks, count).tobytes()
        assert got.flags.writeable and got.flags.c_contiguous
        got[0] = np.nan  # a copy: the kept array is not changed through it
        again = adaptive._fine_params(breaks.copy(), count)
        assert again.tobytes() == span_params(breaks, count).tobytes()


def test_constrained_placement_is_bitwise_the_numpy_route():
    """The compiled forced-value placement (``_constrained``) gives bitwise the points
    of the numpy route it replaced (unique, union1d, interp, then _equidistribute), on
    random samples, densities, breaks and forced values (duplicates, values outside
    the range and values equal to samples included)."""
    rng = np.random.default_rng(0)
    for _ in range(500):
        breaks = np.union1d(np.round(rng.uniform(0, 3, rng.integers(1, 5)), 3), [0.0, 3.0])
        x = np.union1d(np.linspace(0, 3, rng.integers(5, 60)), breaks)
        density = rng.uniform(0, 20, len(x)) * (rng.random() < 0.9)
        forced = rng.uniform(-0.5, 3.5, rng.integers(1, 12))
        forced = np.concatenate([forced, x[rng.integers(0, len(x), 3)], forced[:2]])
        extra = np.unique(np.clip(forced, breaks[0], breaks[-1]))
        xs = np.union1d(x, extra)
        want = adaptive._equidistribute(
            xs, np.interp(xs, x, density), np.union1d(breaks, extra), 1.0, adaptive.FORCED_SLACK
        )
        np.testing.assert_array_equal(adaptive._constrained(x, density, breaks, forced), want)
