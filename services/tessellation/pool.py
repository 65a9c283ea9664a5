"""The process pool that tessellates, with a bounded admission queue.

Tessellation is CPU-bound numpy/numba work that holds the GIL for long
stretches, so it runs in worker *processes* (``spawn`` context: no forked copies
of the server's threads or numba state) and the event loop stays free to
answer ``/healthz`` and cached meshes during a long job.

* :func:`run_job` is what a worker executes: plain arrays in, plain arrays and
  a stats dict out (cheap to pickle). It never raises: failures come back as a
  :class:`JobError` (exceptions with custom constructors do not survive
  pickling).
* :class:`TessellationPool` admits at most ``workers + queue_depth`` jobs;
  beyond that :class:`QueueFull` carries a ``Retry-After`` estimate.
"""

from __future__ import annotations

import asyncio
import itertools
import logging
import math
import multiprocessing
import signal
import time
import warnings
import weakref
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from typing import Any

import numpy as np

from services.tessellation.cost import check_cost
from services.tessellation.jobs import JobError, JobOutcome, JobSpec, JobTimeout, time_limit

__all__ = [
    "JobError",
    "JobOutcome",
    "JobSpec",
    "JobTimeout",
    "QueueFull",
    "TessellationPool",
    "run_job",
    "time_limit",
]

log = logging.getLogger("mmt.tessellation")

#: Stats keys that must be finite numbers for a mesh to be served.
FINITE_STATS = ("error_bound", "eps")


def _json_safe(value: Any) -> Any:
    """Stats as plain JSON types; non-finite floats become None (JSON has no NaN)."""
    if isinstance(value, dict):
        return {str(k): _json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_json_safe(v) for v in value]
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, bool | int | float | str) or value is None:
        return value
    return str(value)


def _failed(spec: JobSpec, detail: str) -> JobOutcome:
    return JobOutcome(
        error=JobError(
            kind="failed",
            field=spec.field,
            message=f"{spec.field}: cannot be tessellated: {detail}",
        )
    )


#: What the OBJ writer's fixed 8 decimals may move a float32 vertex by (half a unit in
#: the last decimal, on each of 3 coordinates): ``sqrt(3) * 0.5e-8``.
OBJ_DECIMAL_ROUNDING = math.sqrt(3.0) * 0.5e-8


def wire_rounding(vertices: np.ndarray) -> float:
    """How far the wire moves any vertex: the float32 cast, measured exactly, plus
    :data:`OBJ_DECIMAL_ROUNDING`.

    ``vertices : (n, 3) float64``, the positions the tessellator proved its bound for.

    Theorem: moving every vertex of a mesh M by at most r moves every point of every
    triangle by at most r (a point is a convex combination of its triangle's vertices,
    and so is its displacement), so for the served mesh M' and any surface S,
    ``H(M', S) <= H(M, S) + r``: the served bound is ``error_bound + r``. The float32
    term is computed in float64 from the actual cast, whose own rounding (relative
    2**-53 of a difference of nearby numbers) is far below the OBJ term it is added to.
    """
    if vertices.size == 0:
        return OBJ_DECIMAL_ROUNDING
    v64 = np.asarray(vertices, dtype=np.float64)
    cast = v64.astype("<f4").astype(np.float64)
    return float(np.sqrt(((cast - v64) ** 2).sum(axis=1)).max()) + OBJ_DECIMAL_ROUNDING


def served_stats(stats: dict[str, Any], vertices: np.ndarray) -> dict[str, Any]:
    """``stats`` with the wire rounding added to ``error_bound`` and ``certified``
    recomputed against ``eps``; the tessellator's float64 bound stays as
    ``error_bound_float64`` and the added term as ``wire_rounding``."""
    out = dict(stats)
    bound = out.get("error_bound")
    if not isinstance(bound, int | float):
        return out
    rounding = wire_rounding(vertices)
    out["error_bound_float64"] = float(bound)
    out["wire_rounding"] = rounding
    out["error_bound"] = float(bound) + rounding
    if "certified" in out:
        out["certified"] = bool(out["certified"]) and out["error_bound"] <= float(out["eps"])
    return out


def _tessellate(spec: JobSpec, method: str) -> Any:
    from tessellator.api import tessellate

    return tessellate(
        list(spec.surfaces),
        spec.eps,
        method,
        spec.max_triangles,
        measure=spec.measure,
        two_sided=spec.two_sided,
        threads=1,  # each worker process keeps to its one core
    )


def run_job(spec: JobSpec) -> JobOutcome:
    """Tessellate ``spec`` (in a worker process). Never raises.

    When the adaptive method cannot prove every piece within its rounds, the job
    falls back to the global method (certified by construction) and says so in
    ``stats["fallback"]``. A :class:`MemoryError` comes back as kind 'memory' (the
    server's failure, not the client's).
    """
    from tessellator.api import AdaptiveNotConverged, TessellationError, TriangleBudgetError

    start = time.perf_counter()
    fallback = None
    if spec.cpu_budget_s:
        refused = check_cost(spec)
        if refused is not None:
            return JobOutcome(error=refused, seconds=time.perf_counter() - start)
    try:
        # numerically extreme (but valid) input overflows somewhere; it is caught below
        with time_limit(spec.time_limit_s), warnings.catch_warnings(), np.errstate(all="ignore"):
            warnings.simplefilter("ignore", RuntimeWarning)
            try:
                mesh = _tessellate(spec, spec.method)
            except AdaptiveNotConverged as exc:
                fallback = {"from": spec.method, "to": "global", "reason": str(exc)}
                mesh = _tessellate(spec, "global")
    except MemoryError:
        return JobOutcome(
            error=JobError(
                kind="memory",
                field=spec.field,
                message=f"{spec.field}: the server ran out of memory tessellating this "
                f"request at eps {spec.eps:g}; retry later, or ask for a larger eps",
            )
        )
    except JobTimeout:
        return JobOutcome(
            error=JobError(
                kind="timeout",
                field=spec.field,
                message=f"{spec.field}: tessellation took longer than the service's limit of "
                f"{spec.time_limit_s:g} s per job; ask for a larger eps",
                limit=spec.time_limit_s,
            )
        )
    except TriangleBudgetError as exc:
        fits = exc.smallest_eps if math.isfinite(exc.smallest_eps) else None
        return JobOutcome(
            error=JobError(
                kind="budget",
                field="eps",
                message=str(exc),
                limit=exc.budget,
                smallest_eps=fits,
                predicted=exc.predicted,
                exact="at least" not in str(exc),
            )
        )
    except TessellationError as exc:
        text = str(exc)
        name = text.split(":", 1)[0] if ":" in text else ""
        return JobOutcome(error=JobError(kind="invalid", field=name, message=text))
    except Exception as exc:  # any failure on validated input is answered, never a 500
        # seen: the tessellator's numerics giving up on valid-but-extreme geometry
        # (coordinates near 1e300, knot spans near 1e-300)
        log.warning("job failed on valid input", exc_info=True)
        return _failed(spec, f"numerically degenerate geometry ({type(exc).__name__}: {exc})")
    v, f, n = mesh.vertices, mesh.faces, mesh.normals
    if f.shape[0] == 0:
        return _failed(spec, "the surface has no area (all control points coincide?)")
    if not (np.all(np.isfinite(v)) and np.all(np.isfinite(n))):
        return _failed(spec, "the mesh has non-finite vertices or normals")
    for key in FINITE_STATS:
        value = mesh.stats.get(key)
        if not isinstance(value, int | float) or not math.isfinite(value):
            return _failed(spec, f"the tessellator could not bound the error ({key}={value})")
    stats = served_stats(mesh.stats, v)
    if fallback is not None:
        stats["fallback"] = fallback
    outcome = JobOutcome(
        vertices=np.ascontiguousarray(v, dtype="<f4"),
        faces=np.ascontiguousarray(f, dtype="<u4"),
        normals=np.ascontiguousarray(n, dtype="<f4"),
        stats=_json_safe({**stats, **dict(spec.stats_extra)}),
        seconds=time.perf_counter() - start,
    )
    del mesh, v, f, n
    if spec.encode is not None:
        try:
            outcome.body = encode_outcome(outcome, spec.encode)
        except MemoryError:
            pass  # the mesh is served; the event loop's side encodes it then
    return outcome


def mesh_model(outcome: JobOutcome) -> Any:
    """The wire model of a successful outcome (no copies: the arrays are wire dtypes)."""
    from protocol.mesh import MeshModel

    return MeshModel.from_arrays(outcome.vertices, outcome.faces, outcome.normals, outcome.stats)


def encode_outcome(outcome: JobOutcome, media_type: str) -> bytes:
    from services.tessellation.formats import encode_mesh

    return encode_mesh(mesh_model(outcome), media_type)


def trim_memory() -> bool:
    """Give freed heap memory back to the OS (glibc ``malloc_trim``); False elsewhere.

    CPython frees large blocks with ``free``, but glibc keeps the top of its heaps
    and its per-thread arenas mapped: after a burst of large requests the process
    keeps hundreds of MB it no longer uses until something trims them.
    """
    global _MALLOC_TRIM
    if _MALLOC_TRIM is None:
        try:
            import ctypes

            libc = ctypes.CDLL("libc.so.6")
            _MALLOC_TRIM = libc.malloc_trim
            _MALLOC_TRIM.argtypes = [ctypes.c_size_t]
        except (OSError, AttributeError):
            _MALLOC_TRIM = False
    if _MALLOC_TRIM is False:
        return False
    _MALLOC_TRIM(0)
    return True


_MALLOC_TRIM: Any = None

#: (pid, job id) per worker of the current executor, shared with the workers: tells
#: which job was running on a worker that died.
_SLOTS: Any = None


def init_worker(warm: bool, slots: Any = None) -> None:
    """Pool initializer. Ctrl-C reaches the whole process group; the server
    shuts its workers down itself, so they ignore SIGINT. ``slots`` is the shared
    (pid, job id) array: the worker claims a free pair. With ``warm``,
    import the tessellator and run every method once on a small sphere, with
    the error meter, so numba kernels are loaded before the first request."""
    global _SLOTS
    import os

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if slots is not None:
        with slots.get_lock():
            for i in range(0, len(slots), 2):
                if slots[i] == 0:
                    slots[i], slots[i + 1] = os.getpid(), 0
                    _SLOTS = (slots, i)
                    break
    if not warm:
        return
    from tessellator.api import METHODS, tessellate
    from tessellator.shapes import sphere

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        for method in METHODS:
            tessellate(sphere(), 0.5, method=method, measure=(method == METHODS[0]))


def run_tracked(job: Any, spec: Any, job_id: int) -> Any:
    """``job(spec)`` with ``job_id`` in this worker's slot while it runs."""
    if _SLOTS is not None:
        slots, i = _SLOTS
        slots[i + 1] = job_id
    try:
        return job(spec)
    finally:
        if _SLOTS is not None:
            slots[i + 1] = 0
        trim_memory()


def ping() -> int:
    """A no-op job; submitting ``workers`` of them makes every worker start."""
    import os

    return os.getpid()


class QueueFull(Exception):
    """Every worker is busy and the waiting room is full."""

    def __init__(self, capacity: int, retry_after: int) -> None:
        super().__init__(f"all {capacity} job slots are taken")
        self.capacity, self.retry_after = capacity, retry_after


def _crashed(spec: JobSpec) -> JobOutcome:
    return JobOutcome(
        error=JobError(
            kind="crashed",
            field=spec.field,
            message=f"{spec.field}: cannot be tessellated: the worker process died on this "
            "input (killed by the operating system, most likely out of memory); ask for a "
            "larger eps",
        )
    )


def _lost(spec: JobSpec) -> JobOutcome:
    return JobOutcome(
        error=JobError(
            kind="lost",
            field="",
            message="busy: a worker died under this job (another request killed it) twice; "
            "retry shortly",
        )
    )


#: Exit code of a worker the executor terminated itself after another one died.
_TERMINATED = -signal.SIGTERM


class TessellationPool:
    """Worker processes behind a bounded admission count.

    ``run(spec)`` awaits the result in the event loop; at most ``workers +
    queue_depth`` jobs are admitted at once (running or waiting).

    A worker that dies breaks the whole executor: every job on it or queued for it
    fails. The pool tells which job was running on the worker that died by itself
    (each worker writes its job id to a shared slot; the executor terminates the
    others, which exit with SIGTERM): that job is answered as the client's failure
    (kind 'crashed'); every other job is run once more on a new, warmed executor,
    and only a second loss becomes kind 'lost' (503 + Retry-After).
    """

    def __init__(
        self, workers: int, queue_depth: int, job: Any = run_job, warm: bool = True
    ) -> None:
        self.workers, self.queue_depth, self.job, self.warm = workers, queue_depth, job, warm
        self.capacity = workers + queue_depth
        self.admitted = 0
        self.completed = 0
        self.restarts = 0
        self.ready = False
        self._executor: ProcessPoolExecutor | None = None
        self._slots: Any = None
        self._job_ids = itertools.count(1)
        # per broken executor, its culprits (weakly keyed: an executor's id() may be a
        # later one's once it is freed, and a stale verdict would answer that one)
        self._broken: weakref.WeakKeyDictionary[ProcessPoolExecutor, asyncio.Future] = (
            weakref.WeakKeyDictionary()
        )
        self._started: dict[int, float] = {}  # job id -> start time, for Retry-After
        self._mean_seconds = 0.5  # running estimate of job time, for Retry-After

    # -- state ---------------------------------------------------------------
    @property
    def running(self) -> int:
        return min(self.admitted, self.workers)

    @property
    def waiting(self) -> int:
        return max(0, self.admitted - self.workers)

    def retry_after(self, now: float | None = None) -> int:
        """Seconds until a slot is likely free (at least 1).

        The running job that has run longest is expected to end after the mean job
        time minus what it has already run (at least 1 s); each job waiting ahead
        adds the mean job time divided by the workers.
        """
        now = time.monotonic() if now is None else now
        mean = self._mean_seconds
        elapsed = max((now - t for t in self._started.values()), default=0.0)
        first = max(1.0, mean - elapsed)
        return max(1, math.ceil(first + self.waiting * mean / self.workers))

    # -- lifecycle -----------------------------------------------------------
    def _new_executor(self) -> ProcessPoolExecutor:
        context = multiprocessing.get_context("spawn")
        self._slots = context.Array("q", 2 * self.workers)
        return ProcessPoolExecutor(
            max_workers=self.workers,
            mp_context=context,
            initializer=init_worker,
            initargs=(self.warm, self._slots),
        )

    def executor(self) -> ProcessPoolExecutor:
        """The live executor (a new one after a crash or before :meth:`start`)."""
        if self._executor is None:
            self._executor = self._new_executor()
        return self._executor

    async def start(self) -> None:
        """Start and warm every worker (awaits their initializers)."""
        executor = self.executor()
        loop = asyncio.get_running_loop()
        await asyncio.gather(*(loop.run_in_executor(executor, ping) for _ in range(self.workers)))
        self.ready = True

    def shutdown(self) -> None:
        if self._executor is not None:
            self._executor.shutdown(wait=True, cancel_futures=True)
            self._executor = None
        self.ready = False

    # -- jobs ----------------------------------------------------------------
    def admit(self) -> None:
        """Take a job slot or raise :class:`QueueFull`. Pair with :meth:`release`."""
        if self.admitted >= self.capacity:
            raise QueueFull(self.capacity, self.retry_after())
        self.admitted += 1

    def release(self) -> None:
        self.admitted -= 1
        self.completed += 1

    async def _culprits(self, executor: ProcessPoolExecutor, slots: Any) -> set[int] | None:
        """Job ids that were running on workers that died by themselves (not
        terminated by the executor); None if that cannot be told. Computed once per
        broken executor, which is then replaced by a new one, warmed in the background."""
        future = self._broken.get(executor)
        if future is None:
            future = asyncio.get_running_loop().create_future()
            self._broken[executor] = future
            if self._executor is executor:
                log.error("a tessellation worker died; restarting the pool")
                self._executor = None
                self.restarts += 1
                asyncio.ensure_future(self._warm_new())
            processes = list(getattr(executor, "_processes", {}).values())
            try:
                future.set_result(await asyncio.to_thread(_dead_jobs, processes, slots))
            except Exception:  # pragma: no cover - private executor internals changed
                future.set_result(None)
            executor.shutdown(wait=False, cancel_futures=True)
        return await asyncio.shield(future)

    async def _warm_new(self) -> None:
        try:
            executor = self.executor()
            loop = asyncio.get_running_loop()
            await asyncio.gather(
                *(loop.run_in_executor(executor, ping) for _ in range(self.workers))
            )
        except Exception:  # a new crash during warming is handled by the next job
            log.warning("warming the new pool failed", exc_info=True)

    async def run(self, spec: JobSpec) -> JobOutcome:
        """Run an admitted job. A dead worker: 'crashed' for the job it ran, one retry
        for the others, then 'lost'."""
        loop = asyncio.get_running_loop()
        for attempt in (1, 2):
            executor, slots = self.executor(), self._slots
            job_id = next(self._job_ids)
            start = time.perf_counter()
            self._started[job_id] = time.monotonic()
            try:
                outcome = await loop.run_in_executor(executor, run_tracked, self.job, spec, job_id)
            except BrokenProcessPool:
                culprits = await self._culprits(executor, slots)
                if culprits is not None and job_id in culprits:
                    return _crashed(spec)
                if attempt == 2:
                    return _crashed(spec) if culprits is None else _lost(spec)
                continue
            finally:
                self._started.pop(job_id, None)
            elapsed = time.perf_counter() - start
            self._mean_seconds = 0.8 * self._mean_seconds + 0.2 * elapsed
            return outcome
        raise AssertionError("unreachable")


def _dead_jobs(processes: list[Any], slots: Any, timeout: float = 5.0) -> set[int]:
    """Job ids in ``slots`` of the processes that exited other than by SIGTERM."""
    deadline = time.monotonic() + timeout
    for p in processes:
        p.join(max(0.0, deadline - time.monotonic()))
        # The executor's own thread reaps the same children: when its waitpid wins, this
        # thread's fails (ECHILD), join returns and exitcode reads None until that thread
        # has stored the status, a moment later. A worker killed by its job was then taken
        # for one that had not exited and the job for innocent (retried, not answered
        # 'crashed': 1 in 3-6 runs of tests/test_service.py's killed-worker test). A join
        # that timed out used the deadline up: no wait here for a live process.
        while p.exitcode is None and time.monotonic() < deadline:
            time.sleep(0.001)
    dead = {p.pid for p in processes if p.exitcode not in (None, _TERMINATED)}
    if slots is None:
        return set()
    values = list(slots[:])
    return {
        int(values[i + 1]) for i in range(0, len(values), 2) if values[i] in dead and values[i + 1]
    }
