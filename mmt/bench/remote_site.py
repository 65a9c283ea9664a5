"""``mmt bench remote-site``: the remote site over ZeroMQ on loopback.

1. **Robot tick** - the clock-free core (:class:`RemoteSite`, demo sphere with
   28k-triangle contact meshes) stepped tick by tick in free motion and while
   pressing (contacts, RLS, pose fits every 50 ms): CPU time per 1 ms tick
   (thread time: a shared machine's preemption is not counted; the wall-clock
   median is in the case column); the ratio is the *mean* CPU per tick over the
   1000 us budget of a 1 kHz loop, i.e. the share of a core the robot loop needs.
2. **Snapshot** - a site of 1 (baseline), 10 and 100 objects served from a thread;
   a plain REQ client requests the snapshot and decodes/validates it; median and
   p99 round trip over ``--repeats``.
3. **Streams** - a site in its own process (``mmt serve remote-site`` on a bench
   scene), this process joins with :class:`operator_client.remote_source.SiteLink`
   and, phase by phase (``--seconds`` each): listens only (robot states at 200 Hz +
   heartbeats), sends 1 kHz operator commands in free motion, then pushes a free
   puck across the table (contacts, estimation, and a ``model_correction`` for
   every millimetre the puck moves). Measured: robot-state rate published by the
   site and received here, CPU of the site process and of the link thread
   (``/proc``), and the site -> operator latency of each correction (``sent`` to
   decoded here; both clocks are this machine's). Baseline, *at the same time*
   (so it sees the same machine load): a bare pyzmq PUB process sending a message
   of the same size at a similar rate to a bare pyzmq SUB process; the ratio
   columns compare p50 and p99 with it. A bare SUB process on the site's own
   ``model`` topic receives the same corrections: the site's part of the latency
   (stamp to the bytes leaving the site), without this process's threads.
4. **Reception while tessellating** - robot states keep arriving while the
   operator tessellates a ~30k-triangle object: the age of the newest robot
   state (now - its ``sent``), sampled every millisecond by the main thread, and
   robot states lost (``seq`` gaps), with the tessellation in a thread of this
   process (baseline: what the operator did before) and in the mesh process
   (:class:`operator_client.remote_source.MeshProcess`, what it does now).

Targets (issue 11): correction latency p50/p99 (goal <= 1 ms), robot state >= 100 Hz.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

import numpy as np

from mmt.bench import BenchResult, Column

HELP = (
    "remote site: robot tick cost, snapshot time (10/100 objects), correction latency, rates, CPU"
)
CLK_TCK = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--seconds", type=float, default=5.0, help="per stream phase (default 5)")
    parser.add_argument("--repeats", type=int, default=30, help="snapshot requests per size")
    parser.add_argument("--objects", default="10,100", help="snapshot sizes (comma separated)")
    parser.add_argument(
        "--trial-seconds",
        type=float,
        default=5.0,
        help="virtual-time trial per mode for the site-step rows (default 5; 0: skip)",
    )
    parser.add_argument(
        "--only-trial", action="store_true", help="only the site-step-in-a-trial rows"
    )


def _progress(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def _cpu_seconds(stat_path: str) -> float:
    """utime + stime of a process or thread from its /proc stat file, seconds."""
    with open(stat_path) as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLK_TCK


def _pct(values: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(values), q)) if values else float("nan")


# -- 1. the robot tick -------------------------------------------------------------------------

TICK_SCENE = """
name: tick
workspace: {center: [0, 0, 0]}
objects:
  - name: ball
    shape: sphere
    scale: 0.5
    eps: 0.005
    material: {stiffness: 800, damping: 0.5, static_friction: 0.2, dynamic_friction: 0.15}
    perception: {position_error_mm: [3, -2, 2], stiffness_error_pct: 25}
"""


def robot_tick_rows() -> list[dict]:
    from protocol.scene import parse_scene
    from services.remote_site.site import RemoteSite

    site = RemoteSite.from_scene(parse_scene(TICK_SCENE), seed=0)
    radius = 0.0125
    site.step(0.01)
    rows = []
    phases = [
        ("free motion", [(np.array([0.0, 0.03, radius + 0.01]), 2.0)]),
        (
            "pressing (contact, RLS, fits)",
            [
                (d * (radius + s), t)
                for d in (np.array([0, 0, 1.0]), np.array([0.7071, 0, 0.7071]))
                for s, t in ((0.006, 0.3), (-0.004, 0.6), (0.006, 0.2))
            ],
        ),
    ]
    for name, script in phases:
        cpu, wall = [], []
        for target, seconds in script:
            site.command(target)
            for _ in range(int(seconds * 1000)):
                t0, c0 = time.perf_counter(), time.thread_time()
                site.step(0.001)
                cpu.append((time.thread_time() - c0) * 1e6)
                wall.append((time.perf_counter() - t0) * 1e6)
        mean = float(np.mean(cpu))
        rows.append(
            {
                "measure": "robot tick CPU (core)",
                "case": f"{name}; wall p50 {_pct(wall, 50):.0f} us",
                "value": _pct(cpu, 50),
                "unit": "us p50",
                "p99": _pct(cpu, 99),
                "max": float(np.max(cpu)),
                "baseline": 1000.0,
                "ratio": mean / 1000.0,
                "mean": mean,
            }
        )
    return rows


#: the per-tick budget of a virtual-time trial (20 s in <= 2 s: 100 us for the whole tick)
TRIAL_TICK_BUDGET_US = 100.0


def trial_tick_rows(seconds: float) -> list[dict]:
    """``RemoteSite.step`` as the virtual-time latency trial drives it (demo scene, 100 ms
    RTT, each mode): CPU (thread time) and wall time per 1 ms tick, and the trial's wall."""
    from mmt.experiments import trial as trial_mod

    site_cls = trial_mod.RemoteSite
    step = site_cls.step
    cpu: list[float] = []
    wall: list[float] = []

    def timed(self, dt):  # noqa: ANN001, ANN202 - the wrapped method's signature
        t0, c0 = time.perf_counter(), time.thread_time()
        out = step(self, dt)
        cpu.append((time.thread_time() - c0) * 1e6)
        wall.append((time.perf_counter() - t0) * 1e6)
        return out

    trial_mod.run_trial(trial_mod.TrialConfig(mode="mmt", rtt_ms=100, duration_s=1.0))  # warm
    rows = []
    for mode in trial_mod.MODES:
        cpu.clear()
        wall.clear()
        site_cls.step = timed
        try:
            res = trial_mod.run_trial(
                trial_mod.TrialConfig(mode=mode, rtt_ms=100, duration_s=seconds)
            )
        finally:
            site_cls.step = step
        p50 = _pct(cpu, 50)
        rows.append(
            {
                "measure": "site step in a trial (CPU)",
                "case": (
                    f"{mode}, {seconds:g} s at 100 ms RTT; wall p50 {_pct(wall, 50):.0f} us, "
                    f"mean {float(np.mean(cpu)):.0f} us; trial {res.wall_s:.2f} s"
                ),
                "value": p50,
                "unit": "us p50",
                "p99": _pct(cpu, 99),
                "max": float(np.max(cpu)),
                "baseline": TRIAL_TICK_BUDGET_US,
                "ratio": p50 / TRIAL_TICK_BUDGET_US,
            }
        )
    return rows


# -- 2. snapshots ------------------------------------------------------------------------------


def _grid_scene(n: int) -> str:
    side = int(np.ceil(np.sqrt(n)))
    objs = []
    for i in range(n):
        x, y = (i % side - side / 2) * 0.3, (i // side - side / 2) * 0.3
        objs.append(
            f"  - {{name: s{i}, shape: sphere, pose: {{position: [{x:.3f}, {y:.3f}, 0.1]}}, "
            "scale: 0.1, eps: 0.05, material: {stiffness: 500}}"
        )
    return "name: grid\nobjects:\n" + "\n".join(objs) + "\n"


def snapshot_rows(sizes: list[int], repeats: int) -> list[dict]:
    import msgpack
    import zmq

    from protocol.remote import MAX_SNAPSHOT_BYTES, decode_message
    from protocol.scene import parse_scene
    from services.remote_site.server import ServerConfig, SiteServer, serve_in_thread
    from services.remote_site.site import RemoteSite, SiteConfig, specs_from_scene

    rows = []
    base = None
    for n in [1, *sizes]:
        # more objects than a scene file may hold (64): build the specs from chunks
        specs = []
        for start in range(0, n, 64):
            chunk = parse_scene(_grid_scene(min(64, n - start)))
            for spec in specs_from_scene(chunk):
                specs.append(type(spec)(**{**spec.__dict__, "name": f"o{len(specs)}"}))
        site = RemoteSite(specs, config=SiteConfig(truth_eps_factor=1.0), name="bench")
        server = SiteServer(site, ServerConfig(bind="tcp://127.0.0.1:0", status_every_s=0))
        thread = serve_in_thread(server)
        ctx = zmq.Context.instance()
        times, size = [], 0
        try:
            i = 0
            while len(times) < repeats:
                i += 1
                s = ctx.socket(zmq.REQ)
                s.setsockopt(zmq.LINGER, 0)
                s.setsockopt(zmq.MAXMSGSIZE, MAX_SNAPSHOT_BYTES)
                s.connect(server.endpoints.snapshot)
                req = {"type": "snapshot_request", "version": 1, "sender": "bench", "seq": i}
                req["sent"] = time.time()
                t0 = time.perf_counter()
                s.send(msgpack.packb(req))
                if not s.poll(30000):
                    raise RuntimeError("no snapshot within 30 s")
                data = s.recv()
                snap = decode_message(data, MAX_SNAPSHOT_BYTES, ("snapshot",))
                dt = time.perf_counter() - t0
                s.close(0)
                if len(snap.objects) < n or i <= 2:
                    continue  # objects still being discovered; the first ones warm up
                size = len(data)
                times.append(dt * 1e3)
        finally:
            server.stop()
            thread.join(10)
        p50 = _pct(times, 50)
        base = base or p50
        rows.append(
            {
                "measure": "snapshot round trip",
                "case": f"{n} objects, {size / 1024:.0f} KiB",
                "value": p50,
                "unit": "ms p50",
                "p99": _pct(times, 99),
                "max": float(np.max(times)),
                "baseline": base,
                "ratio": p50 / base,
            }
        )
        _progress(f"snapshot {n} objects: p50 {p50:.2f} ms")
    return rows


# -- 3. streams ----------------------------------------------------------------------------------

STREAM_SCENE = """
name: bench
workspace: {center: [0, 0, 0]}
objects:
  - name: table
    surface: TABLE
    scale: 2.5
    eps: 0.01
    material: {stiffness: 600, damping: 0.5, static_friction: 0.4, dynamic_friction: 0.3}
  - name: puck
    shape: sphere
    pose: {position: [-1.0, 0, 0.25]}
    scale: 0.25
    eps: 0.01
    material: {stiffness: 800, damping: 0.5, static_friction: 0.1, dynamic_friction: 0.1}
    dynamics: {kind: free, mass_kg: 0.05, ground_friction: 0.2}
"""

BASELINE_PUBLISHER = """
import sys, time, zmq
ctx = zmq.Context(); pub = ctx.socket(zmq.PUB); pub.setsockopt(zmq.LINGER, 0)
port = pub.bind_to_random_port("tcp://127.0.0.1"); print(port, flush=True)
size, rate, seconds = int(sys.argv[1]), float(sys.argv[2]), float(sys.argv[3])
pad = b"x" * size
sys.stdin.readline()  # the subscriber is connected: go
end = time.time() + seconds
while time.time() < end:
    pub.send_multipart([b"model", repr(time.time()).encode().ljust(24) + pad])
    time.sleep(1.0 / rate)
"""

BASELINE_SUBSCRIBER = """
import json, sys, time, zmq
ctx = zmq.Context(); sub = ctx.socket(zmq.SUB); sub.setsockopt(zmq.LINGER, 0)
sub.setsockopt(zmq.SUBSCRIBE, b"model"); sub.connect(sys.argv[1])
lat = []
print("ready", flush=True)
end = time.time() + float(sys.argv[2]) + 3.0  # it starts before the publisher
while time.time() < end:
    if sub.poll(100):
        _, payload = sub.recv_multipart()
        lat.append(time.time() - float(payload[:24]))
print(json.dumps(lat[3:]), flush=True)
"""


SITE_SUBSCRIBER = """
import json, sys, time, msgpack, zmq
ctx = zmq.Context(); sub = ctx.socket(zmq.SUB); sub.setsockopt(zmq.LINGER, 0)
sub.setsockopt(zmq.SUBSCRIBE, b"model"); sub.connect(sys.argv[1])
lat = []
print("ready", flush=True)
end = time.time() + float(sys.argv[2])
while time.time() < end:
    if sub.poll(100):
        _, payload = sub.recv_multipart()
        msg = msgpack.unpackb(payload, strict_map_key=False)
        if msg.get("type") == "model_correction":
            lat.append(time.time() - msg["sent"])
print(json.dumps(lat), flush=True)
"""


class BaselinePair:
    """A bare pyzmq PUB process and SUB process (no project code), run alongside a
    measurement: the same message size and rate on the same loaded machine."""

    def __init__(self, size: int, rate: float, seconds: float) -> None:
        self.pub = subprocess.Popen(
            [sys.executable, "-c", BASELINE_PUBLISHER, str(size), str(rate), str(seconds)],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
        )
        port = int(self.pub.stdout.readline())
        self.sub = subprocess.Popen(
            [sys.executable, "-c", BASELINE_SUBSCRIBER, f"tcp://127.0.0.1:{port}", str(seconds)],
            stdout=subprocess.PIPE,
            text=True,
        )
        self.sub.stdout.readline()  # connected (a SUB joining late misses only the first)
        time.sleep(0.3)
        self.pub.stdin.write("go\n")
        self.pub.stdin.flush()

    def latencies(self) -> list[float]:
        """Seconds, once both are done."""
        try:
            out = self.sub.stdout.readline()
            return json.loads(out) if out.strip() else []
        finally:
            for proc in (self.pub, self.sub):
                proc.kill()
                proc.wait(10)


def stream_rows(seconds: float) -> list[dict]:
    from operator_client.model_source import ModelSourceError
    from operator_client.remote_source import RemoteModelSource, SiteLink
    from protocol.remote import SiteEndpoints

    root = Path(__file__).resolve().parents[2]
    tmp = Path(tempfile.mkdtemp(prefix="mmt-bench-site-"))
    scene = tmp / "bench.yaml"
    scene.write_text(STREAM_SCENE.replace("TABLE", str(root / "scenes" / "table.json")))
    base = _free_base_port()
    proc = subprocess.Popen(
        [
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
        ],
        cwd=root,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    rows: list[dict] = []
    link = SiteLink(SiteEndpoints.from_base(f"tcp://127.0.0.1:{base}"), log=lambda m: None)
    source = RemoteModelSource(link, capacity=0, log=lambda m: None)
    try:
        try:
            source.join(180)  # the link, the mesh worker and the mesh process
        except ModelSourceError as exc:
            tail = proc.stderr.read()[-500:]
            raise RuntimeError(f"the bench site did not answer: {tail}") from exc
        site_stat = f"/proc/{proc.pid}/stat"
        link_stat = f"/proc/self/task/{link._thread.native_id}/stat"
        _, objects = link.model()
        puck0 = np.array(objects["puck"].pose.position) * 0.025  # site frame, m
        r = 0.25 * 0.025

        def phase(name: str, command) -> dict:
            t0, c0, l0 = time.perf_counter(), _cpu_seconds(site_stat), _cpu_seconds(link_stat)
            robot0 = link.counters["robot_states"]
            dropped0 = link.counters["robot_dropped"]
            lat0 = len(link.latencies)
            sent = 0
            while (t := time.perf_counter() - t0) < seconds:
                target = command(t)
                if target is not None:
                    sent += source.send_command(target)
                time.sleep(0.001)
            wall = time.perf_counter() - t0
            return {
                "phase": name,
                "site_cpu": (_cpu_seconds(site_stat) - c0) / wall * 100,
                "link_cpu": (_cpu_seconds(link_stat) - l0) / wall * 100,
                "robot_hz": (link.counters["robot_states"] - robot0) / wall,
                "robot_dropped": link.counters["robot_dropped"] - dropped0,
                "commands_hz": sent / wall,
                "latencies": list(link.latencies)[lat0:],
            }

        _progress("streams: listening ...")
        idle = phase("listening (robot 200 Hz + heartbeat)", lambda t: None)
        _progress("streams: 1 kHz commands ...")
        free = phase("+ commands ~1 kHz, free motion", lambda t: [0.0, 0.03, 0.02 + 0.005 * t])
        # approach behind the puck, then push it along +x at 20 mm/s
        _progress("streams: pushing the puck ...")
        start = puck0 + [-(r + 0.003), 0.0, 0.0]
        for waypoint in (start + [0.0, 0.0, 0.03], start):  # over the puck, then behind it
            for _ in range(800):
                source.send_command(waypoint)
                time.sleep(0.001)
        size = len(_correction_bytes())
        baseline = BaselinePair(size, 20.0, seconds)  # about the corrections' rate
        # the same corrections, received by a bare pyzmq SUB process (no GIL shared with
        # other threads): splits the latency into the site's part and the receiver's
        bare = subprocess.Popen(
            [sys.executable, "-c", SITE_SUBSCRIBER, link.endpoints.updates, str(seconds + 0.5)],
            stdout=subprocess.PIPE,
            text=True,
        )
        bare.stdout.readline()
        time.sleep(0.3)  # its subscription reaches the site
        push = phase(
            "+ pushing a free puck (contact, corrections)",
            lambda t: start + [0.02 * t, 0.0, 0.0],
        )
        base_lat = [x * 1e3 for x in baseline.latencies()]
        out = bare.stdout.readline()
        bare.kill()
        bare.wait(10)
        bare_lat = [x * 1e3 for x in json.loads(out)] if out.strip() else []
        _progress("streams: receiving while tessellating (thread, then mesh process) ...")
        # the robot lifted off into free space first: the site's steps are cheap (no contact,
        # no fits), so it publishes robot states steadily and their age is the reception's
        lift = start + [0.02 * seconds, 0.0, 0.03]
        for _ in range(800):
            source.send_command(lift)
            time.sleep(0.001)
        tess = [_tessellating_phase(link, source, in_process) for in_process in (False, True)]
        metrics = _site_metrics(link)
        for p in (idle, free, push):
            rows.append(
                {
                    "measure": "CPU per stream",
                    "case": p["phase"],
                    "value": p["site_cpu"],
                    "unit": "% site",
                    "p99": None,
                    "max": None,
                    "baseline": idle["site_cpu"],
                    "ratio": p["site_cpu"] / idle["site_cpu"] if idle["site_cpu"] else None,
                    "link_cpu_pct": p["link_cpu"],
                    "commands_hz": p["commands_hz"],
                }
            )
        for p in (idle, free, push):
            rows.append(
                {
                    "measure": "robot_state rate received",
                    "case": p["phase"],
                    "value": p["robot_hz"],
                    "unit": "Hz",
                    "p99": None,
                    "max": None,
                    "baseline": 200.0,
                    "ratio": p["robot_hz"] / 200.0,
                    "robot_dropped": p["robot_dropped"],
                }
            )
        lat = [x * 1e3 for x in push["latencies"]]
        b50, b99 = _pct(base_lat, 50), _pct(base_lat, 99)

        def latency_row(measure: str, case: str, ms: list[float]) -> dict:
            return {
                "measure": measure,
                "case": case,
                "value": _pct(ms, 50),
                "unit": "ms p50",
                "p99": _pct(ms, 99),
                "max": float(np.max(ms)) if ms else None,
                "baseline": b50,
                "ratio": _pct(ms, 50) / b50 if base_lat else None,
                "p99_ratio": _pct(ms, 99) / b99 if base_lat else None,
            }

        rows.append(
            latency_row(
                "correction latency site->operator", f"{len(lat)} corrections while pushing", lat
            )
        )
        rows.append(
            latency_row(
                "  the same, to a bare SUB process",
                f"{len(bare_lat)} corrections (the site's part)",
                bare_lat,
            )
        )
        rows.append(
            {
                "measure": "bare pyzmq PUB->SUB (baseline)",
                "case": f"{len(base_lat)} msgs of {size} B at 20/s, meanwhile",
                "value": b50,
                "unit": "ms p50",
                "p99": b99,
                "max": float(np.max(base_lat)) if base_lat else None,
                "baseline": b50,
                "ratio": 1.0,
                "p99_ratio": 1.0,
            }
        )
        thread_age = tess[0]
        for t in tess:
            rows.append(
                {
                    "measure": "robot_state age while tessellating",
                    "case": f"{t['triangles']:,} triangles in {t['where']}, {t['seconds']:.1f} s",
                    "value": _pct(t["ages"], 50),
                    "unit": "ms p50",
                    "p99": _pct(t["ages"], 99),
                    "max": float(np.max(t["ages"])) if t["ages"] else None,
                    "baseline": _pct(thread_age["ages"], 50),
                    "ratio": _pct(t["ages"], 50) / _pct(thread_age["ages"], 50),
                    "p99_ratio": _pct(t["ages"], 99) / _pct(thread_age["ages"], 99),
                    "robot_dropped": t["robot_dropped"],
                    "robot_late": t["robot_late"],
                    "robot_received": t["robot_received"],
                }
            )
        if metrics:
            rows.append(
                {
                    "measure": "site step (real time)",
                    "case": "all phases, per wake-up",
                    "value": metrics.get("step_us_p50"),
                    "unit": "us p50",
                    "p99": metrics.get("step_us_p99"),
                    "max": None,
                    "baseline": 1000.0,
                    "ratio": (metrics.get("step_us_p50") or 0) / 1000.0,
                }
            )
            rows.append(
                {
                    "measure": "robot_state rate published",
                    "case": f"whole run, {metrics.get('overruns', 0):.0f} overruns",
                    "value": metrics["robot_messages"] / max(metrics["time_s"], 1e-9),
                    "unit": "Hz",
                    "p99": None,
                    "max": None,
                    "baseline": 200.0,
                    "ratio": metrics["robot_messages"] / max(metrics["time_s"], 1e-9) / 200.0,
                }
            )
    finally:
        source.close()
        proc.kill()
        proc.wait(30)
    return rows


def _tessellating_phase(link, source, in_process: bool) -> dict:
    """Sample the newest robot state's age every 1 ms while a ~30k-triangle object is
    tessellated in a thread of this process or in the mesh process."""
    import threading

    from operator_client.remote_source import scene_object
    from operator_client.world import geometry_from_mesh

    _, objects = link.model()
    big = objects["puck"].model_copy(update={"id": "big", "eps": 0.0004})
    obj = scene_object(big)
    scene = source.scene
    done: dict = {}

    def work() -> None:
        if in_process:
            _, geometry = source._mesher.geometry(scene, obj, big.scale)
        else:
            geometry = geometry_from_mesh(source.inner.mesh(scene, obj), big.scale, scene.workspace)
        done["triangles"] = geometry.triangles

    if in_process:
        source._mesher.wait_ready()
    c = link.counters
    dropped0, late0, received0 = c["robot_dropped"], c["robot_superseded"], c["robot_states"]
    worker = threading.Thread(target=work, name="bench-tessellate")
    t0 = time.perf_counter()
    worker.start()
    ages = []
    while worker.is_alive():
        robot = link.robot
        if robot is not None:
            ages.append((time.time() - robot.sent) * 1e3)
        time.sleep(0.001)
    worker.join()
    return {
        "where": "the mesh process" if in_process else "a thread (before)",
        "seconds": time.perf_counter() - t0,
        "triangles": done.get("triangles", 0),
        "ages": ages,
        "robot_dropped": c["robot_dropped"] - dropped0,
        "robot_late": c["robot_superseded"] - late0,
        "robot_received": c["robot_states"] - received0,
    }


def _correction_bytes() -> bytes:
    """A typical model_correction (pose, scale, material) as sent."""
    from protocol.remote import ModelCorrection, encode_message
    from protocol.scene import MaterialModel, PoseModel

    msg = ModelCorrection(
        sender="bench/00000000",
        seq=123,
        sent=time.time(),
        id="puck",
        revision=7,
        pose=PoseModel(position=(-0.93, 0.0012, 0.25), orientation=(0.99, 0.01, 0.02, 0.03)),
        scale=0.2501,
        material=MaterialModel(stiffness=812.5, damping=0.5),
        contacts=240,
        residual_mm=0.01,
        reason="tracking",
    )
    return encode_message(msg)


def _site_metrics(link) -> dict:
    import msgpack
    import zmq

    s = zmq.Context.instance().socket(zmq.REQ)
    s.setsockopt(zmq.LINGER, 0)
    s.connect(link.endpoints.snapshot)
    s.send(
        msgpack.packb(
            {"type": "metrics_request", "version": 1, "sender": "bench", "seq": 1, "sent": 0.0}
        )
    )
    try:
        if not s.poll(10000):
            return {}
        return msgpack.unpackb(s.recv())["counters"]
    finally:
        s.close(0)


def _free_base_port() -> int:
    import zmq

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


def run(args: argparse.Namespace) -> BenchResult:
    sizes = [int(x) for x in str(args.objects).split(",") if x.strip()]
    rows: list[dict] = []
    if args.trial_seconds > 0:
        _progress(f"site step in {args.trial_seconds:g} s virtual-time trials ...")
        rows += trial_tick_rows(max(1.0, args.trial_seconds))
    if not args.only_trial:
        _progress("robot tick (core) ...")
        rows += robot_tick_rows()
        rows += snapshot_rows(sizes, max(3, args.repeats))
        rows += stream_rows(max(1.0, args.seconds))
    columns = [
        Column("measure", "measure"),
        Column("case", "case"),
        Column("value", "value", "{:.3g}"),
        Column("unit", "unit"),
        Column("p99", "p99", "{:.3g}"),
        Column("max", "max", "{:.3g}"),
        Column("baseline", "baseline", "{:.3g}"),
        Column("ratio", "ratio", "{:.2f}"),
        Column("p99_ratio", "p99 ratio", "{:.2f}"),
        Column("robot_dropped", "robot lost", "{:.0f}"),
        Column("robot_late", "robot late", "{:.0f}"),
        Column("link_cpu_pct", "link CPU %", "{:.1f}"),
        Column("commands_hz", "cmds/s", "{:.0f}"),
    ]
    notes = textwrap.dedent(
        """\
        Ratios: site step in a trial (p50 CPU) against the 100 us a whole tick may take
        for a 20 s virtual-time trial to run in 2 s (issue 12);
        robot tick (mean CPU) and site step against the 1000 us of a 1 kHz tick;
        snapshots against the 1-object snapshot; CPU against the listening phase; robot
        rate against the configured 200 Hz; correction latency against a bare pyzmq
        PUB->SUB of the same size and rate between two processes, run at the same time;
        robot_state age while tessellating against tessellating in a thread (before);
        robot lost = seq gaps, robot late = read together with a newer one (>= 5 ms late).
        Goals (issue 11): correction latency <= 1 ms, robot_state >= 100 Hz sustained.
        The machine is shared: quote medians, rerun for p99."""
    ).splitlines()
    return BenchResult("mmt bench remote-site", columns, rows, notes)


__all__ = ["HELP", "add_arguments", "run"]
