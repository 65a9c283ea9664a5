"""The tessellation service under hostile input and load (issue #10), one test per case.

Each test reproduces one way the service broke (a certificate lost on the wire, a
stall on extra keys, a worker death blamed on every client, ...) and checks the
behaviour against something independent of the code under test: the closed-form
distance to a sphere, counts of calls, the HTTP status and error shape. Timing
targets live in ``mmt bench service``; the tests here check what the fix does,
with inputs shrunk until each runs in well under 10 s.
"""

from __future__ import annotations

import io
import json

import msgpack
import numpy as np
import pytest
import trimesh
from test_service import client, error_of, run, sample

from protocol.mesh import MeshModel
from services.tessellation import Settings, create_app
from services.tessellation.formats import GLB, JSON, MSGPACK, OBJ, STL
from services.tessellation.pool import JobSpec, run_job
from tessellator import adaptive, sphere

SETTINGS = Settings(
    workers=1,
    queue_depth=4,
    cache_bytes=64 * 1024 * 1024,
    max_body_bytes=16 * 1024 * 1024,
    max_triangles=400_000,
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


def request(eps: float = 0.01, surface: dict | None = None, **extra) -> dict:
    return {"surface": surface or sphere().to_dict(), "eps": eps, "method": "global", **extra}


async def post(c, body, accept: str | None = None, **headers):
    if accept:
        headers["Accept"] = accept
    if isinstance(body, bytes):
        headers.setdefault("Content-Type", JSON)
        return await c.post("/v1/tessellate", content=body, headers=headers)
    return await c.post("/v1/tessellate", json=body, headers=headers)


# -- 1. the certificate survives the wire ----------------------------------------------
SHIFT = 1e5  # float32 spacing at 1e5 is 2**-7: rounding moves vertices by up to ~7e-3


def shifted_sphere() -> dict:
    doc = sphere().to_dict()
    doc["control_points"] = (np.asarray(doc["control_points"]) + SHIFT).tolist()
    return doc


def served_vertices(media: str, body: bytes) -> np.ndarray:
    """The vertices as a client decodes them from each wire format, as float64."""
    if media == JSON:
        return np.asarray(json.loads(body)["vertices"], dtype=np.float64)
    if media == MSGPACK:
        from protocol import decode_msgpack

        return decode_msgpack(body, MeshModel).vertices.astype(np.float64)
    if media == OBJ:  # parsed by hand: the text's own digits, no float32 in between
        rows = [line.split()[1:4] for line in body.decode().splitlines() if line.startswith("v ")]
        return np.asarray(rows, dtype=np.float64)
    file_type = {STL: "stl", GLB: "glb"}[media]
    loaded = trimesh.load(io.BytesIO(body), file_type=file_type, force="mesh", process=False)
    return np.asarray(loaded.vertices, dtype=np.float64)


@pytest.mark.parametrize("media", [JSON, MSGPACK, OBJ, STL, GLB])
def test_served_vertices_are_within_the_served_bound_of_a_sphere_far_from_the_origin(app, media):
    """The unit sphere centred at (1e5, 1e5, 1e5), eps 1e-3: the distance of every served
    vertex to the sphere (closed form | |v - c| - 1 |, a lower bound of the Hausdorff
    distance) must not exceed the bound the response states, and ``certified`` must
    agree with bound <= eps."""

    async def go():
        async with client(app) as c:
            return await post(c, request(1e-3, shifted_sphere()), accept=media)

    response = run(go())
    assert response.status_code == 200, response.text
    bound = float(response.headers["X-Error-Bound"])
    v = served_vertices(media, response.content)
    distance = np.abs(np.linalg.norm(v - SHIFT, axis=1) - 1.0).max()
    assert distance <= bound
    assert distance > 1e-3  # the case shows: float32 moves vertices past eps ...
    if media == JSON:
        stats = response.json()["stats"]
        assert stats["error_bound"] == bound
        assert stats["error_bound_float64"] <= 1e-3 < stats["error_bound"]
        assert stats["certified"] is False  # ... so the served mesh is not certified


def test_served_bound_adds_only_the_measured_rounding_near_the_origin(app):
    """Near the origin float32 rounding is ~1e-8: the unit sphere stays certified at 1e-3
    and the added term is the measured cast plus the OBJ decimals, no more."""

    async def go():
        async with client(app) as c:
            return await post(c, request(1e-3))

    stats = run(go()).json()["stats"]
    assert stats["certified"] is True
    assert 0 < stats["wire_rounding"] < 1e-7
    assert stats["error_bound"] == pytest.approx(
        stats["error_bound_float64"] + stats["wire_rounding"], rel=1e-12
    )


# -- 2. adaptive non-convergence ---------------------------------------------------------
def test_adaptive_non_convergence_falls_back_to_global_and_says_so(monkeypatch):
    """With no refinement rounds allowed the adaptive proofs cannot finish: the job is no
    budget error, it is served by the global method, certified, with the reason in stats."""
    monkeypatch.setattr(adaptive, "MAX_ROUNDS", 0)
    spec = JobSpec((sphere(),), 0.003, "adaptive", 200_000, False)
    outcome = run_job(spec)
    assert outcome.error is None, outcome.error
    stats = outcome.stats
    assert stats["method"] == "global" and stats["certified"] is True
    assert stats["fallback"]["from"] == "adaptive" and "unproven" in stats["fallback"]["reason"]


def test_budget_wording_exact_for_global_at_least_for_adaptive():
    """The grid's count is exact ("needs 8,448 triangles"); the adaptive count is where a
    candidate passed the budget, and refinement only adds ("needs at least ...")."""
    from services.tessellation.service import TessellationService

    service = TessellationService(SETTINGS)  # its pool never starts: jobs run here
    messages = {}
    for method in ("global", "adaptive"):
        spec = JobSpec((sphere(),), 0.005, method, 1000, False)
        outcome = run_job(spec)
        assert outcome.error is not None and outcome.error.kind == "budget"
        err = service._job_error(spec, outcome)
        assert err.status == 422 and err.field == "eps"
        messages[method] = err.message
    grid = 2 * sum(
        __import__("tessellator.global_spacing").global_spacing.predicted_cells(
            s, 0.005, "global", __import__("tessellator.bounds").bounds.derivative_bounds(s)
        )
        for s in (sphere(),)
    )
    assert f"needs {grid:,} triangles" in messages["global"], messages["global"]
    assert "about" not in messages["global"] and "at least" not in messages["global"]
    assert "needs at least" in messages["adaptive"], messages["adaptive"]


# -- 3. unknown keys and long lists are refused before validation ------------------------
@pytest.fixture
def no_validation(monkeypatch):
    """Fails the test if pydantic validation of a request starts."""
    import protocol.tessellation as wire

    calls = []

    def spy(*args, **kwargs):
        calls.append(args)
        raise AssertionError("validation ran")

    monkeypatch.setattr(wire, "validate", spy)
    return calls


def _decode(body: bytes, media: str = JSON):
    from services.tessellation.requests import prepare

    return prepare(body, media, SETTINGS)


def test_unknown_keys_are_refused_on_the_first_one_before_validation(no_validation):
    from services.tessellation.errors import ServiceError

    doc = {**request(), **{f"k{i}": i for i in range(100_000)}}
    with pytest.raises(ServiceError) as info:
        _decode(json.dumps(doc).encode())
    err = info.value
    assert err.status == 422 and err.field in ("k0", "") and "more" not in err.message
    assert len(err.message) < 300 and not no_validation


def test_unknown_key_inside_a_surface_names_its_path(no_validation):
    from services.tessellation.errors import ServiceError

    surface = {**sphere().to_dict(), "colour": "red"}
    with pytest.raises(ServiceError) as info:
        _decode(json.dumps(request(surface=surface)).encode())
    assert info.value.status == 422 and info.value.field == "surface.colour"
    assert "colour" in info.value.message and not no_validation


@pytest.mark.parametrize("count", [SETTINGS.max_surfaces + 1, 10_001])
def test_too_many_surfaces_are_refused_before_any_is_validated(no_validation, count):
    from services.tessellation.errors import ServiceError

    plane = {
        "degree_u": 1,
        "degree_v": 1,
        "control_points": [[[0, 0, 0], [0, 1, 0]], [[1, 0, 0], [1, 1, 0]]],
        "knots_u": [0, 0, 1, 1],
        "knots_v": [0, 0, 1, 1],
    }
    doc = {"surfaces": [plane] * count, "eps": 0.01}
    with pytest.raises(ServiceError) as info:
        _decode(json.dumps(doc).encode())
    err = info.value
    assert err.status == 422 and err.field == "surfaces"
    assert f"{count} patches" in err.message and f"{SETTINGS.max_surfaces}" in err.message
    assert not no_validation


def test_msgpack_unknown_keys_and_long_lists_are_refused_too(no_validation):
    from services.tessellation.errors import ServiceError

    doc = {**request(), **{f"k{i}": i for i in range(60_000)}}
    with pytest.raises(ServiceError) as info:
        _decode(msgpack.packb(doc), MSGPACK)
    assert info.value.status == 422 and "more" not in info.value.message


# -- 10. strict types, huge integers -------------------------------------------------------
@pytest.mark.parametrize(
    "path, value",
    [
        (("surface", "degree_u"), "2"),
        (("surface", "degree_v"), 2.0),
        (("surface", "degree_u"), True),
        (("surface", "name"), 7),
        (("version",), "1"),
        (("method",), 3),
    ],
)
def test_types_are_strict_everywhere(app, path, value):
    doc = request()
    target = doc
    for key in path[:-1]:
        target = target[key]
    target[path[-1]] = value

    async def go():
        async with client(app) as c:
            return await post(c, doc)

    response = run(go())
    assert response.status_code == 422, response.text
    assert error_of(response)["field"] == ".".join(path)


@pytest.mark.parametrize(
    "body",
    [
        b'{"surface": {}, "eps": 0.1, "version": 1' + b"0" * 5000 + b"}",
        json.dumps(request()).replace('"knots_u": [0.0', '"knots_u": [' + "9" * 400).encode(),
        json.dumps(request())
        .replace('"control_points": [[[0.0', '"control_points": [[[' + "9" * 400)
        .encode(),
    ],
    ids=["5000-digit-version", "400-digit-knot", "400-digit-coordinate"],
)
def test_huge_integer_literals_are_a_client_error_not_500(app, body):
    async def go():
        async with client(app) as c:
            return await post(c, body)

    before = sample(
        app, "mmt_http_requests_total", route="/v1/tessellate", method="POST", status="500"
    )
    response = run(go())
    assert 400 <= response.status_code < 500, response.text
    assert "digit" in error_of(response)["message"]
    after = sample(
        app, "mmt_http_requests_total", route="/v1/tessellate", method="POST", status="500"
    )
    assert after == before
