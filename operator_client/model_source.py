"""Where the operator's meshes come from.

A *model source* turns one scene object into a mesh in model units (before
the object's ``scale``): ``source.mesh(scene, obj) -> tessellator.Mesh``.

* :class:`LocalTessellation` - tessellates in this process (``tessellator.tessellate``).
* :class:`HttpTessellation` - asks the HTTP tessellation service:
  ``POST {url}/v1/tessellate`` with ``{"surface": ...}`` (or ``"surfaces"``),
  ``"eps"`` and ``"method"``, ``Accept: application/msgpack``; the reply is a
  :class:`protocol.mesh.MeshModel`, decoded with a size limit.

The seam for the remote site (a later issue): a ZeroMQ source implements the
same ``mesh()`` for the initial meshes and pushes later updates through
:meth:`operator_client.client.OperatorClient.update_mesh` /
``update_pose``, which the haptic loop blends in.
"""

from __future__ import annotations

import json
import os
from typing import Protocol

from protocol.codec import ProtocolError, decode_msgpack
from protocol.mesh import MeshModel
from protocol.scene import SceneModel, SceneObject
from tessellator.api import DEFAULT_MAX_TRIANGLES, tessellate
from tessellator.mesh import Mesh
from tessellator.scene import scene_surfaces

#: Largest mesh reply accepted from the service (a 5M-triangle mesh is ~90 MB packed).
DEFAULT_MAX_REPLY_BYTES = 256 * 1024 * 1024


class ModelSourceError(ValueError):
    """A mesh could not be obtained; the message names the object and the cause."""


class ModelSource(Protocol):
    name: str

    def mesh(self, scene: SceneModel, obj: SceneObject) -> Mesh: ...


class LocalTessellation:
    """Tessellate each object here, at its ``eps`` and ``method``."""

    name = "local"

    def __init__(self, max_triangles: int = DEFAULT_MAX_TRIANGLES) -> None:
        self.max_triangles = max_triangles

    def mesh(self, scene: SceneModel, obj: SceneObject) -> Mesh:
        surfaces = scene_surfaces(scene, obj)
        return tessellate(
            surfaces,
            obj.eps,
            method=obj.method,
            max_triangles=self.max_triangles,
            two_sided=obj.two_sided,
        )


class HttpTessellation:
    """Fetch meshes from the tessellation service at ``url``.

    ``transport`` (an ``httpx`` transport) is the seam tests use to emulate the
    service without a socket.
    """

    name = "http"

    def __init__(
        self,
        url: str,
        timeout: float = 60.0,
        max_bytes: int = DEFAULT_MAX_REPLY_BYTES,
        transport=None,
        token: str | None = None,
    ) -> None:
        import httpx  # HTTP client for the tessellation service

        if not url.startswith(("http://", "https://")):
            raise ModelSourceError(f"--tessellator: {url!r} must start with http:// or https://")
        self.url = url.rstrip("/")
        self.max_bytes = max_bytes
        token = token if token is not None else os.environ.get("MMT_API_TOKEN")
        headers = {"Accept": "application/msgpack"}
        if token:
            headers["Authorization"] = f"Bearer {token}"
        self._client = httpx.Client(timeout=timeout, transport=transport, headers=headers)
        self._httpx = httpx

    def close(self) -> None:
        self._client.close()

    def request_body(self, scene: SceneModel, obj: SceneObject) -> dict:
        docs = [s.to_dict() for s in scene_surfaces(scene, obj)]
        body: dict = {"surface": docs[0]} if len(docs) == 1 else {"surfaces": docs}
        body["eps"] = obj.eps
        body["method"] = obj.method
        if obj.two_sided:
            body["two_sided"] = True
        return body

    def mesh(self, scene: SceneModel, obj: SceneObject) -> Mesh:
        endpoint = f"{self.url}/v1/tessellate"
        body = self.request_body(scene, obj)
        httpx = self._httpx
        try:
            with self._client.stream("POST", endpoint, json=body) as reply:
                chunks, size = [], 0
                for chunk in reply.iter_bytes():
                    size += len(chunk)
                    if size > self.max_bytes:
                        raise ModelSourceError(
                            f"{obj.name}: the mesh reply from {endpoint} exceeds "
                            f"{self.max_bytes} bytes"
                        )
                    chunks.append(chunk)
                data = b"".join(chunks)
                status = reply.status_code
                ctype = reply.headers.get("content-type", "")
        except httpx.HTTPError as exc:
            raise ModelSourceError(f"{obj.name}: cannot reach {endpoint}: {exc}") from None
        if status != 200:
            raise ModelSourceError(
                f"{obj.name}: {endpoint} answered {status}: {_error_text(data, ctype)}"
            )
        try:
            model = decode_msgpack(data, MeshModel, max_bytes=self.max_bytes)
        except ProtocolError as exc:
            raise ModelSourceError(f"{obj.name}: bad mesh from {endpoint}: {exc}") from None
        return Mesh.from_model(model)


def _error_text(data: bytes, ctype: str) -> str:
    """The service's error message, one line (``{"error": {"field", "message"}}``)."""
    text = ""
    if "json" in ctype:
        try:
            doc = json.loads(data)
        except ValueError:
            doc = None
        if isinstance(doc, dict):
            err = doc.get("error")
            if isinstance(err, dict) and err.get("message"):
                field = err.get("field")
                msg = str(err["message"])
                text = msg if not field or msg.startswith(str(field)) else f"{field}: {msg}"
            else:
                text = str(doc.get("detail") or err or doc)
    if not text:
        text = data[:300].decode(errors="replace")
    return " ".join(text.split())[:300] or "(empty reply)"


def make_source(tessellator_url: str | None = None, **kwargs) -> ModelSource:
    """Local tessellation, or the HTTP service when a URL is given."""
    if tessellator_url:
        return HttpTessellation(tessellator_url, **kwargs)
    return LocalTessellation()
