"""The in-memory NURBS surface: plain numpy arrays, assumed valid.

Validation lives at the boundary (:class:`protocol.SurfaceModel`); everything
in the tessellator works on :class:`NurbsSurface`.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from protocol import SurfaceModel, load_json, surfaces_from_document
from protocol.codec import DEFAULT_MAX_BYTES, ProtocolError, read_limited


@dataclass(frozen=True)
class NurbsSurface:
    """A tensor-product NURBS surface.

    Attributes
    ----------
    degree_u, degree_v : int
    knots_u : (n_u + degree_u + 1,) float
    knots_v : (n_v + degree_v + 1,) float
    control_points : (n_u, n_v, 3) float
    weights : (n_u, n_v) float, all > 0
    """

    degree_u: int
    degree_v: int
    knots_u: np.ndarray
    knots_v: np.ndarray
    control_points: np.ndarray
    weights: np.ndarray
    name: str = "surface"
    _cache: dict[str, Any] = field(default_factory=dict, repr=False, compare=False)

    # -- construction -------------------------------------------------------
    @classmethod
    def from_model(cls, model: SurfaceModel) -> NurbsSurface:
        return cls(
            degree_u=model.degree_u,
            degree_v=model.degree_v,
            knots_u=np.asarray(model.knots_u, dtype=np.float64),
            knots_v=np.asarray(model.knots_v, dtype=np.float64),
            control_points=np.asarray(model.control_points, dtype=np.float64),
            weights=np.asarray(model.weights_or_ones, dtype=np.float64),
            name=model.name,
        )

    @classmethod
    def from_homogeneous(
        cls,
        degree_u: int,
        degree_v: int,
        knots_u: np.ndarray,
        knots_v: np.ndarray,
        points_w: np.ndarray,
        name: str = "surface",
    ) -> NurbsSurface:
        """Build from homogeneous control points ``(n_u, n_v, 4) = (w x, w y, w z, w)``."""
        w = points_w[..., 3]
        return cls(
            degree_u,
            degree_v,
            np.asarray(knots_u, float),
            np.asarray(knots_v, float),
            points_w[..., :3] / w[..., None],
            w.copy(),
            name,
        )

    def to_model(self) -> SurfaceModel:
        weights = None if np.all(self.weights == 1.0) else self.weights
        return SurfaceModel(
            name=self.name,
            degree_u=self.degree_u,
            degree_v=self.degree_v,
            knots_u=self.knots_u,
            knots_v=self.knots_v,
            control_points=self.control_points,
            weights=weights,
        )

    def to_dict(self) -> dict[str, Any]:
        """The JSON wire form (nested lists)."""
        return self.to_model().model_dump(mode="json", exclude_none=True)

    # -- derived data -------------------------------------------------------
    @property
    def shape(self) -> tuple[int, int]:
        """Control net size ``(n_u, n_v)``."""
        return self.control_points.shape[0], self.control_points.shape[1]

    @property
    def homogeneous(self) -> np.ndarray:
        """(n_u, n_v, 4) homogeneous control points ``(w x, w y, w z, w)``."""
        if "pw" not in self._cache:
            w = self.weights[..., None]
            self._cache["pw"] = np.concatenate([self.control_points * w, w], axis=-1)
        return self._cache["pw"]

    @property
    def domain_u(self) -> tuple[float, float]:
        """The valid parameter span ``[knots_u[p], knots_u[n_u]]``."""
        return float(self.knots_u[self.degree_u]), float(self.knots_u[self.shape[0]])

    @property
    def domain_v(self) -> tuple[float, float]:
        return float(self.knots_v[self.degree_v]), float(self.knots_v[self.shape[1]])

    def breakpoints(self, direction: str) -> np.ndarray:
        """Distinct knot values inside the valid span (span ends included)."""
        knots = self.knots_u if direction == "u" else self.knots_v
        lo, hi = self.domain_u if direction == "u" else self.domain_v
        values = np.unique(knots)
        return values[(values >= lo) & (values <= hi)]

    def multiplicities(self, direction: str) -> dict[float, int]:
        knots = self.knots_u if direction == "u" else self.knots_v
        values, counts = np.unique(knots, return_counts=True)
        return {float(v): int(c) for v, c in zip(values, counts, strict=True)}

    def bbox(self) -> np.ndarray:
        """(2, 3) box of the control net; contains the surface (convex hull property)."""
        pts = self.control_points.reshape(-1, 3)
        return np.stack([pts.min(axis=0), pts.max(axis=0)])

    def scale(self) -> float:
        """Diagonal of the control-net box: the surface's length scale."""
        lo, hi = self.bbox()
        return float(np.linalg.norm(hi - lo)) or 1.0


def as_surface(obj: Any) -> NurbsSurface:
    """Accept a :class:`NurbsSurface`, a :class:`SurfaceModel` or a wire-format dict."""
    if isinstance(obj, NurbsSurface):
        return obj
    if isinstance(obj, SurfaceModel):
        return NurbsSurface.from_model(obj)
    if isinstance(obj, dict):
        return NurbsSurface.from_model(surfaces_from_document(obj)[0])
    raise TypeError(f"expected a NURBS surface, got {type(obj).__name__}")


def as_surfaces(obj: Any) -> list[NurbsSurface]:
    """One surface or a sequence of them, as a list of :class:`NurbsSurface`."""
    if isinstance(obj, list | tuple):
        if obj and all(isinstance(s, NurbsSurface | SurfaceModel) for s in obj):
            return [as_surface(s) for s in obj]
        return [NurbsSurface.from_model(m) for m in surfaces_from_document(list(obj))]
    return [as_surface(obj)]


def load_surfaces(path: str | Path, max_bytes: int = DEFAULT_MAX_BYTES) -> list[NurbsSurface]:
    """Read a surface document (one surface, an array, or ``{"surfaces": [...]}``).

    Raises :class:`protocol.ProtocolError` for unreadable or invalid files.
    """
    p = Path(path)
    data = read_limited(p, max_bytes)
    try:
        doc = load_json(data, max_bytes)
        return [NurbsSurface.from_model(m) for m in surfaces_from_document(doc)]
    except ProtocolError as exc:
        raise ProtocolError(f"{p}: {exc}", field=exc.field, kind=exc.kind) from None


def save_surfaces(path: str | Path, surfaces: NurbsSurface | list[NurbsSurface]) -> None:
    """Write one surface (as an object) or several (as an array) in the wire format."""
    if isinstance(surfaces, NurbsSurface):
        doc: Any = surfaces.to_dict()
    else:
        doc = [s.to_dict() for s in surfaces]
    Path(path).write_text(json.dumps(doc, indent=1))
