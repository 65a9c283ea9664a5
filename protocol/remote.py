"""The remote-site protocol over ZeroMQ (version 1): sockets, messages, limits, codec.

Sockets, from a base endpoint ``tcp://HOST:P`` (default P = 5560):

* **P**   ROUTER (site) - ``snapshot_request`` -> ``snapshot``, ``metrics_request`` ->
  ``metrics``; answers REQ and DEALER clients alike (the reply echoes the envelope).
* **P+1** PUB (site) - two frames, topic then message: ``model`` (``object_upsert``,
  ``object_remove``, ``model_correction``), ``robot`` (``robot_state``), ``heartbeat``;
  and, only from a simulated site started with ``--publish-truth``, ``truth``
  (``site_truth``: where the objects really are, for viewers and recordings; no
  operator subscribes to it, MMT never sees it).
* **P+2** PULL (site) - ``operator_command`` from the operator.

Every message is one msgpack map with ``type``, ``version`` (1), ``sender`` (the
site instance, e.g. ``demo/3f9a01c2``: a new one after every start), ``seq`` and
``sent`` (Unix time, seconds) plus its own fields. ``seq`` counts per stream:
the model stream (``model`` topic; a ``snapshot`` carries the model ``seq`` it
is current to, the zguide Clone pattern), the robot stream, heartbeats, and on
the operator's side its requests and commands.

Frames and units: object poses, surfaces, ``scale`` and ``eps`` are in *model
units* in the site's scene frame (``pose.orientation`` a unit quaternion
w, x, y, z; ``x_scene = position + scale * R x_object``). The robot and its
commands are in SI in the *site frame*: metres from the workspace centre
(``snapshot.workspace``: ``x_site = (x_scene - center) * metres_per_model_unit``),
m/s, N. Both sides use :class:`protocol.units.WorkspaceMapping` to convert.

Every decoder checks the byte size before parsing (:data:`LIMITS`), unpacks
with bounded containers and validates with pydantic; a message that fails is
classified (:data:`DROP_KINDS`) so peers count and drop it.
"""

from __future__ import annotations

import math
import re
from collections.abc import Collection
from dataclasses import dataclass
from typing import Annotated, Any, Literal

import msgpack
from pydantic import AfterValidator, BaseModel, ConfigDict, Field, field_validator

from protocol.codec import ProtocolError, load_msgpack, validate
from protocol.messages import PROTOCOL_VERSION, Message
from protocol.scene import NAME_PATTERN, MaterialModel, PoseModel
from protocol.surface import SurfaceModel
from protocol.units import WorkspaceMapping

DEFAULT_PORT = 5560
TOPIC_MODEL = b"model"
TOPIC_ROBOT = b"robot"
TOPIC_HEARTBEAT = b"heartbeat"
TOPIC_TRUTH = b"truth"  # opt-in, simulation only: see SiteTruth
TOPICS = (TOPIC_MODEL, TOPIC_ROBOT, TOPIC_HEARTBEAT)

#: Objects a site may publish, and surface patches per object.
MAX_SITE_OBJECTS = 4096
MAX_PATCHES = 256
#: Largest coordinate (m or model units) accepted in a robot/command message.
MAX_COORDINATE = 1e3

#: Byte limits per message type, checked before decoding (and set as MAXMSGSIZE).
LIMITS: dict[str, int] = {
    "snapshot_request": 4096,
    "metrics_request": 4096,
    "operator_command": 1024,
    "robot_state": 4096,
    "heartbeat": 64 * 1024,
    "site_truth": 1024 * 1024,
    "metrics": 64 * 1024,
    "object_remove": 4096,
    "model_correction": 64 * 1024,
    "object_upsert": 64 * 1024 * 1024,
    "snapshot": 512 * 1024 * 1024,
}
#: Inbound limits per socket (the largest message that socket may receive).
MAX_REQUEST_BYTES = LIMITS["snapshot_request"]
MAX_COMMAND_BYTES = LIMITS["operator_command"]
MAX_UPDATE_BYTES = LIMITS["object_upsert"]
MAX_SNAPSHOT_BYTES = LIMITS["snapshot"]

#: Why a message was dropped; peers count these.
DROP_KINDS = ("too_large", "malformed", "unknown_type", "unknown_version", "invalid", "unexpected")


def _finite_vec(v: tuple[float, ...]) -> tuple[float, ...]:
    if not all(math.isfinite(x) and abs(x) <= MAX_COORDINATE for x in v):
        raise ValueError(f"must be finite numbers within +-{MAX_COORDINATE:g}")
    return v


Vec3 = Annotated[tuple[float, float, float], AfterValidator(_finite_vec)]


def _time(v: float) -> float:
    if not math.isfinite(v) or v < 0:
        raise ValueError("must be a finite number of seconds >= 0")
    return v


Seconds = Annotated[float, AfterValidator(_time)]
Sender = Annotated[str, Field(min_length=1, max_length=128)]
ObjectId = Annotated[str, Field(min_length=1, max_length=64)]


class Envelope(Message):
    """Fields of every remote-site message."""

    type: str
    sender: Sender = Field(..., description="Site instance or operator name.")
    seq: int = Field(..., ge=0, le=2**63 - 1, description="Per-stream sequence number.")
    sent: Seconds = Field(..., description="Unix time at sending, seconds.")


class ObjectState(BaseModel):
    """One published object: what the site believes (model units, scene frame)."""

    model_config = ConfigDict(extra="forbid", frozen=True, arbitrary_types_allowed=True)

    id: ObjectId
    revision: int = Field(..., ge=1, description="Bumped on every change of this object.")
    surfaces: list[SurfaceModel] = Field(..., min_length=1, max_length=MAX_PATCHES)
    pose: PoseModel
    scale: float = Field(..., gt=0, le=1e3)
    material: MaterialModel
    eps: float = Field(..., gt=0, le=10.0, description="Tessellation tolerance, surface units.")
    dynamics: Literal["fixed", "free"] = "fixed"

    @field_validator("id")
    @classmethod
    def _check_id(cls, v: str) -> str:
        if not NAME_PATTERN.match(v):
            raise ValueError(f"{v!r} must be 1-64 letters, digits, '_', '-' or '.'")
        return v


# -- requests and replies on the ROUTER (P) -------------------------------------------


class SnapshotRequest(Envelope):
    type: Literal["snapshot_request"] = "snapshot_request"
    arrays: Literal["packed", "lists"] = Field(
        "packed", description="Surface arrays as raw bytes (packed) or nested lists."
    )


class Snapshot(Envelope):
    """The whole model at model ``seq`` (Clone: drop updates with seq <= this)."""

    type: Literal["snapshot"] = "snapshot"
    request_seq: int | None = Field(None, description="seq of the request answered.")
    time_s: Seconds = Field(0.0, description="Site simulation time.")
    workspace: WorkspaceMapping = Field(default_factory=WorkspaceMapping)
    tool_radius_m: float = Field(0.001, gt=0, le=0.1)
    objects: list[ObjectState] = Field(default_factory=list, max_length=MAX_SITE_OBJECTS)


class MetricsRequest(Envelope):
    type: Literal["metrics_request"] = "metrics_request"


class Metrics(Envelope):
    type: Literal["metrics"] = "metrics"
    request_seq: int | None = None
    counters: dict[str, float] = Field(default_factory=dict, max_length=256)


# -- the model topic ------------------------------------------------------------------


class ObjectUpsert(Envelope):
    """A new object, or new surfaces for a known one (replaces it whole)."""

    type: Literal["object_upsert"] = "object_upsert"
    object: ObjectState


class ObjectRemove(Envelope):
    type: Literal["object_remove"] = "object_remove"
    id: ObjectId
    revision: int = Field(..., ge=1)


class ModelCorrection(Envelope):
    """A change of an object's pose, scale and/or material estimated from contacts."""

    type: Literal["model_correction"] = "model_correction"
    id: ObjectId
    revision: int = Field(..., ge=1)
    pose: PoseModel | None = None
    scale: float | None = Field(None, gt=0, le=1e3)
    material: MaterialModel | None = None
    contacts: int = Field(0, ge=0, description="Contact samples behind the estimate.")
    residual_mm: float | None = Field(None, ge=0, description="RMS fit residual, mm.")
    reason: str = Field("", max_length=64)


# -- robot and heartbeat topics ---------------------------------------------------------


class RobotState(Envelope):
    """The robot tool tip (site frame, SI)."""

    type: Literal["robot_state"] = "robot_state"
    time_s: Seconds = Field(..., description="Site simulation time.")
    position: Vec3 = Field(..., description="Tool-tip centre, m.")
    velocity: Vec3 = Field(..., description="m/s.")
    force: Vec3 = Field(..., description="Contact force on the tool from the objects, N.")
    contact_object: ObjectId | None = Field(None, description="Object touched (truth).")
    commanded: Vec3 | None = Field(None, description="Last commanded position, m.")


class Heartbeat(Envelope):
    type: Literal["heartbeat"] = "heartbeat"
    model_seq: int = Field(..., ge=0, description="Latest model seq (a gap detector).")
    time_s: Seconds = 0.0
    objects: int = Field(0, ge=0)
    dropped: dict[str, int] = Field(default_factory=dict, max_length=32)


# -- the opt-in truth topic of a simulated site -----------------------------------------


def _optional_finite(v: float | None) -> float | None:
    if v is not None and not math.isfinite(v):
        raise ValueError("must be a finite number")
    return v


class TruthObject(BaseModel):
    """Where one object really is, and how far the published model is from it.

    Site frame, SI (the frame of robot states and commands, which is the
    operator's device frame): ``x_site = scale_m * R(orientation) x_local +
    position`` for a point ``x_local`` of the object's surfaces in their own
    (local, model) units - the same local coordinates the published surfaces
    use, so an operator mesh built at ``m`` metres per local unit sits at its
    true place under rotation ``orientation``, translation ``position`` and
    uniform scale ``scale_m / m``.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    id: ObjectId
    position: Vec3 = Field(..., description="Translation, m, site frame.")
    orientation: tuple[float, float, float, float] = Field(
        ..., description="Unit quaternion (w, x, y, z), local -> site."
    )
    scale_m: float = Field(..., gt=0, le=1e3, description="Metres per local (model) unit.")
    stiffness: float = Field(..., ge=0, le=1e7, description="True stiffness, N/m.")
    discovered: bool = Field(False, description="The site publishes a model of it.")
    surface_mm: float | None = Field(None, ge=0, description="Published vs true surface, mm.")
    pose_mm: float | None = Field(None, ge=0, description="Published vs true box corners, mm.")
    stiffness_error: float | None = Field(None, ge=0, description="|k_pub - k| / k.")

    @field_validator("orientation")
    @classmethod
    def _unit(cls, v: tuple[float, float, float, float]) -> tuple[float, float, float, float]:
        if not all(math.isfinite(x) for x in v) or abs(math.sqrt(sum(x * x for x in v)) - 1) > 1e-3:
            raise ValueError("must be a unit quaternion (w, x, y, z)")
        return v

    _finite = field_validator("surface_mm", "pose_mm", "stiffness_error")(_optional_finite)


class SiteTruth(Envelope):
    """The truth of a simulated site (topic ``truth``, opt-in; see :class:`TruthObject`)."""

    type: Literal["site_truth"] = "site_truth"
    time_s: Seconds = Field(..., description="Site simulation time.")
    model_seq: int = Field(0, ge=0, description="Model seq the errors refer to.")
    objects: list[TruthObject] = Field(default_factory=list, max_length=MAX_SITE_OBJECTS)


# -- operator -> site (P+2) ---------------------------------------------------------------


class OperatorCommand(Envelope):
    type: Literal["operator_command"] = "operator_command"
    position: Vec3 = Field(..., description="Commanded tool-tip position, m, site frame.")
    velocity: Vec3 | None = Field(None, description="m/s, optional feed-forward.")


MESSAGE_TYPES: dict[str, type[Envelope]] = {
    m.model_fields["type"].default: m
    for m in (
        SnapshotRequest,
        Snapshot,
        MetricsRequest,
        Metrics,
        ObjectUpsert,
        ObjectRemove,
        ModelCorrection,
        RobotState,
        Heartbeat,
        SiteTruth,
        OperatorCommand,
    )
}
MODEL_TYPES = frozenset({"object_upsert", "object_remove", "model_correction"})


class RemoteMessageError(ProtocolError):
    """A message was refused; ``kind`` is one of :data:`DROP_KINDS`."""


def decode_message(data: bytes, max_bytes: int, accept: Collection[str] | None = None) -> Envelope:
    """Check size, unpack (bounded), classify and validate one message.

    Raises :class:`RemoteMessageError` whose ``kind`` says why: ``too_large``
    (before any parsing), ``malformed`` (not msgpack, not a map), ``unknown_type``,
    ``unknown_version``, ``unexpected`` (a known type not accepted here) or
    ``invalid`` (a field breaks a rule; the message names it).
    """
    limit = max_bytes
    if len(data) > limit:
        raise RemoteMessageError(
            f"message is {len(data)} bytes, the limit is {limit}", kind="too_large"
        )
    try:
        obj = load_msgpack(bytes(data), limit)
    except ProtocolError as exc:
        raise RemoteMessageError(str(exc), kind="malformed") from None
    if not isinstance(obj, dict):
        raise RemoteMessageError("a message must be a msgpack map", kind="malformed")
    kind = obj.get("type")
    model = MESSAGE_TYPES.get(kind) if isinstance(kind, str) else None
    if model is None:
        shown = repr(kind)[:40]
        raise RemoteMessageError(f"type: unknown message type {shown}", "type", "unknown_type")
    version = obj.get("version")
    if version != PROTOCOL_VERSION or isinstance(version, bool):
        raise RemoteMessageError(
            f"version: unsupported protocol version {repr(version)[:20]}; this build speaks "
            f"version {PROTOCOL_VERSION}",
            "version",
            "unknown_version",
        )
    if accept is not None and kind not in accept:
        raise RemoteMessageError(f"type: {kind} is not accepted here", "type", "unexpected")
    if len(data) > LIMITS[kind]:
        raise RemoteMessageError(
            f"{kind} is {len(data)} bytes, the limit is {LIMITS[kind]}", kind="too_large"
        )
    try:
        return validate(model, obj)
    except ProtocolError as exc:
        raise RemoteMessageError(f"{kind}: {exc}", exc.field, "invalid") from None


def encode_message(message: Envelope, arrays: str = "packed") -> bytes:
    """msgpack bytes of a message; surface arrays as raw bytes or (``"lists"``) nested lists."""
    context = {"wire": "msgpack"} if arrays == "packed" else None
    obj = message.model_dump(mode="python", exclude_none=True, context=context)
    return msgpack.packb(obj, use_bin_type=True)


def encode_robot_state(
    sender: str,
    seq: int,
    sent: float,
    time_s: float,
    position: Any,
    velocity: Any,
    force: Any,
    contact_object: str | None = None,
    commanded: Any = None,
) -> bytes:
    """The bytes of a :class:`RobotState` without building the model (the 200 Hz path).

    Decodes to exactly what ``encode_message(RobotState(...))`` gives (tested).
    """
    obj: dict[str, Any] = {
        "version": PROTOCOL_VERSION,
        "type": "robot_state",
        "sender": sender,
        "seq": seq,
        "sent": sent,
        "time_s": time_s,
        "position": [float(position[0]), float(position[1]), float(position[2])],
        "velocity": [float(velocity[0]), float(velocity[1]), float(velocity[2])],
        "force": [float(force[0]), float(force[1]), float(force[2])],
    }
    if contact_object is not None:
        obj["contact_object"] = contact_object
    if commanded is not None:
        obj["commanded"] = [float(commanded[0]), float(commanded[1]), float(commanded[2])]
    return msgpack.packb(obj, use_bin_type=True)


class DropCounter:
    """Counts dropped messages by :data:`DROP_KINDS` (and keeps the last reason)."""

    def __init__(self) -> None:
        self.counts: dict[str, int] = dict.fromkeys(DROP_KINDS, 0)
        self.last = ""

    def drop(self, error: RemoteMessageError | str, kind: str | None = None) -> None:
        k = kind or getattr(error, "kind", "invalid")
        if k not in self.counts:
            k = "invalid"
        self.counts[k] += 1
        self.last = str(error)[:200]

    @property
    def total(self) -> int:
        return sum(self.counts.values())

    def as_dict(self) -> dict[str, int]:
        return dict(self.counts)


# -- endpoints ------------------------------------------------------------------------------

_TCP = re.compile(r"^tcp://(?P<host>\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9_.-]+|\*):(?P<port>\d{1,5})$")


@dataclass(frozen=True)
class SiteEndpoints:
    """The three socket endpoints of a site (base port P, P+1, P+2)."""

    snapshot: str
    updates: str
    commands: str

    @classmethod
    def from_base(cls, base: str, flag: str = "endpoint") -> SiteEndpoints:
        """``tcp://HOST:P`` -> P, P+1, P+2; ``ProtocolError`` naming ``flag`` if malformed."""
        host, port = parse_tcp(base, flag)
        if port > 65533:
            raise ProtocolError(f"{flag}: base port {port} leaves no room for P+1 and P+2")
        return cls(*(f"tcp://{host}:{port + i}" for i in range(3)))

    def connectable(self) -> SiteEndpoints:
        """The same with a wildcard host (``*``, ``0.0.0.0``) replaced by 127.0.0.1."""

        def fix(e: str) -> str:
            host, port = parse_tcp(e)
            return f"tcp://127.0.0.1:{port}" if host in ("*", "0.0.0.0") else e

        return SiteEndpoints(fix(self.snapshot), fix(self.updates), fix(self.commands))


def parse_tcp(endpoint: str, flag: str = "endpoint", allow_zero: bool = False) -> tuple[str, int]:
    """``tcp://HOST:PORT`` -> (HOST, PORT); port 0 ("any free") only with ``allow_zero``."""
    m = _TCP.match(endpoint or "")
    if m is None:
        raise ProtocolError(f"{flag}: {endpoint!r} must look like tcp://HOST:PORT", field=flag)
    port = int(m["port"])
    if not (1 <= port <= 65535 or (allow_zero and port == 0)):
        raise ProtocolError(f"{flag}: port {port} must be in [1, 65535]", field=flag)
    return m["host"], port


__all__ = [
    "DEFAULT_PORT",
    "DROP_KINDS",
    "LIMITS",
    "MAX_COMMAND_BYTES",
    "MAX_REQUEST_BYTES",
    "MAX_SNAPSHOT_BYTES",
    "MAX_UPDATE_BYTES",
    "MESSAGE_TYPES",
    "MODEL_TYPES",
    "TOPICS",
    "TOPIC_HEARTBEAT",
    "TOPIC_MODEL",
    "TOPIC_ROBOT",
    "TOPIC_TRUTH",
    "DropCounter",
    "Envelope",
    "Heartbeat",
    "Metrics",
    "MetricsRequest",
    "ModelCorrection",
    "ObjectRemove",
    "ObjectState",
    "ObjectUpsert",
    "OperatorCommand",
    "RemoteMessageError",
    "RobotState",
    "SiteEndpoints",
    "SiteTruth",
    "Snapshot",
    "SnapshotRequest",
    "TruthObject",
    "decode_message",
    "encode_message",
    "encode_robot_state",
    "parse_tcp",
]
