"""One haptic session: the haptic process with its rings and shared meshes, start to teardown.

:class:`HapticSession` is the one place that runs the haptic process
(:func:`operator_client.loop.haptic_main`) for a :class:`~operator_client.world.World`
and a device. Everything that drives the loop uses it: the operator client
(``mmt operator``), ``mmt bench haptics`` and, later, the remote-site client
and the Falcon tools. It

1. creates the rings (commands in; events and per-tick state records out,
   :mod:`operator_client.records`) and puts every object's mesh into shared
   memory (:class:`operator_client.shm.GeometryPublisher`);
2. spawns the process (``spawn``: a fresh interpreter with nothing else in it);
3. pumps events and drains state records into :attr:`HapticSession.ticks`
   (:meth:`~HapticSession.poll`, or :meth:`~HapticSession.run` until the end,
   with a per-poll callback and periodic reports);
4. sends model updates and safety commands to the running loop
   (:meth:`~HapticSession.update_mesh`, :meth:`~HapticSession.update_pose`,
   :meth:`~HapticSession.update_material`, :meth:`~HapticSession.estop`, ...);
5. stops the process and frees every ring and segment, whatever happened
   (:meth:`~HapticSession.close`, also on leaving a ``with`` block).

Use::

    with HapticSession(world, radius=0.001, device=SimConfig("press", {...})) as session:
        summary = session.run(on_poll=lambda s: s.update_pose(0, pose))

All callbacks run in the calling (main) thread, between polls.
"""

from __future__ import annotations

import math
import multiprocessing
import sys
import time
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

from operator_client.blend import BlendConfig
from operator_client.devices import DeviceConfig, device_config
from operator_client.loop import HapticProcessConfig, LoopConfig, ObjectSpec, haptic_main
from operator_client.metrics import TickLog, summarize
from operator_client.records import (
    MESSAGE_DTYPE,
    STATE_DTYPE,
    Command,
    Done,
    Event,
    material_message,
    message,
    message_text,
    pose_message,
    read_done,
)
from operator_client.safety import SafetyConfig
from operator_client.shm import GeometryPublisher, SPSCRing
from operator_client.world import Material, ObjectGeometry, Pose, World

COMMAND_RING_CAPACITY = 256
EVENT_RING_CAPACITY = 256
MIN_STATE_RING_CAPACITY = 4096


class HapticProcessError(RuntimeError):
    """The haptic process failed, did not start, or is not running."""


def _stderr(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


class HapticSession:
    """The haptic process for ``world`` and ``device`` (see the module docstring).

    Parameters
    ----------
    world : World (SI); every object's geometry is published at :meth:`start`
    radius : proxy radius, m
    device : DeviceConfig, or a plain ``{"kind": ...}`` mapping (checked here)
    loop, safety, blend : the loop's configs (defaults: 1 kHz, Falcon limits)
    log : where progress lines go (default: stderr)
    start_timeout_s : how long the process may take to get ready (a cold numba
        cache compiles the kernels first)
    state_buffer_s : seconds of state records the ring holds if the client
        stops draining it (at least 4096 records)
    """

    def __init__(
        self,
        world: World,
        radius: float,
        device: DeviceConfig | Mapping[str, Any],
        loop: LoopConfig | None = None,
        safety: SafetyConfig | None = None,
        blend: BlendConfig | None = None,
        *,
        log: Callable[[str], None] | None = None,
        start_timeout_s: float = 300.0,
        state_buffer_s: float = 20.0,
        name: str = "mmt-haptic",
    ) -> None:
        if not (math.isfinite(radius) and radius > 0):
            raise ValueError(f"radius: must be > 0 m, got {radius!r}")
        if not start_timeout_s > 0:
            raise ValueError(f"start_timeout_s: must be > 0, got {start_timeout_s!r}")
        if not state_buffer_s > 0:
            raise ValueError(f"state_buffer_s: must be > 0, got {state_buffer_s!r}")
        self.world = world
        self.radius = float(radius)
        self.device = device_config(device)
        self.loop = loop or LoopConfig()
        self.safety = safety or SafetyConfig()
        self.blend = blend or BlendConfig()
        self.log = log or _stderr
        self.start_timeout_s = float(start_timeout_s)
        self.state_buffer_s = float(state_buffer_s)
        self.name = name
        #: state records received so far
        self.ticks = TickLog()
        #: what the process's real-time set-up did (the READY text)
        self.realtime_status = ""
        self.statuses: list[str] = []
        self.errors: list[str] = []
        #: the loop's final counts, once it has stopped by itself or on request
        self.done: Done | None = None
        self.process: multiprocessing.process.BaseProcess | None = None
        self.publisher = GeometryPublisher()
        self.started_at: float | None = None
        self.ready_at: float | None = None
        self.finished_at: float | None = None
        self._commands: SPSCRing | None = None
        self._events: SPSCRing | None = None
        self._states: SPSCRing | None = None
        self._stop_sent = False
        self._closed = False

    # -- lifecycle ---------------------------------------------------------------
    def start(self) -> None:
        """Create the rings, publish the meshes and spawn the process (does not wait)."""
        if self.process is not None or self._closed:
            raise HapticProcessError("a session starts once")
        try:
            capacity = int(max(self.loop.rate_hz * self.state_buffer_s, MIN_STATE_RING_CAPACITY))
            self._commands = SPSCRing.create(COMMAND_RING_CAPACITY, MESSAGE_DTYPE)
            self._events = SPSCRing.create(EVENT_RING_CAPACITY, MESSAGE_DTYPE)
            self._states = SPSCRing.create(capacity, STATE_DTYPE)
            specs = [
                ObjectSpec(
                    obj.name,
                    obj.pose,
                    obj.material,
                    None if obj.geometry is None else self.publisher.publish(obj.geometry),
                )
                for obj in self.world.objects
            ]
            config = HapticProcessConfig(
                objects=specs,
                radius=self.radius,
                device=self.device,
                command_ring=self._commands.name,
                state_ring=self._states.name,
                event_ring=self._events.name,
                loop=self.loop,
                safety=self.safety,
                blend=self.blend,
            )
            ctx = multiprocessing.get_context("spawn")
            self.process = ctx.Process(
                target=haptic_main, args=(config,), name=self.name, daemon=True
            )
            self.process.start()
            self.started_at = time.perf_counter()
        except BaseException:
            self.close()
            raise

    @property
    def ready(self) -> bool:
        """The loop has started ticking."""
        return self.ready_at is not None

    @property
    def finished(self) -> bool:
        """The loop has stopped (DONE received) or the process is gone."""
        return self.finished_at is not None

    @property
    def running(self) -> bool:
        return self.process is not None and not self.finished and not self._closed

    @property
    def elapsed_s(self) -> float:
        """Seconds since the loop got ready (0 before), up to when it finished."""
        if self.ready_at is None:
            return 0.0
        end = self.finished_at if self.finished_at is not None else time.perf_counter()
        return end - self.ready_at

    def poll(self) -> bool:
        """Handle waiting events and drain the state ring once; True while the loop runs.

        Raises :class:`HapticProcessError` if the process is not ready within
        ``start_timeout_s``.
        """
        if self.process is None or self._closed:
            raise HapticProcessError("the haptic process is not running")
        if self.finished:
            return False
        self._drain()
        alive = self.process.is_alive()
        if not alive:
            self._drain()  # last words
        now = time.perf_counter()
        if self.done is not None or not alive:
            self.finished_at = now
            return False
        if self.ready_at is None and now - self.started_at > self.start_timeout_s:
            raise HapticProcessError(
                f"the haptic process did not start within {self.start_timeout_s:g} s"
            )
        return True

    def _drain(self) -> None:
        for ev in self._events.pop_many():
            self._handle(ev)
        rows = self._states.pop_many()
        if rows.shape[0]:
            self.ticks.extend(rows)

    def _handle(self, ev: np.ndarray) -> None:
        kind, text = int(ev["kind"]), message_text(ev)
        if kind == Event.READY:
            self.realtime_status = text
            self.ready_at = time.perf_counter()
            self.log(f"haptic loop running at {self.loop.rate_hz:g} Hz ({text})")
        elif kind == Event.RELEASED:
            self.publisher.release(text)
        elif kind == Event.STATUS:
            self.statuses.append(text)
            self.log(f"haptic loop: {text}")
        elif kind == Event.ERROR:
            self.errors.append(text)
            self.log(f"haptic loop error: {text}")
        elif kind == Event.DONE:
            self.done = read_done(ev)

    def run(
        self,
        on_poll: Callable[[HapticSession], None] | None = None,
        *,
        report_every_s: float | None = None,
        on_report: Callable[[HapticSession, np.ndarray, float], None] | None = None,
        poll_interval_s: float = 0.02,
    ) -> dict[str, Any]:
        """Start (if not yet), pump until the loop ends, close; returns :meth:`summary`.

        ``on_poll(session)`` runs after every poll once the loop is ready (send
        updates from there). Every ``report_every_s`` seconds,
        ``on_report(session, new_records, elapsed_s)`` gets the state records
        since the last report. A first Ctrl-C stops the loop cleanly (its
        records are kept), a second one raises. Raises
        :class:`HapticProcessError` if the process failed.
        """
        if self.process is None:
            self.start()
        reported = 0
        next_report: float | None = None
        interrupted = False
        try:
            while True:
                try:
                    if not self.poll():
                        break
                    if self.ready_at is not None:
                        if on_poll is not None:
                            on_poll(self)
                        if report_every_s is not None and on_report is not None:
                            now = time.perf_counter()
                            if next_report is None:
                                next_report = self.ready_at + report_every_s
                            if now >= next_report and self.ticks.n > reported:
                                on_report(self, self.ticks.since(reported), now - self.ready_at)
                                reported = self.ticks.n
                                next_report += report_every_s
                    time.sleep(poll_interval_s)
                except KeyboardInterrupt:
                    if interrupted:
                        raise
                    interrupted = True
                    self.log("stopping the haptic loop ...")
                    self.stop()
        finally:
            self.close()
        self.check()
        return self.summary()

    def check(self) -> None:
        """Raise :class:`HapticProcessError` if the loop failed (did not finish cleanly)."""
        if self.done is not None:
            return
        if self.errors:
            raise HapticProcessError(f"haptic process failed: {self.errors[0]}")
        code = None if self.process is None else self.process.exitcode
        if code not in (0, None):
            raise HapticProcessError(f"haptic process exited with status {code}")

    def stop(self) -> None:
        """Ask the loop to stop (it answers DONE); no-op if it is not running."""
        if self._commands is None or self._stop_sent or self.finished:
            return
        self._stop_sent = self._commands.push(message(Command.STOP))

    def close(self) -> None:
        """Stop the process (politely, then by force) and free every ring and segment."""
        if self._closed:
            return
        self._closed = True
        process = self.process
        try:
            if process is not None and process.pid is not None:  # started
                if self.done is None and process.is_alive():
                    self.stop()
                process.join(timeout=10)
                if process.is_alive():
                    process.terminate()
                    process.join(timeout=5)
            if self._states is not None and self._events is not None:
                self._drain()  # records and events written before the end
                if self.finished_at is None:
                    self.finished_at = time.perf_counter()
        finally:
            self.publisher.close()
            for ring in (self._commands, self._events, self._states):
                if ring is not None:
                    ring.close()
                    ring.unlink()
            self._commands = self._events = self._states = None

    def __enter__(self) -> HapticSession:
        if self.process is None:
            self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- results -------------------------------------------------------------------
    def summary(self) -> dict[str, Any]:
        """:func:`operator_client.metrics.summarize` of the records, plus ``measured_rate_hz``
        (records per second of wall time from READY to the end) and ``ring_dropped``."""
        out = summarize(self.ticks.rows, self.loop.rate_hz)
        wall = self.elapsed_s
        out["measured_rate_hz"] = float(self.ticks.n / wall) if wall > 0 else float("nan")
        out["ring_dropped"] = self.done.ring_dropped if self.done is not None else None
        return out

    # -- commands to the running loop -------------------------------------------------
    def _send(self, record: np.ndarray) -> None:
        if self._commands is None or self.finished:
            raise HapticProcessError("the haptic process is not running")
        if not self._commands.push(record):
            raise HapticProcessError("command ring full")

    def _object(self, k: int) -> int:
        n = len(self.world)
        if not (isinstance(k, int | np.integer) and 0 <= k < n):
            raise IndexError(f"object: index must be in [0, {n}), got {k!r}")
        return int(k)

    def update_mesh(self, k: int, geometry: ObjectGeometry) -> str:
        """Send a new mesh for object ``k`` (double-buffered: the loop swaps it between ticks,
        blends the force, and the old segment is freed on RELEASED); returns the segment name."""
        k = self._object(k)
        if self._commands is None or self.finished:
            raise HapticProcessError("the haptic process is not running")
        name = self.publisher.publish(geometry)
        try:
            self._send(message(Command.SET_GEOMETRY, k, name))
        except BaseException:
            self.publisher.release(name)
            raise
        return name

    def update_pose(self, k: int, pose: Pose) -> None:
        """Move object ``k`` (device frame, m); interpolated while it is touched."""
        self._send(pose_message(self._object(k), pose))

    def update_material(self, k: int, material: Material) -> None:
        """Change object ``k``'s material; a force step while it is touched is blended out."""
        if not isinstance(material, Material):
            raise TypeError(
                f"material: must be an operator_client.world.Material, got {material!r}"
            )
        self._send(material_message(self._object(k), material))

    def estop(self) -> None:
        """Latch the e-stop: zero force until :meth:`reset_estop`."""
        self._send(message(Command.ESTOP))

    def reset_estop(self) -> None:
        """Clear the e-stop latch (refused by the loop while an e-stop input is asserted)."""
        self._send(message(Command.RESET_ESTOP))
