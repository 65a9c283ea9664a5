"""Canonical digests: the cache key and the ``ETag`` of a mesh.

* :func:`surface_digest` hashes the *validated* geometry, never the request
  text: degrees, shapes and float64 little-endian bytes of the knots, control
  points and weights (omitted weights hash as ones; ``-0.0`` as ``0.0``). Two
  requests that describe the same surfaces in JSON, msgpack, with or without
  explicit unit weights or with other names get the same digest.
* :func:`mesh_digest` adds eps (float64 bytes), the method and the software
  version, so a new tessellator never answers a stale ``If-None-Match``.
"""

from __future__ import annotations

import hashlib
import struct
from collections.abc import Sequence

import numpy as np

from protocol.messages import PROTOCOL_VERSION
from protocol.surface import SurfaceModel
from protocol.version import __version__

#: Length of a digest in hex characters (blake2b with 32-byte output).
DIGEST_HEX_LENGTH = 64
DIGEST_PATTERN = f"^[0-9a-f]{{{DIGEST_HEX_LENGTH}}}$"


def _canonical_f8(array: np.ndarray) -> bytes:
    # + 0.0 turns -0.0 into 0.0: the same geometry must give the same bytes
    return (np.ascontiguousarray(array, dtype="<f8") + 0.0).tobytes()


def surface_digest(surfaces: Sequence[SurfaceModel]) -> str:
    """Hex blake2b-256 of the canonical encoding of ``surfaces`` (order matters)."""
    h = hashlib.blake2b(digest_size=32, person=b"mmt-surfaces-v1")
    h.update(struct.pack("<q", len(surfaces)))
    for s in surfaces:
        n_u, n_v = s.control_points.shape[:2]
        header = (s.degree_u, s.degree_v, n_u, n_v, s.knots_u.size, s.knots_v.size)
        h.update(struct.pack("<6q", *header))
        for array in (s.knots_u, s.knots_v, s.control_points, s.weights_or_ones):
            h.update(_canonical_f8(array))
    return h.hexdigest()


def mesh_digest(surfaces_hex: str, eps: float, method: str) -> str:
    """Hex blake2b-256 of (surface digest, eps, method, software and protocol version)."""
    h = hashlib.blake2b(digest_size=32, person=b"mmt-mesh-v1")
    h.update(bytes.fromhex(surfaces_hex))
    h.update(struct.pack("<d", float(eps)))
    h.update(method.encode())
    h.update(f"\0mmt {__version__} protocol {PROTOCOL_VERSION}".encode())
    return h.hexdigest()
