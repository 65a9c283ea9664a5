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
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from services.remote_site.world import Environment

MAX_MATERIAL_STIFFNESS = 1e5  # protocol.scene.MaterialModel's limit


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


@dataclass(frozen=True)
class ContactReading:
    """One measured contact (site frame, SI); what the estimator sees."""

    time_s: float
    tool: np.ndarray  # (3,) tool-sphere centre, m
    normal: np.ndarray  # (3,) measured outward unit normal
    force: float  # measured normal force, N
    speed: float  # tool speed along -normal (penetration rate), m/s
    true_index: int  # which true object it was (for diagnostics only, never for estimation)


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

    def place(self, position: np.ndarray) -> None:
        """Put the tool at ``position`` (m), at rest, commanded to stay there."""
        self.position = np.asarray(position, float).copy()
        self.velocity = np.zeros(3)
        self.target = self.position.copy()
        self.target_velocity = np.zeros(3)

    def command(self, position: np.ndarray, velocity: np.ndarray | None = None) -> None:
        """The operator's latest commanded tool position (m) and optional velocity (m/s)."""
        p = np.asarray(position, float)
        if p.shape != (3,) or not np.all(np.isfinite(p)):
            raise ValueError("command: position must be 3 finite numbers")
        self.target = p.copy()
        if velocity is None:
            self.target_velocity = np.zeros(3)
        else:
            v = np.asarray(velocity, float)
            if v.shape != (3,) or not np.all(np.isfinite(v)):
                raise ValueError("command: velocity must be 3 finite numbers")
            self.target_velocity = v.copy()

    def step(self, dt: float, env: Environment) -> list[ContactReading]:
        """One control tick of ``dt`` seconds; returns this tick's contact readings."""
        cfg = self.config
        m = cfg.mass_kg
        x, v = self.position, self.velocity
        f_pd = cfg.kp * (self.target - x) + cfg.damping * (self.target_velocity - v)
        mag = float(np.linalg.norm(f_pd))
        if mag > cfg.max_force:
            f_pd *= cfg.max_force / mag
        contacts = env.contacts(x, cfg.radius_m)
        total = np.zeros(3)
        v_pred = v + dt * f_pd / m
        normals_force = []
        for c in contacts:
            obj = env.objects[c.index]
            vr = v - obj.point_velocity(c.point)
            rate = -float(vr @ c.normal)
            fn = max(0.0, obj.material.stiffness * c.depth + obj.material.damping * rate)
            normals_force.append((fn, rate))
            f = fn * c.normal
            total += f
            v_pred += dt * f / m
        best, best_fn = -1, 0.0
        readings = []
        for c, (fn, rate) in zip(contacts, normals_force, strict=True):
            obj = env.objects[c.index]
            f_contact = fn * c.normal
            if fn > 0.0:
                mat = obj.material
                vr = v_pred - obj.point_velocity(c.point)
                vt = vr - float(vr @ c.normal) * c.normal
                st = float(np.linalg.norm(vt))
                if st > 0.0:
                    if m * st <= mat.static_friction * fn * dt:
                        impulse = -m * vt
                    else:
                        impulse = -(mat.dynamic_friction * fn * dt / st) * vt
                    v_pred += impulse / m
                    f_contact = f_contact + impulse / dt
                    total += impulse / dt
            obj.push(-f_contact, c.point)
            if fn > best_fn:
                best, best_fn = c.index, fn
            if fn > 0.0:
                readings.append(self._reading(c.index, x, c.normal, fn, rate))
        speed = float(np.linalg.norm(v_pred))
        if speed > cfg.max_speed:
            v_pred *= cfg.max_speed / speed
        self.velocity = v_pred
        self.position = x + dt * v_pred
        self.force = total
        self.contact_index = best
        self.time_s += dt
        if cfg.force_noise_n > 0:
            self.measured_force = total + self.rng.normal(0.0, cfg.force_noise_n, 3)
        else:
            self.measured_force = total.copy()
        self.readings = readings
        return readings

    def _reading(
        self, index: int, tool: np.ndarray, normal: np.ndarray, fn: float, rate: float
    ) -> ContactReading:
        cfg = self.config
        n = normal
        if cfg.normal_noise_deg > 0:
            n = n + self.rng.normal(0.0, math.radians(cfg.normal_noise_deg), 3)
            n = n - float(n @ normal) * normal + normal  # tilt only, keep unit-ish
            n = n / np.linalg.norm(n)
        f = fn + (self.rng.normal(0.0, cfg.force_noise_n) if cfg.force_noise_n > 0 else 0.0)
        return ContactReading(self.time_s, tool.copy(), n, float(f), rate, index)


__all__ = ["ContactReading", "Robot", "RobotConfig"]
