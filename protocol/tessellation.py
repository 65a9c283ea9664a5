"""Requests and errors of the tessellation service (``POST /v1/tessellate``).

Request, JSON or msgpack (in msgpack the surface arrays may travel packed, see
:mod:`protocol.arrays`)::

    {"surface": {...}  |  "surfaces": [{...}, ...],     # the fixed surface format
     "eps": 0.002,                                      # tolerance, model units, > 0
     "method": "adaptive" | "global" | "paper",         # METHOD_NAMES, default "adaptive"
     "measure": false,                                  # also measure the Hausdorff error
     "two_sided": false,                                # adaptive: vertices off the surface
     "version": 1}                                      # optional

The response is a :class:`protocol.mesh.MeshModel`; every error is an
:class:`ErrorResponse` ``{"error": {"status", "field", "message", ...}}``.

The method names are part of the wire contract and live here, as plain data
(:data:`METHOD_NAMES`, :data:`DEFAULT_METHOD`, one validator :func:`check_method`):
the wire layer imports nothing from the tessellator. The tessellator registers
its implementations under exactly these names (:data:`tessellator.api.METHODS`)
and refuses to import if the two differ, so a new method is added in both places
or in neither.
"""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel, Field, field_validator, model_validator
from pydantic_core import PydanticCustomError

from protocol.codec import ProtocolError, validate
from protocol.messages import Message
from protocol.surface import SurfaceModel

#: Most patches one request may carry (same as :class:`protocol.SurfaceSetModel`).
MAX_SURFACES = 10_000

#: The two ways a request names its geometry; exactly one must be present.
GEOMETRY_FIELDS = ("surface", "surfaces")


#: The tessellation methods a request, a scene or the command line may name, in the
#: order they are listed to users. ``tessellator.api.METHODS`` implements exactly these.
METHOD_NAMES: tuple[str, ...] = ("adaptive", "global", "paper")

#: The method used when none is named: certified adaptive rows, fewest triangles.
DEFAULT_METHOD = "adaptive"


def check_method(method: Any) -> str:
    """``method`` if it is one of :data:`METHOD_NAMES`.

    The one validator of method names (requests, scenes, the service's query
    parameter, :func:`tessellator.tessellate`). Raises ``ValueError``
    ``"unknown method 'x'; choose from adaptive, global, paper"``; callers add
    the field name.
    """
    if not isinstance(method, str) or method not in METHOD_NAMES:
        raise ValueError(f"unknown method {method!r}; choose from {', '.join(METHOD_NAMES)}")
    return method


def available_methods() -> tuple[str, ...]:
    """:data:`METHOD_NAMES` (kept for callers of the old function)."""
    return METHOD_NAMES


def default_method() -> str:
    """:data:`DEFAULT_METHOD` (kept for callers of the old function)."""
    return DEFAULT_METHOD


class TessellateRequest(Message):
    """Tessellate one surface or a multi-patch object (one mesh) to tolerance ``eps``."""

    surface: SurfaceModel | None = Field(
        None, description="One NURBS surface. Give exactly one of `surface` and `surfaces`."
    )
    surfaces: list[SurfaceModel] | None = Field(
        None,
        min_length=1,
        max_length=MAX_SURFACES,
        description="Several patches, written into one welded mesh.",
    )
    eps: float = Field(
        ...,
        gt=0,
        allow_inf_nan=False,
        strict=True,
        description="Tolerance in model units (finite, > 0): the certified bound on the "
        "two-sided Hausdorff distance between mesh and surface.",
        examples=[0.002],
    )
    method: str = Field(
        DEFAULT_METHOD,
        description="Tessellation method, one of tessellator.METHODS.",
        json_schema_extra={"enum": list(METHOD_NAMES)},
    )
    measure: bool = Field(
        False,
        strict=True,
        description="Also measure the two-sided Hausdorff error (stats.measured_error); slower.",
    )
    two_sided: bool = Field(
        False,
        strict=True,
        description="Adaptive only: vertices moved off the surface along the normal so the "
        "triangles straddle it; the bound stays certified both ways.",
    )

    @field_validator("method")
    @classmethod
    def _check_method(cls, method: str) -> str:
        try:
            return check_method(method)
        except ValueError as exc:  # the text goes in as context: no template braces
            raise PydanticCustomError("method", "{message}", {"message": str(exc)}) from None

    @model_validator(mode="after")
    def _exactly_one(self) -> TessellateRequest:
        given = [name for name in GEOMETRY_FIELDS if getattr(self, name) is not None]
        if len(given) != 1:
            raise ValueError(_geometry_message(given))
        return self

    @property
    def surface_list(self) -> list[SurfaceModel]:
        """The geometry as a list (one entry for ``surface``)."""
        return [self.surface] if self.surface is not None else list(self.surfaces or [])

    def surface_path(self, index: int) -> str:
        """Field path of patch ``index`` for error messages (``surface`` or ``surfaces[i]``)."""
        return "surface" if self.surface is not None else f"surfaces[{index}]"


def _geometry_message(given: list[str]) -> str:
    if not given:
        return "the request needs a 'surface' object or a 'surfaces' array"
    return "give exactly one of 'surface' and 'surfaces', not both"


def parse_tessellate_request(doc: Any) -> TessellateRequest:
    """Validate a decoded request document; :class:`ProtocolError` names the field.

    The geometry check runs first so that a request with neither or both of
    ``surface``/``surfaces`` reports ``field="surface"`` instead of a
    whole-document error.
    """
    if not isinstance(doc, dict):
        raise ProtocolError(
            f"the request must be an object, got {type(doc).__name__}", field="", kind="invalid"
        )
    given = [name for name in GEOMETRY_FIELDS if doc.get(name) is not None]
    if len(given) != 1:
        raise ProtocolError(_geometry_message(given), field="surface")
    return validate(TessellateRequest, doc)


class ErrorDetail(BaseModel):
    """What went wrong, for people and programs."""

    status: int = Field(..., description="The HTTP status code, repeated.")
    field: str = Field(
        ...,
        description="Dotted path of the offending field or header ('' for the whole request).",
    )
    message: str = Field(..., description="One line naming the field and the rule or limit.")
    limit: float | int | str | None = Field(None, description="The limit that was exceeded.")
    smallest_eps: float | None = Field(
        None, description="Triangle budget errors: the smallest eps whose mesh fits the budget."
    )


class ErrorResponse(BaseModel):
    """Body of every error response of the service."""

    error: ErrorDetail


class HealthResponse(BaseModel):
    """``GET /healthz``: the process answers and its worker pool is up."""

    status: str = Field(..., description="'ok', or 'starting' while the pool warms up.")
    version: str
    methods: list[str]
    workers: int
    jobs_running: int
    jobs_waiting: int
    queue_capacity: int
    cache_entries: int
    cache_bytes: int
    cache_max_bytes: int
