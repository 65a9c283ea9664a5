"""A triangle's proven bound does not depend on the batch it is proven in.

The kernel bounds its triangles in batches of lanes (a call of up to ``2 _LANES``
triangles in one batch, larger calls ``_LANES`` at a time) and queues the ones it
splits, bounding their sub-triangles a queue at a time. Every lane takes the same
operations in the same order whatever the batch, so each bound must be *bitwise* the
one the triangle gets on its own (the reference: one call per triangle, one lane, a
queue of one), for call sizes on both sides of every batch and queue boundary. The
bounds of the largest call also cover the densely sampled ``|S - F|`` (an independent
check that the batched route is a bound at all).
"""

from __future__ import annotations

import numpy as np
import pytest
from reference_geometry import barycentric_lattice, distance_to_own_triangles
from test_certify_blossom import _random_case

from tessellator import certify
from tessellator.evaluate import points


@pytest.mark.parametrize(("p", "q", "seed", "bubble"), [(3, 5, 11, False), (3, 3, 12, True)])
def test_bounds_are_bitwise_the_same_in_every_batch(p, q, seed, bubble):
    count = 2 * certify._LANES + 90  # batches of _LANES and a partial one
    s, bp, prm, cor, zero = _random_case(p, q, seed, count, 0.3)
    kw = {"bubble": bubble, "threads": 1}
    whole = certify.triangle_bounds(bp, zero, zero, prm, cor, **kw)
    # about half of the triangles split: queues of every size, a full one among them
    split_above = float(np.median(whole))
    kw["split_above"] = split_above
    alone = np.array(
        [
            certify.triangle_bounds(bp, zero[:1], zero[:1], prm[t : t + 1], cor[t : t + 1], **kw)[0]
            for t in range(count)
        ]
    )
    assert 0.3 < np.mean(whole > split_above) < 0.7  # the split route is exercised
    assert np.all(alone <= whole)  # split bounds are the tighter ones
    for size in (
        7,
        certify._LANES,
        certify._LANES + 1,
        2 * certify._LANES,
        2 * certify._LANES + 1,
        count,
    ):
        got = np.concatenate(
            [
                certify.triangle_bounds(
                    bp,
                    zero[a : a + size],
                    zero[a : a + size],
                    prm[a : a + size],
                    cor[a : a + size],
                    **kw,
                )
                for a in range(0, count, size)
            ]
        )
        np.testing.assert_array_equal(got, alone, err_msg=f"calls of {size}")
    lam = barycentric_lattice(16)
    x = np.einsum("sk,fkd->fsd", lam, prm)
    on_surface = points(s, x[..., 0].ravel(), x[..., 1].ravel()).reshape(x.shape[:2] + (3,))
    assert np.all(distance_to_own_triangles(on_surface, cor).max(axis=1) <= alone * (1 + 1e-9))
