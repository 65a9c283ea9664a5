"""Global rounds steered by estimates (adaptive._RowBuilder._estimate_rounds).

* the estimate is what certify bounds, sampled: at its sample points it is
  ``|S - M|`` with certify's own map M, so it never exceeds a certified bound of the
  same triangle, and it is the maximum of a dense lattice of ``|S - M|`` at the points
  the lattice shares with it (independent numpy evaluation of the B-spline surface);
* no estimate ends up as a bound: every bound a build returns equals a fresh proof of
  that triangle, is <= eps, and exceeds the distance of densely sampled surface points
  from the triangle's plane; the meter's two-sided distance is within the bound;
* the point of it: at most 1.4 proofs per final triangle on the free-form shapes, and
  no more triangles than the rounds by proofs give (2 % slack), in the same run;
* two-sided builds and congruent-span builds never estimate.
"""

from __future__ import annotations

import numpy as np
import pytest
from test_adaptive_fast import _counting  # the proof-kernel spy (tests/ is on sys.path)

from tessellator import STUDY_SHAPES, adaptive, certify, measure, tessellate
from tessellator.estimate import SAMPLE_BARY, triangle_estimates
from tessellator.evaluate import points
from tessellator.freeform import FREEFORM_SHAPES

SINGLE = ("bicubic", "rational53", "unclamped")


def _lattice(k: int) -> np.ndarray:
    """(m, 3) barycentric points ``(i, j, k - i - j) / k``."""
    return np.array([(i, j, k - i - j) for i in range(k + 1) for j in range(k + 1 - i)]) / k


def _points(surface, uv: np.ndarray) -> np.ndarray:
    """(m, 3) points of the B-spline surface itself (numpy, not its Bezier patches)."""
    return points(surface, uv[:, 0], uv[:, 1])


def _dense_gap(surface, params: np.ndarray, corners: np.ndarray, bary: np.ndarray) -> np.ndarray:
    """(s, T) ``|S - M|`` at barycentric points ``bary`` with certify's quadratic edge map M
    (each edge's t: S at its parameter midpoint projected on the chord, clamped to
    [1/4, 3/4]; written out here from certify's docstring, not from estimate.py)."""
    t = []
    for k, l in ((0, 1), (1, 2), (2, 0)):
        mid = _points(surface, 0.5 * (params[:, k] + params[:, l]))
        chord = corners[:, l] - corners[:, k]
        proj = np.sum((mid - corners[:, k]) * chord, 1) / np.sum(chord * chord, 1)
        t.append(np.clip(proj, 0.25, 0.75))
    t01, t12, t20 = t
    out = np.empty((len(bary), len(params)))
    for s, (b0, b1, b2) in enumerate(bary):
        g0 = b0 * (2 * b0 - 1) + 4 * b0 * b1 * (1 - t01) + 4 * b2 * b0 * t20
        g1 = b1 * (2 * b1 - 1) + 4 * b0 * b1 * t01 + 4 * b1 * b2 * (1 - t12)
        g2 = b2 * (2 * b2 - 1) + 4 * b1 * b2 * t12 + 4 * b2 * b0 * (1 - t20)
        m = g0[:, None] * corners[:, 0] + g1[:, None] * corners[:, 1] + g2[:, None] * corners[:, 2]
        x = b0 * params[:, 0] + b1 * params[:, 1] + b2 * params[:, 2]
        out[s] = np.linalg.norm(_points(surface, x) - m, axis=1)
    return out


def _placement(name: str, eps: float):
    """A builder and its zipped first placement (coarse: many pieces fail there)."""
    builder = adaptive._RowBuilder(adaptive.surface_context(FREEFORM_SHAPES[name]()), eps, 1.1)
    params, xyz, faces, pu, pv, strip, fan = builder.zip_rows(*builder.place())
    tri = ~fan
    return builder, params[faces[tri]], xyz[faces[tri]], pu[tri], pv[tri]


@pytest.mark.parametrize("name", SINGLE)
def test_estimate_is_a_sample_of_what_certify_bounds(name):
    eps = 0.002
    builder, params, corners, pu, pv = _placement(name, eps)
    est = triangle_estimates(builder.patches, pu, pv, params, corners)
    # the tightest certified bound (every triangle split): still >= every |S - M| sample
    bound = certify.triangle_bounds(builder.patches, pu, pv, params, corners, split_above=0.0)
    scale = builder.ctx.scale
    assert np.all(est <= bound * (1 + 1e-9) + 1e-12 * scale)
    # the same numbers as |S - M| on the surface itself at the sample points ...
    gap = _dense_gap(builder.s, params, corners, SAMPLE_BARY)
    np.testing.assert_allclose(est, gap.max(axis=0), rtol=1e-9, atol=1e-12 * scale)
    # ... which a dense lattice (containing them: 1/2, 1/3, 1/6, 2/3 are multiples of 1/12)
    # exceeds only a little on most pieces
    dense = _dense_gap(builder.s, params, corners, _lattice(12)).max(axis=0)
    assert np.all(dense >= est * (1 - 1e-9))
    assert np.quantile(dense / est, 0.5) < 1.05
    # and the bound exceeds it by the Bernstein hull gap only (the ratio the rounds use)
    near = bound <= 1.15 * eps
    assert np.quantile(bound[near] / est[near], 0.5) < 1.1


def test_estimate_of_no_triangle_is_empty():
    builder, params, corners, pu, pv = _placement("bicubic", 0.01)
    out = triangle_estimates(builder.patches, pu[:0], pv[:0], params[:0], corners[:0])
    assert out.shape == (0,)


@pytest.mark.parametrize(("name", "eps"), [(n, 0.01) for n in SINGLE] + [("bicubic", 0.002)])
def test_returned_bounds_are_fresh_proofs_and_the_rounds_prove_less(name, eps, monkeypatch):
    counts = _counting(monkeypatch)
    surface = FREEFORM_SHAPES[name]()
    builder = adaptive._RowBuilder(adaptive.surface_context(surface), eps, 1.1)
    assert builder._estimated()
    mesh = builder.build(10**6)
    proofs = sum(counts)
    assert np.all(mesh.bounds <= eps)
    # every bound is a proof of its own triangle (no cache entry, no estimate)
    keys, _, pu, pv, _ = mesh.proofs
    corners = mesh.params[mesh.faces], mesh.vertices[mesh.faces]
    counts.clear()
    fresh = certify.triangle_bounds(builder.patches, pu, pv, *corners, split_above=eps)
    np.testing.assert_allclose(mesh.bounds, fresh, rtol=1e-12, atol=1e-15 * builder.ctx.scale)
    # the surface over each triangle stays within its bound of the triangle's plane
    params, xyz = corners
    normal = np.cross(xyz[:, 1] - xyz[:, 0], xyz[:, 2] - xyz[:, 0])
    normal /= np.linalg.norm(normal, axis=1)[:, None]
    bary = _lattice(10)
    for b in bary:
        x = np.einsum("c,tcd->td", b, params)
        off = np.abs(np.sum((_points(surface, x) - xyz[:, 0]) * normal, 1))
        assert np.all(off <= mesh.bounds * (1 + 1e-9) + 1e-12 * builder.ctx.scale)
    # the point: few proofs per final triangle, and no more triangles than by proofs
    assert proofs <= 1.4 * len(mesh.faces)
    monkeypatch.setattr(adaptive, "ESTIMATE_ROUNDS", 0)
    by_proofs = adaptive._RowBuilder(adaptive.surface_context(surface), eps, 1.1)
    assert not by_proofs._estimated()
    counts.clear()
    slow = by_proofs.build(10**6)
    assert len(mesh.faces) <= 1.02 * len(slow.faces)
    assert proofs < sum(counts)


@pytest.mark.parametrize("name", ["rational53", "patches32"])
def test_estimated_meshes_are_certified_by_the_meter(name):
    s = FREEFORM_SHAPES[name]()
    mesh = tessellate(s, 0.01)
    assert mesh.stats["certified"] and mesh.stats["error_bound"] <= 0.01
    assert measure(s, mesh, samples=3000, grid=40).hausdorff <= mesh.stats["error_bound"]


def test_two_sided_and_congruent_builds_never_estimate(monkeypatch):
    def fail(*args, **kw):
        raise AssertionError("estimated")

    monkeypatch.setattr(adaptive._RowBuilder, "_estimate_rounds", fail)
    ctx = adaptive.surface_context(FREEFORM_SHAPES["rational53"]())
    two = adaptive._RowBuilder(ctx, 0.01, 1.1, two_sided=True)
    assert not two._estimated()
    assert np.all(two.build(10**6).bounds <= 0.01)
    torus = adaptive._RowBuilder(adaptive.surface_context(STUDY_SHAPES["torus"]()), 0.01, 1.1)
    assert torus.turn and not torus._estimated()
    assert np.all(torus.build(10**6).bounds <= 0.01)
