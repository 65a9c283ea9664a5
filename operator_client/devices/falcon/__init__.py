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

:func:`make_falcon` builds either kind from a plain (picklable) spec.
"""

from __future__ import annotations

from typing import Any

from operator_client.devices.base import DeviceConfigError

__all__ = ["make_falcon"]


def make_falcon(spec: dict[str, Any], dt: float) -> Any:
    """A :class:`~.device.FalconDevice` from a spec.

    ``{"kind": "falcon", "firmware": path | None, "index": 0, "serial": None}``: a real
    Falcon. ``{"kind": "falcon-emulated", "firmware": path | None, "script": "stroke",
    "script_args": {...}}``: the same driver on an :class:`~.emulator.EmulatedFalcon`
    whose hand first homes it, then follows the sim script (default: holds still);
    without a firmware path a dummy blob is uploaded.
    """
    from operator_client.devices.falcon.device import FalconDevice

    kind = spec.get("kind")
    firmware = spec.get("firmware")
    if kind == "falcon":
        return FalconDevice(
            firmware=firmware,
            dt=dt,
            index=int(spec.get("index", 0)),
            serial=spec.get("serial"),
        )
    if kind == "falcon-emulated":
        from operator_client.devices.falcon import firmware as fw
        from operator_client.devices.falcon.emulator import (
            EmulatedFalcon,
            dummy_firmware,
            homing_then,
        )
        from operator_client.devices.sim import SCRIPTS

        blob = fw.read_firmware_file(firmware) if firmware else dummy_firmware()
        script = spec.get("script")
        then = None
        if script is not None:
            if script not in SCRIPTS:
                raise DeviceConfigError(
                    f"script: unknown {script!r}; choose from {', '.join(SCRIPTS)}"
                )
            then = SCRIPTS[script](**spec.get("script_args", {}))
        hand = homing_then(then)
        emulator = EmulatedFalcon(dt=dt, hand=hand, firmware=blob, seed=int(spec.get("seed", 0)))
        return FalconDevice(emulator, blob, dt=dt)
    raise DeviceConfigError(f"device: not a Falcon kind {kind!r}")
