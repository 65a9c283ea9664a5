"""``mmt replay`` and ``mmt viewer`` on the command line: they serve, stop, and refuse bad input
with one line and exit status 2 (no browser needed)."""

from __future__ import annotations

import pytest
from test_recording import state_rows

from mmt.cli import main
from operator_client.recording import Recorder


def test_replay_serves_a_recording_and_stops(tmp_path, capsys):
    path = tmp_path / "s.mmtrec"
    with Recorder(path, threaded=False) as rec:
        rec.record_state(state_rows(2000))
    assert main(["replay", str(path), "--duration", "1", "--speed", "4"]) == 0
    out = capsys.readouterr().out
    assert "viewer: http://127.0.0.1:" in out and "replay: 2.0 s, 2000 ticks" in out


@pytest.mark.parametrize(
    "argv, message",
    [
        (["replay", "missing.mmtrec"], "no such recording"),
        (["replay", "{bad}", "--speed", "0"], "--speed: must be in (0, 100]"),
        (["viewer", "--telemetry", "http://x"], "--telemetry: 'http://x' must look like tcp://"),
        (["viewer", "--telemetry", "tcp://127.0.0.1:5", "--port", "70000"], "--port: must be"),
        (["operator", "--site-truth", "--duration", "1"], "--site-truth: give the site's"),
    ],
)
def test_bad_input_is_one_line_and_status_2(tmp_path, capsys, argv, message):
    bad = tmp_path / "bad.mmtrec"
    bad.write_bytes(b"MMTREC")
    argv = [a.replace("{bad}", str(bad)) for a in argv]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0], err
