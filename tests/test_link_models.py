"""The link models against closed forms: seeded statistics match their settings.

Tolerances are a few standard errors of the estimate for the sample size used
(stated next to each check), so a wrong mean, spread, rate or order fails.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from scipy.stats import spearmanr

from protocol.codec import ProtocolError
from protocol.errors import UserError
from services.link import (
    PROFILES,
    DelayLine,
    DirectionConfig,
    LinkProfile,
    load_profile,
    profile_for_rtt,
)
from services.link.models import jitter_from_uniform, load_trace

N = 20_000


def delays_ms(config: DirectionConfig, n: int = N, seed: int = 1, period_s: float = 0.001):
    line = DelayLine(config, seed)
    sent = np.arange(n) * period_s
    released = line.release_times(sent)
    return (released - sent) * 1000.0, line


def test_no_jitter_arrives_at_send_plus_delay():
    line = DelayLine(DirectionConfig(delay_ms=50.0), seed=3)
    for t in (0.0, 0.25, 1.0, 7.5):
        assert line.release_time(t) == pytest.approx(t + 0.05, abs=1e-12)


@pytest.mark.parametrize("dist", ["normal", "uniform", "pareto", "exponential"])
def test_jitter_mean_and_std_match_settings(dist):
    # delay far above the jitter so clipping at 0 never happens; reorder on: samples independent
    cfg = DirectionConfig(delay_ms=100.0, jitter_ms=10.0, jitter_distribution=dist, reorder=True)
    d, _ = delays_ms(cfg)
    # standard error of the mean 10/sqrt(N) = 0.07 ms; of the std <= ~0.2 ms (heavy tail: more)
    assert d.mean() == pytest.approx(100.0, abs=0.35)
    assert d.std() == pytest.approx(10.0, rel=0.06 if dist == "pareto" else 0.03)
    assert d.min() >= 0


def test_distribution_shapes():
    u = np.linspace(0.0005, 0.9995, 2000)
    uni = np.array([jitter_from_uniform(x, "uniform") for x in u])
    assert uni.min() == pytest.approx(-math.sqrt(3), abs=0.01)
    assert uni.max() == pytest.approx(math.sqrt(3), abs=0.01)
    par = np.array([jitter_from_uniform(x, "pareto") for x in u])
    # pareto (shape 3): lower bound (1 - 1.5) / sqrt(3/4) = -0.577, long right tail
    assert par.min() == pytest.approx(-0.5 / math.sqrt(0.75), abs=0.01)
    assert par.max() > 5


def test_clipped_at_zero():
    d, _ = delays_ms(DirectionConfig(delay_ms=1.0, jitter_ms=10.0, reorder=True), 5000)
    assert d.min() >= 0.0
    assert (d == 0).mean() == pytest.approx(0.46, abs=0.03)  # P(N(1, 10) < 0) = 0.46


def test_bernoulli_loss_rate():
    line = DelayLine(DirectionConfig(delay_ms=5, loss=0.1), seed=2)
    out = line.release_times(np.arange(N) * 0.001)
    # standard error sqrt(0.09 / N) = 0.0021
    assert np.isnan(out).mean() == pytest.approx(0.1, abs=0.007)
    assert line.counters["lost_random"] == np.isnan(out).sum()


def _runs(mask: np.ndarray) -> np.ndarray:
    """Lengths of the runs of True in a boolean array."""
    padded = np.concatenate([[False], mask, [False]]).astype(int)
    edges = np.flatnonzero(np.diff(padded))
    return edges[1::2] - edges[::2]


def test_gilbert_elliott_bursts():
    p, r = 0.01, 0.2
    cfg = DirectionConfig(delay_ms=5, ge_p_good_to_bad=p, ge_p_bad_to_good=r)
    line = DelayLine(cfg, seed=4)
    lost = np.isnan(line.release_times(np.arange(200_000) * 1e-4))
    bursts = _runs(lost)
    # mean burst = 1 / r = 5 messages (geometric); ~380 bursts: standard error ~0.23
    assert bursts.mean() == pytest.approx(1 / r, rel=0.12)
    assert lost.mean() == pytest.approx(p / (p + r), rel=0.12)
    assert cfg.mean_loss() == pytest.approx(p / (p + r))
    # independent loss at the same rate gives bursts of ~1.05: the two are told apart
    iid = np.isnan(DelayLine(DirectionConfig(loss=p / (p + r)), 4).release_times(np.zeros(20000)))
    assert _runs(iid).mean() < 1.2


def test_bandwidth_throughput_and_queue():
    cfg = DirectionConfig(delay_ms=10, bandwidth_kbps=800.0)  # 100 000 bytes/s
    line = DelayLine(cfg, seed=0)
    # 1000 messages of 1000 bytes all sent at t = 0: the last leaves at 1000 * 0.01 s = 10 s
    out = line.release_times(np.zeros(1000), np.full(1000, 1000))
    assert out[0] == pytest.approx(0.01 + 0.01)
    assert out[-1] == pytest.approx(10.0 + 0.01)
    assert np.diff(out) == pytest.approx(np.full(999, 0.01))
    # paced below the rate: no queueing, each message takes size / rate
    line = DelayLine(cfg, seed=0)
    out = line.release_times(np.arange(100) * 0.02, np.full(100, 1000))
    assert out - np.arange(100) * 0.02 == pytest.approx(np.full(100, 0.02))


def test_queue_limit_drops_tail():
    cfg = DirectionConfig(bandwidth_kbps=800.0, queue_limit_bytes=5000)
    line = DelayLine(cfg, seed=0)
    out = line.release_times(np.zeros(20), np.full(20, 1000))
    # the limit counts the bytes not yet sent, the one on the wire included: 5 x 1000 fit
    assert np.isfinite(out).sum() == 5
    assert line.counters["dropped_queue"] == 15
    # once the queue drains (at 0.05 s) the next message is accepted again
    assert line.release_time(0.05, 1000) == pytest.approx(0.06)


def test_no_reordering_unless_asked():
    cfg = DirectionConfig(delay_ms=20.0, jitter_ms=10.0)
    d, line = delays_ms(cfg, 5000)
    released = np.arange(5000) * 0.001 + d / 1000
    assert np.all(np.diff(released) >= 0)
    inverted = np.diff(
        DelayLine(cfg.model_copy(update={"reorder": True}), 1).release_times(
            np.arange(5000) * 0.001
        )
    )
    assert (inverted < 0).sum() > 500  # with reordering allowed, jitter of 10 ms at 1 kHz reorders


def test_delay_steps_honoured():
    cfg = DirectionConfig(delay_ms=10.0, steps=[(1.0, 100.0), (2.0, 30.0)])
    line = DelayLine(cfg, seed=0, origin_s=100.0)
    assert line.release_time(100.5) == pytest.approx(100.51)
    assert line.release_time(101.0) == pytest.approx(101.1)
    assert line.release_time(101.99) == pytest.approx(102.09)
    # the drop from 100 to 30 ms: without reordering the next waits for the previous one
    assert line.release_time(102.0) == pytest.approx(102.09)
    assert line.release_time(102.2) == pytest.approx(102.23)


def test_trace_followed(tmp_path):
    path = tmp_path / "trace.csv"
    path.write_text("t_s,delay_ms,comment\n0,10,a\n1,50,b\n3,20,c\n")
    ts, ds = load_trace(path)
    assert ts.tolist() == [0, 1, 3] and ds.tolist() == [10, 50, 20]
    lin = DelayLine(DirectionConfig(trace_csv=str(path), reorder=True), 0)
    step = DelayLine(
        DirectionConfig(trace_csv=str(path), trace_interpolation="step", reorder=True), 0
    )
    for t, linear, held in ((0.0, 10, 10), (0.5, 30, 10), (2.0, 35, 50), (5.0, 20, 20)):
        assert (lin.release_time(t) - t) * 1000 == pytest.approx(linear)
        assert (step.release_time(t) - t) * 1000 == pytest.approx(held)


def test_bad_trace_is_one_line_error(tmp_path):
    path = tmp_path / "bad.csv"
    path.write_text("t_s,delay_ms\n0,10\n0,20\n")
    with pytest.raises(ProtocolError, match="line 3: t_s must increase"):
        load_trace(path)
    (tmp_path / "h.csv").write_text("time,delay\n0,1\n")
    with pytest.raises(ProtocolError, match="columns t_s,delay_ms"):
        load_trace(tmp_path / "h.csv")


def test_equal_seeds_identical_different_seeds_not():
    cfg = PROFILES["lte"].down
    t = np.arange(5000) * 0.001
    a = DelayLine(cfg, 7).release_times(t, np.full(5000, 200))
    b = DelayLine(cfg, 7).release_times(t, np.full(5000, 200))
    c = DelayLine(cfg, 8).release_times(t, np.full(5000, 200))
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c, equal_nan=True)


def test_loss_pattern_independent_of_jitter():
    base = DirectionConfig(delay_ms=10, loss=0.2)
    a = DelayLine(base, 5).release_times(np.arange(2000) * 1e-3)
    b = DelayLine(base.model_copy(update={"jitter_ms": 3.0}), 5).release_times(
        np.arange(2000) * 1e-3
    )
    np.testing.assert_array_equal(np.isnan(a), np.isnan(b))


@pytest.mark.parametrize(
    ("fields", "message"),
    [
        ({"delay_ms": -1.0}, "delay_ms"),
        ({"loss": 1.5}, "loss"),
        ({"jitter_distribution": "cauchy"}, "jitter_distribution"),
        ({"surprise": 1}, "surprise"),
        ({"steps": [[2.0, 10.0], [1.0, 5.0]]}, "steps"),
        ({"delay_ms": "10"}, "delay_ms"),
        ({"bandwidth_kbps": 0.0}, "bandwidth_kbps"),
    ],
)
def test_bad_config_names_the_field(fields, message):
    with pytest.raises(ProtocolError, match=message) as info:
        DirectionConfig.parse(fields)
    assert "\n" not in str(info.value)


def test_shipped_profiles_have_their_rtt():
    expected = {
        "5g": (10, 3),
        "lte": (50, 20),
        "intercontinental": (180, 21.2),
        "geo-satellite": (600, 14.1),
    }
    for name, (rtt, jitter) in expected.items():
        p = PROFILES[name]
        assert p.rtt_ms == pytest.approx(rtt)
        assert p.rtt_jitter_ms == pytest.approx(jitter, rel=0.01)
    assert PROFILES["mars-relay"].rtt_ms >= 2000
    assert PROFILES["lan"].rtt_ms < 1 and PROFILES["metro-150km"].rtt_ms <= 3
    # sampled RTT of the 5g profile, messages 50 ms apart (no-overtaking rarely binds)
    t = np.arange(N) * 0.05
    up = DelayLine(PROFILES["5g"].up, 1).release_times(t)
    down = DelayLine(PROFILES["5g"].down, 2).release_times(t)
    rtt = ((up - t) + (down - t)) * 1000
    rtt = rtt[np.isfinite(rtt)]
    assert np.mean(rtt) == pytest.approx(10, abs=0.1)
    assert np.std(rtt) == pytest.approx(3, rel=0.05)


def test_correlated_jitter_keeps_the_marginal_and_the_order_cheap():
    """Independent jitter with no overtaking inflates the mean at 1 kHz; drifting jitter not."""
    dense = np.arange(N) * 1e-3
    drifting = PROFILES["intercontinental"].down
    assert drifting.jitter_correlation_ms == 100
    independent = drifting.model_copy(update={"jitter_correlation_ms": 0.0})
    d_ind = (DelayLine(independent, 1).release_times(dense) - dense) * 1000
    d_drift = (DelayLine(drifting, 1).release_times(dense) - dense) * 1000
    assert np.mean(d_ind) > 90 + 15  # a message waits behind a slower predecessor
    assert np.mean(d_drift) == pytest.approx(90, abs=4)


@pytest.mark.parametrize("dist", ["normal", "uniform", "pareto", "exponential"])
def test_correlated_jitter_statistics(dist):
    tau_ms, period = 20.0, 0.01
    cfg = DirectionConfig(
        delay_ms=100.0,
        jitter_ms=10.0,
        jitter_distribution=dist,
        jitter_correlation_ms=tau_ms,
        reorder=True,
    )
    d, _ = delays_ms(cfg, 40_000, period_s=period)
    rho = math.exp(-period * 1000 / tau_ms)  # 0.61; effective samples ~ N (1 - rho)/(1 + rho)
    # effective n ~ 9700: standard error of the mean 0.1 ms
    assert d.mean() == pytest.approx(100.0, abs=0.5)
    assert d.std() == pytest.approx(10.0, rel=0.08 if dist == "pareto" else 0.04)
    # a Gaussian copula with correlation rho has Spearman's rank correlation
    # (6 / pi) asin(rho / 2), whatever the marginals (0.59 here; standard error ~0.01)
    lag1 = spearmanr(d[:-1], d[1:]).statistic
    assert lag1 == pytest.approx(6 / math.pi * math.asin(rho / 2), abs=0.03)
    if dist == "uniform":
        assert d.min() >= 100 - 10 * math.sqrt(3) - 1e-9
        assert d.max() <= 100 + 10 * math.sqrt(3) + 1e-9


def test_lte_loss_rate():
    line = DelayLine(PROFILES["lte"].down, 3)
    lost = np.isnan(line.release_times(np.arange(200_000) * 1e-4))
    assert lost.mean() == pytest.approx(PROFILES["lte"].down.mean_loss(), rel=0.2)


def test_profile_for_rtt():
    p = profile_for_rtt(200, jitter_ms=20, loss=0.01)
    assert p.up == p.down
    assert p.rtt_ms == pytest.approx(200) and p.rtt_jitter_ms == pytest.approx(20)
    assert p.up.loss == 0.01
    with pytest.raises(ProtocolError, match="rtt_ms"):
        profile_for_rtt(-1)
    assert profile_for_rtt(100, 10, jitter_correlation_ms=0).up.jitter_correlation_ms == 0


def test_load_profile_names_and_files(tmp_path):
    assert load_profile("5g") is PROFILES["5g"]
    with pytest.raises(UserError, match="known: lan, metro-150km, 5g"):
        load_profile("6g")
    (tmp_path / "d.csv").write_text("t_s,delay_ms\n0,5\n10,50\n")
    (tmp_path / "p.yaml").write_text(
        "name: custom\nup: {delay_ms: 7}\ndown: {trace_csv: d.csv, jitter_ms: 1}\n"
    )
    p = load_profile(tmp_path / "p.yaml")
    assert isinstance(p, LinkProfile) and p.name == "custom" and p.up.delay_ms == 7
    assert DelayLine(p.down, 0).base_delay_ms(5.0) == pytest.approx(27.5)
    (tmp_path / "b.yaml").write_text("name: b\nboth: {delay_ms: 3, steps: [[1, 9]]}\n")
    b = load_profile(str(tmp_path / "b.yaml"))
    assert b.up == b.down and b.up.steps == [(1.0, 9.0)]
    (tmp_path / "e.yaml").write_text("name: e\nup: {delay_ms: 3}\ndown: {loss: 2}\n")
    with pytest.raises(ProtocolError, match=r"down\.loss"):
        load_profile(tmp_path / "e.yaml")
    (tmp_path / "m.yaml").write_text("name: m\nboth: {trace_csv: missing.csv}\n")
    with pytest.raises(ProtocolError, match="cannot read"):
        load_profile(tmp_path / "m.yaml")


def test_the_readme_example_runs(capsys):
    text = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    code = text.split("<!-- link-api -->", 1)[1].split("```python\n", 1)[1].split("```", 1)[0]
    exec(compile(code, "README.md", "exec"), {})
    assert "RTT 180 ms" in capsys.readouterr().out


@pytest.mark.parametrize("reorder", [False, True])
@pytest.mark.parametrize("delay_ms", [0.0, 37.5, 2500.0])
def test_the_pure_delay_short_path_is_the_general_model(reorder, delay_ms):
    """A pure delay (no bandwidth, loss, jitter, steps, trace) takes release_time's short
    path: the same release times and counters as the general path (forced on a twin)."""
    cfg = DirectionConfig(delay_ms=delay_ms, reorder=reorder)
    fast, general = DelayLine(cfg, seed=4), DelayLine(cfg, seed=4)
    assert fast._pure_delay_s is not None
    general._pure_delay_s = None
    rng = np.random.default_rng(5)
    # send times out of order now and then: the no-reorder rule must bind
    sends = np.cumsum(rng.uniform(-0.002, 0.003, 2000))
    for t, n in zip(sends.tolist(), rng.integers(10, 200, 2000).tolist(), strict=True):
        assert fast.release_time(t, n) == general.release_time(t, n)
    assert fast.counters == general.counters
    # a jittered or lossy link is not pure
    assert DelayLine(DirectionConfig(delay_ms=5, jitter_ms=1))._pure_delay_s is None
    assert DelayLine(DirectionConfig(delay_ms=5, loss=0.01))._pure_delay_s is None
