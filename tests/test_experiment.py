"""Latency experiments in virtual time: determinism, engines, the three modes' behaviour.

Short trials on the demo scene's table alone (the trial only touches the table;
one object keeps the site's build and ticks cheap). Claims are checked against
independent quantities: the configured link delay (tick counts), the truth
renderer's force, the passivity observer's energy.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml

from mmt.experiments.report import read_csv, targets, write_csv
from mmt.experiments.sweep import run_sweep, sweep_configs
from mmt.experiments.trial import ENERGY_LIMIT_J, TrialConfig, run_trial

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def table_scene(tmp_path_factory) -> str:
    doc = yaml.safe_load((ROOT / "scenes" / "demo.yaml").read_text())
    doc["objects"] = [o for o in doc["objects"] if o["name"] == "table"]
    doc["objects"][0]["surface"] = str(ROOT / "scenes" / "table.json")
    path = tmp_path_factory.mktemp("scene") / "table.yaml"
    path.write_text(yaml.safe_dump(doc))
    return str(path)


def _csv(results, path: Path) -> bytes:
    write_csv(results, path)
    return path.read_bytes()


def test_equal_seeds_give_identical_results_csv(table_scene, tmp_path):
    configs = sweep_configs([0, 50], ["direct", "mmt"], 1, duration_s=1.5, scene=table_scene)
    a = _csv(run_sweep(configs), tmp_path / "a.csv")
    b = _csv(run_sweep(configs), tmp_path / "b.csv")
    assert a == b
    other = sweep_configs(
        [0, 50], ["direct", "mmt"], 1, duration_s=1.5, scene=table_scene, base_seed=7
    )
    c = _csv(run_sweep(other), tmp_path / "c.csv")
    assert c != a  # the seed reaches the trial (tremor, noise): the check can fail
    assert run_sweep([], jobs=2) == []
    rows = read_csv(tmp_path / "a.csv")
    assert [(r["mode"], r["rtt_ms"]) for r in rows] == [
        ("direct", 0),
        ("direct", 50),
        ("mmt", 0),
        ("mmt", 50),
    ]


def test_local_pool_and_dask_local_cluster_give_identical_rows(table_scene, tmp_path):
    distributed = pytest.importorskip("distributed")
    configs = sweep_configs([0, 100], ["tdpa"], 1, duration_s=1.5, scene=table_scene)
    pool = _csv(run_sweep(configs, jobs=2), tmp_path / "pool.csv")
    with (
        distributed.LocalCluster(
            n_workers=1, processes=False, threads_per_worker=1, dashboard_address=None
        ) as cluster,
        distributed.Client(cluster) as client,
    ):
        dask = _csv(run_sweep(configs, dask=client), tmp_path / "dask.csv")
    serial = _csv(run_sweep(configs), tmp_path / "serial.csv")
    assert pool == dask == serial


def test_a_model_message_reaches_the_operator_one_way_delay_later(table_scene):
    # 400 ms RTT, constant: every model message the site sends at tick i is applied by
    # the operator at tick i + 200 (1 ms ticks), none earlier, none lost
    r = run_trial(TrialConfig("mmt", 400, duration_s=6.0, scene=table_scene, record=True))
    sent = np.repeat(np.arange(r.series["down"].size), r.series["down"].astype(int))
    got = np.repeat(np.arange(r.series["model_rx"].size), r.series["model_rx"].astype(int))
    # the operator joined with the first upsert (sent at 1 ms): its session starts 200 ms on
    assert r.metrics["join_s"] == pytest.approx(0.201)
    got = got[got >= 200]  # sent before the session began (the initial upserts)
    assert sent.size >= 1 and got.size >= 1  # at least one correction
    assert got.size == np.count_nonzero(sent + 200 < r.series["t"].size)
    np.testing.assert_array_equal(got, sent[: got.size] + 200)


def test_mmt_is_stable_at_5000_ms_and_converges_to_its_0_ms_force_error(table_scene):
    fast = run_trial(TrialConfig("mmt", 0, duration_s=12.0, scene=table_scene)).metrics
    slow = run_trial(TrialConfig("mmt", 5000, duration_s=12.0, scene=table_scene)).metrics
    assert fast["stable"] and slow["stable"]
    assert slow["energy_generated_j"] <= ENERGY_LIMIT_J
    # the model converged only after the corrections crossed the 5 s loop ...
    assert slow["convergence_s"] > fast["convergence_s"] + 4.5
    # ... and from then on the force error is no larger than at 0 ms (target: <= 1.2x)
    assert slow["force_rmse_converged_n"] <= 1.2 * fast["force_rmse_converged_n"] + 0.02
    assert slow["force_rmse_converged_n"] < 0.2 * slow["force_rmse_n"]


def test_direct_degrades_at_100_ms_and_tdpa_keeps_it_passive(table_scene):
    rows = [
        run_trial(TrialConfig(m, rtt, duration_s=4.0, scene=table_scene)).metrics
        for m in ("direct", "tdpa")
        for rtt in (0, 100)
    ]
    d0, d100, t0, t100 = rows
    assert d0["stable"] and t0["stable"]
    assert (not d100["stable"]) or d100["force_rmse_n"] >= 3 * d0["force_rmse_n"]
    assert d100["energy_generated_j"] > 0.1  # the delayed loop generates energy
    assert t100["stable"] and t100["energy_generated_j"] < d100["energy_generated_j"] / 5
    assert t100["op_pc_dissipated_j"] > 0  # the controller did work
    checked = dict((a, c) for a, _, c in targets(rows))
    assert any("direct degrades" in a and c == "met" for a, c in checked.items())


def test_deadband_cuts_the_up_rate_by_90_percent_without_changing_mmt_force_error(table_scene):
    off = run_trial(TrialConfig("mmt", 0, duration_s=10.0, scene=table_scene)).metrics
    on = run_trial(TrialConfig("mmt", 0, duration_s=10.0, deadband=0.1, scene=table_scene)).metrics
    assert off["packets_up_per_s"] == pytest.approx(1000, rel=1e-3)
    assert on["packets_up_per_s"] <= 0.1 * off["packets_up_per_s"]
    # "no measurable change": below the 0.1 N force JND floor (operator_client.blend)
    assert abs(on["force_rmse_converged_n"] - off["force_rmse_converged_n"]) < 0.1
    assert on["stable"]


def test_cli_writes_csv_report_and_plots(table_scene, tmp_path, capsys):
    from mmt.cli import main

    out = tmp_path / "out"
    code = main(
        [
            "experiment",
            "latency",
            "--rtt",
            "0,200",
            "--mode",
            "direct,mmt",
            "--trials",
            "1",
            "--duration",
            "1.5",
            "--jobs",
            "1",
            "--scene",
            table_scene,
            "--out",
            str(out),
        ]
    )
    assert code == 0
    rows = read_csv(out / "results.csv")
    assert len(rows) == 4
    for col in (
        "mode",
        "rtt_ms",
        "trial",
        "stable",
        "force_rmse_n",
        "force_rmse_converged_n",
        "peak_force_n",
        "max_penetration_mm",
        "convergence_s",
        "packets_up_per_s",
        "packets_down_per_s",
    ):
        assert col in rows[0]
    report = (out / "report.md").read_text()
    assert "## Targets" in report and "example_rtt200.png" in report
    for png in ("summary.png", "summary_force_rmse_n.png", "example_mmt_rtt200.png"):
        assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["--mode", "wave"], "--mode"),
        (["--rtt", "1,x"], "--rtt"),
        (["--rtt", "-5"], "rtt"),
        (["--trials", "0"], "--trials"),
        (["--deadband", "2"], "deadband"),
        (["--profile", "nowhere"], "profile"),
    ],
)
def test_cli_bad_input_is_one_line(argv, needle, tmp_path, capsys):
    from mmt.cli import main

    code = main(["experiment", "latency", "--out", str(tmp_path), *argv])
    err = capsys.readouterr().err.strip()
    assert code == 2
    assert len(err.splitlines()) == 1 and needle in err
