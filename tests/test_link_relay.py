"""The link relay between a real remote site and real clients on loopback.

A 50 ms one-way link (no jitter): a snapshot round trip takes >= 100 ms,
published messages arrive 50 ms after their ``sent`` stamp (measured against
a direct subscriber of the same site in the same window), commands reach the
robot, replies go back to the requester that asked, and the operator's own
Clone client joins through the relay. Waits are event-driven with generous
timeouts; lower bounds are exact (the relay never releases early), upper
bounds leave room for a loaded 2-core machine.
"""

from __future__ import annotations

import http.server
import os
import signal
import socket
import threading
import time
import urllib.request

import msgpack
import numpy as np
import pytest
import zmq

from operator_client.remote_source import SiteLink
from protocol.scene import parse_scene
from services.link.profiles import profile_for_rtt, symmetric
from services.link.relay import (
    SITE_INBOUND_MAX_BYTES,
    LinkRelay,
    RelayConfig,
    RelayError,
    serve_in_thread,
)
from services.remote_site.server import SOCKET_MAX_BYTES, ServerConfig, SiteServer
from services.remote_site.server import serve_in_thread as serve_site
from services.remote_site.site import RemoteSite

ONE_WAY_S = 0.05

BALL = """
name: linktest
workspace: {center: [0, 0, 0]}
objects:
  - name: ball
    shape: sphere
    scale: 0.5
    eps: 0.05
    material: {stiffness: 800, damping: 0.5}
"""


def wait_until(predicate, timeout: float = 20.0, interval: float = 0.01) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(interval)
    return bool(predicate())


def envelope(kind: str, seq: int = 1, **fields) -> dict:
    return {"type": kind, "version": 1, "sender": "test", "seq": seq, "sent": time.time(), **fields}


@pytest.fixture(scope="module")
def site():
    core = RemoteSite.from_scene(parse_scene(BALL), seed=0)
    server = SiteServer(
        core,
        ServerConfig(bind="tcp://127.0.0.1:0", status_every_s=0, heartbeat_s=0.2),
        log=lambda m: None,
    )
    thread = serve_site(server)
    yield server
    server.stop()
    thread.join(10)


def start_relay(site, profile, **config) -> tuple[LinkRelay, object]:
    relay = LinkRelay(
        profile,
        RelayConfig(site=site.endpoints.snapshot, bind="tcp://127.0.0.1:0", **config),
        log=lambda m: None,
    )
    return relay, serve_in_thread(relay)


@pytest.fixture
def relay(site):
    r, thread = start_relay(site, profile_for_rtt(2000 * ONE_WAY_S), status_every_s=0)
    yield r
    r.stop()
    thread.join(5)


def ask(endpoint: str, message: dict, kind=zmq.REQ, timeout_ms: int = 10_000):
    s = zmq.Context.instance().socket(kind)
    s.setsockopt(zmq.LINGER, 0)
    s.connect(endpoint)
    try:
        t0 = time.monotonic()
        s.send(msgpack.packb(message))
        if not s.poll(timeout_ms):
            return None, None
        reply = msgpack.unpackb(s.recv())
        return reply, time.monotonic() - t0
    finally:
        s.close(0)


def test_limits_match_the_site():
    assert SITE_INBOUND_MAX_BYTES == SOCKET_MAX_BYTES


def test_snapshot_round_trip_takes_two_one_way_delays(site, relay):
    ask(relay.endpoints.snapshot, envelope("snapshot_request"))  # connections warm
    times = []
    for seq in range(2, 5):
        reply, elapsed = ask(relay.endpoints.snapshot, envelope("snapshot_request", seq=seq))
        assert reply is not None and reply["type"] == "snapshot"
        assert reply["request_seq"] == seq and reply["objects"][0]["id"] == "ball"
        times.append(elapsed)
    _, direct = ask(site.endpoints.snapshot, envelope("snapshot_request", seq=9))
    assert min(times) >= 2 * ONE_WAY_S
    assert np.median(times) < 2 * ONE_WAY_S + direct + 0.1


def test_replies_reach_the_requester_that_asked(relay):
    ctx = zmq.Context.instance()
    dealers = [ctx.socket(zmq.DEALER) for _ in range(3)]
    try:
        for d in dealers:
            d.setsockopt(zmq.LINGER, 0)
            d.connect(relay.endpoints.snapshot)
        for i, d in enumerate(dealers):  # all in flight at once
            d.send(msgpack.packb(envelope("metrics_request", seq=100 + i)))
        for i, d in enumerate(dealers):
            assert d.poll(10_000)
            reply = msgpack.unpackb(d.recv())
            assert reply["type"] == "metrics" and reply["request_seq"] == 100 + i
            assert not d.poll(100)  # and nothing meant for another requester
    finally:
        for d in dealers:
            d.close(0)
    assert relay.metrics()["clients"] >= 3 and relay.metrics()["clients_seen"] >= 3


def subscribe(endpoint: str, topic: bytes) -> zmq.Socket:
    s = zmq.Context.instance().socket(zmq.SUB)
    s.setsockopt(zmq.LINGER, 0)
    s.setsockopt(zmq.SUBSCRIBE, topic)
    s.connect(endpoint)
    return s


def lateness(wanted: dict[zmq.Socket, int]) -> dict[zmq.Socket, list[float]]:
    """Seconds from ``sent`` to arrival of ``n`` messages per socket, all read together."""
    out: dict[zmq.Socket, list[float]] = {s: [] for s in wanted}
    poller = zmq.Poller()
    for s in wanted:
        poller.register(s, zmq.POLLIN)
    deadline = time.monotonic() + 20
    while any(len(out[s]) < n for s, n in wanted.items()) and time.monotonic() < deadline:
        for s, _ in poller.poll(100):
            _, payload = s.recv_multipart()
            arrived = time.time()
            if len(out[s]) < wanted[s]:
                out[s].append(arrived - msgpack.unpackb(payload)["sent"])
    return out


def test_published_messages_arrive_one_delay_late(site, relay):
    via_link = subscribe(relay.endpoints.updates, b"robot")
    direct = subscribe(site.endpoints.updates, b"robot")
    beats = subscribe(relay.endpoints.updates, b"heartbeat")
    try:
        assert wait_until(lambda: via_link.poll(10) and direct.poll(10))
        late = lateness({via_link: 100, direct: 100, beats: 3})
        late_link, late_direct, late_beats = late[via_link], late[direct], late[beats]
    finally:
        for s in (via_link, direct, beats):
            s.close(0)
    assert len(late_link) == 100 and len(late_beats) == 3
    extra = np.median(late_link) - np.median(late_direct)
    assert min(late_link) >= ONE_WAY_S
    assert ONE_WAY_S <= np.median(late_link) < ONE_WAY_S + 0.02
    assert extra == pytest.approx(ONE_WAY_S, abs=0.01)
    assert min(late_beats) >= ONE_WAY_S and max(late_beats) < ONE_WAY_S + 0.1


def test_commands_reach_the_robot(site, relay):
    push = zmq.Context.instance().socket(zmq.PUSH)
    push.setsockopt(zmq.LINGER, 0)
    push.connect(relay.endpoints.commands)
    robot = subscribe(site.endpoints.updates, b"robot")
    target = [0.0, 0.0, 0.03]
    seen = []

    def commanded() -> bool:
        if robot.poll(10):
            state = msgpack.unpackb(robot.recv_multipart()[1])
            seen.append(state.get("commanded"))
            return state.get("commanded") == pytest.approx(target)
        return False

    try:
        for n in range(1, 6):
            push.send(msgpack.packb(envelope("operator_command", seq=n, position=target)))
        assert wait_until(commanded)
    finally:
        push.close(0)
        robot.close(0)
    assert relay.counts["commands"]["forwarded"] >= 1


def test_the_operator_client_joins_through_the_link(relay):
    link = SiteLink(relay.endpoints, log=lambda m: None).start()
    try:
        t0 = time.monotonic()
        assert link.wait_joined(15)
        assert time.monotonic() - t0 >= 2 * ONE_WAY_S
        seq, objects = link.model()
        assert "ball" in objects
        assert wait_until(lambda: link.robot is not None)
    finally:
        link.stop()


def test_the_operator_joins_when_the_round_trip_exceeds_its_retry_time(site):
    """A snapshot round trip of 2.6 s against the client's 2 s retry: the reply to the first
    request is still current and must be taken (it used to be dropped as an answer to an
    earlier request, and the client never joined past a 2 s round trip)."""
    relay, thread = start_relay(site, profile_for_rtt(2600.0), status_every_s=0)
    link = SiteLink(relay.endpoints, snapshot_timeout_s=2.0, log=lambda m: None).start()
    try:
        t0 = time.monotonic()
        assert link.wait_joined(15)
        assert 2.6 <= time.monotonic() - t0 < 4.5  # the first reply, not a retry's
        assert "ball" in link.model()[1]
    finally:
        link.stop()
        relay.stop()
        thread.join(5)


def test_jitter_keeps_the_order_through_the_relay(site):
    jittery = symmetric("jittery", "", delay_ms=20.0, jitter_ms=10.0)
    relay, thread = start_relay(site, jittery, status_every_s=0, seed=5)
    sub = subscribe(relay.endpoints.updates, b"robot")
    seqs, late = [], []
    try:
        deadline = time.monotonic() + 20
        while len(seqs) < 200 and time.monotonic() < deadline:
            if sub.poll(100):
                msg = msgpack.unpackb(sub.recv_multipart()[1])
                seqs.append(msg["seq"])
                late.append(time.time() - msg["sent"])
    finally:
        sub.close(0)
        relay.stop()
        thread.join(5)
    assert len(seqs) == 200
    assert np.all(np.diff(seqs) > 0)  # 200 Hz with 10 ms jitter would reorder without the rule
    assert np.std(late) > 0.003  # and the jitter is there


def test_a_delay_step_counts_from_the_relay_start(site):
    stepped = symmetric("step", "", delay_ms=10.0, steps=[(1.0, 120.0)])
    relay, thread = start_relay(site, stepped, status_every_s=0)
    t_start = time.time()
    sub = subscribe(relay.endpoints.updates, b"robot")
    before, after = [], []
    try:
        deadline = time.monotonic() + 20
        while len(after) < 20 and time.monotonic() < deadline:
            if sub.poll(100):
                msg = msgpack.unpackb(sub.recv_multipart()[1])
                late = time.time() - msg["sent"]
                # sent well before / after the step at 1 s (0.1 s margin for clock reading)
                if msg["sent"] < t_start + 0.9:
                    before.append(late)
                elif msg["sent"] > t_start + 1.1:
                    after.append(late)
    finally:
        sub.close(0)
        relay.stop()
        thread.join(5)
    assert before and len(after) == 20
    assert 0.010 <= np.median(before) < 0.03
    assert 0.120 <= np.median(after) < 0.14


def test_loss_drops_and_counts(site):
    lossy = symmetric("lossy", "", delay_ms=5.0, loss=0.5)
    relay, thread = start_relay(site, lossy, status_every_s=0, seed=3)
    sub = subscribe(relay.endpoints.updates, b"robot")
    try:
        assert wait_until(lambda: relay.counts["updates"]["received"] >= 400)
    finally:
        sub.close(0)
        relay.stop()
        thread.join(5)
    c = relay.counts["updates"]
    # standard error of the rate at n >= 400: 0.025
    assert c["lost"] / c["received"] == pytest.approx(0.5, abs=0.1)


def test_bad_endpoints_are_one_line_errors(site):
    with pytest.raises(RelayError, match="--site"):
        LinkRelay(profile_for_rtt(10), RelayConfig(site="udp://x"))
    port = int(site.endpoints.snapshot.rsplit(":", 1)[1])
    taken = LinkRelay(
        profile_for_rtt(10),
        RelayConfig(site=site.endpoints.snapshot, bind=f"tcp://127.0.0.1:{port}"),
    )
    with pytest.raises(RelayError, match="--bind: cannot listen"):
        taken.bind()


class Hello(http.server.BaseHTTPRequestHandler):
    def do_GET(self) -> None:  # noqa: N802 - http.server's name
        self.send_response(200)
        self.send_header("Content-Length", "5")
        self.end_headers()
        self.wfile.write(b"hello")

    def log_message(self, *args) -> None:
        pass


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_cli_serves_reports_and_stops_on_sigterm(site, monkeypatch, capsys):
    """``mmt serve link`` in this process, with the HTTP proxy; a real SIGTERM stops both."""
    import services.link.relay as relay_module
    from mmt.cli import main

    made: list[LinkRelay] = []
    bind = relay_module.LinkRelay.bind

    def recording_bind(self):
        made.append(self)
        return bind(self)

    monkeypatch.setattr(relay_module.LinkRelay, "bind", recording_bind)
    result: dict = {}

    upstream = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Hello)
    threading.Thread(target=upstream.serve_forever, daemon=True).start()
    http_port = free_port()

    def operator() -> None:
        if wait_until(lambda: bool(made) and made[0].wait_started(0), 10):
            result["reply"], result["elapsed"] = ask(
                made[0].endpoints.snapshot, envelope("snapshot_request")
            )
            t0 = time.monotonic()
            with urllib.request.urlopen(f"http://127.0.0.1:{http_port}/", timeout=10) as r:
                result["http"] = (r.read(), time.monotonic() - t0)
        os.kill(os.getpid(), signal.SIGTERM)  # the relay's handler stops it

    thread = threading.Thread(target=operator, daemon=True)
    thread.start()
    argv = ["serve", "link", "--rtt", "20", "--site", site.endpoints.snapshot]
    argv += ["--bind", "tcp://127.0.0.1:0", "--status-every", "0", "--duration", "30"]
    argv += ["--http-upstream", f"http://127.0.0.1:{upstream.server_address[1]}"]
    argv += ["--http-bind", f"127.0.0.1:{http_port}"]
    t0 = time.monotonic()
    assert main(argv) == 0
    assert time.monotonic() - t0 < 15  # stopped by the signal, not by --duration
    thread.join(5)
    upstream.shutdown()
    assert result["reply"]["type"] == "snapshot" and result["elapsed"] >= 0.02
    assert result["http"][0] == b"hello" and result["http"][1] >= 0.02  # request up, reply down
    err = capsys.readouterr().err
    assert f"mmt operator --remote {made[0].endpoints.snapshot}" in err
    # the final status line counts the request (up) and the snapshot reply (down)
    last = err.strip().splitlines()[-1]
    assert last.startswith("link rtt-20ms: up 1 in, 1 forwarded"), last
    assert "1 requesters" in last, last
    assert made[0].counts["replies"]["forwarded"] == 1


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--profile", "6g"], "known: lan"),
        (["--rtt", "-5"], "--rtt: must be in"),
        (["--jitter", "3"], "only with --rtt"),
        (["--site", "tcp://nohost", "--bind", "tcp://127.0.0.1:0"], "--site"),
        (["--rtt", "5", "--http-bind", "127.0.0.1:0"], "--http-bind: needs --http-upstream"),
    ],
)
def test_cli_errors_are_one_line(args, message, capsys):
    from mmt.cli import main

    assert main(["serve", "link", *args]) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1, err


def test_cli_lists_profiles(capsys):
    from mmt.cli import main

    assert main(["serve", "link", "--list-profiles"]) == 0
    out = capsys.readouterr().out
    for name in ("lan", "metro-150km", "5g", "lte", "intercontinental", "geo-satellite", "mars"):
        assert f"`{name}" in out
