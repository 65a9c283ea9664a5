"""api._density_proxy (one numpy pass per group of patches with the same net shape and
degrees) against the per-patch loop it replaced (kept here as the reference)."""

from __future__ import annotations

import math

import numpy as np

from tessellator import api
from tessellator.freeform import FREEFORM_SHAPES
from tessellator.knots import split_surface
from tessellator.shapes import sphere, torus
from tessellator.surface import NurbsSurface


def _reference(surfaces):
    """main's _density_proxy: one patch at a time."""
    out = np.empty(len(surfaces))
    for i, s in enumerate(surfaces):
        net = s.control_points
        p, q = s.degree_u, s.degree_v

        def largest(d):
            return float(np.sqrt((d * d).sum(axis=-1)).max()) if d.size else 0.0

        d_uu = p * (p - 1) * largest(np.diff(net, 2, axis=0))
        d_vv = q * (q - 1) * largest(np.diff(net, 2, axis=1))
        d_uv = p * q * largest(np.diff(np.diff(net, axis=0), axis=1))
        out[i] = math.sqrt(d_uu * d_vv) + d_uv
    return out


def _flat(rows: int, cols: int, seed: int) -> NurbsSurface:
    """A random net of degrees (rows - 1, cols - 1): 2-row nets have no second difference."""
    rng = np.random.default_rng(seed)
    knots_u = np.array([0.0] * rows + [1.0] * rows)
    knots_v = np.array([0.0] * cols + [1.0] * cols)
    net = rng.normal(size=(rows, cols, 3))
    return NurbsSurface(rows - 1, cols - 1, knots_u, knots_v, net, np.ones((rows, cols)))


def test_grouped_proxy_is_the_per_patch_loop_bitwise():
    mixed = (
        FREEFORM_SHAPES["patches32"]()
        + list(split_surface(sphere(), 0.5, "v"))
        + list(split_surface(torus(), 0.3, "u"))
        + [_flat(2, 4, 1), _flat(2, 4, 2), _flat(4, 2, 3), _flat(2, 2, 4), _flat(4, 4, 5)]
        + FREEFORM_SHAPES["patches32"]()[::-1][:5]
    )
    for surfaces in (FREEFORM_SHAPES["patches32"](), mixed, mixed[-7:], mixed[:1]):
        got = api._density_proxy(surfaces)
        np.testing.assert_array_equal(got, _reference(surfaces))
    assert api._density_proxy([]).shape == (0,)
