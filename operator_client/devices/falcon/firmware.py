"""The Falcon's firmware layer: firmware upload, the per-tick packet codec, the IO loop.

Sources: libnifalcon ``FalconCommLibUSB.cpp`` (modes), ``FalconFirmware.cpp``
(upload), ``FalconFirmwareNovintSDK.{h,cpp}`` (packets); see
``shared/research/haptics.md`` §1.2-1.5.

Upload (after every power-up: the DSP runs its firmware from RAM)
-----------------------------------------------------------------
1. *Firmware mode*: purge; latency timer 16 ms; 9600 baud; RTS low, DTR low,
   DTR high; send ``0A 43 0D``, expect ``0A 44 2C 0D`` (a leading 00 is
   tolerated); DTR low; 142857 baud (divisor 0x15); send ``A``, expect ``A``.
2. *Upload*: the blob in 62-byte chunks, each echoed back and compared.
3. *Normal mode*: latency timer 1 ms; 1.5 Mbaud; purge; '>' as the FTDI event
   character (flushes each reply at once instead of after the latency timer;
   libnifalcon does not do this, it is untested on hardware - pass
   ``event_char=False`` to :func:`enter_normal_mode` to turn it off).
4. *Check*: the firmware runs when a null command gets a valid reply.

Uploads often fail on Linux (libnifalcon #24, #32, #45, #67; dimple #4, #26):
:func:`upload_firmware` retries the whole sequence with exponential backoff
and says what failed last. The blob is Novint's, under its noncommercial
licence: it is never shipped here; :func:`read_firmware_file` loads the file
the user names (``--firmware FILE`` or ``MMT_FALCON_FIRMWARE``).

Packets (16 bytes each way, one reply per command)
--------------------------------------------------
``<`` + 14 payload bytes + ``>``. Host -> Falcon: bytes 1-4, 5-8, 9-12 are
motor words 1-3 (int16, least significant nibble first, each nibble + 0x41),
byte 13 = 0x41 + control (homing 0x01, green 0x02, blue 0x04, red 0x08),
byte 14 = 0x41. Falcon -> host: bytes 1-12 encoder words the same way,
byte 13 = 0x41 + status, where status bits 0-3 are the grip buttons and bits
4-6 the homed flags of axes 1-3 (libnifalcon parses ``(b - 0x41) & 0xf`` and
``((b - 0x41) >> 4) & 7``), byte 14 spare. So reply byte 13 carries 7 bits,
every other payload byte one nibble ('A'-'P'), and '<' / '>' never occur
inside a frame.

The decoder rejects what libnifalcon accepted: a wrong length (libnifalcon
PR #30: 14-byte reads became bogus homing states), bad framing, and payload
bytes outside their ranges. :class:`ReplyParser` resynchronises on a byte
stream, keeps a partial frame for the next read and counts what it drops.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numba as nb
import numpy as np

from operator_client.devices.base import DeviceConfigError, DeviceError, DeviceTimeoutError
from operator_client.devices.falcon.comm import FalconTransport

FRAME_SIZE = 16
FRAME_START = 0x3C  # '<'
FRAME_END = 0x3E  # '>'
NIBBLE_BASE = 0x41  # 'A'
MAX_MOTOR_WORD = 4095

# control byte (host -> Falcon), libnifalcon's values (used by findfalcons / FalconCLIBase)
HOMING = 0x01
LED_GREEN = 0x02
LED_BLUE = 0x04
LED_RED = 0x08
# status byte (Falcon -> host)
BUTTONS_MASK = 0x0F
HOMED_AXIS_1 = 0x10
HOMED_AXIS_2 = 0x20
HOMED_AXIS_3 = 0x40
HOMED_ALL = HOMED_AXIS_1 | HOMED_AXIS_2 | HOMED_AXIS_3

BAUD_HANDSHAKE = 9600
BAUD_UPLOAD = 142_857  # 3 MHz / 21: libnifalcon's divisor 0x15
BAUD_NORMAL = 1_500_000  # divisor 2
HANDSHAKE_REQUEST = b"\x0a\x43\x0d"
HANDSHAKE_REPLY = b"\x0a\x44\x2c\x0d"
UPLOAD_READY = b"A"
UPLOAD_CHUNK = 62
#: Firmware files are 7-9 KB (libnifalcon ships 7324-8492 byte blobs); anything far off is wrong.
FIRMWARE_MIN_BYTES = 1024
FIRMWARE_MAX_BYTES = 65536
FIRMWARE_ENV = "MMT_FALCON_FIRMWARE"
FIRMWARE_HELP = (
    "the Falcon runs its firmware from RAM and needs it after every power-up; Novint's blob "
    "(nvent_firmware.bin, or novint.bin from Novint's driver's TestUtilities) is under Novint's "
    "noncommercial licence and does not ship with mmt: see README 'Novint Falcon' for where to "
    f"get it, then pass --firmware FILE or set {FIRMWARE_ENV}"
)
#: Bound on buffered reply bytes (a decoder size limit: a babbling device cannot grow it).
MAX_BUFFERED = 4096


class FalconProtocolError(DeviceError):
    """A packet from the Falcon is malformed."""


class FrameError(FalconProtocolError):
    """Bad framing or payload bytes out of range; the message says which byte."""


class ShortReadError(FalconProtocolError):
    """Fewer than 16 bytes of a frame arrived."""


class FirmwareError(DeviceError):
    """The firmware upload failed; the message says at which step and what to try."""


# -- codec kernels -----------------------------------------------------------------------


@nb.njit(cache=True, nogil=True)
def _encode_command(w0, w1, w2, control, out):  # pragma: no cover - compiled
    """A host -> Falcon frame into ``out (16,) uint8``; words clamped to +-4095."""
    out[0] = FRAME_START
    words = (w0, w1, w2)
    for i in range(3):
        w = words[i]
        if w > MAX_MOTOR_WORD:
            w = MAX_MOTOR_WORD
        elif w < -MAX_MOTOR_WORD:
            w = -MAX_MOTOR_WORD
        w &= 0xFFFF  # two's complement int16
        for k in range(4):
            out[1 + 4 * i + k] = NIBBLE_BASE + ((w >> (4 * k)) & 0xF)
    out[13] = NIBBLE_BASE + (control & 0xF)
    out[14] = NIBBLE_BASE
    out[15] = FRAME_END


@nb.njit(cache=True, nogil=True)
def _check_frame(buf, i):  # pragma: no cover - compiled
    """0 if ``buf[i:i+16]`` is a valid reply frame, else 1 + index of the first bad byte."""
    if buf[i] != FRAME_START:
        return 1
    for k in range(1, 15):
        v = buf[i + k] - NIBBLE_BASE
        limit = 0x7F if k == 13 else 0xF
        if v < 0 or v > limit:
            return 1 + k
    if buf[i + 15] != FRAME_END:
        return 16
    return 0


@nb.njit(cache=True, nogil=True)
def _decode_words(buf, i, out):  # pragma: no cover - compiled
    """The three int16 words and the status byte of the frame at ``buf[i]`` into ``out (4,)``."""
    for j in range(3):
        w = 0
        for k in range(4):
            w |= (buf[i + 1 + 4 * j + k] - NIBBLE_BASE) << (4 * k)
        if w >= 0x8000:
            w -= 0x10000
        out[j] = w
    out[3] = buf[i + 13] - NIBBLE_BASE


@nb.njit(cache=True, nogil=True)
def _scan_replies(buf, n, out):  # pragma: no cover - compiled
    """Scan ``buf[:n]`` for reply frames; the last valid one goes into ``out[0:4]``.

    ``out[4]`` frames found, ``out[5]`` bytes consumed (a partial frame at the
    end is kept), ``out[6]`` bytes discarded, ``out[7]`` malformed frames.
    """
    i = 0
    frames = 0
    discarded = 0
    malformed = 0
    while i < n:
        if buf[i] != FRAME_START:
            i += 1
            discarded += 1
            continue
        if n - i < FRAME_SIZE:
            # a partial frame; but a '<' or '>' already inside it means it is broken
            broken = False
            for k in range(i + 1, n):
                if buf[k] == FRAME_START or buf[k] == FRAME_END:
                    broken = True
                    break
            if not broken:
                break
            malformed += 1
            discarded += 1
            i += 1
            continue
        if _check_frame(buf, i) == 0:
            _decode_words(buf, i, out)
            frames += 1
            i += FRAME_SIZE
        else:
            malformed += 1
            discarded += 1
            i += 1  # resynchronise on the next '<'
    out[4] = frames
    out[5] = i
    out[6] = discarded
    out[7] = malformed


# -- codec API -----------------------------------------------------------------------------


@dataclass(frozen=True)
class Reply:
    """One Falcon -> host packet: encoder counts, grip buttons, homed flags."""

    encoders: tuple[int, int, int]
    buttons: int
    homed: int  # bits 0x10 / 0x20 / 0x40 (axis 1 top, 2 right, 3 left)

    @property
    def all_homed(self) -> bool:
        return self.homed == HOMED_ALL


def encode_command(words: Sequence[int], control: int = 0) -> bytes:
    """The 16-byte frame commanding motor ``words (3,)`` (clamped to +-4095) and ``control``."""
    out = np.empty(FRAME_SIZE, dtype=np.uint8)
    _encode_command(int(words[0]), int(words[1]), int(words[2]), int(control), out)
    return out.tobytes()


def decode_reply(frame: bytes) -> Reply:
    """Decode one 16-byte reply; :class:`ShortReadError` / :class:`FrameError` if malformed."""
    if len(frame) < FRAME_SIZE:
        raise ShortReadError(
            f"Falcon reply: {len(frame)} of {FRAME_SIZE} bytes (short read; a partial "
            "frame must never be decoded)"
        )
    if len(frame) > FRAME_SIZE:
        raise FrameError(f"Falcon reply: {len(frame)} bytes, a frame is exactly {FRAME_SIZE}")
    buf = np.frombuffer(frame, dtype=np.uint8)
    bad = _check_frame(buf, 0)
    if bad:
        k = bad - 1
        what = (
            "must be '<' (0x3c)"
            if k == 0
            else "must be '>' (0x3e)"
            if k == 15
            else "must be 0x41..0xc0"
            if k == 13
            else "must be a nibble + 0x41 (0x41..0x50)"
        )
        raise FrameError(f"Falcon reply: byte {k} is {frame[k]:#04x}, {what}")
    out = np.empty(8, dtype=np.int64)
    _decode_words(buf, 0, out)
    status = int(out[3])
    return Reply((int(out[0]), int(out[1]), int(out[2])), status & BUTTONS_MASK, status & HOMED_ALL)


class ReplyParser:
    """Reply frames out of a byte stream (resynchronising; partial frames kept).

    :meth:`feed` returns the number of complete frames the bytes finished;
    :attr:`last` is the newest. ``frames``, ``discarded`` (bytes) and
    ``malformed`` count over the parser's life.
    """

    def __init__(self) -> None:
        self._buf = np.zeros(MAX_BUFFERED + 256, dtype=np.uint8)
        self._n = 0
        self._out = np.zeros(8, dtype=np.int64)
        self.encoders = np.zeros(3, dtype=np.int64)
        self.status = 0
        self.frames = 0
        self.discarded = 0
        self.malformed = 0

    @property
    def pending(self) -> int:
        """Bytes of a partial frame waiting for the rest."""
        return self._n

    @property
    def last(self) -> Reply:
        e = self.encoders
        return Reply(
            (int(e[0]), int(e[1]), int(e[2])), self.status & BUTTONS_MASK, self.status & HOMED_ALL
        )

    def reset(self) -> None:
        self._n = 0

    def feed(self, data: bytes) -> int:
        if not data:
            return 0
        k = len(data)
        if self._n + k > self._buf.shape[0]:
            # keep only the newest bytes: bounded memory whatever the device sends
            keep = max(0, min(self._n, self._buf.shape[0] - k))
            self.discarded += self._n - keep
            self._buf[:keep] = self._buf[self._n - keep : self._n]
            self._n = keep
            if k > self._buf.shape[0]:
                self.discarded += k - self._buf.shape[0]
                data = data[-self._buf.shape[0] :]
                k = len(data)
        self._buf[self._n : self._n + k] = np.frombuffer(data, dtype=np.uint8)
        n = self._n + k
        out = self._out
        _scan_replies(self._buf, n, out)
        found, consumed = int(out[4]), int(out[5])
        if found:
            self.encoders[:] = out[0:3]
            self.status = int(out[3])
            self.frames += found
        self.discarded += int(out[6])
        self.malformed += int(out[7])
        rest = n - consumed
        if rest:
            self._buf[:rest] = self._buf[consumed:n]
        self._n = rest
        return found


# -- the IO loop ------------------------------------------------------------------------------


class FalconIO:
    """Commands out, replies in, over a :class:`FalconTransport` (libnifalcon's runIOLoop).

    The haptic loop splits one exchange over its tick: :meth:`send` at the end
    of a tick, :meth:`poll` at the start of the next one (the reply had a
    period to arrive). :meth:`exchange` is the blocking form for tools.
    """

    def __init__(self, transport: FalconTransport) -> None:
        self.transport = transport
        self.parser = ReplyParser()
        self._frame = np.empty(FRAME_SIZE, dtype=np.uint8)
        self.sent = 0

    def send(self, w0: int, w1: int, w2: int, control: int) -> None:
        _encode_command(w0, w1, w2, control, self._frame)
        self.transport.write(self._frame.tobytes())
        self.sent += 1

    def poll(self, timeout_s: float = 0.0) -> int:
        """Read what has arrived (waiting at most ``timeout_s`` for a frame); new frames."""
        # waiting: ask for just the rest of a frame, so the read returns once it is complete
        size = FRAME_SIZE * 4 if timeout_s <= 0 else FRAME_SIZE - self.parser.pending
        data = self.transport.read(size, timeout_s)
        return self.parser.feed(data)

    def exchange(
        self, words: Sequence[int] = (0, 0, 0), control: int = 0, timeout_s: float = 0.1
    ) -> Reply:
        """Send one command and wait for its reply.

        Raises :class:`ShortReadError` if only part of a frame came back and
        :class:`DeviceTimeoutError` if nothing did.
        """
        self.send(int(words[0]), int(words[1]), int(words[2]), control)
        deadline = time.perf_counter() + timeout_s
        while True:
            if self.poll(max(0.0, deadline - time.perf_counter())):
                return self.parser.last
            if time.perf_counter() >= deadline:
                break
            time.sleep(2e-4)  # a transport that returns at once (the emulator): do not spin
        if self.parser.pending:
            raise ShortReadError(
                f"Falcon reply: {self.parser.pending} of {FRAME_SIZE} bytes within "
                f"{timeout_s * 1e3:.0f} ms (short read; check the USB cable)"
            )
        raise DeviceTimeoutError(
            f"the Falcon did not answer within {timeout_s * 1e3:.0f} ms (is its power supply "
            "plugged in? is the firmware loaded? run 'mmt falcon probe')"
        )


# -- modes and upload --------------------------------------------------------------------------


@dataclass(frozen=True)
class UploadConfig:
    """Retry policy of :func:`upload_firmware` (libnifalcon tries the handshake 100 times)."""

    attempts: int = 5
    handshake_tries: int = 10
    handshake_timeout_s: float = 0.1
    echo_timeout_s: float = 0.25
    backoff_s: float = 0.25  # before attempt k+1: backoff_s * 2**(k-1), at most backoff_max_s
    backoff_max_s: float = 2.0
    check_echo: bool = True

    def __post_init__(self) -> None:
        if self.attempts < 1 or self.handshake_tries < 1:
            raise DeviceConfigError("upload attempts and handshake_tries: must be >= 1")
        for name in ("handshake_timeout_s", "echo_timeout_s", "backoff_s", "backoff_max_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise DeviceConfigError(f"upload {name}: must be a number >= 0 s, got {v!r}")


def enter_normal_mode(t: FalconTransport, event_char: bool = True) -> None:
    """Latency 1 ms, 1.5 Mbaud, purge (and '>' as event character): the per-tick mode."""
    t.set_latency_timer(1)
    t.set_baudrate(BAUD_NORMAL)
    t.set_event_char(FRAME_END if event_char else None)
    t.purge()


def enter_firmware_mode(t: FalconTransport, cfg: UploadConfig = UploadConfig()) -> None:
    """Wake the DSP's boot loader (handshake at 9600 baud, then 142857 baud); FirmwareError."""
    t.set_event_char(None)
    t.purge()
    t.set_latency_timer(16)  # libnifalcon: "otherwise firmware checks tend to always fail"
    t.set_baudrate(BAUD_HANDSHAKE)
    t.set_rts(False)
    t.set_dtr(False)
    t.set_dtr(True)
    got = b""
    for _ in range(cfg.handshake_tries):
        t.write(HANDSHAKE_REQUEST)
        got = t.read(8, cfg.handshake_timeout_s)
        if got.lstrip(b"\x00") == HANDSHAKE_REPLY:
            break
    else:
        raise FirmwareError(
            f"no boot-loader handshake after {cfg.handshake_tries} tries (last reply "
            f"{got.hex() or 'nothing'}, expected {HANDSHAKE_REPLY.hex()})"
        )
    t.set_dtr(False)
    t.set_baudrate(BAUD_UPLOAD)
    t.write(UPLOAD_READY)
    got = t.read(1, cfg.echo_timeout_s)
    if got != UPLOAD_READY:
        raise FirmwareError(
            f"boot loader did not echo 'A' at {BAUD_UPLOAD} baud (got {got.hex() or 'nothing'})"
        )


def send_firmware(t: FalconTransport, blob: bytes, cfg: UploadConfig = UploadConfig()) -> None:
    """Stream ``blob`` in 62-byte chunks, comparing each echo; FirmwareError on a mismatch."""
    for start in range(0, len(blob), UPLOAD_CHUNK):
        chunk = blob[start : start + UPLOAD_CHUNK]
        t.write(chunk)
        echo = t.read(len(chunk), cfg.echo_timeout_s)
        if cfg.check_echo and echo != chunk:
            raise FirmwareError(
                f"firmware echo mismatch at byte {start}: sent {len(chunk)} bytes, "
                f"{len(echo)} came back{' different' if len(echo) == len(chunk) else ''}"
            )


def firmware_loaded(t: FalconTransport, tries: int = 20, timeout_s: float = 0.02) -> bool:
    """Whether the firmware runs: a null command gets a valid reply within ``tries``."""
    io = FalconIO(t)
    for _ in range(tries):
        try:
            io.exchange((0, 0, 0), 0, timeout_s)
            return True
        except (DeviceTimeoutError, FalconProtocolError):
            continue
    return False


def upload_firmware(
    t: FalconTransport,
    blob: bytes,
    cfg: UploadConfig = UploadConfig(),
    sleep: Callable[[float], None] = time.sleep,
    log: Callable[[str], None] | None = None,
    event_char: bool = True,
) -> int:
    """Upload ``blob`` with retries and backoff; returns the attempt that worked.

    Each attempt runs firmware mode, the echo-checked upload, normal mode and
    the loaded check. Raises :class:`FirmwareError` naming the last failure.
    """
    log = log or (lambda _msg: None)
    last = ""
    for attempt in range(1, cfg.attempts + 1):
        if attempt > 1:
            wait = min(cfg.backoff_max_s, cfg.backoff_s * 2 ** (attempt - 2))
            log(f"firmware upload attempt {attempt - 1} failed ({last}); retrying in {wait:g} s")
            sleep(wait)
        try:
            log(f"uploading Falcon firmware ({len(blob)} bytes), attempt {attempt}/{cfg.attempts}")
            enter_firmware_mode(t, cfg)
            send_firmware(t, blob, cfg)
            enter_normal_mode(t, event_char)
            if firmware_loaded(t):
                log("firmware running")
                return attempt
            last = "the firmware did not start (no reply to commands after the upload)"
        except FirmwareError as exc:
            last = str(exc)
            try:
                enter_normal_mode(t, event_char)
            except DeviceError:
                pass
    raise FirmwareError(
        f"firmware upload failed after {cfg.attempts} attempts; last: {last}. Unplug the "
        "Falcon's USB cable and power supply, plug both back in (USB directly into the "
        "computer, no hub) and try again; check that the file is a Falcon firmware"
    )


def read_firmware_file(path: str | os.PathLike[str] | None = None) -> bytes:
    """The firmware blob from ``path``, else from ``$MMT_FALCON_FIRMWARE``.

    Raises :class:`DeviceConfigError` naming the path and the limit.
    """
    source = "--firmware"
    if path is None:
        path = os.environ.get(FIRMWARE_ENV) or None
        source = FIRMWARE_ENV
    if path is None:
        raise DeviceConfigError(f"no Falcon firmware given: {FIRMWARE_HELP}")
    p = Path(path)
    try:
        size = p.stat().st_size
    except OSError as exc:
        raise DeviceConfigError(
            f"{source}: cannot read {p}: {exc.strerror or exc}; {FIRMWARE_HELP}"
        ) from None
    if not p.is_file():
        raise DeviceConfigError(f"{source}: {p} is not a file")
    if not FIRMWARE_MIN_BYTES <= size <= FIRMWARE_MAX_BYTES:
        raise DeviceConfigError(
            f"{source}: {p} has {size} bytes; a Falcon firmware has "
            f"{FIRMWARE_MIN_BYTES}-{FIRMWARE_MAX_BYTES} (Novint's are 7-9 KB)"
        )
    return p.read_bytes()
