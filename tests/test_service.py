"""The HTTP tessellation service, exercised with httpx against the real app.

Jobs run in the real process pool. Tests that need a job to stay on a worker
(identical concurrent requests, a full queue) use :func:`gated_job`, which
waits for a gate file before tessellating, and the time-limit test uses
:func:`stalled_job`, which never finishes on its own: the test decides when
(or whether) the job ends, so nothing depends on timing.
"""

from __future__ import annotations

import asyncio
import contextlib
import io
import json
import math
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import msgpack
import numpy as np
import pytest
import trimesh
from hypothesis import given
from hypothesis import strategies as st

from protocol import decode_msgpack
from protocol.mesh import MeshModel
from protocol.tessellation import available_methods, default_method
from services.tessellation import Settings, create_app
from services.tessellation.app import etag_matches
from services.tessellation.cache import CachedMesh, MeshCache
from services.tessellation.digest import mesh_digest, surface_digest
from services.tessellation.formats import (
    GLB,
    JSON,
    MSGPACK,
    OBJ,
    STL,
    NotAcceptable,
    encode_mesh,
    negotiate,
)
from services.tessellation.pool import _dead_jobs, ping, run_job
from tessellator import sphere, tessellate, torus

REPO = Path(__file__).resolve().parents[1]
GATE_ENV = "MMT_TEST_SERVICE_GATE"
WAIT_S = 60.0  # upper bound of every wait on the service's state (never reached when it works)


# -- helpers ----------------------------------------------------------------------
def gated_job(spec):
    """The real job, started only once the gate file named by $MMT_TEST_SERVICE_GATE exists."""
    gate = os.environ.get(GATE_ENV)
    deadline = time.monotonic() + WAIT_S
    while gate and not os.path.exists(gate) and time.monotonic() < deadline:
        time.sleep(0.005)
    return run_job(spec)


def run(coro):
    return asyncio.run(coro)


@contextlib.asynccontextmanager
async def client(app, **headers):
    transport = httpx.ASGITransport(app=app)
    async with httpx.AsyncClient(
        transport=transport, base_url="http://testserver", headers=headers, timeout=WAIT_S
    ) as c:
        yield c


async def wait_until(predicate, what: str) -> None:
    deadline = time.monotonic() + WAIT_S
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        await asyncio.sleep(0.005)


#: Requests name the certified grid method: its cost is small and known, whatever the
#: default method is (one test below covers the default).
METHOD = "global"


def sphere_request(eps: float = 0.002, **extra) -> dict:
    return {"surface": sphere().to_dict(), "eps": eps, "method": METHOD, **extra}


def sample(app, name: str, **labels) -> float:
    value = app.state.service.metrics.registry.get_sample_value(name, labels or None)
    return 0.0 if value is None else value


async def post(c, body, accept: str | None = None, **headers):
    if accept:
        headers["Accept"] = accept
    if isinstance(body, bytes):
        headers.setdefault("Content-Type", JSON)
        return await c.post("/v1/tessellate", content=body, headers=headers)
    return await c.post("/v1/tessellate", json=body, headers=headers)


def error_of(response: httpx.Response) -> dict:
    assert response.headers["content-type"].startswith("application/json"), response.text
    err = response.json()["error"]
    assert err["status"] == response.status_code
    assert isinstance(err["field"], str) and err["message"]
    return err


SETTINGS = Settings(
    workers=1,
    queue_depth=4,
    cache_bytes=64 * 1024 * 1024,
    max_body_bytes=256 * 1024,
    max_triangles=200_000,
    max_measure_triangles=50_000,
    max_control_points=5_000,
    max_degree=6,
    max_surfaces=8,
)


@pytest.fixture(scope="module")
def app():
    app = create_app(SETTINGS)
    run(app.state.service.start())
    yield app
    app.state.service.pool.shutdown()


@pytest.fixture(scope="module")
def gate(tmp_path_factory):
    path = tmp_path_factory.mktemp("gate") / "open"
    old = os.environ.get(GATE_ENV)
    os.environ[GATE_ENV] = str(path)  # inherited by the spawned workers
    yield path
    if old is None:
        os.environ.pop(GATE_ENV, None)
    else:
        os.environ[GATE_ENV] = old


@pytest.fixture(scope="module")
def gated_app(gate):
    app = create_app(SETTINGS.with_(queue_depth=0, job=gated_job))
    run(app.state.service.start())
    yield app
    gate.touch()
    app.state.service.pool.shutdown()


# -- meshes and formats ------------------------------------------------------------
def test_json_mesh_is_the_tessellators_mesh_and_second_request_is_a_cache_hit(app):
    async def go():
        async with client(app) as c:
            first = await post(c, sphere_request(0.003))
            second = await post(c, sphere_request(0.003))
        return first, second

    first, second = run(go())
    assert first.status_code == 200 and second.status_code == 200
    assert first.headers["x-cache"] == "miss" and second.headers["x-cache"] == "hit"
    assert first.content == second.content
    doc = first.json()
    expected = tessellate(sphere(), 0.003, method=METHOD)
    st_ = doc["stats"]
    assert st_["triangles"] == expected.triangles == len(doc["faces"])
    assert st_["vertices"] == len(doc["vertices"]) == len(doc["normals"])
    assert st_["method"] == METHOD and st_["eps"] == 0.003
    assert st_["error_bound"] <= 0.003
    np.testing.assert_allclose(np.array(doc["vertices"]), expected.vertices, atol=1e-6)
    np.testing.assert_array_equal(np.array(doc["faces"]), expected.faces)
    assert first.headers["etag"] == f'"{st_["digest"]}.json"'  # digest + representation
    assert first.headers["x-triangles"] == str(expected.triangles)
    assert float(first.headers["x-error-bound"]) == pytest.approx(st_["error_bound"], rel=1e-8)
    assert first.headers["vary"] == "Accept"


def test_request_without_method_uses_the_default_method():
    tessellator_methods = available_methods()
    expected = "adaptive" if "adaptive" in tessellator_methods else "global"
    assert default_method() == expected
    body = {"surface": sphere().to_dict(), "eps": 0.1}
    app_ = create_app(SETTINGS.with_(warm=False))

    async def go():
        async with client(app_) as c:
            return await post(c, body)

    try:
        r = run(go())
    finally:
        app_.state.service.pool.shutdown()
    assert r.status_code == 200, r.text
    stats = r.json()["stats"]
    assert stats["method"] == expected and stats["error_bound"] <= 0.1


def test_msgpack_round_trip_equals_json_and_msgpack_request_has_same_digest(app):
    model = sphere().to_model()
    packed_request = {
        "surface": model.model_dump(mode="python", context={"wire": "msgpack"}, exclude_none=True),
        "eps": 0.002,
        "method": METHOD,
    }

    async def go():
        async with client(app) as c:
            as_json = await post(c, sphere_request())
            as_msgpack = await post(c, sphere_request(), accept=MSGPACK)
            msgpack_body = await c.post(
                "/v1/tessellate",
                content=msgpack.packb(packed_request, use_bin_type=True),
                headers={"Content-Type": MSGPACK, "Accept": MSGPACK},
            )
        return as_json, as_msgpack, msgpack_body

    as_json, as_msgpack, msgpack_body = run(go())
    assert as_msgpack.status_code == 200 and as_msgpack.headers["content-type"] == MSGPACK
    mesh = decode_msgpack(as_msgpack.content, MeshModel)
    assert mesh.vertices.dtype == np.float32 and mesh.faces.dtype == np.uint32
    ref = as_json.json()
    np.testing.assert_array_equal(mesh.vertices, np.array(ref["vertices"], dtype=np.float32))
    np.testing.assert_array_equal(mesh.faces, np.array(ref["faces"]))
    np.testing.assert_array_equal(mesh.normals, np.array(ref["normals"], dtype=np.float32))
    assert mesh.stats.triangles == ref["stats"]["triangles"]
    # packed surface arrays in msgpack describe the same geometry: same digest, a cache hit
    assert msgpack_body.status_code == 200
    # one mesh, two representations: the digest is shared, the ETag is not
    assert msgpack_body.headers["x-digest"] == as_json.headers["x-digest"]
    assert msgpack_body.headers["etag"] == f'"{as_json.headers["x-digest"]}.msgpack"'
    assert msgpack_body.headers["x-cache"] == "hit"
    assert msgpack_body.content == as_msgpack.content


def test_digest_is_canonical_geometry_plus_eps_plus_method():
    base = sphere().to_model()
    renamed_with_unit_weights = base.model_copy(update={"name": "other"})
    a = surface_digest([base])
    assert surface_digest([renamed_with_unit_weights]) == a
    flat = torus().to_model()
    explicit_ones = flat.model_copy(update={"weights": np.ones(flat.control_points.shape[:2])})
    no_weights = flat.model_copy(update={"weights": None})
    assert surface_digest([explicit_ones]) == surface_digest([no_weights])
    negative_zero = flat.model_copy(update={"control_points": flat.control_points * -1.0 * -1.0})
    negative_zero.control_points[flat.control_points == 0] = -0.0
    assert surface_digest([negative_zero]) == surface_digest([flat])
    moved = flat.control_points.copy()
    moved[0, 0, 0] += 1e-12
    assert surface_digest([flat.model_copy(update={"control_points": moved})]) != surface_digest(
        [flat]
    )
    assert surface_digest([base, flat]) != surface_digest([flat, base])
    assert mesh_digest(a, 0.002, "global") != mesh_digest(a, 0.0020000001, "global")
    assert mesh_digest(a, 0.002, "global") != mesh_digest(a, 0.002, "paper")


@pytest.mark.parametrize(("media", "file_type"), [(OBJ, "obj"), (STL, "stl"), (GLB, "glb")])
def test_file_formats_reload_with_trimesh_and_carry_stats_headers(app, media, file_type):
    async def go():
        async with client(app) as c:
            return await post(c, sphere_request(0.004), accept=media)

    r = run(go())
    assert r.status_code == 200 and r.headers["content-type"].startswith(media)
    triangles = int(r.headers["x-triangles"])
    assert float(r.headers["x-error-bound"]) <= 0.004
    assert r.headers["x-method"] == METHOD
    assert r.headers["etag"].strip('"').split(".")[0] == r.headers["x-digest"]
    loaded = trimesh.load(io.BytesIO(r.content), file_type=file_type, force="mesh", process=False)
    assert len(loaded.faces) == triangles
    expected = tessellate(sphere(), 0.004, method=METHOD)
    # STL repeats each vertex per face; the indexed formats keep the mesh's vertices
    if file_type != "stl":
        assert len(loaded.vertices) == expected.vertices.shape[0]
    np.testing.assert_allclose(loaded.bounds, [[-1, -1, -1], [1, 1, 1]], atol=1e-6)
    if file_type == "obj":
        assert r.content.startswith(b"# mmt tessellation service")


def test_accept_negotiation():
    assert negotiate(None) == JSON and negotiate("") == JSON
    assert negotiate("*/*") == JSON
    assert negotiate("application/x-msgpack") == MSGPACK
    assert negotiate("text/html, model/*;q=0.5") == OBJ
    assert negotiate("application/json;q=0.2, application/msgpack;q=0.9") == MSGPACK
    assert negotiate("*/*, application/json;q=0") == MSGPACK
    assert negotiate("model/stl, model/obj") == STL
    for bad in ("text/html", "image/png, text/*", "application/json;q=0", "model/obj;q=nan"):
        with pytest.raises(NotAcceptable, match="Accept"):
            negotiate(bad)


def test_406_for_unsupported_accept_before_any_work(app):
    async def go():
        async with client(app) as c:
            return await post(c, sphere_request(), accept="text/html")

    r = run(go())
    assert r.status_code == 406
    err = error_of(r)
    assert err["field"] == "Accept" and "application/json" in err["message"]


# -- ETag, 304, GET by digest -----------------------------------------------------
def test_if_none_match_gives_304_on_post_and_get(app):
    async def go():
        async with client(app) as c:
            r = await post(c, sphere_request(0.005))
            tag = r.headers["etag"]
            out = {
                "post": await post(c, sphere_request(0.005), **{"If-None-Match": tag}),
                "weak_list": await post(
                    c, sphere_request(0.005), **{"If-None-Match": f'"nope", W/{tag}'}
                ),
                "other": await post(c, sphere_request(0.005), **{"If-None-Match": '"nope"'}),
                "get": await c.get(
                    f"/v1/meshes/{r.headers['x-digest']}", headers={"If-None-Match": tag}
                ),
            }
        return tag, out

    tag, out = run(go())
    assert out["post"].headers["x-surface-digest"]
    for key in ("post", "weak_list", "get"):
        assert out[key].status_code == 304, key
        assert out[key].headers["etag"] == tag and out[key].content == b""
    assert out["other"].status_code == 200 and out["other"].headers["etag"] == tag
    digest = tag.strip('"')
    assert etag_matches(f'"{digest}"', digest, exists=True)
    assert etag_matches("*", digest, exists=True) and not etag_matches("*", digest, exists=False)
    assert not etag_matches(None, digest, exists=True)


def test_a_client_that_knows_the_digest_gets_304_without_any_work(app):
    body = sphere_request(0.0045)
    digest = mesh_digest(surface_digest([sphere().to_model()]), 0.0045, METHOD)
    jobs = sample(app, "mmt_jobs_total", outcome="ok")

    async def go():
        async with client(app) as c:
            return await post(c, body, **{"If-None-Match": f'"{digest}"'})

    r = run(go())
    assert r.status_code == 304 and r.headers["etag"] == f'"{digest}"'
    assert sample(app, "mmt_jobs_total", outcome="ok") == jobs
    assert digest not in app.state.service.cache


def test_get_mesh_by_mesh_digest_or_surface_digest_with_eps(app):
    method = METHOD
    other_methods = [m for m in available_methods() if m != method]

    async def go():
        async with client(app) as c:
            made = await post(c, sphere_request(0.006))
            digest = made.headers["x-digest"]
            surf = made.headers["x-surface-digest"]
            out = {
                "by_digest": await c.get(f"/v1/meshes/{digest}"),
                "by_digest_msgpack": await c.get(
                    f"/v1/meshes/{digest}", headers={"Accept": MSGPACK}
                ),
                "by_digest_eps": await c.get(f"/v1/meshes/{digest}", params={"eps": 0.006}),
                "by_digest_wrong_eps": await c.get(f"/v1/meshes/{digest}", params={"eps": 0.007}),
                "by_surface": await c.get(
                    f"/v1/meshes/{surf}", params={"eps": 0.006, "method": method}
                ),
                "by_surface_no_eps": await c.get(f"/v1/meshes/{surf}"),
                "unknown": await c.get("/v1/meshes/" + "0" * 64),
                "malformed": await c.get("/v1/meshes/not-a-digest"),
                "bad_method": await c.get(f"/v1/meshes/{digest}", params={"method": "nope"}),
                "bad_eps": await c.get(f"/v1/meshes/{digest}", params={"eps": "-1"}),
            }
            if other_methods:
                out["other_method"] = await c.get(
                    f"/v1/meshes/{surf}", params={"eps": 0.006, "method": other_methods[0]}
                )
        return made, out

    made, out = run(go())
    for key in ("by_digest", "by_digest_eps", "by_surface"):
        assert out[key].status_code == 200, key
        assert out[key].content == made.content, key
        assert out[key].headers["etag"] == made.headers["etag"]
    mesh = decode_msgpack(out["by_digest_msgpack"].content, MeshModel)
    assert mesh.stats.triangles == made.json()["stats"]["triangles"]
    for key in ("by_digest_wrong_eps", "by_surface_no_eps", "unknown", "other_method"):
        if key in out:
            assert out[key].status_code == 404, key
            assert error_of(out[key])["field"] == "digest"
    assert out["malformed"].status_code == 422 and error_of(out["malformed"])["field"] == "digest"
    assert error_of(out["bad_method"])["field"] == "method"
    assert out["bad_eps"].status_code == 422 and error_of(out["bad_eps"])["field"] == "eps"


# -- bad input: every status code ---------------------------------------------------
def _knots_wrong() -> dict:
    doc = sphere().to_dict()
    doc["knots_u"] = doc["knots_u"][:-1]
    return {"surface": doc, "eps": 0.01}


def _degree_over_limit() -> dict:
    p = SETTINGS.max_degree + 1
    n = p + 2
    grid = np.stack(np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 1, 2), indexing="ij"), -1)
    ctrl = np.concatenate([grid, np.zeros((n, 2, 1))], -1)
    surface = {
        "degree_u": p,
        "degree_v": 1,
        "control_points": ctrl.tolist(),
        "knots_u": [0.0] * (p + 1) + [0.5] + [1.0] * (p + 1),
        "knots_v": [0.0, 0.0, 1.0, 1.0],
    }
    return {"surfaces": [sphere().to_dict(), surface], "eps": 0.01}


def _control_points_over_limit() -> dict:
    n = 72  # 72 x 72 = 5184 > 5000
    ctrl = np.zeros((n, n, 3))
    ctrl[..., 0], ctrl[..., 1] = np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 1, n))
    knots = [0.0, 0.0] + list(np.linspace(0, 1, n)[1:-1]) + [1.0, 1.0]
    surface = {
        "degree_u": 1,
        "degree_v": 1,
        "control_points": ctrl.tolist(),
        "knots_u": knots,
        "knots_v": knots,
    }
    return {"surface": surface, "eps": 0.01}


BAD_REQUESTS = [
    # (name, body (dict -> JSON, bytes -> raw), headers, status, field)
    ("malformed json", b'{"surface": ', {}, 400, ""),
    ("malformed msgpack", b"\xc1\xc1", {"Content-Type": MSGPACK}, 400, ""),
    ("truncated msgpack", msgpack.packb(sphere_request())[:-5], {"Content-Type": MSGPACK}, 400, ""),
    ("empty body", b"", {}, 400, ""),
    ("not an object", b"[1, 2]", {}, 422, ""),
    ("eps zero", sphere_request(0.0), {}, 422, "eps"),
    ("eps negative", sphere_request(-1.0), {}, 422, "eps"),
    (
        "eps NaN",
        b'{"surface": ' + json.dumps(sphere().to_dict()).encode() + b', "eps": NaN}',
        {},
        422,
        "eps",
    ),
    (
        "eps NaN msgpack",
        msgpack.packb(sphere_request(math.nan)),
        {"Content-Type": MSGPACK},
        422,
        "eps",
    ),
    (
        "eps infinite",
        b'{"surface": ' + json.dumps(sphere().to_dict()).encode() + b', "eps": Infinity}',
        {},
        422,
        "eps",
    ),
    ("eps string", sphere_request("0.01"), {}, 422, "eps"),
    ("eps missing", {"surface": sphere().to_dict()}, {}, 422, "eps"),
    ("unknown method", sphere_request(0.01, method="marching-cubes"), {}, 422, "method"),
    ("measure not bool", sphere_request(0.01, measure="yes"), {}, 422, "measure"),
    ("unknown field", sphere_request(0.01, colour="red"), {}, 422, "colour"),
    ("no surface", {"eps": 0.01}, {}, 422, "surface"),
    (
        "both surface and surfaces",
        {"surface": sphere().to_dict(), "surfaces": [sphere().to_dict()], "eps": 0.01},
        {},
        422,
        "surface",
    ),
    ("empty surfaces", {"surfaces": [], "eps": 0.01}, {}, 422, "surfaces"),
    ("knots wrong", _knots_wrong(), {}, 422, "surface.knots_u"),
    ("degree over limit", _degree_over_limit(), {}, 422, "surfaces[1].degree_u"),
    ("control points over limit", _control_points_over_limit(), {}, 422, "surface.control_points"),
    ("too many surfaces", {"surfaces": [sphere().to_dict()] * 9, "eps": 0.01}, {}, 422, "surfaces"),
    ("wrong protocol version", sphere_request(0.01, version=99), {}, 422, "version"),
    ("unsupported content type", b"eps=0.01", {"Content-Type": "text/plain"}, 415, "Content-Type"),
]


@pytest.mark.parametrize(
    ("body", "headers", "status", "field"),
    [case[1:] for case in BAD_REQUESTS],
    ids=[case[0] for case in BAD_REQUESTS],
)
def test_bad_requests_get_a_clear_error_naming_the_field(app, body, headers, status, field):
    async def go():
        async with client(app) as c:
            if isinstance(body, bytes):
                return await c.post(
                    "/v1/tessellate", content=body, headers={"Content-Type": JSON, **headers}
                )
            return await c.post("/v1/tessellate", json=body, headers=headers)

    r = run(go())
    assert r.status_code == status, r.text
    err = error_of(r)
    assert err["field"] == field, err
    assert "\n" not in err["message"]


def test_control_point_limit_names_the_field_and_the_limit(app):
    big = _control_points_over_limit()
    assert len(json.dumps(big)) < SETTINGS.max_body_bytes

    async def go():
        async with client(app) as c:
            return await post(c, big)

    r = run(go())
    assert r.status_code == 422
    err = error_of(r)
    assert err["field"] == "surface.control_points"
    assert err["limit"] == SETTINGS.max_control_points and "5000" in err["message"]


def test_body_limit_is_enforced_with_and_without_content_length(app):
    limit = SETTINGS.max_body_bytes
    chunk = b" " * 65536

    async def chunks():
        for _ in range(limit // len(chunk) + 2):
            yield chunk

    async def go():
        async with client(app) as c:
            declared = await c.post(
                "/v1/tessellate", content=b" " * (limit + 1), headers={"Content-Type": JSON}
            )
            streamed = await c.post(
                "/v1/tessellate", content=chunks(), headers={"Content-Type": JSON}
            )
        return declared, streamed

    declared, streamed = run(go())
    assert "content-length" not in streamed.request.headers
    for r in (declared, streamed):
        assert r.status_code == 413
        err = error_of(r)
        assert err["field"] == "body" and err["limit"] == limit and str(limit) in err["message"]


def test_triangle_budget_error_gives_the_smallest_eps_that_fits(app):
    async def go():
        async with client(app) as c:
            over = await post(c, sphere_request(1e-5))
            fits = over.json()["error"].get("smallest_eps")
            again = await post(c, sphere_request(fits)) if fits else None
            finer = await post(c, sphere_request(fits * 0.9)) if fits else None
        return over, again, finer

    over, again, finer = run(go())
    assert over.status_code == 422
    err = error_of(over)
    assert err["field"] == "eps" and err["limit"] == SETTINGS.max_triangles
    assert f"{SETTINGS.max_triangles:,}" in err["message"]
    assert again is not None and again.status_code == 200
    assert again.json()["stats"]["triangles"] <= SETTINGS.max_triangles
    assert finer.status_code == 422  # the reported eps is (close to) the smallest


def test_degenerate_geometry_gets_422_not_500(app):
    flat = np.zeros((2, 2, 3))
    huge = np.array([[[0, 0, 0], [0, 1, 0]], [[1, 0, 0], [1, 1, 0]]], dtype=float) * 1e300
    cases = []
    for ctrl in (flat, huge):
        cases.append(
            {
                "surface": {
                    "degree_u": 1,
                    "degree_v": 1,
                    "control_points": ctrl.tolist(),
                    "knots_u": [0, 0, 1, 1],
                    "knots_v": [0, 0, 1, 1],
                },
                "eps": 0.01,
                "method": METHOD,
            }
        )

    async def go():
        async with client(app) as c:
            return [await post(c, body) for body in cases]

    for r in run(go()):
        assert r.status_code == 422, r.text
        err = error_of(r)
        # the all-zero net is a point; the huge one is past the coordinate limit
        assert err["field"].endswith("control_points"), err
        assert "coincide" in err["message"] or "1e+12" in err["message"], err


#: eps that :func:`stalled_job` never finishes (any eps the service accepts would do)
STALL_EPS = 0.0123


def stalled_job(spec):
    """The real job, except that a request at ``STALL_EPS`` tessellates forever (in Python,
    so the service's SIGALRM time limit can interrupt it): it ends by the limit only,
    however fast or loaded the machine is."""
    if spec.eps != STALL_EPS:
        return run_job(spec)
    import tessellator.api

    real = tessellator.api.tessellate

    def stalled(*args, **kwargs):
        deadline = time.monotonic() + WAIT_S
        while time.monotonic() < deadline:
            time.sleep(0.01)
        raise AssertionError("the job's time limit never fired")

    tessellator.api.tessellate = stalled
    try:
        return run_job(spec)
    finally:
        tessellator.api.tessellate = real


def test_job_over_the_time_limit_gets_422_and_the_worker_carries_on():
    # the limit must leave a real job (the quick one, the worker's first real tessellation,
    # which loads the numba kernels) time to finish on a loaded machine; the stalled job
    # ends by the limit whatever it is
    limit = 5.0
    timed = create_app(SETTINGS.with_(job_time_limit_s=limit, job=stalled_job))
    run(timed.state.service.start())

    async def go():
        async with client(timed) as c:
            slow = await post(c, sphere_request(STALL_EPS))
            quick = await post(c, sphere_request(0.05))
        return slow, quick

    try:
        slow, quick = run(go())
    finally:
        timed.state.service.pool.shutdown()
    assert slow.status_code == 422
    err = error_of(slow)
    assert err["field"] == "surface" and err["limit"] == limit and "5 s" in err["message"]
    assert quick.status_code == 200, quick.text  # the same (only) worker, still serving
    assert sample(timed, "mmt_jobs_total", outcome="timeout") == 1


@given(st.binary(max_size=300))
def test_random_bytes_never_give_a_server_error(app, data):
    async def go():
        async with client(app) as c:
            j = await post(c, data)
            m = await post(c, data, **{"Content-Type": MSGPACK})
        return j, m

    for r in run(go()):
        assert r.status_code in (400, 422), r.text
        error_of(r)


def test_unknown_route_and_method_use_the_error_shape(app):
    async def go():
        async with client(app) as c:
            return await c.get("/v2/nothing"), await c.get("/v1/tessellate")

    missing, wrong_method = run(go())
    assert missing.status_code == 404 and error_of(missing)["field"] == "path"
    assert wrong_method.status_code == 405 and error_of(wrong_method)["field"] == "method"


# -- measure -------------------------------------------------------------------------
def test_measure_adds_measured_error_and_keeps_the_plain_entry(app):
    async def go():
        async with client(app) as c:
            plain = await post(c, sphere_request(0.02))
            measured = await post(c, sphere_request(0.02, measure=True))
            plain_again = await post(c, sphere_request(0.02))
            over = await post(c, sphere_request(0.0003, measure=True))
        return plain, measured, plain_again, over

    plain, measured, plain_again, over = run(go())
    assert plain.json()["stats"].get("measured_error") is None
    assert measured.headers["x-cache"] == "miss"  # computed again, with the meter
    stats = measured.json()["stats"]
    # a certified bound is never exceeded: no slack beyond float rounding, which is far
    # below the weld tolerance (1e-9 x size) the bound already includes and the meter's
    # distances (float64 differences of O(1) coordinates, error ~1e-16) cannot use
    assert 0 < stats["measured_error"] <= stats["error_bound"]
    assert float(measured.headers["x-measured-error"]) == pytest.approx(stats["measured_error"])
    # same mesh (same digest), different bytes: the measured form has its own ETag, and
    # it does not replace the plain entry (same bytes, same ETag as before)
    assert measured.headers["x-digest"] == plain.headers["x-digest"]
    assert measured.headers["etag"] != plain.headers["etag"]
    assert plain_again.headers["x-cache"] == "hit"
    assert plain_again.headers["etag"] == plain.headers["etag"]
    assert plain_again.content == plain.content
    # the meter has its own (smaller) triangle budget
    assert over.status_code == 422
    err = error_of(over)
    assert err["limit"] == SETTINGS.max_measure_triangles and "measure=true" in err["message"]


# -- concurrency, queue, event loop ------------------------------------------------------
def test_identical_concurrent_requests_are_computed_once(gated_app, gate):
    gate.unlink(missing_ok=True)
    body = sphere_request(0.0025)
    service = gated_app.state.service
    jobs_before = sample(gated_app, "mmt_jobs_total", outcome="ok")
    joined_before = sample(gated_app, "mmt_jobs_joined_total")

    async def go():
        async with client(gated_app) as c:
            tasks = [asyncio.create_task(post(c, body)) for _ in range(6)]
            await wait_until(
                lambda: sample(gated_app, "mmt_jobs_joined_total") - joined_before == 5,
                "5 requests joining the first one's job",
            )
            assert service.pool.admitted == 1
            gate.touch()
            return await asyncio.gather(*tasks)

    responses = run(go())
    assert [r.status_code for r in responses] == [200] * 6
    assert sorted(r.headers["x-cache"] for r in responses) == ["joined"] * 5 + ["miss"]
    assert len({r.content for r in responses}) == 1
    assert sample(gated_app, "mmt_jobs_total", outcome="ok") - jobs_before == 1


def test_full_queue_gives_503_with_retry_after_while_healthz_keeps_answering(gated_app, gate):
    gate.unlink(missing_ok=True)
    service = gated_app.state.service
    assert service.pool.capacity == 1  # one worker, no waiting room

    async def go():
        async with client(gated_app) as c:
            slow = asyncio.create_task(post(c, sphere_request(0.0031)))
            await wait_until(lambda: service.pool.admitted == 1, "the first job to be admitted")
            health = await c.get("/healthz")
            rejected = await post(c, sphere_request(0.0032))
            metrics = await c.get("/metrics")
            gate.touch()
            return await slow, health, rejected, metrics

    slow, health, rejected, metrics = run(go())
    assert health.status_code == 200 and health.json()["jobs_running"] == 1
    assert rejected.status_code == 503
    assert int(rejected.headers["retry-after"]) >= 1
    err = error_of(rejected)
    assert err["limit"] == 1 and "retry" in err["message"]
    assert "mmt_jobs_rejected_total 1.0" in metrics.text
    assert "mmt_jobs_running 1.0" in metrics.text
    assert slow.status_code == 200


def _running_on(service, pid: int) -> bool:
    """Whether worker ``pid`` has a job id in its slot (pairs of pid, job id)."""
    values = list(service.pool._slots[:])
    return any(values[i] == pid and values[i + 1] for i in range(0, len(values), 2))


class _ReapedElsewhere:
    """A worker process that another thread reaps: ``exitcode`` reads None ``none_reads``
    times after ``join`` returned (that thread has not stored the status yet), then ``code``."""

    def __init__(self, pid: int, code: int, none_reads: int):
        self.pid, self.code, self.none_reads = pid, code, none_reads

    def join(self, timeout=None):
        pass

    @property
    def exitcode(self):
        if self.none_reads > 0:
            self.none_reads -= 1
            return None
        return self.code


def test_a_killed_worker_reaped_by_the_executor_thread_still_names_its_job():
    """The executor's thread and the pool both wait for the dead worker; when the executor's
    waitpid wins, the pool reads exitcode None for a moment: it waits for the status
    instead of calling the job innocent (the flake this test pins: 422 expected, 200 seen)."""
    slots = [101, 7, 102, 8, 103, 0]  # (pid, job id) pairs; 103 idle
    killed = _ReapedElsewhere(101, -signal.SIGKILL, none_reads=3)
    terminated = _ReapedElsewhere(102, -signal.SIGTERM, none_reads=2)  # by the executor
    idle = _ReapedElsewhere(103, -signal.SIGKILL, none_reads=0)
    assert _dead_jobs([killed, terminated, idle], slots) == {7}
    # a worker that has not exited when the time is up names no job (and costs no more)
    alive = _ReapedElsewhere(101, -signal.SIGKILL, none_reads=10**9)
    start = time.monotonic()
    assert _dead_jobs([alive], slots, timeout=0.05) == set()
    assert time.monotonic() - start < 1.0


def test_a_worker_that_dies_gives_422_and_the_pool_recovers(gated_app, gate):
    gate.unlink(missing_ok=True)
    service = gated_app.state.service

    async def go():
        loop = asyncio.get_running_loop()
        worker_pid = await loop.run_in_executor(service.pool.executor(), ping)  # 1 worker
        async with client(gated_app) as c:
            doomed = asyncio.create_task(post(c, sphere_request(0.0033)))
            await wait_until(lambda: service.pool.admitted == 1, "the job to be admitted")
            # Kill only once the worker runs the job (its slot holds a job id): a worker
            # killed before it picks the job up rightly leaves the job innocent and retried.
            await wait_until(lambda: _running_on(service, worker_pid), "the worker to start it")
            os.kill(worker_pid, signal.SIGKILL)
            died = await doomed
            gate.touch()
            after = await post(c, sphere_request(0.0034))
            return died, after

    died, after = run(go())
    assert died.status_code == 422
    err = error_of(died)
    assert err["field"] == "surface" and "died" in err["message"]
    assert after.status_code == 200
    assert service.pool.admitted == 0


# -- cache -------------------------------------------------------------------------------
def _entry(digest: str, n: int) -> CachedMesh:
    mesh = MeshModel.from_arrays(
        np.zeros((n, 3)),
        np.zeros((0, 3), dtype=np.uint32),
        np.zeros((n, 3)),
        {"triangles": 0, "vertices": n},
    )
    return CachedMesh(digest, "s" + digest, 0.1, "global", mesh)


def test_cache_is_lru_and_bounded_in_bytes():
    one = _entry("a", 1000)
    size = one.nbytes
    cache = MeshCache(int(size * 2.5))
    assert cache.put(one) and cache.put(_entry("b", 1000))
    assert cache.get("a") is one  # a is now the most recent
    assert cache.put(_entry("c", 1000))
    assert "b" not in cache and "a" in cache and "c" in cache
    assert cache.nbytes <= cache.max_bytes and cache.evictions == 1
    # encodings count against the budget and evict others
    cache.add_encoding(one, JSON, b"x" * int(size * 0.6))
    assert "c" not in cache and cache.nbytes == one.nbytes
    # an entry larger than the whole budget is not kept
    assert not cache.put(_entry("huge", 10_000)) and "huge" not in cache
    assert cache.nbytes <= cache.max_bytes


def test_service_cache_stays_within_its_byte_budget():
    # each of these meshes with its JSON body is ~0.2 MB: two never fit together
    tiny = create_app(SETTINGS.with_(cache_bytes=300_000, warm=False))

    async def go():
        async with client(tiny) as c:
            out = [await post(c, sphere_request(eps)) for eps in (0.01, 0.011, 0.012, 0.01)]
            return out, (await c.get("/healthz")).json()

    try:
        responses, health = run(go())
    finally:
        tiny.state.service.pool.shutdown()
    assert [r.status_code for r in responses] == [200] * 4
    assert health["cache_bytes"] <= 300_000 and health["cache_entries"] == 1
    assert responses[3].headers["x-cache"] == "miss"  # 0.01 was evicted by the later ones
    assert sample(tiny, "mmt_cache_evictions_total") == 3


# -- health, metrics, auth -----------------------------------------------------------------
def test_healthz_and_metrics(app):
    async def go():
        async with client(app) as c:
            await post(c, sphere_request(0.007))
            await post(c, sphere_request(0.007))
            await post(c, sphere_request(-1.0))
            return await c.get("/healthz"), await c.get("/metrics"), await c.get("/openapi.json")

    health, metrics, spec = run(go())
    h = health.json()
    assert h["status"] == "ok" and h["workers"] == 1 and h["methods"] == list(available_methods())
    assert h["queue_capacity"] == SETTINGS.queue_capacity and h["cache_entries"] >= 1
    text = metrics.text
    assert metrics.headers["content-type"].startswith("text/plain")
    for name in (
        'mmt_http_requests_total{method="POST",route="/v1/tessellate",status="200"}',
        'mmt_http_requests_total{method="POST",route="/v1/tessellate",status="422"}',
        "mmt_http_request_duration_seconds_bucket",
        "mmt_cache_hits_total",
        "mmt_cache_misses_total",
        "mmt_triangles_produced_total",
        "mmt_queue_depth",
    ):
        assert name in text, name
    assert sample(app, "mmt_cache_hits_total") >= 1
    assert sample(app, "mmt_triangles_produced_total") > 0
    paths = spec.json()["paths"]
    assert {"/v1/tessellate", "/v1/meshes/{digest}", "/healthz", "/metrics"} <= set(paths)
    body = paths["/v1/tessellate"]["post"]["requestBody"]["content"]
    assert set(body) == {JSON, MSGPACK}


def test_bearer_token_auth(monkeypatch):
    monkeypatch.setenv("MMT_API_TOKEN", "s3cret-token")
    settings = Settings.from_env(workers=1, warm=False)
    assert settings.api_token == "s3cret-token"
    secured = create_app(settings)

    async def go():
        async with client(secured) as c:
            bad_body = b"{"
            return {
                "none": await post(c, bad_body),
                "wrong": await post(c, bad_body, Authorization="Bearer nope"),
                "metrics": await c.get("/metrics"),
                "mesh": await c.get("/v1/meshes/" + "0" * 64),
                "health": await c.get("/healthz"),
                "docs": await c.get("/openapi.json"),
                "right": await post(c, bad_body, Authorization="Bearer s3cret-token"),
                "metrics_ok": await c.get(
                    "/metrics", headers={"Authorization": "Bearer s3cret-token"}
                ),
            }

    out = run(go())
    for key in ("none", "wrong", "metrics", "mesh"):
        assert out[key].status_code == 401, key
        assert out[key].headers["www-authenticate"].startswith("Bearer")
        assert error_of(out[key])["field"] == "Authorization"
    assert out["health"].status_code == 200 and out["docs"].status_code == 200
    assert out["right"].status_code == 400  # past auth, then the malformed body
    assert out["metrics_ok"].status_code == 200
    assert 'status="401"' in out["metrics_ok"].text
    spec = out["docs"].json()
    assert "bearer" in spec["components"]["securitySchemes"]


def test_settings_reject_nonsense():
    with pytest.raises(ValueError, match="workers"):
        Settings(workers=0)
    with pytest.raises(ValueError, match="queue_depth"):
        Settings(queue_depth=-1)
    assert Settings.from_env({}, workers=2).api_token is None


def test_encoders_cover_every_offered_type():
    mesh = tessellate(sphere(), 0.05)
    model = MeshModel.from_arrays(mesh.vertices, mesh.faces, mesh.normals, mesh.stats)
    for media in (JSON, MSGPACK, OBJ, STL, GLB):
        assert encode_mesh(model, media)
    with pytest.raises(NotAcceptable):
        encode_mesh(model, "text/html")


# -- the real server -----------------------------------------------------------------------
def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _mmt(*args: str, env: dict | None = None, **kwargs) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "mmt.cli", *args],
        cwd=REPO,
        env={**os.environ, **(env or {})},
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        **kwargs,
    )


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError):
        return False
    return state != "Z"


def _children(pid: int) -> list[int]:
    found = []
    for task in Path(f"/proc/{pid}/task").glob("*/children"):
        found += [int(p) for p in task.read_text().split()]
    return found


@pytest.mark.skipif(not Path("/proc/self/task").exists(), reason="reads /proc (Linux)")
def test_mmt_serve_tessellation_subprocess_serves_and_stops_on_sigterm():
    port = _free_port()
    proc = _mmt(
        "serve", "tessellation", "--port", str(port), "--workers", "1", env={"MMT_API_TOKEN": ""}
    )
    base = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 120
        while True:
            assert proc.poll() is None, proc.stderr.read()
            try:
                if httpx.get(f"{base}/healthz", timeout=5).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            assert time.monotonic() < deadline, "server did not come up"
            time.sleep(0.2)
        r = httpx.post(
            f"{base}/v1/tessellate",
            json=sphere_request(),
            headers={"Accept": MSGPACK},
            timeout=60,
        )
        assert r.status_code == 200
        mesh = decode_msgpack(r.content, MeshModel)
        assert mesh.stats.triangles == tessellate(sphere(), 0.002, method=METHOD).triangles
        children = _children(proc.pid)
        assert children  # the worker pool (and multiprocessing's resource tracker)
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            _, err = proc.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            _, err = proc.communicate()
    # uvicorn shuts down gracefully, then re-raises the signal it caught
    assert proc.returncode in (0, -signal.SIGTERM), err
    assert f"http://127.0.0.1:{port}" in err and "Application shutdown complete" in err
    assert "Traceback" not in err
    deadline = time.monotonic() + 20  # the resource tracker exits once its pipe closes
    while [pid for pid in children if _alive(pid)] and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not [pid for pid in children if _alive(pid)], "processes left behind"


def test_mmt_serve_reports_a_busy_port_and_bad_flags_in_one_line():
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen(1)
        port = busy.getsockname()[1]
        proc = _mmt("serve", "tessellation", "--port", str(port))
        _, err = proc.communicate(timeout=60)
    assert proc.returncode == 2
    assert "--port: cannot listen on 127.0.0.1" in err and "Traceback" not in err
    proc = _mmt("serve", "tessellation", "--port", "70000")
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 2 and "--port" in err and "65535" in err


def test_docs_page_works_offline(app):
    """/docs serves Swagger UI from local files: nothing is fetched from the web."""

    async def go():
        async with client(app) as c:
            page = await c.get("/docs")
            script = await c.get("/docs/static/swagger-ui-bundle.js")
            return page, script

    page, script = run(go())
    assert page.status_code == 200 and "/docs/static/swagger-ui-bundle.js" in page.text
    assert "https://" not in page.text and "http://" not in page.text
    assert script.status_code == 200 and len(script.content) > 100_000
