"""The end-of-run summary of ``mmt demo``, computed from the session recording.

**Force error.** The operator feels the *model's* force ``F_op(t)`` at once; the
remote robot, repeating the operator's motion one round trip later, measures
the *true* contact force ``F_site``. A ``robot_state`` that arrives at session
time ``t_a`` answers the command the device sent at ``t_a - RTT`` (RTT: the
recording's median command-echo round trip), so the force error of that state is

    e(t_a) = | F_op(t_a - RTT) - F_site(t_a) |      (N, vector norm)

taken over the states where either side is in contact. Perfect MMT (a correct
model, a robot that tracks the device) makes it 0; a model 4 mm off on an
800 N/m object makes it about 3 N.

**Convergence** of the target object: the first truth record (the site's
``site_truth``, simulation only) after which the published model stays within
1 mm of the true surface and 10 % of the true stiffness - the site's own
deadband, below which it sends no correction because the difference is too
small to feel; without truth, the arrival of the last correction. "Before"
and "after" split the contacts there.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

SURFACE_TOL_MM = 1.0
STIFFNESS_TOL = 0.10
CONTACT_N = 0.05  # |F| above this counts as contact (the site's force has sensor noise)


def contact_episodes(force_norm: np.ndarray) -> int:
    """Number of separate contacts: rising edges of ``|F| > CONTACT_N`` in ``(n,)`` forces."""
    touching = force_norm > CONTACT_N
    if touching.size == 0:
        return 0
    return int(touching[0]) + int(np.count_nonzero(touching[1:] & ~touching[:-1]))


def convergence_time(log: Any, target: str) -> tuple[float | None, str]:
    """Session time from which ``target``'s published model stays within the tolerances."""
    series = []
    for t, objects in zip(log.truth_t, log.truth, strict=True):
        for o in objects:
            if o.id == target and o.discovered and o.surface_mm is not None:
                ok = o.surface_mm <= SURFACE_TOL_MM and (o.stiffness_error or 0.0) <= STIFFNESS_TOL
                series.append((float(t), ok))
    if series:
        t_conv = None
        for t, ok in series:
            if ok and t_conv is None:
                t_conv = t
            elif not ok:
                t_conv = None
        return t_conv, "truth"
    mine = [t for t, oid, _, _ in log.corrections if oid == target]
    return (mine[-1] if mine else None), "last correction"


def force_errors(log: Any) -> tuple[np.ndarray, np.ndarray, float]:
    """``(t_a (k,), e (k,) N, rtt s)`` over robot states where either side is in contact."""
    if log.robot_t.size == 0 or log.t.size == 0:
        return np.zeros(0), np.zeros(0), float("nan")
    rtt = float(np.median(log.rtt[1])) if log.rtt[1].size else 0.0
    s = log.states
    f_op = np.stack([s["fx"], s["fy"], s["fz"]], axis=1)
    i = np.searchsorted(log.t, log.robot_t - rtt, side="right") - 1
    valid = i >= 0
    f_dev = np.zeros((log.robot_t.size, 3))
    f_dev[valid] = f_op[i[valid]]
    f_site = log.robot_force
    touching = (np.linalg.norm(f_dev, axis=1) > CONTACT_N) | (
        np.linalg.norm(f_site, axis=1) > CONTACT_N
    )
    keep = valid & touching
    return log.robot_t[keep], np.linalg.norm(f_dev - f_site, axis=1)[keep], rtt


def summarize(log: Any, target: str) -> dict[str, Any]:
    """The demo's numbers from a :class:`~operator_client.session_log.SessionLog`."""
    s = log.states
    force = np.linalg.norm(np.stack([s["fx"], s["fy"], s["fz"]], axis=1), axis=1)
    names = sorted(
        {c.name for slot in log.slots.values() for c in slot.changes}
        - {""}
        - {c.name for slot in log.slots.values() for c in slot.changes if c.name.startswith("_")}
    )
    applied = 0
    for slot in log.slots.values():
        revisions = [c.revision for c in slot.changes if c.revision is not None]
        applied += len(set(revisions[1:]) - {revisions[0]}) if revisions else 0
    t_conv, conv_by = convergence_time(log, target)
    t_err, err, rtt = force_errors(log)
    if t_conv is None:
        before, after = err, np.zeros(0)
    else:
        before, after = err[t_err < t_conv], err[t_err >= t_conv]

    def stats(e: np.ndarray) -> dict[str, float | int | None]:
        if e.size == 0:
            return {"samples": 0, "median_n": None, "p95_n": None}
        return {
            "samples": int(e.size),
            "median_n": float(np.median(e)),
            "p95_n": float(np.percentile(e, 95)),
        }

    errors = log.model_error().get(target)
    return {
        "recording": str(log.recording.path),
        "duration_s": log.duration_s,
        "ticks": int(s.shape[0]),
        "objects": names,
        "contacts": contact_episodes(force),
        "contact_ticks": int(np.count_nonzero(force > CONTACT_N)),
        "force_max_n": float(force.max()) if force.size else 0.0,
        "corrections_received": len(log.corrections),
        "corrections_applied": applied,
        "target": target,
        "converged_at_s": t_conv,
        "converged_by": conv_by,
        "model_error_mm_first": float(errors[1][0]) if errors is not None else None,
        "model_error_mm_last": float(errors[1][-1]) if errors is not None else None,
        "rtt_ms": 1e3 * rtt if np.isfinite(rtt) else None,
        "force_error_before": stats(before),
        "force_error_after": stats(after),
    }


def summary_lines(s: dict[str, Any]) -> list[str]:
    """The summary as the terminal shows it."""

    def err(d: dict) -> str:
        if not d["samples"]:
            return "no contact"
        return f"median {d['median_n']:.2f} N, p95 {d['p95_n']:.2f} N ({d['samples']} states)"

    conv = (
        f"at t={s['converged_at_s']:.1f} s ({s['converged_by']})"
        if s["converged_at_s"] is not None
        else f"not within {SURFACE_TOL_MM} mm / {100 * STIFFNESS_TOL:g} % by the end"
    )
    lines = [
        f"objects: {len(s['objects'])} ({', '.join(s['objects'])})",
        f"contacts: {s['contacts']} ({s['contact_ticks']} ticks in contact of {s['ticks']}), "
        f"|F| max {s['force_max_n']:.2f} N",
        f"corrections: {s['corrections_received']} received, {s['corrections_applied']} "
        "applied to the loop",
    ]
    if s["model_error_mm_first"] is not None:
        lines.append(
            f"{s['target']}: model error {s['model_error_mm_first']:.2f} mm -> "
            f"{s['model_error_mm_last']:.2f} mm; converged {conv}"
        )
    else:
        lines.append(f"{s['target']}: converged {conv}")
    rtt = f"{s['rtt_ms']:.0f} ms" if s["rtt_ms"] is not None else "n/a"
    after = err(s["force_error_after"]) if s["converged_at_s"] is not None else "not converged"
    lines.append(
        f"force error (felt vs the site's, shifted by the round trip {rtt}): before "
        f"convergence {err(s['force_error_before'])}; after {after}"
    )
    return lines


def write_summary(s: dict[str, Any], path: Path) -> None:
    path.write_text(json.dumps(s, indent=2) + "\n")


__all__ = [
    "contact_episodes",
    "convergence_time",
    "force_errors",
    "summarize",
    "summary_lines",
    "write_summary",
]
