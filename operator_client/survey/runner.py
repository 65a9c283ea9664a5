"""The survey through the haptic loop: trial meshes in, ratings out.

:func:`prepare_meshes` tessellates every (shape, eps) the design presents (the felt
meshes, with ``design.method``: the study's ``paper`` step by default) and one
high-resolution certified mesh per shape for the screen (so vision cannot judge
the felt mesh). :func:`run_survey` then runs one
:class:`~operator_client.session.HapticSession` for the whole survey and, between
polls of the loop (main thread):

1. applies the UI's commands to the :class:`~operator_client.survey.state.SurveyState`;
2. when the current trial changes, swaps the felt mesh
   (:meth:`~operator_client.session.HapticSession.update_mesh`), the pose (each
   shape is centred in the workspace) and the material (force shading on or off:
   the condition), and shows the shape's render;
3. moves the proxy marker in the view;
4. stops the loop once the survey has ended (done, stopped or declined).

Shapes are in the device frame with the design's mapping (1 model unit =
``mm_per_unit`` mm), so eps_R really is the deviation the hand meets.
"""

from __future__ import annotations

import queue
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from operator_client.devices import DeviceConfig
from operator_client.loop import LoopConfig
from operator_client.metrics import TickLog
from operator_client.session import HapticSession
from operator_client.survey.design import SurveyDesign
from operator_client.survey.state import SurveyState, SurveyStateError
from operator_client.survey.ui import SurveyUI
from operator_client.world import Material, ObjectGeometry, Pose, World, WorldObject
from protocol.units import WorkspaceMapping
from tessellator import Mesh, study_shape, tessellate

#: The screen's render of each shape: a certified mesh this fine (model units) with
#: smooth shading looks like the true surface.
DISPLAY_EPS = 0.001
#: State records kept in memory at most; older ones are folded into the run's counts.
MAX_TICKS_IN_MEMORY = 120_000


def mapping_for(design: SurveyDesign) -> WorkspaceMapping:
    """The study's workspace mapping with ``mm_per_unit`` mm per model unit."""
    base = WorkspaceMapping()
    scale = design.mm_per_unit / 1000.0 / (base.device_diameter_m / base.world_diameter)
    return WorkspaceMapping(object_scale=scale)


@dataclass
class SurveyMeshes:
    """Felt meshes per (shape, eps) and a display mesh and pose per shape (metres)."""

    mapping: WorkspaceMapping
    felt: dict[tuple[str, float], ObjectGeometry] = field(default_factory=dict)
    triangles: dict[tuple[str, float], int] = field(default_factory=dict)
    display: dict[str, Mesh] = field(default_factory=dict)
    poses: dict[str, Pose] = field(default_factory=dict)


def prepare_meshes(
    design: SurveyDesign,
    progress: Callable[[str], None] | None = None,
    display_eps: float = DISPLAY_EPS,
) -> SurveyMeshes:
    """Tessellate everything the design presents (see the module docstring)."""
    mapping = mapping_for(design)
    metres = mapping.metres_per_model_unit
    out = SurveyMeshes(mapping)
    for shape in design.shapes:
        surface = study_shape(shape)
        shown = tessellate(surface, display_eps, "adaptive")
        centre = 0.5 * (shown.vertices.min(axis=0) + shown.vertices.max(axis=0))
        out.poses[shape] = Pose(translation=-centre * metres)
        out.display[shape] = shown
        if progress:
            progress(f"{shape}: screen render")
        for eps in design.eps:
            mesh = tessellate(surface, eps, design.method)
            out.felt[(shape, eps)] = ObjectGeometry.from_mesh(
                mesh.vertices, mesh.faces, mesh.normals, metres, {"eps": eps}
            )
            out.triangles[(shape, eps)] = mesh.triangles
            if progress:
                progress(f"{shape} eps={eps:g}")
    return out


@dataclass
class LoopCounts:
    """What the haptic loop did over the whole survey (records folded as they arrive)."""

    ticks: int = 0
    missed: int = 0
    max_lateness_us: float = 0.0

    def fold(self, rows: np.ndarray) -> None:
        if rows.shape[0]:
            self.ticks += int(rows.shape[0])
            self.missed = int(rows["missed"][-1])
            self.max_lateness_us = max(self.max_lateness_us, float(rows["lateness_us"].max()))


def material_for(base: Material, force_shading: bool) -> Material:
    return Material(
        base.stiffness, base.damping, base.static_friction, base.dynamic_friction, force_shading
    )


def run_survey(
    state: SurveyState,
    ui: SurveyUI,
    meshes: SurveyMeshes,
    device: DeviceConfig | Callable[[World], DeviceConfig],
    material: Material,
    radius_m: float = 0.001,
    loop: LoopConfig | None = None,
    log: Callable[[str], None] | None = None,
    on_poll: Callable[[HapticSession], None] | None = None,
) -> dict[str, Any]:
    """Run the survey to its end (see the module docstring); returns loop counts.

    ``device`` is a device spec, or a function of the survey's world giving one (a
    scripted hand aimed at the first shape).
    """
    log = log or (lambda m: print(m, file=sys.stderr, flush=True))
    loop = loop or LoopConfig()
    first = state.remaining[0] if state.remaining else state.sequence[0]
    key = (first.shape, first.eps)
    world = World(
        [
            WorldObject(
                "shape",
                meshes.poses[first.shape],
                material_for(material, first.force_shading),
                meshes.felt[key],
            )
        ]
    )
    view = ui.view
    proxy = view.add_marker("proxy", radius_m=max(radius_m, 0.0015))
    shown_shape: list[str | None] = [None]
    presented: list[Any] = [None]
    counts = LoopCounts()
    missed = {"now": 0, "trial_start": 0}  # cumulative missed deadlines of the loop

    def show_shape(shape: str) -> None:
        if shown_shape[0] == shape:
            return
        m = meshes.display[shape]
        metres = meshes.mapping.metres_per_model_unit
        view.add_mesh(
            "shape",
            m.vertices * metres,
            m.faces,
            smooth=True,
            position_m=meshes.poses[shape].translation,
        )
        shown_shape[0] = shape

    show_shape(first.shape)

    def poll(s: HapticSession) -> None:
        while True:
            try:
                cmd = ui.commands.get_nowait()
            except queue.Empty:
                break
            try:
                state.apply(
                    cmd,
                    lambda t: meshes.triangles[(t.shape, t.eps)],
                    lambda: missed["now"] - missed["trial_start"],
                )
            except (SurveyStateError, ValueError) as exc:  # a click the phase does not allow
                log(f"survey: {exc}")
        t = state.current
        if t is not None and t != presented[0]:
            s.update_mesh(0, meshes.felt[(t.shape, t.eps)])
            s.update_pose(0, meshes.poses[t.shape])
            s.update_material(0, material_for(material, t.force_shading))
            show_shape(t.shape)
            presented[0] = t
            missed["trial_start"] = missed["now"]
        ui.render(state)
        n = s.ticks.n
        if n:
            last = s.ticks.rows[-1]
            proxy.move((last["proxy_x"], last["proxy_y"], last["proxy_z"]))
            missed["now"] = int(last["missed"])
        if n > MAX_TICKS_IN_MEMORY:
            counts.fold(s.ticks.rows)
            s.ticks = TickLog()
        if on_poll is not None:
            on_poll(s)
        if state.finished:
            s.stop()

    ui.render(state)
    if callable(device) and not isinstance(device, DeviceConfig):
        device = device(world)  # e.g. a scripted hand aimed at the first shape
    session = HapticSession(world, radius_m, device, loop, log=log)
    t0 = time.perf_counter()
    session.run(poll, poll_interval_s=0.02)
    counts.fold(session.ticks.rows)
    ui.render(state)
    return {
        "ticks": counts.ticks,
        "missed_deadlines": counts.missed,
        "max_lateness_us": counts.max_lateness_us,
        "seconds": time.perf_counter() - t0,
        "answers": len(state.answers),
        "phase": state.phase,
    }
