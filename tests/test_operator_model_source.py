"""Model sources: local tessellation and the HTTP tessellation service (emulated by an
httpx transport that speaks the service's format)."""

from __future__ import annotations

import json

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
from protocol.codec import encode_msgpack
from protocol.mesh import MeshModel
from protocol.scene import parse_scene
from tessellator import tessellate

SCENE = parse_scene("""
objects:
  - name: ball
    shape: sphere
    scale: 0.5
    eps: 0.02
    material: {stiffness: 500}
""")


def fake_service(requests: list):
    """``POST /v1/tessellate`` -> msgpack MeshModel, like the real service."""

    def handler(request: httpx.Request) -> httpx.Response:
        requests.append(request)
        if request.url.path != "/v1/tessellate":
            return httpx.Response(404, json={"detail": "not found"})
        body = json.loads(request.content)
        if body["eps"] < 0.01:
            return httpx.Response(
                422, json={"detail": "eps: 0.001 needs about 2,000,000 triangles, over the budget"}
            )
        mesh = tessellate(body.get("surface") or body["surfaces"], body["eps"], body["method"])
        model = MeshModel.from_arrays(mesh.vertices, mesh.faces, mesh.normals, mesh.stats)
        return httpx.Response(
            200, content=encode_msgpack(model), headers={"content-type": "application/msgpack"}
        )

    return httpx.MockTransport(handler)


def test_local_tessellation():
    mesh = LocalTessellation().mesh(SCENE, SCENE.objects[0])
    assert mesh.stats["eps"] == 0.02 and mesh.triangles > 100
    assert np.abs(np.linalg.norm(mesh.vertices, axis=1) - 1).max() < 1e-9  # unscaled


def test_http_source_posts_the_documented_request_and_decodes_msgpack():
    requests = []
    src = HttpTessellation("http://tess.test:8000/", transport=fake_service(requests))
    mesh = src.mesh(SCENE, SCENE.objects[0])
    req = requests[0]
    assert req.method == "POST" and str(req.url) == "http://tess.test:8000/v1/tessellate"
    assert req.headers["accept"] == "application/msgpack"
    body = json.loads(req.content)
    assert set(body) == {"surface", "eps", "method"} and body["eps"] == 0.02
    local = LocalTessellation().mesh(SCENE, SCENE.objects[0])
    assert mesh.faces.shape == local.faces.shape
    np.testing.assert_allclose(mesh.vertices, local.vertices, atol=1e-6)  # float32 on the wire
    geometry = geometry_from_mesh(mesh, 0.5, SCENE.workspace)
    world = World.from_scene(SCENE, [geometry])
    assert script_target(world, 0)["point"][2] == pytest.approx(0.0125, abs=1e-6)


def test_http_errors_are_one_line_and_name_the_object():
    src = HttpTessellation("http://tess.test", transport=fake_service([]))
    fine = SCENE.model_copy(
        update={"objects": [SCENE.objects[0].model_copy(update={"eps": 0.001})]}
    )
    with pytest.raises(
        ModelSourceError,
        match=r"ball: http://tess.test/v1/tessellate answered "
        r"422: eps: 0.001 needs",
    ):
        src.mesh(fine, fine.objects[0])


def test_http_bad_reply_and_size_limit():
    def garbage(request):
        return httpx.Response(200, content=b"\x92\x01\x02")

    src = HttpTessellation("http://tess.test", transport=httpx.MockTransport(garbage))
    with pytest.raises(ModelSourceError, match="bad mesh from"):
        src.mesh(SCENE, SCENE.objects[0])
    src = HttpTessellation("http://tess.test", transport=fake_service([]), max_bytes=1000)
    with pytest.raises(ModelSourceError, match="exceeds 1000 bytes"):
        src.mesh(SCENE, SCENE.objects[0])


def test_unreachable_service_and_bad_url():
    def down(request):
        raise httpx.ConnectError("connection refused")

    src = HttpTessellation("http://127.0.0.1:9", transport=httpx.MockTransport(down))
    with pytest.raises(ModelSourceError, match="cannot reach"):
        src.mesh(SCENE, SCENE.objects[0])
    with pytest.raises(ModelSourceError, match="http://"):
        make_source("ftp://x")
    assert isinstance(make_source(None), LocalTessellation)
