"""``mmt serve SERVICE``: run one of the testbed's network services.

Each service adds its own sub-subcommand through a function in
:data:`SERVICE_PARSERS` (``mmt serve tessellation`` now; ``remote`` and
``link`` append theirs). Heavy imports (FastAPI, uvicorn) happen only when a
service actually starts, so ``mmt --help`` stays fast.
"""

from __future__ import annotations

import argparse
import ipaddress
import socket
import sys
from collections.abc import Callable

from protocol.errors import UsageError
from services.link.cli import add_link
from services.remote_site.cli import add_remote_site

DEFAULT_HOST = "127.0.0.1"
DEFAULT_TESSELLATION_PORT = 8000
MAX_WORKERS = 256


def _int_in(low: int, high: int | None = None) -> Callable[[str], int]:
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
        if value < low or (high is not None and value > high):
            limit = f"in [{low}, {high}]" if high is not None else f">= {low}"
            raise argparse.ArgumentTypeError(f"must be {limit}, got {value}")
        return value

    return parse


def _mebibytes(positive: bool) -> Callable[[str], int]:
    """MiB on the command line -> bytes."""

    def parse(text: str) -> int:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
        if not (value > 0 if positive else value >= 0) or value > 1024 * 1024:
            rule = "> 0" if positive else ">= 0"
            raise argparse.ArgumentTypeError(f"must be {rule} and at most 1048576 MiB, got {text}")
        return int(value * 1024 * 1024)

    return parse


def _seconds(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not 0 < value <= 86400:
        raise argparse.ArgumentTypeError(f"must be in (0, 86400] seconds, got {text}")
    return value


def bind_socket(host: str, port: int) -> socket.socket:
    """A listening TCP socket on ``host:port``; :class:`UsageError` naming the flag if not."""
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
    except socket.gaierror as exc:
        raise UsageError(f"--host: cannot resolve {host!r}: {exc.strerror}") from None
    family, kind, proto, _, address = infos[0]
    sock = socket.socket(family, kind, proto)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind(address)
        sock.listen(1024)
    except OSError as exc:
        sock.close()
        raise UsageError(f"--port: cannot listen on {host}:{port}: {exc.strerror or exc}") from None
    return sock


def is_loopback(sock: socket.socket) -> bool:
    try:
        return ipaddress.ip_address(sock.getsockname()[0]).is_loopback
    except ValueError:
        return False


def cmd_tessellation(args: argparse.Namespace) -> int:
    import uvicorn  # ASGI server under the service

    from services.tessellation import Settings, create_app

    queue_depth = args.queue_depth if args.queue_depth is not None else 2 * args.workers + 2
    try:
        settings = Settings.from_env(
            workers=args.workers,
            queue_depth=queue_depth,
            cache_bytes=args.cache_mb,
            max_body_bytes=args.max_body_mb,
            max_triangles=args.max_triangles,
            job_time_limit_s=args.job_time_limit,
            cpu_budget_s=args.cpu_budget,
            body_timeout_s=args.body_timeout,
        )
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    sock = bind_socket(args.host, args.port)
    host, port = sock.getsockname()[:2]
    app = create_app(settings)
    if not is_loopback(sock):
        print(
            f"mmt serve tessellation: warning: listening on {host}, reachable from the network"
            + ("" if settings.api_token else "; set MMT_API_TOKEN to require a bearer token"),
            file=sys.stderr,
        )
    shown = f"[{host}]" if ":" in host else host
    print(
        f"mmt serve tessellation: http://{shown}:{port} ({settings.workers} worker"
        f"{'s' * (settings.workers != 1)}, queue {settings.queue_depth}, cache "
        f"{settings.cache_bytes / 2**20:g} MiB, auth {'on' if settings.api_token else 'off'}); "
        f"API docs at /docs",
        file=sys.stderr,
        flush=True,
    )
    config = uvicorn.Config(
        app,
        log_level=args.log_level,
        access_log=args.access_log,
        lifespan="on",
        timeout_graceful_shutdown=10,
    )
    uvicorn.Server(config).run(sockets=[sock])
    return 0


def add_tessellation(serve_sub: argparse._SubParsersAction) -> None:
    from services.tessellation.settings import MiB, Settings, default_workers

    defaults = Settings.__dataclass_fields__
    p = serve_sub.add_parser(
        "tessellation",
        help="HTTP tessellation service (POST /v1/tessellate)",
        description="Serve tessellation over HTTP: POST /v1/tessellate, GET /v1/meshes/{digest}, "
        "/healthz, /metrics, API docs at /docs. Set MMT_API_TOKEN to require a bearer token.",
    )
    p.add_argument("--host", default=DEFAULT_HOST, help=f"address to bind ({DEFAULT_HOST})")
    p.add_argument(
        "--port",
        type=_int_in(0, 65535),
        default=DEFAULT_TESSELLATION_PORT,
        help=f"TCP port, 0 picks a free one ({DEFAULT_TESSELLATION_PORT})",
    )
    p.add_argument(
        "--workers",
        type=_int_in(1, MAX_WORKERS),
        default=default_workers(),
        help=f"tessellation processes ({default_workers()} here: cores - 1, at least 1)",
    )
    p.add_argument(
        "--queue-depth",
        type=_int_in(0, 100_000),
        default=None,
        help="jobs that may wait for a worker before 503 (2 x workers + 2)",
    )
    p.add_argument(
        "--cache-mb",
        type=_mebibytes(positive=False),
        default=defaults["cache_bytes"].default,
        help=f"mesh cache budget in MiB ({defaults['cache_bytes'].default // MiB})",
    )
    p.add_argument(
        "--max-body-mb",
        type=_mebibytes(positive=True),
        default=defaults["max_body_bytes"].default,
        help=f"largest request body in MiB ({defaults['max_body_bytes'].default // MiB})",
    )
    p.add_argument(
        "--max-triangles",
        type=_int_in(1),
        default=defaults["max_triangles"].default,
        help=f"triangle budget of one mesh ({defaults['max_triangles'].default:,})",
    )
    p.add_argument(
        "--job-time-limit",
        type=_seconds,
        default=defaults["job_time_limit_s"].default,
        metavar="SECONDS",
        help=f"wall time one job may take ({defaults['job_time_limit_s'].default:g} s)",
    )
    p.add_argument(
        "--cpu-budget",
        type=_seconds,
        default=defaults["cpu_budget_s"].default,
        metavar="SECONDS",
        help="estimated CPU time one job may need; more gets 422 naming an eps that fits "
        f"({defaults['cpu_budget_s'].default:g} s)",
    )
    p.add_argument(
        "--body-timeout",
        type=_seconds,
        default=defaults["body_timeout_s"].default,
        metavar="SECONDS",
        help=f"time a request body may take to arrive ({defaults['body_timeout_s'].default:g} s)",
    )
    p.add_argument(
        "--log-level", choices=("critical", "error", "warning", "info", "debug"), default="info"
    )
    p.add_argument("--access-log", action="store_true", help="log every request (slower)")
    p.set_defaults(func=cmd_tessellation)


#: One function per service, each adding its ``mmt serve NAME`` parser.
SERVICE_PARSERS: tuple[Callable[[argparse._SubParsersAction], None], ...] = (
    add_tessellation,
    add_remote_site,
    add_link,
)


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser(
        "serve",
        help="run a testbed service (tessellation, remote-site, link)",
        description="Run one of the testbed's network services; each binds 127.0.0.1 "
        "unless --host says otherwise.",
    )
    serve_sub = parser.add_subparsers(dest="service", metavar="SERVICE", required=True)
    for add in SERVICE_PARSERS:
        add(serve_sub)
