"""An emulated Novint Falcon at the transport level: the real driver runs unchanged on it.

:class:`EmulatedFalcon` implements :class:`~operator_client.devices.falcon.comm.FalconTransport`
(baud rate, latency timer, DTR/RTS, purge, bytes in and out), so everything
above the transport - firmware upload, packet codec, kinematics, homing,
the :class:`~operator_client.devices.falcon.device.FalconDevice` - is the
code that drives a real Falcon.

What it simulates
-----------------
* **Boot loader**: after power-up the DSP has no firmware. DTR low -> high at
  9600 baud resets it into the boot loader, which answers ``0A 43 0D`` with
  ``0A 44 2C 0D``; DTR low and 142857 baud, then ``A`` is echoed and every
  following byte is echoed and stored. Switching to 1.5 Mbaud starts the
  firmware if the stored bytes equal the expected blob (``firmware``; any
  blob of 1-64 KB if None). Wrong baud rates garble: bytes are ignored.
* **Firmware**: each valid 16-byte command frame (malformed ones are ignored,
  like the real firmware's resync on '<') advances the mechanism by ``dt``
  (virtual time: one packet = one haptic tick, deterministic) and queues one
  16-byte reply: encoder counts, grip buttons, homed flags.
* **Mechanism** (numba, ``substeps`` semi-implicit Euler steps per packet,
  Jacobian and inertia evaluated once per packet):
  three motors with inertia ``motor_inertia`` (kg m^2 at the arm) and
  viscous + Coulomb friction, driven by ``tau = -word / 10000`` N*m (words
  saturate at +-4095, as Novint's driver does), through Stamper's closed-form
  IK, differentiated numerically (joint torques act on the end effector as
  ``J^-T tau``; inertia ``m_hand I + I_m J^-T J^-1``, ``J^-1 = d theta/d p``).
  The driver's analytic Jacobian and forward kinematics are never used here,
  so the driver's positions and forces are checked against an independent
  truth. An end stop (stiff spring) holds the end
  effector within ``end_stop_radius`` of the workspace centre.
* **Encoders**: ``round((theta - theta_ref) / 0.036435 deg)``, int16. Until an
  axis is homed ``theta_ref`` is its angle at power-up (counts are relative);
  while the command's homing bit is set, an arm that crosses its index angle
  (grip pulled out) is homed: its counts become ``(theta - 35 deg) / count``
  and its homed flag (0x10/0x20/0x40) is set.
* **The user's hand** holds the grip: a mass on a spring-damper (the arm's
  impedance, :class:`~operator_client.devices.sim.HandParams`) towards an
  intended path (device frame, m; any callable ``t -> (3,)``).
  :func:`homing_then` prepends the homing gesture (pull the grip out, push it
  back in) to a script.
* **Faults**: ``fail_handshakes=N`` ignores the first N handshakes;
  :meth:`drop_next` / ``drop_rate`` lose device -> host bytes (echoes,
  replies); :meth:`stop_answering` keeps accepting commands but never replies
  (power supply unplugged: the FTDI chip is bus powered); :meth:`unplug`
  makes every call raise :class:`~operator_client.devices.falcon.comm.FalconIOError`
  (USB cable pulled).

Not simulated: USB timing (replies are ready as soon as the command is
written), gravity on the grip, motor electrical dynamics, cable stretch.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import numba as nb
import numpy as np

from operator_client.devices.falcon import firmware as fw
from operator_client.devices.falcon import kinematics as kin
from operator_client.devices.falcon.comm import FalconIOError
from operator_client.devices.sim import HandParams, Trajectory

# state vector layout
_P, _V, _REF, _HOMED, _PREV = 0, 3, 6, 9, 12
_STATE = 15
# parameter vector layout
(
    _HAND_M,
    _HAND_K,
    _HAND_B,
    _INERTIA,
    _VISCOUS,
    _COULOMB,
    _COULOMB_V,
    _STOP_R,
    _STOP_K,
    _STOP_B,
    _DT,
    _SUBSTEPS,
    _INDEX,
) = range(13)
_PARAMS = _INDEX + 3


def dummy_firmware(size: int = 7914, seed: int = 0) -> bytes:
    """Random bytes standing in for Novint's blob (which mmt never ships)."""
    return np.random.default_rng(seed).integers(0, 256, size, dtype=np.uint8).tobytes()


def _near(baud: int, target: int) -> bool:
    return abs(baud - target) <= 0.03 * target  # the FT232R's tolerance


@nb.njit(cache=True, nogil=True)
def _decode_command(frame, out):  # pragma: no cover - compiled
    """Motor words and control nibble of a command frame into ``out (4,)``; False if malformed."""
    if frame[0] != 0x3C or frame[15] != 0x3E:
        return False
    for k in range(1, 15):
        if frame[k] < 0x41 or frame[k] > 0x50:
            return False
    for j in range(3):
        w = 0
        for k in range(4):
            w |= (frame[1 + 4 * j + k] - 0x41) << (4 * k)
        if w >= 0x8000:
            w -= 0x10000
        out[j] = w
    out[3] = frame[13] - 0x41
    return True


@nb.njit(cache=True, nogil=True)
def _numeric_angle_jacobian(p, m):  # pragma: no cover - compiled
    """``m (3, 3)`` = d theta / d p by central differences of the closed-form IK.

    The emulator's own Jacobian: it never uses the driver's analytic one, so a
    wrong analytic Jacobian shows up as wrong forces against the emulator.
    """
    h = 1e-7
    q = np.empty(3)
    plus = np.empty((3, 3))
    minus = np.empty((3, 3))
    for k in range(3):
        for c in range(3):
            q[c] = p[c]
        q[k] = p[k] + h
        kin._ik(q, plus)
        q[k] = p[k] - h
        kin._ik(q, minus)
        for i in range(3):
            m[i, k] = (plus[i, 0] - minus[i, 0]) / (2.0 * h)


@nb.njit(cache=True, nogil=True)
def _step(words, homing, state, params, target_dev, target_v_dev, reply, buttons):
    """Advance the mechanism by dt under the motor words; write the reply frame.

    ``target_dev`` / ``target_v_dev``: the hand's intended position (m) and
    velocity (m/s) in the device frame.
    """
    target = np.empty(3)
    target_v = np.empty(3)
    for c in range(3):  # device -> mechanism frame
        target[c] = kin.WORKSPACE_CENTRE[c]
        target_v[c] = 0.0
        for r in range(3):
            target[c] += kin.DEVICE_FROM_MECHANISM[r, c] * target_dev[r]
            target_v[c] += kin.DEVICE_FROM_MECHANISM[r, c] * target_v_dev[r]
    angles = np.empty((3, 3))
    m = np.empty((3, 3))
    lam = np.empty((3, 3))
    lam_inv = np.empty((3, 3))
    tau_m = np.empty(3)
    force = np.empty(3)
    rate = np.empty(3)
    for j in range(3):
        w = words[j]
        if w > 4095:
            w = 4095
        elif w < -4095:
            w = -4095
        tau_m[j] = -w / 10000.0
    dt = params[_DT]
    n = int(params[_SUBSTEPS])
    h = dt / n
    mh, kh, bh, inertia = params[_HAND_M], params[_HAND_K], params[_HAND_B], params[_INERTIA]
    # the Jacobian and the inertia are held over the packet (the grip moves < 1 mm per ms)
    pos = state[_P : _P + 3]
    if not kin._ik(pos, angles):
        for j in range(3):
            state[_V + j] = 0.0
        n = 0
    _numeric_angle_jacobian(pos, m)
    for a in range(3):  # inertia: m_hand I + I_m M^T M
        for b in range(3):
            s = m[0, a] * m[0, b] + m[1, a] * m[1, b] + m[2, a] * m[2, b]
            lam[a, b] = inertia * s + (mh if a == b else 0.0)
    kin._inv3(lam, lam_inv)
    for _ in range(n):
        # joint rates, friction, net joint torque
        for j in range(3):
            rate[j] = m[j, 0] * state[_V] + m[j, 1] * state[_V + 1] + m[j, 2] * state[_V + 2]
        for j in range(3):
            friction = params[_VISCOUS] * rate[j] + params[_COULOMB] * math.tanh(
                rate[j] / params[_COULOMB_V]
            )
            rate[j] = tau_m[j] - friction  # reuse: net torque
        # Cartesian force: J^-T tau + hand + end stop
        for c in range(3):
            force[c] = m[0, c] * rate[0] + m[1, c] * rate[1] + m[2, c] * rate[2]
            force[c] += kh * (target[c] - state[_P + c]) + bh * (target_v[c] - state[_V + c])
        d0 = state[_P] - kin.WORKSPACE_CENTRE[0]
        d1 = state[_P + 1] - kin.WORKSPACE_CENTRE[1]
        d2 = state[_P + 2] - kin.WORKSPACE_CENTRE[2]
        r = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
        if r > params[_STOP_R]:
            n0, n1, n2 = d0 / r, d1 / r, d2 / r
            vn = state[_V] * n0 + state[_V + 1] * n1 + state[_V + 2] * n2
            push = params[_STOP_K] * (r - params[_STOP_R]) + params[_STOP_B] * max(vn, 0.0)
            force[0] -= push * n0
            force[1] -= push * n1
            force[2] -= push * n2
        for c in range(3):
            acc = lam_inv[c, 0] * force[0] + lam_inv[c, 1] * force[1] + lam_inv[c, 2] * force[2]
            state[_V + c] += h * acc
        for c in range(3):
            state[_P + c] += h * state[_V + c]
    # encoders and homing
    pos = state[_P : _P + 3]
    ok = kin._ik(pos, angles)
    status = buttons & 0xF
    for j in range(3):
        theta = angles[j, 0] if ok else state[_PREV + j]
        if homing and state[_HOMED + j] == 0.0:
            index = params[_INDEX + j]
            prev = state[_PREV + j]
            if (prev < index) != (theta < index):
                state[_HOMED + j] = 1.0
        state[_PREV + j] = theta
        ref = kin.THETA_OFFSET if state[_HOMED + j] != 0.0 else state[_REF + j]
        count = int(round((theta - ref) / kin.RAD_PER_COUNT)) & 0xFFFF
        for k in range(4):
            reply[1 + 4 * j + k] = 0x41 + ((count >> (4 * k)) & 0xF)
        if state[_HOMED + j] != 0.0:
            status |= 0x10 << j
    reply[0] = 0x3C
    reply[13] = 0x41 + status
    reply[14] = 0x41
    reply[15] = 0x3E


class HomingThen:
    """The homing gesture (pull the grip out towards the user, push it back), then ``then``.

    Device-frame path, m. ``duration`` of the whole script is the gesture plus
    ``then.duration`` (if it has one).
    """

    def __init__(
        self,
        then: Callable[[float], np.ndarray] | None = None,
        start: Sequence[float] = (0.0, 0.0, 0.0),
        pull: float = 0.045,
    ) -> None:
        start = np.asarray(start, dtype=np.float64)
        out = start + np.array([0.0, -pull, 0.0])  # device -y: towards the user
        first = np.asarray(then(0.0), dtype=np.float64) if then is not None else start
        self.gesture = Trajectory(
            [(0.0, start), (0.2, start), (0.6, out), (0.7, out), (1.1, start), (1.4, first)],
            "homing",
        )
        self.then = then

    @property
    def homing_time(self) -> float:
        return self.gesture.duration

    @property
    def duration(self) -> float:
        return self.homing_time + float(getattr(self.then, "duration", 0.0))

    def __call__(self, t: float, out: np.ndarray | None = None) -> np.ndarray:
        if t < self.homing_time or self.then is None:
            return self.gesture(t, out)
        p = np.asarray(self.then(t - self.homing_time), dtype=np.float64)
        if out is None:
            return p.copy()
        out[:] = p
        return out


def homing_then(then: Callable[[float], np.ndarray] | None = None, **kw: float) -> HomingThen:
    """:class:`HomingThen` (the homing gesture, then ``then``)."""
    return HomingThen(then, **kw)


class EmulatedFalcon:
    """An emulated Falcon behind the transport interface (see module docstring).

    Parameters
    ----------
    dt : s of mechanism time per command packet (the haptic period)
    hand : intended grip path, device frame (callable t -> (3,) m); None: hold still
    hand_params : the hand's mass / arm stiffness / damping ratio
    firmware : the blob the boot loader accepts (None: any 1-64 KB blob)
    firmware_loaded : start with the firmware already running
    fail_handshakes : ignore this many boot-loader handshakes first
    drop_rate : probability of losing each device -> host byte (seeded by ``seed``)
    start : initial grip position, device frame (m)
    motor_inertia, viscous, coulomb : arm inertia (kg m^2), friction (N m s/rad, N m)
    end_stop_radius : m around the workspace centre
    substeps : integration steps per packet
    """

    def __init__(
        self,
        dt: float = 0.001,
        hand: Callable[[float], np.ndarray] | None = None,
        hand_params: HandParams | None = None,
        firmware: bytes | None = None,
        firmware_loaded: bool = False,
        fail_handshakes: int = 0,
        drop_rate: float = 0.0,
        seed: int = 0,
        start: Sequence[float] = (0.0, 0.0, 0.0),
        motor_inertia: float = 1.5e-4,
        viscous: float = 2e-4,
        coulomb: float = 2e-3,
        end_stop_radius: float = 0.05,
        substeps: int = 4,
    ) -> None:
        if not (math.isfinite(dt) and 0 < dt <= 0.1):
            raise ValueError(f"dt: must be in (0, 0.1] s, got {dt!r}")
        if not 0.0 <= drop_rate < 1.0:
            raise ValueError(f"drop_rate: must be in [0, 1), got {drop_rate!r}")
        self.dt = float(dt)
        self.hand = hand
        hp = hand_params or HandParams(tremor=0.0)
        self.expected_firmware = firmware
        self.fail_handshakes = int(fail_handshakes)
        self.drop_rate = float(drop_rate)
        self._rng = np.random.default_rng(seed)
        self._drop = 0
        # UART / boot-loader state
        self.baud = 9600
        self.latency_ms = 16
        self.dtr = False
        self.rts = False
        self.event_char: int | None = None
        self.boot = "running" if firmware_loaded else "off"
        self.received = bytearray()
        self._inbuf = bytearray()
        self._rx = bytearray()
        self.unplugged = False
        self.silent = False
        self.closed = False
        # counters, for tests and tools
        self.handshakes = 0
        self.handshakes_ignored = 0
        self.uploads_started = 0
        self.commands = 0
        self.replies = 0
        self.malformed_commands = 0
        self.last_words = np.zeros(3, dtype=np.int64)
        self.last_control = 0
        self.buttons = 0
        self.time = 0.0
        # mechanism
        self.params = np.zeros(_PARAMS)
        self.params[_HAND_M] = hp.mass
        self.params[_HAND_K] = hp.stiffness
        self.params[_HAND_B] = hp.damping
        self.params[_INERTIA] = motor_inertia
        self.params[_VISCOUS] = viscous
        self.params[_COULOMB] = coulomb
        self.params[_COULOMB_V] = 0.1
        self.params[_STOP_R] = end_stop_radius
        self.params[_STOP_K] = 5000.0
        self.params[_STOP_B] = 20.0
        self.params[_DT] = self.dt
        self.params[_SUBSTEPS] = max(1, int(substeps))
        # the homing index: the arm angle with the grip 35 mm out along the device axis
        index = kin.inverse_kinematics(kin.WORKSPACE_CENTRE + np.array([0.0, 0.0, 0.035]))
        self.params[_INDEX : _INDEX + 3] = index
        self.state = np.zeros(_STATE)
        p0 = kin.device_to_mechanism(np.asarray(start, dtype=np.float64))
        if hand is not None:
            p0 = kin.device_to_mechanism(np.asarray(hand(0.0), dtype=np.float64))
        self.state[_P : _P + 3] = p0
        theta0 = kin.inverse_kinematics(p0)
        if not np.all(np.isfinite(theta0)):
            raise ValueError(f"start: {start!r} is out of the Falcon's reach")
        self.state[_REF : _REF + 3] = theta0  # counts are 0 at power-up
        self.state[_PREV : _PREV + 3] = theta0
        self._cmd = np.zeros(4, dtype=np.int64)
        self._frame = np.zeros(16, dtype=np.uint8)
        self._reply = np.zeros(16, dtype=np.uint8)
        self._target = np.zeros(3)
        self._target_next = np.zeros(3)
        self._target_v = np.zeros(3)

    # -- what a test can look at -------------------------------------------------------
    @property
    def firmware_running(self) -> bool:
        return self.boot == "running"

    @property
    def position(self) -> np.ndarray:
        """True grip position, device frame (m)."""
        return kin.mechanism_to_device(self.state[_P : _P + 3])

    @property
    def position_mechanism(self) -> np.ndarray:
        return self.state[_P : _P + 3].copy()

    @property
    def homed(self) -> np.ndarray:
        return self.state[_HOMED : _HOMED + 3] != 0.0

    @property
    def led(self) -> int:
        """LED bits of the last command (LED_RED / LED_GREEN / LED_BLUE)."""
        return self.last_control & (fw.LED_RED | fw.LED_GREEN | fw.LED_BLUE)

    @property
    def homing_mode(self) -> bool:
        return bool(self.last_control & fw.HOMING)

    # -- faults ------------------------------------------------------------------------
    def unplug(self) -> None:
        """The USB cable is pulled: every transport call raises FalconIOError from now on."""
        self.unplugged = True

    def stop_answering(self) -> None:
        """The power supply is pulled: commands are still accepted, nothing is answered."""
        self.silent = True

    def drop_next(self, n: int) -> None:
        """Lose the next ``n`` device -> host bytes."""
        self._drop += int(n)

    # -- FalconTransport -----------------------------------------------------------------
    def _check(self) -> None:
        if self.unplugged:
            raise FalconIOError(
                "Falcon USB I/O failed: [Errno 19] No such device (emulated unplug; check the "
                "USB cable and the power supply; replug and run 'mmt falcon probe')"
            )

    def _emit(self, data: bytes) -> None:
        if self.silent:
            return
        if not self._drop and not self.drop_rate:
            self._rx += data
            return
        for byte in data:
            if self._drop:
                self._drop -= 1
                continue
            if self.drop_rate and self._rng.random() < self.drop_rate:
                continue
            self._rx.append(byte)

    def set_baudrate(self, baud: int) -> None:
        self._check()
        self.baud = int(baud)
        if self.boot == "receiving" and _near(self.baud, fw.BAUD_NORMAL):
            blob = bytes(self.received)
            if self.expected_firmware is not None:
                good = blob == self.expected_firmware
            else:
                good = fw.FIRMWARE_MIN_BYTES <= len(blob) <= fw.FIRMWARE_MAX_BYTES
            self.boot = "running" if good else "off"
            self.received = bytearray()
            self._inbuf = bytearray()

    def set_latency_timer(self, ms: int) -> None:
        self._check()
        if not 1 <= int(ms) <= 255:
            raise FalconIOError(f"latency timer: {ms} ms is outside 1-255")
        self.latency_ms = int(ms)

    def set_dtr(self, on: bool) -> None:
        self._check()
        on = bool(on)
        if on and not self.dtr and not self.rts and _near(self.baud, fw.BAUD_HANDSHAKE):
            # DTR low -> high with RTS low resets the DSP into its boot loader
            self.boot = "bootloader"
            self.received = bytearray()
            self._inbuf = bytearray()
        elif not on and self.dtr and self.boot == "handshook":
            self.boot = "upload"
        self.dtr = on

    def set_rts(self, on: bool) -> None:
        self._check()
        self.rts = bool(on)

    def set_event_char(self, char: int | None) -> None:
        self._check()
        self.event_char = char

    def purge(self) -> None:
        self._check()
        self._rx.clear()
        self._inbuf.clear()

    def write(self, data: bytes) -> None:
        self._check()
        if self.boot == "bootloader" and _near(self.baud, fw.BAUD_HANDSHAKE):
            self._inbuf += data
            if fw.HANDSHAKE_REQUEST in self._inbuf:
                self._inbuf.clear()
                self.handshakes += 1
                if self.handshakes_ignored < self.fail_handshakes:
                    self.handshakes_ignored += 1
                else:
                    self._emit(fw.HANDSHAKE_REPLY)
                    self.boot = "handshook"
        elif self.boot == "upload" and _near(self.baud, fw.BAUD_UPLOAD):
            if data[:1] == fw.UPLOAD_READY:
                self.boot = "receiving"
                self.uploads_started += 1
                self._emit(data[:1])
                data = data[1:]
            if self.boot == "receiving" and data:
                self.received += data
                self._emit(data)
        elif self.boot == "receiving" and _near(self.baud, fw.BAUD_UPLOAD):
            if len(self.received) + len(data) > fw.FIRMWARE_MAX_BYTES:
                self.boot = "off"  # a boot loader has only so much RAM
                return
            self.received += data
            self._emit(data)
        elif self.boot == "running" and _near(self.baud, fw.BAUD_NORMAL):
            if not self._inbuf and len(data) == 16:  # the per-tick case: one whole frame
                self._frame[:] = np.frombuffer(data, dtype=np.uint8)
                if _decode_command(self._frame, self._cmd):
                    self._packet()
                    return
            self._inbuf += data
            self._run_commands()
        # anything else: wrong baud rate or no firmware - the bytes are lost

    def _run_commands(self) -> None:
        buf = self._inbuf
        while True:
            start = buf.find(b"<")
            if start < 0:
                buf.clear()
                return
            if start:
                del buf[:start]
            if len(buf) < 16:
                return
            self._frame[:] = np.frombuffer(bytes(buf[:16]), dtype=np.uint8)
            if not _decode_command(self._frame, self._cmd):
                self.malformed_commands += 1
                del buf[:1]
                continue
            del buf[:16]
            self._packet()

    def _packet(self) -> None:
        self.commands += 1
        self.last_words[:] = self._cmd[0:3]
        self.last_control = int(self._cmd[3])
        if self.silent:
            return
        if self.hand is not None:
            if self.commands == 1:
                self._intended(self.time, self._target)
            self._intended(self.time + self.dt, self._target_next)
            np.subtract(self._target_next, self._target, out=self._target_v)
            self._target_v /= self.dt
            self._target[:] = self._target_next
        elif self.commands == 1:
            self._target[:] = self.position  # hold the grip where it is
        _step(
            self.last_words,
            self.homing_mode,
            self.state,
            self.params,
            self._target,
            self._target_v,
            self._reply,
            self.buttons,
        )
        self.time += self.dt
        self.replies += 1
        self._emit(self._reply.tobytes())

    def _intended(self, t: float, out: np.ndarray) -> None:
        if isinstance(self.hand, Trajectory | HomingThen):
            self.hand(t, out)
        else:
            out[:] = np.asarray(self.hand(t), dtype=np.float64)

    def read(self, size: int, timeout_s: float) -> bytes:
        self._check()
        # in-process: whatever will ever arrive for the bytes written so far is already here
        out = bytes(self._rx[:size])
        del self._rx[:size]
        return out

    def close(self) -> None:
        self.closed = True
