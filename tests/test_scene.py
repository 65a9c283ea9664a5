"""Scene files (protocol.scene) and the workspace mapping (protocol.units)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from operator_client.world import Pose, World
from protocol.codec import ProtocolError
from protocol.scene import (
    MAX_SCENE_BYTES,
    PoseModel,
    SceneModel,
    load_scene,
    parse_scene,
)
from protocol.units import WorkspaceMapping
from tessellator.scene import scene_surfaces

ROOT = Path(__file__).resolve().parents[1]
DEMO = ROOT / "scenes" / "demo.yaml"

MINIMAL = """
objects:
  - name: ball
    shape: sphere
    eps: 0.01
    material: {stiffness: 500}
"""


def test_study_mapping_is_25_mm_per_model_unit():
    m = WorkspaceMapping()
    assert m.metres_per_model_unit == pytest.approx(0.025)
    assert m.workspace_radius_model == pytest.approx(2.0)
    # the study's Table 1: eps 0.002 -> 0.05 mm, 0.5 -> 12.5 mm
    assert m.length_to_metres(0.002) == pytest.approx(0.05e-3)
    assert m.length_to_metres(0.5) == pytest.approx(12.5e-3)


def test_mapping_is_configurable_and_invertible():
    m = WorkspaceMapping(
        device_diameter_m=0.08, world_diameter=2.0, object_scale=0.5, center=(1.0, 0.0, 0.5)
    )
    assert m.metres_per_model_unit == pytest.approx(0.02)
    pts = np.array([[1.0, 0.0, 0.5], [2.0, 1.0, 0.5]])
    m_pts = m.point_to_metres(pts)
    assert m_pts[0] == pytest.approx([0, 0, 0]) and m_pts[1] == pytest.approx([0.02, 0.02, 0])
    assert m.point_to_model(m_pts) == pytest.approx(pts)


def test_demo_scene_loads_with_the_four_study_shapes_on_a_table():
    scene = load_scene(DEMO)
    names = [o.name for o in scene.objects]
    assert names == ["table", "sphere", "torus", "bullet", "hourglass"]
    assert {o.shape for o in scene.objects[1:]} == {"sphere", "torus", "bullet", "hourglass"}
    table = scene.objects[0]
    assert scene.surface_path(table) == ROOT / "scenes" / "table.json"
    surf = scene_surfaces(scene, table)[0]
    assert surf.degree_u == 1 and surf.degree_v == 1
    assert scene.workspace.metres_per_model_unit == pytest.approx(0.025)


def test_demo_scene_fits_the_falcon_workspace():
    """Every object's top lies inside the 50 mm device workspace sphere."""
    from operator_client.world import geometry_from_mesh
    from tessellator import tessellate

    scene = load_scene(DEMO)
    geoms = [
        geometry_from_mesh(
            tessellate(scene_surfaces(scene, o), 0.05, "global"), o.scale, scene.workspace
        )
        for o in scene.objects
    ]
    world = World.from_scene(scene, geoms)
    for k in range(1, len(world)):
        lo, hi = world.world_bounds(k)
        top = np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, hi[2]])
        assert np.linalg.norm(top) < 0.05


def test_pose_quaternion_is_normalised_and_to_metres():
    pose = PoseModel(position=(1.0, 0.0, 0.5), orientation=(2.0, 0.0, 0.0, 0.0))
    assert pose.orientation == (1.0, 0.0, 0.0, 0.0)
    p = Pose.from_scene(pose, WorkspaceMapping(center=(0, 0, 0.5)))
    assert p.translation == pytest.approx([0.025, 0, 0])
    q = PoseModel(orientation=(np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)))
    assert q.rotation_matrix() @ [1, 0, 0] == pytest.approx([0, 1, 0])


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        ("shape: sphere", "shape: unknown shape 'blob'"),
        ("stiffness: 500", "objects[0].material.stiffness: Input should be greater than 0"),
        ("eps: 0.01", "objects[0].eps: Input should be greater than 0"),
        ("name: ball", "objects[0].name"),
        ("material: {stiffness: 500}", "objects[0].stifness: Extra inputs are not permitted"),
    ],
)
def test_validation_errors_name_the_field(edit, message):
    bad = {
        "shape: sphere": MINIMAL.replace("shape: sphere", "shape: blob"),
        "stiffness: 500": MINIMAL.replace("stiffness: 500", "stiffness: -5"),
        "eps: 0.01": MINIMAL.replace("eps: 0.01", "eps: 0"),
        "name: ball": MINIMAL.replace("name: ball", "name: 'bad name!'"),
        "material: {stiffness: 500}": MINIMAL.replace(
            "material: {stiffness: 500}", "material: {stiffness: 500}\n    stifness: 3"
        ),
    }[edit]
    with pytest.raises(ProtocolError) as info:
        parse_scene(bad, source="s.yaml")
    assert str(info.value).startswith("s.yaml: ")
    assert message in str(info.value)
    assert "\n" not in str(info.value)


def test_friction_order_and_quaternion_zero():
    text = MINIMAL.replace(
        "{stiffness: 500}", "{stiffness: 500, static_friction: 0.1, dynamic_friction: 0.3}"
    )
    with pytest.raises(ProtocolError, match="dynamic_friction.*must not exceed"):
        parse_scene(text)
    text = MINIMAL + "    pose: {orientation: [0, 0, 0, 0]}\n"
    with pytest.raises(ProtocolError, match=r"objects\[0\].pose.orientation: .*must not be zero"):
        parse_scene(text)


def test_exactly_one_geometry_source():
    with pytest.raises(ProtocolError, match="exactly one of shape, surface or nurbs"):
        parse_scene(MINIMAL.replace("shape: sphere", "shape: sphere\n    surface: x.json"))
    with pytest.raises(ProtocolError, match="exactly one"):
        parse_scene(MINIMAL.replace("    shape: sphere\n", ""))


def test_duplicate_names_and_unknown_method():
    two = MINIMAL + MINIMAL.split("objects:\n")[1]
    with pytest.raises(ProtocolError, match="'ball' is used twice"):
        parse_scene(two)
    with pytest.raises(ProtocolError, match="objects\\[0\\].method: .*unknown method 'fast'"):
        parse_scene(MINIMAL + "    method: fast\n")


def test_missing_surface_file_is_reported(tmp_path):
    f = tmp_path / "s.yaml"
    f.write_text(MINIMAL.replace("shape: sphere", "surface: nowhere.json"))
    with pytest.raises(ProtocolError, match=r"objects\[0\].surface: file not found"):
        load_scene(f)


def test_inline_nurbs_object():
    from tessellator import sphere

    doc = {
        "objects": [
            {"name": "s", "nurbs": sphere().to_dict(), "eps": 0.05, "material": {"stiffness": 100}}
        ]
    }
    scene = parse_scene(json.dumps(doc))
    assert len(scene_surfaces(scene, scene.objects[0])) == 1


def test_size_limit_malformed_yaml_and_aliases(tmp_path):
    big = tmp_path / "big.yaml"
    big.write_bytes(b"#" * (MAX_SCENE_BYTES + 1))
    with pytest.raises(ProtocolError, match="limit is"):
        load_scene(big)
    with pytest.raises(
        ProtocolError, match=r"malformed YAML \(line 2, column 11\): mapping values"
    ):
        parse_scene("objects:\n  - name: : x\n")
    bomb = "a: &a [1, 2]\nb: *a\nobjects: []\n"
    with pytest.raises(ProtocolError, match="aliases"):
        parse_scene(bomb)
    with pytest.raises(ProtocolError, match="mapping"):
        parse_scene("- 1\n- 2\n")
    with pytest.raises(ProtocolError, match="cannot read"):
        load_scene(tmp_path / "missing.yaml")


def test_json_scene_is_accepted_and_round_trips():
    scene = parse_scene(MINIMAL)
    again = parse_scene(scene.model_dump_json())
    assert isinstance(again, SceneModel) and again.objects[0].name == "ball"
