"""adaptive's estimate kernel (estimate._estimates: edge midpoints shared between
neighbouring triangles, the net summed over u once per u value) against the kernel it
replaced (every sample of every triangle evaluated by the plain double sum), kept here
verbatim as the reference: the same estimates up to rounding (1e-12 of the surface's
size) on the placements the estimate rounds see (both row directions, poles' fans left
out as the loop does, the 32-patch object's patches), and on triangles in random order
and with other sample points (nothing shared: the plain route). A wrongly shared
midpoint or u-sum moves an estimate by far more (a sample elsewhere)."""

from __future__ import annotations

import math

import numba as nb
import numpy as np
import pytest

from tessellator import STUDY_SHAPES, adaptive
from tessellator.bezier_eval import _bernstein
from tessellator.estimate import SAMPLE_BARY, _estimates
from tessellator.freeform import FREEFORM_SHAPES

SHAPES = {**STUDY_SHAPES, **FREEFORM_SHAPES}


@nb.njit(nogil=True)
def _estimates_every_sample(nets, u_int, v_int, patch_u, patch_v, uv, xyz, faces, bary):
    """:func:`triangle_estimates` in one pass: per triangle (corners ``faces[f]`` of the
    vertices ``uv`` (n, 2), ``xyz`` (n, 3)), S at the sample points (the first three:
    edge midpoints), each edge's clamped t, then ``max |S - M|``."""
    p = nets.shape[2] - 1
    q = nets.shape[3] - 1
    m = faces.shape[0]
    n_s = bary.shape[0]
    params = np.empty((3, 2))
    corners = np.empty((3, 3))
    bu = np.empty(p + 1)
    bv = np.empty(q + 1)
    surf = np.empty((n_s, 3))
    t = np.empty(3)
    out = np.empty(m)
    for f in range(m):
        for a in range(3):
            params[a, 0], params[a, 1] = uv[faces[f, a], 0], uv[faces[f, a], 1]
            for d in range(3):
                corners[a, d] = xyz[faces[f, a], d]
        iu, iv = patch_u[f], patch_v[f]
        u0, hu = u_int[iu, 0], u_int[iu, 1] - u_int[iu, 0]
        v0, hv = v_int[iv, 0], v_int[iv, 1] - v_int[iv, 0]
        for s in range(n_s):
            u = bary[s, 0] * params[0, 0] + bary[s, 1] * params[1, 0]
            u += bary[s, 2] * params[2, 0]
            v = bary[s, 0] * params[0, 1] + bary[s, 1] * params[1, 1]
            v += bary[s, 2] * params[2, 1]
            _bernstein(p, min(1.0, max(0.0, (u - u0) / hu)), bu)
            _bernstein(q, min(1.0, max(0.0, (v - v0) / hv)), bv)
            a0 = a1 = a2 = a3 = 0.0
            for i in range(p + 1):
                for j in range(q + 1):
                    c = bu[i] * bv[j]
                    a0 += c * nets[iu, iv, i, j, 0]
                    a1 += c * nets[iu, iv, i, j, 1]
                    a2 += c * nets[iu, iv, i, j, 2]
                    a3 += c * nets[iu, iv, i, j, 3]
            surf[s, 0], surf[s, 1], surf[s, 2] = a0 / a3, a1 / a3, a2 / a3
        for e in range(3):  # edges (0, 1), (1, 2), (2, 0)
            k, l = e, (e + 1) % 3
            along = 0.0
            length2 = 0.0
            for d in range(3):
                chord = corners[l, d] - corners[k, d]
                along += (surf[e, d] - corners[k, d]) * chord
                length2 += chord * chord
            t[e] = min(0.75, max(0.25, along / max(length2, 1e-300)))
        best = 0.0
        for s in range(n_s):
            b0, b1, b2 = bary[s, 0], bary[s, 1], bary[s, 2]
            g0 = b0 * (2 * b0 - 1) + 4 * b0 * b1 * (1 - t[0]) + 4 * b2 * b0 * t[2]
            g1 = b1 * (2 * b1 - 1) + 4 * b0 * b1 * t[0] + 4 * b1 * b2 * (1 - t[1])
            g2 = b2 * (2 * b2 - 1) + 4 * b1 * b2 * t[1] + 4 * b2 * b0 * (1 - t[2])
            dist2 = 0.0
            for d in range(3):
                r = surf[s, d] - (g0 * corners[0, d] + g1 * corners[1, d])
                r -= g2 * corners[2, d]
                dist2 += r * r
            best = max(best, dist2)
        out[f] = math.sqrt(best)
    return out


def _placement(surface, eps: float, transposed: bool):
    """The zipped first placement of a one-sided builder, fans left out, and its eval args."""
    ctx = adaptive.surface_context(surface)
    ctx = ctx.transposed() if transposed else ctx
    b = adaptive._RowBuilder(ctx, eps, 1.1)
    u_lines, rows, collapsed = b.place()
    uv, xyz, faces, pu, pv, _, fan = b.zip_rows(u_lines, rows, collapsed)
    return ctx.eval_args(), uv, xyz, faces[~fan], pu[~fan], pv[~fan]


def _check(ev, uv, xyz, faces, pu, pv, bary=SAMPLE_BARY) -> None:
    """The kernel's estimates are the reference's up to rounding: 1e-12 of the surface's
    size (an estimate is a small difference of surface points; measured up to 6.4e-16 of
    the size, 2e-13 of the largest estimate, on CASES)."""
    args = (ev[0], ev[1], ev[2], pu, pv, uv, xyz, faces, bary)
    got, want = _estimates(*args), _estimates_every_sample(*args)
    size = np.ptp(xyz, axis=0).max()
    assert len(faces) and np.abs(got - want).max() <= 1e-12 * size
    assert np.abs(got - want).max() <= 1e-11 * want.max()


CASES = [
    (name, eps, transposed)
    for name in ("bicubic", "rational53", "unclamped", "sphere", "hourglass", "bullet")
    for eps in (0.01, 0.002)
    for transposed in (False, True)
]


@pytest.mark.parametrize(("name", "eps", "transposed"), CASES)
def test_shared_midpoints_give_the_estimates_of_every_sample(name, eps, transposed):
    ev, uv, xyz, faces, pu, pv = _placement(SHAPES[name](), eps, transposed)
    assert len(faces) > 50
    _check(ev, uv, xyz, faces, pu, pv)


def test_shared_midpoints_on_the_patches_of_a_multi_patch_object():
    for surface in SHAPES["patches32"]()[:8]:
        _check(*_placement(surface, 0.005, False))


def test_shuffled_triangles_and_other_samples_give_the_same_estimates():
    """Any triangle order (the caches only ever hit on the same edge in the same patch,
    the u-sums on the same u in the same patch: in another order, bit for bit the same
    estimates), and sample points that are not the edge midpoints (nothing shared)."""
    ev, uv, xyz, faces, pu, pv = _placement(SHAPES["bicubic"](), 0.002, False)
    rng = np.random.default_rng(15)
    order = rng.permutation(len(faces))
    args = (ev[0], ev[1], ev[2], pu, pv, uv, xyz, faces, SAMPLE_BARY)
    shuffled = (ev[0], ev[1], ev[2], pu[order], pv[order], uv, xyz, faces[order], SAMPLE_BARY)
    assert _estimates(*shuffled).tobytes() == _estimates(*args)[order].tobytes()
    rot = rng.integers(0, 3, len(faces))  # each triangle's corners rotated
    f = np.stack([np.roll(faces[k], rot[i]) for i, k in enumerate(order)])
    _check(ev, uv, xyz, f, pu[order], pv[order])
    other = np.array([[0.6, 0.4, 0.0], [0.0, 0.5, 0.5], [0.5, 0.0, 0.5], [0.2, 0.3, 0.5]])
    _check(ev, uv, xyz, faces, pu, pv, other)
