"""The last stage before a device: clamp, slew limit, NaN guard, watchdog, e-stop.

Order applied by :meth:`SafetyFilter.filter` every tick (each stage is also a
plain function or a small class of its own):

1. **NaN guard** - a non-finite force is replaced by the last finite one and
   trips the watchdog, so NaN/inf never reach a device.
2. **Engage gate** - after start (or an e-stop reset) forces are passed only
   once the commanded force has stayed below ``engage_force`` for
   ``engage_ticks`` ticks (CHAI3D's ``setWaitForSmallForce``): a device that
   starts inside an object is not kicked.
3. **Watchdog** - for a *stalled* loop, model or device, not for one late tick
   on a shared machine: ``late_ticks`` consecutive ticks later than
   ``late_bound``, one tick later than ``stall_time``, a missing mesh or a
   device that stops answering ramps the force gain to zero over
   ``ramp_time``; once the conditions are clear the gain is *held* (it does not
   keep dropping) for ``recover_time``, then ramps back over ``ramp_time``. A
   single late tick (2.5 ms on a loaded VM) therefore costs no force at all.
4. **Clamp** the magnitude to the device maximum (direction kept).
5. **Slew limit** the *rise* per tick to ``slew_rate * dt``: the output stays
   within ``slew_rate * dt`` of the segment from zero to the last output, so a
   release towards zero (lift-off, e-stop) is immediate while an increase or a
   change of direction is limited (:func:`slew_limit`).
6. **E-stop / dead-man** - a latched stop forces zero immediately until reset.

All in SI (N, s); no clock is read here, time comes in as ``dt``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numba as nb
import numpy as np

Vec = tuple[float, float, float]
ZERO: Vec = (0.0, 0.0, 0.0)

# flag bits reported per tick
FLAG_NAN = 1
FLAG_CLAMPED = 2
FLAG_SLEWED = 4
FLAG_WATCHDOG = 8
FLAG_ESTOP = 16
FLAG_NOT_ENGAGED = 32
FLAG_PASSIVITY = 64  # set by the loop: the passivity controller changed the force this tick


@dataclass(frozen=True)
class SafetyConfig:
    """Limits of the safety stage (defaults: Novint Falcon, CHAI3D's figures)."""

    max_force: float = 8.0  # N, the Falcon's maximum
    slew_rate: float = 2000.0  # N/s: 2 N per 1 ms tick
    late_bound: float = 0.002  # s: a tick later than this counts as late
    late_ticks: int = 10  # consecutive late ticks that trip the watchdog (a stall)
    stall_time: float = 0.02  # s: one tick later than this (and late_bound) trips it at once
    ramp_time: float = 0.05  # s: force gain 1 -> 0 (and back) over this
    recover_time: float = 0.1  # s: conditions clear this long before ramping back
    device_timeout: float = 0.01  # s: no fresh device sample for this long trips
    engage_force: float = 0.2  # N
    engage_ticks: int = 3

    def __post_init__(self) -> None:
        for name in (
            "max_force",
            "slew_rate",
            "late_bound",
            "stall_time",
            "ramp_time",
            "device_timeout",
        ):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name}: must be a finite number > 0, got {v!r}")
        if not (math.isfinite(self.recover_time) and self.recover_time >= 0):
            raise ValueError(f"recover_time: must be >= 0, got {self.recover_time!r}")
        if self.engage_ticks < 0:
            raise ValueError("engage_ticks: must be >= 0")
        if self.late_ticks < 1:
            raise ValueError(f"late_ticks: must be >= 1, got {self.late_ticks!r}")


def is_finite(f: Vec) -> bool:
    return math.isfinite(f[0]) and math.isfinite(f[1]) and math.isfinite(f[2])


@nb.njit(cache=True, nogil=True)
def magnitude(f: Vec) -> float:
    return math.sqrt(f[0] * f[0] + f[1] * f[1] + f[2] * f[2])


# clamp_magnitude and slew_limit are compiled (float 3-tuples in and out) so that the stage
# path (SafetyFilter.filter) and the nominal tick's kernel (_clamp_and_slew, inside the
# haptic loop's nominal_force_tick) run the one implementation


@nb.njit(cache=True, nogil=True)
def clamp_magnitude(f: Vec, limit: float) -> tuple[Vec, bool]:
    """``f`` scaled down to ``|f| <= limit`` (direction kept); and whether it was."""
    m = magnitude(f)
    if m <= limit:
        return f, False
    s = limit / m
    return (f[0] * s, f[1] * s, f[2] * s), True


@nb.njit(cache=True, nogil=True)
def slew_limit(previous: Vec, target: Vec, max_step: float) -> tuple[Vec, bool]:
    """``target`` limited to within ``max_step`` (N) of the segment ``[0, previous]``.

    The point of that capsule nearest to ``target``: releasing towards zero (any
    ``s * previous``, 0 <= s <= 1) is never delayed, a rise or a change of
    direction moves at most ``max_step`` beyond it. Returns (force, limited).
    """
    pp = previous[0] * previous[0] + previous[1] * previous[1] + previous[2] * previous[2]
    s = 0.0
    if pp > 0.0:
        s = (target[0] * previous[0] + target[1] * previous[1] + target[2] * previous[2]) / pp
        s = min(1.0, max(0.0, s))
    c = (previous[0] * s, previous[1] * s, previous[2] * s)
    d = (target[0] - c[0], target[1] - c[1], target[2] - c[2])
    m = magnitude(d)
    if m <= max_step:
        return target, False
    k = max_step / m
    return (c[0] + d[0] * k, c[1] + d[1] * k, c[2] + d[2] * k), True


@nb.njit(cache=True, nogil=True)
def _clamp_and_slew(force, previous, last_finite, max_force, max_step, out):  # pragma: no cover
    """The clamp and slew stages of a nominal tick (no fault, engaged, no e-stop) on arrays:
    :func:`clamp_magnitude` then :func:`slew_limit` against ``previous``, into ``out`` and
    ``previous``; ``last_finite`` = ``force``. Returns the FLAG_CLAMPED | FLAG_SLEWED
    bits, or -1 (nothing written) when ``force`` is not finite."""
    f0, f1, f2 = force[0], force[1], force[2]
    if not (math.isfinite(f0) and math.isfinite(f1) and math.isfinite(f2)):
        return -1
    last_finite[0], last_finite[1], last_finite[2] = f0, f1, f2
    f, clamped = clamp_magnitude((f0, f1, f2), max_force)
    f, slewed = slew_limit((previous[0], previous[1], previous[2]), f, max_step)
    out[0], out[1], out[2] = f[0], f[1], f[2]
    previous[0], previous[1], previous[2] = f[0], f[1], f[2]
    return (FLAG_CLAMPED if clamped else 0) | (FLAG_SLEWED if slewed else 0)


class Watchdog:
    """Force gain in [0, 1] that ramps down while any fault is present.

    ``update(dt, faults)`` with ``faults`` a tuple of reason strings (empty:
    all fine) returns the gain for this tick.
    """

    def __init__(self, ramp_time: float, recover_time: float) -> None:
        self.ramp_time = ramp_time
        self.recover_time = recover_time
        self.gain = 1.0
        self.clear_for = math.inf
        self.trips = 0
        self.reasons: tuple[str, ...] = ()

    def update(self, dt: float, faults: tuple[str, ...]) -> float:
        step = dt / self.ramp_time
        if faults:
            if not self.reasons:
                self.trips += 1
            self.reasons = faults
            self.clear_for = 0.0
            self.gain = max(0.0, self.gain - step)
        else:
            self.reasons = ()
            self.clear_for += dt
            if self.clear_for >= self.recover_time:
                self.gain = min(1.0, self.gain + step)
            # else: hold - a cleared fault must not keep taking force away
        return self.gain


class EStop:
    """Latching emergency stop / dead-man.

    Any assertion (button, command, released dead-man) latches; only
    :meth:`reset` clears it, and only while no input is asserted.
    """

    def __init__(self) -> None:
        self.latched = False
        self.reason = ""
        self._asserted = False

    def update(self, asserted: bool, reason: str = "e-stop input") -> bool:
        self._asserted = asserted
        if asserted and not self.latched:
            self.latched = True
            self.reason = reason
        return self.latched

    def trip(self, reason: str) -> None:
        self.latched = True
        self.reason = reason

    def reset(self) -> bool:
        """Clear the latch; refused (False) while the input is still asserted."""
        if self._asserted:
            return False
        self.latched = False
        self.reason = ""
        return True


@dataclass
class SafetyCounters:
    nan: int = 0
    clamped: int = 0
    slewed: int = 0
    estop_ticks: int = 0
    watchdog_ticks: int = 0
    reasons: dict[str, int] = field(default_factory=dict)


class SafetyFilter:
    """All stages in order (see module docstring); one call per tick."""

    def __init__(self, config: SafetyConfig | None = None) -> None:
        self.config = config or SafetyConfig()
        self.watchdog = Watchdog(self.config.ramp_time, self.config.recover_time)
        self.estop = EStop()
        self.counters = SafetyCounters()
        self._output = np.zeros(3)  # the last output (slew reference), as an array
        self._last = np.zeros(3)  # the last finite input
        self._small_ticks = 0
        self.engaged = self.config.engage_ticks == 0
        self.flags = 0
        self.late_run = 0  # consecutive late ticks so far

    @property
    def output(self) -> Vec:
        """The force sent last tick (N)."""
        o = self._output
        return (float(o[0]), float(o[1]), float(o[2]))

    @output.setter
    def output(self, f: Vec) -> None:
        self._output[0], self._output[1], self._output[2] = f[0], f[1], f[2]

    @property
    def _last_finite(self) -> Vec:
        o = self._last
        return (float(o[0]), float(o[1]), float(o[2]))

    @_last_finite.setter
    def _last_finite(self, f: Vec) -> None:
        self._last[0], self._last[1], self._last[2] = f[0], f[1], f[2]

    def nominal(self, lateness: float, mesh_ok: bool, device_ok: bool, estop_input: bool) -> bool:
        """Whether this tick's stages reduce to clamp and slew (:func:`_clamp_and_slew`):
        engaged, no fault, no e-stop, the watchdog at full gain and clear."""
        wd = self.watchdog
        return (
            self.engaged
            and mesh_ok
            and device_ok
            and not estop_input
            and lateness <= self.config.late_bound
            and wd.gain == 1.0
            and not wd.reasons
            and not self.estop.latched
        )

    def finish_into(
        self,
        flags: int,
        force: np.ndarray,
        dt: float,
        lateness: float,
        mesh_ok: bool,
        device_ok: bool,
        estop_input: bool,
        out: np.ndarray,
    ) -> None:
        """The rest of a tick whose clamp and slew :func:`_clamp_and_slew` (or a kernel
        that ends with it) returned ``flags`` for ``force (3,)``: its counters, the
        watchdog's clear time and the flags; ``flags < 0`` (a non-finite ``force``, nothing
        written) or a tick that was not :meth:`nominal` goes through :meth:`filter`, into
        ``out (3,)``. The one place of this bookkeeping, for :meth:`filter_into` and for
        the haptic loop's compiled nominal tick."""
        if flags >= 0:
            self.late_run = 0
            self.watchdog.clear_for += dt
            self.estop._asserted = False
            if flags:
                if flags & FLAG_CLAMPED:
                    self.counters.clamped += 1
                if flags & FLAG_SLEWED:
                    self.counters.slewed += 1
            self.flags = flags
            return
        out[0], out[1], out[2] = self.filter(
            (force[0], force[1], force[2]), dt, lateness, mesh_ok, device_ok, estop_input
        )

    def filter_into(
        self,
        force: np.ndarray,
        dt: float,
        lateness: float,
        mesh_ok: bool,
        device_ok: bool,
        estop_input: bool,
        out: np.ndarray,
    ) -> None:
        """:meth:`filter` of a ``(3,)`` array into ``out (3,)``, the same numbers. A
        nominal tick (engaged, no fault, no e-stop, watchdog at full gain) is one compiled
        call (:func:`_clamp_and_slew`); any other goes through :meth:`filter`."""
        flags = -1
        if self.nominal(lateness, mesh_ok, device_ok, estop_input):
            cfg = self.config
            flags = _clamp_and_slew(
                force, self._output, self._last, cfg.max_force, cfg.slew_rate * max(dt, 0.0), out
            )
        self.finish_into(flags, force, dt, lateness, mesh_ok, device_ok, estop_input, out)

    def reset_estop(self) -> bool:
        ok = self.estop.reset()
        if ok:
            self.engaged = self.config.engage_ticks == 0
            self._small_ticks = 0
        return ok

    def filter(
        self,
        force: Vec,
        dt: float,
        lateness: float = 0.0,
        mesh_ok: bool = True,
        device_ok: bool = True,
        estop_input: bool = False,
    ) -> Vec:
        """The force to send this tick (N), always finite and within the limits."""
        cfg = self.config
        flags = 0
        faults: list[str] = []
        f = (float(force[0]), float(force[1]), float(force[2]))
        if not is_finite(f):
            flags |= FLAG_NAN
            self.counters.nan += 1
            faults.append("non-finite force")
            f = self._last_finite
        else:
            self._last_finite = f
        self.late_run = self.late_run + 1 if lateness > cfg.late_bound else 0
        if self.late_run >= cfg.late_ticks or lateness > max(cfg.stall_time, cfg.late_bound):
            faults.append("loop stalled")
        if not mesh_ok:
            faults.append("mesh missing")
        if not device_ok:
            faults.append("device not answering")
        for r in faults:
            self.counters.reasons[r] = self.counters.reasons.get(r, 0) + 1
        gain = self.watchdog.update(dt, tuple(faults))
        if gain < 1.0:
            flags |= FLAG_WATCHDOG
            self.counters.watchdog_ticks += 1
        if not self.engaged:
            if magnitude(f) < cfg.engage_force:
                self._small_ticks += 1
                self.engaged = self._small_ticks >= cfg.engage_ticks
            else:
                self._small_ticks = 0
        if not self.engaged:
            flags |= FLAG_NOT_ENGAGED
            f = ZERO
        f = (f[0] * gain, f[1] * gain, f[2] * gain)
        f, clamped = clamp_magnitude(f, cfg.max_force)
        if clamped:
            flags |= FLAG_CLAMPED
            self.counters.clamped += 1
        f, slewed = slew_limit(self.output, f, cfg.slew_rate * max(dt, 0.0))
        if slewed:
            flags |= FLAG_SLEWED
            self.counters.slewed += 1
        if self.estop.update(estop_input):
            flags |= FLAG_ESTOP
            self.counters.estop_ticks += 1
            f = ZERO
        if not is_finite(f):  # cannot happen after the guard; never let it through anyway
            f = ZERO
        self.output = f
        self.flags = flags
        return f
