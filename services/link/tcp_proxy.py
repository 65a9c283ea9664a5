"""A delaying TCP proxy for the HTTP tessellation service (asyncio, one thread).

Every chunk read from one side is written to the other at its release time
from the profile's :class:`DelayLine` (``up`` for client -> upstream, ``down``
for upstream -> client; one line per direction shared by all connections, as
one link). TCP is a byte stream, so within a connection chunks always keep
their order (a chunk never leaves before the previous one), whatever
``reorder`` says; a chunk the line loses is treated as a TCP retransmission:
it is offered again :data:`RTO_S` (TCP's minimum retransmission timeout) or
one nominal RTT later, whichever is longer, at most :data:`MAX_RETRIES` times
before the connection is reset. Bandwidth, delay steps and traces apply as on
the ZeroMQ relay.

Limits: at most ``max_connections`` at once (more are closed at accept),
chunks of at most 64 KiB, at most :data:`QUEUE_CHUNKS` chunks waiting per
connection and direction (then reading pauses: TCP back-pressure).
"""

from __future__ import annotations

import asyncio
import contextlib
import threading
import urllib.parse

from services.link.defaults import DEFAULT_HTTP_BIND
from services.link.models import DelayLine
from services.link.profiles import LinkProfile

CHUNK_BYTES = 64 * 1024
QUEUE_CHUNKS = 256
RTO_S = 0.2
MAX_RETRIES = 10


class TcpProxyError(RuntimeError):
    """The proxy could not start (one line naming the flag and the cause)."""


def parse_host_port(text: str, flag: str) -> tuple[str, int]:
    """``HOST:PORT`` -> (HOST, PORT); :class:`TcpProxyError` naming ``flag`` if malformed."""
    host, sep, port = (text or "").rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise TcpProxyError(f"{flag}: {text!r} must look like HOST:PORT with PORT in [0, 65535]")
    return host.strip("[]"), int(port)


def parse_upstream(url: str) -> tuple[str, int]:
    """``http://HOST:PORT`` -> (HOST, PORT) (``--http-upstream``)."""
    parts = urllib.parse.urlsplit(url or "")
    if parts.scheme != "http" or not parts.hostname:
        raise TcpProxyError(f"--http-upstream: {url!r} must look like http://HOST:PORT")
    try:
        port = parts.port or 80
    except ValueError:
        raise TcpProxyError(f"--http-upstream: bad port in {url!r}") from None
    return parts.hostname, port


class TcpProxy:
    """Listen on ``bind``, forward to ``upstream`` through ``profile`` (see module docstring)."""

    def __init__(
        self,
        profile: LinkProfile,
        upstream: str,
        bind: str | None = None,
        seed: int = 0,
        max_connections: int = 256,
    ) -> None:
        self.profile = profile
        self.upstream = parse_upstream(upstream)
        self.bind_host, self.bind_port = parse_host_port(bind or DEFAULT_HTTP_BIND, "--http-bind")
        self.seed = seed
        self.max_connections = max_connections
        self.counters = {"connections": 0, "refused": 0, "chunks": 0, "bytes": 0, "retransmits": 0}
        self.port: int | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._server: asyncio.base_events.Server | None = None
        self._thread: threading.Thread | None = None
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self._open = 0

    @property
    def url(self) -> str:
        host = f"[{self.bind_host}]" if ":" in self.bind_host else self.bind_host
        return f"http://{host}:{self.port}"

    # -- life cycle -----------------------------------------------------------------------
    def start(self) -> TcpProxy:
        """Listen (in a thread of its own); :class:`TcpProxyError` if the port is taken."""
        self._thread = threading.Thread(target=self._run, name="mmt-link-http", daemon=True)
        self._thread.start()
        self._ready.wait(10)
        if self._error is not None:
            raise TcpProxyError(
                f"--http-bind: cannot listen on {self.bind_host}:{self.bind_port}: {self._error}"
            )
        return self

    def stop(self) -> None:
        if self._loop is not None and self._loop.is_running():
            self._loop.call_soon_threadsafe(self._loop.stop)
        if self._thread is not None:
            self._thread.join(5)

    def _run(self) -> None:
        loop = asyncio.new_event_loop()
        self._loop = loop
        try:
            self._server = loop.run_until_complete(
                asyncio.start_server(self._handle, self.bind_host, self.bind_port)
            )
        except OSError as exc:
            self._error = exc
            self._ready.set()
            loop.close()
            return
        self.port = self._server.sockets[0].getsockname()[1]
        clock = loop.time
        origin = clock()
        self._up = DelayLine(self.profile.up, self.seed, origin_s=origin)
        self._down = DelayLine(self.profile.down, self.seed + 1, origin_s=origin)
        self._ready.set()
        try:
            loop.run_forever()
        finally:
            self._server.close()
            # the open connections' handlers run to their end (they close their writers)
            # inside the loop: left to the garbage collector they close them on a closed loop
            tasks = asyncio.all_tasks(loop)
            for task in tasks:
                task.cancel()
            with contextlib.suppress(Exception):
                loop.run_until_complete(asyncio.gather(*tasks, return_exceptions=True))
                loop.run_until_complete(asyncio.sleep(0))  # the transports' close callbacks
            loop.close()

    # -- one connection ---------------------------------------------------------------------
    async def _handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        if self._open >= self.max_connections:
            self.counters["refused"] += 1
            writer.close()
            return
        self._open += 1
        self.counters["connections"] += 1
        try:
            up_reader, up_writer = await asyncio.open_connection(*self.upstream)
        except OSError:
            self._open -= 1
            writer.close()
            return
        try:
            await asyncio.gather(
                self._pump(reader, up_writer, self._up),
                self._pump(up_reader, writer, self._down),
            )
        finally:
            self._open -= 1
            for w in (writer, up_writer):
                w.close()

    def _release(self, line: DelayLine, now: float, size: int) -> float | None:
        rtt_s = self.profile.rtt_ms / 1000.0
        t = now
        for attempt in range(MAX_RETRIES + 1):
            release = line.release_time(t, size)
            if release is not None:
                return release
            if attempt < MAX_RETRIES:
                self.counters["retransmits"] += 1
                t += max(RTO_S, rtt_s)
        return None

    async def _pump(
        self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter, line: DelayLine
    ) -> None:
        loop = asyncio.get_running_loop()
        queue: asyncio.Queue[tuple[float, bytes] | None] = asyncio.Queue(QUEUE_CHUNKS)

        async def read() -> None:
            last = 0.0
            try:
                while chunk := await reader.read(CHUNK_BYTES):
                    release = self._release(line, loop.time(), len(chunk))
                    if release is None:  # given up after MAX_RETRIES: reset
                        break
                    last = max(last, release)  # a byte stream keeps its order
                    await queue.put((last, chunk))
            except OSError:
                pass
            finally:
                await queue.put(None)

        async def write() -> None:
            try:
                while (item := await queue.get()) is not None:
                    release, chunk = item
                    delay = release - loop.time()
                    if delay > 0:
                        await asyncio.sleep(delay)
                    writer.write(chunk)
                    await writer.drain()
                    self.counters["chunks"] += 1
                    self.counters["bytes"] += len(chunk)
                if writer.can_write_eof():
                    writer.write_eof()
            except OSError:
                pass

        await asyncio.gather(read(), write())


def start_proxy(
    profile: LinkProfile, upstream: str, bind: str = "127.0.0.1:0", seed: int = 0
) -> TcpProxy:
    """A started :class:`TcpProxy` (tests, demos); ``proxy.url`` is where it listens."""
    return TcpProxy(profile, upstream, bind, seed).start()


__all__ = ["TcpProxy", "TcpProxyError", "parse_host_port", "parse_upstream", "start_proxy"]
