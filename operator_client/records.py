"""The records that cross the haptic process boundary, each defined once.

Three kinds of fixed-size record travel through the shared-memory rings of
:mod:`operator_client.shm` between the client and the haptic process:

* the **state record** (:data:`STATE_DTYPE`), one per tick, loop -> client:
  timing, device position, force, proxy, safety flags. Every field is
  float64, so a record is also a plain row of :data:`STATE_WIDTH` floats
  (the column order of ``ticks.csv``; :func:`state_records` turns such rows
  back into records);
* **commands** (client -> loop) and **events** (loop -> client), both
  :data:`MESSAGE_DTYPE`: ``kind`` (a :class:`Command` or :class:`Event`),
  ``object`` (index, -1 for none), a ``text`` of at most :data:`TEXT_BYTES`
  UTF-8 bytes, and one typed payload per kind, overlaid in the same bytes
  (a C union): ``pose`` for ``SET_POSE``, ``material`` for
  ``SET_MATERIAL``, ``done`` for ``DONE``. Build them with the ``*_message``
  functions and read them with the ``read_*`` ones, never by position.

The picklable objects handed to the process at spawn (``HapticProcessConfig``)
live beside its entry point in :mod:`operator_client.loop`.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

import numpy as np

from operator_client.world import Material, Pose

# -- the state record ---------------------------------------------------------------

#: One tick of the haptic loop (loop -> client); the order is the column order of ``ticks.csv``.
STATE_DTYPE = np.dtype(
    [
        ("tick", "<f8"),  # ticks so far, this one included
        ("time_s", "<f8"),  # virtual loop time, ticks * period, s
        ("lateness_us", "<f8"),  # wake-up after the deadline, us
        ("compute_us", "<f8"),  # wake-up to force out, us
        ("x", "<f8"),  # device position, m
        ("y", "<f8"),
        ("z", "<f8"),
        ("fx", "<f8"),  # force sent to the device, N
        ("fy", "<f8"),
        ("fz", "<f8"),
        ("proxy_x", "<f8"),  # proxy centre, m
        ("proxy_y", "<f8"),
        ("proxy_z", "<f8"),
        ("flags", "<f8"),  # operator_client.safety FLAG_* bits of this tick
        ("contacts", "<f8"),  # active proxy constraints
        ("tests", "<f8"),  # triangle tests of the renderer this tick
        ("offset_n", "<f8"),  # |force offset| still being blended out, N
        ("missed", "<f8"),  # deadlines missed so far
        ("dissipated_j", "<f8"),  # energy the passivity controller dissipated so far, J
    ]
)
STATE_FIELDS: tuple[str, ...] = STATE_DTYPE.names
STATE_WIDTH = len(STATE_FIELDS)
#: Column of each field in a plain float64 row.
S = {name: i for i, name in enumerate(STATE_FIELDS)}
assert all(STATE_DTYPE[name] == np.float64 for name in STATE_FIELDS)  # rows <-> records


def state_records(rows: np.ndarray) -> np.ndarray:
    """``rows`` as ``(n,) STATE_DTYPE`` records: records as they are, or ``(n, STATE_WIDTH)``
    (or flat) float rows viewed in place when contiguous."""
    rows = np.asarray(rows)
    if rows.dtype == STATE_DTYPE:
        return rows.reshape(-1)
    floats = np.ascontiguousarray(rows, dtype=np.float64)
    if floats.size % STATE_WIDTH:
        raise ValueError(f"state rows: {floats.size} values is not a multiple of {STATE_WIDTH}")
    return floats.reshape(-1, STATE_WIDTH).view(STATE_DTYPE).reshape(-1)


def state_matrix(records: np.ndarray) -> np.ndarray:
    """``(n, STATE_WIDTH)`` float64 rows of ``records`` (a view when contiguous)."""
    recs = np.ascontiguousarray(state_records(records))
    return recs.view(np.float64).reshape(-1, STATE_WIDTH)


# -- commands and events --------------------------------------------------------------


class Command(IntEnum):
    """Message kinds client -> loop (the payload or text each one uses)."""

    STOP = 1
    ESTOP = 2
    RESET_ESTOP = 3
    SET_POSE = 4  # object, payload "pose"
    SET_MATERIAL = 5  # object, payload "material"
    SET_GEOMETRY = 6  # object, text = shared-memory segment name ("" removes the mesh)


class Event(IntEnum):
    """Message kinds loop -> client."""

    READY = 101  # text = what the real-time set-up did
    RELEASED = 102  # object, text = segment name the loop no longer reads
    STATUS = 103  # text
    ERROR = 104  # text (object, if it concerns one)
    DONE = 105  # payload "done"


TEXT_BYTES = 96

POSE_PAYLOAD = np.dtype(
    [("quaternion", "<f8", (4,)), ("translation", "<f8", (3,))]  # (w, x, y, z); m
)
MATERIAL_PAYLOAD = np.dtype(
    [
        ("stiffness", "<f8"),  # N/m
        ("damping", "<f8"),  # N s/m
        ("static_friction", "<f8"),
        ("dynamic_friction", "<f8"),
        ("force_shading", "<f8"),  # 1.0 on, 0.0 off
    ]
)
DONE_PAYLOAD = np.dtype([("ticks", "<i8"), ("missed", "<i8"), ("ring_dropped", "<i8")])
_PAYLOADS = {"pose": POSE_PAYLOAD, "material": MATERIAL_PAYLOAD, "done": DONE_PAYLOAD}
_PAYLOAD_BYTES = max(d.itemsize for d in _PAYLOADS.values())

#: Commands and events: header, one payload per kind (overlaid at offset 8), text.
MESSAGE_DTYPE = np.dtype(
    {
        "names": ["kind", "object", *_PAYLOADS, "text"],
        "formats": ["<i4", "<i4", *_PAYLOADS.values(), f"S{TEXT_BYTES}"],
        "offsets": [0, 4, *(8 for _ in _PAYLOADS), 8 + _PAYLOAD_BYTES],
        "itemsize": 8 + _PAYLOAD_BYTES + TEXT_BYTES,
    }
)


def _encode_text(text: str) -> bytes:
    """UTF-8, cut to TEXT_BYTES on a character boundary."""
    data = text.encode()
    if len(data) <= TEXT_BYTES:
        return data
    return data[:TEXT_BYTES].decode(errors="ignore").encode()


def message(kind: int, obj: int = -1, text: str = "") -> np.ndarray:
    """A zeroed message record (0-d ``MESSAGE_DTYPE``) with its header and text set."""
    rec = np.zeros((), MESSAGE_DTYPE)
    rec["kind"] = int(kind)
    rec["object"] = int(obj)
    rec["text"] = _encode_text(text)
    return rec


def message_text(rec: np.ndarray) -> str:
    """The text of a record (a ring element or a 0-d record alike)."""
    return np.asarray(rec["text"]).item().decode(errors="replace")


def pose_message(obj: int, pose: Pose) -> np.ndarray:
    """``SET_POSE`` of object ``obj`` (device frame, m)."""
    rec = message(Command.SET_POSE, obj)
    rec["pose"]["quaternion"] = pose.quaternion
    rec["pose"]["translation"] = pose.translation
    return rec


def read_pose(rec: np.ndarray) -> Pose:
    p = rec["pose"]
    return Pose.from_quaternion(p["quaternion"], p["translation"])


def material_message(obj: int, material: Material) -> np.ndarray:
    """``SET_MATERIAL`` of object ``obj``."""
    rec = message(Command.SET_MATERIAL, obj)
    m = rec["material"]
    m["stiffness"] = material.stiffness
    m["damping"] = material.damping
    m["static_friction"] = material.static_friction
    m["dynamic_friction"] = material.dynamic_friction
    m["force_shading"] = 1.0 if material.force_shading else 0.0
    return rec


def read_material(rec: np.ndarray) -> Material:
    """The material of a ``SET_MATERIAL`` record; ``ValueError`` naming the field if invalid."""
    m = rec["material"]
    return Material(
        float(m["stiffness"]),
        float(m["damping"]),
        float(m["static_friction"]),
        float(m["dynamic_friction"]),
        bool(m["force_shading"] != 0.0),
    )


@dataclass(frozen=True)
class Done:
    """What the loop reports when it stops: ticks run, deadlines missed, state records dropped."""

    ticks: int
    missed: int
    ring_dropped: int


def done_message(done: Done) -> np.ndarray:
    rec = message(Event.DONE)
    rec["done"]["ticks"] = done.ticks
    rec["done"]["missed"] = done.missed
    rec["done"]["ring_dropped"] = done.ring_dropped
    return rec


def read_done(rec: np.ndarray) -> Done:
    d = rec["done"]
    return Done(int(d["ticks"]), int(d["missed"]), int(d["ring_dropped"]))
