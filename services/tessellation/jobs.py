"""What a tessellation job is, plain data shared by the pool, the cost estimate and the
request decoder: :class:`JobSpec` in, :class:`JobOutcome` (or a :class:`JobError`) out,
and the wall-clock alarm :func:`time_limit` a worker runs a job under."""

from __future__ import annotations

import signal
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from tessellator.surface import NurbsSurface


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
    cpu_budget_s: float | None = None  # refuse (kind 'cost') what is estimated above it
    encode: str | None = None  # media type the worker also encodes the mesh as
    stats_extra: tuple[tuple[str, str], ...] = ()  # digests, added to stats before encoding


@dataclass(frozen=True)
class JobError:
    """A job that produced no mesh. ``kind``: 'budget', 'invalid', 'timeout', 'memory',
    'cost' (over the CPU budget), 'crashed' (its worker died), 'lost' (a worker died
    under it, twice) or 'failed'. ``exact``: the budget error's count is exact (the
    global grid), not a lower bound (adaptive)."""

    kind: str
    field: str
    message: str
    limit: float | None = None
    smallest_eps: float | None = None
    predicted: int | None = None
    exact: bool = False


@dataclass
class JobOutcome:
    """What a worker returns: the mesh arrays (float32 / uint32) and stats, or an error."""

    vertices: np.ndarray | None = None
    faces: np.ndarray | None = None
    normals: np.ndarray | None = None
    stats: dict[str, Any] = field(default_factory=dict)
    error: JobError | None = None
    seconds: float = 0.0
    body: bytes | None = None  # the mesh encoded as ``spec.encode``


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
