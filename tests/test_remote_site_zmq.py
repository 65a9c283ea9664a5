"""The remote site over real ZeroMQ sockets on loopback, and the operator's Clone client.

Every wait is event-driven (poll until a condition holds, generous timeouts);
the only fixed windows are in the negative tests (an unauthorised peer gets
nothing), and there a positive control receives traffic in the same window.
"""

from __future__ import annotations

import math
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zmq

from operator_client.remote_source import SiteLink
from protocol.keys import client_keys, generate_keys
from protocol.remote import (
    MESSAGE_TYPES,
    RobotState,
    SiteEndpoints,
    decode_message,
    encode_message,
    encode_robot_state,
)
from protocol.scene import parse_scene
from services.remote_site.server import ServerConfig, SiteServer, serve_in_thread
from services.remote_site.site import RemoteSite

ROOT = Path(__file__).resolve().parents[1]
R_BALL = 0.5 * 0.025

BALL = """
name: zmq
workspace: {center: [0, 0, 0]}
objects:
  - name: ball
    shape: sphere
    scale: 0.5
    eps: 0.05
    material: {stiffness: 800, damping: 0.5, static_friction: 0.2, dynamic_friction: 0.15}
    perception: {position_error_mm: [3, -2, 2], stiffness_error_pct: 25}
"""


def late(name: str, x: float, t: float) -> str:
    return f"""
  - name: {name}
    shape: sphere
    pose: {{position: [{x}, 0, 0]}}
    scale: 0.25
    eps: 0.05
    material: {{stiffness: 500}}
    perception: {{discovery_s: {t}}}
"""


def wait_until(predicate, timeout: float = 30.0, interval: float = 0.02) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(interval)
    return bool(predicate())


def request(endpoint: str, message: dict, timeout_ms: int = 20000, kind=zmq.REQ, keys=None):
    """One request/reply with a fresh socket; None on timeout."""
    ctx = zmq.Context.instance()
    s = ctx.socket(kind)
    s.setsockopt(zmq.LINGER, 0)
    if keys is not None:
        from protocol.keys import apply_curve

        apply_curve(s, keys, server=False)
    s.connect(endpoint)
    try:
        s.send(msgpack.packb(message))
        if not s.poll(timeout_ms):
            return None
        return msgpack.unpackb(s.recv())
    finally:
        s.close(0)


def envelope(kind: str, seq: int = 1, **fields) -> dict:
    return {"type": kind, "version": 1, "sender": "test", "seq": seq, "sent": time.time(), **fields}


class Site:
    """A site core served from a thread of this process."""

    def __init__(self, scene: str = BALL, seed: int = 0, **config) -> None:
        self.core = RemoteSite.from_scene(parse_scene(scene), seed=seed)
        config.setdefault("status_every_s", 0)
        self.server = SiteServer(
            self.core, ServerConfig(bind="tcp://127.0.0.1:0", **config), log=lambda m: None
        )
        self.thread = serve_in_thread(self.server)
        self.endpoints = self.server.endpoints

    def metrics(self) -> dict:
        reply = request(self.endpoints.snapshot, envelope("metrics_request"))
        assert reply is not None and reply["type"] == "metrics"
        return reply["counters"]

    def close(self) -> None:
        self.server.stop()
        self.thread.join(10)


@pytest.fixture
def site():
    s = Site()
    yield s
    s.close()


def push_commands(endpoint: str, targets, period: float = 0.01, keys=None) -> None:
    ctx = zmq.Context.instance()
    s = ctx.socket(zmq.PUSH)
    s.setsockopt(zmq.LINGER, 0)
    if keys is not None:
        from protocol.keys import apply_curve

        apply_curve(s, keys, server=False)
    s.connect(endpoint)
    try:
        for i, (target, seconds) in enumerate(targets):
            end = time.monotonic() + seconds
            n = 0
            while time.monotonic() < end:
                n += 1
                data = msgpack.packb(
                    envelope("operator_command", seq=i * 100000 + n, position=target)
                )
                try:  # a PUSH without a completed connection (CURVE refused) would block
                    s.send(data, zmq.NOBLOCK)
                except zmq.Again:
                    pass
                time.sleep(period)
    finally:
        s.close(0)


PRESS = [
    ([0, 0, R_BALL + 0.006], 0.4),
    ([0, 0, R_BALL - 0.004], 1.0),
    ([0, 0, R_BALL + 0.006], 0.3),
]


# -- messages ---------------------------------------------------------------------------------


def test_every_message_type_round_trips_and_the_fast_robot_path_matches():
    assert set(MESSAGE_TYPES) == {
        "snapshot_request",
        "snapshot",
        "metrics_request",
        "metrics",
        "object_upsert",
        "object_remove",
        "model_correction",
        "robot_state",
        "heartbeat",
        "site_truth",
        "operator_command",
    }
    fast = encode_robot_state("s/1", 7, 1.5, 0.25, (1, 2, 3), (0, 0, 0.5), (0, 0, 1.25), "ball")
    model = RobotState(
        sender="s/1",
        seq=7,
        sent=1.5,
        time_s=0.25,
        position=(1, 2, 3),
        velocity=(0, 0, 0.5),
        force=(0, 0, 1.25),
        contact_object="ball",
    )
    assert decode_message(fast, 4096) == model
    assert msgpack.unpackb(fast) == msgpack.unpackb(encode_message(model))


def test_snapshot_answers_req_and_dealer_clients(site):
    rep = request(site.endpoints.snapshot, envelope("snapshot_request", arrays="lists"))
    assert rep["type"] == "snapshot" and rep["version"] == 1 and rep["request_seq"] == 1
    assert rep["sender"].startswith("zmq/") and rep["seq"] >= 1
    (obj,) = rep["objects"]
    assert obj["id"] == "ball" and obj["revision"] >= 1 and obj["dynamics"] == "fixed"
    cp = np.asarray(obj["surfaces"][0]["control_points"])  # nested lists on request
    assert cp.shape == (5, 9, 3)
    # believed pose: 3, -2, 2 mm off the truth (model units: 1 = 25 mm)
    np.testing.assert_allclose(obj["pose"]["position"], [0.12, -0.08, 0.08], atol=1e-12)
    assert obj["material"]["stiffness"] == pytest.approx(1000.0)
    assert rep["workspace"]["object_scale"] == 0.25 and rep["tool_radius_m"] == 0.001
    dealer = request(site.endpoints.snapshot, envelope("snapshot_request", seq=5), kind=zmq.DEALER)
    assert dealer["type"] == "snapshot" and dealer["request_seq"] == 5
    packed = dealer["objects"][0]["surfaces"][0]["control_points"]
    assert isinstance(packed["data"], bytes) and packed["shape"] == [5, 9, 3]


def test_commands_move_the_robot_and_robot_state_streams(site):
    link = SiteLink(site.endpoints, log=lambda m: None).start()
    try:
        assert link.wait_joined(30)
        assert wait_until(lambda: link.robot is not None)
        start = np.array(link.robot.position)
        target = start + [0.01, 0.0, 0.005]
        thread = threading.Thread(
            target=push_commands, args=(site.endpoints.commands, [(target.tolist(), 1.0)])
        )
        thread.start()
        assert wait_until(lambda: np.linalg.norm(np.array(link.robot.position) - target) < 1e-4, 30)
        thread.join()
        r = link.robot
        assert r.commanded == pytest.approx(tuple(target)) and r.contact_object is None
        assert r.sender == link.sender and r.time_s > 0
    finally:
        link.stop()


# -- the Clone pattern -------------------------------------------------------------------------


def model_matches(link: SiteLink, site: Site) -> bool:
    seq, objects = link.model()
    ref_seq, ref = site.core.snapshot()
    return seq == ref_seq and {k: v.model_dump() for k, v in objects.items()} == {
        o.id: o.model_dump() for o in ref
    }


def test_a_late_joiner_receives_the_full_state_and_both_stay_in_step(site):
    early = SiteLink(site.endpoints, log=lambda m: None).start()
    try:
        assert early.wait_joined(30)
        push_commands(site.endpoints.commands, PRESS)
        assert wait_until(lambda: site.core.model_seq >= 2, 30)  # at least one correction
        late_link = SiteLink(site.endpoints, log=lambda m: None).start()
        try:
            assert late_link.wait_joined(30)
            assert wait_until(lambda: model_matches(late_link, site) and model_matches(early, site))
            _, objects = late_link.model()
            assert objects["ball"].revision >= 2  # the corrected model, not the first one
            assert early.counters["updates"] >= 1 and early.counters["resyncs"] == 0
            assert early.dropped.total == 0 and late_link.dropped.total == 0
            kinds = []
            while not early.changes.empty():
                kinds.append(early.changes.get().kind)
            assert kinds[0] == "upsert" and "correct" in kinds
        finally:
            late_link.stop()
    finally:
        early.stop()


class DroppingRelay:
    """SUB from the site, PUB to the client, dropping the model message with seq ``drop``."""

    def __init__(self, upstream: str, drop: int) -> None:
        ctx = zmq.Context.instance()
        self.sub = ctx.socket(zmq.SUB)
        self.sub.setsockopt(zmq.LINGER, 0)
        self.sub.setsockopt(zmq.SUBSCRIBE, b"")
        self.sub.connect(upstream)
        self.pub = ctx.socket(zmq.PUB)
        self.pub.setsockopt(zmq.LINGER, 0)
        port = self.pub.bind_to_random_port("tcp://127.0.0.1")
        self.endpoint = f"tcp://127.0.0.1:{port}"
        self.drop = drop
        self.dropped = 0
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            if not self.sub.poll(20):
                continue
            topic, payload = self.sub.recv_multipart()
            if topic == b"model" and msgpack.unpackb(payload)["seq"] == self.drop:
                self.dropped += 1
                continue
            self.pub.send_multipart([topic, payload])

    def close(self) -> None:
        self._stop.set()
        self.thread.join(5)
        self.sub.close(0)
        self.pub.close(0)


@pytest.mark.parametrize("drop", [2, 4])  # a middle update (seq gap) and the last (heartbeat)
def test_dropped_updates_are_detected_and_healed(drop):
    # three objects discovered after the client has joined: model seq 2 and 3 in the same
    # tick (back to back: only the seq check can see 2 missing before 3), 4 later (the last:
    # only the heartbeat's model_seq shows it is missing)
    scene = BALL + late("b", 2, 3.0) + late("c", -2, 3.0) + late("d", 0, 4.0)
    s = Site(scene)
    try:
        relay = DroppingRelay(s.endpoints.updates, drop)
        # subscribe through the relay, snapshots and commands straight to the site
        ep = SiteEndpoints(s.endpoints.snapshot, relay.endpoint, s.endpoints.commands)
        link = SiteLink(ep, log=lambda m: None).start()
        try:
            assert link.wait_joined(30)
            assert link.model()[0] == 1  # joined before the updates (else the test is void)
            assert wait_until(lambda: s.core.model_seq == 4, 30)
            assert wait_until(lambda: model_matches(link, s), 30)
            assert set(link.model()[1]) == {"ball", "b", "c", "d"}
            assert relay.dropped == 1
            assert link.counters["gaps"] >= 1 and link.counters["snapshots"] >= 2
        finally:
            link.stop()
            relay.close()
    finally:
        s.close()


def free_base_port() -> int:
    ctx = zmq.Context.instance()
    rng = np.random.default_rng()
    for _ in range(100):
        base = int(rng.integers(20000, 60000))
        socks = []
        try:
            for i in range(3):
                s = ctx.socket(zmq.PUB)
                s.setsockopt(zmq.LINGER, 0)
                socks.append(s)
                s.bind(f"tcp://127.0.0.1:{base + i}")
            return base
        except zmq.ZMQError:
            continue
        finally:
            for s in socks:
                s.close(0)
    raise RuntimeError("no three free consecutive ports")


def start_site_process(scene: Path, base: int, keys: Path | None = None) -> subprocess.Popen:
    argv = [
        sys.executable,
        "-m",
        "mmt.cli",
        "serve",
        "remote-site",
        "--scene",
        str(scene),
        "--bind",
        f"tcp://127.0.0.1:{base}",
        "--status-every",
        "0",
    ]
    if keys is not None:
        argv += ["--keys", str(keys)]
    return subprocess.Popen(
        argv, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True
    )


def test_a_killed_and_restarted_site_is_rejoined_without_restarting_the_client(tmp_path):
    scene = tmp_path / "site.yaml"
    scene.write_text(BALL)
    base = free_base_port()
    proc = start_site_process(scene, base)
    link = SiteLink(
        SiteEndpoints.from_base(f"tcp://127.0.0.1:{base}"),
        heartbeat_timeout_s=2.0,
        log=lambda m: None,
    ).start()
    try:
        assert link.wait_joined(120), proc.stderr.read() if proc.poll() is not None else ""
        first = link.sender
        proc.send_signal(signal.SIGKILL)
        proc.wait(30)
        proc = start_site_process(scene, base)
        assert wait_until(lambda: link.synced and link.sender not in (None, first), 120)
        assert link.counters["restarts"] + link.counters["site_lost"] >= 1
        _, objects = link.model()
        assert set(objects) == {"ball"} and objects["ball"].revision == 1
    finally:
        link.stop()
        proc.kill()
        proc.wait(30)


# -- bad input -----------------------------------------------------------------------------------


def test_malformed_oversized_unknown_messages_are_counted_and_ignored(site):
    ctx = zmq.Context.instance()
    push = ctx.socket(zmq.PUSH)
    push.setsockopt(zmq.LINGER, 0)
    push.connect(site.endpoints.commands)
    bad = [
        b"\xc1\xc1\xc1",  # not msgpack
        msgpack.packb([1, 2, 3]),  # not a map
        msgpack.packb(envelope("teleport", position=[0, 0, 0])),  # unknown type
        msgpack.packb({**envelope("operator_command", position=[0, 0, 0]), "version": 2}),
        msgpack.packb(envelope("operator_command", position=[math.nan, 0, 0])),  # invalid
        msgpack.packb(envelope("operator_command", position=[0, 0, 0], pad="x" * 3000)),  # big
        msgpack.packb(envelope("snapshot_request")),  # a request on the command socket
    ]
    for data in bad:
        push.send(data)
    # a message above the socket's MAXMSGSIZE: libzmq drops it and that connection
    huge = ctx.socket(zmq.PUSH)
    huge.setsockopt(zmq.LINGER, 0)
    huge.connect(site.endpoints.commands)
    huge.send(b"\x00" * (200 * 1024))
    # and on the ROUTER: a three-part message that is no request, an unknown version
    dealer = ctx.socket(zmq.DEALER)
    dealer.setsockopt(zmq.LINGER, 0)
    dealer.connect(site.endpoints.snapshot)
    dealer.send_multipart([b"a", b"b", b"c"])
    dealer.send(msgpack.packb({**envelope("snapshot_request"), "version": 99}))
    expected = {
        "dropped_malformed": 3,
        "dropped_unknown_type": 1,
        "dropped_unknown_version": 2,
        "dropped_invalid": 1,
        "dropped_too_large": 1,
        "dropped_unexpected": 1,
    }
    counters = {}

    def counted() -> bool:
        counters.update(site.metrics())
        return all(counters[k] >= v for k, v in expected.items())

    assert wait_until(counted, 30), counters
    assert {k: counters[k] for k in expected} == expected
    # the site still works: it answers, and a valid command after all that is obeyed
    assert request(site.endpoints.snapshot, envelope("snapshot_request"))["type"] == "snapshot"
    target = [0.01, 0.0, 0.03]
    push.send(msgpack.packb(envelope("operator_command", seq=2, position=target)))
    assert wait_until(lambda: np.allclose(site.core.robot.target, target), 30)
    for s in (push, huge, dealer):
        s.close(0)


def test_stale_commands_from_the_same_sender_are_dropped(site):
    push = zmq.Context.instance().socket(zmq.PUSH)
    push.setsockopt(zmq.LINGER, 0)
    push.connect(site.endpoints.commands)
    push.send(msgpack.packb(envelope("operator_command", seq=10, position=[0, 0, 0.03])))
    assert wait_until(lambda: np.allclose(site.core.robot.target, [0, 0, 0.03]), 30)
    push.send(msgpack.packb(envelope("operator_command", seq=9, position=[0, 0, 0.05])))
    push.send(msgpack.packb(envelope("operator_command", seq=11, position=[0, 0, 0.04])))
    assert wait_until(lambda: np.allclose(site.core.robot.target, [0, 0, 0.04]), 30)
    assert site.metrics()["stale_commands"] == 1
    push.close(0)


# -- CURVE ---------------------------------------------------------------------------------


def test_with_curve_an_unauthorised_client_gets_nothing_and_moves_nothing(tmp_path):
    keys = tmp_path / "keys"
    generate_keys(keys, ("operator",))
    # a second key set: a valid certificate the site does not know
    other = tmp_path / "other"
    generate_keys(other, ("intruder",))
    s = Site(keys=keys)
    try:
        good = client_keys(keys)
        bad = client_keys(other, "intruder")
        bad = type(bad)(bad.public, bad.secret, good.server_public)  # knows the site's key
        authorised = SiteLink(s.endpoints, good, log=lambda m: None).start()
        intruder = SiteLink(s.endpoints, bad, snapshot_timeout_s=0.3, log=lambda m: None).start()
        plain = SiteLink(s.endpoints, None, snapshot_timeout_s=0.3, log=lambda m: None).start()
        try:
            assert authorised.wait_joined(30)
            before = np.array(s.core.robot.target)
            window_start = authorised.counters["robot_states"]
            for keys_used in (bad, None):
                push_commands(s.endpoints.commands, [([0.0, 0.0, 0.05], 0.5)], keys=keys_used)
            # the positive control received robot states during the same window ...
            assert authorised.counters["robot_states"] > window_start
            # ... the others nothing at all, and their commands did not reach the robot
            for link in (intruder, plain):
                assert not link.joined.is_set()
                assert link.counters["robot_states"] == 0 and link.counters["heartbeats"] == 0
            np.testing.assert_array_equal(s.core.robot.target, before)
            # the authorised client's command is obeyed
            push_commands(s.endpoints.commands, [([0.0, 0.0, 0.04], 0.3)], keys=good)
            assert wait_until(lambda: np.allclose(s.core.robot.target, [0, 0, 0.04]), 30)
            assert s.server.counts["commands"] > 0
        finally:
            for link in (authorised, intruder, plain):
                link.stop()
    finally:
        s.close()


def test_keys_cli_writes_a_usable_key_directory(tmp_path, capsys):
    from mmt.cli import main

    assert main(["keys", "generate", str(tmp_path / "k"), "--client", "a", "--client", "b"]) == 0
    out = capsys.readouterr().out
    assert "server.key_secret" in out and "authorized_clients" in out
    assert {p.name for p in (tmp_path / "k" / "authorized_clients").iterdir()} == {"a.key", "b.key"}
    assert oct((tmp_path / "k" / "clients" / "a.key_secret").stat().st_mode)[-3:] == "600"
    client_keys(tmp_path / "k", "b")  # loads


def test_serve_remote_site_flag_errors_are_one_line(tmp_path, capsys):
    from mmt.cli import main

    for argv, message in (
        (["--bind", "udp://x:1"], "--bind: 'udp://x:1' must look like tcp://HOST:PORT"),
        (["--robot-rate", "0"], "--robot-rate: must be in"),
        (["--keys", str(tmp_path / "none")], "not found (run: mmt keys generate DIR)"),
        (["--scene", str(tmp_path / "none.yaml")], "cannot read scene file"),
    ):
        assert main(["serve", "remote-site", *argv]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and message in err[0], err


def test_operator_remote_flag_errors_are_one_line(tmp_path, capsys):
    from mmt.cli import main

    base = free_base_port()
    for argv, message in (
        (["--remote", "tcp://127.0.0.1"], "--remote: 'tcp://127.0.0.1' must look like"),
        (["--remote", f"tcp://127.0.0.1:{base}", "--scene", "x.yaml"], "--scene: not with"),
        (
            ["--remote", f"tcp://127.0.0.1:{base}", "--join-timeout", "0.5"],
            f"--remote: no snapshot from tcp://127.0.0.1:{base} within 0.5 s",
        ),
    ):
        assert main(["operator", *argv]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and message in err[0], err


def readme_client() -> str:
    text = (ROOT / "README.md").read_text()
    after = text.split("<!-- remote-site-client -->", 1)[1]
    return after.split("```python\n", 1)[1].split("```", 1)[0]


def test_the_readme_client_fetches_the_snapshot_and_prints_each_object(tmp_path):
    code = readme_client()
    lines = code.strip().splitlines()
    assert len(lines) <= 30
    imported = {
        line.split()[1].split(".")[0] for line in lines if line.startswith(("import ", "from "))
    }
    assert imported <= {"sys", "time", "msgpack", "zmq"}  # plain pyzmq + msgpack
    s = Site(BALL + late("cube", 2, 0.0))
    try:
        assert wait_until(lambda: len(s.core.snapshot()[1]) == 2)
        script = tmp_path / "client.py"
        script.write_text(code)
        out = subprocess.run(
            [sys.executable, str(script), s.endpoints.snapshot],
            capture_output=True,
            text=True,
            timeout=120,
            cwd=tmp_path,
        )
        assert out.returncode == 0, out.stderr
        printed = out.stdout.splitlines()
        assert printed[0].startswith(f"{s.server.sender}: model seq 2, 2 objects")
        assert printed[1].startswith("  ball (revision 1, fixed): 45 control points")
        assert "stiffness 1000 N/m" in printed[1]  # the believed stiffness (+25 %)
        assert printed[2].startswith("  cube (revision 1, fixed): 45 control points")
    finally:
        s.close()


# -- reception under load ------------------------------------------------------------------------


def _cpu_s(pid: int) -> float:
    """utime + stime of process ``pid`` (Linux /proc), seconds."""
    import os

    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs Linux /proc")
def test_tessellating_a_large_object_does_not_starve_robot_reception(tmp_path):
    """The site (its own process) streams robot states at 200 Hz while the operator
    tessellates a ~30k-triangle object for seconds. The tessellation's CPU time is spent
    in the mesh process, not in this one (so it never holds the GIL the link thread needs:
    in a thread, as before, this process would burn as much as the child does here), and
    the link loses at most a small fraction of the robot states (gaps in their seq)."""
    import os

    from operator_client.model_source import LocalTessellation
    from operator_client.remote_source import Change, RemoteModelSource

    scene = tmp_path / "site.yaml"
    scene.write_text(BALL)
    base = free_base_port()
    proc = start_site_process(scene, base)
    link = SiteLink(SiteEndpoints.from_base(f"tcp://127.0.0.1:{base}"), log=lambda m: None)
    source = RemoteModelSource(link, LocalTessellation(), capacity=1, log=lambda m: None)
    try:
        source.join(timeout=120)
        child = source._mesher.wait_ready()
        assert child not in (os.getpid(), proc.pid)
        assert wait_until(lambda: link.counters["robot_states"] > 50, 60)
        _, objects = link.model()
        big = objects["ball"].model_copy(update={"id": "big", "eps": 0.0004})
        c = link.counters
        # this process's own CPU rate without a tessellation (its link and source threads
        # receiving at 200 Hz): what it burns per wall second whatever the child does
        idle0, wall0 = _cpu_s(os.getpid()), time.monotonic()
        time.sleep(1.0)
        idle_rate = (_cpu_s(os.getpid()) - idle0) / (time.monotonic() - wall0)
        received0, dropped0 = c["robot_states"], c["robot_dropped"]
        here0, child0, wall0 = _cpu_s(os.getpid()), _cpu_s(child), time.monotonic()
        link.changes.put(Change("upsert", "big", big))
        assert wait_until(lambda: not source._results.empty(), 120)
        here, there = _cpu_s(os.getpid()) - here0, _cpu_s(child) - child0
        extra = here - idle_rate * (time.monotonic() - wall0)
        result = source._results.get(timeout=1)
        assert result[0] == "mesh" and result[2].triangles > 20_000
        # (this process still unpickles the result); the tessellation ran in a thread here,
        # this process would burn about the child's CPU time on top of its idle rate
        assert there >= 0.3 and extra <= 0.5 * there, (here, extra, idle_rate, there)
        received, dropped = c["robot_states"] - received0, c["robot_dropped"] - dropped0
        assert received + dropped >= 60, (received, dropped)
        assert dropped <= 0.03 * (received + dropped), (received, dropped)
    finally:
        source.close()
        proc.kill()
        proc.wait(30)
