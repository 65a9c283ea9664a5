"""A simulated haptic device: a virtual hand on a virtual handle, in virtual time.

The hand is a point mass held by a spring-damper (the arm's impedance) to an
*intended* position that follows a scripted trajectory; the rendered force
pushes back on it, so contact behaves like a person pressing on a real
device (the hand gives way a little, then holds). A small tremor (three
sinusoids at 8-12 Hz with random phases) makes runs with different seeds
differ; the same seed gives bit-identical runs.

Each :meth:`SimDevice.read` advances the simulation by exactly ``dt`` using
the last force from :meth:`SimDevice.set_force`: the device's clock is
virtual, whatever the wall clock does.

Like a real device, a sample carries an **encoder-quantised position and no
velocity**: each coordinate is rounded to a multiple of ``resolution``
(default :data:`FALCON_RESOLUTION`, 38 um, one Falcon encoder count at the
workspace centre; ``resolution=0`` gives exact positions), and
``DeviceState.velocity`` is None, so anything that needs a velocity (wall
damping, the passivity controller) estimates it from positions, as it must
with a Falcon. The true hand state stays in ``SimDevice.position`` /
``SimDevice.velocity``.

Scripts (all in metres, device frame): :func:`stroke` (approach, press,
slide across, lift), :func:`strokes` (the same back and forth, endlessly),
:func:`press` (press and hold), :func:`tap` (repeated taps). Each takes the
surface point and its outward normal.
"""

from __future__ import annotations

import inspect
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from numbers import Real
from typing import Any, ClassVar

import numba as nb
import numpy as np
from numba import types

from operator_client.devices.base import (
    DeviceConfig,
    DeviceConfigError,
    DeviceState,
    HapticDevice,
    check_int,
    check_positive,
)


@nb.njit(cache=True, nogil=True)
def _path_point(times, points, t, out):  # pragma: no cover - compiled
    """Minimum-jerk interpolation of the waypoints at time ``t`` into ``out (3,)``."""
    n = times.shape[0]
    if t <= times[0]:
        i, s = 0, 0.0
    elif t >= times[n - 1]:
        i, s = n - 2, 1.0
    else:
        i = np.searchsorted(times, t, side="right") - 1
        s = (t - times[i]) / (times[i + 1] - times[i])
    if n == 1:
        out[:] = points[0]
        return
    s = s * s * s * (10.0 - 15.0 * s + 6.0 * s * s)
    for k in range(3):
        out[k] = points[i, k] + s * (points[i + 1, k] - points[i, k])


@nb.njit(cache=True, nogil=True)
def _hand_step(pos, vel, target, target_v, force, k, b, m, dt, substeps):  # pragma: no cover
    """Semi-implicit Euler of m x'' = k (target - x) + b (target_v - x') + force, in place."""
    h = dt / substeps
    for _ in range(substeps):
        for j in range(3):
            acc = (k * (target[j] - pos[j]) + b * (target_v[j] - vel[j]) + force[j]) / m
            vel[j] += h * acc
            pos[j] += h * vel[j]


@nb.njit(cache=True, nogil=True)
def _intended_point(times, points, periodic, tremor, wave, t, out):  # pragma: no cover
    """The trajectory at ``t`` (``periodic``: modulo its duration) plus the tremor
    ``tremor * sin(2 pi f_j t + phase_j)`` (``wave = [f_0, f_1, f_2, phase_0, ...]``), into
    ``out (3,)``: :meth:`SimDevice.intended` for a :class:`Trajectory`, operation for
    operation (so the results are the same bits)."""
    duration = times[times.shape[0] - 1]
    tp = t % duration if periodic and duration > 0 else t
    _path_point(times, points, tp, out)
    if tremor != 0.0:
        for j in range(3):
            out[j] += tremor * math.sin(2 * math.pi * wave[j] * t + wave[3 + j])


#: SimDevice._params columns (the scalars of one read, packed: one argument, not ten)
_P_PERIODIC, _P_TREMOR, _P_DT, _P_K, _P_B, _P_M, _P_SUBSTEPS, _P_WORKSPACE, _P_RES = range(9)


#: SimDevice._hand rows (the hand's arrays, one (6, 3) array: the per-read call passes one
#: argument for them, not six): position, velocity, force, and the read's scratch
_H_POS, _H_VEL, _H_FORCE, _H_NOW, _H_TARGET, _H_TARGET_V = range(6)


@nb.njit(cache=True, nogil=True)
def _sim_read(times, points, wave, params, t, hand, sample):  # pragma: no cover - compiled
    """One :meth:`SimDevice.read` of a :class:`Trajectory` hand in one call: the intended
    positions at ``t`` and ``t + dt``, the hand step (``hand``: the ``_H_*`` rows), the
    encoder rounding into ``sample``. Returns False (the end stop not applied) when the
    handle is within 0.1 % of the workspace sphere or beyond: the caller applies it
    exactly as before."""
    periodic = params[_P_PERIODIC] != 0.0
    tremor = params[_P_TREMOR]
    dt = params[_P_DT]
    now = hand[_H_NOW]
    target = hand[_H_TARGET]
    target_v = hand[_H_TARGET_V]
    pos = hand[_H_POS]
    _intended_point(times, points, periodic, tremor, wave, t, now)
    _intended_point(times, points, periodic, tremor, wave, t + dt, target)
    for j in range(3):
        target_v[j] = (target[j] - now[j]) / dt
    _hand_step(
        pos,
        hand[_H_VEL],
        target,
        target_v,
        hand[_H_FORCE],
        params[_P_K],
        params[_P_B],
        params[_P_M],
        dt,
        int(params[_P_SUBSTEPS]),
    )
    r = math.sqrt(pos[0] * pos[0] + pos[1] * pos[1] + pos[2] * pos[2])
    if r > 0.999 * params[_P_WORKSPACE]:
        return False
    res = params[_P_RES]
    for j in range(3):
        sample[j] = np.rint(pos[j] / res) * res if res > 0.0 else pos[j]
    return True


# (an explicit signature: anything else is a TypeError, not a new compilation; cheaper than
# checking the type in Python first)
@nb.njit((types.float64[:], types.float64[:], types.float64), cache=True, nogil=True)
def _saturate(force, out, max_force):  # pragma: no cover - compiled
    """:meth:`SimDevice.set_force` of a float64 array: ``force[:3]`` scaled to at most
    ``max_force`` into ``out``; False (nothing written) if it is not finite."""
    fx, fy, fz = force[0], force[1], force[2]
    if not (math.isfinite(fx) and math.isfinite(fy) and math.isfinite(fz)):
        return False
    m = math.sqrt(fx * fx + fy * fy + fz * fz)
    s = 1.0 if m <= max_force else max_force / m
    out[0], out[1], out[2] = fx * s, fy * s, fz * s
    return True


#: m per encoder count: the Falcon's 0.0364 deg per count at the workspace centre (haptics.md)
FALCON_RESOLUTION = 38e-6


@dataclass(frozen=True)
class HandParams:
    """The virtual hand: mass (kg), arm stiffness (N/m), damping ratio, tremor (m, Hz)."""

    mass: float = 0.1
    stiffness: float = 300.0
    damping_ratio: float = 0.8
    tremor: float = 2e-5
    tremor_band: tuple[float, float] = (8.0, 12.0)

    def __post_init__(self) -> None:
        for name in ("mass", "stiffness", "damping_ratio"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise DeviceConfigError(f"hand {name}: must be a finite number > 0, got {v!r}")
        if not (math.isfinite(self.tremor) and self.tremor >= 0):
            raise DeviceConfigError(f"hand tremor: must be >= 0 m, got {self.tremor!r}")

    @property
    def damping(self) -> float:
        return 2.0 * self.damping_ratio * math.sqrt(self.stiffness * self.mass)


class Trajectory:
    """Intended hand positions: waypoints ``(time s, position m)`` joined by
    minimum-jerk (smoothstep-5) segments, constant after the last one (or, with
    ``periodic``, starting over: for long runs; the first and last waypoint
    should then be the same point)."""

    def __init__(
        self,
        waypoints: Sequence[tuple[float, Sequence[float]]],
        name: str = "path",
        periodic: bool = False,
    ):
        if not waypoints:
            raise DeviceConfigError("trajectory: needs at least one waypoint")
        times = np.array([w[0] for w in waypoints], dtype=np.float64)
        points = np.array([w[1] for w in waypoints], dtype=np.float64).reshape(-1, 3)
        if np.any(np.diff(times) <= 0) or not np.all(np.isfinite(points)):
            raise DeviceConfigError("trajectory: times must increase and positions be finite")
        self.times, self.points, self.name = times, points, name
        self.periodic = periodic

    @property
    def duration(self) -> float:
        return float(self.times[-1])

    def __call__(self, t: float, out: np.ndarray | None = None) -> np.ndarray:
        """Intended position (3,) at time ``t`` (written into ``out`` if given)."""
        out = np.empty(3) if out is None else out
        if self.periodic and self.duration > 0:
            t = t % self.duration
        _path_point(self.times, self.points, float(t), out)
        return out


def _frame(
    normal: Sequence[float], direction: Sequence[float] | None
) -> tuple[np.ndarray, np.ndarray]:
    n = np.asarray(normal, dtype=np.float64)
    n = n / np.linalg.norm(n)
    d = np.array([1.0, 0.0, 0.0]) if direction is None else np.asarray(direction, np.float64)
    d = d - (d @ n) * n
    if np.linalg.norm(d) < 1e-9:
        d = np.cross(n, [0.0, 1.0, 0.0])
    return n, d / np.linalg.norm(d)


def stroke(
    point: Sequence[float],
    normal: Sequence[float] = (0, 0, 1),
    direction: Sequence[float] | None = None,
    length: float = 0.02,
    depth: float = 0.006,
    approach: float = 0.01,
    speed: float = 0.04,
    hold: float = 0.3,
) -> Trajectory:
    """Approach above ``point``, press ``depth`` (intended, m) in, slide ``length`` (m)
    along ``direction`` through ``point`` at ``speed`` (m/s), lift off."""
    p = np.asarray(point, dtype=np.float64)
    n, d = _frame(normal, direction)
    a = p - 0.5 * length * d
    b = p + 0.5 * length * d
    slide = length / speed
    return Trajectory(
        [
            (0.0, a + approach * n),
            (0.5, a + approach * n),
            (1.0, a - depth * n),
            (1.0 + hold, a - depth * n),
            (1.0 + hold + slide, b - depth * n),
            (1.0 + 2 * hold + slide, b - depth * n),
            (1.5 + 2 * hold + slide, b + approach * n),
        ],
        "stroke",
    )


def strokes(
    point: Sequence[float],
    normal: Sequence[float] = (0, 0, 1),
    direction: Sequence[float] | None = None,
    length: float = 0.02,
    depth: float = 0.006,
    approach: float = 0.01,
    speed: float = 0.04,
) -> Trajectory:
    """Endless back-and-forth strokes (press, slide there, slide back, lift, repeat)."""
    p = np.asarray(point, dtype=np.float64)
    n, d = _frame(normal, direction)
    a, b = p - 0.5 * length * d, p + 0.5 * length * d
    slide = length / speed
    up = a + approach * n
    return Trajectory(
        [
            (0.0, up),
            (0.5, a - depth * n),
            (0.5 + slide, b - depth * n),
            (0.5 + 2 * slide, a - depth * n),
            (1.0 + 2 * slide, up),
        ],
        "strokes",
        periodic=True,
    )


def press(
    point: Sequence[float],
    normal: Sequence[float] = (0, 0, 1),
    depth: float = 0.006,
    approach: float = 0.01,
    hold: float = 2.0,
) -> Trajectory:
    """Approach, press ``depth`` in over 0.5 s, hold for ``hold`` s, lift off."""
    p = np.asarray(point, dtype=np.float64)
    n, _ = _frame(normal, None)
    return Trajectory(
        [
            (0.0, p + approach * n),
            (0.5, p + approach * n),
            (1.0, p - depth * n),
            (1.0 + hold, p - depth * n),
            (1.5 + hold, p + approach * n),
        ],
        "press",
    )


def tap(
    point: Sequence[float],
    normal: Sequence[float] = (0, 0, 1),
    depth: float = 0.004,
    approach: float = 0.008,
    taps: int = 5,
    period: float = 0.4,
) -> Trajectory:
    """``taps`` quick presses, one every ``period`` s."""
    if taps < 1:
        raise DeviceConfigError("taps: must be >= 1")
    p = np.asarray(point, dtype=np.float64)
    n, _ = _frame(normal, None)
    up, down = p + approach * n, p - depth * n
    pts: list[tuple[float, np.ndarray]] = [(0.0, up), (0.5, up)]
    for i in range(taps):
        t0 = 0.5 + i * period
        pts += [(t0 + 0.3 * period, down), (t0 + 0.45 * period, down), (t0 + period, up)]
    return Trajectory(pts, "tap")


SCRIPTS: dict[str, Callable[..., Trajectory]] = {
    "stroke": stroke,
    "strokes": strokes,
    "press": press,
    "tap": tap,
}


class SimDevice(HapticDevice):
    """The virtual hand on a virtual device (see module docstring).

    Parameters
    ----------
    trajectory : Trajectory (or callable t -> (3,) m) the hand intends to follow
    dt : s per :meth:`read` (the haptic period)
    seed : int, tremor phases/frequencies
    hand : HandParams
    max_force : N, forces beyond it are saturated like a real device (Falcon 8 N)
    workspace_radius : m; the handle stops at this sphere (Falcon: 0.05)
    resolution : m per encoder count of the reported position (0: exact)
    """

    name = "sim"

    def __init__(
        self,
        trajectory: Trajectory | Callable[[float], np.ndarray],
        dt: float = 0.001,
        seed: int = 0,
        hand: HandParams | None = None,
        max_force: float = 8.0,
        workspace_radius: float = 0.05,
        substeps: int = 4,
        resolution: float = FALCON_RESOLUTION,
    ) -> None:
        if not (math.isfinite(resolution) and resolution >= 0):
            raise DeviceConfigError(f"resolution: must be >= 0 m, got {resolution!r}")
        self.resolution = float(resolution)
        if not (math.isfinite(dt) and 0 < dt <= 0.1):
            raise DeviceConfigError(f"dt: must be in (0, 0.1] s, got {dt!r}")
        self.trajectory = trajectory
        self.dt = float(dt)
        self.hand = hand or HandParams()
        self.max_force = check_positive("max_force", max_force, "N")
        self.workspace_radius = check_positive("workspace_radius", workspace_radius, "m")
        self.substeps = max(1, int(substeps))
        rng = np.random.default_rng(seed)
        lo, hi = self.hand.tremor_band
        self._tremor_freq = rng.uniform(lo, hi, size=3)
        self._tremor_phase = rng.uniform(0.0, 2 * math.pi, size=3)
        self.time = 0.0
        # the hand's state and the read's scratch as rows of one array (_H_*), so that the
        # per-tick read passes it as one argument; position, velocity, force are its rows
        self._hand = np.zeros((6, 3))
        self.position = self._hand[_H_POS]
        self.velocity = self._hand[_H_VEL]
        self.force = self._hand[_H_FORCE]
        self._now, self._target, self._target_v = self._hand[_H_NOW : _H_TARGET_V + 1]
        self.position[:] = np.asarray(trajectory(0.0), dtype=np.float64).reshape(3)
        self.forces_received = 0
        self._sample = np.zeros(3)
        self._warm_scratch: np.ndarray | None = None  # (warm_read's copy of the hand)
        self._wave = np.concatenate([self._tremor_freq, self._tremor_phase])
        h = self._packed_hand = self.hand  # (HandParams is frozen; a new one is re-read)
        self._params = np.array(
            [
                float(getattr(trajectory, "periodic", False)),
                h.tremor,
                self.dt,
                h.stiffness,
                h.damping,
                h.mass,
                self.substeps,
                self.workspace_radius,
                self.resolution,
            ]
        )

    @property
    def duration(self) -> float:
        return float(getattr(self.trajectory, "duration", 0.0))

    def intended(self, t: float, out: np.ndarray | None = None) -> np.ndarray:
        """Where the hand wants to be at ``t`` (trajectory + tremor), m."""
        traj = self.trajectory
        if isinstance(traj, Trajectory):  # the compiled read's own routine: the same bits
            p = np.empty(3) if out is None else out
            _intended_point(
                traj.times, traj.points, traj.periodic, self.hand.tremor, self._wave, float(t), p
            )
            return p
        p = np.asarray(traj(t), dtype=np.float64).copy()
        if out is not None:
            out[:] = p
            p = out
        if self.hand.tremor:
            for j in range(3):
                p[j] += self.hand.tremor * math.sin(
                    2 * math.pi * self._tremor_freq[j] * t + self._tremor_phase[j]
                )
        return p

    def read(self) -> DeviceState:
        """Advance the hand by ``dt`` under the last force, then sample it."""
        sample = np.empty(3)
        self.read_position(sample)
        return DeviceState(sample, None, 0, self.time, True)

    def read_position(self, out: np.ndarray) -> bool:
        """:meth:`read` into ``out (3,)`` (m; no velocity, no buttons, like :meth:`read`),
        without building a :class:`DeviceState`: the haptic loop's per-tick path. A
        :class:`Trajectory` hand is one compiled call; returns True (the sample is fresh)."""
        traj = self.trajectory
        if type(traj) is Trajectory and self.hand is self._packed_hand:
            if _sim_read(
                traj.times, traj.points, self._wave, self._params, self.time, self._hand, out
            ):
                self.time += self.dt
            else:
                self._end_stop_and_sample(out)
            return True
        self._advance_hand()
        self._end_stop_and_sample(out)
        return True

    def warm_read(self) -> None:
        """Run :meth:`read_position`'s compiled read once on scratch copies of the hand
        state, changing nothing: the haptic loop calls it in the spin before a deadline
        (:meth:`operator_client.loop.HapticLoop.warm`) so the next read finds its code
        and data in the caches. A hand that is not a :class:`Trajectory` is not warmed."""
        traj = self.trajectory
        if type(traj) is not Trajectory or self.hand is not self._packed_hand:
            return
        scratch = self._warm_scratch
        if scratch is None:
            scratch = self._warm_scratch = np.zeros((7, 3))  # the hand's rows, a sample
        hand = scratch[:6]
        hand[:] = self._hand
        _sim_read(traj.times, traj.points, self._wave, self._params, self.time, hand, scratch[6])
        _saturate(hand[_H_FORCE], hand[_H_NOW], self.max_force)  # (set_force's, on scratch)

    def _advance_hand(self) -> None:
        """The hand step of any trajectory callable (the compiled path does the same)."""
        h = self.hand
        self.intended(self.time, self._now)
        self.intended(self.time + self.dt, self._target)
        np.subtract(self._target, self._now, out=self._target_v)
        self._target_v /= self.dt
        _hand_step(
            self.position,
            self.velocity,
            self._target,
            self._target_v,
            self.force,
            h.stiffness,
            h.damping,
            h.mass,
            self.dt,
            self.substeps,
        )

    def _end_stop_and_sample(self, out: np.ndarray) -> None:
        """The workspace end stop, the clock, the encoder rounding into ``out (3,)``."""
        r = math.sqrt(float(self.position @ self.position))
        if r > self.workspace_radius:  # the mechanism's end stop
            u = self.position / r
            self.position[:] = u * self.workspace_radius
            self.velocity -= max(0.0, float(self.velocity @ u)) * u
        self.time += self.dt
        sample = self.position.copy()
        if self.resolution > 0.0:  # the encoders: whole counts only
            np.round(sample / self.resolution, out=sample)
            sample *= self.resolution
        out[:] = sample

    def set_force(self, force: np.ndarray) -> None:
        """The force on the handle from the next read on: ``force (3,)`` N saturated at
        ``max_force`` like a real device; a non-finite one is a ValueError."""
        try:  # a float64 array (the haptic loop's)
            finite = _saturate(force, self.force, self.max_force) if len(force) == 3 else None
        except TypeError:
            finite = None
        if finite is None:  # anything else with three numbers, as floats
            force = np.array([float(force[0]), float(force[1]), float(force[2])])
            finite = _saturate(force, self.force, self.max_force)
        if not finite:
            raise ValueError("set_force: non-finite force reached the device")
        self.forces_received += 1

    def close(self) -> None:
        self.force[:] = 0.0


def _plain(value: Any) -> Any:
    """numpy arrays and scalars as lists and Python numbers (JSON-friendly, small pickles)."""
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    return value


@dataclass(frozen=True)
class SimConfig(DeviceConfig):
    """Spec of a :class:`SimDevice`: a scripted virtual hand.

    script : a name of :data:`SCRIPTS`
    script_args : keyword arguments of that script (m, m/s, s), e.g. ``point``, ``normal``
    seed : int >= 0, tremor phases/frequencies
    max_force : N; workspace_radius : m
    resolution : m per encoder count of the reported positions (0: exact)
    damping_ratio : of the hand's grip (0.8 firm; 0.02 a loose grip, for stability tests)
    """

    kind: ClassVar[str] = "sim"
    script: str = "stroke"
    script_args: Mapping[str, Any] = field(default_factory=dict)
    seed: int = 0
    max_force: float = 8.0
    workspace_radius: float = 0.05
    resolution: float = FALCON_RESOLUTION
    damping_ratio: float = HandParams.damping_ratio

    def __post_init__(self) -> None:
        if self.script not in SCRIPTS:
            raise DeviceConfigError(
                f"script: unknown {self.script!r}; choose from {', '.join(SCRIPTS)}"
            )
        if not isinstance(self.script_args, Mapping):
            raise DeviceConfigError(
                f"script_args: must be a mapping of keyword arguments, got {self.script_args!r}"
            )
        args = {str(k): _plain(v) for k, v in self.script_args.items()}
        signature = inspect.signature(SCRIPTS[self.script])
        unknown = sorted(set(args) - set(signature.parameters))
        if unknown:
            raise DeviceConfigError(
                f"script_args.{unknown[0]}: not a parameter of {self.script}(); "
                f"known: {', '.join(signature.parameters)}"
            )
        try:
            signature.bind(**args)
        except TypeError as exc:
            raise DeviceConfigError(f"script_args: {self.script}(): {exc}") from None
        object.__setattr__(self, "script_args", args)
        object.__setattr__(self, "seed", check_int("seed", self.seed, 0))
        object.__setattr__(self, "max_force", check_positive("max_force", self.max_force, "N"))
        object.__setattr__(
            self,
            "workspace_radius",
            check_positive("workspace_radius", self.workspace_radius, "m"),
        )
        res = self.resolution
        if isinstance(res, bool) or not isinstance(res, Real) or not 0 <= res < 1e-3:
            raise DeviceConfigError(f"resolution: must be in [0, 1e-3) m, got {res!r}")
        object.__setattr__(self, "resolution", float(res))
        object.__setattr__(
            self, "damping_ratio", check_positive("damping_ratio", self.damping_ratio, "")
        )
        self.trajectory()  # the script's own checks (finite points, increasing times, ...)

    def trajectory(self) -> Trajectory:
        """The scripted intended path."""
        try:
            with np.errstate(invalid="ignore", divide="ignore"):  # reported as not finite
                return SCRIPTS[self.script](**self.script_args)
        except DeviceConfigError as exc:
            raise DeviceConfigError(f"script_args: {exc}") from None
        except (TypeError, ValueError, ZeroDivisionError) as exc:
            raise DeviceConfigError(f"script_args: {self.script}(): {exc}") from None

    def build(self, dt: float) -> SimDevice:
        return SimDevice(
            self.trajectory(),
            dt=dt,
            seed=self.seed,
            max_force=self.max_force,
            workspace_radius=self.workspace_radius,
            resolution=float(self.resolution),
            hand=HandParams(damping_ratio=float(self.damping_ratio)),
        )
