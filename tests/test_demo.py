"""``mmt demo`` end to end: every process of the pipeline as a real subprocess.

Slow by nature (five processes start; the site builds contact meshes): about a
minute each on 2 busy cores. Leftover processes are found by a tag in their
environment (children inherit it), read from /proc - not by asking the demo.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import numpy as np
import pytest

from operator_client.session_log import session_log

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.skipif(not Path("/proc/self/environ").exists(), reason="needs /proc")


def tagged(tag: str) -> list[int]:
    """Live processes whose environment holds MMT_TEST_TAG=tag."""
    needle = f"MMT_TEST_TAG={tag}".encode()
    out = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                if needle in (entry / "environ").read_bytes().split(b"\0"):
                    stat = (entry / "stat").read_text()
                    if stat[stat.rfind(")") + 2] != "Z":
                        out.append(int(entry.name))
            except OSError:
                continue
    return out


def demo(tmp_path: Path, *args: str) -> tuple[subprocess.Popen, str]:
    tag = uuid.uuid4().hex
    proc = subprocess.Popen(
        [sys.executable, "-m", "mmt", "demo", "--no-viewer", "--out", str(tmp_path), *args],
        cwd=ROOT,
        env={**os.environ, "MMT_TEST_TAG": tag},
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    return proc, tag


def no_leftovers(tag: str, proc: subprocess.Popen) -> None:
    deadline = time.monotonic() + 10
    while (left := [p for p in tagged(tag) if p != proc.pid]) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert left == [], f"processes left behind: {left}"


def test_demo_runs_the_pipeline_and_everything_exits_cleanly(tmp_path):
    proc, tag = demo(tmp_path, "--duration", "10")
    try:
        out, err = proc.communicate(timeout=600)
    finally:
        proc.kill()
    assert proc.returncode == 0, out[-3000:] + err[-3000:]
    for name in ("remote-site", "tessellation", "link", "operator"):
        assert re.search(rf"^mmt demo: {name} up: ", out, re.M), (name, out[-3000:])
        # stopped by the demo's SIGINT (or, the operator, by its own --duration), no SIGKILL
        line = re.search(rf"^mmt demo: {name}: exit status (-?\d+) \((.*)\)$", out, re.M)
        assert line is not None and line[2] in ("SIGINT", "ended by itself"), out[-2000:]
        assert int(line[1]) in (0, 130, -signal.SIGINT)
    no_leftovers(tag, proc)
    # the recording, read on its own: an object felt and a correction applied to the loop
    log = session_log(tmp_path / "session.mmtrec")
    s = log.states
    force = np.linalg.norm(np.stack([s["fx"], s["fy"], s["fz"]], axis=1), axis=1)
    assert force.max() > 0.1
    assert np.count_nonzero(force > 0.05) > 100
    assert log.corrections, "no model_correction reached the operator"
    revisions = [c.revision for slot in log.slots.values() for c in slot.changes if c.revision]
    assert max(revisions) > 1, "no corrected revision went into the haptic loop"
    tessellated = [c for slot in log.slots.values() for c in slot.changes if c.mesh]
    assert {c.name for c in tessellated} >= {"sphere"}
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["corrections_received"] == len(log.corrections)
    assert summary["contacts"] >= 1 and "sphere" in summary["objects"]
    assert (tmp_path / "plots" / "force.png").stat().st_size > 1000
    assert "summary" in out and "force error" in out


def test_a_killed_child_ends_the_demo_with_its_name_and_a_failure(tmp_path):
    proc, tag = demo(tmp_path, "--duration", "120")
    pids: dict[str, int] = {}
    try:
        for line in proc.stdout:
            m = re.match(r"mmt demo: started ([\w-]+) \(pid (\d+)\)", line)
            if m:
                pids[m[1]] = int(m[2])
            if line.startswith("mmt demo: all "):  # the session is running
                break
        else:
            pytest.fail(f"the demo never came up: {proc.stderr.read()[-2000:]}")
        # the tessellation service is idle by now: only the supervisor can notice it is gone
        os.kill(pids["tessellation"], signal.SIGKILL)
        out, err = proc.communicate(timeout=120)
    finally:
        proc.kill()
    assert proc.returncode == 1
    assert f"mmt demo: error: tessellation exited with status {-signal.SIGKILL}" in err
    assert "stopping the other processes" in err
    no_leftovers(tag, proc)
