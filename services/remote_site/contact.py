"""Signed distance to an object's surface, on a certified fine mesh (numba, AABB tree).

The robot touches the *true* objects and the estimator measures against the
*published* ones; both ask the same question - where is the nearest surface
point to ``p``, which side of the surface is ``p`` on, and what is the normal
there - and both get the answer from :class:`ContactMesh`: the object's
NURBS tessellated far finer than any operator tolerance (certified, see
:func:`tessellator.tessellate`), with an AABB tree (:mod:`tessellator.aabb`).

Guarantee. If the mesh M and the surface S are within Hausdorff distance h
(the tessellator's certified ``error_bound``), then for every point p
``|dist(p, M) - dist(p, S)| <= h``: for the nearest point m of M there is a
surface point within h of it, so ``dist(p, S) <= dist(p, M) + h``, and
symmetrically. The unsigned distances returned here are exact on M (the
closest point is exact, :func:`tessellator.aabb.closest_point_single`), so
they are within ``bound`` (:attr:`ContactMesh.bound`, same units) of the
distance to the NURBS; the tests check that against Newton projection onto
the surface (:func:`tessellator.measure.distance_to_surfaces`).

The side (sign) comes from the normal at the closest point, interpolated
from the mesh's exact NURBS vertex normals by barycentric weights: positive
outside (the normals' side). Open surfaces (a table top) are one-sided:
below the plane counts as inside.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba as nb
import numpy as np

from tessellator.aabb import AABBTree, build_aabb_tree, closest_point_single

#: Where the closest-point direction and the interpolated normal differ by more than
#: acos(COS_CREASE) (10 degrees) the point faces a crease: the direction is used.
COS_CREASE = math.cos(math.radians(10.0))
#: Length of one query result row (see _signed_query).
ROW = 17


@nb.njit(cache=True, nogil=True)
def _signed_query(
    p, box_lo, box_hi, left, right, start, count, order, tri, corner_normals, max_dist_sq, out
):  # pragma: no cover - compiled
    """Nearest point of the mesh to ``p``; fills ``out (17,)``:
    [signed distance, cx, cy, cz, nx, ny, nz, triangle, S (3 x 3, row-major)]
    (triangle -1: none within range). ``S = dn/dx`` is the gradient of the
    interpolated unit normal along the surface (a discrete shape operator).

    ``n`` is the outward unit normal at the closest point: the vertex normals
    interpolated there, or, facing a crease, the direction ``(p - c) / |p - c|``
    flipped to the outside.
    """
    d2, cx, cy, cz, t, _ = closest_point_single(
        p, box_lo, box_hi, left, right, start, count, order, tri, max_dist_sq
    )
    if t < 0:
        out[0] = np.inf
        out[7] = -1.0
        return
    ax, ay, az = tri[t, 0, 0], tri[t, 0, 1], tri[t, 0, 2]
    e0x, e0y, e0z = tri[t, 1, 0] - ax, tri[t, 1, 1] - ay, tri[t, 1, 2] - az
    e1x, e1y, e1z = tri[t, 2, 0] - ax, tri[t, 2, 1] - ay, tri[t, 2, 2] - az
    qx, qy, qz = cx - ax, cy - ay, cz - az
    d00 = e0x * e0x + e0y * e0y + e0z * e0z
    d01 = e0x * e1x + e0y * e1y + e0z * e1z
    d11 = e1x * e1x + e1y * e1y + e1z * e1z
    d20 = qx * e0x + qy * e0y + qz * e0z
    d21 = qx * e1x + qy * e1y + qz * e1z
    den = d00 * d11 - d01 * d01
    if den > 0.0:
        wb = (d11 * d20 - d01 * d21) / den
        wc = (d00 * d21 - d01 * d20) / den
    else:
        wb, wc = 0.0, 0.0
    wb = min(max(wb, 0.0), 1.0)
    wc = min(max(wc, 0.0), 1.0 - wb)
    wa = 1.0 - wb - wc
    nx = wa * corner_normals[t, 0, 0] + wb * corner_normals[t, 1, 0] + wc * corner_normals[t, 2, 0]
    ny = wa * corner_normals[t, 0, 1] + wb * corner_normals[t, 1, 1] + wc * corner_normals[t, 2, 1]
    nz = wa * corner_normals[t, 0, 2] + wb * corner_normals[t, 1, 2] + wc * corner_normals[t, 2, 2]
    nl = math.sqrt(nx * nx + ny * ny + nz * nz)
    # gradient of the interpolated normal along the face: dN/dx = sum_j n_j (dw_j/dx)^T
    # with dw/dx = M^-1 [e0; e1] (zero along the face normal), then projected off the
    # normal and divided by |N| (the derivative of N / |N|)
    if den > 0.0 and nl >= 1e-12:
        ib0x = (d11 * e0x - d01 * e1x) / den
        ib0y = (d11 * e0y - d01 * e1y) / den
        ib0z = (d11 * e0z - d01 * e1z) / den
        ic0x = (d00 * e1x - d01 * e0x) / den
        ic0y = (d00 * e1y - d01 * e0y) / den
        ic0z = (d00 * e1z - d01 * e0z) / den
        ia0x, ia0y, ia0z = -ib0x - ic0x, -ib0y - ic0y, -ib0z - ic0z
        ux, uy, uz = nx / nl, ny / nl, nz / nl
        for i in range(3):
            gx = (
                corner_normals[t, 0, i] * ia0x
                + corner_normals[t, 1, i] * ib0x
                + corner_normals[t, 2, i] * ic0x
            )
            gy = (
                corner_normals[t, 0, i] * ia0y
                + corner_normals[t, 1, i] * ib0y
                + corner_normals[t, 2, i] * ic0y
            )
            gz = (
                corner_normals[t, 0, i] * ia0z
                + corner_normals[t, 1, i] * ib0z
                + corner_normals[t, 2, i] * ic0z
            )
            out[8 + 3 * i] = gx
            out[9 + 3 * i] = gy
            out[10 + 3 * i] = gz
        for j in range(3):  # (I - u u^T) G / |N|, column j
            dot_j = ux * out[8 + j] + uy * out[11 + j] + uz * out[14 + j]
            out[8 + j] = (out[8 + j] - ux * dot_j) / nl
            out[11 + j] = (out[11 + j] - uy * dot_j) / nl
            out[14 + j] = (out[14 + j] - uz * dot_j) / nl
    else:
        for i in range(9):
            out[8 + i] = 0.0
    if nl < 1e-12:  # opposite corner normals: the face normal decides
        nx = e0y * e1z - e0z * e1y
        ny = e0z * e1x - e0x * e1z
        nz = e0x * e1y - e0y * e1x
        nl = math.sqrt(nx * nx + ny * ny + nz * nz) + 1e-300
    nx, ny, nz = nx / nl, ny / nl, nz / nl
    rx, ry, rz = p[0] - cx, p[1] - cy, p[2] - cz
    dist = math.sqrt(d2)
    dot = rx * nx + ry * ny + rz * nz
    side = 1.0 if dot >= 0.0 else -1.0
    # On a smooth part the interpolated normal is the better surface normal (a facet's
    # own normal is off by ~ edge / radius); at a crease of the surface (where the two
    # disagree by more than ~10 degrees) the direction to the closest point is the
    # contact's true normal.
    if dist > 0.0 and abs(dot) < COS_CREASE * dist:
        nx, ny, nz = side * rx / dist, side * ry / dist, side * rz / dist
    out[0] = side * dist
    out[1], out[2], out[3] = cx, cy, cz
    out[4], out[5], out[6] = nx, ny, nz
    out[7] = t


@nb.njit(cache=True, nogil=True)
def _signed_many(
    points, box_lo, box_hi, left, right, start, count, order, tri, corner_normals
):  # pragma: no cover - compiled
    n = points.shape[0]
    res = np.empty((n, ROW))
    row = np.empty(ROW)
    for i in range(n):
        _signed_query(
            points[i],
            box_lo,
            box_hi,
            left,
            right,
            start,
            count,
            order,
            tri,
            corner_normals,
            np.inf,
            row,
        )
        res[i] = row
    return res


@nb.njit(cache=True, nogil=True, inline="always")
def packed_mesh(
    k, box_lo, box_hi, left, right, start, count, order, tri, corner_normals, offsets
):  # pragma: no cover - compiled
    """Mesh ``k`` of a :class:`PackedMeshes` (its arrays, in :meth:`PackedMeshes.arrays`
    order): its own tree's arrays (views), in :func:`_signed_query`'s order."""
    n0, n1, o0, o1 = offsets[k, 0], offsets[k, 1], offsets[k, 2], offsets[k, 3]
    t0, t1 = offsets[k, 4], offsets[k, 5]
    return (
        box_lo[n0:n1],
        box_hi[n0:n1],
        left[n0:n1],
        right[n0:n1],
        start[n0:n1],
        count[n0:n1],
        order[o0:o1],
        tri[t0:t1],
        corner_normals[t0:t1],
    )


@nb.njit(cache=True, nogil=True)
def query_packed(
    k, p, box_lo, box_hi, left, right, start, count, order, tri, corner_normals, offsets, out
):  # pragma: no cover - compiled
    """:func:`_signed_query` (no distance limit) of local point ``p`` against mesh ``k`` of a
    :class:`PackedMeshes` (its arrays, in :meth:`PackedMeshes.arrays` order); fills ``out``."""
    lo, hi, le, ri, st, co, od, tr, cn = packed_mesh(
        k, box_lo, box_hi, left, right, start, count, order, tri, corner_normals, offsets
    )
    _signed_query(p, lo, hi, le, ri, st, co, od, tr, cn, np.inf, out)


@dataclass(frozen=True)
class ContactMesh:
    """A fine mesh with its tree, in local coordinates multiplied by ``unit`` (see module doc).

    Attributes
    ----------
    tree : AABBTree over the scaled vertices
    corner_normals : (m, 3, 3) float, unit vertex normals at each triangle's corners
    bound : float, certified Hausdorff distance to the NURBS, in the scaled units
    centre, radius : bounding sphere of the mesh (scaled units)
    """

    tree: AABBTree
    corner_normals: np.ndarray
    bound: float
    centre: np.ndarray
    radius: float

    @classmethod
    def from_mesh(
        cls,
        vertices: np.ndarray,
        faces: np.ndarray,
        normals: np.ndarray,
        bound: float,
        unit: float = 1.0,
    ) -> ContactMesh:
        """Build from a mesh (``vertices (n, 3)``, ``faces (m, 3)``, unit ``normals (n, 3)``)
        in local units; everything is multiplied by ``unit`` (e.g. metres per local unit)."""
        v = np.ascontiguousarray(vertices, np.float64) * float(unit)
        f = np.ascontiguousarray(faces, np.int64)
        tree = build_aabb_tree(v, f)
        vn = np.asarray(normals, np.float64)
        vn = vn / np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-300)
        cn = np.ascontiguousarray(vn[f])
        lo, hi = v.min(axis=0), v.max(axis=0)
        centre = 0.5 * (lo + hi)
        radius = float(np.max(np.linalg.norm(v - centre, axis=1)))
        return cls(tree, cn, float(bound) * float(unit), centre, radius)

    def __deepcopy__(self, memo: dict) -> ContactMesh:
        # immutable (nothing writes into its arrays): copies share it, e.g. the trials'
        # deep copies of one template site
        return self

    def query(self, p: np.ndarray, out: np.ndarray, max_distance: float = math.inf) -> np.ndarray:
        """Signed distance etc. of one local point ``p (3,)`` into ``out (ROW,)`` (see
        :func:`_signed_query`); returns ``out``."""
        t = self.tree
        _signed_query(
            p,
            t.box_lo,
            t.box_hi,
            t.left,
            t.right,
            t.start,
            t.count,
            t.order,
            t.triangles,
            self.corner_normals,
            max_distance * max_distance,
            out,
        )
        return out

    def query_many(
        self, points: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """For local ``points (n, 3)``: signed distance ``(n,)``, closest point ``(n, 3)``,
        outward unit normal ``(n, 3)`` and normal gradient ``(n, 3, 3)`` there."""
        t = self.tree
        pts = np.ascontiguousarray(points, np.float64).reshape(-1, 3)
        res = _signed_many(
            pts,
            t.box_lo,
            t.box_hi,
            t.left,
            t.right,
            t.start,
            t.count,
            t.order,
            t.triangles,
            self.corner_normals,
        )
        return res[:, 0], res[:, 1:4], res[:, 4:7], res[:, 8:17].reshape(-1, 3, 3)


@dataclass(frozen=True)
class PackedMeshes:
    """Several :class:`ContactMesh` trees in one set of arrays, for kernels that loop over
    objects (one call with a few arrays instead of one call per object): mesh ``k`` is
    the slices ``offsets[k] = (node from, to, order from, to, triangle from, to)``; each
    slice is that mesh's own tree, unchanged (node and triangle indices are relative to
    its slices), so :func:`query_packed` gives exactly :meth:`ContactMesh.query`."""

    box_lo: np.ndarray
    box_hi: np.ndarray
    left: np.ndarray
    right: np.ndarray
    start: np.ndarray
    count: np.ndarray
    order: np.ndarray
    triangles: np.ndarray
    corner_normals: np.ndarray
    offsets: np.ndarray  # (n, 6) int64

    @classmethod
    def from_meshes(cls, meshes: list[ContactMesh]) -> PackedMeshes:
        trees = [m.tree for m in meshes]
        offsets = np.zeros((len(meshes), 6), np.int64)
        n = o = t = 0
        for k, tree in enumerate(trees):
            dn, do, dt = tree.left.shape[0], tree.order.shape[0], tree.triangles.shape[0]
            offsets[k] = (n, n + dn, o, o + do, t, t + dt)
            n, o, t = n + dn, o + do, t + dt

        def cat(parts: list[np.ndarray], empty: np.ndarray) -> np.ndarray:
            return np.ascontiguousarray(np.concatenate(parts)) if parts else empty

        f3, f33, i1 = np.zeros((0, 3)), np.zeros((0, 3, 3)), np.zeros(0, np.int64)
        return cls(
            cat([tr.box_lo for tr in trees], f3),
            cat([tr.box_hi for tr in trees], f3),
            cat([tr.left for tr in trees], i1),
            cat([tr.right for tr in trees], i1),
            cat([tr.start for tr in trees], i1),
            cat([tr.count for tr in trees], i1),
            cat([tr.order for tr in trees], i1),
            cat([tr.triangles for tr in trees], f33),
            cat([m.corner_normals for m in meshes], f33),
            offsets,
        )

    def arrays(self) -> tuple[np.ndarray, ...]:
        """The arrays in :func:`query_packed`'s order (after ``k, p``; before ``out``)."""
        return (
            self.box_lo,
            self.box_hi,
            self.left,
            self.right,
            self.start,
            self.count,
            self.order,
            self.triangles,
            self.corner_normals,
            self.offsets,
        )

    def __deepcopy__(self, memo: dict) -> PackedMeshes:
        return self  # immutable, like ContactMesh


__all__ = ["ContactMesh", "PackedMeshes", "packed_mesh", "query_packed"]
