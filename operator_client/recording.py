"""Recording a session: :class:`Recorder` writes a ``.mmtrec`` file without blocking anyone.

The format is :mod:`protocol.recording`. The haptic process writes nothing: the
client's main process drains the state ring (:class:`~operator_client.session.HapticSession`)
and hands the new rows to :meth:`Recorder.record_state`, which copies them onto
a queue; a writer thread packs them into compressed blocks and writes them. Every
``record_*`` call is thread-safe and returns at once: if the writer falls behind
by more than ``max_pending_bytes``, or the file reaches ``max_bytes``, records
are left out and counted (``END.dropped``), never waited for.

Three ways in:

* **any harness** (the experiments' virtual-time loop, a test): call the
  ``record_*`` methods with times on your own clock (``clock="virtual"``,
  ``threaded=False`` writes in the calling thread, deterministically)::

      with Recorder("run.mmtrec", source="experiment", clock="virtual") as rec:
          rec.set_time_origin(0.0)
          rec.record_object(0.0, 0, "sphere", pose=pose, material=material, mesh=(v_m, f))
          rec.record_state(rows)                       # (n,) STATE_DTYPE or (n, 18) floats
          rec.record_message("to_site", t, command)    # an Envelope or its wire bytes
          rec.record_truth(t, truth_objects)

* **the operator client**: ``client.observers.append(SessionRecorder(rec))``
  records the loop's state, the world it started with and every model update
  (:meth:`OperatorClient.update_mesh` / ``update_pose`` / ``update_material``);
* **the remote site's traffic**: ``source.link.tap = rec.record_message`` (the
  :class:`~operator_client.remote_source.SiteLink` calls its ``tap`` with every
  message it sends or receives, as wire bytes).
"""

from __future__ import annotations

import hashlib
import math
import queue
import threading
import time
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from operator_client.records import STATE_FIELDS, state_matrix, state_records
from operator_client.world import Material, ObjectGeometry, Pose
from protocol.codec import validate
from protocol.recording import (
    DIRECTIONS,
    MAX_BLOCK_ROWS,
    MAX_MESSAGE_BYTES,
    Header,
    Kind,
    RecordingError,
    RecordingWriter,
    encode_frame,
    encode_state_block,
    mesh_body,
)
from protocol.remote import Envelope, SiteTruth, TruthObject, encode_message

#: Default size limit of one recording file (about an hour at 1 kHz with messages).
DEFAULT_MAX_BYTES = 2 * 1024**3
#: Bytes of records the writer may have queued before new ones are left out.
DEFAULT_MAX_PENDING_BYTES = 256 * 1024**2
_END_RESERVE = 1024 * 1024  # room kept for the END frame


def _pose7(pose: Pose | Sequence[float]) -> list[float]:
    if isinstance(pose, Pose):
        q = pose.quaternion
        return [float(x) for x in (*q, *pose.translation)]
    values = [float(x) for x in pose]
    if len(values) != 7:
        raise ValueError("pose: expected a Pose or 7 numbers (qw, qx, qy, qz, tx, ty, tz)")
    return values


def _material(material: Material | Any) -> dict[str, Any]:
    if isinstance(material, Material):
        return {
            "stiffness": material.stiffness,
            "damping": material.damping,
            "static_friction": material.static_friction,
            "dynamic_friction": material.dynamic_friction,
            "force_shading": material.force_shading,
        }
    return material.model_dump()  # a protocol.scene.MaterialModel


def geometry_mesh(geometry: ObjectGeometry) -> tuple[np.ndarray, np.ndarray]:
    """``(vertices (n, 3), faces (m, 3))`` of a haptic geometry (metres, object frame):
    its triangle corners welded where they coincide exactly."""
    corners = geometry.arrays["tri"].reshape(-1, 3)
    vertices, inverse = np.unique(corners, axis=0, return_inverse=True)
    return vertices, inverse.reshape(-1, 3)


class Recorder:
    """Writes one recording (see the module docstring).

    Parameters
    ----------
    path : the file (created or replaced; its folder is created)
    source : who records ("operator", "experiment", "demo", ...), in the header
    clock : "unix" (times are ``time.time()``) or "virtual"
    state_fields : names of the state columns (default: the haptic loop's)
    meta : anything JSON-like for the header (scene, device, seeds, ...)
    max_bytes : file size limit; past it records are left out and counted
    max_pending_bytes : queue limit of the writer thread
    block_rows, flush_s : a state block is written at this many rows or this age
    threaded : False writes in the calling thread (deterministic; for harnesses)
    created : the header's creation time (default now; fix it for byte-identical files)
    """

    def __init__(
        self,
        path: str | Path,
        *,
        source: str = "operator",
        clock: str = "unix",
        state_fields: Sequence[str] = STATE_FIELDS,
        meta: dict[str, Any] | None = None,
        max_bytes: int = DEFAULT_MAX_BYTES,
        max_pending_bytes: int = DEFAULT_MAX_PENDING_BYTES,
        block_rows: int = 2000,
        flush_s: float = 0.5,
        threaded: bool = True,
        created: float | None = None,
    ) -> None:
        if not 1 <= block_rows <= MAX_BLOCK_ROWS:
            raise ValueError(f"block_rows: must be in [1, {MAX_BLOCK_ROWS}], got {block_rows}")
        if max_bytes < 2 * _END_RESERVE:
            raise ValueError(f"max_bytes: must be at least {2 * _END_RESERVE}, got {max_bytes}")
        self.path = Path(path)
        self.state_fields = tuple(state_fields)
        self.width = len(self.state_fields)
        self.max_bytes = int(max_bytes)
        self.max_pending_bytes = int(max_pending_bytes)
        self.block_rows = int(block_rows)
        self.flush_s = float(flush_s)
        self.threaded = threaded
        header = validate(
            Header,
            {
                "source": source,
                "clock": clock,
                "state_fields": list(self.state_fields),
                "meta": _jsonable(meta or {}),
                "created": time.time() if created is None else created,
            },
            "recording",
        )
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._fh = self.path.open("wb")
            self._writer = RecordingWriter(self._fh, header)
        except OSError as exc:
            raise RecordingError(
                f"{self.path}: cannot write the recording: {exc.strerror or exc}"
            ) from None
        self.dropped: dict[str, int] = {}
        self.limit_reached = False
        self.error: str | None = None
        self.last_t = -math.inf
        self._meshes_written: set[str] = set()
        self._rows: list[np.ndarray] = []
        self._row_count = 0
        self._rows_since = time.monotonic()
        self._pending = 0
        self._lock = threading.RLock()
        self._closed = False
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._thread: threading.Thread | None = None
        if threaded:
            self._thread = threading.Thread(target=self._run, name="mmt-recorder", daemon=True)
            self._thread.start()

    # -- what callers use -----------------------------------------------------------------
    @property
    def counts(self) -> dict[str, int]:
        """Frames written so far, per kind."""
        return dict(self._writer.counts)

    @property
    def bytes_written(self) -> int:
        return self._writer.bytes

    def set_time_origin(self, time_origin: float, at: float = 0.0) -> None:
        """The clock reading at loop time 0 (state ``time_s``), measured at loop time ``at``:
        aligns the states with everything else (repeat it if the loop can fall behind)."""
        self._submit(Kind.CLOCK, {"time_origin": float(time_origin), "at": float(at)}, 64)

    def record_state(self, rows: np.ndarray) -> None:
        """State rows: ``(n,)`` :data:`~operator_client.records.STATE_DTYPE` records or
        ``(n, len(state_fields))`` floats (copied; never blocks)."""
        rows = np.asarray(rows)
        if rows.dtype.names == STATE_FIELDS and self.state_fields == STATE_FIELDS:
            matrix = state_matrix(state_records(rows))
        elif rows.dtype.names is not None:
            matrix = np.stack([rows[name] for name in self.state_fields], axis=1)
        else:
            matrix = np.asarray(rows, np.float64).reshape(-1, self.width)
        if matrix.shape[0] == 0:
            return
        self._submit(Kind.STATE, np.array(matrix, dtype="<f8", copy=True), matrix.nbytes)

    def record_message(
        self, direction: str, t: float, message: Envelope | bytes, topic: str = ""
    ) -> None:
        """One message sent (``"to_site"``, ``t`` = send time) or received (``"from_site"``,
        ``t`` = arrival) - a :class:`protocol.remote.Envelope` or its wire bytes."""
        if direction not in DIRECTIONS:
            raise ValueError(
                f"direction: must be one of {', '.join(DIRECTIONS)}, got {direction!r}"
            )
        data = message if isinstance(message, bytes) else encode_message(message)
        if len(data) > MAX_MESSAGE_BYTES:
            self.record_event(t, f"{direction} message of {len(data)} bytes not recorded", "note")
            return
        body = {"dir": direction, "t": float(t), "topic": topic, "data": bytes(data)}
        self._submit(Kind.MESSAGE, body, len(data) + 64)

    def record_object(
        self,
        t: float,
        k: int,
        name: str,
        *,
        pose: Pose | Sequence[float] | None = None,
        material: Material | Any | None = None,
        mesh: ObjectGeometry | tuple[np.ndarray, np.ndarray] | None = None,
        revision: int | None = None,
        eps: float | None = None,
        metres_per_unit: float | None = None,
    ) -> None:
        """A change of slot ``k`` of the rendered model: pose (device frame, m), material,
        mesh (a haptic geometry, or ``(vertices (n, 3) m, faces (m, 3))``), site revision;
        ``eps`` and ``metres_per_unit`` (of the mesh's surfaces) override the geometry's."""
        body: dict[str, Any] = {"t": float(t), "k": int(k), "name": str(name)}
        if pose is not None:
            body["pose"] = _pose7(pose)
        if material is not None:
            body["material"] = _material(material)
        if revision is not None:
            body["revision"] = int(revision)
        size = 256
        if mesh is not None:
            size += mesh.nbytes // 4 if isinstance(mesh, ObjectGeometry) else mesh[0].nbytes * 3
        self._submit(Kind.OBJECT, (body, mesh, (eps, metres_per_unit)), size)

    def record_truth(self, t: float, objects: SiteTruth | Iterable[TruthObject]) -> None:
        """Where the objects really are (:class:`protocol.remote.TruthObject`, site frame)."""
        items = objects.objects if isinstance(objects, SiteTruth) else list(objects)
        body = {"t": float(t), "objects": [o.model_dump() for o in items]}
        self._submit(Kind.TRUTH, body, 256 * (len(items) + 1))

    def record_event(self, t: float, text: str, level: str = "status") -> None:
        """A status line, an error or a note at time ``t``."""
        self._submit(Kind.EVENT, {"t": float(t), "level": level, "text": str(text)[:1024]}, 256)

    def close(self, summary: dict[str, Any] | None = None, t: float | None = None) -> dict:
        """Write what is queued and the END frame, close the file; returns :meth:`stats`."""
        with self._lock:
            if self._closed:
                return self.stats()
            self._closed = True
        end_t = t if t is not None else (self.last_t if math.isfinite(self.last_t) else 0.0)
        summary = _jsonable(summary or {})
        if self._thread is not None:
            self._queue.put((None, (end_t, summary)))
            self._thread.join()
        else:
            self._finish(end_t, summary)
        return self.stats()

    def stats(self) -> dict[str, Any]:
        """Path, bytes, frames per kind, records left out per kind, limit, writer error."""
        return {
            "path": str(self.path),
            "bytes": self.bytes_written,
            "counts": self.counts,
            "dropped": dict(self.dropped),
            "limit_reached": self.limit_reached,
            "error": self.error,
        }

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- the writer ----------------------------------------------------------------------------
    def _drop(self, kind: Kind, n: int = 1) -> None:
        name = kind.name.lower()
        with self._lock:
            self.dropped[name] = self.dropped.get(name, 0) + n

    def _submit(self, kind: Kind, item: Any, size: int) -> None:
        t = item.get("t") if isinstance(item, dict) else None
        if kind == Kind.OBJECT:
            t = item[0]["t"]
        if t is not None and t > self.last_t:
            self.last_t = t
        with self._lock:
            if self._closed:
                self._drop(kind)
                return
            if not self.threaded:
                self._handle(kind, item)
                return
            if self._pending + size > self.max_pending_bytes:
                self._drop(kind, item.shape[0] if kind == Kind.STATE else 1)
                return
            self._pending += size
        self._queue.put((kind, item, size))

    def _run(self) -> None:
        while True:
            try:
                entry = self._queue.get(timeout=self.flush_s)
            except queue.Empty:
                self._flush_rows(force=False)
                continue
            kind, item = entry[0], entry[1]
            if kind is None:
                self._finish(*item)
                return
            with self._lock:
                self._pending -= entry[2]
            self._handle(kind, item)

    def _handle(self, kind: Kind, item: Any) -> None:
        try:
            if kind == Kind.STATE:
                self._rows.append(item)
                self._row_count += item.shape[0]
                self._flush_rows(force=False)
            elif kind == Kind.OBJECT:
                body, mesh, (eps, metres) = item
                if mesh is not None:
                    body["mesh"] = self._write_mesh(body["name"], mesh, eps, metres)
                self._write(Kind.OBJECT, body)
            else:
                self._write(kind, item)
        except (OSError, RecordingError, ValueError) as exc:
            self._fail(kind, exc)

    def _fail(self, kind: Kind, exc: Exception) -> None:
        if self.error is None:
            self.error = f"{self.path}: {getattr(exc, 'strerror', None) or exc}"
        self._drop(kind)

    def _write(self, kind: Kind, body: dict[str, Any], n: int = 1) -> bool:
        """Write one frame unless the writer failed or the size limit is reached (then
        ``n`` records of ``kind`` are counted as left out)."""
        if kind != Kind.END and (self.error is not None or self.limit_reached):
            self._drop(kind, n)
            return False
        frame = encode_frame(kind, body)
        reserve = 0 if kind == Kind.END else _END_RESERVE
        if self._writer.bytes + len(frame) > self.max_bytes - reserve:
            self.limit_reached = True
            self._drop(kind, n)
            return False
        self._writer.write_frame(kind, frame)
        return True

    def _write_mesh(
        self, name: str, mesh: Any, eps: float | None, metres: float | None = None
    ) -> str:
        info: dict[str, Any] = {}
        if isinstance(mesh, ObjectGeometry):
            info = mesh.info
            vertices, faces = geometry_mesh(mesh)
        else:
            vertices, faces = (np.asarray(a) for a in mesh)
        digest = hashlib.blake2b(digest_size=8)
        digest.update(np.ascontiguousarray(vertices, "<f4").tobytes())
        digest.update(np.ascontiguousarray(faces, "<u4").tobytes())
        mesh_id = f"{name[:100]}-{digest.hexdigest()}"
        if mesh_id not in self._meshes_written:
            body = mesh_body(
                mesh_id,
                vertices,
                faces,
                eps=eps if eps is not None else info.get("eps"),
                error_bound=info.get("error_bound"),
                metres_per_unit=metres if metres is not None else info.get("metres_per_unit"),
            )
            if self._write(Kind.MESH, body):
                self._meshes_written.add(mesh_id)
        return mesh_id

    def _flush_rows(self, force: bool) -> None:
        if not self._rows:
            self._rows_since = time.monotonic()
            return
        # by age only from the thread: a synchronous recorder stays deterministic
        old = self.threaded and time.monotonic() - self._rows_since >= self.flush_s
        if not (force or old or self._row_count >= self.block_rows):
            return
        rows = np.concatenate(self._rows)
        self._rows, self._row_count = [], 0
        self._rows_since = time.monotonic()
        for start in range(0, rows.shape[0], self.block_rows):
            block = rows[start : start + self.block_rows]
            try:
                self._write(Kind.STATE, encode_state_block(block), block.shape[0])
            except (OSError, RecordingError) as exc:
                self._fail(Kind.STATE, exc)
        try:
            self._fh.flush()  # what was recorded survives a crash of this process
        except OSError as exc:
            self._fail(Kind.STATE, exc)

    def _finish(self, t: float, summary: dict[str, Any]) -> None:
        self._flush_rows(force=True)
        body = {
            "t": float(t),
            "counts": {**self.counts, "end": 1},
            "dropped": dict(self.dropped),
            "limit_reached": self.limit_reached,
            "summary": summary,
        }
        try:
            self._write(Kind.END, body)
        except (OSError, RecordingError):
            body["summary"] = {}
            try:
                self._write(Kind.END, body)
            except (OSError, RecordingError) as exc:
                self._fail(Kind.END, exc)
        try:
            self._fh.close()
        except OSError as exc:
            self._fail(Kind.END, exc)


def _jsonable(obj: Any) -> Any:
    """``obj`` with numpy scalars, paths and tuples made plain (msgpack-safe)."""
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, float | int | str | bool) or obj is None:
        return obj
    return str(obj)


# -- the operator client's observer ------------------------------------------------------------


def slot_name(client: Any, k: int) -> str:
    """What slot ``k`` holds: the remote object id (remote source) or the world's name."""
    slots = getattr(client.source, "slots", None)
    if slots and k < len(slots) and getattr(slots[k], "id", None):
        return str(slots[k].id)
    return client.world.objects[k].name


def slot_revision(client: Any, name: str) -> int | None:
    """The newest site revision of object ``name`` the remote link knows (None: not remote)."""
    link = getattr(client.source, "link", None)
    if link is None or not hasattr(link, "model"):
        return None
    state = link.model()[1].get(name)
    return None if state is None else int(state.revision)


class SessionRecorder:
    """Records an :class:`~operator_client.client.OperatorClient` session into a :class:`Recorder`.

    An observer of the client (``client.observers.append(SessionRecorder(rec))``):
    on the first poll after the loop got ready it records the clock origin and
    every object the world started with; then the new state rows of every poll,
    every model update the client sends to the loop, and at the end the summary.
    Times are Unix seconds (the recorder's clock "unix"). ``close_on_end``: close
    the recorder when the session ends (else its owner closes it later, e.g. after
    the site link has stopped, with :meth:`close`).
    """

    def __init__(
        self,
        recorder: Recorder,
        clock: Callable[[], float] = time.time,
        close_on_end: bool = True,
    ) -> None:
        self.recorder = recorder
        self.clock = clock
        self.close_on_end = close_on_end
        self.time_origin: float | None = None
        self.summary: dict[str, Any] = {}
        self.end_t: float | None = None
        self.sync_every_s = 0.25
        self._next_sync = 0.0
        self._drained = 0

    def _start(self, client: Any, session: Any) -> None:
        self.time_origin = self.clock() - session.elapsed_s
        rec = self.recorder
        rec.set_time_origin(self.time_origin)
        for k, obj in enumerate(client.world.objects):
            name = slot_name(client, k)
            rec.record_object(
                self.time_origin,
                k,
                name,
                pose=obj.pose,
                material=obj.material,
                mesh=obj.geometry,
                revision=slot_revision(client, name),
                eps=_scene_eps(client, k),
            )
        rec.record_event(self.time_origin, f"haptic loop ready ({session.realtime_status})")

    def _drain(self, session: Any) -> None:
        n = session.ticks.n
        if n > self._drained:
            self.recorder.record_state(session.ticks.since(self._drained))
            self._drained = n
            now = self.clock()
            if now >= self._next_sync:  # a loop that misses deadlines falls behind the clock
                self._next_sync = now + self.sync_every_s
                loop_t = float(session.ticks.rows[-1]["time_s"])
                self.recorder.set_time_origin(now - loop_t, at=loop_t)

    def on_poll(self, client: Any, session: Any) -> None:
        if self.time_origin is None:
            if not session.ready:
                return
            self._start(client, session)
        self._drain(session)

    def on_update(self, client: Any, kind: str, k: int, value: Any) -> None:
        if self.time_origin is None:
            return
        if kind not in ("mesh", "pose", "material"):
            return
        name = slot_name(client, k)
        self.recorder.record_object(
            self.clock(), k, name, revision=slot_revision(client, name), **{kind: value}
        )

    def on_end(self, client: Any, session: Any, summary: dict[str, Any]) -> None:
        if self.time_origin is None and session.ready_at is not None:
            self._start(client, session)
        self._drain(session)
        for text in session.errors:
            self.recorder.record_event(self.clock(), text, "error")
        self.summary = summary
        self.end_t = self.time_origin + session.elapsed_s if self.time_origin is not None else None
        if self.close_on_end:
            self.close()

    def close(self) -> dict[str, Any]:
        """Close the recorder with the session's summary (idempotent); returns its stats."""
        return self.recorder.close(self.summary, self.end_t)


def _scene_eps(client: Any, k: int) -> float | None:
    objects = getattr(client.scene, "objects", None)
    if objects is None or k >= len(objects):
        return None
    return float(objects[k].eps)


def fan_out(*taps: Callable[..., None] | None) -> Callable[..., None]:
    """One callable that calls each of ``taps`` (None skipped) with the same arguments."""
    live = [t for t in taps if t is not None]

    def tap(*args: Any, **kwargs: Any) -> None:
        for t in live:
            t(*args, **kwargs)

    return tap


__all__ = [
    "DEFAULT_MAX_BYTES",
    "Recorder",
    "SessionRecorder",
    "fan_out",
    "geometry_mesh",
    "slot_name",
    "slot_revision",
]
