"""The tdpa baseline's predictive operator-port controller (mmt.experiments.tdpa).

The guarantee is checked against an energy computed here from the controller's
outputs and the positions (not its own ``energy``), on motions whose velocity is
piecewise constant (so the one-tick prediction is exact except where the
velocity changes) under forces that push the port hard (a delayed loop's).
"""

from __future__ import annotations

import numpy as np

from mmt.experiments.tdpa import PredictivePortController
from operator_client.passivity import PassivityController

DT = 0.001


def _drive(ctrl, seed: int, n: int = 4000):
    """Positions with piecewise-constant velocity (segments of 50-300 ticks), random forces
    mostly along the motion (pushing the port, i.e. generating energy); returns the
    independently observed energy after each tick and which ticks had an exact prediction."""
    rng = np.random.default_rng(seed)
    x = np.zeros(3)
    v = np.zeros(3)
    left = 0
    held = np.zeros(3)
    energy = 0.0
    energies, exact = [], []
    prev_v = None
    for _ in range(n):
        if left == 0:
            v = rng.normal(scale=0.02, size=3) * rng.choice([0.01, 0.2, 1.0])  # slow to fast
            left = int(rng.integers(50, 300))
        left -= 1
        x_new = x + v * DT
        energy -= float(held @ (x_new - x))  # what the held force did to the port
        x = x_new
        energies.append(energy)
        # the prediction for the next tick (v of this tick) is exact iff v is unchanged
        # (the controller's first tick has no velocity yet: no prediction)
        exact.append(len(energies) > 2 and np.array_equal(prev_v, v))
        prev_v = v.copy()
        force = 3.0 * v / (np.linalg.norm(v) + 1e-12) + rng.normal(scale=0.5, size=3)
        held = np.asarray(ctrl.step(force, x, DT), float)
    return np.array(energies), np.array(exact)


def test_no_new_deficit_where_the_prediction_is_exact():
    for seed in range(5):
        ctrl = PredictivePortController(max_damping=20.0, window=1)
        e, exact = _drive(ctrl, seed)
        # E(n+1) >= min(E(n), 0) on every tick after an exact prediction
        # (exact[k]: tick k moved as tick k-1 did, which the force held over it assumed)
        after = e[1:][exact[1:]]
        before = e[:-1][exact[1:]]
        assert after.size > 3000
        assert np.all(after >= np.minimum(before, 0.0) - 1e-12 * np.abs(before) - 1e-15)
        # deficits come only from velocity changes (a few per segment): bounded by
        # |F| |dv| T per change, far below what the pushing forces would generate
        assert e.min() > -5e-3
        assert np.isclose(ctrl.energy, e[-1], rtol=0, atol=1e-12)


def test_the_capped_damper_lets_the_same_pushes_generate_energy():
    # the same drive through H&R's damper capped at 100 N s/m (the old baseline): the
    # slow segments let the force work on the port faster than the cap can take it back
    e, _ = _drive(PassivityController(3, 100.0, bound_to_force=False), 0)
    e_pred, _ = _drive(PredictivePortController(max_damping=20.0, window=1), 0)
    assert e.min() < 10 * min(e_pred.min(), -1e-4)
