"""``mmt bench falcon``: the Falcon driver's cost per tick, its accuracy, and the loop on it.

1. **Per tick** (in this process, ``--ticks`` samples each, timed one by one):
   decoding a reply (stream parser), forward kinematics (warm-started Newton
   on encoder counts of a grip moving on a 20 mm circle at ``--speed`` m/s),
   force to motor words (J^T F), encoding the command, and ``tick`` = all four
   in the order the device runs them. **Baseline** (same run, same inputs):
   the same tick in plain numpy/Python (no numba). Target (issue 14): tick
   p99 <= 20 us, so the driver leaves the haptic loop its budget.
   Also timed: one emulated-Falcon packet (the other half of
   ``--device falcon-emulated``) and a whole ``FalconDevice`` tick on it.
2. **Accuracy**: the FK's error against the true position (the encoder counts
   are exact IK of the truth, so only the solver errs), ours against
   libnifalcon's scheme (gain 0.5, stop at 0.01 rad, its Jacobian), both
   called once per tick on the same moving target.
3. **Operator** (``--operator-seconds``, 0 to skip): ``mmt operator`` on
   ``scenes/demo.yaml`` with the sim hand (baseline) and with
   ``--device falcon-emulated``, the same stroking script, the real haptic
   process; missed deadlines and compute time of both.
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from mmt.bench import BenchResult, Column

HELP = "Falcon driver: codec + kinematics cost per tick (p99 <= 20 us), FK accuracy, demo loop"
TARGET_P99_US = 20.0
ROOT = Path(__file__).resolve().parents[2]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--ticks", type=int, default=20000, help="samples per stage (default 20000)"
    )
    parser.add_argument(
        "--speed", type=float, default=0.2, help="grip speed on the circle, m/s (default 0.2)"
    )
    parser.add_argument(
        "--operator-seconds",
        type=float,
        default=8.0,
        metavar="S",
        help="seconds of each operator run (sim baseline, falcon-emulated); 0 skips (default 8)",
    )


def _progress(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def _stats(ns: np.ndarray) -> dict[str, float]:
    us = ns / 1e3
    return {
        "cost_p50_us": float(np.percentile(us, 50)),
        "cost_p99_us": float(np.percentile(us, 99)),
        "cost_max_us": float(us.max()),
    }


def circle(n: int, speed: float, dt: float = 1e-3) -> np.ndarray:
    """``(n, 3)`` mechanism-frame grip positions on a tilted 20 mm circle at ``speed`` m/s."""
    from operator_client.devices.falcon import kinematics as kin

    t = np.arange(n) * dt
    w = speed / 0.02
    p = np.stack([0.02 * np.cos(w * t), 0.02 * np.sin(w * t), 0.01 * np.sin(0.5 * w * t)], 1)
    return kin.WORKSPACE_CENTRE + p


# -- the numpy baseline (and libnifalcon's FK scheme) -------------------------------------


def np_ik(p: np.ndarray) -> np.ndarray:
    """Leg angles (3, 3) by the same closed form, numpy/Python."""
    from operator_client.devices.falcon import kinematics as k

    u = k.COS_PHI * p[0] + k.SIN_PHI * p[1] - k.R
    v = -k.SIN_PHI * p[0] + k.COS_PHI * p[1] - k.S
    w = p[2]
    t3 = np.arccos((v + k.F) / k.B)
    s3 = np.sin(t3)
    common = w * w + u * u + 2 * k.C * u + k.A**2 + k.C**2 - (k.D + k.E + k.B * s3) ** 2
    l0 = common - 2 * k.A * u - 2 * k.A * k.C
    l1 = -4 * k.A * w
    l2 = common + 2 * k.A * u + 2 * k.A * k.C
    t1 = 2 * np.arctan((-l1 - np.sqrt(l1 * l1 - 4 * l0 * l2)) / (2 * l2))
    t2 = np.arccos((u - k.A * np.cos(t1) + k.C) / (k.D + k.E + k.B * s3))
    return np.stack([t1, t2, t3], 1)


def np_jacobian(angles: np.ndarray, flawed: bool = False) -> np.ndarray:
    """dp/dtheta (3, 3); ``flawed``: libnifalcon's z column (sin^2 t2)."""
    from operator_client.devices.falcon import kinematics as k

    t1, t2, t3 = angles[:, 0], angles[:, 1], angles[:, 2]
    ji = k.A * np.sin(t2 - t1) * np.sin(t3)
    z = np.sin(t2) ** 2 if flawed else np.sin(t2) * np.sin(t3)
    m = (
        np.stack(
            [
                np.cos(t2) * np.sin(t3) * k.COS_PHI - np.cos(t3) * k.SIN_PHI,
                np.cos(t3) * k.COS_PHI + np.cos(t2) * np.sin(t3) * k.SIN_PHI,
                z,
            ],
            1,
        )
        / ji[:, None]
    )
    return np.linalg.inv(m)


def np_fk_newton(theta: np.ndarray, p: np.ndarray, tol: float = 1e-12) -> np.ndarray:
    for _ in range(50):
        a = np_ik(p)
        step = np_jacobian(a) @ (theta - a[:, 0])
        p = p + step
        if np.linalg.norm(step) < tol:
            break
    return p


def libnifalcon_fk(theta: np.ndarray, p: np.ndarray) -> np.ndarray:
    """FalconKinematicStamper::FK: gain 0.5 (halved on overshoot), stop at 0.01 rad, 15 tries."""
    gain, previous = 0.5, 1e4
    for _ in range(15):
        a = np_ik(p)
        delta = theta - a[:, 0]
        p = p + gain * (np_jacobian(a, flawed=True) @ delta)
        error = float(np.linalg.norm(delta))
        if error < 0.01:
            return p
        if error > previous:
            gain /= 2
        previous = error
    return p


def np_encode(words, control: int) -> bytes:
    out = bytearray(b"<")
    for w in words:
        w = max(-4095, min(4095, int(w))) & 0xFFFF
        out += bytes(0x41 + ((w >> (4 * k)) & 0xF) for k in range(4))
    out += bytes([0x41 + control, 0x41]) + b">"
    return bytes(out)


def np_reply(encoders, status: int) -> bytes:
    """A Falcon -> host frame (no clamping: encoder words are full int16)."""
    out = bytearray(b"<")
    for e in encoders:
        out += bytes(0x41 + (((e & 0xFFFF) >> (4 * k)) & 0xF) for k in range(4))
    return bytes(out + bytes([0x41 + status, 0x41]) + b">")


def np_decode(frame: bytes) -> tuple[list[int], int]:
    if len(frame) != 16 or frame[0] != 0x3C or frame[15] != 0x3E:
        raise ValueError("bad frame")
    words = []
    for j in range(3):
        w = 0
        for k in range(4):
            v = frame[1 + 4 * j + k] - 0x41
            if not 0 <= v <= 15:
                raise ValueError("bad nibble")
            w |= v << (4 * k)
        words.append(w - 0x10000 if w >= 0x8000 else w)
    return words, frame[13] - 0x41


# -- measurements ----------------------------------------------------------------------------


def tick_rows(n: int, speed: float) -> tuple[list[dict], dict]:
    from operator_client.devices.falcon import firmware as fw
    from operator_client.devices.falcon import kinematics as kin

    truth = circle(n, speed)
    counts = np.array([kin.angle_to_encoder(kin.inverse_kinematics(p)) for p in truth])
    replies = [np_reply([int(c) for c in cs], 0x70) for cs in counts]
    force = np.array([0.3, -1.2, 2.0])
    parser = fw.ReplyParser()
    frame = np.empty(16, dtype=np.uint8)
    p = truth[0].copy()
    jac = np.empty((3, 3))
    pos = np.empty(3)
    words = np.empty(3, dtype=np.int64)
    # warm up the compiled kernels
    parser.feed(replies[0])
    kin._encoders_to_device(parser.encoders, p, jac, pos, 1e-12, 50)
    kin._device_force_to_words(jac, force, 8.0, words)
    fw._encode_command(0, 0, 0, 3, frame)

    timings = {k: np.empty(n, dtype=np.int64) for k in ("decode", "fk", "force", "encode", "tick")}
    clock = time.perf_counter_ns
    p[:] = truth[0]
    for i in range(n):
        t0 = clock()
        parser.feed(replies[i])
        t1 = clock()
        kin._encoders_to_device(parser.encoders, p, jac, pos, 1e-12, 50)
        t2 = clock()
        kin._device_force_to_words(jac, force, 8.0, words)
        t3 = clock()
        fw._encode_command(int(words[0]), int(words[1]), int(words[2]), 3, frame)
        frame.tobytes()
        t4 = clock()
        timings["decode"][i] = t1 - t0
        timings["fk"][i] = t2 - t1
        timings["force"][i] = t3 - t2
        timings["encode"][i] = t4 - t3
    p[:] = truth[0]
    for i in range(n):  # the whole tick as one unit (no clock reads between the stages)
        t0 = clock()
        parser.feed(replies[i])
        kin._encoders_to_device(parser.encoders, p, jac, pos, 1e-12, 50)
        kin._device_force_to_words(jac, force, 8.0, words)
        fw._encode_command(int(words[0]), int(words[1]), int(words[2]), 3, frame)
        frame.tobytes()
        timings["tick"][i] = clock() - t0
    rows = []
    for stage in ("decode", "fk", "force", "encode", "tick"):
        rows.append({"run": f"driver {stage}", "samples": n, **_stats(timings[stage])})

    # baseline: the same tick in numpy / Python
    m = max(200, n // 10)
    base = np.empty(m, dtype=np.int64)
    p = truth[0].copy()
    mech = kin.DEVICE_FROM_MECHANISM.T @ force
    for i in range(m):
        t0 = clock()
        enc, _ = np_decode(replies[i])
        theta = kin.THETA_OFFSET + np.array(enc) * kin.RAD_PER_COUNT
        p = np_fk_newton(theta, p)
        tau = np_jacobian(np_ik(p)).T @ mech
        w = -10000 * tau
        w *= min(1.0, 4095 / np.abs(w).max())
        np_encode(np.rint(w), 3)
        base[i] = clock() - t0
    rows.append({"run": "baseline tick (numpy)", "samples": m, **_stats(base)})
    for row in rows:
        row["p99_ratio"] = row["cost_p99_us"] / rows[-1]["cost_p99_us"]
        row["p50_ratio"] = row["cost_p50_us"] / rows[-1]["cost_p50_us"]

    # accuracy: exact angles of the moving truth, FK once per tick, warm-started
    theta_all = np.array([kin.inverse_kinematics(q) for q in truth])
    ours, nif = truth[0].copy(), truth[0].copy()
    e_ours, e_nif = [], []
    for i in range(1, min(n, 4000)):
        kin._fk(theta_all[i], ours, jac, 1e-12, 50)
        nif = libnifalcon_fk(theta_all[i], nif)
        e_ours.append(np.linalg.norm(ours - truth[i]))
        e_nif.append(np.linalg.norm(nif - truth[i]))
    accuracy = {
        "fk_error_p99_um": float(np.percentile(e_ours, 99) * 1e6),
        "libnifalcon_fk_error_p99_um": float(np.percentile(e_nif, 99) * 1e6),
    }
    return rows, accuracy


def emulator_rows(n: int) -> list[dict]:
    from operator_client.devices.falcon import firmware as fw
    from operator_client.devices.falcon.device import FalconDevice
    from operator_client.devices.falcon.emulator import EmulatedFalcon, dummy_firmware, homing_then

    blob = dummy_firmware()
    emu = EmulatedFalcon(hand=homing_then(None), firmware=blob)
    dev = FalconDevice(emu, blob, log=None)
    dev.open()
    zero = np.zeros(3)
    while not dev.homed:
        dev.tick()
    clock = time.perf_counter_ns
    packet = np.empty(n, dtype=np.int64)
    frame = fw.encode_command((100, -200, 300), 3)
    for i in range(n):
        t0 = clock()
        emu.write(frame)
        packet[i] = clock() - t0
        emu.read(64, 0.0)
    tick = np.empty(n, dtype=np.int64)
    for i in range(n):
        t0 = clock()
        s = dev.read()
        zero[:] = -50.0 * s.position
        dev.set_force(zero)
        tick[i] = clock() - t0
    return [
        {"run": "emulator packet", "samples": n, **_stats(packet)},
        {"run": "device tick on emulator", "samples": n, **_stats(tick)},
    ]


def operator_row(device: str, seconds: float) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "run"
        argv = [
            sys.executable,
            "-m",
            "mmt.cli",
            "operator",
            "--device",
            device,
            "--scene",
            str(ROOT / "scenes" / "demo.yaml"),
            "--script",
            "strokes",
            "--duration",
            f"{seconds:g}",
            "--out",
            str(out),
        ]
        proc = subprocess.run(argv, capture_output=True, text=True, cwd=ROOT)
        if proc.returncode != 0:
            return {"run": f"operator {device}", "error": proc.stderr.strip()[-300:]}
        s = json.loads((out / "metrics.json").read_text())["summary"]
    return {
        "run": f"operator {device}",
        "samples": s["ticks"],
        "compute_p50_us": s["compute_us_p50"],
        "compute_p99_us": s["compute_us_p99"],
        "lateness_p99_us": s["lateness_us_p99"],
        "missed": s["missed_deadlines"],
    }


def run(args: argparse.Namespace) -> BenchResult:
    from mmt.errors import UsageError

    if not 100 <= args.ticks <= 1_000_000:
        raise UsageError(f"--ticks: must be in 100..1000000, got {args.ticks}")
    if not (math.isfinite(args.speed) and 0 < args.speed <= 1.0):
        raise UsageError(f"--speed: must be in (0, 1] m/s, got {args.speed:g}")
    if not (math.isfinite(args.operator_seconds) and 0 <= args.operator_seconds <= 600):
        raise UsageError("--operator-seconds: must be in [0, 600]")
    _progress(
        f"per tick: {args.ticks} samples per stage (numba kernels) and the numpy baseline ..."
    )
    rows, accuracy = tick_rows(args.ticks, args.speed)
    _progress("emulated Falcon: packet and device tick ...")
    rows += emulator_rows(args.ticks)
    tick = next(r for r in rows if r["run"] == "driver tick")
    notes = [
        f"per tick: {args.ticks} ticks of a grip on a 20 mm circle at {args.speed:g} m/s; "
        "ratios against the numpy baseline tick of the same run. Compare p50: a baseline tick "
        "takes ~0.2 ms, so on a loaded machine ~1% of them catch another process's time "
        "slice, which sets its p99.",
        f"target driver tick p99 <= {TARGET_P99_US:g} us: "
        f"{'met' if tick['cost_p99_us'] <= TARGET_P99_US else 'NOT met'} "
        f"({tick['cost_p99_us']:.1f} us).",
        f"FK error p99 against the truth, once per tick at {args.speed:g} m/s: ours "
        f"{accuracy['fk_error_p99_um']:.2g} um, libnifalcon's scheme "
        f"{accuracy['libnifalcon_fk_error_p99_um']:.1f} um.",
    ]
    for row in rows:
        if row["run"] == "driver tick":
            row.update(accuracy)
    if args.operator_seconds > 0:
        for device in ("sim", "falcon-emulated"):
            _progress(f"operator: {args.operator_seconds:g} s of scenes/demo.yaml on {device} ...")
            rows.append(operator_row(device, args.operator_seconds))
        sim, fal = rows[-2], rows[-1]
        if "error" not in sim and "error" not in fal:
            fal["p99_ratio"] = fal["compute_p99_us"] / max(sim["compute_p99_us"], 1e-9)
            sim["p99_ratio"] = 1.0
            notes.append(
                f"operator: missed deadlines sim {sim['missed']}, falcon-emulated "
                f"{fal['missed']} (target 0); compute p99 ratio falcon-emulated / sim "
                f"{fal['p99_ratio']:.2f}. A baseline that misses too means the machine stalled."
            )
    notes.append("Shared, noisy machine: quote medians/ratios from one run, not absolutes.")
    columns = [
        Column("run", "run"),
        Column("samples", "samples", "{:,}"),
        Column("cost_p50_us", "p50 us", "{:.2f}"),
        Column("cost_p99_us", "p99 us", "{:.2f}"),
        Column("cost_max_us", "max us", "{:.0f}"),
        Column("p50_ratio", "p50 x", "{:.3f}"),
        Column("p99_ratio", "p99 x", "{:.3f}"),
        Column("compute_p50_us", "loop compute p50 us", "{:.1f}"),
        Column("compute_p99_us", "loop compute p99 us", "{:.1f}"),
        Column("lateness_p99_us", "late p99 us", "{:.1f}"),
        Column("missed", "missed"),
    ]
    return BenchResult("mmt bench falcon", columns, rows, notes)
