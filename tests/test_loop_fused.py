"""The loop's compiled nominal tick against the stage path, for every kind of device.

:meth:`HapticLoop.tick` reads the device its own way (the sim hand's compiled read,
the replay device's ``read()``, the Falcon driver's packet exchange), then runs a
nominal tick from the accepted position to the force as one compiled call
(:func:`operator_client.loop.nominal_force_tick`) and every other tick stage by stage;
both must give the same bits. Each run here is rendered twice, with the kernel and with
it turned off (``loop.fuse = False``: the stage path for every tick), through the events
that make a tick non-nominal: the workspace end stop, a NaN sample, a NaN force,
clamping and slewing, pose and material updates of a touched object, an e-stop, late
ticks (a stall), a device that stops answering, a loose grip (passivity). The
bookkeeping both paths share is checked against the rows themselves (counters = flagged
rows, the watchdog's clear time = the time since its last fault, ...).
"""

from __future__ import annotations

import numpy as np
import pytest

from operator_client.blend import ModelUpdater
from operator_client.devices.falcon.device import FalconDevice
from operator_client.devices.falcon.emulator import EmulatedFalcon, dummy_firmware, homing_then
from operator_client.devices.sim import HandParams, SimDevice, Trajectory, press, strokes
from operator_client.loop import HapticLoop, LoopConfig, Pacer
from operator_client.meshes import box
from operator_client.passivity import S_LAST_FORCE, S_VELOCITY
from operator_client.proxy import IO_PROXY, ProxyRenderer
from operator_client.render_offline import ReplayDevice
from operator_client.safety import FLAG_CLAMPED, FLAG_SLEWED, SafetyConfig, SafetyFilter
from operator_client.world import F_STIFFNESS, Material, Pose, World

FLAGS = 13  # the state row's flags column (operator_client.records.S["flags"])


def _world() -> World:
    return World.from_meshes(
        [box((0.02, 0.02, 0.01)), box((0.01, 0.01, 0.01), (0.0, 0.03, 0.0))],
        Material(2000.0, 0.5, 0.3, 0.2, True),
    )


def _sim(trajectory, hand=None):
    return lambda: SimDevice(trajectory, seed=4, hand=hand, workspace_radius=0.03)


def _replay(positions):
    return lambda: ReplayDevice(positions, 0.001)


FALCON_BLOB = dummy_firmware(seed=11)


def _falcon(hand):
    def build():
        emu = EmulatedFalcon(hand=homing_then(hand), firmware=FALCON_BLOB)
        dev = FalconDevice(emu, FALCON_BLOB, log=lambda s: None)
        dev.open()
        dev.emulator = emu  # (for the state comparison)
        return dev

    return build


def _run(make_device, fused: bool, events=None, ticks=2500, safety=None, world=None):
    world = world if world is not None else _world()
    device = make_device()
    renderer = ProxyRenderer(world, 0.001)
    loop = HapticLoop(
        device, ModelUpdater(renderer), SafetyFilter(safety), LoopConfig(realtime=False)
    )
    loop.fuse = fused
    rows = np.empty((ticks, 19))
    for i in range(ticks):
        lateness = 0.0
        if events is not None:
            lateness = events(i, loop)
        loop.tick(lateness)
        rows[i] = loop.fill_row(0.0, 0.0, 0).tolist()
    return rows, loop


def _device_state(d) -> list:
    if isinstance(d, SimDevice):
        return [d.position, d.velocity, d.force, d.time, d.forces_received]
    if isinstance(d, ReplayDevice):
        return [d.force, d.i]
    emu = d.emulator
    return [d.motor_words, d._position, d.replies, d.missed, emu.state, emu.last_words, emu.time]


def _loop_state(loop: HapticLoop) -> list:
    sf, wd, u = loop.safety, loop.safety.watchdog, loop.updater
    return [
        loop.ticks,
        loop._time,
        loop.position,
        loop.force,
        loop.device_errors,
        sf.counters,
        (wd.gain, wd.clear_for, wd.trips, wd.reasons),
        (sf.late_run, sf.output, sf._last_finite, sf.flags, sf.engaged, sf.estop.latched),
        loop.passivity.state,
        u.output,
        u.offset,
        u._contact_normal,
        u._contact_proxy,
        u.renderer.io,
        u.renderer.mask,
        *_device_state(loop.device),
    ]


def _same(make_device, **kw) -> tuple[np.ndarray, HapticLoop]:
    a, la = _run(make_device, True, **kw)
    b, lb = _run(make_device, False, **kw)
    # the kernel carried most ticks, the other run none
    assert la.nominal_ticks > 0.5 * la.ticks and lb.nominal_ticks == 0
    np.testing.assert_array_equal(a, b)
    for x, y in zip(_loop_state(la), _loop_state(lb), strict=True):
        if isinstance(x, np.ndarray):
            np.testing.assert_array_equal(x, y)
        else:
            assert x == y
    _check_bookkeeping(a, la)
    return a, la


def _check_bookkeeping(rows: np.ndarray, loop: HapticLoop) -> None:
    """The state both paths keep, against what the rows say happened."""
    flags = rows[:, FLAGS].astype(int)
    c = loop.safety.counters
    assert c.clamped == int(np.count_nonzero(flags & FLAG_CLAMPED))
    assert c.slewed == int(np.count_nonzero(flags & FLAG_SLEWED))
    # the passivity observer holds the force the device got last
    np.testing.assert_array_equal(loop.passivity.state[S_LAST_FORCE : S_LAST_FORCE + 3], loop.force)
    np.testing.assert_array_equal(rows[-1, 7:10], loop.force)
    wd = loop.safety.watchdog
    if wd.trips == 0:
        assert wd.clear_for == np.inf
    elif not wd.reasons:  # the time since the last faulty tick, summed tick by tick
        clear = 0.0
        for _ in range(loop.ticks - _last_fault_tick(loop)):
            clear += loop.dt
        assert wd.clear_for == clear
    if isinstance(loop.device, SimDevice):
        assert loop.device.forces_received == loop.ticks
    if isinstance(loop.device, ReplayDevice):
        np.testing.assert_array_equal(loop.device.force, loop.force)


def _last_fault_tick(loop: HapticLoop) -> int:
    return loop._last_fault_tick


@pytest.fixture(autouse=True)
def _record_faults(monkeypatch):
    """Note the tick of each watchdog fault (the independent count of its clear time)."""
    from operator_client.safety import Watchdog

    real = Watchdog.update

    def update(self, dt, faults):
        if faults:
            self._fault_ticks = getattr(self, "_fault_ticks", 0) + 1
        return real(self, dt, faults)

    monkeypatch.setattr(Watchdog, "update", update)
    real_tick = HapticLoop.tick

    def tick(self, lateness_s=0.0):
        wd = self.safety.watchdog
        before = getattr(wd, "_fault_ticks", 0)
        force = real_tick(self, lateness_s)
        if getattr(wd, "_fault_ticks", 0) != before:
            self._last_fault_tick = self.ticks
        return force

    monkeypatch.setattr(HapticLoop, "tick", tick)


def _updates_estop_stall(i: int, loop: HapticLoop) -> float:
    if i == 1300:  # a pose update while pressing: blended over many ticks
        loop.updater.request_pose(0, Pose(translation=np.array([0.0, 0.0, 0.001])))
    if i == 1700:  # a stiffer material while pressing: the force step becomes an offset
        loop.updater.request_material(0, Material(3000.0, 0.5, 0.3, 0.2, True))
    if i == 2600:
        loop.estop_requested = True
    if i == 2700:
        loop.safety.reset_estop()
    return 0.003 if 900 <= i < 915 else 0.0  # a stall: the watchdog ramps


def _press_positions(n: int, nan_at=()) -> np.ndarray:
    """A replayed press on the box top (z = 0.005 + r): down 6 mm, sideways, up."""
    t = np.arange(n) * 0.001
    p = np.zeros((n, 3))
    p[:, 2] = 0.012 - 0.009 * np.clip(t / 0.8, 0.0, 1.0) + 0.012 * np.clip(t - 2.6, 0.0, 1.0)
    p[:, 0] = 0.006 * np.sin(2.0 * t)
    for i in nan_at:
        p[i] = np.nan
    return p


# -- the sim hand -----------------------------------------------------------------------


def test_sim_kernel_equals_the_stages_on_strokes_with_clamping_and_slewing():
    # a hard press on a 2000 N/m box against a 2 N clamp and a 2 N/s slew limit
    limits = SafetyConfig(max_force=2.0, slew_rate=2.0)
    path = strokes((0.0, 0.0, 0.01), (0, 0, 1), (1, 0, 0), length=0.015, depth=0.012)
    rows, _ = _same(_sim(path), safety=limits)
    assert rows[:, 7:10].any()  # there was contact force
    flags = rows[:, FLAGS].astype(int)
    assert (flags & FLAG_CLAMPED).any() and (flags & FLAG_SLEWED).any()


def test_sim_kernel_equals_the_stages_through_the_end_stop_and_a_loose_grip():
    # the hand wants to go 40 mm out: the 30 mm workspace sphere stops it
    far = Trajectory([(0.0, (0.0, 0.0, 0.016)), (0.5, (0.0, 0.0, 0.0085)), (1.0, (0, 0, 0.04))])
    _, loop = _same(_sim(far, HandParams(damping_ratio=0.02)), ticks=1500)
    assert np.linalg.norm(loop.device.position) == pytest.approx(0.03)
    assert loop.passivity.dissipated > 0.0


def test_sim_kernel_equals_the_stages_with_updates_estop_and_late_ticks():
    _, loop = _same(
        _sim(press((0.0, 0.0, 0.01), depth=0.004, hold=2.0)),
        events=_updates_estop_stall,
        ticks=3500,
    )
    c = loop.safety.counters
    assert c.estop_ticks > 0 and c.watchdog_ticks > 0 and loop.updater.blended >= 2


def test_sim_kernel_equals_the_stages_for_a_plain_callable_path():
    # a callable that is not a Trajectory: the device's Python read, the same kernel
    _same(_sim(lambda t: np.array([0.0, 0.0, 0.012 - 0.006 * min(t, 1.0)])), ticks=1500)


def test_a_nan_force_goes_through_the_safety_stage():
    world = _world()
    loop = HapticLoop(
        SimDevice(press((0.0, 0.0, 0.01)), seed=1),
        ModelUpdater(ProxyRenderer(world, 0.001)),
        SafetyFilter(),
        LoopConfig(),
    )
    for _ in range(900):
        loop.tick()
    world.frames[0, F_STIFFNESS] = np.nan  # a NaN stiffness poisons the renderer's force
    before = loop.nominal_ticks
    force = loop.tick()
    assert loop.nominal_ticks == before + 1  # the kernel ran, the safety stage took over
    assert np.all(np.isfinite(force)) and loop.safety.counters.nan == 1


def test_a_nan_force_equals_the_stages():
    def poison(i: int, loop: HapticLoop) -> float:
        if i == 900:
            loop.updater.world.frames[0, F_STIFFNESS] = np.nan
        if i == 910:
            loop.updater.world.frames[0, F_STIFFNESS] = 2000.0
        return 0.0

    _, loop = _same(_sim(press((0.0, 0.0, 0.01))), events=poison, ticks=1400)
    assert loop.safety.counters.nan == 10


def test_a_watched_deadman_reads_the_buttons_even_where_read_position_exists():
    # the sim hand has no buttons: a dead-man on it is never held, so the e-stop latches
    # (read_position reports no buttons; the loop must read() when buttons are watched)
    loop = HapticLoop(
        SimDevice(press((0.0, 0.0, 0.01))),
        ModelUpdater(ProxyRenderer(_world(), 0.001)),
        SafetyFilter(),
        LoopConfig(deadman_button=0),
    )
    loop.tick()
    assert loop.safety.estop.latched and loop.nominal_ticks == 0


# -- the replay device (mmt render) ---------------------------------------------------------


def test_replay_kernel_equals_the_stages_with_nan_samples_updates_estop_and_stalls():
    positions = _press_positions(3500, nan_at=(400, 401, 1200, 2000))
    limits = SafetyConfig(max_force=12.0, slew_rate=1000.0)
    rows, loop = _same(_replay(positions), events=_updates_estop_stall, ticks=3500, safety=limits)
    flags = rows[:, FLAGS].astype(int)
    assert (flags & FLAG_SLEWED).any() and rows[:, 9].max() > 5.0
    assert loop.safety.counters.reasons["device not answering"] == 4  # the NaN samples
    assert loop.safety.counters.watchdog_ticks > 0 and loop.safety.counters.estop_ticks > 0


def test_replay_kernel_equals_the_stages_through_the_clamp_and_a_loose_sample_stream():
    # a 3 N clamp on a 12 N press, and a stretch of 20 NaN samples (the watchdog ramps
    # the force down while the position is held, then recovers)
    positions = _press_positions(3000, nan_at=range(1500, 1520))
    rows, loop = _same(_replay(positions), ticks=3000, safety=SafetyConfig(max_force=3.0))
    assert (rows[:, FLAGS].astype(int) & FLAG_CLAMPED).any()
    assert loop.safety.counters.reasons.get("device not answering", 0) > 0


# -- the emulated Falcon (the driver's packet exchange, its forward kinematics) --------------


def test_falcon_kernel_equals_the_stages_through_homing_a_press_and_silence():
    # a slab below the homing gesture's path; press it after homing (1.4 s), then the
    # power supply goes: stale samples (the kernel holds the position), then the timeout
    world = World.from_meshes([box((0.02, 0.02, 0.01), center=(0.0, 0.0, -0.02))])
    top = np.array([0.0, 0.0, -0.01 + 0.001])

    def events(i: int, loop: HapticLoop) -> float:
        if i == 2600:
            loop.device.emulator.stop_answering()
        return 0.003 if 2200 <= i < 2205 else 0.0

    rows, loop = _same(
        _falcon(press(top, depth=0.004, hold=2.0)),
        events=events,
        ticks=2700,
        world=world,
        safety=SafetyConfig(slew_rate=500.0),
    )
    assert loop.device.homed and rows[:, 9].max() > 0.5  # pressing the slab
    assert loop.device.missed > 0


# -- warming ------------------------------------------------------------------------------


class _Clock:
    """Virtual ns; each read costs 1 us, a sleep lands 20 us early of the spin start."""

    def __init__(self) -> None:
        self.now = 10**9

    def clock(self) -> int:
        self.now += 1000
        return self.now

    def sleep(self, seconds: float) -> None:
        self.now += int(seconds * 1e9)


def _paced_rows(warm: bool, fused: bool, make_device) -> tuple[np.ndarray, int]:
    world = _world()
    device = make_device()
    rows: list[list[float]] = []
    loop = HapticLoop(
        device,
        ModelUpdater(ProxyRenderer(world, 0.001)),
        SafetyFilter(),
        LoopConfig(realtime=False, warm=warm),
        record=lambda r: rows.append(r.tolist()),
    )
    loop.fuse = fused
    warmed = [0]
    real_warm = loop.warm

    def counting_warm() -> None:
        warmed[0] += 1
        real_warm()

    loop.warm = counting_warm
    c = _Clock()
    loop.run(Pacer(1_000_000, 150_000, clock=c.clock, sleep=c.sleep), 2000)
    out = np.array(rows)
    out[:, 2:4] = 0.0  # lateness and compute: virtual clock reads, differ by the warm's reads
    parts = [out.ravel(), loop.passivity.state, loop.updater.renderer.io]
    parts += [np.ravel(np.asarray(x, dtype=float)) for x in _device_state(device)]
    return np.concatenate(parts), warmed[0]


@pytest.mark.parametrize("kind", ["sim", "replay"])
def test_warming_in_the_spin_changes_nothing(kind):
    if kind == "sim":
        make = _sim(strokes((0.0, 0.0, 0.01), (0, 0, 1), (1, 0, 0), length=0.015))
    else:
        make = _replay(_press_positions(2000))
    for fused in (True, False):
        cold, n_cold = _paced_rows(False, fused, make)
        warm, n_warm = _paced_rows(True, fused, make)
        assert n_cold == 0 and n_warm == 2000
        np.testing.assert_array_equal(cold, warm)


def test_the_warm_runs_at_the_predicted_next_position():
    # the next tick's read, predicted: the position plus one tick of the port's filtered
    # velocity; the scratch proxy goes where the next tick's will (same bits: the next tick
    # reads exactly that position here, a replay of the prediction)
    world = _world()
    loop = HapticLoop(
        _sim(press((0.0, 0.0, 0.01), depth=0.004))(),
        ModelUpdater(ProxyRenderer(world, 0.001)),
        SafetyFilter(),
        LoopConfig(realtime=False),
    )
    for _ in range(900):
        loop.tick()
    velocity = loop.passivity.state[S_VELOCITY : S_VELOCITY + 3]
    assert np.abs(velocity).max() > 1e-4  # (the hand is moving)
    expected = [float(x) + float(v) * loop.dt for x, v in zip(loop.position, velocity, strict=True)]
    loop.warm()
    assert loop._warm_goal.tolist() == expected
    warmed_proxy = loop._scratch_arrays["renderer.io"][IO_PROXY : IO_PROXY + 3].copy()
    twin = _run_at(loop, np.array(expected))
    np.testing.assert_array_equal(warmed_proxy, twin)


def _run_at(loop: HapticLoop, position: np.ndarray) -> np.ndarray:
    """The proxy after a stage-path tick at ``position`` on a copy of the loop's renderer."""
    r = loop.updater.renderer
    snap = r.snapshot()
    r.step(position, loop.dt)
    proxy = r.io[IO_PROXY : IO_PROXY + 3].copy()
    r.restore(snap)
    return proxy


def test_a_kernel_argument_of_the_wrong_layout_is_named():
    world = _world()
    renderer = ProxyRenderer(world, 0.001)
    renderer.io = np.zeros(2 * renderer.io.shape[0])[::2]  # a strided view: not C-contiguous
    with pytest.raises(ValueError, match=r"renderer\.io: .*not C-contiguous"):
        HapticLoop(
            _sim(press((0.0, 0.0, 0.01)))(),
            ModelUpdater(renderer),
            SafetyFilter(),
            LoopConfig(realtime=False),
        )
