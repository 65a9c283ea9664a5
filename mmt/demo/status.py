"""What ``mmt demo`` shows while it runs: one :class:`DemoStatus`, drawn by rich or as lines.

Two sources, both from the operator: its **telemetry stream**
(:class:`operator_client.telemetry.TelemetrySubscriber`: force, loop
lateness, link delay, corrections received, the objects in the loop with their
meshes' ε) and its **output lines** (how long each mesh took: ``[2/13] sphere:
2,602 triangles (remote, 0.53 s)`` and ``remote object torus: ...``; the timing
line every 2 s: ``t= 4.0s ticks 1982 late p50/p99/p99.9/max ...``).
"""

from __future__ import annotations

import math
import re
import threading
import time
from dataclasses import dataclass, field
from typing import Any

_MESH_LINE = re.compile(
    r"(?:\[\d+/\d+\] |remote object )(?P<name>[\w.-]+): (?P<tri>[\d,]+) triangles "
    r"\((?P<src>\w+), (?P<s>[\d.]+) s\)"
)
_TIMING_LINE = re.compile(
    r"t=\s*(?P<t>[\d.]+)s ticks\s+(?P<ticks>\d+)\s+late p50/p99/p99.9/max "
    r"(?P<p50>[\d.]+)/(?P<p99>[\d.]+)/[\d.]+/(?P<max>[\d.]+) us.*?missed (?P<missed>\d+)"
)
PLACEHOLDER_PREFIX = "_slot"


@dataclass
class ObjectRow:
    name: str
    triangles: int | None = None
    ms: float | None = None
    eps_mm: float | None = None
    revision: int | None = None


@dataclass
class DemoStatus:
    """Everything the display shows (fields written by reader threads under ``lock``)."""

    lock: threading.Lock = field(default_factory=threading.Lock)
    started: float = field(default_factory=time.monotonic)
    services: dict[str, str] = field(default_factory=dict)  # name -> "starting" | "up ..." | ...
    objects: dict[str, ObjectRow] = field(default_factory=dict)
    rate_hz: float | None = None
    late_p99_us: float | None = None
    late_max_us: float | None = None
    missed: int = 0
    down_ms: float | None = None
    rtt_ms: float | None = None
    corrections: int = 0
    force_n: float | None = None
    force_max_n: float = 0.0
    loop_t: float | None = None
    viewer_url: str | None = None
    _last_ticks: tuple[float, int] | None = None

    # -- sources ------------------------------------------------------------------------------
    def on_line(self, child: str, stream: str, line: str) -> None:
        """A line a child wrote (the supervisor's callback)."""
        if child != "operator":
            return
        m = _MESH_LINE.search(line)
        if m and not m["name"].startswith(PLACEHOLDER_PREFIX):
            with self.lock:
                row = self.objects.setdefault(m["name"], ObjectRow(m["name"]))
                row.triangles = int(m["tri"].replace(",", ""))
                row.ms = 1e3 * float(m["s"])
            return
        m = _TIMING_LINE.search(line)
        if m:
            with self.lock:
                self.late_p99_us = float(m["p99"])
                self.missed = int(m["missed"])

    def on_telemetry(self, live: Any) -> None:
        """Copy what the telemetry subscriber last heard (its :class:`LiveState`)."""
        with live.lock:
            state, link = live.state, live.link
            objects = [
                (o.name, o.mesh, o.revision)
                for o in live.objects.values()
                if not o.name.startswith(PLACEHOLDER_PREFIX)
            ]
        now = time.monotonic()
        with self.lock:
            if state is not None:
                self.loop_t = state.t
                self.force_n = math.sqrt(sum(f * f for f in state.force))
                self.force_max_n = max(self.force_max_n, self.force_n)
                self.late_max_us = state.lateness_max_us
                if self._last_ticks is not None and now - self._last_ticks[0] >= 0.5:
                    t0, n0 = self._last_ticks
                    self.rate_hz = (state.ticks - n0) / (now - t0)
                    self._last_ticks = (now, state.ticks)
                elif self._last_ticks is None:
                    self._last_ticks = (now, state.ticks)
            if link is not None:
                self.down_ms = link.down_delay_ms if link.down_delay_ms else self.down_ms
                self.rtt_ms = link.rtt_ms if link.rtt_ms else self.rtt_ms
                self.corrections = link.corrections
            for name, mesh, revision in objects:
                row = self.objects.setdefault(name, ObjectRow(name))
                row.revision = revision
                if mesh is not None:
                    row.triangles = int(mesh.faces.shape[0])
                    if mesh.eps is not None and mesh.metres_per_unit:
                        row.eps_mm = 1e3 * mesh.eps * mesh.metres_per_unit

    # -- output -------------------------------------------------------------------------------
    def line(self) -> str:
        """One plain status line (stdout is not a terminal)."""
        with self.lock:
            up = sum(s.startswith("up") for s in self.services.values())
            done = [o for o in self.objects.values() if o.triangles]
            parts = [
                f"demo t={time.monotonic() - self.started:5.1f}s",
                f"services {up}/{len(self.services)} up",
                f"objects {len(done)} tessellated ({sum(o.triangles for o in done):,} triangles)",
                f"loop {_f(self.rate_hz, '.0f')} Hz, late p99 {_f(self.late_p99_us, '.1f')} us"
                f" max {_f(self.late_max_us, '.0f')} us, missed {self.missed}",
                f"link down {_f(self.down_ms, '.0f')} ms, rtt {_f(self.rtt_ms, '.0f')} ms",
                f"corrections {self.corrections}",
                f"|F| {_f(self.force_n, '.2f')} N (max {self.force_max_n:.2f})",
            ]
        return "; ".join(parts)

    def renderable(self):
        """A rich table of the same (for ``rich.live.Live``)."""
        from rich.console import Group
        from rich.table import Table

        with self.lock:
            services = Table(title="mmt demo", expand=False, show_header=True)
            services.add_column("service")
            services.add_column("state")
            for name, state in self.services.items():
                style = "green" if state.startswith("up") else "yellow"
                services.add_row(name, f"[{style}]{state}[/{style}]")
            objects = Table(show_header=True)
            for col in ("object", "triangles", "eps (mm)", "tessellated in", "revision"):
                objects.add_column(col, justify="right" if col != "object" else "left")
            for o in self.objects.values():
                objects.add_row(
                    o.name,
                    f"{o.triangles:,}" if o.triangles else "-",
                    _f(o.eps_mm, ".4f"),
                    f"{o.ms:.0f} ms" if o.ms is not None else "-",
                    str(o.revision) if o.revision is not None else "-",
                )
            loop = Table(show_header=False)
            loop.add_column("what")
            loop.add_column("value", justify="right")
            loop.add_row("elapsed", f"{time.monotonic() - self.started:.1f} s")
            loop.add_row("haptic loop", f"{_f(self.rate_hz, '.0f')} Hz")
            loop.add_row(
                "lateness",
                f"p99 {_f(self.late_p99_us, '.1f')} us, window max "
                f"{_f(self.late_max_us, '.0f')} us, missed {self.missed}",
            )
            loop.add_row(
                "link delay",
                f"down {_f(self.down_ms, '.0f')} ms, round trip {_f(self.rtt_ms, '.0f')} ms",
            )
            loop.add_row("corrections", str(self.corrections))
            loop.add_row("force", f"{_f(self.force_n, '.2f')} N (max {self.force_max_n:.2f} N)")
            if self.viewer_url:
                loop.add_row("viewer", self.viewer_url)
        return Group(services, objects, loop)


def _f(value: float | None, fmt: str) -> str:
    return "-" if value is None else format(value, fmt)


__all__ = ["DemoStatus", "ObjectRow"]
