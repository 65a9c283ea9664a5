"""The operator client on a remote site: join, tessellate, run the haptic process, send
commands, receive corrections and late objects (real sockets, real haptic process)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from test_remote_site_zmq import BALL, Site, late

from operator_client.client import OperatorClient, RunOptions, script_target
from operator_client.loop import LoopConfig
from operator_client.model_source import LocalTessellation
from operator_client.remote_source import (
    PLACEHOLDER_SURFACE,
    RemoteModelSource,
    SiteLink,
    placeholder_mesh,
)
from operator_client.world import World
from protocol.units import WorkspaceMapping


def test_placeholder_slots_are_far_outside_the_workspace():
    mapping = WorkspaceMapping()
    mesh = placeholder_mesh(mapping)
    metres = mapping.point_to_metres(mesh.vertices)
    assert np.min(np.linalg.norm(metres, axis=1)) > 900.0  # a kilometre away
    assert PLACEHOLDER_SURFACE.degree_u == 1


def test_operator_renders_remote_objects_sends_commands_and_applies_updates(tmp_path):
    site = Site(BALL + late("late", 3, 2.0))
    try:
        link = SiteLink(site.endpoints, log=lambda m: None)
        source = RemoteModelSource(link, LocalTessellation(), capacity=2, log=lambda m: None)
        scene = source.join(30)
        try:
            assert [o.name for o in scene.objects] == ["ball", "_slot0", "_slot1"]
            assert scene.workspace == site.core.workspace
            client = OperatorClient(scene, source, log=lambda m: None)
            world: World = client.load_meshes()
            assert world.missing == []  # placeholders, not holes: the watchdog stays calm
            target = script_target(world, 0)
            device = {
                "kind": "sim",
                "script": "strokes",
                # the operator's model is 2 mm above the true ball: the hand strokes deep
                # enough to reach it while the local model pushes back (it no longer sinks
                # in through watchdog drop-outs); pressing and sliding gives the site's
                # stiffness estimate the penetration range it needs (one held press did not)
                "script_args": {
                    "point": target["point"],
                    "normal": target["normal"],
                    "depth": 0.012,
                },
                "seed": 0,
            }
            seen = {"late_slot_at": None}

            def on_tick(c, t):
                source.on_tick(c, t)
                if seen["late_slot_at"] is None and source.slot_of("late") is not None:
                    seen["late_slot_at"] = t

            options = RunOptions(
                device=device,
                loop=LoopConfig(duration_s=8.0, realtime=False),
                report_every_s=100.0,
                out_dir=tmp_path / "run",
            )
            summary = client.run(options, on_tick=on_tick)
        finally:
            source.close()
        doc = json.loads((tmp_path / "run" / "metrics.json").read_text())
        assert doc["run"]["errors"] == []
        assert summary["ticks_nan"] == 0 and summary["ticks"] > 1000
        # the late object took a free slot in the running loop
        assert seen["late_slot_at"] is not None
        assert source.slot_of("late") == 1 and source.counters["meshes"] >= 1
        # the device position reached the site and the robot touched the true ball
        assert source.counters["commands"] > 50
        assert site.server.counts["commands"] > 0
        assert site.core.counters["contacts"] > 0
        # the site's corrections of the ball came back and went into the loop
        assert site.core.counters["corrections"] >= 1
        assert source.applied.get("ball", 0) >= 1
        assert source.link.dropped.total == 0  # everything the site sent was valid
    finally:
        site.close()


def test_capacity_is_checked():
    link = SiteLink.__new__(SiteLink)
    with pytest.raises(ValueError, match="capacity"):
        RemoteModelSource(link, capacity=64)


class FakeClient:
    """Records the update calls a RemoteModelSource makes (the loop's command ring)."""

    def __init__(self) -> None:
        self.calls: list[tuple] = []
        self.last_state = None

    def update_mesh(self, k, geometry):
        self.calls.append(("mesh", k, geometry.triangles))

    def update_pose(self, k, pose):
        self.calls.append(("pose", k, tuple(np.round(pose.translation, 6))))

    def update_material(self, k, material):
        self.calls.append(("material", k, material.stiffness))


def offline_source(capacity: int = 2) -> RemoteModelSource:
    """A source whose slots are set up as after a join with one object, without a site."""
    from operator_client.remote_source import _Slot
    from operator_client.world import Material, geometry_from_mesh
    from protocol.scene import SceneModel, SceneObject

    link = SiteLink.__new__(SiteLink)
    link.log = lambda m: None
    src = RemoteModelSource(link, capacity=capacity, log=lambda m: None)
    ws = WorkspaceMapping()
    src.scene = SceneModel(
        objects=[
            SceneObject(name="a", nurbs=[PLACEHOLDER_SURFACE], eps=1.0, material={"stiffness": 500})
        ]
    )
    src.slots = [_Slot("a", Material(500.0))] + [
        _Slot(None, Material(1000.0)) for _ in range(capacity)
    ]
    src._placeholder_geometry = geometry_from_mesh(placeholder_mesh(ws), 1.0, ws)
    return src


def test_new_objects_take_free_slots_in_place_and_removed_ones_give_them_back():
    from operator_client.world import Material, ObjectGeometry, Pose
    from tessellator import sphere, tessellate

    src = offline_source(capacity=1)
    client = FakeClient()
    mesh = tessellate(sphere(), 0.05)
    geometry = ObjectGeometry.from_mesh(mesh.vertices, mesh.faces, mesh.normals, 0.01)
    pose = Pose(np.eye(3), np.array([0.01, 0.0, 0.0]))
    src._apply(client, ("mesh", "b", geometry, pose, Material(700.0)))
    # material and pose first (the slot's placeholder is far away), then the mesh
    assert [c[0] for c in client.calls] == ["material", "pose", "mesh"]
    assert {c[1] for c in client.calls} == {1} and src.slot_of("b") == 1
    src._apply(client, ("mesh", "c", geometry, pose, Material(700.0)))  # no slot left
    assert src.counters["no_free_slot"] == 1 and src.slot_of("c") is None
    client.calls.clear()
    src._apply(client, ("remove", "b"))
    assert client.calls == [("mesh", 1, 1)]  # the one-triangle placeholder
    assert src.slot_of("b") is None and src.counters["removed"] == 1
    src._apply(client, ("mesh", "c", geometry, pose, Material(700.0)))
    assert src.slot_of("c") == 1


def test_stiffness_changes_are_ramped_in_small_steps():
    from operator_client.world import Material

    src = offline_source()
    client = FakeClient()
    src._apply(client, ("material", "a", Material(800.0, 0.5)))  # from 500 N/m: +60 %
    steps = []
    for _ in range(50):
        client.calls.clear()
        src._ramp_materials(client)
        steps += [c[2] for c in client.calls]
    assert steps[-1] == 800.0 and len(steps) > 5
    ratios = np.array(steps[1:]) / np.array(steps[:-1])
    assert np.all(ratios <= 1.05 + 1e-12) and steps[0] / 500.0 <= 1.05 + 1e-12
    assert np.all(np.diff(steps) > 0)  # monotone, no overshoot


def test_the_mesh_process_matches_local_tessellation_reports_errors_and_can_be_abandoned():
    """MeshProcess against LocalTessellation in this process (the same mesh, bit for bit);
    an error there is raised here; closing it under a long job ends the job at once."""
    import threading
    import time

    from operator_client.remote_source import MeshProcess, MeshProcessError
    from protocol.scene import parse_scene
    from tessellator.api import TessellationError

    scene = parse_scene(
        "name: m\nobjects:\n"
        "  - {name: ball, shape: sphere, eps: 0.01, material: {stiffness: 500}}\n"
    )
    obj = scene.objects[0]
    mesher = MeshProcess(LocalTessellation())
    try:
        child = mesher.wait_ready()
        assert child != __import__("os").getpid()
        here = LocalTessellation().mesh(scene, obj)
        there = mesher.mesh(scene, obj)
        np.testing.assert_array_equal(there.faces, here.faces)
        np.testing.assert_array_equal(there.vertices, here.vertices)
        mesher.inner = LocalTessellation(max_triangles=10)  # sent along with every job
        with pytest.raises(TessellationError, match="max_triangles"):
            mesher.mesh(scene, obj)
        mesher.inner = LocalTessellation()
        # a long job, abandoned: the waiting thread gets MeshProcessError, close is quick
        # (eps 5e-5: 273k triangles, about 3 s here; 2e-4 now finishes within the wait)
        fine = obj.model_copy(update={"eps": 0.00005})
        errors = []

        def wait_for_it():
            try:
                mesher.mesh(scene, fine)
            except MeshProcessError as exc:
                errors.append(exc)

        waiter = threading.Thread(target=wait_for_it)
        waiter.start()
        time.sleep(0.3)
        t0 = time.monotonic()
        mesher.close(timeout=0.2)
        waiter.join(10)
        assert time.monotonic() - t0 < 5 and not waiter.is_alive() and errors
        assert mesher.proc.poll() is not None  # the child is gone
    finally:
        mesher.close()
