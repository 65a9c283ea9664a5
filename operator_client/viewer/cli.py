"""``mmt plot FILE``, ``mmt replay FILE`` and ``mmt viewer --telemetry ...``.

Only ``argparse`` at import time (``mmt --help`` stays fast); matplotlib,
viser and pyzmq load when a command runs.
"""

from __future__ import annotations

import argparse
import math
import sys
import threading
from pathlib import Path

from protocol.errors import UsageError


def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def _load(args: argparse.Namespace):
    from operator_client.session_log import session_log

    path = Path(args.file)
    if not path.is_file():
        raise UsageError(f"FILE: no such recording: {path}")
    log = session_log(path, salvage=args.salvage)  # RecordingError: one line, exit 2
    if log.recording.error:
        _log(f"warning: salvaged up to the first bad frame: {log.recording.error}")
    elif not log.recording.complete:
        _log(f"warning: {path} has no end record (the recording session did not finish)")
    return log


def cmd_plot(args: argparse.Namespace) -> int:
    from operator_client.session_plots import plot_session

    log = _load(args)
    path = Path(args.file)
    out = Path(args.out) if args.out else path.with_name(f"{path.stem}-plots")
    result = plot_session(log, out)
    for name, file in result["files"].items():
        print(f"{name:>12}: {file}")
    for name, reason in result["skipped"].items():
        print(f"{name:>12}: skipped ({reason})")
    return 0


def _serve(view, args: argparse.Namespace, run) -> int:
    print(f"viewer: {view.url}", flush=True)
    if args.open:
        import webbrowser

        webbrowser.open(view.url)
    stop = threading.Event()
    try:
        run(stop, args.duration)
    except KeyboardInterrupt:
        pass
    finally:
        stop.set()
        view.close()
    return 0


def _view(args: argparse.Namespace, title: str, radius_m: float = 0.001):
    from operator_client.viewer.scene_view import SceneView
    from operator_client.viewer.session_view import SessionView

    if not 0 <= args.port <= 65535:
        raise UsageError(f"--port: must be in [0, 65535], got {args.port}")
    if args.duration is not None and not (math.isfinite(args.duration) and args.duration > 0):
        raise UsageError(f"--duration: must be > 0, got {args.duration:g}")
    try:
        view = SceneView(host=args.host, port=args.port, camera_distance_m=0.14, title=title)
    except OSError as exc:
        raise UsageError(f"--port: cannot listen on {args.host}:{args.port}: {exc}") from None
    return view, SessionView(view, radius_m)


def cmd_replay(args: argparse.Namespace) -> int:
    from operator_client.viewer.replay import Replay

    if not (math.isfinite(args.speed) and 0 < args.speed <= 100):
        raise UsageError(f"--speed: must be in (0, 100], got {args.speed:g}")
    log = _load(args)
    view, session = _view(args, f"mmt replay {Path(args.file).name}")
    replay = Replay(log, session, speed=args.speed, loop=args.loop)
    print(f"replay: {log.duration_s:.1f} s, {log.states.shape[0]} ticks, {len(log.slots)} objects")
    return _serve(view, args, lambda stop, seconds: replay.run(stop=stop, seconds=seconds))


def cmd_viewer(args: argparse.Namespace) -> int:
    from operator_client.telemetry import TelemetrySubscriber
    from operator_client.viewer.live import run_live

    subscriber = TelemetrySubscriber(args.telemetry)  # a malformed endpoint: one line, exit 2
    try:
        view, session = _view(args, "mmt viewer")
        return _serve(
            view,
            args,
            lambda stop, seconds: run_live(subscriber, session, stop=stop, seconds=seconds),
        )
    finally:
        subscriber.close()


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--host", default="127.0.0.1", help="address of the web page (127.0.0.1)")
    p.add_argument("--port", type=int, default=0, help="port of the web page (0: a free one)")
    p.add_argument("--open", action="store_true", help="open the page in a browser")
    p.add_argument("--duration", type=float, metavar="S", help="stop after S seconds")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "plot",
        help="the standard plots of a session recording (PNG)",
        description="Positions (device, proxy, remote), force, penetration, loop lateness, link "
        "delay and, when the recording holds the site's truth, the model error, as PNGs.",
    )
    p.add_argument("file", metavar="FILE", help="a recording (mmt operator --record)")
    p.add_argument("--out", metavar="DIR", help="folder of the PNGs (default FILE-plots/)")
    p.add_argument("--salvage", action="store_true", help="use what precedes a bad frame")
    p.set_defaults(func=cmd_plot)

    p = sub.add_parser(
        "replay",
        help="play a session recording in the web viewer (timeline, play/pause)",
        description="Serve the web viewer (viser, offline) on a recording: the meshes at their "
        "eps, the model against the truth, device/proxy/robot, force and plots, with a time "
        "slider, play/pause and speed.",
    )
    p.add_argument("file", metavar="FILE", help="a recording (mmt operator --record)")
    p.add_argument("--speed", type=float, default=1.0, help="playback speed (1)")
    p.add_argument("--loop", action="store_true", help="start again at the end")
    p.add_argument("--salvage", action="store_true", help="use what precedes a bad frame")
    _common(p)
    p.set_defaults(func=cmd_replay)

    p = sub.add_parser(
        "viewer",
        help="the web viewer of a live session (mmt operator --telemetry)",
        description="Serve the web viewer (viser, offline) of a running session: subscribe to "
        "the operator's telemetry and draw it about 30 times a second.",
    )
    p.add_argument(
        "--telemetry",
        required=True,
        metavar="tcp://HOST:PORT",
        help="the endpoint mmt operator --telemetry printed",
    )
    _common(p)
    p.set_defaults(func=cmd_viewer)


__all__ = ["register"]
