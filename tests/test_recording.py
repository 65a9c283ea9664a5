"""The session recording: format round trip, bad files (one-line errors), the Recorder's limits
and that it keeps up with a 1 kHz loop plus message traffic (functional, not timed)."""

from __future__ import annotations

import struct
import threading
import zlib

import msgpack
import numpy as np
import pytest

from operator_client.recording import Recorder, geometry_mesh
from operator_client.records import STATE_DTYPE, STATE_FIELDS
from operator_client.world import Material, ObjectGeometry, Pose
from protocol.recording import (
    FRAME_HEAD,
    FRAME_LIMITS,
    PREAMBLE,
    Kind,
    RecordingError,
    decode_state_block,
    encode_frame,
    encode_state_block,
    read_recording,
)
from protocol.remote import (
    ModelCorrection,
    OperatorCommand,
    TruthObject,
    decode_message,
    encode_robot_state,
)


def state_rows(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    rows = np.zeros(n, STATE_DTYPE)
    t = np.arange(n) / 1000.0
    rows["tick"] = np.arange(1, n + 1)
    rows["time_s"] = t
    rows["lateness_us"] = np.abs(rng.normal(5, 3, n))
    for i, axis in enumerate("xyz"):
        rows[axis] = 0.01 * np.sin(t + i) + rng.normal(0, 1e-5, n)
        rows[f"proxy_{axis}"] = rows[axis] + 1e-4
        rows[f"f{axis}"] = rng.normal(0, 1, n)
    rows["flags"] = rng.integers(0, 4, n)
    return rows


def cube_geometry() -> ObjectGeometry:
    v = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], float)
    f = np.array(
        [[0, 2, 1], [1, 2, 3], [4, 5, 6], [5, 7, 6], [0, 1, 4], [1, 5, 4]]
        + [[2, 6, 3], [3, 6, 7], [0, 4, 2], [2, 4, 6], [1, 3, 5], [3, 7, 5]]
    )
    return ObjectGeometry.from_mesh(v, f, None, 0.01, {"eps": 0.005, "metres_per_unit": 0.01})


def write_sample(path, threaded: bool = True, created: float = 1.0):
    rows = state_rows(3000)
    cmd = OperatorCommand(sender="op/1", seq=1, sent=100.0, position=(0.01, 0.0, 0.02))
    robot = encode_robot_state("site/1", 7, 100.1, 2.0, (0, 0, 0.01), (0, 0, 0), (0, 0, 1.5))
    corr = ModelCorrection(sender="site/1", seq=3, sent=100.2, id="ball", revision=2, scale=0.5)
    truth = TruthObject(
        id="ball", position=(0, 0, 0), orientation=(1, 0, 0, 0), scale_m=0.0125, stiffness=800
    )
    geometry = cube_geometry()
    with Recorder(path, meta={"scene": "test"}, threaded=threaded, created=created) as rec:
        rec.set_time_origin(99.0)
        rec.record_object(
            99.0, 0, "ball", pose=Pose(), material=Material(800.0), mesh=geometry, revision=1
        )
        for i in range(0, rows.shape[0], 20):
            rec.record_state(rows[i : i + 20])
        rec.record_message("to_site", 100.0, cmd)
        rec.record_message("from_site", 100.15, robot, "robot")
        rec.record_message("from_site", 100.25, corr, "model")
        rec.record_object(100.3, 0, "ball", pose=(1, 0, 0, 0, 0.001, 0, 0), revision=2)
        rec.record_truth(100.3, [truth])
        rec.record_event(100.4, "a note", "note")
    return rows, geometry, (cmd, robot, corr, truth)


@pytest.mark.parametrize("threaded", [True, False])
def test_round_trip_keeps_every_record(tmp_path, threaded):
    path = tmp_path / "s.mmtrec"
    rows, geometry, (cmd, robot, corr, truth) = write_sample(path, threaded)
    rec = read_recording(path)
    assert rec.complete and rec.error is None
    assert rec.header.source == "operator" and rec.header.meta == {"scene": "test"}
    assert rec.header.state_fields == list(STATE_FIELDS)
    # state rows are bit-exact, in order
    assert rec.states.shape == rows.shape
    assert np.array_equal(rec.states.view("<f8"), rows.view("<f8"))
    assert rec.time_origin == 99.0
    # messages are the wire bytes; they decode to what was sent
    assert [m.dir for m in rec.messages] == ["to_site", "from_site", "from_site"]
    assert [m.topic for m in rec.messages] == ["", "robot", "model"]
    assert decode_message(rec.messages[0].data, 1024) == cmd
    assert rec.messages[1].data == robot
    assert decode_message(rec.messages[2].data, 65536) == corr
    # the mesh: the geometry's triangles, welded, as float32
    first, second = rec.objects
    assert first.name == "ball" and first.revision == 1 and first.material.stiffness == 800
    mesh = rec.meshes[first.mesh]
    v, f = geometry_mesh(geometry)
    assert mesh.vertices.shape == (8, 3) and mesh.faces.shape == (12, 3)
    assert np.array_equal(mesh.vertices, v.astype(np.float32)) and np.array_equal(mesh.faces, f)
    tri = mesh.vertices[mesh.faces]
    assert np.allclose(
        np.sort(tri.reshape(-1, 3), axis=0), np.sort(geometry.arrays["tri"].reshape(-1, 3), axis=0)
    )
    assert mesh.eps == 0.005 and mesh.metres_per_unit == 0.01
    assert second.pose == (1, 0, 0, 0, 0.001, 0, 0) and second.mesh is None
    assert rec.truth[0].objects == [truth] and rec.truth[0].t == 100.3
    assert rec.events[0].text == "a note"
    assert rec.end.dropped == {} and not rec.end.limit_reached
    assert rec.end.counts["state"] >= 2  # 3000 rows in blocks of 2000


def test_a_synchronous_recorder_writes_identical_bytes_for_identical_input(tmp_path):
    write_sample(tmp_path / "a.mmtrec", threaded=False)
    write_sample(tmp_path / "b.mmtrec", threaded=False)
    assert (tmp_path / "a.mmtrec").read_bytes() == (tmp_path / "b.mmtrec").read_bytes()


def test_state_blocks_round_trip_exactly_and_refuse_bombs():
    rows = np.random.default_rng(3).normal(size=(777, 18))
    for codec in ("raw", "shuffle-zlib"):
        body = encode_state_block(rows, codec)
        assert np.array_equal(decode_state_block(body, 18), rows)
    # a block claiming one row whose data inflates to a million values
    bomb = {"n": 1, "codec": "shuffle-zlib", "data": zlib.compress(bytes(8_000_000))}
    with pytest.raises(ValueError, match="inflates past 1 rows"):
        decode_state_block(bomb, 18)
    with pytest.raises(ValueError, match="n must be"):
        decode_state_block({"n": 10**9, "codec": "raw", "data": b""}, 18)
    with pytest.raises(ValueError, match="bytes for 2 rows"):
        decode_state_block({"n": 2, "codec": "raw", "data": bytes(8 * 18)}, 18)


def one_line(exc: pytest.ExceptionInfo) -> str:
    text = str(exc.value)
    assert "\n" not in text and len(text) < 300
    return text


def test_truncated_files_give_one_line_errors_and_salvage_keeps_the_rest(tmp_path):
    path = tmp_path / "s.mmtrec"
    rows, *_ = write_sample(path)
    data = path.read_bytes()
    rng = np.random.default_rng(0)
    cuts = list(range(1, 64)) + sorted(rng.integers(64, len(data) - 1, 40).tolist())
    for cut in cuts:
        (tmp_path / "cut.mmtrec").write_bytes(data[:cut])
        with pytest.raises(RecordingError) as exc:
            read_recording(tmp_path / "cut.mmtrec")
        text = one_line(exc)
        assert "cut.mmtrec" in text
        assert any(word in text for word in ("truncated", "not an mmt recording", "no header"))
    # a cut in the last frame: salvage keeps every whole frame before it
    (tmp_path / "cut.mmtrec").write_bytes(data[:-5])
    rec = read_recording(tmp_path / "cut.mmtrec", salvage=True)
    assert not rec.complete and "truncated" in rec.error and rec.end is None
    assert np.array_equal(rec.states.view("<f8"), rows.view("<f8"))
    assert len(rec.messages) == 3
    # a file cut exactly between frames (the writer died before END) reads, incomplete
    (tmp_path / "cut.mmtrec").write_bytes(data[: _last_frame_offset(data)])
    rec = read_recording(tmp_path / "cut.mmtrec")
    assert not rec.complete and rec.error is None and rec.end is None


def test_corrupt_and_foreign_files_give_one_line_errors(tmp_path):
    path = tmp_path / "s.mmtrec"
    write_sample(path)
    data = bytearray(path.read_bytes())
    bad = tmp_path / "bad.mmtrec"

    def error(blob: bytes, **kw) -> str:
        bad.write_bytes(blob)
        with pytest.raises(RecordingError) as exc:
            read_recording(bad, **kw)
        return one_line(exc)

    flipped = bytearray(data)
    flipped[len(data) // 2] ^= 0x40
    assert "CRC mismatch" in error(bytes(flipped))
    first = len(PREAMBLE)
    kind_byte = bytearray(data)
    kind_byte[first + 8] = 77
    assert "unknown kind 77" in error(bytes(kind_byte))
    assert "not an mmt recording" in error(b"PK\x03\x04" + bytes(100))
    assert "version 9" in error(b"MMTREC" + struct.pack("<H", 9) + bytes(data[8:]))
    assert "the limit is" in error(bytes(data), max_bytes=100)
    # a frame whose length field is over its kind's limit: refused before reading it
    huge = FRAME_HEAD.pack(FRAME_LIMITS[Kind.EVENT] + 1, 0, int(Kind.EVENT))
    assert "the limit is" in error(bytes(data[: len(data)]) + huge)
    # a well-formed frame with an invalid body names the field
    body = msgpack.packb({"t": float("nan"), "level": "status", "text": "x"})
    frame = FRAME_HEAD.pack(len(body), zlib.crc32(body), int(Kind.EVENT)) + body
    end_at = _last_frame_offset(bytes(data))
    assert "t: must be a finite number" in error(bytes(data[:end_at]) + frame)
    # the first frame must be the header
    assert "first frame is not a header" in error(
        PREAMBLE + encode_frame(Kind.CLOCK, {"time_origin": 0.0})
    )


def _last_frame_offset(data: bytes) -> int:
    offset = len(PREAMBLE)
    last = offset
    while offset < len(data):
        length, _, _ = FRAME_HEAD.unpack_from(data, offset)
        last = offset
        offset += FRAME_HEAD.size + length
    return last


def test_the_size_limit_leaves_records_out_and_counts_them(tmp_path):
    path = tmp_path / "s.mmtrec"
    rows = state_rows(100_000)
    with Recorder(path, max_bytes=3 * 1024 * 1024, block_rows=1000) as rec:
        for i in range(0, rows.shape[0], 100):
            rec.record_state(rows[i : i + 100])
    assert rec.limit_reached
    out = read_recording(path)
    assert out.complete and out.end.limit_reached
    assert path.stat().st_size <= 3 * 1024 * 1024
    written = out.states.shape[0]
    assert 0 < written < rows.shape[0]
    assert written + out.end.dropped["state"] == rows.shape[0]  # every row accounted for


def test_a_full_queue_drops_instead_of_blocking(tmp_path):
    rec = Recorder(tmp_path / "s.mmtrec", max_pending_bytes=1)
    rows = state_rows(100)
    rec.record_state(rows)  # over the pending limit at once: left out, counted
    stats = rec.close()
    assert stats["dropped"] == {"state": 100}


def test_the_recorder_keeps_up_with_a_1khz_loop_and_messages(tmp_path):
    """20 s of a 1 kHz loop in 20 ms polls, 200 Hz robot states and 50 Hz commands from a
    second thread, fed as fast as they come: every record is in the file, none dropped."""
    path = tmp_path / "s.mmtrec"
    rows = state_rows(20_000)
    robot = [
        encode_robot_state("site/1", i, 100 + i / 200, i / 200, (0, 0, 0), (0, 0, 0), (0, 0, 0))
        for i in range(4000)
    ]
    rec = Recorder(path)

    def site_thread() -> None:
        for i, data in enumerate(robot):
            rec.record_message("from_site", 100 + i / 200 + 0.001, data, "robot")

    thread = threading.Thread(target=site_thread)
    thread.start()
    for poll in range(1000):
        rec.record_state(rows[poll * 20 : poll * 20 + 20])
        cmd = OperatorCommand(sender="op", seq=poll + 1, sent=100 + poll / 50, position=(0, 0, 0))
        rec.record_message("to_site", cmd.sent, cmd)
    thread.join()
    stats = rec.close()
    assert stats["dropped"] == {} and stats["error"] is None
    out = read_recording(path)
    assert np.array_equal(out.states.view("<f8"), rows.view("<f8"))
    received = [m for m in out.messages if m.dir == "from_site"]
    assert [m.data for m in received] == robot  # all of them, in order
    assert sum(m.dir == "to_site" for m in out.messages) == 1000
    # compact: the state rows take well under their raw 144 bytes per tick
    assert path.stat().st_size < 20_000 * 144 + 4000 * 300


def test_bad_arguments_are_refused_with_the_field_named(tmp_path):
    rec = Recorder(tmp_path / "s.mmtrec", threaded=False)
    with pytest.raises(ValueError, match="direction"):
        rec.record_message("sideways", 0.0, b"")
    with pytest.raises(ValueError, match="pose"):
        rec.record_object(0.0, 0, "x", pose=(1, 2, 3))
    rec.close()
    with pytest.raises(RecordingError, match="cannot write"):
        Recorder(tmp_path / "s.mmtrec" / "sub" / "x.mmtrec")
