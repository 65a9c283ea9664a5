"""``mmt bench haptics``: proxy-rendering compute time vs mesh size, and loop lateness.

1. **Compute** - a simulated hand strokes across a sphere (radius 25 mm,
   force shading on) meshed at 1k, 10k, 100k and 1M triangles; every tick's
   ``ProxyRenderer.step`` is timed (virtual-time simulation, real-time
   measurement of the step only). Two strokes: across the *side* (equator),
   where the mesh has its typical density, and over the *pole*, where the
   global-spacing grid converges and triangles are ~10x denser and thinner.
   Ratios are against the 1k row of the same stroke.
2. **Loop** - the real haptic process (own process, absolute deadlines,
   sleep + 150 us spin, gc off, SCHED_FIFO / pinning / mlockall when
   permitted) renders the 100k mesh for ``--loop-seconds`` while this process
   drains its state ring and a worker process tessellates continuously; the
   same run then measures plain sleep-only pacing (no spin, no real-time
   settings) as the baseline.

Targets (issue 5): compute p99 <= 25 us at 100k and <= 50 us at 1M
triangles; <= 0.1 % of ticks more than 100 us late over 60 s on an
otherwise idle core.
"""

from __future__ import annotations

import argparse
import multiprocessing
import os
import sys
import time

import numpy as np

from mmt.bench import BenchResult, Column

HELP = "haptic proxy compute time vs mesh size (1k-1M) and 1 kHz loop lateness"

#: sphere triangles ~= 20.8 / eps for the global method (measured on this tessellator)
TRIANGLES_PER_INVERSE_EPS = 20.8
SIZES = (1_000, 10_000, 100_000, 1_000_000)
RADIUS_M = 0.025
PROXY_RADIUS = 0.001


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--loop-seconds",
        type=float,
        default=60.0,
        help="duration of the real-time loop run (default 60)",
    )
    parser.add_argument(
        "--baseline-seconds",
        type=float,
        default=None,
        help="duration of the sleep-only baseline (default: --loop-seconds)",
    )
    parser.add_argument(
        "--sizes",
        default=",".join(str(s) for s in SIZES),
        help="triangle counts for the compute rows (comma separated)",
    )
    parser.add_argument("--rate", type=float, default=1000.0, help="loop rate, Hz")
    parser.add_argument(
        "--no-load", action="store_true", help="no tessellating worker process during the loop runs"
    )
    parser.add_argument("--skip-loop", action="store_true", help="compute rows only")


def _progress(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def sphere_world(triangles: int):
    from operator_client.world import Material, World
    from tessellator import sphere, tessellate

    eps = TRIANGLES_PER_INVERSE_EPS / triangles
    mesh = tessellate(sphere(), eps, method="global", max_triangles=4 * triangles)
    world = World.from_meshes([mesh], Material(800.0, 0.5, 0.2, 0.15, True), metres=RADIUS_M)
    return world, mesh


#: where the compute strokes run: across the side (equator), and over the pole
STROKE_PATHS = {
    "side": {"point": [RADIUS_M, 0.0, 0.0], "normal": [1, 0, 0], "direction": [0, 1, 0]},
    "pole": {"point": [0.0, 0.0, RADIUS_M], "normal": [0, 0, 1], "direction": [1, 0, 0]},
}


def stroke_args(path: str = "side") -> dict:
    """Scripted stroke (metres): 30 mm across the sphere, 6 mm intended depth, 50 mm/s."""
    if path == "torus-saddle":
        return dict(TORUS_SADDLE)
    return {**STROKE_PATHS[path], "length": 0.03, "depth": 0.006, "speed": 0.05}


#: torus (major 25 mm, tube 12.5 mm): a 10 mm stroke along the inner, saddle-shaped equator
TORUS_SADDLE = {
    "point": [RADIUS_M - 0.5 * RADIUS_M, 0.0, 0.0],
    "normal": [-1, 0, 0],
    "direction": [0, 1, 0],
    "length": 0.01,
    "depth": 0.004,
    "speed": 0.05,
}
#: torus triangles ~= 29.4 / eps for the global method (measured: 14,688 at eps 0.002)
TORUS_TRIANGLES_PER_INVERSE_EPS = 29.4


def torus_world(triangles: int):
    from operator_client.world import Material, World
    from tessellator import tessellate, torus

    eps = TORUS_TRIANGLES_PER_INVERSE_EPS / triangles
    mesh = tessellate(torus(), eps, method="global", max_triangles=4 * triangles)
    world = World.from_meshes([mesh], Material(800.0, 0.5, 0.2, 0.15, True), metres=RADIUS_M)
    return world, mesh


def compute_row(world, mesh, path: str, build: float) -> dict:
    from operator_client.devices.sim import SimDevice, stroke
    from operator_client.proxy import IO_TESTS, ProxyRenderer

    renderer = ProxyRenderer(world, PROXY_RADIUS)
    script = stroke(**stroke_args(path))
    device = SimDevice(script, dt=0.001, seed=1)
    clock = time.perf_counter_ns
    renderer.step(device.read().position, 0.001)  # load the kernels
    ticks = int(script.duration * 1000)
    times = np.empty(ticks)
    contact = np.zeros(ticks, bool)
    tests = np.empty(ticks)
    for i in range(ticks):
        state = device.read()
        start = clock()
        force = renderer.step(state.position, 0.001, state.velocity)
        times[i] = clock() - start
        force = force.copy()
        device.set_force(force)
        contact[i] = renderer.in_contact
        tests[i] = renderer.io[IO_TESTS]
    us = times / 1e3
    return {
        "run": f"compute {path}",
        "path": path,
        "stroke": path,
        "triangles": int(mesh.triangles),
        "eps": float(mesh.stats["eps"]),
        "ticks": ticks,
        "compute_p50_us": float(np.percentile(us, 50)),
        "compute_p99_us": float(np.percentile(us, 99)),
        "compute_max_us": float(us.max()),
        "contact_fraction": float(contact.mean()),
        "tests_p99": float(np.percentile(tests, 99)),
        "build_s": build,
    }


def _load_worker(stop_at: float, cpus: list[int]) -> None:  # pragma: no cover - subprocess
    """Keep a CPU busy the way the client's other work would: tessellation."""
    try:
        os.sched_setaffinity(0, set(cpus))
    except (AttributeError, OSError):
        pass
    from tessellator import sphere, tessellate

    while time.time() < stop_at:
        tessellate(sphere(), 0.002, method="global")


def loop_row(
    label: str,
    world,
    triangles: int,
    seconds: float,
    rate: float,
    realtime: bool,
    spin: bool,
    load: bool,
) -> dict:
    from operator_client.devices.sim import SimConfig
    from operator_client.loop import LoopConfig
    from operator_client.metrics import summarize
    from operator_client.session import HapticSession

    loop = LoopConfig(
        rate_hz=rate, duration_s=seconds, realtime=realtime, spin_s=150e-6 if spin else 0.0
    )
    device = SimConfig("strokes", stroke_args("side"), seed=1)
    session = HapticSession(
        world, PROXY_RADIUS, device, loop, log=lambda msg: _progress(f"  {label}: {msg}")
    )
    ctx = multiprocessing.get_context("spawn")
    workers = []

    def start_load(s: HapticSession) -> None:
        if load and not workers:
            ncpu = os.cpu_count() or 1
            others = list(range(max(ncpu - 1, 1)))
            w = ctx.Process(target=_load_worker, args=(time.time() + seconds, others), daemon=True)
            w.start()
            workers.append(w)

    def progress(s: HapticSession, new_rows, elapsed: float) -> None:
        t = summarize(s.ticks.rows)
        _progress(
            f"  {label}: {elapsed:5.1f} s, {t['ticks']} ticks, "
            f"late p99 {t['lateness_us_p99']:.1f} us, "
            f">100us {100 * t['late_over_100us_fraction']:.3f}%"
        )

    try:
        s = session.run(start_load, report_every_s=5.0, on_report=progress)
    finally:
        for w in workers:
            w.terminate()
            w.join()
    return {
        "run": label,
        "triangles": world.objects[0].geometry.triangles,
        "ticks": s["ticks"],
        "compute_p50_us": s["compute_us_p50"],
        "compute_p99_us": s["compute_us_p99"],
        "compute_max_us": s["compute_us_max"],
        "lateness_p50_us": s["lateness_us_p50"],
        "lateness_p99_us": s["lateness_us_p99"],
        "lateness_p99_9_us": s["lateness_us_p99_9"],
        "lateness_max_us": s["lateness_us_max"],
        "late_over_100us_fraction": s["late_over_100us_fraction"],
        "missed": s["missed_deadlines"],
        "contact_fraction": s["contact_fraction"],
        "realtime": session.realtime_status,
    }


def _demo_scene_loop_parts(scene_path: str):
    """The README demo's world, scripted sim hand and renderer, as both demo-tick rows
    use them. Returns ``(world, device, renderer)``."""
    from operator_client.client import OperatorClient, script_target
    from operator_client.devices.sim import SimDevice, strokes
    from operator_client.model_source import LocalTessellation
    from operator_client.proxy import ProxyRenderer
    from protocol.scene import load_scene

    scene = load_scene(scene_path)
    world = OperatorClient(scene, LocalTessellation(), log=lambda m: None).load_meshes()
    target = script_target(world, scene.index("sphere"))
    device = SimDevice(strokes(**target), seed=1)
    return world, device, ProxyRenderer(world, scene.tool.radius_m)


def demo_tick_row(ticks: int = 5000, scene_path: str = "scenes/demo.yaml") -> dict:
    """The whole loop tick (device read, renderer + blend, passivity, safety, state row)
    on the README's demo scene, in this process and virtual time, timed per tick, back
    to back; preloaded, GC off and pinned / SCHED_FIFO where permitted, like the haptic
    process (the scheduler pausing an unpinned process is not the tick's cost)."""
    import gc

    from operator_client.blend import ModelUpdater
    from operator_client.loop import HapticLoop, LoopConfig
    from operator_client.safety import SafetyFilter

    world, device, renderer = _demo_scene_loop_parts(scene_path)
    loop = HapticLoop(device, ModelUpdater(renderer), SafetyFilter(), LoopConfig(realtime=False))
    loop.preload()
    clock = time.perf_counter_ns
    for _ in range(200):  # the first ticks' caches
        loop.tick()
        loop.fill_row(0.0, 0.0, 0)
    times = np.empty(ticks)
    contact = np.zeros(ticks, bool)
    gc.collect()
    gc.disable()
    restore = _realtime_for_a_while()
    try:
        for i in range(ticks):
            start = clock()
            loop.tick()
            loop.fill_row(0.0, 0.0, 0)
            times[i] = clock() - start
            contact[i] = renderer.in_contact
    finally:
        restore()
        gc.enable()
    us = times / 1e3
    return {
        "run": "demo tick",
        "path": "demo-tick",
        "stroke": "demo-tick",
        "triangles": int(sum(o.geometry.triangles for o in world.objects if o.geometry)),
        "ticks": ticks,
        "compute_p50_us": float(np.percentile(us, 50)),
        "compute_p99_us": float(np.percentile(us, 99)),
        "compute_max_us": float(us.max()),
        "contact_fraction": float(contact.mean()),
    }


def _realtime_for_a_while():
    """The haptic process's pinning and SCHED_FIFO for this process, where permitted (no
    mlockall: this process holds the big meshes); returns the function that undoes it."""
    undo = []
    try:
        affinity = os.sched_getaffinity(0)
        os.sched_setaffinity(0, {(os.cpu_count() or 1) - 1})
        undo.append(lambda: os.sched_setaffinity(0, affinity))
    except (AttributeError, OSError):
        pass
    try:
        policy, param = os.sched_getscheduler(0), os.sched_getparam(0)
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(80))
        undo.append(lambda: os.sched_setscheduler(0, policy, param))
    except (AttributeError, OSError):
        pass

    def restore() -> None:
        for step in reversed(undo):
            try:
                step()
            except OSError:
                pass

    return restore


def demo_tick_paced_row(
    ticks: int = 5000, scene_path: str = "scenes/demo.yaml", warm: bool = True
) -> dict:
    """The demo-scene tick as the loop runs it: paced at 1 kHz (sleep + 150 us spin,
    absolute deadlines; this process, pinned and SCHED_FIFO where permitted like the haptic
    process, no mlockall), timed by the loop itself
    (wake-up to force out, the ``compute_us`` of ``ticks.csv``). Between paced ticks other
    processes evict the tick's code and data from the caches, so this is slower than the
    back-to-back ``demo-tick`` row unless the loop warms them in its spin
    (``LoopConfig.warm``)."""
    import gc

    from operator_client.blend import ModelUpdater
    from operator_client.loop import HapticLoop, LoopConfig, Pacer
    from operator_client.safety import SafetyFilter

    world, device, renderer = _demo_scene_loop_parts(scene_path)
    compute = np.empty(ticks)
    contact = np.zeros(ticks, bool)

    def record(row: np.ndarray) -> None:
        i = int(row["tick"]) - 1
        compute[i] = row["compute_us"]
        contact[i] = row["contacts"] > 0

    loop = HapticLoop(
        device,
        ModelUpdater(renderer),
        SafetyFilter(),
        LoopConfig(realtime=False, warm=warm),
        record=record,
    )
    loop.preload()
    gc.collect()
    gc.disable()
    restore = _realtime_for_a_while()
    try:
        loop.run(Pacer(1_000_000, 150_000), ticks)
    finally:
        restore()
        gc.enable()
    return {
        "run": "demo tick, 1 kHz" + ("" if warm else " (no warming)"),
        "path": "demo-tick-paced" if warm else "demo-tick-paced-cold",
        "stroke": "demo-tick-paced" if warm else "demo-tick-paced-cold",
        "triangles": int(sum(o.geometry.triangles for o in world.objects if o.geometry)),
        "ticks": ticks,
        "compute_p50_us": float(np.percentile(compute, 50)),
        "compute_p99_us": float(np.percentile(compute, 99)),
        "compute_max_us": float(compute.max()),
        "contact_fraction": float(contact.mean()),
    }


#: The compiled reference loop: the haptic loop's pacing (absolute deadlines, sleep to
#: deadline - spin, then spin) and real-time settings, with no work in the tick.
REFERENCE_C = r"""
#define _GNU_SOURCE
#include <sched.h>
#include <stdio.h>
#include <stdlib.h>
#include <sys/mman.h>
#include <sys/prctl.h>
#include <time.h>
static long long now(void) { struct timespec t; clock_gettime(CLOCK_MONOTONIC, &t);
  return t.tv_sec * 1000000000LL + t.tv_nsec; }
static int cmp(const void *a, const void *b) { long long x = *(const long long *)a,
  y = *(const long long *)b; return (x > y) - (x < y); }
int main(int argc, char **argv) {
  double rate = atof(argv[1]), seconds = atof(argv[2]); long long spin = atoll(argv[3]);
  int cpu = atoi(argv[4]); long long period = (long long)(1e9 / rate + 0.5);
  long n = (long)(seconds * rate); long long *late = malloc(sizeof(long long) * n);
  cpu_set_t set; CPU_ZERO(&set); CPU_SET(cpu, &set); sched_setaffinity(0, sizeof set, &set);
  struct sched_param sp = {80}; int rt = sched_setscheduler(0, SCHED_FIFO, &sp) == 0;
  mlockall(MCL_CURRENT); prctl(PR_SET_TIMERSLACK, 1, 0, 0, 0);
  long long deadline = now() + period; long over = 0, missed = 0;
  for (long i = 0; i < n; i++) {
    long long wake = deadline - spin;
    if (wake > now()) { struct timespec t = {wake / 1000000000LL, wake % 1000000000LL};
      clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &t, NULL); }
    while (now() < deadline) {}
    late[i] = now() - deadline; if (late[i] > 100000) over++;
    deadline += period; long long t = now();
    if (t >= deadline) { long long k = (t - deadline) / period + 1; deadline += k * period;
      missed += k; }
  }
  qsort(late, n, sizeof(long long), cmp);
  printf("%ld %ld %ld %.3f %.3f %.3f %d\n", n, over, missed, late[n / 2] / 1e3,
         late[(long)(0.99 * (n - 1))] / 1e3, late[n - 1] / 1e3, rt);
  return 0;
}
"""


def reference_loop_row(seconds: float, rate: float, load: bool) -> dict | None:
    """Run :data:`REFERENCE_C` (compiled with cc -O2) beside the same load; None without a
    compiler."""
    import shutil
    import subprocess
    import tempfile

    cc = shutil.which("cc") or shutil.which("gcc")
    if cc is None:
        return None
    with tempfile.TemporaryDirectory() as tmp:
        src, exe = os.path.join(tmp, "ref.c"), os.path.join(tmp, "ref")
        with open(src, "w") as fh:
            fh.write(REFERENCE_C)
        built = subprocess.run([cc, "-O2", "-o", exe, src], capture_output=True, text=True)
        if built.returncode != 0:
            _progress(f"reference loop: {cc} failed: {built.stderr.strip()[:200]}")
            return None
        ncpu = os.cpu_count() or 1
        workers = []
        if load:
            ctx = multiprocessing.get_context("spawn")
            others = list(range(max(ncpu - 1, 1)))
            w = ctx.Process(target=_load_worker, args=(time.time() + seconds, others), daemon=True)
            w.start()
            workers.append(w)
        try:
            res = subprocess.run(
                [exe, str(rate), str(seconds), "150000", str(ncpu - 1)],
                capture_output=True,
                text=True,
                timeout=seconds + 60,
            )
        finally:
            for w in workers:
                w.terminate()
                w.join()
    n, over, missed, p50, p99, mx, rt = res.stdout.split()
    return {
        "run": "loop reference (C)",
        "ticks": int(n),
        "lateness_p50_us": float(p50),
        "lateness_p99_us": float(p99),
        "lateness_max_us": float(mx),
        "late_over_100us_fraction": int(over) / max(int(n), 1),
        "missed": int(missed),
        "realtime": "SCHED_FIFO 80" if rt == "1" else "SCHED_OTHER",
    }


def run(args: argparse.Namespace) -> BenchResult:
    from mmt.errors import UsageError

    try:
        sizes = [int(x) for x in args.sizes.split(",") if x.strip()]
    except ValueError:
        raise UsageError(f"--sizes: comma-separated integers, got {args.sizes!r}") from None
    if not sizes or min(sizes) < 100 or max(sizes) > 5_000_000:
        raise UsageError("--sizes: triangle counts between 100 and 5,000,000")
    if not 0 < args.rate <= 4000:
        raise UsageError(f"--rate: must be in (0, 4000] Hz, got {args.rate:g}")
    if not args.loop_seconds > 0:
        raise UsageError("--loop-seconds: must be > 0")
    baseline_s = args.baseline_seconds if args.baseline_seconds is not None else args.loop_seconds
    if not baseline_s > 0:
        raise UsageError("--baseline-seconds: must be > 0")

    rows = []
    for n in sizes:
        _progress(f"compute: sphere with ~{n:,} triangles ...")
        t0 = time.perf_counter()
        world, mesh = sphere_world(n)
        build = time.perf_counter() - t0
        for path in STROKE_PATHS:
            row = compute_row(world, mesh, path, build)
            _progress(
                f"  {row['triangles']:,} triangles, {path}: p50 {row['compute_p50_us']:.1f} us, "
                f"p99 {row['compute_p99_us']:.1f} us, max {row['compute_max_us']:.0f} us"
            )
            rows.append(row)
        del world, mesh
        _progress(f"compute: torus with ~{n:,} triangles ...")
        t0 = time.perf_counter()
        world, mesh = torus_world(n)
        row = compute_row(world, mesh, "torus-saddle", time.perf_counter() - t0)
        _progress(
            f"  {row['triangles']:,} triangles, torus-saddle: p50 {row['compute_p50_us']:.1f} us,"
            f" p99 {row['compute_p99_us']:.1f} us, max {row['compute_max_us']:.0f} us"
        )
        rows.append(row)
        del world, mesh
    rows.append(demo_tick_row())
    _progress(
        f"demo-tick: whole tick p50 {rows[-1]['compute_p50_us']:.1f} us, "
        f"p99 {rows[-1]['compute_p99_us']:.1f} us"
    )
    for warm in (True, False):
        rows.append(demo_tick_paced_row(warm=warm))
        _progress(
            f"{rows[-1]['stroke']}: whole tick at 1 kHz p50 {rows[-1]['compute_p50_us']:.1f} us,"
            f" p99 {rows[-1]['compute_p99_us']:.1f} us"
        )
    for path in (*STROKE_PATHS, "torus-saddle"):
        mine = [r for r in rows if r.get("path") == path]
        for row in mine:
            row["p50_ratio"] = row["compute_p50_us"] / mine[0]["compute_p50_us"]
            row["p99_ratio"] = row["compute_p99_us"] / mine[0]["compute_p99_us"]
    order = {
        "side": 0,
        "pole": 1,
        "torus-saddle": 2,
        "demo-tick": 3,
        "demo-tick-paced": 4,
        "demo-tick-paced-cold": 5,
    }
    rows.sort(key=lambda r: (order[r["path"]], r["triangles"]))
    notes = [
        f"compute: {rows[0]['ticks']} ticks of a scripted stroke (sim hand, 6 mm intended depth, "
        f"50 mm/s, 30 mm long) across a {1e3 * RADIUS_M:g} mm sphere (global-spacing mesh), "
        f"proxy radius {1e3 * PROXY_RADIUS:g} mm, force shading and friction on; ratios vs the "
        "smallest mesh, same stroke. 'side' crosses the equator, 'pole' the grid's pole.",
    ]
    if not args.skip_loop:
        n_loop = 100_000 if 100_000 in sizes else sizes[-1]
        world, _ = sphere_world(n_loop)
        load = not args.no_load
        _progress(
            f"loop: {args.loop_seconds:g} s at {args.rate:g} Hz (hybrid sleep+spin, "
            f"real-time settings){' with a tessellating worker' if load else ''} ..."
        )
        hybrid = loop_row(
            "loop hybrid", world, n_loop, args.loop_seconds, args.rate, True, True, load
        )
        isolated = None
        if load:
            _progress(f"loop: {args.loop_seconds:g} s hybrid, isolated (no worker) ...")
            isolated = loop_row(
                "loop hybrid isolated",
                world,
                n_loop,
                args.loop_seconds,
                args.rate,
                True,
                True,
                False,
            )
            hybrid["compute_p99_ratio_to_isolated"] = hybrid["compute_p99_us"] / max(
                isolated["compute_p99_us"], 1e-9
            )
            verdict = "met" if hybrid["compute_p99_ratio_to_isolated"] <= 2.0 else "NOT met"
            notes.append(
                f"compute beside a tessellating worker vs isolated (same run): p99 "
                f"{hybrid['compute_p99_us']:.1f} vs {isolated['compute_p99_us']:.1f} us, "
                f"{hybrid['compute_p99_ratio_to_isolated']:.2f}x (goal <= 2x: {verdict})."
            )
        _progress(f"loop: {baseline_s:g} s baseline, plain sleep to the deadline ...")
        plain = loop_row(
            "loop sleep-only", world, n_loop, baseline_s, args.rate, False, False, load
        )
        _progress(f"loop: {args.loop_seconds:g} s compiled reference loop (C), same pacing ...")
        reference = reference_loop_row(args.loop_seconds, args.rate, load)
        for row in (hybrid, plain):
            row["p99_ratio"] = row["lateness_p99_us"] / max(plain["lateness_p99_us"], 1e-9)
        rows += [hybrid, plain] + ([isolated] if isolated is not None else [])
        if reference is not None:
            rows.append(reference)
            ref = max(reference["late_over_100us_fraction"], 1.0 / max(reference["ticks"], 1))
            for row in (hybrid, plain):
                row["late_ratio_to_reference"] = row["late_over_100us_fraction"] / ref
            verdict = "met" if hybrid["late_ratio_to_reference"] <= 1.5 else "NOT met"
            notes.append(
                f"loop vs compiled reference (C, same pacing, same load): "
                f"{hybrid['late_ratio_to_reference']:.2f}x the reference's late fraction "
                f"(goal <= 1.5x: {verdict}); the reference's fraction is floored at 1 tick."
            )
        else:
            notes.append("no working C compiler: the compiled reference loop was skipped.")
        notes.append(
            f"loop: real haptic process, sim hand stroking the {n_loop:,}-triangle "
            f"sphere back and forth (side); hybrid realtime status: {hybrid['realtime']}; "
            "lateness ratio vs the sleep-only row (same run). Load: "
            + ("a worker process tessellating on the other CPU(s)." if load else "none.")
        )
        verdict = "met" if hybrid["late_over_100us_fraction"] <= 0.001 else "NOT met"
        notes.append(
            f"target <= 0.1% of ticks > 100 us late: {verdict} "
            f"({100 * hybrid['late_over_100us_fraction']:.3f}% over "
            f"{hybrid['ticks']} ticks)."
        )
    for path in (*STROKE_PATHS, "torus-saddle"):
        by_size = {r["triangles"]: r for r in rows if r.get("path") == path}
        for target, limit in ((100_000, 25.0), (1_000_000, 50.0)):
            near = [r for n, r in by_size.items() if 0.7 * target <= n <= 1.5 * target]
            if near:
                r = near[0]
                verdict = "met" if r["compute_p99_us"] <= limit else "NOT met"
                notes.append(
                    f"target compute p99 <= {limit:g} us at {target:,} ({path}): {verdict} "
                    f"({r['compute_p99_us']:.1f} us at {r['triangles']:,})."
                )
    for r in rows:
        if r.get("path") in ("demo-tick", "demo-tick-paced"):
            verdict = "met" if r["compute_p99_us"] <= 50.0 else "NOT met"
            notes.append(
                f"target whole demo-scene tick p99 <= 50 us ({r['stroke']}): {verdict} "
                f"({r['compute_p99_us']:.1f} us; the haptic process's own figure is "
                "`mmt operator --device sim --scene scenes/demo.yaml`'s compute p99)."
            )
    notes.append("Shared, noisy machine: quote medians/ratios from one run, not absolutes.")
    columns = [
        Column("run", "run"),
        Column("stroke", "stroke"),
        Column("triangles", "triangles", "{:,}"),
        Column("compute_p50_us", "compute p50 us", "{:.1f}"),
        Column("compute_p99_us", "compute p99 us", "{:.1f}"),
        Column("compute_max_us", "compute max us", "{:.0f}"),
        Column("p50_ratio", "p50 x", "{:.2f}"),
        Column("lateness_p50_us", "late p50 us", "{:.1f}"),
        Column("lateness_p99_us", "late p99 us", "{:.1f}"),
        Column("lateness_p99_9_us", "late p99.9 us", "{:.0f}"),
        Column("lateness_max_us", "late max us", "{:.0f}"),
        Column("late_over_100us_fraction", ">100us late", "{:.4%}"),
        Column("missed", "missed"),
        Column("p99_ratio", "p99 x", "{:.3f}"),
        Column("late_ratio_to_reference", "late x ref", "{:.2f}"),
        Column("compute_p99_ratio_to_isolated", "p99 x isolated", "{:.2f}"),
        Column("contact_fraction", "contact", "{:.0%}"),
    ]
    return BenchResult("Haptic rendering and loop timing", columns, rows, notes)
