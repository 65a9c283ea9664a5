"""``mmt operator`` end to end (a real run: real time, but nothing timing-dependent is
asserted) and its argument errors."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import pytest

from mmt.cli import main

ROOT = Path(__file__).resolve().parents[1]
DEMO = ROOT / "scenes" / "demo.yaml"


def test_operator_sim_demo_runs_and_writes_metrics(tmp_path):
    out = tmp_path / "run"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "mmt.cli",
            "operator",
            "--device",
            "sim",
            "--scene",
            str(DEMO),
            "--duration",
            "2",
            "--out",
            str(out),
            "--report-every",
            "1",
        ],
        capture_output=True,
        text=True,
        timeout=600,
        cwd=ROOT,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    doc = json.loads((out / "metrics.json").read_text())
    s = doc["summary"]
    assert s["ticks"] > 0 and s["rate_hz"] == 1000.0
    for key in (
        "lateness_us_p50",
        "lateness_us_p99",
        "lateness_us_p99_9",
        "lateness_us_max",
        "compute_us_p99",
        "missed_deadlines",
        "late_over_100us_fraction",
    ):
        assert key in s
    assert s["ticks_nan"] == 0
    assert [m["object"] for m in doc["run"]["meshes"]] == [
        "table",
        "sphere",
        "torus",
        "bullet",
        "hourglass",
    ]
    assert (out / "ticks.csv").read_text().startswith("tick,time_s,lateness_us")
    assert (out / "timing.png").stat().st_size > 1000
    assert "haptic loop running" in proc.stderr and "done:" in proc.stdout


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--rate", "5000"], "--rate: at most 4000 Hz"),
        (["--rate", "0"], "--rate: must be a number > 0"),
        (["--duration", "-1"], "--duration: must be a number > 0"),
        (["--device", "hid", "--script", "tap"], "--script: only with --device sim"),
        (["--scene", "nowhere.yaml"], "nowhere.yaml: cannot read scene file"),
        (["--target", "teapot"], "--target: no object 'teapot'"),
        (["--tessellator", "ftp://x"], "must start with http://"),
        (["--hid-replay", "nope.hex", "--device", "hid"], "--hid-replay: file not found"),
    ],
)
def test_bad_flags_are_one_line_errors(argv, message, capsys):
    args = ["operator", "--scene", str(DEMO), *argv]
    if "--scene" in argv:
        args = ["operator", *argv]
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("mmt operator: error: ") and message in err
    assert len(err.splitlines()) == 1


def test_bad_scene_file_is_a_one_line_error(tmp_path, capsys):
    bad = tmp_path / "bad.yaml"
    bad.write_text(
        "objects:\n  - name: x\n    shape: sphere\n    eps: 0.01\n    material: {stiffness: -1}\n"
    )
    assert main(["operator", "--scene", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "objects[0].material.stiffness" in err and "Traceback" not in err


def test_hid_without_a_device_is_a_clear_error(capsys, monkeypatch):
    import operator_client.devices.hid as hidmod

    def none(*a, **k):
        raise hidmod.DeviceNotFoundError("no SpaceMouse found (vendor 0x046d or 0x256f)")

    monkeypatch.setattr(hidmod, "find_spacemouse", none)
    assert main(["operator", "--scene", str(DEMO), "--device", "hid"]) == 2
    assert "--device hid: no SpaceMouse found" in capsys.readouterr().err


def test_ctrl_c_to_the_process_group_stops_the_loop_cleanly(tmp_path):
    """A terminal's Ctrl-C reaches every process of the group, the haptic process too: it
    must not die mid-tick (it used to: a traceback and 'haptic process exited with status
    1'); the operator stops the loop and still writes its files."""
    import os
    import signal

    out = tmp_path / "run"
    proc = subprocess.Popen(
        [sys.executable, "-m", "mmt.cli", "operator", "--device", "sim", "--scene", str(DEMO)]
        + ["--duration", "60", "--out", str(out)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=ROOT,
        start_new_session=True,
        # a shell's background job ignores SIGINT, and so would its children: restore it
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    try:
        for line in proc.stderr:
            if "haptic loop running" in line:
                break
        time.sleep(0.5)
        os.killpg(proc.pid, signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert "Traceback" not in stderr and "haptic process exited" not in stdout + stderr
    assert proc.returncode == 0, stdout + stderr
    doc = json.loads((out / "metrics.json").read_text())
    assert 0 < doc["summary"]["ticks"] < 60_000
