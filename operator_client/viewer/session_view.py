"""One session's picture on a :class:`~.scene_view.SceneView`, drawn from :class:`Frame` s.

Live (:mod:`.live`) and replay (:mod:`.replay`) both build a :class:`Frame` -
what the session looked like at one moment - and hand it to
:meth:`SessionView.show`, so both show the same things the same way:

* every object's mesh as the loop renders it (its published model, at its eps),
  at its pose; a wireframe toggle;
* the truth, when the recording or the site has it: the same mesh at the true
  pose and scale, as a red wireframe ghost - the correction converging is the
  shaded mesh moving onto it;
* device (blue), proxy (orange) and remote robot (green) markers, and the force
  on the device as a green line from the proxy (5 mm per N);
* plots of |force|, loop lateness and link delay over the last seconds, and a
  table of the objects (triangles, eps, revision, stiffness, model error).

Objects named ``_slot*`` (free slots of a remote session) are not drawn.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from operator_client.viewer.scene_view import SceneView
from protocol.recording import MeshRecord
from protocol.remote import TruthObject

PALETTE = [(150, 170, 200), (200, 170, 120), (150, 200, 150), (200, 150, 190), (170, 170, 170)]
TRUTH_COLOR = (220, 40, 40)
DEVICE_COLOR = (40, 90, 230)
PROXY_COLOR = (240, 120, 20)
ROBOT_COLOR = (30, 170, 60)
FORCE_M_PER_N = 0.005
PLOT_WINDOW_S = 10.0
XSCALE = {"x": {"time": False}}  # seconds of session time, not dates
AXES = ({}, {"size": 60})  # room for the y labels (10,000 us)


@dataclass
class ObjectFrame:
    k: int
    name: str
    mesh: MeshRecord | None
    pose: tuple[float, ...] | None  # qw, qx, qy, qz, tx, ty, tz
    stiffness: float | None = None
    revision: int | None = None


@dataclass
class Frame:
    """The session at time ``t`` (loop time, s): see the module docstring."""

    t: float
    objects: list[ObjectFrame] = field(default_factory=list)
    device: tuple[float, float, float] | None = None
    proxy: tuple[float, float, float] | None = None
    force: tuple[float, float, float] | None = None
    robot: tuple[float, float, float] | None = None
    truth: list[TruthObject] | None = None
    #: plot series over the window: (t, |F| N), (t, lateness us), (t, down ms, rtt ms)
    force_series: tuple[np.ndarray, np.ndarray] | None = None
    lateness_series: tuple[np.ndarray, np.ndarray] | None = None
    link_series: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
    status: str = ""


def _filled(values: np.ndarray) -> np.ndarray:
    """NaNs replaced by the last finite value before them (0 before the first)."""
    out = np.array(values, dtype=np.float64)
    last = 0.0
    for i, v in enumerate(out):
        if math.isfinite(v):
            last = v
        else:
            out[i] = last
    return out


class SessionView:
    """Draws :class:`Frame` s on ``view`` (see the module docstring)."""

    def __init__(self, view: SceneView, radius_m: float = 0.001, plots: bool = True) -> None:
        self.view = view
        r = max(float(radius_m), 0.0015)
        self.device = view.add_marker("device", r * 0.8, DEVICE_COLOR)
        self.proxy = view.add_marker("proxy", r, PROXY_COLOR)
        self.robot = view.add_marker("robot", r * 0.8, ROBOT_COLOR)
        self.robot.handle.visible = False
        self.force = view.add_vector("force", FORCE_M_PER_N)
        self._shown: dict[int, tuple[str, str | None]] = {}  # k -> (name, mesh id)
        self._poses: dict[int, tuple[float, ...] | None] = {}
        self._meshes: dict[str, MeshRecord] = {}  # name -> mesh on screen
        self._truth_shown: dict[str, tuple] = {}
        gui = view.gui
        self.wireframe = gui.add_checkbox("Wireframe", initial_value=False)
        self.wireframe.on_update(lambda _: view.set_wireframe(self.wireframe.value))
        self.show_truth = gui.add_checkbox("Show truth", initial_value=True)
        self.show_truth.on_update(lambda _: self._truth_visibility())
        self.status = gui.add_markdown("waiting for the session ...")
        self.table = gui.add_markdown("")
        self.plots: dict[str, Any] = {}
        if plots:
            empty = (np.zeros(2), np.zeros(2))
            self.plots["force"] = gui.add_uplot(
                empty,
                ({"label": "t (s)"}, {"label": "|F| (N)", "stroke": "green"}),
                title="force",
                scales=XSCALE,
                axes=AXES,
                aspect=2.0,
            )
            self.plots["lateness"] = gui.add_uplot(
                empty,
                ({"label": "t (s)"}, {"label": "lateness max (us)", "stroke": "blue"}),
                title="loop lateness",
                scales=XSCALE,
                axes=AXES,
                aspect=2.0,
            )
            self.plots["link"] = gui.add_uplot(
                (np.zeros(2), np.zeros(2), np.zeros(2)),
                (
                    {"label": "t (s)"},
                    {"label": "down (ms)", "stroke": "purple"},
                    {"label": "round trip (ms)", "stroke": "black"},
                ),
                title="link delay",
                scales=XSCALE,
                axes=AXES,
                aspect=2.0,
            )

    # -- pieces ---------------------------------------------------------------------------
    def _object(self, o: ObjectFrame) -> None:
        if o.name.startswith("_slot") or o.mesh is None:
            if o.k in self._shown:  # the slot was freed
                name = self._shown.pop(o.k)[0]
                handle = self.view.meshes.pop(f"/meshes/{name}", None)
                if handle is not None:
                    handle.remove()
                self._meshes.pop(name, None)
            return
        pose = o.pose or (1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        key = (o.name, o.mesh.id)
        if self._shown.get(o.k) != key:
            self.view.add_mesh(
                o.name,
                o.mesh.vertices,
                o.mesh.faces,
                color=PALETTE[o.k % len(PALETTE)],
                wxyz=pose[:4],
                position_m=pose[4:],
            )
            self._shown[o.k] = key
            self._poses[o.k] = pose
            self._meshes[o.name] = o.mesh
            self._truth_shown.pop(o.name, None)  # redraw its ghost with the new mesh
        elif self._poses.get(o.k) != pose:
            handle = self.view.meshes[f"/meshes/{o.name}"]
            handle.wxyz = tuple(pose[:4])
            handle.position = tuple(pose[4:])
            self._poses[o.k] = pose

    def _truth(self, truth: list[TruthObject]) -> None:
        for t in truth:
            mesh = self._meshes.get(t.id)
            if mesh is None or not mesh.metres_per_unit:
                continue
            placement = (mesh.id, t.position, t.orientation, round(t.scale_m, 12))
            if self._truth_shown.get(t.id) == placement:
                continue
            scale = t.scale_m / mesh.metres_per_unit
            key = f"/truth/{t.id}"
            handle = self.view.meshes.get(key)
            if handle is not None and self._truth_shown.get(t.id, (None,))[0] == mesh.id:
                handle.wxyz = t.orientation
                handle.position = t.position
                handle.scale = scale
            else:
                self.view.add_mesh(
                    t.id,
                    mesh.vertices,
                    mesh.faces,
                    color=TRUTH_COLOR,
                    wxyz=t.orientation,
                    position_m=t.position,
                    scale=scale,
                    wireframe=True,
                    group="truth",
                )
                self.view.meshes[key].visible = self.show_truth.value
            self._truth_shown[t.id] = placement

    def _truth_visibility(self) -> None:
        for key, handle in self.view.meshes.items():
            if key.startswith("/truth/"):
                handle.visible = self.show_truth.value

    def _table(self, frame: Frame) -> None:
        errors = {t.id: t for t in frame.truth or []}
        lines = [
            "| object | triangles | eps | rev | k (N/m) | error (mm) |",
            "|---|---|---|---|---|---|",
        ]
        for o in frame.objects:
            if o.name.startswith("_slot") or o.mesh is None:
                continue
            truth = errors.get(o.name)
            err = f"{truth.surface_mm:.2f}" if truth and truth.surface_mm is not None else "-"
            eps = f"{o.mesh.eps:g}" if o.mesh.eps is not None else "-"
            k = f"{o.stiffness:.0f}" if o.stiffness is not None else "-"
            tris = o.mesh.faces.shape[0]
            lines.append(f"| {o.name} | {tris:,} | {eps} | {o.revision or '-'} | {k} | {err} |")
        text = "\n".join(lines)
        if self.table.content != text:
            self.table.content = text

    def _plots(self, frame: Frame) -> None:
        if not self.plots:
            return
        for name, series in (("force", frame.force_series), ("lateness", frame.lateness_series)):
            if series is not None and len(series[0]) >= 2:
                self.plots[name].data = (np.asarray(series[0], float), _filled(series[1]))
        if frame.link_series is not None and len(frame.link_series[0]) >= 2:
            t, down, rtt = frame.link_series
            self.plots["link"].data = (np.asarray(t, float), _filled(down), _filled(rtt))

    # -- the whole frame ------------------------------------------------------------------------
    def show(self, frame: Frame, plots: bool = True) -> None:
        """Draw ``frame`` (only what changed is sent to the browser)."""
        for o in frame.objects:
            self._object(o)
        if frame.device is not None:
            self.device.move(frame.device)
        if frame.proxy is not None:
            self.proxy.move(frame.proxy)
            if frame.force is not None:
                self.force.set(frame.proxy, frame.force)
        if frame.robot is not None:
            self.robot.handle.visible = True
            self.robot.move(frame.robot)
        if frame.truth:
            self._truth(frame.truth)
        if frame.status and self.status.content != frame.status:
            self.status.content = frame.status
        self._table(frame)
        if plots:
            self._plots(frame)


__all__ = ["Frame", "ObjectFrame", "SessionView"]
