"""The Falcon's transport: an FTDI FT232R USB-serial chip (VID:PID 0403:cb48).

The Falcon is not a HID device: it is an FT232R with a vendor-specific
interface and bulk endpoints (EP 0x02 out, EP 0x81 in; every IN packet starts
with two modem-status bytes), so hidapi cannot drive it
(``shared/research/haptics.md`` §1.1, §1.6).

We use **pyftdi** rather than raw pyusb: it already implements the FT232R's
vendor requests libnifalcon issues by hand (purge, modem control for
DTR/RTS, flow control, baud divisor, 8N1, latency timer, event character)
and strips the modem-status bytes, and ``Ftdi.add_custom_product`` registers
the Falcon's non-standard product ID. pyftdi runs on pyusb + libusb-1.0;
:func:`usb_backend` loads the libusb that the ``libusb-package`` wheel ships
when the system has none, so nothing needs installing by hand.

:class:`FalconTransport` is the interface the firmware layer uses; two
implementations: :class:`FtdiTransport` (a real Falcon) and
:class:`operator_client.devices.falcon.emulator.EmulatedFalcon` (in-process,
for tests and for trying the whole Falcon path without the hardware).
Transport failures raise :class:`FalconIOError`; a device that cannot be
opened raises :class:`FalconAccessError` or
:class:`~operator_client.devices.base.DeviceNotFoundError`, each with the fix.
"""

from __future__ import annotations

import errno
import time
from dataclasses import dataclass
from importlib import resources
from typing import Any, Protocol

from operator_client.devices.base import DeviceError, DeviceNotFoundError

VENDOR_ID = 0x0403
PRODUCT_ID = 0xCB48
#: Description string of the Falcon's FT232R (what Novint's FTD2XX driver matches).
DESCRIPTION = "FALCON HAPTIC"
UDEV_RULES_FILE = "99-novint-falcon.rules"
#: Bytes per bulk IN read (libnifalcon: <64 breaks macOS, >64 breaks libusb).
READ_CHUNK = 64


class FalconIOError(DeviceError):
    """A transfer to or from the Falcon failed (unplugged cable, power, USB error)."""


class FalconAccessError(DeviceNotFoundError):
    """A Falcon is connected but this user may not open it (udev permissions)."""


def udev_rules_text() -> str:
    """The udev rule shipped with the package (``99-novint-falcon.rules``)."""
    return resources.files("operator_client.devices.falcon").joinpath(UDEV_RULES_FILE).read_text()


def udev_rules_path() -> str:
    """Where the shipped udev rule lives on disk (for ``sudo cp``)."""
    return str(resources.files("operator_client.devices.falcon").joinpath(UDEV_RULES_FILE))


def access_help() -> str:
    """How to fix 'access denied' (one paragraph, names the shipped udev rule)."""
    return (
        f"install the udev rule that ships with mmt: sudo cp {udev_rules_path()} "
        "/etc/udev/rules.d/ && sudo udevadm control --reload-rules && sudo udevadm trigger, "
        "make sure your user is in the 'plugdev' group, then unplug and replug the Falcon"
    )


class FalconTransport(Protocol):
    """What the firmware layer needs from a connection to one Falcon.

    Every method raises :class:`FalconIOError` when the device is gone.
    """

    def set_baudrate(self, baud: int) -> None:
        """Set the UART rate (bit/s); 9600, 142857 and 1500000 are used."""
        ...

    def set_latency_timer(self, ms: int) -> None:
        """FTDI latency timer, 1-255 ms: how long the chip holds a partial IN packet."""
        ...

    def set_dtr(self, on: bool) -> None: ...

    def set_rts(self, on: bool) -> None: ...

    def set_event_char(self, char: int | None) -> None:
        """Flush IN data as soon as ``char`` arrives (None: off)."""
        ...

    def purge(self) -> None:
        """Drop whatever sits in the chip's and the host's RX/TX buffers."""
        ...

    def write(self, data: bytes) -> None:
        """Send all of ``data``."""
        ...

    def read(self, size: int, timeout_s: float) -> bytes:
        """Up to ``size`` bytes; returns once ``size`` bytes arrived or ``timeout_s``
        passed (at least one poll either way). ``b""`` if nothing came."""
        ...

    def close(self) -> None: ...


@dataclass(frozen=True)
class FalconInfo:
    """One Falcon on the USB bus."""

    bus: int | None
    address: int | None
    serial: str | None
    description: str | None
    #: None if it can be opened, else why not (e.g. access denied).
    problem: str | None = None

    def __str__(self) -> str:
        where = f"bus {self.bus} address {self.address}" if self.bus is not None else "USB"
        text = f"Novint Falcon {VENDOR_ID:04x}:{PRODUCT_ID:04x} at {where}"
        if self.serial:
            text += f", serial {self.serial}"
        return text


_BACKEND: Any = None


def usb_backend() -> Any:
    """The pyusb libusb-1.0 backend: the system's libusb, else the one ``libusb-package``
    ships. Raises :class:`DeviceNotFoundError` saying how to install one."""
    global _BACKEND
    if _BACKEND is not None:
        return _BACKEND
    import usb.backend.libusb1 as libusb1

    backend = libusb1.get_backend()
    if backend is None:
        try:
            import libusb_package

            # pyusb caches the loaded library, so pyftdi's own get_backend() finds it too
            backend = libusb1.get_backend(find_library=libusb_package.find_library)
        except ImportError:
            backend = None
    if backend is None:
        raise DeviceNotFoundError(
            "cannot use USB: libusb-1.0 is not installed "
            "(Debian/Ubuntu: sudo apt install libusb-1.0-0; or pip install libusb-package)"
        )
    _BACKEND = backend
    return backend


def _register_product() -> None:
    from pyftdi.ftdi import Ftdi

    try:
        Ftdi.add_custom_product(VENDOR_ID, PRODUCT_ID, "falcon")
    except ValueError:
        pass  # already registered in this process


def _is_access_denied(exc: BaseException) -> bool:
    err = getattr(exc, "errno", None) or getattr(exc, "backend_error_code", None)
    return err in (errno.EACCES, errno.EPERM, -3) or "access denied" in str(exc).lower()


def find_falcons() -> list[FalconInfo]:
    """Every Falcon on the bus (empty list if none); raises DeviceNotFoundError without libusb."""
    import usb.core

    backend = usb_backend()
    try:
        devices = list(
            usb.core.find(find_all=True, idVendor=VENDOR_ID, idProduct=PRODUCT_ID, backend=backend)
        )
    except usb.core.USBError as exc:
        raise DeviceNotFoundError(f"cannot list USB devices: {exc}") from None
    found = []
    for dev in devices:
        serial = description = problem = None
        try:
            serial = usb.util.get_string(dev, dev.iSerialNumber) if dev.iSerialNumber else None
            description = usb.util.get_string(dev, dev.iProduct) if dev.iProduct else None
        except (usb.core.USBError, ValueError) as exc:
            problem = f"access denied: {access_help()}" if _is_access_denied(exc) else f"{exc}"
        found.append(FalconInfo(dev.bus, dev.address, serial, description, problem))
    return found


class FtdiTransport:
    """A real Falcon through pyftdi in UART mode (8N1, no flow control).

    Parameters
    ----------
    index : which Falcon when several are connected (enumeration order)
    serial : pick the Falcon by its FTDI serial number instead
    """

    def __init__(self, index: int = 0, serial: str | None = None) -> None:
        from pyftdi.ftdi import Ftdi, FtdiError

        usb_backend()
        _register_product()
        self._FtdiError = FtdiError
        self._ftdi = Ftdi()
        try:
            self._ftdi.open(VENDOR_ID, PRODUCT_ID, index=index, serial=serial, interface=1)
        except Exception as exc:  # noqa: BLE001 - pyusb/pyftdi raise several unrelated types
            if _is_access_denied(exc):
                raise FalconAccessError(
                    f"cannot open the Falcon: access denied; {access_help()}"
                ) from None
            text = str(exc).lower()
            if "not found" in text or "no such device" in text:
                raise DeviceNotFoundError(
                    "no Novint Falcon found (USB 0403:cb48): check the USB cable and the "
                    "power supply, then run 'mmt falcon probe'"
                ) from None
            raise DeviceNotFoundError(f"cannot open the Falcon: {exc}") from None
        try:
            self._ftdi.read_data_set_chunksize(READ_CHUNK)
            self._ftdi.set_line_property(8, 1, "N")
            self._ftdi.set_flowctrl("")
        except Exception as exc:  # noqa: BLE001
            self.close()
            raise FalconIOError(f"cannot configure the Falcon's FTDI chip: {exc}") from None

    def _io(self, what: str, fn: Any, *args: Any) -> Any:
        try:
            return fn(*args)
        except Exception as exc:  # noqa: BLE001 - USBError, FtdiError, ValueError
            raise FalconIOError(
                f"Falcon USB {what} failed: {exc} (unplugged? check the USB cable and the "
                "power supply; replug and run 'mmt falcon probe')"
            ) from None

    def set_baudrate(self, baud: int) -> None:
        # pyftdi's exact divisors: 9600 -> 0x4138, 142857 -> 0x15, 1.5 M -> 2 (libnifalcon's)
        self._io("baud rate", self._ftdi.set_baudrate, int(baud))

    def set_latency_timer(self, ms: int) -> None:
        self._io("latency timer", self._ftdi.set_latency_timer, int(ms))

    def set_dtr(self, on: bool) -> None:
        self._io("DTR", self._ftdi.set_dtr, bool(on))

    def set_rts(self, on: bool) -> None:
        self._io("RTS", self._ftdi.set_rts, bool(on))

    def set_event_char(self, char: int | None) -> None:
        self._io("event char", self._ftdi.set_event_char, char or 0, char is not None)

    def purge(self) -> None:
        self._io("purge", self._ftdi.purge_buffers)

    def write(self, data: bytes) -> None:
        n = self._io("write", self._ftdi.write_data, data)
        if n != len(data):
            raise FalconIOError(f"Falcon USB write sent {n} of {len(data)} bytes")

    def read(self, size: int, timeout_s: float) -> bytes:
        deadline = time.perf_counter() + timeout_s
        out = b""
        while True:
            # one bulk IN: returns at once with data, else after the latency timer
            out += self._io("read", self._ftdi.read_data, size - len(out))
            if len(out) >= size or time.perf_counter() >= deadline:
                return out

    def close(self) -> None:
        try:
            self._ftdi.close()
        except Exception:  # noqa: BLE001 - closing a gone device
            pass
