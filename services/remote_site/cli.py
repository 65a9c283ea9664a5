"""``mmt serve remote-site``: the simulated remote site on three ZeroMQ sockets.

Only ``argparse`` at import time: ``mmt --help`` stays fast; the site and
pyzmq load when the command runs.
"""

from __future__ import annotations

import argparse
import ipaddress
import math
import sys
import time

from protocol.errors import UsageError

DEFAULT_BIND = "tcp://127.0.0.1:5560"


def _is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def _float(name: str, value: float, low: float, high: float) -> float:
    if not (math.isfinite(value) and low < value <= high):
        raise UsageError(f"{name}: must be in ({low:g}, {high:g}], got {value:g}")
    return value


def cmd_remote_site(args: argparse.Namespace) -> int:
    from pathlib import Path

    from protocol.keys import server_keys
    from protocol.remote import parse_tcp
    from protocol.scene import load_scene
    from services.remote_site.server import ServerConfig, ServerError, SiteServer
    from services.remote_site.site import RemoteSite, SiteConfig

    host, _ = parse_tcp(args.bind, "--bind", allow_zero=True)
    robot_rate = _float("--robot-rate", args.robot_rate, 1.0, 1000.0)
    factor = _float("--truth-eps-factor", args.truth_eps_factor, 0.0, 1.0)
    duration = _float("--duration", args.duration, 0.0, 1e9) if args.duration else None
    keys = Path(args.keys) if args.keys else None
    if keys is not None:
        server_keys(keys)  # a missing or empty key directory is a one-line error now
    elif not _is_loopback(host):
        print(
            f"mmt serve remote-site: warning: binding {host} without --keys: anyone on the "
            "network can read the model and move the robot",
            file=sys.stderr,
        )
    scene = load_scene(args.scene)
    n = len(scene.objects)
    print(
        f"mmt serve remote-site: building {n} true objects (contact meshes at "
        f"{factor:g} x eps) ...",
        file=sys.stderr,
        flush=True,
    )
    t0 = time.perf_counter()

    def progress(i: int, total: int, name: str, triangles: int, seconds: float) -> None:
        print(
            f"[{i}/{total}] {name}: {triangles:,} contact triangles ({seconds:.2f} s)",
            file=sys.stderr,
            flush=True,
        )

    site = RemoteSite.from_scene(
        scene, seed=args.seed, config=SiteConfig(truth_eps_factor=factor), progress=progress
    )
    config = ServerConfig(
        bind=args.bind,
        robot_rate_hz=robot_rate,
        status_every_s=args.status_every,
        keys=keys,
        instance=args.instance,
        truth_rate_hz=_float("--publish-truth", args.publish_truth, 0.0, 100.0)
        if args.publish_truth
        else 0.0,
    )
    server = SiteServer(site, config)
    try:
        server.bind()
    except ServerError as exc:
        raise UsageError(str(exc)) from None
    print(
        f"mmt serve remote-site: scene {scene.name!r}, seed {args.seed}, ready in "
        f"{time.perf_counter() - t0:.1f} s",
        file=sys.stderr,
        flush=True,
    )
    try:
        server.serve(duration)
    except KeyboardInterrupt:
        pass
    print(server.status_line(), file=sys.stderr)
    return 0


def add_remote_site(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "remote-site",
        help="simulated remote site over ZeroMQ (ROUTER P, PUB P+1, PULL P+2)",
        description="Simulate the remote environment of a scene file: publish what the site "
        "believes (with the scene's perception errors) as NURBS objects, move a robot on "
        "operator commands, estimate pose and stiffness from its contacts and publish model "
        "corrections. Sockets: P ROUTER (snapshot_request), P+1 PUB (model, robot, "
        "heartbeat), P+2 PULL (operator_command).",
    )
    p.add_argument("--scene", default="scenes/demo.yaml", help="scene file (YAML)")
    p.add_argument(
        "--bind",
        default=DEFAULT_BIND,
        metavar="tcp://HOST:P",
        help=f"base endpoint; P, P+1 and P+2 are used ({DEFAULT_BIND}; port 0 picks free ones)",
    )
    p.add_argument("--seed", type=int, default=0, help="perception errors and sensor noise")
    p.add_argument(
        "--keys",
        metavar="DIR",
        help="CURVE keys (mmt keys generate DIR): encrypt "
        "and accept only the clients in DIR/authorized_clients",
    )
    p.add_argument(
        "--robot-rate", type=float, default=200.0, metavar="HZ", help="robot_state rate (200)"
    )
    p.add_argument(
        "--truth-eps-factor",
        type=float,
        default=0.1,
        metavar="F",
        help="contact meshes at F x each object's eps (0.1)",
    )
    p.add_argument(
        "--status-every", type=float, default=5.0, metavar="S", help="status line period (5 s)"
    )
    p.add_argument("--duration", type=float, metavar="S", help="stop after S seconds")
    p.add_argument("--instance", help="sender suffix (default: random per start)")
    p.add_argument(
        "--publish-truth",
        type=float,
        nargs="?",
        const=10.0,
        metavar="HZ",
        help="also publish the simulation's truth (true poses, model error) on topic 'truth' "
        "at HZ (10) for viewers and recordings; the operator never uses it",
    )
    p.set_defaults(func=cmd_remote_site)


__all__ = ["add_remote_site", "cmd_remote_site"]
