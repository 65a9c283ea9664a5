"""Passivity observer/controller (operator_client.passivity) against closed forms and a
sampled virtual wall (Colgate & Schenkel: b > K T / 2 is needed without a controller)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from operator_client.passivity import (
    PassivityController,
    PassivityPort,
    filtered_velocity,
    observe_energy,
    observe_energy3,
    pc_damping,
)

COUNT = 38e-6  # m per encoder count, the Falcon at its workspace centre (haptics.md)


def test_observer_energy_of_a_sinusoid_is_the_closed_form():
    # f = F0 sin(w t), v = V0 sin(w t), whole periods, 1 kHz: sum sin^2 = N / 2 exactly
    dt, n, f0, v0 = 1e-3, 1000, 3.0, 0.2
    w = 2 * math.pi * 5.0
    e = 0.0
    for i in range(n):
        s = math.sin(w * i * dt)
        e = observe_energy(e, f0 * s, v0 * s, dt)
    assert e == pytest.approx(f0 * v0 * n * dt / 2, rel=1e-9)
    e3 = 0.0
    for i in range(n):
        s = math.sin(w * i * dt)
        e3 = observe_energy3(e3, f0 * s, -1.0, 2.0, v0 * s, 0.0, 0.5, dt)
    assert e3 == pytest.approx(f0 * v0 * n * dt / 2 + 1.0 * n * dt, rel=1e-9)


def test_damping_dissipates_exactly_the_deficit():
    e, v2, dt = -3e-4, 0.04, 1e-3
    alpha = pc_damping(e, v2, dt, math.inf)
    assert alpha * v2 * dt == pytest.approx(-e, rel=1e-12)
    assert pc_damping(e, v2, dt, 2.0) == 2.0
    assert pc_damping(1e-3, v2, dt, math.inf) == 0.0
    assert pc_damping(e, 0.0, dt, math.inf) == 0.0


def test_filtered_velocity_is_a_first_order_lowpass():
    # a constant-speed ramp: the filter converges to the speed as 1 - a^n
    dt, tau, speed = 1e-3, 2e-3, 0.3
    a = dt / (dt + tau)
    v = 0.0
    for i in range(1, 21):
        v = filtered_velocity(v, (i - 1) * dt * speed, i * dt * speed, dt, tau)
        assert v == pytest.approx(speed * (1 - (1 - a) ** i), rel=1e-9)
    assert filtered_velocity(0.0, 0.0, 1e-3, 1e-3, 0.0) == pytest.approx(1.0)


def test_port_energy_never_negative_without_a_cap():
    rng = np.random.default_rng(7)
    port = PassivityPort()
    for _ in range(2000):
        v = rng.normal(size=3) * 0.1
        f = rng.normal(size=3) - 5.0 * v  # on average the port gives energy out
        out = port.step(f, v, 1e-3)
        assert port.energy >= -1e-12 * max(1.0, abs(port.energy))
        assert out.shape == (3,)
    assert port.dissipated > 0.0 and port.active_ticks > 0
    # scalars in, scalar out
    port = PassivityPort()
    assert isinstance(port.step(-2.0, 0.1, 1e-3), float)
    assert port.energy >= -1e-15


def test_device_port_observes_the_held_force_work_of_a_sampled_spring():
    # position ramp x = u t against F = -k x sampled with a zero-order hold:
    # E = -sum F(n-1) dx = k u^2 dt^2 N (N - 1) / 2, i.e. the continuous k x^2 / 2
    # minus k u^2 dt^2 N / 2 (the sampled wall's lag)
    k, u, dt, n = 2000.0, 0.1, 1e-3, 50
    pc = PassivityController(dim=1, enabled=False)
    for i in range(n + 1):
        x = u * i * dt
        pc.step(-k * x, x, dt)
    expect = k * u * u * dt * dt * n * (n - 1) / 2
    assert pc.energy == pytest.approx(expect, rel=1e-9)
    assert pc.energy < 0.5 * k * (u * n * dt) ** 2
    assert pc.dissipated == 0.0


def _wall(passive: bool, seconds: float = 2.0, quantise: bool = True, bound: bool = True):
    """Loose-grip hand (damping ratio 0.02) pushing into a 2000 N/m wall at x = 0
    (zero wall damping), 1 kHz, force held between ticks, positions quantised.

    Returns (observed energy history, positions at 1 kHz, controller)."""
    m, kh, zeta, kw, dt, sub = 0.1, 300.0, 0.02, 2000.0, 1e-3, 20
    bh = 2 * zeta * math.sqrt(kh * m)
    target = -0.004
    x, v = 0.002, -0.05
    pc = PassivityController(dim=1, enabled=passive, bound_to_force=bound)
    energy, xs = [], []
    force = 0.0
    h = dt / sub
    true_energy = 0.0  # work the wall did on the hand, exactly (substep integral)
    for _ in range(int(seconds / dt)):
        for _ in range(sub):
            a = (kh * (target - x) - bh * v + force) / m
            v += h * a
            x_new = x + h * v
            true_energy -= force * (x_new - x)
            x = x_new
        sample = round(x / COUNT) * COUNT if quantise else x
        wall = kw * (0.0 - sample) if sample < 0 else 0.0
        force = pc.step(wall, sample, dt)
        energy.append(pc.energy)
        xs.append(x)
    return np.array(energy), np.array(xs), pc, true_energy


def _peak_to_peak(xs: np.ndarray, start: float, stop: float) -> float:
    w = xs[int(start * 1000) : int(stop * 1000)]
    return float(w.max() - w.min())


def test_sampled_wall_generates_energy_and_oscillates_without_the_controller():
    energy, xs, pc, true_energy = _wall(passive=False)
    assert energy.min() < -5e-3  # the observer sees the wall generating energy
    assert true_energy < -5e-3  # and the hand really received it
    assert _peak_to_peak(xs, 1.5, 2.0) > _peak_to_peak(xs, 0.3, 0.8)  # growing


@pytest.mark.parametrize("bound", [False, True])
def test_controller_keeps_the_wall_passive_and_the_hand_settles(bound):
    energy, xs, pc, true_energy = _wall(passive=True, bound=bound)
    assert energy.min() > -1e-3  # net observed energy >= -tolerance
    assert true_energy > -1e-3  # the real energy flow, integrated exactly
    assert pc.dissipated > 0.0
    assert _peak_to_peak(xs, 1.5, 2.0) < 0.5 * _peak_to_peak(xs, 0.0, 0.5)  # decays
    # to a limit cycle of a few encoder counts (the bound damper only takes force away)
    assert _peak_to_peak(xs, 1.5, 2.0) < (3 if not bound else 8) * COUNT


def test_controller_passes_the_force_through_when_passive_and_on_bad_samples():
    pc = PassivityController()
    out = pc.step(np.array([1.0, 2.0, 3.0]), np.zeros(3), 1e-3)
    assert np.array_equal(out, [1.0, 2.0, 3.0])
    out = pc.step(np.array([1.0, 2.0, 3.0]), np.array([np.nan, 0, 0]), 1e-3)
    assert np.array_equal(out, [1.0, 2.0, 3.0]) and math.isfinite(pc.energy)
    with pytest.raises(ValueError, match="force, position"):
        pc.step(np.zeros(2), np.zeros(3), 1e-3)
    with pytest.raises(ValueError, match="max_damping"):
        PassivityController(max_damping=0.0)


def test_controller_reset_forgets_in_place_and_behaves_like_a_new_one():
    """The haptic loop's compiled tick holds the controller's arrays by address: reset
    must zero them in place (a new array would leave the tick on the stale one) and then
    give what a fresh controller gives."""
    rng = np.random.default_rng(3)
    used = PassivityController(max_damping=5.0)
    arrays = [used.state, used._force, used._position, used._out]
    for _ in range(50):
        used.step(rng.normal(size=3), rng.normal(size=3) * 1e-3, 1e-3)
    assert used.energy != 0.0
    used.reset()
    after = [used.state, used._force, used._position, used._out]
    assert all(a is b for a, b in zip(arrays, after, strict=True))
    fresh = PassivityController(max_damping=5.0)
    for _ in range(50):
        f, p = rng.normal(size=3), rng.normal(size=3) * 1e-3
        assert np.array_equal(used.step(f, p, 1e-3), fresh.step(f, p, 1e-3))
    assert used.energy == fresh.energy and used.dissipated == fresh.dissipated
