"""Virtual time against real time: the same trials both ways, their force RMSEs compared.

:func:`run_agreement` runs each :class:`TrialConfig` first in virtual time
(:func:`run_trial`, which also warms this process's caches for the real-time
operator) and then in real time (:func:`run_realtime_trial`), one at a time (a
real-time run needs the cores to itself), and returns one row per config with
both runs' ``force_rmse_n`` / ``force_rmse_converged_n``, their relative
differences ``|real - virtual| / virtual`` and the real run's timing figures
(``rt_*``, see :mod:`mmt.experiments.realtime`).
"""

from __future__ import annotations

import csv
import math
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from mmt.experiments.realtime import run_realtime_trial
from mmt.experiments.trial import TrialConfig, TrialResult, run_trial

COMPARED = ("force_rmse_n", "force_rmse_converged_n")
#: the issue's target: virtual and real time agree on force RMSE within this fraction
AGREEMENT_TOLERANCE = 0.10
TIMING = (
    "rt_late_p50_ms",
    "rt_late_p99_ms",
    "rt_late_ticks_frac",
    "rt_echo_ms_p50",
    "rt_site_overruns",
    "rt_relay_late_p99_ms",
)


def relative_difference(real: float, virtual: float) -> float:
    """``|real - virtual| / |virtual|`` (NaN if either is NaN or virtual is 0)."""
    if not (math.isfinite(real) and math.isfinite(virtual)) or virtual == 0:
        return math.nan
    return abs(real - virtual) / abs(virtual)


def agreement_row(virtual: TrialResult, real: TrialResult) -> dict[str, Any]:
    """One comparison row (see the module docstring)."""
    cfg = virtual.config
    row: dict[str, Any] = {"mode": cfg.mode, "rtt_ms": cfg.rtt_ms, "duration_s": cfg.duration_s}
    for k in COMPARED:
        v, r = float(virtual.metrics[k]), float(real.metrics[k])
        row[f"virtual_{k}"] = v
        row[f"real_{k}"] = r
        row[f"rel_diff_{k}"] = relative_difference(r, v)
    row["virtual_stable"] = virtual.metrics["stable"]
    row["real_stable"] = real.metrics["stable"]
    row["virtual_energy_j"] = virtual.metrics["energy_generated_j"]
    row["real_energy_j"] = real.metrics["energy_generated_j"]
    for k in TIMING:
        row[k] = real.metrics[k]
    return row


def run_agreement(
    configs: Sequence[TrialConfig],
    progress: Callable[[str], None] | None = None,
) -> list[dict[str, Any]]:
    """Each config virtual, then real time; one :func:`agreement_row` each."""
    rows = []
    for cfg in configs:
        if progress:
            progress(f"{cfg.mode} {cfg.rtt_ms:g} ms: virtual")
        virtual = run_trial(cfg)
        if progress:
            progress(f"{cfg.mode} {cfg.rtt_ms:g} ms: real time ({cfg.duration_s:g} s)")
        real = run_realtime_trial(cfg)
        rows.append(agreement_row(virtual, real))
    return rows


def write_agreement(rows: list[dict[str, Any]], out: Path, command: str) -> tuple[Path, Path]:
    """``agreement.csv`` and ``agreement.md`` (a table) in ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    csv_path, md_path = out / "agreement.csv", out / "agreement.md"
    with csv_path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)

    def pct(x: float) -> str:
        return "n/a" if not math.isfinite(x) else f"{100 * x:.1f} %"

    lines = [
        "# Virtual time vs real time",
        "",
        f"Command: `{command}`",
        "",
        "Force RMSE (N) of the same trial run in virtual time and in real time (site server,"
        " link relay and paced operator as separate processes over ZeroMQ); target: within"
        f" {pct(AGREEMENT_TOLERANCE)}. Lateness: operator tick start minus its deadline.",
        "",
        "| mode | RTT ms | RMSE virtual | RMSE real | diff | converged virtual | converged real"
        " | diff | late p50/p99 ms | ticks > 1 ms late | echo RTT ms | site overruns |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        lines.append(
            f"| {r['mode']} | {r['rtt_ms']:g} | {r['virtual_force_rmse_n']:.4f} | "
            f"{r['real_force_rmse_n']:.4f} | {pct(r['rel_diff_force_rmse_n'])} | "
            f"{r['virtual_force_rmse_converged_n']:.4f} | {r['real_force_rmse_converged_n']:.4f}"
            f" | {pct(r['rel_diff_force_rmse_converged_n'])} | {r['rt_late_p50_ms']:.2f}/"
            f"{r['rt_late_p99_ms']:.1f} | {pct(r['rt_late_ticks_frac'])} | "
            f"{r['rt_echo_ms_p50']:.0f} | "
            f"{r['rt_site_overruns']:g} |"
        )
    md_path.write_text("\n".join(lines) + "\n")
    return csv_path, md_path
