"""Response formats: ``Accept`` negotiation, mesh encoders and stats headers.

=====================  =====================================================
media type             body
=====================  =====================================================
application/json       :class:`protocol.mesh.MeshModel`, arrays as nested lists
application/msgpack    the same, arrays as raw little-endian bytes plus shape
                       (float32 vertices/normals, uint32 faces)
model/obj              Wavefront OBJ with vertex normals, stats in a comment
model/stl              binary STL (face normals only)
model/gltf-binary      GLB with vertex normals
=====================  =====================================================

File formats carry the stats in ``X-*`` response headers.
"""

from __future__ import annotations

from protocol.codec import encode_json, encode_msgpack
from protocol.mesh import MeshModel
from tessellator.mesh import mesh_file_bytes

JSON = "application/json"
MSGPACK = "application/msgpack"
OBJ = "model/obj"
STL = "model/stl"
GLB = "model/gltf-binary"

#: Offered media types, in the order preferred for a wildcard ``Accept``.
MESH_MEDIA_TYPES = (JSON, MSGPACK, OBJ, STL, GLB)

#: Mesh file formats: media type -> file suffix (a ``tessellator.mesh.EXPORT_FORMATS``
#: name), for the encoder and the download file name.
FILE_SUFFIXES = {OBJ: "obj", STL: "stl", GLB: "glb"}

#: Other spellings clients use for msgpack.
MSGPACK_ALIASES = ("application/x-msgpack", "application/vnd.msgpack")

_WILDCARDS = {"*/*": MESH_MEDIA_TYPES, "application/*": (JSON, MSGPACK), "model/*": (OBJ, STL, GLB)}


class NotAcceptable(ValueError):
    """No offered media type matches the ``Accept`` header."""


def canonical_media_type(media: str) -> str:
    """Lower-case type without parameters, msgpack aliases folded."""
    media = media.split(";", 1)[0].strip().lower()
    return MSGPACK if media in MSGPACK_ALIASES else media


def negotiate(accept: str | None) -> str:
    """The media type to answer with; :class:`NotAcceptable` if none matches.

    A missing or empty header means JSON. Quality values are honoured
    (``q=0`` excludes a type, also from wildcards); on equal quality the
    earlier entry in the header wins.
    """
    if accept is None or not accept.strip():
        return JSON
    ranked: list[tuple[float, int, tuple[str, ...]]] = []
    excluded: set[str] = set()
    for index, part in enumerate(accept.split(",")):
        media, *params = part.split(";")
        media = canonical_media_type(media)
        if not media:
            continue
        quality = 1.0
        for param in params:
            key, _, value = param.partition("=")
            if key.strip().lower() == "q":
                try:
                    quality = float(value)
                except ValueError:
                    quality = 0.0
                if not 0.0 <= quality <= 1.0:  # also rejects NaN
                    quality = 0.0
        options = _WILDCARDS.get(media) or ((media,) if media in MESH_MEDIA_TYPES else ())
        if quality <= 0.0:
            if media in MESH_MEDIA_TYPES:
                excluded.add(media)
            continue
        if options:
            ranked.append((-quality, index, options))
    for _, _, options in sorted(ranked):
        for media in options:
            if media not in excluded:
                return media
    raise NotAcceptable(
        f"Accept: none of {accept!r} is offered; use one of {', '.join(MESH_MEDIA_TYPES)}"
    )


def _obj_header(mesh: MeshModel) -> str:
    st = mesh.stats
    values = {
        "method": st.method,
        "eps": st.eps,
        "error_bound": st.error_bound,
        "measured_error": st.measured_error,
        "digest": st.digest,
    }
    return "mmt tessellation service: " + ", ".join(
        f"{k}={v}" for k, v in values.items() if v is not None
    )


def encode_mesh(mesh: MeshModel, media_type: str) -> bytes:
    """The response body of ``mesh`` as ``media_type`` (one of :data:`MESH_MEDIA_TYPES`)."""
    if media_type == JSON:
        return encode_json(mesh)
    if media_type == MSGPACK:
        return encode_msgpack(mesh)
    if media_type in FILE_SUFFIXES:
        return mesh_file_bytes(
            mesh.vertices, mesh.faces, mesh.normals, FILE_SUFFIXES[media_type], _obj_header(mesh)
        )
    raise NotAcceptable(f"Accept: {media_type!r} is not offered")


def _fmt(value: float | int | None) -> str | None:
    if value is None:
        return None
    # repr: the shortest text that reads back as the same float (a bound printed
    # with fewer digits could round below itself)
    return repr(float(value)) if isinstance(value, float) else str(value)


def stats_headers(mesh: MeshModel) -> dict[str, str]:
    """``X-Triangles``, ``X-Vertices``, ``X-Error-Bound``, ``X-Measured-Error``, ``X-Method``,
    ``X-Eps``, ``X-Seconds``, ``X-Digest`` (the ones that are known)."""
    st = mesh.stats
    pairs = {
        "X-Triangles": _fmt(st.triangles),
        "X-Vertices": _fmt(st.vertices),
        "X-Error-Bound": _fmt(st.error_bound),
        "X-Measured-Error": _fmt(st.measured_error),
        "X-Method": st.method,
        "X-Eps": _fmt(st.eps),
        "X-Seconds": _fmt(st.seconds),
        "X-Digest": st.digest,
    }
    return {k: v for k, v in pairs.items() if v is not None}
