"""Per-tick records of the haptic loop: summaries, periodic report lines, files, plot.

A record is one :data:`operator_client.records.STATE_DTYPE` (lateness and
compute time in microseconds, position m, force N, ...). The client
collects them from the state ring into a :class:`TickLog`; every function
here also takes plain ``(n, STATE_WIDTH)`` float rows (the ``ticks.csv`` columns).
"""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any

import numpy as np

from operator_client.records import STATE_DTYPE, STATE_FIELDS, state_matrix, state_records
from operator_client.safety import (
    FLAG_CLAMPED,
    FLAG_ESTOP,
    FLAG_NAN,
    FLAG_NOT_ENGAGED,
    FLAG_PASSIVITY,
    FLAG_SLEWED,
    FLAG_WATCHDOG,
)

LATE_THRESHOLD_US = 100.0


def percentiles(values: np.ndarray, prefix: str) -> dict[str, float]:
    """``{prefix}_p50, _p99, _p99_9, _max`` of ``values`` (NaN if empty)."""
    if values.size == 0:
        nan = float("nan")
        return {
            f"{prefix}_p50": nan,
            f"{prefix}_p99": nan,
            f"{prefix}_p99_9": nan,
            f"{prefix}_max": nan,
        }
    p50, p99, p999 = np.percentile(values, [50, 99, 99.9])
    return {
        f"{prefix}_p50": float(p50),
        f"{prefix}_p99": float(p99),
        f"{prefix}_p99_9": float(p999),
        f"{prefix}_max": float(values.max()),
    }


def force_magnitude(records: np.ndarray) -> np.ndarray:
    """(n,) |force| of each record, N."""
    return np.sqrt(records["fx"] ** 2 + records["fy"] ** 2 + records["fz"] ** 2)


def summarize(rows: np.ndarray, rate_hz: float | None = None) -> dict[str, Any]:
    """Timing and rendering summary of ``rows``: (n,) state records or (n, STATE_WIDTH) floats."""
    rows = state_records(rows)
    n = rows.shape[0]
    late = rows["lateness_us"]
    comp = rows["compute_us"]
    force = force_magnitude(rows)
    flags = rows["flags"].astype(np.int64)
    out: dict[str, Any] = {"ticks": n}
    if rate_hz:
        out["rate_hz"] = rate_hz
    out.update(percentiles(late, "lateness_us"))
    out.update(percentiles(comp, "compute_us"))
    out["late_over_100us"] = int(np.count_nonzero(late > LATE_THRESHOLD_US))
    out["late_over_100us_fraction"] = float(out["late_over_100us"] / n) if n else float("nan")
    out["missed_deadlines"] = int(rows[-1]["missed"]) if n else 0
    out["force_max_n"] = float(force.max()) if n else 0.0
    out["contact_fraction"] = float(np.mean(rows["contacts"] > 0)) if n else 0.0
    out["passivity_dissipated_j"] = float(rows[-1]["dissipated_j"]) if n else 0.0
    for name, bit in (
        ("nan", FLAG_NAN),
        ("clamped", FLAG_CLAMPED),
        ("slewed", FLAG_SLEWED),
        ("watchdog", FLAG_WATCHDOG),
        ("estop", FLAG_ESTOP),
        ("not_engaged", FLAG_NOT_ENGAGED),
        ("passivity", FLAG_PASSIVITY),
    ):
        out[f"ticks_{name}"] = int(np.count_nonzero(flags & bit))
    return out


def report_line(summary: dict[str, Any], elapsed_s: float) -> str:
    s = summary
    return (
        f"t={elapsed_s:6.1f}s ticks {s['ticks']:>7}  late p50/p99/p99.9/max "
        f"{s['lateness_us_p50']:.1f}/{s['lateness_us_p99']:.1f}/{s['lateness_us_p99_9']:.1f}/"
        f"{s['lateness_us_max']:.0f} us  compute p50/p99/max {s['compute_us_p50']:.1f}/"
        f"{s['compute_us_p99']:.1f}/{s['compute_us_max']:.0f} us  missed {s['missed_deadlines']}"
        f"  >100us {100 * s['late_over_100us_fraction']:.2f}%  |F|max {s['force_max_n']:.2f} N"
        f"  contact {100 * s['contact_fraction']:.0f}%"
    )


class TickLog:
    """Growing store of state records (amortised appends)."""

    def __init__(self, capacity: int = 1 << 16) -> None:
        self._rows = np.empty(capacity, STATE_DTYPE)
        self.n = 0

    def extend(self, rows: np.ndarray) -> None:
        rows = state_records(rows)
        need = self.n + rows.shape[0]
        if need > self._rows.shape[0]:
            grown = np.empty(max(need, 2 * self._rows.shape[0]), STATE_DTYPE)
            grown[: self.n] = self._rows[: self.n]
            self._rows = grown
        self._rows[self.n : need] = rows
        self.n = need

    @property
    def rows(self) -> np.ndarray:
        """(n,) state records so far (a view)."""
        return self._rows[: self.n]

    def since(self, start: int) -> np.ndarray:
        return self._rows[start : self.n]


def save_run(
    out_dir: str | Path, rows: np.ndarray, summary: dict[str, Any], meta: dict[str, Any]
) -> dict[str, Path]:
    """Write ``metrics.json`` (summary + run info), ``ticks.csv`` and ``timing.png``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {"json": out / "metrics.json", "csv": out / "ticks.csv", "png": out / "timing.png"}
    paths["json"].write_text(
        json.dumps({"summary": summary, "run": meta}, indent=1, default=_json_default)
    )
    with paths["csv"].open("w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(STATE_FIELDS)
        for row in state_matrix(rows):
            writer.writerow([f"{v:.9g}" for v in row])
    plot_timing(rows, paths["png"], title=str(meta.get("title", "haptic loop")))
    return paths


def _json_default(obj: Any) -> Any:
    if hasattr(obj, "item"):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


def plot_timing(rows: np.ndarray, path: str | Path, title: str = "haptic loop") -> Path:
    """PNG: lateness and compute histograms, lateness and force over time."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # plots for people who would rather look than read

    rows = state_records(rows)
    t = rows["time_s"]
    late = rows["lateness_us"]
    comp = rows["compute_us"]
    force = force_magnitude(rows)
    fig, ax = plt.subplots(2, 2, figsize=(11, 7))
    for a, values, label in ((ax[0, 0], late, "lateness"), (ax[0, 1], comp, "compute time")):
        if values.size:
            hi = max(float(values.max()), 1.0)
            bins = np.logspace(-1, np.log10(hi * 1.1), 60) if hi > 1 else 30
            a.hist(np.maximum(values, 0.1), bins=bins, color="tab:blue")
            a.set_xscale("log")
        a.set_yscale("log")
        a.set_xlabel(f"{label} per tick (us)")
        a.set_ylabel("ticks")
    ax[0, 0].axvline(LATE_THRESHOLD_US, color="tab:red", ls="--", lw=1, label="100 us")
    ax[0, 0].legend()
    ax[1, 0].plot(t, late, lw=0.5)
    ax[1, 0].set_xlabel("time (s)")
    ax[1, 0].set_ylabel("lateness (us)")
    ax[1, 0].set_yscale("symlog", linthresh=10)
    ax[1, 1].plot(t, force, lw=0.7, color="tab:green")
    ax[1, 1].set_xlabel("time (s)")
    ax[1, 1].set_ylabel("|force| (N)")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return Path(path)
