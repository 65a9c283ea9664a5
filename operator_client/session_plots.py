"""``mmt plot``: the standard PNGs of a recording (a :class:`~.session_log.SessionLog`).

Each plot is one file in the output folder; a plot whose data the recording
does not hold (no site messages, no truth) is left out and its reason listed:

* ``positions.png`` - device, proxy and remote robot position per axis (mm);
* ``force.png`` - force sent to the device, and the remote contact force;
* ``penetration.png`` - device-to-proxy distance while in contact (what the
  spring renders), plus a ``penetration_m`` column when the recording has one;
* ``lateness.png`` - the haptic loop's wake-up lateness per tick;
* ``link_delay.png`` - site -> operator delay per message type and the round trip;
* ``model_error.png`` - published-vs-true surface error per object, with the
  corrections' arrivals (needs the site's truth topic).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from operator_client.metrics import LATE_THRESHOLD_US
from operator_client.session_log import SessionLog

FAR_M = 10.0  # a proxy further than this from the origin is the loop's "no proxy" parking
PLOTS = ("positions", "force", "penetration", "lateness", "link_delay", "model_error")


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _decimate(n: int, at_most: int = 20_000) -> slice:
    return slice(None, None, max(1, n // at_most))


def plot_session(log: SessionLog, out_dir: str | Path, title: str | None = None) -> dict:
    """Write the standard plots of ``log`` into ``out_dir``.

    Returns ``{"files": {name: path}, "skipped": {name: reason}}``.
    """
    plt = _pyplot()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    title = title or f"{log.recording.path.name} ({log.recording.header.source})"
    s = log.states
    d = _decimate(s.shape[0])
    t = log.t[d]
    files: dict[str, Path] = {}
    skipped: dict[str, str] = {}

    def save(fig, name: str) -> None:
        fig.suptitle(f"{title}: {name.replace('_', ' ')}")
        fig.tight_layout()
        path = out / f"{name}.png"
        fig.savefig(path, dpi=90)
        plt.close(fig)
        files[name] = path

    if s.shape[0] == 0:
        skipped.update(
            dict.fromkeys(("positions", "force", "penetration", "lateness"), "no state records")
        )
    else:
        fig, ax = plt.subplots(3, 1, figsize=(11, 8), sharex=True)
        for i, axis in enumerate("xyz"):
            ax[i].plot(t, 1e3 * s[axis][d], lw=0.8, label="device")
            proxy = s[f"proxy_{axis}"][d]
            # the loop parks the proxy far away on ticks without one (watchdog): not drawn
            proxy = np.where(np.abs(proxy) < FAR_M, proxy, np.nan)
            ax[i].plot(t, 1e3 * proxy, lw=0.8, label="proxy")
            if log.robot_t.size:
                ax[i].plot(
                    log.robot_t, 1e3 * log.robot_position[:, i], lw=0.8, label="remote robot"
                )
            ax[i].set_ylabel(f"{axis} (mm)")
        ax[0].legend(loc="upper right")
        ax[2].set_xlabel("session time (s)")
        save(fig, "positions")

        fig, ax = plt.subplots(2, 1, figsize=(11, 6), sharex=True)
        force = np.sqrt(s["fx"] ** 2 + s["fy"] ** 2 + s["fz"] ** 2)
        ax[0].plot(t, force[d], lw=0.8, color="tab:green", label="|F| to the device")
        if log.robot_t.size:
            remote = np.linalg.norm(log.robot_force, axis=1)
            ax[0].plot(log.robot_t, remote, lw=0.8, color="tab:red", label="|F| remote contact")
        ax[0].set_ylabel("force (N)")
        ax[0].legend(loc="upper right")
        for name, color in (("fx", "tab:blue"), ("fy", "tab:orange"), ("fz", "tab:green")):
            ax[1].plot(t, s[name][d], lw=0.6, color=color, label=name)
        ax[1].set_ylabel("components (N)")
        ax[1].set_xlabel("session time (s)")
        ax[1].legend(loc="upper right")
        save(fig, "force")

        fig, ax = plt.subplots(figsize=(11, 4))
        gap = np.sqrt(sum((s[a] - s[f"proxy_{a}"]) ** 2 for a in "xyz"))
        touching = (s["contacts"] > 0) & (gap < FAR_M)
        ax.plot(
            t, np.where(touching, 1e3 * gap, np.nan)[d], lw=0.8, label="device - proxy (rendered)"
        )
        if "penetration_m" in s.dtype.names:
            ax.plot(t, 1e3 * s["penetration_m"][d], lw=0.8, label="penetration (recorded)")
        ax.set_ylabel("penetration (mm)")
        ax.set_xlabel("session time (s)")
        ax.legend(loc="upper right")
        save(fig, "penetration")

        fig, ax = plt.subplots(figsize=(11, 4))
        late = s["lateness_us"]
        ax.plot(log.t, late, lw=0.5)
        ax.axhline(LATE_THRESHOLD_US, color="tab:red", ls="--", lw=1, label="100 us")
        ax.set_yscale("symlog", linthresh=10)
        ax.set_ylabel("lateness (us)")
        ax.set_xlabel("session time (s)")
        frac = float(np.mean(late > LATE_THRESHOLD_US)) if late.size else 0.0
        ax.set_title(
            f"p50 {np.median(late):.1f} us, max {late.max():.0f} us, > 100 us {100 * frac:.2f} %"
        )
        ax.legend(loc="upper right")
        save(fig, "lateness")

    if not log.down_delay and not log.rtt[0].size:
        skipped["link_delay"] = "no site messages"
    else:
        fig, ax = plt.subplots(figsize=(11, 4))
        for kind, (ts, delay) in sorted(log.down_delay.items()):
            ax.plot(ts, 1e3 * delay, ".", ms=2, label=f"down: {kind}")
        if log.rtt[0].size:
            ax.plot(
                log.rtt[0],
                1e3 * log.rtt[1],
                ".",
                ms=3,
                color="black",
                label="round trip (command echo)",
            )
        ax.set_ylabel("delay (ms)")
        ax.set_yscale("symlog", linthresh=1.0)
        ax.set_xlabel("session time (s)")
        ax.legend(loc="upper right", fontsize=8)
        save(fig, "link_delay")

    errors = log.model_error()
    if not errors:
        skipped["model_error"] = "no truth in the recording (mmt serve remote-site --publish-truth)"
    else:
        fig, ax = plt.subplots(figsize=(11, 4))
        for oid, (ts, mm) in sorted(errors.items()):
            (line,) = ax.plot(ts, mm, lw=1.0, label=oid)
            arrivals = [c[0] for c in log.corrections if c[1] == oid]
            if arrivals:
                ax.plot(arrivals, np.interp(arrivals, ts, mm), "v", color=line.get_color(), ms=4)
        ax.set_ylabel("surface error (mm)")
        ax.set_xlabel("session time (s)")
        ax.set_title("published model vs truth (triangles: corrections received)")
        ax.legend(loc="upper right", fontsize=8)
        save(fig, "model_error")
    return {"files": files, "skipped": skipped}


__all__ = ["PLOTS", "plot_session"]
