"""Free-form test surfaces beyond the study's surfaces of revolution (fixed, seeded).

* ``bicubic``: a clamped bicubic B-spline over the unit square, 7 x 7 control
  points with smooth random heights (4 x 4 Bezier patches).
* ``rational53``: one rational Bezier patch of degree 5 x 3, a wavy sheet
  with weights in [0.5, 2].
* ``unclamped``: a bicubic B-spline with uniform *unclamped* knots (the valid
  span starts and ends inside the knot vector).
* ``patches32``: a closed, teapot-like object of 32 separate bicubic Bezier
  patches: a bulging body of revolution with a spout-like bump, 8 patches
  along the profile (top pole to bottom pole) times 4 around. Neighbouring
  patches share their boundary control points exactly (the object is closed
  and C0 across patch lines; the poles are collapsed patch sides), so its
  shared boundaries must come out conforming.

Everything is deterministic (fixed seeds): tests and benchmarks see the same surfaces.
"""

from __future__ import annotations

import numpy as np

from tessellator.surface import NurbsSurface

#: the classic cubic Bezier quarter-circle handle length (not exact: a free-form surface)
_KAPPA = 0.5522847498


def _clamped(n: int, p: int) -> np.ndarray:
    inner = np.linspace(0, 1, n - p + 1)[1:-1]
    return np.concatenate([np.zeros(p + 1), inner, np.ones(p + 1)])


def bicubic(seed: int = 7) -> NurbsSurface:
    """Clamped bicubic height field over [0, 1]^2, 7 x 7 control points."""
    rng = np.random.default_rng(seed)
    n = 7
    gu, gv = np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 1, n), indexing="ij")
    z = 0.35 * rng.standard_normal((n, n))
    ctrl = np.stack([gu, gv, z], axis=-1)
    k = _clamped(n, 3)
    return NurbsSurface(3, 3, k, k.copy(), ctrl, np.ones((n, n)), "bicubic")


def rational53(seed: int = 11) -> NurbsSurface:
    """One rational Bezier patch of degree 5 x 3 (6 x 4 control points), weights 0.5..2."""
    rng = np.random.default_rng(seed)
    gu, gv = np.meshgrid(np.linspace(0, 1, 6), np.linspace(0, 1, 4), indexing="ij")
    z = 0.3 * np.sin(3 * gu) * np.cos(2 * gv) + 0.15 * rng.standard_normal(gu.shape)
    ctrl = np.stack([gu, gv, z], axis=-1)
    ctrl[..., :2] += 0.05 * rng.standard_normal(gu.shape + (2,))
    w = rng.uniform(0.5, 2.0, gu.shape)
    ku = np.array([0.0] * 6 + [1.0] * 6)
    kv = np.array([0.0] * 4 + [1.0] * 4)
    return NurbsSurface(5, 3, ku, kv, ctrl, w, "rational53")


def unclamped(seed: int = 5) -> NurbsSurface:
    """Bicubic with uniform unclamped knots 0..n+3; valid span [3, n] in both directions."""
    rng = np.random.default_rng(seed)
    n = 8
    gu, gv = np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 1, n), indexing="ij")
    z = 0.3 * rng.standard_normal((n, n))
    ctrl = np.stack([gu, gv, z], axis=-1)
    k = np.arange(n + 4, dtype=float)
    return NurbsSurface(3, 3, k, k.copy(), ctrl, np.ones((n, n)), "unclamped")


def _profile() -> np.ndarray:
    """(25, 2) cubic Bezier profile (radius, height), 8 segments, top pole to bottom pole."""
    # a pot: lid dome, rim, bulging body, foot; segment joints are listed, handles derived
    joints = np.array(
        [
            [0.0, 2.4],
            [0.45, 2.3],
            [0.8, 2.05],
            [1.3, 1.95],
            [1.55, 1.3],
            [1.5, 0.6],
            [1.1, 0.1],
            [0.7, 0.0],
            [0.0, 0.0],
        ]
    )
    pts = [joints[0]]
    for a, b in zip(joints[:-1], joints[1:], strict=True):
        d = b - a
        pts += [a + d / 3 + 0.06 * np.array([d[1], -d[0]]), a + 2 * d / 3, b]
    out = np.array(pts)
    out[1, 1] = out[0, 1]  # horizontal tangent at both poles: no cone point
    out[-2, 1] = out[-1, 1]
    return out


def patches32() -> list[NurbsSurface]:
    """32 bicubic Bezier patches of a closed teapot-like object (see module docstring)."""
    prof = _profile()  # (25, 2)
    # the circle as 4 cubic arcs: 13 points (x, y), the last equal to the first
    c = np.array([[1, 0], [1, _KAPPA], [_KAPPA, 1], [0, 1]])
    quarter = [c]
    for _ in range(3):
        rot = np.array([[0, -1], [1, 0]]) @ quarter[-1].T
        quarter.append(rot.T)
    circle = np.concatenate([quarter[0]] + [q[1:] for q in quarter[1:]])  # (13, 2)
    circle[-1] = circle[0]
    r, z = prof[:, 0], prof[:, 1]
    grid = np.empty((25, 13, 3))
    grid[..., 0] = r[:, None] * circle[None, :, 0]
    grid[..., 1] = r[:, None] * circle[None, :, 1]
    grid[..., 2] = z[:, None]
    # a spout-like bump on one side of the body (smooth in the shared grid: stays closed)
    iu, iv = np.meshgrid(np.arange(25), np.arange(13), indexing="ij")
    ang = np.minimum(np.abs(iv - 0), np.abs(iv - 12)) / 3.0
    bump = 0.35 * np.exp(-(((iu - 14) / 2.5) ** 2) - ang**2)
    bump[[0, 1, -2, -1]] = 0.0  # poles stay single points with horizontal tangents
    grid[..., 0] += bump * circle[None, :, 0]
    grid[..., 1] += bump * circle[None, :, 1]
    grid[:, 12] = grid[:, 0]  # exact closure across the seam
    knots = np.array([0.0] * 4 + [1.0] * 4)
    out = []
    for a in range(8):
        for b in range(4):
            net = grid[3 * a : 3 * a + 4, 3 * b : 3 * b + 4].copy()
            out.append(NurbsSurface(3, 3, knots, knots.copy(), net, np.ones((4, 4)), f"p{a}{b}"))
    return out


FREEFORM_SHAPES = {
    "bicubic": bicubic,
    "rational53": rational53,
    "unclamped": unclamped,
    "patches32": patches32,
}
