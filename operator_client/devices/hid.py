"""3Dconnexion SpaceMouse as a position-input device, through hidapi.

Layers (each replaceable):

* **transport** - :class:`HidapiTransport` (hidapi, non-blocking reads) or
  :class:`RecordedTransport` (report bytes from a file, for tests);
* **protocol** - :class:`SpaceMouseParser` turns HID input reports into axes
  and buttons:

  - report 1, 7 bytes: translation x, y, z as int16 little-endian;
  - report 1, 13 bytes (newer devices): translation then rotation, 6 x int16;
  - report 2, 7 bytes: rotation rx, ry, rz (older devices);
  - report 3: button bitmask, little-endian over the remaining bytes.

  Axis signs follow PySpaceMouse's device specs (x = +x, y = -y, z = -z), so
  +z is lifting the cap and +y pushing it away from the user.
* **mapping** - :class:`SpaceMouseDevice` maps the translation axes (range
  about +-350) to a position in metres. Mode ``"rate"`` (default) integrates
  deflection as a velocity (``max_speed`` at full deflection; the cap is
  spring-centred, so letting go stops the motion and the proxy can travel the
  whole workspace); mode ``"position"`` treats deflection as position
  (full deflection = ``workspace_radius``). Positions are kept inside the
  workspace sphere.

The SpaceMouse has no actuators: ``max_force = 0`` and :meth:`set_force`
only records the command (the loop still renders, for display and metrics).
Vendor IDs 0x046D (Logitech-era) and 0x256F (3Dconnexion).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar, Protocol

import numpy as np

from operator_client.devices.base import (
    DeviceConfig,
    DeviceConfigError,
    DeviceError,
    DeviceNotFoundError,
    DeviceState,
    HapticDevice,
    check_int,
    check_positive,
)

VENDOR_IDS = (0x046D, 0x256F)
#: (vendor, product) -> name, from PySpaceMouse's ``devices.toml``.
KNOWN_PRODUCTS: dict[tuple[int, int], str] = {
    (0x046D, 0xC626): "SpaceNavigator",
    (0x046D, 0xC627): "SpaceExplorer",
    (0x046D, 0xC625): "SpacePilot",
    (0x046D, 0xC629): "SpacePilot Pro",
    (0x046D, 0xC62B): "SpaceMouse Pro",
    (0x256F, 0xC62E): "SpaceMouse Wireless",
    (0x256F, 0xC632): "SpaceMouse Pro Wireless",
    (0x256F, 0xC633): "SpaceMouse Enterprise",
    (0x256F, 0xC635): "SpaceMouse Compact",
    (0x256F, 0xC652): "3Dconnexion Universal Receiver",
}
AXIS_RANGE = 350.0  # logical range of the axes in the HID descriptor
AXIS_SIGNS = (1, -1, -1)  # HID axis -> device frame (x right, y away, z up)
MAX_REPORTS_PER_READ = 64  # bounded work per tick even if reports queued up


class HidTransport(Protocol):
    """What the device needs from a HID connection."""

    def read(self, size: int) -> bytes:
        """One input report (report ID first), or b"" if none is waiting. Never blocks."""
        ...

    def close(self) -> None: ...


class HidapiTransport:
    """A real HID device through ``hidapi`` (cython-hidapi's ``hid`` module)."""

    def __init__(
        self, vendor_id: int | None = None, product_id: int | None = None, path: bytes | None = None
    ) -> None:
        import hid  # hidapi: HID access without a kernel driver of our own

        if path is None:
            info = find_spacemouse(vendor_id, product_id)
            path = info["path"]
        self._dev = hid.device()
        try:
            self._dev.open_path(path)
        except OSError as exc:
            raise DeviceNotFoundError(
                f"cannot open HID device {path!r}: {exc}; on Linux the user needs read access "
                'to /dev/hidraw* (a udev rule with MODE="0666" for vendor 256f/046d)'
            ) from None
        self._dev.set_nonblocking(True)

    def read(self, size: int) -> bytes:
        try:
            data = self._dev.read(size)
        except OSError as exc:
            raise DeviceError(f"SpaceMouse read failed (unplugged?): {exc}") from None
        return bytes(data)

    def close(self) -> None:
        self._dev.close()


class RecordedTransport:
    """Replays report bytes; ``b""`` once exhausted (like an idle device)."""

    def __init__(self, reports: Iterable[bytes]) -> None:
        self._reports = list(reports)
        self._next = 0

    @classmethod
    def from_file(cls, path: str | Path) -> RecordedTransport:
        return cls(load_reports(path))

    def read(self, size: int) -> bytes:
        if self._next >= len(self._reports):
            return b""
        report = self._reports[self._next]
        self._next += 1
        return report[:size]

    def close(self) -> None:
        pass


def load_reports(path: str | Path, max_reports: int = 1_000_000) -> list[bytes]:
    """Reports from a text file: one report per line as hex bytes, ``#`` comments."""
    reports = []
    for n, line in enumerate(Path(path).read_text().splitlines(), 1):
        text = line.split("#", 1)[0].strip()
        if not text:
            continue
        try:
            reports.append(bytes.fromhex(text))
        except ValueError:
            raise DeviceConfigError(f"{path}:{n}: not hex bytes: {text!r}") from None
        if len(reports) > max_reports:
            raise DeviceConfigError(f"{path}: more than {max_reports} reports")
    return reports


def find_spacemouse(vendor_id: int | None = None, product_id: int | None = None) -> dict:
    """The hidapi info dict of the first SpaceMouse; :class:`DeviceNotFoundError` if none."""
    import hid

    found = []
    for info in hid.enumerate():
        vid, pid = info.get("vendor_id"), info.get("product_id")
        if vendor_id is not None and vid != vendor_id:
            continue
        if product_id is not None and pid != product_id:
            continue
        if vendor_id is None and vid not in VENDOR_IDS:
            continue
        found.append(info)
    # prefer the multi-axis controller interface (usage page 1, usage 8)
    found.sort(key=lambda i: (i.get("usage_page"), i.get("usage")) != (1, 8))
    if not found:
        wanted = (
            f"{vendor_id:#06x}:{product_id:#06x}"
            if vendor_id and product_id
            else "vendor 0x046d or 0x256f"
        )
        raise DeviceNotFoundError(
            f"no SpaceMouse found ({wanted}); is it plugged in and readable (/dev/hidraw*)?"
        )
    return found[0]


class SpaceMouseParser:
    """HID reports -> axes (int, device-frame signs) and buttons."""

    def __init__(self) -> None:
        self.translation = [0, 0, 0]
        self.rotation = [0, 0, 0]
        self.buttons = 0
        self.reports = 0
        self.ignored = 0

    @staticmethod
    def _axes(data: bytes, offset: int) -> list[int]:
        return [
            AXIS_SIGNS[i]
            * int.from_bytes(data[offset + 2 * i : offset + 2 * i + 2], "little", signed=True)
            for i in range(3)
        ]

    def feed(self, report: bytes) -> bool:
        """Apply one report; False (and counted in ``ignored``) if it is not understood."""
        if not report:
            return False
        rid = report[0]
        if rid == 1 and len(report) >= 7:
            self.translation = self._axes(report, 1)
            if len(report) >= 13:
                self.rotation = self._axes(report, 7)
        elif rid == 2 and len(report) >= 7:
            self.rotation = self._axes(report, 1)
        elif rid == 3 and len(report) >= 2:
            self.buttons = int.from_bytes(report[1:], "little")
        else:
            self.ignored += 1
            return False
        self.reports += 1
        return True


class SpaceMouseDevice(HapticDevice):
    """A SpaceMouse as the loop's device (position input only).

    Parameters
    ----------
    transport : HidTransport (default: open the first SpaceMouse through hidapi)
    dt : s per :meth:`read` (the haptic period; used to integrate rate mode)
    mode : "rate" or "position" (see module docstring)
    max_speed : m/s at full deflection in rate mode
    workspace_radius : m
    deadband : axis counts treated as zero (the cap never rests exactly at 0)
    """

    name = "hid"
    max_force = 0.0

    def __init__(
        self,
        transport: HidTransport | None = None,
        dt: float = 0.001,
        mode: str = "rate",
        max_speed: float = 0.05,
        workspace_radius: float = 0.05,
        deadband: int = 10,
        start: Sequence[float] = (0.0, 0.0, 0.0),
    ) -> None:
        if mode not in ("rate", "position"):
            raise DeviceConfigError(f"mode: must be 'rate' or 'position', got {mode!r}")
        if not (math.isfinite(dt) and 0 < dt <= 0.1):
            raise DeviceConfigError(f"dt: must be in (0, 0.1] s, got {dt!r}")
        self._transport = transport
        self.dt = float(dt)
        self.mode = mode
        self.max_speed = check_positive("max_speed", max_speed, "m/s")
        self.workspace_radius = check_positive("workspace_radius", workspace_radius, "m")
        self.deadband = check_int("deadband", deadband, 0, int(AXIS_RANGE) - 1)
        self.parser = SpaceMouseParser()
        self.position = np.asarray(start, dtype=np.float64).copy()
        self.velocity = np.zeros(3)
        self.time = 0.0
        self.last_force = np.zeros(3)

    def open(self) -> None:
        if self._transport is None:
            self._transport = HidapiTransport()

    def close(self) -> None:
        if self._transport is not None:
            self._transport.close()

    def _deflection(self) -> np.ndarray:
        axes = np.array(self.parser.translation, dtype=np.float64)
        axes[np.abs(axes) < self.deadband] = 0.0
        return np.clip(axes / AXIS_RANGE, -1.0, 1.0)

    def read(self) -> DeviceState:
        if self._transport is None:
            self.open()
        for _ in range(MAX_REPORTS_PER_READ):
            report = self._transport.read(64)
            if not report:
                break
            self.parser.feed(report)
        deflection = self._deflection()
        previous = self.position.copy()
        if self.mode == "rate":
            self.position = self.position + deflection * self.max_speed * self.dt
        else:
            self.position = deflection * self.workspace_radius
        r = float(np.linalg.norm(self.position))
        if r > self.workspace_radius:
            self.position *= self.workspace_radius / r
        self.velocity = (self.position - previous) / self.dt
        self.time += self.dt
        return DeviceState(
            # a SpaceMouse reports only changes: silence is not a fault (a failed read raises)
            self.position.copy(),
            self.velocity.copy(),
            self.parser.buttons,
            self.time,
            True,
        )

    def set_force(self, force: np.ndarray) -> None:
        f = np.asarray(force, dtype=np.float64).reshape(3)
        if not np.all(np.isfinite(f)):
            raise ValueError("set_force: non-finite force reached the device")
        self.last_force = f


@dataclass(frozen=True)
class HidConfig(DeviceConfig):
    """Spec of a :class:`SpaceMouseDevice` (position input, no force).

    mode : "rate" or "position" (see the module docstring)
    replay : path of recorded reports (hex lines) to replay instead of a device, or None
    max_speed : m/s at full deflection (rate mode); workspace_radius : m
    deadband : axis counts treated as zero, in [0, AXIS_RANGE)
    """

    kind: ClassVar[str] = "hid"
    mode: str = "rate"
    replay: str | None = None
    max_speed: float = 0.05
    workspace_radius: float = 0.05
    deadband: int = 10

    def __post_init__(self) -> None:
        if self.mode not in ("rate", "position"):
            raise DeviceConfigError(f"mode: must be 'rate' or 'position', got {self.mode!r}")
        if self.replay is not None:
            if not isinstance(self.replay, str | Path):
                raise DeviceConfigError(f"replay: must be a file path, got {self.replay!r}")
            if not Path(self.replay).is_file():
                raise DeviceConfigError(f"replay: file not found: {self.replay}")
            object.__setattr__(self, "replay", str(self.replay))
        object.__setattr__(self, "max_speed", check_positive("max_speed", self.max_speed, "m/s"))
        object.__setattr__(
            self,
            "workspace_radius",
            check_positive("workspace_radius", self.workspace_radius, "m"),
        )
        object.__setattr__(
            self, "deadband", check_int("deadband", self.deadband, 0, int(AXIS_RANGE) - 1)
        )

    def build(self, dt: float) -> SpaceMouseDevice:
        transport = RecordedTransport.from_file(self.replay) if self.replay else None
        return SpaceMouseDevice(
            transport,
            dt=dt,
            mode=self.mode,
            max_speed=self.max_speed,
            workspace_radius=self.workspace_radius,
            deadband=self.deadband,
        )
