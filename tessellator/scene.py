"""The geometry of a scene object: which NURBS surfaces a :class:`protocol.scene.SceneObject`
describes. The scene format (:mod:`protocol.scene`) only validates; building the
surfaces is the tessellator's job.
"""

from __future__ import annotations

from protocol.scene import SceneModel, SceneObject
from tessellator.shapes import study_shape
from tessellator.surface import NurbsSurface, load_surfaces


def scene_surfaces(scene: SceneModel, obj: SceneObject) -> list[NurbsSurface]:
    """The NURBS surfaces of ``obj``, *before* its ``scale``.

    A built-in shape (:func:`tessellator.shapes.study_shape`), the surfaces of its
    file (resolved next to the scene file), or its inline surfaces. ``eps`` is meant
    for these unscaled surfaces; the mesh is scaled afterwards (so a tessellation
    service can cache one mesh per surface and eps).
    """
    if obj.shape is not None:
        return [study_shape(obj.shape)]
    if obj.surface is not None:
        return load_surfaces(scene.surface_path(obj))
    return [NurbsSurface.from_model(m) for m in obj.nurbs or []]
