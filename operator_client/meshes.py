"""Simple polyhedral meshes with sharp features (boxes, plates, rooms) for tests and demos.

The study shapes are smooth NURBS surfaces (``tessellator.shapes``); these are
the opposite case the proxy must also handle: sharp convex edges and vertices,
thin plates, and (with ``inward=True``) concave corners. Faces are split into
``divisions x divisions`` quads so edges are not only at the box's rims.
Vertices are not shared between faces, so every vertex normal is its face's
normal (flat shading on each face, no smoothing across the edges).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from tessellator.mesh import Mesh


def box(
    half_extents: Sequence[float],
    center: Sequence[float] = (0.0, 0.0, 0.0),
    divisions: int = 1,
    inward: bool = False,
) -> Mesh:
    """Axis-aligned box.

    Parameters
    ----------
    half_extents : (3,) half sizes along x, y, z (any length unit)
    center : (3,)
    divisions : quads per face side (>= 1)
    inward : normals and winding point into the box (the inside of a room)

    Returns
    -------
    Mesh with ``12 * divisions**2`` triangles, counter-clockwise seen from the
    side the normals point to.
    """
    h = np.asarray(half_extents, dtype=np.float64)
    c = np.asarray(center, dtype=np.float64)
    if h.shape != (3,) or np.any(h <= 0):
        raise ValueError("half_extents: three positive numbers")
    if divisions < 1:
        raise ValueError("divisions: must be >= 1")
    verts, faces, norms = [], [], []
    s = np.linspace(-1.0, 1.0, divisions + 1)
    uu, vv = np.meshgrid(s, s, indexing="ij")
    offset = 0
    for axis in range(3):
        for sign in (-1.0, 1.0):
            n = np.zeros(3)
            n[axis] = sign
            a, b = (axis + 1) % 3, (axis + 2) % 3
            # (a, b, axis) is a right-handed cycle, so e_a x e_b = e_axis
            pts = np.zeros((divisions + 1, divisions + 1, 3))
            pts[..., axis] = sign
            pts[..., a] = uu
            pts[..., b] = vv
            pts = pts * h + c
            idx = np.arange((divisions + 1) ** 2).reshape(divisions + 1, divisions + 1) + offset
            q00, q10 = idx[:-1, :-1], idx[1:, :-1]
            q11, q01 = idx[1:, 1:], idx[:-1, 1:]
            t1 = np.stack([q00, q10, q11], -1).reshape(-1, 3)
            t2 = np.stack([q00, q11, q01], -1).reshape(-1, 3)
            f = np.concatenate([t1, t2])
            outward_sign = sign * (-1.0 if inward else 1.0)
            if outward_sign < 0:  # winding gives +e_axis; flip to match the normal
                f = f[:, ::-1]
            verts.append(pts.reshape(-1, 3))
            faces.append(f)
            norms.append(np.tile(n * (-1.0 if inward else 1.0), (pts.shape[0] * pts.shape[1], 1)))
            offset += pts.shape[0] * pts.shape[1]
    v = np.concatenate(verts)
    f = np.concatenate(faces).astype(np.int64)
    nrm = np.concatenate(norms)
    return Mesh(v, f, nrm, {"triangles": int(f.shape[0]), "vertices": int(v.shape[0])})


def plate(size: float, thickness: float, center: Sequence[float] = (0.0, 0.0, 0.0)) -> Mesh:
    """Square plate ``size x size x thickness`` lying in the xy plane."""
    return box((size / 2, size / 2, thickness / 2), center)
