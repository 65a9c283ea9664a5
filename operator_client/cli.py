"""``mmt operator``: run the operator client on a scene with a simulated or HID device."""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path

from operator_client.loop import MAX_RATE_HZ, LoopConfig
from protocol.errors import UsageError

DEFAULT_SCENE = "scenes/demo.yaml"


def _positive(name: str, value: float) -> float:
    if not (math.isfinite(value) and value > 0):
        raise UsageError(f"{name}: must be a number > 0, got {value:g}")
    return value


def cmd_operator(args: argparse.Namespace) -> int:
    from operator_client.client import OperatorClient, OperatorError, RunOptions, script_target
    from operator_client.devices.base import DeviceConfigError, DeviceError
    from operator_client.model_source import ModelSourceError, make_source
    from protocol.scene import load_scene

    rate = _positive("--rate", args.rate)
    if rate > MAX_RATE_HZ:
        raise UsageError(f"--rate: at most {MAX_RATE_HZ:g} Hz, got {rate:g}")
    duration = _positive("--duration", args.duration) if args.duration is not None else None
    report = _positive("--report-every", args.report_every)
    _check_outputs(args)
    if args.device not in ("sim", "falcon-emulated") and args.script is not None:
        raise UsageError("--script: only with --device sim or falcon-emulated")
    if args.firmware and not args.device.startswith("falcon"):
        raise UsageError("--firmware: only with --device falcon or falcon-emulated")
    if args.firmware and not Path(args.firmware).is_file():
        raise UsageError(f"--firmware: file not found: {args.firmware}")
    if args.hid_replay and not Path(args.hid_replay).is_file():
        raise UsageError(f"--hid-replay: file not found: {args.hid_replay}")
    remote = None
    if args.remote:
        remote, scene = _join_remote(args)
    else:
        scene = load_scene(args.scene or DEFAULT_SCENE)
    target_name = args.target
    if target_name is not None:
        try:
            scene.index(target_name)
        except KeyError as exc:
            if remote is not None:
                remote.close()
            raise UsageError(f"--target: {exc.args[0]}") from None
    if args.device == "hid" and not args.hid_replay:
        try:
            from operator_client.devices.hid import find_spacemouse

            find_spacemouse()
        except DeviceError as exc:
            raise UsageError(f"--device hid: {exc}") from None
    if args.device == "falcon":
        from operator_client.devices.falcon.comm import find_falcons

        try:
            if not find_falcons():
                raise UsageError("--device falcon: no Novint Falcon found; run 'mmt falcon probe'")
        except DeviceError as exc:
            raise UsageError(f"--device falcon: {exc}") from None
    try:
        source = remote if remote is not None else make_source(args.tessellator)
        client = OperatorClient(scene, source)
        world = client.load_meshes()
    except ModelSourceError as exc:
        if remote is not None:
            remote.close()
        raise UsageError(str(exc)) from None
    if args.device in ("sim", "falcon-emulated"):
        if target_name is None:
            shaped = [o.name for o in scene.objects if o.shape is not None]
            if remote is not None:  # remote objects arrive as NURBS: the first real one
                shaped = [o.name for o in scene.objects if not o.name.startswith("_slot")]
            target_name = shaped[0] if shaped else scene.objects[0].name
        target = script_target(world, scene.index(target_name))
        script = args.script or "stroke"
        script_args = {"point": target["point"], "normal": target["normal"]}
        if script in ("stroke", "strokes"):
            script_args.update(direction=target["direction"], length=target["length"])
        device = {"kind": "sim", "script": script, "script_args": script_args, "seed": args.seed}
        from operator_client.devices.sim import SCRIPTS

        if duration is None:
            duration = SCRIPTS[script](**script_args).duration + 0.5
        if args.device == "falcon-emulated":
            from operator_client.devices.falcon.emulator import HomingThen

            # the emulated hand homes the Falcon first, then runs the script
            device.update(kind="falcon-emulated", firmware=args.firmware)
            if args.duration is None:
                duration += HomingThen(SCRIPTS[script](**script_args)).homing_time
    elif args.device == "falcon":
        device = {"kind": "falcon", "firmware": args.firmware}
    else:
        device = {"kind": "hid", "mode": args.hid_mode, "replay": args.hid_replay}
    try:
        loop = LoopConfig(rate_hz=rate, duration_s=duration, realtime=not args.no_realtime)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    out = Path(args.out) if args.out else Path("runs") / time.strftime("operator-%Y%m%d-%H%M%S")
    if not args.no_realtime:
        _pin_away_from_haptic_cpu()
    options = RunOptions(device=device, loop=loop, report_every_s=report, out_dir=out)
    outputs = _session_outputs(args, client, remote, out, device)
    try:
        summary = client.run(options, on_tick=remote.on_tick if remote is not None else None)
    except (OperatorError, DeviceConfigError) as exc:
        print(f"mmt operator: {exc}")
        return 1
    finally:
        if remote is not None:
            remote.close()
        for line in outputs.close():
            print(line)
    if remote is not None:
        c, lc = remote.counters, remote.link.counters
        print(
            f"remote: {c['meshes']} meshes, {c['poses']} poses, {c['materials']} materials, "
            f"{c['removed']} removed, {c['commands']} commands sent; link: "
            f"{lc['snapshots']} snapshots, {lc['updates']} updates, {lc['resyncs']} resyncs, "
            f"{lc['restarts']} restarts, {lc['robot_states']} robot states, "
            f"{remote.link.dropped.total} dropped"
        )
    print(
        f"done: {summary['ticks']} ticks at {summary['measured_rate_hz']:.1f} Hz measured; "
        f"lateness p50/p99/p99.9/max {summary['lateness_us_p50']:.1f}/"
        f"{summary['lateness_us_p99']:.1f}/{summary['lateness_us_p99_9']:.1f}/"
        f"{summary['lateness_us_max']:.0f} us; compute p99 {summary['compute_us_p99']:.1f} us; "
        f"missed {summary['missed_deadlines']}"
    )
    for kind, path in summary.get("files", {}).items():
        print(f"{kind:>5}: {path}")
    return 0


def _check_outputs(args: argparse.Namespace) -> None:
    """--record / --telemetry / --site-truth errors before anything is tessellated."""
    from protocol.remote import parse_tcp

    if args.site_truth == "" and not args.remote:
        raise UsageError("--site-truth: give the site's tcp://HOST:P+1 (no --remote)")
    if args.site_truth:
        parse_tcp(args.site_truth, "--site-truth")
    if args.telemetry is not None:
        parse_tcp(args.telemetry, "--telemetry", allow_zero=True)
    if args.record and Path(args.record).is_dir():
        raise UsageError(f"--record: {args.record} is a folder; give a file name")


def _session_outputs(args: argparse.Namespace, client, remote, out: Path, device: dict):
    """--record, --telemetry, --site-truth (operator_client.session_outputs)."""
    from operator_client.session_outputs import attach_outputs
    from protocol.remote import SiteEndpoints

    record = None
    if args.record is not None:
        record = Path(args.record) if args.record else out / "session.mmtrec"
    truth = args.site_truth
    if truth == "":
        truth = SiteEndpoints.from_base(args.remote, "--remote").updates
    outputs = attach_outputs(
        client,
        remote,
        record=record,
        telemetry=args.telemetry,
        site_truth=truth,
        meta={"scene": client.scene.name, "device": device, "remote": args.remote},
    )
    if outputs.telemetry is not None:
        print(
            f"telemetry: {outputs.telemetry.endpoint} "
            f"(mmt viewer --telemetry {outputs.telemetry.endpoint})",
            flush=True,
        )
    return outputs


def _join_remote(args: argparse.Namespace):  # -> (RemoteModelSource, SceneModel)
    """Join the site at ``--remote`` (snapshot + subscribe) and build the scene from it."""
    from operator_client.model_source import ModelSourceError, make_source
    from operator_client.remote_source import RemoteModelSource, SiteLink
    from protocol.keys import client_keys
    from protocol.remote import SiteEndpoints

    if args.scene is not None:
        raise UsageError("--scene: not with --remote (the site publishes the scene)")
    if not 0 <= args.capacity <= 32:
        raise UsageError(f"--capacity: must be in [0, 32], got {args.capacity}")
    join_timeout = _positive("--join-timeout", args.join_timeout)
    endpoints = SiteEndpoints.from_base(args.remote, "--remote")
    keys = client_keys(args.keys, args.key_name) if args.keys else None
    link = SiteLink(endpoints, keys)
    try:
        inner = make_source(args.tessellator)
    except ModelSourceError as exc:
        raise UsageError(str(exc)) from None
    source = RemoteModelSource(link, inner, capacity=args.capacity)
    try:
        scene = source.join(join_timeout)
    except ModelSourceError as exc:
        source.close()
        raise UsageError(str(exc)) from None
    return source, scene


def _pin_away_from_haptic_cpu() -> None:
    """Keep this (client) process off the CPU the haptic process pins itself to."""
    import os

    try:
        cpus = sorted(os.sched_getaffinity(0))
        if len(cpus) > 1:
            os.sched_setaffinity(0, set(cpus[:-1]))
    except (AttributeError, OSError):
        pass


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "operator",
        help="run the operator client: 1 kHz haptic rendering of a scene",
        description="Tessellate (or fetch) the scene's meshes, run the haptic loop in its own "
        "process with a simulated hand or a SpaceMouse, print timing every few seconds and "
        "save metrics.json, ticks.csv and timing.png.",
    )
    p.add_argument(
        "--device",
        choices=("sim", "hid", "falcon", "falcon-emulated"),
        default="sim",
        help="sim: scripted virtual hand; hid: 3Dconnexion SpaceMouse (no force); falcon: "
        "Novint Falcon; falcon-emulated: the Falcon driver on an emulated Falcon whose hand "
        "homes it, then runs --script",
    )
    p.add_argument(
        "--firmware",
        metavar="FILE",
        help="Falcon firmware to upload after power-up (default: $MMT_FALCON_FIRMWARE)",
    )
    p.add_argument("--scene", help=f"scene file (YAML; default {DEFAULT_SCENE})")
    p.add_argument(
        "--remote",
        metavar="tcp://HOST:P",
        help="join the remote site at P (snapshot), P+1 (updates), P+2 (commands) instead of "
        "a scene file: its objects are tessellated here (or by --tessellator) and its model "
        "corrections applied while the loop runs",
    )
    p.add_argument("--keys", metavar="DIR", help="with --remote: CURVE keys (mmt keys generate)")
    p.add_argument(
        "--key-name", default="operator", help="with --keys: the client certificate's name"
    )
    p.add_argument(
        "--capacity",
        type=int,
        default=8,
        metavar="N",
        help="with --remote: slots kept free for objects the site discovers later (default 8)",
    )
    p.add_argument(
        "--join-timeout",
        type=float,
        default=30.0,
        metavar="S",
        help="with --remote: seconds to wait for the site's snapshot (default 30)",
    )
    p.add_argument(
        "--tessellator",
        metavar="URL",
        help="fetch meshes from this tessellation service instead of tessellating",
    )
    p.add_argument(
        "--script",
        choices=("stroke", "strokes", "press", "tap"),
        help="sim / falcon-emulated hand script: stroke across the target (default), strokes "
        "(back and forth, endlessly: use --duration), press and hold, tap",
    )
    p.add_argument(
        "--target",
        metavar="OBJECT",
        help="object the sim hand touches (default: the first built-in shape)",
    )
    p.add_argument(
        "--duration",
        type=float,
        metavar="S",
        help="seconds to run (default: the script's length; hid: until Ctrl-C)",
    )
    p.add_argument(
        "--rate",
        type=float,
        default=1000.0,
        metavar="HZ",
        help=f"haptic rate, at most {MAX_RATE_HZ:g} (default 1000)",
    )
    p.add_argument("--seed", type=int, default=0, help="sim hand seed (tremor)")
    p.add_argument("--out", metavar="DIR", help="metrics directory (default runs/operator-TIME)")
    p.add_argument(
        "--record",
        nargs="?",
        const="",
        metavar="FILE",
        help="record the session at full rate (loop state, site messages, model, truth) to "
        "FILE (default DIR/session.mmtrec); see mmt plot / mmt replay",
    )
    p.add_argument(
        "--telemetry",
        nargs="?",
        const="tcp://127.0.0.1:0",
        metavar="tcp://HOST:PORT",
        help="publish live telemetry for mmt viewer (default tcp://127.0.0.1:0: a free port, "
        "printed)",
    )
    p.add_argument(
        "--site-truth",
        nargs="?",
        const="",
        metavar="tcp://HOST:P+1",
        help="subscribe to a simulated site's truth (mmt serve remote-site --publish-truth) "
        "for the recording and the viewer (default with --remote: its P+1)",
    )
    p.add_argument(
        "--report-every",
        type=float,
        default=2.0,
        metavar="S",
        help="seconds between timing lines (default 2)",
    )
    p.add_argument(
        "--no-realtime",
        action="store_true",
        help="no SCHED_FIFO / CPU pinning / mlockall for the haptic process",
    )
    p.add_argument(
        "--hid-mode",
        choices=("rate", "position"),
        default="rate",
        help="SpaceMouse mapping: deflection as velocity (rate) or position",
    )
    p.add_argument(
        "--hid-replay",
        metavar="FILE",
        help="replay recorded SpaceMouse reports (hex lines) instead of a device",
    )
    p.set_defaults(func=cmd_operator)

    from operator_client.render_offline import register as register_render

    register_render(sub)  # mmt render
