"""A recording read back as arrays on one time axis: what ``mmt plot`` and ``mmt replay`` use.

Time axis: *session time*, seconds of loop time (state ``time_s``; 0 when the
haptic loop got ready). Everything else in a recording is stamped on the
recording's clock and is moved onto this axis by subtracting the ``CLOCK``
records' ``time_origin``, interpolated between them (a loop that misses
deadlines falls behind the clock; the operator measures the origin every 0.25 s
when it drains the state ring, so the alignment is good to about one poll,
20 ms); 0 for a virtual clock without one.

Link delay, from the messages alone (operator and site on one clock: loopback,
or a virtual-time harness):

* **down** (site -> operator), per received message: arrival ``t`` - its ``sent``;
* **round trip**: a command's send time to the arrival of the first
  ``robot_state`` whose ``commanded`` echoes that command's position exactly
  (an upper bound: it includes up to one robot-state period and the site's poll).
"""

from __future__ import annotations

import bisect
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from protocol.recording import ObjectChange, Recording, read_recording
from protocol.remote import (
    MAX_SNAPSHOT_BYTES,
    ModelCorrection,
    OperatorCommand,
    RemoteMessageError,
    RobotState,
    TruthObject,
    decode_message,
)


@dataclass
class SlotTimeline:
    """What one slot of the rendered model held over time (changes in time order)."""

    k: int
    times: list[float] = field(default_factory=list)
    changes: list[ObjectChange] = field(default_factory=list)

    def at(self, t: float) -> dict[str, Any] | None:
        """``{"name", "pose", "mesh", "material", "revision"}`` in force at ``t`` (None before)."""
        i = bisect.bisect_right(self.times, t)
        if i == 0:
            return None
        out: dict[str, Any] = {"name": None, "pose": None, "mesh": None, "material": None}
        out["revision"] = None
        for change in self.changes[:i]:
            out["name"] = change.name
            for key in ("pose", "mesh", "material", "revision"):
                value = getattr(change, key)
                if value is not None:
                    out[key] = value
        return out


@dataclass
class SessionLog:
    """A :class:`protocol.recording.Recording` as arrays on the session-time axis."""

    recording: Recording
    origin: float
    t: np.ndarray  # (n,) state times, s
    states: np.ndarray  # (n,) structured
    robot_t: np.ndarray  # (r,) arrival of robot_state messages
    robot_position: np.ndarray  # (r, 3) m, site frame
    robot_force: np.ndarray  # (r, 3) N
    command_t: np.ndarray  # (c,)
    command_position: np.ndarray  # (c, 3)
    down_delay: dict[str, tuple[np.ndarray, np.ndarray]]  # type -> (t, delay s)
    rtt: tuple[np.ndarray, np.ndarray]  # (t, round trip s)
    corrections: list[tuple[float, str, int, str]]  # (t arrival, id, revision, reason)
    slots: dict[int, SlotTimeline]
    truth_t: np.ndarray  # (m,)
    truth: list[list[TruthObject]]
    undecodable: int = 0

    @property
    def duration_s(self) -> float:
        ends = [a[-1] for a in (self.t, self.robot_t, self.truth_t) if a.size]
        return float(max(ends)) if ends else 0.0

    def state_at(self, t: float) -> np.void | None:
        """The newest state record at or before ``t`` (None before the first)."""
        i = int(np.searchsorted(self.t, t, side="right")) - 1
        return None if i < 0 else self.states[i]

    def robot_at(self, t: float) -> np.ndarray | None:
        i = int(np.searchsorted(self.robot_t, t, side="right")) - 1
        return None if i < 0 else self.robot_position[i]

    def truth_at(self, t: float) -> list[TruthObject] | None:
        i = int(np.searchsorted(self.truth_t, t, side="right")) - 1
        return None if i < 0 else self.truth[i]

    def model_error(self) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """Object id -> (t, published-vs-true surface error, mm) from the truth records."""
        series: dict[str, tuple[list[float], list[float]]] = {}
        for t, objects in zip(self.truth_t, self.truth, strict=True):
            for o in objects:
                if o.surface_mm is not None:
                    ts, vs = series.setdefault(o.id, ([], []))
                    ts.append(float(t))
                    vs.append(o.surface_mm)
        return {k: (np.array(ts), np.array(vs)) for k, (ts, vs) in series.items()}


def _vec(rows: list, n: int = 3) -> np.ndarray:
    return np.array(rows, float).reshape(-1, n)


def session_log(recording: Recording | str | Path, salvage: bool = False) -> SessionLog:
    """Read (if a path) and index a recording (see the module docstring)."""
    rec = (
        recording
        if isinstance(recording, Recording)
        else read_recording(recording, salvage=salvage)
    )
    origin = rec.time_origin
    if origin is None:
        stamps = [m.t for m in rec.messages] + [o.t for o in rec.objects]
        origin = 0.0 if rec.header.clock == "virtual" or not stamps else min(stamps)
    clocks = sorted(rec.clocks, key=lambda c: c.at)
    readings = np.array([c.time_origin + c.at for c in clocks]) if clocks else np.zeros(1)
    origins = np.array([c.time_origin for c in clocks]) if clocks else np.array([origin])

    def session_time(c: float) -> float:
        return float(c - np.interp(c, readings, origins))

    states = rec.states
    t = states["time_s"].copy() if "time_s" in (states.dtype.names or ()) else np.zeros(0)
    robot_t, robot_pos, robot_force, robot_cmd = [], [], [], []
    command_t, command_pos = [], []
    down: dict[str, tuple[list[float], list[float]]] = {}
    corrections = []
    undecodable = 0
    for m in rec.messages:
        try:
            msg = decode_message(m.data, MAX_SNAPSHOT_BYTES)
        except RemoteMessageError:
            undecodable += 1
            continue
        ts = session_time(m.t)
        if m.dir == "from_site":
            ds = down.setdefault(msg.type, ([], []))
            ds[0].append(ts)
            ds[1].append(m.t - msg.sent)
            if isinstance(msg, RobotState):
                robot_t.append(ts)
                robot_pos.append(msg.position)
                robot_force.append(msg.force)
                robot_cmd.append(msg.commanded)
            elif isinstance(msg, ModelCorrection):
                corrections.append((ts, msg.id, msg.revision, msg.reason))
        elif isinstance(msg, OperatorCommand):
            command_t.append(ts)
            command_pos.append(msg.position)
    rtt_t, rtt = _round_trips(command_t, command_pos, robot_t, robot_cmd)
    slots: dict[int, SlotTimeline] = {}
    for change in sorted(rec.objects, key=lambda c: c.t):
        slot = slots.setdefault(change.k, SlotTimeline(change.k))
        slot.times.append(session_time(change.t))
        slot.changes.append(change)
    truth = sorted(rec.truth, key=lambda r: r.t)
    return SessionLog(
        recording=rec,
        origin=float(origin),
        t=t,
        states=states,
        robot_t=np.array(robot_t),
        robot_position=_vec(robot_pos),
        robot_force=_vec(robot_force),
        command_t=np.array(command_t),
        command_position=_vec(command_pos),
        down_delay={k: (np.array(a), np.array(b)) for k, (a, b) in down.items()},
        rtt=(np.array(rtt_t), np.array(rtt)),
        corrections=corrections,
        slots=slots,
        truth_t=np.array([session_time(r.t) for r in truth]),
        truth=[r.objects for r in truth],
        undecodable=undecodable,
    )


def _round_trips(
    command_t: list[float],
    command_pos: list[tuple[float, float, float]],
    robot_t: list[float],
    robot_cmd: list[tuple[float, float, float] | None],
) -> tuple[list[float], list[float]]:
    """(arrival time, round trip) for each command first echoed by a robot state."""
    sent: dict[tuple[float, float, float], float] = {}
    for t, p in zip(command_t, command_pos, strict=True):
        sent.setdefault(tuple(p), t)
    out_t, out = [], []
    previous = None
    for t, c in zip(robot_t, robot_cmd, strict=True):
        if c is None or c == previous:
            continue
        previous = c
        t_sent = sent.pop(tuple(c), None)
        if t_sent is not None and t >= t_sent:
            out_t.append(t)
            out.append(t - t_sent)
    return out_t, out


__all__ = ["SessionLog", "SlotTimeline", "session_log"]
