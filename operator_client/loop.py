"""The haptic loop and its process: 1 kHz (up to 4 kHz) on absolute deadlines.

Pacing: sleep until ``spin`` (150 us) before the deadline, then spin.
``time.sleep`` wakes late by the kernel's timer slack (50 us by default for
SCHED_OTHER, see ``prctl(2)``) plus the wake-up latency, so a sleep straight
to the deadline is late by tens of microseconds on every tick; the short
spin absorbs that. Deadlines are ``start + k * period``, so nothing drifts
(relative sleeps accumulate every tick's overshoot), and after an overrun
the loop skips to the next future deadline (the skipped ticks are counted
as missed) instead of bursting.

Each tick, in this fixed order: read the device, render (proxy + model
updates), the passivity observer/controller at the device port
(:mod:`operator_client.passivity`, on by default: velocity from the device's
positions, a variable damper whenever the port has given out more energy than
it took in), pass the safety stage, command the force, record lateness and
compute time. Commands from the client (mesh swaps, poses, e-stop, stop) are
handled *after* the force is out, in the tick's slack.

The process (:func:`haptic_main`) runs nothing else: networking,
tessellation and logging live in other processes; meshes arrive through
shared memory (:mod:`operator_client.shm`). It disables the garbage
collector in the loop and, best effort, pins itself to a CPU, asks for
SCHED_FIFO, locks its current memory (``mlockall(MCL_CURRENT)`` only: with
MCL_FUTURE, mapping a 200 MB mesh would fault in and lock every page inside
a tick) and lowers its timer slack; whatever is not permitted is reported
and skipped.
"""

from __future__ import annotations

import ctypes
import gc
import math
import os
import signal
import sys
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numba as nb
import numpy as np

from operator_client.blend import BlendConfig, ModelUpdater, render_quiet
from operator_client.collision import TABLE_WIDTH, _address_as_pointer
from operator_client.devices import DeviceConfig, device_config
from operator_client.devices.base import DeviceError, HapticDevice
from operator_client.passivity import (
    MAX_DAMPING,
    S_ALPHA,
    S_DISSIPATED,
    S_LAST_FORCE,
    S_VELOCITY,
    PassivityController,
    device_port_step,
)
from operator_client.proxy import (
    IO_ACTIVE,
    IO_PROXY,
    IO_TESTS,
    ProxyRenderer,
)
from operator_client.records import (
    MESSAGE_DTYPE,
    STATE_DTYPE,
    Command,
    Done,
    Event,
    done_message,
    message,
    message_text,
    read_material,
    read_pose,
)

# re-exported: the state record's names used to live here
from operator_client.records import STATE_FIELDS as STATE_FIELDS
from operator_client.records import STATE_WIDTH as STATE_WIDTH
from operator_client.records import S as S
from operator_client.safety import (
    FLAG_PASSIVITY,
    SafetyConfig,
    SafetyFilter,
    _clamp_and_slew,
)
from operator_client.shm import SharedArrays, SPSCRing, attach_geometry
from operator_client.world import (
    FRAME_WIDTH,
    Material,
    ObjectGeometry,
    Pose,
    World,
    WorldObject,
)

MAX_RATE_HZ = 4000.0

# Older names of the message kinds (operator_client.records.Command / Event).
CMD_STOP = Command.STOP
CMD_ESTOP = Command.ESTOP
CMD_RESET_ESTOP = Command.RESET_ESTOP
CMD_SET_POSE = Command.SET_POSE
CMD_SET_MATERIAL = Command.SET_MATERIAL
CMD_SET_GEOMETRY = Command.SET_GEOMETRY
EV_READY = Event.READY
EV_RELEASED = Event.RELEASED
EV_STATUS = Event.STATUS
EV_ERROR = Event.ERROR
EV_DONE = Event.DONE


@dataclass(frozen=True)
class LoopConfig:
    rate_hz: float = 1000.0
    spin_s: float = 150e-6
    duration_s: float | None = None
    realtime: bool = True
    rt_priority: int = 80
    cpu: int | None = None  # default: the last CPU
    estop_button: int | None = None  # device button (bit) that latches the e-stop
    deadman_button: int | None = None  # device button that must be held
    max_commands_per_tick: int = 4
    passivity: bool = True  # passivity controller at the device port (observed either way)
    passivity_max_damping: float = MAX_DAMPING  # N s/m, cap of its damper
    # in the spin before each deadline, run the tick's kernels once on scratch state, so the
    # tick itself finds its code and mesh data in the caches (HapticLoop.warm)
    warm: bool = True

    def __post_init__(self) -> None:
        if not (math.isfinite(self.rate_hz) and 0 < self.rate_hz <= MAX_RATE_HZ):
            raise ValueError(f"rate_hz: must be in (0, {MAX_RATE_HZ:g}] Hz, got {self.rate_hz!r}")
        if not (0 <= self.spin_s < 1.0 / self.rate_hz):
            raise ValueError("spin_s: must be >= 0 and shorter than the period")
        if self.duration_s is not None and not (self.duration_s > 0):
            raise ValueError("duration_s: must be > 0")
        if not (math.isfinite(self.passivity_max_damping) and self.passivity_max_damping > 0):
            raise ValueError(
                f"passivity_max_damping: must be > 0 N s/m, got {self.passivity_max_damping!r}"
            )

    @property
    def period_ns(self) -> int:
        return int(round(1e9 / self.rate_hz))


# the state record's columns as constants (compiled into fill_state_row)
_R_TICK = S["tick"]
_R_TIME_S = S["time_s"]
_R_LATENESS_US = S["lateness_us"]
_R_COMPUTE_US = S["compute_us"]
_R_X = S["x"]
_R_Y = S["y"]
_R_Z = S["z"]
_R_FX = S["fx"]
_R_FY = S["fy"]
_R_FZ = S["fz"]
_R_PROXY_X = S["proxy_x"]
_R_PROXY_Y = S["proxy_y"]
_R_PROXY_Z = S["proxy_z"]
_R_FLAGS = S["flags"]
_R_CONTACTS = S["contacts"]
_R_TESTS = S["tests"]
_R_OFFSET_N = S["offset_n"]
_R_MISSED = S["missed"]
_R_DISSIPATED_J = S["dissipated_j"]


@nb.njit(cache=True, nogil=True)
def fill_state_row(
    row, ticks, time_s, lateness_us, compute_us, position, force, io, flags, offset, missed, port
):  # pragma: no cover - compiled
    """Write one tick's :data:`STATE_DTYPE` record as its ``(STATE_WIDTH,)`` floats ``row``
    (``io``: the renderer's, ``offset``: the blend's (3,), ``port``: the passivity state)."""
    row[_R_TICK] = ticks
    row[_R_TIME_S] = time_s
    row[_R_LATENESS_US] = lateness_us
    row[_R_COMPUTE_US] = compute_us
    row[_R_X], row[_R_Y], row[_R_Z] = position[0], position[1], position[2]
    row[_R_FX], row[_R_FY], row[_R_FZ] = force[0], force[1], force[2]
    row[_R_PROXY_X] = io[IO_PROXY]
    row[_R_PROXY_Y] = io[IO_PROXY + 1]
    row[_R_PROXY_Z] = io[IO_PROXY + 2]
    row[_R_FLAGS] = flags | (FLAG_PASSIVITY if port[S_ALPHA] > 0.0 else 0)
    row[_R_CONTACTS] = io[IO_ACTIVE]
    row[_R_TESTS] = io[IO_TESTS]
    row[_R_OFFSET_N] = math.sqrt(
        offset[0] * offset[0] + offset[1] * offset[1] + offset[2] * offset[2]
    )
    row[_R_MISSED] = missed
    row[_R_DISSIPATED_J] = port[S_DISSIPATED]


#: HapticLoop.warm runs only when more than this is left before the deadline (it takes
#: ~10-40 us; the spin is 150 us)
WARM_MARGIN_NS = 60_000


#: The nominal kernel's arguments, packed (:meth:`HapticLoop._kernel_arguments`): one int64
#: array of the addresses of the arrays it reads and writes and their lengths, so that a
#: tick's call passes 4 arguments, not 25 (numba types and unboxes every argument of every
#: call: ~1.3 us of the 25-argument call back to back, 3-4 us in a paced tick whose caches
#: other processes emptied). Float arrays, then int64 arrays (k rows each), then the sizes.
(
    _A_IO,
    _A_FRAMES,
    _A_RPARAMS,
    _A_GCACHE,
    _A_BLEND_OUT,
    _A_CONTACT_NORMAL,
    _A_CONTACT_PROXY,
    _A_PORT,
    _A_PORT_OUT,
    _A_SAFETY_OUT,
    _A_SAFETY_LAST,
    _A_FORCE,
    _A_SCALARS,
    _A_TABLE,
    _A_MASK,
    _A_GTABLE,
    _A_OBJECTS,
    _A_WIDTH,
) = range(18)
#: the float arrays among them (then the int64 ones up to _A_OBJECTS); after _A_WIDTH,
#: each array's number of elements (for HapticLoop.warm's copies)
_A_FLOAT_ARRAYS = _A_SCALARS + 1
#: the scalars' columns (one float64 array): dt, the passivity controller's damping cap,
#: velocity filter, enabled and bound flags, the safety's max force and max step per tick
_K_DT, _K_MAX_DAMPING, _K_TAU, _K_ENABLED, _K_BOUND, _K_MAX_FORCE, _K_MAX_STEP = range(7)
_K_WIDTH = 7


@nb.njit(cache=True, nogil=True)
def _floats(a, i):  # pragma: no cover - compiled
    """Packed argument ``i`` of ``a``: a float64 array of ``a[_A_WIDTH + i]`` elements."""
    return nb.carray(_address_as_pointer(a[i]), (a[_A_WIDTH + i],), np.float64)


@nb.njit(cache=True, nogil=True)
def nominal_force_tick(a, position, velocity, use_velocity):  # pragma: no cover - compiled
    """A nominal tick of :class:`HapticLoop` from the accepted device ``position (3,)`` m
    to the force for the device, in one call, for any device; ``a`` is the loop's packed
    arguments (``_A_*`` above: the renderer's, blend's, passivity's and safety's arrays).
    The model updater's quiet tick (:func:`operator_client.blend.render_quiet`: the
    renderer and the blend's bookkeeping), the passivity controller at the device port
    (:func:`device_port_step`), clamp and slew (:func:`safety._clamp_and_slew`) into the
    loop's ``force (3,)`` N, and the port's record of the force the device gets: the same
    kernels in the same order as the stages, so the same bits. Returns the safety flags,
    or -1 when the force for the safety stage is not finite (nothing written after the
    passivity stage: :meth:`SafetyFilter.finish_into` takes over)."""
    k = a[_A_OBJECTS]
    io = _floats(a, _A_IO)
    frames = nb.carray(_address_as_pointer(a[_A_FRAMES]), (k, FRAME_WIDTH), np.float64)
    rparams = _floats(a, _A_RPARAMS)
    gcache = _floats(a, _A_GCACHE)
    blend_out = _floats(a, _A_BLEND_OUT)
    contact_normal = _floats(a, _A_CONTACT_NORMAL)
    contact_proxy = _floats(a, _A_CONTACT_PROXY)
    port = _floats(a, _A_PORT)
    port_out = _floats(a, _A_PORT_OUT)
    safety_out = _floats(a, _A_SAFETY_OUT)
    safety_last = _floats(a, _A_SAFETY_LAST)
    force = _floats(a, _A_FORCE)
    scalars = _floats(a, _A_SCALARS)
    table = nb.carray(_address_as_pointer(a[_A_TABLE]), (k, TABLE_WIDTH), np.int64)
    mask = nb.carray(_address_as_pointer(a[_A_MASK]), (k,), np.int64)
    gtable = nb.carray(_address_as_pointer(a[_A_GTABLE]), (k, TABLE_WIDTH), np.int64)
    dt = scalars[_K_DT]
    render_quiet(
        position,
        velocity,
        use_velocity,
        dt,
        io,
        table,
        frames,
        rparams,
        mask,
        gcache,
        gtable,
        blend_out,
        contact_normal,
        contact_proxy,
    )
    device_port_step(
        port,
        blend_out,
        position,
        dt,
        scalars[_K_MAX_DAMPING],
        scalars[_K_TAU],
        scalars[_K_ENABLED] != 0.0,
        scalars[_K_BOUND] != 0.0,
        port_out,
    )
    flags = _clamp_and_slew(
        port_out, safety_out, safety_last, scalars[_K_MAX_FORCE], scalars[_K_MAX_STEP], force
    )
    if flags >= 0:  # the force the device gets (the observer's held force next tick)
        for j in range(3):
            port[S_LAST_FORCE + j] = force[j]
    return flags


@nb.njit(cache=True, nogil=True)
def warm_nominal_tick(a, scratch, position, goal, velocity, use_velocity):  # pragma: no cover
    """:func:`nominal_force_tick` on ``scratch``: the packed arguments ``a`` with every
    array the kernel writes replaced by a scratch copy, refreshed from ``a``'s first (one
    call for :meth:`HapticLoop.warm`), at the *predicted* next position: ``position`` plus
    one tick of the passivity port's filtered velocity (``position`` itself where that is
    not finite), into ``goal (3,)``. The next tick's proxy then moves where this one's
    did, through the same mesh nodes and triangles (at ``position`` itself the proxy has
    already arrived and the warm touches almost none: paced demo tick p99 43 -> 37 us,
    medians of 6 paired runs)."""
    for i in range(_A_FLOAT_ARRAYS):
        if scratch[i] != a[i]:
            src = _floats(a, i)
            dst = _floats(scratch, i)
            for j in range(src.shape[0]):
                dst[j] = src[j]
    for i in range(_A_FLOAT_ARRAYS, _A_OBJECTS):
        if scratch[i] != a[i]:
            n = scratch[_A_WIDTH + i]
            src_i = nb.carray(_address_as_pointer(a[i]), (n,), np.int64)
            dst_i = nb.carray(_address_as_pointer(scratch[i]), (n,), np.int64)
            for j in range(n):
                dst_i[j] = src_i[j]
    port = _floats(a, _A_PORT)
    dt = _floats(a, _A_SCALARS)[_K_DT]
    for j in range(3):
        g = position[j] + port[S_VELOCITY + j] * dt
        goal[j] = g if math.isfinite(g) else position[j]
    return nominal_force_tick(scratch, goal, velocity, use_velocity)


class Pacer:
    """Absolute-deadline pacing: ``sleep`` until ``spin_ns`` before, then spin.

    ``clock`` (ns) and ``sleep`` (s) are injectable, so tests run it in virtual time.
    """

    def __init__(
        self,
        period_ns: int,
        spin_ns: int = 150_000,
        clock: Callable[[], int] = time.perf_counter_ns,
        sleep: Callable[[float], None] = time.sleep,
        spin: bool = True,
    ) -> None:
        self.period_ns = int(period_ns)
        self.spin_ns = int(spin_ns) if spin else 0
        self.clock = clock
        self.sleep = sleep
        self.next_deadline = 0
        self.missed = 0

    def start(self) -> None:
        self.next_deadline = self.clock() + self.period_ns

    def wait(self, before_spin: Callable[[], object] | None = None, margin_ns: int = 0) -> int:
        """Block until the next deadline; returns the lateness in ns (>= 0 unless early).

        ``before_spin()`` runs after the sleep when more than ``margin_ns`` are left
        before the deadline (work for the slack: it never makes the tick late by design,
        only if it runs longer than ``margin_ns``)."""
        deadline = self.next_deadline
        remaining = deadline - self.clock() - self.spin_ns
        if remaining > 0:
            self.sleep(remaining * 1e-9)
        if before_spin is not None and deadline - self.clock() > margin_ns:
            before_spin()
        if self.spin_ns:
            while self.clock() < deadline:
                pass
        return self.clock() - deadline

    def advance(self) -> int:
        """Set the next deadline; after an overrun skip to the next future one.

        Returns the number of deadlines skipped (missed) by this tick.
        """
        self.next_deadline += self.period_ns
        now = self.clock()
        if now < self.next_deadline:
            return 0
        skipped = (now - self.next_deadline) // self.period_ns + 1
        self.next_deadline += skipped * self.period_ns
        self.missed += int(skipped)
        return int(skipped)


def configure_realtime(priority: int = 80, cpu: int | None = None) -> dict[str, str]:
    """Best-effort real-time setup of the calling process; returns what worked."""
    status: dict[str, str] = {}
    try:
        # the last online CPU, even if the parent already moved itself off it
        target = (os.cpu_count() or 1) - 1 if cpu is None else cpu
        os.sched_setaffinity(0, {target})
        status["affinity"] = f"cpu {target}"
    except (AttributeError, OSError, ValueError) as exc:
        status["affinity"] = f"not set ({exc})"
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        status["scheduler"] = f"SCHED_FIFO {priority}"
    except (AttributeError, OSError) as exc:
        status["scheduler"] = f"SCHED_OTHER ({exc.__class__.__name__}: {exc})"
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.mlockall(1) == 0:  # MCL_CURRENT
            status["mlockall"] = "MCL_CURRENT"
        else:
            status["mlockall"] = f"failed (errno {ctypes.get_errno()})"
        if libc.prctl(29, 1, 0, 0, 0) == 0:  # PR_SET_TIMERSLACK, 1 ns
            status["timerslack"] = "1 ns"
    except (OSError, AttributeError) as exc:
        status["mlockall"] = f"not available ({exc})"
    return status


class HapticLoop:
    """Device -> renderer -> safety -> device, once per tick.

    :meth:`tick` is one tick and reads no clock itself (lateness and compute
    time are measured by :meth:`run`), so tests can drive it in virtual time.
    """

    def __init__(
        self,
        device: HapticDevice,
        updater: ModelUpdater,
        safety: SafetyFilter,
        config: LoopConfig,
        record: Callable[[np.ndarray], Any] | None = None,
    ) -> None:
        self.device = device
        self.updater = updater
        self.safety = safety
        self.config = config
        self.record = record
        self.dt = 1.0 / config.rate_hz
        self.ticks = 0
        self.position = np.zeros(3)
        self.velocity: np.ndarray | None = None
        self._last_fresh = 0.0
        self._time = 0.0
        self.row = np.zeros((), STATE_DTYPE)
        self.force = np.zeros(3)
        self.estop_requested = False
        self.device_errors = 0
        self.last_device_error = ""
        self.passivity = PassivityController(
            3, config.passivity_max_damping, enabled=config.passivity
        )
        # the per-tick path allocates nothing: a device with read_position (no velocity,
        # no buttons) reads into one of two buffers; a finite sample becomes the position
        self._watch_buttons = config.estop_button is not None or config.deadman_button is not None
        # (read_position reports no buttons: with buttons watched, read() is the read)
        read_position = getattr(device, "read_position", None)
        self._read_position = None if self._watch_buttons else read_position
        self._sample = np.zeros(3)
        self._row_floats = self.row.reshape(1).view(np.float64)
        # a nominal tick from the accepted position to the force is one compiled call
        # (nominal_force_tick) for any device; False: every tick goes stage by stage
        self.fuse = True
        self.nominal_ticks = 0  # ticks that took nominal_force_tick
        self._kernel, self._scratch, self._scratch_arrays = self._kernel_arguments()
        self._warm_device = getattr(device, "warm_read", None)
        self._warm_goal = np.zeros(3)
        # (per-tick lookups, kept here: each is allocated once and never replaced)
        self._no_velocity = updater.renderer._no_velocity
        self._port_out = self.passivity._out
        self._device_timeout = safety.config.device_timeout

    def warm(self) -> None:
        """Bring the next tick's code and data into the caches, changing nothing.

        Between ticks the core runs other processes (the loop sleeps ~85 % of the
        period), which evict the tick's kernels and the mesh around the proxy from the
        L1/L2 caches: measured here, the same demo-scene tick took 14 us back to back
        and 45 us paced at 1 kHz. So in the spin before the deadline the tick's kernel
        (:func:`nominal_force_tick`) runs once on *scratch copies* of every array it
        writes (renderer, blend, passivity and safety state; :func:`warm_nominal_tick`),
        at the position the next tick is predicted to read; the world tables and meshes
        are only read; a device
        with ``warm_read()`` (the sim hand) does the same for its read, and the tick's
        checks run once (they only read). Nothing the loop outputs depends on it
        (tests/test_loop_fused.py: rows equal with and without)."""
        u = self.updater
        no_velocity = u.renderer._no_velocity
        warm_nominal_tick(
            self._kernel, self._scratch, self.position, self._warm_goal, no_velocity, False
        )
        if self._warm_device is not None:
            self._warm_device()
        # the tick's own checks, which only read (their objects and code into the caches:
        # paced demo tick p99 -2..-10 us, max -30..-130 us in 4 paired runs)
        ok = u.world.complete and u.quiet and self._time >= self._last_fresh
        self.safety.nominal(0.0, ok, True, self.estop_requested)

    def preload(self) -> None:
        """Compile or load from the cache every kernel a tick may call (the nominal tick,
        the stages' own, the state row), changing no state: before the clock starts, so
        that no tick pays for it (a kernel loaded in a tick stalls it for tens of ms)."""
        self.warm()
        r = self.updater.renderer
        # the nominal tick's own entry from Python (warm_nominal_tick calls it compiled),
        # on the scratch copies the warm left
        nominal_force_tick(self._scratch, self.position, r._no_velocity, False)
        # the stage path's own compiled calls (an engage, late or updating tick), on
        # scratch copies
        u = self.updater
        w = self.updater.world
        render_quiet(
            self.position,
            r._no_velocity,
            False,
            self.dt,
            r.io.copy(),
            w.table,
            w.frames,
            r.params,
            r.mask.copy(),
            r.gather_cache.copy(),
            r.gather_table.copy(),
            u.output.copy(),
            u._contact_normal.copy(),
            u._contact_proxy.copy(),
        )
        f = np.zeros(3)
        _clamp_and_slew(f, f.copy(), f.copy(), 1.0, 1.0, f.copy())
        # the safety stage's own path (the first ticks, not engaged yet, take it): its
        # compiled magnitude/clamp/slew are called from Python on float 3-tuples, a
        # signature of their own (loading it in the first tick made that tick 10-20 ms)
        SafetyFilter(self.safety.config).filter_into(f, self.dt, 0.0, True, True, False, f.copy())
        scratch = PassivityController(3)
        scratch.step_into(f, f, self.dt)
        self.fill_row(0.0, 0.0, 0)  # (the row is rewritten by every tick)

    def _kernel_arguments(self) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
        """The packed arguments of :func:`nominal_force_tick` for this loop (the per-tick
        position and velocity are passed beside them), the same for :meth:`warm` with
        every array the kernel writes replaced by a scratch copy, and those copies by
        name. Every array is allocated once by its owner (renderer, world, updater,
        passivity, safety) and written in place; the loop keeps each one alive too
        (``_kept``), so that no address in them can dangle."""
        r = self.updater.renderer
        w = self.updater.world
        u = self.updater
        p = self.passivity
        cfg = self.safety.config
        scalars = np.zeros(_K_WIDTH)
        scalars[_K_DT] = self.dt
        scalars[_K_MAX_DAMPING] = p.max_damping
        scalars[_K_TAU] = p.velocity_tau
        scalars[_K_ENABLED] = 1.0 if p.enabled else 0.0
        scalars[_K_BOUND] = 1.0 if p.bound_to_force else 0.0
        scalars[_K_MAX_FORCE] = cfg.max_force
        scalars[_K_MAX_STEP] = cfg.slew_rate * self.dt
        written = True  # (the kernel writes these: HapticLoop.warm gives it copies)
        arrays = {
            _A_IO: ("renderer.io", r.io, written),
            _A_FRAMES: ("world.frames", w.frames, False),
            _A_RPARAMS: ("renderer.params", r.params, False),
            _A_GCACHE: ("renderer.gather_cache", r.gather_cache, written),
            _A_BLEND_OUT: ("updater.output", u.output, written),
            _A_CONTACT_NORMAL: ("updater._contact_normal", u._contact_normal, written),
            _A_CONTACT_PROXY: ("updater._contact_proxy", u._contact_proxy, written),
            _A_PORT: ("passivity.state", p.state, written),
            _A_PORT_OUT: ("passivity._out", p._out, written),
            _A_SAFETY_OUT: ("safety._output", self.safety._output, written),
            _A_SAFETY_LAST: ("safety._last", self.safety._last, written),
            _A_FORCE: ("loop.force", self.force, written),
            _A_SCALARS: ("scalars", scalars, False),
            _A_TABLE: ("world.table", w.table, False),
            _A_MASK: ("renderer.mask", r.mask, written),
            _A_GTABLE: ("renderer.gather_table", r.gather_table, written),
        }
        k = w.table.shape[0]
        shapes = {_A_FRAMES: (k, FRAME_WIDTH), _A_TABLE: (k, TABLE_WIDTH), _A_MASK: (k,)}
        shapes[_A_GTABLE] = shapes[_A_TABLE]
        shapes.update({i: (3,) for i in (_A_BLEND_OUT, _A_PORT_OUT, _A_SAFETY_OUT, _A_FORCE)})
        shapes.update({i: (3,) for i in (_A_CONTACT_NORMAL, _A_CONTACT_PROXY, _A_SAFETY_LAST)})
        packed = np.zeros(_A_WIDTH + _A_OBJECTS, np.int64)
        scratch = np.zeros_like(packed)
        self._kept = []
        copies = {}
        for i, (name, array, is_written) in arrays.items():
            dtype = np.float64 if i < _A_FLOAT_ARRAYS else np.int64
            expected = shapes.get(i, array.shape[:1])
            if (
                array.dtype != dtype
                or not array.flags.c_contiguous
                or array.shape != expected
                or array.ndim != len(expected)
            ):  # (the kernel reads them by address: a wrong layout would be misread)
                layout = "C-contiguous" if array.flags.c_contiguous else "not C-contiguous"
                raise ValueError(
                    f"{name}: the haptic loop's kernel needs a C-contiguous "
                    f"{np.dtype(dtype).name} array of shape {expected}, got a {layout} "
                    f"{array.dtype} {array.shape}"
                )
            copy = np.empty_like(array) if is_written else array
            self._kept.append(array)
            copies[name] = copy
            packed[i] = array.ctypes.data
            scratch[i] = copy.ctypes.data
            packed[_A_WIDTH + i] = scratch[_A_WIDTH + i] = array.size
        packed[_A_OBJECTS] = scratch[_A_OBJECTS] = k
        return packed, scratch, copies

    def _read_device(self) -> tuple[bool, bool]:
        """Read the device; returns (device ok, e-stop input from its buttons)."""
        try:
            if self._read_position is not None:
                fresh = self._read_position(self._sample)
                return self._accept_sample(self._sample, fresh, 0, None), False
            state = self.device.read()
            ok = self._accept_sample(state.position, state.fresh, state.buttons, state.velocity)
            return ok, self._watch_buttons and self._buttons_estop(state.buttons)
        except DeviceError as exc:
            self.device_errors += 1
            self.last_device_error = str(exc)
            return False, False

    def _accept_sample(
        self, sample: np.ndarray, fresh: bool, buttons: int, velocity: np.ndarray | None
    ) -> bool:
        """Take a device sample: a finite one becomes the position (the loop's own read
        buffer is swapped in, not copied); returns whether it was finite."""
        ok = math.isfinite(sample[0]) and math.isfinite(sample[1]) and math.isfinite(sample[2])
        if ok:
            if sample is self._sample:
                self._sample = self.position
            self.position = sample
            self.velocity = velocity
        if fresh:
            self._last_fresh = self._time
        return ok

    def _buttons_estop(self, buttons: int) -> bool:
        cfg = self.config
        pressed = cfg.estop_button is not None and bool(buttons >> cfg.estop_button & 1)
        released = cfg.deadman_button is not None and not (buttons >> cfg.deadman_button & 1)
        return pressed or released

    def tick(self, lateness_s: float = 0.0) -> np.ndarray:
        """One tick; returns the force sent to the device (N), an array reused every tick.

        The device read is the device's (``read_position(out)`` where it has one, else
        ``read()``); a nominal tick (a finite sample not older than the device timeout,
        nothing pending in the model updater, no e-stop, no watchdog event) then goes from
        the accepted position to the force in one compiled call
        (:func:`nominal_force_tick`: the same stage kernels in the same order, the same
        numbers), any other stage by stage; the bookkeeping after it and the device write
        are the same for both."""
        self._time += self.dt
        device_ok, estop_buttons = self._read_device()
        estop_input = self.estop_requested or estop_buttons
        if self._time - self._last_fresh > self._device_timeout:
            device_ok = False
        updater = self.updater
        mesh_ok = updater.world.complete
        position = self.position
        force = self.force
        sf = self.safety
        if self.fuse and updater.quiet and sf.nominal(lateness_s, mesh_ok, device_ok, estop_input):
            velocity = self.velocity
            use = velocity is not None
            flags = nominal_force_tick(
                self._kernel, position, velocity if use else self._no_velocity, use
            )
            self.nominal_ticks += 1
            sf.finish_into(
                flags,
                self._port_out,
                self.dt,
                lateness_s,
                mesh_ok,
                device_ok,
                estop_input,
                force,
            )
            if flags < 0:  # (else the kernel recorded it)
                self.passivity.state[S_LAST_FORCE : S_LAST_FORCE + 3] = force
        else:
            raw = updater.step_checked(position, self.dt, self.velocity)
            raw = self.passivity.step_into(raw, position, self.dt)
            sf.filter_into(raw, self.dt, lateness_s, mesh_ok, device_ok, estop_input, force)
            self.passivity.state[S_LAST_FORCE : S_LAST_FORCE + 3] = force  # what the device got
        self.estop_requested = False  # latched inside the safety stage
        try:
            self.device.set_force(force)
        except DeviceError as exc:
            self.device_errors += 1
            self.last_device_error = str(exc)
        self.ticks += 1
        return force

    def fill_row(self, lateness_us: float, compute_us: float, missed: int) -> np.ndarray:
        """This tick's state record (0-d :data:`STATE_DTYPE`, reused every tick)."""
        fill_state_row(
            self._row_floats,
            self.ticks,
            self._time,
            lateness_us,
            compute_us,
            self.position,
            self.force,
            self.updater.renderer.io,
            self.safety.flags,
            self.updater.offset,
            missed,
            self.passivity.state,
        )
        return self.row

    def run(
        self,
        pacer: Pacer,
        max_ticks: int | None = None,
        housekeeping: Callable[[], bool] | None = None,
    ) -> int:
        """Tick on ``pacer`` until ``max_ticks`` or ``housekeeping()`` returns False."""
        clock = pacer.clock
        pacer.start()
        warm = self.warm if self.config.warm and pacer.spin_ns > WARM_MARGIN_NS else None
        while max_ticks is None or self.ticks < max_ticks:
            lateness = pacer.wait(warm, WARM_MARGIN_NS)
            wake = clock()
            self.tick(lateness * 1e-9)
            compute = clock() - wake
            pacer.advance()
            if self.record is not None:
                self.record(self.fill_row(lateness * 1e-3, compute * 1e-3, pacer.missed))
            if housekeeping is not None and not housekeeping():
                break
        return self.ticks


# -- the haptic process ------------------------------------------------------------


@dataclass
class ObjectSpec:
    """What the haptic process needs of one object (picklable)."""

    name: str
    pose: Pose  # object -> device frame, m
    material: Material
    segment: str | None  # shared-memory name of its geometry (None: no mesh yet)


@dataclass
class HapticProcessConfig:
    """Everything the haptic process is started with (pickled into it by ``spawn``)."""

    objects: list[ObjectSpec]
    radius: float  # proxy radius, m
    device: DeviceConfig  # or a plain mapping, see operator_client.devices.device_config
    command_ring: str
    state_ring: str
    event_ring: str
    loop: LoopConfig = field(default_factory=LoopConfig)
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    blend: BlendConfig = field(default_factory=BlendConfig)

    def __post_init__(self) -> None:
        self.device = device_config(self.device)


def _emit(ring: SPSCRing, kind: Event, text: str = "", obj: int = -1) -> None:
    ring.push(message(kind, obj, text))


def haptic_main(config: HapticProcessConfig) -> int:
    """Entry point of the haptic process (``multiprocessing`` target)."""
    # a terminal's Ctrl-C goes to the whole process group: the loop must not die mid-tick
    # (force left on the device, a traceback); its parent stops it with Command.STOP and,
    # failing that, terminates it (HapticSession.close)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    events = SPSCRing.attach(config.event_ring, MESSAGE_DTYPE)
    commands = SPSCRing.attach(config.command_ring, MESSAGE_DTYPE)
    states = SPSCRing.attach(config.state_ring, STATE_DTYPE)
    handles: dict[int, SharedArrays] = {}  # id(geometry) -> its segment
    device = None
    try:
        objects = []
        for spec in config.objects:
            geometry = None
            if spec.segment:
                geometry, handle = attach_geometry(spec.segment)
                handles[id(geometry)] = handle
            objects.append(WorldObject(spec.name, spec.pose, spec.material, geometry))
        world = World(objects)
        renderer = ProxyRenderer(world, config.radius)

        def release(k: int, geometry: ObjectGeometry) -> None:
            handle = handles.pop(id(geometry), None)
            if handle is not None:
                name = handle.name
                geometry.arrays = {}
                handle.close()
                _emit(events, Event.RELEASED, name, obj=k)

        updater = ModelUpdater(renderer, config.blend, on_release=release)
        safety = SafetyFilter(config.safety)
        device = config.device.build(1.0 / config.loop.rate_hz)
        device.open()
        loop = HapticLoop(device, updater, safety, config.loop, record=states.push)
        # compile/load every kernel before the clock starts
        start = device.read().position
        renderer.reset(start)
        renderer.step(start, loop.dt)
        renderer.clearances()
        renderer.reset(start)
        loop.preload()
        status = (
            configure_realtime(config.loop.rt_priority, config.loop.cpu)
            if (config.loop.realtime)
            else {"realtime": "off"}
        )
        _emit(events, Event.READY, "; ".join(f"{k}: {v}" for k, v in status.items()))
        parent = os.getppid()
        max_ticks = (
            int(round(config.loop.duration_s * config.loop.rate_hz))
            if config.loop.duration_s is not None
            else None
        )
        stop = False

        def housekeeping() -> bool:
            nonlocal stop
            for _ in range(config.loop.max_commands_per_tick):
                cmd = commands.pop()
                if cmd is None:
                    break
                kind, k = int(cmd["kind"]), int(cmd["object"])
                if kind == Command.STOP:
                    stop = True
                elif kind == Command.ESTOP:
                    loop.estop_requested = True
                elif kind == Command.RESET_ESTOP:
                    ok = safety.reset_estop()
                    _emit(events, Event.STATUS, "e-stop reset" if ok else "e-stop reset refused")
                elif not 0 <= k < len(world):
                    _emit(events, Event.ERROR, f"command {kind}: no object {k}", obj=k)
                elif kind == Command.SET_POSE:
                    updater.request_pose(k, read_pose(cmd))
                elif kind == Command.SET_MATERIAL:
                    try:
                        updater.request_material(k, read_material(cmd))
                    except ValueError as exc:
                        _emit(events, Event.ERROR, f"material of object {k}: {exc}", obj=k)
                elif kind == Command.SET_GEOMETRY:
                    name = message_text(cmd)
                    if not name:
                        updater.request_geometry(k, None)
                        continue
                    try:
                        geometry, handle = attach_geometry(name)
                    except (OSError, ValueError) as exc:
                        _emit(events, Event.ERROR, f"mesh {name}: {exc}", obj=k)
                        continue
                    handles[id(geometry)] = handle
                    updater.request_geometry(k, geometry)
            if loop.ticks % 1000 == 0 and os.getppid() != parent:
                stop = True  # the client died: do not run on alone
            return not stop

        gc.collect()
        gc.freeze()
        gc.disable()
        pacer = Pacer(config.loop.period_ns, int(config.loop.spin_s * 1e9))
        try:
            loop.run(pacer, max_ticks, housekeeping)
        finally:
            gc.enable()
        device.set_force(np.zeros(3))
        events.push(done_message(Done(loop.ticks, pacer.missed, states.dropped)))
        return 0
    except Exception as exc:  # report, never hang the client
        text = f"{exc.__class__.__name__}: {exc}"
        _emit(events, Event.ERROR, text)
        traceback.print_exc(file=sys.stderr)
        return 1
    finally:
        if device is not None:
            try:
                device.set_force(np.zeros(3))
                device.close()
            except Exception:  # noqa: BLE001 - shutting down anyway
                pass
        for handle in handles.values():
            handle.close()
        commands.close()
        states.close()
        events.close()
