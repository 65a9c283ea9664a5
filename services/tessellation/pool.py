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
import logging
import math
import multiprocessing
import signal
import time
import warnings
from collections.abc import Iterator
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from tessellator.surface import NurbsSurface

log = logging.getLogger("mmt.tessellation")

#: Stats keys that must be finite numbers for a mesh to be served.
FINITE_STATS = ("error_bound", "eps")


@dataclass(frozen=True)
class JobSpec:
    """One tessellation job. ``field`` names the geometry in error messages."""

    surfaces: tuple[NurbsSurface, ...]  # validated plain arrays: cheap to pickle
    eps: float
    method: str
    max_triangles: int
    measure: bool
    field: str = "surface"
    time_limit_s: float | None = None
    two_sided: bool = False  # vertices off the surface (tessellator.two_sided)


@dataclass(frozen=True)
class JobError:
    """A job that produced no mesh. ``kind``: 'budget', 'invalid', 'timeout' or 'failed'."""

    kind: str
    field: str
    message: str
    limit: float | None = None
    smallest_eps: float | None = None
    predicted: int | None = None


@dataclass
class JobOutcome:
    """What a worker returns: the mesh arrays (float32 / uint32) and stats, or an error."""

    vertices: np.ndarray | None = None
    faces: np.ndarray | None = None
    normals: np.ndarray | None = None
    stats: dict[str, Any] = field(default_factory=dict)
    error: JobError | None = None
    seconds: float = 0.0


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


class JobTimeout(BaseException):
    """Raised inside a worker when a job passes its time limit (a BaseException, so
    no ``except Exception`` in the tessellator swallows it)."""


@contextmanager
def time_limit(seconds: float | None) -> Iterator[None]:
    """Raise :class:`JobTimeout` in this (main) thread after ``seconds`` of wall time.

    Uses ``SIGALRM``: checked between Python bytecodes, so a single long numpy or
    numba call finishes first. Without ``setitimer`` (Windows) there is no limit.
    """
    if not seconds or not hasattr(signal, "setitimer"):
        yield
        return

    def expire(signum: int, frame: Any) -> None:
        raise JobTimeout

    previous = signal.signal(signal.SIGALRM, expire)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


def run_job(spec: JobSpec) -> JobOutcome:
    """Tessellate ``spec`` (in a worker process). Never raises."""
    from tessellator.api import TessellationError, TriangleBudgetError, tessellate

    start = time.perf_counter()
    surfaces = list(spec.surfaces)
    try:
        # numerically extreme (but valid) input overflows somewhere; it is caught below
        with time_limit(spec.time_limit_s), warnings.catch_warnings(), np.errstate(all="ignore"):
            warnings.simplefilter("ignore", RuntimeWarning)
            mesh = tessellate(
                surfaces,
                spec.eps,
                spec.method,
                spec.max_triangles,
                measure=spec.measure,
                two_sided=spec.two_sided,
                threads=1,  # each worker process keeps to its one core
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
    return JobOutcome(
        vertices=np.ascontiguousarray(v, dtype="<f4"),
        faces=np.ascontiguousarray(f, dtype="<u4"),
        normals=np.ascontiguousarray(n, dtype="<f4"),
        stats=_json_safe(mesh.stats),
        seconds=time.perf_counter() - start,
    )


def init_worker(warm: bool) -> None:
    """Pool initializer. Ctrl-C reaches the whole process group; the server
    shuts its workers down itself, so they ignore SIGINT. With ``warm``,
    import the tessellator and run every method once on a small sphere, with
    the error meter, so numba kernels are loaded before the first request."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if not warm:
        return
    from tessellator.api import METHODS, tessellate
    from tessellator.shapes import sphere

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        for method in METHODS:
            tessellate(sphere(), 0.5, method=method, measure=(method == METHODS[0]))


def ping() -> int:
    """A no-op job; submitting ``workers`` of them makes every worker start."""
    import os

    return os.getpid()


class QueueFull(Exception):
    """Every worker is busy and the waiting room is full."""

    def __init__(self, capacity: int, retry_after: int) -> None:
        super().__init__(f"all {capacity} job slots are taken")
        self.capacity, self.retry_after = capacity, retry_after


class TessellationPool:
    """Worker processes behind a bounded admission count.

    ``run(spec)`` awaits the result in the event loop; at most ``workers +
    queue_depth`` jobs are admitted at once (running or waiting).
    """

    def __init__(
        self, workers: int, queue_depth: int, job: Any = run_job, warm: bool = True
    ) -> None:
        self.workers, self.queue_depth, self.job, self.warm = workers, queue_depth, job, warm
        self.capacity = workers + queue_depth
        self.admitted = 0
        self.completed = 0
        self.ready = False
        self._executor: ProcessPoolExecutor | None = None
        self._mean_seconds = 0.5  # running estimate of job time, for Retry-After

    # -- state ---------------------------------------------------------------
    @property
    def running(self) -> int:
        return min(self.admitted, self.workers)

    @property
    def waiting(self) -> int:
        return max(0, self.admitted - self.workers)

    def retry_after(self) -> int:
        """Seconds until a slot is likely free (at least 1)."""
        rounds = (self.waiting + 1) / self.workers
        return max(1, math.ceil(self._mean_seconds * rounds))

    # -- lifecycle -----------------------------------------------------------
    def _new_executor(self) -> ProcessPoolExecutor:
        return ProcessPoolExecutor(
            max_workers=self.workers,
            mp_context=multiprocessing.get_context("spawn"),
            initializer=init_worker,
            initargs=(self.warm,),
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

    async def run(self, spec: JobSpec) -> JobOutcome:
        """Run an admitted job; a crashed worker comes back as a failed outcome."""
        loop = asyncio.get_running_loop()
        start = time.perf_counter()
        try:
            outcome = await loop.run_in_executor(self.executor(), self.job, spec)
        except BrokenProcessPool:
            log.error("a tessellation worker died; restarting the pool")
            broken, self._executor = self._executor, None
            if broken is not None:
                broken.shutdown(wait=False, cancel_futures=True)
            return _failed(spec, "the worker process died on this input")
        elapsed = time.perf_counter() - start
        self._mean_seconds = 0.8 * self._mean_seconds + 0.2 * elapsed
        return outcome
