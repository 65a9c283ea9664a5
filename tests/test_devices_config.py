"""Typed device specs: validation naming the field, pickling, the kind registry."""

from __future__ import annotations

import pickle
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

import numpy as np
import pytest

from operator_client.devices import (
    DEVICE_KINDS,
    DeviceConfig,
    DeviceConfigError,
    DeviceState,
    HapticDevice,
    HidConfig,
    SimConfig,
    device_config,
    make_device,
)
from operator_client.devices.hid import SpaceMouseDevice
from operator_client.devices.sim import SimDevice, tap

CLASSIC = Path(__file__).parent / "data" / "spacemouse_classic_synthetic.hex"
TAP = {"point": [0.0, 0.0, 0.01]}


def test_sim_spec_round_trips_and_builds_the_same_device():
    spec = SimConfig("tap", {"point": np.array([0.0, 0.0, 0.01]), "taps": 2}, seed=4)
    assert spec.script_args == {"point": [0.0, 0.0, 0.01], "taps": 2}  # plain values
    assert pickle.loads(pickle.dumps(spec)) == spec
    assert device_config(spec.to_dict()) == spec
    a, b = spec.build(0.001), SimDevice(tap([0.0, 0.0, 0.01], taps=2), dt=0.001, seed=4)
    for _ in range(300):
        np.testing.assert_array_equal(a.read().position, b.read().position)


@pytest.mark.parametrize(
    ("values", "message"),
    [
        ({"script": "wave"}, "script: unknown 'wave'"),
        ({"script_args": {}}, "script_args: stroke(): missing a required argument: 'point'"),
        ({"script_args": {**TAP, "pont": 1}}, "script_args.pont: not a parameter of stroke()"),
        ({"script": "tap", "script_args": {**TAP, "taps": 0}}, "script_args: taps: must be >= 1"),
        ({"script_args": {"point": [0, 0, 0], "normal": [0, 0, 0]}}, "positions be finite"),
        ({"script_args": TAP, "seed": -1}, "seed: must be an integer >= 0, got -1"),
        ({"script_args": TAP, "seed": 1.5}, "seed: must be an integer"),
        ({"script_args": TAP, "max_force": 0.0}, "max_force: must be a finite number > 0 N"),
        ({"script_args": TAP, "workspace_radius": float("inf")}, "workspace_radius: must be"),
        ({"script_args": TAP, "colour": "red"}, "colour: not a sim device parameter"),
    ],
)
def test_sim_spec_errors_name_the_field(values, message):
    with pytest.raises(DeviceConfigError) as err:
        device_config({"kind": "sim", **values})
    assert message in str(err.value)


def test_hid_spec_checks_and_builds():
    spec = HidConfig(mode="position", replay=CLASSIC)
    assert spec.replay == str(CLASSIC) and pickle.loads(pickle.dumps(spec)) == spec
    dev = make_device(spec.to_dict(), 0.001)
    assert isinstance(dev, SpaceMouseDevice) and dev.mode == "position"
    for values, message in [
        ({"mode": "joystick"}, "mode: must be 'rate' or 'position'"),
        ({"replay": "nowhere.hex"}, "replay: file not found: nowhere.hex"),
        ({"max_speed": -1}, "max_speed: must be a finite number > 0 m/s"),
        ({"deadband": 400}, "deadband: must be an integer in [0, 349]"),
    ]:
        with pytest.raises(DeviceConfigError) as err:
            HidConfig(**values)
        assert message in str(err.value)


def test_unknown_kind_and_non_specs():
    with pytest.raises(
        DeviceConfigError,
        match="device kind: unknown 'teapot'; choose from falcon, falcon-emulated, hid, sim",
    ):
        device_config({"kind": "teapot"})
    with pytest.raises(DeviceConfigError, match="device: must be a DeviceConfig or a mapping"):
        device_config("sim")


class StillDevice(HapticDevice):
    name = "still"

    def read(self) -> DeviceState:
        return DeviceState(np.zeros(3), None, 0, 0.0)

    def set_force(self, force: np.ndarray) -> None:
        pass


@dataclass(frozen=True)
class StillConfig(DeviceConfig):
    kind: ClassVar[str] = "still"
    height: float = 0.0

    def build(self, dt: float) -> StillDevice:
        return StillDevice()


def test_a_new_kind_is_one_registry_entry(monkeypatch):
    monkeypatch.setitem(DEVICE_KINDS, StillConfig.kind, StillConfig)
    assert isinstance(make_device({"kind": "still", "height": 0.1}, 0.001), StillDevice)
    assert device_config({"kind": "still"}) == StillConfig()
    with pytest.raises(DeviceConfigError, match="width: not a still device parameter"):
        device_config({"kind": "still", "width": 1})
