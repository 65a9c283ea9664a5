"""Shared-memory meshes (double-buffered swap) and SPSC ring buffers."""

from __future__ import annotations

import multiprocessing

import numpy as np
import pytest

from operator_client.meshes import box
from operator_client.proxy import ProxyRenderer
from operator_client.shm import (
    MESSAGE_DTYPE,
    GeometryPublisher,
    SharedArrays,
    SPSCRing,
    attach_geometry,
    float_ring_dtype,
)
from operator_client.world import Material, ObjectGeometry, Pose, World, WorldObject


def test_shared_arrays_round_trip_and_zero_copy():
    arrays = {"a": np.arange(10.0).reshape(5, 2), "b": np.arange(7, dtype=np.int64)}
    owner = SharedArrays.create(arrays, {"eps": 0.1})
    try:
        other = SharedArrays.attach(owner.name)
        assert other.info == {"eps": 0.1}
        np.testing.assert_array_equal(other.arrays["a"], arrays["a"])
        np.testing.assert_array_equal(other.arrays["b"], arrays["b"])
        owner.arrays["b"][3] = 99  # same memory
        assert other.arrays["b"][3] == 99
        other.close()
    finally:
        owner.close()
        owner.unlink()
    with pytest.raises(FileNotFoundError):
        SharedArrays.attach(owner.name)


def test_attach_rejects_foreign_segments():
    ring = SPSCRing.create(4, float_ring_dtype(2))
    try:
        with pytest.raises(ValueError, match="not an MMT array segment"):
            SharedArrays.attach(ring.name)
    finally:
        ring.close()
        ring.unlink()


def test_double_buffered_swap_keeps_the_front_buffer_valid():
    """The loop renders from the front mesh while the back one is built; the swap is a
    table-row change; the old segment is released only after the swap."""
    small, big = box((0.01, 0.01, 0.01)), box((0.02, 0.02, 0.02))
    pub = GeometryPublisher()
    try:
        front_name = pub.publish(
            ObjectGeometry.from_mesh(small.vertices, small.faces, small.normals, 1.0)
        )
        front, front_handle = attach_geometry(front_name)
        world = World([WorldObject("box", Pose(), Material(1000.0), front)])
        r = ProxyRenderer(world, 0.001)
        r.reset([0, 0, 0.05])
        for _ in range(10):
            r.step(np.array([0, 0, 0.009]), 0.001)
        f_small = r.force
        back_name = pub.publish(ObjectGeometry.from_mesh(big.vertices, big.faces, big.normals, 1.0))
        back, back_handle = attach_geometry(back_name)
        # the loop keeps running on the front buffer while the back one exists
        r.step(np.array([0, 0, 0.009]), 0.001)
        assert r.force == pytest.approx(f_small)
        old = world.set_geometry(0, back)  # the swap
        assert old is front and world.table[0, 0] == back.arrays["tri"].ctypes.data
        old.arrays = {}
        front_handle.close()
        assert pub.release(front_name)  # the client unlinks on RELEASED
        assert set(pub.segments) == {back_name}
        r.depenetrate()
        for _ in range(10):
            r.step(np.array([0, 0, 0.018]), 0.001)
        assert r.proxy[2] == pytest.approx(0.021, abs=1e-5)  # renders the new mesh
        back.arrays = {}
        back_handle.close()
    finally:
        pub.close()
    assert pub.segments == {}


def test_ring_fifo_wraparound_and_full():
    ring = SPSCRing.create(4, float_ring_dtype(3))
    try:
        other = SPSCRing.attach(ring.name, float_ring_dtype(3))
        for i in range(4):
            assert ring.push(np.full(3, float(i)))
        assert not ring.push(np.full(3, 9.0)) and ring.dropped == 1
        assert len(other) == 4
        np.testing.assert_array_equal(other.pop(), [0, 0, 0])
        assert ring.push(np.full(3, 4.0))  # wraps around
        rows = other.pop_many()
        np.testing.assert_array_equal(rows[:, 0], [1, 2, 3, 4])
        assert other.pop() is None and other.pop_many().shape == (0, 3)
        for _ in range(3):  # many laps
            for i in range(3):
                ring.push(np.full(3, float(i)))
            np.testing.assert_array_equal(other.pop_many(2)[:, 0], [0, 1])
            np.testing.assert_array_equal(other.pop_many()[:, 0], [2])
        other.close()
    finally:
        ring.close()
        ring.unlink()


def test_ring_checks_record_size():
    ring = SPSCRing.create(4, float_ring_dtype(3))
    try:
        with pytest.raises(ValueError, match="record size"):
            SPSCRing.attach(ring.name, float_ring_dtype(4))
    finally:
        ring.close()
        ring.unlink()


def test_message_ring_records():
    ring = SPSCRing.create(8, MESSAGE_DTYPE)
    try:
        v = np.arange(12.0)
        ring.push((6, 2, v, b"mmt_segment"))
        rec = ring.pop()
        assert int(rec["kind"]) == 6 and int(rec["object"]) == 2
        assert rec["text"] == b"mmt_segment"
        np.testing.assert_array_equal(rec["values"], v)
    finally:
        ring.close()
        ring.unlink()


def _producer(name: str, n: int) -> None:
    ring = SPSCRing.attach(name, float_ring_dtype(2))
    i = 0
    while i < n:
        if ring.push(np.array([i, 2.0 * i])):
            i += 1
    ring.close()


def test_ring_across_processes_loses_and_reorders_nothing():
    n = 20_000
    ring = SPSCRing.create(64, float_ring_dtype(2))  # small: producer and consumer lap often
    try:
        p = multiprocessing.get_context("spawn").Process(target=_producer, args=(ring.name, n))
        p.start()
        got = []
        while len(got) < n:
            rows = ring.pop_many()
            got.extend(rows[:, 0].tolist())
            if rows.shape[0]:
                assert np.all(rows[:, 1] == 2 * rows[:, 0])  # no torn records
            elif not p.is_alive() and len(ring) == 0:
                break
        p.join(timeout=30)
        assert got == list(range(n))
    finally:
        ring.close()
        ring.unlink()
