"""The session recording file (``.mmtrec``, format version 1), defined once.

A recording holds, at full rate, what one session did: the haptic loop's state
records (every tick), the messages each way between operator and remote site,
the model the loop rendered (object poses, materials and meshes as they were put
into the loop), the simulation's truth when the site publishes it, and events.

Why a msgpack stream and not Parquet: a recording is appended to while the
session runs, by a thread, in many small mixed records; a length-prefixed stream
needs no new dependency, is readable up to the last whole frame after a crash,
and carries the wire messages as the bytes they were.

Layout::

    preamble   8 bytes   b"MMTREC" + format version (uint16, little-endian)
    frame      9 bytes   payload length (uint32 LE), CRC-32 of the payload (uint32 LE),
                         kind (uint8, :class:`Kind`)
               payload   one msgpack map (the kind's body, below)
    ...                  the first frame is HEADER; the last one, END, is missing only
                         if the writer died (the file is then *incomplete*, not bad)

Bodies (field: type; times ``t`` are seconds on the recording's *clock*: Unix
time for live sessions, virtual time for virtual-time experiments; ``CLOCK``
says which clock reading is loop time 0):

* ``HEADER`` - ``format`` "mmt-recording", ``version``, ``created`` (Unix s),
  ``source`` (who recorded: "operator", "experiment", "demo", ...), ``clock``
  ("unix" | "virtual"), ``state_fields`` (the names of the state columns, all
  float64; :data:`operator_client.records.STATE_DTYPE` for the operator), ``meta``.
* ``STATE`` - ``n`` rows of the state columns: ``codec`` "shuffle-zlib" (the
  column-major bytes of the rows, byte-transposed per column, zlib) or "raw"
  (row-major little-endian float64), ``data``.
* ``MESSAGE`` - ``dir`` "to_site" | "from_site", ``t`` (sent, resp. received),
  ``topic`` (the PUB topic, "" for replies and commands), ``data`` (the message's
  wire bytes, :mod:`protocol.remote`).
* ``OBJECT`` - a change of the model the loop renders: ``t``, ``k`` (slot),
  ``name``, optional ``pose`` [qw, qx, qy, qz, tx, ty, tz] (device frame, m),
  ``material`` (:class:`protocol.scene.MaterialModel` fields), ``mesh`` (a MESH
  id), ``revision`` (the site's revision, when known).
* ``MESH`` - ``id``, ``vertices`` (float32 bytes, (n, 3), metres, object frame),
  ``faces`` (uint32 bytes, (m, 3)), ``n_vertices``, ``n_faces``, optional ``eps``,
  ``error_bound``, ``metres_per_unit``.
* ``TRUTH`` - ``t``, ``objects``: :class:`protocol.remote.TruthObject` maps.
* ``CLOCK`` - ``time_origin``: the clock reading at loop time 0 (state ``time_s``),
  as measured at loop time ``at``; repeated while the session runs, because a
  loop that misses deadlines falls behind the clock (readers interpolate).
* ``EVENT`` - ``t``, ``level`` "status" | "error" | "note", ``text``.
* ``END`` - ``t``, ``counts`` and ``dropped`` (frames per kind written / left out),
  ``limit_reached`` (the size limit stopped full-rate records), ``summary``.

Every frame is size-checked against :data:`FRAME_LIMITS` before it is read,
its CRC checked before it is parsed, its body validated; state blocks inflate
to exactly ``n`` rows or are refused. :func:`read_recording` raises
:class:`RecordingError`, one line naming the file, the byte offset and what is
wrong; with ``salvage=True`` it keeps everything before a bad or cut frame.
"""

from __future__ import annotations

import math
import struct
import time
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from enum import IntEnum
from pathlib import Path
from typing import Any, BinaryIO, Literal

import msgpack
import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator

from protocol.codec import ProtocolError, load_msgpack, validate
from protocol.remote import TruthObject
from protocol.scene import MaterialModel

MAGIC = b"MMTREC"
FORMAT_VERSION = 1
PREAMBLE = MAGIC + struct.pack("<H", FORMAT_VERSION)
FRAME_HEAD = struct.Struct("<IIB")  # payload length, CRC-32, kind
FORMAT_NAME = "mmt-recording"
SUFFIX = ".mmtrec"

#: Rows of one STATE frame, at most; columns of a state row, at most.
MAX_BLOCK_ROWS = 1 << 16
MAX_STATE_FIELDS = 64
#: Objects (slots) a recording may name.
MAX_OBJECTS = 4096
#: Largest file :func:`read_recording` opens by default (a 1 kHz hour is about 0.3 GiB).
DEFAULT_MAX_FILE_BYTES = 8 * 1024**3


class Kind(IntEnum):
    """Frame kinds (the byte after the CRC)."""

    HEADER = 1
    STATE = 2
    MESSAGE = 3
    OBJECT = 4
    MESH = 5
    TRUTH = 6
    CLOCK = 7
    EVENT = 8
    END = 9


#: Largest payload of each kind, checked before the payload is read.
FRAME_LIMITS: dict[Kind, int] = {
    Kind.HEADER: 1024 * 1024,
    Kind.STATE: MAX_BLOCK_ROWS * MAX_STATE_FIELDS * 8 + 4096,
    Kind.MESSAGE: 64 * 1024 * 1024 + 4096,
    Kind.OBJECT: 64 * 1024,
    Kind.MESH: 256 * 1024 * 1024,
    Kind.TRUTH: 2 * 1024 * 1024,
    Kind.CLOCK: 4096,
    Kind.EVENT: 64 * 1024,
    Kind.END: 1024 * 1024,
}
#: Largest message (wire bytes) a MESSAGE frame holds; a larger one is recorded as an EVENT.
MAX_MESSAGE_BYTES = 64 * 1024 * 1024

DIRECTIONS = ("to_site", "from_site")


class RecordingError(ProtocolError):
    """A recording could not be read or written; the message is one line."""


# -- bodies -----------------------------------------------------------------------------


class _Body(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


def _finite(v: float) -> float:
    if not math.isfinite(v):
        raise ValueError("must be a finite number")
    return v


class Header(_Body):
    format: Literal["mmt-recording"] = FORMAT_NAME
    version: int = FORMAT_VERSION
    created: float = Field(default_factory=time.time)
    source: str = Field("operator", max_length=64)
    clock: Literal["unix", "virtual"] = "unix"
    state_fields: list[str] = Field(..., min_length=1, max_length=MAX_STATE_FIELDS)
    meta: dict[str, Any] = Field(default_factory=dict)

    @field_validator("version")
    @classmethod
    def _version(cls, v: int) -> int:
        if v != FORMAT_VERSION:
            raise ValueError(f"recording format version {v}; this build reads {FORMAT_VERSION}")
        return v

    @field_validator("state_fields")
    @classmethod
    def _fields(cls, v: list[str]) -> list[str]:
        if len(set(v)) != len(v) or not all(0 < len(x) <= 64 for x in v):
            raise ValueError("must be unique names of 1-64 characters")
        return v


class ObjectChange(_Body):
    t: float
    k: int = Field(..., ge=0, lt=MAX_OBJECTS)
    name: str = Field(..., max_length=128)
    pose: tuple[float, float, float, float, float, float, float] | None = None
    material: MaterialModel | None = None
    mesh: str | None = Field(None, max_length=128)
    revision: int | None = Field(None, ge=0)

    _t = field_validator("t")(_finite)

    @field_validator("pose")
    @classmethod
    def _pose(cls, v: tuple[float, ...] | None) -> tuple[float, ...] | None:
        if v is not None and not all(math.isfinite(x) for x in v):
            raise ValueError("must be 7 finite numbers (qw, qx, qy, qz, tx, ty, tz)")
        return v


class Truth(_Body):
    t: float
    objects: list[TruthObject] = Field(default_factory=list, max_length=MAX_OBJECTS)

    _t = field_validator("t")(_finite)


class Clock(_Body):
    time_origin: float
    at: float = Field(0.0, ge=0, description="Loop time of the measurement, s.")

    _t = field_validator("time_origin", "at")(_finite)


class Event(_Body):
    t: float
    level: Literal["status", "error", "note"] = "status"
    text: str = Field(..., max_length=1024)

    _t = field_validator("t")(_finite)


class End(_Body):
    t: float
    counts: dict[str, int] = Field(default_factory=dict, max_length=32)
    dropped: dict[str, int] = Field(default_factory=dict, max_length=32)
    limit_reached: bool = False
    summary: dict[str, Any] = Field(default_factory=dict)


@dataclass(frozen=True)
class MessageRecord:
    """One message as recorded: direction, time, PUB topic, wire bytes."""

    dir: str
    t: float
    topic: str
    data: bytes


@dataclass(frozen=True)
class MeshRecord:
    """A mesh the loop rendered: ``vertices (n, 3) float32`` m (object frame),
    ``faces (m, 3) uint32``."""

    id: str
    vertices: np.ndarray
    faces: np.ndarray
    eps: float | None = None
    error_bound: float | None = None
    metres_per_unit: float | None = None


# -- encoding ---------------------------------------------------------------------------


def encode_frame(kind: Kind, body: dict[str, Any]) -> bytes:
    """One frame: head + msgpack ``body``; :class:`RecordingError` if over its kind's limit."""
    payload = msgpack.packb(body, use_bin_type=True)
    if len(payload) > FRAME_LIMITS[kind]:
        raise RecordingError(
            f"{kind.name.lower()} record is {len(payload)} bytes, the limit is {FRAME_LIMITS[kind]}"
        )
    return FRAME_HEAD.pack(len(payload), zlib.crc32(payload), int(kind)) + payload


def encode_state_block(rows: np.ndarray, codec: str = "shuffle-zlib", level: int = 1) -> dict:
    """The STATE body of ``rows (n, w) float64`` (1 <= n <= MAX_BLOCK_ROWS).

    "shuffle-zlib" stores column by column with each value's 8 bytes transposed
    (all the sign/exponent bytes of a column together, then the next byte, ...):
    slowly changing columns then compress several times better than row bytes.
    """
    a = np.ascontiguousarray(rows, dtype="<f8")
    if a.ndim != 2 or not 1 <= a.shape[0] <= MAX_BLOCK_ROWS or a.shape[1] > MAX_STATE_FIELDS:
        raise RecordingError(
            f"state block: rows must be (n, w) with 1 <= n <= {MAX_BLOCK_ROWS} and "
            f"w <= {MAX_STATE_FIELDS}, got {list(a.shape)}"
        )
    n = a.shape[0]
    if codec == "raw":
        return {"n": n, "codec": "raw", "data": a.tobytes()}
    if codec != "shuffle-zlib":
        raise RecordingError(f"state block: unknown codec {codec!r}")
    shuffled = np.ascontiguousarray(a.T).view(np.uint8).reshape(a.shape[1], n, 8)
    data = zlib.compress(np.ascontiguousarray(shuffled.transpose(0, 2, 1)).tobytes(), level)
    return {"n": n, "codec": "shuffle-zlib", "data": data}


def decode_state_block(body: Any, width: int) -> np.ndarray:
    """``(n, width) float64`` rows of a STATE body; ``ValueError`` naming what is wrong."""
    if not isinstance(body, dict) or set(body) != {"n", "codec", "data"}:
        raise ValueError("state: expected the fields n, codec, data")
    n, codec, data = body["n"], body["codec"], body["data"]
    if not isinstance(n, int) or isinstance(n, bool) or not 1 <= n <= MAX_BLOCK_ROWS:
        raise ValueError(f"state: n must be an integer in [1, {MAX_BLOCK_ROWS}], got {n!r}")
    if not isinstance(data, bytes):
        raise ValueError("state: data must be bytes")
    size = n * width * 8
    if codec == "raw":
        raw = data
    elif codec == "shuffle-zlib":
        inflater = zlib.decompressobj()
        try:
            raw = inflater.decompress(data, size)
        except zlib.error as exc:
            raise ValueError(f"state: corrupt zlib data ({exc})") from None
        if inflater.unconsumed_tail:
            raise ValueError(f"state: data inflates past {n} rows of {width} values")
    else:
        raise ValueError(f"state: unknown codec {str(codec)[:20]!r}")
    if len(raw) != size:
        raise ValueError(f"state: {len(raw)} bytes for {n} rows of {width} values ({size})")
    if codec == "raw":
        return np.frombuffer(raw, "<f8").reshape(n, width).copy()
    cols = np.frombuffer(raw, np.uint8).reshape(width, 8, n).transpose(0, 2, 1)
    return np.ascontiguousarray(cols).view("<f8").reshape(width, n).T.copy()


def mesh_body(
    mesh_id: str,
    vertices: np.ndarray,
    faces: np.ndarray,
    eps: float | None = None,
    error_bound: float | None = None,
    metres_per_unit: float | None = None,
) -> dict[str, Any]:
    """The MESH body of ``vertices (n, 3)`` (m, object frame) and ``faces (m, 3)``."""
    v = np.ascontiguousarray(vertices, "<f4")
    f = np.ascontiguousarray(faces, "<u4")
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3:
        raise RecordingError(f"mesh {mesh_id}: vertices must be (n, 3) and faces (m, 3)")
    body: dict[str, Any] = {
        "id": mesh_id,
        "n_vertices": int(v.shape[0]),
        "n_faces": int(f.shape[0]),
        "vertices": v.tobytes(),
        "faces": f.tobytes(),
    }
    for key, value in (
        ("eps", eps),
        ("error_bound", error_bound),
        ("metres_per_unit", metres_per_unit),
    ):
        if value is not None:
            body[key] = float(value)
    return body


def decode_mesh(body: Any) -> MeshRecord:
    """A MESH body as a :class:`MeshRecord`; ``ValueError`` naming what is wrong."""
    if not isinstance(body, dict):
        raise ValueError("mesh: expected a map")
    mesh_id = body.get("id")
    if not isinstance(mesh_id, str) or not 0 < len(mesh_id) <= 128:
        raise ValueError("mesh: id must be a string of 1-128 characters")
    n, m = body.get("n_vertices"), body.get("n_faces")
    v, f = body.get("vertices"), body.get("faces")
    for name, count in (("n_vertices", n), ("n_faces", m)):
        if not isinstance(count, int) or isinstance(count, bool) or count < 0:
            raise ValueError(f"mesh {mesh_id}: {name} must be an integer >= 0")
    if not isinstance(v, bytes) or len(v) != n * 12:
        raise ValueError(f"mesh {mesh_id}: vertices must be {n} x 3 float32 ({n * 12} bytes)")
    if not isinstance(f, bytes) or len(f) != m * 12:
        raise ValueError(f"mesh {mesh_id}: faces must be {m} x 3 uint32 ({m * 12} bytes)")
    faces = np.frombuffer(f, "<u4").reshape(m, 3)
    if m and int(faces.max()) >= n:
        raise ValueError(f"mesh {mesh_id}: a face index is >= n_vertices ({n})")
    extras = {}
    for key in ("eps", "error_bound", "metres_per_unit"):
        value = body.get(key)
        if value is not None and not (isinstance(value, float | int) and math.isfinite(value)):
            raise ValueError(f"mesh {mesh_id}: {key} must be a finite number")
        extras[key] = None if value is None else float(value)
    unknown = set(body) - {"id", "n_vertices", "n_faces", "vertices", "faces", *extras}
    if unknown:
        raise ValueError(f"mesh {mesh_id}: unknown fields {sorted(unknown)}")
    return MeshRecord(mesh_id, np.frombuffer(v, "<f4").reshape(n, 3), faces, **extras)


def decode_message_record(body: Any) -> MessageRecord:
    if not isinstance(body, dict) or set(body) != {"dir", "t", "topic", "data"}:
        raise ValueError("message: expected the fields dir, t, topic, data")
    d, t, topic, data = body["dir"], body["t"], body["topic"], body["data"]
    if d not in DIRECTIONS:
        raise ValueError(f"message: dir must be one of {', '.join(DIRECTIONS)}")
    if not isinstance(t, float | int) or isinstance(t, bool) or not math.isfinite(t):
        raise ValueError("message: t must be a finite number")
    if not isinstance(topic, str) or len(topic) > 64:
        raise ValueError("message: topic must be a string of at most 64 characters")
    if not isinstance(data, bytes) or len(data) > MAX_MESSAGE_BYTES:
        raise ValueError(f"message: data must be at most {MAX_MESSAGE_BYTES} bytes")
    return MessageRecord(d, float(t), topic, data)


class RecordingWriter:
    """Writes frames to a binary file, synchronously (the threaded writer is
    :class:`operator_client.recording.Recorder`); counts bytes and frames per kind."""

    def __init__(self, fh: BinaryIO, header: Header) -> None:
        self.fh = fh
        self.bytes = 0
        self.counts: dict[str, int] = {}
        self.header = header
        self._write_raw(PREAMBLE)
        self.write(Kind.HEADER, header.model_dump(mode="json"))

    def _write_raw(self, data: bytes) -> None:
        self.fh.write(data)
        self.bytes += len(data)

    def write(self, kind: Kind, body: dict[str, Any]) -> int:
        """Write one frame; returns its size in bytes."""
        return self.write_frame(kind, encode_frame(kind, body))

    def write_frame(self, kind: Kind, frame: bytes) -> int:
        """Write a frame made by :func:`encode_frame` (of kind ``kind``)."""
        self._write_raw(frame)
        name = kind.name.lower()
        self.counts[name] = self.counts.get(name, 0) + 1
        return len(frame)


# -- reading ------------------------------------------------------------------------------


@dataclass(frozen=True)
class Frame:
    kind: Kind
    offset: int  # of the frame head in the file
    body: Any


def _read_exact(fh: BinaryIO, n: int) -> bytes:
    data = fh.read(n)
    return data if data is not None else b""


def iter_frames(path: str | Path, max_bytes: int = DEFAULT_MAX_FILE_BYTES) -> Iterator[Frame]:
    """Frames of a recording in file order (bodies unpacked, not validated).

    Raises :class:`RecordingError` (one line: path, byte offset, what) on a file
    that is not a recording, of another version, larger than ``max_bytes``,
    truncated, or with a frame over its limit, a bad CRC or an unknown kind.
    """
    p = Path(path)
    try:
        size = p.stat().st_size
        fh = p.open("rb")
    except OSError as exc:
        raise RecordingError(f"{p}: cannot read the recording: {exc.strerror or exc}") from None
    if size > max_bytes:
        fh.close()
        raise RecordingError(f"{p}: file is {size} bytes, the limit is {max_bytes}")
    with fh:
        pre = _read_exact(fh, len(PREAMBLE))
        if len(pre) < len(MAGIC) or pre[: len(MAGIC)] != MAGIC:
            raise RecordingError(f"{p}: not an mmt recording (no {MAGIC.decode()} preamble)")
        if len(pre) < len(PREAMBLE):
            raise RecordingError(f"{p}: truncated at byte {len(pre)} (in the preamble)")
        (version,) = struct.unpack("<H", pre[len(MAGIC) :])
        if version != FORMAT_VERSION:
            raise RecordingError(
                f"{p}: recording format version {version}; this build reads {FORMAT_VERSION}"
            )
        offset = len(PREAMBLE)
        index = 0
        while True:
            head = _read_exact(fh, FRAME_HEAD.size)
            if not head:
                return
            if len(head) < FRAME_HEAD.size:
                raise RecordingError(
                    f"{p}: truncated at byte {offset} (frame {index}: {len(head)} of "
                    f"{FRAME_HEAD.size} head bytes)"
                )
            length, crc, kind_value = FRAME_HEAD.unpack(head)
            try:
                kind = Kind(kind_value)
            except ValueError:
                raise RecordingError(
                    f"{p}: corrupt at byte {offset} (frame {index}: unknown kind {kind_value})"
                ) from None
            if length > FRAME_LIMITS[kind]:
                raise RecordingError(
                    f"{p}: frame {index} at byte {offset} ({kind.name.lower()}) is {length} "
                    f"bytes, the limit is {FRAME_LIMITS[kind]}"
                )
            payload = _read_exact(fh, length)
            if len(payload) < length:
                raise RecordingError(
                    f"{p}: truncated at byte {offset} (frame {index}, {kind.name.lower()}: "
                    f"{len(payload)} of {length} bytes)"
                )
            if zlib.crc32(payload) != crc:
                raise RecordingError(
                    f"{p}: corrupt at byte {offset} (frame {index}, {kind.name.lower()}: "
                    "CRC mismatch)"
                )
            try:
                body = load_msgpack(payload, FRAME_LIMITS[kind])
            except ProtocolError as exc:
                raise RecordingError(f"{p}: frame {index} at byte {offset}: {exc}") from None
            yield Frame(kind, offset, body)
            offset += FRAME_HEAD.size + length
            index += 1


@dataclass
class Recording:
    """A recording in memory (see the module docstring for each part).

    ``states`` is ``(n,)`` structured float64 records with the header's
    ``state_fields``; ``complete`` is False when END is missing (the writer
    died) or the file was salvaged (``error`` then says what stopped reading).
    """

    path: Path
    header: Header
    states: np.ndarray
    messages: list[MessageRecord] = field(default_factory=list)
    objects: list[ObjectChange] = field(default_factory=list)
    meshes: dict[str, MeshRecord] = field(default_factory=dict)
    truth: list[Truth] = field(default_factory=list)
    events: list[Event] = field(default_factory=list)
    clocks: list[Clock] = field(default_factory=list)
    time_origin: float | None = None  # of the first CLOCK record
    end: End | None = None
    complete: bool = False
    error: str | None = None

    @property
    def state_fields(self) -> list[str]:
        return list(self.header.state_fields)

    @property
    def duration_s(self) -> float:
        """Seconds of loop time covered by the state records (0 if none)."""
        if self.states.shape[0] == 0 or "time_s" not in self.states.dtype.names:
            return 0.0
        return float(self.states["time_s"][-1] - self.states["time_s"][0])


def _body_error(p: Path, frame: Frame, index: int, exc: Exception) -> RecordingError:
    return RecordingError(
        f"{p}: frame {index} at byte {frame.offset} ({frame.kind.name.lower()}): {exc}"
    )


def read_recording(
    path: str | Path, *, salvage: bool = False, max_bytes: int = DEFAULT_MAX_FILE_BYTES
) -> Recording:
    """Read and check a whole recording (see the module docstring).

    ``salvage``: keep what was read before a truncated or corrupt frame (the
    error is in :attr:`Recording.error`) instead of raising. A file that is not
    a recording, of another version or over ``max_bytes`` raises either way.
    """
    p = Path(path)
    header: Header | None = None
    blocks: list[np.ndarray] = []
    rec: Recording | None = None
    index = 0
    frames = iter_frames(p, max_bytes)
    try:
        for index, frame in enumerate(frames):
            if header is None:
                if frame.kind != Kind.HEADER:
                    raise RecordingError(f"{p}: the first frame is not a header")
                try:
                    header = validate(Header, frame.body, "header")
                except ProtocolError as exc:
                    raise _body_error(p, frame, index, exc) from None
                dtype = np.dtype([(name, "<f8") for name in header.state_fields])
                rec = Recording(p, header, np.empty(0, dtype))
                continue
            if rec.end is not None:
                raise RecordingError(f"{p}: frame {index} at byte {frame.offset} after the end")
            try:
                _add(rec, frame, blocks)
            except (ValueError, ProtocolError) as exc:
                raise _body_error(p, frame, index, exc) from None
    except RecordingError as exc:
        if not salvage or rec is None:
            raise
        rec.error = str(exc)
    if rec is None:
        raise RecordingError(f"{p}: no header (the file ends after the preamble)")
    if blocks:
        rows = np.concatenate(blocks)
        rec.states = np.ascontiguousarray(rows).view(rec.states.dtype).reshape(-1)
    rec.complete = rec.end is not None and rec.error is None
    return rec


def _add(rec: Recording, frame: Frame, blocks: list[np.ndarray]) -> None:
    kind, body = frame.kind, frame.body
    if kind == Kind.STATE:
        blocks.append(decode_state_block(body, len(rec.header.state_fields)))
    elif kind == Kind.MESSAGE:
        rec.messages.append(decode_message_record(body))
    elif kind == Kind.OBJECT:
        rec.objects.append(validate(ObjectChange, body))
    elif kind == Kind.MESH:
        mesh = decode_mesh(body)
        rec.meshes[mesh.id] = mesh
    elif kind == Kind.TRUTH:
        rec.truth.append(validate(Truth, body))
    elif kind == Kind.CLOCK:
        clock = validate(Clock, body)
        rec.clocks.append(clock)
        if rec.time_origin is None:
            rec.time_origin = clock.time_origin
    elif kind == Kind.EVENT:
        rec.events.append(validate(Event, body))
    elif kind == Kind.END:
        rec.end = validate(End, body)
    elif kind == Kind.HEADER:
        raise ValueError("a second header")


__all__ = [
    "DEFAULT_MAX_FILE_BYTES",
    "DIRECTIONS",
    "FORMAT_VERSION",
    "FRAME_LIMITS",
    "MAX_BLOCK_ROWS",
    "SUFFIX",
    "Clock",
    "End",
    "Event",
    "Frame",
    "Header",
    "Kind",
    "MeshRecord",
    "MessageRecord",
    "ObjectChange",
    "Recording",
    "RecordingError",
    "RecordingWriter",
    "Truth",
    "decode_mesh",
    "decode_state_block",
    "encode_frame",
    "encode_state_block",
    "iter_frames",
    "mesh_body",
    "read_recording",
]
