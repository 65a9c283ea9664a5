"""The HTTP tessellation service: ``create_app(settings)`` builds the FastAPI app.

Routes
------
``POST /v1/tessellate``
    JSON or msgpack :class:`protocol.tessellation.TessellateRequest` in; the mesh
    out in the format the ``Accept`` header asks for (see
    :mod:`services.tessellation.formats`). ``ETag`` = mesh digest + representation; a matching
    ``If-None-Match`` gets ``304`` without any work. (The POST is a safe,
    idempotent query with a body, which is why it answers 304 like a GET.)
``GET /v1/meshes/{digest}``
    A cached mesh. ``digest`` is either the mesh digest (``ETag``,
    ``stats.digest``; ``eps``/``method``, if given, must agree) or the surface
    digest (``X-Surface-Digest``) together with ``eps`` and ``method``.
``GET /healthz``
    Liveness and pool/cache state; never needs the token.
``GET /metrics``
    Prometheus text (see :mod:`services.tessellation.metrics`).
``GET /docs``, ``GET /openapi.json``
    The OpenAPI description.

Every error is ``{"error": {"status", "field", "message", ...}}``: 400 malformed
body, 401 token, 404 unknown mesh, 406 ``Accept``, 408 body timeout, 413 body
size, 415 ``Content-Type``, 422 invalid field or limit (triangle budget and CPU
budget errors carry ``smallest_eps``), 503 queue full or job lost twice
(``Retry-After``), 507 a worker out of memory. A client gone mid-body: 499.
"""

from __future__ import annotations

import asyncio
import inspect
from contextlib import asynccontextmanager
from typing import Annotated, Any

from fastapi import FastAPI, Path, Query, Request
from fastapi.openapi.utils import get_openapi
from starlette.requests import ClientDisconnect
from starlette.responses import Response

from protocol.mesh import MeshModel
from protocol.tessellation import (
    ErrorResponse,
    HealthResponse,
    TessellateRequest,
    available_methods,
    check_method,
)
from protocol.version import __version__
from services.tessellation.auth import BearerAuthMiddleware
from services.tessellation.cache import CachedMesh
from services.tessellation.digest import DIGEST_PATTERN
from services.tessellation.errors import ServiceError, install_handlers
from services.tessellation.formats import (
    FILE_SUFFIXES,
    GLB,
    JSON,
    MESH_MEDIA_TYPES,
    MSGPACK,
    OBJ,
    STL,
    NotAcceptable,
    canonical_media_type,
    negotiate,
)
from services.tessellation.metrics import MetricsMiddleware
from services.tessellation.requests import prepare
from services.tessellation.service import TessellationService
from services.tessellation.settings import Settings

API_DESCRIPTION = """\
NURBS surfaces in (the testbed's fixed surface format, JSON or msgpack), a triangle mesh
out whose two-sided Hausdorff distance to the surface is bounded by `stats.error_bound`.

* The response format follows `Accept`: `application/json`, `application/msgpack`
  (arrays as raw little-endian bytes: float32 vertices/normals, uint32 faces, plus shapes),
  `model/obj`, `model/stl`, `model/gltf-binary` (stats in `X-*` headers).
* `ETag` is the digest of the canonical surfaces + eps + method, plus the representation
  (`"<digest>.json"`, `.msgpack`, `.obj`, `.stl`, `.glb`; `+measured` for a measured mesh), with
  `Vary: Accept`; `If-None-Match` with that tag or the bare digest gets 304.
* `stats.error_bound` includes the float32 / OBJ rounding of the served vertices.
* Errors are always `{"error": {"status", "field", "message", ...}}`.
* With `MMT_API_TOKEN` set, everything but `/healthz` and these docs needs
  `Authorization: Bearer <token>`.
"""

#: Request body media types.
REQUEST_MEDIA_TYPES = (JSON, MSGPACK)

_ERRORS = {
    400: "Malformed JSON or msgpack body.",
    401: "Missing or wrong bearer token (only when MMT_API_TOKEN is set).",
    404: "No cached mesh under this digest.",
    406: "No offered media type matches Accept.",
    408: "The request body did not arrive within the body timeout.",
    413: "Request body over the size limit.",
    415: "Content-Type is neither application/json nor application/msgpack.",
    422: "A field is invalid or over a limit; triangle budget errors carry smallest_eps.",
    503: "Every worker is busy and the queue is full, or a worker died under the job twice; "
    "see Retry-After.",
    507: "A worker ran out of memory on this job (the server's failure; retry later).",
}


def _error_responses(*codes: int) -> dict[int | str, dict[str, Any]]:
    return {code: {"model": ErrorResponse, "description": _ERRORS[code]} for code in codes}


# -- request helpers -----------------------------------------------------------
class ClientGone(Exception):
    """The client went away before its request body was complete (nothing to answer)."""


async def read_body(request: Request, limit: int, timeout_s: float | None = None) -> bytes:
    """The request body, refusing more than ``limit`` bytes before reading them.

    A body that does not arrive within ``timeout_s`` (a Content-Length larger than
    what is sent, a stalled upload) is a ``408``; a client that disconnects mid-body
    raises :class:`ClientGone`.
    """
    declared = request.headers.get("content-length")
    if declared is not None:
        try:
            size = int(declared)
        except ValueError:
            raise ServiceError(400, "Content-Length", "Content-Length: not an integer") from None
        if size > limit:
            raise ServiceError(
                413, "body", f"body: {size} bytes, the limit is {limit} bytes", limit=limit
            )
    chunks, total = [], 0

    async def receive() -> None:
        nonlocal total
        async for chunk in request.stream():
            total += len(chunk)
            if total > limit:
                raise ServiceError(
                    413,
                    "body",
                    f"body: over {limit} bytes, the limit is {limit} bytes",
                    limit=limit,
                )
            chunks.append(chunk)

    try:
        async with asyncio.timeout(timeout_s):
            await receive()
    except TimeoutError:
        raise ServiceError(
            408,
            "body",
            f"body: {total} bytes arrived in {timeout_s:g} s"
            + (f" of the {declared} declared" if declared is not None else "")
            + f"; the limit is {timeout_s:g} s per body",
            headers={"Connection": "close"},
            limit=timeout_s,
        ) from None
    except ClientDisconnect:
        raise ClientGone from None
    return b"".join(chunks)


def request_media_type(request: Request) -> str:
    """The body's media type (JSON when absent); 415 for anything else."""
    header = request.headers.get("content-type")
    media = canonical_media_type(header) if header else JSON
    if media not in REQUEST_MEDIA_TYPES:
        raise ServiceError(
            415,
            "Content-Type",
            f"Content-Type: {header!r} is not accepted; send {' or '.join(REQUEST_MEDIA_TYPES)}",
        )
    return media


def response_media_type(request: Request) -> str:
    try:
        return negotiate(request.headers.get("accept"))
    except NotAcceptable as exc:
        raise ServiceError(406, "Accept", str(exc)) from None


def etag_matches(header: str | None, tags: str | tuple[str, ...], exists: bool) -> bool:
    """Does ``If-None-Match`` name one of ``tags`` (or ``*`` while the mesh exists)?

    ``tags`` are the representation's ETag and the bare mesh digest (a client that
    knows ``stats.digest`` names the mesh in any format), without quotes.
    """
    if not header:
        return False
    wanted = (tags,) if isinstance(tags, str) else tags
    for tag in header.split(","):
        tag = tag.strip()
        if tag == "*":
            if exists:
                return True
            continue
        if tag.startswith("W/"):
            tag = tag[2:]
        if tag.strip('"') in wanted:
            return True
    return False


def entry_tags(entry: CachedMesh, media: str) -> tuple[str, ...]:
    return (entry.etag(media).strip('"'), entry.digest)


def not_modified(etag: str, surfaces_hex: str | None = None) -> Response:
    headers = {"ETag": etag, "Vary": "Accept"}
    if surfaces_hex:
        headers["X-Surface-Digest"] = surfaces_hex
    return Response(status_code=304, headers=headers)


def decode_request(service: TessellationService, body: bytes, media: str):
    """Decode, validate, check limits, digest (inline). Raises :class:`ServiceError`."""
    return prepare(body, media, service.settings)


async def mesh_response(
    service: TessellationService, entry: CachedMesh, media: str, state: str
) -> Response:
    body = await service.body(entry, media)
    headers = {**entry.headers, "ETag": entry.etag(media), "X-Cache": state}
    if media in FILE_SUFFIXES:
        name = f"mesh-{entry.digest[:16]}.{FILE_SUFFIXES[media]}"
        headers["Content-Disposition"] = f'attachment; filename="{name}"'
    return Response(body, media_type=media, headers=headers)


# -- OpenAPI ---------------------------------------------------------------------
_STATS_HEADERS = {
    "ETag": "Mesh digest: canonical surfaces + eps + method (+ software version).",
    "X-Surface-Digest": "Digest of the canonical surfaces alone.",
    "X-Cache": "hit, miss (computed now) or joined (shared an identical running job).",
    "X-Triangles": "Triangle count.",
    "X-Vertices": "Vertex count.",
    "X-Error-Bound": "Certified two-sided Hausdorff bound, model units.",
    "X-Measured-Error": "Measured Hausdorff error (when measure was asked).",
    "X-Method": "Tessellation method.",
    "X-Eps": "Requested tolerance.",
    "X-Seconds": "Tessellation time on the worker.",
}


def _mesh_content() -> dict[str, Any]:
    binary = {"type": "string", "format": "binary"}
    return {
        JSON: {"schema": {"$ref": "#/components/schemas/MeshModel"}},
        MSGPACK: {
            "schema": binary,
            "example": "MeshModel with arrays as {dtype, shape, data}: <f4 vertices and normals, "
            "<u4 faces, raw little-endian bytes",
        },
        OBJ: {"schema": {"type": "string"}},
        STL: {"schema": binary},
        GLB: {"schema": binary},
    }


def _example_request() -> dict[str, Any]:
    """The unit NURBS sphere at eps 0.01: a request that works as it stands."""
    from tessellator.shapes import sphere

    return {"surface": sphere().to_dict(), "eps": 0.01}


def _openapi_for(app: FastAPI, settings: Settings) -> dict[str, Any]:
    schema = get_openapi(
        title=app.title,
        version=app.version,
        description=app.description,
        routes=app.routes,
    )
    components = schema.setdefault("components", {}).setdefault("schemas", {})
    for model, mode in ((TessellateRequest, "validation"), (MeshModel, "serialization")):
        body = model.model_json_schema(ref_template="#/components/schemas/{model}", mode=mode)
        components.update(body.pop("$defs", {}))
        components[model.__name__] = body
    ref = {"$ref": "#/components/schemas/TessellateRequest"}
    paths = schema["paths"]
    content: dict[str, Any] = {media: {"schema": ref} for media in REQUEST_MEDIA_TYPES}
    content[JSON]["example"] = _example_request()
    paths["/v1/tessellate"]["post"]["requestBody"] = {"required": True, "content": content}
    headers = {
        name: {"description": text, "schema": {"type": "string"}}
        for name, text in _STATS_HEADERS.items()
    }
    for path, verb in (("/v1/tessellate", "post"), ("/v1/meshes/{digest}", "get")):
        responses = paths[path][verb]["responses"]
        responses["200"] = {
            "description": "The mesh, in the format Accept asks for (JSON when absent).",
            "headers": headers,
            "content": _mesh_content(),
        }
        responses["304"] = {
            "description": "If-None-Match names this mesh's ETag.",
            "headers": {"ETag": headers["ETag"]},
        }
    if settings.api_token:
        schema["components"]["securitySchemes"] = {"bearer": {"type": "http", "scheme": "bearer"}}
        for path, item in paths.items():
            if path not in ("/healthz",):
                for operation in item.values():
                    operation["security"] = [{"bearer": []}]
    return schema


# -- the app ---------------------------------------------------------------------
def _install_offline_docs(app: FastAPI) -> None:
    """Swagger UI at ``/docs`` from the ``swagger-ui-bundle`` package's files.

    FastAPI's default page makes the browser load Swagger UI from a CDN, which
    leaves it blank on an offline lab machine; these files ship with the install.
    """
    import swagger_ui_bundle  # Swagger UI's static files as a Python package (offline /docs)
    from fastapi.openapi.docs import get_swagger_ui_html
    from starlette.staticfiles import StaticFiles

    app.mount(
        "/docs/static", StaticFiles(directory=swagger_ui_bundle.swagger_ui_path), name="docs-static"
    )

    @app.get("/docs", include_in_schema=False)
    async def docs() -> Response:
        return get_swagger_ui_html(
            openapi_url=app.openapi_url or "/openapi.json",
            title=f"{app.title} - docs",
            swagger_js_url="/docs/static/swagger-ui-bundle.js",
            swagger_css_url="/docs/static/swagger-ui.css",
            swagger_favicon_url="/docs/static/favicon-32x32.png",
        )


def _no_framework_telemetry() -> dict[str, Any]:
    """Newer FastAPI wraps every request in OpenTelemetry spans and metrics; the
    service has its own Prometheus metrics, and must never export anywhere, so
    that layer is switched off where it exists (older FastAPI has no such option)."""
    if "telemetry" in inspect.signature(FastAPI.__init__).parameters:
        off = ("tracing", "metrics", "logs", "operation_spans", "auto_configure")
        return {"telemetry": dict.fromkeys(off, False)}
    return {}


def create_app(settings: Settings | None = None) -> FastAPI:
    """Build the service. ``settings`` defaults to :meth:`Settings.from_env`.

    The worker pool starts (and warms) in the app's lifespan; without a
    lifespan (a bare ASGI transport) it starts on the first job.
    """
    settings = settings or Settings.from_env()
    service = TessellationService(settings)

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        await service.start()
        try:
            yield
        finally:
            await service.stop()

    app = FastAPI(
        title="MMT tessellation service",
        version=__version__,
        description=API_DESCRIPTION,
        lifespan=lifespan,
        docs_url=None,  # served below from local files: no CDN, works offline
        **_no_framework_telemetry(),
    )
    _install_offline_docs(app)
    app.state.service = service
    app.state.settings = settings
    install_handlers(app)

    @app.post(
        "/v1/tessellate",
        summary="Tessellate NURBS surfaces to tolerance eps",
        responses=_error_responses(400, 401, 406, 408, 413, 415, 422, 503, 507),
        response_class=Response,
    )
    async def tessellate(request: Request) -> Response:
        media = response_media_type(request)
        body_media = request_media_type(request)
        try:
            body = await read_body(request, settings.max_body_bytes, settings.body_timeout_s)
        except ClientGone:
            service.metrics.client_gone.inc()
            return Response(status_code=499)  # nobody reads it; counted apart from errors
        inm = request.headers.get("if-none-match")
        key = service.validated.key(body, body_media)
        entry = service.known_hit(key)
        if entry is not None:
            if etag_matches(inm, entry_tags(entry, media), True):
                return not_modified(entry.etag(media), entry.surfaces_digest)
            return await mesh_response(service, entry, media, "hit")
        prep = await service.prepare(body, body_media)
        del body
        service.validated.put(key, (prep.surfaces_digest, prep.digest, prep.measure))
        known = service.cached_quietly(prep.digest, prep.measure)
        tags = (known.etag(media).strip('"'),) if known is not None else ()
        if etag_matches(inm, (*tags, prep.digest), service.exists(prep.digest)):
            etag = known.etag(media) if known is not None else f'"{prep.digest}"'
            return not_modified(etag, prep.surfaces_digest)
        entry, state = await service.mesh(prep, media)
        return await mesh_response(service, entry, media, state)

    @app.get(
        "/v1/meshes/{digest}",
        summary="A cached mesh by digest",
        responses=_error_responses(401, 404, 406, 422),
        response_class=Response,
    )
    async def get_mesh(
        request: Request,
        digest: Annotated[
            str,
            Path(
                pattern=DIGEST_PATTERN,
                description="Mesh digest (ETag), or surface digest (X-Surface-Digest) with eps.",
            ),
        ],
        eps: Annotated[
            float | None,
            Query(gt=0, allow_inf_nan=False, description="Tolerance the mesh was made for."),
        ] = None,
        method: Annotated[
            str | None,
            Query(
                description="Method the mesh was made with (default: the service's default).",
                json_schema_extra={"enum": list(available_methods())},
            ),
        ] = None,
    ) -> Response:
        media = response_media_type(request)
        if method is not None:
            try:
                check_method(method)
            except ValueError as exc:
                raise ServiceError(422, "method", f"method: {exc}") from None
        entry = service.lookup(digest, eps, method)
        if entry is None:
            asked = "".join(
                f", {k}={v}" for k, v in (("eps", eps), ("method", method)) if v is not None
            )
            raise ServiceError(
                404,
                "digest",
                f"digest: no cached mesh for {digest}{asked}; POST /v1/tessellate computes it",
            )
        if etag_matches(request.headers.get("if-none-match"), entry_tags(entry, media), True):
            return not_modified(entry.etag(media), entry.surfaces_digest)
        return await mesh_response(service, entry, media, "hit")

    @app.get("/healthz", summary="Liveness and pool/cache state", response_model=HealthResponse)
    async def healthz() -> HealthResponse:
        pool = service.pool
        return HealthResponse(
            status="ok" if pool.ready else "starting",
            version=__version__,
            methods=list(available_methods()),
            workers=pool.workers,
            jobs_running=pool.running,
            jobs_waiting=pool.waiting,
            queue_capacity=pool.capacity,
            cache_entries=len(service.cache),
            cache_bytes=service.cache.nbytes,
            cache_max_bytes=service.cache.max_bytes,
        )

    @app.get(
        "/metrics",
        summary="Prometheus metrics",
        response_class=Response,
        responses={
            200: {"content": {"text/plain": {"schema": {"type": "string"}}}},
            **_error_responses(401),
        },
    )
    async def metrics() -> Response:
        return Response(service.metrics.render(), media_type=service.metrics.content_type)

    app.openapi = lambda: app.openapi_schema or _cache_schema(app, _openapi_for(app, settings))
    if settings.api_token:
        app.add_middleware(BearerAuthMiddleware, token=settings.api_token)
    app.add_middleware(MetricsMiddleware, metrics=service.metrics)
    return app


def _cache_schema(app: FastAPI, schema: dict[str, Any]) -> dict[str, Any]:
    app.openapi_schema = schema
    return schema


__all__ = ["MESH_MEDIA_TYPES", "Settings", "create_app"]
