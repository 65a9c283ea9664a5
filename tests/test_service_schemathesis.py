"""Schemathesis against the tessellation service's own OpenAPI schema.

Hypothesis generates requests from the schema (valid and invalid bodies, JSON
and msgpack, query strings, paths); every response must be a documented,
non-5xx answer whose status, content type, headers and JSON body conform to
the schema. The number of examples is bounded to keep the run short.
"""

from __future__ import annotations

import msgpack
import pytest
import schemathesis
from hypothesis import HealthCheck, settings
from schemathesis.checks import not_a_server_error
from schemathesis.specs.openapi.checks import (
    content_type_conformance,
    response_headers_conformance,
    response_schema_conformance,
    status_code_conformance,
)

from services.tessellation import Settings, create_app


def _msgpack_safe(value):
    """msgpack has no integers beyond 64 bits; such a number travels as a float."""
    if isinstance(value, dict):
        return {k: _msgpack_safe(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_msgpack_safe(v) for v in value]
    if isinstance(value, int) and not isinstance(value, bool) and not -(2**63) <= value < 2**64:
        return float(value)
    return value


@schemathesis.serializer("application/msgpack")
def _to_msgpack(ctx, value):
    return msgpack.packb(_msgpack_safe(value), use_bin_type=True)


SETTINGS = Settings(
    workers=1,
    queue_depth=64,  # requests arrive one at a time; a 503 here would be a bug
    cache_bytes=32 * 1024 * 1024,
    max_body_bytes=1024 * 1024,
    max_triangles=20_000,
    max_measure_triangles=5_000,
    job_time_limit_s=30.0,
)

app = create_app(SETTINGS)
schema = schemathesis.openapi.from_dict(app.openapi())
schema.app = app

CHECKS = [
    not_a_server_error,
    status_code_conformance,
    content_type_conformance,
    response_headers_conformance,
    response_schema_conformance,
]


@pytest.fixture(scope="module", autouse=True)
def _stop_pool():
    yield
    app.state.service.pool.shutdown()


@schema.parametrize()
@settings(
    max_examples=60,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much],
)
def test_no_server_errors_and_responses_match_the_schema(case):
    response = case.call()
    assert response.status_code < 500, response.text
    case.validate_response(response, checks=CHECKS)
