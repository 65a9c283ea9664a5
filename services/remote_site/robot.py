"""The remote robot: a tool-tip sphere on a PD controller, touching the true objects.

Site frame, SI. Each :meth:`Robot.step` (one control tick, 1 ms by default):

1. **PD** towards the last command: ``F = Kp (x_c - x) + Kd (v_c - v)``, its
   magnitude clamped to ``max_force`` (the arm's force limit).
2. **Contacts** with every true object the tool sphere penetrates
   (:meth:`Environment.contacts`): a Kelvin-Voigt spring-damper along the
   outward normal, ``f_n = max(0, k depth + b depth_rate)`` with the object's
   true stiffness ``k`` and damping ``b``; the normal force never pulls.
3. **Friction** at velocity level (exact Coulomb, no jitter at rest): the
   tangential impulse that would stop the relative sliding this tick is
   applied if it lies inside the static cone ``mu_s f_n dt``, else the dynamic
   impulse ``mu_d f_n dt`` against the sliding direction.
4. **Integrate** semi-implicitly (velocity first, then position), the speed
   clamped to ``max_speed``; reactions are pushed onto free objects.

Stable for ``dt * sqrt((Kp + k_max) / mass) < 2`` (semi-implicit Euler):
with the defaults (0.2 kg, Kp 2000 N/m) and the scene format's stiffest
material (1e5 N/m) that is 0.71 at 1 ms. :class:`RobotConfig` checks it.

What the robot *measures* (:class:`ContactReading`, for the estimator): its
tool position (exact kinematics), the contact normal (true normal plus seeded
angular noise) and the normal force (plus seeded noise) - not which object it touched.

Speed. A tick (and :meth:`Robot.advance`'s sub-steps with the free objects'
integration) is one numba kernel call (:func:`_advance`) over the
environment's packed arrays (:mod:`.world`). The sensor noise is drawn from
``rng`` in blocks of standard normals (``normal(0, s) = 0 + s z`` for the same
``z`` in the same order as one draw at a time, so the values are the same);
assigning ``rng`` starts a new block.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numba as nb
import numpy as np

from services.remote_site.world import (
    P_DAMPING,
    P_DYNAMIC,
    P_STATIC,
    P_STIFFNESS,
    Environment,
    find_contacts,
    integrate_objects,
    point_velocity,
    push,
)

MAX_MATERIAL_STIFFNESS = 1e5  # protocol.scene.MaterialModel's limit
NOISE_BLOCK = 4096  # standard normals drawn from the rng at a time
#: columns of a reading row (see _advance)
READING_COLUMNS = 10


@dataclass(frozen=True)
class RobotConfig:
    """Robot limits and sensor noise (SI)."""

    mass_kg: float = 0.2
    kp: float = 2000.0  # N/m
    kd: float | None = None  # N s/m; default: critical damping 2 sqrt(kp m)
    max_force: float = 10.0  # N, PD force limit
    max_speed: float = 0.5  # m/s
    radius_m: float = 0.001  # tool sphere radius (the scene's tool radius)
    force_noise_n: float = 0.005  # std dev of the measured normal force
    normal_noise_deg: float = 0.2  # std dev of the measured normal direction
    start: tuple[float, float, float] | None = None  # m; None: see RemoteSite (clear of objects)

    def __post_init__(self) -> None:
        for name in ("mass_kg", "kp", "max_force", "max_speed", "radius_m"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"robot.{name}: must be a finite number > 0, got {v!r}")
        if self.kd is not None and not (math.isfinite(self.kd) and self.kd >= 0):
            raise ValueError(f"robot.kd: must be >= 0, got {self.kd!r}")

    @property
    def damping(self) -> float:
        return self.kd if self.kd is not None else 2.0 * math.sqrt(self.kp * self.mass_kg)

    def max_stable_dt(
        self, stiffness: float = MAX_MATERIAL_STIFFNESS, damping: float = 0.0
    ) -> float:
        """Largest tick (s) at which contact with ``stiffness`` (N/m) and ``damping`` (N s/m)
        stays stable under semi-implicit Euler, with a safety factor of 2:
        ``dt omega < 2`` and ``dt c / m < 2`` each halved."""
        omega = math.sqrt((self.kp + stiffness) / self.mass_kg)
        rate = (self.damping + damping) / self.mass_kg
        return min(1.0 / omega, 1.0 / max(rate, 1e-12))


class ContactReading(NamedTuple):
    """One measured contact (site frame, SI); what the estimator sees. (A named tuple: one
    is made per tick in contact, and a frozen dataclass costs three times as much.)"""

    time_s: float
    tool: np.ndarray  # (3,) tool-sphere centre, m
    normal: np.ndarray  # (3,) measured outward unit normal
    force: float  # measured normal force, N
    speed: float  # tool speed along -normal (penetration rate), m/s
    true_index: int  # which true object it was (for diagnostics only, never for estimation)


@nb.njit(cache=True, nogil=True)
def _advance(
    dt,
    substeps,
    move_objects,
    time_s,
    rp,
    x_in,
    v_in,
    target,
    target_velocity,
    noise,
    cursor,
    state,
    pose,
    params,
    motion,
    changed,
    box_lo,
    box_hi,
    left,
    right,
    start,
    count,
    order,
    tri,
    cn,
    offsets,
    row,
    found,
    fn_rate,
    readings,
    info,
):  # pragma: no cover - compiled
    """``substeps`` robot steps of ``dt`` (see the module docstring), each followed by the
    free objects' integration if ``move_objects``.

    ``rp``: mass, kp, kd, max_force, max_speed, radius, force noise (N), normal noise (rad).
    Consumes standard normals ``noise[cursor:]``. Writes the contact readings as rows
    ``[time, tool (3), normal (3), force, speed, index]`` of ``readings``, the final
    position, velocity, contact force and measured force as the rows of ``state (4, 3)``,
    and ``info = [contact index, cursor, readings, readings before the last sub-step,
    objects changed]``; returns the robot's time.
    """
    m, kp, kd, f_max, v_max, radius, f_sigma, n_sigma = (
        rp[0],
        rp[1],
        rp[2],
        rp[3],
        rp[4],
        rp[5],
        rp[6],
        rp[7],
    )
    x = x_in.copy()
    v = v_in.copy()
    f_pd = np.empty(3)
    v_pred = np.empty(3)
    total = np.empty(3)
    f_c = np.empty(3)
    vt = np.empty(3)
    nrm = np.empty(3)
    n_read = 0
    last_start = 0
    best = -1
    for _ in range(substeps):
        last_start = n_read
        for i in range(3):
            f_pd[i] = kp * (target[i] - x[i]) + kd * (target_velocity[i] - v[i])
        mag = math.sqrt(f_pd[0] * f_pd[0] + f_pd[1] * f_pd[1] + f_pd[2] * f_pd[2])
        if mag > f_max:
            scale = f_max / mag
            for i in range(3):
                f_pd[i] *= scale
        nc = find_contacts(
            x,
            radius,
            pose,
            params,
            box_lo,
            box_hi,
            left,
            right,
            start,
            count,
            order,
            tri,
            cn,
            offsets,
            row,
            found,
        )
        for i in range(3):
            total[i] = 0.0
            v_pred[i] = v[i] + dt * f_pd[i] / m
        for j in range(nc):  # the normal forces, from the velocity at the start of the tick
            c = found[j]
            k = int(c[0])
            pv0, pv1, pv2 = point_velocity(pose, params, motion, k, c[2], c[3], c[4])
            rate = -((v[0] - pv0) * c[5] + (v[1] - pv1) * c[6] + (v[2] - pv2) * c[7])
            fn = params[k, P_STIFFNESS] * c[1] + params[k, P_DAMPING] * rate
            fn = fn if fn > 0.0 else 0.0
            fn_rate[j, 0], fn_rate[j, 1] = fn, rate
            for i in range(3):
                f = fn * c[5 + i]
                total[i] += f
                v_pred[i] += dt * f / m
        best_fn = 0.0
        best = -1
        for j in range(nc):  # friction impulses, in turn, on the predicted velocity
            c = found[j]
            k = int(c[0])
            fn, rate = fn_rate[j, 0], fn_rate[j, 1]
            for i in range(3):
                f_c[i] = fn * c[5 + i]
            if fn > 0.0:
                pv0, pv1, pv2 = point_velocity(pose, params, motion, k, c[2], c[3], c[4])
                vr0, vr1, vr2 = v_pred[0] - pv0, v_pred[1] - pv1, v_pred[2] - pv2
                along = vr0 * c[5] + vr1 * c[6] + vr2 * c[7]
                vt[0] = vr0 - along * c[5]
                vt[1] = vr1 - along * c[6]
                vt[2] = vr2 - along * c[7]
                st = math.sqrt(vt[0] * vt[0] + vt[1] * vt[1] + vt[2] * vt[2])
                if st > 0.0:
                    static = m * st <= params[k, P_STATIC] * fn * dt
                    coef = -m if static else -(params[k, P_DYNAMIC] * fn * dt / st)
                    for i in range(3):
                        impulse = coef * vt[i]
                        v_pred[i] += impulse / m
                        f_c[i] = f_c[i] + impulse / dt
                        total[i] += impulse / dt
            push(pose, params, motion, k, -f_c[0], -f_c[1], -f_c[2], c[2], c[3], c[4])
            if fn > best_fn:
                best, best_fn = k, fn
            if fn > 0.0:  # the reading: tilted normal, noisy force
                for i in range(3):
                    nrm[i] = c[5 + i]
                if n_sigma > 0:
                    for i in range(3):
                        nrm[i] = nrm[i] + (0.0 + n_sigma * noise[cursor])
                        cursor += 1
                    along = nrm[0] * c[5] + nrm[1] * c[6] + nrm[2] * c[7]
                    for i in range(3):  # tilt only, keep unit-ish
                        nrm[i] = nrm[i] - along * c[5 + i] + c[5 + i]
                    length = math.sqrt(nrm[0] * nrm[0] + nrm[1] * nrm[1] + nrm[2] * nrm[2])
                    for i in range(3):
                        nrm[i] = nrm[i] / length
                f_meas = fn + 0.0
                if f_sigma > 0:
                    f_meas = fn + (0.0 + f_sigma * noise[cursor])
                    cursor += 1
                out = readings[n_read]
                out[0] = time_s
                for i in range(3):
                    out[1 + i] = x[i]
                    out[4 + i] = nrm[i]
                out[7], out[8], out[9] = f_meas, rate, k
                n_read += 1
        speed = math.sqrt(v_pred[0] * v_pred[0] + v_pred[1] * v_pred[1] + v_pred[2] * v_pred[2])
        if speed > v_max:
            scale = v_max / speed
            for i in range(3):
                v_pred[i] *= scale
        for i in range(3):
            v[i] = v_pred[i]
            x[i] = x[i] + dt * v_pred[i]
        time_s += dt
        for i in range(3):  # the force sensor, every sub-step
            if f_sigma > 0:
                state[3, i] = total[i] + (0.0 + f_sigma * noise[cursor])
                cursor += 1
            else:
                state[3, i] = total[i]
        if move_objects:
            integrate_objects(dt, pose, params, motion, changed)
    for i in range(3):
        state[0, i] = x[i]
        state[1, i] = v[i]
        state[2, i] = total[i]
    n_changed = 0
    for k in range(changed.shape[0]):
        n_changed += changed[k]
    info[0], info[1], info[2], info[3], info[4] = best, cursor, n_read, last_start, n_changed
    return time_s


class Robot:
    """Tool-tip dynamics (see module docstring). ``rng`` seeds the sensor noise."""

    def __init__(self, config: RobotConfig, rng: np.random.Generator | None = None) -> None:
        self.config = config
        self.rng = rng or np.random.default_rng(0)
        self.position = np.array(config.start if config.start is not None else (0, 0, 0), float)
        self.velocity = np.zeros(3)
        self.target = self.position.copy()
        self.target_velocity = np.zeros(3)
        self.force = np.zeros(3)  # true contact force on the tool (N)
        self.measured_force = np.zeros(3)
        self.contact_index = -1  # object with the largest normal force, -1 if none
        self.readings: list[ContactReading] = []
        self.time_s = 0.0
        self._params = np.array(
            [
                config.mass_kg,
                config.kp,
                config.damping,
                config.max_force,
                config.max_speed,
                config.radius_m,
                config.force_noise_n,
                math.radians(config.normal_noise_deg),
            ]
        )
        self._noise_on = config.force_noise_n > 0 or config.normal_noise_deg > 0
        self._zero_velocity = np.zeros(3)  # the target velocity of a command without one
        self._bound: tuple | None = None  # see _bind

    @property
    def rng(self) -> np.random.Generator:
        return self._rng

    @rng.setter
    def rng(self, rng: np.random.Generator) -> None:
        self._rng = rng
        self._noise = np.zeros(0)  # standard normals drawn from rng, used from _cursor on
        self._cursor = 0

    def place(self, position: np.ndarray) -> None:
        """Put the tool at ``position`` (m), at rest, commanded to stay there."""
        self.position = np.asarray(position, float).copy()
        self.velocity = np.zeros(3)
        self.target = self.position.copy()
        self.target_velocity = np.zeros(3)

    def command(self, position: np.ndarray, velocity: np.ndarray | None = None) -> None:
        """The operator's latest commanded tool position (m) and optional velocity (m/s)."""
        if type(position) is tuple and len(position) == 3:  # floats: check before the copy
            x0, x1, x2 = position
            ok = (
                type(x0) is float
                and type(x1) is float
                and type(x2) is float
                and math.isfinite(x0)
                and math.isfinite(x1)
                and math.isfinite(x2)
            )
            if ok:
                self.target = np.array(position)
                position = None
        if position is not None:
            p = np.array(position, float)  # a copy: the caller's array may change
            if p.shape != (3,) or not (
                math.isfinite(p[0]) and math.isfinite(p[1]) and math.isfinite(p[2])
            ):
                raise ValueError("command: position must be 3 finite numbers")
            self.target = p
        if velocity is None:
            if self.target_velocity is not self._zero_velocity:
                self.target_velocity = self._zero_velocity  # only the kernel reads it
        else:
            v = np.asarray(velocity, float)
            if v.shape != (3,) or not np.all(np.isfinite(v)):
                raise ValueError("command: velocity must be 3 finite numbers")
            self.target_velocity = v.copy()

    def step(self, dt: float, env: Environment) -> list[ContactReading]:
        """One control tick of ``dt`` seconds; returns this tick's contact readings.
        Forces on free objects are pushed for the environment's next step."""
        return self.advance(dt, env, 1, move_objects=False)

    def _bind(self, env: Environment, substeps: int) -> tuple:
        """The kernel's arguments that stay the same from call to call (the environment's
        packed arrays and this robot's buffers), for ``env`` and up to ``substeps``."""
        n_obj = max(1, len(env.objects))
        buffers = (
            np.empty(17),  # a query row (contact.ROW)
            np.empty((n_obj, 8)),  # contacts of one sub-step
            np.empty((n_obj, 2)),  # their normal force and rate
            np.empty((n_obj * substeps, READING_COLUMNS)),
            np.zeros(5, np.int64),  # info
        )
        args = (env.pose, env.params, env.motion, env.changed, *env.geometry, *buffers)
        # standard normals one call may use: 4 per reading (normal, force) and 3 (force
        # sensor) per sub-step
        need = substeps * (4 * len(env.objects) + 3)
        self._bound = (env, env.geometry, substeps, need, args, buffers[3], buffers[4])
        return self._bound

    def advance(
        self, dt: float, env: Environment, substeps: int = 1, move_objects: bool = True
    ) -> list[ContactReading]:
        """``substeps`` steps of ``dt`` seconds, each followed by ``env.step(dt)`` if
        ``move_objects``: the same as calling those in turn, in one kernel call. Returns
        the readings of all the sub-steps (:attr:`readings`: the last one's)."""
        if env._dirty:
            env.sync()
        bound = self._bound
        if (
            bound is None
            or bound[0] is not env
            or bound[1] is not env.geometry
            or bound[2] < substeps
        ):
            bound = self._bind(env, substeps)
        _, _, _, need, args, buf, info = bound
        if self._noise_on and self._noise.shape[0] - self._cursor < need:
            fresh = self._rng.standard_normal(max(NOISE_BLOCK, need))
            self._noise = np.concatenate([self._noise[self._cursor :], fresh])
            self._cursor = 0
        state = np.empty((4, 3))  # new arrays every call: earlier states stay as they were
        self.time_s = _advance(
            float(dt),
            int(substeps),
            bool(move_objects),
            self.time_s,
            self._params,
            self.position,
            self.velocity,
            self.target,
            self.target_velocity,
            self._noise,
            self._cursor,
            state,
            *args,
        )
        best, self._cursor, n_read, last, n_changed = info.tolist()
        # rows by index (unpacking iterates the array: twice the cost)
        self.position, self.velocity = state[0], state[1]
        self.force, self.measured_force = state[2], state[3]
        self.contact_index = best
        if n_changed:
            env.publish()
        readings = []
        for i in range(n_read):
            t, x0, x1, x2, n0, n1, n2, f, rate, k = buf[i].tolist()
            readings.append(
                ContactReading(t, np.array((x0, x1, x2)), np.array((n0, n1, n2)), f, rate, int(k))
            )
        self.readings = readings[last:] if last else readings
        return readings


__all__ = ["ContactReading", "Robot", "RobotConfig"]
