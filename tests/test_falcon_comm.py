"""The FTDI transport without hardware: pyftdi's baud divisors for the Falcon's rates,
and what a user sees when opening fails (permissions, no device, a cable pulled)."""

from __future__ import annotations

import errno
from types import SimpleNamespace

import pytest
import usb.core
from pyftdi.ftdi import Ftdi

from operator_client.devices.base import DeviceNotFoundError
from operator_client.devices.falcon import comm
from operator_client.devices.falcon import firmware as fw


@pytest.mark.parametrize(
    ("baud", "divisor"),
    [(fw.BAUD_HANDSHAKE, 0x4138), (fw.BAUD_UPLOAD, 0x0015), (fw.BAUD_NORMAL, 0x0002)],
)
def test_pyftdi_picks_libnifalcons_divisors_for_an_ft232r(baud, divisor):
    """libnifalcon writes 0x4138 (9600), 0x15 (142.9 k) and 2 (1.5 M) by hand."""
    ftdi = Ftdi()
    ftdi._usb_dev = SimpleNamespace(bcdDevice=0x600)  # FT232R
    ftdi._index = 1
    actual, value, _index = ftdi._convert_baudrate(baud)
    assert value == divisor
    assert abs(actual - baud) / baud < 0.001


class FakeFtdi:
    """Stands in for pyftdi.ftdi.Ftdi; ``fail`` is raised by open()."""

    fail: BaseException | None = None
    products: list = []

    @classmethod
    def add_custom_product(cls, vid, pid, name=""):
        cls.products.append((vid, pid))

    def __init__(self):
        self.calls = []

    def open(self, *a, **kw):
        if FakeFtdi.fail is not None:
            raise FakeFtdi.fail
        self.calls.append(("open", a, kw))

    def __getattr__(self, name):
        def record(*a):
            self.calls.append((name, a))
            if name == "read_data":
                raise usb.core.USBError("No such device (it may have been disconnected)", 19)
            return 16 if name == "write_data" else None

        return record


@pytest.fixture
def fake_ftdi(monkeypatch):
    import pyftdi.ftdi

    monkeypatch.setattr(pyftdi.ftdi, "Ftdi", FakeFtdi)
    monkeypatch.setattr(comm, "usb_backend", lambda: object())
    FakeFtdi.fail = None
    yield FakeFtdi
    FakeFtdi.fail = None


def test_access_denied_names_the_udev_rule(fake_ftdi):
    fake_ftdi.fail = usb.core.USBError("Access denied (insufficient permissions)", errno.EACCES)
    with pytest.raises(
        comm.FalconAccessError, match="access denied.*99-novint-falcon.rules.*plugdev"
    ):
        comm.FtdiTransport()


def test_no_device_says_check_the_cable(fake_ftdi):
    fake_ftdi.fail = OSError("Device not found")
    with pytest.raises(DeviceNotFoundError, match="no Novint Falcon found.*USB cable"):
        comm.FtdiTransport()


def test_a_pulled_cable_is_a_falcon_io_error_with_the_fix(fake_ftdi):
    t = comm.FtdiTransport()
    assert (0x0403, 0xCB48) in fake_ftdi.products  # the Falcon's PID registered with pyftdi
    configured = [c[0] for c in t._ftdi.calls]
    assert configured[:4] == [
        "open",
        "read_data_set_chunksize",
        "set_line_property",
        "set_flowctrl",
    ]
    t.write(b"<AAAAAAAAAAAAAA>")
    with pytest.raises(comm.FalconIOError, match="Falcon USB read failed.*USB cable"):
        t.read(16, 0.0)


def test_find_falcons_without_libusb_says_how_to_install_it(monkeypatch):
    import usb.backend.libusb1

    monkeypatch.setattr(comm, "_BACKEND", None)
    monkeypatch.setattr(usb.backend.libusb1, "get_backend", lambda **kw: None)
    with pytest.raises(DeviceNotFoundError, match="libusb-1.0 is not installed.*apt install"):
        comm.find_falcons()
