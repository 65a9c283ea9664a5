"""Hypothesis strategies for random valid NURBS surfaces (rational or not, clamped or not)."""

from __future__ import annotations

import numpy as np
from hypothesis import strategies as st

from tessellator.surface import NurbsSurface


def random_knots(rng: np.random.Generator, n: int, p: int, clamped: bool) -> np.ndarray:
    """A valid knot vector of n + p + 1 values, with some repeated interior knots."""
    total = n + p + 1
    if clamped:
        inner = total - 2 * (p + 1)
        values = []
        while len(values) < inner:
            x = float(rng.uniform(0.05, 0.95))
            mult = int(min(rng.integers(1, p + 1), inner - len(values)))
            values += [x] * mult
        knots = np.concatenate([np.zeros(p + 1), np.sort(values), np.ones(p + 1)])
    else:
        while True:
            values = []
            while len(values) < total:
                x = float(rng.uniform(-1.0, 2.0))
                mult = int(
                    min(rng.integers(1, p + 1) if rng.random() < 0.3 else 1, total - len(values))
                )
                values += [x] * mult
            knots = np.sort(values)
            if knots[n] - knots[p] > 0.2:
                break
    scale = float(rng.uniform(0.5, 3.0))  # knot vectors need not be normalised
    return knots * scale + float(rng.uniform(-2, 2))


def make_surface(
    seed: int, rational: bool, clamped: bool, max_degree: int = 3, noise: float = 0.25
) -> NurbsSurface:
    rng = np.random.default_rng(seed)
    p, q = (int(x) for x in rng.integers(1, max_degree + 1, size=2))
    nu = int(rng.integers(p + 1, p + 4))
    nv = int(rng.integers(q + 1, q + 4))
    gu, gv = np.meshgrid(np.linspace(0, 1, nu), np.linspace(0, 1, nv), indexing="ij")
    ctrl = np.stack([gu, gv, np.zeros_like(gu)], axis=-1)
    ctrl += rng.uniform(-noise, noise, size=ctrl.shape)
    weights = rng.uniform(0.5, 2.0, size=(nu, nv)) if rational else np.ones((nu, nv))
    return NurbsSurface(
        p,
        q,
        random_knots(rng, nu, p, clamped),
        random_knots(rng, nv, q, clamped),
        ctrl,
        weights,
        f"random-{seed}",
    )


@st.composite
def nurbs_surfaces(
    draw, rational: bool | None = None, clamped: bool | None = None, max_degree: int = 3
) -> NurbsSurface:
    seed = draw(st.integers(0, 2**32 - 1))
    r = draw(st.booleans()) if rational is None else rational
    c = draw(st.booleans()) if clamped is None else clamped
    return make_surface(seed, r, c, max_degree)
