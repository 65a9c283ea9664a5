"""A browser view of a haptic scene: meshes and a device/proxy marker, served by viser.

The generic part of every web UI of the operator client (the survey of
:mod:`operator_client.survey`, the live session viewer): it starts a
`viser <https://viser.studio>`_ server - which ships its three.js client inside
the wheel, so it works offline - on **127.0.0.1** and a free port, adds meshes
and markers, and moves them. Everything is in the device frame, in metres (the
haptic loop's units); z is up.

Use::

    view = SceneView()                      # http://127.0.0.1:<free port>
    view.add_mesh("shape", vertices_m, faces)
    proxy = view.add_marker("proxy", radius_m=0.002)
    proxy.move(position_m)                  # from the loop's state records
    view.close()

viser runs its callbacks on its own threads: a UI built on this view must hand
anything that touches a :class:`~operator_client.session.HapticSession` over to
the thread that polls the session (a queue), never call it from a callback.
"""

from __future__ import annotations

import threading
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

#: Colours (RGB 0-255) of the default scene pieces.
SHAPE_COLOR = (180, 180, 190)
MARKER_COLOR = (230, 80, 40)


@dataclass
class Marker:
    """A sphere in the scene that follows a point (the device or the proxy)."""

    handle: Any
    lock: threading.Lock
    position: np.ndarray

    def move(self, position_m: Sequence[float]) -> None:
        """Move the marker to ``position_m (3,)`` (device frame, m); non-finite is ignored."""
        p = np.asarray(position_m, dtype=np.float64).reshape(3)
        if not np.all(np.isfinite(p)):
            return
        with self.lock:
            self.position = p
            self.handle.position = tuple(float(x) for x in p)


class SceneView:
    """One viser server with a scene in metres (see the module docstring).

    Parameters
    ----------
    host : address to bind, 127.0.0.1 unless a caller says otherwise
    port : 0 for a free port chosen by the system (the default)
    camera_distance_m : initial camera distance from the origin
    title : shown in the browser tab's page (the client's label)
    """

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = 0,
        camera_distance_m: float = 0.15,
        title: str = "mmt",
    ) -> None:
        import viser

        if not (isinstance(port, int) and 0 <= port <= 65535):
            raise ValueError(f"port: must be an integer in [0, 65535], got {port!r}")
        self.server = viser.ViserServer(host=host, port=port, label=title, verbose=False)
        self.server.scene.set_up_direction("+z")
        d = float(camera_distance_m)
        self.server.initial_camera.position = (0.75 * d, -0.75 * d, 0.45 * d)
        self.server.initial_camera.look_at = (0.0, 0.0, 0.0)
        self._lock = threading.Lock()
        self.meshes: dict[str, Any] = {}
        self.markers: dict[str, Marker] = {}

    @property
    def host(self) -> str:
        return self.server.get_host()

    @property
    def port(self) -> int:
        return int(self.server.get_port())

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}/"

    @property
    def gui(self) -> Any:
        """viser's GUI API (buttons, markdown, progress bars) for the UI built on this view."""
        return self.server.gui

    def add_mesh(
        self,
        name: str,
        vertices_m: np.ndarray,
        faces: np.ndarray,
        color: tuple[int, int, int] = SHAPE_COLOR,
        smooth: bool = True,
        position_m: Sequence[float] = (0.0, 0.0, 0.0),
    ) -> Any:
        """Add (or replace) mesh ``name``: ``vertices_m (n, 3)`` metres, ``faces (m, 3)``.

        ``smooth`` shades with interpolated vertex normals (a fine mesh then looks like
        the true surface); otherwise each facet is flat.
        """
        v = np.asarray(vertices_m, dtype=np.float32)
        f = np.asarray(faces, dtype=np.uint32)
        if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3:
            raise ValueError(f"mesh {name!r}: vertices must be (n, 3) and faces (m, 3)")
        with self._lock:
            old = self.meshes.pop(name, None)
            if old is not None:
                old.remove()
            handle = self.server.scene.add_mesh_simple(
                f"/meshes/{name}",
                v,
                f,
                color=color,
                flat_shading=not smooth,
                position=tuple(float(x) for x in position_m),
            )
            self.meshes[name] = handle
        return handle

    def add_marker(
        self, name: str, radius_m: float = 0.002, color: tuple[int, int, int] = MARKER_COLOR
    ) -> Marker:
        """Add a sphere marker (device or proxy position) at the origin; move it later."""
        handle = self.server.scene.add_icosphere(
            f"/markers/{name}", radius=float(radius_m), color=color, subdivisions=2
        )
        marker = Marker(handle, threading.Lock(), np.zeros(3))
        self.markers[name] = marker
        return marker

    def close(self) -> None:
        """Stop the server (idempotent)."""
        server, self.server = getattr(self, "server", None), None
        if server is not None:
            server.stop()

    def __enter__(self) -> SceneView:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
