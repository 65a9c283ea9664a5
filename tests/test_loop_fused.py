"""The fused loop tick (one compiled call for a nominal sim tick) against the stage path.

:meth:`HapticLoop.tick` runs a nominal tick of a scripted sim hand as
:func:`operator_client.loop.fused_sim_tick` and every other tick stage by stage; both
must give the same bits. Each run here is rendered twice, fused and with fusing turned
off (``loop._fused = None``: the stage path for every tick), through the events that
hand a tick back to Python: the workspace end stop, a NaN force, clamping and slewing,
a pose update of a touched object, an e-stop, late ticks, a loose grip (passivity).
"""

from __future__ import annotations

import numpy as np

from operator_client.blend import ModelUpdater
from operator_client.devices.sim import HandParams, SimDevice, Trajectory, press, strokes
from operator_client.loop import HapticLoop, LoopConfig, Pacer, fused_sim_tick
from operator_client.meshes import box
from operator_client.proxy import ProxyRenderer
from operator_client.safety import SafetyConfig, SafetyFilter
from operator_client.world import F_STIFFNESS, Material, Pose, World


def _world() -> World:
    return World.from_meshes(
        [box((0.02, 0.02, 0.01)), box((0.01, 0.01, 0.01), (0.0, 0.03, 0.0))],
        Material(2000.0, 0.5, 0.3, 0.2, True),
    )


def _run(trajectory, fused: bool, events=None, ticks=2500, hand=None, safety=None):
    world = _world()
    device = SimDevice(trajectory, seed=4, hand=hand, workspace_radius=0.03)
    loop = HapticLoop(
        device,
        ModelUpdater(ProxyRenderer(world, 0.001)),
        SafetyFilter(safety),
        LoopConfig(realtime=False),
    )
    if not fused:
        loop._fused = None
    rows = np.empty((ticks, 19))
    for i in range(ticks):
        lateness = 0.0
        if events is not None:
            lateness = events(i, loop)
        loop.tick(lateness)
        rows[i] = loop.fill_row(0.0, 0.0, 0).tolist()
    return rows, loop


def _same(trajectory, **kw):
    a, la = _run(trajectory, True, **kw)
    b, lb = _run(trajectory, False, **kw)
    assert la._fused is not None and lb._fused is None
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(la.device.position, lb.device.position)
    np.testing.assert_array_equal(la.device.velocity, lb.device.velocity)
    assert la.safety.counters == lb.safety.counters
    wa, wb = la.safety.watchdog, lb.safety.watchdog
    assert (wa.gain, wa.clear_for, wa.trips) == (wb.gain, wb.clear_for, wb.trips)
    assert (la.safety.late_run, la.safety.output) == (lb.safety.late_run, lb.safety.output)
    assert (la.ticks, la._time, la.device.time) == (lb.ticks, lb._time, lb.device.time)
    assert la.device.forces_received == lb.device.forces_received
    assert la.passivity.dissipated == lb.passivity.dissipated
    np.testing.assert_array_equal(la.updater._contact_normal, lb.updater._contact_normal)
    np.testing.assert_array_equal(la.updater._contact_proxy, lb.updater._contact_proxy)
    return a


def test_fused_ticks_equal_the_stages_on_strokes_with_clamping_and_slewing():
    # a hard press on a 2000 N/m box against a 2 N clamp and a 2 N/s slew limit
    limits = SafetyConfig(max_force=2.0, slew_rate=2.0)
    path = strokes((0.0, 0.0, 0.01), (0, 0, 1), (1, 0, 0), length=0.015, depth=0.012)
    rows = _same(path, safety=limits)
    assert rows[:, 7:10].any()  # there was contact force
    assert (rows[:, 13].astype(int) & 2).any() and (rows[:, 13].astype(int) & 4).any()


def test_fused_ticks_equal_the_stages_through_the_end_stop_and_a_loose_grip():
    # the hand wants to go 40 mm out: the 30 mm workspace sphere stops it (Python's part)
    far = Trajectory([(0.0, (0.0, 0.0, 0.016)), (0.5, (0.0, 0.0, 0.0085)), (1.0, (0, 0, 0.04))])
    _same(far, ticks=1500, hand=HandParams(damping_ratio=0.02))


def test_fused_ticks_equal_the_stages_with_updates_estop_and_late_ticks():
    def events(i: int, loop: HapticLoop) -> float:
        if i == 1300:  # a pose update while pressing: blended over many ticks
            loop.updater.request_pose(0, Pose(translation=np.array([0.0, 0.0, 0.001])))
        if i == 1700:  # a stiffer material while pressing: the force step becomes an offset
            loop.updater.request_material(0, Material(3000.0, 0.5, 0.3, 0.2, True))
        if i == 2600:
            loop.estop_requested = True
        if i == 2700:
            loop.safety.reset_estop()
        return 0.003 if 900 <= i < 915 else 0.0  # a stall: the watchdog ramps

    _same(press((0.0, 0.0, 0.01), depth=0.004, hold=2.0), events=events, ticks=3500)


def test_a_nan_force_goes_through_the_safety_stage():
    world = _world()
    device = SimDevice(press((0.0, 0.0, 0.01)), seed=1)
    loop = HapticLoop(
        device, ModelUpdater(ProxyRenderer(world, 0.001)), SafetyFilter(), LoopConfig()
    )
    for _ in range(900):
        loop.tick()
    assert loop._fused is not None
    world.frames[0, F_STIFFNESS] = np.nan  # a NaN stiffness poisons the renderer's force
    force = loop.tick()
    assert np.all(np.isfinite(force)) and loop.safety.counters.nan >= 1


def test_fused_is_used_only_for_scripted_sim_hands():
    world = _world()

    def updater():
        return ModelUpdater(ProxyRenderer(world, 0.001))

    path = SimDevice(lambda t: np.array([0.0, 0.0, 0.01]))  # a plain callable
    assert HapticLoop(path, updater(), SafetyFilter(), LoopConfig())._fused is None
    watched = LoopConfig(deadman_button=0)
    dev = SimDevice(press((0, 0, 0)))
    assert HapticLoop(dev, updater(), SafetyFilter(), watched)._fused is None
    slow = SafetyFilter(SafetyConfig(device_timeout=0.0005))
    assert HapticLoop(SimDevice(press((0, 0, 0))), updater(), slow, LoopConfig())._fused is None
    assert fused_sim_tick is not None


class _Clock:
    """Virtual ns; each read costs 1 us, a sleep lands 20 us early of the spin start."""

    def __init__(self) -> None:
        self.now = 10**9

    def clock(self) -> int:
        self.now += 1000
        return self.now

    def sleep(self, seconds: float) -> None:
        self.now += int(seconds * 1e9)


def _paced_rows(warm: bool, fused: bool) -> tuple[np.ndarray, int]:
    world = _world()
    device = SimDevice(strokes((0.0, 0.0, 0.01), (0, 0, 1), (1, 0, 0), length=0.015), seed=2)
    rows: list[list[float]] = []
    loop = HapticLoop(
        device,
        ModelUpdater(ProxyRenderer(world, 0.001)),
        SafetyFilter(),
        LoopConfig(realtime=False, warm=warm),
        record=lambda r: rows.append(r.tolist()),
    )
    if not fused:
        loop._fused = None
        loop._warm_state()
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
    state = np.concatenate(
        [loop.passivity.state, loop.updater.renderer.io, device.position, device.velocity]
    )
    return np.concatenate([out.ravel(), state]), warmed[0]


def test_warming_in_the_spin_changes_nothing():
    for fused in (True, False):
        cold, n_cold = _paced_rows(False, fused)
        warm, n_warm = _paced_rows(True, fused)
        assert n_cold == 0 and n_warm == 2000
        np.testing.assert_array_equal(cold, warm)
