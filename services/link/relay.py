"""The link relay: a ZeroMQ delay line between an operator and a remote site.

The operator connects to the relay exactly as to a site (``mmt operator
--remote tcp://HOST:P`` with the relay's base port): the relay binds the same
three sockets and connects to the site's.

====  ====================  ==========================  ===========================
port  operator side (bind)  site side (connect)         direction, DelayLine
====  ====================  ==========================  ===========================
P     ROUTER                one DEALER per requester    request up, reply down
P+1   PUB                   SUB, every topic            down
P+2   PULL                  PUSH                        up
====  ====================  ==========================  ===========================

Every message, both ways, gets a release time from its direction's
:class:`DelayLine` when it arrives (the relay's monotonic clock, ``origin_s``
= the relay's start, so a profile's ``steps`` and traces count from there) and
waits in one min-heap until then (ties: arrival order). Lost messages are
counted and never sent. ``up`` (operator -> site) carries requests and
commands, ``down`` (site -> operator) replies and published messages; each
direction's bandwidth queue is shared by its traffic, as on one link.

Snapshot replies find their requester: each operator identity on the ROUTER
gets a DEALER of its own towards the site (created at its first request, at
most ``max_clients``, the least recently used closed beyond that), so the
reply on that DEALER goes back to that identity with its envelope (REQ peers
get their empty delimiter back). A message with no payload frame is dropped.

One thread owns every socket (ZeroMQ sockets are not thread-safe); it polls
with a timeout up to the next release (whole milliseconds, the last
sub-millisecond slept), never spins. Size limits: the operator-side ROUTER and
PULL accept what the site's sockets accept (64 KiB, libzmq disconnects a
larger sender, as the site does); the site-side DEALER accepts snapshots
(:data:`protocol.remote.MAX_SNAPSHOT_BYTES`) and the SUB model updates
(:data:`protocol.remote.MAX_UPDATE_BYTES`). The heap holds at most
``max_queued_bytes`` (a message beyond is dropped as ``overflow``, except into
an empty heap). ``LINGER = 0`` everywhere.

Emulator error: each message's actual send time minus its release time
(``late``) is kept; its p50/p99 are in the status line (a few hundred
microseconds on an idle machine, milliseconds on a loaded one: keep emulated
delays >= 5 ms for quantitative claims, ``/work/shared/research/mmt.md`` 4).
"""

from __future__ import annotations

import heapq
import itertools
import math
import sys
import threading
import time
from collections import OrderedDict, deque
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import zmq

from protocol.codec import ProtocolError
from protocol.remote import MAX_SNAPSHOT_BYTES, MAX_UPDATE_BYTES, SiteEndpoints, parse_tcp
from services.link.defaults import DEFAULT_BIND, DEFAULT_SITE
from services.link.models import DelayLine
from services.link.profiles import LinkProfile

#: What the site's ROUTER and PULL accept (services.remote_site.server.SOCKET_MAX_BYTES).
SITE_INBOUND_MAX_BYTES = 64 * 1024
#: Streams the relay counts (``requests``/``commands`` up, ``replies``/``updates`` down).
STREAMS = ("requests", "commands", "replies", "updates")
_DRAIN = 1000  # messages taken from one socket before looking at the others


class RelayError(RuntimeError):
    """The relay could not start (one line naming the flag and the cause)."""


@dataclass(frozen=True)
class RelayConfig:
    site: str = DEFAULT_SITE  # the site's base endpoint (P, P+1, P+2)
    bind: str = DEFAULT_BIND  # operator-side base endpoint; port 0 picks free P, P+1, P+2
    seed: int = 0  # up uses seed, down seed + 1
    status_every_s: float = 5.0  # 0: no status lines
    max_queued_bytes: int = 1 << 30
    max_clients: int = 64
    pub_hwm: int = 10_000

    def __post_init__(self) -> None:
        if not (self.status_every_s == 0 or 0.1 <= self.status_every_s <= 3600):
            raise ValueError("status_every_s: must be 0 or in [0.1, 3600]")
        if not 1 <= self.max_clients <= 4096:
            raise ValueError("max_clients: must be in [1, 4096]")
        if self.max_queued_bytes < 1:
            raise ValueError("max_queued_bytes: must be >= 1")


def _bind_consecutive(sockets: list[zmq.Socket], host: str, port: int, flag: str) -> list[str]:
    """Bind ``sockets`` to ports P, P+1, ...; P = ``port`` or (0) a free base found by trying."""
    bases = [port] if port else [int(b) for b in np.random.default_rng().integers(20000, 60000, 50)]
    last: Exception | None = None
    for base in bases:
        bound: list[tuple[zmq.Socket, str]] = []
        try:
            for i, sock in enumerate(sockets):
                addr = f"tcp://{host}:{base + i}"
                sock.bind(addr)
                bound.append((sock, addr))
            return [a for _, a in bound]
        except zmq.ZMQError as exc:
            last = exc
            for sock, addr in bound:
                sock.unbind(addr)
    raise RelayError(f"{flag}: cannot listen on tcp://{host}:{port} (ports P, P+1, P+2): {last}")


class LinkRelay:
    """Relay one site to operators through ``profile`` (see module docstring)."""

    def __init__(
        self,
        profile: LinkProfile,
        config: RelayConfig | None = None,
        log: Callable[[str], None] | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.profile = profile
        self.config = config or RelayConfig()
        self.log = log or (lambda msg: print(msg, file=sys.stderr, flush=True))
        self.clock = clock
        try:
            self.site = SiteEndpoints.from_base(self.config.site, "--site")
            self._bind_host, self._bind_port = parse_tcp(self.config.bind, "--bind", True)
        except ProtocolError as exc:
            raise RelayError(str(exc)) from None
        if self._bind_port > 65533:
            raise RelayError(f"--bind: base port {self._bind_port} leaves no room for P+1, P+2")
        self.endpoints: SiteEndpoints | None = None
        self.up: DelayLine | None = None
        self.down: DelayLine | None = None
        self.counts: dict[str, dict[str, int]] = {
            s: {"received": 0, "forwarded": 0, "lost": 0, "dropped": 0, "bytes": 0} for s in STREAMS
        }
        self.queued = 0
        self.queued_bytes = 0
        self.clients_seen = 0
        self.clients_evicted = 0
        #: seconds each message left after its release time (the emulator's own error)
        self.late_s: deque[float] = deque(maxlen=20_000)
        self._heap: list[tuple[float, int, str, object, list[bytes]]] = []
        self._order = itertools.count()
        self._ctx: zmq.Context | None = None
        self._sockets: list[zmq.Socket] = []
        self._dealers: OrderedDict[bytes, tuple[zmq.Socket, bool]] = OrderedDict()
        self._dealer_of: dict[zmq.Socket, bytes] = {}
        self._poller: zmq.Poller | None = None
        self._stop = threading.Event()
        self._started = threading.Event()
        self.error: BaseException | None = None

    # -- sockets ------------------------------------------------------------------------
    def _socket(self, kind: int, max_bytes: int) -> zmq.Socket:
        sock = self._ctx.socket(kind)
        sock.setsockopt(zmq.LINGER, 0)
        sock.setsockopt(zmq.MAXMSGSIZE, max_bytes)
        self._sockets.append(sock)
        return sock

    def bind(self) -> SiteEndpoints:
        """Bind the operator side, connect the site side; :class:`RelayError` if a port is taken."""
        self._ctx = zmq.Context()
        self.front_router = self._socket(zmq.ROUTER, SITE_INBOUND_MAX_BYTES)
        self.front_router.setsockopt(zmq.ROUTER_MANDATORY, 0)
        self.front_pub = self._socket(zmq.PUB, MAX_UPDATE_BYTES)
        self.front_pub.setsockopt(zmq.SNDHWM, self.config.pub_hwm)
        self.front_pull = self._socket(zmq.PULL, SITE_INBOUND_MAX_BYTES)
        try:
            addrs = _bind_consecutive(
                [self.front_router, self.front_pub, self.front_pull],
                self._bind_host,
                self._bind_port,
                "--bind",
            )
        except RelayError:
            self.close()
            raise
        self.endpoints = SiteEndpoints(*addrs)
        self.back_sub = self._socket(zmq.SUB, MAX_UPDATE_BYTES)
        self.back_sub.setsockopt(zmq.RCVHWM, 100_000)
        self.back_sub.setsockopt(zmq.SUBSCRIBE, b"")
        self.back_push = self._socket(zmq.PUSH, SITE_INBOUND_MAX_BYTES)
        self.back_push.setsockopt(zmq.SNDHWM, 1000)
        site = self.site.connectable()
        self.back_sub.connect(site.updates)
        self.back_push.connect(site.commands)
        return self.endpoints

    def _dealer(self, identity: bytes, is_req: bool) -> zmq.Socket:
        """The site-side DEALER of one operator identity (created, or refreshed as recent)."""
        if identity in self._dealers:
            self._dealers.move_to_end(identity)
            return self._dealers[identity][0]
        if len(self._dealers) >= self.config.max_clients:
            old, (sock, _) = self._dealers.popitem(last=False)
            del self._dealer_of[sock]
            self._poller.unregister(sock)
            self._sockets.remove(sock)
            sock.close(0)
            self.clients_evicted += 1
        sock = self._socket(zmq.DEALER, MAX_SNAPSHOT_BYTES)
        sock.setsockopt(zmq.SNDHWM, 1000)
        sock.connect(self.site.connectable().snapshot)
        self._dealers[identity] = (sock, is_req)
        self._dealer_of[sock] = identity
        self.clients_seen += 1
        self._poller.register(sock, zmq.POLLIN)
        return sock

    def close(self) -> None:
        for sock in self._sockets:
            sock.close(0)
        self._sockets = []
        self._dealers.clear()
        self._dealer_of.clear()
        if self._ctx is not None:
            self._ctx.term()
            self._ctx = None

    # -- the loop -----------------------------------------------------------------------
    def stop(self) -> None:
        self._stop.set()

    def wait_started(self, timeout: float = 10.0) -> bool:
        return self._started.wait(timeout)

    def serve(self, duration: float | None = None) -> None:
        """Run until :meth:`stop` (or ``duration`` seconds); binds first if needed."""
        try:
            if self.endpoints is None:
                self.bind()
            self._loop(duration)
        except BaseException as exc:  # surfaced to the thread's owner
            self.error = exc
            raise
        finally:
            self.close()

    def _hold(self, now: float, line: DelayLine, stream: str, target: object, frames) -> None:
        size = sum(len(f) for f in frames)
        c = self.counts[stream]
        c["received"] += 1
        release = line.release_time(now, size)
        if release is None:
            c["lost"] += 1
            return
        if self.queued and self.queued_bytes + size > self.config.max_queued_bytes:
            c["dropped"] += 1  # overflow: the heap is full
            return
        heapq.heappush(self._heap, (release, next(self._order), stream, target, frames))
        self.queued += 1
        self.queued_bytes += size

    def _release(self, stream: str, target: object, frames: list[bytes]) -> bool:
        try:
            if stream == "updates":
                self.front_pub.send_multipart(frames, zmq.NOBLOCK)
            elif stream == "commands":
                self.back_push.send_multipart(frames, zmq.NOBLOCK)
            elif stream == "requests":
                identity, is_req = target
                entry = self._dealers.get(identity)
                if entry is None:  # evicted while the request was on its way
                    return False
                entry[0].send_multipart(frames, zmq.NOBLOCK)
            else:  # replies
                identity, is_req = target
                envelope = [identity, b""] if is_req else [identity]
                self.front_router.send_multipart([*envelope, *frames], zmq.NOBLOCK)
        except zmq.ZMQError:  # no peer (yet), or its queue is full: the link drops it
            return False
        return True

    def _release_due(self) -> None:
        while self._heap and self._heap[0][0] <= self.clock():
            release, _, stream, target, frames = heapq.heappop(self._heap)
            size = sum(len(f) for f in frames)
            self.queued -= 1
            self.queued_bytes -= size
            c = self.counts[stream]
            if self._release(stream, target, frames):
                c["forwarded"] += 1
                c["bytes"] += size
                self.late_s.append(self.clock() - release)
            else:
                c["dropped"] += 1

    def _receive(self, sock: zmq.Socket) -> None:
        for _ in range(_DRAIN):
            try:
                frames = sock.recv_multipart(zmq.NOBLOCK)
            except zmq.Again:
                return
            now = self.clock()
            if sock is self.front_router:
                identity, rest = frames[0], frames[1:]
                is_req = len(rest) >= 2 and rest[0] == b""
                payload = rest[1:] if is_req else rest
                if not payload:
                    self.counts["requests"]["dropped"] += 1
                    continue
                self._dealer(identity, is_req)
                self._hold(now, self.up, "requests", (identity, is_req), payload)
            elif sock is self.front_pull:
                self._hold(now, self.up, "commands", None, frames)
            elif sock is self.back_sub:
                self._hold(now, self.down, "updates", None, frames)
            else:
                identity = self._dealer_of.get(sock)
                if identity is None:
                    continue
                is_req = self._dealers[identity][1]
                self._hold(now, self.down, "replies", (identity, is_req), frames)

    def _loop(self, duration: float | None) -> None:
        cfg = self.config
        start = self.clock()
        self.up = DelayLine(self.profile.up, cfg.seed, origin_s=start)
        self.down = DelayLine(self.profile.down, cfg.seed + 1, origin_s=start)
        self._poller = zmq.Poller()
        for sock in (self.front_router, self.front_pull, self.back_sub):
            self._poller.register(sock, zmq.POLLIN)
        next_status = start + cfg.status_every_s if cfg.status_every_s > 0 else math.inf
        end = start + duration if duration is not None else math.inf
        self._started.set()
        e = self.endpoints
        self.log(
            f"link {self.profile.name} ({self.profile.summary()}): operator side ROUTER "
            f"{e.snapshot}, PUB {e.updates}, PULL {e.commands} -> site {self.site.snapshot}"
        )
        while not self._stop.is_set():
            now = self.clock()
            if now >= end:
                break
            if now >= next_status:
                self.log(self.status_line())
                next_status += cfg.status_every_s
            self._release_due()
            wake = min(self._heap[0][0] if self._heap else math.inf, next_status, end)
            wait = min(wake - self.clock(), 0.1)  # 0.1 s: notice stop() promptly
            timeout_ms = max(0, math.floor(wait * 1000))
            if 0 < wait < 0.001 and not self._heap_ready():
                time.sleep(wait)  # the last sub-millisecond: poll only takes whole ms
                continue
            for sock, _ in self._poller.poll(timeout_ms):
                self._receive(sock)

    def _heap_ready(self) -> bool:
        return bool(self._heap) and self._heap[0][0] <= self.clock()

    # -- reporting ----------------------------------------------------------------------
    def metrics(self) -> dict[str, float]:
        out: dict[str, float] = {}
        for stream, c in self.counts.items():
            for k, v in c.items():
                out[f"{stream}_{k}"] = float(v)
        out["queued"] = float(self.queued)
        out["queued_bytes"] = float(self.queued_bytes)
        out["clients"] = float(len(self._dealers))
        out["clients_seen"] = float(self.clients_seen)
        out["clients_evicted"] = float(self.clients_evicted)
        if self.late_s:
            late = np.asarray(self.late_s) * 1e3
            out["late_ms_p50"] = float(np.percentile(late, 50))
            out["late_ms_p99"] = float(np.percentile(late, 99))
        return out

    def status_line(self) -> str:
        m = self.metrics()

        def direction(a: str, b: str) -> str:
            got = int(m[f"{a}_received"] + m[f"{b}_received"])
            fwd = int(m[f"{a}_forwarded"] + m[f"{b}_forwarded"])
            lost = int(m[f"{a}_lost"] + m[f"{b}_lost"])
            dropped = int(m[f"{a}_dropped"] + m[f"{b}_dropped"])
            kib = (m[f"{a}_bytes"] + m[f"{b}_bytes"]) / 1024
            return f"{got} in, {fwd} forwarded ({kib:.0f} KiB), {lost} lost, {dropped} dropped"

        return (
            f"link {self.profile.name}: up {direction('requests', 'commands')}; down "
            f"{direction('replies', 'updates')}; queued {int(m['queued'])} "
            f"({m['queued_bytes'] / 1024:.0f} KiB), {int(m['clients_seen'])} requesters; late "
            f"p50/p99 {m.get('late_ms_p50', 0):.2f}/{m.get('late_ms_p99', 0):.2f} ms"
        )


def serve_in_thread(relay: LinkRelay) -> threading.Thread:
    """Start ``relay.serve()`` in a daemon thread (tests, demos) and wait until it runs."""
    if relay.endpoints is None:
        relay.bind()
    thread = threading.Thread(target=relay.serve, name="mmt-link", daemon=True)
    thread.start()
    if not relay.wait_started(10.0):
        raise RelayError("the link relay did not start")
    return thread


__all__ = [
    "DEFAULT_BIND",
    "DEFAULT_SITE",
    "SITE_INBOUND_MAX_BYTES",
    "STREAMS",
    "LinkRelay",
    "RelayConfig",
    "RelayError",
    "serve_in_thread",
]
