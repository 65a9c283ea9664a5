"""``mmt falcon probe | home | test`` and ``mmt operator --device falcon[-emulated]``.

The operator run checks completion, homing and that forces reached the emulated
Falcon; zero missed deadlines is a timing claim, measured by ``mmt bench falcon``
(its ``operator`` rows), not asserted here (shared machines stall).
"""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import pytest

from mmt.cli import main
from operator_client.devices.falcon import comm

ROOT = Path(__file__).resolve().parents[1]
DEMO = ROOT / "scenes" / "demo.yaml"


def test_probe_without_a_falcon_is_one_line_and_no_traceback():
    proc = subprocess.run(
        [sys.executable, "-m", "mmt.cli", "falcon", "probe"],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=ROOT,
    )
    out = (proc.stdout + proc.stderr).strip()
    assert proc.returncode == 1, out
    assert len(out.splitlines()) == 1 and "Traceback" not in out
    assert "Falcon" in out


def test_probe_explains_the_udev_rule_when_access_is_denied(monkeypatch, capsys):
    denied = comm.FalconInfo(1, 7, None, None, "access denied: ...")
    monkeypatch.setattr(comm, "find_falcons", lambda: [denied])
    assert main(["falcon", "probe"]) == 1
    out = capsys.readouterr().out
    assert "Novint Falcon 0403:cb48 at bus 1 address 7" in out
    assert comm.udev_rules_path() in out and "/etc/udev/rules.d/" in out
    assert 'ATTRS{idProduct}=="cb48"' in out and "plugdev" in out


def test_the_udev_rule_ships_with_the_package():
    text = comm.udev_rules_text()
    assert 'ATTRS{idVendor}=="0403"' in text and 'ATTRS{idProduct}=="cb48"' in text
    assert Path(comm.udev_rules_path()).name == "99-novint-falcon.rules"


def test_home_and_test_on_the_emulated_falcon(capsys):
    assert main(["falcon", "home", "--emulated"]) == 0
    assert "homed: all three axes" in capsys.readouterr().out
    assert main(["falcon", "test", "--emulated", "--duration", "2"]) == 0
    out = capsys.readouterr().out
    rows = [line.split() for line in out.splitlines() if line.strip()[:1].isdigit()]
    assert len(rows) >= 10  # 10 Hz
    assert all(len(r) == 6 for r in rows)


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["falcon", "home", "--firmware", "nope.bin"], "--firmware: cannot read nope.bin"),
        (["falcon", "test", "--emulated", "--max-force", "20"], "--max-force: at most 8 N"),
        (["falcon", "test", "--emulated", "--stiffness", "-1"], "--stiffness: must be"),
    ],
)
def test_falcon_argument_errors(argv, message, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--device", "sim", "--firmware", "x.bin"], "--firmware: only with --device falcon"),
        (["--device", "falcon-emulated", "--firmware", "x.bin"], "--firmware: file not found"),
        (["--device", "falcon"], "--device falcon: no Novint Falcon found"),
    ],
)
def test_operator_falcon_argument_errors(argv, message, capsys):
    assert main(["operator", "--scene", str(DEMO), *argv]) == 2
    assert message in capsys.readouterr().err


def test_operator_runs_the_demo_on_the_emulated_falcon(tmp_path):
    out = tmp_path / "run"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "mmt.cli",
            "operator",
            "--device",
            "falcon-emulated",
            "--scene",
            str(DEMO),
            "--duration",
            "3.5",
            "--out",
            str(out),
        ],
        capture_output=True,
        text=True,
        timeout=600,
        cwd=ROOT,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "firmware running" in proc.stderr and "homed: LEDs green" in proc.stderr
    summary = json.loads((out / "metrics.json").read_text())["summary"]
    assert summary["ticks"] > 2500 and summary["ticks_nan"] == 0
    assert "missed_deadlines" in summary  # its value: mmt bench falcon
    with (out / "ticks.csv").open() as f:
        rows = list(csv.DictReader(f))
    forces = [abs(float(r["fz"])) for r in rows]
    assert max(forces) > 0.2  # after homing, the stroke's press reached the table / sphere


def test_bench_falcon_writes_json_rows(tmp_path):
    out = tmp_path / "rows.json"
    r = subprocess.run(
        [sys.executable, "-m", "mmt.cli", "bench", "falcon", "--ticks", "300"]
        + ["--operator-seconds", "0", "--json", str(out)],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=ROOT,
    )
    assert r.returncode == 0, r.stderr
    rows = json.loads(out.read_text())
    runs = {row["run"]: row for row in rows}
    assert {"driver tick", "baseline tick (numpy)", "device tick on emulator"} <= set(runs)
    assert all("cost_p99_us" in row and "cost_p50_us" in row for row in rows)
    tick = runs["driver tick"]
    # accuracy (not timing): the exact Newton FK does not lag; libnifalcon's scheme does
    assert tick["fk_error_p99_um"] < 0.01 < 50 < tick["libnifalcon_fk_error_p99_um"]
