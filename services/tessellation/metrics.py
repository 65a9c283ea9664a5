"""Prometheus metrics of the tessellation service (``GET /metrics``).

Each app owns its registry, so several apps (tests) never share counters.

=====================================  ==========================================
metric                                 meaning
=====================================  ==========================================
mmt_http_requests_total                requests by route, method and status
mmt_http_request_duration_seconds      latency histogram by route
mmt_cache_hits_total / _misses_total   mesh cache lookups
mmt_cache_bytes, mmt_cache_entries     cache occupancy
mmt_cache_evictions_total              entries dropped for space
mmt_jobs_total                         tessellation jobs by outcome
mmt_jobs_joined_total                  requests that waited on an identical job
mmt_jobs_rejected_total                503s: job queue full
mmt_jobs_running, mmt_queue_depth      jobs on a worker / waiting for one
mmt_triangles_produced_total           triangles of all computed meshes
=====================================  ==========================================
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

from prometheus_client import (
    CONTENT_TYPE_LATEST,
    CollectorRegistry,
    Counter,
    Gauge,
    Histogram,
    generate_latest,
)

LATENCY_BUCKETS = (
    0.0005,
    0.001,
    0.002,
    0.005,
    0.01,
    0.025,
    0.05,
    0.1,
    0.25,
    0.5,
    1.0,
    2.5,
    5.0,
    10.0,
    30.0,
    60.0,
    120.0,
)


class ServiceMetrics:
    """The service's counters, gauges and histograms in a private registry."""

    content_type = CONTENT_TYPE_LATEST

    def __init__(self) -> None:
        r = self.registry = CollectorRegistry()
        self.requests = Counter(
            "mmt_http_requests", "HTTP requests", ["route", "method", "status"], registry=r
        )
        self.latency = Histogram(
            "mmt_http_request_duration_seconds",
            "Time from request start to the last response byte",
            ["route"],
            buckets=LATENCY_BUCKETS,
            registry=r,
        )
        self.cache_hits = Counter("mmt_cache_hits", "Mesh cache hits", registry=r)
        self.cache_misses = Counter("mmt_cache_misses", "Mesh cache misses", registry=r)
        self.cache_evictions = Counter(
            "mmt_cache_evictions", "Cache entries evicted for space", registry=r
        )
        self.cache_bytes = Gauge("mmt_cache_bytes", "Bytes held by the mesh cache", registry=r)
        self.cache_entries = Gauge("mmt_cache_entries", "Meshes in the cache", registry=r)
        self.jobs = Counter(
            "mmt_jobs", "Tessellation jobs run, by outcome", ["outcome"], registry=r
        )
        self.jobs_joined = Counter(
            "mmt_jobs_joined", "Requests served by an identical job already running", registry=r
        )
        self.jobs_rejected = Counter(
            "mmt_jobs_rejected", "Jobs refused with 503 because the queue was full", registry=r
        )
        self.jobs_running = Gauge("mmt_jobs_running", "Jobs on a worker", registry=r)
        self.queue_depth = Gauge("mmt_queue_depth", "Jobs waiting for a worker", registry=r)
        self.client_gone = Counter(
            "mmt_client_disconnects",
            "Requests whose client went away before the body was complete (status 499)",
            registry=r,
        )
        self.triangles = Counter(
            "mmt_triangles_produced", "Triangles of all computed meshes", registry=r
        )

    def bind_gauges(self, **sources: Callable[[], float]) -> None:
        """Read gauges from live state at scrape time (``cache_bytes=lambda: ...``)."""
        for name, fn in sources.items():
            getattr(self, name).set_function(fn)

    def render(self) -> bytes:
        return generate_latest(self.registry)


class MetricsMiddleware:
    """Pure ASGI middleware: counts every HTTP response by route and status, times it."""

    def __init__(self, app: Any, metrics: ServiceMetrics) -> None:
        self.app, self.metrics = app, metrics

    async def __call__(self, scope: dict, receive: Callable, send: Callable) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        start = time.perf_counter()
        status = {"code": 500}

        async def send_wrapper(message: dict) -> None:
            if message["type"] == "http.response.start":
                status["code"] = message["status"]
            await send(message)

        try:
            await self.app(scope, receive, send_wrapper)
        finally:
            route = scope.get("route")
            label = getattr(route, "path", None) or "unmatched"
            self.metrics.requests.labels(label, scope["method"], str(status["code"])).inc()
            self.metrics.latency.labels(label).observe(time.perf_counter() - start)
