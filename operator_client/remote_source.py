"""The operator's ZeroMQ model source: join a remote site, tessellate, feed the haptic loop.

Three pieces, three threads of the operator client process (the haptic loop
is a process of its own and never waits on any of them):

* :class:`SiteLink` (thread ``mmt-site-link``) - the zguide **Clone** client.
  It subscribes first (``model`` + ``heartbeat`` on one SUB, ``robot`` on a
  second SUB with a small high-water mark: only fresh robot states), then asks
  for a snapshot on a DEALER; updates that arrive meanwhile are buffered and
  those numbered at or below the snapshot's ``seq`` dropped. A gap in ``seq``,
  a heartbeat announcing a later ``model_seq`` than it has, a new ``sender``
  (the site restarted) or heartbeat silence for ``heartbeat_timeout_s`` make
  it resync: a new snapshot, diffed against what it had, so only real changes
  come out (as :class:`Change` records on :attr:`SiteLink.changes`).
* a tessellation worker (thread ``mmt-remote-mesh``) turns changes into haptic
  geometry: a new or re-shaped object is tessellated (locally, or through the
  HTTP service: any :class:`operator_client.model_source.ModelSource`) at the
  object's ``eps``; a scale correction rescales the cached mesh; poses and
  materials are converted to the device frame (:mod:`protocol.units`).
  Local tessellation runs in a child process (:class:`MeshProcess`; the thread
  only waits for it): a tessellation holding this process's GIL for seconds
  starved ``mmt-site-link`` (it got the GIL back only every switch interval,
  5 ms, per socket call), so robot states overflowed their high-water mark and
  corrections waited. ``SiteLink.counters["robot_dropped"]`` counts the robot
  states lost (gaps in their ``seq``).
* :meth:`RemoteModelSource.on_tick` runs on the client's main thread (the
  ``on_tick`` callback of :meth:`OperatorClient.run`, the only producer of the
  command ring): it sends the device position to the site as an
  ``operator_command`` (non-blocking PUSH with CONFLATE: never a stale queue;
  nothing is sent while the haptic e-stop is latched, so the robot holds) and
  applies at most ``max_updates_per_tick`` finished results through
  ``update_mesh`` / ``update_pose`` / ``update_material``. Meshes and poses go
  through the loop's force-continuous blending; a stiffness change is ramped
  here in steps of at most ``stiffness_step`` (5 %) per call, so it is spread
  over >= 100 ms instead of stepping the force.

Objects that appear after the start: the haptic world has a fixed number of
slots (its tables are built once, in the haptic process). The scene built at
join time holds the objects known then plus ``capacity`` reserved slots; an
empty slot holds a one-triangle placeholder mesh a kilometre outside the
workspace. A placeholder, not "no mesh": the loop's watchdog treats a missing
mesh as a fault and ramps the force to zero (``World.missing``). A discovered
object takes a free slot (pose and material first, then its mesh, so it
appears in place); a removed one gives its slot back to a placeholder.
"""

from __future__ import annotations

import gc
import hashlib
import math
import os
import pickle
import queue
import secrets
import struct
import subprocess
import sys
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import zmq

from operator_client.model_source import LocalTessellation, ModelSource, ModelSourceError
from operator_client.world import Material, ObjectGeometry, Pose, geometry_from_mesh
from protocol.codec import ProtocolError
from protocol.keys import CurveKeys, apply_curve
from protocol.remote import (
    MAX_SNAPSHOT_BYTES,
    MAX_UPDATE_BYTES,
    MODEL_TYPES,
    TOPIC_HEARTBEAT,
    TOPIC_MODEL,
    TOPIC_ROBOT,
    DropCounter,
    Heartbeat,
    ModelCorrection,
    ObjectRemove,
    ObjectState,
    ObjectUpsert,
    OperatorCommand,
    RemoteMessageError,
    RobotState,
    SiteEndpoints,
    Snapshot,
    SnapshotRequest,
    decode_message,
    encode_message,
)
from protocol.scene import MAX_OBJECTS, MaterialModel, SceneModel, SceneObject, ToolModel
from protocol.surface import SurfaceModel
from protocol.units import WorkspaceMapping
from tessellator.mesh import Mesh

DEFAULT_CAPACITY = 8
RESCALE_TOLERANCE = 1e-3
RETRY_S = 0.05  # a snapshot request that found no connection is retried this soon
SLOT_PREFIX = "_slot"
#: The haptic loop's state row: device position x, y, z (operator_client.loop.STATE_FIELDS).
_FLAG_ESTOP = 16  # operator_client.safety.FLAG_ESTOP


@dataclass(frozen=True)
class Change:
    """One change of the remote model, as the link saw it.

    ``kind`` is ``"upsert"`` (new object or new surfaces: ``state`` is the whole
    object), ``"correct"`` (``fields`` holds the new ``pose``, ``scale`` and/or
    ``material``; ``state`` the object after it) or ``"remove"``.
    """

    kind: str
    id: str
    state: ObjectState | None = None
    fields: dict[str, Any] = field(default_factory=dict)


def surfaces_digest(state: ObjectState) -> str:
    """Digest of an object's surfaces and eps (what its mesh depends on)."""
    h = hashlib.sha256()
    for s in state.surfaces:
        h.update(msgpack.packb(s.model_dump(mode="python", context={"wire": "msgpack"})))
    h.update(repr(state.eps).encode())
    return h.hexdigest()


class SiteLink:
    """The Clone-pattern client of one remote site (see module docstring).

    Thread-safe reads: :meth:`model` (a copy of the objects and the seq),
    :attr:`robot` (the newest robot state), :attr:`counters`, :attr:`changes`.
    """

    def __init__(
        self,
        endpoints: SiteEndpoints,
        keys: CurveKeys | None = None,
        name: str = "operator",
        heartbeat_timeout_s: float = 3.5,
        snapshot_timeout_s: float = 2.0,
        max_snapshot_bytes: int = MAX_SNAPSHOT_BYTES,
        max_buffered: int = 10_000,
        log: Callable[[str], None] | None = None,
    ) -> None:
        self.endpoints = endpoints
        self.keys = keys
        self.name = f"{name}/{secrets.token_hex(3)}"
        self.heartbeat_timeout_s = heartbeat_timeout_s
        self.snapshot_timeout_s = snapshot_timeout_s
        self.max_snapshot_bytes = max_snapshot_bytes
        self.max_buffered = max_buffered
        self.log = log or (lambda msg: print(msg, file=sys.stderr, flush=True))
        self.changes: queue.SimpleQueue[Change] = queue.SimpleQueue()
        self.dropped = DropCounter()
        self.counters = {
            "snapshots": 0,
            "snapshot_requests": 0,
            "resyncs": 0,
            "gaps": 0,
            "restarts": 0,
            "site_lost": 0,
            "updates": 0,
            "stale_updates": 0,
            "buffer_overflow": 0,
            "robot_states": 0,
            # robot states the site sent that never arrived (gaps in their seq): a reader
            # too slow for the robot SUB's high-water mark drops them (by design: only
            # fresh ones), so this counts how often reception fell behind
            "robot_dropped": 0,
            # robot states read together with a newer one: they waited here for at least a
            # robot period (the site sends one per period, never a burst) - a late reader
            "robot_superseded": 0,
            "heartbeats": 0,
        }
        #: seconds from a model message's ``sent`` to its arrival here (same clock on loopback)
        self.latencies: deque[float] = deque(maxlen=100_000)
        self.robot: RobotState | None = None
        self._robot_seq: tuple[str, int] | None = None  # (sender, seq) of the last robot state
        #: (direction, t, wire bytes, topic) of every message sent or received, or None;
        #: e.g. operator_client.recording.Recorder.record_message (must not block)
        self.tap: Callable[[str, float, bytes, str], None] | None = None
        self.workspace = WorkspaceMapping()
        self.tool_radius_m = 0.001
        self.sender: str | None = None
        self.model_seq = 0
        self.joined = threading.Event()
        self._objects: dict[str, ObjectState] = {}
        self._lock = threading.Lock()
        self._synced = False
        self._buffer: list[Any] = []
        self._request_seq = 0
        # the first request of the current join: a reply to it or to any later request is
        # current (the SUB was subscribed before it was sent), so on a link slower than
        # snapshot_timeout_s the join completes instead of chasing its own retries
        self._join_first_seq = 1
        self._retry_s = snapshot_timeout_s
        self._requested_at = -math.inf
        self._last_heard = time.monotonic()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._ctx: zmq.Context | None = None

    # -- life cycle ---------------------------------------------------------------------
    def start(self) -> SiteLink:
        self._ctx = zmq.Context()
        self._thread = threading.Thread(target=self._run, name="mmt-site-link", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
        if self._ctx is not None:
            self._ctx.term()
            self._ctx = None

    def wait_joined(self, timeout: float) -> bool:
        return self.joined.wait(timeout)

    @property
    def synced(self) -> bool:
        return self._synced

    def model(self) -> tuple[int, dict[str, ObjectState]]:
        """(model seq, objects by id), a consistent copy."""
        with self._lock:
            return self.model_seq, dict(self._objects)

    def take_state(self) -> tuple[int, dict[str, ObjectState]]:
        """The model now, and forget the changes queued so far (they are in it)."""
        with self._lock:
            while True:
                try:
                    self.changes.get_nowait()
                except queue.Empty:
                    break
            return self.model_seq, dict(self._objects)

    # -- the thread ---------------------------------------------------------------------
    def _sock(self, kind: int, max_bytes: int) -> zmq.Socket:
        s = self._ctx.socket(kind)
        s.setsockopt(zmq.LINGER, 0)
        s.setsockopt(zmq.MAXMSGSIZE, max_bytes)
        apply_curve(s, self.keys, server=False)
        return s

    def _run(self) -> None:
        model = self._sock(zmq.SUB, MAX_UPDATE_BYTES)
        model.setsockopt(zmq.RCVHWM, 100_000)
        model.setsockopt(zmq.SUBSCRIBE, TOPIC_MODEL)
        model.setsockopt(zmq.SUBSCRIBE, TOPIC_HEARTBEAT)
        model.connect(self.endpoints.updates)
        robot = self._sock(zmq.SUB, 64 * 1024)
        robot.setsockopt(zmq.RCVHWM, 8)  # a slow reader drops robot states, never lags
        robot.setsockopt(zmq.SUBSCRIBE, TOPIC_ROBOT)
        robot.connect(self.endpoints.updates)
        dealer = self._sock(zmq.DEALER, self.max_snapshot_bytes)
        dealer.setsockopt(zmq.IMMEDIATE, 1)  # queue requests only to a live connection
        dealer.connect(self.endpoints.snapshot)
        poller = zmq.Poller()
        for s in (model, robot, dealer):
            poller.register(s, zmq.POLLIN)
        try:
            self._request(dealer)
            while not self._stop.is_set():
                ready = dict(poller.poll(50))
                if dealer in ready:
                    self._read_replies(dealer)
                if model in ready:
                    self._read_model(model, dealer)
                if robot in ready:
                    self._read_robot(robot)
                now = time.monotonic()
                if self._synced and now - self._last_heard > self.heartbeat_timeout_s:
                    self.counters["site_lost"] += 1
                    self.log(
                        f"remote site silent for {self.heartbeat_timeout_s:g} s: re-joining "
                        f"{self.endpoints.snapshot}"
                    )
                    self._resync(dealer, count=False)
                if not self._synced and now - self._requested_at > self._retry_s:
                    # unanswered: ask again, waiting twice as long each time (up to 60 s)
                    self._retry_s = min(2.0 * self._retry_s, 60.0)
                    self._request(dealer)
        finally:
            for s in (model, robot, dealer):
                s.close(0)

    def _request(self, dealer: zmq.Socket) -> None:
        self._request_seq += 1
        req = SnapshotRequest(sender=self.name, seq=self._request_seq, sent=time.time())
        self._requested_at = time.monotonic()
        try:
            data = encode_message(req)
            dealer.send(data, zmq.NOBLOCK)
            self.counters["snapshot_requests"] += 1
            if self.tap is not None:
                self.tap("to_site", req.sent, data, "")
        except zmq.Again:  # no live connection yet: try again in 50 ms
            self._retry_s = self.snapshot_timeout_s  # nothing was sent: no back-off
            self._requested_at = time.monotonic() - self._retry_s + RETRY_S

    def _resync(self, dealer: zmq.Socket, count: bool = True) -> None:
        if count:
            self.counters["resyncs"] += 1
        self._synced = False
        self._buffer = []
        self._join_first_seq = self._request_seq + 1
        self._retry_s = self.snapshot_timeout_s
        self._request(dealer)

    def _read_replies(self, dealer: zmq.Socket) -> None:
        while True:
            try:
                data = dealer.recv(zmq.NOBLOCK)
            except zmq.Again:
                return
            if self.tap is not None:
                self.tap("from_site", time.time(), data, "")
            try:
                snap = decode_message(data, self.max_snapshot_bytes, ("snapshot",))
            except RemoteMessageError as exc:
                self.dropped.drop(exc)
                continue
            if self._synced or not self._join_first_seq <= snap.request_seq <= self._request_seq:
                continue  # already joined, or an answer to a request of an earlier join
            self._apply_snapshot(snap)

    def _read_model(self, sock: zmq.Socket, dealer: zmq.Socket) -> None:
        for _ in range(10_000):
            try:
                frames = sock.recv_multipart(zmq.NOBLOCK)
            except zmq.Again:
                return
            if len(frames) != 2:
                self.dropped.drop("model topic: expected [topic, message]", "malformed")
                continue
            topic, data = frames
            if self.tap is not None:
                self.tap("from_site", time.time(), data, topic.decode(errors="replace"))
            accept = ("heartbeat",) if topic == TOPIC_HEARTBEAT else MODEL_TYPES
            try:
                msg = decode_message(data, MAX_UPDATE_BYTES, accept)
            except RemoteMessageError as exc:
                self.dropped.drop(exc)
                continue
            self._last_heard = time.monotonic()
            if isinstance(msg, Heartbeat):
                self._on_heartbeat(msg, dealer)
            else:
                self.latencies.append(time.time() - msg.sent)
                self._on_update(msg, dealer)

    def _read_robot(self, sock: zmq.Socket) -> None:
        latest = None
        fresh = 0
        while True:
            try:
                frames = sock.recv_multipart(zmq.NOBLOCK)
            except zmq.Again:
                break
            if len(frames) != 2:
                self.dropped.drop("robot topic: expected [topic, message]", "malformed")
                continue
            if self.tap is not None:
                self.tap("from_site", time.time(), frames[1], "robot")
            try:
                latest = decode_message(frames[1], 4096, ("robot_state",))
            except RemoteMessageError as exc:
                self.dropped.drop(exc)
                continue
            self.counters["robot_states"] += 1
            fresh += 1
            last = self._robot_seq
            if last is not None and last[0] == latest.sender and latest.seq > last[1] + 1:
                self.counters["robot_dropped"] += latest.seq - last[1] - 1
            self._robot_seq = (latest.sender, latest.seq)
        if latest is not None:
            self.counters["robot_superseded"] += fresh - 1
            self.robot = latest
            self._last_heard = time.monotonic()

    def _on_heartbeat(self, hb: Heartbeat, dealer: zmq.Socket) -> None:
        self.counters["heartbeats"] += 1
        if not self._synced:
            return
        if hb.sender != self.sender:
            self.counters["restarts"] += 1
            self.log(f"remote site restarted ({self.sender} -> {hb.sender}): re-joining")
            self._resync(dealer)
        elif hb.model_seq > self.model_seq:
            self.counters["gaps"] += 1
            self._resync(dealer)

    def _on_update(self, msg: Any, dealer: zmq.Socket) -> None:
        if not self._synced:
            if len(self._buffer) < self.max_buffered:
                self._buffer.append(msg)
            else:
                self.counters["buffer_overflow"] += 1
            return
        if msg.sender != self.sender:
            self.counters["restarts"] += 1
            self.log(f"remote site restarted ({self.sender} -> {msg.sender}): re-joining")
            self._resync(dealer)
            self._buffer.append(msg)
            return
        if msg.seq <= self.model_seq:
            self.counters["stale_updates"] += 1
            return
        if msg.seq != self.model_seq + 1:
            self.counters["gaps"] += 1
            self._resync(dealer)
            self._buffer.append(msg)
            return
        if not self._apply_update(msg):
            self._resync(dealer)

    def _apply_snapshot(self, snap: Snapshot) -> None:
        new = {o.id: o for o in snap.objects}
        with self._lock:
            old = self._objects
            for oid, obj in new.items():
                prev = old.get(oid)
                if prev is None or surfaces_digest(prev) != surfaces_digest(obj):
                    self.changes.put(Change("upsert", oid, obj))
                else:
                    fields = {}
                    if prev.pose != obj.pose:
                        fields["pose"] = obj.pose
                    if prev.scale != obj.scale:
                        fields["scale"] = obj.scale
                    if prev.material != obj.material:
                        fields["material"] = obj.material
                    if fields:
                        self.changes.put(Change("correct", oid, obj, fields))
            for oid in old.keys() - new.keys():
                self.changes.put(Change("remove", oid))
            self._objects = new
            self.model_seq = snap.seq
            self.sender = snap.sender
            self.workspace = snap.workspace
            self.tool_radius_m = snap.tool_radius_m
        self.counters["snapshots"] += 1
        # the model (nested lists of control points: many objects) is long-lived: out of
        # the cyclic collector's way, so its full collections do not stall this thread
        gc.freeze()
        self._synced = True
        self._last_heard = time.monotonic()
        buffered, self._buffer = self._buffer, []
        for msg in sorted(
            (m for m in buffered if m.sender == snap.sender and m.seq > snap.seq),
            key=lambda m: m.seq,
        ):
            if msg.seq != self.model_seq + 1 or not self._apply_update(msg):
                self.counters["gaps"] += 1
                self._synced = False  # the caller's loop requests a new snapshot
                self._requested_at = -math.inf
                break
        self.joined.set()

    def _apply_update(self, msg: Any) -> bool:
        """Apply one in-order update; False if it does not fit the model (resync)."""
        with self._lock:
            if isinstance(msg, ObjectUpsert):
                self._objects[msg.object.id] = msg.object
                self.changes.put(Change("upsert", msg.object.id, msg.object))
            elif isinstance(msg, ObjectRemove):
                if self._objects.pop(msg.id, None) is not None:
                    self.changes.put(Change("remove", msg.id))
            elif isinstance(msg, ModelCorrection):
                prev = self._objects.get(msg.id)
                if prev is None:
                    return False
                fields = {k: getattr(msg, k) for k in ("pose", "scale", "material")}
                fields = {k: v for k, v in fields.items() if v is not None}
                state = prev.model_copy(update={**fields, "revision": msg.revision})
                self._objects[msg.id] = state
                self.changes.put(Change("correct", msg.id, state, fields))
            self.model_seq = msg.seq
        self.counters["updates"] += 1
        return True


# -- geometry for the haptic loop -----------------------------------------------------------


def placeholder_mesh(mapping: WorkspaceMapping) -> Mesh:
    """One small triangle a kilometre outside the workspace (model units): an empty slot."""
    far = 1000.0 / mapping.metres_per_model_unit
    v = np.array([[far, far, far], [far + 1, far, far], [far, far + 1, far]])
    n = np.tile([0.0, 0.0, 1.0], (3, 1))
    return Mesh(v, np.array([[0, 1, 2]]), n, {"triangles": 1, "vertices": 3})


PLACEHOLDER_SURFACE = SurfaceModel(
    name="placeholder",
    degree_u=1,
    degree_v=1,
    knots_u=[0, 0, 1, 1],
    knots_v=[0, 0, 1, 1],
    control_points=[[[0, 0, 0], [0, 1, 0]], [[1, 0, 0], [1, 1, 0]]],
)


def scene_object(state: ObjectState, eps: float | None = None) -> SceneObject:
    """A scene object for a remote object (inline NURBS), for tessellation and the world."""
    return SceneObject(
        name=state.id,
        nurbs=list(state.surfaces),
        pose=state.pose,
        scale=state.scale,
        eps=eps if eps is not None else state.eps,
        material=state.material,
    )


class MeshProcessError(RuntimeError):
    """The mesh process is gone (it died, or could not start)."""


def _send_frame(stream: Any, obj: Any) -> None:
    data = pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)
    stream.write(struct.pack("<Q", len(data)) + data)
    stream.flush()


def _read_exact(stream: Any, n: int) -> bytes | None:
    chunks, got = [], 0
    while got < n:
        chunk = stream.read(n - got)
        if not chunk:
            return None
        chunks.append(chunk)
        got += len(chunk)
    return b"".join(chunks)


def _recv_frame(stream: Any) -> Any:
    head = _read_exact(stream, 8)
    if head is None:
        raise MeshProcessError("the mesh process closed its pipe")
    data = _read_exact(stream, struct.unpack("<Q", head)[0])
    if data is None:
        raise MeshProcessError("the mesh process closed its pipe")
    return pickle.loads(data)


def _geometry_job(
    inner: ModelSource, scene: SceneModel, obj: SceneObject, scale: float
) -> tuple[Mesh, ObjectGeometry]:
    mesh = inner.mesh(scene, obj)
    return mesh, geometry_from_mesh(mesh, scale, scene.workspace)


def _mesh_job(inner: ModelSource, scene: SceneModel, obj: SceneObject) -> Mesh:
    return inner.mesh(scene, obj)


_JOBS = {"mesh": _mesh_job, "geometry": _geometry_job}


def mesh_worker_main() -> None:
    """The mesh process: read ``(job, args)`` frames on stdin, answer ``(ok, value)`` on
    stdout (pickles between this package's two processes only, over an inherited pipe)."""
    stdin, stdout = sys.stdin.buffer, sys.stdout.buffer
    sys.stdout = sys.stderr  # a stray print must not corrupt the frames
    try:  # background work: on a busy machine reception and the haptic loop go first
        os.nice(10)
    except (AttributeError, OSError):
        pass
    _send_frame(stdout, (True, os.getpid()))  # imported: ready
    while True:
        try:
            job, args = _recv_frame(stdin)
        except MeshProcessError:
            return  # the parent closed the pipe: done
        try:
            reply = (True, _JOBS[job](*args))
        except Exception as exc:  # sent back and raised there
            reply = (False, _portable_error(exc))
        _send_frame(stdout, reply)


def _portable_error(exc: Exception) -> BaseException:
    """``exc`` if it survives pickling, else the nearest class in its MRO that does with
    the same message (an exception whose ``__init__`` takes other arguments than its
    ``args``, e.g. ``TriangleBudgetError``, does not unpickle)."""
    for candidate in (exc, *(c for c in type(exc).__mro__ if issubclass(c, BaseException))):
        try:
            error = candidate if isinstance(candidate, BaseException) else candidate(str(exc))
            pickle.loads(pickle.dumps(error))
            return error
        except Exception:  # noqa: BLE001 - any failure: try the next, plainer class
            continue
    return RuntimeError(str(exc))


class MeshProcess:
    """Runs ``inner.mesh`` (and the conversion to haptic geometry) in a child Python
    process, so tessellating never holds this process's GIL (see module docstring).

    A plain ``python -c`` child on two pipes rather than ``multiprocessing``: nothing
    re-imports the parent's main script, nothing forks a process with ZeroMQ threads.
    ``inner`` must pickle (:class:`LocalTessellation` does). One job at a time.
    """

    def __init__(self, inner: ModelSource) -> None:
        self.inner = inner
        package_root = str(Path(__file__).resolve().parents[1])
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join(
            p for p in (package_root, env.get("PYTHONPATH", "")) if p
        )
        self.proc = subprocess.Popen(
            [
                sys.executable,
                "-c",
                "from operator_client.remote_source import mesh_worker_main; mesh_worker_main()",
            ],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            env=env,
        )
        self._lock = threading.Lock()
        self._ready = False

    def wait_ready(self) -> int:
        """Block until the child has imported everything; its pid."""
        with self._lock:
            return self._wait_ready()

    def _wait_ready(self) -> int:
        if not self._ready:
            ok, pid = _recv_frame(self.proc.stdout)
            self._ready = True
            return pid
        return self.proc.pid

    def _call(self, job: str, *args: Any) -> Any:
        with self._lock:
            try:
                self._wait_ready()
                _send_frame(self.proc.stdin, (job, args))
                ok, value = _recv_frame(self.proc.stdout)
            except (OSError, ValueError) as exc:  # a broken or closed pipe
                raise MeshProcessError(f"the mesh process is gone: {exc}") from exc
        if not ok:
            raise value
        return value

    def mesh(self, scene: SceneModel, obj: SceneObject) -> Mesh:
        return self._call("mesh", self.inner, scene, obj)

    def geometry(
        self, scene: SceneModel, obj: SceneObject, scale: float
    ) -> tuple[Mesh, ObjectGeometry]:
        return self._call("geometry", self.inner, scene, obj, scale)

    def close(self, timeout: float = 1.0) -> None:
        """End the child: EOF on its stdin ends it between jobs; a job still running after
        ``timeout`` s is killed (a thread waiting for it then gets :class:`MeshProcessError`).
        The pipe it reads from is closed only once the child is gone (closing it under a
        blocked reader would wait for that reader)."""
        try:
            self.proc.stdin.close()
        except OSError:
            pass
        try:
            self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(10)
        try:
            self.proc.stdout.close()
        except (OSError, ValueError):
            pass


@dataclass
class _Slot:
    id: str | None  # None: free (placeholder)
    material: Material  # what the loop has now
    target: Material | None = None  # where a stiffness ramp is going


class RemoteModelSource:
    """A :class:`~operator_client.model_source.ModelSource` fed by a remote site.

    Use::

        source = RemoteModelSource(SiteLink(endpoints), LocalTessellation())
        scene = source.join(timeout=30)          # snapshot objects + reserved slots
        client = OperatorClient(scene, source)
        client.run(options, on_tick=source.on_tick)
        source.close()
    """

    name = "remote"

    def __init__(
        self,
        link: SiteLink,
        tessellation: ModelSource | None = None,
        capacity: int = DEFAULT_CAPACITY,
        eps: float | None = None,
        max_updates_per_tick: int = 2,
        stiffness_step: float = 0.05,
        log: Callable[[str], None] | None = None,
        mesh_process: bool = True,
    ) -> None:
        if not 0 <= capacity < MAX_OBJECTS:
            raise ValueError(f"capacity: must be in [0, {MAX_OBJECTS - 1}], got {capacity}")
        self.link = link
        self.inner = tessellation or LocalTessellation()
        self.capacity = capacity
        self.eps = eps
        self.max_updates_per_tick = max_updates_per_tick
        self.stiffness_step = stiffness_step
        self.log = log or link.log
        self.scene: SceneModel | None = None
        self.slots: list[_Slot] = []
        self.counters = {
            "meshes": 0,
            "poses": 0,
            "materials": 0,
            "removed": 0,
            "no_free_slot": 0,
            "tessellation_errors": 0,
            "commands": 0,
        }
        #: updates put into the running loop, per object id
        self.applied: dict[str, int] = {}
        self._meshes: dict[str, tuple[str, Mesh]] = {}  # id -> (surfaces digest, mesh)
        self._scales: dict[str, float] = {}  # id -> scale its haptic geometry was built at
        self._results: queue.SimpleQueue[tuple] = queue.SimpleQueue()
        self._worker: threading.Thread | None = None
        self._stop = threading.Event()
        self._push: zmq.Socket | None = None
        self._push_ctx: zmq.Context | None = None
        self._command_seq = 0
        self._last_row: np.ndarray | None = None
        self._placeholder_geometry: ObjectGeometry | None = None
        #: local tessellation in a child process (see module docstring); False: in the thread
        self.mesh_process = mesh_process and isinstance(self.inner, LocalTessellation)
        self._mesher: MeshProcess | None = None

    # -- joining ----------------------------------------------------------------------------
    def join(self, timeout: float = 30.0, tool: ToolModel | None = None) -> SceneModel:
        """Start the link, wait for the first snapshot, build the scene (see module doc)."""
        if self.link._thread is None:
            self.link.start()
        if not self.link.wait_joined(timeout):
            self.link.stop()
            raise ModelSourceError(
                f"--remote: no snapshot from {self.link.endpoints.snapshot} within {timeout:g} s "
                "(is the site running? with --keys on both sides?)"
            )
        seq, objects = self.link.take_state()
        states = list(objects.values())[: MAX_OBJECTS - self.capacity]
        if len(objects) > len(states):
            self.log(
                f"remote site has {len(objects)} objects; the haptic world holds "
                f"{MAX_OBJECTS} with {self.capacity} reserved: {len(objects) - len(states)} ignored"
            )
        workspace = self.link.workspace
        placeholder = MaterialModel(stiffness=1000.0)
        slots = [
            SceneObject(
                name=f"{SLOT_PREFIX}{i}",
                nurbs=[PLACEHOLDER_SURFACE],
                eps=1.0,
                material=placeholder,
            )
            for i in range(self.capacity)
        ]
        if not states and not slots:
            raise ModelSourceError("--remote: the site has no objects yet and --capacity is 0")
        self.scene = SceneModel(
            name=f"remote:{self.link.sender}",
            workspace=workspace,
            tool=tool or ToolModel(radius_m=min(max(self.link.tool_radius_m, 1e-6), 0.02)),
            objects=[scene_object(s, self.eps) for s in states] + slots,
        )
        self.slots = [_Slot(s.id, Material.from_model(s.material)) for s in states]
        self.slots += [_Slot(None, Material.from_model(placeholder)) for _ in slots]
        self._placeholder_geometry = geometry_from_mesh(placeholder_mesh(workspace), 1.0, workspace)
        self.counters["no_free_slot"] += len(objects) - len(states)
        self._stop.clear()
        if self.mesh_process and self._mesher is None:
            self._mesher = MeshProcess(self.inner)
        gc.freeze()  # the scene and model are long-lived (see SiteLink._apply_snapshot)
        self._worker = threading.Thread(target=self._work, name="mmt-remote-mesh", daemon=True)
        self._worker.start()
        self.log(
            f"joined {self.link.sender} at model seq {seq}: {len(states)} objects, "
            f"{self.capacity} free slots"
        )
        return self.scene

    def close(self) -> None:
        self._stop.set()
        mesher, self._mesher = self._mesher, None
        if mesher is not None:
            mesher.close()  # first: a tessellation in flight is abandoned, not waited for
        if self._worker is not None:
            self._worker.join(timeout=10)
        self.link.stop()
        if self._push is not None:
            self._push.close(0)
            self._push = None
        if self._push_ctx is not None:
            self._push_ctx.term()
            self._push_ctx = None
        close = getattr(self.inner, "close", None)
        if close is not None:
            close()

    # -- ModelSource ------------------------------------------------------------------------
    def mesh(self, scene: SceneModel, obj: SceneObject) -> Mesh:
        """The mesh of ``obj`` (model units, before scale): tessellated, or a placeholder."""
        if obj.name.startswith(SLOT_PREFIX):
            return placeholder_mesh(scene.workspace)
        mesh = self._run_mesher(lambda m: m.mesh(scene, obj), lambda: self.inner.mesh(scene, obj))
        _, objects = self.link.model()
        state = objects.get(obj.name)
        if state is not None:
            self._meshes[obj.name] = (surfaces_digest(state), mesh)
            self._scales[obj.name] = obj.scale
        return mesh

    # -- the worker ---------------------------------------------------------------------------
    def _work(self) -> None:
        while not self._stop.is_set():
            try:
                change = self.link.changes.get(timeout=0.1)
            except queue.Empty:
                continue
            try:
                self._process(change)
            except (ModelSourceError, ProtocolError, ValueError) as exc:
                self.counters["tessellation_errors"] += 1
                self.log(f"remote object {change.id}: {exc}")

    def _geometry(self, state: ObjectState) -> ObjectGeometry:
        digest = surfaces_digest(state)
        cached = self._meshes.get(state.id)
        ws = self.scene.workspace
        if cached is None or cached[0] != digest:
            t0 = time.perf_counter()
            obj = scene_object(state, self.eps)

            def here() -> tuple[Mesh, ObjectGeometry]:
                mesh = self.inner.mesh(self.scene, obj)
                return mesh, geometry_from_mesh(mesh, state.scale, ws)

            mesh, geometry = self._run_mesher(
                lambda m: m.geometry(self.scene, obj, state.scale), here
            )
            self._meshes[state.id] = (digest, mesh)
            where = "mesh process" if self._mesher is not None else "thread"
            self.log(
                f"remote object {state.id}: {mesh.faces.shape[0]:,} triangles "
                f"({self.inner.name}, {where}, {time.perf_counter() - t0:.2f} s)"
            )
            return geometry
        return geometry_from_mesh(cached[1], state.scale, ws)

    def _run_mesher(self, in_child: Callable[[MeshProcess], Any], here: Callable[[], Any]) -> Any:
        """``in_child(mesher)`` if there is a mesh process, else (or if it died) ``here()``."""
        mesher = self._mesher
        if mesher is not None:
            try:
                return in_child(mesher)
            except MeshProcessError as exc:
                if self._stop.is_set():
                    raise ModelSourceError("closing: tessellation abandoned") from exc
                self.log(f"remote meshes: {exc}; tessellating in this process from now on")
                mesher.close()
                self._mesher = None
        return here()

    def _process(self, change: Change) -> None:
        ws = self.scene.workspace
        if change.kind == "remove":
            self._meshes.pop(change.id, None)
            self._scales.pop(change.id, None)
            self._results.put(("remove", change.id))
            return
        state = change.state
        pose = Pose.from_scene(state.pose, ws)
        material = Material.from_model(state.material)
        built = self._scales.get(state.id)
        # a new mesh only for a scale change of more than 0.1 % (12 um on a 25 mm object):
        # an estimated scale wobbles a little with every correction
        rescaled = built is None or abs(state.scale / built - 1.0) > RESCALE_TOLERANCE
        if change.kind == "upsert" or ("scale" in change.fields and rescaled):
            geometry = self._geometry(state)
            self._scales[state.id] = state.scale
            self._results.put(("mesh", state.id, geometry, pose, material))
            return
        if "pose" in change.fields:
            self._results.put(("pose", state.id, pose))
        if "material" in change.fields:
            self._results.put(("material", state.id, material))

    # -- the main thread ------------------------------------------------------------------------
    def slot_of(self, oid: str) -> int | None:
        for k, slot in enumerate(self.slots):
            if slot.id == oid:
                return k
        return None

    def on_tick(self, client: Any, t: float) -> None:
        """``OperatorClient.run(..., on_tick=source.on_tick)``: commands out, updates in."""
        self._send_command(client)
        for _ in range(self.max_updates_per_tick):
            try:
                result = self._results.get_nowait()
            except queue.Empty:
                break
            self._apply(client, result)
        self._ramp_materials(client)

    def _apply(self, client: Any, result: tuple) -> None:
        kind, oid = result[0], result[1]
        self.applied[oid] = self.applied.get(oid, 0) + 1
        k = self.slot_of(oid)
        if kind == "mesh":
            _, _, geometry, pose, material = result
            if k is None:
                free = [i for i, s in enumerate(self.slots) if s.id is None]
                if not free:
                    self.counters["no_free_slot"] += 1
                    self.log(f"remote object {oid}: no free slot (--capacity {self.capacity})")
                    return
                k = free[0]
                self.slots[k] = _Slot(oid, material)
                client.update_material(k, material)  # far away: nothing touches it yet
            else:
                self._set_material(k, material)
            client.update_pose(k, pose)
            client.update_mesh(k, geometry)
            self.counters["meshes"] += 1
        elif kind == "pose" and k is not None:
            client.update_pose(k, result[2])
            self.counters["poses"] += 1
        elif kind == "material" and k is not None:
            self._set_material(k, result[2])
        elif kind == "remove" and k is not None:
            client.update_mesh(k, self._placeholder_geometry)
            self.slots[k] = _Slot(None, self.slots[k].material)
            self.counters["removed"] += 1

    def _set_material(self, k: int, material: Material) -> None:
        self.slots[k].target = material
        self.counters["materials"] += 1

    def _ramp_materials(self, client: Any) -> None:
        """Move each slot's material towards its target, stiffness by <= stiffness_step."""
        for k, slot in enumerate(self.slots):
            target = slot.target
            if target is None:
                continue
            cur = slot.material
            ratio = target.stiffness / cur.stiffness
            step = 1.0 + self.stiffness_step
            if 1 / step <= ratio <= step:
                new, slot.target = target, None
            else:
                k_new = cur.stiffness * (step if ratio > 1 else 1 / step)
                new = Material(
                    k_new,
                    target.damping,
                    target.static_friction,
                    target.dynamic_friction,
                    target.force_shading,
                )
            slot.material = new
            client.update_material(k, new)

    def _send_command(self, client: Any) -> None:
        row = getattr(client, "last_state", None)
        if row is None or not self.link.synced:
            return
        if int(row["flags"]) & _FLAG_ESTOP:
            return  # the e-stop is latched: the robot holds its last target
        last = self._last_row
        if last is not None and row["time_s"] == last["time_s"]:
            return  # no new tick since the last command
        position = np.array([row["x"], row["y"], row["z"]])
        velocity = None
        if last is not None and row["time_s"] > last["time_s"]:
            previous = np.array([last["x"], last["y"], last["z"]])
            velocity = (position - previous) / (row["time_s"] - last["time_s"])
        self._last_row = row.copy()
        self.send_command(position, velocity)

    def send_command(self, position: np.ndarray, velocity: np.ndarray | None = None) -> bool:
        """One ``operator_command`` (m, m/s, site frame) to the site; False if not sent."""
        if self._push is None:
            self._push_ctx = zmq.Context()
            s = self._push_ctx.socket(zmq.PUSH)
            s.setsockopt(zmq.LINGER, 0)
            s.setsockopt(zmq.MAXMSGSIZE, 1024)  # a PUSH receives nothing; every socket has one
            s.setsockopt(zmq.CONFLATE, 1)  # only the newest command waits, never a queue
            apply_curve(s, self.link.keys, server=False)
            s.connect(self.link.endpoints.commands)
            self._push = s
        self._command_seq += 1
        try:
            cmd = OperatorCommand(
                sender=self.link.name,
                seq=self._command_seq,
                sent=time.time(),
                position=tuple(float(x) for x in position),
                velocity=None if velocity is None else tuple(float(x) for x in velocity),
            )
        except ValueError:
            return False  # a non-finite device sample: not worth sending
        data = encode_message(cmd)
        try:
            self._push.send(data, zmq.NOBLOCK)
        except zmq.Again:
            return False
        self.counters["commands"] += 1
        if self.link.tap is not None:
            self.link.tap("to_site", cmd.sent, data, "")
        return True


__all__ = [
    "DEFAULT_CAPACITY",
    "Change",
    "MeshProcess",
    "MeshProcessError",
    "RemoteModelSource",
    "SiteLink",
    "placeholder_mesh",
    "scene_object",
    "mesh_worker_main",
    "surfaces_digest",
]
