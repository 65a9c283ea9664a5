"""The faster proof paths give the numbers of independent slow routes.

* triangle kernel (A and w at all lattice points at once): its affine bound equals
  ``max |C_l| / W_l`` from a plain numpy collocation (tensor Bernstein sums, the
  inverse of :func:`certify.lattice`), and it covers the true error by sampling;
* pole-fan kernel: the numpy route of :mod:`tessellator.bezier` (restrict, product,
  elevate) gives the same bounds;
* proof-cache lookup: exactly the pieces whose 16 key values equal a cached piece's are
  found, also when different keys share a hash;
* multi-patch refits with forced boundary vertices: the vertices are there, the result
  is certified and the meter agrees; patches32 is closed.
"""

from __future__ import annotations

from math import comb

import numpy as np
import pytest

from tessellator import STUDY_SHAPES, adaptive, bezier, certify, measure, tessellate
from tessellator.freeform import FREEFORM_SHAPES
from tessellator.knots import bezier_patches


def _bernstein(deg: int, t: np.ndarray) -> np.ndarray:
    """(len(t), deg + 1) univariate Bernstein values."""
    i = np.arange(deg + 1)
    binom = np.array([comb(deg, k) for k in i], float)
    return binom * t[:, None] ** i * (1 - t[:, None]) ** (deg - i)


def _reference_affine_bound(bp, iu, iv, prm, cor) -> float:
    """max_l |C_l| / W_l of N = A - w L (L affine onto the corners), by numpy."""
    p, q = bp.degree_u, bp.degree_v
    n = p + q + 1
    bary, inverse, _ = certify.lattice(n)
    (u0, u1), (v0, v1) = bp.u_intervals[iu], bp.v_intervals[iv]
    x = bary @ prm
    s = (x[:, 0] - u0) / (u1 - u0)
    r = (x[:, 1] - v0) / (v1 - v0)
    hom = np.einsum("ki,kj,ijc->kc", _bernstein(p, s), _bernstein(q, r), bp.nets[iu, iv])
    flat = bary @ cor
    values = np.concatenate([hom[:, :3] - hom[:, 3:] * flat, hom[:, 3:]], axis=1)
    coef = inverse @ values
    assert np.all(coef[:, 3] > 0)
    return float(np.max(np.linalg.norm(coef[:, :3], axis=1) / coef[:, 3]))


@pytest.mark.parametrize("shape", ["sphere", "hourglass", "rational53", "unclamped"])
def test_triangle_kernel_matches_numpy_collocation(shape):
    surfaces = {**STUDY_SHAPES, **FREEFORM_SHAPES}
    s = surfaces[shape]()
    bp = bezier_patches(s)
    rng = np.random.default_rng(11)
    count = 40
    iu = rng.integers(0, bp.nets.shape[0], count)
    iv = rng.integers(0, bp.nets.shape[1], count)
    lo = np.stack([bp.u_intervals[iu, 0], bp.v_intervals[iv, 0]], 1)
    hi = np.stack([bp.u_intervals[iu, 1], bp.v_intervals[iv, 1]], 1)
    prm = lo[:, None] + rng.random((count, 3, 2)) * (hi - lo)[:, None] * 0.3
    from tessellator.evaluate import points

    cor = points(s, prm[..., 0].ravel(), prm[..., 1].ravel()).reshape(-1, 3, 3)
    fast = certify.triangle_bounds(bp, iu, iv, prm, cor, reparam=False, threads=1)
    slow = np.array(
        [_reference_affine_bound(bp, iu[k], iv[k], prm[k], cor[k]) for k in range(count)]
    )
    # equal up to the rounding allowance (about 1e-14 of the object) and float reordering
    np.testing.assert_allclose(fast, slow, rtol=1e-7, atol=1e-12 * s.scale())
    assert np.all(fast >= slow - 1e-12 * s.scale())  # the allowance only ever adds
    # and the bound covers the true error at random points of each triangle
    lam = rng.dirichlet(np.ones(3), 300)
    for k in range(count):
        x = lam @ prm[k]
        err = np.linalg.norm(points(s, x[:, 0], x[:, 1]) - lam @ cor[k], axis=1)
        assert err.max() <= fast[k] * (1 + 1e-9)


def _reference_fan(bp, patch_u, patch_v, cells, pole, rim, pole_low) -> np.ndarray:
    """The numpy route the fan kernel replaced (tessellator.bezier)."""
    u0, u1 = bp.u_intervals[patch_u, 0], bp.u_intervals[patch_u, 1]
    v0, v1 = bp.v_intervals[patch_v, 0], bp.v_intervals[patch_v, 1]
    su = (cells[:, 0] - u0[:, None]) / (u1 - u0)[:, None]
    sv = (cells[:, 1] - v0[:, None]) / (v1 - v0)[:, None]
    net = bezier.restrict_many(bp.nets[patch_u, patch_v], np.clip(su, 0, 1), np.clip(sv, 0, 1))
    lin = np.empty((cells.shape[0], 2, 2, 3))
    lin[:, 0] = np.where(pole_low[:, None, None], pole[:, None, :], rim)
    lin[:, 1] = np.where(pole_low[:, None, None], rim, pole[:, None, :])
    w = net[..., 3:4]
    m, n = bezier.degree(net)
    numer = bezier.add((1.0, net[..., :3]), (-1.0, bezier.product(w, lin)))
    weight = bezier.elevate(w, m + 1, n + 1)[..., 0]
    return (np.linalg.norm(numer, axis=-1) / weight).max(axis=(1, 2))


@pytest.mark.parametrize("shape", ["sphere", "bullet", "hourglass"])
def test_fan_kernel_matches_the_bezier_route(shape, monkeypatch):
    calls = []
    real = adaptive.fan_bounds

    def spy(*args, **kw):
        calls.append(args)
        return real(*args, **kw)

    monkeypatch.setattr(adaptive, "fan_bounds", spy)
    tessellate(STUDY_SHAPES[shape](), 0.01, threads=1)
    assert calls
    for args in calls:
        fast = certify.fan_bounds(*args, reparam=False)  # the bilinear L of the reference
        slow = _reference_fan(*args)
        np.testing.assert_allclose(fast, slow, rtol=1e-9)
        assert np.all(fast >= slow)  # plus the rounding allowance, never less


def test_cache_lookup_finds_exactly_the_equal_keys():
    rng = np.random.default_rng(5)
    cache_keys = rng.random((500, 16))
    cache_hashes = rng.integers(0, 2**63, 500).astype(np.uint64)
    cache_hashes[10:20] = cache_hashes[9]  # a run of colliding hashes, different keys
    pick = rng.choice(500, 200, replace=False)
    keys = cache_keys[pick].copy()
    hashes = cache_hashes[pick].copy()
    keys[::7, 3] += 1e-12  # same hash, different key: not known
    fresh = rng.random((50, 16))  # keys the cache never saw, on colliding hashes
    keys = np.concatenate([keys, fresh])
    hashes = np.concatenate([hashes, np.full(50, cache_hashes[9])])
    known, index = adaptive._lookup(cache_keys, cache_hashes, keys, hashes)
    brute = np.array([np.any(np.all(cache_keys == k, axis=1)) for k in keys])
    np.testing.assert_array_equal(known, brute)
    np.testing.assert_array_equal(cache_keys[index[known]], keys[known])
    empty = adaptive._lookup(np.empty((0, 16)), np.empty(0, np.uint64), keys, hashes)
    assert not empty[0].any()


def test_refit_with_forced_vertices_keeps_them_and_stays_certified():
    s = STUDY_SHAPES["torus"]()
    eps = 0.01
    rm, flip = adaptive.adaptive_rows(s, eps, 10**6)
    (u0, _), (v0, _) = s.domain_u, s.domain_v
    forced = {"u0": np.array([0.123, 0.456]), "v0": np.array([0.0777])}
    out, flip2 = adaptive.with_forced(s, rm, flip, forced, eps, 10**6)
    assert flip2 == flip
    p = out.params
    for v in forced["u0"]:
        assert np.any((p[:, 0] == u0) & (np.abs(p[:, 1] - v) < 1e-15))
    assert np.any((np.abs(p[:, 0] - 0.0777) < 1e-15) & (p[:, 1] == v0))
    assert np.all(out.bounds <= eps)
    # the old vertices are all still there (only points are added)
    old = {tuple(x) for x in rm.params.tolist()}
    assert old <= {tuple(x) for x in p.tolist()}


@pytest.mark.parametrize("two_sided", [False, True])
def test_patches32_is_closed_and_certified(two_sided):
    s = FREEFORM_SHAPES["patches32"]()
    mesh = tessellate(s, 0.01, two_sided=two_sided)
    tm = mesh.to_trimesh()
    assert tm.is_watertight and tm.euler_number == 2
    assert measure(s, mesh, samples=3000).hausdorff <= mesh.stats["error_bound"] <= 0.01


def _reference_quality(vertices, faces):
    """The numpy route the quality kernel replaced."""
    tri = vertices[faces]
    e = np.stack([tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 1], tri[:, 0] - tri[:, 2]], axis=1)
    length = np.linalg.norm(e, axis=2)
    area2 = np.linalg.norm(np.cross(e[:, 0], -e[:, 2]), axis=1)
    longest = length.max(axis=1)
    degenerate = area2 <= 1e-12 * longest**2
    cos = np.empty((faces.shape[0], 3))
    for k in range(3):
        a, b = -e[:, (k + 2) % 3], e[:, k]
        cos[:, k] = np.einsum("ij,ij->i", a, b) / np.maximum(
            length[:, (k + 2) % 3] * length[:, k], 1e-300
        )
    angles = np.degrees(np.arccos(np.clip(cos, -1, 1)))
    aspect = longest**2 / np.maximum(area2, 1e-300) * (np.sqrt(3) / 2)
    good = ~degenerate
    return {
        "min_angle_deg": float(angles[good].min()),
        "aspect_ratio_p50": float(np.median(aspect[good])),
        "aspect_ratio_p99": float(np.percentile(aspect[good], 99)),
        "aspect_ratio_max": float(aspect[good].max()),
        "degenerate_triangles": int(degenerate.sum()),
    }


def test_triangle_quality_matches_the_numpy_route():
    from tessellator.mesh import triangle_quality

    rng = np.random.default_rng(2)
    vertices = rng.normal(size=(300, 3))
    faces = rng.integers(0, 300, (1000, 3))
    faces[:20, 2] = faces[:20, 1]  # zero-area triangles
    vertices[5] = 0.5 * (vertices[6] + vertices[7])
    faces[20] = [5, 6, 7]  # collinear
    fast, slow = triangle_quality(vertices, faces), _reference_quality(vertices, faces)
    assert fast["degenerate_triangles"] == slow["degenerate_triangles"] >= 21
    for key in ("min_angle_deg", "aspect_ratio_p50", "aspect_ratio_p99", "aspect_ratio_max"):
        assert fast[key] == pytest.approx(slow[key], rel=1e-9), key
    mesh = tessellate(STUDY_SHAPES["sphere"](), 0.01)
    assert triangle_quality(mesh.vertices, mesh.faces) == pytest.approx(
        _reference_quality(mesh.vertices, mesh.faces), rel=1e-9
    )
