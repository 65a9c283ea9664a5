"""Scene files: which objects exist, where they are, what they feel like (YAML or JSON).

The operator client renders a scene; the remote site will describe its world
in the same format. Example (``scenes/demo.yaml``)::

    version: 1
    name: demo
    workspace:                 # protocol.units.WorkspaceMapping; all optional
      device_diameter_m: 0.1   # device sphere 100 mm <-> 1 world unit,
      world_diameter: 1.0      # objects imported at 0.25: 1 model unit = 25 mm
      object_scale: 0.25
      center: [0, 0, 0.5]      # model point at the centre of the device workspace
    tool:
      radius_m: 0.001          # proxy sphere radius, metres
    objects:
      - name: sphere
        shape: sphere          # built-in: sphere, torus, bullet, hourglass
        # surface: table.json  # ...or a NURBS surface file, relative to this file
        # nurbs: {...}         # ...or an inline surface document
        pose:
          position: [0.9, -0.9, 0.5]      # model units
          orientation: [1, 0, 0, 0]       # unit quaternion (w, x, y, z)
        scale: 0.5                        # uniform, applied to the mesh (about the object origin)
        eps: 0.005                        # tessellation tolerance, surface units
        method: adaptive         # or global, paper (protocol.tessellation.METHOD_NAMES)
        two_sided: false         # adaptive: vertices off the surface, straddling it
        material:
          stiffness: 800                  # N/m
          damping: 0.5                    # N s/m (normal direction, in contact)
          static_friction: 0.3
          dynamic_friction: 0.2           # <= static_friction
          force_shading: true

The remote site also reads ``perception:`` (scene defaults and per-object
overrides) and per-object ``dynamics:`` (fixed, or free with a mass); see
:mod:`protocol.site_scene`.

Units: lengths of geometry (positions, ``eps``, surfaces) are model units,
converted to metres only by :mod:`protocol.units`; material and tool values
are SI. ``eps`` applies to the surface before ``scale``: the physical tolerance
is ``eps * scale * metres_per_model_unit``.

:func:`load_scene` is a boundary: it checks the file size before parsing,
refuses YAML aliases (no expansion bombs), and every error is one
:class:`protocol.ProtocolError` line naming the file and the field
(``demo.yaml: objects[2].material.stiffness: Input should be greater than 0``).
"""

from __future__ import annotations

import math
import re
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field, PrivateAttr, field_validator, model_validator

from protocol.codec import ProtocolError, read_limited, validate
from protocol.messages import Message, surfaces_from_document
from protocol.rotation import quaternion_to_matrix
from protocol.site_scene import DynamicsModel, PerceptionModel
from protocol.surface import SurfaceModel
from protocol.tessellation import DEFAULT_METHOD, check_method
from protocol.units import WorkspaceMapping

#: Scene files are small; anything bigger is refused before parsing.
MAX_SCENE_BYTES = 1024 * 1024
MAX_OBJECTS = 64
NAME_PATTERN = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")

#: Names accepted by ``shape:``: the reference study's surfaces. Plain data, so the
#: wire layer imports nothing from the tessellator; ``tessellator.shapes.STUDY_SHAPES``
#: builds exactly these (it refuses to import otherwise).
SHAPE_NAMES: tuple[str, ...] = ("sphere", "torus", "bullet", "hourglass")


def builtin_shapes() -> tuple[str, ...]:
    """Names accepted by ``shape:`` (:data:`SHAPE_NAMES`)."""
    return SHAPE_NAMES


def _finite(values: tuple[float, ...]) -> tuple[float, ...]:
    if not all(math.isfinite(v) for v in values):
        raise ValueError("must contain finite numbers only")
    return values


class MaterialModel(BaseModel):
    """How an object feels. SI units."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    stiffness: float = Field(..., gt=0, le=1e5, description="Spring constant, N/m.")
    damping: float = Field(0.0, ge=0, le=1e3, description="Normal damping in contact, N s/m.")
    static_friction: float = Field(0.0, ge=0, le=10, description="Static friction coefficient.")
    dynamic_friction: float = Field(0.0, ge=0, le=10, description="Dynamic friction coefficient.")
    force_shading: bool = Field(True, description="Interpolate vertex normals (force shading).")

    @model_validator(mode="after")
    def _check_friction(self) -> MaterialModel:
        if self.dynamic_friction > self.static_friction:
            raise ValueError(
                f"dynamic_friction ({self.dynamic_friction:g}) must not exceed "
                f"static_friction ({self.static_friction:g})"
            )
        return self


class PoseModel(BaseModel):
    """Rigid pose: position (model units) and unit quaternion (w, x, y, z)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    position: tuple[float, float, float] = Field((0.0, 0.0, 0.0), description="Model units.")
    orientation: tuple[float, float, float, float] = Field(
        (1.0, 0.0, 0.0, 0.0), description="Quaternion (w, x, y, z); normalised on load."
    )

    @field_validator("position")
    @classmethod
    def _check_position(cls, v: tuple[float, float, float]) -> tuple[float, float, float]:
        return _finite(v)  # type: ignore[return-value]

    @field_validator("orientation")
    @classmethod
    def _unit(cls, q: tuple[float, float, float, float]) -> tuple[float, float, float, float]:
        _finite(q)
        norm = math.sqrt(sum(x * x for x in q))
        if norm < 1e-9:
            raise ValueError("quaternion (w, x, y, z) must not be zero")
        return tuple(x / norm for x in q)  # type: ignore[return-value]

    def rotation_matrix(self) -> np.ndarray:
        """(3, 3) rotation taking object coordinates to scene coordinates
        (:func:`protocol.rotation.quaternion_to_matrix`)."""
        return quaternion_to_matrix(self.orientation)


class ToolModel(BaseModel):
    """The haptic tool: a proxy sphere."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    radius_m: float = Field(0.001, gt=0, le=0.02, description="Proxy sphere radius, metres.")


class SceneObject(BaseModel):
    """One rigid object: geometry source, pose, scale, tolerance, material."""

    model_config = ConfigDict(extra="forbid", frozen=True, arbitrary_types_allowed=True)

    name: str = Field(..., description="Unique name: letters, digits, '_', '-', '.'; <= 64.")
    shape: str | None = Field(None, description="Built-in shape name.")
    surface: str | None = Field(None, description="NURBS surface file, relative to the scene.")
    nurbs: list[SurfaceModel] | None = Field(None, description="Inline surface document.")
    pose: PoseModel = Field(default_factory=PoseModel)
    scale: float = Field(1.0, gt=0, le=1e3, description="Uniform scale of the mesh.")
    eps: float = Field(..., gt=0, le=10.0, description="Tessellation tolerance, surface units.")
    method: str = Field(
        DEFAULT_METHOD, description="Tessellation method (protocol.tessellation.METHOD_NAMES)."
    )
    two_sided: bool = Field(
        False, description="Adaptive only: vertices off the surface (tessellator.two_sided)."
    )
    material: MaterialModel
    # read by the remote site only (protocol.site_scene)
    perception: PerceptionModel | None = Field(None, description="Overrides scene perception.")
    dynamics: DynamicsModel = Field(default_factory=DynamicsModel)

    @field_validator("name")
    @classmethod
    def _check_name(cls, v: str) -> str:
        if not NAME_PATTERN.match(v):
            raise ValueError(f"{v!r} must be 1-64 letters, digits, '_', '-' or '.'")
        return v

    @field_validator("shape")
    @classmethod
    def _check_shape(cls, v: str | None) -> str | None:
        if v is not None and v not in builtin_shapes():
            raise ValueError(f"unknown shape {v!r}; choose from {', '.join(builtin_shapes())}")
        return v

    @field_validator("surface")
    @classmethod
    def _check_surface(cls, v: str | None) -> str | None:
        if v is not None and (not v or len(v) > 1024 or "\x00" in v):
            raise ValueError("must be a file path of 1-1024 characters")
        return v

    @field_validator("nurbs", mode="before")
    @classmethod
    def _as_list(cls, v: Any) -> Any:
        if v is None or isinstance(v, list):
            return v
        if isinstance(v, dict) and "surfaces" in v:
            return v["surfaces"]
        return [v]

    @field_validator("method")
    @classmethod
    def _check_method(cls, v: str) -> str:
        return check_method(v)

    @model_validator(mode="after")
    def _one_source(self) -> SceneObject:
        given = [k for k in ("shape", "surface", "nurbs") if getattr(self, k) is not None]
        if len(given) != 1:
            raise ValueError(
                "give exactly one of shape, surface or nurbs"
                + (f" (got {', '.join(given)})" if given else "")
            )
        return self


class SceneModel(Message):
    """A scene: workspace mapping, tool and objects."""

    name: str = Field("scene", max_length=200)
    workspace: WorkspaceMapping = Field(default_factory=WorkspaceMapping)
    tool: ToolModel = Field(default_factory=ToolModel)
    objects: list[SceneObject] = Field(..., min_length=1, max_length=MAX_OBJECTS)
    perception: PerceptionModel = Field(
        default_factory=PerceptionModel, description="Remote site: default perception errors."
    )

    _base_dir: Path | None = PrivateAttr(None)

    @field_validator("objects")
    @classmethod
    def _unique(cls, objects: list[SceneObject]) -> list[SceneObject]:
        seen: set[str] = set()
        for obj in objects:
            if obj.name in seen:
                raise ValueError(f"object name {obj.name!r} is used twice")
            seen.add(obj.name)
        return objects

    @property
    def base_dir(self) -> Path | None:
        """Directory that relative ``surface`` paths are resolved against."""
        return self._base_dir

    def surface_path(self, obj: SceneObject) -> Path:
        """Absolute path of ``obj.surface``."""
        if obj.surface is None:
            raise ValueError(f"object {obj.name!r} has no surface file")
        p = Path(obj.surface)
        if not p.is_absolute() and self._base_dir is not None:
            p = self._base_dir / p
        return p

    def index(self, name: str) -> int:
        """Position of the object called ``name``; ``KeyError`` names the choices."""
        for i, obj in enumerate(self.objects):
            if obj.name == name:
                return i
        raise KeyError(
            f"no object {name!r}; the scene has {', '.join(o.name for o in self.objects)}"
        )


class _NoAliasLoader(yaml.SafeLoader):
    """``yaml.SafeLoader`` that refuses anchors/aliases (expansion bombs)."""

    def compose_node(self, parent, index):  # type: ignore[no-untyped-def]
        if self.check_event(yaml.AliasEvent):
            event = self.peek_event()
            raise yaml.composer.ComposerError(
                None, None, "YAML aliases (*name) are not allowed in scene files", event.start_mark
            )
        return super().compose_node(parent, index)


def parse_scene(
    data: bytes | str,
    base_dir: str | Path | None = None,
    source: str = "scene",
    max_bytes: int = MAX_SCENE_BYTES,
) -> SceneModel:
    """Validate scene text (YAML or JSON). Raises :class:`ProtocolError` ``"{source}: ..."``."""
    raw = data.encode() if isinstance(data, str) else data
    if len(raw) > max_bytes:
        raise ProtocolError(
            f"{source}: file is {len(raw)} bytes, the limit is {max_bytes}", kind="too_large"
        )
    try:
        doc = yaml.load(raw, Loader=_NoAliasLoader)  # noqa: S506 - a SafeLoader subclass
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" (line {mark.line + 1}, column {mark.column + 1})" if mark else ""
        problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
        raise ProtocolError(
            f"{source}: malformed YAML{where}: {problem}", kind="malformed"
        ) from None
    if not isinstance(doc, dict):
        raise ProtocolError(f"{source}: a scene must be a mapping with an 'objects' list")
    try:
        scene = validate(SceneModel, doc)
    except ProtocolError as exc:
        raise ProtocolError(f"{source}: {exc}", field=exc.field, kind=exc.kind) from None
    scene._base_dir = Path(base_dir).resolve() if base_dir is not None else None
    for i, obj in enumerate(scene.objects):
        if obj.surface is not None and scene.base_dir is not None:
            path = scene.surface_path(obj)
            if not path.is_file():
                raise ProtocolError(
                    f"{source}: objects[{i}].surface: file not found: {path}",
                    field=f"objects[{i}].surface",
                )
    return scene


def load_scene(path: str | Path, max_bytes: int = MAX_SCENE_BYTES) -> SceneModel:
    """Read and validate a scene file; relative surface paths resolve next to it."""
    p = Path(path)
    data = read_limited(p, max_bytes, "scene file")
    return parse_scene(data, base_dir=p.parent, source=str(p), max_bytes=max_bytes)


__all__ = [
    "MAX_OBJECTS",
    "MAX_SCENE_BYTES",
    "MaterialModel",
    "PoseModel",
    "SceneModel",
    "SceneObject",
    "SHAPE_NAMES",
    "ToolModel",
    "builtin_shapes",
    "load_scene",
    "parse_scene",
    "surfaces_from_document",
]
