"""Wire formats of the MMT testbed: pydantic models with JSON and msgpack encodings.

The bottom layer: it imports nothing from the other packages, and holds what
every layer shares (errors, the version, the method and shape names).

* :mod:`protocol.surface` - the fixed NURBS surface format.
* :mod:`protocol.mesh` - the mesh format; :mod:`protocol.scene` - scene files.
* :mod:`protocol.tessellation` - tessellation requests, the method names and their validator.
* :mod:`protocol.arrays` - numpy arrays as nested lists (JSON) or raw bytes (msgpack).
* :mod:`protocol.codec` - size-limited decoders, one-line :class:`ProtocolError`.
* :mod:`protocol.messages` - the versioned :class:`Message` base.
* :mod:`protocol.units` - model units <-> SI; :mod:`protocol.rotation` - quaternions <-> matrices.
* :mod:`protocol.errors` - user errors (:class:`UsageError`, ``USER_ERRORS``).
* :mod:`protocol.version` - the package version, from its metadata.
"""

from protocol.codec import (
    ProtocolError,
    decode_json,
    decode_msgpack,
    encode_json,
    encode_msgpack,
    load_json,
    load_msgpack,
)
from protocol.messages import PROTOCOL_VERSION, Message, surfaces_from_document
from protocol.surface import MAX_CONTROL_POINTS, MAX_DEGREE, SurfaceModel, SurfaceSetModel

__all__ = [
    "MAX_CONTROL_POINTS",
    "MAX_DEGREE",
    "PROTOCOL_VERSION",
    "Message",
    "ProtocolError",
    "SurfaceModel",
    "SurfaceSetModel",
    "decode_json",
    "decode_msgpack",
    "encode_json",
    "encode_msgpack",
    "load_json",
    "load_msgpack",
    "surfaces_from_document",
]
