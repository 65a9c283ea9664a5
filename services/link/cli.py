"""``mmt serve link``: the link emulator between an operator and a remote site.

Only ``argparse`` at import time (``mmt --help`` stays fast); pyzmq, numpy
and the profiles load when the command runs.
"""

from __future__ import annotations

import argparse
import math
import sys

from protocol.errors import UsageError
from services.link.defaults import DEFAULT_BIND, DEFAULT_HTTP_BIND, DEFAULT_PROFILE, DEFAULT_SITE


def _number(name: str, text: str, low: float, high: float) -> float:
    try:
        value = float(text)
    except ValueError:
        raise UsageError(f"{name}: not a number: {text!r}") from None
    if not (math.isfinite(value) and low <= value <= high):
        raise UsageError(f"{name}: must be in [{low:g}, {high:g}], got {text}")
    return value


def profiles_table() -> str:
    """The shipped profiles as a Markdown table (``--list-profiles``; README)."""
    from services.link.profiles import PROFILES

    rows = ["| profile | link | description |", "|---|---|---|"]
    for p in PROFILES.values():
        rows.append(f"| `{p.name}` | {p.summary()} | {p.description} |")
    return "\n".join(rows)


def resolve_profile(args: argparse.Namespace):  # -> LinkProfile
    """``--profile`` or ``--rtt/--jitter/--loss`` -> a LinkProfile (UsageError if both)."""
    from protocol.codec import ProtocolError
    from services.link.profiles import load_profile, profile_for_rtt

    if args.rtt is not None:
        if args.profile is not None:
            raise UsageError("--rtt: not together with --profile (give one of them)")
        rtt = _number("--rtt", args.rtt, 0.0, 7.2e6)
        jitter = _number("--jitter", args.jitter or "0", 0.0, 7.2e6)
        loss = _number("--loss", args.loss or "0", 0.0, 1.0)
        return profile_for_rtt(rtt, jitter, loss)
    if args.jitter is not None or args.loss is not None:
        raise UsageError("--jitter/--loss: only with --rtt (profiles set them per direction)")
    try:
        return load_profile(args.profile or DEFAULT_PROFILE)
    except ProtocolError as exc:
        raise UsageError(f"--{exc}") from None


def cmd_link(args: argparse.Namespace) -> int:
    if args.list_profiles:
        print(profiles_table())
        return 0
    import signal

    from services.link.relay import LinkRelay, RelayConfig, RelayError

    profile = resolve_profile(args)
    duration = _number("--duration", args.duration, 0.0, 1e9) if args.duration else None
    status = _number("--status-every", args.status_every, 0.0, 3600.0)
    if 0 < status < 0.1:
        raise UsageError(f"--status-every: must be 0 or in [0.1, 3600], got {args.status_every}")
    queued = _number("--max-queued-mb", args.max_queued_mb, 1.0, 65536.0)
    config = RelayConfig(
        site=args.site,
        bind=args.bind,
        seed=args.seed,
        status_every_s=status,
        max_queued_bytes=int(queued * 2**20),
    )
    try:
        relay = LinkRelay(profile, config)
        relay.bind()
    except RelayError as exc:
        raise UsageError(str(exc)) from None
    proxy = None
    if args.http_upstream:
        from services.link.tcp_proxy import TcpProxy, TcpProxyError

        try:
            proxy = TcpProxy(profile, args.http_upstream, args.http_bind, seed=args.seed + 2)
            proxy.start()
        except TcpProxyError as exc:
            relay.close()
            raise UsageError(str(exc)) from None
    elif args.http_bind:
        relay.close()
        raise UsageError("--http-bind: needs --http-upstream (the HTTP service to delay)")
    print(
        f"mmt serve link: profile {profile.name} ({profile.summary()}), seed {args.seed}; "
        f"operators connect with: mmt operator --remote {relay.endpoints.snapshot}"
        + (f"; HTTP {proxy.url} -> {args.http_upstream}" if proxy else ""),
        file=sys.stderr,
        flush=True,
    )

    def stop(signum, frame) -> None:  # noqa: ARG001 - signal handler signature
        relay.stop()

    previous = {s: signal.signal(s, stop) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        relay.serve(duration)
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
        if proxy is not None:
            proxy.stop()
    print(relay.status_line(), file=sys.stderr)
    return 0


def add_link(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "link",
        help="link emulator between operator and remote site (delay, jitter, loss, bandwidth)",
        description="Relay a remote site's three ZeroMQ sockets through an emulated link: "
        "every message is held until its sampled release time (per direction: delay, "
        "jitter, loss, bursts, bandwidth, delay steps, traces). Operators connect to --bind "
        "exactly as to a site. Optionally delays an HTTP service (the tessellation service) "
        "the same way.",
    )
    p.add_argument(
        "--profile",
        metavar="NAME|FILE",
        help=f"shipped profile (see --list-profiles) or a YAML profile file ({DEFAULT_PROFILE})",
    )
    p.add_argument("--rtt", metavar="MS", help="instead of --profile: this round trip, ms")
    p.add_argument("--jitter", metavar="MS", help="with --rtt: RTT standard deviation, ms (0)")
    p.add_argument("--loss", metavar="P", help="with --rtt: loss probability per message (0)")
    p.add_argument(
        "--site",
        default=DEFAULT_SITE,
        metavar="tcp://HOST:P",
        help=f"the remote site's base endpoint ({DEFAULT_SITE})",
    )
    p.add_argument(
        "--bind",
        default=DEFAULT_BIND,
        metavar="tcp://HOST:P",
        help=f"operator-side base endpoint, P..P+2 ({DEFAULT_BIND}; port 0 picks free ones)",
    )
    p.add_argument("--seed", type=int, default=0, help="random seed of the link (0)")
    p.add_argument(
        "--http-upstream",
        metavar="URL",
        help="also delay this HTTP service (e.g. http://127.0.0.1:8000)",
    )
    p.add_argument(
        "--http-bind",
        metavar="HOST:PORT",
        help=f"where the delayed HTTP service listens ({DEFAULT_HTTP_BIND}; port 0 picks one)",
    )
    p.add_argument("--status-every", default="5", metavar="S", help="status line period (5 s)")
    p.add_argument("--duration", metavar="S", help="stop after S seconds")
    p.add_argument(
        "--max-queued-mb", default="1024", metavar="MB", help="messages held at most (1024 MiB)"
    )
    p.add_argument("--list-profiles", action="store_true", help="print the profiles and exit")
    p.set_defaults(func=cmd_link)


__all__ = ["add_link", "cmd_link", "profiles_table", "resolve_profile"]
