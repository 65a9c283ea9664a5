"""Survey analysis: the logistic fit against synthetic data of known parameters, thresholds,
Fig. 10 and ``mmt survey analyse``."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mmt.cli import main
from operator_client.survey.analysis import (
    fit_logistic,
    participant_thresholds,
    plot_fig10,
    shares,
)
from operator_client.survey.design import STUDY_EPS, SurveyDesign, trial_sequence
from operator_client.survey.results import ResultsFile, make_row, read_rows

LEVELS_MM = np.array([25.0 * e for e in STUDY_EPS])  # the study's eps_R, 12.5 ... 0.05 mm
TRUE_A, TRUE_B = -1.5, -2.0  # P(smooth) = 0.5 at eps_R = 10^(-a/b) = 10^-0.75 = 0.178 mm


def simulate(a: float, b: float, per_level: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    x = np.repeat(LEVELS_MM, per_level)
    p = 1 / (1 + np.exp(-(a + b * np.log10(x))))
    return x, (rng.random(x.size) < p).astype(float)


def test_fit_recovers_known_parameters():
    x, y = simulate(TRUE_A, TRUE_B, 400, seed=1)
    fit = fit_logistic(x, y)
    assert fit.converged and fit.n == x.size
    assert fit.a_ci[0] < TRUE_A < fit.a_ci[1]
    assert fit.b_ci[0] < TRUE_B < fit.b_ci[1]
    true_threshold = 10 ** (-TRUE_A / TRUE_B)
    assert fit.threshold_ci_mm[0] < true_threshold < fit.threshold_ci_mm[1]
    assert fit.threshold_mm == pytest.approx(true_threshold, rel=0.1)
    assert fit.p_smooth(np.array([true_threshold]))[0] == pytest.approx(0.5, abs=0.03)


def test_estimate_solves_the_score_equations():
    # the maximum-likelihood estimate: sum (y - p) = 0 and sum (y - p) x = 0, checked
    # directly (independent of the optimiser that found it)
    x, y = simulate(TRUE_A, TRUE_B, 50, seed=2)
    fit = fit_logistic(x, y)
    lx = np.log10(x)
    p = 1 / (1 + np.exp(-(fit.a + fit.b * lx)))
    assert abs(np.sum(y - p)) < 1e-5
    assert abs(np.sum((y - p) * lx)) < 1e-5
    # and the covariance is the inverse Fisher information there
    w = p * (1 - p)
    info = np.array([[w.sum(), (w * lx).sum()], [(w * lx).sum(), (w * lx * lx).sum()]])
    np.testing.assert_allclose(fit.covariance @ info, np.eye(2), atol=1e-8)


def test_confidence_intervals_cover_at_their_level():
    # 21 participants x 4 shapes per level, as the study had: a realistic sample size
    hits_b = hits_t = 0
    runs = 300
    true_t = 10 ** (-TRUE_A / TRUE_B)
    for seed in range(runs):
        fit = fit_logistic(*simulate(TRUE_A, TRUE_B, 84, seed=1000 + seed))
        hits_b += fit.b_ci[0] < TRUE_B < fit.b_ci[1]
        hits_t += fit.threshold_ci_mm[0] < true_t < fit.threshold_ci_mm[1]
    # nominal 95 %: with 300 runs the binomial spread is about +-2.5 %
    assert 0.90 <= hits_b / runs <= 0.99
    assert 0.90 <= hits_t / runs <= 0.99


def test_fit_refuses_what_cannot_be_fitted():
    assert fit_logistic(np.array([1.0, 1.0, 1.0]), np.array([0, 1, 0])) is None  # one level
    assert fit_logistic(LEVELS_MM, np.zeros(8)) is None  # no smooth answer at all
    separated = fit_logistic(LEVELS_MM, (LEVELS_MM < 0.3).astype(float))
    assert separated is not None and not separated.converged
    assert "separated" in separated.note


def answers(tmp_path, ratings_by_participant: dict[str, dict[tuple[str, float], str]]):
    path = tmp_path / "results.csv"
    f = ResultsFile(path)
    d = SurveyDesign(shapes=("sphere", "bullet"), eps=STUDY_EPS)
    for pid, ratings in ratings_by_participant.items():
        for t in trial_sequence(d):
            f.append(make_row(pid, d, t, ratings[(t.shape, t.eps)], 3.0, 100, "sim"))
    return path


def study_like(smooth_below: float, angular_above: float) -> dict[tuple[str, float], str]:
    out = {}
    for shape in ("sphere", "bullet"):
        for e in STUDY_EPS:
            mm = 25 * e
            out[(shape, e)] = (
                "smooth" if mm <= smooth_below else "angular" if mm >= angular_above else "coarse"
            )
    return out


def test_thresholds_per_participant(tmp_path):
    ratings = study_like(0.125, 2.5)
    ratings[("bullet", 0.002)] = "coarse"  # the finest bullet mesh not smooth for this one
    path = answers(tmp_path, {"P-A": study_like(0.05, 1.25), "P-B": ratings})
    th = {(t.participant, t.shape): t for t in participant_thresholds(read_rows(path))}
    assert th[("P-A", "sphere")].smooth_mm == pytest.approx(0.05)
    assert th[("P-A", "sphere")].shape_only_mm == pytest.approx(0.5)
    assert th[("P-B", "sphere")].smooth_mm == pytest.approx(0.125)
    assert th[("P-B", "sphere")].shape_only_mm == pytest.approx(1.25)
    assert th[("P-B", "bullet")].smooth_mm is None  # not smooth even at the smallest eps_R
    assert th[("P-A", "sphere")].consistency is None  # no repeats


def test_shares_and_fig10(tmp_path):
    path = answers(tmp_path, {"P-A": study_like(0.05, 1.25), "P-B": study_like(0.125, 2.5)})
    rows = read_rows(path)
    s = shares(rows)
    assert s[("shading-off", "sphere", 0.125)] == {"angular": 0, "coarse": 0.5, "smooth": 0.5}
    assert all(math.isclose(sum(v.values()), 1.0) for v in s.values())
    png = plot_fig10(rows, tmp_path / "fig10.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_analyse_command(tmp_path, capsys):
    rng = np.random.default_rng(4)
    people = {}
    for k in range(12):
        r = {}
        for shape in ("sphere", "bullet"):
            for e in STUDY_EPS:
                p = 1 / (1 + np.exp(-(TRUE_A + TRUE_B * np.log10(25 * e))))
                r[(shape, e)] = "smooth" if rng.random() < p else "coarse"
        people[f"P-{k}"] = r
    path = answers(tmp_path, people)
    out = tmp_path / "analysis"
    assert main(["survey", "analyse", str(path), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "psychometric fit" in printed and "P-0 sphere" in printed
    for name in ("fig10_survey.png", "psychometric.png", "thresholds.csv", "fits.csv"):
        assert (out / name).stat().st_size > 0
    bad = tmp_path / "bad.csv"
    bad.write_text("x,y\n1,2\n")
    assert main(["survey", "analyse", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "missing column" in err and len(err.strip().splitlines()) == 1


def test_repeats_ties_count_as_the_worse_rating_and_consistency(tmp_path):
    path = tmp_path / "results.csv"
    f = ResultsFile(path)
    d = SurveyDesign(shapes=("sphere",), eps=(0.05, 0.01, 0.002), repeats=2)
    # both presentations smooth at 0.05 and 0.25 mm; split smooth/coarse at 1.25 mm
    ratings = {(0.002, 0): "smooth", (0.002, 1): "smooth", (0.01, 0): "smooth"}
    ratings |= {(0.01, 1): "smooth", (0.05, 0): "smooth", (0.05, 1): "coarse"}
    for t in trial_sequence(d):
        f.append(make_row("P-R", d, t, ratings[(t.eps, t.repeat)], 1.0, 10, "sim"))
    (th,) = participant_thresholds(read_rows(path))
    assert th.smooth_mm == pytest.approx(0.25)  # the tie at 1.25 mm is not counted smooth
    assert th.shape_only_mm == pytest.approx(1.25)
    assert th.consistency == pytest.approx(2 / 3)  # two of three levels rated alike twice
