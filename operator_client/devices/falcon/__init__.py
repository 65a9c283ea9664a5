"""Novint Falcon driver (no Novint SDK) and an emulated Falcon.

Layers, each replaceable (libnifalcon's split):

* :mod:`.comm` - the FT232R USB-serial transport (pyftdi), and the interface
  :class:`~.comm.FalconTransport` the layers above use;
* :mod:`.firmware` - firmware upload (with retries) and the 16-byte packet codec;
* :mod:`.kinematics` - Stamper's delta kinematics: IK, Jacobian, FK, forces;
* :mod:`.device` - :class:`~.device.FalconDevice`, the haptic loop's device;
* :mod:`.emulator` - :class:`~.emulator.EmulatedFalcon`, a Falcon at the
  transport level (boot loader, firmware protocol, motors, encoders, a hand);
* :mod:`.cli` - ``mmt falcon probe | home | test``.

Both kinds have a typed spec registered in :data:`operator_client.devices.DEVICE_KINDS`:
:class:`FalconConfig` (``kind = "falcon"``, the real device) and
:class:`FalconEmulatedConfig` (``kind = "falcon-emulated"``). Heavy imports
(pyftdi, the numba kernels) happen in ``build``, in the haptic process.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

from operator_client.devices.base import DeviceConfig, DeviceConfigError, HapticDevice, check_int
from operator_client.devices.sim import SCRIPTS

__all__ = ["FalconConfig", "FalconEmulatedConfig", "make_falcon"]


def _check_firmware(value: Any) -> str | None:
    if value is None:
        return None
    if not isinstance(value, str | Path) or not str(value):
        raise DeviceConfigError(f"firmware: must be a file path or None, got {value!r}")
    return str(value)


@dataclass(frozen=True)
class FalconConfig(DeviceConfig):
    """Spec of a real Falcon: firmware file (None: ``MMT_FALCON_FIRMWARE`` or already
    running), which Falcon (``index`` among those found, or its USB ``serial``)."""

    kind: ClassVar[str] = "falcon"
    firmware: str | None = None
    index: int = 0
    serial: str | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "firmware", _check_firmware(self.firmware))
        object.__setattr__(self, "index", check_int("index", self.index, 0))
        if self.serial is not None and not isinstance(self.serial, str):
            raise DeviceConfigError(f"serial: must be a string or None, got {self.serial!r}")

    def build(self, dt: float) -> HapticDevice:
        from operator_client.devices.falcon.device import FalconDevice

        return FalconDevice(firmware=self.firmware, dt=dt, index=self.index, serial=self.serial)


@dataclass(frozen=True)
class FalconEmulatedConfig(DeviceConfig):
    """Spec of the same driver on an :class:`~.emulator.EmulatedFalcon`: its hand first
    homes the device, then follows the sim ``script`` (None: holds still). Without a
    firmware path a dummy blob is uploaded."""

    kind: ClassVar[str] = "falcon-emulated"
    firmware: str | None = None
    script: str | None = None
    script_args: Mapping[str, Any] = field(default_factory=dict)
    seed: int = 0

    def __post_init__(self) -> None:
        object.__setattr__(self, "firmware", _check_firmware(self.firmware))
        if self.script is not None and self.script not in SCRIPTS:
            raise DeviceConfigError(
                f"script: unknown {self.script!r}; choose from {', '.join(SCRIPTS)}"
            )
        if not isinstance(self.script_args, Mapping):
            raise DeviceConfigError(
                f"script_args: must be a mapping of keyword arguments, got {self.script_args!r}"
            )
        object.__setattr__(self, "script_args", dict(self.script_args))
        object.__setattr__(self, "seed", check_int("seed", self.seed, 0))

    def build(self, dt: float) -> HapticDevice:
        from operator_client.devices.falcon import firmware as fw
        from operator_client.devices.falcon.device import FalconDevice
        from operator_client.devices.falcon.emulator import (
            EmulatedFalcon,
            dummy_firmware,
            homing_then,
        )

        blob = fw.read_firmware_file(self.firmware) if self.firmware else dummy_firmware()
        then = None
        if self.script is not None:
            try:
                then = SCRIPTS[self.script](**self.script_args)
            except (TypeError, ValueError) as exc:
                raise DeviceConfigError(f"script_args: {self.script}(): {exc}") from None
        emulator = EmulatedFalcon(dt=dt, hand=homing_then(then), firmware=blob, seed=self.seed)
        return FalconDevice(emulator, blob, dt=dt)


def make_falcon(spec: Mapping[str, Any], dt: float) -> HapticDevice:
    """A Falcon device (real or emulated) from a plain spec ``{"kind": ..., field: value}``."""
    kinds = {FalconConfig.kind: FalconConfig, FalconEmulatedConfig.kind: FalconEmulatedConfig}
    kind = spec.get("kind")
    if kind not in kinds:
        raise DeviceConfigError(f"device: not a Falcon kind {kind!r}")
    return kinds[kind].from_dict(spec).build(dt)
