"""Wire format: JSON and msgpack round trips, size limits, every validation rule."""

from __future__ import annotations

import json

import msgpack
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from strategies import nurbs_surfaces

from protocol import (
    ProtocolError,
    SurfaceModel,
    decode_json,
    decode_msgpack,
    encode_json,
    encode_msgpack,
    surfaces_from_document,
)
from protocol.arrays import pack_array, unpack_array
from protocol.mesh import MeshModel
from protocol.messages import Message
from tessellator import NurbsSurface, sphere


def plain() -> dict:
    return {
        "name": "patch",
        "degree_u": 1,
        "degree_v": 1,
        "knots_u": [0, 0, 1, 1],
        "knots_v": [0, 0, 1, 1],
        "control_points": [[[0, 0, 0], [0, 1, 0]], [[1, 0, 0], [1, 1, 1]]],
    }


def error_of(doc: dict) -> ProtocolError:
    with pytest.raises(ProtocolError) as info:
        decode_json(json.dumps(doc, allow_nan=True), SurfaceModel)
    return info.value


@given(nurbs_surfaces())
def test_json_and_msgpack_round_trips_are_exact(surface: NurbsSurface):
    model = surface.to_model()
    for data, decode in (
        (encode_json(model), decode_json),
        (encode_msgpack(model), decode_msgpack),
    ):
        back = NurbsSurface.from_model(decode(data, SurfaceModel))
        assert back.degree_u == surface.degree_u and back.degree_v == surface.degree_v
        np.testing.assert_array_equal(back.knots_u, surface.knots_u)
        np.testing.assert_array_equal(back.knots_v, surface.knots_v)
        np.testing.assert_array_equal(back.control_points, surface.control_points)
        np.testing.assert_array_equal(back.weights, surface.weights)


def test_msgpack_carries_raw_little_endian_float64():
    data = encode_msgpack(sphere().to_model())
    obj = msgpack.unpackb(data, raw=False)
    net = obj["control_points"]
    assert net["dtype"] == "<f8" and net["shape"] == [5, 9, 3]
    assert isinstance(net["data"], bytes) and len(net["data"]) == 5 * 9 * 3 * 8
    np.testing.assert_array_equal(
        np.frombuffer(net["data"], "<f8").reshape(5, 9, 3), sphere().control_points
    )


def test_weights_are_optional_and_default_to_one():
    model = decode_json(json.dumps(plain()), SurfaceModel)
    assert model.weights is None
    np.testing.assert_array_equal(model.weights_or_ones, np.ones((2, 2)))


@pytest.mark.parametrize(
    ("change", "field", "words"),
    [
        ({"knots_u": [0, 0, 1]}, "knots_u", "expected"),
        ({"knots_u": [0, 1, 0.5, 1]}, "knots_u", "non-decreasing"),
        ({"knots_v": [0, 0, float("nan"), 1]}, "knots_v", "NaN"),
        ({"knots_u": [0, 0, 0, 0]}, "knots_u", "multiplicity"),
        ({"knots_u": [0, 0.5, 0.5, 1]}, "knots_u", "empty"),
        (
            {"control_points": [[[0, 0, 0], [0, 1, 0]], [[1, 0, 0], [1, 1, float("inf")]]]},
            "control_points",
            "infinite",
        ),
        (
            {"control_points": [[[0, 0, 0], [0, 1]], [[1, 0, 0], [1, 1, 1]]]},
            "control_points",
            "ragged",
        ),
        ({"control_points": []}, "control_points", "empty"),
        ({"control_points": [[[0, 0], [0, 1]], [[1, 0], [1, 1]]]}, "control_points", "[x, y, z]"),
        ({"weights": [[1, 1], [1, 0]]}, "weights", "> 0"),
        ({"weights": [[1, 1], [1, -2]]}, "weights", "> 0"),
        ({"weights": [[1, 1]]}, "weights", "does not match"),
        ({"weights": [[1, 1], [1, float("nan")]]}, "weights", "NaN"),
        ({"degree_u": 0}, "degree_u", "greater than or equal to 1"),
        ({"degree_v": 11}, "degree_v", "less than or equal to 10"),
        ({"degree_u": 2}, "control_points", "at least degree_u + 1"),
        ({"wieghts": [[1, 1], [1, 1]]}, "wieghts", "Extra inputs"),
        (
            {"control_points": [[[0, 0, 0], [0, 1, 0]], [[1, 0, 0], [1, 1, 2e12]]]},
            "control_points",
            "within +-1e+12",
        ),
        ({"weights": [[1, 1], [1, 1e-9]]}, "weights", "[1e-08, 1e+08]"),
        ({"weights": [[1e-5, 1], [1, 1e4]]}, "weights", "<= 1e+08"),
        ({"knots_u": [0, 0, 2e12, 2e12]}, "knots_u", "within +-1e+12"),
        ({"knots_u": [0, 0, 1e-15, 1e-15]}, "knots_u", "width"),
        (
            {
                "control_points": [
                    [[0, 0, 0], [0, 1, 0], [0, 2, 0]],
                    [[1, 0, 0], [1, 1, 1], [1, 2, 0]],
                ],
                "knots_v": [0, 0, 0.5, 0.5 + 1e-14, 1],
            },
            "knots_v",
            "closer than",
        ),
    ],
)
def test_every_validation_error_names_the_field(change, field, words):
    doc = plain() | change
    err = error_of(doc)
    assert err.field == field
    assert words in str(err)
    assert "\n" not in str(err)


def test_more_than_a_million_control_points_is_refused_without_parsing_it_all():
    n = 1001
    net = np.zeros((n, n, 3))
    doc = {
        "degree_u": 1,
        "degree_v": 1,
        "knots_u": {"dtype": "<f8", "shape": [n + 2], "data": np.linspace(0, 1, n + 2).tobytes()},
        "knots_v": pack_array(np.linspace(0, 1, n + 2)),
        "control_points": pack_array(net),
    }
    with pytest.raises(ProtocolError) as info:
        decode_msgpack(msgpack.packb(doc, use_bin_type=True), SurfaceModel)
    assert info.value.field == "control_points"
    assert "1000000" in str(info.value) or "1,000,000" in str(info.value)


def test_size_limits_and_malformed_input():
    data = encode_json(sphere().to_model())
    with pytest.raises(ProtocolError) as info:
        decode_json(data, SurfaceModel, max_bytes=100)
    assert info.value.kind == "too_large" and "limit is 100" in str(info.value)
    with pytest.raises(ProtocolError) as info:
        decode_json(b'{"degree_u": 1,,', SurfaceModel)
    assert info.value.kind == "malformed"
    with pytest.raises(ProtocolError) as info:
        decode_msgpack(b"\xc1\xc1\xc1", SurfaceModel)
    assert info.value.kind == "malformed"
    with pytest.raises(ProtocolError) as info:
        decode_msgpack(msgpack.packb([1, 2, 3]), SurfaceModel)
    assert info.value.kind == "invalid"


@given(st.lists(st.floats(allow_nan=False, allow_infinity=False, width=64), max_size=50))
def test_packed_arrays_round_trip(values):
    arr = np.asarray(values, dtype=float)
    np.testing.assert_array_equal(unpack_array(pack_array(arr)), arr)


@pytest.mark.parametrize(
    "packed",
    [
        {"dtype": ">f8", "shape": [1], "data": b"\0" * 8},
        {"dtype": "<f8", "shape": [2], "data": b"\0" * 8},
        {"dtype": "<f8", "shape": [-1], "data": b""},
        {"dtype": "<f8", "shape": [1 << 40], "data": b""},
        {"dtype": "<f8", "shape": [1], "data": "text"},
    ],
)
def test_bad_packed_arrays_are_refused(packed):
    with pytest.raises(ValueError):
        unpack_array(packed)


def test_surface_documents_accept_object_array_and_set():
    one = plain()
    assert len(surfaces_from_document(one)) == 1
    assert len(surfaces_from_document([one, one])) == 2
    assert len(surfaces_from_document({"surfaces": [one, one, one]})) == 3
    with pytest.raises(ProtocolError) as info:
        surfaces_from_document([one, one | {"degree_u": 0}])
    assert info.value.field.startswith("[1]")
    with pytest.raises(ProtocolError):
        surfaces_from_document([])
    with pytest.raises(ProtocolError):
        surfaces_from_document("sphere")


def test_messages_refuse_other_protocol_versions():
    assert Message().version == 1
    with pytest.raises(ProtocolError) as info:
        decode_json(b'{"version": 2}', Message)
    assert info.value.field == "version" and "unsupported protocol version 2" in str(info.value)


def test_mesh_message_round_trips_in_float32_and_uint32():
    from tessellator import tessellate

    mesh = tessellate(sphere(), 0.05)
    model = MeshModel.from_arrays(mesh.vertices, mesh.faces, mesh.normals, mesh.stats)
    back = decode_msgpack(encode_msgpack(model), MeshModel)
    assert back.faces.dtype == np.uint32 and back.vertices.dtype == np.float32
    np.testing.assert_array_equal(back.faces, mesh.faces)
    np.testing.assert_allclose(back.vertices, mesh.vertices, atol=1e-6)
    assert back.stats.triangles == mesh.triangles
    js = decode_json(encode_json(model), MeshModel)
    np.testing.assert_array_equal(js.faces, mesh.faces)
    bad = json.loads(encode_json(model))
    bad["faces"][0] = [0, 1, 10**6]
    with pytest.raises(ProtocolError) as info:
        decode_json(json.dumps(bad), MeshModel)
    assert "out of range" in str(info.value)
