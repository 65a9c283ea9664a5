"""Safety stage: clamp, slew, NaN guard, watchdog, latching e-stop (virtual time)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from operator_client.safety import (
    FLAG_CLAMPED,
    FLAG_ESTOP,
    FLAG_NAN,
    FLAG_WATCHDOG,
    EStop,
    SafetyConfig,
    SafetyFilter,
    Watchdog,
    clamp_magnitude,
    magnitude,
    slew_limit,
)

DT = 0.001


def engaged(config: SafetyConfig | None = None) -> SafetyFilter:
    f = SafetyFilter(config or SafetyConfig(slew_rate=1e9))
    for _ in range(f.config.engage_ticks):
        f.filter((0.0, 0.0, 0.0), DT)
    assert f.engaged
    return f


def test_clamp_keeps_direction():
    f, clamped = clamp_magnitude((30.0, 0.0, 40.0), 8.0)
    assert clamped and f == pytest.approx((4.8, 0.0, 6.4))
    assert clamp_magnitude((1.0, 2.0, 2.0), 8.0) == ((1.0, 2.0, 2.0), False)


def test_filter_clamps_to_device_maximum():
    f = engaged()
    out = f.filter((0.0, 0.0, 50.0), DT)
    assert out == pytest.approx((0, 0, 8.0)) and f.flags & FLAG_CLAMPED


def test_slew_limit_per_tick():
    out, limited = slew_limit((0.0, 0.0, 0.0), (0.0, 0.0, 5.0), 2.0)
    assert limited and out == pytest.approx((0, 0, 2.0))
    f = engaged(SafetyConfig(slew_rate=2000.0))
    forces = [f.filter((0.0, 0.0, 7.0), DT)[2] for _ in range(5)]
    assert forces == pytest.approx([2.0, 4.0, 6.0, 7.0, 7.0])


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_nan_never_reaches_the_output(bad):
    f = engaged()
    f.filter((0.0, 0.0, 3.0), DT)
    outputs = []
    for _ in range(200):
        out = f.filter((bad, 0.0, 3.0), DT)
        assert all(math.isfinite(x) for x in out)
        outputs.append(out)
    assert f.flags & FLAG_NAN and f.counters.nan == 200
    # the last finite force is held and ramped down by the watchdog
    assert outputs[0][2] <= 3.0 and outputs[-1] == (0.0, 0.0, 0.0)


def test_watchdog_ramps_to_zero_on_a_stall_and_recovers():
    cfg = SafetyConfig(slew_rate=1e9, late_bound=0.002, ramp_time=0.05, recover_time=0.1)
    f = engaged(cfg)
    f.filter((0.0, 0.0, 4.0), DT)
    # a stalled loop: every tick late for 80 ms
    stalled = [f.filter((0.0, 0.0, 4.0), DT, lateness=0.0025)[2] / 4.0 for _ in range(80)]
    assert stalled[cfg.late_ticks - 2] == 1.0  # the first late ticks cost nothing
    assert stalled[cfg.late_ticks - 1] == pytest.approx(1 - DT / 0.05)
    assert stalled[-1] == 0.0 and f.flags & FLAG_WATCHDOG
    gains = [f.filter((0.0, 0.0, 4.0), DT)[2] / 4.0 for _ in range(200)]
    # never steps; held at zero until 100 ms passed without a fault, back up in 50
    steps = np.abs(np.diff(stalled + gains))
    assert steps.max() <= DT / 0.05 + 1e-12
    assert gains[98] == 0.0
    assert 0.0 < gains[120] < 1.0
    assert gains[-1] == pytest.approx(1.0)
    assert f.watchdog.trips == 1


def test_watchdog_on_a_tick_within_the_bound_does_nothing():
    f = engaged()
    out = f.filter((0.0, 0.0, 4.0), DT, lateness=0.0019)
    assert out[2] == 4.0 and not f.flags & FLAG_WATCHDOG


@pytest.mark.parametrize("fault", ["mesh", "device"])
def test_watchdog_trips_on_missing_mesh_or_silent_device(fault):
    f = engaged(SafetyConfig(slew_rate=1e9, ramp_time=0.02))
    kwargs = {"mesh_ok": False} if fault == "mesh" else {"device_ok": False}
    outs = [f.filter((0.0, 0.0, 2.0), DT, **kwargs)[2] for _ in range(40)]
    assert outs[0] == pytest.approx(2.0 * (1 - 0.05))
    assert outs[19] == 0.0 and outs[-1] == 0.0
    assert ("mesh missing" if fault == "mesh" else "device not answering") in f.counters.reasons


def test_watchdog_gain_alone():
    w = Watchdog(ramp_time=0.01, recover_time=0.0)
    assert w.update(0.005, ("late tick",)) == 0.5
    assert w.update(0.005, ()) == 1.0
    assert w.trips == 1


def test_estop_latches_until_reset_and_reset_is_refused_while_held():
    f = engaged()
    assert f.filter((0.0, 0.0, 3.0), DT) == (0.0, 0.0, 3.0)
    assert f.filter((0.0, 0.0, 3.0), DT, estop_input=True) == (0.0, 0.0, 0.0)
    assert f.flags & FLAG_ESTOP
    for _ in range(10):  # released: still latched
        assert f.filter((0.0, 0.0, 3.0), DT) == (0.0, 0.0, 0.0)
    f.filter((0.0, 0.0, 3.0), DT, estop_input=True)
    assert not f.reset_estop()  # input still asserted
    f.filter((0.0, 0.0, 3.0), DT)
    assert f.reset_estop()
    # after a reset forces re-engage only once they have been small (no kick)
    assert f.filter((0.0, 0.0, 3.0), DT) == (0.0, 0.0, 0.0)
    for _ in range(3):
        f.filter((0.0, 0.0, 0.1), DT)
    assert f.filter((0.0, 0.0, 3.0), DT)[2] > 0


def test_estop_class():
    e = EStop()
    assert not e.update(False)
    e.trip("command")
    assert e.latched and e.reason == "command"
    assert e.reset() and not e.latched


def test_engage_gate_waits_for_small_force():
    f = SafetyFilter(SafetyConfig(engage_ticks=3, engage_force=0.2))
    assert f.filter((0.0, 0.0, 5.0), DT) == (0.0, 0.0, 0.0)  # device started inside something
    for _ in range(3):
        f.filter((0.0, 0.0, 0.05), DT)
    assert f.engaged and magnitude(f.filter((0.0, 0.0, 1.0), DT)) > 0


def test_config_validation_names_the_field():
    with pytest.raises(ValueError, match="max_force"):
        SafetyConfig(max_force=0)
    with pytest.raises(ValueError, match="slew_rate"):
        SafetyConfig(slew_rate=math.nan)
