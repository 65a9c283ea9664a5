"""The remote-site wire format (protocol.remote), the scene's site blocks and the key files."""

from __future__ import annotations

import math
from pathlib import Path

import msgpack
import numpy as np
import pytest

from protocol.codec import ProtocolError
from protocol.keys import client_keys, generate_keys, server_keys
from protocol.remote import (
    LIMITS,
    ModelCorrection,
    ObjectState,
    OperatorCommand,
    RemoteMessageError,
    SiteEndpoints,
    Snapshot,
    decode_message,
    encode_message,
)
from protocol.scene import load_scene, parse_scene
from protocol.site_scene import DynamicsModel, PerceptionModel
from tessellator import sphere

ROOT = Path(__file__).resolve().parents[1]


def head(kind: str, **fields) -> dict:
    return {"type": kind, "version": 1, "sender": "t/1", "seq": 3, "sent": 1.0, **fields}


def kind_of(data: bytes, max_bytes: int = 1 << 20, accept=None) -> str:
    with pytest.raises(RemoteMessageError) as info:
        decode_message(data, max_bytes, accept)
    return info.value.kind


def test_decoder_classifies_every_failure():
    ok = msgpack.packb(head("operator_command", position=[0.0, 0.1, 0.2]))
    assert isinstance(decode_message(ok, 1024), OperatorCommand)
    assert kind_of(ok, max_bytes=10) == "too_large"  # checked before parsing
    assert kind_of(b"\xc1") == "malformed"
    assert kind_of(msgpack.packb("a string")) == "malformed"
    assert kind_of(msgpack.packb({1: 2})) == "malformed"  # non-string keys
    assert kind_of(msgpack.packb(head("warp"))) == "unknown_type"
    assert kind_of(msgpack.packb({**head("heartbeat", model_seq=1), "version": 2})) == (
        "unknown_version"
    )
    assert kind_of(msgpack.packb({**head("heartbeat", model_seq=1), "version": True})) == (
        "unknown_version"
    )
    assert kind_of(ok, accept=("snapshot_request",)) == "unexpected"
    nan = msgpack.packb(head("operator_command", position=[math.nan, 0, 0]))
    assert kind_of(nan) == "invalid"
    # the per-type limit applies even when the socket allows more
    padded = msgpack.packb(head("operator_command", position=[0, 0, 0], x="y" * 2000))
    assert len(padded) > LIMITS["operator_command"] and kind_of(padded) == "too_large"
    # and an invalid message names the field
    with pytest.raises(RemoteMessageError, match=r"operator_command: position"):
        decode_message(nan, 1024)


def test_objects_round_trip_packed_and_as_lists():
    obj = ObjectState(
        id="ball",
        revision=2,
        surfaces=[sphere().to_model()],
        pose={"position": (1, 2, 3), "orientation": (2, 0, 0, 0)},
        scale=0.5,
        material={"stiffness": 800},
        eps=0.01,
    )
    assert obj.pose.orientation == (1.0, 0.0, 0.0, 0.0)  # normalised
    snap = Snapshot(sender="s/1", seq=9, sent=2.0, objects=[obj])
    for arrays in ("packed", "lists"):
        back = decode_message(encode_message(snap, arrays), LIMITS["snapshot"])
        assert back.seq == 9 and back.objects[0].id == "ball"
        np.testing.assert_array_equal(
            back.objects[0].surfaces[0].control_points, obj.surfaces[0].control_points
        )
    raw = msgpack.unpackb(encode_message(snap, "lists"))
    assert isinstance(raw["objects"][0]["surfaces"][0]["control_points"], list)
    with pytest.raises(ValueError, match="id"):
        ObjectState(**{**obj.model_dump(), "id": "no spaces"})


def test_corrections_carry_only_what_changed():
    c = ModelCorrection(sender="s/1", seq=4, sent=1.0, id="ball", revision=3, scale=0.51)
    raw = msgpack.unpackb(encode_message(c))
    assert raw["scale"] == 0.51 and "pose" not in raw and "material" not in raw


def test_endpoints_from_a_base():
    ep = SiteEndpoints.from_base("tcp://127.0.0.1:5560")
    assert (ep.snapshot, ep.updates, ep.commands) == (
        "tcp://127.0.0.1:5560",
        "tcp://127.0.0.1:5561",
        "tcp://127.0.0.1:5562",
    )
    assert SiteEndpoints.from_base("tcp://*:7000").connectable().updates == "tcp://127.0.0.1:7001"
    for bad, msg in (
        ("127.0.0.1:5560", "must look like tcp://HOST:PORT"),
        ("tcp://h:0", "port 0 must be in"),
        ("tcp://h:65534", r"no room for P\+1 and P\+2"),
    ):
        with pytest.raises(ProtocolError, match=msg):
            SiteEndpoints.from_base(bad, "--remote")


# -- scene blocks -------------------------------------------------------------------------------


SCENE = """
perception: {position_error_mm: 2, stiffness_error_pct: 10}
objects:
  - name: a
    shape: sphere
    eps: 0.01
    material: {stiffness: 500}
    perception: {stiffness_error_pct: -30, discovery_s: 1.5}
  - name: b
    shape: torus
    eps: 0.01
    material: {stiffness: 500}
    dynamics: {kind: free, mass_kg: 0.2}
"""


def test_perception_defaults_merge_with_object_overrides():
    scene = parse_scene(SCENE)
    a, b = (scene.perception.merged(o.perception) for o in scene.objects)
    assert a.position_error_mm == 2 and a.stiffness_error_pct == -30 and a.discovery_s == 1.5
    assert b.stiffness_error_pct == 10 and b.discovery_s == 0
    assert scene.objects[0].dynamics.kind == "fixed"
    assert scene.objects[1].dynamics == DynamicsModel(kind="free", mass_kg=0.2)


@pytest.mark.parametrize(
    ("block", "message"),
    [
        ("perception: {stiffness_error_pct: -95}", "objects[0].perception.stiffness_error_pct"),
        ("perception: {position_error_mm: -1}", "a length must be >= 0"),
        ("perception: {position_error_mm: [1, 2]}", "objects[0].perception.position_error_mm"),
        ("perception: {rotation_error_deg: 200}", "rotation_error_deg"),
        ("perception: {teleport: 1}", "teleport"),
        ("dynamics: {kind: free}", "a free object needs mass_kg"),
        ("dynamics: {kind: floating, mass_kg: 1}", "objects[0].dynamics.kind"),
    ],
)
def test_bad_site_blocks_are_one_line_errors(block, message):
    text = "objects:\n  - name: a\n    shape: sphere\n    eps: 0.01\n"
    text += f"    material: {{stiffness: 1}}\n    {block}\n"
    with pytest.raises(ProtocolError) as info:
        parse_scene(text, source="s.yaml")
    assert message in str(info.value) and "\n" not in str(info.value)


def test_the_demo_scene_ships_errors_a_user_can_feel():
    """Several millimetres and 20-30 % stiffness on every object; two free objects."""
    scene = load_scene(ROOT / "scenes" / "demo.yaml")
    free = []
    for obj in scene.objects:
        p: PerceptionModel = scene.perception.merged(obj.perception)
        pos = p.position_error_mm
        length = pos if isinstance(pos, int | float) else float(np.linalg.norm(pos))
        assert length >= 2.0, obj.name
        assert 20 <= abs(p.stiffness_error_pct) <= 30, obj.name
        if obj.dynamics.kind == "free":
            free.append(obj.name)
    assert free == ["bullet", "hourglass"]


# -- keys ------------------------------------------------------------------------------------------


def test_key_files_round_trip_and_errors_name_the_flag(tmp_path):
    generate_keys(tmp_path / "k", ("op",))
    s = server_keys(tmp_path / "k")
    c = client_keys(tmp_path / "k", "op")
    assert c.server_public == s.public and len(s.secret) == 40 and len(c.public) == 40
    assert (s.authorized_dir / "op.key").is_file()
    again = generate_keys(tmp_path / "k", ("op",))
    assert again == []  # existing keys are kept
    with pytest.raises(ProtocolError, match="--keys: .* not found"):
        client_keys(tmp_path / "k", "nobody")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ProtocolError, match="not found"):
        server_keys(tmp_path / "empty")
