"""The blossom route of the triangle proof (:mod:`tessellator.certify`, item 1b).

* the restriction tables: every target's weights are >= 0 and sum to 1 (the convex
  combinations the rounding argument rests on);
* affine bounds, whole and split, equal the collocation route (numpy: sampled values,
  the inverse of :func:`certify.lattice`, then :func:`certify.subdivision` of degree n
  on N) on random rational patches;
* closed form: on the paraboloid ``z = (u^2 + v^2) / 2`` the affine error over an acute
  triangle is ``R^2 / 2`` (R the circumradius): the bound lies in [1, 1.3] R^2 / 2 (split:
  [1, 1.08] R^2 / 2);
* brute force: every bound (edge reparametrisation, bubble, split) covers the distance
  of densely sampled surface points to the flat triangle on random rational patches.
"""

from __future__ import annotations

import numpy as np
import pytest
from reference_geometry import barycentric_lattice, distance_to_own_triangles
from test_certify_fast import _reference_affine_bound

from tessellator import certify
from tessellator.evaluate import points
from tessellator.knots import bezier_patches
from tessellator.surface import NurbsSurface


def _random_patch(p: int, q: int, seed: int) -> NurbsSurface:
    """One rational Bezier patch over [0, 1]^2: a wavy sheet, weights in [0.5, 2]."""
    rng = np.random.default_rng(seed)
    gu, gv = np.meshgrid(np.linspace(0, 1, p + 1), np.linspace(0, 1, q + 1), indexing="ij")
    ctrl = np.stack([gu, gv, 0.4 * rng.standard_normal(gu.shape)], axis=-1)
    ctrl[..., :2] += 0.05 * rng.standard_normal(gu.shape + (2,))
    ku = np.array([0.0] * (p + 1) + [1.0] * (p + 1))
    kv = np.array([0.0] * (q + 1) + [1.0] * (q + 1))
    return NurbsSurface(p, q, ku, kv, ctrl, rng.uniform(0.5, 2.0, gu.shape), "random")


def _random_triangles(rng, count: int, size: float) -> np.ndarray:
    """(count, 3, 2) parameter triangles inside [0, 1]^2 of about ``size``."""
    centre = 0.1 + 0.8 * rng.random((count, 1, 2))
    return np.clip(centre + size * (rng.random((count, 3, 2)) - 0.5), 0.0, 1.0)


def _random_case(p: int, q: int, seed: int, count: int, size: float):
    """A random patch, its Bezier patches, triangles on it, their corners, patch indices."""
    s = _random_patch(p, q, seed)
    prm = _random_triangles(np.random.default_rng(seed), count, size)
    cor = points(s, prm[..., 0].ravel(), prm[..., 1].ravel()).reshape(-1, 3, 3)
    return s, bezier_patches(s), prm, cor, np.zeros(count, np.int64)


@pytest.mark.parametrize(("p", "q", "m"), [(2, 2, 2), (3, 3, 3), (5, 3, 2), (1, 4, 1)])
def test_restriction_weights_are_convex(p, q, m):
    bw, bt, pw, pt = certify.restriction_tables(p, q, m)
    d = p + q
    assert bw.min() >= 0 and pw.min() >= 0
    sums = np.zeros((d + 1) * (d + 2) // 2)
    np.add.at(sums, bt.ravel(), bw.ravel())
    np.testing.assert_allclose(sums, 1.0, rtol=1e-14)
    n = d + m
    sums = np.zeros((n + 1) * (n + 2) // 2)
    np.add.at(sums, pt.ravel(), pw.ravel())
    np.testing.assert_allclose(sums, 1.0, rtol=1e-14)


def _collocation_coefficients(bp, prm, cor) -> np.ndarray:
    """(K, 4) Bernstein coefficients of N = A - w L and w (affine L), numpy collocation."""
    from test_certify_fast import _bernstein

    p, q = bp.degree_u, bp.degree_v
    bary, inverse, _ = certify.lattice(p + q + 1)
    x = bary @ prm
    hom = np.einsum("ki,kj,ijc->kc", _bernstein(p, x[:, 0]), _bernstein(q, x[:, 1]), bp.nets[0, 0])
    flat = bary @ cor
    return inverse @ np.concatenate([hom[:, :3] - hom[:, 3:] * flat, hom[:, 3:]], axis=1)


@pytest.mark.parametrize(("p", "q", "seed"), [(2, 2, 1), (3, 2, 2), (5, 3, 3)])
def test_affine_bounds_whole_and_split_match_collocation(p, q, seed):
    _, bp, prm, cor, zero = _random_case(p, q, seed, 30, 0.3)
    whole = certify.triangle_bounds(bp, zero, zero, prm, cor, reparam=False, threads=1)
    split = certify.triangle_bounds(
        bp, zero, zero, prm, cor, reparam=False, split_above=0.0, threads=1
    )
    subs = certify.subdivision(p + q + 1)
    for k in range(len(prm)):
        coef = _collocation_coefficients(bp, prm[k], cor[k])
        assert whole[k] == pytest.approx(_reference_affine_bound(bp, 0, 0, prm[k], cor[k]), 1e-7)
        pieces = np.einsum("jlm,mc->jlc", subs, coef)
        reference = np.max(np.linalg.norm(pieces[..., :3], axis=-1) / pieces[..., 3])
        assert split[k] == pytest.approx(reference, rel=1e-7)
        assert split[k] <= whole[k] * (1 + 1e-12)  # the split is never looser


def test_paraboloid_affine_bound_is_the_closed_form():
    """S = (u, v, (u^2 + v^2) / 2): the affine interpolant's gap at x is (R^2 - |x - c|^2) / 2
    (c, R: circumcentre and radius of the parameter triangle), at most R^2 / 2 over an
    acute triangle (attained at c); S - L has no tangential part, so that is the error."""
    lin = np.array([0.0, 0.5, 1.0])
    sq = np.array([0.0, 0.0, 1.0])
    ctrl = np.empty((3, 3, 3))
    ctrl[..., 0] = lin[:, None]
    ctrl[..., 1] = lin[None, :]
    ctrl[..., 2] = 0.5 * sq[:, None] + 0.5 * sq[None, :]
    knots = np.array([0, 0, 0, 1, 1, 1], float)
    s = NurbsSurface(2, 2, knots, knots.copy(), ctrl, np.ones((3, 3)), "paraboloid")
    bp = bezier_patches(s)
    rng = np.random.default_rng(4)
    prm = _random_triangles(rng, 400, 0.2)
    a, b, c = prm[:, 0], prm[:, 1], prm[:, 2]
    ab, ac, bc = (np.linalg.norm(x, axis=1) for x in (b - a, c - a, c - b))
    cross = np.abs((b - a)[:, 0] * (c - a)[:, 1] - (b - a)[:, 1] * (c - a)[:, 0])
    sides = np.sort(np.stack([ab, ac, bc], 1), axis=1)
    acute = (sides[:, 2] ** 2 < 0.9 * (sides[:, 0] ** 2 + sides[:, 1] ** 2)) & (cross > 1e-4)
    prm = prm[acute]
    assert len(prm) > 50
    radius = (ab * ac * bc / (2 * cross))[acute]
    cor = points(s, prm[..., 0].ravel(), prm[..., 1].ravel()).reshape(-1, 3, 3)
    zero = np.zeros(len(prm), np.int64)
    exact = radius**2 / 2
    # the degree-5 hull gap: measured 1.21..1.25 on the whole triangle, 1.02..1.06 split
    for split_above, gap in ((np.inf, 1.3), (0.0, 1.08)):
        bound = certify.triangle_bounds(
            bp, zero, zero, prm, cor, reparam=False, split_above=split_above, threads=1
        )
        assert np.all(bound >= exact * (1 - 1e-12))
        assert np.all(bound <= gap * exact)


@pytest.mark.parametrize(
    ("p", "q", "seed", "bubble", "split"),
    [
        (2, 2, 5, False, False),
        (3, 3, 6, True, False),
        (5, 3, 7, False, True),
        (4, 2, 8, True, True),
    ],
)
def test_bounds_cover_dense_samples_on_random_rational_patches(p, q, seed, bubble, split):
    s, bp, prm, cor, zero = _random_case(p, q, seed, 60, 0.25)
    kw = {"bubble": bubble, "split_above": 0.0 if split else np.inf, "threads": 1}
    bound = certify.triangle_bounds(bp, zero, zero, prm, cor, **kw)
    affine = certify.triangle_bounds(bp, zero, zero, prm, cor, reparam=False, **kw)
    lam = barycentric_lattice(24)
    x = np.einsum("sk,fkd->fsd", lam, prm)
    on_surface = points(s, x[..., 0].ravel(), x[..., 1].ravel()).reshape(x.shape[:2] + (3,))
    to_flat = distance_to_own_triangles(on_surface, cor).max(axis=1)
    assert np.all(to_flat <= bound * (1 + 1e-9))
    # the affine bound covers |S(x) - L(x)| itself, and is nearly reached somewhere
    gap = np.linalg.norm(on_surface - np.einsum("sk,fkd->fsd", lam, cor), axis=2).max(axis=1)
    assert np.all(gap <= affine * (1 + 1e-9))
    assert np.max(gap / affine) >= 0.75


@pytest.mark.parametrize(("p", "q", "seed"), [(3, 3, 3), (5, 3, 4)])
def test_bounds_shrink_with_the_error_like_h_squared(p, q, seed):
    """Triangles scaled about fixed centres by h = 0.05, 0.025, 0.0125: every bound
    covers the densely sampled error, the affine bound stays within the hull factor of
    it (measured 1.11 .. 1.16 here) and falls 3x .. 5x per halving (O(h^2)); split once,
    the bound is within a few per cent of the sampled error (median)."""
    s = _random_patch(p, q, seed)
    bp = bezier_patches(s)
    rng = np.random.default_rng(seed)
    centre = 0.2 + 0.6 * rng.random((20, 1, 2))
    shape = rng.random((20, 3, 2)) - 0.5
    lam = barycentric_lattice(20)
    zero = np.zeros(20, np.int64)
    previous = None
    for h in (0.05, 0.025, 0.0125):
        prm = centre + h * shape
        cor = points(s, prm[..., 0].ravel(), prm[..., 1].ravel()).reshape(-1, 3, 3)
        x = np.einsum("sk,fkd->fsd", lam, prm)
        on = points(s, x[..., 0].ravel(), x[..., 1].ravel()).reshape(x.shape[:2] + (3,))
        gap = np.linalg.norm(on - np.einsum("sk,fkd->fsd", lam, cor), axis=2).max(axis=1)
        to_flat = distance_to_own_triangles(on, cor).max(axis=1)
        affine = certify.triangle_bounds(bp, zero, zero, prm, cor, reparam=False, threads=1)
        split = certify.triangle_bounds(bp, zero, zero, prm, cor, split_above=0.0, threads=1)
        assert np.all(gap <= affine) and np.all(to_flat <= split)
        assert np.all(affine <= 1.3 * gap)
        assert np.median(split / to_flat) <= 1.06
        if previous is not None:
            assert np.all((previous / affine > 3.0) & (previous / affine < 5.0))
        previous = affine


@pytest.mark.parametrize(
    ("reparam", "bubble", "m"), [(False, False, 1), (True, False, 2), (True, True, 3)]
)
def test_plane_bound_is_exactly_the_stated_rounding_allowance(reparam, bubble, m):
    """An affinely parametrised plane: S - L o psi is 0 in exact arithmetic, so the bound
    is the module docstring's allowance itself, ``rounding (amax + wmax mmax) / (1 -
    rounding wmax) (1 + 8 u)`` with ``rounding = 64 u' + (5 (p + q) + 2 (K_p + K_q) +
    K_m + 24) u'`` (u' = 2.2e-16), plus the computed coefficients' own noise (a few u'
    of the net: measured < 5 % of it). Halving any part of it fails this."""
    p, q = 3, 2
    origin, a, b = np.array([2.0, -1.0, 3.0]), np.array([1.0, 0.5, -0.3]), np.array([0.2, 1.5, 0.4])
    gu, gv = np.meshgrid(np.linspace(0, 1, p + 1), np.linspace(0, 1, q + 1), indexing="ij")
    ctrl = origin + gu[..., None] * a + gv[..., None] * b
    ku = np.array([0.0] * (p + 1) + [1.0] * (p + 1))
    kv = np.array([0.0] * (q + 1) + [1.0] * (q + 1))
    s = NurbsSurface(p, q, ku, kv, ctrl, np.ones(gu.shape), "plane")
    bp = bezier_patches(s)
    prm = _random_triangles(np.random.default_rng(3), 40, 0.3)
    cor = points(s, prm[..., 0].ravel(), prm[..., 1].ravel()).reshape(-1, 3, 3)
    zero = np.zeros(len(prm), np.int64)
    bound = certify.triangle_bounds(bp, zero, zero, prm, cor, reparam=reparam, bubble=bubble)
    u = np.finfo(float).eps
    k = [(e + 1) * (e + 2) // 2 for e in (p, q, m)]
    rounding = 64 * u + (5 * (p + q) + 2 * (k[0] + k[1]) + k[2] + 24) * u
    amax = np.abs(ctrl).max(axis=(0, 1)).sum()  # wmax = 1: every weight is 1
    mmax = np.abs(cor).max(axis=1).sum(axis=1)  # M's coefficients: convex in the corners
    allowance = rounding * (amax + mmax) / (1 - rounding) * (1 + 8 * u)
    assert np.all(bound >= allowance * (1 - 1e-9))
    assert np.all(bound <= allowance * 1.05)
