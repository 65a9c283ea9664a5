"""Outputs of a latency sweep: ``results.csv``, PNG plots and ``report.md``.

Files in the output directory:

* ``results.csv`` - one row per run (:data:`COLUMNS`), sorted by mode, RTT, trial;
  floats written with 9 significant digits, so equal runs give equal files.
* ``example_<mode>_rtt<R>.png`` - one example trial per mode over time: operator vs
  remote position, displayed vs true force, remote penetration, passivity-observer
  energy, packet rates, the operator's model error; ``example_rtt<R>.png`` shows the
  three modes side by side.
* ``summary_<metric>.png`` - each metric against RTT, one line per mode (median over
  trials, band = min..max), and ``summary.png`` with all of them.
* ``report.md`` - the command, the tables (medians per mode and RTT), the targets
  checked against the measured numbers, and the plots.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from mmt.experiments.trial import (
    CONVERGED_STIFFNESS,
    CONVERGED_SURFACE_MM,
    ENERGY_LIMIT_J,
    MODES,
    OSCILLATION_LIMIT_N,
    TrialResult,
)

COLUMNS = (
    "mode",
    "rtt_ms",
    "trial",
    "deadband",
    "stable",
    "force_rmse_n",
    "force_rmse_converged_n",
    "peak_force_n",
    "peak_true_force_n",
    "max_penetration_mm",
    "convergence_s",
    "packets_up_per_s",
    "packets_down_per_s",
    "energy_generated_j",
    "oscillation_first_n",
    "oscillation_last_n",
    "first_remote_contact_s",
    "op_pc_dissipated_j",
    "site_pc_dissipated_j",
    "lost_up",
    "lost_down",
)
SUMMARY_METRICS = (
    ("force_rmse_n", "force RMSE (N)"),
    ("force_rmse_converged_n", "force RMSE after convergence (N)"),
    ("peak_force_n", "peak displayed force (N)"),
    ("max_penetration_mm", "max remote penetration (mm)"),
    ("convergence_s", "model convergence (s)"),
    ("energy_generated_j", "energy generated at the device port (J)"),
    ("packets_up_per_s", "packets up (1/s)"),
    ("packets_down_per_s", "packets down (1/s)"),
)
COLORS = {"direct": "tab:red", "tdpa": "tab:orange", "mmt": "tab:blue"}


def _fmt(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return "nan" if math.isnan(v) else f"{v:.9g}"
    return str(v)


def sorted_rows(results: Sequence[TrialResult]) -> list[dict[str, Any]]:
    order = {m: i for i, m in enumerate(MODES)}
    rows = [r.metrics for r in results]
    return sorted(rows, key=lambda m: (order[m["mode"]], m["rtt_ms"], m["trial"]))


def write_csv(results: Sequence[TrialResult], path: Path) -> None:
    with open(path, "w", newline="") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(COLUMNS)
        for m in sorted_rows(results):
            w.writerow([_fmt(m.get(c, math.nan)) for c in COLUMNS])


def read_csv(path: Path) -> list[dict[str, Any]]:
    """Rows of a results.csv with numbers and booleans parsed."""
    rows = []
    with open(path, newline="") as f:
        for row in csv.DictReader(f):
            out: dict[str, Any] = {}
            for k, v in row.items():
                if k == "mode":
                    out[k] = v
                elif v in ("true", "false"):
                    out[k] = v == "true"
                else:
                    out[k] = float(v)
            rows.append(out)
    return rows


# -- aggregation -----------------------------------------------------------------------------


def grouped(rows: Sequence[dict[str, Any]]) -> dict[tuple[str, float], list[dict[str, Any]]]:
    g: dict[tuple[str, float], list[dict[str, Any]]] = {}
    for r in rows:
        g.setdefault((r["mode"], float(r["rtt_ms"])), []).append(r)
    return g


def _median(vals: Sequence[float]) -> float:
    v = [x for x in vals if isinstance(x, int | float) and math.isfinite(x)]
    return float(np.median(v)) if v else math.nan


def targets(rows: Sequence[dict[str, Any]]) -> list[tuple[str, str, str]]:
    """The issue's targets against the rows: (target, measured, met/not met/n.a.)."""
    g = grouped(rows)
    out = []
    rtts = sorted({float(r["rtt_ms"]) for r in rows})

    def med(mode: str, rtt: float, key: str) -> float:
        return _median([r[key] for r in g.get((mode, rtt), [])])

    def all_stable(mode: str) -> tuple[bool, list[float]]:
        bad = sorted(
            {k[1] for k, rs in g.items() if k[0] == mode and not all(r["stable"] for r in rs)}
        )
        return not bad, bad

    if any(k[0] == "mmt" for k in g):
        ok, bad = all_stable("mmt")
        out.append(
            (
                f"mmt stable at every RTT (up to {max(rtts):g} ms)",
                "stable in every run" if ok else f"unstable runs at {bad} ms",
                "met" if ok else "not met",
            )
        )
        lo, hi = min(rtts), max(rtts)
        a, b = med("mmt", lo, "force_rmse_converged_n"), med("mmt", hi, "force_rmse_converged_n")
        ratio = b / a if a > 0 else math.nan
        out.append(
            (
                f"mmt force_rmse_converged_n at {hi:g} ms <= 1.2 x its {lo:g} ms value",
                f"{b:.4g} N vs {a:.4g} N (ratio {ratio:.3g})",
                "met" if math.isfinite(ratio) and ratio <= 1.2 else "not met",
            )
        )
    if any(k[0] == "direct" for k in g):
        lo = min(rtts)
        base = med("direct", lo, "force_rmse_n")
        degraded = []
        for rtt in rtts:
            if rtt <= lo:
                continue
            rs = g.get(("direct", rtt), [])
            unstable = any(not r["stable"] for r in rs)
            ratio = med("direct", rtt, "force_rmse_n") / base if base > 0 else math.nan
            if unstable or ratio >= 3:
                degraded.append(rtt)
        first = min(degraded) if degraded else None
        out.append(
            (
                "direct degrades (unstable or force RMSE >= 3x its 0 ms value) from ~50-100 ms",
                f"from {first:g} ms" if first is not None else "never in this sweep",
                "met" if first is not None and first <= 100 else "not met",
            )
        )
    if any(k[0] == "tdpa" for k in g):
        ok, bad = all_stable("tdpa")
        out.append(
            (
                "tdpa stays stable (at the cost of transparency)",
                "stable in every run" if ok else f"unstable runs at {bad} ms",
                "met" if ok else "not met",
            )
        )
    return out


# -- plots -----------------------------------------------------------------------------------


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _rate(flags: np.ndarray, t: np.ndarray, window_s: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    dt = float(t[1] - t[0]) if t.size > 1 else 0.001
    n = max(1, int(round(window_s / dt)))
    m = flags.size // n
    if m == 0:
        return t[:1], np.array([flags.sum() / max(t[-1], dt)])
    r = flags[: m * n].reshape(m, n).sum(axis=1) / (n * dt)
    return t[: m * n].reshape(m, n)[:, 0], r


def plot_example(axes_col: Sequence[Any], result: TrialResult, title: str) -> None:
    """Six panels (top to bottom) of one trial into ``axes_col``."""
    S = result.series
    t = S["t"]
    a = axes_col
    a[0].plot(t, S["op_z"] * 1e3, label="operator z", color="tab:blue")
    a[0].plot(t, S["rob_z"] * 1e3, label="remote z", color="tab:green", ls="--")
    a[0].plot(t, S["op_x"] * 1e3, label="operator x", color="tab:purple", lw=0.8)
    a[0].plot(t, S["rob_x"] * 1e3, label="remote x", color="tab:olive", lw=0.8, ls="--")
    a[0].set_ylabel("position (mm)")
    a[0].set_title(title)
    a[1].plot(t, S["f_disp"], label="displayed", color="tab:red")
    a[1].plot(t, S["f_true"], label="true", color="k", lw=0.8, ls="--")
    a[1].set_ylabel("|force| (N)")
    a[2].plot(t, S["pen_mm"], color="tab:brown")
    a[2].set_ylabel("remote penetration (mm)")
    a[3].plot(t, S["energy"] * 1e3, color="tab:gray")
    a[3].axhline(-ENERGY_LIMIT_J * 1e3, color="tab:red", lw=0.6, ls=":")
    a[3].set_ylabel("PO energy (mJ)")
    tu, ru = _rate(S["up"], t)
    td, rd = _rate(S["down"], t)
    a[4].plot(tu, ru, label="up", color="tab:blue")
    a[4].plot(td, rd, label="down", color="tab:orange")
    a[4].set_ylabel("packets/s")
    a[4].set_yscale("symlog", linthresh=10)
    if np.any(np.isfinite(S["model_mm"])):
        a[5].plot(t, S["model_mm"], label="surface (mm)", color="tab:blue")
        a[5].plot(t, S["model_k"] * 100, label="stiffness (%)", color="tab:orange")
        a[5].axhline(CONVERGED_SURFACE_MM, color="tab:blue", lw=0.6, ls=":")
        a[5].axhline(CONVERGED_STIFFNESS * 100, color="tab:orange", lw=0.6, ls=":")
        a[5].legend(fontsize=6, loc="upper right")
    else:
        a[5].text(0.5, 0.5, "no local model", ha="center", va="center", transform=a[5].transAxes)
    a[5].set_ylabel("model error")
    a[5].set_xlabel("time (s)")
    for ax in (a[0], a[1], a[4]):
        ax.legend(fontsize=6, loc="upper right")


def write_example_plots(examples: Sequence[TrialResult], out: Path) -> list[str]:
    """One PNG per example trial and one with all modes side by side; the file names."""
    plt = _plt()
    names = []
    for r in examples:
        fig, ax = plt.subplots(6, 1, figsize=(8, 12), sharex=True)
        c = r.config
        plot_example(ax, r, f"{c.mode}, RTT {c.rtt_ms:g} ms, trial {c.trial}")
        fig.tight_layout()
        name = f"example_{c.mode}_rtt{c.rtt_ms:g}.png"
        fig.savefig(out / name, dpi=90)
        plt.close(fig)
        names.append(name)
    by_rtt: dict[float, list[TrialResult]] = {}
    for r in examples:
        by_rtt.setdefault(r.config.rtt_ms, []).append(r)
    for rtt, rs in by_rtt.items():
        if len(rs) < 2:
            continue
        fig, ax = plt.subplots(6, len(rs), figsize=(5 * len(rs), 12), sharex=True, squeeze=False)
        for j, r in enumerate(rs):
            plot_example(ax[:, j], r, f"{r.config.mode}, RTT {rtt:g} ms")
        fig.tight_layout()
        name = f"example_rtt{rtt:g}.png"
        fig.savefig(out / name, dpi=80)
        plt.close(fig)
        names.append(name)
    return names


def write_summary_plots(rows: Sequence[dict[str, Any]], out: Path) -> list[str]:
    plt = _plt()
    g = grouped(rows)
    modes = [m for m in MODES if any(k[0] == m for k in g)]
    names = []
    big, bax = plt.subplots(3, 3, figsize=(15, 12))
    panels = [*SUMMARY_METRICS, ("stable", "fraction of stable runs")]
    for n, (key, label) in enumerate(panels):
        fig, ax = plt.subplots(figsize=(6, 4))
        for target in (ax, bax.flat[n]):
            for m in modes:
                rtts = sorted(k[1] for k in g if k[0] == m)
                vals = [[float(r[key]) for r in g[(m, x)]] for x in rtts]
                med = [_median(v) for v in vals]
                lo = [np.nanmin(v) if np.any(np.isfinite(v)) else math.nan for v in vals]
                hi = [np.nanmax(v) if np.any(np.isfinite(v)) else math.nan for v in vals]
                if key == "stable":
                    med = [float(np.mean(v)) for v in vals]
                target.plot(rtts, med, "o-", label=m, color=COLORS[m])
                if key != "stable":
                    target.fill_between(rtts, lo, hi, color=COLORS[m], alpha=0.15)
            target.set_xscale("symlog", linthresh=10)
            target.set_xlabel("RTT (ms)")
            target.set_ylabel(label)
            target.grid(alpha=0.3)
            target.legend(fontsize=7)
        fig.tight_layout()
        name = f"summary_{key}.png"
        fig.savefig(out / name, dpi=90)
        plt.close(fig)
        names.append(name)
    big.tight_layout()
    big.savefig(out / "summary.png", dpi=80)
    plt.close(big)
    return ["summary.png", *names]


# -- report.md -------------------------------------------------------------------------------


def write_report(
    rows: Sequence[dict[str, Any]],
    out: Path,
    command: str,
    plots: Sequence[str],
    notes: Sequence[str] = (),
) -> None:
    g = grouped(rows)
    lines = [
        "# Latency experiment: MMT vs direct vs TDPA",
        "",
        f"Command: `{command}`",
        "",
        *notes,
        "",
        "Definitions (see `mmt/experiments/trial.py`): force RMSE = RMS of |F_displayed - "
        "F_true| over ticks where either exceeds 0.05 N, F_true the force of the true "
        "environment at the device position (zero delay). `stable` = energy generated at "
        f"the device port <= {ENERGY_LIMIT_J * 1e3:g} mJ, no growing 5-50 Hz force "
        f"oscillation (> {OSCILLATION_LIMIT_N} N and 2x the first quarter), no 8 N "
        "saturation. `convergence_s`: the operator's model of the table within "
        f"{CONVERGED_SURFACE_MM} mm and {CONVERGED_STIFFNESS:.0%} stiffness of the truth "
        "from then on; `_converged` RMSE over the whole 5 s cycles after that (direct/tdpa: "
        "after the first cycle).",
        "",
        "## Targets",
        "",
        "| target | measured | |",
        "|---|---|---|",
    ]
    lines += [f"| {a} | {b} | {c} |" for a, b, c in targets(rows)]
    lines += [
        "",
        "## Medians per mode and RTT",
        "",
        "| mode | RTT ms | runs | stable | force RMSE N | converged RMSE N | peak N "
        "| penetration mm | convergence s | up/s | down/s | energy gen. mJ |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    order = {m: i for i, m in enumerate(MODES)}
    for (m, rtt), rs in sorted(g.items(), key=lambda kv: (order[kv[0][0]], kv[0][1])):

        def md(key: str, rs: list = rs) -> str:
            v = _median([float(r[key]) for r in rs])
            return "-" if math.isnan(v) else f"{v:.3g}"

        stable = sum(bool(r["stable"]) for r in rs)
        lines.append(
            f"| {m} | {rtt:g} | {len(rs)} | {stable}/{len(rs)} | {md('force_rmse_n')} "
            f"| {md('force_rmse_converged_n')} | {md('peak_force_n')} "
            f"| {md('max_penetration_mm')} | {md('convergence_s')} | {md('packets_up_per_s')} "
            f"| {md('packets_down_per_s')} | "
            f"{_median([r['energy_generated_j'] * 1e3 for r in rs]):.3g} |"
        )
    lines += ["", "## Plots", ""]
    lines += [f"![{p}]({p})" for p in plots]
    (out / "report.md").write_text("\n".join(lines) + "\n", encoding="utf-8")
