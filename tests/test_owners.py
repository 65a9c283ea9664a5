"""One owner per concept: rotations, material rules, mesh conversions, knot-span sampling.

Each of these used to be written out in two or three modules; now one function
owns it and every former copy calls that function. The tests check the owner
against something independent (scipy's rotations, the scene format's own
validator, explicit arithmetic) and check that the callers really use it.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from operator_client.world import Material, Pose, geometry_from_mesh
from protocol.codec import ProtocolError, decode_msgpack, encode_msgpack, validate
from protocol.mesh import MeshModel
from protocol.rotation import matrix_to_quaternion, quaternion_to_matrix
from protocol.scene import MaterialModel, PoseModel
from protocol.units import WorkspaceMapping
from tessellator import Mesh, sphere, tessellate
from tessellator.knots import span_params
from tessellator.mesh import EXPORT_FORMATS


def _quaternions(n: int, seed: int = 7) -> np.ndarray:
    q = np.random.default_rng(seed).normal(size=(n, 4))
    q[0] = [1, 0, 0, 0]
    q[1] = [0, 1, 0, 0]  # half turn: w = 0, the branch Shepperd's method must handle
    q[2] = [0, 0, 0, -3]
    return q


def test_quaternion_to_matrix_matches_scipy_for_every_pose_type():
    for q in _quaternions(200):
        expected = Rotation.from_quat(q[[1, 2, 3, 0]]).as_matrix()  # scipy: (x, y, z, w)
        np.testing.assert_allclose(quaternion_to_matrix(q), expected, atol=1e-14)
        np.testing.assert_allclose(
            PoseModel(orientation=tuple(q)).rotation_matrix(), expected, atol=1e-14
        )
        np.testing.assert_allclose(
            Pose.from_quaternion(q, [0, 0, 0]).rotation, expected, atol=1e-14
        )


def test_matrix_to_quaternion_inverts_and_picks_w_nonnegative():
    for q in _quaternions(200, seed=8):
        unit = q / np.linalg.norm(q)
        unit = unit if unit[0] >= 0 else -unit
        matrix = Rotation.from_quat(q[[1, 2, 3, 0]]).as_matrix()
        got = matrix_to_quaternion(matrix)
        if abs(unit[0]) < 1e-12:  # w = 0: q and -q both have w >= 0
            assert np.allclose(got, unit, atol=1e-12) or np.allclose(got, -unit, atol=1e-12)
        else:
            np.testing.assert_allclose(got, unit, atol=1e-12)


@pytest.mark.parametrize("bad", [[0, 0, 0, 0], [1, 0, 0], [math.nan, 0, 0, 1]])
def test_a_bad_quaternion_is_refused(bad):
    with pytest.raises(ValueError, match="quaternion"):
        quaternion_to_matrix(bad)


MATERIALS = [
    {"stiffness": 800.0},
    {"stiffness": 800.0, "damping": 0.5, "static_friction": 0.3, "dynamic_friction": 0.2},
    {"stiffness": 0.0},
    {"stiffness": -1.0},
    {"stiffness": 2e5},
    {"stiffness": math.nan},
    {"stiffness": math.inf},
    {"stiffness": 800.0, "damping": 2e3},
    {"stiffness": 800.0, "static_friction": 11.0, "dynamic_friction": 1.0},
    {"stiffness": 800.0, "static_friction": 0.1, "dynamic_friction": 0.3},
]


@pytest.mark.parametrize("values", MATERIALS)
def test_the_haptic_material_follows_the_scene_formats_rules(values):
    try:
        model = validate(MaterialModel, values)
    except ProtocolError as exc:
        with pytest.raises(ProtocolError) as refused:
            Material(**values)
        assert str(refused.value) == str(exc)  # one rule, one message
    else:
        assert Material(**values) == Material.from_model(model)


def test_mesh_and_its_wire_form_convert_both_ways():
    mesh = tessellate(sphere(), 0.05, method="global")
    model = decode_msgpack(encode_msgpack(mesh.to_model()), MeshModel)
    back = Mesh.from_model(model)
    np.testing.assert_array_equal(back.vertices, mesh.vertices.astype(np.float32))
    np.testing.assert_array_equal(back.faces, mesh.faces)
    np.testing.assert_array_equal(back.normals, mesh.normals.astype(np.float32))
    assert back.vertices.dtype == np.float64 and back.faces.dtype == np.int64
    assert back.stats["triangles"] == mesh.triangles
    assert back.stats["error_bound"] == mesh.stats["error_bound"]


def test_geometry_takes_a_mesh_only_and_says_how_to_convert_a_wire_mesh():
    mesh = tessellate(sphere(), 0.05, method="global")
    mapping = WorkspaceMapping()
    geometry = geometry_from_mesh(mesh, 0.5, mapping)
    assert geometry.triangles == mesh.triangles
    assert geometry.info["metres_per_unit"] == pytest.approx(0.5 * 0.025)
    with pytest.raises(TypeError, match="Mesh.from_model"):
        geometry_from_mesh(mesh.to_model(), 0.5, mapping)


def test_span_params_cuts_every_span_into_equal_cells_and_keeps_every_knot():
    breaks = np.array([0.0, 0.1, 0.5, 0.55, 1.0])
    counts = np.array([1, 4, 2, 3])
    got = span_params(breaks, counts)
    expected = [breaks[0]]
    for a, b, n in zip(breaks[:-1], breaks[1:], counts, strict=True):
        expected += [a + (b - a) * i / n for i in range(1, n + 1)]
    assert len(got) == counts.sum() + 1
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-15)
    assert set(breaks) <= set(got.tolist())  # the knots themselves, exactly
    same = span_params(breaks, 3)
    np.testing.assert_array_equal(same, span_params(breaks, np.full(4, 3)))


def test_the_service_file_suffixes_are_export_formats():
    from services.tessellation.formats import FILE_SUFFIXES, MESH_MEDIA_TYPES

    assert set(FILE_SUFFIXES) <= set(MESH_MEDIA_TYPES)
    assert set(FILE_SUFFIXES.values()) <= set(EXPORT_FORMATS)
