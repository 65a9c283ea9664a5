"""The operator client process: meshes in, haptic session up, metrics out.

:class:`OperatorClient` gets every object's mesh from a model source,
converts it once to SI (:func:`operator_client.world.geometry_from_mesh`),
runs a :class:`operator_client.session.HapticSession` (meshes in shared
memory, the haptic process, its rings), prints a report line every few
seconds and, at the end, saves ``metrics.json``, ``ticks.csv`` and
``timing.png``.

Model updates (the remote site's seam): while :meth:`OperatorClient.run`
runs, :meth:`OperatorClient.update_mesh`, :meth:`OperatorClient.update_pose`
and :meth:`OperatorClient.update_material` send new geometry, poses or
materials to the loop, which blends them in (:mod:`operator_client.blend`);
call them from the ``on_tick`` callback (main thread, between polls).
"""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from operator_client.blend import BlendConfig
from operator_client.devices import DeviceConfig, device_config
from operator_client.loop import LoopConfig
from operator_client.metrics import report_line, save_run, summarize
from operator_client.model_source import ModelSource
from operator_client.safety import SafetyConfig
from operator_client.session import HapticProcessError, HapticSession
from operator_client.world import Material, ObjectGeometry, Pose, World, geometry_from_mesh
from protocol.scene import SceneModel

#: The client's name for a failed or missing haptic process (same class).
OperatorError = HapticProcessError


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
    device: DeviceConfig | Mapping[str, Any]  # see operator_client.devices.device_config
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
        self.session: HapticSession | None = None  # while run() runs
        self.mesh_stats: list[dict[str, Any]] = []
        #: session observers (recording, telemetry: operator_client.recording.SessionRecorder):
        #: any of on_poll(client, session), on_update(client, kind, k, value),
        #: on_end(client, session, summary), called from the main thread
        self.observers: list[Any] = []

    def _notify(self, method: str, *args: Any) -> None:
        for observer in self.observers:
            fn = getattr(observer, method, None)
            if fn is not None:
                fn(self, *args)

    @property
    def last_state(self) -> np.void | None:
        """The newest per-tick state record (:data:`operator_client.records.STATE_DTYPE`)
        while running, for ``on_tick`` callbacks; None before the first tick."""
        session = self.session
        if session is None or session.ticks.n == 0:
            return None
        return session.ticks.rows[-1].copy()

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
    def _running(self) -> HapticSession:
        if self.session is None:
            raise OperatorError("the haptic process is not running")
        return self.session

    def update_mesh(self, k: int, geometry: ObjectGeometry) -> str:
        """Send a new mesh for object ``k`` (double-buffered: the old one is freed on RELEASED)."""
        name = self._running().update_mesh(k, geometry)
        self._notify("on_update", "mesh", k, geometry)
        return name

    def update_pose(self, k: int, pose: Pose) -> None:
        """Move object ``k`` (device frame, m); interpolated while it is touched."""
        self._running().update_pose(k, pose)
        self._notify("on_update", "pose", k, pose)

    def update_material(self, k: int, material: Material) -> None:
        """Change object ``k``'s material (stiffness, friction, ...); blended while touched."""
        self._running().update_material(k, material)
        self._notify("on_update", "material", k, material)

    def estop(self) -> None:
        self._running().estop()

    def reset_estop(self) -> None:
        self._running().reset_estop()

    # -- the session ----------------------------------------------------------------
    def run(
        self, options: RunOptions, on_tick: Callable[[OperatorClient, float], None] | None = None
    ) -> dict[str, Any]:
        """Run the haptic process to the end; returns the summary (and saves files).

        ``on_tick(client, seconds_since_ready)`` is called from this (main)
        thread about every 20 ms while the loop runs.
        """
        if self.world is None:
            self.load_meshes()
        device = device_config(options.device)
        rate = options.loop.rate_hz
        session = HapticSession(
            self.world,
            self.scene.tool.radius_m,
            device,
            options.loop,
            options.safety,
            options.blend,
            log=self.log,
            start_timeout_s=options.start_timeout_s,
        )

        def on_poll(s: HapticSession) -> None:
            self._notify("on_poll", s)
            if on_tick is not None:
                on_tick(self, s.elapsed_s)

        def on_report(s: HapticSession, rows: np.ndarray, elapsed: float) -> None:
            self.log(report_line(summarize(rows), elapsed))

        self.session = session
        try:
            summary = session.run(
                on_poll, report_every_s=options.report_every_s, on_report=on_report
            )
        finally:
            self.session = None
            self._notify("on_end", session, session.summary())
        meta = {
            "title": f"mmt operator: {self.scene.name}, {device.kind} device, {rate:g} Hz",
            "scene": self.scene.name,
            "device": device.to_dict(),
            "rate_hz": rate,
            "realtime": session.realtime_status,
            "meshes": self.mesh_stats,
            "errors": session.errors,
            "statuses": session.statuses,
            "pid": os.getpid(),
        }
        if options.out_dir is not None:
            paths = save_run(options.out_dir, session.ticks.rows, summary, meta)
            summary["files"] = {k: str(v) for k, v in paths.items()}
        return summary
