"""What a scene file says about the remote site: perception errors and object dynamics.

Two optional blocks of the scene format (:mod:`protocol.scene`), read only by
the remote site (``mmt serve remote-site``); the operator ignores them::

    perception:                    # defaults for every object (all optional)
      position_error_mm: 2.0       # a number: offset of that length, seeded random direction
      stiffness_error_pct: 20
    objects:
      - name: sphere
        ...
        perception:                # per object: overrides the defaults field by field
          position_error_mm: [3, -2, 1]   # a list: exactly this offset (scene frame, mm)
          rotation_error_deg: 2    # angle about a seeded random axis through the object origin
          scale_error_pct: -3      # believed scale = true scale * (1 - 0.03)
          stiffness_error_pct: 25  # believed stiffness = true stiffness * 1.25
          control_point_noise_mm: 0.2   # Gaussian, per control-point coordinate (std dev)
          discovery_s: 2.5         # the site discovers (publishes) the object 2.5 s after start
        dynamics: {kind: free, mass_kg: 0.2, ground_friction: 0.3}   # default {kind: fixed}

Signs of ``scale_error_pct`` and ``stiffness_error_pct`` are taken as given;
the random parts (direction of a scalar position error, rotation axis,
control-point noise) are drawn from the site's ``--seed``, so a seed always
gives the same errors. Units: mm, degrees, percent and seconds as named;
``mass_kg`` in kg.

A *free* object rests on its support plane and slides on it (planar rigid
body: x, y and the yaw angle) when the robot pushes it; ``ground_friction``
is its Coulomb coefficient against the ground.
"""

from __future__ import annotations

import math
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

MAX_POSITION_ERROR_MM = 1000.0


class PerceptionModel(BaseModel):
    """How the site's belief about one object differs from the truth."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    position_error_mm: float | tuple[float, float, float] = Field(
        0.0,
        description="Number: offset length (mm) in a seeded random direction; "
        "[x, y, z]: exact offset (mm, scene frame).",
    )
    rotation_error_deg: float = Field(
        0.0, ge=0, le=180, description="Rotation about a seeded random axis, degrees."
    )
    scale_error_pct: float = Field(0.0, gt=-90, le=900, description="Believed/true scale - 1, %.")
    stiffness_error_pct: float = Field(
        0.0, gt=-90, le=900, description="Believed/true stiffness - 1, %."
    )
    control_point_noise_mm: float = Field(
        0.0, ge=0, le=100, description="Std dev of Gaussian noise on control points, mm."
    )
    discovery_s: float = Field(0.0, ge=0, le=86400, description="Seconds after start.")

    @field_validator("position_error_mm")
    @classmethod
    def _check_position(
        cls, v: float | tuple[float, float, float]
    ) -> float | tuple[float, float, float]:
        values = (v,) if isinstance(v, int | float) else tuple(v)
        if not all(math.isfinite(x) for x in values):
            raise ValueError("must contain finite numbers only")
        if isinstance(v, int | float) and v < 0:
            raise ValueError("a length must be >= 0 (give [x, y, z] for a signed offset)")
        if math.sqrt(sum(x * x for x in values)) > MAX_POSITION_ERROR_MM:
            raise ValueError(f"must be at most {MAX_POSITION_ERROR_MM:g} mm long")
        return v

    def merged(self, override: PerceptionModel | None) -> PerceptionModel:
        """These defaults with the fields ``override`` sets explicitly replaced."""
        if override is None:
            return self
        values = self.model_dump()
        values.update({k: getattr(override, k) for k in override.model_fields_set})
        return PerceptionModel(**values)


class DynamicsModel(BaseModel):
    """Whether the robot can move an object: ``fixed`` or ``free`` (with a mass)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    kind: Literal["fixed", "free"] = Field("fixed", description="fixed or free.")
    mass_kg: float | None = Field(None, gt=0, le=1000, description="Mass of a free object, kg.")
    ground_friction: float = Field(
        0.3, ge=0, le=10, description="Coulomb coefficient against the support plane."
    )

    @model_validator(mode="after")
    def _mass(self) -> DynamicsModel:
        if self.kind == "free" and self.mass_kg is None:
            raise ValueError("a free object needs mass_kg")
        return self


__all__ = ["DynamicsModel", "PerceptionModel"]
