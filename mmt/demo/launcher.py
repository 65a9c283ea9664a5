"""``mmt demo``: the whole model-mediated pipeline on one machine, each part its own process.

remote site (``--publish-truth``) -> link emulator (``--profile``) -> operator
client (1 kHz haptic loop, sim hand, ``--record --telemetry --site-truth``),
meshes from the tessellation service, optionally the web viewer. All on
127.0.0.1 with ports the children pick themselves (port 0) and print; a child
counts as ready when it answers: the site and the link with a snapshot, the
tessellation service on ``/healthz``, the operator when its haptic loop runs,
the viewer when it prints its URL.

Exit status: 0 after a run that ended by ``--duration``; 1 when a child crashed
or did not start (named, with its last stderr lines); 130 after Ctrl-C, 143
after SIGTERM. Every child is stopped in every case
(:class:`~mmt.demo.supervisor.Supervisor`).
"""

from __future__ import annotations

import argparse
import re
import signal
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from mmt.demo.settings import DemoSettings, load
from mmt.demo.status import DemoStatus
from mmt.demo.supervisor import Child, ChildFailed, Supervisor
from protocol.errors import UsageError

#: Seconds each stage may take to become ready (first runs compile numba kernels).
START_TIMEOUT_S = 600.0
#: Seconds a started service may take to answer its first request: its first steps
#: compile kernels (on a loaded 2-core machine with cold caches that took over 10 s)
HEALTH_TIMEOUT_S = 60.0
#: Seconds between "waiting for ..." lines while a stage starts (a fresh install's first
#: run compiles the numba kernels: minutes of silence otherwise)
WAIT_NOTE_S = 15.0


def wait_ready(
    sup: Supervisor,
    child: Child,
    pattern: str,
    timeout: float = START_TIMEOUT_S,
    note_every: float = WAIT_NOTE_S,
    say: Callable[[str], None] | None = None,
) -> re.Match:
    """The first match of ``pattern`` in ``child``'s output (a ``re.Match``).

    Raises :class:`ChildFailed` if any of ``sup``'s children dies first or ``timeout``
    passes. Every ``note_every`` seconds without the match it says (``say``, default
    :func:`_say`) how long it has waited and the child's last line, so that a first
    run's kernel compiles are not minutes of silence.
    """
    say = say or _say
    start = time.monotonic()
    deadline = start + timeout
    next_note = start + note_every
    while True:
        crashed = sup.crashed()
        if crashed is not None:
            raise ChildFailed(crashed, f"exited with status {crashed.returncode}")
        try:
            return child.wait_for(pattern, min(1.0, max(deadline - time.monotonic(), 0.01)))
        except ChildFailed:
            if child.returncode is not None:
                raise
            if time.monotonic() >= deadline:  # (wait_for's own message names its last slice)
                raise ChildFailed(child, f"not ready after {timeout:g} s") from None
        # not yet: look at the others again
        now = time.monotonic()
        if now >= next_note:
            last = child.tail(1)
            said = f"; its last line: {last[0].strip()[:120]}" if last else ""
            say(
                f"waiting for {child.name}: {now - start:.0f} s (a first run compiles numba "
                f"kernels; later runs load them from the cache){said}"
            )
            next_note = now + note_every


class Interrupted(BaseException):
    """SIGINT or SIGTERM arrived; ``signum`` says which."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


def _on_signal(signum: int, frame: Any) -> None:  # noqa: ARG001 - signal handler signature
    raise Interrupted(signum)


def _say(msg: str) -> None:
    print(f"mmt demo: {msg}", flush=True)


def snapshot_ok(endpoint: str, timeout_s: float = 10.0) -> int:
    """Ask ``endpoint`` (a site's or link's port P) for a snapshot; its object count.

    :class:`TimeoutError` if none arrives within ``timeout_s``.
    """
    import zmq

    from protocol.remote import MAX_SNAPSHOT_BYTES, SnapshotRequest, decode_message, encode_message

    ctx = zmq.Context()
    sock = ctx.socket(zmq.REQ)
    sock.setsockopt(zmq.LINGER, 0)
    sock.setsockopt(zmq.RCVTIMEO, int(timeout_s * 1000))
    try:
        sock.connect(endpoint)
        sock.send(encode_message(SnapshotRequest(sender="mmt-demo", seq=1, sent=time.time())))
        try:
            data = sock.recv()
        except zmq.Again:
            raise TimeoutError(f"no snapshot from {endpoint} within {timeout_s:g} s") from None
        return len(decode_message(data, MAX_SNAPSHOT_BYTES, ("snapshot",)).objects)
    finally:
        sock.close(0)
        ctx.term()


def healthz_ok(url: str, timeout_s: float) -> None:
    """Poll ``url/healthz`` until it answers 200; :class:`TimeoutError` after ``timeout_s``."""
    import httpx

    deadline = time.monotonic() + timeout_s
    last = ""
    while time.monotonic() < deadline:
        try:
            if httpx.get(f"{url}/healthz", timeout=2.0).status_code == 200:
                return
        except httpx.HTTPError as exc:
            last = str(exc)
        time.sleep(0.2)
    raise TimeoutError(f"{url}/healthz did not answer 200 within {timeout_s:g} s {last}")


class Demo:
    """One run: the children, the status, the output folder."""

    def __init__(self, args: argparse.Namespace, settings: DemoSettings) -> None:
        self.args = args
        self.settings = settings
        self.duration = args.duration if args.duration is not None else settings.duration
        if not 0 < self.duration <= 86400:
            raise UsageError(f"--duration: must be in (0, 86400] seconds, got {self.duration:g}")
        self.profile = args.profile or settings.profile
        if self.profile != "none":
            from protocol.codec import ProtocolError
            from services.link.profiles import load_profile

            try:
                load_profile(self.profile)  # a typo is one line now, not a crashed child later
            except ProtocolError as exc:
                raise UsageError(f"--{exc}") from None
        self.device = args.device or settings.device
        self.target = args.target or settings.target
        self.scene = args.scene or settings.scene
        if not Path(self.scene).is_file():
            raise UsageError(f"--scene: file not found: {self.scene}")
        stamp = time.strftime("demo-%Y%m%d-%H%M%S")
        self.out = Path(args.out) if args.out else Path("runs") / stamp
        try:
            self.out.mkdir(parents=True, exist_ok=True)
            probe = self.out / ".write-test"
            probe.write_text("")
            probe.unlink()
        except OSError as exc:
            raise UsageError(f"--out: cannot write to {self.out}: {exc.strerror or exc}") from None
        self.recording = self.out / "session.mmtrec"
        self.status = DemoStatus()
        self.sup = Supervisor(log_dir=self.out / "logs", on_line=self.status.on_line)
        self.subscriber = None
        self.tty = sys.stdout.isatty()

    # -- starting -----------------------------------------------------------------------------
    def _start(self, name: str, argv: list[str]) -> Child:
        child = self.sup.start(name, argv)
        with self.status.lock:
            self.status.services[name] = "starting"
        _say(f"started {name} (pid {child.pid}): mmt {' '.join(argv)}")
        return child

    def _up(self, name: str, what: str) -> None:
        with self.status.lock:
            self.status.services[name] = f"up {what}"
        _say(f"{name} up: {what}")

    def _wait(self, child: Child, pattern: str, timeout: float = START_TIMEOUT_S) -> re.Match:
        """The first match of ``pattern`` in ``child``'s output; fails if any child dies."""
        return wait_ready(self.sup, child, pattern, timeout)

    def start_all(self) -> None:
        a = self.args
        site = self._start(
            "remote-site",
            ["serve", "remote-site", "--scene", self.scene, "--bind", "tcp://127.0.0.1:0",
             "--publish-truth", "--seed", str(a.seed)],
        )  # fmt: skip
        tess = self._start(
            "tessellation",
            ["serve", "tessellation", "--port", "0", "--workers", "1", "--log-level", "warning"],
        )
        site_ep = self._wait(site, r"ROUTER (tcp://[\d.]+:\d+)")[1]
        objects = snapshot_ok(site_ep, HEALTH_TIMEOUT_S)
        self._up("remote-site", f"{site_ep} ({objects} objects published at start)")
        host, port = site_ep.rsplit(":", 1)
        truth_ep = f"{host}:{int(port) + 1}"
        tess_url = self._wait(tess, r"(http://127\.0\.0\.1:\d+)")[1]
        healthz_ok(tess_url, HEALTH_TIMEOUT_S)
        self._up("tessellation", tess_url)
        remote = site_ep
        if self.profile != "none":
            link = self._start(
                "link",
                ["serve", "link", "--site", site_ep, "--bind", "tcp://127.0.0.1:0",
                 "--profile", self.profile, "--seed", str(a.seed)],
            )  # fmt: skip
            remote = self._wait(link, r"--remote (tcp://[\d.]+:\d+)")[1]
            t0 = time.perf_counter()
            snapshot_ok(remote, HEALTH_TIMEOUT_S)
            self._up(
                "link",
                f"{remote}, profile {self.profile} (snapshot through it in "
                f"{1e3 * (time.perf_counter() - t0):.0f} ms)",
            )
        argv = [
            "operator", "--remote", remote, "--tessellator", tess_url, "--device", self.device,
            "--duration", f"{self.duration:g}", "--record", str(self.recording),
            "--telemetry", "--site-truth", truth_ep, "--out", str(self.out / "operator"),
            "--join-timeout", "120",
        ]  # fmt: skip
        if self.device in ("sim", "falcon-emulated"):
            argv += ["--target", self.target, "--script", a.script or self.settings.script]
            argv += ["--seed", str(a.seed)]
        if a.firmware:
            argv += ["--firmware", a.firmware]
        if a.no_realtime:
            argv.append("--no-realtime")
        op = self._start("operator", argv)
        telemetry = self._wait(op, r"telemetry: (tcp://[\d.]+:\d+)")[1]
        from operator_client.telemetry import TelemetrySubscriber

        self.subscriber = TelemetrySubscriber(telemetry)
        if not a.no_viewer:
            viewer = self._start("viewer", ["viewer", "--telemetry", telemetry])
            url = self._wait(viewer, r"viewer: (http\S+)")[1]
            self.status.viewer_url = url
            self._up("viewer", url)
            _say(f"web viewer: {url}")
        rate = self._wait(op, r"haptic loop running at ([\d.]+ Hz)")[1]
        self._up("operator", f"haptic loop {rate}, telemetry {telemetry}")

    # -- running ------------------------------------------------------------------------------
    def watch(self) -> None:
        """Until the operator ends its session; :class:`ChildFailed` if any child dies."""
        op = next(c for c in self.sup.children if c.name == "operator")
        live = None
        if self.tty:
            from rich.live import Live

            live = Live(self.status.renderable(), refresh_per_second=4, transient=False)
            live.start()
        next_line = time.monotonic() + self.args.status_every
        try:
            while True:
                crashed = self.sup.crashed()
                if crashed is op and op.returncode == 0:
                    return
                if crashed is not None:
                    raise ChildFailed(crashed, f"exited with status {crashed.returncode}")
                if self.subscriber is not None:
                    self.status.on_telemetry(self.subscriber.live)
                if live is not None:
                    live.update(self.status.renderable())
                elif time.monotonic() >= next_line:
                    next_line += self.args.status_every
                    print(self.status.line(), flush=True)
                time.sleep(0.25)
        finally:
            if live is not None:
                live.stop()

    def stop_all(self) -> list[str]:
        """Stop every child, the last started first; one report line per child.

        In that order each one's peers are still there while it shuts down (an
        operator whose site vanished first waits for it at exit).
        """
        if self.subscriber is not None:
            self.subscriber.close()
            self.subscriber = None
        for child in reversed(self.sup.children):
            self.sup.stop([child])
        lines = []
        for c in self.sup.children:
            how = ", ".join(c.signals) if c.signals else "ended by itself"
            lines.append(f"{c.name}: exit status {c.returncode} ({how})")
        return lines

    # -- after --------------------------------------------------------------------------------
    def finish(self) -> dict[str, Any] | None:
        """Summary and plots from the recording (None if there is none)."""
        if not self.recording.is_file():
            _say(f"no recording at {self.recording}: no summary")
            return None
        from mmt.demo.summary import summarize, summary_lines, write_summary
        from operator_client.session_log import session_log
        from operator_client.session_plots import plot_session
        from protocol.recording import RecordingError

        try:
            log = session_log(self.recording, salvage=True)
        except RecordingError as exc:
            _say(f"the recording is unreadable: {exc}")
            return None
        summary = summarize(log, self.target)
        plots = plot_session(log, self.out / "plots", title="mmt demo")
        summary["plots"] = {k: str(v) for k, v in plots["files"].items()}
        write_summary(summary, self.out / "summary.json")
        print("\nsummary", flush=True)
        for line in summary_lines(summary):
            print(f"  {line}")
        print(f"  session record: {self.recording}")
        print(f"  plots: {self.out / 'plots'} ({', '.join(sorted(plots['files']))})")
        print(f"  summary: {self.out / 'summary.json'}; process logs: {self.out / 'logs'}")
        return summary


def run_demo(args: argparse.Namespace) -> int:
    settings = load(DemoSettings)
    demo = Demo(args, settings)
    previous = {s: signal.signal(s, _on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    code = 0
    t0 = time.monotonic()
    _say(f"output folder {demo.out}")
    try:
        try:
            demo.start_all()
            _say(f"all {len(demo.sup.children)} processes up in {time.monotonic() - t0:.1f} s")
            demo.watch()
            _say(f"the session ended after {demo.duration:g} s; stopping the services")
        except ChildFailed as exc:
            print(f"mmt demo: error: {exc}", file=sys.stderr, flush=True)
            print("mmt demo: stopping the other processes", file=sys.stderr, flush=True)
            code = 1
        except (TimeoutError, OSError) as exc:
            print(f"mmt demo: error: {exc}", file=sys.stderr, flush=True)
            code = 1
        except Interrupted as exc:
            _say(f"{exc}: stopping every process")
            code = 128 + exc.signum
        # a second Ctrl-C while stopping is ignored: the children still get their grace
        for s in previous:
            signal.signal(s, signal.SIG_IGN)
        for line in demo.stop_all():
            _say(line)
        if code != 1:
            demo.finish()
        else:
            _say(f"process logs: {demo.out / 'logs'}")
    finally:
        demo.sup.stop()  # no-op unless something above raised
        for s, handler in previous.items():
            signal.signal(s, handler)
    return code


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "demo",
        help="the whole MMT pipeline on this machine: site, link, tessellation, operator, viewer",
        description="Start the remote site (demo scene, perception errors, truth published), "
        "the link emulator, the tessellation service, the operator client with its 1 kHz "
        "haptic loop (scripted sim hand by default) and the web viewer, each in its own "
        "process on 127.0.0.1; show live status; stop everything on Ctrl-C; then print a "
        "summary and write the session record and plots to --out. Defaults come from "
        "MMT_DEMO_* environment variables where set.",
    )
    p.add_argument("--duration", type=float, metavar="S", help="session length (30 s)")
    p.add_argument(
        "--profile",
        metavar="NAME",
        help="link profile (mmt serve link --list-profiles; default intercontinental, about "
        "180 ms round trip); 'none' connects the operator straight to the site",
    )
    p.add_argument(
        "--device",
        choices=("sim", "falcon", "falcon-emulated", "hid"),
        help="sim: scripted virtual hand (default); a real or emulated Falcon; a SpaceMouse",
    )
    p.add_argument("--firmware", metavar="FILE", help="with a Falcon: its firmware file")
    p.add_argument("--target", metavar="OBJECT", help="what the sim hand touches (sphere)")
    p.add_argument(
        "--script", choices=("stroke", "strokes", "press", "tap"), help="sim hand (strokes)"
    )
    p.add_argument("--scene", metavar="FILE", help="scene file (scenes/demo.yaml)")
    p.add_argument("--seed", type=int, default=0, help="perception errors, link, hand (0)")
    p.add_argument("--out", metavar="DIR", help="output folder (default runs/demo-TIME)")
    p.add_argument("--no-viewer", action="store_true", help="do not start the web viewer")
    p.add_argument(
        "--no-realtime", action="store_true", help="no SCHED_FIFO / pinning for the haptic loop"
    )
    p.add_argument(
        "--status-every",
        type=float,
        default=2.0,
        metavar="S",
        help="seconds between status lines when stdout is not a terminal (2)",
    )
    p.set_defaults(func=run_demo)


__all__ = ["Demo", "add_parser", "healthz_ok", "run_demo", "snapshot_ok"]
