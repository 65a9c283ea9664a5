"""Similarity transforms: where an object is, in the site frame (metres).

An object's surfaces live in their own *local* coordinates (surface / model
units, before ``scale``). A :class:`Similarity` places them in the site frame::

    x_site = scale * rotation @ x_local + translation        # metres

``scale`` therefore includes the unit change: ``object scale * metres per
model unit``. The wire carries poses in model units in the scene frame; the
one conversion is :meth:`Similarity.from_scene` / :meth:`Similarity.to_scene`
(through :class:`protocol.units.WorkspaceMapping`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numba as nb
import numpy as np
from llvmlite import ir
from numba.core import cgutils, types
from numba.core.extending import intrinsic

from protocol.rotation import matrix_to_quaternion, quaternion_to_matrix
from protocol.scene import PoseModel
from protocol.units import WorkspaceMapping

# the one quaternion <-> matrix conversion (protocol.rotation), under the site's short names
quat_to_matrix = quaternion_to_matrix
matrix_to_quat = matrix_to_quaternion


@intrinsic
def _fma(typingctx, a, b, c):  # pragma: no cover - compiled
    """``a * b + c`` rounded once (LLVM's fma)."""
    sig = types.float64(types.float64, types.float64, types.float64)

    def codegen(context, builder, signature, args):
        double = ir.DoubleType()
        fnty = ir.FunctionType(double, [double, double, double])
        fn = cgutils.get_or_insert_function(builder.module, fnty, "llvm.fma.f64")
        return builder.call(fn, args)

    return sig, codegen


@nb.njit(cache=True, nogil=True, inline="always")
def fma(a, b, c):  # pragma: no cover - compiled
    """``a * b + c`` with one rounding."""
    return _fma(float(a), float(b), float(c))


# Kernels do 3 x 3 products in scalars, in the order numpy's (OpenBLAS, x86-64) products
# of C-ordered arrays use, so they give the numpy code's results bit for bit (measured:
# tests/test_remote_site_kernels.py); any other order would be as accurate, within an ulp.


@nb.njit(cache=True, nogil=True, inline="always")
def matvec_row(m, i, x0, x1, x2):  # pragma: no cover - compiled
    """Row ``i`` of ``M @ x`` for ``M`` flat ``(9,)`` row-major (numpy's order)."""
    return fma(m[3 * i + 2], x2, fma(m[3 * i], x0, m[3 * i + 1] * x1))


@nb.njit(cache=True, nogil=True, inline="always")
def vecmat_col(m, j, x0, x1, x2):  # pragma: no cover - compiled
    """Column ``j`` of ``x @ M`` (= ``M.T @ x``) for ``M`` flat ``(9,)`` row-major."""
    return x0 * m[j] + x1 * m[3 + j] + x2 * m[6 + j]


def rotation_vector_matrix(v: np.ndarray) -> np.ndarray:
    """(3, 3) rotation by angle |v| (radians) about v (Rodrigues)."""
    v = np.asarray(v, float)
    angle = float(np.linalg.norm(v))
    if angle < 1e-15:
        return np.eye(3)
    k = v / angle
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(angle) * kx + (1 - math.cos(angle)) * (kx @ kx)


def matrix_rotation_vector(r: np.ndarray) -> np.ndarray:
    """Inverse of :func:`rotation_vector_matrix` (angle in [0, pi])."""
    c = min(1.0, max(-1.0, (np.trace(r) - 1.0) / 2.0))
    angle = math.acos(c)
    if angle < 1e-12:
        return 0.5 * np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    if angle > math.pi - 1e-6:
        # near pi: the axis is the eigenvector of eigenvalue 1
        w, vecs = np.linalg.eigh(0.5 * (r + r.T))
        axis = vecs[:, int(np.argmax(w))]
        return axis * angle
    axis = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]]) / (
        2 * math.sin(angle)
    )
    return axis * angle


@dataclass(frozen=True)
class Similarity:
    """``x -> scale * rotation @ x + translation`` (see module docstring)."""

    rotation: np.ndarray = field(default_factory=lambda: np.eye(3))
    translation: np.ndarray = field(default_factory=lambda: np.zeros(3))
    scale: float = 1.0

    def apply(self, points: np.ndarray) -> np.ndarray:
        """Local points ``(..., 3)`` -> outer frame."""
        return self.scale * (np.asarray(points, float) @ self.rotation.T) + self.translation

    def inverse_apply(self, points: np.ndarray) -> np.ndarray:
        """Outer-frame points ``(..., 3)`` -> local."""
        return ((np.asarray(points, float) - self.translation) @ self.rotation) / self.scale

    def apply_direction(self, vectors: np.ndarray) -> np.ndarray:
        """Rotate local directions (no scale, no translation)."""
        return np.asarray(vectors, float) @ self.rotation.T

    def compose(self, inner: Similarity) -> Similarity:
        """``self ∘ inner``: first ``inner``, then ``self``."""
        return Similarity(
            self.rotation @ inner.rotation,
            self.apply(inner.translation),
            self.scale * inner.scale,
        )

    def inverse(self) -> Similarity:
        rt = self.rotation.T
        return Similarity(rt, -(rt @ self.translation) / self.scale, 1.0 / self.scale)

    @property
    def quaternion(self) -> np.ndarray:
        return matrix_to_quat(self.rotation)

    def displacement(self, other: Similarity, points: np.ndarray) -> float:
        """Largest distance a local point of ``points (n, 3)`` moves from ``self`` to ``other``."""
        return float(np.max(np.linalg.norm(self.apply(points) - other.apply(points), axis=-1)))

    @classmethod
    def from_scene(cls, pose: PoseModel, scale: float, mapping: WorkspaceMapping) -> Similarity:
        """A scene pose (model units) and object scale -> site frame (metres)."""
        return cls(
            pose.rotation_matrix(),
            np.asarray(mapping.point_to_metres(np.asarray(pose.position)), float),
            float(scale) * mapping.metres_per_model_unit,
        )

    def to_scene(self, mapping: WorkspaceMapping) -> tuple[PoseModel, float]:
        """The scene pose (model units) and object scale of this transform."""
        position = mapping.point_to_model(self.translation)
        pose = PoseModel(
            position=tuple(float(x) for x in position),
            orientation=tuple(float(x) for x in self.quaternion),
        )
        return pose, self.scale / mapping.metres_per_model_unit


__all__ = [
    "Similarity",
    "fma",
    "matvec_row",
    "vecmat_col",
    "matrix_rotation_vector",
    "matrix_to_quat",
    "quat_to_matrix",
    "rotation_vector_matrix",
]
