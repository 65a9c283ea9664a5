"""HapticSession: the real haptic process, model updates reaching it, and teardown.

Real time but nothing timing-dependent is asserted: each test waits for what
it needs (ticks in contact, an event) with generous timeouts.
"""

from __future__ import annotations

import numpy as np
import pytest

from operator_client.devices import DeviceConfigError, HidConfig, SimConfig
from operator_client.loop import LoopConfig
from operator_client.meshes import box
from operator_client.safety import SafetyConfig
from operator_client.session import HapticProcessError, HapticSession
from operator_client.shm import SharedArrays, SPSCRing
from operator_client.world import Material, ObjectGeometry, Pose, World

BOX = (0.02, 0.02, 0.01)  # half-sizes, m: the top face is z = 0.01
PRESS = SimConfig("press", {"point": [0, 0, 0.01], "depth": 0.004, "hold": 60.0})
LOOP = LoopConfig(realtime=False, duration_s=60.0)
#: a loaded test machine wakes the loop milliseconds late; here that must not trip the watchdog
TIMING_BLIND = SafetyConfig(late_bound=10.0)


def box_world(material: Material) -> World:
    return World.from_meshes([box(BOX)], material)


def stiffness_seen(records: np.ndarray) -> np.ndarray:
    """|F| / |proxy - device| of undisturbed contact ticks: the rendered spring constant
    (F = K (proxy - goal) for a material without damping, passed unchanged by safety)."""
    r = records[(records["contacts"] > 0) & (records["flags"] == 0) & (records["offset_n"] == 0)]
    force = np.sqrt(r["fx"] ** 2 + r["fy"] ** 2 + r["fz"] ** 2)
    depth = np.sqrt(
        (r["proxy_x"] - r["x"]) ** 2 + (r["proxy_y"] - r["y"]) ** 2 + (r["proxy_z"] - r["z"]) ** 2
    )
    return force / depth


def test_material_change_reaches_the_running_loop():
    session = HapticSession(box_world(Material(800.0)), 0.001, PRESS, LOOP, TIMING_BLIND)
    sent_at: list[int] = []

    def on_poll(s: HapticSession) -> None:
        rows = s.ticks.rows
        if not sent_at:
            if np.count_nonzero(rows["contacts"] > 0) >= 300:
                s.update_material(0, Material(1600.0))
                sent_at.append(s.ticks.n)
        elif s.ticks.n - sent_at[0] >= 800:
            s.stop()

    with session:
        summary = session.run(on_poll)
    assert sent_at, "the hand never touched the box"
    rows = session.ticks.rows
    assert session.done is not None and summary["ticks"] == session.done.ticks == rows.shape[0]
    before, after = rows[: sent_at[0]], rows[sent_at[0] + 50 :]
    assert stiffness_seen(before) == pytest.approx(800.0, rel=1e-6)
    assert stiffness_seen(after).size > 100
    assert stiffness_seen(after) == pytest.approx(1600.0, rel=1e-6)
    assert (rows[sent_at[0] :]["offset_n"] > 0).any()  # touched: the step was blended out


def test_pose_and_mesh_updates_and_teardown():
    world = box_world(Material(800.0))
    session = HapticSession(world, 0.001, PRESS, LOOP, TIMING_BLIND)
    with pytest.raises(HapticProcessError, match="not running"):
        session.update_pose(0, Pose())
    taller = box((0.02, 0.02, 0.012))
    state = {"phase": 0}
    names: dict[str, str] = {}

    def on_poll(s: HapticSession) -> None:
        rows = s.ticks.rows
        if state["phase"] == 0 and np.count_nonzero(rows["contacts"] > 0) >= 200:
            first = next(iter(s.publisher.segments))
            names["first"] = first
            geometry = ObjectGeometry.from_mesh(taller.vertices, taller.faces, taller.normals, 1.0)
            names["second"] = s.update_mesh(0, geometry)
            with pytest.raises(IndexError, match="object"):
                s.update_pose(3, Pose())
            state["phase"], state["at"] = 1, s.ticks.n
        elif state["phase"] == 1 and names["first"] not in s.publisher.segments:
            state["phase"] = 2  # RELEASED came back: the loop reads the new mesh
            s.update_pose(0, Pose(translation=np.array([0.0, 0.0, -0.001])))
            state["at"] = s.ticks.n
        elif state["phase"] == 2 and s.ticks.n - state["at"] >= 1500:
            s.stop()

    rings = []
    with session:
        rings = [session._commands.name, session._events.name, session._states.name]
        session.run(on_poll)
    assert state["phase"] == 2
    rows = session.ticks.rows
    # taller mesh, then lowered by 1 mm: the proxy rests on z = 0.012 - 0.001 + r
    assert rows[-1]["proxy_z"] == pytest.approx(0.012, abs=2e-5)
    assert not session.errors
    for name in rings:
        with pytest.raises(FileNotFoundError):
            SPSCRing.attach(name, np.dtype(np.float64))
    for name in names.values():
        with pytest.raises(FileNotFoundError):
            SharedArrays.attach(name)
    with pytest.raises(HapticProcessError, match="not running"):
        session.update_material(0, Material(100.0))


def test_a_failing_process_is_an_error_and_everything_is_freed(tmp_path):
    bad = tmp_path / "reports.hex"
    bad.write_text("01 02 zz\n")  # exists (checked here), unreadable (found in the process)
    session = HapticSession(box_world(Material(800.0)), 0.001, HidConfig(replay=str(bad)))
    with pytest.raises(HapticProcessError, match="haptic process failed: DeviceConfigError"):
        session.run()
    assert session.publisher.segments == {} and session.done is None


def test_session_argument_errors():
    world = box_world(Material(800.0))
    with pytest.raises(DeviceConfigError, match="device kind"):
        HapticSession(world, 0.001, {"kind": "teapot"})
    with pytest.raises(DeviceConfigError, match="seed"):
        HapticSession(
            world,
            0.001,
            {"kind": "sim", "script": "tap", "script_args": {"point": [0, 0, 0]}, "seed": -2},
        )
    with pytest.raises(ValueError, match="radius"):
        HapticSession(world, 0.0, PRESS)
    s = HapticSession(world, 0.001, PRESS)
    with pytest.raises(TypeError, match="Material"):
        s.update_material(0, {"stiffness": 1.0})


def test_a_process_that_cannot_start_frees_the_rings(monkeypatch):
    import multiprocessing.context

    created = []
    real_create = SPSCRing.create

    def create(*args, **kwargs):
        ring = real_create(*args, **kwargs)
        created.append(ring.name)
        return ring

    def no_process(self):
        raise OSError("fork: resource temporarily unavailable")

    monkeypatch.setattr(SPSCRing, "create", staticmethod(create))
    monkeypatch.setattr(multiprocessing.context.SpawnProcess, "start", no_process)
    session = HapticSession(box_world(Material(800.0)), 0.001, PRESS)
    with pytest.raises(OSError, match="resource temporarily unavailable"):
        session.start()
    assert len(created) == 3 and session.publisher.segments == {}
    for name in created:
        with pytest.raises(FileNotFoundError):
            SPSCRing.attach(name, np.dtype(np.float64))
