"""The operator client process: meshes in, haptic process up, metrics out.

:class:`OperatorClient` gets every object's mesh from a model source,
converts it once to SI (:func:`operator_client.world.geometry_from_mesh`),
puts it into shared memory, starts the haptic process
(:func:`operator_client.loop.haptic_main`, ``spawn``: a fresh interpreter
with nothing else in it), then drains the per-tick state ring, prints a
report line every few seconds and, at the end, saves ``metrics.json``,
``ticks.csv`` and ``timing.png``.

Model updates (the remote site's seam): :meth:`OperatorClient.update_mesh`
and :meth:`OperatorClient.update_pose` send new geometry or poses to the
running loop, which blends them in (:mod:`operator_client.blend`).
"""

from __future__ import annotations

import multiprocessing
import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from operator_client.blend import BlendConfig
from operator_client.loop import (
    CMD_ESTOP,
    CMD_RESET_ESTOP,
    CMD_SET_GEOMETRY,
    CMD_SET_MATERIAL,
    CMD_SET_POSE,
    CMD_STOP,
    EV_DONE,
    EV_ERROR,
    EV_READY,
    EV_RELEASED,
    EV_STATUS,
    STATE_WIDTH,
    HapticProcessConfig,
    LoopConfig,
    ObjectSpec,
    haptic_main,
)
from operator_client.metrics import TickLog, report_line, save_run, summarize
from operator_client.model_source import ModelSource
from operator_client.safety import SafetyConfig
from operator_client.shm import MESSAGE_DTYPE, GeometryPublisher, SPSCRing, float_ring_dtype
from operator_client.world import Material, ObjectGeometry, Pose, World, geometry_from_mesh
from protocol.scene import SceneModel


class OperatorError(RuntimeError):
    """The haptic process failed or did not start."""


def script_target(world: World, k: int) -> dict[str, Any]:
    """Where a scripted hand should touch object ``k``: its top and a stroke across it.

    Returns ``{"point", "normal", "direction", "length"}`` (m, device frame): the
    highest mesh vertex nearest to the object's vertical axis (on a torus: a
    point of its top ring), normal +z, stroke along +x over 1.2 x the object's
    smaller horizontal half-size (at most 30 mm).
    """
    obj = world.objects[k]
    if obj.geometry is None:
        raise ValueError(f"object {obj.name!r} has no mesh")
    corners = obj.pose.apply(obj.geometry.arrays["tri"].reshape(-1, 3))
    lo, hi = corners.min(axis=0), corners.max(axis=0)
    top = corners[:, 2] >= hi[2] - 0.01 * max(hi[2] - lo[2], 1e-9)
    centre = 0.5 * (lo + hi)
    cand = corners[top]
    point = cand[np.argmin(np.linalg.norm(cand[:, :2] - centre[:2], axis=1))]
    half = 0.5 * float(min(hi[0] - lo[0], hi[1] - lo[1]))
    return {
        "point": [float(x) for x in point],
        "normal": [0.0, 0.0, 1.0],
        "direction": [1.0, 0.0, 0.0],
        "length": float(min(0.03, 1.2 * half)),
    }


@dataclass
class RunOptions:
    device: dict[str, Any]  # operator_client.devices.make_device spec
    loop: LoopConfig = field(default_factory=LoopConfig)
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    blend: BlendConfig = field(default_factory=BlendConfig)
    report_every_s: float = 2.0
    out_dir: Path | None = None
    start_timeout_s: float = 300.0  # a cold numba cache compiles the kernels first


class OperatorClient:
    """Runs one operator session (see module docstring)."""

    def __init__(
        self, scene: SceneModel, source: ModelSource, log: Callable[[str], None] | None = None
    ) -> None:
        self.scene = scene
        self.source = source
        self.log = log or (lambda msg: print(msg, file=sys.stderr, flush=True))
        self.geometries: list[ObjectGeometry] = []
        self.world: World | None = None
        self.publisher = GeometryPublisher()
        self._commands: SPSCRing | None = None
        self.mesh_stats: list[dict[str, Any]] = []
        #: the newest per-tick state row (loop.STATE_FIELDS) while running, for on_tick
        self.last_state: np.ndarray | None = None

    # -- meshes -----------------------------------------------------------------
    def load_meshes(self) -> World:
        """Fetch / tessellate every object (progress on stderr) and build the world."""
        n = len(self.scene.objects)
        self.geometries = []
        for i, obj in enumerate(self.scene.objects, 1):
            t0 = time.perf_counter()
            mesh = self.source.mesh(self.scene, obj)
            geometry = geometry_from_mesh(mesh, obj.scale, self.scene.workspace)
            seconds = time.perf_counter() - t0
            self.geometries.append(geometry)
            stats = {
                "object": obj.name,
                "triangles": geometry.triangles,
                "eps": obj.eps,
                "error_bound": mesh.stats.get("error_bound"),
                "seconds": seconds,
                "source": self.source.name,
            }
            self.mesh_stats.append(stats)
            self.log(
                f"[{i}/{n}] {obj.name}: {geometry.triangles:,} triangles "
                f"({self.source.name}, {seconds:.2f} s)"
            )
        self.world = World.from_scene(self.scene, self.geometries)
        return self.world

    # -- updates to a running loop -----------------------------------------------
    def _command(
        self, kind: int, k: int = -1, values: tuple[float, ...] = (), text: str = ""
    ) -> None:
        if self._commands is None:
            raise OperatorError("the haptic process is not running")
        v = np.zeros(12)
        v[: len(values)] = values
        if not self._commands.push((kind, k, v, text.encode())):
            raise OperatorError("command ring full")

    def update_mesh(self, k: int, geometry: ObjectGeometry) -> str:
        """Send a new mesh for object ``k`` (double-buffered: the old one is freed on RELEASED)."""
        name = self.publisher.publish(geometry)
        self._command(CMD_SET_GEOMETRY, k, text=name)
        return name

    def update_pose(self, k: int, pose: Pose) -> None:
        self._command(CMD_SET_POSE, k, (*pose.quaternion, *pose.translation))

    def update_material(self, k: int, material: Material) -> None:
        """Set object ``k``'s material at once (callers ramp stiffness changes themselves)."""
        m = material
        shading = 1.0 if m.force_shading else 0.0
        self._command(
            CMD_SET_MATERIAL,
            k,
            (m.stiffness, m.damping, m.static_friction, m.dynamic_friction, shading),
        )

    def estop(self) -> None:
        self._command(CMD_ESTOP)

    def reset_estop(self) -> None:
        self._command(CMD_RESET_ESTOP)

    # -- the session ----------------------------------------------------------------
    def run(
        self, options: RunOptions, on_tick: Callable[[OperatorClient, float], None] | None = None
    ) -> dict[str, Any]:
        """Run the haptic process to the end; returns the summary (and saves files)."""
        if self.world is None:
            self.load_meshes()
        world = self.world
        rate = options.loop.rate_hz
        capacity = int(max(rate * 20, 4096))
        commands = SPSCRing.create(256, MESSAGE_DTYPE)
        events = SPSCRing.create(256, MESSAGE_DTYPE)
        states = SPSCRing.create(capacity, float_ring_dtype(STATE_WIDTH))
        self._commands = commands
        process = None
        log = TickLog()
        errors: list[str] = []
        statuses: list[str] = []
        realtime = ""
        done = None
        started = time.perf_counter()
        ready_at = None
        try:
            specs = []
            for obj, geometry in zip(world.objects, self.geometries, strict=True):
                m = obj.material
                specs.append(
                    ObjectSpec(
                        obj.name,
                        tuple(float(x) for x in obj.pose.quaternion),
                        tuple(float(x) for x in obj.pose.translation),
                        {
                            "stiffness": m.stiffness,
                            "damping": m.damping,
                            "static_friction": m.static_friction,
                            "dynamic_friction": m.dynamic_friction,
                            "force_shading": m.force_shading,
                        },
                        self.publisher.publish(geometry),
                    )
                )
            config = HapticProcessConfig(
                objects=specs,
                radius=self.scene.tool.radius_m,
                device=options.device,
                command_ring=commands.name,
                state_ring=states.name,
                event_ring=events.name,
                loop=options.loop,
                safety=options.safety,
                blend=options.blend,
            )
            ctx = multiprocessing.get_context("spawn")
            process = ctx.Process(
                target=haptic_main, args=(config,), name="mmt-haptic", daemon=True
            )
            process.start()
            next_report = None
            reported = 0
            stop_sent = False
            interrupted = False
            while True:
                try:
                    for ev in events.pop_many():
                        kind, text = int(ev["kind"]), ev["text"].decode(errors="replace")
                        if kind == EV_READY:
                            realtime = text
                            ready_at = time.perf_counter()
                            next_report = ready_at + options.report_every_s
                            self.log(f"haptic loop running at {rate:g} Hz ({text})")
                        elif kind == EV_RELEASED:
                            self.publisher.release(text)
                        elif kind == EV_STATUS:
                            statuses.append(text)
                            self.log(f"haptic loop: {text}")
                        elif kind == EV_ERROR:
                            errors.append(text)
                            self.log(f"haptic loop error: {text}")
                        elif kind == EV_DONE:
                            done = ev["values"][:3].copy()
                    rows = states.pop_many()
                    if rows.shape[0]:
                        log.extend(rows)
                        self.last_state = rows[-1].copy()
                    now = time.perf_counter()
                    if ready_at is None and now - started > options.start_timeout_s:
                        raise OperatorError(
                            f"the haptic process did not start within {options.start_timeout_s:g} s"
                        )
                    if on_tick is not None and ready_at is not None:
                        on_tick(self, now - ready_at)
                    if next_report is not None and now >= next_report and log.n > reported:
                        self.log(report_line(summarize(log.since(reported)), now - ready_at))
                        reported = log.n
                        next_report += options.report_every_s
                    if done is not None or not process.is_alive():
                        if not process.is_alive():
                            for ev in events.pop_many():  # last words
                                if int(ev["kind"]) == EV_ERROR:
                                    errors.append(ev["text"].decode(errors="replace"))
                                elif int(ev["kind"]) == EV_DONE:
                                    done = ev["values"][:3].copy()
                        if done is not None or not process.is_alive():
                            break
                    time.sleep(0.02)
                except KeyboardInterrupt:
                    if interrupted:
                        raise
                    interrupted = True
                    if not stop_sent:
                        self.log("stopping the haptic loop ...")
                        commands.push((CMD_STOP, -1, np.zeros(12), b""))
                        stop_sent = True
            process.join(timeout=10)
            log.extend(states.pop_many())
        finally:
            if process is not None and process.is_alive():
                try:
                    commands.push((CMD_STOP, -1, np.zeros(12), b""))
                    process.join(timeout=5)
                finally:
                    if process.is_alive():
                        process.terminate()
                        process.join(timeout=5)
            self._commands = None
            self.publisher.close()
            for ring in (commands, events, states):
                ring.close()
                ring.unlink()
        if errors and done is None:
            raise OperatorError(f"haptic process failed: {errors[0]}")
        if process is not None and process.exitcode not in (0, None) and done is None:
            raise OperatorError(f"haptic process exited with status {process.exitcode}")
        wall = (time.perf_counter() - ready_at) if ready_at else 0.0
        summary = summarize(log.rows, rate)
        summary["measured_rate_hz"] = float(log.n / wall) if wall > 0 else float("nan")
        summary["ring_dropped"] = int(done[2]) if done is not None else None
        meta = {
            "title": f"mmt operator: {self.scene.name}, {options.device.get('kind')} device, "
            f"{rate:g} Hz",
            "scene": self.scene.name,
            "device": options.device,
            "rate_hz": rate,
            "realtime": realtime,
            "meshes": self.mesh_stats,
            "errors": errors,
            "statuses": statuses,
            "pid": os.getpid(),
        }
        if options.out_dir is not None:
            paths = save_run(options.out_dir, log.rows, summary, meta)
            summary["files"] = {k: str(v) for k, v in paths.items()}
        return summary
