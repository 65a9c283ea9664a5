"""Re-tessellate only what a model correction changed.

A correction from the remote site changes one of four things; each has its cheapest
certified answer (surfaces and the previous mesh in, a mesh out):

* **pose** or **material**: the mesh is in object coordinates and carries no
  material, so :func:`after_pose` / :func:`after_material` return the *same* mesh.
* **uniform scale** by ``k > 0``: :func:`after_scale` scales the vertices by k; the
  normals are unchanged and the certified bound and eps scale by k (the Hausdorff
  distance between ``k S`` and ``k M`` is exactly k times that between S and M).
* **control points** (same degrees and knots): :func:`after_control_points`
  compares the Bezier nets of the old and new surfaces. Patches (of a multi-patch
  object) whose surface did not change keep their row meshes unchanged; a changed
  surface starts from its previous rows, keeps the proofs of pieces over Bezier
  patches that did not change (same surface, same corners: the same proof), proves
  the rest and refines only where a proof fails. Shared boundaries stay conforming:
  patches whose boundary gained vertices are rebuilt with them forced, as in
  :func:`tessellator.tessellate`. A change of degree or knots, or a previous mesh
  without its parts (e.g. one read from a file), falls back to a full tessellation.

:func:`apply_correction` dispatches on a correction's kind.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from tessellator import adaptive
from tessellator.api import (
    AdaptiveParts,
    _adaptive_mesh,
    carry_shared_sides,
    default_threads,
    finish,
    proof_threads,
    tessellate,
)
from tessellator.mesh import Mesh
from tessellator.surface import NurbsSurface, as_surfaces

CORRECTION_KINDS = ("pose", "material", "scale", "control_points")


def after_pose(mesh: Mesh) -> Mesh:
    """A pose correction: the same mesh (it lives in object coordinates)."""
    return mesh


def after_material(mesh: Mesh) -> Mesh:
    """A material correction: the same mesh (materials are not part of it)."""
    return mesh


def scale_surfaces(surfaces: list[NurbsSurface], factor: float) -> list[NurbsSurface]:
    """The surfaces scaled by ``factor`` about the origin (control points times factor)."""
    return [
        NurbsSurface(
            s.degree_u,
            s.degree_v,
            s.knots_u,
            s.knots_v,
            s.control_points * factor,
            s.weights,
            s.name,
        )
        for s in surfaces
    ]


def after_scale(mesh: Mesh, factor: float) -> Mesh:
    """A uniform scale correction by ``factor`` > 0: scaled vertices, bound and eps.

    The result is the certified mesh of the scaled surfaces at ``eps * factor``.
    """
    factor = float(factor)
    if not np.isfinite(factor) or factor <= 0:
        raise ValueError(f"scale: must be a finite number > 0, got {factor!r}")
    start = time.perf_counter()
    stats = dict(mesh.stats)
    for key in ("eps", "error_bound", "measured_error"):
        if stats.get(key) is not None:
            stats[key] = stats[key] * factor
    out = Mesh(mesh.vertices * factor, mesh.faces, mesh.normals, stats)
    stats["seconds"] = time.perf_counter() - start
    stats["update"] = "scale"
    return out


def changed_patches(old: NurbsSurface, new: NurbsSurface) -> np.ndarray | None:
    """(s_u, s_v) bool: which Bezier patches differ; None if degrees or knots differ."""
    if (
        old.degree_u != new.degree_u
        or old.degree_v != new.degree_v
        or old.knots_u.shape != new.knots_u.shape
        or old.knots_v.shape != new.knots_v.shape
        or not np.array_equal(old.knots_u, new.knots_u)
        or not np.array_equal(old.knots_v, new.knots_v)
    ):
        return None
    # the Bezier nets kept on the surface objects: the previous surfaces have theirs from
    # their tessellation, and the rebuild of the new ones needs theirs
    a, b = adaptive.surface_patches(old).nets, adaptive.surface_patches(new).nets
    return ~np.all(a == b, axis=(2, 3, 4))


def after_control_points(
    previous_surfaces: Any, previous_mesh: Mesh, surfaces: Any, threads: int | None = None
) -> Mesh:
    """The certified mesh of ``surfaces`` (changed control points), reusing what is unchanged.

    Same eps, method and two-sidedness as ``previous_mesh``; see the module docstring.
    ``stats["update"]`` says what was done: ``"unchanged"``, ``"partial"`` (with
    ``stats["patches_rebuilt"]``) or ``"full"`` (fell back to :func:`tessellate`).
    """
    old, new = as_surfaces(previous_surfaces), as_surfaces(surfaces)
    parts = previous_mesh.parts
    eps = float(previous_mesh.stats.get("eps", 0.0))
    method = previous_mesh.stats.get("method", "adaptive")
    two_sided = bool(previous_mesh.stats.get("two_sided", False))
    diffs = [changed_patches(a, b) for a, b in zip(old, new, strict=False)]
    if (
        not isinstance(parts, AdaptiveParts)
        or method != "adaptive"
        or len(old) != len(new)
        or any(d is None for d in diffs)
    ):
        mesh = tessellate(new, eps, method, two_sided=two_sided, threads=threads)
        mesh.stats["update"] = "full"
        return mesh
    threads = default_threads() if threads is None else threads
    kernel = proof_threads(len(new), threads)
    start = time.perf_counter()
    pinned = len(new) > 1
    first: dict[int, Any] = {}
    normals: dict[int, tuple[Any, np.ndarray]] = {}  # unchanged patches keep theirs
    touched = 0
    for i, (d, (rm, flip)) in enumerate(zip(diffs, parts.results, strict=True)):
        if not d.any():
            first[i] = lambda rm=rm, flip=flip: (rm, flip)
            if parts.normals is not None:
                normals[i] = (rm, parts.normals[i])
            continue
        touched += 1

        def refine(i=i, d=d, rm=rm, flip=flip):
            try:
                return adaptive.refine_previous(
                    new[i], rm, flip, eps, parts.max_triangles, d, two_sided, pinned, kernel
                )
            except adaptive.OverBudget:  # did not converge locally: build this patch anew
                return adaptive.adaptive_rows(
                    new[i], eps, parts.max_triangles, None, flip, two_sided, pinned, kernel
                )

        first[i] = refine
    if touched == 0:
        return previous_mesh
    carry_shared_sides(old, new)  # the sides match as before unless some side moved
    mesh, extra = _adaptive_mesh(new, eps, parts.max_triangles, two_sided, threads, first, normals)
    mesh = finish(mesh, extra, new, method, eps, time.perf_counter() - start)
    mesh.stats["update"] = "partial"
    mesh.stats["patches_rebuilt"] = touched
    return mesh


def apply_correction(
    surfaces: Any, mesh: Mesh, kind: str, value: Any = None, threads: int | None = None
) -> tuple[list[NurbsSurface], Mesh]:
    """``(surfaces, mesh)`` after one correction.

    kind : "pose", "material" (value ignored), "scale" (value: factor > 0) or
        "control_points" (value: the new surfaces, same degrees and knots)
    """
    current = as_surfaces(surfaces)
    if kind in ("pose", "material"):
        return current, mesh
    if kind == "scale":
        return scale_surfaces(current, float(value)), after_scale(mesh, value)
    if kind == "control_points":
        new = as_surfaces(value)
        return new, after_control_points(current, mesh, new, threads)
    choices = ", ".join(CORRECTION_KINDS)
    raise ValueError(f"kind: unknown correction {kind!r}; choose from {choices}")
