"""The pole-fan proof ``|S - L o phi| <= max |N_ij| / W_ij`` (certify.fan_bounds) holds.

Random pole cells of the sphere, bullet and hourglass (fixed seeds), with the flat
triangle's vertices on the surface or moved off it (as the two-sided mode does):

* the bound covers the densely sampled ``|S - L o phi|`` (phi rebuilt here in numpy
  from the kernel's ``(c_s, c_t)``) and both halves of the Hausdorff distance between
  the surface piece and the flat triangle (exact point-triangle distances; Newton
  projections of the meter, :func:`tessellator.measure.distance_to_surfaces`);
* ``L o phi`` maps the cell into the triangle (barycentric coordinates >= 0) and
  onto it (every sampled triangle point has a preimage in the cell);
* the bound converges to the sampled error as the cells shrink, the 2x2 split only
  tightens it, and it is at most the bilinear bound on most cells.
"""

from __future__ import annotations

import numpy as np
import pytest

from tessellator import STUDY_SHAPES, bezier_patches, certify
from tessellator.aabb import build_aabb_tree, closest_points
from tessellator.evaluate import points
from tessellator.measure import distance_to_surfaces

SHAPES = ["sphere", "bullet", "hourglass"]


def _pole_cells(surface, bp, rng, count, size, offset=0.0):
    """Random cells next to the poles u = 0 and u = 1, each inside one patch.

    Returns (patch_u, patch_v, cells (F, 2, 2), pole (F, 3), rim (F, 2, 3), pole_low),
    the flat vertices at the surface moved by ``offset * |B_j+1 - B_j| * (random unit
    vector)``.
    """
    nu, nv = bp.nets.shape[:2]
    pole_low = rng.random(count) < 0.5
    iu = np.where(pole_low, 0, nu - 1)
    iv = rng.integers(0, nv, count)
    (ua, ub), (va, vb) = bp.u_intervals[iu].T, bp.v_intervals[iv].T
    h = size * rng.uniform(0.3, 1.0, count) * (ub - ua)
    cells = np.empty((count, 2, 2))
    cells[:, 0, 0] = np.where(pole_low, ua, ub - h)
    cells[:, 0, 1] = np.where(pole_low, ua + h, ub)
    width = size * rng.uniform(0.3, 1.0, count) * (vb - va)
    v0 = va + rng.random(count) * (vb - va - width)
    cells[:, 1] = np.stack([v0, v0 + width], 1)
    u_pole = np.where(pole_low, cells[:, 0, 0], cells[:, 0, 1])
    u_rim = np.where(pole_low, cells[:, 0, 1], cells[:, 0, 0])
    pole = points(surface, u_pole, v0)
    rim = points(surface, np.repeat(u_rim, 2), cells[:, 1].ravel()).reshape(-1, 2, 3)
    if offset:
        jitter = rng.normal(size=(count, 3, 3))
        chord = np.linalg.norm(rim[:, 1] - rim[:, 0], axis=1)[:, None, None]
        jitter *= offset * chord / np.linalg.norm(jitter, axis=2, keepdims=True)
        pole = pole + jitter[:, 0]
        rim = rim + jitter[:, 1:]
    return iu, iv, cells, pole, rim, pole_low


def _flat_map(a, b, cs, ct, pole, rim, pole_low):
    """``L o phi`` at local (a, b) (a along u from u_a, b along v), numpy."""
    sigma = 2 * cs * a * (1 - a) + a * a
    tau = 2 * ct * b * (1 - b) + b * b
    radial = sigma if pole_low else 1 - sigma  # measured from the pole
    rim_point = (1 - tau)[:, None] * rim[0] + tau[:, None] * rim[1]
    return (1 - radial)[:, None] * pole + radial[:, None] * rim_point


def _in_cell(cells, f, a, b):
    (u0, u1), (v0, v1) = cells[f]
    return u0 + a * (u1 - u0), v0 + b * (v1 - v0)


def _barycentric(tri, x):
    """(n, 3) barycentric coordinates of x (n, 3) in the plane of tri (3, 3), and the
    distance of x from that plane."""
    e = np.stack([tri[1] - tri[0], tri[2] - tri[0]], 1)  # (3, 2)
    lam, *_ = np.linalg.lstsq(e, (x - tri[0]).T, rcond=None)
    off = np.linalg.norm(x - tri[0] - (e @ lam).T, axis=1)
    return np.stack([1 - lam.sum(0), lam[0], lam[1]], 1), off


@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("offset", [0.0, 0.05])
def test_fan_bound_covers_error_and_hausdorff(shape, offset):
    s = STUDY_SHAPES[shape]()
    bp = bezier_patches(s)
    rng = np.random.default_rng(7 + SHAPES.index(shape))
    iu, iv, cells, pole, rim, low = _pole_cells(s, bp, rng, 12, 0.5, offset)
    bound, c = certify.fan_bounds(bp, iu, iv, cells, pole, rim, low, return_reparam=True)
    split = certify.fan_bounds(bp, iu, iv, cells, pole, rim, low, split_above=0.0)
    assert np.all((c >= 0) & (c <= 1))
    assert np.all(np.isfinite(bound))
    assert np.all(split <= bound * (1 + 1e-12))  # the split only tightens
    flat_points, flat_owner = [], []
    for f in range(len(iu)):
        a, b = rng.random((2, 3000))
        a[:200], b[200:400] = np.linspace(0, 1, 200), np.linspace(0, 1, 200)  # the edges too
        a[400:600] = float(not low[f])  # the rim edge
        on_surface = points(s, *_in_cell(cells, f, a, b))
        flat = _flat_map(a, b, c[f, 0], c[f, 1], pole[f], rim[f], low[f])
        err = np.linalg.norm(on_surface - flat, axis=1)
        assert err.max() <= split[f] * (1 + 1e-9)
        # surface -> flat triangle: exact point-triangle distances
        tri = np.array([pole[f], rim[f, 0], rim[f, 1]])
        d, _, _ = closest_points(build_aabb_tree(tri, np.array([[0, 1, 2]])), on_surface)
        assert d.max() <= split[f] * (1 + 1e-9)
        lam = rng.dirichlet(np.ones(3), 300)
        flat_points.append(lam @ tri)
        flat_owner.append(np.full(300, f))
    # flat triangle -> surface: the meter's projections onto the whole surface
    back = distance_to_surfaces([s], np.concatenate(flat_points))
    owner = np.concatenate(flat_owner)
    assert np.all(back <= split[owner] * (1 + 1e-9) + 1e-12 * s.scale())


@pytest.mark.parametrize("shape", SHAPES)
def test_flat_map_is_into_and_onto_the_fan_triangle(shape):
    s = STUDY_SHAPES[shape]()
    bp = bezier_patches(s)
    rng = np.random.default_rng(21 + SHAPES.index(shape))
    iu, iv, cells, pole, rim, low = _pole_cells(s, bp, rng, 40, 0.6, 0.4)
    _, c = certify.fan_bounds(bp, iu, iv, cells, pole, rim, low, return_reparam=True)
    grid = np.linspace(0, 1, 41)
    a, b = (x.ravel() for x in np.meshgrid(grid, grid, indexing="ij"))
    for f in range(len(iu)):
        tri = np.array([pole[f], rim[f, 0], rim[f, 1]])
        flat = _flat_map(a, b, c[f, 0], c[f, 1], pole[f], rim[f], low[f])
        lam, off = _barycentric(tri, flat)
        size = np.linalg.norm(np.ptp(tri, axis=0))
        assert lam.min() >= -1e-9 and off.max() <= 1e-9 * size  # into
        # onto: invert the map for random triangle points (radial then rim fraction,
        # then the quadratics sigma and tau) and land in the cell on the same point
        y = rng.dirichlet(np.ones(3), 200)
        radial, t = y[:, 1] + y[:, 2], y[:, 2] / (y[:, 1] + y[:, 2])
        sigma = radial if low[f] else 1 - radial
        pre = []
        for cc, target in ((c[f, 0], sigma), (c[f, 1], t)):
            # 2 c x (1 - x) + x^2 = target: (1 - 2 c) x^2 + 2 c x - target = 0
            k = 1 - 2 * cc
            if abs(k) < 1e-12:
                x = target / (2 * cc)
            else:
                x = (-2 * cc + np.sqrt(4 * cc * cc + 4 * k * target)) / (2 * k)
            pre.append(x)
        pa, pb = pre
        assert np.all((pa >= -1e-12) & (pa <= 1 + 1e-12) & (pb >= -1e-12) & (pb <= 1 + 1e-12))
        hit = _flat_map(pa, pb, c[f, 0], c[f, 1], pole[f], rim[f], low[f])
        np.testing.assert_allclose(hit, y @ tri, atol=1e-9 * size)
    # the sample exercises the clamps (a clamped c is 0 or 1), where "into" is tight
    assert np.any((c == 0) | (c == 1))


@pytest.mark.parametrize("shape", SHAPES)
def test_fan_bound_converges_and_beats_the_bilinear_bound(shape):
    s = STUDY_SHAPES[shape]()
    bp = bezier_patches(s)
    bounds, gaps, split_gaps = [], [], []
    for size in (0.4, 0.2, 0.1, 0.05):
        rng = np.random.default_rng(3)  # the same cells, halved each round
        iu, iv, cells, pole, rim, low = _pole_cells(s, bp, rng, 20, size)
        new, c = certify.fan_bounds(bp, iu, iv, cells, pole, rim, low, return_reparam=True)
        old = certify.fan_bounds(bp, iu, iv, cells, pole, rim, low, reparam=False)
        split = certify.fan_bounds(bp, iu, iv, cells, pole, rim, low, split_above=0.0)
        sup = np.empty(len(iu))
        for f in range(len(iu)):
            a, b = rng.random((2, 4000))
            flat = _flat_map(a, b, c[f, 0], c[f, 1], pole[f], rim[f], low[f])
            sup[f] = np.linalg.norm(points(s, *_in_cell(cells, f, a, b)) - flat, axis=1).max()
        assert np.all(sup <= split * (1 + 1e-9))
        assert np.mean(new <= old * (1 + 1e-12)) >= 0.9  # tighter on most cells
        assert np.median(new / old) <= 0.97
        bounds.append(new)
        gaps.append(np.median(new / sup))
        split_gaps.append(np.median(split / sup))
    # O(h^2): halving the cell quarters the bound (or better)
    for coarse, fine in zip(bounds[:-1], bounds[1:], strict=True):
        assert np.median(fine / coarse) <= 0.3
    # the hull gap of the whole cell stays bounded (measured about 4/3); the split's
    # shrinks towards 1 with the cells (measured 1.02 -> 1.003 on the sphere)
    assert max(gaps) <= 1.5
    assert split_gaps[-1] <= min(1.05, split_gaps[0])
