"""The live telemetry stream (:mod:`protocol.telemetry`): publisher, truth tap, subscriber.

* :class:`TelemetryPublisher` - an observer of the operator client (like
  :class:`~operator_client.recording.SessionRecorder`) and a tap of the site
  link: the main thread only hands it the newest tick about 60 times a second
  and model updates; its own thread (``mmt-telemetry``) owns the XPUB socket,
  decodes site messages for the link delay, and re-publishes every object when a
  viewer subscribes. It never waits on a subscriber (XPUB drops at its
  high-water mark).
* :class:`TruthSubscriber` - subscribes to a simulated site's opt-in ``truth``
  topic and hands each :class:`~protocol.remote.SiteTruth` to callbacks (the
  recorder, the publisher).
* :class:`TelemetrySubscriber` - the viewer's side: a thread that keeps the
  newest state, the objects, link figures, truth and short histories for plots.
"""

from __future__ import annotations

import queue
import sys
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import zmq

from operator_client.recording import geometry_mesh, slot_name, slot_revision
from operator_client.world import Material, ObjectGeometry, Pose
from protocol.codec import ProtocolError, load_msgpack
from protocol.recording import MeshRecord, mesh_body
from protocol.remote import LIMITS as REMOTE_LIMITS
from protocol.remote import TOPIC_TRUTH as SITE_TOPIC_TRUTH
from protocol.remote import (
    RemoteMessageError,
    SiteTruth,
    decode_message,
    encode_message,
    parse_tcp,
)
from protocol.telemetry import (
    MAX_TELEMETRY_BYTES,
    TOPIC_LINK,
    TOPIC_OBJECT,
    TOPIC_STATE,
    TOPIC_TRUTH,
    TelemetryLink,
    TelemetryObject,
    TelemetryState,
    decode_telemetry,
)

DEFAULT_TELEMETRY = "tcp://127.0.0.1:0"


def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def _vec(row: Any, names: tuple[str, str, str]) -> tuple[float, float, float]:
    return tuple(float(row[n]) for n in names)


def _pose7(pose: Pose) -> tuple[float, ...]:
    return tuple(float(x) for x in (*pose.quaternion, *pose.translation))


def bind_free(sock: zmq.Socket, endpoint: str, flag: str = "--telemetry") -> str:
    """Bind ``sock`` to ``tcp://HOST:PORT`` (port 0: a free one); returns the bound endpoint."""
    host, port = parse_tcp(endpoint, flag, allow_zero=True)
    try:
        if port == 0:
            port = sock.bind_to_random_port(f"tcp://{host}")
        else:
            sock.bind(f"tcp://{host}:{port}")
    except zmq.ZMQError as exc:
        raise ProtocolError(f"{flag}: cannot listen on {endpoint}: {exc}", field=flag) from None
    return f"tcp://{host}:{port}"


class TelemetryPublisher:
    """Publishes a session's telemetry (see the module docstring).

    Use: ``client.observers.append(pub)``, ``link.tap = fan_out(recorder.record_message,
    pub.tap)``; ``pub.endpoint`` is what ``mmt viewer --telemetry`` connects to.
    """

    def __init__(
        self, endpoint: str = DEFAULT_TELEMETRY, rate_hz: float = 60.0, link_rate_hz: float = 5.0
    ) -> None:
        if not 1 <= rate_hz <= 500:
            raise ValueError(f"rate_hz: must be in [1, 500], got {rate_hz!r}")
        self.rate_hz = float(rate_hz)
        self.link_every = 1.0 / float(link_rate_hz)
        self._ctx = zmq.Context()
        self._sock = self._ctx.socket(zmq.XPUB)
        self._sock.setsockopt(zmq.LINGER, 0)
        self._sock.setsockopt(zmq.SNDHWM, 200)
        self._sock.setsockopt(zmq.XPUB_VERBOSE, 1)  # every subscription: each viewer gets the scene
        self._sock.setsockopt(zmq.MAXMSGSIZE, 1024)  # subscriptions only
        try:
            self.endpoint = bind_free(self._sock, endpoint)
        except ProtocolError:
            self._sock.close(0)
            self._ctx.term()
            raise
        self._inbox: queue.SimpleQueue = queue.SimpleQueue()
        self._objects: dict[int, dict[str, Any]] = {}  # k -> newest full object fields
        self._seq = 0
        self._drained = 0
        self._next_state = 0.0
        self._started = False
        self._robot: tuple | None = None
        self._robot_force: tuple | None = None
        self._down: list[float] = []
        self._rtt_ms: float | None = None
        self._commands: dict[tuple, float] = {}
        self._last_commanded: tuple | None = None
        self._corrections = 0
        self._messages = 0
        self._loop_t = 0.0
        self.counts = {"state": 0, "object": 0, "link": 0, "truth": 0}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="mmt-telemetry", daemon=True)
        self._thread.start()

    # -- the client's observer (main thread: cheap, never blocks) -------------------------------
    def on_poll(self, client: Any, session: Any) -> None:
        if not session.ready:
            return
        if not self._started:
            self._started = True
            for k, obj in enumerate(client.world.objects):
                name = slot_name(client, k)
                self._inbox.put(
                    (
                        "object",
                        k,
                        name,
                        obj.pose,
                        obj.material,
                        obj.geometry,
                        slot_revision(client, name),
                    )
                )
        now = time.monotonic()
        n = session.ticks.n
        if now < self._next_state or n == 0:
            return
        self._next_state = now + 1.0 / self.rate_hz
        window = (
            session.ticks.since(self._drained) if n > self._drained else session.ticks.rows[-1:]
        )
        self._drained = n
        late = window["lateness_us"]
        self._inbox.put(("state", window[-1].copy(), float(late.max()), float(np.median(late))))

    def on_update(self, client: Any, kind: str, k: int, value: Any) -> None:
        name = slot_name(client, k)
        item = {"pose": None, "material": None, "mesh": None}
        item[kind] = value
        self._inbox.put(
            (
                "object",
                k,
                name,
                item["pose"],
                item["material"],
                item["mesh"],
                slot_revision(client, name),
            )
        )

    def on_end(self, client: Any, session: Any, summary: dict[str, Any]) -> None:
        pass  # the stream stays up until close(): a viewer sees the last state

    # -- taps (any thread) ----------------------------------------------------------------------
    def tap(self, direction: str, t: float, data: bytes, topic: str = "") -> None:
        """A message sent to or received from the site (the SiteLink's tap signature)."""
        if topic in ("model", "robot", "") or direction == "to_site":
            self._inbox.put(("message", direction, t, data))

    def publish_truth(self, truth: SiteTruth) -> None:
        self._inbox.put(("truth", truth))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        self._sock.close(0)
        self._ctx.term()

    # -- the thread ---------------------------------------------------------------------------
    def _send(self, topic: bytes, message: Any) -> None:
        try:
            self._sock.send_multipart([topic, encode_message(message)], zmq.NOBLOCK)
        except zmq.Again:
            pass

    def _run(self) -> None:
        next_link = time.monotonic() + self.link_every
        while not self._stop.is_set():
            try:
                item = self._inbox.get(timeout=0.02)
            except queue.Empty:
                item = None
            if item is not None:
                try:
                    self._handle(item)
                except (ProtocolError, ValueError) as exc:
                    _log(f"telemetry: {exc}")
            self._serve_subscriptions()
            now = time.monotonic()
            if now >= next_link:
                next_link = now + self.link_every
                self._publish_link()

    def _serve_subscriptions(self) -> None:
        while True:
            try:
                event = self._sock.recv(zmq.NOBLOCK)
            except zmq.Again:
                return
            if event[:1] == b"\x01" and TOPIC_OBJECT.startswith(event[1:]):
                for k in sorted(self._objects):
                    self._publish_object(k)

    def _handle(self, item: tuple) -> None:
        kind = item[0]
        if kind == "state":
            _, row, late_max, late_p50 = item
            self._loop_t = float(row["time_s"])
            self._seq += 1
            msg = TelemetryState(
                seq=self._seq,
                t=self._loop_t,
                ticks=int(row["tick"]),
                device=_vec(row, ("x", "y", "z")),
                proxy=_vec(row, ("proxy_x", "proxy_y", "proxy_z")),
                force=_vec(row, ("fx", "fy", "fz")),
                flags=int(row["flags"]),
                contacts=int(row["contacts"]),
                lateness_max_us=max(late_max, 0.0),
                lateness_p50_us=max(late_p50, 0.0),
                missed=int(row["missed"]),
                robot=self._robot,
                robot_force=self._robot_force,
            )
            self._send(TOPIC_STATE, msg)
            self.counts["state"] += 1
        elif kind == "object":
            _, k, name, pose, material, geometry, revision = item
            current = self._objects.setdefault(k, {"name": name})
            current["name"] = name
            if pose is not None:
                current["pose"] = _pose7(pose)
            if isinstance(material, Material):
                current["stiffness"] = float(material.stiffness)
            if isinstance(geometry, ObjectGeometry):
                v, f = geometry_mesh(geometry)
                info = geometry.info
                current["mesh"] = mesh_body(
                    f"{name}-{id(geometry):x}",
                    v,
                    f,
                    eps=info.get("eps"),
                    error_bound=info.get("error_bound"),
                    metres_per_unit=info.get("metres_per_unit"),
                )
            if revision is not None:
                current["revision"] = revision
            self._publish_object(k, with_mesh=geometry is not None)
        elif kind == "message":
            self._on_message(*item[1:])
        elif kind == "truth":
            self._send(TOPIC_TRUTH, item[1])
            self.counts["truth"] += 1

    def _publish_object(self, k: int, with_mesh: bool = True) -> None:
        current = self._objects[k]
        self._seq += 1
        fields = {key: v for key, v in current.items() if key != "mesh" or with_mesh}
        self._send(TOPIC_OBJECT, TelemetryObject(seq=self._seq, t=self._loop_t, k=k, **fields))
        self.counts["object"] += 1

    def _on_message(self, direction: str, t: float, data: bytes) -> None:
        try:
            head = load_msgpack(bytes(data), REMOTE_LIMITS["snapshot"])
        except ProtocolError:
            return
        if not isinstance(head, dict):
            return
        kind = head.get("type")
        if direction == "to_site":
            if kind == "operator_command" and isinstance(head.get("position"), list):
                self._commands[tuple(head["position"])] = t
                if len(self._commands) > 10_000:
                    self._commands.pop(next(iter(self._commands)))
            return
        self._messages += 1
        sent = head.get("sent")
        if isinstance(sent, float | int) and kind != "snapshot":
            self._down.append(t - float(sent))
        if kind == "model_correction":
            self._corrections += 1
        elif kind == "robot_state":
            try:
                robot = decode_message(data, REMOTE_LIMITS["robot_state"], ("robot_state",))
            except RemoteMessageError:
                return
            self._robot, self._robot_force = robot.position, robot.force
            c = robot.commanded
            if c is not None and c != self._last_commanded:
                self._last_commanded = c
                t_sent = self._commands.pop(tuple(c), None)
                if t_sent is not None and t >= t_sent:
                    self._rtt_ms = 1e3 * (t - t_sent)

    def _publish_link(self) -> None:
        down = self._down
        self._down = []
        self._seq += 1
        self._send(
            TOPIC_LINK,
            TelemetryLink(
                seq=self._seq,
                t=self._loop_t,
                down_delay_ms=1e3 * max(float(np.median(down)), 0.0) if down else None,
                rtt_ms=self._rtt_ms,
                corrections=self._corrections,
                messages=self._messages,
            ),
        )
        self.counts["link"] += 1


class TruthSubscriber:
    """Subscribes to a simulated site's ``truth`` topic (``--publish-truth``) at ``endpoint``
    (the site's PUB, P+1) and calls every callback with each :class:`SiteTruth`."""

    def __init__(self, endpoint: str, callbacks: list[Callable[[SiteTruth], None]]) -> None:
        parse_tcp(endpoint, "--site-truth")
        self.endpoint = endpoint
        self.callbacks = callbacks
        self.received = 0
        self.dropped = 0
        self._stop = threading.Event()
        self._ctx = zmq.Context()
        self._thread = threading.Thread(target=self._run, name="mmt-truth", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        sock = self._ctx.socket(zmq.SUB)
        sock.setsockopt(zmq.LINGER, 0)
        sock.setsockopt(zmq.MAXMSGSIZE, REMOTE_LIMITS["site_truth"] + 64)
        sock.setsockopt(zmq.RCVHWM, 100)
        sock.setsockopt(zmq.SUBSCRIBE, SITE_TOPIC_TRUTH)
        sock.connect(self.endpoint)
        try:
            while not self._stop.is_set():
                if not sock.poll(50):
                    continue
                frames = sock.recv_multipart()
                if len(frames) != 2 or frames[0] != SITE_TOPIC_TRUTH:
                    self.dropped += 1
                    continue
                try:
                    msg = decode_message(frames[1], REMOTE_LIMITS["site_truth"], ("site_truth",))
                except RemoteMessageError:
                    self.dropped += 1
                    continue
                self.received += 1
                for cb in self.callbacks:
                    cb(msg)
        finally:
            sock.close(0)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        self._ctx.term()


@dataclass
class LiveObject:
    k: int
    name: str
    pose: tuple[float, ...] | None = None
    stiffness: float | None = None
    revision: int | None = None
    mesh: MeshRecord | None = None
    mesh_version: int = 0


@dataclass
class LiveState:
    """What a viewer shows, as the subscriber thread last heard it (read under ``lock``)."""

    lock: threading.Lock = field(default_factory=threading.Lock)
    state: TelemetryState | None = None
    link: TelemetryLink | None = None
    truth: SiteTruth | None = None
    objects: dict[int, LiveObject] = field(default_factory=dict)
    #: (t, |F| N, lateness max us) per state message; (t, down ms, rtt ms) per link message
    history: deque = field(default_factory=lambda: deque(maxlen=60 * 30))
    link_history: deque = field(default_factory=lambda: deque(maxlen=5 * 30))
    received: int = 0
    dropped: int = 0
    last_error: str = ""


class TelemetrySubscriber:
    """Connects to a telemetry endpoint and keeps a :class:`LiveState` (its own thread)."""

    def __init__(self, endpoint: str) -> None:
        parse_tcp(endpoint, "--telemetry")
        self.endpoint = endpoint
        self.live = LiveState()
        self._stop = threading.Event()
        self._ctx = zmq.Context()
        self._thread = threading.Thread(target=self._run, name="mmt-viewer-sub", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        sock = self._ctx.socket(zmq.SUB)
        sock.setsockopt(zmq.LINGER, 0)
        sock.setsockopt(zmq.MAXMSGSIZE, MAX_TELEMETRY_BYTES + 64)
        sock.setsockopt(zmq.RCVHWM, 1000)
        for topic in (TOPIC_STATE, TOPIC_LINK, TOPIC_TRUTH, TOPIC_OBJECT):
            sock.setsockopt(zmq.SUBSCRIBE, topic)
        sock.connect(self.endpoint)
        live = self.live
        try:
            while not self._stop.is_set():
                if not sock.poll(50):
                    continue
                frames = sock.recv_multipart()
                if len(frames) != 2:
                    live.dropped += 1
                    continue
                try:
                    msg = decode_telemetry(frames[1])
                except ProtocolError as exc:
                    live.dropped += 1
                    live.last_error = str(exc)[:200]
                    continue
                self._apply(msg)
        finally:
            sock.close(0)

    def _apply(self, msg: Any) -> None:
        live = self.live
        with live.lock:
            live.received += 1
            if isinstance(msg, TelemetryState):
                live.state = msg
                live.history.append((msg.t, float(np.linalg.norm(msg.force)), msg.lateness_max_us))
            elif isinstance(msg, TelemetryLink):
                live.link = msg
                live.link_history.append(
                    (msg.t, msg.down_delay_ms or float("nan"), msg.rtt_ms or float("nan"))
                )
            elif isinstance(msg, SiteTruth):
                live.truth = msg
            elif isinstance(msg, TelemetryObject):
                obj = live.objects.get(msg.k)
                if obj is None or obj.name != msg.name:
                    obj = live.objects[msg.k] = LiveObject(msg.k, msg.name)
                for key in ("pose", "stiffness", "revision"):
                    value = getattr(msg, key)
                    if value is not None:
                        setattr(obj, key, value)
                mesh = msg.mesh_record()
                if mesh is not None and (obj.mesh is None or obj.mesh.id != mesh.id):
                    obj.mesh = mesh
                    obj.mesh_version += 1

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        self._ctx.term()


__all__ = [
    "DEFAULT_TELEMETRY",
    "LiveObject",
    "LiveState",
    "TelemetryPublisher",
    "TelemetrySubscriber",
    "TruthSubscriber",
    "bind_free",
]
