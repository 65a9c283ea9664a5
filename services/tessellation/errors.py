"""One error shape for every failure: ``{"error": {"status", "field", "message", ...}}``.

:class:`ServiceError` is raised anywhere in a request; the handlers installed
by :func:`install_handlers` turn it, FastAPI's own validation errors and
Starlette's 404/405 into that shape (:class:`protocol.tessellation.ErrorResponse`).
"""

from __future__ import annotations

import json
import logging
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.responses import Response

from protocol.codec import ProtocolError

log = logging.getLogger("mmt.tessellation")

#: ProtocolError.kind -> HTTP status.
PROTOCOL_STATUS = {"too_large": 413, "malformed": 400}


class ServiceError(Exception):
    """An HTTP error with the field it is about. ``extra`` lands in the error object."""

    def __init__(
        self,
        status: int,
        field: str,
        message: str,
        headers: dict[str, str] | None = None,
        **extra: Any,
    ) -> None:
        super().__init__(message)
        self.status, self.field, self.message = status, field, message
        self.headers = headers or {}
        self.extra = {k: v for k, v in extra.items() if v is not None}

    @classmethod
    def from_protocol(cls, exc: ProtocolError) -> ServiceError:
        """413 for too large, 400 for malformed, 422 for anything invalid."""
        return cls(PROTOCOL_STATUS.get(exc.kind, 422), exc.field, str(exc))


def error_response(
    status: int, field: str, message: str, headers: dict[str, str] | None = None, **extra: Any
) -> Response:
    detail = {"status": status, "field": field, "message": message, **extra}
    return Response(
        json.dumps({"error": detail}).encode(),
        status_code=status,
        media_type="application/json",
        headers=headers,
    )


def _loc_to_field(loc: tuple[Any, ...]) -> str:
    parts = [p for p in loc if p not in ("body", "query", "path", "header")]
    out = ""
    for p in parts:
        out += f"[{p}]" if isinstance(p, int) else (f".{p}" if out else str(p))
    return out


def install_handlers(app: FastAPI) -> None:
    @app.exception_handler(ServiceError)
    async def _service_error(request: Request, exc: ServiceError) -> Response:
        return error_response(exc.status, exc.field, exc.message, exc.headers, **exc.extra)

    @app.exception_handler(RequestValidationError)
    async def _validation_error(request: Request, exc: RequestValidationError) -> Response:
        errors = exc.errors()
        first = errors[0] if errors else {"loc": (), "msg": "invalid request"}
        field = _loc_to_field(tuple(first.get("loc", ())))
        msg = str(first.get("msg", "invalid"))
        return error_response(422, field, f"{field}: {msg}" if field else msg)

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(request: Request, exc: StarletteHTTPException) -> Response:
        field = "path" if exc.status_code == 404 else ("method" if exc.status_code == 405 else "")
        message = f"{request.method} {request.url.path}: {exc.detail}"
        return error_response(exc.status_code, field, message, dict(exc.headers or {}))

    @app.exception_handler(Exception)
    async def _unexpected(request: Request, exc: Exception) -> Response:
        # a bug, not the client's fault; logged with the traceback
        log.exception("unhandled error on %s %s", request.method, request.url.path)
        return error_response(500, "", f"internal error ({type(exc).__name__}); see server log")
