"""From request bytes to a job: decode, pre-check, validate, check limits, digest.

:func:`prepare` is a plain function of ``(body, media type, settings)`` with no
event-loop state, so the service runs it inline for small bodies and in a
codec process (:mod:`services.tessellation.pool`) for large ones: a 30 MB JSON
body then costs the event loop nothing but the pickled arrays it gets back.

Bounded work before validation
------------------------------
pydantic builds one error object per offending item, and validates every item
of a list before checking its length. So before any validation:

* the JSON decoder refuses integer literals longer than :data:`MAX_INT_DIGITS`
  (Python would refuse 4300 digits with a bare ``ValueError``; 400 digits overflow
  the float conversion) and objects with more than :data:`MAX_OBJECT_KEYS` keys;
  msgpack maps are bounded by :func:`protocol.codec.load_msgpack`;
* :func:`precheck` walks the few objects of a request: the first unknown key is
  refused, ``surfaces`` longer than the service's limit is refused by its length,
  and scalar fields must have their exact JSON type (``"degree_u": "2"`` is
  refused like ``"eps": "0.01"`` is).

Every refusal is a :class:`ServiceError` naming the field and the limit.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Any

from protocol.codec import ProtocolError, load_msgpack
from protocol.surface import SurfaceModel
from protocol.tessellation import TessellateRequest, parse_tessellate_request
from services.tessellation.digest import mesh_digest, surface_digest
from services.tessellation.errors import ServiceError
from services.tessellation.jobs import JobSpec
from services.tessellation.settings import Settings
from tessellator.surface import NurbsSurface

JSON = "application/json"
MSGPACK = "application/msgpack"

#: Longest integer literal read from JSON (int64 has 19 digits; coordinates are <= 1e12).
MAX_INT_DIGITS = 30
#: Most keys one JSON object may have (a request has 7 fields, a surface 7).
MAX_OBJECT_KEYS = 64

REQUEST_FIELDS = tuple(TessellateRequest.model_fields)
SURFACE_FIELDS = tuple(SurfaceModel.model_fields)

#: Scalar fields and the Python types their JSON/msgpack value must have exactly
#: (bool is no int here, and no number is a string).
_STRICT_REQUEST = {"version": (int,), "method": (str,)}
_STRICT_SURFACE = {"name": (str,), "degree_u": (int,), "degree_v": (int,)}
_TYPE_NAMES = {int: "an integer", str: "a string"}


def _parse_int(text: str) -> int:
    digits = len(text.lstrip("-"))
    if digits > MAX_INT_DIGITS:
        raise ServiceError(
            400,
            "",
            f"body: an integer literal has {digits} digits, the limit is {MAX_INT_DIGITS}",
            limit=MAX_INT_DIGITS,
        )
    return int(text)


def _object(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    if len(pairs) > MAX_OBJECT_KEYS:
        raise ServiceError(
            422,
            "",
            f"body: an object has {len(pairs):,} keys, the limit is {MAX_OBJECT_KEYS} "
            f"(unknown keys are refused)",
            limit=MAX_OBJECT_KEYS,
        )
    return dict(pairs)


def load_request_json(body: bytes, max_bytes: int) -> Any:
    """JSON bytes to Python objects with integer literals and key counts bounded."""
    if len(body) > max_bytes:
        raise ServiceError(413, "body", f"body: {len(body)} bytes, the limit is {max_bytes} bytes")
    try:
        return json.loads(body, parse_int=_parse_int, object_pairs_hook=_object)
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as exc:
        raise ServiceError(400, "", f"malformed JSON: {exc}") from None
    except ValueError as exc:  # any other refusal of a literal by the parser
        raise ServiceError(400, "", f"malformed JSON: {exc}") from None


def load_request(body: bytes, media: str, max_bytes: int) -> Any:
    """Decode a request body of ``media`` (JSON or msgpack) with every size bounded."""
    if media == MSGPACK:
        try:
            return load_msgpack(body, max_bytes)
        except ProtocolError as exc:
            raise ServiceError.from_protocol(exc) from None
    return load_request_json(body, max_bytes)


def _key_text(key: Any) -> str:
    text = key if isinstance(key, str) else repr(key)
    return text if len(text) <= 50 else text[:47] + "..."


def _check_keys(obj: dict, allowed: tuple[str, ...], path: str) -> None:
    for key in obj:
        if key not in allowed:
            name = _key_text(key)
            where = f"{path}.{name}" if path else name
            raise ServiceError(
                422, where, f"{where}: unknown field; allowed are {', '.join(allowed)}"
            )


def _check_types(obj: dict, strict: dict[str, tuple[type, ...]], path: str) -> None:
    for key, types in strict.items():
        if key in obj and obj[key] is not None:
            value = obj[key]
            if isinstance(value, bool) or not isinstance(value, types):
                where = f"{path}.{key}" if path else key
                raise ServiceError(
                    422,
                    where,
                    f"{where}: must be {_TYPE_NAMES[types[0]]}, got {type(value).__name__}",
                )


def precheck(doc: Any, max_surfaces: int) -> None:
    """Refuse, before any validation, what would make validation expensive or lax:
    unknown keys (the first one), too many patches (by the list's length), scalar
    fields of the wrong type."""
    if not isinstance(doc, dict):
        raise ServiceError(422, "", f"the request must be an object, got {type(doc).__name__}")
    _check_keys(doc, REQUEST_FIELDS, "")
    _check_types(doc, _STRICT_REQUEST, "")
    items: list[tuple[str, Any]] = []
    surfaces = doc.get("surfaces")
    if surfaces is not None:
        if not isinstance(surfaces, list):
            raise ServiceError(
                422, "surfaces", f"surfaces: must be an array, got {type(surfaces).__name__}"
            )
        if len(surfaces) > max_surfaces:
            raise ServiceError(
                422,
                "surfaces",
                f"surfaces: {len(surfaces)} patches, the limit is {max_surfaces}",
                limit=max_surfaces,
            )
        items = [(f"surfaces[{i}]", s) for i, s in enumerate(surfaces)]
    elif doc.get("surface") is not None:
        items = [("surface", doc["surface"])]
    for path, surface in items:
        if isinstance(surface, dict):
            _check_keys(surface, SURFACE_FIELDS, path)
            _check_types(surface, _STRICT_SURFACE, path)


def check_limits(req: TessellateRequest, s: Settings) -> None:
    """The service's limits, each a 422 naming the field and the limit."""
    surfaces = req.surface_list
    if len(surfaces) > s.max_surfaces:
        raise ServiceError(
            422,
            "surfaces",
            f"surfaces: {len(surfaces)} patches, the limit is {s.max_surfaces}",
            limit=s.max_surfaces,
        )
    total = 0
    for i, surface in enumerate(surfaces):
        path = req.surface_path(i)
        for key in ("degree_u", "degree_v"):
            degree = getattr(surface, key)
            if degree > s.max_degree:
                raise ServiceError(
                    422,
                    f"{path}.{key}",
                    f"{path}.{key}: degree {degree}, the limit is {s.max_degree}",
                    limit=s.max_degree,
                )
        n = int(surface.control_points.shape[0] * surface.control_points.shape[1])
        total += n
        if total > s.max_control_points:
            where = (
                f"{path}.control_points: {n} control points"
                if total == n
                else f"{path}.control_points: {total} control points in patches 0..{i}"
            )
            raise ServiceError(
                422,
                f"{path}.control_points",
                f"{where}, the limit is {s.max_control_points} per request",
                limit=s.max_control_points,
            )


def digests(req: TessellateRequest) -> tuple[str, str]:
    """``(surfaces_digest, mesh_digest)`` of a validated request."""
    surfaces_hex = surface_digest(req.surface_list)
    # a two-sided mesh is another mesh of the same surfaces: its own cache key
    method = req.method + ("+two_sided" if req.two_sided else "")
    return surfaces_hex, mesh_digest(surfaces_hex, req.eps, method)


@dataclass(frozen=True)
class Prepared:
    """A validated request, ready to be looked up and run: plain data (picklable)."""

    surfaces_digest: str
    digest: str
    eps: float
    method: str
    measure: bool
    spec: JobSpec


def job_spec(req: TessellateRequest, s: Settings) -> JobSpec:
    budget = min(s.max_triangles, s.max_measure_triangles) if req.measure else s.max_triangles
    arrays = tuple(NurbsSurface.from_model(m) for m in req.surface_list)
    field = "surface" if req.surface is not None else "surfaces"
    return JobSpec(
        arrays,
        req.eps,
        req.method,
        budget,
        req.measure,
        field,
        s.job_time_limit_s,
        two_sided=req.two_sided,
    )


def prepare(body: bytes, media: str, settings: Settings) -> Prepared:
    """Decode, pre-check, validate, check limits and digest ``body``.

    Raises :class:`ServiceError` (400 malformed, 413 too large, 422 invalid).
    """
    doc = load_request(body, media, settings.max_body_bytes)
    precheck(doc, settings.max_surfaces)
    try:
        req = parse_tessellate_request(doc)
    except ProtocolError as exc:
        raise ServiceError.from_protocol(exc) from None
    del doc  # the nested lists of a large body: freed before the arrays are copied again
    check_limits(req, settings)
    surfaces_hex, digest = digests(req)
    return Prepared(surfaces_hex, digest, req.eps, req.method, req.measure, job_spec(req, settings))
