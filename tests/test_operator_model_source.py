"""Model sources: local tessellation and the HTTP tessellation service.

The HTTP source is tested against the real service app (its real request validation,
budget errors and ``{"error": {"field", "message", ...}}`` bodies), reached through
``httpx.ASGITransport`` by a small synchronous bridge (the source's client is
synchronous, ASGITransport is async only): no socket, no fake replies.
"""

from __future__ import annotations

import asyncio
import json
import socket

import httpx
import numpy as np
import pytest

from operator_client.client import script_target
from operator_client.model_source import (
    HttpTessellation,
    LocalTessellation,
    ModelSourceError,
    make_source,
)
from operator_client.world import World, geometry_from_mesh
from protocol.scene import parse_scene
from services.tessellation import Settings, create_app

SCENE = parse_scene("""
objects:
  - name: ball
    shape: sphere
    scale: 0.5
    eps: 0.02
    material: {stiffness: 500}
""")
BASE = "http://tess.test:8000"
TOKEN = "s3cret"
BUDGET = 5_000  # triangles: the service refuses eps = 0.001 on the sphere


class AppTransport(httpx.BaseTransport):
    """Synchronous httpx transport into an ASGI app.

    Each request runs to completion through ``httpx.ASGITransport`` in its own event
    loop; the reply's raw bytes (still encoded as the app sent them) are handed to the
    synchronous client, which streams and decodes them as it would from a socket.
    """

    def __init__(self, app) -> None:
        self.asgi = httpx.ASGITransport(app=app)
        self.requests: list[httpx.Request] = []

    def handle_request(self, request: httpx.Request) -> httpx.Response:
        self.requests.append(request)

        async def exchange():
            reply = await self.asgi.handle_async_request(request)
            raw = b"".join([chunk async for chunk in reply.stream])
            return reply.status_code, reply.headers, raw

        status, headers, raw = asyncio.run(exchange())
        return httpx.Response(status, headers=headers, stream=httpx.ByteStream(raw))


def _app(**settings):
    app = create_app(
        Settings(workers=1, queue_depth=2, max_triangles=BUDGET, warm=False, **settings)
    )
    asyncio.run(app.state.service.start())
    return app


@pytest.fixture(scope="module")
def service():
    app = _app()
    yield app
    app.state.service.pool.shutdown()


@pytest.fixture(scope="module")
def private_service():
    app = _app(api_token=TOKEN)
    yield app
    app.state.service.pool.shutdown()


def with_eps(eps: float):
    obj = SCENE.objects[0].model_copy(update={"eps": eps})
    return SCENE.model_copy(update={"objects": [obj]}), obj


def service_error(app, body: dict, **headers) -> tuple[int, dict]:
    """What the app itself answers to ``body`` (status, the error object)."""

    async def go():
        transport = httpx.ASGITransport(app=app)
        async with httpx.AsyncClient(transport=transport, base_url=BASE) as c:
            return await c.post("/v1/tessellate", json=body, headers=headers)

    reply = asyncio.run(go())
    return reply.status_code, reply.json()["error"]


def test_local_tessellation():
    mesh = LocalTessellation().mesh(SCENE, SCENE.objects[0])
    assert mesh.stats["eps"] == 0.02 and mesh.triangles > 100
    assert np.abs(np.linalg.norm(mesh.vertices, axis=1) - 1).max() < 1e-9  # unscaled


def test_http_source_posts_the_documented_request_and_decodes_msgpack(service):
    transport = AppTransport(service)
    src = HttpTessellation(f"{BASE}/", transport=transport)
    mesh = src.mesh(SCENE, SCENE.objects[0])
    req = transport.requests[0]
    assert req.method == "POST" and str(req.url) == f"{BASE}/v1/tessellate"
    assert req.headers["accept"] == "application/msgpack"
    body = json.loads(req.content)
    assert set(body) == {"surface", "eps", "method"} and body["eps"] == 0.02
    local = LocalTessellation().mesh(SCENE, SCENE.objects[0])
    assert mesh.faces.shape == local.faces.shape
    np.testing.assert_allclose(mesh.vertices, local.vertices, atol=1e-6)  # float32 on the wire
    # the service adds the wire's float32 rounding to the tessellator's float64 bound
    assert mesh.stats["error_bound_float64"] == pytest.approx(local.stats["error_bound"])
    assert mesh.stats["error_bound"] >= local.stats["error_bound"]
    assert mesh.stats["method"] == local.stats["method"] and mesh.stats["certified"]
    geometry = geometry_from_mesh(mesh, 0.5, SCENE.workspace)
    world = World.from_scene(SCENE, [geometry])
    assert script_target(world, 0)["point"][2] == pytest.approx(0.0125, abs=1e-6)


def test_service_errors_are_one_line_naming_the_object_and_the_services_message(service):
    """The real 422 body (``{"error": {"field": "eps", "message": ...}}``) becomes one line
    with the object's name, the endpoint, the status and the service's own message."""
    src = HttpTessellation(BASE, transport=AppTransport(service))
    scene, obj = with_eps(0.001)
    status, err = service_error(service, src.request_body(scene, obj))
    assert status == 422 and err["field"] == "eps" and err["limit"] == BUDGET
    with pytest.raises(ModelSourceError) as info:
        src.mesh(scene, obj)
    text = str(info.value)
    assert text == f"ball: {BASE}/v1/tessellate answered 422: {' '.join(err['message'].split())}"
    assert "\n" not in text and "needs at least" in text and f"{BUDGET:,}" in text


def test_token_is_sent_and_a_missing_one_is_reported(private_service):
    scene, obj = SCENE, SCENE.objects[0]
    anonymous = HttpTessellation(BASE, transport=AppTransport(private_service), token="")
    status, err = service_error(private_service, anonymous.request_body(scene, obj))
    assert status == 401 and err["field"] == "Authorization"
    with pytest.raises(ModelSourceError, match=r"ball: .* answered 401: Authorization: "):
        anonymous.mesh(scene, obj)
    wrong = HttpTessellation(BASE, transport=AppTransport(private_service), token="nope")
    with pytest.raises(ModelSourceError, match="401: Authorization: the bearer token is wrong"):
        wrong.mesh(scene, obj)
    transport = AppTransport(private_service)
    mesh = HttpTessellation(BASE, transport=transport, token=TOKEN).mesh(scene, obj)
    assert transport.requests[0].headers["authorization"] == f"Bearer {TOKEN}"
    assert mesh.triangles > 100


def test_http_bad_reply_and_size_limit(service):
    def garbage(request):  # no real service sends this: the client must still cope
        return httpx.Response(200, content=b"\x92\x01\x02")

    src = HttpTessellation(BASE, transport=httpx.MockTransport(garbage))
    with pytest.raises(ModelSourceError, match="bad mesh from"):
        src.mesh(SCENE, SCENE.objects[0])
    src = HttpTessellation(BASE, transport=AppTransport(service), max_bytes=1000)
    with pytest.raises(ModelSourceError, match="exceeds 1000 bytes"):
        src.mesh(SCENE, SCENE.objects[0])


def test_unreachable_service_and_bad_url():
    with socket.socket() as sock:  # a port nobody listens on (bound, then released)
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    src = HttpTessellation(f"http://127.0.0.1:{port}", timeout=5)
    with pytest.raises(ModelSourceError, match=f"ball: cannot reach http://127.0.0.1:{port}/"):
        src.mesh(SCENE, SCENE.objects[0])
    with pytest.raises(ModelSourceError, match="http://"):
        make_source("ftp://x")
    assert isinstance(make_source(None), LocalTessellation)
