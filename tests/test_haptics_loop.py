"""The haptic loop: pacing in virtual time, tick order, faults, and the haptic process."""

from __future__ import annotations

import math
import multiprocessing
import time

import numpy as np
import pytest

from operator_client.blend import ModelUpdater
from operator_client.devices.base import DeviceState, DeviceTimeoutError, HapticDevice
from operator_client.devices.sim import SimConfig, SimDevice, press
from operator_client.loop import (
    HapticLoop,
    HapticProcessConfig,
    LoopConfig,
    ObjectSpec,
    Pacer,
    haptic_main,
)
from operator_client.meshes import box
from operator_client.metrics import summarize
from operator_client.proxy import ProxyRenderer
from operator_client.records import (
    MESSAGE_DTYPE,
    STATE_DTYPE,
    Command,
    Event,
    message,
    message_text,
    read_done,
)
from operator_client.safety import FLAG_ESTOP, SafetyConfig, SafetyFilter
from operator_client.shm import GeometryPublisher, SPSCRing
from operator_client.world import Material, ObjectGeometry, Pose, World


class FakeClock:
    """Virtual nanoseconds: ``sleep`` advances by the request plus an oversleep;
    each clock read costs ``tick_ns`` (so a spin ends)."""

    def __init__(self, oversleep_ns=lambda: 60_000, tick_ns: int = 200) -> None:
        self.now = 1_000_000_000
        self.oversleep_ns = oversleep_ns
        self.tick_ns = tick_ns
        self.sleeps = 0

    def clock(self) -> int:
        self.now += self.tick_ns
        return self.now

    def sleep(self, seconds: float) -> None:
        self.sleeps += 1
        self.now += int(seconds * 1e9) + self.oversleep_ns()


def test_pacer_hits_absolute_deadlines_without_drift():
    fc = FakeClock()
    pacer = Pacer(1_000_000, 150_000, clock=fc.clock, sleep=fc.sleep)
    pacer.start()
    first = pacer.next_deadline
    late = []
    for k in range(1000):
        deadline = pacer.next_deadline
        assert deadline == first + k * 1_000_000  # on the grid, no accumulated drift
        late.append(pacer.wait())
        fc.now += 30_000  # the tick's work
        assert pacer.advance() == 0
    # the sleep ends 60 us after its target (150 us early), the spin takes it to the deadline
    assert max(late) < 1_000 and min(late) >= 0
    assert fc.sleeps == 1000


def test_pacer_without_spin_is_late_by_the_oversleep():
    fc = FakeClock()
    pacer = Pacer(1_000_000, 150_000, clock=fc.clock, sleep=fc.sleep, spin=False)
    pacer.start()
    late = pacer.wait()
    assert 60_000 <= late < 61_000


def test_pacer_skips_missed_deadlines_after_an_overrun():
    fc = FakeClock()
    pacer = Pacer(1_000_000, 150_000, clock=fc.clock, sleep=fc.sleep)
    pacer.start()
    start = pacer.next_deadline
    pacer.wait()
    fc.now += 3_500_000  # a 3.5 ms stall
    assert pacer.advance() == 3
    assert pacer.next_deadline == start + 4 * 1_000_000
    assert pacer.missed == 3


class RecordingDevice(HapticDevice):
    """Scripted positions; checks every force it gets."""

    name = "recording"
    max_force = 8.0

    def __init__(self, positions, fail_from: int | None = None, buttons=lambda i: 0) -> None:
        self.positions = positions
        self.fail_from = fail_from
        self.buttons = buttons
        self.i = 0
        self.forces = []

    def read(self) -> DeviceState:
        i = self.i
        self.i += 1
        if self.fail_from is not None and i >= self.fail_from:
            raise DeviceTimeoutError("no reply")
        return DeviceState(np.asarray(self.positions(i), float), None, self.buttons(i), i * 1e-3)

    def set_force(self, force) -> None:
        f = np.array(force, dtype=float)
        assert np.all(np.isfinite(f)) and np.linalg.norm(f) <= self.max_force + 1e-9
        self.forces.append(f)


def box_loop(device, config=None, safety=None) -> HapticLoop:
    world = World.from_meshes([box((0.02, 0.02, 0.01))])
    r = ProxyRenderer(world, 0.001)
    return HapticLoop(device, ModelUpdater(r), SafetyFilter(safety), config or LoopConfig())


def pressing(i: int) -> list[float]:
    return [0.0, 0.0, 0.03 - min(i, 30) * 0.0008]  # ends 5 mm into the box top


def test_tick_order_and_force_reaches_the_device():
    dev = RecordingDevice(pressing)
    loop = box_loop(dev)
    for _ in range(200):
        loop.tick()
    assert len(dev.forces) == 200
    assert dev.forces[-1][2] == pytest.approx(1000 * (0.011 + loop.updater.renderer.gap - 0.006))


def test_nan_positions_never_produce_nan_forces():
    def positions(i):
        return [math.nan, 0, 0] if 50 <= i < 60 else pressing(i)

    dev = RecordingDevice(positions)  # asserts every force is finite
    loop = box_loop(dev)
    for _ in range(100):
        loop.tick()
    assert len(dev.forces) == 100


def test_device_that_stops_answering_ramps_the_force_to_zero():
    dev = RecordingDevice(pressing, fail_from=100)
    loop = box_loop(dev, safety=SafetyConfig(ramp_time=0.02))
    for _ in range(100):
        loop.tick()
    assert dev.forces[-1][2] > 4.0
    for _ in range(40):
        loop.tick()
    assert loop.device_errors == 40
    assert np.linalg.norm(dev.forces[-1]) == 0.0
    steps = np.abs(np.diff([f[2] for f in dev.forces[99:]]))
    assert steps.max() <= dev.forces[99][2] * 0.001 / 0.02 + 1e-9  # a ramp, not a step


def test_missing_mesh_trips_the_watchdog():
    dev = RecordingDevice(pressing)
    loop = box_loop(dev, safety=SafetyConfig(ramp_time=0.02))
    for _ in range(100):
        loop.tick()
    loop.updater.world.set_geometry(0, None)
    for _ in range(40):
        loop.tick()
    assert loop.safety.counters.reasons.get("mesh missing") == 40
    assert np.linalg.norm(dev.forces[-1]) == 0.0


def test_estop_button_latches():
    dev = RecordingDevice(pressing, buttons=lambda i: 1 if i == 120 else 0)
    loop = box_loop(dev, LoopConfig(estop_button=0))
    for _ in range(200):
        loop.tick()
    assert dev.forces[119][2] > 4.0
    assert all(np.linalg.norm(f) == 0 for f in dev.forces[120:])
    assert loop.safety.flags & FLAG_ESTOP


def test_deadman_released_latches():
    dev = RecordingDevice(pressing, buttons=lambda i: 0 if i >= 150 else 2)
    loop = box_loop(dev, LoopConfig(deadman_button=1))
    for _ in range(200):
        loop.tick()
    assert dev.forces[149][2] > 0 and np.linalg.norm(dev.forces[-1]) == 0


def test_run_records_lateness_and_compute_in_virtual_time():
    fc = FakeClock(oversleep_ns=lambda: 60_000)
    rows = []
    dev = SimDevice(press([0, 0, 0.01], depth=0.004), dt=0.001)
    loop = box_loop(dev)
    loop.record = lambda row: rows.append(row.copy())
    loop.run(Pacer(1_000_000, 150_000, clock=fc.clock, sleep=fc.sleep), max_ticks=1500)
    rows = np.array(rows)
    assert rows.shape == (1500,) and rows.dtype == STATE_DTYPE
    assert np.all(rows["lateness_us"] < 1.0)  # fake clock: spin lands on the deadline
    np.testing.assert_array_equal(rows["tick"], np.arange(1, 1501))
    np.testing.assert_allclose(rows["time_s"], np.arange(1, 1501) * 1e-3)
    summary = summarize(rows)
    assert summary["ticks"] == 1500 and summary["missed_deadlines"] == 0
    assert summary["contact_fraction"] > 0.3


def test_loop_config_limits():
    with pytest.raises(ValueError, match="rate_hz"):
        LoopConfig(rate_hz=5000)
    assert LoopConfig(rate_hz=4000).period_ns == 250_000


def _drain(ring, kind, timeout=120.0):
    end = time.monotonic() + timeout
    seen = []
    while time.monotonic() < end:
        for ev in ring.pop_many():
            seen.append((int(ev["kind"]), message_text(ev)))
            if int(ev["kind"]) == Event.DONE:
                seen[-1] = (Event.DONE, read_done(ev))
            if int(ev["kind"]) in (kind, Event.ERROR):
                return seen
        time.sleep(0.01)
    raise AssertionError(f"no event {kind}: {seen}")


def test_haptic_process_swaps_meshes_and_stops():
    """The real process (real time, no timing asserted): starts, renders the sim hand,
    swaps a mesh through shared memory, releases the old one, stops on command."""
    pub = GeometryPublisher()
    commands = SPSCRing.create(64, MESSAGE_DTYPE)
    events = SPSCRing.create(64, MESSAGE_DTYPE)
    states = SPSCRing.create(20_000, STATE_DTYPE)
    small, big = box((0.02, 0.02, 0.01)), box((0.02, 0.02, 0.012))
    try:
        first = pub.publish(
            ObjectGeometry.from_mesh(small.vertices, small.faces, small.normals, 1.0)
        )
        cfg = HapticProcessConfig(
            objects=[ObjectSpec("box", Pose(), Material(800.0), first)],
            radius=0.001,
            device=SimConfig("press", {"point": [0, 0, 0.01], "depth": 0.004, "hold": 30.0}),
            command_ring=commands.name,
            state_ring=states.name,
            event_ring=events.name,
            loop=LoopConfig(realtime=False, duration_s=30.0),
        )
        p = multiprocessing.get_context("spawn").Process(target=haptic_main, args=(cfg,))
        p.start()
        try:
            seen = _drain(events, Event.READY)
            assert seen[-1][0] == Event.READY, seen
            second = pub.publish(
                ObjectGeometry.from_mesh(big.vertices, big.faces, big.normals, 1.0)
            )
            commands.push(message(Command.SET_GEOMETRY, 0, second))
            seen = _drain(events, Event.RELEASED)
            assert seen[-1] == (Event.RELEASED, first)
            assert pub.release(first)
            commands.push(message(Command.SET_POSE, 7))  # no object 7: reported, not fatal
            seen = _drain(events, Event.ERROR)
            assert seen[-1] == (Event.ERROR, "command 4: no object 7")
            commands.push(message(Command.ESTOP))
            rows = [states.pop_many()]
            end = time.monotonic() + 60
            while not (rows[-1]["flags"].astype(int) & FLAG_ESTOP).any():
                assert time.monotonic() < end, "the e-stop never reached the loop"
                time.sleep(0.01)
                rows.append(states.pop_many())
            commands.push(message(Command.STOP))
            seen = _drain(events, Event.DONE)
            assert seen[-1][0] == Event.DONE
            done = seen[-1][1]
            p.join(timeout=30)
            assert p.exitcode == 0
        finally:
            if p.is_alive():
                p.terminate()
                p.join()
        rows = np.concatenate([*rows, states.pop_many()])
        assert rows.shape[0] == done.ticks and done.ring_dropped == 0
        assert np.all(np.isfinite(rows.view(np.float64)))
        assert np.all(np.diff(rows["tick"]) == 1)  # every tick recorded, in order
        assert rows[-1]["flags"].astype(int) & FLAG_ESTOP  # latched to the end
        assert rows[-1]["missed"] == done.missed
    finally:
        pub.close()
        for ring in (commands, events, states):
            ring.close()
            ring.unlink()


_NO_LOAD_IN_A_TICK = r"""
import sys
import numba
import numpy as np
from operator_client.blend import ModelUpdater
from operator_client.devices.sim import SimDevice, press
from operator_client.loop import HapticLoop, LoopConfig
from operator_client.meshes import box
from operator_client.proxy import ProxyRenderer
from operator_client.safety import SafetyFilter
from operator_client.world import World


def dispatchers():
    out = {}
    for name, module in list(sys.modules.items()):
        if name.split(".")[0] in ("operator_client", "protocol", "tessellator"):
            for attr, value in vars(module).items():
                if isinstance(value, numba.core.registry.CPUDispatcher):
                    out[f"{name}.{attr}"] = len(value.overloads)
    return out


world = World.from_meshes([box((0.02, 0.02, 0.01))])
renderer = ProxyRenderer(world, 0.001)
device = SimDevice(press((0.0, 0.0, 0.01), depth=0.004, hold=0.3), seed=2)
loop = HapticLoop(device, ModelUpdater(renderer), SafetyFilter(), LoopConfig(realtime=False))
start = device.read().position  # (as haptic_main: the renderer's own first calls)
renderer.reset(start)
renderer.step(start, loop.dt)
renderer.clearances()
renderer.reset(start)
loop.preload()
before = dispatchers()
for _ in range(1500):  # engage (the safety stage's path), nominal ticks, contact, release
    loop.tick()
    loop.fill_row(0.0, 0.0, 0)
after = dispatchers()
assert loop.nominal_ticks > 1000 and loop.updater.renderer.io.any()
grown = sorted(k for k in after if after[k] != before.get(k, 0))
print("grown:", ",".join(grown))
"""


def test_preload_leaves_no_compiled_call_to_load_inside_a_tick():
    # a fresh interpreter (loaded signatures are per process): after preload, no tick
    # compiles or loads a numba signature (each load stalls a tick for 10-30 ms). Run
    # twice: the first fills numba's cache (a kernel compiled in preload also compiles
    # the ones it calls, which would hide a miss), the second loads from it as the
    # haptic process does
    import subprocess
    import sys

    for _ in range(2):
        out = subprocess.run(
            [sys.executable, "-c", _NO_LOAD_IN_A_TICK],
            capture_output=True,
            text=True,
            timeout=300,
        )
        assert out.returncode == 0, out.stderr[-2000:]
    assert "grown: \n" in out.stdout, out.stdout
