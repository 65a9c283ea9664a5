"""The remote site over ZeroMQ: a thin real-time wrapper around :class:`RemoteSite`.

One thread owns every socket and the simulation core (ZeroMQ sockets are not
thread-safe, and one owner keeps the core deterministic in its inputs):

* it steps the core in real time - as many ``tick_s`` ticks as the monotonic
  clock says are due, at most ``max_catch_up_s`` at once (a longer stall is
  counted as an overrun and skipped, never replayed as a burst);
* it publishes every model update on P+1 (topic ``model``) the moment the
  core queues it (:attr:`RemoteSite.on_update`, within the tick that decided
  it, ``sent`` stamped then), not after the rest of a catch-up step;
  ``robot_state`` at ``robot_rate_hz`` (``robot``) and a ``heartbeat`` every
  ``heartbeat_s`` carrying the latest model seq (so a subscriber that missed
  the last update notices); with ``truth_rate_hz`` > 0 (opt-in) also the
  simulation's truth (``truth``, :mod:`services.remote_site.truth`);
* between ticks it polls P (ROUTER: ``snapshot_request`` / ``metrics_request``)
  and drains P+2 (PULL: ``operator_command``; the newest valid one wins,
  older ones from the same sender are dropped as stale).

Every socket has ``LINGER = 0`` and a ``MAXMSGSIZE`` (libzmq disconnects a
peer that sends more); each message is size-checked again before decoding,
and anything that fails to decode is dropped and counted by kind
(:class:`protocol.remote.DropCounter`) - in the heartbeat, the metrics reply
and the periodic status line. Wall-clock time appears only here: ``sent`` is
``time.time()`` and the pacing clock is ``time.monotonic``.
"""

from __future__ import annotations

import gc
import math
import secrets
import sys
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import zmq

from protocol.codec import ProtocolError
from protocol.keys import CurveKeys, apply_curve, server_keys
from protocol.remote import (
    LIMITS,
    MAX_COMMAND_BYTES,
    MAX_REQUEST_BYTES,
    TOPIC_HEARTBEAT,
    TOPIC_MODEL,
    TOPIC_ROBOT,
    TOPIC_TRUTH,
    DropCounter,
    Heartbeat,
    Metrics,
    MetricsRequest,
    OperatorCommand,
    RemoteMessageError,
    SiteEndpoints,
    Snapshot,
    SnapshotRequest,
    decode_message,
    encode_message,
    encode_robot_state,
    parse_tcp,
)
from services.remote_site.site import ModelUpdate, RemoteSite
from services.remote_site.truth import truth_message

#: libzmq drops (and disconnects) peers sending more than this on the inbound sockets;
#: messages between the protocol limit and this are received, counted and dropped.
SOCKET_MAX_BYTES = 64 * 1024


class ServerError(RuntimeError):
    """The server could not start (the message is one line naming the cause)."""


@dataclass(frozen=True)
class ServerConfig:
    bind: str = "tcp://127.0.0.1:5560"  # base endpoint; port 0 picks a free P, P+1, P+2
    robot_rate_hz: float = 200.0
    heartbeat_s: float = 1.0
    status_every_s: float = 5.0  # 0: no status lines
    max_catch_up_s: float = 0.05
    keys: Path | None = None  # CURVE key directory (protocol.keys)
    instance: str | None = None  # sender suffix; default: 8 random hex digits
    pub_hwm: int = 1000
    truth_rate_hz: float = 0.0  # > 0: publish the simulation's truth (topic truth), opt-in

    def __post_init__(self) -> None:
        if not (math.isfinite(self.robot_rate_hz) and 1 <= self.robot_rate_hz <= 1000):
            raise ValueError(f"robot_rate_hz: must be in [1, 1000], got {self.robot_rate_hz!r}")
        if not (0 < self.heartbeat_s <= 60):
            raise ValueError("heartbeat_s: must be in (0, 60]")
        if not (math.isfinite(self.truth_rate_hz) and 0 <= self.truth_rate_hz <= 100):
            raise ValueError(f"truth_rate_hz: must be in [0, 100], got {self.truth_rate_hz!r}")


class SiteServer:
    """Serve ``site`` on three sockets (see module docstring)."""

    def __init__(
        self,
        site: RemoteSite,
        config: ServerConfig | None = None,
        log: Callable[[str], None] | None = None,
    ) -> None:
        self.site = site
        self.config = config or ServerConfig()
        self.log = log or (lambda msg: print(msg, file=sys.stderr, flush=True))
        instance = self.config.instance or secrets.token_hex(4)
        self.sender = f"{site.name}/{instance}"[:128]
        self.dropped = DropCounter()
        self.counts = {
            "snapshots": 0,
            "metrics_requests": 0,
            "commands": 0,
            "stale_commands": 0,
            "model_messages": 0,
            "robot_messages": 0,
            "heartbeats": 0,
            "truth_messages": 0,
            "overruns": 0,
        }
        self.step_us: deque[float] = deque(maxlen=5000)
        self.endpoints: SiteEndpoints | None = None
        self._ctx: zmq.Context | None = None
        self._auth = None
        self._sockets: list[zmq.Socket] = []
        self._robot_seq = 0
        self._heartbeat_seq = 0
        self._truth_seq = 0
        self._last_command: dict[str, int] = {}
        self._stop = threading.Event()
        self._started = threading.Event()
        self.error: BaseException | None = None

    # -- sockets ---------------------------------------------------------------------------
    def _socket(self, kind: int, max_bytes: int, keys: CurveKeys | None) -> zmq.Socket:
        sock = self._ctx.socket(kind)
        sock.setsockopt(zmq.LINGER, 0)
        sock.setsockopt(zmq.MAXMSGSIZE, max_bytes)
        apply_curve(sock, keys, server=True)
        self._sockets.append(sock)
        return sock

    def bind(self) -> SiteEndpoints:
        """Create and bind the three sockets; :class:`ServerError` if a port is taken."""
        host, port = parse_tcp(self.config.bind, "--bind", allow_zero=True)
        keys = server_keys(self.config.keys) if self.config.keys is not None else None
        self._ctx = zmq.Context()
        if keys is not None:
            from zmq.auth.thread import ThreadAuthenticator

            self._auth = ThreadAuthenticator(self._ctx)
            self._auth.start()
            self._auth.configure_curve(domain="*", location=str(keys.authorized_dir))
        self.router = self._socket(zmq.ROUTER, SOCKET_MAX_BYTES, keys)
        self.pub = self._socket(zmq.PUB, SOCKET_MAX_BYTES, keys)
        self.pub.setsockopt(zmq.SNDHWM, self.config.pub_hwm)
        self.pull = self._socket(zmq.PULL, SOCKET_MAX_BYTES, keys)
        self.pull.setsockopt(zmq.RCVHWM, 100)
        self.router.setsockopt(zmq.ROUTER_MANDATORY, 0)
        bases = [port] if port else list(np.random.default_rng().integers(20000, 60000, 50))
        last_error = None
        for base in bases:
            bound = []
            try:
                for i, sock in enumerate((self.router, self.pub, self.pull)):
                    addr = f"tcp://{host}:{int(base) + i}"
                    sock.bind(addr)
                    bound.append((sock, addr))
                self.endpoints = SiteEndpoints(*(a for _, a in bound))
                return self.endpoints
            except zmq.ZMQError as exc:
                last_error = exc
                for sock, addr in bound:
                    sock.unbind(addr)
        self.close()
        raise ServerError(
            f"--bind: cannot listen on {self.config.bind} (ports P, P+1, P+2): {last_error}"
        )

    def close(self) -> None:
        for sock in self._sockets:
            sock.close(0)
        self._sockets = []
        if self._auth is not None:
            self._auth.stop()
            self._auth = None
        if self._ctx is not None:
            self._ctx.term()
            self._ctx = None

    # -- the loop ------------------------------------------------------------------------------
    def stop(self) -> None:
        self._stop.set()

    def wait_started(self, timeout: float = 30.0) -> bool:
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
            if self.site.on_update == self._publish_update:
                self.site.on_update = None  # the socket closes: nothing more to publish on
            self.close()

    def _loop(self, duration: float | None) -> None:
        cfg = self.config
        site = self.site
        tick = site.config.tick_s
        poller = zmq.Poller()
        poller.register(self.router, zmq.POLLIN)
        poller.register(self.pull, zmq.POLLIN)
        start = time.monotonic()
        origin = start - site.time_s  # wall time at which the site's clock read 0
        robot_every = 1.0 / cfg.robot_rate_hz
        next_robot = start
        next_heartbeat = start
        next_truth = start if cfg.truth_rate_hz > 0 else math.inf
        next_status = start + cfg.status_every_s if cfg.status_every_s > 0 else math.inf
        # the site's model and meshes live as long as the process: out of the cyclic
        # collector's way, so a full collection does not stall the 1 kHz loop
        gc.collect()
        gc.freeze()
        site.on_update = self._publish_update
        self._started.set()
        self.log(
            f"remote site {self.sender}: ROUTER {self.endpoints.snapshot}, PUB "
            f"{self.endpoints.updates}, PULL {self.endpoints.commands}"
            f"{' (CURVE)' if cfg.keys is not None else ''}"
        )
        while not self._stop.is_set():
            now = time.monotonic()
            if duration is not None and now - start >= duration:
                break
            behind = (now - origin) - site.time_s
            if behind >= tick:
                if behind > cfg.max_catch_up_s:
                    self.counts["overruns"] += 1
                    origin += behind - tick  # skip the stall instead of replaying it
                    behind = tick
                t0 = time.perf_counter()
                site.step(behind)  # its updates went out as they were queued
                self.step_us.append((time.perf_counter() - t0) * 1e6)
            if now >= next_robot:
                self._publish_robot()
                next_robot += robot_every
                if next_robot < now:
                    next_robot = now + robot_every
            if now >= next_heartbeat:
                self._publish_heartbeat()
                next_heartbeat += cfg.heartbeat_s
            if now >= next_truth:
                self._publish_truth()
                next_truth = max(next_truth + 1.0 / cfg.truth_rate_hz, now)
            if now >= next_status:
                self.log(self.status_line())
                next_status += cfg.status_every_s
            wait = origin + site.time_s + tick - time.monotonic()
            wait = min(wait, next_robot - time.monotonic())
            # whole milliseconds, rounded up: sleeping a little long only means the next
            # step covers two ticks, sleeping short would spin a core
            timeout = max(0, math.ceil(wait * 1000))
            for sock, _ in poller.poll(timeout):
                if sock is self.router:
                    self._serve_requests()
                else:
                    self._drain_commands()

    # -- outputs ----------------------------------------------------------------------------
    def _publish_update(self, update: ModelUpdate) -> None:
        self._publish(TOPIC_MODEL, encode_message(update.to_message(self.sender, time.time())))
        self.counts["model_messages"] += 1

    def _publish(self, topic: bytes, payload: bytes) -> None:
        try:
            self.pub.send_multipart([topic, payload], flags=zmq.NOBLOCK)
        except zmq.Again:  # a PUB never blocks; kept for safety
            pass

    def _publish_robot(self) -> None:
        s = self.site.robot_state()
        self._robot_seq += 1
        self._publish(
            TOPIC_ROBOT,
            encode_robot_state(
                self.sender,
                self._robot_seq,
                time.time(),
                s["time_s"],
                s["position"],
                s["velocity"],
                s["force"],
                s["contact_object"],
                s["commanded"],
            ),
        )
        self.counts["robot_messages"] += 1

    def _publish_heartbeat(self) -> None:
        self._heartbeat_seq += 1
        hb = Heartbeat(
            sender=self.sender,
            seq=self._heartbeat_seq,
            sent=time.time(),
            model_seq=self.site.model_seq,
            time_s=self.site.time_s,
            objects=len(self.site.snapshot()[1]),
            dropped=self.dropped.as_dict(),
        )
        self._publish(TOPIC_HEARTBEAT, encode_message(hb))
        self.counts["heartbeats"] += 1

    def _publish_truth(self) -> None:
        self._truth_seq += 1
        msg = truth_message(self.site, self.sender, self._truth_seq, time.time())
        self._publish(TOPIC_TRUTH, encode_message(msg))
        self.counts["truth_messages"] += 1

    # -- inputs -------------------------------------------------------------------------------
    def _serve_requests(self) -> None:
        for _ in range(100):
            try:
                frames = self.router.recv_multipart(zmq.NOBLOCK, copy=True)
            except zmq.Again:
                return
            # REQ peers send [id, b"", payload]; DEALER peers [id, payload]
            if len(frames) == 3 and frames[1] == b"":
                envelope, payload = frames[:2], frames[2]
            elif len(frames) == 2:
                envelope, payload = frames[:1], frames[1]
            else:
                self.dropped.drop("request: expected one message frame", "malformed")
                continue
            try:
                request = decode_message(
                    payload, MAX_REQUEST_BYTES, ("snapshot_request", "metrics_request")
                )
            except RemoteMessageError as exc:
                self.dropped.drop(exc)
                continue
            if isinstance(request, SnapshotRequest):
                reply = self.snapshot_message(request.seq, request.arrays)
                self.counts["snapshots"] += 1
            else:
                assert isinstance(request, MetricsRequest)
                reply = encode_message(
                    Metrics(
                        sender=self.sender,
                        seq=self.site.model_seq,
                        sent=time.time(),
                        request_seq=request.seq,
                        counters=self.metrics(),
                    )
                )
                self.counts["metrics_requests"] += 1
            try:
                self.router.send_multipart([*envelope, reply], flags=zmq.NOBLOCK)
            except zmq.ZMQError:  # the peer went away; nothing to answer
                pass

    def snapshot_message(self, request_seq: int | None = None, arrays: str = "packed") -> bytes:
        seq, objects = self.site.snapshot()
        snap = Snapshot(
            sender=self.sender,
            seq=seq,
            sent=time.time(),
            request_seq=request_seq,
            time_s=self.site.time_s,
            workspace=self.site.workspace,
            tool_radius_m=self.site.config.robot.radius_m,
            objects=objects,
        )
        data = encode_message(snap, arrays)
        if len(data) > LIMITS["snapshot"]:  # cannot happen below 4096 objects of 256 patches
            raise ProtocolError(f"snapshot: {len(data)} bytes exceed {LIMITS['snapshot']}")
        return data

    def _drain_commands(self) -> None:
        latest: OperatorCommand | None = None
        for _ in range(1000):
            try:
                payload = self.pull.recv(zmq.NOBLOCK, copy=True)
            except zmq.Again:
                break
            try:
                cmd = decode_message(payload, MAX_COMMAND_BYTES, ("operator_command",))
            except RemoteMessageError as exc:
                self.dropped.drop(exc)
                continue
            last = self._last_command.get(cmd.sender)
            if last is not None and cmd.seq <= last:
                self.counts["stale_commands"] += 1
                continue
            self._last_command[cmd.sender] = cmd.seq
            latest = cmd
            self.counts["commands"] += 1
        if latest is not None:
            self.site.command(latest.position, latest.velocity)

    # -- metrics ---------------------------------------------------------------------------------
    def metrics(self) -> dict[str, float]:
        out: dict[str, float] = {f"dropped_{k}": float(v) for k, v in self.dropped.counts.items()}
        out.update({k: float(v) for k, v in self.counts.items()})
        out.update({f"site_{k}": float(v) for k, v in self.site.counters.items()})
        out["model_seq"] = float(self.site.model_seq)
        out["time_s"] = float(self.site.time_s)
        if self.step_us:
            steps = np.asarray(self.step_us)
            out["step_us_p50"] = float(np.percentile(steps, 50))
            out["step_us_p99"] = float(np.percentile(steps, 99))
        return out

    def status_line(self) -> str:
        m = self.metrics()
        dropped = ", ".join(f"{k} {v}" for k, v in self.dropped.counts.items() if v)
        return (
            f"site t={m['time_s']:.1f}s model seq {int(m['model_seq'])}, "
            f"{int(m['robot_messages'])} robot states, {int(m['commands'])} commands, "
            f"{int(m['snapshots'])} snapshots, step p50/p99 "
            f"{m.get('step_us_p50', 0):.0f}/{m.get('step_us_p99', 0):.0f} us, "
            f"overruns {int(m['overruns'])}; dropped: {dropped or 'none'}"
        )


def serve_in_thread(server: SiteServer) -> threading.Thread:
    """Start ``server.serve()`` in a daemon thread (tests, benchmarks) and wait until it runs."""
    if server.endpoints is None:
        server.bind()
    thread = threading.Thread(target=server.serve, name="mmt-site", daemon=True)
    thread.start()
    if not server.wait_started(30.0):
        raise ServerError("the site server did not start")
    return thread


__all__ = ["ServerConfig", "ServerError", "SiteServer", "serve_in_thread"]
