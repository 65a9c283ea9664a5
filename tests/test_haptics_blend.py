"""Model updates without force jumps, in virtual time with the device held still."""

from __future__ import annotations

import numpy as np
import pytest

from operator_client.blend import BlendConfig, ModelUpdater
from operator_client.meshes import box
from operator_client.proxy import ProxyRenderer
from operator_client.world import F_SHADING, F_STIFFNESS, Material, ObjectGeometry, Pose, World
from tessellator import sphere, tessellate

DT = 0.001
R = 0.025
RADIUS = 0.001


def max_allowed(prev: np.ndarray) -> float:
    return max(0.1 * float(np.linalg.norm(prev)), 0.1)


def run(updater: ModelUpdater, goal, ticks: int, check_steps: bool = True) -> list[np.ndarray]:
    forces = [updater.output.copy()]
    for _ in range(ticks):
        f = updater.step(np.asarray(goal, float), DT).copy()
        if check_steps:
            step = float(np.linalg.norm(f - forces[-1]))
            assert step <= max_allowed(forces[-1]) + 1e-9, (len(forces), step, forces[-1])
        assert min(updater.renderer.clearances()) >= -1e-9  # never left inside
        forces.append(f)
    return forces


def pressed(world: World, start, goal, ticks: int = 60) -> ModelUpdater:
    r = ProxyRenderer(world, RADIUS)
    r.reset(start)
    u = ModelUpdater(r)
    run(u, goal, ticks, check_steps=False)
    assert r.in_contact
    return u


def geometry(mesh, metres=1.0) -> ObjectGeometry:
    return ObjectGeometry.from_mesh(mesh.vertices, mesh.faces, mesh.normals, metres)


def test_refined_mesh_swapped_in_contact_without_force_jumps():
    coarse, fine = tessellate(sphere(), 0.05, "global"), tessellate(sphere(), 0.002, "global")
    world = World.from_meshes([coarse], metres=R)
    u = np.array([0.3, 0.2, 0.93])
    u /= np.linalg.norm(u)
    updater = pressed(world, u * (R + 0.005), u * (R - 0.003))
    before = updater.output.copy()
    released = []
    updater.on_release = lambda k, g: released.append(g)
    updater.request_geometry(0, geometry(fine, R))
    forces = run(updater, u * (R - 0.003), 400)
    assert released and world.objects[0].geometry.triangles == fine.triangles
    # the fine mesh is up to 1 mm further out here: a force change of ~1 N, spread out
    reference = ProxyRenderer(World.from_meshes([fine], metres=R), RADIUS)
    reference.reset(u * (R + 0.005))
    for _ in range(60):
        target = reference.step(u * (R - 0.003), DT).copy()
    assert np.linalg.norm(target - before) > 0.2  # a jump the blend had to absorb
    assert forces[-1] == pytest.approx(target, abs=1e-6)  # and it converged to the new model
    assert updater.offset_magnitude == 0.0


def test_taller_box_swapped_under_a_pressing_hand_pushes_the_proxy_out_smoothly():
    low, high = box((0.02, 0.02, 0.01)), box((0.02, 0.02, 0.013))
    world = World.from_meshes([low])
    updater = pressed(world, [0, 0, 0.03], [0, 0, 0.009])
    updater.request_geometry(0, geometry(high))  # the proxy is 3 mm inside the new box
    forces = run(updater, [0, 0, 0.009], 300)
    assert updater.renderer.proxy[2] == pytest.approx(0.013 + RADIUS, abs=1e-5)
    assert forces[-1][2] == pytest.approx(1000 * (0.014 - 0.009), abs=1e-3)


def test_pose_change_of_touched_object_is_interpolated():
    world = World.from_meshes([box((0.02, 0.02, 0.01))])
    updater = pressed(world, [0, 0, 0.03], [0, 0, 0.009])
    target = Pose(translation=np.array([0.0, 0.0, 0.004]))
    updater.request_pose(0, target)
    updater.step(np.array([0, 0, 0.009]), DT)
    assert updater.blending(0)  # not applied at once
    assert world.objects[0].pose.translation[2] < 0.004
    forces = run(updater, [0, 0, 0.009], 500)
    assert not updater.blending(0)
    assert world.objects[0].pose.translation == pytest.approx([0, 0, 0.004])
    assert forces[-1][2] == pytest.approx(1000 * (0.015 - 0.009), abs=2e-3)


def test_rotation_of_touched_object_is_interpolated():
    world = World.from_meshes([box((0.03, 0.03, 0.01))])
    updater = pressed(world, [0.01, 0, 0.03], [0.01, 0, 0.009])
    q = [np.cos(0.1), 0, np.sin(0.1), 0]  # 11.5 degrees about y
    updater.request_pose(0, Pose.from_quaternion(q, [0, 0, 0]))
    run(updater, [0.01, 0, 0.009], 1500)
    assert not updater.blending(0)
    assert world.objects[0].pose.quaternion == pytest.approx(q, abs=1e-9)


def test_updates_out_of_contact_apply_at_once():
    world = World.from_meshes([box((0.01, 0.01, 0.01))])
    r = ProxyRenderer(world, RADIUS)
    r.reset([0, 0, 0.05])
    updater = ModelUpdater(r)
    updater.step(np.array([0, 0, 0.05]), DT)
    pose = Pose(translation=np.array([0.005, 0.0, 0.0]))
    updater.request_pose(0, pose)
    updater.request_geometry(0, geometry(box((0.012, 0.012, 0.012))))
    updater.step(np.array([0, 0, 0.05]), DT)
    assert not updater.pending
    assert world.objects[0].pose.translation[0] == 0.005
    assert updater.applied_instantly == 2 and updater.blended == 0


def test_update_that_would_land_on_the_proxy_is_blended():
    world = World.from_meshes([box((0.01, 0.01, 0.01))])
    r = ProxyRenderer(world, RADIUS)
    r.reset([0, 0, 0.0125])  # 1.5 mm above the top, not touching
    updater = ModelUpdater(r)
    updater.step(np.array([0, 0, 0.0125]), DT)
    assert not r.in_contact
    updater.request_pose(0, Pose(translation=np.array([0.0, 0.0, 0.003])))  # top would be above
    forces = run(updater, [0, 0, 0.0125], 600)
    assert updater.blended > 0 and not updater.blending(0)
    assert forces[-1][2] > 1.0  # now pressing


def test_removing_a_touched_mesh_lets_the_force_go_gradually():
    world = World.from_meshes([box((0.02, 0.02, 0.01))])
    updater = pressed(world, [0, 0, 0.03], [0, 0, 0.006])
    assert updater.output[2] > 4.0
    updater.request_geometry(0, None)
    forces = run(updater, [0, 0, 0.006], 200)
    assert world.missing == ["object0"]
    assert np.linalg.norm(forces[-1]) == 0.0


def test_blend_config_checks():
    with pytest.raises(ValueError):
        BlendConfig(pose_share=0.6, decay_share=0.5)
    assert BlendConfig().allowance(5.0) == pytest.approx(0.5)
    assert BlendConfig().allowance(0.2) == pytest.approx(0.1)


def test_materials_change_takes_effect():
    world = World.from_meshes([box((0.02, 0.02, 0.01))])
    updater = pressed(world, [0, 0, 0.03], [0, 0, 0.009])
    world.set_material(0, Material(500.0))
    f = updater.step(np.array([0, 0, 0.009]), DT)
    assert f[2] == pytest.approx(500 * (0.011 + updater.renderer.gap - 0.009))


def test_stiffness_change_in_contact_is_blended_then_exact():
    world = World.from_meshes([box((0.02, 0.02, 0.01))], Material(1000.0))
    updater = pressed(world, [0, 0, 0.03], [0, 0, 0.009])
    depth = 0.011 + updater.renderer.gap - 0.009  # proxy on the top (z = 0.01 + r), goal below
    assert updater.output[2] == pytest.approx(1000.0 * depth)
    updater.request_material(0, Material(2000.0, static_friction=0.3, dynamic_friction=0.2))
    forces = run(updater, [0, 0, 0.009], 300)  # asserts every step <= the allowance
    assert updater.blended == 1 and updater.applied_instantly == 0
    assert world.objects[0].material.stiffness == 2000.0
    assert world.objects[0].material.static_friction == 0.3
    assert np.linalg.norm(forces[1] - forces[0]) <= 0.2  # not the 2 N jump of a plain swap
    assert forces[-1][2] == pytest.approx(2000.0 * depth)
    assert updater.offset_magnitude == 0.0


def test_material_change_out_of_contact_applies_at_once():
    world = World.from_meshes([box((0.01, 0.01, 0.01))])
    r = ProxyRenderer(world, RADIUS)
    r.reset([0, 0, 0.05])
    updater = ModelUpdater(r)
    updater.request_material(0, Material(123.0, force_shading=False))
    updater.step(np.array([0, 0, 0.05]), DT)
    assert not updater.pending and updater.applied_instantly == 1
    assert world.frames[0, F_STIFFNESS] == 123.0 and world.frames[0, F_SHADING] == 0.0
