"""Haptic and position-input devices behind one small interface (:mod:`.base`).

* :mod:`.sim` - a virtual hand (mass-spring-damper) following scripted
  trajectories, deterministic with a seed: tests, demos, experiments.
* :mod:`.hid` - 3Dconnexion SpaceMouse (position input, no force) through hidapi.
* :mod:`.falcon` - Novint Falcon (FTDI transport, firmware upload, packets,
  Stamper kinematics, homing) and an emulated Falcon for trying it without one.

Each kind of device has a typed spec, a frozen dataclass derived from
:class:`.base.DeviceConfig` (:class:`.sim.SimConfig`, :class:`.hid.HidConfig`):
picklable (it crosses into the haptic process, where ``spec.build(dt)``
makes the device), validated when it is made (a :class:`DeviceConfigError`
names the field and the limit), and registered here by its ``kind``.

Adding a kind (e.g. ``falcon``):

1. in the driver's module, write ``@dataclass(frozen=True) class FalconConfig(DeviceConfig)``
   with ``kind: ClassVar[str] = "falcon"``, its fields with defaults, the checks in
   ``__post_init__`` (:func:`.base.check_positive` / :func:`.base.check_int` help) and
   ``build(self, dt) -> HapticDevice``; keep imports of optional packages (pyusb, ftdi)
   inside ``build`` or the transport, so this package imports without them;
2. import it below and add it to :data:`DEVICE_KINDS` (one line).

``make_device`` and :func:`device_config` then accept ``FalconConfig(...)`` or
``{"kind": "falcon", ...}``, and the haptic process can run it.
"""

from collections.abc import Mapping
from typing import Any

from operator_client.devices.base import (
    DeviceConfig,
    DeviceConfigError,
    DeviceError,
    DeviceNotFoundError,
    DeviceState,
    DeviceTimeoutError,
    HapticDevice,
)
from operator_client.devices.falcon import FalconConfig, FalconEmulatedConfig
from operator_client.devices.hid import HidConfig
from operator_client.devices.sim import SimConfig

__all__ = [
    "DEVICE_KINDS",
    "device_config",
    "make_device",
    "DeviceConfig",
    "DeviceConfigError",
    "DeviceError",
    "DeviceNotFoundError",
    "DeviceState",
    "DeviceTimeoutError",
    "HapticDevice",
    "FalconConfig",
    "FalconEmulatedConfig",
    "HidConfig",
    "SimConfig",
]

#: Every device kind the haptic process can run, by ``kind``.
DEVICE_KINDS: dict[str, type[DeviceConfig]] = {
    SimConfig.kind: SimConfig,
    HidConfig.kind: HidConfig,
    FalconConfig.kind: FalconConfig,
    FalconEmulatedConfig.kind: FalconEmulatedConfig,
}


def device_config(spec: DeviceConfig | Mapping[str, Any]) -> DeviceConfig:
    """The typed spec of ``spec``: a :class:`DeviceConfig` as it is, or a plain mapping
    ``{"kind": ..., field: value}`` checked against that kind's fields."""
    if isinstance(spec, DeviceConfig):
        return spec
    if not isinstance(spec, Mapping):
        raise DeviceConfigError(f"device: must be a DeviceConfig or a mapping, got {spec!r}")
    kind = spec.get("kind")
    if kind not in DEVICE_KINDS:
        raise DeviceConfigError(
            f"device kind: unknown {kind!r}; choose from {', '.join(sorted(DEVICE_KINDS))}"
        )
    return DEVICE_KINDS[kind].from_dict(spec)


def make_device(spec: DeviceConfig | Mapping[str, Any], dt: float) -> HapticDevice:
    """A device (not yet opened) from its spec, for a loop ticking every ``dt`` s."""
    return device_config(spec).build(dt)
