"""Limits and knobs of the tessellation service, in one frozen object.

``mmt serve tessellation`` builds :class:`Settings` from its flags; tests build
small ones (tiny cache, no queue) and hand them to :func:`create_app`.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from typing import Any

from protocol.surface import MAX_CONTROL_POINTS, MAX_DEGREE

MiB = 1024 * 1024

#: Environment variable holding the optional bearer token.
TOKEN_ENV = "MMT_API_TOKEN"


def default_workers() -> int:
    """One tessellation process per core, leaving one core to the event loop (at least 1)."""
    return max(1, (os.cpu_count() or 1) - 1)


def _default_job() -> Callable[..., Any]:
    from services.tessellation.pool import run_job

    return run_job


@dataclass(frozen=True)
class Settings:
    """Everything the service is allowed to spend.

    Attributes
    ----------
    workers : tessellation processes in the pool
    queue_depth : jobs that may wait for a worker; more get ``503`` + ``Retry-After``
    cache_bytes : LRU cache budget (meshes plus their encoded responses), bytes
    max_body_bytes : largest request body read (``413`` above)
    max_triangles : triangle budget of one mesh (``422`` with the smallest eps that fits)
    max_measure_triangles : triangle budget when ``measure`` is asked (the meter is slower)
    max_control_points : control points of one request, all patches together
    max_degree : highest degree accepted in u and v
    max_surfaces : most patches in one request
    job_time_limit_s : wall time one job may take on a worker (``422`` above): the last line
    cpu_budget_s : estimated CPU seconds one job may need (``422`` naming an eps that fits,
        before the job runs; :mod:`services.tessellation.cost`); 0 switches the estimate off
    body_timeout_s : seconds a request body may take to arrive (``408`` after)
    codec_workers : processes that decode large bodies and encode large meshes
    api_token : bearer token required on ``/v1/*`` and ``/metrics`` when set
    warm : warm each worker at start (imports, numba kernels) so no request pays for it
    job : the function the pool runs, ``job(JobSpec) -> JobOutcome``; module level
        (picklable). Replaceable for tests and instrumentation.
    """

    workers: int = field(default_factory=default_workers)
    queue_depth: int = 8
    cache_bytes: int = 256 * MiB
    max_body_bytes: int = 64 * MiB
    max_triangles: int = 2_000_000
    max_measure_triangles: int = 500_000
    max_control_points: int = MAX_CONTROL_POINTS
    max_degree: int = MAX_DEGREE
    max_surfaces: int = 1_000
    job_time_limit_s: float = 300.0
    cpu_budget_s: float = 10.0
    body_timeout_s: float = 30.0
    codec_workers: int = 1
    api_token: str | None = None
    warm: bool = True
    job: Callable[..., Any] = field(default_factory=_default_job)

    def __post_init__(self) -> None:
        checks = (
            ("workers", self.workers, 1),
            ("queue_depth", self.queue_depth, 0),
            ("cache_bytes", self.cache_bytes, 0),
            ("max_body_bytes", self.max_body_bytes, 1),
            ("max_triangles", self.max_triangles, 1),
            ("max_measure_triangles", self.max_measure_triangles, 1),
            ("max_control_points", self.max_control_points, 1),
            ("max_degree", self.max_degree, 1),
            ("max_surfaces", self.max_surfaces, 1),
            ("codec_workers", self.codec_workers, 1),
        )
        for name, value, low in checks:
            if not isinstance(value, int) or isinstance(value, bool) or value < low:
                raise ValueError(f"{name}: must be an integer >= {low}, got {value!r}")
        limit = self.job_time_limit_s
        if not isinstance(limit, int | float) or not 0 < limit < float("inf"):
            raise ValueError(f"job_time_limit_s: must be a number > 0, got {limit!r}")
        for name in ("cpu_budget_s", "body_timeout_s"):
            value = getattr(self, name)
            if not isinstance(value, int | float) or not 0 <= value < float("inf"):
                raise ValueError(f"{name}: must be a number >= 0, got {value!r}")
        if not self.body_timeout_s:
            raise ValueError("body_timeout_s: must be > 0")
        if self.max_degree > MAX_DEGREE:
            raise ValueError(f"max_degree: the surface format allows at most {MAX_DEGREE}")
        if self.max_control_points > MAX_CONTROL_POINTS:
            raise ValueError(
                f"max_control_points: the surface format allows at most {MAX_CONTROL_POINTS}"
            )

    @property
    def queue_capacity(self) -> int:
        """Jobs admitted at once: one per worker plus the waiting room."""
        return self.workers + self.queue_depth

    @classmethod
    def from_env(cls, environ: Mapping[str, str] | None = None, **overrides: Any) -> Settings:
        """Settings with ``api_token`` from ``MMT_API_TOKEN`` (empty means no auth)."""
        env = os.environ if environ is None else environ
        token = env.get(TOKEN_ENV) or None
        return cls(**{"api_token": token, **overrides})

    def with_(self, **changes: Any) -> Settings:
        return replace(self, **changes)
