"""adaptive._sample_into in blocks of samples (vectorized, branch-free per sample)
against the one-sample-at-a-time kernel kept in tests/test_fine_sample.py: bitwise the
same outputs for rows at and around the block length, with and without known rows, on
every shape (poles and seams included), and on the fine grids the builds use."""

from __future__ import annotations

import numpy as np
import pytest
from test_fine_sample import SHAPES, _kernel_args, assert_same_samples, reference_and_blocks

from tessellator import adaptive

B = adaptive._SAMPLE_BLOCK


@pytest.mark.parametrize("name", sorted(SHAPES))
@pytest.mark.parametrize(("every", "n_v"), [(0, 2), (0, B), (2, B + 1), (0, 2 * B + 3)])
def test_blocks_are_bitwise_one_sample_at_a_time(name, every, n_v):
    """One block exactly, one sample over (two blocks), three blocks of unequal length."""
    s = SHAPES[name]()
    if isinstance(s, list):  # a multi-patch object: one of its patches
        s = s[7]
    (u0, u1), (v0, v1) = s.domain_u, s.domain_v
    rng = np.random.default_rng(16)
    u = np.sort(np.concatenate([[u0, u1], rng.uniform(u0, u1, 9)]))
    v = np.sort(np.concatenate([[v0, v1], rng.uniform(v0, v1, n_v - 2)]))
    want, got = reference_and_blocks(_kernel_args(s, u, v), every)
    assert_same_samples(got, want, every, len(u), len(v))


@pytest.mark.parametrize("name", ["bicubic", "unclamped", "sphere", "bullet"])
def test_fine_grids_of_the_builds_are_bitwise_one_sample_at_a_time(name):
    """The grids _Context samples (the surface and its transpose, per_span 16, across 4),
    where poles make undefined normals (sphere, bullet): those samples 0 as before."""
    for flip in (False, True):
        s = SHAPES[name]()
        s = adaptive.transpose_of(s) if flip else s
        u_breaks, v_breaks, _ = adaptive.breaks_and_scale(s)
        u = adaptive._fine_params(u_breaks, 4 * adaptive._SAMPLES_PER_SPAN)
        v = adaptive._fine_params(v_breaks, adaptive._SAMPLES_PER_SPAN)
        want, got = reference_and_blocks(_kernel_args(s, u, v), 0)
        assert_same_samples(got, want, 0, len(u), len(v))
        if name in ("sphere", "bullet"):
            assert not want[5].all()  # the pole samples are there: the select path ran
