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

import math
from abc import ABC, abstractmethod
from collections.abc import Mapping
from dataclasses import dataclass, fields
from numbers import Integral, Real
from typing import Any, ClassVar, TypeVar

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


# -- typed device specs ---------------------------------------------------------------

_C = TypeVar("_C", bound="DeviceConfig")


@dataclass(frozen=True)
class DeviceConfig(ABC):
    """A typed, picklable, validated spec of one device kind (built in the haptic process).

    Subclasses are frozen dataclasses that set the class variable ``kind``,
    check their fields in ``__post_init__`` (errors: :class:`DeviceConfigError`
    naming the field and the limit) and implement :meth:`build`. They are
    registered by kind in :data:`operator_client.devices.DEVICE_KINDS`.
    """

    kind: ClassVar[str] = ""

    @abstractmethod
    def build(self, dt: float) -> HapticDevice:
        """The device, for a loop ticking every ``dt`` s (not yet opened)."""

    def to_dict(self) -> dict[str, Any]:
        """``{"kind": ..., field: value, ...}`` (JSON-friendly; :meth:`from_dict` reads it back)."""
        out: dict[str, Any] = {"kind": self.kind}
        for f in fields(self):
            value = getattr(self, f.name)
            out[f.name] = dict(value) if isinstance(value, Mapping) else value
        return out

    @classmethod
    def from_dict(cls: type[_C], values: Mapping[str, Any]) -> _C:
        """Build from plain values (``kind`` ignored); unknown keys are an error naming them."""
        names = [f.name for f in fields(cls)]
        unknown = sorted(set(values) - set(names) - {"kind"})
        if unknown:
            raise DeviceConfigError(
                f"{unknown[0]}: not a {cls.kind} device parameter; known: {', '.join(names)}"
            )
        return cls(**{k: v for k, v in values.items() if k != "kind"})


def check_positive(name: str, value: Any, unit: str) -> float:
    """``value`` as a float, or :class:`DeviceConfigError` unless it is a finite number > 0."""
    if (
        isinstance(value, bool)
        or not isinstance(value, Real)
        or not math.isfinite(value)
        or value <= 0
    ):
        raise DeviceConfigError(f"{name}: must be a finite number > 0 {unit}, got {value!r}")
    return float(value)


def check_int(name: str, value: Any, lo: int, hi: int | None = None) -> int:
    """``value`` as an int in ``[lo, hi]``, or :class:`DeviceConfigError`."""
    ok = isinstance(value, Integral) and not isinstance(value, bool)
    if not ok or value < lo or (hi is not None and value > hi):
        limit = f">= {lo}" if hi is None else f"in [{lo}, {hi}]"
        raise DeviceConfigError(f"{name}: must be an integer {limit}, got {value!r}")
    return int(value)
