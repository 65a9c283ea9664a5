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

Speed. The per-tick work (contact queries, pushes, integration) runs in numba
kernels over packed arrays that :class:`Environment` keeps: ``pose (n, 12)``
(rotation row-major, translation), ``params (n, N_PARAMS)`` (the ``P_*``
columns) and ``motion (n, 8)`` (velocity, yaw rate, pushed force, pushed
torque), with the meshes in one :class:`~services.remote_site.contact.PackedMeshes`.
The objects' attributes stay the truth for everyone else: setting ``pose``,
``velocity``, ``yaw_rate``, ``material``, ``dynamics`` or ``mesh`` of an object
repacks it before the next kernel call (assign new values; writing into the arrays
in place is not seen), and every object the kernels move gets a new ``pose`` and
``velocity``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numba as nb
import numpy as np

from protocol.scene import MaterialModel
from protocol.site_scene import DynamicsModel
from services.remote_site.contact import ROW, ContactMesh, PackedMeshes, query_packed
from services.remote_site.frames import Similarity, fma, matvec_row, vecmat_col

GRAVITY = 9.81

#: columns of :attr:`Environment.params` (one row per object)
P_CENTRE = 0  # 0:3, the mesh's bounding-sphere centre, local m
P_RADIUS = 3  # its radius, m
P_FREE = 4  # 1.0 for a free object
P_STIFFNESS = 5  # material, N/m
P_DAMPING = 6  # N s/m
P_STATIC = 7  # static friction coefficient
P_DYNAMIC = 8  # dynamic friction coefficient
P_MASS = 9  # kg (free objects)
P_GROUND = 10  # ground friction coefficient
P_INERTIA = 11  # yaw inertia, kg m^2 (see module docstring)
P_FRICTION_RADIUS = 12  # m
N_PARAMS = 13
#: the attributes of a TrueObject that the packed arrays mirror
_PACKED = frozenset({"pose", "velocity", "yaw_rate", "material", "dynamics", "mesh"})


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
    velocity : (3,) float, m/s (xy only); yaw_rate : float, rad/s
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

    def __setattr__(self, name: str, value: object) -> None:
        object.__setattr__(self, name, value)
        if name in _PACKED:
            env = self.__dict__.get("_env")
            if env is not None:
                env._dirty = True

    @property
    def free(self) -> bool:
        return self.dynamics.kind == "free"

    def to_local(self, p: np.ndarray) -> np.ndarray:
        """Site point -> local metres (rigid part only: the mesh is pre-scaled)."""
        return (np.asarray(p, float) - self.pose.translation) @ self.pose.rotation

    def centre(self) -> np.ndarray:
        """Bounding-sphere centre in the site frame."""
        return self.pose.rotation @ self.mesh.centre + self.pose.translation

    def footprint(self) -> tuple[float, float]:
        """Horizontal extents (m) of the mesh's local bounding box (a, b)."""
        lo, hi = self.mesh.tree.box_lo[0], self.mesh.tree.box_hi[0]
        return float(hi[0] - lo[0]), float(hi[1] - lo[1])

    def params(self) -> np.ndarray:
        """Its row of :attr:`Environment.params` (``P_*`` columns)."""
        m = float(self.dynamics.mass_kg or 1.0)
        a, b = self.footprint()
        mat = self.material
        row = np.zeros(N_PARAMS)
        row[P_CENTRE : P_CENTRE + 3] = self.mesh.centre
        row[P_RADIUS] = self.mesh.radius
        row[P_FREE] = 1.0 if self.free else 0.0
        row[P_STIFFNESS] = mat.stiffness
        row[P_DAMPING] = mat.damping
        row[P_STATIC] = mat.static_friction
        row[P_DYNAMIC] = mat.dynamic_friction
        row[P_MASS] = m
        row[P_GROUND] = self.dynamics.ground_friction
        row[P_INERTIA] = m * (a * a + b * b) / 12.0 + 1e-12
        row[P_FRICTION_RADIUS] = (a + b) / 6.0  # ~2/3 of the mean footprint half-size
        return row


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


# -- kernels over the packed arrays (see module docstring) --------------------------------------


@nb.njit(cache=True, nogil=True, inline="always")
def object_centre(pose, params, k):  # pragma: no cover - compiled
    """Bounding-sphere centre of object ``k`` in the site frame: ``R c + t``."""
    r = pose[k]
    c0, c1, c2 = params[k, P_CENTRE], params[k, P_CENTRE + 1], params[k, P_CENTRE + 2]
    return (
        matvec_row(r, 0, c0, c1, c2) + r[9],
        matvec_row(r, 1, c0, c1, c2) + r[10],
        matvec_row(r, 2, c0, c1, c2) + r[11],
    )


@nb.njit(cache=True, nogil=True)
def find_contacts(
    p,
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
    out,
):  # pragma: no cover - compiled
    """Every object the sphere (centre ``p (3,)``, ``radius``) penetrates, into rows of
    ``out (n, 8)``: ``[index, depth, point (3), normal (3)]``; returns how many."""
    found = 0
    local = np.empty(3)
    for k in range(pose.shape[0]):
        cx, cy, cz = object_centre(pose, params, k)
        reach = params[k, P_RADIUS] + radius
        dx, dy, dz = p[0] - cx, p[1] - cy, p[2] - cz
        if dx * dx + dy * dy + dz * dz > reach * reach:
            continue
        r = pose[k]
        qx, qy, qz = p[0] - r[9], p[1] - r[10], p[2] - r[11]
        for i in range(3):  # (p - t) @ R
            local[i] = vecmat_col(r, i, qx, qy, qz)
        query_packed(
            k, local, box_lo, box_hi, left, right, start, count, order, tri, cn, offsets, row
        )
        if row[7] < 0:
            continue
        depth = radius - row[0]
        if depth <= 0.0:
            continue
        o = out[found]
        o[0] = k
        o[1] = depth
        for i in range(3):
            o[2 + i] = matvec_row(r, i, row[1], row[2], row[3]) + r[9 + i]
            o[5 + i] = matvec_row(r, i, row[4], row[5], row[6])
        found += 1
    return found


@nb.njit(cache=True, nogil=True, inline="always")
def point_velocity(pose, params, motion, k, px, py, pz):  # pragma: no cover - compiled
    """Velocity (m/s) of object ``k``'s material point at site point ``p``."""
    if params[k, P_FREE] == 0.0:
        return 0.0, 0.0, 0.0
    cx, cy, _ = object_centre(pose, params, k)
    w = motion[k, 3]
    return motion[k, 0] + w * -(py - cy), motion[k, 1] + w * (px - cx), motion[k, 2] + w * 0.0


@nb.njit(cache=True, nogil=True, inline="always")
def push(pose, params, motion, k, fx, fy, fz, px, py, pz):  # pragma: no cover - compiled
    """Add a force (N) acting at site point ``p`` on object ``k`` for the coming step."""
    if params[k, P_FREE] == 0.0:
        return
    motion[k, 4] += fx
    motion[k, 5] += fy
    motion[k, 6] += fz
    cx, cy, _ = object_centre(pose, params, k)
    motion[k, 7] += (px - cx) * fy - (py - cy) * fx


@nb.njit(cache=True, nogil=True)
def integrate_objects(dt, pose, params, motion, changed):  # pragma: no cover - compiled
    """Advance every free object by ``dt`` under its pushed force and torque and ground
    friction (see module docstring); ``changed[k] = 1`` where its velocity or pose changed."""
    for k in range(pose.shape[0]):
        if params[k, P_FREE] == 0.0:
            continue
        m = params[k, P_MASS]
        mu = params[k, P_GROUND]
        inertia = params[k, P_INERTIA]
        vx0, vy0, vz0, w0 = motion[k, 0], motion[k, 1], motion[k, 2], motion[k, 3]
        vx = vx0 + dt * motion[k, 4] / m
        vy = vy0 + dt * motion[k, 5] / m
        stop = mu * GRAVITY * dt  # the speed friction removes in one step
        speed = math.hypot(vx, vy)
        if speed <= stop:
            vx, vy = 0.0, 0.0
        else:
            f = 1.0 - stop / speed
            vx, vy = vx * f, vy * f
        w = w0 + dt * motion[k, 7] / inertia
        stop_w = mu * m * GRAVITY * params[k, P_FRICTION_RADIUS] * dt / inertia
        w = 0.0 if abs(w) <= stop_w else w - math.copysign(stop_w, w)
        if vx != vx0 or vy != vy0 or vz0 != 0.0 or w != w0:
            changed[k] = 1
        motion[k, 0], motion[k, 1], motion[k, 2], motion[k, 3] = vx, vy, 0.0, w
        for i in range(4, 8):
            motion[k, i] = 0.0
        if w == 0.0 and vx == 0.0 and vy == 0.0:
            continue
        changed[k] = 1
        cx, cy, cz = object_centre(pose, params, k)
        angle = w * dt
        ca, sa = math.cos(angle), math.sin(angle)
        rz = np.array([ca, -sa, 0.0, sa, ca, 0.0, 0.0, 0.0, 1.0])
        r = pose[k]
        rot = r[:9].copy()
        for i in range(3):  # R <- Rz R (numpy's order, see frames)
            for j in range(3):
                acc = rz[3 * i] * rot[j]
                acc = fma(rz[3 * i + 1], rot[3 + j], acc)
                r[3 * i + j] = fma(rz[3 * i + 2], rot[6 + j], acc)
        d0, d1, d2 = r[9] - cx, r[10] - cy, r[11] - cz  # t <- Rz (t - c) + c + v dt
        r[9] = matvec_row(rz, 0, d0, d1, d2) + cx + vx * dt
        r[10] = matvec_row(rz, 1, d0, d1, d2) + cy + vy * dt
        r[11] = matvec_row(rz, 2, d0, d1, d2) + cz + 0.0 * dt


class Environment:
    """The true objects (see module docstring).

    Attributes
    ----------
    objects : list of TrueObject
    meshes : PackedMeshes of their contact meshes
    pose, params, motion : the packed arrays (see module docstring)
    """

    def __init__(self, objects: list[TrueObject]) -> None:
        self.objects = list(objects)
        n = len(self.objects)
        self.pose = np.zeros((n, 12))
        self.params = np.zeros((n, N_PARAMS))
        self.motion = np.zeros((n, 8))
        self.changed = np.zeros(n, np.int64)
        self.meshes = PackedMeshes.from_meshes([])
        self.geometry = self.meshes.arrays()
        self._meshes_of: list[ContactMesh] = []
        self._row = np.empty(ROW)
        self._found = np.empty((max(n, 1), 8))
        for obj in self.objects:
            object.__setattr__(obj, "_env", self)
        self._dirty = True
        self.sync()

    def index(self, name: str) -> int:
        for i, o in enumerate(self.objects):
            if o.name == name:
                return i
        raise KeyError(f"no object {name!r}")

    # -- the packed arrays ------------------------------------------------------------------
    def sync(self) -> None:
        """Repack the objects' attributes if any was set since the last call (cheap if not).
        Pushed forces not yet integrated are kept."""
        if not self._dirty:
            return
        self._dirty = False
        meshes = [o.mesh for o in self.objects]
        if len(meshes) != len(self._meshes_of) or any(
            a is not b for a, b in zip(meshes, self._meshes_of, strict=False)
        ):
            self.meshes = PackedMeshes.from_meshes(meshes)
            self._meshes_of = meshes
            self.geometry = self.meshes.arrays()
        for k, obj in enumerate(self.objects):
            self.pose[k, :9] = obj.pose.rotation.reshape(9)
            self.pose[k, 9:] = obj.pose.translation
            self.params[k] = obj.params()
            self.motion[k, 0:3] = obj.velocity
            self.motion[k, 3] = obj.yaw_rate

    def publish(self) -> None:
        """Give every object the kernels changed (``changed``) its new pose and velocity."""
        for k, flag in enumerate(self.changed.tolist()):
            if not flag:
                continue
            obj = self.objects[k]
            r = self.pose[k]
            pose = Similarity(r[:9].reshape(3, 3).copy(), r[9:].copy(), obj.pose.scale)
            object.__setattr__(obj, "pose", pose)
            object.__setattr__(obj, "velocity", self.motion[k, 0:3].copy())
            object.__setattr__(obj, "yaw_rate", float(self.motion[k, 3]))
        self.changed[:] = 0

    # -- queries and time ---------------------------------------------------------------------
    def contacts(self, p: np.ndarray, radius: float) -> list[Contact]:
        """Every object the sphere (centre ``p``, ``radius``, metres) penetrates."""
        self.sync()
        out = self._found
        n = find_contacts(
            np.asarray(p, float),
            float(radius),
            self.pose,
            self.params,
            *self.geometry,
            self._row,
            out,
        )
        return [
            Contact(int(out[i, 0]), float(out[i, 1]), out[i, 2:5].copy(), out[i, 5:8].copy())
            for i in range(n)
        ]

    def step(self, dt: float) -> None:
        """Move the free objects by ``dt`` under the forces pushed onto them."""
        self.sync()
        integrate_objects(float(dt), self.pose, self.params, self.motion, self.changed)
        self.publish()


__all__ = [
    "GRAVITY",
    "N_PARAMS",
    "Contact",
    "Environment",
    "TrueObject",
    "find_contacts",
    "integrate_objects",
    "object_centre",
    "point_velocity",
    "push",
]
