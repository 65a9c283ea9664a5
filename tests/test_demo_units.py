"""mmt demo's parts without the pipeline: supervisor, status parsing, summary maths, settings."""

from __future__ import annotations

import signal
import sys
import time
from types import SimpleNamespace

import numpy as np
import pytest

from mmt.demo import settings as cfg
from mmt.demo.container import service_argv
from mmt.demo.launcher import wait_ready
from mmt.demo.status import DemoStatus
from mmt.demo.summary import contact_episodes, force_errors
from mmt.demo.supervisor import ChildFailed, Supervisor, group_members
from protocol.errors import UsageError

# a child that ignores SIGINT and SIGTERM and has a grandchild in its process group
STUBBORN = """
import signal, subprocess, sys, time
signal.signal(signal.SIGINT, signal.SIG_IGN)
signal.signal(signal.SIGTERM, signal.SIG_IGN)
grandchild = "import signal, time; signal.signal(signal.SIGINT, signal.SIG_IGN); time.sleep(60)"
subprocess.Popen([sys.executable, "-c", grandchild])
print("ready", flush=True)
time.sleep(60)
"""


def test_stop_escalates_to_kill_and_leaves_no_process_in_the_group(tmp_path):
    sup = Supervisor(log_dir=tmp_path, grace_int_s=0.3, grace_term_s=0.3)
    child = sup.start("stubborn", ["-c", STUBBORN], program=[sys.executable])
    child.wait_for("ready", 20)
    pgid = child.pid
    assert len(group_members([pgid])) == 2  # the child and its grandchild
    sup.stop()
    assert child.signals == ["SIGINT", "SIGTERM", "SIGKILL"]
    assert child.returncode == -signal.SIGKILL
    deadline = time.monotonic() + 5
    while group_members([pgid]) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert group_members([pgid]) == []
    assert "ready" in (tmp_path / "stubborn.log").read_text()


def test_a_child_that_exits_by_itself_is_reported_with_its_last_lines():
    sup = Supervisor(grace_int_s=0.5)
    code = "import sys; print('boom: the socket is taken', file=sys.stderr); sys.exit(3)"
    child = sup.start("site", ["-c", code], program=[sys.executable])
    with pytest.raises(ChildFailed) as err:
        child.wait_for("never printed", 20)
    assert "site exited with status 3" in str(err.value)
    assert "boom: the socket is taken" in str(err.value)
    assert sup.crashed() is child
    sup.stop()
    assert child.signals == []  # it was gone already


@pytest.mark.parametrize("parent_ignores_sigint", [False, True])
def test_a_child_stopped_by_sigint_is_not_a_crash(parent_ignores_sigint):
    # a shell's background job (a CI runner's, a script's `mmt demo &`) ignores SIGINT, and
    # an ignored signal stays ignored in children: the supervisor must not pass that on
    previous = signal.signal(
        signal.SIGINT, signal.SIG_IGN if parent_ignores_sigint else signal.default_int_handler
    )
    try:
        sup = Supervisor(grace_int_s=5)
        child = sup.start("calm", ["-c", "import time; print('up', flush=True); time.sleep(60)"],
                          program=[sys.executable])  # fmt: skip
        assert signal.getsignal(signal.SIGINT) is (
            signal.SIG_IGN if parent_ignores_sigint else signal.default_int_handler
        )
        child.wait_for("up", 20)
        sup.stop()
    finally:
        signal.signal(signal.SIGINT, previous)
    # Python ends on an uncaught KeyboardInterrupt by re-raising SIGINT
    assert child.signals == ["SIGINT"] and child.returncode == -signal.SIGINT
    assert sup.crashed() is None


def test_a_slow_start_says_how_long_it_has_waited_and_a_quick_one_says_nothing():
    sup = Supervisor(grace_int_s=2)
    slow = (
        "import time; print('compiling kernels', flush=True); time.sleep(1.6); "
        "print('up at tcp://x', flush=True); time.sleep(60)"
    )
    quick = "import time; print('up at tcp://y', flush=True); time.sleep(60)"
    try:
        child = sup.start("slow", ["-c", slow], program=[sys.executable])
        said: list[str] = []
        m = wait_ready(sup, child, r"up at (\S+)", timeout=20, note_every=0.5, say=said.append)
        assert m[1] == "tcp://x"
        assert 1 <= len(said) <= 4, said  # one a loop turn (<= 1 s) once 0.5 s have passed
        assert all(line.startswith("waiting for slow: ") for line in said)
        assert said[0].endswith("its last line: compiling kernels")
        other = sup.start("quick", ["-c", quick], program=[sys.executable])
        heard: list[str] = []
        assert wait_ready(sup, other, r"up at (\S+)", 20, note_every=5, say=heard.append)[1] == (
            "tcp://y"
        )
        assert heard == []
        with pytest.raises(ChildFailed, match="quick not ready after 1.5 s"):
            wait_ready(sup, other, "never printed", timeout=1.5, note_every=0.5, say=heard.append)
        assert heard and heard[0].startswith("waiting for quick: ")
    finally:
        sup.stop()


# lines as mmt operator prints them (copied from a run)
OPERATOR_LINES = [
    "[2/13] sphere: 2,602 triangles (remote, 0.53 s)",
    "[6/13] _slot0: 1 triangles (remote, 0.00 s)",
    "remote object torus: 2,988 triangles (http, 0.41 s)",
    "t=   4.0s ticks    1982  late p50/p99/p99.9/max 0.2/0.3/0.4/944 us  compute p50/p99/max "
    "78.4/119.6/193 us  missed 1  >100us 0.05%  |F|max 1.89 N  contact 58%",
]


def test_status_reads_mesh_and_timing_lines():
    status = DemoStatus()
    for line in OPERATOR_LINES:
        status.on_line("operator", "err", line)
    status.on_line("remote-site", "err", "[2/5] sphere: 24,950 contact triangles (6.58 s)")
    assert set(status.objects) == {"sphere", "torus"}  # placeholders and the site's lines left out
    assert status.objects["sphere"].triangles == 2602
    assert status.objects["sphere"].ms == pytest.approx(530)
    assert status.objects["torus"].triangles == 2988
    assert status.late_p99_us == pytest.approx(0.3) and status.missed == 1
    assert "objects 2 tessellated (5,590 triangles)" in status.line()


def test_contact_episodes_against_a_loop():
    rng = np.random.default_rng(3)
    force = np.where(rng.random(500) < 0.3, rng.random(500), 0.0)
    touching = force > 0.05
    expected = sum(1 for i in range(500) if touching[i] and (i == 0 or not touching[i - 1]))
    assert contact_episodes(force) == expected > 10


def test_force_error_is_zero_when_the_site_echoes_the_felt_force_one_round_trip_later():
    rtt = 0.2
    t = np.arange(0, 5, 0.001)
    f = np.stack([np.sin(3 * t).clip(0), 0 * t, np.cos(2 * t).clip(0)], axis=1)
    states = np.zeros(t.size, dtype=[("fx", "f8"), ("fy", "f8"), ("fz", "f8")])
    states["fx"], states["fy"], states["fz"] = f.T
    robot_t = np.arange(0.3, 5, 0.005)
    idx = np.searchsorted(t, robot_t - rtt, side="right") - 1
    log = SimpleNamespace(
        t=t, states=states, robot_t=robot_t, robot_force=f[idx].copy(),
        rtt=(robot_t, np.full(robot_t.size, rtt)),
    )  # fmt: skip
    _, err, measured_rtt = force_errors(log)
    assert measured_rtt == pytest.approx(rtt)
    assert err.size > 100 and err.max() < 1e-12
    log.robot_force = f[idx] + np.array([0.0, 0.3, 0.4])  # a constant 0.5 N model error
    _, err, _ = force_errors(log)
    assert np.allclose(err, 0.5)


def test_settings_from_the_environment_and_one_line_errors(monkeypatch, tmp_path):
    monkeypatch.setenv("MMT_OPERATOR_DURATION", "12.5")
    monkeypatch.setenv("MMT_OPERATOR_REMOTE", "tcp://link:6000")
    argv = service_argv("operator")
    assert argv[argv.index("--duration") + 1] == "12.5"
    assert argv[argv.index("--remote") + 1] == "tcp://link:6000"
    assert "--no-realtime" in argv and argv[argv.index("--device") + 1] == "sim"
    monkeypatch.setenv("MMT_OPERATOR_DURATION", "-1")
    with pytest.raises(UsageError, match="^MMT_OPERATOR_DURATION: .*greater than 0"):
        service_argv("operator")
    monkeypatch.setenv("MMT_SITE_PORT", "65535")  # P+2 would not fit
    with pytest.raises(UsageError, match="^MMT_SITE_PORT: "):
        service_argv("remote-site")
    monkeypatch.setenv("MMT_DEMO_PROFILE", "lte")
    assert cfg.load(cfg.DemoSettings).profile == "lte"


def test_an_unwritable_output_folder_is_one_line(tmp_path):
    """The compose bug (the image's user, a bind-mounted runs folder owned by root) as one line.

    A regular file where the folder should be: nobody can write under it, root included.
    """
    import os
    import subprocess

    blocker = tmp_path / "runs"
    blocker.write_text("not a folder")
    run = subprocess.run(
        [sys.executable, "-m", "mmt", "container", "operator"],
        env={**os.environ, "MMT_OPERATOR_OUT": f"{blocker}/compose"},
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert run.returncode == 2, run.stderr
    lines = run.stderr.strip().splitlines()
    assert len(lines) == 2 and lines[0].startswith("mmt container operator: mmt operator ")
    assert lines[1].startswith(f"mmt container: error: MMT_OPERATOR_OUT: cannot write {blocker}")
    assert "MMT_UID=$(id -u)" in lines[1]


@pytest.mark.parametrize(
    ("argv", "env", "message"),
    [
        (["--profile", "moon"], {}, "mmt demo: error: --profile: unknown profile 'moon'; known: "),
        (["--duration", "0"], {}, "mmt demo: error: --duration: must be in (0, 86400] seconds"),
        (["--scene", "nope.yaml"], {}, "mmt demo: error: --scene: file not found: nope.yaml"),
        ([], {"MMT_DEMO_DURATION": "soon"}, "mmt demo: error: MMT_DEMO_DURATION: "),
    ],
)
def test_bad_demo_input_is_one_line_before_anything_starts(
    argv, env, message, capsys, monkeypatch, tmp_path
):
    from mmt.cli import main

    for k, v in env.items():
        monkeypatch.setenv(k, v)
    assert main(["demo", "--out", str(tmp_path / "run"), *argv]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(message), err
    assert not (tmp_path / "run" / "logs").exists()  # no child was started
