"""A knot inserted 1 ulp from an existing one is that knot (tessellator.knots.KNOT_SNAP).

Without the snap, splitting the hourglass at ``5 / 6`` (1 ulp above its knot
``linspace(0, 1, 7)[5]``) left a 1e-16-wide span whose sampled derivatives were
cancellation noise, and the adaptive placement asked for 2.5e7 u-lines (a 12 GB
allocation: the process was killed).
"""

from __future__ import annotations

import numpy as np
import pytest

from tessellator import TessellationError, hourglass, measure, tessellate
from tessellator.evaluate import points
from tessellator.knots import KNOT_SNAP, insert_knot, split_surface
from tessellator.surface import NurbsSurface


def test_a_split_one_ulp_from_a_knot_lands_on_the_knot_and_meshes_within_eps():
    s = hourglass()
    cut = 5 / 6
    assert cut != s.knots_u[8] and abs(cut - s.knots_u[8]) < 1e-15  # the 1-ulp case
    left, right = split_surface(s, cut, "u")
    assert left.domain_u[1] == right.domain_u[0] == s.knots_u[8]
    # the parts are the original surface (independent check: evaluate both)
    rng = np.random.default_rng(7)
    u = rng.uniform(0, left.domain_u[1], 200)
    v = rng.uniform(0, 1, 200)
    np.testing.assert_allclose(points(left, u, v), points(s, u, v), atol=1e-12)
    eps = 0.05
    mesh = tessellate(left, eps, "adaptive")
    assert len(mesh.faces) < 2000  # the whole hourglass needs 336 at this eps
    assert mesh.stats["error_bound"] <= eps
    assert measure(left, mesh, samples=3000, grid=100).hausdorff <= eps


def test_insert_near_a_knot_raises_its_multiplicity_and_a_far_value_is_new():
    s = hourglass()
    k = s.knots_u[4]
    near = insert_knot(s, k + 0.5 * KNOT_SNAP, "u")
    assert np.sum(near.knots_u == k) == np.sum(s.knots_u == k) + 1
    far = insert_knot(s, k + 1e-6, "u")
    assert np.sum(far.knots_u == k) == np.sum(s.knots_u == k)
    assert np.any(far.knots_u == k + 1e-6)


def test_a_python_built_surface_with_a_one_ulp_span_is_refused_naming_the_knots():
    """The wire format refuses such knots (knots_gap); tessellate() refuses them for
    surfaces built in Python too, instead of running out of memory."""
    s = hourglass()
    near = np.sort(np.concatenate([s.knots_u, [np.nextafter(s.knots_u[8], 2.0)]]))
    net = np.concatenate([s.control_points, s.control_points[-1:]], axis=0)
    weights = np.concatenate([s.weights, s.weights[-1:]], axis=0)
    bad = NurbsSurface(s.degree_u, s.degree_v, near, s.knots_v, net, weights)
    for method in ("adaptive", "global"):
        with pytest.raises(TessellationError, match=r"knots_u: distinct knots closer than 1e-12"):
            tessellate(bad, 0.05, method)
    with pytest.raises(TessellationError, match=r"surfaces\[1\]\.knots_u"):
        tessellate([s, bad], 0.05)
