"""The truth: the remote environment's objects, their contact meshes and rigid-body motion.

Everything here is in the *site frame*, SI (metres, kg, N, s): the origin is the
workspace centre, axes are the scene's (z up; free objects slide in the xy
plane). No clock is read: :meth:`Environment.step` advances by the ``dt`` it is given.

* :class:`TrueObject` - one object: NURBS surfaces (local units), its true
  pose, material and dynamics, and a :class:`~services.remote_site.contact.ContactMesh`
  in local metres (the true scale applied once).
* :class:`Environment` - the objects; :meth:`Environment.contacts` finds every
  object within reach of a tool sphere; forces pushed onto free objects move
  them in :meth:`Environment.step`.

Free objects are *planar* rigid bodies resting on their support plane: x, y
and the yaw angle about the vertical through the mesh's bounding-box centre,
with inertia ``m (a^2 + b^2) / 12`` of the bounding box's footprint and
Coulomb friction ``ground_friction * m g`` against the ground (applied at
velocity level, so they stop exactly instead of jittering). They do not collide
with each other. Vertical forces are taken by the support.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from protocol.scene import MaterialModel
from protocol.site_scene import DynamicsModel
from services.remote_site.contact import ROW, ContactMesh
from services.remote_site.frames import Similarity

GRAVITY = 9.81


@dataclass
class TrueObject:
    """One object as it really is (see module docstring).

    Attributes
    ----------
    name : str
    surfaces : list of tessellator.NurbsSurface, local units
    eps : float, the scene's tessellation tolerance (local units; what operators use)
    material : MaterialModel, true stiffness (N/m), damping, friction
    dynamics : DynamicsModel
    pose : Similarity, local -> site (metres); ``pose.scale`` is fixed
    mesh : ContactMesh in local metres (local units * pose.scale)
    """

    name: str
    surfaces: list
    eps: float
    material: MaterialModel
    dynamics: DynamicsModel
    pose: Similarity
    mesh: ContactMesh
    velocity: np.ndarray = field(default_factory=lambda: np.zeros(3))  # m/s, xy only
    yaw_rate: float = 0.0  # rad/s
    _force: np.ndarray = field(default_factory=lambda: np.zeros(3))
    _torque: float = 0.0

    @property
    def free(self) -> bool:
        return self.dynamics.kind == "free"

    def to_local(self, p: np.ndarray) -> np.ndarray:
        """Site point -> local metres (rigid part only: the mesh is pre-scaled)."""
        return (np.asarray(p, float) - self.pose.translation) @ self.pose.rotation

    def centre(self) -> np.ndarray:
        """Bounding-sphere centre in the site frame."""
        return self.pose.rotation @ self.mesh.centre + self.pose.translation

    def point_velocity(self, p: np.ndarray) -> np.ndarray:
        """Velocity (m/s) of the object's material point at site point ``p``."""
        if not self.free:
            return np.zeros(3)
        r = np.asarray(p, float) - self.centre()
        return self.velocity + self.yaw_rate * np.array([-r[1], r[0], 0.0])

    def push(self, force: np.ndarray, point: np.ndarray) -> None:
        """Add a force (N) acting at site point ``point`` for the coming step."""
        if not self.free:
            return
        self._force += force
        r = np.asarray(point, float) - self.centre()
        self._torque += float(r[0] * force[1] - r[1] * force[0])

    def footprint(self) -> tuple[float, float]:
        """Horizontal extents (m) of the mesh's local bounding box (a, b)."""
        lo, hi = self.mesh.tree.box_lo[0], self.mesh.tree.box_hi[0]
        return float(hi[0] - lo[0]), float(hi[1] - lo[1])

    def integrate(self, dt: float) -> None:
        """Advance a free object by ``dt`` under the pushed forces and ground friction."""
        if not self.free:
            return
        m = float(self.dynamics.mass_kg or 1.0)
        mu = self.dynamics.ground_friction
        a, b = self.footprint()
        inertia = m * (a * a + b * b) / 12.0 + 1e-12
        friction_radius = (a + b) / 6.0  # ~2/3 of the mean footprint half-size
        v = self.velocity.copy()
        v[:2] += dt * self._force[:2] / m
        v[2] = 0.0
        stop = mu * GRAVITY * dt  # the speed friction removes in one step
        speed = float(np.hypot(v[0], v[1]))
        v = np.zeros(3) if speed <= stop else v * (1.0 - stop / speed)
        w = self.yaw_rate + dt * self._torque / inertia
        stop_w = mu * m * GRAVITY * friction_radius * dt / inertia
        w = 0.0 if abs(w) <= stop_w else w - math.copysign(stop_w, w)
        self.velocity, self.yaw_rate = v, w
        self._force[:] = 0.0
        self._torque = 0.0
        if w == 0.0 and not np.any(v):
            return
        c = self.centre()
        angle = w * dt
        ca, sa = math.cos(angle), math.sin(angle)
        rz = np.array([[ca, -sa, 0.0], [sa, ca, 0.0], [0.0, 0.0, 1.0]])
        rot = rz @ self.pose.rotation
        trans = rz @ (self.pose.translation - c) + c + v * dt
        self.pose = Similarity(rot, trans, self.pose.scale)


@dataclass(frozen=True)
class Contact:
    """The tool sphere against one object (site frame, SI).

    ``depth`` > 0 is penetration (radius minus signed distance of the centre);
    ``point`` is the closest surface point, ``normal`` the outward unit normal there.
    """

    index: int
    depth: float
    point: np.ndarray
    normal: np.ndarray


class Environment:
    """The true objects (see module docstring)."""

    def __init__(self, objects: list[TrueObject]) -> None:
        self.objects = list(objects)
        self._row = np.empty(ROW)

    def index(self, name: str) -> int:
        for i, o in enumerate(self.objects):
            if o.name == name:
                return i
        raise KeyError(f"no object {name!r}")

    def contacts(self, p: np.ndarray, radius: float) -> list[Contact]:
        """Every object the sphere (centre ``p``, ``radius``, metres) penetrates."""
        found = []
        row = self._row
        for k, obj in enumerate(self.objects):
            c = obj.centre()
            reach = obj.mesh.radius + radius
            dx, dy, dz = p[0] - c[0], p[1] - c[1], p[2] - c[2]
            if dx * dx + dy * dy + dz * dz > reach * reach:
                continue
            obj.mesh.query(obj.to_local(p), row)
            if row[7] < 0:
                continue
            depth = radius - row[0]
            if depth <= 0.0:
                continue
            rot = obj.pose.rotation
            point = rot @ row[1:4] + obj.pose.translation
            normal = rot @ row[4:7]
            found.append(Contact(k, float(depth), point, normal))
        return found

    def step(self, dt: float) -> None:
        for obj in self.objects:
            if obj.free:
                obj.integrate(dt)


__all__ = ["GRAVITY", "Contact", "Environment", "TrueObject"]
