"""The Novint Falcon as the haptic loop's :class:`~operator_client.devices.base.HapticDevice`.

Layers (libnifalcon's): :mod:`.comm` (transport) -> :mod:`.firmware` (upload,
packets, IO) -> :mod:`.kinematics` -> this module (units, frames, homing,
safety of the device itself).

One exchange per tick, split over the tick: :meth:`FalconDevice.read` takes
the reply to the command that the previous tick's :meth:`FalconDevice.set_force`
sent (it had a whole period to arrive) and turns it into a position;
:meth:`FalconDevice.set_force` sends the next command. A tick whose reply is
not in yet returns the last sample with ``fresh=False``.

* **Position**: metres, device frame (workspace centre at the origin, x
  right, y away from the user, z up; :mod:`.kinematics` has the frames).
* **Buttons**: the grip's four buttons, bits 0-3 (libnifalcon's
  ``FalconGripFourButton``: plus, forward, centre, minus).
* **Force**: newtons, device frame, saturated to ``max_force`` = 8 N, mapped to
  motor words by ``-10000 J^T F`` with no word beyond +-4095.
* **Homing**: every command carries the homing bit; until the Falcon reports
  all three axes homed (pull the grip out, push it back in), every command
  carries zero motor words and the LEDs are red. Once homed the LEDs turn
  green and the coordinate frame is valid, but forces pass only after the
  commanded force has been below ``engage_force`` once, so a grip that comes
  out of homing inside a virtual object is not kicked.
* **Faults**: a transport failure (USB cable pulled) or ``max_missed_replies``
  ticks without a reply (power supply pulled) latch a fault: from that tick
  every command carries zero motor words (when the transport still takes
  them) and every :meth:`read` raises
  :class:`~operator_client.devices.base.DeviceTimeoutError` with what failed
  and how to fix it.
"""

from __future__ import annotations

import math
import os
import sys
import time
from collections.abc import Callable

import numpy as np

from operator_client.devices.base import (
    DeviceConfigError,
    DeviceError,
    DeviceState,
    DeviceTimeoutError,
    HapticDevice,
)
from operator_client.devices.falcon import firmware as fw
from operator_client.devices.falcon import kinematics as kin
from operator_client.devices.falcon.comm import FalconIOError, FalconTransport, FtdiTransport

HOMING_HELP = "pull the Falcon's grip all the way out towards you, then push it straight back in"


def _stderr(msg: str) -> None:
    print(f"falcon: {msg}", file=sys.stderr, flush=True)


class FalconDevice(HapticDevice):
    """A Novint Falcon (see module docstring).

    Parameters
    ----------
    transport : an open :class:`~.comm.FalconTransport` (e.g. the emulator);
        default: open a real Falcon through pyftdi at ``index`` / ``serial``
    firmware : the firmware blob (bytes) or a file path; None: ``$MMT_FALCON_FIRMWARE``.
        Needed only when the Falcon has no firmware running (after power-up)
    dt : s, the haptic period (for the sample clock only)
    max_missed_replies : consecutive ticks without a reply before the fault latches
    engage_force : N, see "Homing" above
    upload : retry policy of the firmware upload
    event_char : use '>' as the FTDI event character (see :mod:`.firmware`)
    log : where status lines go (default stderr)
    sleep : used between upload attempts (tests pass a recorder)
    """

    name = "falcon"
    max_force = 8.0
    workspace_radius = kin.WORKSPACE_RADIUS

    def __init__(
        self,
        transport: FalconTransport | None = None,
        firmware: bytes | str | os.PathLike[str] | None = None,
        dt: float = 0.001,
        index: int = 0,
        serial: str | None = None,
        max_missed_replies: int = 10,
        engage_force: float = 0.2,
        upload: fw.UploadConfig | None = None,
        event_char: bool = True,
        log: Callable[[str], None] | None = _stderr,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        if not (math.isfinite(dt) and 0 < dt <= 0.1):
            raise DeviceConfigError(f"dt: must be in (0, 0.1] s, got {dt!r}")
        if max_missed_replies < 1:
            raise DeviceConfigError(f"max_missed_replies: must be >= 1, got {max_missed_replies}")
        if not (math.isfinite(engage_force) and engage_force >= 0):
            raise DeviceConfigError(f"engage_force: must be >= 0 N, got {engage_force!r}")
        self.transport = transport
        self._firmware = firmware
        self.dt = float(dt)
        self.index = int(index)
        self.serial = serial
        self.max_missed_replies = int(max_missed_replies)
        self.engage_force = float(engage_force)
        self.upload = upload or fw.UploadConfig()
        self.event_char = bool(event_char)
        self.log = log or (lambda _msg: None)
        self.sleep = sleep
        self.io: fw.FalconIO | None = None
        self.upload_attempts = 0  # 0: the firmware was already running
        # per-tick state
        self._p = kin.WORKSPACE_CENTRE.copy()  # FK warm start, mechanism frame
        self._jac = kin.jacobian(self._p)
        self._position = np.zeros(3)
        self._words = np.zeros(3, dtype=np.int64)
        self._force = np.zeros(3)
        self.buttons = 0
        self.homed_flags = 0
        self.engaged = False
        self.fault: str | None = None
        self.missed = 0
        self.replies = 0
        self.fk_failures = 0
        self.force_scale = 1.0  # last scaling applied to keep words within +-4095
        self.sample_time = 0.0

    # -- state --------------------------------------------------------------------------
    @property
    def homed(self) -> bool:
        return self.homed_flags == fw.HOMED_ALL

    @property
    def control(self) -> int:
        """The control nibble sent each tick: homing bit + red (not homed) or green."""
        return fw.HOMING | (fw.LED_GREEN if self.homed else fw.LED_RED)

    @property
    def motor_words(self) -> np.ndarray:
        """The motor words of the last command (copy)."""
        return self._words.copy()

    # -- life cycle ------------------------------------------------------------------------
    def _firmware_blob(self) -> bytes:
        if isinstance(self._firmware, bytes | bytearray):
            return bytes(self._firmware)
        return fw.read_firmware_file(self._firmware)

    def open(self) -> None:
        """Connect, upload the firmware if it is not running, start the IO loop."""
        if self.io is not None:
            return
        if self.transport is None:
            self.transport = FtdiTransport(self.index, self.serial)
        t = self.transport
        fw.enter_normal_mode(t, self.event_char)
        if not fw.firmware_loaded(t):
            blob = self._firmware_blob()
            self.upload_attempts = fw.upload_firmware(
                t, blob, self.upload, self.sleep, self.log, self.event_char
            )
        t.purge()
        self._warm_up()
        self.io = fw.FalconIO(t)
        self.log(f"connected; to home it, {HOMING_HELP} (LEDs turn from red to green)")
        self._send()

    def _warm_up(self) -> None:
        """Load every per-tick kernel now: the first force after homing must not wait ~20 ms
        for numba to load a cached kernel inside a tick."""
        p = kin.WORKSPACE_CENTRE.copy()
        jac = np.empty((3, 3))
        out = np.empty(3)
        kin._encoders_to_device(np.zeros(3, dtype=np.int64), p, jac, out, 1e-12, 50)
        kin._device_force_to_words(jac, np.zeros(3), self.max_force, np.zeros(3, dtype=np.int64))
        fw.ReplyParser().feed(b"<AAAAAAAAAAAAAA>")

    def close(self) -> None:
        """Zero force (a few times: the firmware may not zero the motors on its own), disconnect."""
        if self.io is not None and self.transport is not None:
            self._words[:] = 0
            for _ in range(3):
                try:
                    self.io.send(0, 0, 0, 0)
                    self.io.poll(0.0)
                except DeviceError:
                    break
            self.transport.close()
        self.io = None

    # -- the tick ---------------------------------------------------------------------------
    def _latch(self, reason: str) -> DeviceTimeoutError:
        if self.fault is None:
            self.fault = reason
            self._words[:] = 0
            self.log(reason)
        return DeviceTimeoutError(self.fault)

    def read(self) -> DeviceState:
        if self.io is None:
            self.open()
        if self.fault is not None:
            raise DeviceTimeoutError(self.fault)
        io = self.io
        try:
            new = io.poll(0.0)
        except FalconIOError as exc:
            raise self._latch(f"{exc}; forces are off") from None
        if not new:
            self.missed += 1
            if self.missed >= self.max_missed_replies:
                raise self._latch(
                    f"the Falcon stopped answering: no reply for {self.missed} ticks (is its "
                    "power supply plugged in? USB cable? replug both and run 'mmt falcon probe'); "
                    "forces are off"
                )
            return DeviceState(self._position.copy(), None, self.buttons, self.sample_time, False)
        self.missed = 0
        self.replies += 1
        parser = io.parser
        status = parser.status
        homed_before = self.homed
        self.buttons = status & fw.BUTTONS_MASK
        self.homed_flags = status & fw.HOMED_ALL
        if self.homed != homed_before:
            # homing re-references the encoders: the old estimate is meaningless
            self._p[:] = kin.WORKSPACE_CENTRE
            self.engaged = False
            self.log("homed: LEDs green, forces on" if self.homed else "lost homing: forces off")
        it = kin._encoders_to_device(parser.encoders, self._p, self._jac, self._position, 1e-12, 50)
        if it < 0:
            self.fk_failures += 1
        self.sample_time = time.perf_counter()
        return DeviceState(self._position.copy(), None, self.buttons, self.sample_time, True)

    def set_force(self, force: np.ndarray) -> None:
        f = self._force
        f[0], f[1], f[2] = float(force[0]), float(force[1]), float(force[2])
        if not (math.isfinite(f[0]) and math.isfinite(f[1]) and math.isfinite(f[2])):
            raise ValueError("set_force: non-finite force reached the device")
        if self.io is None:
            self.open()
        if self.fault is not None:
            self._words[:] = 0
        elif not self.homed:
            self._words[:] = 0  # no force before homing: the frame is not valid yet
        else:
            if not self.engaged:
                self.engaged = math.sqrt(f[0] * f[0] + f[1] * f[1] + f[2] * f[2]) < (
                    self.engage_force
                )
            if self.engaged:
                self.force_scale = kin._device_force_to_words(
                    self._jac, f, self.max_force, self._words
                )
            else:
                self._words[:] = 0
        self._send()

    def _send(self) -> None:
        w = self._words
        try:
            self.io.send(int(w[0]), int(w[1]), int(w[2]), self.control)
        except FalconIOError as exc:
            raise self._latch(f"{exc}; forces are off") from None

    # -- blocking helpers for tools ----------------------------------------------------------
    def tick(self, force: np.ndarray | None = None) -> DeviceState:
        """One read + set_force (zero force by default)."""
        state = self.read()
        self.set_force(np.zeros(3) if force is None else force)
        return state

    def wait_homed(
        self,
        timeout_s: float = 60.0,
        period_s: float = 0.001,
        on_tick: Callable[[FalconDevice], None] | None = None,
    ) -> bool:
        """Run the IO loop (zero force) until all three axes are homed; False on timeout."""
        deadline = time.perf_counter() + timeout_s
        while time.perf_counter() < deadline:
            self.tick()
            if on_tick is not None:
                on_tick(self)
            if self.homed:
                return True
            if period_s > 0:
                time.sleep(period_s)
        return False
