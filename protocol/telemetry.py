"""The operator client's telemetry stream (version 1): what a live viewer subscribes to.

The operator client (``mmt operator --telemetry tcp://127.0.0.1:0``) binds a
ZeroMQ **XPUB** on 127.0.0.1 and publishes, two frames per message (topic,
msgpack map), downsampled from the 1 kHz loop and decoupled from it:

* ``state`` - :class:`TelemetryState`, about 60 per second: the newest tick
  (device, proxy, force, flags) with the window's worst lateness, and the
  newest remote robot position;
* ``object`` - :class:`TelemetryObject` on every model update put into the loop
  (pose, stiffness, a new mesh); all objects, meshes included, are published
  again whenever a subscriber subscribes to ``object`` (XPUB sees it join), so
  a viewer started late gets the whole scene;
* ``link`` - :class:`TelemetryLink`, a few per second: site -> operator delay,
  round trip, corrections received;
* ``truth`` - :class:`protocol.remote.SiteTruth` as the site sent it, when the
  operator subscribes to a simulated site's truth (``--site-truth``).

Frames: device frame, SI (m, N, s); ``t`` is loop time (s since the loop got
ready). Meshes are :func:`protocol.recording.mesh_body` maps (float32
vertices in metres in the object frame, uint32 faces), the recording's format.
Every decoder checks the size first (:data:`LIMITS`) and validates with pydantic.
"""

from __future__ import annotations

import math
from typing import Annotated, Any, Literal

from pydantic import AfterValidator, Field, field_validator

from protocol.codec import ProtocolError, load_msgpack, validate
from protocol.messages import PROTOCOL_VERSION, Message
from protocol.recording import MeshRecord, decode_mesh
from protocol.remote import LIMITS as REMOTE_LIMITS
from protocol.remote import SiteTruth, Vec3

TOPIC_STATE = b"state"
TOPIC_OBJECT = b"object"
TOPIC_LINK = b"link"
TOPIC_TRUTH = b"truth"
TOPICS = (TOPIC_STATE, TOPIC_OBJECT, TOPIC_LINK, TOPIC_TRUTH)

LIMITS: dict[str, int] = {
    "telemetry_state": 4096,
    "telemetry_link": 4096,
    "telemetry_object": 256 * 1024 * 1024,
    "site_truth": REMOTE_LIMITS["site_truth"],
}
#: The largest message a telemetry subscriber accepts (its socket's MAXMSGSIZE).
MAX_TELEMETRY_BYTES = max(LIMITS.values())


def _finite(v: float | None) -> float | None:
    if v is not None and not math.isfinite(v):
        raise ValueError("must be a finite number")
    return v


Finite = Annotated[float, AfterValidator(_finite)]


class TelemetryState(Message):
    type: Literal["telemetry_state"] = "telemetry_state"
    seq: int = Field(..., ge=0)
    t: Finite = Field(..., description="Loop time of the newest tick, s.")
    ticks: int = Field(..., ge=0)
    device: Vec3
    proxy: Vec3
    force: Vec3
    flags: int = Field(0, ge=0, le=2**31)
    contacts: int = Field(0, ge=0, le=1024)
    lateness_max_us: Finite = Field(0.0, ge=0, description="Worst lateness since the last one.")
    lateness_p50_us: Finite = Field(0.0, ge=0)
    missed: int = Field(0, ge=0)
    robot: Vec3 | None = Field(None, description="Newest remote robot position, m.")
    robot_force: Vec3 | None = Field(None, description="Newest remote contact force, N.")


class TelemetryObject(Message):
    type: Literal["telemetry_object"] = "telemetry_object"
    seq: int = Field(..., ge=0)
    t: Finite
    k: int = Field(..., ge=0, lt=4096)
    name: str = Field(..., min_length=1, max_length=128)
    pose: tuple[Finite, Finite, Finite, Finite, Finite, Finite, Finite] | None = Field(
        None, description="qw, qx, qy, qz, tx, ty, tz (device frame, m)."
    )
    stiffness: Finite | None = Field(None, ge=0)
    revision: int | None = Field(None, ge=0)
    mesh: dict[str, Any] | None = Field(None, description="protocol.recording.mesh_body")

    @field_validator("mesh")
    @classmethod
    def _mesh(cls, v: dict[str, Any] | None) -> dict[str, Any] | None:
        if v is not None:
            decode_mesh(v)
        return v

    def mesh_record(self) -> MeshRecord | None:
        return None if self.mesh is None else decode_mesh(self.mesh)


class TelemetryLink(Message):
    type: Literal["telemetry_link"] = "telemetry_link"
    seq: int = Field(..., ge=0)
    t: Finite
    down_delay_ms: Finite | None = Field(None, ge=0, description="Median since the last one.")
    rtt_ms: Finite | None = Field(None, ge=0, description="Newest command-echo round trip.")
    corrections: int = Field(0, ge=0, description="model_correction messages received.")
    messages: int = Field(0, ge=0, description="Site messages received so far.")


TELEMETRY_TYPES = {
    "telemetry_state": TelemetryState,
    "telemetry_object": TelemetryObject,
    "telemetry_link": TelemetryLink,
    "site_truth": SiteTruth,
}


def decode_telemetry(data: bytes) -> TelemetryState | TelemetryObject | TelemetryLink | SiteTruth:
    """Size-check, unpack and validate one telemetry message; :class:`ProtocolError` if bad."""
    if len(data) > MAX_TELEMETRY_BYTES:
        raise ProtocolError(
            f"telemetry message is {len(data)} bytes, the limit is {MAX_TELEMETRY_BYTES}",
            kind="too_large",
        )
    obj = load_msgpack(bytes(data), MAX_TELEMETRY_BYTES)
    kind = obj.get("type") if isinstance(obj, dict) else None
    model = TELEMETRY_TYPES.get(kind) if isinstance(kind, str) else None
    if model is None:
        raise ProtocolError(f"type: unknown telemetry message type {repr(kind)[:40]}", "type")
    if obj.get("version") != PROTOCOL_VERSION:
        raise ProtocolError(f"version: unsupported version {repr(obj.get('version'))[:20]}")
    if len(data) > LIMITS[kind]:
        raise ProtocolError(
            f"{kind} is {len(data)} bytes, the limit is {LIMITS[kind]}", kind="too_large"
        )
    return validate(model, obj, kind)


__all__ = [
    "LIMITS",
    "MAX_TELEMETRY_BYTES",
    "TOPICS",
    "TOPIC_LINK",
    "TOPIC_OBJECT",
    "TOPIC_STATE",
    "TOPIC_TRUTH",
    "TelemetryLink",
    "TelemetryObject",
    "TelemetryState",
    "decode_telemetry",
]
