"""One latency trial in real time: the real site server, the real link relay, real sockets.

:func:`run_realtime_trial` runs the same :class:`TrialConfig` as
:func:`mmt.experiments.trial.run_trial`, with the same robot, estimator,
renderers and link model, but as three processes on wall-clock time:

* **site** (a child process): the trial's :class:`RemoteSite` (``make_site``: the
  same scene, seeds and sensor noise) served by the real ZeroMQ server
  (:class:`services.remote_site.server.SiteServer`, robot state at 1 kHz in
  direct/tdpa). The site's side of the command port is the virtual trial's
  :class:`SitePort`, applied before every site tick (tdpa: its passivity
  controller), through :class:`_PortedSite`, which the server steps and
  commands as it would the bare site;
* **link** (a child process): the real relay (:class:`services.link.relay.LinkRelay`)
  with the trial's link profile (``TrialConfig.link()``), between the two;
* **operator** (this process): the virtual trial's :class:`OperatorSide` - the one
  implementation of the operator's tick - paced at ``1 / dt`` of the monotonic
  clock: before tick ``i`` it sleeps until ``join + i dt``, takes every message the
  relay delivered meanwhile from its SUB socket, runs the tick and pushes the
  command. A late tick (the machine was busy) runs at once, so the hand keeps the
  script's time and the loop catches up instead of stretching the trial.

The operator joins, as in virtual time, at the site's first message; the site
starts only after both subscriptions are up (``SETTLE_S``), so no model update
is lost to ZeroMQ's slow-joiner window. Metrics are the virtual trial's
(:func:`trial_metrics`) from the operator's series; what only the site knows in
virtual time (robot position, penetration) is NaN here. The extra ``rt_*``
metrics say how well the wall clock kept time: the pacing's lateness (p50/p99/max
of tick start minus its deadline, ms), the share of ticks more than one tick
late, the loop's real round trip (``rt_echo_ms_p50``: a command sent -> the robot
state that echoes it back, direct/tdpa), the site server's overruns and step p99,
and the relay's own release error (``late`` p50/p99).

Differences that remain by construction: ZeroMQ and the relay add their own
latency (tens to hundreds of microseconds idle, milliseconds on a loaded
machine) to the emulated delay; the site steps as many ticks as are due at
once (so several commands may arrive within one of its steps); and the relay
draws its jitter/loss from its own seeded generators (``seed``, ``seed + 1``) in
arrival order, not the virtual link's, so only constant-delay links are the
*same* link in both.
"""

from __future__ import annotations

import gc
import math
import multiprocessing as mp
import time
from dataclasses import replace
from typing import Any

import numpy as np
import zmq

from mmt.experiments.trial import (
    LIMIT_DOWN,
    OperatorSide,
    SitePort,
    TrialConfig,
    TrialResult,
    make_site,
    run_trial,
    trial_metrics,
    trial_setup,
)
from protocol.errors import UsageError
from protocol.remote import TOPIC_MODEL, TOPIC_ROBOT, SiteEndpoints, decode_message
from services.remote_site.site import RemoteSite

#: seconds between connecting every socket and starting the site (subscriptions travel)
SETTLE_S = 1.0
#: every this many ticks the operator decodes a robot state fully for its command echo
ECHO_EVERY = 50
#: seconds a child process may take to build its site / bind its sockets
START_TIMEOUT_S = 120.0


class _PortedSite:
    """A :class:`RemoteSite` whose commands go through a :class:`SitePort` once per tick.

    The server calls ``command`` with each newest command and ``step(dt)`` with
    however much wall time is due; this steps the site one tick at a time, applying
    the port before each (as the virtual loop does). Everything else is the site's.
    """

    def __init__(self, site: RemoteSite, port: SitePort) -> None:
        object.__setattr__(self, "_site", site)
        object.__setattr__(self, "_port", port)
        object.__setattr__(self, "_pending", 0.0)

    def command(self, position: Any, velocity: Any = None) -> None:
        self._port.receive(position)

    def step(self, dt: float) -> list:
        site = self._site
        tick = site.config.tick_s
        pending = self._pending + dt
        n = int(math.floor(pending / tick + 1e-9))
        object.__setattr__(self, "_pending", max(0.0, pending - n * tick))
        out: list = []
        for _ in range(n):
            self._port.apply(site, tick)
            out += site.step(tick)
        return out

    def __getattr__(self, name: str) -> Any:
        return getattr(self._site, name)

    def __setattr__(self, name: str, value: Any) -> None:  # on_update, set by the server
        setattr(self._site, name, value)


def _site_main(cfg: TrialConfig, pipe: Any) -> None:
    """Child: build the trial's site, bind, report the endpoint, serve from 'go' to 'stop'."""
    from services.remote_site.server import ServerConfig, SiteServer, serve_in_thread

    setup = trial_setup(cfg)
    site = _PortedSite(make_site(cfg, setup), SitePort(cfg, setup.kp))
    rate = 1000.0 if cfg.mode != "mmt" else 1.0  # mmt sends no robot state in virtual time
    server = SiteServer(
        site,  # type: ignore[arg-type]
        ServerConfig(bind="tcp://127.0.0.1:0", robot_rate_hz=rate, status_every_s=0),
        log=lambda _msg: None,
    )
    pipe.send(server.bind().snapshot)
    if pipe.recv() != "go":
        server.close()
        return
    thread = serve_in_thread(server)
    pipe.recv()  # stop
    server.stop()
    thread.join(10.0)
    m = server.metrics()
    m["site_pc_dissipated_j"] = site._port.pc.dissipated if site._port.pc is not None else 0.0
    pipe.send(m)


def _relay_main(cfg: TrialConfig, site_base: str, pipe: Any) -> None:
    """Child: the link relay with the trial's profile, from bind to 'stop'."""
    from services.link.relay import LinkRelay, RelayConfig, serve_in_thread

    seed = int(trial_setup(cfg).rng_seeds[1])
    relay = LinkRelay(
        cfg.link(),
        RelayConfig(site=site_base, bind="tcp://127.0.0.1:0", seed=seed, status_every_s=0),
        log=lambda _msg: None,
    )
    pipe.send(relay.bind().snapshot)
    thread = serve_in_thread(relay)
    pipe.recv()  # stop
    relay.stop()
    thread.join(10.0)
    pipe.send(relay.metrics())


def _child(ctx: Any, target: Any, *args: Any) -> tuple[Any, Any]:
    parent, child = ctx.Pipe()
    proc = ctx.Process(target=target, args=(*args, child), daemon=True)
    proc.start()
    return proc, parent


def _recv(pipe: Any, proc: Any, what: str, timeout: float = START_TIMEOUT_S) -> Any:
    if not pipe.poll(timeout):
        raise UsageError(f"realtime: the {what} process did not answer within {timeout:g} s")
    try:
        return pipe.recv()
    except EOFError:
        raise UsageError(f"realtime: the {what} process died (exit {proc.exitcode})") from None


def warm_up(cfg: TrialConfig) -> None:
    """Compile and cache in this process what the operator's first ticks would otherwise
    pay for in wall time (numba kernels, the meshes of the published objects): a short
    virtual trial of the same mode and scene."""
    run_trial(replace(cfg, rtt_ms=0.0, duration_s=min(cfg.duration_s, 8.0), record=False))


def run_realtime_trial(config: TrialConfig) -> TrialResult:
    """Run ``config`` in real time (see the module docstring). Takes the trial's duration
    of wall time plus start-up (the children build the site and import the stack)."""
    cfg = config
    dt = cfg.dt
    n_ticks = int(round(cfg.duration_s / dt))
    setup = trial_setup(cfg)
    link = cfg.link()
    ctx = mp.get_context("spawn")
    site_proc, site_pipe = _child(ctx, _site_main, cfg)
    procs = [site_proc]
    zctx = zmq.Context()
    try:
        site_base = _recv(site_pipe, site_proc, "site")
        relay_proc, relay_pipe = _child(ctx, _relay_main, cfg, site_base)
        procs.append(relay_proc)
        relay = SiteEndpoints.from_base(_recv(relay_pipe, relay_proc, "relay"), "relay")
        op = OperatorSide(cfg, setup, n_ticks)
        sub = zctx.socket(zmq.SUB)
        sub.setsockopt(zmq.LINGER, 0)
        sub.setsockopt(zmq.MAXMSGSIZE, LIMIT_DOWN + 4096)
        sub.setsockopt(zmq.RCVHWM, 100_000)
        sub.setsockopt(zmq.SUBSCRIBE, TOPIC_MODEL if cfg.mode == "mmt" else TOPIC_ROBOT)
        sub.connect(relay.updates)
        push = zctx.socket(zmq.PUSH)
        push.setsockopt(zmq.LINGER, 0)
        push.setsockopt(zmq.SNDHWM, 100_000)
        push.connect(relay.commands)
        time.sleep(SETTLE_S)
        gc.collect()
        gc.freeze()  # the operator's objects live for the trial: no full collection mid-loop
        site_pipe.send("go")
        clock = time.monotonic
        t_go = clock()
        if not sub.poll(int((link.rtt_ms / 1000 + 60.0) * 1000)):
            raise UsageError("realtime: the operator heard nothing from the site within 60 s + RTT")
        t_join = clock()
        late = np.zeros(n_ticks)
        sent_ticks: dict[tuple[float, float, float], int] = {}
        echoes: list[int] = []
        for i in range(n_ticks):
            deadline = t_join + i * dt
            now = clock()
            if now < deadline:
                time.sleep(deadline - now)
                now = clock()
            late[i] = now - deadline
            arrivals: list[bytes] = []
            while True:
                try:
                    arrivals.append(sub.recv_multipart(zmq.NOBLOCK)[1])
                except zmq.Again:
                    break
            op.receive(arrivals)
            if arrivals and i % ECHO_EVERY == 0 and cfg.mode != "mmt":
                # the command echo: which tick's command the newest robot state follows
                echo = decode_message(arrivals[-1], LIMIT_DOWN, ("robot_state",)).commanded
                sent_at = sent_ticks.get(echo) if echo is not None else None
                if sent_at is not None:
                    echoes.append(i - sent_at)
            op.S["down"][i] = len(arrivals)
            data = op.tick(i, now - t_go)
            if data is not None:
                push.send(data, zmq.NOBLOCK)
                if cfg.mode != "mmt":
                    S = op.S
                    sent_ticks[(S["op_x"][i], S["op_y"][i], S["op_z"][i])] = i
        wall = clock() - t_join
        site_pipe.send("stop")
        relay_pipe.send("stop")
        site_m = _recv(site_pipe, site_proc, "site", 30.0)
        relay_m = _recv(relay_pipe, relay_proc, "relay", 30.0)
    finally:
        gc.unfreeze()
        zctx.destroy(linger=0)
        for proc in procs:
            proc.join(5.0)
            if proc.is_alive():
                proc.terminate()
                proc.join(5.0)
    S = op.S
    for k in ("rob_x", "rob_y", "rob_z", "pen_mm"):
        S[k][:] = math.nan
    metrics = trial_metrics({**S, "pen_mm": np.zeros(n_ticks)}, cfg, math.nan)
    metrics["max_penetration_mm"] = math.nan
    metrics["join_s"] = t_join - t_go
    metrics["site_pc_dissipated_j"] = site_m["site_pc_dissipated_j"]
    metrics["op_pc_dissipated_j"] = op.op_pc.dissipated if op.op_pc is not None else 0.0
    metrics["lost_up"] = relay_m.get("commands_lost", math.nan)
    metrics["lost_down"] = relay_m.get("updates_lost", math.nan)
    ms = late * 1e3
    metrics.update(
        {
            "rt_wall_s": wall,
            "rt_late_p50_ms": float(np.percentile(ms, 50)),
            "rt_late_p99_ms": float(np.percentile(ms, 99)),
            "rt_late_max_ms": float(ms.max()),
            "rt_late_ticks_frac": float(np.mean(late > dt)),
            # the loop's real round trip (ms; direct/tdpa): command sent -> its echo in the
            # robot state the operator received (virtual time: RTT + 1 tick)
            "rt_echo_ms_p50": float(np.median(echoes)) * dt * 1e3 if echoes else math.nan,
            "rt_site_overruns": site_m.get("overruns", math.nan),
            "rt_site_step_p99_us": site_m.get("step_us_p99", math.nan),
            "rt_relay_late_p50_ms": relay_m.get("late_ms_p50", math.nan),
            "rt_relay_late_p99_ms": relay_m.get("late_ms_p99", math.nan),
        }
    )
    return TrialResult(cfg, metrics, S if cfg.record else {}, wall)


__all__ = ["run_realtime_trial", "warm_up"]
