"""``mmt replay FILE``: a recording played in the browser, with a timeline and play/pause.

:func:`frame_at` turns a :class:`~operator_client.session_log.SessionLog` into
the :class:`~.session_view.Frame` at any time ``t`` (the newest state record,
each slot's model in force, the truth, plot windows); :class:`Replay` adds a
time slider, a play/pause button and a speed choice to the page and advances
the time at about 30 frames per second of wall time.
"""

from __future__ import annotations

import threading
import time

import numpy as np

from operator_client.session_log import SessionLog
from operator_client.viewer.session_view import PLOT_WINDOW_S, Frame, ObjectFrame, SessionView

SPEEDS = ("0.1", "0.25", "0.5", "1", "2", "4")
PLOT_POINTS = 400


def _binned(t: np.ndarray, values: np.ndarray, points: int, reduce=np.max) -> tuple:
    """``(t, values)`` cut to at most ``points`` bins, each bin's ``reduce`` (max keeps spikes)."""
    n = t.shape[0]
    if n <= points:
        return t, values
    edges = np.linspace(0, n, points + 1).astype(int)[:-1]
    return t[edges], reduce.reduceat(values, edges) if hasattr(reduce, "reduceat") else values[
        edges
    ]


def frame_at(log: SessionLog, t: float, window_s: float = PLOT_WINDOW_S) -> Frame:
    """The session as it was at loop time ``t`` (see the module docstring)."""
    rec = log.recording
    objects = []
    for k, slot in sorted(log.slots.items()):
        now = slot.at(t)
        if now is None:
            continue
        material = now["material"]
        objects.append(
            ObjectFrame(
                k,
                now["name"],
                rec.meshes.get(now["mesh"]) if now["mesh"] else None,
                now["pose"],
                None if material is None else material.stiffness,
                now["revision"],
            )
        )
    frame = Frame(t=t, objects=objects, truth=log.truth_at(t))
    row = log.state_at(t)
    if row is not None:
        frame.device = (float(row["x"]), float(row["y"]), float(row["z"]))
        frame.proxy = (float(row["proxy_x"]), float(row["proxy_y"]), float(row["proxy_z"]))
        frame.force = (float(row["fx"]), float(row["fy"]), float(row["fz"]))
    robot = log.robot_at(t)
    if robot is not None:
        frame.robot = tuple(float(x) for x in robot)
    lo, hi = np.searchsorted(log.t, [t - window_s, t], side="right")
    if hi - lo >= 2:
        s = log.states[lo:hi]
        ts = log.t[lo:hi]
        force = np.sqrt(s["fx"] ** 2 + s["fy"] ** 2 + s["fz"] ** 2)
        frame.force_series = _binned(ts, force, PLOT_POINTS)
        frame.lateness_series = _binned(ts, s["lateness_us"], PLOT_POINTS)
    down = log.down_delay.get("robot_state")
    if down is not None:
        a, b = np.searchsorted(down[0], [t - window_s, t], side="right")
        if b - a >= 2:
            td, dd = _binned(down[0][a:b], 1e3 * down[1][a:b], PLOT_POINTS)
            rtt = np.interp(td, log.rtt[0], 1e3 * log.rtt[1]) if log.rtt[0].size else td * np.nan
            frame.link_series = (td, dd, rtt)
    corrections = sum(1 for c in log.corrections if c[0] <= t)
    frame.status = (
        f"**replay** {rec.path.name}: t = {t:6.2f} / {log.duration_s:.2f} s"
        f", corrections received {corrections}"
    )
    return frame


class Replay:
    """Timeline, play/pause and speed for a :class:`SessionView` of ``log``."""

    def __init__(self, log: SessionLog, view: SessionView, speed: float = 1.0, loop: bool = False):
        self.log = log
        self.view = view
        self.loop = loop
        self.t = 0.0
        self.end = max(log.duration_s, 1e-3)
        self.playing = True
        gui = view.view.gui
        self.slider = gui.add_slider(
            "time (s)", min=0.0, max=self.end, step=0.001, initial_value=0.0
        )
        self.button = gui.add_button("Pause")
        self.speed = gui.add_dropdown(
            "speed", SPEEDS, initial_value=min(SPEEDS, key=lambda s: abs(float(s) - speed))
        )
        self._setting = False
        self._lock = threading.Lock()

        @self.slider.on_update
        def _(_: object) -> None:
            if not self._setting:  # the user dragged it
                with self._lock:
                    self.t = float(self.slider.value)

        @self.button.on_click
        def _(_: object) -> None:
            self.toggle()

    def toggle(self) -> None:
        with self._lock:
            self.playing = not self.playing
            if self.playing and self.t >= self.end:
                self.t = 0.0
        self.button.label = "Pause" if self.playing else "Play"

    def seek(self, t: float) -> None:
        with self._lock:
            self.t = min(max(float(t), 0.0), self.end)

    def step(self, dt: float) -> None:
        """Advance by ``dt`` seconds of wall time (times the speed) if playing; draw."""
        with self._lock:
            if self.playing:
                self.t += dt * float(self.speed.value)
                if self.t >= self.end:
                    if self.loop:
                        self.t = 0.0
                    else:
                        self.t = self.end
                        self.playing = False
                        self.button.label = "Play"
            t = self.t
        self._setting = True
        try:
            self.slider.value = t
        finally:
            self._setting = False
        self.view.show(frame_at(self.log, t))

    def run(
        self,
        rate_hz: float = 30.0,
        stop: threading.Event | None = None,
        seconds: float | None = None,
    ) -> None:
        """Step at ``rate_hz`` until ``stop`` is set (or ``seconds`` of wall time pass)."""
        period = 1.0 / rate_hz
        start = last = time.monotonic()
        while not (stop is not None and stop.is_set()):
            now = time.monotonic()
            if seconds is not None and now - start >= seconds:
                return
            self.step(now - last)
            last = now
            time.sleep(max(0.0, period - (time.monotonic() - now)))


__all__ = ["Replay", "frame_at"]
