"""``mmt viewer``: the live session in the browser, fed by the operator's telemetry stream.

The viewer is its own process: a :class:`~operator_client.telemetry.TelemetrySubscriber`
thread keeps the newest state; :func:`frame_from_live` turns it into a
:class:`~.session_view.Frame` and :func:`run_live` draws one about 30 times a
second. Nothing here can slow the haptic loop: the operator publishes on a
non-blocking XPUB and drops what a slow viewer does not take.
"""

from __future__ import annotations

import threading
import time

import numpy as np

from operator_client.telemetry import LiveState, TelemetrySubscriber
from operator_client.viewer.session_view import PLOT_WINDOW_S, Frame, ObjectFrame, SessionView


def frame_from_live(live: LiveState, endpoint: str = "", window_s: float = PLOT_WINDOW_S) -> Frame:
    """The newest picture of the session (taken under ``live.lock``)."""
    with live.lock:
        state, link, truth = live.state, live.link, live.truth
        objects = [
            ObjectFrame(o.k, o.name, o.mesh, o.pose, o.stiffness, o.revision)
            for o in sorted(live.objects.values(), key=lambda o: o.k)
        ]
        history = np.array(live.history, dtype=float).reshape(-1, 3)
        links = np.array(live.link_history, dtype=float).reshape(-1, 3)
        received, dropped = live.received, live.dropped
    t = state.t if state is not None else 0.0
    frame = Frame(t=t, objects=objects, truth=None if truth is None else truth.objects)
    if state is not None:
        frame.device, frame.proxy, frame.force = state.device, state.proxy, state.force
        frame.robot = state.robot
    recent = history[history[:, 0] >= t - window_s] if history.size else history
    if recent.shape[0] >= 2:
        frame.force_series = (recent[:, 0], recent[:, 1])
        frame.lateness_series = (recent[:, 0], recent[:, 2])
    recent_links = links[links[:, 0] >= t - window_s] if links.size else links
    if recent_links.shape[0] >= 2:
        frame.link_series = (recent_links[:, 0], recent_links[:, 1], recent_links[:, 2])
    if state is None:
        frame.status = f"**live** waiting for telemetry from {endpoint} ..."
    else:
        delay = "-" if link is None or link.down_delay_ms is None else f"{link.down_delay_ms:.1f}"
        rtt = "-" if link is None or link.rtt_ms is None else f"{link.rtt_ms:.1f}"
        frame.status = (
            f"**live** t = {t:6.2f} s, ticks {state.ticks}, late max {state.lateness_max_us:.0f} us"
            f", |F| {float(np.linalg.norm(state.force)):.2f} N"
            f", down {delay} ms, round trip {rtt} ms"
            f", corrections {0 if link is None else link.corrections}"
            f" ({received} messages, {dropped} dropped)"
        )
    return frame


def run_live(
    subscriber: TelemetrySubscriber,
    view: SessionView,
    rate_hz: float = 30.0,
    stop: threading.Event | None = None,
    seconds: float | None = None,
) -> None:
    """Draw the live session at ``rate_hz`` until ``stop`` is set (or ``seconds`` pass)."""
    period = 1.0 / rate_hz
    start = time.monotonic()
    frames = 0
    while not (stop is not None and stop.is_set()):
        now = time.monotonic()
        if seconds is not None and now - start >= seconds:
            return
        view.show(frame_from_live(subscriber.live, subscriber.endpoint), plots=frames % 3 == 0)
        frames += 1
        time.sleep(max(0.0, period - (time.monotonic() - now)))


__all__ = ["frame_from_live", "run_live"]
