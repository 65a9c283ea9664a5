"""The codec process: JSON/msgpack work on large inputs, away from the event loop.

``json.loads`` of a 30 MB body or the JSON encoding of a million triangles holds
the GIL for seconds; in a thread it would still stall the event loop. They run
here, in a plain worker process (no tessellator warm-up), and come back as
plain data.
"""

from __future__ import annotations

import asyncio
import multiprocessing
import signal
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from typing import Any

from services.tessellation.pool import ping, trim_memory


class CodecPool:
    """One or more plain worker processes that decode large request bodies and encode
    large responses, so that neither holds the event loop's GIL (``json.loads`` of
    30 MB holds it for seconds). A crash restarts it; the call is tried once more."""

    def __init__(self, workers: int = 1) -> None:
        self.workers = workers
        self._executor: ProcessPoolExecutor | None = None

    def executor(self) -> ProcessPoolExecutor:
        if self._executor is None:
            self._executor = ProcessPoolExecutor(
                max_workers=self.workers,
                mp_context=multiprocessing.get_context("spawn"),
                initializer=init_codec,
            )
        return self._executor

    async def start(self) -> None:
        loop = asyncio.get_running_loop()
        executor = self.executor()
        await asyncio.gather(*(loop.run_in_executor(executor, ping) for _ in range(self.workers)))

    async def call(self, fn: Any, *args: Any) -> Any:
        loop = asyncio.get_running_loop()
        for attempt in (1, 2):
            executor = self.executor()
            try:
                return await loop.run_in_executor(executor, codec_call, fn, *args)
            except BrokenProcessPool:
                if self._executor is executor:
                    self._executor = None
                    executor.shutdown(wait=False, cancel_futures=True)
                if attempt == 2:
                    raise
        raise AssertionError("unreachable")

    def shutdown(self) -> None:
        if self._executor is not None:
            self._executor.shutdown(wait=True, cancel_futures=True)
            self._executor = None


def init_codec() -> None:
    """Codec worker initializer: ignore SIGINT, import the request models once."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    import services.tessellation.formats  # noqa: F401  (imports the encoders up front)
    import services.tessellation.requests  # noqa: F401


def codec_call(fn: Any, *args: Any) -> Any:
    """``fn(*args)`` in a codec worker, memory trimmed afterwards. Exceptions with
    custom constructors do not survive pickling: a ServiceError comes back as
    ``("error", status, field, message, headers, extra)`` (see :func:`raise_codec_error`)."""
    from services.tessellation.errors import ServiceError

    try:
        return ("ok", fn(*args))
    except ServiceError as exc:
        return ("error", exc.status, exc.field, exc.message, exc.headers, exc.extra)
    except MemoryError:
        return ("error", 507, "", "the server ran out of memory decoding this request", {}, {})
    finally:
        trim_memory()
