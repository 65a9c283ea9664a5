"""SpaceMouse device: report parsing from (synthetic) report files, mapping, hidapi glue."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from operator_client.devices import make_device
from operator_client.devices.base import DeviceConfigError, DeviceError, DeviceNotFoundError
from operator_client.devices.hid import (
    HidapiTransport,
    RecordedTransport,
    SpaceMouseDevice,
    SpaceMouseParser,
    find_spacemouse,
    load_reports,
)

DATA = Path(__file__).parent / "data"
CLASSIC = DATA / "spacemouse_classic_synthetic.hex"
NEW = DATA / "spacemouse_13byte_synthetic.hex"


def test_parse_classic_reports():
    reports = load_reports(CLASSIC)
    p = SpaceMouseParser()
    states = []
    for rep in reports:
        p.feed(rep)
        states.append((list(p.translation), list(p.rotation), p.buttons))
    assert states[1][0] == [350, 0, 0]
    assert states[2][1] == [0, 30, 0]  # HID ry = -30, sign flipped like y
    assert states[3][0] == [0, 350, 0]
    assert states[4][0] == [0, 0, 350]
    assert states[6][2] == 1 and states[7][2] == 3 and states[8][2] == 0
    assert p.reports == 9 and p.ignored == 2  # unknown id and truncated report


def test_parse_13_byte_reports():
    p = SpaceMouseParser()
    reports = load_reports(NEW)
    p.feed(reports[0])
    assert p.translation == [350, 0, 0] and p.rotation == [16, -32, -48]
    p.feed(reports[2])
    assert p.translation == [-45, -45, -175] and p.rotation == [0, 0, 100]
    p.feed(reports[3])
    assert p.buttons == 2


def test_position_mode_maps_deflection_to_position():
    reports = load_reports(CLASSIC)
    dev = SpaceMouseDevice(RecordedTransport(reports[:2]), mode="position", workspace_radius=0.04)
    dev.read()  # both reports are drained in one read
    assert dev.position == pytest.approx([0.04, 0, 0])
    dev = SpaceMouseDevice(RecordedTransport([reports[5]]), mode="position")
    assert dev.read().position == pytest.approx([0, 0, 0])  # deadband


def test_rate_mode_integrates_and_stays_in_the_workspace():
    full_right = load_reports(CLASSIC)[1]
    dev = SpaceMouseDevice(
        RecordedTransport([full_right]), dt=0.001, max_speed=0.05, workspace_radius=0.03
    )
    for _ in range(100):
        s = dev.read()
    assert s.position == pytest.approx([0.005, 0, 0])  # 0.1 s at 50 mm/s
    assert s.velocity == pytest.approx([0.05, 0, 0])
    for _ in range(2000):
        s = dev.read()
    assert np.linalg.norm(s.position) == pytest.approx(0.03)  # held at the workspace sphere
    assert s.fresh  # silence is not a fault for a SpaceMouse


def test_rate_mode_stops_when_released():
    reports = load_reports(CLASSIC)
    dev = SpaceMouseDevice(RecordedTransport([reports[1], reports[0]]), dt=0.001)
    dev.read()  # drains both: right, then idle
    p = dev.read().position
    assert p == pytest.approx([0, 0, 0])


def test_no_force_feedback_but_forces_are_checked():
    dev = SpaceMouseDevice(RecordedTransport([]))
    assert not dev.has_force_feedback and dev.max_force == 0
    dev.set_force(np.array([0.0, 0.0, 1.0]))
    with pytest.raises(ValueError):
        dev.set_force(np.array([np.nan, 0, 0]))


def test_bad_report_file_names_the_line(tmp_path):
    f = tmp_path / "bad.hex"
    f.write_text("01 00 00 00 00 00 00\nzz 01\n")
    with pytest.raises(DeviceConfigError, match=r"bad.hex:2"):
        load_reports(f)


def test_bad_parameters():
    with pytest.raises(DeviceConfigError, match="mode"):
        SpaceMouseDevice(RecordedTransport([]), mode="joystick")
    with pytest.raises(DeviceConfigError, match="max_speed"):
        SpaceMouseDevice(RecordedTransport([]), max_speed=0)


class FakeHid:
    """Stands in for the ``hid`` module at the transport boundary."""

    def __init__(self, infos, reports=(), fail_open=False, fail_read=False):
        self.infos, self.reports = infos, list(reports)
        self.fail_open, self.fail_read = fail_open, fail_read
        self.opened = None

    def enumerate(self, *args):
        return list(self.infos)

    def device(self):
        outer = self

        class Dev:
            def open_path(self, path):
                if outer.fail_open:
                    raise OSError("open failed")
                outer.opened = path

            def set_nonblocking(self, on):
                pass

            def read(self, size):
                if outer.fail_read:
                    raise OSError("read error")
                return list(outer.reports.pop(0)) if outer.reports else []

            def close(self):
                pass

        return Dev()


INFOS = [
    {"path": b"kbd", "vendor_id": 0x046D, "product_id": 0xC31C, "usage_page": 1, "usage": 6},
    {
        "path": b"/dev/hidraw3",
        "vendor_id": 0x256F,
        "product_id": 0xC635,
        "usage_page": 1,
        "usage": 8,
    },
]


def test_hidapi_transport_opens_the_spacemouse(monkeypatch):
    import sys

    fake = FakeHid(INFOS[1:], reports=[bytes.fromhex("015e0100000000")])
    monkeypatch.setitem(sys.modules, "hid", fake)
    assert find_spacemouse()["product_id"] == 0xC635
    dev = SpaceMouseDevice(HidapiTransport(), mode="position", workspace_radius=0.05)
    assert fake.opened == b"/dev/hidraw3"
    assert dev.read().position == pytest.approx([0.05, 0, 0])


def test_hidapi_errors_are_clear(monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "hid", FakeHid([]))
    with pytest.raises(DeviceNotFoundError, match="no SpaceMouse found"):
        find_spacemouse()
    monkeypatch.setitem(sys.modules, "hid", FakeHid(INFOS[1:], fail_open=True))
    with pytest.raises(DeviceNotFoundError, match="hidraw"):
        HidapiTransport()
    monkeypatch.setitem(sys.modules, "hid", FakeHid(INFOS[1:], fail_read=True))
    dev = SpaceMouseDevice(HidapiTransport())
    with pytest.raises(DeviceError, match="unplugged"):
        dev.read()


def test_make_device_replays_a_report_file():
    dev = make_device({"kind": "hid", "mode": "position", "replay": str(CLASSIC)}, 0.001)
    dev.open()
    assert isinstance(dev, SpaceMouseDevice)
    for _ in range(3):
        dev.read()
    assert np.all(np.isfinite(dev.position))
    with pytest.raises(DeviceConfigError, match="kind"):
        make_device({"kind": "teapot"}, 0.001)
