"""The service's core, free of HTTP: limits, digests, cache, identical-job sharing, pool.

:class:`TessellationService` turns a validated :class:`TessellateRequest`
into a :class:`CachedMesh`:

0. :meth:`known_hit` - a byte-identical repeat of a request that already
   validated, whose mesh is cached, skips decoding and validation.
1. :meth:`check_limits` - the service's own limits (patches, degree, control points).
2. :meth:`digests` - canonical surface digest and mesh digest (the ``ETag``).
3. :meth:`mesh` - cache hit, or join an identical job already running, or
   admit a new job into the pool (``503`` when the queue is full).
4. :meth:`body` - the encoded response, computed once per format and cached.

:meth:`lookup` serves ``GET /v1/meshes/{digest}``. Everything here runs on the
event-loop thread, except the pool's workers and, for large inputs, steps 1-2
and the encoding (helper threads, so the loop keeps answering).
"""

from __future__ import annotations

import asyncio
import logging

from protocol.mesh import MeshModel
from protocol.tessellation import TessellateRequest, default_method
from services.tessellation.cache import CachedMesh, MeshCache, ValidatedRequests
from services.tessellation.digest import mesh_digest, surface_digest
from services.tessellation.errors import ServiceError
from services.tessellation.formats import encode_mesh, stats_headers
from services.tessellation.metrics import ServiceMetrics
from services.tessellation.pool import (
    JobOutcome,
    JobSpec,
    QueueFull,
    TessellationPool,
)
from services.tessellation.settings import Settings
from tessellator.surface import NurbsSurface

log = logging.getLogger("mmt.tessellation")

#: Meshes above this many triangles are encoded on a helper thread.
THREAD_ENCODE_TRIANGLES = 20_000


def entry_headers(entry: CachedMesh) -> dict[str, str]:
    """Headers every response about ``entry`` carries (ETag, digests, stats)."""
    return {
        "ETag": f'"{entry.digest}"',
        "Vary": "Accept",
        "X-Surface-Digest": entry.surfaces_digest,
        **stats_headers(entry.mesh),
    }


class TessellationService:
    """Cache + pool + metrics for one app."""

    def __init__(self, settings: Settings) -> None:
        self.settings = settings
        self.cache = MeshCache(settings.cache_bytes)
        self.validated = ValidatedRequests()
        self.pool = TessellationPool(
            settings.workers, settings.queue_depth, job=settings.job, warm=settings.warm
        )
        self.metrics = ServiceMetrics()
        self.metrics.bind_gauges(
            cache_bytes=lambda: self.cache.nbytes,
            cache_entries=lambda: len(self.cache),
            jobs_running=lambda: self.pool.running,
            queue_depth=lambda: self.pool.waiting,
        )
        self._inflight: dict[tuple[str, bool], asyncio.Future[CachedMesh]] = {}
        self._evictions_seen = 0

    # -- lifecycle -----------------------------------------------------------
    async def start(self) -> None:
        await self.pool.start()

    async def stop(self) -> None:
        await asyncio.to_thread(self.pool.shutdown)

    # -- request checks ------------------------------------------------------
    def check_limits(self, req: TessellateRequest) -> None:
        """The service's limits, each a 422 naming the field and the limit."""
        s = self.settings
        surfaces = req.surface_list
        if len(surfaces) > s.max_surfaces:
            raise ServiceError(
                422,
                "surfaces",
                f"surfaces: {len(surfaces)} patches, the limit is {s.max_surfaces}",
                limit=s.max_surfaces,
            )
        total = 0
        for i, surface in enumerate(surfaces):
            path = req.surface_path(i)
            for key in ("degree_u", "degree_v"):
                degree = getattr(surface, key)
                if degree > s.max_degree:
                    raise ServiceError(
                        422,
                        f"{path}.{key}",
                        f"{path}.{key}: degree {degree}, the limit is {s.max_degree}",
                        limit=s.max_degree,
                    )
            n = int(surface.control_points.shape[0] * surface.control_points.shape[1])
            total += n
            if total > s.max_control_points:
                where = (
                    f"{path}.control_points: {n} control points"
                    if total == n
                    else f"{path}.control_points: {total} control points in patches 0..{i}"
                )
                raise ServiceError(
                    422,
                    f"{path}.control_points",
                    f"{where}, the limit is {s.max_control_points} per request",
                    limit=s.max_control_points,
                )

    @staticmethod
    def digests(req: TessellateRequest) -> tuple[str, str]:
        """``(surfaces_digest, mesh_digest)`` of a validated request."""
        surfaces_hex = surface_digest(req.surface_list)
        # a two-sided mesh is another mesh of the same surfaces: its own cache key
        method = req.method + ("+two_sided" if req.two_sided else "")
        return surfaces_hex, mesh_digest(surfaces_hex, req.eps, method)

    # -- meshes --------------------------------------------------------------
    def known_hit(self, key: bytes | None) -> CachedMesh | None:
        """Fast path: a byte-identical repeat of a validated request whose mesh is
        cached (counted as a hit). None means: take the full path."""
        known = self.validated.get(key)
        if known is None:
            return None
        _, digest, measure = known
        entry = self.cache.get(digest)
        if entry is None or (measure and not entry.measured):
            return None
        self.metrics.cache_hits.inc()
        return entry

    def cached(self, digest: str, measure: bool = False) -> CachedMesh | None:
        """A cache hit that satisfies ``measure`` (counted), else None (counted as a miss)."""
        entry = self.cache.get(digest)
        if entry is not None and (entry.measured or not measure):
            self.metrics.cache_hits.inc()
            return entry
        self.metrics.cache_misses.inc()
        return None

    def lookup(
        self, digest: str, eps: float | None = None, method: str | None = None
    ) -> CachedMesh | None:
        """A cached mesh by mesh digest (``eps``/``method``, if given, must agree), or
        by surface digest with ``eps`` (and ``method``, default the default method)."""
        entry = self.cache.get(digest)
        if entry is not None and (
            (eps is not None and eps != entry.eps)
            or (method is not None and method != entry.method)
        ):
            entry = None
        if entry is None and eps is not None:
            entry = self.cache.get(mesh_digest(digest, eps, method or default_method()))
        (self.metrics.cache_hits if entry is not None else self.metrics.cache_misses).inc()
        return entry

    async def mesh(
        self, req: TessellateRequest, surfaces_hex: str, digest: str
    ) -> tuple[CachedMesh, str]:
        """The mesh for ``req`` and how it was obtained: 'hit', 'joined' or 'miss'.

        Identical requests in flight share one job: the first admits it, the
        others await the same future (a measured job also serves unmeasured
        requests). A waiter that goes away does not cancel the job.
        """
        entry = self.cached(digest, req.measure)
        if entry is not None:
            return entry, "hit"
        keys = [(digest, True)] if req.measure else [(digest, False), (digest, True)]
        for key in keys:
            future = self._inflight.get(key)
            if future is not None:
                self.metrics.jobs_joined.inc()
                return await asyncio.shield(future), "joined"
        key = keys[0]
        try:
            self.pool.admit()
        except QueueFull as exc:
            self.metrics.jobs_rejected.inc()
            raise ServiceError(
                503,
                "",
                f"busy: {exc}, retry in {exc.retry_after} s",
                headers={"Retry-After": str(exc.retry_after)},
                limit=exc.capacity,
            ) from None
        task = asyncio.ensure_future(self._compute(req, surfaces_hex, digest))
        self._inflight[key] = task
        task.add_done_callback(lambda t: self._job_done(key, t))
        return await asyncio.shield(task), "miss"

    def _job_done(self, key: tuple[str, bool], task: asyncio.Future) -> None:
        if self._inflight.get(key) is task:
            del self._inflight[key]
        if not task.cancelled():
            task.exception()  # retrieved here so an unawaited failure is not logged as lost

    def _spec(self, req: TessellateRequest) -> JobSpec:
        s = self.settings
        budget = min(s.max_triangles, s.max_measure_triangles) if req.measure else s.max_triangles
        arrays = tuple(NurbsSurface.from_model(m) for m in req.surface_list)
        field = "surface" if req.surface is not None else "surfaces"
        return JobSpec(
            arrays,
            req.eps,
            req.method,
            budget,
            req.measure,
            field,
            s.job_time_limit_s,
            two_sided=req.two_sided,
        )

    async def _compute(self, req: TessellateRequest, surfaces_hex: str, digest: str) -> CachedMesh:
        spec = self._spec(req)
        try:
            outcome = await self.pool.run(spec)
        finally:
            self.pool.release()
        if outcome.error is not None:
            self.metrics.jobs.labels(outcome.error.kind).inc()
            raise self._job_error(spec, outcome)
        self.metrics.jobs.labels("ok").inc()
        stats = {**outcome.stats, "digest": digest, "surfaces_digest": surfaces_hex}
        mesh = MeshModel.from_arrays(outcome.vertices, outcome.faces, outcome.normals, stats)
        self.metrics.triangles.inc(int(mesh.faces.shape[0]))
        entry = CachedMesh(digest, surfaces_hex, req.eps, req.method, mesh)
        entry.headers = entry_headers(entry)
        self.cache.put(entry)
        self._count_evictions()
        return entry

    def _job_error(self, spec: JobSpec, outcome: JobOutcome) -> ServiceError:
        err = outcome.error
        assert err is not None
        if err.kind == "budget":
            measured = " with measure=true" if spec.measure else ""
            fits = (
                f"the smallest eps that fits is {err.smallest_eps:.4g}"
                if err.smallest_eps is not None
                else "no eps fits"
            )
            message = (
                f"eps: {spec.eps:g} needs about {err.predicted:,} triangles, over the "
                f"service's budget of {err.limit:,} triangles{measured}; {fits}"
            )
            return ServiceError(422, "eps", message, limit=err.limit, smallest_eps=err.smallest_eps)
        return ServiceError(422, err.field, err.message, limit=err.limit)

    def _count_evictions(self) -> None:
        new = self.cache.evictions - self._evictions_seen
        if new:
            self.metrics.cache_evictions.inc(new)
            self._evictions_seen = self.cache.evictions

    # -- responses -----------------------------------------------------------
    async def body(self, entry: CachedMesh, media_type: str) -> bytes:
        """Encoded ``entry`` as ``media_type``, cached after the first time."""
        body = entry.encodings.get(media_type)
        if body is not None:
            return body
        if entry.mesh.faces.shape[0] > THREAD_ENCODE_TRIANGLES:
            body = await asyncio.to_thread(encode_mesh, entry.mesh, media_type)
        else:
            body = encode_mesh(entry.mesh, media_type)
        self.cache.add_encoding(entry, media_type, body)
        self._count_evictions()
        return body
