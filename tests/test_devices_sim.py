"""The simulated hand: deterministic, follows its script, yields to force (virtual time)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from operator_client.devices import make_device
from operator_client.devices.base import DeviceConfigError
from operator_client.devices.sim import HandParams, SimDevice, Trajectory, press, stroke, tap


def positions(dev: SimDevice, ticks: int, force=(0.0, 0.0, 0.0)) -> np.ndarray:
    out = []
    for _ in range(ticks):
        dev.set_force(np.asarray(force))
        dev.read()
        out.append(dev.position.copy())  # the true hand (samples are quantised)
    return np.array(out)


def test_same_seed_same_run_other_seed_differs():
    script = stroke([0, 0, 0], length=0.02)
    a = positions(SimDevice(script, seed=7), 3000)
    b = positions(SimDevice(script, seed=7), 3000)
    c = positions(SimDevice(script, seed=8), 3000)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)
    assert np.abs(a - c).max() < 1e-4  # only the tremor differs


def test_free_hand_follows_the_script():
    script = stroke([0.01, 0.0, 0.0], normal=[0, 0, 1], length=0.02, depth=0.005, speed=0.04)
    dev = SimDevice(script, seed=1, hand=HandParams(tremor=0.0))
    path = positions(dev, int(script.duration * 1000) + 200)
    # start above the stroke start, then press, slide across the point, lift
    assert path[0] == pytest.approx([0.0, 0, 0.01], abs=1e-4)
    t_mid = int(1000 * (1.0 + 0.3 + 0.25))  # half way along the slide
    assert path[t_mid] == pytest.approx([0.01, 0, -0.005], abs=1e-3)
    assert path[-1] == pytest.approx([0.02, 0, 0.01], abs=1e-4)


def test_force_pushes_the_hand_back():
    script = press([0, 0, 0], depth=0.006, hold=5.0)
    free = positions(SimDevice(script, hand=HandParams(tremor=0.0)), 2500)
    pushed = positions(SimDevice(script, hand=HandParams(tremor=0.0)), 2500, force=(0, 0, 1.2))
    # a 1.2 N push on a 300 N/m arm holds the hand 4 mm above its intent
    assert pushed[-1, 2] - free[-1, 2] == pytest.approx(1.2 / 300.0, rel=1e-3)


def test_device_saturates_forces_and_rejects_nan():
    dev = SimDevice(press([0, 0, 0]), max_force=8.0)
    dev.set_force(np.array([0.0, 0.0, 20.0]))
    assert dev.force == pytest.approx([0, 0, 8.0])
    with pytest.raises(ValueError):
        dev.set_force(np.array([np.inf, 0, 0]))


def _saturated(f, limit):
    """The device's saturation in plain Python floats (the reference)."""
    fx, fy, fz = (float(v) for v in f[:3])
    m = math.sqrt(fx * fx + fy * fy + fz * fz)
    s = 1.0 if m <= limit else limit / m
    return [fx * s, fy * s, fz * s]


def test_set_force_takes_any_three_numbers_the_same_way():
    # the loop's float64 array goes through one compiled call; lists, tuples, float32, int
    # and strided arrays are taken as three floats: the same bits as plain Python either way
    rng = np.random.default_rng(3)
    dev = SimDevice(press([0, 0, 0]), max_force=8.0)
    for f in rng.normal(0.0, 6.0, size=(200, 3)):
        f32, ints = f.astype(np.float32), np.rint(f).astype(int)
        cases = [(f, f), (list(f), f), (tuple(f), f), (np.repeat(f, 2)[::2], f)]
        cases += [(f32, f32), (ints, ints)]
        for given, exact in cases:
            dev.set_force(given)
            assert dev.force.tolist() == _saturated(exact, 8.0)
    assert dev.forces_received == 200 * 6
    before = dev.force.copy()
    bad = [np.array([0.0, np.nan, 0.0]), [np.inf, 0.0, 0.0], np.array([1, np.nan, 2], np.float32)]
    for b in bad:
        with pytest.raises(ValueError, match="non-finite"):
            dev.set_force(b)
    np.testing.assert_array_equal(dev.force, before)  # a refused force changes nothing


def test_workspace_end_stop():
    far = Trajectory([(0.0, [0, 0, 0]), (0.5, [0.2, 0, 0])])
    path = positions(SimDevice(far, workspace_radius=0.05), 1000)
    assert np.linalg.norm(path, axis=1).max() <= 0.05 + 1e-12


def test_scripts():
    t = tap([0, 0, 0], taps=3, period=0.4)
    assert t.duration == pytest.approx(0.5 + 3 * 0.4)
    assert t(0.5 + 0.4 * 0.35)[2] == pytest.approx(-0.004)
    p = press([0, 0, 0], hold=1.0)
    assert p(1.5)[2] == pytest.approx(-0.006)
    s = stroke([0, 0, 0], direction=[0, 1, 0], length=0.02)
    assert s(1.3)[1] == pytest.approx(-0.01) and s(1.3 + 0.5)[1] == pytest.approx(0.01)


def test_bad_parameters_are_named():
    with pytest.raises(DeviceConfigError, match="dt"):
        SimDevice(press([0, 0, 0]), dt=0)
    with pytest.raises(DeviceConfigError, match="mass"):
        HandParams(mass=-1)
    with pytest.raises(DeviceConfigError, match="times"):
        Trajectory([(1.0, [0, 0, 0]), (0.5, [0, 0, 1])])
    with pytest.raises(DeviceConfigError, match="script"):
        make_device({"kind": "sim", "script": "wave"}, 0.001)


def test_make_device_sim():
    dev = make_device(
        {"kind": "sim", "script": "tap", "script_args": {"point": [0, 0, 0]}, "seed": 3}, 0.00025
    )
    assert isinstance(dev, SimDevice) and dev.dt == 0.00025 and dev.max_force == 8.0
