"""Issue 9's defects, one test each (each failed on main before its fix)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from operator_client.blend import ModelUpdater
from operator_client.devices.sim import FALCON_RESOLUTION, HandParams, SimDevice, press
from operator_client.loop import HapticLoop, LoopConfig
from operator_client.meshes import box
from operator_client.proxy import ProxyRenderer
from operator_client.safety import FLAG_WATCHDOG, SafetyConfig, SafetyFilter, slew_limit
from operator_client.world import Material, ObjectGeometry, World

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


# -- defects 4-6: the renderer and the model-update blend ------------------------------------

RADIUS = 0.001


def _box_updater(material=None):
    world = World.from_meshes([box((0.02, 0.02, 0.01))], material)
    r = ProxyRenderer(world, RADIUS)
    r.reset([0, 0, 0.03])
    u = ModelUpdater(r)
    for _ in range(60):
        u.step(np.array([0.0, 0.0, 0.009]), DT)
    assert r.in_contact
    return world, r, u


@pytest.mark.parametrize("move", [0.001, -0.001])
def test_blend_offset_does_not_act_after_lift_off(move):
    world, r, u = _box_updater()
    for _ in range(60):
        u.step(np.array([0.0, 0.0, 0.007]), DT)  # 4 N
    # the surface moves 1 mm towards (or away from) the pressing hand: a new mesh, whose
    # force step is absorbed into an offset; then the hand lifts off at 0.5 m/s
    u.request_geometry(0, ObjectGeometry.from_mesh(*_box_arrays(0.01 + move)))
    u.step(np.array([0.0, 0.0, 0.007]), DT)
    assert u.offset_magnitude > 0.5
    z = 0.007
    outputs, clear = [], []
    for _ in range(40):
        z += 5e-4
        outputs.append(u.step(np.array([0.0, 0.0, z]), DT).copy())
        clear.append(z - (0.01 + move + RADIUS))  # clearance of the tool sphere
    outputs, clear = np.array(outputs), np.array(clear)
    free = clear > 2e-4
    assert free.sum() > 10
    # main: pulled at 0.55 N while 4 mm clear / pushed at 0.86 N in free space
    assert np.abs(outputs[free]).max() == 0.0
    # the force never pulls the hand towards the surface
    assert outputs[:, 2].min() >= 0.0


def _box_arrays(top: float):
    m = box((0.02, 0.02, top))
    return m.vertices, m.faces, m.normals, 1.0


@pytest.mark.parametrize("where", ["renderer", "updater"])
def test_nan_position_is_refused_and_the_state_stays_finite(where):
    world, r, u = _box_updater(Material(1000.0, 0.5))
    step = r.step if where == "renderer" else u.step
    before = r.proxy
    with pytest.raises(ValueError, match="device_position"):
        step(np.array([np.nan, 0.0, 0.009]), DT)
    with pytest.raises(ValueError, match="device_velocity"):
        step(np.array([0.0, 0.0, 0.009]), DT, np.array([0.0, np.inf, 0.0]))
    with pytest.raises(ValueError, match="dt"):
        step(np.array([0.0, 0.0, 0.009]), float("nan"))
    assert np.array_equal(r.proxy, before)  # main: the proxy jumps behind the table
    forces = [step(np.array([0.0, 0.0, 0.009]), DT).copy() for _ in range(20)]
    assert np.all(np.isfinite(forces)) and np.all(np.isfinite(r.io))
    assert forces[-1][2] == pytest.approx(1000.0 * (0.011 + r.gap - 0.009), rel=1e-6)


def test_static_friction_re_engages_after_a_stop():
    mu_s, mu_d = 0.6, 0.2
    world = World.from_meshes(
        [box((0.05, 0.05, 0.01), divisions=4)], Material(1000.0, 0.0, mu_s, mu_d)
    )
    r = ProxyRenderer(world, RADIUS)
    r.reset([0, 0, 0.02])
    depth = 0.002
    z = 0.01 + RADIUS + r.gap - depth
    x = 0.0
    for _ in range(20):
        r.step(np.array([x, 0.0, z]), DT)
    for _ in range(100):  # slide at 0.1 m/s
        x += 1e-4
        r.step(np.array([x, 0.0, z]), DT)
    for _ in range(500):  # rest 500 ms
        r.step(np.array([x, 0.0, z]), DT)
    # pull on slowly: the largest tangential / normal ratio before the proxy moves
    p0 = r.proxy[0]
    ratio = 0.0
    for _ in range(2000):
        x += 1e-6
        f = r.step(np.array([x, 0.0, z]), DT)
        if r.proxy[0] != p0:
            break
        ratio = max(ratio, abs(f[0]) / f[2])
    assert ratio == pytest.approx(mu_s, abs=0.01)  # main: mu_d (0.2)


# -- defect 3: stability with a loose grip, no wall damping, quantised positions -----------


def _loose_grip_run(passivity: bool, seconds: float = 3.0):
    """A loose-grip sim hand (damping ratio 0.02) pressing a 2000 N/m box top, zero wall
    damping, through the haptic loop (virtual time); returns true hand heights (m) and loop."""
    world = World.from_meshes([box((0.02, 0.02, 0.01))], Material(2000.0, 0.0))
    device = SimDevice(
        press([0, 0, 0.01], depth=0.006, hold=10.0), seed=3, hand=HandParams(damping_ratio=0.02)
    )
    loop = HapticLoop(
        device,
        ModelUpdater(ProxyRenderer(world, 0.001)),
        SafetyFilter(),
        LoopConfig(passivity=passivity),
    )
    z = []
    for _ in range(int(seconds * 1000)):
        loop.tick()
        z.append(device.position[2])
    return np.array(z), loop


def _p2p(z: np.ndarray, start: float, stop: float) -> float:
    w = z[int(start * 1000) : int(stop * 1000)]
    return float(w.max() - w.min())


def test_sim_device_reports_quantised_positions_and_no_velocity():
    dev = SimDevice(press([0.001, 0.002, 0.003]), seed=1)
    for _ in range(700):
        state = dev.read()
    assert state.velocity is None
    counts = state.position / FALCON_RESOLUTION
    assert np.allclose(counts, np.round(counts), atol=1e-6)
    assert np.abs(state.position - dev.position).max() <= FALCON_RESOLUTION / 2 + 1e-12


def test_loose_grip_on_a_stiff_wall_is_stable_with_passivity_on_by_default():
    assert LoopConfig().passivity
    z, loop = _loose_grip_run(passivity=True)
    # contact from ~1 s on; the oscillation decays instead of growing
    assert _p2p(z, 2.5, 3.0) < 0.5 * _p2p(z, 1.0, 1.5)
    assert _p2p(z, 2.5, 3.0) < 0.2e-3
    assert loop.passivity.dissipated > 0.0
    row = loop.fill_row(0.0, 0.0, 0)
    assert row["dissipated_j"] == loop.passivity.dissipated


def test_loose_grip_on_a_stiff_wall_oscillates_without_passivity():
    z, _ = _loose_grip_run(passivity=False)
    assert _p2p(z, 2.5, 3.0) > 1e-3  # the sampled wall pumps energy into the hand
