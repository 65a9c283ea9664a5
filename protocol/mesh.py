"""The mesh wire format: what the tessellation service returns and the operator loads.

JSON::

    {"version": 1, "vertices": [[x, y, z], ...], "faces": [[i, j, k], ...],
     "normals": [[nx, ny, nz], ...], "stats": {"triangles": ..., "error_bound": ..., ...}}

msgpack: the same keys, arrays packed as raw little-endian bytes plus shape
(float32 vertices and normals, uint32 faces; see :mod:`protocol.arrays`).
Vertices are in model units; normals are unit exact surface normals.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from protocol.arrays import ndarray_type
from protocol.messages import Message

MAX_MESH_TRIANGLES = 20_000_000

Vertices = ndarray_type(2, "<f4", max_elements=3 * 4 * MAX_MESH_TRIANGLES)
Faces = ndarray_type(2, "<u4", integer=True, max_elements=3 * MAX_MESH_TRIANGLES)


class MeshStats(BaseModel):
    """What the tessellator says about a mesh. Unknown keys are kept."""

    model_config = ConfigDict(extra="allow")

    triangles: int = Field(..., ge=0)
    vertices: int = Field(..., ge=0)
    error_bound: float | None = Field(None, description="Certified two-sided Hausdorff bound.")
    measured_error: float | None = Field(None, description="Measured Hausdorff estimate.")
    method: str | None = None
    eps: float | None = None
    seconds: float | None = None
    digest: str | None = Field(None, description="Digest of canonical surface + eps + method.")


class MeshModel(Message):
    """A triangle mesh with per-vertex normals."""

    vertices: Vertices = Field(..., description="(n, 3) vertex positions, model units.")
    faces: Faces = Field(..., description="(m, 3) vertex indices, counter-clockwise from outside.")
    normals: Vertices = Field(..., description="(n, 3) unit vertex normals.")
    stats: MeshStats

    @model_validator(mode="after")
    def _check(self) -> MeshModel:
        v, f, n = self.vertices, self.faces, self.normals
        if v.ndim != 2 or v.shape[1] != 3:
            raise ValueError(f"vertices: must be (n, 3), got {list(v.shape)}")
        if n.shape != v.shape:
            raise ValueError(f"normals: shape {list(n.shape)} must equal vertices {list(v.shape)}")
        if f.ndim != 2 or (f.size and f.shape[1] != 3):
            raise ValueError(f"faces: must be (m, 3), got {list(f.shape)}")
        if f.size and int(f.max()) >= v.shape[0]:
            raise ValueError(f"faces: index {int(f.max())} out of range for {v.shape[0]} vertices")
        if not (np.all(np.isfinite(v)) and np.all(np.isfinite(n))):
            raise ValueError("vertices/normals: contain NaN or infinite values")
        return self

    @classmethod
    def from_arrays(
        cls, vertices: np.ndarray, faces: np.ndarray, normals: np.ndarray, stats: dict[str, Any]
    ) -> MeshModel:
        """Wrap arrays (any float/int dtype) without copying more than the dtype change."""
        return cls.model_construct(
            version=1,
            vertices=np.ascontiguousarray(vertices, dtype="<f4"),
            faces=np.ascontiguousarray(faces, dtype="<u4"),
            normals=np.ascontiguousarray(normals, dtype="<f4"),
            stats=MeshStats(**stats),
        )
