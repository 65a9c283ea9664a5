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
                "script": "press",
                "script_args": {"point": target["point"], "normal": target["normal"]},
                "seed": 0,
            }
            seen = {"late_slot_at": None}

            def on_tick(c, t):
                source.on_tick(c, t)
                if seen["late_slot_at"] is None and source.slot_of("late") is not None:
                    seen["late_slot_at"] = t

            options = RunOptions(
                device=device,
                loop=LoopConfig(duration_s=6.0, realtime=False),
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
    finally:
        site.close()


def test_capacity_is_checked():
    link = SiteLink.__new__(SiteLink)
    with pytest.raises(ValueError, match="capacity"):
        RemoteModelSource(link, capacity=64)
