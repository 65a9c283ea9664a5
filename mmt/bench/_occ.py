"""OpenCASCADE's ``BRepMesh_IncrementalMesh`` on our NURBS surfaces (benchmark baseline only).

Needs the optional ``cadquery-ocp`` wheel (``pip install '.[occ]'``); nothing else in
the project imports OCP. OCC checks its deflection at sample points (triangle
centroids, edge midpoints), so its meshes carry no bound: the benchmark
measures their real error with the same meter as ours.
"""

from __future__ import annotations

import time

import numpy as np

from tessellator.surface import NurbsSurface

HELP = "(helper module of bench tessellate; not a benchmark of its own)"


def available() -> bool:
    try:
        import OCP.BRepMesh  # noqa: F401
    except ImportError:
        return False
    return True


def _bspline_face(s: NurbsSurface):
    from OCP.BRepBuilderAPI import BRepBuilderAPI_MakeFace
    from OCP.Geom import Geom_BSplineSurface
    from OCP.gp import gp_Pnt
    from OCP.OCP import collections as occ

    nu, nv = s.shape
    poles = occ.Array2_gp_Pnt(1, nu, 1, nv)
    weights = occ.Array2_double(1, nu, 1, nv)
    for i in range(nu):
        for j in range(nv):
            poles.SetValue(i + 1, j + 1, gp_Pnt(*map(float, s.control_points[i, j])))
            weights.SetValue(i + 1, j + 1, float(s.weights[i, j]))

    def knots(vec):
        values, mults = np.unique(vec, return_counts=True)
        k = occ.Array1_double(1, len(values))
        m = occ.Array1_int(1, len(values))
        for i, (x, c) in enumerate(zip(values, mults, strict=True)):
            k.SetValue(i + 1, float(x))
            m.SetValue(i + 1, int(c))
        return k, m

    ku, mu = knots(s.knots_u)
    kv, mv = knots(s.knots_v)
    surf = Geom_BSplineSurface(poles, weights, ku, kv, mu, mv, s.degree_u, s.degree_v, False, False)
    return BRepBuilderAPI_MakeFace(surf, 1e-7).Face()


def _shape(surfaces: list[NurbsSurface]):
    """One face, or a compound of one face per patch (not sewn: OCC meshes each face)."""
    if len(surfaces) == 1:
        face = _bspline_face(surfaces[0])
        return face, [face]
    from OCP.BRep import BRep_Builder
    from OCP.TopoDS import TopoDS_Compound

    builder = BRep_Builder()
    compound = TopoDS_Compound()
    builder.MakeCompound(compound)
    faces = [_bspline_face(s) for s in surfaces]
    for f in faces:
        builder.Add(compound, f)
    return compound, faces


def occ_mesh(
    s: NurbsSurface | list[NurbsSurface], eps: float, repeat: int = 3
) -> tuple[np.ndarray, np.ndarray, float]:
    """Mesh with linear deflection ``eps``; returns vertices, faces and the median seconds.

    A list of surfaces is meshed as one compound of faces in one call.
    """
    from OCP.BRep import BRep_Tool
    from OCP.BRepMesh import BRepMesh_IncrementalMesh
    from OCP.TopLoc import TopLoc_Location

    surfaces = s if isinstance(s, list) else [s]
    times = []
    faces: list = []
    for _ in range(max(1, repeat)):
        shape, faces = _shape(surfaces)  # fresh faces: BRepMesh caches its result on the shape
        t0 = time.perf_counter()
        BRepMesh_IncrementalMesh(shape, eps, False, 0.5, False)
        times.append(time.perf_counter() - t0)
    verts_all, faces_all, offset = [], [], 0
    for face in faces:
        tri = BRep_Tool.Triangulation_s(face, TopLoc_Location())
        n = tri.NbNodes()
        verts_all.append(
            np.array([[tri.Node(i).X(), tri.Node(i).Y(), tri.Node(i).Z()] for i in range(1, n + 1)])
        )
        tris = np.array([tri.Triangle(i).Get() for i in range(1, tri.NbTriangles() + 1)]) - 1
        faces_all.append(tris + offset)
        offset += n
    return (
        np.concatenate(verts_all),
        np.concatenate(faces_all).astype(np.int64),
        float(np.median(times)),
    )
