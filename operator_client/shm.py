"""Shared memory between the client and the haptic process: meshes and ring buffers.

* :class:`SharedArrays` - named numpy arrays in one POSIX shared-memory
  segment (a small JSON header says where each lives). The creator owns and
  unlinks it; others attach without Python's resource tracker (which would
  otherwise unlink the segment when an *attaching* process exits).
* **Double-buffered mesh swap** - the client builds a new mesh into a *new*
  segment (the back buffer) while the haptic loop keeps reading the current
  one (the front buffer); a ``SET_GEOMETRY`` command names the new segment,
  the loop attaches it between ticks and swaps one table row (O(1), never
  a copy), and answers ``RELEASED`` with the old segment's name, after which
  the client unlinks it. :class:`GeometryPublisher` is the client's half.
* :class:`SPSCRing` - a lock-free single-producer/single-consumer ring of
  fixed-size records in shared memory (commands in, per-tick state out,
  events out). A full ring drops the new record (counted), it never blocks
  the producer.

Memory ordering of the ring (why it is correct on any CPU, not only x86-64):
each index is an aligned 8-byte word written by one side only, on its own
cache line. The producer writes the record, then publishes it by storing
``head``; the consumer loads ``head``, reads the record, then stores
``tail``; the producer loads ``tail`` before it overwrites a slot. On x86-64
(total store order) plain loads and stores already keep that order, but on
weakly ordered CPUs (ARMv8 laptops, Jetson boards, POWER) a plain store of
``head`` may become visible before the record's bytes, and a consumer may
read a slot before its ``head`` load. So every index access goes through
:func:`load_acquire` / :func:`store_release`: numba intrinsics that emit
LLVM ``load atomic ... acquire`` and ``store atomic ... release`` on the
index word (a single-copy-atomic 64-bit access). Release orders *all* of the
thread's earlier loads and stores (the numpy copy of the record included:
it is an opaque call that completes before the store in program order)
before the index store; acquire orders all later accesses after the load.
That is the C11 release/acquire pairing: a consumer that sees ``head = h``
sees every byte of the records before ``h``, and a producer that sees
``tail = t`` overwrites no slot before the consumer has finished reading
it. LLVM lowers these to plain ``mov`` on x86-64 (no cost), ``stlr`` /
``ldar`` on AArch64, ``lwsync`` + ``isync`` sequences on POWER and
``dmb ish`` on 32-bit ARM. A context switch in between is a full barrier
in the kernel. Each side caches the other's index and reloads it only when
the ring looks full (producer) or empty (consumer); indices only grow, so a
stale cached value is conservative.
"""

from __future__ import annotations

import json
import mmap
import os
import secrets
from multiprocessing import shared_memory
from typing import Any

import numba as nb
import numpy as np
from numba import types
from numba.extending import intrinsic

from operator_client.world import ObjectGeometry

try:  # POSIX shared memory without the resource tracker, for attaching
    import _posixshmem
except ImportError:  # pragma: no cover - non-POSIX platforms
    _posixshmem = None

MAGIC = b"MMTSHM01"
ALIGN = 64
MAX_HEADER = 1 << 20


def _align(n: int) -> int:
    return (n + ALIGN - 1) // ALIGN * ALIGN


def new_name(prefix: str = "mmt") -> str:
    """A fresh segment name (short: macOS limits names to 31 characters)."""
    return f"{prefix}_{os.getpid() % 100000}_{secrets.token_hex(4)}"


class _Segment:
    """An mmap of a named segment: created (owned) or attached."""

    def __init__(self, name: str, size: int = 0, create: bool = False) -> None:
        self.name = name
        self.owner = create
        if create:
            self._shm = shared_memory.SharedMemory(name=name, create=True, size=size)
            self.buf = self._shm.buf
            self._mmap = None
        elif _posixshmem is not None:
            self._shm = None
            fd = _posixshmem.shm_open("/" + name, os.O_RDWR, mode=0o600)
            try:
                size = os.fstat(fd).st_size
                self._mmap = mmap.mmap(fd, size)
            finally:
                os.close(fd)
            self.buf = memoryview(self._mmap)
        else:  # pragma: no cover
            self._shm = shared_memory.SharedMemory(name=name)
            self.buf = self._shm.buf
            self._mmap = None

    @property
    def size(self) -> int:
        return len(self.buf)

    def close(self) -> None:
        buf, self.buf = self.buf, None
        if buf is None:
            return
        try:
            if self._shm is not None:
                buf = None
                self._shm.close()
            else:
                buf.release()
                self._mmap.close()
        except BufferError:
            pass  # a view is still alive somewhere; the mapping goes with it

    def unlink(self) -> None:
        if self._shm is not None and self.owner:
            try:
                self._shm.unlink()
            except FileNotFoundError:
                pass


class SharedArrays:
    """Named arrays in one shared-memory segment.

    ``arrays`` are views into the segment: valid until :meth:`close`.
    """

    def __init__(self, segment: _Segment, arrays: dict[str, np.ndarray], info: dict) -> None:
        self._segment = segment
        self.arrays = arrays
        self.info = info

    @property
    def name(self) -> str:
        return self._segment.name

    @property
    def nbytes(self) -> int:
        return self._segment.size

    @classmethod
    def create(
        cls, arrays: dict[str, np.ndarray], info: dict | None = None, name: str | None = None
    ) -> SharedArrays:
        """Copy ``arrays`` into a new segment (this process owns it)."""
        layout = []
        offset = 0
        for key, arr in arrays.items():
            arr = np.ascontiguousarray(arr)
            layout.append(
                {"name": key, "dtype": arr.dtype.str, "shape": list(arr.shape), "offset": offset}
            )
            offset = _align(offset + arr.nbytes)
        header = json.dumps({"arrays": layout, "info": info or {}}).encode()
        if len(header) > MAX_HEADER:
            raise ValueError("shared arrays: header too large")
        data_start = _align(len(MAGIC) + 8 + len(header))
        segment = _Segment(name or new_name(), size=max(data_start + offset, 1), create=True)
        try:
            buf = segment.buf
            buf[: len(MAGIC)] = MAGIC
            buf[len(MAGIC) : len(MAGIC) + 8] = len(header).to_bytes(8, "little")
            buf[len(MAGIC) + 8 : len(MAGIC) + 8 + len(header)] = header
            views = {}
            for entry, arr in zip(layout, arrays.values(), strict=True):
                view = np.ndarray(
                    entry["shape"],
                    np.dtype(entry["dtype"]),
                    buffer=buf,
                    offset=data_start + entry["offset"],
                )
                view[...] = arr
                views[entry["name"]] = view
        except BaseException:
            segment.close()
            segment.unlink()
            raise
        return cls(segment, views, info or {})

    @classmethod
    def attach(cls, name: str) -> SharedArrays:
        """Map an existing segment; ``FileNotFoundError`` if it is gone, ``ValueError`` if bad."""
        segment = _Segment(name)
        try:
            buf = segment.buf
            if bytes(buf[: len(MAGIC)]) != MAGIC:
                raise ValueError(f"shared memory {name!r} is not an MMT array segment")
            n = int.from_bytes(buf[len(MAGIC) : len(MAGIC) + 8], "little")
            if n > MAX_HEADER:
                raise ValueError(f"shared memory {name!r}: bad header length")
            doc = json.loads(bytes(buf[len(MAGIC) + 8 : len(MAGIC) + 8 + n]))
            data_start = _align(len(MAGIC) + 8 + n)
            views = {}
            for entry in doc["arrays"]:
                views[entry["name"]] = np.ndarray(
                    entry["shape"],
                    np.dtype(entry["dtype"]),
                    buffer=buf,
                    offset=data_start + entry["offset"],
                )
        except BaseException:
            segment.close()
            raise
        return cls(segment, views, doc.get("info", {}))

    def close(self) -> None:
        """Drop the views and unmap (the segment lives on until unlinked)."""
        self.arrays = {}
        self._segment.close()

    def unlink(self) -> None:
        """Remove the segment's name (creator only); mappings stay valid until closed."""
        self._segment.unlink()


def publish_geometry(geometry: ObjectGeometry, name: str | None = None) -> SharedArrays:
    """Put an :class:`operator_client.world.ObjectGeometry` into shared memory."""
    return SharedArrays.create(geometry.arrays, geometry.info, name)


def attach_geometry(name: str) -> tuple[ObjectGeometry, SharedArrays]:
    """The :class:`ObjectGeometry` in segment ``name`` (zero-copy views) and its handle."""
    shared = SharedArrays.attach(name)
    try:
        return ObjectGeometry(shared.arrays, shared.info), shared
    except BaseException:
        shared.close()
        raise


class GeometryPublisher:
    """The client's side of the double buffer: segments it created, by name.

    ``publish`` makes the back buffer; ``release(name)`` (on the loop's
    ``RELEASED``) unlinks a segment the loop no longer reads.
    """

    def __init__(self) -> None:
        self.segments: dict[str, SharedArrays] = {}

    def publish(self, geometry: ObjectGeometry) -> str:
        shared = publish_geometry(geometry)
        self.segments[shared.name] = shared
        return shared.name

    def release(self, name: str) -> bool:
        shared = self.segments.pop(name, None)
        if shared is None:
            return False
        shared.close()
        shared.unlink()
        return True

    def close(self) -> None:
        for name in list(self.segments):
            self.release(name)


@intrinsic
def _load_acquire_word(typingctx, word):  # pragma: no cover - compiled
    """``load atomic i64 acquire`` of ``word[0]`` (an aligned int64 array)."""
    if not (isinstance(word, types.Array) and word.dtype == types.int64):
        return None

    def codegen(context, builder, signature, args):
        array = context.make_array(signature.args[0])(context, builder, value=args[0])
        return builder.load_atomic(array.data, "acquire", 8)

    return types.int64(word), codegen


@intrinsic
def _store_release_word(typingctx, word, value):  # pragma: no cover - compiled
    """``store atomic i64 release`` of ``value`` into ``word[0]``."""
    if not (isinstance(word, types.Array) and word.dtype == types.int64):
        return None

    def codegen(context, builder, signature, args):
        array = context.make_array(signature.args[0])(context, builder, value=args[0])
        builder.store_atomic(args[1], array.data, "release", 8)
        return context.get_dummy_value()

    return types.void(word, types.int64), codegen


_WORD = types.int64[::1]


@nb.njit(types.int64(_WORD), cache=True, nogil=True)
def load_acquire(word):  # pragma: no cover - compiled
    """``word[0]``, loaded with acquire ordering (see the module docstring)."""
    return _load_acquire_word(word)


@nb.njit(types.void(_WORD, types.int64), cache=True, nogil=True)
def store_release(word, value):  # pragma: no cover - compiled
    """``word[0] = value`` with release ordering (see the module docstring)."""
    _store_release_word(word, value)


_HEAD = 0  # producer's index (bytes 0-7)
_META = 8  # capacity, itemsize (bytes 8-23)
_TAIL = 64  # consumer's index, own cache line
_DATA = 128


class SPSCRing:
    """Lock-free single-producer / single-consumer ring of ``dtype`` records.

    Use ``np.dtype((np.float64, (width,)))`` for rows of floats, or a
    structured dtype. One process pushes, one pops.
    """

    def __init__(self, segment: _Segment, dtype: np.dtype) -> None:
        self._segment = segment
        buf = segment.buf
        self._head = np.ndarray((1,), np.int64, buffer=buf, offset=_HEAD)
        self._tail = np.ndarray((1,), np.int64, buffer=buf, offset=_TAIL)
        meta = np.ndarray((2,), np.int64, buffer=buf, offset=_META)
        self.dtype = np.dtype(dtype)
        self.capacity = int(meta[0])
        if int(meta[1]) != self.dtype.itemsize:
            raise ValueError(
                f"ring {segment.name!r}: record size {int(meta[1])}, expected {self.dtype.itemsize}"
            )
        self._data = np.ndarray((self.capacity,), self.dtype, buffer=buf, offset=_DATA)
        self.dropped = 0
        # each side's view of the other's index (refreshed only when needed)
        self._seen_tail = load_acquire(self._tail)
        self._seen_head = load_acquire(self._head)

    @property
    def name(self) -> str:
        return self._segment.name

    @classmethod
    def create(cls, capacity: int, dtype: np.dtype, name: str | None = None) -> SPSCRing:
        if capacity < 1:
            raise ValueError("capacity: must be >= 1")
        dtype = np.dtype(dtype)
        segment = _Segment(name or new_name("ring"), _DATA + capacity * dtype.itemsize, create=True)
        meta = np.ndarray((2,), np.int64, buffer=segment.buf, offset=_META)
        meta[0], meta[1] = capacity, dtype.itemsize
        store_release(np.ndarray((1,), np.int64, buffer=segment.buf, offset=_HEAD), 0)
        store_release(np.ndarray((1,), np.int64, buffer=segment.buf, offset=_TAIL), 0)
        del meta
        return cls(segment, dtype)

    @classmethod
    def attach(cls, name: str, dtype: np.dtype) -> SPSCRing:
        return cls(_Segment(name), dtype)

    def __len__(self) -> int:
        return int(load_acquire(self._head) - load_acquire(self._tail))

    def push(self, record: Any) -> bool:
        """Append one record; False (and ``dropped += 1``) if the ring is full. Producer only."""
        head = int(self._head[0])  # only this side writes it
        if head - self._seen_tail >= self.capacity:
            self._seen_tail = load_acquire(self._tail)
            if head - self._seen_tail >= self.capacity:
                self.dropped += 1
                return False
        self._data[head % self.capacity] = record
        store_release(self._head, head + 1)  # publish after the record is written
        return True

    def _available(self, tail: int) -> int:
        if self._seen_head == tail:
            self._seen_head = load_acquire(self._head)
        return self._seen_head - tail

    def pop(self) -> Any | None:
        """The oldest record (a copy), or None if empty. Consumer only."""
        tail = int(self._tail[0])  # only this side writes it
        if self._available(tail) <= 0:
            return None
        record = self._data[tail % self.capacity].copy()
        store_release(self._tail, tail + 1)  # the slot may be reused after this
        return record

    def pop_many(self, limit: int | None = None) -> np.ndarray:
        """Up to ``limit`` oldest records as a new array (shape (n,) + record shape)."""
        tail = int(self._tail[0])
        self._seen_head = load_acquire(self._head)
        n = self._seen_head - tail
        if limit is not None:
            n = min(n, limit)
        if n <= 0:
            return np.empty((0,), self.dtype)
        start = tail % self.capacity
        first = min(n, self.capacity - start)
        out = np.concatenate([self._data[start : start + first], self._data[: n - first]])
        store_release(self._tail, tail + n)
        return out

    def close(self) -> None:
        del self._head, self._tail, self._data
        self._segment.close()

    def unlink(self) -> None:
        self._segment.unlink()


def float_ring_dtype(width: int) -> np.dtype:
    """Record dtype of a ring of ``width`` float64 values."""
    return np.dtype((np.float64, (width,)))
