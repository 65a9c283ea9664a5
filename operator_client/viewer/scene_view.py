"""A browser view of a haptic scene served by viser: meshes, markers, vectors.

`viser <https://viser.studio>`_ ships its three.js client inside its wheel, so
the page works offline; the server binds **127.0.0.1** and a free port unless
told otherwise. Device frame, metres, z up - the haptic loop's units.

Use::

    view = SceneView()                         # view.url: http://127.0.0.1:<port>/
    view.add_mesh("sphere", vertices_m, faces)
    proxy = view.add_marker("proxy", radius_m=0.002)
    proxy.move(position_m)
    view.close()

viser calls GUI callbacks on its own threads: hand anything that touches a
haptic session to the thread that polls it (a queue), never call it from there.
"""

from __future__ import annotations

import threading
from collections.abc import Sequence
from typing import Any

import numpy as np

SHAPE_COLOR = (180, 180, 190)
MARKER_COLOR = (230, 80, 40)


def _finite3(p: Sequence[float]) -> tuple[float, float, float] | None:
    a = np.asarray(p, dtype=np.float64).reshape(3)
    return tuple(float(x) for x in a) if np.all(np.isfinite(a)) else None


class Marker:
    """A sphere that follows a point (device, proxy, robot); :meth:`move` it."""

    def __init__(self, handle: Any) -> None:
        self.handle = handle
        self.position = np.zeros(3)
        self._lock = threading.Lock()

    def move(self, position_m: Sequence[float]) -> None:
        """Move to ``position_m (3,)`` (m); a non-finite position is ignored."""
        p = _finite3(position_m)
        if p is None:
            return
        with self._lock:
            if np.array_equal(self.position, p):
                return
            self.position = np.array(p)
            self.handle.position = p


class Vector:
    """A line from a point along a vector (the force), drawn ``scale`` metres per unit."""

    def __init__(self, handle: Any, scale: float) -> None:
        self.handle = handle
        self.scale = float(scale)

    def set(self, origin_m: Sequence[float], vector: Sequence[float]) -> None:
        o, v = _finite3(origin_m), _finite3(vector)
        if o is None or v is None:
            return
        end = np.asarray(o) + self.scale * np.asarray(v)
        self.handle.points = np.array([[o, end]], dtype=np.float32)


class SceneView:
    """One viser server and its scene (see the module docstring).

    Parameters
    ----------
    host : address to bind (127.0.0.1 unless the caller says otherwise)
    port : 0 picks a free port
    camera_distance_m : initial camera distance from the origin
    title : the page's label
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
        self.server.initial_camera.position = (0.8 * d, -0.8 * d, 0.55 * d)
        self.server.initial_camera.look_at = (0.0, 0.0, 0.0)
        self.meshes: dict[str, Any] = {}
        self.markers: dict[str, Marker] = {}
        self.wireframe = False
        self._follows: set[str] = set()  # meshes the wireframe toggle applies to
        self._lock = threading.Lock()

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
        """viser's GUI API (buttons, sliders, markdown, plots)."""
        return self.server.gui

    def add_mesh(
        self,
        name: str,
        vertices_m: np.ndarray,
        faces: np.ndarray,
        color: tuple[int, int, int] = SHAPE_COLOR,
        smooth: bool = True,
        position_m: Sequence[float] = (0.0, 0.0, 0.0),
        *,
        wxyz: Sequence[float] = (1.0, 0.0, 0.0, 0.0),
        scale: float = 1.0,
        opacity: float | None = None,
        wireframe: bool | None = None,
        group: str = "meshes",
    ) -> Any:
        """Add or replace mesh ``name``: ``vertices_m (n, 3)`` m, ``faces (m, 3)``, placed at
        ``position_m`` with rotation ``wxyz`` and uniform ``scale``; ``smooth`` shades with
        interpolated normals, else flat facets; ``wireframe`` None follows the view's toggle."""
        v = np.asarray(vertices_m, dtype=np.float32)
        f = np.asarray(faces, dtype=np.uint32)
        if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3:
            raise ValueError(f"mesh {name!r}: vertices must be (n, 3) and faces (m, 3)")
        key = f"/{group}/{name}"
        with self._lock:
            old = self.meshes.pop(key, None)
            if old is not None:
                old.remove()
            handle = self.server.scene.add_mesh_simple(
                key,
                v,
                f,
                color=color,
                wireframe=self.wireframe if wireframe is None else wireframe,
                opacity=opacity,
                flat_shading=not smooth,
                side="double",
                scale=float(scale),
                wxyz=tuple(float(x) for x in wxyz),
                position=tuple(float(x) for x in position_m),
            )
            self.meshes[key] = handle
            if wireframe is None:
                self._follows.add(key)
            else:
                self._follows.discard(key)
        return handle

    def set_wireframe(self, on: bool) -> None:
        """Draw every mesh that follows the toggle as a wireframe (``on``) or shaded."""
        with self._lock:
            self.wireframe = bool(on)
            for key, handle in self.meshes.items():
                if key in self._follows:
                    handle.wireframe = self.wireframe

    def add_marker(
        self, name: str, radius_m: float = 0.002, color: tuple[int, int, int] = MARKER_COLOR
    ) -> Marker:
        """A sphere marker at the origin (device, proxy); move it with :meth:`Marker.move`."""
        handle = self.server.scene.add_icosphere(
            f"/markers/{name}", radius=float(radius_m), color=color, subdivisions=2
        )
        marker = Marker(handle)
        self.markers[name] = marker
        return marker

    def add_vector(
        self, name: str, scale_m_per_unit: float, color: tuple[int, int, int] = (40, 160, 60)
    ) -> Vector:
        """A line segment drawn from a point along a vector (:meth:`Vector.set`)."""
        handle = self.server.scene.add_line_segments(
            f"/vectors/{name}",
            np.zeros((1, 2, 3), np.float32),
            colors=color,
            thickness=0.0008,
        )
        return Vector(handle, scale_m_per_unit)

    def close(self) -> None:
        """Stop the server (idempotent)."""
        server, self.server = getattr(self, "server", None), None
        if server is not None:
            server.stop()

    def __enter__(self) -> SceneView:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


__all__ = ["MARKER_COLOR", "SHAPE_COLOR", "Marker", "SceneView", "Vector"]
