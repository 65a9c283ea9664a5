"""The tdpa baseline's predictive operator-port controller (mmt.experiments.tdpa).

The guarantee is checked against an energy computed here from the controller's
outputs and the positions (not its own ``energy``), on motions whose velocity is
piecewise constant (so the one-tick prediction is exact except where the
velocity changes) under forces that push the port hard (a delayed loop's).
"""

from __future__ import annotations

import numpy as np
import pytest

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


# -- the compiled controller against the Python it replaced --------------------------------


class ReferencePortController:
    """The pure-Python controller the kernel replaced (kept as the reference)."""

    def __init__(self, max_damping: float, window: int = 1, tau: float = 0.0) -> None:
        self.tau = float(tau)
        self._v = (0.0, 0.0, 0.0)
        if not (max_damping >= 0 and window >= 1):
            raise ValueError("max_damping: must be >= 0; window: must be >= 1")
        self.max_damping = float(max_damping)
        self.window = int(window)
        self.energy = 0.0
        self.dissipated = 0.0
        self.active_ticks = 0
        self._held = (0.0, 0.0, 0.0)
        self._last: tuple[float, float, float] | None = None
        self._hist: list[tuple[float, float, float]] = []

    def step(self, force: np.ndarray, position: np.ndarray, dt: float) -> np.ndarray:
        fx, fy, fz = float(force[0]), float(force[1]), float(force[2])
        x = (float(position[0]), float(position[1]), float(position[2]))
        last = self._last
        if last is not None:
            hx, hy, hz = self._held
            self.energy -= hx * (x[0] - last[0]) + hy * (x[1] - last[1]) + hz * (x[2] - last[2])
        self._last = x
        hist = self._hist
        hist.append(x)
        if len(hist) > self.window + 1:
            del hist[0]
        lam = 0.0
        vx = vy = vz = 0.0
        n = len(hist) - 1
        if n >= 1 and dt > 0:
            x0 = hist[0]
            s = 1.0 / (n * dt)
            vx, vy, vz = (x[0] - x0[0]) * s, (x[1] - x0[1]) * s, (x[2] - x0[2]) * s
            if self.tau > 0:
                a = dt / (dt + self.tau)
                px, py, pz = self._v
                vx, vy, vz = px + a * (vx - px), py + a * (vy - py), pz + a * (vz - pz)
                self._v = (vx, vy, vz)
            v2 = vx * vx + vy * vy + vz * vz
            if v2 > 1e-18:
                p = fx * vx + fy * vy + fz * vz  # power the force would deliver to the hand
                budget = self.energy / dt
                if p > budget:
                    lam = min((p - budget) / v2, max(p, 0.0) / v2 + self.max_damping)
        if lam > 0.0:
            fx -= lam * vx
            fy -= lam * vy
            fz -= lam * vz
            self.dissipated += lam * (vx * vx + vy * vy + vz * vz) * dt
            self.active_ticks += 1
        self._held = (fx, fy, fz)
        return np.array([fx, fy, fz])


@pytest.mark.parametrize(("window", "tau"), [(1, 0.0), (4, 0.0), (1, 0.003), (8, 0.01)])
def test_the_compiled_controller_is_the_python_one_bit_for_bit(window, tau):
    rng = np.random.default_rng(window)
    fast = PredictivePortController(20.0, window, tau)
    ref = ReferencePortController(20.0, window, tau)
    x = np.zeros(3)
    for n in range(3000):
        x = x + rng.normal(scale=2e-5, size=3) * (n % 7 != 0)  # now and then at rest
        force = rng.normal(scale=2.0, size=3)
        out = fast.step(force, x, DT)
        assert np.array_equal(out, ref.step(force, x, DT))
        assert fast.energy == ref.energy and fast.dissipated == ref.dissipated
    assert fast.active_ticks == ref.active_ticks > 50
    # step_into: the same numbers into the controller's own array
    again = PredictivePortController(20.0, window, tau)
    rng = np.random.default_rng(window)
    x = np.zeros(3)
    for n in range(3000):
        x = x + rng.normal(scale=2e-5, size=3) * (n % 7 != 0)
        force = rng.normal(scale=2.0, size=3)
        out = again.step_into(force, x, DT)
    assert again.energy == fast.energy and np.array_equal(out, fast._out)
