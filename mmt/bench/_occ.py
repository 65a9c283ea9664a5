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


def occ_mesh(s: NurbsSurface, eps: float, repeat: int = 3) -> tuple[np.ndarray, np.ndarray, float]:
    """Mesh with linear deflection ``eps``; returns vertices, faces and the median seconds."""
    from OCP.BRep import BRep_Tool
    from OCP.BRepMesh import BRepMesh_IncrementalMesh
    from OCP.TopLoc import TopLoc_Location

    times = []
    face = None
    for _ in range(max(1, repeat)):
        face = _bspline_face(s)  # a fresh face: BRepMesh caches its result on the shape
        t0 = time.perf_counter()
        BRepMesh_IncrementalMesh(face, eps, False, 0.5, False)
        times.append(time.perf_counter() - t0)
    tri = BRep_Tool.Triangulation_s(face, TopLoc_Location())
    verts = np.array(
        [[tri.Node(i).X(), tri.Node(i).Y(), tri.Node(i).Z()] for i in range(1, tri.NbNodes() + 1)]
    )
    faces = np.array([tri.Triangle(i).Get() for i in range(1, tri.NbTriangles() + 1)]) - 1
    return verts, faces.astype(np.int64), float(np.median(times))
