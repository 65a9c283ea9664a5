"""Defect 1 of issue 9: the proxy must not lock on smooth non-convex (saddle) surfaces.

Skims along the inner, saddle-shaped side of the study torus (major 25 mm, tube
12.5 mm, eps = 0.002, frictionless, force shading on) with the tool sphere
0.5-1.5 mm inside the *true* surface; the true penetration comes from the torus's
closed-form distance. On main the proxy was pinned where three planes met: > 1 N
of excess force on most strokes at 0.5 and 2 m/s.
"""

from __future__ import annotations

import numpy as np
import pytest

from operator_client.proxy import ProxyRenderer
from operator_client.world import Material, World
from tessellator import tessellate, torus

UNIT = 0.025  # m per model unit (the study's mapping)
MAJOR, MINOR = 1.0 * UNIT, 0.5 * UNIT
EPS = 0.002
K = 1000.0
RADIUS = 0.001


def torus_distance(p: np.ndarray) -> float:
    """Signed distance (m) from ``p`` to the exact torus surface (negative inside)."""
    rho = np.hypot(p[0], p[1])
    return float(np.hypot(rho - MAJOR, p[2]) - MINOR)


@pytest.fixture(scope="module")
def world():
    mesh = tessellate(torus(), EPS, "global")
    return World.from_meshes([mesh], Material(K, 0.0, 0.0, 0.0, True), metres=UNIT)


@pytest.mark.parametrize("speed", [0.1, 0.5, 2.0])
def test_inner_side_skims_follow_the_true_penetration(world, speed):
    rng = np.random.default_rng(int(speed * 10))
    eps_m = EPS * UNIT
    for _ in range(4):
        depth = rng.uniform(0.5e-3, 1.5e-3)
        phi0 = rng.uniform(0, 2 * np.pi)
        theta = rng.uniform(-0.6, 0.6)  # around the tube from the inner equator
        centre = MINOR + RADIUS - depth  # tool centre from the tube's centre circle
        rr = MAJOR - centre * np.cos(theta)
        zz = centre * np.sin(theta)
        out = np.array(
            [-np.cos(theta) * np.cos(phi0), -np.cos(theta) * np.sin(phi0), np.sin(theta)]
        )
        p0 = np.array([rr * np.cos(phi0), rr * np.sin(phi0), zz])
        r = ProxyRenderer(world, RADIUS)
        r.reset(p0 + 0.004 * out)
        for s in np.linspace(0.0, 1.0, 30):  # press in along the normal
            r.step(p0 + 0.004 * (1 - s) * out, 1e-3)
        ticks = int(0.02 / speed * 1000) + 1
        for ph in phi0 + np.arange(ticks) * speed * 1e-3 / rr:  # along the inner equator
            g = np.array([rr * np.cos(ph), rr * np.sin(ph), zz])
            f = np.linalg.norm(r.step(g, 1e-3))
            d = RADIUS - torus_distance(g)  # true penetration of the tool sphere
            assert f <= K * (max(d, 0.0) + eps_m) + 0.1, (speed, d, f)  # main: up to 4 N over
            if d > eps_m + 1e-4:
                assert f >= K * (d - eps_m) - 0.1, (speed, d, f)
