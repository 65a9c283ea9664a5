"""NURBS evaluation, knot operations, certified bounds and tessellation.

Python API (plain functions over numpy arrays)::

    from tessellator import sphere, tessellate, measure
    mesh = tessellate(sphere(), eps=0.002)          # Mesh: vertices, faces, normals, stats
    mesh.stats["error_bound"]                        # certified two-sided Hausdorff bound
    report = measure(sphere(), mesh)                 # measured two-sided Hausdorff estimate
    mesh.export("sphere.obj")
"""

from tessellator.api import (
    DEFAULT_MAX_TRIANGLES,
    METHODS,
    TessellationError,
    TriangleBudgetError,
    tessellate,
)
from tessellator.bounds import DerivativeBounds, derivative_bounds
from tessellator.evaluate import derivatives, grid_derivatives, grid_points, normals, points
from tessellator.knots import (
    BezierPatches,
    bezier_patches,
    elevate_degree,
    insert_knot,
    refine_knots,
)
from tessellator.measure import ErrorReport, load_mesh, measure
from tessellator.mesh import Mesh
from tessellator.scene import scene_surfaces
from tessellator.shapes import STUDY_SHAPES, bullet, hourglass, sphere, study_shape, torus
from tessellator.surface import NurbsSurface, as_surfaces, load_surfaces, save_surfaces

__all__ = [
    "DEFAULT_MAX_TRIANGLES",
    "METHODS",
    "STUDY_SHAPES",
    "BezierPatches",
    "DerivativeBounds",
    "ErrorReport",
    "Mesh",
    "NurbsSurface",
    "TessellationError",
    "TriangleBudgetError",
    "as_surfaces",
    "bezier_patches",
    "bullet",
    "derivative_bounds",
    "derivatives",
    "elevate_degree",
    "grid_derivatives",
    "grid_points",
    "hourglass",
    "insert_knot",
    "load_mesh",
    "load_surfaces",
    "measure",
    "normals",
    "points",
    "refine_knots",
    "save_surfaces",
    "scene_surfaces",
    "sphere",
    "study_shape",
    "tessellate",
    "torus",
]
