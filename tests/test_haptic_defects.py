"""Issue 9's defects, one test each (each failed on main before its fix)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from operator_client.safety import FLAG_WATCHDOG, SafetyConfig, SafetyFilter, slew_limit

DT = 0.001


def engaged(config: SafetyConfig | None = None) -> SafetyFilter:
    f = SafetyFilter(config or SafetyConfig(slew_rate=1e9))
    for _ in range(f.config.engage_ticks):
        f.filter((0.0, 0.0, 0.0), DT)
    assert f.engaged
    return f


# -- defect 2: one late tick must not cost ~150 ms of force ---------------------------------


def test_one_late_tick_keeps_the_full_force():
    f = engaged(SafetyConfig(slew_rate=2000.0))
    for _ in range(5):
        f.filter((0.0, 0.0, 4.0), DT)
    out = [f.filter((0.0, 0.0, 4.0), DT, lateness=0.0025)[2]]  # one 2.5 ms hiccup
    out += [f.filter((0.0, 0.0, 4.0), DT)[2] for _ in range(200)]
    assert min(out) == pytest.approx(4.0)  # main: 51 ms at zero, full force after 149 ms
    assert f.watchdog.trips == 0


def test_a_stalled_loop_still_ramps_the_force_to_zero():
    cfg = SafetyConfig(slew_rate=1e9, ramp_time=0.02)
    f = engaged(cfg)
    # every tick late (a stalled device / model): ramps down after cfg.late_ticks ticks
    outs = [f.filter((0.0, 0.0, 2.0), DT, lateness=0.003)[2] for _ in range(60)]
    assert outs[0] == 2.0 and outs[-1] == 0.0 and f.flags & FLAG_WATCHDOG
    # one very long stall trips at once
    f = engaged(cfg)
    assert f.filter((0.0, 0.0, 2.0), DT, lateness=2 * cfg.stall_time)[2] < 2.0
    # after the faults clear the gain holds (it does not keep dropping), then ramps back
    f = engaged(cfg)
    f.filter((0.0, 0.0, 2.0), DT, device_ok=False)
    held = [f.filter((0.0, 0.0, 2.0), DT)[2] for _ in range(int(cfg.recover_time / DT) - 1)]
    assert min(held) == pytest.approx(held[0])
    later = [f.filter((0.0, 0.0, 2.0), DT)[2] for _ in range(60)]
    assert later[-1] == pytest.approx(2.0)


# -- defect 7: the slew limit limits the rise, not the release ------------------------------


def test_release_to_zero_is_immediate_rise_is_limited():
    f = engaged(SafetyConfig(slew_rate=2000.0))
    rise = [f.filter((0.0, 0.0, 8.0), DT)[2] for _ in range(5)]
    assert rise == pytest.approx([2.0, 4.0, 6.0, 8.0, 8.0])
    assert f.filter((0.0, 0.0, 0.0), DT) == (0.0, 0.0, 0.0)  # main: 6, 4, 2 N in free air
    # partial release is immediate too, a direction change is still limited
    out, limited = slew_limit((0.0, 0.0, 8.0), (0.0, 0.0, 3.0), 2.0)
    assert not limited and out == (0.0, 0.0, 3.0)
    out, limited = slew_limit((0.0, 0.0, 8.0), (8.0, 0.0, 0.0), 2.0)
    assert limited
    # the change is at most max_step away from some point of the segment [0, previous]
    s = max(0.0, min(1.0, out[2] / 8.0))
    assert math.dist(out, (0.0, 0.0, 8.0 * s)) == pytest.approx(2.0)
    out, limited = slew_limit((0.0, 0.0, 8.0), (0.0, 0.0, -8.0), 2.0)
    assert limited and out == pytest.approx((0.0, 0.0, -2.0))


def test_slew_limit_never_moves_further_than_the_capsule_random():
    rng = np.random.default_rng(3)
    for _ in range(500):
        prev = tuple(rng.normal(size=3) * 5)
        target = tuple(rng.normal(size=3) * 5)
        out, _ = slew_limit(prev, target, 1.0)
        p, t, o = np.array(prev), np.array(target), np.array(out)
        # brute force: distance from the segment [0, prev], sampled finely
        seg = np.linspace(0, 1, 4001)[:, None] * p
        assert np.min(np.linalg.norm(seg - o, axis=1)) <= 1.0 + 1e-3
        # and never farther from the target than the unlimited-release rule needs
        gap = np.min(np.linalg.norm(seg - t, axis=1))
        assert np.linalg.norm(o - t) <= max(0.0, gap - 1.0) + 1e-3
