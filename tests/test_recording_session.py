"""Recordings as sessions: the session log's time axis and link delays against values built
by hand, ``mmt plot`` writing its PNGs, and a real remote session recorded and published."""

from __future__ import annotations

import time

import matplotlib.image
import numpy as np
import pytest
from test_recording import state_rows
from test_remote_site_zmq import BALL, Site

from mmt.cli import main
from operator_client.recording import Recorder
from operator_client.session_log import session_log
from protocol.remote import ModelCorrection, OperatorCommand, TruthObject, encode_robot_state

UP_S, DOWN_S = 0.020, 0.030  # the one-way delays of the synthetic link


def synthetic_session(path, seconds: float = 4.0, truth: bool = True):
    """A virtual-clock recording of a 1 kHz loop, 50 Hz commands, 200 Hz robot states, over a
    link of UP_S / DOWN_S; returns what the analysis should find, computed by brute force."""
    rows = state_rows(int(seconds * 1000))
    commands = [(i * 0.02, (0.001 * i, 0.0, 0.01)) for i in range(int(seconds / 0.02))]
    expected_rtt = []
    with Recorder(path, clock="virtual", threaded=False, created=0.0) as rec:
        rec.set_time_origin(0.0)
        v = np.array([[0, 0, 0], [0.01, 0, 0], [0, 0.01, 0], [0, 0, 0.01]], float)
        f = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
        rec.record_object(0.0, 0, "ball", pose=(1, 0, 0, 0, 0, 0, 0), mesh=(v, f), eps=0.05)
        rec.record_state(rows)
        for i, (t, p) in enumerate(commands):
            rec.record_message(
                "to_site", t, OperatorCommand(sender="op", seq=i + 1, sent=t, position=p)
            )
        echoed = set()
        for j in range(int(seconds / 0.005)):
            t_pub = j * 0.005
            arrived = [c for c in commands if c[0] + UP_S <= t_pub + 1e-12]
            commanded = arrived[-1][1] if arrived else None
            data = encode_robot_state(
                "site", j + 1, t_pub, t_pub, (0, 0, 0.01), (0, 0, 0), (0, 0, 1.0), None, commanded
            )
            rec.record_message("from_site", t_pub + DOWN_S, data, "robot")
            if commanded is not None and commanded not in echoed:
                echoed.add(commanded)
                t_cmd = arrived[-1][0]
                expected_rtt.append(t_pub + DOWN_S - t_cmd)
        rec.record_message(
            "from_site",
            1.0 + DOWN_S,
            ModelCorrection(sender="site", seq=2, sent=1.0, id="ball", revision=2, scale=0.5),
            "model",
        )
        if truth:
            for k in range(int(seconds * 10)):
                err = 4.0 * np.exp(-k / 10)
                obj = TruthObject(
                    id="ball",
                    position=(0.003, 0, 0),
                    orientation=(1, 0, 0, 0),
                    scale_m=0.0125,
                    stiffness=800,
                    discovered=True,
                    surface_mm=err,
                )
                rec.record_truth(k / 10, [obj])
    return rows, np.array(expected_rtt)


def test_link_delays_match_the_synthetic_link(tmp_path):
    path = tmp_path / "s.mmtrec"
    rows, expected_rtt = synthetic_session(path)
    log = session_log(path)
    t, delay = log.down_delay["robot_state"]
    assert t.size == 800 and np.allclose(delay, DOWN_S, atol=1e-9)
    assert np.allclose(log.down_delay["model_correction"][1], DOWN_S)
    assert log.rtt[1].size == expected_rtt.size > 100
    assert np.allclose(log.rtt[1], expected_rtt, atol=1e-9)
    # every round trip is at least up + down and at most one robot period more
    assert np.all(log.rtt[1] >= UP_S + DOWN_S - 1e-9)
    assert np.all(log.rtt[1] <= UP_S + DOWN_S + 0.005 + 1e-9)
    assert [c[1:3] for c in log.corrections] == [("ball", 2)]
    assert np.array_equal(log.states.view("<f8"), rows.view("<f8"))
    assert log.slots[0].at(0.5)["name"] == "ball" and log.slots[0].at(-1) is None
    errors = log.model_error()["ball"]
    assert errors[0].size == 40 and errors[1][0] == pytest.approx(4.0)


def test_clock_records_put_messages_on_loop_time_when_the_loop_falls_behind(tmp_path):
    """The loop misses deadlines: after 10 s of clock it has run 9 s of ticks. A message at
    clock time 110 (origin 100) happened at loop time 9, not 10."""
    path = tmp_path / "s.mmtrec"
    with Recorder(path, clock="unix", threaded=False) as rec:
        for loop_t in np.arange(0, 9.01, 0.25):
            rec.set_time_origin(100.0 + loop_t / 9.0, at=loop_t)  # clock = 100 + 10/9 loop
        rec.record_message(
            "from_site",
            110.0,
            encode_robot_state("s", 1, 110.0, 0, (0, 0, 0), (0, 0, 0), (0, 0, 0)),
        )
    log = session_log(path)
    assert log.robot_t[0] == pytest.approx(9.0, abs=1e-6)


def test_mmt_plot_writes_the_standard_pngs(tmp_path, capsys):
    path = tmp_path / "s.mmtrec"
    synthetic_session(path)
    assert main(["plot", str(path), "--out", str(tmp_path / "plots")]) == 0
    out = capsys.readouterr().out
    for name in ("positions", "force", "penetration", "lateness", "link_delay", "model_error"):
        png = tmp_path / "plots" / f"{name}.png"
        assert f"{png}" in out
        image = matplotlib.image.imread(png)
        assert image.shape[0] > 200 and image.shape[1] > 400
        assert np.std(image[..., :3]) > 0.01  # not a blank canvas


def test_mmt_plot_says_what_a_recording_lacks_and_refuses_bad_files(tmp_path, capsys):
    path = tmp_path / "s.mmtrec"
    with Recorder(path, threaded=False) as rec:
        rec.record_state(state_rows(500))
    assert main(["plot", str(path)]) == 0
    out = capsys.readouterr().out
    assert "link_delay: skipped (no site messages)" in out
    assert "model_error: skipped (no truth" in out
    assert (tmp_path / "s-plots" / "lateness.png").is_file()
    (tmp_path / "bad.mmtrec").write_bytes(path.read_bytes()[:-7])
    assert main(["plot", str(tmp_path / "bad.mmtrec")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "truncated at byte" in err[0]
    assert main(["plot", str(tmp_path / "bad.mmtrec"), "--salvage"]) == 0
    assert main(["plot", str(tmp_path / "missing.mmtrec")]) == 2


def test_a_remote_session_is_recorded_and_published(tmp_path):
    """A real site (truth on), the haptic process, the recorder and the telemetry stream."""
    from operator_client.client import OperatorClient, RunOptions, script_target
    from operator_client.loop import LoopConfig
    from operator_client.model_source import LocalTessellation
    from operator_client.remote_source import RemoteModelSource, SiteLink
    from operator_client.session_outputs import attach_outputs
    from operator_client.telemetry import TelemetrySubscriber

    site = Site(BALL, truth_rate_hz=20.0)
    try:
        link = SiteLink(site.endpoints, log=lambda m: None)
        source = RemoteModelSource(link, LocalTessellation(), capacity=1, log=lambda m: None)
        scene = source.join(30)
        client = OperatorClient(scene, source, log=lambda m: None)
        world = client.load_meshes()
        outputs = attach_outputs(
            client,
            source,
            record=tmp_path / "s.mmtrec",
            telemetry="tcp://127.0.0.1:0",
            site_truth=site.endpoints.updates,
        )
        viewer = TelemetrySubscriber(outputs.telemetry.endpoint)
        target = script_target(world, 0)
        device = {
            "kind": "sim",
            "script": "press",
            "script_args": {"point": target["point"], "normal": target["normal"]},
        }
        options = RunOptions(
            device=device,
            loop=LoopConfig(duration_s=4.0, realtime=False),
            report_every_s=100.0,
            out_dir=tmp_path / "run",
        )
        try:
            summary = client.run(options, on_tick=source.on_tick)
        finally:
            source.close()
            lines = outputs.close()
        time.sleep(0.2)
        live = viewer.live
        viewer.close()
    finally:
        site.close()
    assert any(line.startswith("recording:") for line in lines)
    log = session_log(tmp_path / "s.mmtrec")
    rec = log.recording
    assert rec.complete and rec.end.dropped == {}
    # every tick the loop ran is in the file, as ticks.csv has it
    assert log.states.shape[0] == summary["ticks"]
    csv = np.loadtxt(tmp_path / "run" / "ticks.csv", delimiter=",", skiprows=1)
    assert np.allclose(log.states.view("<f8").reshape(csv.shape), csv, rtol=1e-8, atol=1e-12)
    # both directions of the site traffic, decodable; the robot followed the device
    kinds = {m.dir for m in rec.messages}
    assert kinds == {"to_site", "from_site"} and log.undecodable == 0
    assert log.command_t.size > 20 and log.robot_t.size > 100
    assert log.rtt[1].size > 5 and np.all(log.rtt[1] > 0) and np.median(log.rtt[1]) < 1.0
    assert log.robot_position[-1][2] == pytest.approx(log.states["z"][-1], abs=0.005)
    # the model the loop started with (mesh, pose, revision) and the site's truth
    ball = log.slots[0].at(0.0)
    assert ball["name"] == "ball" and ball["revision"] >= 1
    assert rec.meshes[ball["mesh"]].faces.shape[0] == world.objects[0].geometry.triangles
    assert len(log.truth) > 20 and log.truth[-1][0].id == "ball"
    assert log.truth[-1][0].surface_mm is not None
    # the live viewer's subscriber saw the session
    assert live.received > 50 and live.state is not None and live.state.ticks > 1000
    assert live.objects[0].name == "ball" and live.objects[0].mesh is not None
    assert live.truth is not None and live.link is not None and live.link.messages > 50


def _truth_messages(endpoint: str, seconds: float) -> list:
    import zmq

    from protocol.remote import TOPIC_HEARTBEAT, TOPIC_TRUTH, decode_message

    ctx = zmq.Context.instance()
    sock = ctx.socket(zmq.SUB)
    sock.setsockopt(zmq.LINGER, 0)
    sock.setsockopt(zmq.SUBSCRIBE, TOPIC_TRUTH)
    sock.setsockopt(zmq.SUBSCRIBE, TOPIC_HEARTBEAT)
    sock.connect(endpoint)
    out = []
    deadline = time.monotonic() + seconds
    try:
        while time.monotonic() < deadline:
            if sock.poll(50):
                topic, data = sock.recv_multipart()
                out.append((topic, decode_message(data, 1 << 20)))
    finally:
        sock.close(0)
    return out


def test_the_site_publishes_its_truth_only_when_asked():
    """Truth of the test ball: at the origin, radius 12.5 mm, believed e = (3, -2, 2) mm off
    (|e| = sqrt(17) mm), stiffness believed +25 %."""
    site = Site(BALL, truth_rate_hz=20.0)
    try:
        got = _truth_messages(site.endpoints.updates, 1.5)
    finally:
        site.close()
    truths = [m for topic, m in got if topic == b"truth"]
    assert len(truths) >= 10
    (ball,) = truths[-1].objects
    assert ball.id == "ball" and ball.discovered
    assert ball.position == pytest.approx((0, 0, 0), abs=1e-12)
    assert ball.orientation == pytest.approx((1, 0, 0, 0))
    assert ball.scale_m == pytest.approx(0.5 * 0.025)  # object scale x 25 mm per model unit
    assert ball.stiffness == 800
    # a pure translation moves every box corner by |e|; the surface along its normals by at
    # most |e| (exactly |e| where the normal is parallel to e; the site samples probes)
    assert ball.pose_mm == pytest.approx(np.sqrt(17.0), rel=1e-9)
    assert 0.97 * np.sqrt(17.0) <= ball.surface_mm <= np.sqrt(17.0) + 1e-9
    assert ball.stiffness_error == pytest.approx(0.25)
    plain = Site(BALL)
    try:
        got = _truth_messages(plain.endpoints.updates, 1.5)
    finally:
        plain.close()
    assert [t for t, _ in got if t == b"truth"] == [] and any(t == b"heartbeat" for t, _ in got)
