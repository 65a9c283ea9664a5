"""The Python steps around one patch's adaptive build that skip or share work give what
the plain routes give: a single clamped Bezier patch's patches (against the general
knot-insertion extraction, knots._extracted), the transposed surface's homogeneous net
(against computing it), the eval_args shared by one surface's contexts and derived for
its transposed views (against bezier_eval.eval_args), the contexts' grids (against their
samples), the builder's forced arrays (against the concatenation), the
flip back (against fancy indexing) and the all-proven tests (NaN bounds fail as with
``np.all(bounds <= eps)``)."""

import numpy as np
import pytest

from tessellator import STUDY_SHAPES, adaptive
from tessellator.bezier_eval import eval_args
from tessellator.freeform import FREEFORM_SHAPES
from tessellator.knots import _extracted
from tessellator.surface import NurbsSurface

SHAPES = {**STUDY_SHAPES, **FREEFORM_SHAPES}


def _same(a: np.ndarray, b: np.ndarray) -> None:
    assert a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()
    assert b.flags.c_contiguous and b.flags.writeable


def _surfaces() -> list[NurbsSurface]:
    rng = np.random.default_rng(3)
    one = NurbsSurface(  # one clamped patch on [0.5, 2] x [-1, 3], degrees 2 x 4
        2,
        4,
        np.array([0.5] * 3 + [2.0] * 3),
        np.array([-1.0] * 5 + [3.0] * 5),
        rng.standard_normal((3, 5, 3)),
        rng.uniform(0.5, 2.0, (3, 5)),
    )
    many = SHAPES["patches32"]()
    return [SHAPES["rational53"](), SHAPES["bicubic"](), SHAPES["unclamped"](), one, *many[:4]]


def test_surface_patches_are_bezier_patches_bitwise():
    for s in _surfaces():
        want = _extracted(s)  # the general extraction, knot insertion
        got = adaptive.surface_patches(s)
        for a, b in zip(
            (want.nets, want.u_intervals, want.v_intervals),
            (got.nets, got.u_intervals, got.v_intervals),
            strict=True,
        ):
            _same(a, b)
        assert adaptive.surface_patches(s) is got  # kept


def test_transposed_homogeneous_net_is_computed_bitwise():
    for s in _surfaces():
        t = adaptive.transpose_of(s)
        fresh = adaptive.transpose(s)  # no cache: homogeneous from its own arrays
        _same(fresh.homogeneous, t._cache["pw"])


def test_contexts_of_one_surface_share_eval_args():
    s = SHAPES["bicubic"]()
    mesh, flip = adaptive.adaptive_rows(s, 0.05, 10**6)
    coarse = s._cache["adaptive_choice"]
    for view in (coarse, coarse.transposed()):
        fine = adaptive.surface_context(view.s)
        assert view.eval_args() is fine.eval_args()
        for a, b in zip(eval_args(view.patches), view.eval_args(), strict=True):
            assert a.tobytes() == b.tobytes() and a.shape == b.shape
    # another surface object (equal values): its own tuple, of its own patches
    other = adaptive.surface_context(SHAPES["bicubic"]())
    assert other.eval_args() is not coarse.eval_args()
    assert other.eval_args()[0] is other.patches.nets


def test_transposed_views_derive_eval_args_and_grids_bitwise():
    # a view's eval_args are its source's arrays swapped; its grid copies its transposed
    # samples, a sampled context's grid holds its own arrays (all C-contiguous float64)
    for s in _surfaces():
        coarse = adaptive._Context(s, per_span=adaptive._CHOICE_SAMPLES, across=1)
        view = coarse.transposed()
        for a, b in zip(eval_args(view.patches), view.eval_args(), strict=True):
            assert a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()
            assert b.flags.c_contiguous
        for ctx in (coarse, view, adaptive.surface_context(s)):
            got = ctx.grid()[0]
            want = (ctx.sqrt_e, ctx.sqrt_g, ctx.du_len, ctx.dv_len, ctx.u_fine, ctx.v_fine)
            for a, b in zip(want, (*got[:2], *got[4:]), strict=True):
                _same(np.ascontiguousarray(a, np.float64), b)
                assert ctx._view or b is a


def test_forced_arrays_are_the_concatenated_sides():
    ctx = adaptive.surface_context(SHAPES["rational53"]())
    rng = np.random.default_rng(5)
    sides = {k: np.sort(rng.uniform(0.1, 0.9, n)) for k, n in (("v0", 3), ("v1", 2), ("u0", 4))}
    for keys in (("v0",), ("v1", "u0"), ("v0", "v1"), ("v0", "v1", "u0"), ("u0",)):
        forced = {k: sides[k] for k in keys}
        got = adaptive._RowBuilder(ctx, 0.01, 1.1, forced)._forced_arrays
        v = [forced[k] for k in ("v0", "v1") if k in forced]
        want = (
            np.concatenate(v) if v else np.empty(0),
            forced.get("u0", np.empty(0)),
            np.empty(0),
        )
        for a, b in zip(want, got, strict=True):
            assert b.dtype == np.float64 and b.flags.c_contiguous
            assert a.tobytes() == b.tobytes()


def test_correction_fields_are_separate_ones():
    ctx = adaptive.surface_context(SHAPES["rational53"]())
    b = adaptive._RowBuilder(ctx, 0.01, 1.1)
    assert b.corr_u.shape == ctx.h_uu.shape and b.corr_v.shape == ctx.h_vv.shape
    assert b.corr_u.flags.c_contiguous and b.corr_v.flags.c_contiguous
    assert (b.corr_u == 1.0).all() and (b.corr_v == 1.0).all()
    b.corr_u[0, 0] = 2.0
    assert b.corr_v[0, 0] == 1.0


def test_the_flip_back_is_the_fancy_indexed_faces():
    s = SHAPES["rational53"]()
    mesh, flip = adaptive.adaptive_rows(s, 0.01, 10**6, transposed=True)
    raw = adaptive._RowBuilder(
        adaptive.surface_context(adaptive.transpose_of(SHAPES["rational53"]())), 0.01, 1.1
    ).build(10**6)
    assert flip and mesh.faces.flags.c_contiguous
    np.testing.assert_array_equal(mesh.faces, raw.faces[:, [0, 2, 1]])
    np.testing.assert_array_equal(mesh.params, raw.params[:, ::-1])


@pytest.mark.parametrize(
    "first, calls, accepted",
    [
        ("nan", 1, False),  # NaN fails no test against eps: kept by build, refused after
        # one bound over eps: refined (a max test alone would stop here), the next proofs
        # pass, and the NaN piece, unchanged, keeps its bound: refused after
        ("nan_and_over", 2, False),
        ("under", 1, True),
    ],
)
def test_nan_bounds_fail_as_with_np_all(monkeypatch, first, calls, accepted):
    proofs = []
    real = adaptive.triangle_bounds

    def bounds(*args, **kwargs):
        got = real(*args, **kwargs)
        proofs.append(len(got))
        if len(proofs) == 1 and first != "under":
            got = np.zeros_like(got)
            got[0] = np.nan
            if first == "nan_and_over":
                got[-1] = 2.0
        return np.minimum(got, 0.005) if len(proofs) > 1 or first == "under" else got

    monkeypatch.setattr(adaptive, "triangle_bounds", bounds)
    s = SHAPES["rational53"]()
    if accepted:
        mesh, _ = adaptive.adaptive_rows(s, 0.01, 10**6, transposed=False)
        assert (mesh.bounds <= 0.01).all()
    else:
        with pytest.raises(adaptive.NotConverged):
            adaptive.adaptive_rows(s, 0.01, 10**6, transposed=False)
    assert len(proofs) == calls
