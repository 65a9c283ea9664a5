"""``mmt container SERVICE``: one docker-compose service, configured by ``MMT_*``.

Every service in ``docker-compose.yml`` runs this: it reads the service's
settings (:mod:`mmt.demo.settings`, pydantic-settings) and runs the same
``mmt`` command a user would type (``exec``: the command becomes the
container's process). The healthchecks are ``docker/health.py`` (no project
imports: they run every few seconds).

The operator runs as a child instead, so that after its session it can write
the summary and plots next to the recording (``MMT_OPERATOR_OUT``). Before it
starts, the output folder must be writable by the container's user; if not
(a bind-mounted ``./runs`` that belongs to root, say), one line says so and how
to fix it, exit status 2.
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
from pathlib import Path

from mmt.demo import settings as cfg
from protocol.errors import UsageError

SERVICES = ("remote-site", "tessellation", "link", "operator", "viewer")


def service_argv(service: str) -> list[str]:
    """The ``mmt`` arguments of ``service`` from its environment settings."""
    if service == "remote-site":
        s = cfg.load(cfg.SiteSettings)
        argv = ["serve", "remote-site", "--scene", s.scene, "--bind", f"tcp://{s.host}:{s.port}"]
        argv += ["--seed", str(s.seed)]
        if s.publish_truth_hz > 0:
            argv += ["--publish-truth", f"{s.publish_truth_hz:g}"]
        return argv
    if service == "tessellation":
        t = cfg.load(cfg.TessellationSettings)
        argv = ["serve", "tessellation", "--host", t.host, "--port", str(t.port)]
        argv += ["--workers", str(t.workers), "--cache-mb", f"{t.cache_mb:g}"]
        return argv + (["--access-log"] if t.access_log else [])
    if service == "link":
        k = cfg.load(cfg.LinkSettings)
        return [
            "serve", "link", "--profile", k.profile, "--site", k.site,
            "--bind", f"tcp://{k.host}:{k.port}", "--seed", str(k.seed),
        ]  # fmt: skip
    if service == "operator":
        o = cfg.load(cfg.OperatorSettings)
        return [
            "operator", "--remote", o.remote, "--tessellator", o.tessellator, "--device", "sim",
            "--target", o.target, "--script", o.script, "--seed", str(o.seed),
            "--duration", f"{o.duration:g}", "--no-realtime", "--out", o.out, "--record",
            "--telemetry", f"tcp://0.0.0.0:{o.telemetry_port}", "--site-truth", o.site_truth,
            "--join-timeout", f"{o.join_timeout:g}",
        ]  # fmt: skip
    if service == "viewer":
        v = cfg.load(cfg.ViewerSettings)
        return ["viewer", "--telemetry", v.telemetry, "--host", v.host, "--port", str(v.port)]
    raise UsageError(f"SERVICE: one of {', '.join(SERVICES)}, got {service!r}")


def check_writable(folder: Path) -> None:
    """:class:`UsageError` (one line, with the fix) unless this user can write ``folder``."""
    probe = folder if folder.exists() else folder.parent
    try:
        folder.mkdir(parents=True, exist_ok=True)
        test = folder / ".write-test"
        test.write_text("")
        test.unlink()
    except OSError as exc:
        try:
            owner = f"uid {probe.stat().st_uid}"
        except OSError:
            owner = "another user"
        raise UsageError(
            f"MMT_OPERATOR_OUT: cannot write {folder} as uid {os.getuid()} ({exc.strerror}; "
            f"{probe} belongs to {owner}): start with MMT_UID=$(id -u) MMT_GID=$(id -g) "
            "docker compose up, or chown the bind-mounted runs folder"
        ) from None


def run_operator(argv: list[str]) -> int:
    """``mmt operator`` as a child; then the summary and plots beside its recording."""
    o = cfg.load(cfg.OperatorSettings)
    out = Path(o.out)
    check_writable(out)
    try:
        os.setpriority(os.PRIO_PROCESS, 0, o.nice)  # the operator and its haptic process inherit it
    except OSError as exc:
        print(
            f"mmt container operator: MMT_OPERATOR_NICE={o.nice} not applied ({exc.strerror}; "
            "compose: cap_add SYS_NICE)",
            file=sys.stderr,
            flush=True,
        )
    child = subprocess.Popen([sys.executable, "-m", "mmt", *argv])

    def forward(signum, frame) -> None:  # noqa: ARG001 - signal handler signature
        child.send_signal(signal.SIGINT)  # the operator's clean stop (Ctrl-C)

    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, forward)
    code = child.wait()
    recording = out / "session.mmtrec"
    if recording.is_file():
        from mmt.demo.summary import summarize, summary_lines, write_summary
        from operator_client.session_log import session_log
        from operator_client.session_plots import plot_session

        log = session_log(recording, salvage=True)
        summary = summarize(log, o.target)
        summary["plots"] = {k: str(v) for k, v in plot_session(log, out / "plots")["files"].items()}
        write_summary(summary, out / "summary.json")
        for line in summary_lines(summary):
            print(f"summary: {line}", flush=True)
    return code


def cmd_container(args: argparse.Namespace) -> int:
    if args.service not in SERVICES:
        raise UsageError(f"SERVICE: one of {', '.join(SERVICES)}, got {args.service!r}")
    argv = service_argv(args.service)
    print(f"mmt container {args.service}: mmt {' '.join(argv)}", file=sys.stderr, flush=True)
    if args.service == "operator":
        return run_operator(argv)
    os.execv(sys.executable, [sys.executable, "-m", "mmt", *argv])
    return 0  # not reached


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "container",
        help="run one docker-compose service, configured by MMT_* environment variables",
        description="The entry point of docker-compose.yml's services: builds the service's "
        "mmt command from MMT_SITE_*, MMT_TESSELLATION_*, MMT_LINK_*, MMT_OPERATOR_*, "
        "MMT_VIEWER_* (README: The demo) and runs it.",
    )
    p.add_argument("service", metavar="SERVICE", help=" | ".join(SERVICES))
    p.set_defaults(func=cmd_container)


__all__ = ["SERVICES", "add_parser", "check_writable", "service_argv"]
