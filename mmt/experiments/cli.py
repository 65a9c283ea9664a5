"""``mmt experiment latency``: the latency sweep (see README "Latency experiments").

Imports of the simulation happen when the command runs, so ``mmt --help`` stays fast.
"""

from __future__ import annotations

import argparse
import shlex
import sys
import time
from pathlib import Path

from protocol.errors import UsageError

DEFAULT_RTTS = "0,10,25,50,100,200,500,1000,2000,5000"


def _floats(text: str, flag: str) -> list[float]:
    try:
        vals = [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise UsageError(f"{flag}: must be comma-separated numbers, got {text!r}") from None
    if not vals:
        raise UsageError(f"{flag}: needs at least one value")
    return vals


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser("experiment", help="latency experiments (MMT vs direct vs TDPA)")
    esub = parser.add_subparsers(dest="experiment", metavar="NAME", required=True)
    p = esub.add_parser(
        "latency",
        help="sweep RTT x mode x trial in virtual time; results.csv, PNG plots, report.md",
        description="The standard trial (free motion, contact with the table, hold, slide, "
        "release; every 5 s) by the scripted sim hand on the demo scene, over an emulated "
        "link, in virtual time, for each mode (direct bilateral, TDPA, MMT) and RTT.",
    )
    p.add_argument("--rtt", default=DEFAULT_RTTS, help=f"round trips, ms (default {DEFAULT_RTTS})")
    p.add_argument("--mode", default="direct,tdpa,mmt", help="modes (default direct,tdpa,mmt)")
    p.add_argument("--trials", type=int, default=5, help="trials per mode and RTT (default 5)")
    p.add_argument(
        "--profile",
        help="link profile (name or .yaml) whose jitter/loss/bandwidth shape is used, each "
        "direction's delay set to RTT/2 (default: constant delay, no loss)",
    )
    p.add_argument("--duration", type=float, default=20.0, help="seconds per trial (default 20)")
    p.add_argument(
        "--deadband",
        type=float,
        default=0.0,
        help="Weber fraction of the command deadband (0 = off)",
    )
    p.add_argument("--seed", type=int, default=0, help="base seed (default 0)")
    p.add_argument("--jobs", type=int, default=None, help="local worker processes (default: cores)")
    p.add_argument("--dask", metavar="ADDRESS", help="run on this Dask scheduler instead")
    p.add_argument(
        "--example-rtt",
        type=float,
        default=None,
        help="RTT (ms) of the example trials plotted over time (default: largest <= 1000)",
    )
    p.add_argument("--no-examples", action="store_true", help="no per-trial example plots")
    p.add_argument("--scene", default=None, help="scene file (default scenes/demo.yaml)")
    p.add_argument("--out", required=True, metavar="DIR", help="output directory")
    p.set_defaults(func=run_latency)
    a = esub.add_parser(
        "agreement",
        help="the same trials in virtual and in real time (processes, sockets); RMSE compared",
        description="Each mode x RTT trial first in virtual time, then in real time (the site "
        "server and the link relay as child processes, the operator paced at 1 kHz over "
        "ZeroMQ); writes agreement.csv and agreement.md (force RMSE both ways, relative "
        "difference, pacing lateness). Real-time runs take their duration of wall time each.",
    )
    a.add_argument("--rtt", default="0,100,1000", help="round trips, ms (default 0,100,1000)")
    a.add_argument("--mode", default="mmt,direct,tdpa", help="modes (default mmt,direct,tdpa)")
    a.add_argument("--duration", type=float, default=10.0, help="seconds per trial (default 10)")
    a.add_argument("--seed", type=int, default=0, help="base seed (default 0)")
    a.add_argument("--out", required=True, metavar="DIR", help="output directory")
    a.set_defaults(func=run_agreement_cmd)


def run_agreement_cmd(args: argparse.Namespace) -> int:
    from mmt.experiments.agreement import run_agreement, write_agreement
    from mmt.experiments.trial import MODES, TrialConfig

    rtts = _floats(args.rtt, "--rtt")
    modes = [m.strip() for m in args.mode.split(",") if m.strip()]
    for m in modes:
        if m not in MODES:
            raise UsageError(f"--mode: {m!r} is not one of {', '.join(MODES)}")
    configs = [
        TrialConfig(mode=m, rtt_ms=r, duration_s=args.duration, base_seed=args.seed)
        for m in modes
        for r in rtts
    ]
    n = len(configs)
    done = [0]

    def status(text: str) -> None:
        if text.endswith("virtual"):
            done[0] += 1
        print(f"[{done[0]}/{n}] {text}", file=sys.stderr, flush=True)

    rows = run_agreement(configs, status)
    argv = sys.argv[1:]
    command = "mmt " + " ".join(shlex.quote(a) for a in argv)
    csv_path, md_path = write_agreement(rows, Path(args.out), command)
    print(md_path.read_text())
    print(f"wrote {csv_path} and {md_path}")
    return 0


def run_latency(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from mmt.experiments.report import (
        read_csv,
        write_csv,
        write_example_plots,
        write_report,
        write_summary_plots,
    )
    from mmt.experiments.sweep import default_jobs, run_sweep, sweep_configs
    from mmt.experiments.trial import DEMO_SCENE, MODES, TrialConfig

    rtts = _floats(args.rtt, "--rtt")
    modes = [m.strip() for m in args.mode.split(",") if m.strip()]
    for m in modes:
        if m not in MODES:
            raise UsageError(f"--mode: {m!r} is not one of {', '.join(MODES)}")
    if args.trials < 1 or args.trials > 1000:
        raise UsageError(f"--trials: must be in [1, 1000], got {args.trials}")
    jobs = args.jobs if args.jobs is not None else default_jobs()
    if jobs < 1:
        raise UsageError(f"--jobs: must be >= 1, got {jobs}")
    profile = None
    if args.profile:
        from services.link.profiles import load_profile

        profile = load_profile(args.profile)
    scene = str(Path(args.scene).resolve()) if args.scene else str(DEMO_SCENE)
    if not Path(scene).is_file():
        raise UsageError(
            f"--scene: no such file {args.scene or 'scenes/demo.yaml'!r} (the default is read "
            "from the repository's scenes/: run from its root or pass --scene FILE)"
        )
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    common = dict(
        duration_s=args.duration,
        deadband=args.deadband,
        profile=profile,
        scene=scene,
        base_seed=args.seed,
    )
    configs = sweep_configs(rtts, modes, args.trials, **common)
    examples: list[TrialConfig] = []
    if not args.no_examples:
        ex = args.example_rtt
        if ex is None:
            under = [r for r in rtts if r <= 1000]
            ex = max(under) if under else min(rtts)
        examples = [TrialConfig(mode=m, rtt_ms=ex, record=True, **common) for m in modes]
    t0 = time.perf_counter()
    bar = tqdm(total=len(configs) + len(examples), unit="run", desc="latency", file=sys.stderr)

    def tick(r) -> None:
        bar.update(1)
        bar.set_postfix_str(f"{r.config.mode} {r.config.rtt_ms:g} ms: {r.wall_s:.1f} s")

    try:
        results = run_sweep(configs, jobs=jobs, dask=args.dask, progress=tick)
        ex_results = run_sweep(examples, jobs=jobs, dask=args.dask, progress=tick)
    finally:
        bar.close()
    wall = time.perf_counter() - t0
    write_csv(results, out / "results.csv")
    rows = read_csv(out / "results.csv")
    plots = write_summary_plots(rows, out)
    if ex_results:
        plots = write_example_plots(ex_results, out) + plots
    walls = sorted(r.wall_s for r in results)
    median_wall = walls[len(walls) // 2]
    argv = sys.argv[1:]
    if argv[:2] == ["experiment", "latency"]:
        command = "mmt " + " ".join(shlex.quote(a) for a in argv)
    else:  # called in-process (tests)
        command = f"mmt experiment latency --rtt {args.rtt} --mode {args.mode} ..."
    notes = [
        f"{len(results)} runs of {args.duration:g} s virtual time in {wall:.0f} s wall "
        f"({'dask ' + args.dask if args.dask else f'{jobs} local processes'}); "
        f"median {median_wall:.2f} s wall per run "
        f"({args.duration / median_wall:.2f}x real time).",
        f"Link: {profile.name + ' shape' if profile else 'constant delay, no loss'}, "
        f"each direction RTT/2; deadband {args.deadband:g}; base seed {args.seed}.",
    ]
    write_report(rows, out, command, plots, notes)
    print(f"wrote {out / 'results.csv'}, {out / 'report.md'} and {len(plots)} plots")
    return 0
