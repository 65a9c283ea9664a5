"""What a session sends out besides forces: its recording, its telemetry, the site's truth.

:func:`attach_outputs` wires them onto an :class:`~operator_client.client.OperatorClient`
(and, for a remote session, onto its site link) in one call - ``mmt operator``
uses it, and so can any launcher (``mmt demo``)::

    outputs = attach_outputs(client, source, record="run/session.mmtrec",
                             telemetry="tcp://127.0.0.1:0", site_truth="tcp://127.0.0.1:5561")
    print(outputs.telemetry.endpoint)            # for: mmt viewer --telemetry ...
    try:
        client.run(options, on_tick=source.on_tick)
    finally:
        for line in outputs.close():
            print(line)
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from operator_client.recording import Recorder, SessionRecorder, fan_out
from operator_client.telemetry import TelemetryPublisher, TruthSubscriber


@dataclass
class SessionOutputs:
    recorder: Recorder | None = None
    session_recorder: SessionRecorder | None = None
    telemetry: TelemetryPublisher | None = None
    truth: TruthSubscriber | None = None
    lines: list[str] = field(default_factory=list)

    def close(self) -> list[str]:
        """Stop the truth tap and the telemetry, close the recording; returns report lines."""
        if self.truth is not None:
            self.truth.close()
            self.lines.append(f"truth: {self.truth.received} site_truth messages received")
            self.truth = None
        if self.telemetry is not None:
            self.telemetry.close()
            c = self.telemetry.counts
            self.lines.append(
                f"telemetry: {c['state']} states, {c['object']} objects, {c['link']} link, "
                f"{c['truth']} truth messages published"
            )
            self.telemetry = None
        if self.recorder is not None:
            if self.session_recorder is not None:
                stats = self.session_recorder.close()
            else:
                stats = self.recorder.close()
            size = stats["bytes"] / 1e6
            counts = ", ".join(f"{v} {k}" for k, v in sorted(stats["counts"].items()))
            line = f"recording: {stats['path']} ({size:.1f} MB: {counts})"
            if stats["dropped"]:
                line += f"; left out: {stats['dropped']}"
            if stats["error"]:
                line += f"; error: {stats['error']}"
            self.lines.append(line)
            self.recorder = None
        return self.lines


def attach_outputs(
    client: Any,
    source: Any = None,
    *,
    record: str | Path | None = None,
    telemetry: str | None = None,
    site_truth: str | None = None,
    meta: dict[str, Any] | None = None,
    source_name: str = "operator",
) -> SessionOutputs:
    """Record to ``record``, publish telemetry on ``telemetry`` (a ``tcp://HOST:PORT``; port 0
    picks a free one) and subscribe to the site's truth at ``site_truth`` (its PUB, P+1).

    ``source``: a :class:`~operator_client.remote_source.RemoteModelSource` whose link's
    messages are recorded and measured (None for a local scene).
    """
    out = SessionOutputs()
    try:
        if record is not None:
            out.recorder = Recorder(
                record, source=source_name, meta={"started": time.time(), **(meta or {})}
            )
            # closed by SessionOutputs.close, after the site link stopped: no message is cut
            out.session_recorder = SessionRecorder(out.recorder, close_on_end=False)
            client.observers.append(out.session_recorder)
        if telemetry is not None:
            out.telemetry = TelemetryPublisher(telemetry)
            client.observers.append(out.telemetry)
        link = getattr(source, "link", None)
        if link is not None and (out.recorder or out.telemetry):
            link.tap = fan_out(
                out.recorder.record_message if out.recorder else None,
                out.telemetry.tap if out.telemetry else None,
            )
        if site_truth is not None:
            callbacks = []
            if out.recorder is not None:
                rec = out.recorder
                callbacks.append(lambda msg: rec.record_truth(msg.sent, msg))
            if out.telemetry is not None:
                callbacks.append(out.telemetry.publish_truth)
            out.truth = TruthSubscriber(site_truth, callbacks)
    except BaseException:
        out.close()
        raise
    return out


__all__ = ["SessionOutputs", "attach_outputs"]
