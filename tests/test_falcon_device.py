"""The Falcon driver, unchanged, against the emulated Falcon: upload, homing, positions
against the emulator's truth, forces against its physics, unplugging."""

from __future__ import annotations

import numpy as np
import pytest

from operator_client.blend import ModelUpdater
from operator_client.devices import make_device
from operator_client.devices.base import DeviceConfigError, DeviceError, DeviceTimeoutError
from operator_client.devices.falcon import firmware as fw
from operator_client.devices.falcon import kinematics as kin
from operator_client.devices.falcon.device import FalconDevice
from operator_client.devices.falcon.emulator import EmulatedFalcon, dummy_firmware, homing_then
from operator_client.devices.sim import HandParams, press
from operator_client.loop import HapticLoop, LoopConfig
from operator_client.meshes import box
from operator_client.proxy import ProxyRenderer
from operator_client.safety import SafetyFilter
from operator_client.world import World

BLOB = dummy_firmware(seed=11)
HAND = HandParams(tremor=0.0)  # stiffness 300 N/m


def connect(hand=None, log=None, **emu_kw) -> tuple[FalconDevice, EmulatedFalcon]:
    emu = EmulatedFalcon(hand=homing_then(hand), firmware=BLOB, **emu_kw)
    dev = FalconDevice(emu, BLOB, log=log if log is not None else (lambda s: None))
    dev.open()
    return dev, emu


def home(dev: FalconDevice, max_ticks: int = 3000) -> int:
    for i in range(max_ticks):
        dev.tick()
        if dev.homed:
            return i
    raise AssertionError("not homed")


def test_no_force_before_homing_red_then_green():
    dev, emu = connect()
    homed_at = None
    small = np.array([0.0, 0.0, 0.1])  # below engage_force: only homing can hold it back
    for i in range(1600):
        dev.read()
        dev.set_force(small)
        assert emu.homing_mode  # the homing bit is in every command
        if not dev.homed:
            assert list(emu.last_words) == [0, 0, 0]
            assert emu.led == fw.LED_RED
        else:
            homed_at = i if homed_at is None else homed_at
            assert emu.led == fw.LED_GREEN
            assert np.abs(emu.last_words).max() > 0  # homed and engaged: the force is out
    # homed during the gesture's pull-out (0.2-0.6 s), and by the emulator's truth too
    assert homed_at is not None and 200 < homed_at < 700
    assert emu.homed.all()


def test_positions_match_the_emulated_grip_within_encoder_resolution():
    dev, emu = connect()
    home(dev)
    worst = 0.0
    for _ in range(1500):  # the rest of the gesture (push back in) and holding still
        s = dev.read()
        assert s.fresh
        worst = max(worst, float(np.linalg.norm(s.position - emu.position)))
        dev.set_force(np.zeros(3))
    # +-0.5 count (3.2e-4 rad) on each arm moves the grip at most ~3 x 65 mm/rad x 3.2e-4 rad
    assert worst < 80e-6
    assert dev.fk_failures == 0


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_a_force_pushes_the_hand_the_commanded_way_by_f_over_k(axis):
    """End to end through the emulator's own physics (numeric Jacobian of the IK):
    a constant force against the hand's 300 N/m arm moves the grip F/k that way."""
    dev, emu = connect()
    home(dev)
    for _ in range(1500):
        dev.tick()  # finish the gesture, engage (zero force asked)
    assert dev.engaged
    start = emu.position.copy()
    force = np.zeros(3)
    force[axis] = 1.0
    for _ in range(1500):
        dev.tick(force)
    moved = emu.position - start
    assert moved[axis] == pytest.approx(1.0 / HAND.stiffness, rel=0.03)
    others = np.delete(moved, axis)
    assert np.abs(others).max() < 0.02 / HAND.stiffness


def test_force_words_are_jt_f_and_saturate():
    dev, emu = connect()
    home(dev)
    for _ in range(1500):
        dev.tick()
    s = dev.read()
    f_dev = np.array([0.5, -1.5, 2.0])
    dev.set_force(f_dev)
    p_mech = kin.device_to_mechanism(s.position)
    expected = kin.motor_words(kin.torques(p_mech, kin.DEVICE_FROM_MECHANISM.T @ f_dev))
    assert np.abs(emu.last_words - expected).max() <= 1
    # beyond 8 N: saturated to 8 N, and here 8 N needs more than 4095 on motor 3, so
    # all words are scaled down together: the direction is kept, no word beyond 4095
    dev.read()
    dev.set_force(f_dev * 100)
    at_8n = expected * 8.0 / np.linalg.norm(f_dev)
    assert np.abs(at_8n).max() > 4095
    assert np.abs(emu.last_words).max() == 4095
    np.testing.assert_allclose(emu.last_words, at_8n * 4095 / np.abs(at_8n).max(), atol=3)


def test_forces_engage_only_after_a_small_force_once_homed():
    dev, emu = connect()
    push = np.array([0.0, 0.0, 3.0])  # e.g. the proxy is stuck in an object after homing
    while not dev.homed:
        dev.tick(push)
    for _ in range(50):
        dev.tick(push)
        assert list(emu.last_words) == [0, 0, 0]
    dev.tick(np.array([0.0, 0.0, 0.1]))  # below engage_force: forces pass from now on
    dev.tick(np.array([0.0, 0.0, 3.0]))
    assert np.abs(emu.last_words).max() > 100


def test_upload_retry_when_the_first_handshakes_fail():
    emu = EmulatedFalcon(hand=homing_then(None), firmware=BLOB, fail_handshakes=12)
    waits, lines = [], []
    dev = FalconDevice(
        emu, BLOB, upload=fw.UploadConfig(handshake_tries=5), sleep=waits.append, log=lines.append
    )
    dev.open()
    assert dev.upload_attempts == 3 and emu.firmware_running
    assert waits == [0.25, 0.5]
    assert home(dev) > 0


def test_running_firmware_is_not_uploaded_again(monkeypatch):
    monkeypatch.delenv(fw.FIRMWARE_ENV, raising=False)
    emu = EmulatedFalcon(firmware_loaded=True)
    dev = FalconDevice(emu, None, log=None)
    dev.open()
    assert dev.upload_attempts == 0 and emu.handshakes == 0
    assert dev.read().fresh


def test_missing_firmware_says_where_to_get_it(monkeypatch):
    monkeypatch.delenv(fw.FIRMWARE_ENV, raising=False)
    dev = FalconDevice(EmulatedFalcon(), None, log=None)
    with pytest.raises(DeviceConfigError, match="README 'Novint Falcon'.*--firmware FILE"):
        dev.open()


def test_unplugging_mid_session_is_a_clear_error_and_forces_stop():
    lines = []
    dev, emu = connect(log=lines.append)
    home(dev)
    for _ in range(1500):
        dev.tick()
    dev.tick(np.array([0.0, 0.0, 2.0]))
    assert np.abs(emu.last_words).max() > 0
    emu.unplug()
    with pytest.raises(DeviceTimeoutError, match="No such device.*USB cable.*forces are off"):
        dev.read()
    assert list(dev.motor_words) == [0, 0, 0] and dev.fault
    with pytest.raises(DeviceError):
        dev.set_force(np.array([0.0, 0.0, 2.0]))
    with pytest.raises(DeviceTimeoutError, match="USB cable"):
        dev.read()  # and stays failed, with the same message
    assert sum("forces are off" in s for s in lines) == 1  # said once, not every tick
    dev.close()  # closing a gone device is quiet


def test_power_loss_zeroes_the_force_in_the_tick_it_is_detected():
    dev, emu = connect()
    home(dev)
    for _ in range(1500):
        dev.tick()
    force = np.array([0.0, 0.0, 2.0])
    dev.tick(force)
    live = emu.last_words.copy()
    assert np.abs(live).max() > 0
    emu.stop_answering()  # commands still arrive (emu.last_words), no replies
    assert dev.read().fresh  # the reply to the command sent before the power went
    dev.set_force(force)
    for _ in range(dev.max_missed_replies - 1):
        s = dev.read()
        assert not s.fresh  # a late reply: the last sample again
        dev.set_force(force)
    with pytest.raises(DeviceTimeoutError, match="stopped answering.*power supply"):
        dev.read()
    dev.set_force(force)  # the same tick: the command now carries zero
    assert list(emu.last_words) == [0, 0, 0]


def test_loop_on_the_emulated_falcon_unplugged_mid_press():
    """The real haptic loop: press a box, pull the cable; the next tick reports the
    cable and the device sends nothing more (the safety stage ramps its output)."""
    # a slab below the homing gesture's path (the gesture pulls the grip out at z = 0)
    world = World.from_meshes([box((0.02, 0.02, 0.01), center=(0.0, 0.0, -0.02))])
    loop = HapticLoop(
        None,  # set below
        ModelUpdater(ProxyRenderer(world, 0.001)),
        SafetyFilter(),
        LoopConfig(),
    )
    top = np.array([0.0, 0.0, -0.01 + loop.updater.renderer.gap])
    dev, emu = connect(hand=press(top, depth=0.004, hold=2.0))
    loop.device = dev
    pressed = 0
    for _ in range(3500):
        loop.tick()
        if dev.engaged and np.abs(emu.last_words).max() > 50:
            pressed += 1
            if pressed > 200:
                break
    assert pressed > 200 and loop.force[2] > 0.5  # pressing the slab: the force is up
    emu.unplug()
    errors = loop.device_errors
    loop.tick()
    assert loop.device_errors > errors
    assert "USB cable" in loop.last_device_error
    assert list(dev.motor_words) == [0, 0, 0]


def test_make_device_builds_the_emulated_falcon_end_to_end():
    dev = make_device({"kind": "falcon-emulated"}, 0.001)
    dev.log = lambda s: None
    dev.open()
    assert isinstance(dev, FalconDevice) and dev.upload_attempts == 1
    assert home(dev) > 0
    dev.close()
