"""The Falcon's packet codec (against hand-built frames and a test-side reference
encoder), the stream parser, and the firmware upload against the emulator."""

from __future__ import annotations

import numpy as np
import pytest

from operator_client.devices.base import DeviceConfigError, DeviceTimeoutError
from operator_client.devices.falcon import firmware as fw
from operator_client.devices.falcon.emulator import EmulatedFalcon, dummy_firmware


def ref_nibbles(word: int) -> bytes:
    """Reference: int16 -> 4 bytes, least significant nibble first, + 0x41 ('A')."""
    w = word & 0xFFFF
    return bytes(0x41 + ((w >> (4 * k)) & 0xF) for k in range(4))


def ref_reply(encoders, status: int) -> bytes:
    return b"<" + b"".join(ref_nibbles(e) for e in encoders) + bytes([0x41 + status]) + b"A>"


def ref_decode_command(frame: bytes) -> tuple[list[int], int]:
    words = []
    for j in range(3):
        w = sum((frame[1 + 4 * j + k] - 0x41) << (4 * k) for k in range(4))
        words.append(w - 0x10000 if w >= 0x8000 else w)
    return words, frame[13] - 0x41


# -- commands -------------------------------------------------------------------------


def test_null_command_is_the_documented_frame():
    assert fw.encode_command((0, 0, 0), 0) == b"<AAAAAAAAAAAAAA>"


def test_command_by_hand():
    # 1 -> B A A A; -1 -> 0xffff -> P P P P; 0x123 -> D C B A; homing | red = 0x09 -> J
    frame = fw.encode_command((1, -1, 0x123), fw.HOMING | fw.LED_RED)
    assert frame == b"<BAAAPPPPDCBAJA>"


def test_command_round_trips_over_the_whole_range():
    rng = np.random.default_rng(1)
    for _ in range(2000):
        words = [int(x) for x in rng.integers(-4095, 4096, 3)]
        control = int(rng.integers(0, 16))
        frame = fw.encode_command(words, control)
        assert len(frame) == 16 and frame[0] == 0x3C and frame[15] == 0x3E
        assert all(0x41 <= b <= 0x50 for b in frame[1:15])
        assert ref_decode_command(frame) == (words, control)


def test_command_words_are_clamped_to_4095():
    frame = fw.encode_command((5000, -5000, 4096), 0)
    assert ref_decode_command(frame)[0] == [4095, -4095, 4095]
    frame = fw.encode_command((4095, -4095, 32767), 0)
    assert ref_decode_command(frame)[0] == [4095, -4095, 4095]


# -- replies ---------------------------------------------------------------------------


def test_reply_round_trips():
    rng = np.random.default_rng(2)
    for _ in range(2000):
        enc = tuple(int(x) for x in rng.integers(-32768, 32768, 3))
        buttons = int(rng.integers(0, 16))
        homed = int(rng.integers(0, 8)) << 4
        r = fw.decode_reply(ref_reply(enc, buttons | homed))
        assert r.encoders == enc and r.buttons == buttons and r.homed == homed
        assert r.all_homed == (homed == 0x70)


@pytest.mark.parametrize(
    ("frame", "message"),
    [
        (b"[" + ref_reply((1, 2, 3), 0)[1:], "byte 0 is 0x5b, must be '<'"),
        (ref_reply((1, 2, 3), 0)[:15] + b"]", "byte 15 is 0x5d, must be '>'"),
        (b"<AAQAAAAAAAAAAA>", "byte 3 is 0x51, must be a nibble"),
        (b"<AAAAAAA@AAAAAA>", "byte 8 is 0x40, must be a nibble"),
        (b"<AAAAAAAAAAAA\xc1A>", "byte 13 is 0xc1, must be 0x41..0xc0"),
        (b"<AAAAAAAAAAAAAQ>", "byte 14 is 0x51"),
        (b"<AAAAAAAAAAAAAA>A", "17 bytes, a frame is exactly 16"),
    ],
)
def test_malformed_replies_are_rejected(frame, message):
    with pytest.raises(fw.FrameError, match=message):
        fw.decode_reply(frame)


def test_short_reads_are_rejected_not_decoded():
    """libnifalcon PR #30: 14-byte reads became bogus homing states."""
    good = ref_reply((100, -200, 300), 0x7F)
    for n in (0, 1, 14, 15):
        with pytest.raises(fw.ShortReadError, match=f"{n} of 16 bytes"):
            fw.decode_reply(good[:n])


def test_parser_keeps_a_partial_frame_until_it_completes():
    p = fw.ReplyParser()
    frame = ref_reply((100, -200, 300), 0x7F)
    assert p.feed(frame[:14]) == 0
    assert p.pending == 14 and p.frames == 0
    assert p.last.homed == 0  # nothing bogus from the partial frame
    assert p.feed(frame[14:]) == 1
    assert p.last == fw.Reply((100, -200, 300), 0xF, 0x70)
    assert p.pending == 0


def test_parser_resynchronises_past_garbage_and_broken_frames():
    p = fw.ReplyParser()
    a = ref_reply((1, 2, 3), 0x11)
    b = ref_reply((-4, 5, -6), 0x32)
    broken = a[:10] + b">" + a[11:]  # a '>' inside a frame
    assert p.feed(b"\x00\x41junk" + broken + a) == 1
    assert p.last.encoders == (1, 2, 3)
    assert p.malformed >= 1 and p.discarded >= 6
    assert p.feed(b + b + b[:3]) == 2
    assert p.last.encoders == (-4, 5, -6) and p.pending == 3
    # a frame cut short by the next frame's start is dropped, not glued
    p2 = fw.ReplyParser()
    assert p2.feed(a[:9] + b) == 1 and p2.last.encoders == (-4, 5, -6)


def test_parser_memory_is_bounded():
    p = fw.ReplyParser()
    p.feed(b"<" * 10)  # a frame start with nothing after it is kept (partial)...
    for _ in range(20):
        p.feed(b"x" * 5000)  # ...but a babbling device never grows the buffer
        assert p.pending <= fw.MAX_BUFFERED
    assert p.feed(ref_reply((7, 8, 9), 0)) == 1 and p.last.encoders == (7, 8, 9)


class ScriptedTransport:
    """Answers each write with the next canned byte string."""

    def __init__(self, answers):
        self.answers = list(answers)
        self.rx = b""
        self.writes = []

    def write(self, data):
        self.writes.append(data)
        if self.answers:
            self.rx += self.answers.pop(0)

    def read(self, size, timeout_s):
        out, self.rx = self.rx[:size], self.rx[size:]
        return out


def test_exchange_raises_on_a_short_read_and_on_silence():
    good = ref_reply((10, 20, 30), 0x05)
    io = fw.FalconIO(ScriptedTransport([good, good[:14], b""]))
    assert io.exchange((1, 2, 3), fw.HOMING, 0.01).encoders == (10, 20, 30)
    with pytest.raises(fw.ShortReadError, match="14 of 16 bytes"):
        io.exchange((0, 0, 0), 0, 0.01)
    io = fw.FalconIO(ScriptedTransport([b""]))
    with pytest.raises(DeviceTimeoutError, match="did not answer"):
        io.exchange((0, 0, 0), 0, 0.01)


# -- upload against the emulator --------------------------------------------------------------


def test_upload_runs_the_documented_sequence():
    blob = dummy_firmware(8000, seed=3)
    emu = EmulatedFalcon(firmware=blob)
    fw.enter_normal_mode(emu)
    assert not fw.firmware_loaded(emu, tries=2)
    assert fw.upload_firmware(emu, blob, sleep=lambda s: None) == 1
    assert emu.firmware_running and emu.handshakes == 1 and emu.uploads_started == 1
    assert emu.baud == fw.BAUD_NORMAL and emu.latency_ms == 1 and emu.event_char == 0x3E
    assert fw.firmware_loaded(emu)


def test_upload_retries_with_backoff_when_handshakes_fail():
    blob = dummy_firmware(seed=4)
    emu = EmulatedFalcon(firmware=blob, fail_handshakes=12)
    waits, lines = [], []
    cfg = fw.UploadConfig(handshake_tries=5)
    fw.enter_normal_mode(emu)
    attempt = fw.upload_firmware(emu, blob, cfg, sleep=waits.append, log=lines.append)
    assert attempt == 3  # 5 + 5 handshakes ignored, the 3rd attempt's 3rd handshake works
    assert emu.handshakes == 13 and emu.firmware_running
    assert waits == [0.25, 0.5]
    assert any("attempt 1 failed (no boot-loader handshake after 5 tries" in s for s in lines)


def test_upload_gives_up_with_the_fix_in_the_message():
    blob = dummy_firmware(seed=5)
    emu = EmulatedFalcon(firmware=blob, fail_handshakes=1000)
    waits = []
    cfg = fw.UploadConfig(attempts=3, handshake_tries=2, backoff_max_s=0.4)
    expected = "after 3 attempts.*no boot-loader handshake.*Unplug"
    with pytest.raises(fw.FirmwareError, match=expected):
        fw.upload_firmware(emu, blob, cfg, sleep=waits.append)
    assert waits == [0.25, 0.4]  # capped at backoff_max_s


def test_upload_detects_lost_echo_bytes():
    blob = dummy_firmware(seed=6)
    emu = EmulatedFalcon(firmware=blob)
    fw.enter_firmware_mode(emu)
    emu.drop_next(3)
    with pytest.raises(fw.FirmwareError, match="echo mismatch at byte 0"):
        fw.send_firmware(emu, blob)


def test_a_wrong_blob_never_starts():
    emu = EmulatedFalcon(firmware=dummy_firmware(seed=7))
    with pytest.raises(fw.FirmwareError, match="did not start"):
        fw.upload_firmware(emu, dummy_firmware(seed=8), fw.UploadConfig(attempts=2), lambda s: None)
    assert not emu.firmware_running


def test_firmware_file_errors_name_the_path_and_the_fix(tmp_path, monkeypatch):
    monkeypatch.delenv(fw.FIRMWARE_ENV, raising=False)
    with pytest.raises(DeviceConfigError, match="--firmware FILE or set MMT_FALCON_FIRMWARE"):
        fw.read_firmware_file(None)
    with pytest.raises(DeviceConfigError, match="--firmware: cannot read .*nope.bin"):
        fw.read_firmware_file(tmp_path / "nope.bin")
    tiny = tmp_path / "tiny.bin"
    tiny.write_bytes(b"x" * 10)
    with pytest.raises(DeviceConfigError, match="tiny.bin has 10 bytes; a Falcon firmware has"):
        fw.read_firmware_file(tiny)
    with pytest.raises(DeviceConfigError, match="is not a file"):
        fw.read_firmware_file(tmp_path)
    good = tmp_path / "fw.bin"
    good.write_bytes(dummy_firmware())
    monkeypatch.setenv(fw.FIRMWARE_ENV, str(good))
    assert fw.read_firmware_file(None) == dummy_firmware()
    monkeypatch.setenv(fw.FIRMWARE_ENV, str(tmp_path / "gone.bin"))
    with pytest.raises(DeviceConfigError, match="MMT_FALCON_FIRMWARE: cannot read"):
        fw.read_firmware_file(None)
