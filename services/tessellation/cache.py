"""Size-bounded LRU cache of meshes and their encoded responses, keyed by mesh digest.

An entry holds the mesh (float32/uint32 arrays) and, filled lazily, the bytes
of each response format asked for, so a repeated request is a dictionary
lookup plus a socket write. The budget counts every array and every encoded
body; adding bytes evicts least-recently-used entries until the total fits.
An entry larger than the whole budget is served but not kept.

Used only from the event-loop thread (no locking needed).
"""

from __future__ import annotations

import hashlib
from collections import OrderedDict
from dataclasses import dataclass, field

from protocol.mesh import MeshModel

#: Media type -> the suffix of its ETag.
FORMAT_TAGS = {
    "application/json": "json",
    "application/msgpack": "msgpack",
    "model/obj": "obj",
    "model/stl": "stl",
    "model/gltf-binary": "glb",
}


def entry_key(digest: str, measured: bool) -> str:
    return digest + ("+measured" if measured else "")


@dataclass
class CachedMesh:
    """One tessellation result.

    ``digest`` is the mesh digest (the ``ETag`` adds the representation); ``surfaces_digest`` the
    digest of the geometry alone; ``encodings`` maps a media type to its body;
    ``headers`` are the response headers every answer about this mesh carries.
    """

    digest: str
    surfaces_digest: str
    eps: float
    method: str
    mesh: MeshModel
    encodings: dict[str, bytes] = field(default_factory=dict)
    headers: dict[str, str] = field(default_factory=dict)

    @property
    def measured(self) -> bool:
        return self.mesh.stats.measured_error is not None

    @property
    def key(self) -> str:
        """Cache key: the measured and the plain response of one mesh differ in their
        stats, so each is its own entry (and its own ETag)."""
        return entry_key(self.digest, self.measured)

    def etag(self, media_type: str) -> str:
        """Strong ETag of one representation: the key plus the format (a JSON body
        and an STL body of the same mesh are different bytes)."""
        return f'"{self.key}.{FORMAT_TAGS.get(media_type, "bin")}"'

    @property
    def mesh_bytes(self) -> int:
        m = self.mesh
        return int(m.vertices.nbytes + m.faces.nbytes + m.normals.nbytes) + 1024

    @property
    def nbytes(self) -> int:
        return self.mesh_bytes + sum(len(body) for body in self.encodings.values())


class MeshCache:
    """LRU over :class:`CachedMesh` with a byte budget ``max_bytes``."""

    def __init__(self, max_bytes: int) -> None:
        self.max_bytes = int(max_bytes)
        self._entries: OrderedDict[str, CachedMesh] = OrderedDict()
        self._bytes = 0
        self.evictions = 0

    def __len__(self) -> int:
        return len(self._entries)

    def __contains__(self, key: str) -> bool:
        return key in self._entries

    @property
    def nbytes(self) -> int:
        return self._bytes

    def get(self, key: str) -> CachedMesh | None:
        """The entry under ``key`` (:func:`entry_key`; now most recently used) or ``None``."""
        entry = self._entries.get(key)
        if entry is not None:
            self._entries.move_to_end(key)
        return entry

    def put(self, entry: CachedMesh) -> bool:
        """Store or replace ``entry``; False if it alone exceeds the budget (not stored)."""
        self._drop(entry.key)
        size = entry.nbytes
        if size > self.max_bytes:
            return False
        self._make_room(size)
        self._entries[entry.key] = entry
        self._bytes += size
        return True

    def add_encoding(self, entry: CachedMesh, media_type: str, body: bytes) -> None:
        """Keep ``body`` as the ``media_type`` response of ``entry`` if the budget allows."""
        if self._entries.get(entry.key) is not entry or media_type in entry.encodings:
            return
        if entry.nbytes + len(body) > self.max_bytes:
            return  # serving it is fine, keeping it would evict everything else
        self._entries.move_to_end(entry.key)
        self._make_room(len(body), keep=entry.key)
        entry.encodings[media_type] = body
        self._bytes += len(body)

    def _make_room(self, size: int, keep: str | None = None) -> None:
        while self._entries and self._bytes + size > self.max_bytes:
            oldest = next(iter(self._entries))
            if oldest == keep:
                break
            self._drop(oldest)
            self.evictions += 1

    def _drop(self, key: str) -> None:
        old = self._entries.pop(key, None)
        if old is not None:
            self._bytes -= old.nbytes


class ValidatedRequests:
    """LRU memo: exact request bytes -> what they validated to (count-bounded).

    Validating a small surface costs far more than serving its cached mesh
    (numpy checks on tiny arrays), so a byte-identical repeat of a request that
    already passed validation skips straight to the cache lookup. The key is a
    hash of the body and its media type; the value is plain data
    ``(surfaces_digest, mesh_digest, measure)``. Validation depends only on
    those bytes and the app's fixed settings, so a memo hit is exact.
    """

    def __init__(self, max_entries: int = 4096, max_body_bytes: int = 64 * 1024) -> None:
        self.max_entries, self.max_body_bytes = max_entries, max_body_bytes
        self._entries: OrderedDict[bytes, tuple[str, str, bool]] = OrderedDict()

    def __len__(self) -> int:
        return len(self._entries)

    def key(self, body: bytes, media_type: str) -> bytes | None:
        """The memo key, or None for bodies too large to be worth remembering."""
        if len(body) > self.max_body_bytes:
            return None
        h = hashlib.blake2b(media_type.encode(), digest_size=16)
        h.update(b"\0")
        h.update(body)
        return h.digest()

    def get(self, key: bytes | None) -> tuple[str, str, bool] | None:
        if key is None:
            return None
        found = self._entries.get(key)
        if found is not None:
            self._entries.move_to_end(key)
        return found

    def put(self, key: bytes | None, value: tuple[str, str, bool]) -> None:
        if key is None:
            return
        self._entries[key] = value
        self._entries.move_to_end(key)
        while len(self._entries) > self.max_entries:
            self._entries.popitem(last=False)
