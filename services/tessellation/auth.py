"""Optional bearer-token auth (``MMT_API_TOKEN``).

When a token is configured, every path except the open ones (``/healthz`` for
liveness probes, ``/docs`` and ``/openapi.json``, which only describe the API)
needs ``Authorization: Bearer <token>``; otherwise ``401`` with
``WWW-Authenticate: Bearer``. The comparison is constant-time.
"""

from __future__ import annotations

import hmac
from collections.abc import Callable
from typing import Any

from services.tessellation.errors import error_response

OPEN_PATHS = frozenset({"/healthz", "/docs", "/docs/oauth2-redirect", "/openapi.json"})


class BearerAuthMiddleware:
    """Pure ASGI middleware that refuses requests without the configured token."""

    def __init__(self, app: Any, token: str) -> None:
        self.app = app
        self._expected = token.encode()

    def _authorized(self, scope: dict) -> bool:
        for name, value in scope.get("headers", ()):
            if name == b"authorization":
                # the scheme is case-insensitive (RFC 9110 11.1); the token is not
                scheme, _, credentials = value.strip().partition(b" ")
                ok = hmac.compare_digest(credentials.strip(), self._expected)
                return scheme.lower() == b"bearer" and ok
        return False

    async def __call__(self, scope: dict, receive: Callable, send: Callable) -> None:
        path = scope.get("path", "")
        if (
            scope["type"] != "http"
            or path in OPEN_PATHS
            or path.startswith("/docs/static/")
            or self._authorized(scope)
        ):
            await self.app(scope, receive, send)
            return
        has_header = any(name == b"authorization" for name, _ in scope.get("headers", ()))
        message = (
            "Authorization: the bearer token is wrong"
            if has_header
            else "Authorization: this service needs 'Authorization: Bearer <token>' (MMT_API_TOKEN)"
        )
        response = error_response(
            401, "Authorization", message, {"WWW-Authenticate": 'Bearer realm="mmt"'}
        )
        await response(scope, receive, send)
