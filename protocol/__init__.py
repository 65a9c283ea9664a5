"""Wire formats of the MMT testbed: pydantic models with JSON and msgpack encodings.

* :mod:`protocol.surface` - the fixed NURBS surface format.
* :mod:`protocol.arrays` - numpy arrays as nested lists (JSON) or raw bytes (msgpack).
* :mod:`protocol.codec` - size-limited decoders, one-line :class:`ProtocolError`.
* :mod:`protocol.messages` - the versioned :class:`Message` base.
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
