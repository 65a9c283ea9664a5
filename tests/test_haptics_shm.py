"""Shared-memory meshes (double-buffered swap) and SPSC ring buffers."""

from __future__ import annotations

import multiprocessing
import re

import numba as nb
import numpy as np
import pytest

from operator_client import shm
from operator_client.meshes import box
from operator_client.proxy import ProxyRenderer
from operator_client.records import (
    MESSAGE_DTYPE,
    Command,
    material_message,
    message,
    message_text,
    pose_message,
    read_material,
    read_pose,
)
from operator_client.shm import (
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
        ring.push(message(Command.SET_GEOMETRY, 2, "mmt_segment"))
        pose = Pose.from_quaternion((0.5, 0.5, -0.5, 0.5), (0.01, -0.02, 0.03))
        ring.push(pose_message(1, pose))
        material = Material(1234.0, 2.5, 0.4, 0.3, False)
        ring.push(material_message(3, material))
        rec = ring.pop()
        assert int(rec["kind"]) == Command.SET_GEOMETRY and int(rec["object"]) == 2
        assert message_text(rec) == "mmt_segment"
        rec = ring.pop()
        assert int(rec["kind"]) == Command.SET_POSE and int(rec["object"]) == 1
        got = read_pose(rec)
        np.testing.assert_allclose(got.rotation, pose.rotation, atol=1e-12)
        np.testing.assert_array_equal(got.translation, [0.01, -0.02, 0.03])
        # first column of R(w, x, y, z): (1 - 2(y^2 + z^2), 2(xy + wz), 2(xz - wy)) = (0, 0, 1)
        np.testing.assert_allclose(got.rotation[:, 0], [0, 0, 1], atol=1e-12)
        rec = ring.pop()
        assert int(rec["kind"]) == Command.SET_MATERIAL and int(rec["object"]) == 3
        assert read_material(rec) == material
        assert ring.pop() is None
    finally:
        ring.close()
        ring.unlink()


# -- memory ordering of the ring -----------------------------------------------------


def _fresh_ir(func, signature) -> str:
    """LLVM IR of ``func`` compiled anew (the cached build cannot be inspected)."""
    fresh = nb.njit(signature, cache=False)(func.py_func)
    return fresh.inspect_llvm(fresh.signatures[0])


def _atomic_lines(ir: str) -> list[str]:
    return [
        line.strip()
        for line in ir.splitlines()
        if re.search(r"\batomic\b.*(acquire|release)", line)
    ]


def test_ring_indices_are_release_stores_and_acquire_loads():
    word = nb.types.int64[::1]
    loads = _atomic_lines(_fresh_ir(shm.load_acquire, nb.types.int64(word)))
    stores = _atomic_lines(_fresh_ir(shm.store_release, nb.types.void(word, nb.types.int64)))
    assert len(loads) == 1 and re.match(
        r"%\S+ = load atomic i64, ptr %\S+ acquire, align 8", loads[0]
    )
    assert len(stores) == 1 and re.match(
        r"store atomic i64 %\S+, ptr %\S+ release, align 8", stores[0]
    )
    a = np.zeros(1, np.int64)
    shm.store_release(a, 41)
    assert shm.load_acquire(a) == 41 and a[0] == 41


@pytest.mark.parametrize(
    ("triple", "store", "load"),
    [
        ("aarch64-unknown-linux-gnu", r"\bstlr\b", r"\bldar\b"),  # ARMv8: Apple, Jetson, Graviton
        ("powerpc64le-unknown-linux-gnu", r"\blwsync\b", r"\bisync\b"),
    ],
)
def test_the_same_instructions_are_ordered_on_weak_memory_cpus(triple, store, load):
    """The ring's exact atomic instructions, lowered for weakly ordered CPUs, carry the
    barriers that plain stores would not (x86-64 needs none: its loads and stores are
    already ordered this way)."""
    import llvmlite.binding as llvm

    word = nb.types.int64[::1]
    (ld,) = _atomic_lines(_fresh_ir(shm.load_acquire, nb.types.int64(word)))
    (st,) = _atomic_lines(_fresh_ir(shm.store_release, nb.types.void(word, nb.types.int64)))
    ld = re.sub(r"ptr %\S+", "ptr %p", re.sub(r"^%\S+ =", "%x =", ld))
    st = re.sub(r"i64 %\S+,", "i64 %v,", re.sub(r"ptr %\S+", "ptr %p", st))
    module = (
        f"define void @publish(ptr %p, i64 %v) {{\n  {st}\n  ret void\n}}\n"
        f"define i64 @observe(ptr %p) {{\n  {ld}\n  ret i64 %x\n}}\n"
    )
    llvm.initialize_all_targets()
    llvm.initialize_all_asmprinters()
    try:
        target = llvm.Target.from_triple(triple)
    except RuntimeError:
        pytest.skip(f"this LLVM has no {triple} back end")
    parsed = llvm.parse_assembly(module)
    parsed.triple = triple
    asm = target.create_target_machine().emit_assembly(parsed)
    publish, observe = asm.split("observe:")[0], asm.split("observe:")[1]
    assert re.search(store, publish), publish
    assert re.search(load, observe), observe
    plain = llvm.parse_assembly(
        module.replace(" atomic", "").replace(" release", "").replace(" acquire", "")
    )
    plain.triple = triple
    plain_asm = target.create_target_machine().emit_assembly(plain)
    assert not re.search(store, plain_asm.split("observe:")[0])  # the barrier is the atomics'


def test_every_push_and_pop_goes_through_the_ordered_accesses(monkeypatch):
    calls = {"load": 0, "store": 0}
    real_load, real_store = shm.load_acquire, shm.store_release

    def load(word):
        calls["load"] += 1
        return real_load(word)

    def store(word, value):
        calls["store"] += 1
        real_store(word, value)

    monkeypatch.setattr(shm, "load_acquire", load)
    monkeypatch.setattr(shm, "store_release", store)
    ring = SPSCRing.create(2, float_ring_dtype(1))
    try:
        calls.update(load=0, store=0)
        assert ring.push(np.ones(1)) and calls["store"] == 1  # publish head
        assert ring.pop() is not None and calls == {"load": 1, "store": 2}  # see head, free slot
        assert ring.pop() is None and calls["load"] == 2  # empty: head looked at again
        ring.push(np.ones(1))
        ring.push(np.ones(1))
        loads = calls["load"]
        assert not ring.push(np.ones(1)) and calls["load"] == loads + 1  # full: tail re-read
    finally:
        ring.close()
        ring.unlink()


RECORD = np.dtype([("seq", "<i8"), ("payload", "<f8", (30,)), ("check", "<f8")])


def _stress_records(n: int) -> np.ndarray:
    recs = np.zeros(n, RECORD)
    recs["seq"] = np.arange(n)
    recs["payload"] = np.arange(30) + recs["seq"][:, None]
    recs["check"] = recs["payload"].sum(axis=1) + recs["seq"]
    return recs


def _stress_producer(name: str, n: int) -> None:
    ring = SPSCRing.attach(name, RECORD)
    recs = _stress_records(n)
    i = 0
    while i < n:
        if ring.push(recs[i]):
            i += 1
    ring.close()


def test_ring_stress_two_processes_wide_records():
    """256-byte records through a 256-slot ring: every record arrives once, in order, whole
    (a consumer that saw ``head`` before the bytes would find a torn or stale record)."""
    n = 20_000
    ring = SPSCRing.create(256, RECORD)  # laps ~80 times; few hand-overs on a busy CPU
    try:
        p = multiprocessing.get_context("spawn").Process(
            target=_stress_producer, args=(ring.name, n)
        )
        p.start()
        expected = 0
        while expected < n:
            recs = ring.pop_many()
            if recs.shape[0]:
                seq = recs["seq"]
                np.testing.assert_array_equal(seq, np.arange(expected, expected + seq.size))
                np.testing.assert_array_equal(recs["payload"], np.arange(30) + seq[:, None])
                np.testing.assert_array_equal(recs["check"], recs["payload"].sum(axis=1) + seq)
                expected += seq.size
            elif not p.is_alive() and len(ring) == 0:
                break
        p.join(timeout=60)
        assert expected == n and p.exitcode == 0
    finally:
        ring.close()
        ring.unlink()
