"""The haptic world: rigid objects, each a mesh (with its AABB tree) + pose + material.

Units: everything here is SI. A mesh arrives in model units and is converted
*once*, when its :class:`ObjectGeometry` is built, through
:mod:`protocol.units` (``scale * vertices`` model units -> metres, in the
object's own frame). Poses place objects in the device frame (metres); the
device workspace centre is the origin.

For the kernels the world is two small tables, updated in place:

* ``table (K, TABLE_WIDTH) int64`` - addresses and sizes of every object's
  arrays (:func:`operator_client.collision.geometry_row`);
* ``frames (K, FRAME_WIDTH) float64`` - rotation, translation and material.

The world holds a reference to every geometry whose addresses are in the
table, so the arrays stay alive while kernels may read them.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, fields

import numpy as np

from operator_client.collision import (
    ARRAY_FIELDS,
    NODE_WIDTH,
    TABLE_WIDTH,
    geometry_row,
    pack_nodes,
)
from protocol.codec import validate
from protocol.rotation import matrix_to_quaternion, quaternion_to_matrix
from protocol.scene import MaterialModel, PoseModel, SceneModel
from protocol.units import WorkspaceMapping
from tessellator.aabb import build_aabb_tree
from tessellator.mesh import Mesh

# frames columns
F_ROT = 0  # 9 values, row-major, object -> world
F_POS = 9  # 3 values, metres
F_STIFFNESS = 12
F_DAMPING = 13
F_STATIC = 14
F_DYNAMIC = 15
F_SHADING = 16
F_PRESENT = 17
FRAME_WIDTH = 18


@dataclass(frozen=True)
class Material:
    """Stiffness (N/m), normal damping (N s/m), friction coefficients, force shading.

    The rules are the scene format's, :class:`protocol.scene.MaterialModel` (one
    set of limits for files, the wire and the haptic world): a bad value raises
    :class:`protocol.ProtocolError` (a ``ValueError``) naming the field and the limit.
    """

    stiffness: float
    damping: float = 0.0
    static_friction: float = 0.0
    dynamic_friction: float = 0.0
    force_shading: bool = True

    def __post_init__(self) -> None:
        validate(MaterialModel, {f.name: getattr(self, f.name) for f in fields(self)})

    @classmethod
    def from_model(cls, m: MaterialModel) -> Material:
        return cls(m.stiffness, m.damping, m.static_friction, m.dynamic_friction, m.force_shading)


@dataclass(frozen=True)
class Pose:
    """Rigid transform object -> world: ``x_world = rotation @ x_object + translation`` (m)."""

    rotation: np.ndarray = field(default_factory=lambda: np.eye(3))
    translation: np.ndarray = field(default_factory=lambda: np.zeros(3))

    @classmethod
    def from_quaternion(cls, quaternion: Sequence[float], translation: Sequence[float]) -> Pose:
        """Quaternion (w, x, y, z) and translation in metres."""
        return cls(quaternion_to_matrix(quaternion), np.asarray(translation, float))

    @classmethod
    def from_scene(cls, pose: PoseModel, mapping: WorkspaceMapping) -> Pose:
        """A scene pose (model units) in the device frame (metres)."""
        return cls(pose.rotation_matrix(), mapping.point_to_metres(np.asarray(pose.position)))

    @property
    def quaternion(self) -> np.ndarray:
        return matrix_to_quaternion(self.rotation)

    def apply(self, points: np.ndarray) -> np.ndarray:
        """Object-frame points ``(..., 3)`` -> world."""
        return np.asarray(points) @ self.rotation.T + self.translation

    def inverse_apply(self, points: np.ndarray) -> np.ndarray:
        """World points ``(..., 3)`` -> object frame."""
        return (np.asarray(points) - self.translation) @ self.rotation

    def interpolate(self, other: Pose, alpha: float) -> Pose:
        """``alpha`` of the way to ``other``: translation lerp, rotation slerp."""
        alpha = min(max(alpha, 0.0), 1.0)
        q0, q1 = self.quaternion, other.quaternion
        dot = float(q0 @ q1)
        if dot < 0:
            q1, dot = -q1, -dot
        if dot > 0.9995:
            q = q0 + alpha * (q1 - q0)
        else:
            theta = math.acos(dot)
            q = (math.sin((1 - alpha) * theta) * q0 + math.sin(alpha * theta) * q1) / math.sin(
                theta
            )
        t = self.translation + alpha * (other.translation - self.translation)
        return Pose(quaternion_to_matrix(q), t)

    def displacement(self, other: Pose, point: np.ndarray) -> float:
        """How far a point rigidly attached to the object moves from ``self`` to ``other``."""
        local = self.inverse_apply(point)
        return float(np.linalg.norm(other.apply(local) - np.asarray(point)))


#: the tree's arrays, in :func:`collision.pack_nodes` argument order
_TREE_FIELDS = (
    "box_lo",
    "box_hi",
    "left",
    "right",
    "start",
    "count",
    "tri",
    "face_normals",
    "order",
)


class ObjectGeometry:
    """One mesh in its object frame, in metres, with everything the kernels read.

    Attributes
    ----------
    arrays : dict of C-contiguous arrays named as :data:`collision.ARRAY_FIELDS`:
        ``tri (m, 3, 3)``, ``face_normals (m, 3)``, ``corner_normals (m, 3, 3)``,
        tree ``box_lo, box_hi (k, 3)``, ``left, right, start, count (k,)``, ``order (m,)``,
        and the same tree packed, ``nodes (k, NODE_WIDTH)`` (:func:`collision.pack_nodes`,
        built here when not given).
        :meth:`from_mesh` stores the triangles in leaf order (``order`` the identity), so
        a triangle index is not the mesh's face index.
    row : (TABLE_WIDTH,) int64, the geometry-table row (addresses into ``arrays``)
    """

    def __init__(self, arrays: dict[str, np.ndarray], info: dict | None = None) -> None:
        if "nodes" not in arrays and all(k in arrays for k in ARRAY_FIELDS if k != "nodes"):
            arrays = {**arrays, "nodes": pack_nodes(*(arrays[k] for k in _TREE_FIELDS))}
        missing = [k for k in ARRAY_FIELDS if k not in arrays]
        if missing:
            raise ValueError(f"geometry: missing arrays {', '.join(missing)}")
        m = arrays["tri"].shape[0]
        k = arrays["left"].shape[0]
        shapes = {
            "tri": (m, 3, 3),
            "face_normals": (m, 3),
            "corner_normals": (m, 3, 3),
            "box_lo": (k, 3),
            "box_hi": (k, 3),
            "left": (k,),
            "right": (k,),
            "start": (k,),
            "count": (k,),
            "order": (m,),
            "nodes": (k, NODE_WIDTH),
        }
        for key, shape in shapes.items():
            if arrays[key].shape != shape:
                raise ValueError(f"geometry: {key} has shape {arrays[key].shape}, expected {shape}")
        if m == 0:
            raise ValueError("geometry: the mesh has no triangles")
        self.arrays = {key: arrays[key] for key in ARRAY_FIELDS}
        self.info = dict(info or {})
        self.row = geometry_row(self.arrays)

    @classmethod
    def from_mesh(
        cls,
        vertices: np.ndarray,
        faces: np.ndarray,
        normals: np.ndarray | None,
        metres: float,
        info: dict | None = None,
    ) -> ObjectGeometry:
        """Build from a mesh in model units.

        Parameters
        ----------
        vertices : (n, 3) float, model units (object frame)
        faces : (m, 3) int, counter-clockwise seen from outside
        normals : (n, 3) float unit vertex normals, or None (face normals are used)
        metres : metres per model unit for this object (scale * mapping), see
            :func:`geometry_from_mesh`
        """
        v = np.ascontiguousarray(vertices, np.float64) * float(metres)
        f = np.ascontiguousarray(faces, np.int64)
        if f.ndim != 2 or f.shape[1] != 3 or f.shape[0] == 0:
            raise ValueError(f"faces: must be (m, 3) with m >= 1, got {list(f.shape)}")
        if int(f.min()) < 0 or int(f.max()) >= v.shape[0]:
            raise ValueError("faces: index out of range")
        tri = v[f]
        cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        area2 = np.linalg.norm(cross, axis=1)
        longest = np.max(np.linalg.norm(tri - np.roll(tri, 1, axis=1), axis=2), axis=1)
        # zero-area slivers add nothing their neighbours' edges do not already cover
        keep = area2 > 1e-12 * np.maximum(longest, 1e-300) ** 2
        if not np.any(keep):
            raise ValueError("faces: every triangle has zero area")
        f = f[keep]
        tree = build_aabb_tree(v, f)
        order_faces = f  # tree.triangles is in this face order
        fn = cross[keep] / area2[keep, None]
        if normals is None:
            cn = np.repeat(fn[:, None, :], 3, axis=1)
        else:
            vn = np.asarray(normals, np.float64)
            length = np.linalg.norm(vn, axis=1, keepdims=True)
            vn = np.where(length > 1e-12, vn / np.maximum(length, 1e-300), 0.0)
            cn = vn[order_faces]
            bad = np.linalg.norm(cn, axis=2) < 0.5
            cn[bad] = np.broadcast_to(fn[:, None, :], cn.shape)[bad]
        # the triangles are stored in the tree's leaf order (``order`` is then the identity):
        # a leaf's triangles, and the leaves of one subtree, are neighbours in memory, so
        # a query near the surface touches a few cache lines instead of one per triangle
        # (a haptic tick's first query in a new part of a 1M-triangle mesh is cache-cold)
        leaf = tree.order
        arrays = {
            "tri": np.ascontiguousarray(tree.triangles[leaf]),
            "face_normals": np.ascontiguousarray(fn[leaf]),
            "corner_normals": np.ascontiguousarray(cn[leaf]),
            "box_lo": tree.box_lo,
            "box_hi": tree.box_hi,
            "left": tree.left,
            "right": tree.right,
            "start": tree.start,
            "count": tree.count,
            "order": np.arange(leaf.shape[0], dtype=np.int64),
        }
        return cls(arrays, info)

    @property
    def triangles(self) -> int:
        return int(self.arrays["tri"].shape[0])

    @property
    def nbytes(self) -> int:
        return int(sum(a.nbytes for a in self.arrays.values()))

    @property
    def bounds(self) -> np.ndarray:
        """(2, 3) box of the mesh in the object frame (metres)."""
        return np.stack([self.arrays["box_lo"][0], self.arrays["box_hi"][0]])


def geometry_from_mesh(mesh: Mesh, scale: float, mapping: WorkspaceMapping) -> ObjectGeometry:
    """:class:`ObjectGeometry` of a :class:`tessellator.Mesh` (model units) scaled by
    ``scale``; the one model-units -> metres step.

    A mesh off the wire (:class:`protocol.mesh.MeshModel`) becomes a ``Mesh`` first,
    with :meth:`tessellator.Mesh.from_model`.
    """
    if not isinstance(mesh, Mesh):
        raise TypeError(
            f"geometry_from_mesh: expected a tessellator.Mesh, got {type(mesh).__name__} "
            "(convert a protocol.mesh.MeshModel with Mesh.from_model)"
        )
    metres = float(mapping.length_to_metres(float(scale)))
    info = {
        k: mesh.stats[k] for k in ("eps", "error_bound", "method", "triangles") if k in mesh.stats
    }
    info["metres_per_unit"] = metres
    return ObjectGeometry.from_mesh(mesh.vertices, mesh.faces, mesh.normals, metres, info)


@dataclass
class WorldObject:
    name: str
    pose: Pose
    material: Material
    geometry: ObjectGeometry | None = None


class World:
    """Objects and the two kernel tables (see module docstring)."""

    def __init__(self, objects: Sequence[WorldObject]) -> None:
        if not objects:
            raise ValueError("world: at least one object is needed")
        self.objects = list(objects)
        k = len(self.objects)
        self.table = np.zeros((k, TABLE_WIDTH), np.int64)
        self.frames = np.zeros((k, FRAME_WIDTH), np.float64)
        for i, obj in enumerate(self.objects):
            self.write_pose_row(i, obj.pose)
            self._write_material(i, obj.material)
            self.set_geometry(i, obj.geometry)

    @classmethod
    def from_scene(
        cls, scene: SceneModel, geometries: Sequence[ObjectGeometry | None] | None = None
    ) -> World:
        """Objects of a scene (poses and materials), with geometry where given."""
        geometries = list(geometries) if geometries is not None else [None] * len(scene.objects)
        objs = [
            WorldObject(
                o.name, Pose.from_scene(o.pose, scene.workspace), Material.from_model(o.material), g
            )
            for o, g in zip(scene.objects, geometries, strict=True)
        ]
        return cls(objs)

    @classmethod
    def from_meshes(
        cls,
        meshes: Sequence,
        materials: Sequence[Material] | Material | None = None,
        poses: Sequence[Pose] | None = None,
        metres: float = 1.0,
    ) -> World:
        """A world of :class:`tessellator.Mesh` objects (vertices times ``metres`` = m);
        default material 1000 N/m, no friction; default pose identity."""
        n = len(meshes)
        if materials is None or isinstance(materials, Material):
            materials = [materials or Material(1000.0)] * n
        poses = list(poses) if poses is not None else [Pose() for _ in range(n)]
        return cls(
            [
                WorldObject(
                    f"object{i}",
                    pose,
                    mat,
                    ObjectGeometry.from_mesh(m.vertices, m.faces, m.normals, metres),
                )
                for i, (m, mat, pose) in enumerate(zip(meshes, materials, poses, strict=True))
            ]
        )

    def __len__(self) -> int:
        return len(self.objects)

    def index(self, name: str) -> int:
        for i, o in enumerate(self.objects):
            if o.name == name:
                return i
        raise KeyError(f"no object {name!r}")

    @property
    def missing(self) -> list[str]:
        """Names of objects that have no mesh yet."""
        return [o.name for o in self.objects if o.geometry is None]

    @property
    def complete(self) -> bool:
        """Every object has a mesh (``not missing`` without building a list: read per tick;
        kept by :meth:`set_geometry`, the one place a mesh changes)."""
        return self._absent == 0

    def set_geometry(self, k: int, geometry: ObjectGeometry | None) -> ObjectGeometry | None:
        """Swap object ``k``'s mesh (O(1): one table row); returns the old one.

        The old geometry's arrays may be freed once no kernel runs (the haptic
        loop is single-threaded, so: after this call returns).
        """
        old = self.objects[k].geometry
        self.objects[k].geometry = geometry
        self._absent = sum(o.geometry is None for o in self.objects)
        if geometry is None:
            self.frames[k, F_PRESENT] = 0.0
            self.table[k] = 0
        else:
            self.table[k] = geometry.row
            self.frames[k, F_PRESENT] = 1.0
        return old

    def set_pose(self, k: int, pose: Pose) -> None:
        self.objects[k].pose = pose
        self.write_pose_row(k, pose)

    def set_material(self, k: int, material: Material) -> None:
        self.objects[k].material = material
        self._write_material(k, material)

    def write_pose_row(self, k: int, pose: Pose) -> None:
        """Write ``pose`` into the kernel table only (the object keeps its pose)."""
        r = np.asarray(pose.rotation, np.float64)
        t = np.asarray(pose.translation, np.float64)
        if (
            r.shape != (3, 3)
            or t.shape != (3,)
            or not (np.all(np.isfinite(r)) and np.all(np.isfinite(t)))
        ):
            raise ValueError("pose: rotation must be a finite (3, 3) and translation a finite (3,)")
        self.frames[k, F_ROT : F_ROT + 9] = r.ravel()
        self.frames[k, F_POS : F_POS + 3] = t

    def _write_material(self, k: int, m: Material) -> None:
        self.frames[k, F_STIFFNESS] = m.stiffness
        self.frames[k, F_DAMPING] = m.damping
        self.frames[k, F_STATIC] = m.static_friction
        self.frames[k, F_DYNAMIC] = m.dynamic_friction
        self.frames[k, F_SHADING] = 1.0 if m.force_shading else 0.0

    def world_bounds(self, k: int) -> np.ndarray:
        """(2, 3) axis-aligned box of object ``k`` in the world (metres)."""
        geom = self.objects[k].geometry
        if geom is None:
            raise ValueError(f"object {self.objects[k].name!r} has no mesh")
        lo, hi = geom.bounds
        corners = np.array(
            [[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])]
        )
        w = self.objects[k].pose.apply(corners)
        return np.stack([w.min(axis=0), w.max(axis=0)])
