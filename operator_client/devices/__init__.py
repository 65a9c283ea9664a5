"""Haptic and position-input devices behind one small interface (:mod:`.base`).

* :mod:`.sim` - a virtual hand (mass-spring-damper) following scripted
  trajectories, deterministic with a seed: tests, demos, experiments.
* :mod:`.hid` - 3Dconnexion SpaceMouse (position input, no force) through hidapi.

* :mod:`.falcon` - Novint Falcon (FTDI transport, firmware upload, packets,
  Stamper kinematics, homing) and an emulated Falcon for trying it without one.
"""

from operator_client.devices.base import (
    DeviceConfigError,
    DeviceError,
    DeviceNotFoundError,
    DeviceState,
    DeviceTimeoutError,
    HapticDevice,
)

__all__ = [
    "make_device",
    "DeviceConfigError",
    "DeviceError",
    "DeviceNotFoundError",
    "DeviceState",
    "DeviceTimeoutError",
    "HapticDevice",
]


def make_device(spec: dict, dt: float) -> HapticDevice:
    """A device from a plain (picklable) spec, for the haptic process.

    ``{"kind": "sim", "script": "stroke", "script_args": {...}, "seed": 0,
    "max_force": 8.0, "workspace_radius": 0.05}`` or
    ``{"kind": "hid", "mode": "rate", "replay": None | path, "max_speed": 0.05,
    "workspace_radius": 0.05}`` or a Falcon spec (``"falcon"`` / ``"falcon-emulated"``,
    see :func:`operator_client.devices.falcon.make_falcon`).
    """
    kind = spec.get("kind")
    if kind == "sim":
        from operator_client.devices.sim import SCRIPTS, SimDevice

        script = spec.get("script", "stroke")
        if script not in SCRIPTS:
            raise DeviceConfigError(f"script: unknown {script!r}; choose from {', '.join(SCRIPTS)}")
        trajectory = SCRIPTS[script](**spec.get("script_args", {}))
        return SimDevice(
            trajectory,
            dt=dt,
            seed=int(spec.get("seed", 0)),
            max_force=float(spec.get("max_force", 8.0)),
            workspace_radius=float(spec.get("workspace_radius", 0.05)),
        )
    if kind == "hid":
        from operator_client.devices.hid import RecordedTransport, SpaceMouseDevice

        replay = spec.get("replay")
        transport = RecordedTransport.from_file(replay) if replay else None
        return SpaceMouseDevice(
            transport,
            dt=dt,
            mode=spec.get("mode", "rate"),
            max_speed=float(spec.get("max_speed", 0.05)),
            workspace_radius=float(spec.get("workspace_radius", 0.05)),
        )
    if kind in ("falcon", "falcon-emulated"):
        from operator_client.devices.falcon import make_falcon

        return make_falcon(spec, dt)
    raise DeviceConfigError(
        f"device: unknown kind {kind!r}; choose from sim, hid, falcon, falcon-emulated"
    )
