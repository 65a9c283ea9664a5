"""The tessellation service under hostile input and load (issue #10), one test per case.

Each test reproduces one way the service broke (a certificate lost on the wire, a
stall on extra keys, a worker death blamed on every client, ...) and checks the
behaviour against something independent of the code under test: the closed-form
distance to a sphere, counts of calls, the HTTP status and error shape. Timing
targets live in ``mmt bench service``; the tests here check what the fix does,
with inputs shrunk until each runs in well under 10 s.
"""

from __future__ import annotations

import asyncio
import io
import json
import os

import msgpack
import numpy as np
import pytest
import trimesh
from service_jobs import CRASH_EPS, CRASH_GATE, GATE, crash_or_gated_job
from test_service import WAIT_S, client, error_of, run, sample, wait_until

from protocol.mesh import MeshModel
from services.tessellation import Settings, create_app
from services.tessellation.formats import GLB, JSON, MSGPACK, OBJ, STL
from services.tessellation.pool import JobSpec, run_job
from tessellator import adaptive, sphere
from tessellator.surface import NurbsSurface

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
    # and no calibrating first placement, whose corrected rows may already hold at round 1
    monkeypatch.setattr(adaptive, "CALIBRATE", False)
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


# -- 4. CPU cost estimated before the job runs --------------------------------------------
def test_a_job_over_the_cpu_budget_is_refused_early_naming_an_eps_that_fits():
    """Adaptive sphere at eps 1e-4 takes a while of proofs; with a quarter of that as the
    budget the job is refused after a short pilot (less than half the full run) with a
    larger eps. (The budget is relative: a fixed 1 s failed once the tessellator got
    faster than that; and eps 3e-4 became too quick, 0.1 s, against the pilot's fixed
    0.06 s.)"""
    import time

    full_spec = JobSpec((sphere(),), 1e-4, "adaptive", 400_000, False)
    started = time.perf_counter()
    full = run_job(full_spec)
    full_s = time.perf_counter() - started
    assert full.error is None

    from dataclasses import replace

    started = time.perf_counter()
    budget = full_s / 4
    refused = run_job(replace(full_spec, cpu_budget_s=budget))
    refused_s = time.perf_counter() - started
    err = refused.error
    assert err is not None and err.kind == "cost" and err.field == "eps", err
    assert err.limit == pytest.approx(budget) and err.smallest_eps > 1e-4
    assert f"eps {err.smallest_eps:.2g} fits" in err.message
    assert refused_s < full_s / 2


def test_a_job_within_the_cpu_budget_runs_without_a_pilot(monkeypatch):
    from dataclasses import replace

    import services.tessellation.cost as cost

    monkeypatch.setattr(cost, "_pilot_seconds", lambda *a: pytest.fail("pilot ran"))
    spec = replace(JobSpec((sphere(),), 0.01, "adaptive", 400_000, False), cpu_budget_s=10.0)
    assert run_job(spec).error is None


def test_many_knot_spans_are_refused_at_once_whatever_the_eps(monkeypatch):
    """A 70 x 70 degree-1 net has 4,761 knot spans: their work does not shrink with eps, so
    over the budget the job is refused without a pilot and without derivative bounds."""
    from dataclasses import replace

    import services.tessellation.cost as cost

    monkeypatch.setattr(cost, "_pilot_seconds", lambda *a: pytest.fail("pilot ran"))
    monkeypatch.setattr(cost, "_surface_terms", lambda *a: pytest.fail("bounds computed"))
    g = np.linspace(0.0, 1.0, 70)
    x, y = np.meshgrid(g, g, indexing="ij")
    knots = np.r_[0.0, g, 1.0]
    net = NurbsSurface(1, 1, knots, knots, np.stack([x, y, 0 * x], -1), np.ones((70, 70)))
    spec = replace(JobSpec((net,), 1.0, "adaptive", 400_000, False), cpu_budget_s=1.0)
    err = run_job(spec).error
    assert err is not None and err.kind == "cost" and err.smallest_eps is None
    assert "4,761 knot spans" in err.message and "no eps fits" in err.message


# -- 5. out of memory is the server's failure ------------------------------------------------
def test_memory_error_in_a_worker_is_507_not_a_client_error(monkeypatch):
    import services.tessellation.pool as pool
    from services.tessellation.service import TessellationService

    def exhausted(spec, method):
        raise MemoryError

    monkeypatch.setattr(pool, "_tessellate", exhausted)
    spec = JobSpec((sphere(),), 0.01, "global", 400_000, False)
    outcome = run_job(spec)
    assert outcome.error is not None and outcome.error.kind == "memory"
    err = TessellationService(SETTINGS)._job_error(spec, outcome)
    assert err.status == 507 and "out of memory" in err.message
    assert "degenerate" not in err.message


# -- 6. JSON/msgpack work on large inputs stays off the event loop -----------------------------
def test_large_bodies_are_decoded_and_large_meshes_encoded_outside_the_event_loop(app, monkeypatch):
    """json.loads / the encoders are replaced in this (the event loop's) process by ones
    that fail: a large body and a large mesh are still served, so the work ran in the
    codec and worker processes; a small body is decoded here."""
    import services.tessellation.formats as formats
    import services.tessellation.requests as requests_module

    real_loads = json.loads
    calls = []

    def loads_here(*args, **kwargs):
        calls.append(len(args[0]))
        return real_loads(*args, **kwargs)

    def encode_here(*args, **kwargs):
        raise AssertionError("encoded on the event loop's process")

    big = json.dumps(request(0.0009)).encode() + b" " * (2 * 1024 * 1024)
    monkeypatch.setattr(requests_module.json, "loads", loads_here)
    monkeypatch.setattr(formats, "encode_json", encode_here)
    monkeypatch.setattr(formats, "encode_msgpack", encode_here)

    async def go():
        async with client(app) as c:
            as_json = await post(c, big)
            as_msgpack = await post(c, big, accept=MSGPACK)
            small = await post(c, request(0.05), accept=STL)
            return as_json, as_msgpack, small

    as_json, as_msgpack, small = run(go())
    monkeypatch.undo()
    assert as_json.status_code == 200 and as_msgpack.status_code == 200, as_json.text
    assert int(as_json.headers["x-triangles"]) > 20_000  # over the inline-encoding size
    assert len(json.loads(as_json.content)["faces"]) == int(as_json.headers["x-triangles"])
    assert small.status_code == 200
    assert len(calls) == 1 and calls[0] < 10_000  # only the small body, here


# -- 7. memory is given back --------------------------------------------------------------------
def test_trim_memory_gives_freed_heap_back_to_the_os():
    """4 KB blocks live on glibc's heap; freeing most of them lowers RSS only after
    malloc_trim (glibc only; elsewhere trim_memory says False)."""
    from services.tessellation.pool import trim_memory

    def rss() -> int:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")

    if not trim_memory():
        pytest.skip("no glibc malloc_trim here")
    blocks = [bytes(4000) + bytes([i % 256]) for i in range(30_000)]  # ~120 MB
    keep = blocks[::64]  # a few survivors pin the heap pages in place
    del blocks
    before = rss()
    assert trim_memory()
    after = rss()
    assert before - after > 50 * 1024 * 1024, (before, after)
    del keep


def test_service_trims_after_a_burst(app):
    service = app.state.service
    trims = service.trims

    async def go():
        async with client(app) as c:
            await asyncio.gather(*(post(c, request(0.05 + i / 1000)) for i in range(3)))
            await wait_until(lambda: service.trims > trims, "a trim after the burst")

    run(go())


# -- 8. a dead worker: only its job is the client's failure --------------------------------------
@pytest.fixture(scope="module")
def crash_app(tmp_path_factory):
    folder = tmp_path_factory.mktemp("gates")
    gate, crash = folder / "open", folder / "crash"
    old = {k: os.environ.get(k) for k in (GATE, CRASH_GATE)}
    os.environ[GATE], os.environ[CRASH_GATE] = str(gate), str(crash)  # inherited by workers
    # cold workers: warming two of them (twice, with the restart) costs more than the jobs
    app = create_app(SETTINGS.with_(workers=2, queue_depth=2, job=crash_or_gated_job, warm=False))
    run(app.state.service.start())
    yield app, gate, crash
    gate.touch()
    crash.touch()
    app.state.service.pool.shutdown()
    app.state.service.codec.shutdown()
    for k, v in old.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v


def test_only_the_job_that_killed_its_worker_fails_the_others_are_retried(crash_app):
    app, gate, crash = crash_app
    service = app.state.service
    restarts = service.pool.restarts

    async def go():
        async with client(app) as c:
            running = asyncio.create_task(post(c, request(0.0101)))  # on worker 1, gated
            await wait_until(lambda: service.pool.admitted == 1, "the first job")
            killer = asyncio.create_task(post(c, request(CRASH_EPS)))  # on worker 2
            await wait_until(lambda: service.pool.admitted == 2, "the killer")
            queued = asyncio.create_task(post(c, request(0.0102)))  # waits for a worker
            await wait_until(lambda: service.pool.admitted == 3, "the queued job")
            crash.touch()
            died = await killer
            gate.touch()
            return died, await running, await queued

    died, running, queued = run(go())
    assert died.status_code == 422
    assert "died on this input" in error_of(died)["message"]
    assert running.status_code == 200, running.text
    assert queued.status_code == 200, queued.text
    assert service.pool.restarts == restarts + 1 and service.pool.admitted == 0


# -- 9. a client that goes away mid-body ----------------------------------------------------------
async def _asgi(app, body_parts, headers, hang: bool = False):
    """Call the ASGI app directly with a body in parts; ``hang``: then never send more."""
    messages = list(body_parts)
    sent = []

    async def receive():
        if messages:
            return messages.pop(0)
        if hang:
            await asyncio.sleep(WAIT_S)
        return {"type": "http.disconnect"}

    async def send(message):
        sent.append(message)

    scope = {
        "type": "http",
        "asgi": {"version": "3.0"},
        "http_version": "1.1",
        "method": "POST",
        "scheme": "http",
        "path": "/v1/tessellate",
        "raw_path": b"/v1/tessellate",
        "query_string": b"",
        "root_path": "",
        "headers": [(k.lower().encode(), v.encode()) for k, v in headers.items()],
        "client": ("127.0.0.1", 1),
        "server": ("testserver", 80),
    }
    await app(scope, receive, send)
    return sent


def test_client_disconnect_mid_body_is_no_server_error(app, caplog):
    part = {"type": "http.request", "body": b'{"surface": ', "more_body": True}
    errors = sample(
        app, "mmt_http_requests_total", route="/v1/tessellate", method="POST", status="500"
    )
    gone = sample(app, "mmt_client_disconnects_total")
    with caplog.at_level("ERROR", logger="mmt.tessellation"):
        run(_asgi(app, [part], {"content-type": JSON, "content-length": "1000"}))
    assert not [r for r in caplog.records if r.levelname == "ERROR"]
    after = sample(
        app, "mmt_http_requests_total", route="/v1/tessellate", method="POST", status="500"
    )
    assert after == errors
    assert sample(app, "mmt_client_disconnects_total") == gone + 1


# -- 10. smaller ones ---------------------------------------------------------------------------
def test_a_body_shorter_than_its_content_length_times_out_with_408():
    app = create_app(SETTINGS.with_(body_timeout_s=0.3))  # the pool is never needed
    part = {"type": "http.request", "body": b'{"surface": ', "more_body": True}
    sent = run(_asgi(app, [part], {"content-type": JSON, "content-length": "1000"}, hang=True))
    start = next(m for m in sent if m["type"] == "http.response.start")
    assert start["status"] == 408
    body = b"".join(m.get("body", b"") for m in sent if m["type"] == "http.response.body")
    err = json.loads(body)["error"]
    assert err["field"] == "body" and "1000 declared" in err["message"]


def test_bearer_scheme_is_case_insensitive_and_the_token_is_not():
    app = create_app(SETTINGS.with_(api_token="s3cret"))

    async def go():
        async with client(app) as c:
            return {
                h: (await c.get("/metrics", headers={"Authorization": h})).status_code
                for h in (
                    "Bearer s3cret",
                    "bearer s3cret",
                    "BEARER  s3cret",
                    "Bearer S3CRET",
                    "Basic s3cret",
                    "s3cret",
                    "bearer",
                )
            }

    codes = run(go())
    assert codes == {
        "Bearer s3cret": 200,
        "bearer s3cret": 200,
        "BEARER  s3cret": 200,
        "Bearer S3CRET": 401,
        "Basic s3cret": 401,
        "s3cret": 401,
        "bearer": 401,
    }


def test_retry_after_counts_what_the_running_job_has_already_run():
    """Mean job 10 s, the running job started 8.7 s ago: a slot is likely free in ~1.3 s,
    not 10; each job waiting ahead adds mean / workers."""
    from services.tessellation.pool import TessellationPool

    pool = TessellationPool(1, 4, warm=False)
    pool._mean_seconds = 10.0
    pool._started = {1: 100.0}
    pool.admitted = 1
    assert pool.retry_after(now=108.7) == 2
    pool.admitted = 3  # two waiting
    assert pool.retry_after(now=108.7) == 22
    pool._started, pool.admitted = {}, 0
    assert pool.retry_after(now=108.7) == 10


def test_etag_is_per_representation_and_measure_keeps_the_plain_entry(app):
    async def go():
        async with client(app) as c:
            as_json = await post(c, request(0.033))
            as_stl = await post(c, request(0.033), accept=STL)
            stl_with_json_tag = await post(
                c, request(0.033), accept=STL, **{"If-None-Match": as_json.headers["etag"]}
            )
            measured = await post(c, request(0.033, measure=True))
            plain_again = await post(c, request(0.033))
            return as_json, as_stl, stl_with_json_tag, measured, plain_again

    as_json, as_stl, stl_with_json_tag, measured, plain_again = run(go())
    assert as_json.headers["etag"] != as_stl.headers["etag"]
    assert as_json.headers["vary"] == as_stl.headers["vary"] == "Accept"
    assert stl_with_json_tag.status_code == 200  # the JSON's tag does not name the STL bytes
    assert measured.headers["etag"] != as_json.headers["etag"]
    assert measured.json()["stats"]["measured_error"] > 0
    assert plain_again.content == as_json.content
    assert plain_again.headers["etag"] == as_json.headers["etag"]
