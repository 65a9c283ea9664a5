"""The service's core, free of HTTP: requests, cache, identical-job sharing, pool, codec.

:class:`TessellationService` turns request bytes into a :class:`CachedMesh`:

0. :meth:`known_hit` - a byte-identical repeat of a request that already
   validated, whose mesh is cached, skips decoding and validation.
1. :meth:`prepare` - decode, pre-check, validate, limits, digests
   (:func:`services.tessellation.requests.prepare`): inline for small bodies, in
   the codec process for large ones.
2. :meth:`mesh` - cache hit, or join an identical job already running, or
   admit a new job into the pool (``503`` when the queue is full). The worker
   returns the arrays *and* the body encoded as the first client asked.
3. :meth:`body` - the encoded response, computed once per format and cached;
   large meshes are encoded in the codec process.

The measured (``measure=true``) and plain forms of one mesh are separate cache
entries with their own ETags; a plain request can be answered from a measured
entry by dropping the measurement (same arrays, no recomputation).

Nothing that takes the GIL for long runs on the event-loop thread: JSON and
msgpack work on large inputs happens in the codec process, tessellation in the
pool's workers. After a burst (nothing admitted for a moment) the main process
gives freed memory back to the OS (:func:`services.tessellation.pool.trim_memory`).
"""

from __future__ import annotations

import asyncio
import logging
import time

from protocol.mesh import MeshModel
from protocol.tessellation import default_method
from services.tessellation.cache import CachedMesh, MeshCache, ValidatedRequests, entry_key
from services.tessellation.codec import CodecPool
from services.tessellation.digest import mesh_digest
from services.tessellation.errors import ServiceError
from services.tessellation.formats import encode_mesh, stats_headers
from services.tessellation.metrics import ServiceMetrics
from services.tessellation.pool import (
    JobOutcome,
    JobSpec,
    QueueFull,
    TessellationPool,
    trim_memory,
)
from services.tessellation.requests import Prepared, check_limits, digests, prepare
from services.tessellation.settings import Settings

log = logging.getLogger("mmt.tessellation")

#: Bodies above this size are decoded in the codec process (the loop keeps serving).
CODEC_DECODE_BYTES = 256 * 1024
#: Meshes above this many triangles are encoded in the codec process.
CODEC_ENCODE_TRIANGLES = 20_000
#: Stats keys of a measurement, dropped to answer a plain request from a measured mesh.
MEASURE_KEYS = ("measured_error", "measure")
#: Seconds with nothing admitted after which freed memory is given back to the OS.
TRIM_IDLE_S = 0.5


def entry_headers(entry: CachedMesh) -> dict[str, str]:
    """Headers every response about ``entry`` carries (digests, stats); the ETag is
    per representation (:meth:`CachedMesh.etag`)."""
    return {
        "Vary": "Accept",
        "X-Surface-Digest": entry.surfaces_digest,
        **stats_headers(entry.mesh),
    }


def raise_codec_error(result: tuple) -> object:
    """The value of a :func:`services.tessellation.pool.codec_call` result, or its error."""
    if result[0] == "ok":
        return result[1]
    _, status, field, message, headers, extra = result
    raise ServiceError(status, field, message, headers, **extra)


class TessellationService:
    """Cache + pool + codec + metrics for one app."""

    def __init__(self, settings: Settings) -> None:
        self.settings = settings
        self.cache = MeshCache(settings.cache_bytes)
        self.validated = ValidatedRequests()
        self.pool = TessellationPool(
            settings.workers, settings.queue_depth, job=settings.job, warm=settings.warm
        )
        self.codec = CodecPool(settings.codec_workers)
        self.metrics = ServiceMetrics()
        self.metrics.bind_gauges(
            cache_bytes=lambda: self.cache.nbytes,
            cache_entries=lambda: len(self.cache),
            jobs_running=lambda: self.pool.running,
            queue_depth=lambda: self.pool.waiting,
        )
        self._inflight: dict[tuple[str, bool], asyncio.Future[CachedMesh]] = {}
        self._evictions_seen = 0
        self._busy = 0  # requests doing heavy work (decode, job, encode) right now
        self._trim: asyncio.TimerHandle | None = None
        self.trims = 0

    # -- lifecycle -----------------------------------------------------------
    async def start(self) -> None:
        await asyncio.gather(self.pool.start(), self.codec.start())

    async def stop(self) -> None:
        await asyncio.gather(
            asyncio.to_thread(self.pool.shutdown), asyncio.to_thread(self.codec.shutdown)
        )

    # -- memory --------------------------------------------------------------
    def _enter(self) -> None:
        self._busy += 1
        if self._trim is not None:
            self._trim.cancel()
            self._trim = None

    def _leave(self) -> None:
        self._busy -= 1
        if self._busy == 0 and self._trim is None:
            loop = asyncio.get_running_loop()
            self._trim = loop.call_later(TRIM_IDLE_S, self._trim_now)

    def _trim_now(self) -> None:
        self._trim = None
        if self._busy == 0 and trim_memory():
            self.trims += 1

    # -- request checks ------------------------------------------------------
    def check_limits(self, req) -> None:
        check_limits(req, self.settings)

    @staticmethod
    def digests(req) -> tuple[str, str]:
        return digests(req)

    async def prepare(self, body: bytes, media: str) -> Prepared:
        """Decoded, validated, limit-checked request (large bodies in the codec process)."""
        if len(body) <= CODEC_DECODE_BYTES:
            return prepare(body, media, self.settings)
        self._enter()
        try:
            result = await self.codec.call(prepare, body, media, self.settings)
        finally:
            self._leave()
        return raise_codec_error(result)

    # -- meshes --------------------------------------------------------------
    def _find(self, digest: str, measure: bool) -> CachedMesh | None:
        """The cached entry answering (digest, measure): a plain request takes the
        plain entry, or a plain view of the measured one (stored for next time)."""
        entry = self.cache.get(entry_key(digest, measure))
        if entry is not None or measure:
            return entry
        measured = self.cache.get(entry_key(digest, True))
        return None if measured is None else self._plain_of(measured)

    def _plain_of(self, measured: CachedMesh) -> CachedMesh:
        stats = measured.mesh.stats.model_dump(exclude_none=True)
        for key in MEASURE_KEYS:
            stats.pop(key, None)
        m = measured.mesh
        mesh = MeshModel.from_arrays(m.vertices, m.faces, m.normals, stats)
        entry = CachedMesh(
            measured.digest, measured.surfaces_digest, measured.eps, measured.method, mesh
        )
        entry.headers = entry_headers(entry)
        self.cache.put(entry)
        self._count_evictions()
        return entry

    def known_hit(self, key: bytes | None) -> CachedMesh | None:
        """Fast path: a byte-identical repeat of a validated request whose mesh is
        cached (counted as a hit). None means: take the full path."""
        known = self.validated.get(key)
        if known is None:
            return None
        _, digest, measure = known
        entry = self._find(digest, measure)
        if entry is None:
            return None
        self.metrics.cache_hits.inc()
        return entry

    def cached(self, digest: str, measure: bool = False) -> CachedMesh | None:
        """A cache hit for (digest, measure) (counted), else None (counted as a miss)."""
        entry = self._find(digest, measure)
        (self.metrics.cache_hits if entry is not None else self.metrics.cache_misses).inc()
        return entry

    def cached_quietly(self, digest: str, measure: bool = False) -> CachedMesh | None:
        """Like :meth:`cached`, not counted (for the ``If-None-Match`` check)."""
        return self._find(digest, measure)

    def exists(self, digest: str) -> bool:
        return entry_key(digest, False) in self.cache or entry_key(digest, True) in self.cache

    def lookup(
        self, digest: str, eps: float | None = None, method: str | None = None
    ) -> CachedMesh | None:
        """A cached mesh by mesh digest (``eps``/``method``, if given, must agree), or
        by surface digest with ``eps`` (and ``method``, default the default method).
        The plain entry if there is one, else the measured one."""

        def find(d: str) -> CachedMesh | None:
            return self.cache.get(entry_key(d, False)) or self.cache.get(entry_key(d, True))

        entry = find(digest)
        if entry is not None and (
            (eps is not None and eps != entry.eps)
            or (method is not None and method != entry.method)
        ):
            entry = None
        if entry is None and eps is not None:
            entry = find(mesh_digest(digest, eps, method or default_method()))
        (self.metrics.cache_hits if entry is not None else self.metrics.cache_misses).inc()
        return entry

    async def mesh(self, prep: Prepared, media: str | None = None) -> tuple[CachedMesh, str]:
        """The mesh for ``prep`` and how it was obtained: 'hit', 'joined' or 'miss'.

        Identical requests in flight share one job: the first admits it, the
        others await the same future (a measured job also serves unmeasured
        requests, as a plain view). A waiter that goes away does not cancel the
        job. ``media``: the format the worker also encodes the new mesh as.
        """
        digest = prep.digest
        entry = self.cached(digest, prep.measure)
        if entry is not None:
            return entry, "hit"
        keys = [(digest, True)] if prep.measure else [(digest, False), (digest, True)]
        for key in keys:
            future = self._inflight.get(key)
            if future is not None:
                self.metrics.jobs_joined.inc()
                found = await asyncio.shield(future)
                if found.measured and not prep.measure:
                    found = self._find(digest, False) or self._plain_of(found)
                return found, "joined"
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
        task = asyncio.ensure_future(self._compute(prep, media))
        self._inflight[key] = task
        task.add_done_callback(lambda t: self._job_done(key, t))
        return await asyncio.shield(task), "miss"

    def _job_done(self, key: tuple[str, bool], task: asyncio.Future) -> None:
        if self._inflight.get(key) is task:
            del self._inflight[key]
        if not task.cancelled():
            task.exception()  # retrieved here so an unawaited failure is not logged as lost

    def _spec(self, prep: Prepared, media: str | None) -> JobSpec:
        from dataclasses import replace

        return replace(
            prep.spec,
            cpu_budget_s=self.settings.cpu_budget_s,
            encode=media,
            stats_extra=(("digest", prep.digest), ("surfaces_digest", prep.surfaces_digest)),
        )

    async def _compute(self, prep: Prepared, media: str | None) -> CachedMesh:
        spec = self._spec(prep, media)
        self._enter()
        try:
            outcome = await self.pool.run(spec)
        finally:
            self.pool.release()
            self._leave()
        if outcome.error is not None:
            self.metrics.jobs.labels(outcome.error.kind).inc()
            raise self._job_error(spec, outcome)
        self.metrics.jobs.labels("ok").inc()
        mesh = MeshModel.from_arrays(
            outcome.vertices, outcome.faces, outcome.normals, outcome.stats
        )
        self.metrics.triangles.inc(int(mesh.faces.shape[0]))
        entry = CachedMesh(prep.digest, prep.surfaces_digest, prep.eps, prep.method, mesh)
        entry.headers = entry_headers(entry)
        if outcome.body is not None and media is not None:
            entry.encodings[media] = outcome.body
        if not self.cache.put(entry) and entry.encodings:
            entry.encodings.clear()  # too large to keep with its body: keep the mesh alone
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
            # the global grid's count is exact; the adaptive one is where a candidate
            # passed the budget, and refinement only adds triangles
            count = f"{err.predicted:,}" if err.exact else f"at least {err.predicted:,}"
            message = (
                f"eps: {spec.eps:g} needs {count} triangles, over the "
                f"service's budget of {err.limit:,} triangles{measured}; {fits}"
            )
            return ServiceError(422, "eps", message, limit=err.limit, smallest_eps=err.smallest_eps)
        if err.kind == "cost":
            return ServiceError(
                422, "eps", err.message, limit=err.limit, smallest_eps=err.smallest_eps
            )
        if err.kind == "memory":
            return ServiceError(507, err.field, err.message)
        if err.kind == "lost":
            retry = self.pool.retry_after()
            return ServiceError(503, "", err.message, headers={"Retry-After": str(retry)})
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
        if entry.mesh.faces.shape[0] > CODEC_ENCODE_TRIANGLES:
            self._enter()
            try:
                started = time.perf_counter()
                body = raise_codec_error(await self.codec.call(encode_mesh, entry.mesh, media_type))
                log.debug("encoded %s in %.3f s", media_type, time.perf_counter() - started)
            finally:
                self._leave()
        else:
            body = encode_mesh(entry.mesh, media_type)
        self.cache.add_encoding(entry, media_type, body)
        self._count_evictions()
        return body
