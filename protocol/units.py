"""The one module that converts between model units and SI (metres).

Geometry (NURBS surfaces, meshes, scene poses, tessellation tolerances) is in
*model units*; the haptic loop, devices and forces are in SI (m, N, s). The
conversion is the reference study's workspace mapping:

* the device moves in a sphere of diameter ``device_diameter_m`` (Falcon: 100 mm);
* that sphere is mapped to a sphere of diameter ``world_diameter`` world units (1);
* models are imported into the world at ``object_scale`` (0.25).

So one model unit is ``device_diameter_m / world_diameter * object_scale``
metres: 0.1 / 1 * 0.25 = **25 mm** by default, which is the study's
``eps_R = 100 mm / 4 * eps`` (its Table 1). ``center`` is the model point that
sits at the centre of the device workspace (the device origin).

Everything else in the project calls the functions here instead of
multiplying by 0.025 itself.
"""

from __future__ import annotations

import math

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator

#: The Falcon's workspace as the study describes it: a sphere of 10 cm diameter.
DEVICE_DIAMETER_M = 0.100
#: ... mapped onto a sphere of 1 world unit diameter ...
WORLD_DIAMETER = 1.0
#: ... into which models were imported at a scale of 0.25.
OBJECT_SCALE = 0.25


class WorkspaceMapping(BaseModel):
    """Device workspace <-> model space (part of the scene format)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    device_diameter_m: float = Field(
        DEVICE_DIAMETER_M, gt=0, le=10.0, description="Diameter of the device workspace, metres."
    )
    world_diameter: float = Field(
        WORLD_DIAMETER, gt=0, le=1e6, description="World units the device workspace maps onto."
    )
    object_scale: float = Field(
        OBJECT_SCALE, gt=0, le=1e6, description="Scale models are imported at (world per model)."
    )
    center: tuple[float, float, float] = Field(
        (0.0, 0.0, 0.0), description="Model point at the centre of the device workspace."
    )

    @field_validator("center")
    @classmethod
    def _finite(cls, v: tuple[float, float, float]) -> tuple[float, float, float]:
        if not all(math.isfinite(x) for x in v):
            raise ValueError("must be finite numbers")
        return v

    @property
    def metres_per_model_unit(self) -> float:
        """Length of one model unit in metres (0.025 by default)."""
        return self.device_diameter_m / self.world_diameter * self.object_scale

    @property
    def workspace_radius_model(self) -> float:
        """Radius of the device workspace in model units (2 by default)."""
        return 0.5 * self.device_diameter_m / self.metres_per_model_unit

    def length_to_metres(self, value: float | np.ndarray) -> float | np.ndarray:
        """A length (or array of lengths / object-frame coordinates) in metres."""
        return value * self.metres_per_model_unit

    def point_to_metres(self, points: np.ndarray) -> np.ndarray:
        """Model-space points ``(..., 3)`` to device-frame metres (``center`` -> origin)."""
        return (np.asarray(points, dtype=np.float64) - np.asarray(self.center)) * (
            self.metres_per_model_unit
        )

    def point_to_model(self, points_m: np.ndarray) -> np.ndarray:
        """Device-frame metres ``(..., 3)`` to model-space points."""
        return np.asarray(points_m, dtype=np.float64) / self.metres_per_model_unit + np.asarray(
            self.center
        )


DEFAULT_MAPPING = WorkspaceMapping()
