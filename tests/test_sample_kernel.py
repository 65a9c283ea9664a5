"""The placement sample kernel (tessellator.adaptive.grid_samples) against the
independent matrix evaluation of tessellator.evaluate and the numpy metric."""

from __future__ import annotations

import numpy as np
import pytest

from tessellator import STUDY_SHAPES
from tessellator.adaptive import _raw_metric, grid_samples
from tessellator.evaluate import grid_derivatives
from tessellator.freeform import FREEFORM_SHAPES

SHAPES = {**STUDY_SHAPES, **FREEFORM_SHAPES}


@pytest.mark.parametrize("name", ["sphere", "hourglass", "bicubic", "rational53", "unclamped"])
def test_grid_samples_match_matrix_evaluation(name):
    s = SHAPES[name]()
    (u0, u1), (v0, v1) = s.domain_u, s.domain_v
    u = np.linspace(u0, u1, 37)
    v = np.linspace(v0, v1, 23)
    pts, sqrt_e, sqrt_g, h_uu, h_vv, ok, *_ = grid_samples(s, u, v)
    d = grid_derivatives(s, u, v, 2)
    scale = s.scale()
    np.testing.assert_allclose(pts, d[(0, 0)], atol=1e-12 * scale)
    np.testing.assert_allclose(sqrt_e, np.linalg.norm(d[(1, 0)], axis=-1), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(sqrt_g, np.linalg.norm(d[(0, 1)], axis=-1), rtol=1e-9, atol=1e-12)
    ref_uu, ref_vv, ref_ok = _raw_metric(d)
    assert np.array_equal(ok, ref_ok)
    np.testing.assert_allclose(h_uu[ok], ref_uu[ok], rtol=1e-7, atol=1e-9 * np.abs(ref_uu).max())
    np.testing.assert_allclose(h_vv[ok], ref_vv[ok], rtol=1e-7, atol=1e-9 * np.abs(ref_vv).max())


@pytest.mark.parametrize(
    "name", ["sphere", "hourglass", "bullet", "bicubic", "unclamped", "rational53"]
)
def test_context_from_the_choice_samples_is_bitwise_the_direct_one(name):
    """The fine context that skips the direction choice's coarse rows in the sample
    kernel (``_Context._reuse``) holds bitwise the arrays of one sampled from scratch on a
    fresh surface object (small grids too: the reuse has no size threshold)."""
    from tessellator.adaptive import _CHOICE_SAMPLES, _Context

    s = SHAPES[name]()
    coarse = _Context(s, per_span=_CHOICE_SAMPLES, across=1)
    reused = _Context(s, coarse=coarse)
    assert reused._reuse(coarse) is not None  # the coarse rows are every 4th fine row
    direct = _Context(SHAPES[name]())
    for field in (
        "pts",
        "sqrt_e",
        "sqrt_g",
        "_h_uu",
        "_h_vv",
        "_ok",
        "k1",
        "k2",
        "du_len",
        "dv_len",
        "fine_collapsed",
        "h_uu",
        "h_vv",
        "u_fine",
        "v_fine",
    ):
        a, b = getattr(reused, field), getattr(direct, field)
        assert a.shape == b.shape and a.tobytes() == b.tobytes(), field
    assert (reused.closed_u, reused.closed_v) == (direct.closed_u, direct.closed_v)
    # a coarse grid that is not every k-th row of the fine one is not reused
    odd = _Context(s, per_span=5, across=1)
    assert _Context(s, coarse=odd)._reuse(odd) is None
