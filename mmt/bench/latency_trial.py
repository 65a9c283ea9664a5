"""``mmt bench latency-trial``: how much faster than real time a virtual-time trial runs.

For each mode, one standard latency trial (:func:`mmt.experiments.trial.run_trial`,
demo scene, ``--duration`` s of virtual time at ``--rtt`` ms) after a 1 s warm-up
trial that builds the per-process caches (the site's meshes, the operator's
tessellations, numba). Measured: CPU time of this thread (``time.thread_time``: a
shared machine's preemption is not counted) and wall time; the ratio is virtual
seconds per CPU second (target: >= 10, i.e. a 20 s trial in <= 2 s).

Baseline, measured in the same run: the remote site's simulation core alone
(``RemoteSite.step`` tick by tick for the same virtual time, robot held still) -
the floor the site sets under every trial.
"""

from __future__ import annotations

import argparse
import copy
import time

from mmt.bench import BenchResult, Column

HELP = "latency experiment: virtual-time trial speed per mode vs real time (and the site alone)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--duration", type=float, default=20.0, help="virtual seconds (default 20)")
    parser.add_argument("--rtt", type=float, default=100.0, help="round trip, ms (default 100)")
    parser.add_argument("--modes", default="direct,tdpa,mmt", help="modes (default all three)")


def run(args: argparse.Namespace) -> BenchResult:
    from mmt.experiments.trial import DEMO_SCENE, TrialConfig, _site_template, run_trial

    scene = str(DEMO_SCENE)
    rows = []
    n = int(round(args.duration / 0.001))
    warm = copy.deepcopy(_site_template(scene))
    for _ in range(1000):  # warm-up: loads (or compiles) the site's kernels, like the trials'
        warm.step(0.001)
    site = copy.deepcopy(_site_template(scene))
    c0, w0 = time.thread_time(), time.perf_counter()
    for _ in range(n):
        site.step(0.001)
    cpu, wall = time.thread_time() - c0, time.perf_counter() - w0
    rows.append(
        {
            "case": "site core alone (baseline)",
            "virtual_s": args.duration,
            "cpu_s": cpu,
            "wall_s": wall,
            "x_real_time": args.duration / cpu,
            "us_per_tick": cpu / n * 1e6,
        }
    )
    for mode in [m.strip() for m in args.modes.split(",") if m.strip()]:
        run_trial(TrialConfig(mode, args.rtt, duration_s=1.0, scene=scene))  # warm-up
        c0, w0 = time.thread_time(), time.perf_counter()
        run_trial(TrialConfig(mode, args.rtt, duration_s=args.duration, scene=scene))
        cpu, wall = time.thread_time() - c0, time.perf_counter() - w0
        rows.append(
            {
                "case": f"{mode} trial, RTT {args.rtt:g} ms",
                "virtual_s": args.duration,
                "cpu_s": cpu,
                "wall_s": wall,
                "x_real_time": args.duration / cpu,
                "us_per_tick": cpu / n * 1e6,
            }
        )
    base = rows[0]["cpu_s"]
    for r in rows:
        r["vs_site"] = r["cpu_s"] / base
    return BenchResult(
        "Virtual-time latency trial: CPU per trial (target: >= 10x real time)",
        [
            Column("case", "case"),
            Column("virtual_s", "virtual s", "{:.0f}"),
            Column("cpu_s", "CPU s", "{:.2f}"),
            Column("wall_s", "wall s", "{:.2f}"),
            Column("x_real_time", "x real time", "{:.2f}"),
            Column("us_per_tick", "us/tick", "{:.0f}"),
            Column("vs_site", "CPU / site alone", "{:.2f}"),
        ],
        rows,
        [
            "CPU = this thread's time (time.thread_time); demo scene, 1 ms ticks.",
            *(
                f"target {r['case']}: CPU <= duration / 10 = {args.duration / 10:g} s: "
                + ("met" if r["cpu_s"] <= args.duration / 10 else "NOT met")
                + f" ({r['cpu_s']:.2f} s)"
                for r in rows[1:]
            ),
        ],
    )
