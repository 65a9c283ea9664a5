"""Real-time trials: the site server, the link relay and the paced operator over sockets.

The fast tests check the pieces the real-time run adds to the virtual trial's
code (the site port applied per tick under the server's catch-up steps, the
agreement arithmetic). The real-time run itself takes its duration of wall
time plus ~10-20 s of process start-up, so it runs only with
``MMT_REALTIME_TESTS=1``.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np
import pytest
import yaml

from mmt.experiments.agreement import relative_difference
from mmt.experiments.realtime import _PortedSite, run_realtime_trial
from mmt.experiments.trial import SitePort, TrialConfig, make_site, run_trial, trial_setup

ROOT = Path(__file__).resolve().parents[1]

realtime = pytest.mark.skipif(
    os.environ.get("MMT_REALTIME_TESTS") != "1",
    reason="set MMT_REALTIME_TESTS=1 (a real-time trial: ~30 s wall, two child processes)",
)


@pytest.fixture(scope="module")
def table_scene(tmp_path_factory) -> str:
    doc = yaml.safe_load((ROOT / "scenes" / "demo.yaml").read_text())
    doc["objects"] = [o for o in doc["objects"] if o["name"] == "table"]
    doc["objects"][0]["surface"] = str(ROOT / "scenes" / "table.json")
    path = tmp_path_factory.mktemp("scene") / "table.yaml"
    path.write_text(yaml.safe_dump(doc))
    return str(path)


def _pressed_sites(table_scene: str, chunks: list[int]):
    """The tdpa site pressed into the table by a held command, stepped per tick (reference)
    and through _PortedSite in the server's catch-up chunks of ``chunks`` ticks."""
    cfg = TrialConfig(mode="tdpa", rtt_ms=0.0, scene=table_scene)
    setup = trial_setup(cfg)
    ref, port_ref = make_site(cfg, setup), SitePort(cfg, setup.kp)
    ported = _PortedSite(make_site(cfg, setup), SitePort(cfg, setup.kp))
    target = setup.start.copy()
    target[2] = setup.surface_z - 0.006
    traj_ref, traj = [], []
    for n in chunks:
        port_ref.receive(target)
        ported.command(target, None)
        for _ in range(n):
            port_ref.apply(ref, cfg.dt)
            ref.step(cfg.dt)
            traj_ref.append(ref.robot.position.copy())
        ported.step(n * cfg.dt)
        traj.append(ported.robot.position.copy())
        target = target + np.array([0.0005, 0.0, -0.0002])
    return np.array(traj_ref), np.array(traj), port_ref, ported, np.cumsum(chunks) - 1


def test_ported_site_applies_the_port_every_tick_of_a_catch_up_step(table_scene):
    chunks = [1, 3, 7, 1, 50, 2, 200, 5]
    ref, got, port_ref, ported, ends = _pressed_sites(table_scene, chunks)
    np.testing.assert_array_equal(got, ref[ends])  # bit for bit: the same per-tick calls
    assert ported.time_s == pytest.approx(sum(chunks) * 1e-3)
    # the site port's controller really ran (tdpa): the press made it observe energy
    assert port_ref.pc.energy != 0.0
    assert ported._port.pc.energy == port_ref.pc.energy


def test_relative_difference():
    assert relative_difference(1.1, 1.0) == pytest.approx(0.1)
    assert relative_difference(0.9, 1.0) == pytest.approx(0.1)
    assert math.isnan(relative_difference(1.0, 0.0))
    assert math.isnan(relative_difference(math.nan, 1.0))


@realtime
def test_realtime_trial_agrees_with_virtual_time(table_scene):
    # direct over a 100 ms link: the displayed force is the remote force one round trip
    # late, a continuous function of the timing (mmt's error jumps when a correction lands
    # one fit earlier or later, which a short trial cannot average out). Measured: 0.4 %
    # (10 s, demo scene, machine busy but pacing: 6 % of ticks late); 2.4-9.8 % (3 s,
    # table, with a sweep on both cores: 75-92 % of ticks more than a tick late)
    cfg = TrialConfig(mode="direct", rtt_ms=100.0, duration_s=3.0, scene=table_scene)
    virtual = run_trial(cfg)
    real = run_realtime_trial(cfg)
    v, r = virtual.metrics["force_rmse_n"], real.metrics["force_rmse_n"]
    m = real.metrics
    assert v > 0.05  # there was contact and an error to compare
    assert m["rt_wall_s"] == pytest.approx(3.0, abs=0.5)
    assert relative_difference(r, v) <= 0.25, (v, r, m)
    if m["rt_late_ticks_frac"] > 0.25:
        pytest.skip(
            f"agreement {100 * relative_difference(r, v):.1f} % within 25 %; the 10 % target "
            f"needs 1 kHz pacing and {100 * m['rt_late_ticks_frac']:.0f} % of ticks were late"
        )
    assert relative_difference(r, v) <= 0.10, (v, r, m)


def test_fast_operator_command_bytes_equal_the_models():
    from mmt.experiments.trial import encode_operator_command
    from protocol.remote import OperatorCommand, decode_message, encode_message

    rng = np.random.default_rng(5)
    for seq in range(50):
        x = rng.normal(scale=0.05, size=3)
        sent = float(rng.uniform(0, 1e4))
        fast = encode_operator_command("operator/exp", seq, sent, x)
        model = OperatorCommand(sender="operator/exp", seq=seq, sent=sent, position=tuple(x))
        assert fast == encode_message(model)
        assert decode_message(fast, 1024).position == tuple(x)


def test_fast_vec3_equals_decode_message_and_rejects_what_it_rejects():
    import msgpack

    from mmt.experiments.trial import encode_operator_command, fast_vec3
    from protocol.remote import (
        MAX_COMMAND_BYTES,
        RemoteMessageError,
        decode_message,
        encode_robot_state,
    )

    rng = np.random.default_rng(7)
    for seq in range(50):
        x, f = rng.normal(scale=0.05, size=3), rng.normal(scale=3.0, size=3)
        cmd = encode_operator_command("operator/exp", seq, 0.1 * seq, x)
        got = fast_vec3(cmd, "operator_command", "position", MAX_COMMAND_BYTES)
        assert got == decode_message(cmd, MAX_COMMAND_BYTES).position
        rob = encode_robot_state("site/exp", seq, 0.1, 0.1, x, x, f)
        assert fast_vec3(rob, "robot_state", "force", 4096) == decode_message(rob, 4096).force
    good = msgpack.unpackb(encode_operator_command("operator/exp", 1, 0.5, np.zeros(3)))
    bad = [
        {**good, "position": [float("nan"), 0.0, 0.0]},
        {**good, "position": [2e3, 0.0, 0.0]},  # beyond MAX_COORDINATE
        {**good, "position": [0.0, 0.0]},
        {**good, "version": 99},
        {**good, "type": "robot_state"},
    ]
    for obj in bad:
        data = msgpack.packb(obj)
        with pytest.raises(RemoteMessageError):
            decode_message(data, MAX_COMMAND_BYTES, ("operator_command",))
        with pytest.raises(RemoteMessageError):
            fast_vec3(data, "operator_command", "position", MAX_COMMAND_BYTES)
    with pytest.raises(RemoteMessageError):
        fast_vec3(b"\xc1 not msgpack", "operator_command", "position", MAX_COMMAND_BYTES)


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["--mode", "wave"], "--mode"),
        (["--rtt", "1,x"], "--rtt"),
        (["--rtt", "-5"], "rtt"),
        (["--duration", "0.2"], "duration"),
    ],
)
def test_agreement_cli_bad_input_is_one_line(argv, needle, tmp_path, capsys):
    from mmt.cli import main

    code = main(["experiment", "agreement", "--out", str(tmp_path), *argv])
    err = capsys.readouterr().err.strip()
    assert code == 2
    assert len(err.splitlines()) == 1 and needle in err
