"""The device interface of the haptic loop.

A device reports a position in **metres** (device frame, workspace centre at
the origin, z up), optionally a velocity (m/s), a button bitmask and the
time of its sample (its own clock, s), and accepts a force command in
**newtons**. ``max_force`` is 0 for pure position-input devices.

The loop calls, once per tick and in this order, ``read()`` then
``set_force()``; a device that talks to hardware does its one exchange per
tick inside them (libnifalcon style: transport, packet protocol, kinematics
and grip are the device's own replaceable parts).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np


class DeviceError(RuntimeError):
    """The device failed; the message says what and, where known, how to fix it."""


class DeviceNotFoundError(DeviceError):
    """No matching device is connected (or it cannot be opened)."""


class DeviceTimeoutError(DeviceError):
    """The device stopped answering."""


class DeviceConfigError(ValueError):
    """Bad device parameters; the message names the parameter and the limit."""


@dataclass
class DeviceState:
    """One sample.

    Attributes
    ----------
    position : (3,) float, m
    velocity : (3,) float m/s, or None if the device does not measure it
    buttons : int bitmask, bit i = button i pressed
    time : float, s, the device's sample time
    fresh : bool, whether this is a new sample (False: the last one repeated)
    """

    position: np.ndarray
    velocity: np.ndarray | None
    buttons: int
    time: float
    fresh: bool = True


class HapticDevice(ABC):
    """Base of every device. Use as a context manager or call open()/close()."""

    name: str = "device"
    #: Largest force the device can render, N (0: no force feedback).
    max_force: float = 0.0
    #: Radius of the reachable workspace around the origin, m.
    workspace_radius: float = 0.05

    @property
    def has_force_feedback(self) -> bool:
        return self.max_force > 0.0

    def open(self) -> None:  # noqa: B027 - optional hook, most devices need no setup
        """Connect (no-op by default)."""

    def close(self) -> None:  # noqa: B027 - optional hook
        """Send zero force and disconnect (no-op by default)."""

    @abstractmethod
    def read(self) -> DeviceState:
        """The latest sample; raises :class:`DeviceTimeoutError` if the device is gone."""

    @abstractmethod
    def set_force(self, force: np.ndarray) -> None:
        """Command ``force (3,)`` N; callers guarantee it is finite and within max_force."""

    def __enter__(self) -> HapticDevice:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
