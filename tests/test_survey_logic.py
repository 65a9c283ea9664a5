"""The survey without a browser or a device: trial sequences, the results file, the states."""

from __future__ import annotations

import csv
import itertools

import numpy as np
import pytest

from operator_client.survey.design import (
    CONDITIONS,
    STUDY_EPS,
    SurveyDesign,
    check_participant,
    new_participant_id,
    trial_sequence,
)
from operator_client.survey.results import COLUMNS, ResultsFile, design_digest, read_rows
from operator_client.survey.state import (
    CONSENT,
    DECLINED,
    DONE,
    STOPPED,
    TRIAL,
    Command,
    SurveyState,
    SurveyStateError,
)
from protocol.errors import UsageError

SHAPES = ("hourglass", "sphere", "torus", "bullet")


class Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def csv_rows(path) -> list[dict[str, str]]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


# -- design ----------------------------------------------------------------------------


def test_study_order_is_each_shape_at_decreasing_eps():
    seq = trial_sequence(SurveyDesign())
    assert len(seq) == 32
    assert [t.index for t in seq] == list(range(32))
    for k, shape in enumerate(SHAPES):  # the study's order: hourglass, sphere, torus, bullet
        block = seq[8 * k : 8 * k + 8]
        assert {t.shape for t in block} == {shape}
        assert [t.eps for t in block] == sorted(STUDY_EPS, reverse=True)


@pytest.mark.parametrize("seed", [0, 1, 7])
def test_blocks_order_shuffles_blocks_and_keeps_eps_decreasing(seed):
    d = SurveyDesign(conditions=CONDITIONS, order="blocks", seed=seed, repeats=2)
    seq = trial_sequence(d)
    assert len(seq) == d.n_trials == 4 * 8 * 2 * 2
    assert seq == trial_sequence(d)  # seeded: the same sequence again
    blocks = [
        list(g) for _, g in itertools.groupby(seq, key=lambda t: (t.shape, t.condition, t.repeat))
    ]
    assert len(blocks) == 16
    for b in blocks:
        assert [t.eps for t in b] == sorted(STUDY_EPS, reverse=True)
    # every (shape, eps, condition, repeat) exactly once
    keys = [t.key for t in seq]
    assert len(set(keys)) == len(keys)
    orders = {
        tuple(
            t.key
            for t in trial_sequence(SurveyDesign(conditions=CONDITIONS, order="blocks", seed=s))
        )
        for s in range(6)
    }
    assert len(orders) > 1  # the seed changes the order


def test_random_order_is_a_seeded_permutation():
    d = SurveyDesign(order="random", seed=3, repeats=2)
    seq = trial_sequence(d)
    study = trial_sequence(SurveyDesign(repeats=2))
    assert sorted(t.key for t in seq) == sorted(t.key for t in study)
    assert [t.key for t in seq] != [t.key for t in study]
    # repeat 1 comes after all of repeat 0: the second pass measures consistency
    assert max(i for i, t in enumerate(seq) if t.repeat == 0) < min(
        i for i, t in enumerate(seq) if t.repeat == 1
    )
    assert seq == trial_sequence(SurveyDesign(order="random", seed=3, repeats=2))


@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"shapes": ("cube",)}, "shapes"),
        ({"eps": (0.5, 0.0)}, "eps"),
        ({"eps": (float("nan"),)}, "eps"),
        ({"eps": (0.1, 0.1)}, "eps"),
        ({"conditions": ("shading-sideways",)}, "conditions"),
        ({"order": "alphabetical"}, "order"),
        ({"repeats": 0}, "repeats"),
        ({"method": "magic"}, "method"),
        ({"mm_per_unit": -1.0}, "mm_per_unit"),
    ],
)
def test_bad_design_names_the_field(kwargs, field):
    with pytest.raises(UsageError, match=field):
        SurveyDesign(**kwargs)


def test_eps_r_follows_the_mapping():
    assert SurveyDesign().eps_r_mm(0.002) == pytest.approx(0.05)  # Table 1
    assert SurveyDesign().eps_r_mm(0.5) == pytest.approx(12.5)
    assert SurveyDesign(mm_per_unit=10.0).eps_r_mm(0.5) == pytest.approx(5.0)


def test_participant_ids_are_anonymous_codes():
    rng = np.random.default_rng(0)
    ids = {new_participant_id(rng) for _ in range(200)}
    assert len(ids) == 200
    for pid in ids:
        assert check_participant(pid) == pid
    for bad in ("", "Jane Doe", "a" * 25, "x,y", "name@example.org"):
        with pytest.raises(UsageError, match="participant"):
            check_participant(bad)


# -- results file and states ---------------------------------------------------------------


def small_design(**kw) -> SurveyDesign:
    return SurveyDesign(shapes=("sphere", "bullet"), eps=(0.5, 0.05, 0.005), **kw)


def test_each_answer_is_on_disk_when_rate_returns(tmp_path):
    path = tmp_path / "results.csv"
    clock = Clock()
    state = SurveyState(small_design(), "P-1", ResultsFile(path), "sim", clock)
    assert state.phase == CONSENT and state.current is None
    state.consent(True)
    assert state.phase == TRIAL
    ratings = ["angular", "coarse", "smooth", "angular", "smooth", "smooth"]
    for i, rating in enumerate(ratings):
        t = state.current
        clock.t += 2.5 + i
        state.rate(rating, triangles=100 + i)
        rows = csv_rows(path)  # read independently of the module's reader
        assert len(rows) == i + 1
        last = rows[-1]
        assert last["rating"] == rating and last["shape"] == t.shape
        assert float(last["eps"]) == t.eps
        assert float(last["eps_r_mm"]) == pytest.approx(25 * t.eps)
        assert float(last["response_s"]) == pytest.approx(2.5 + i)
        assert last["participant"] == "P-1" and last["triangles"] == str(100 + i)
    assert state.phase == DONE and state.current is None
    assert tuple(csv_rows(path)[0]) == COLUMNS


def test_no_personal_data_in_the_columns():
    # only the anonymous id, the presented stimulus, the answer and its duration
    assert not {
        c
        for c in COLUMNS
        if any(w in c for w in ("name", "time", "date", "host", "user", "age", "sex"))
    }
    assert "response_s" in COLUMNS


def test_stop_keeps_earlier_answers_and_resume_skips_them(tmp_path):
    path = tmp_path / "results.csv"
    d = small_design(order="random", seed=5)
    state = SurveyState(d, "P-2", ResultsFile(path), "sim", Clock())
    state.consent(True)
    first = [state.current, None]
    state.rate("coarse", 10)
    first[1] = state.current
    state.rate("smooth", 11)
    state.stop()
    assert state.phase == STOPPED and state.current is None
    with pytest.raises(SurveyStateError):
        state.rate("smooth", 1)
    assert len(csv_rows(path)) == 2
    again = SurveyState(d, "P-2", ResultsFile(path), "sim", Clock())
    assert again.resumed == 2 and again.answered_total == 2
    again.consent(True)
    assert again.current == trial_sequence(d)[2]  # continues where it stopped
    while again.current is not None:
        again.rate("smooth", 1)
    rows = read_rows(path)
    assert len(rows) == d.n_trials
    assert sorted(r.key for r in rows) == sorted(t.key for t in trial_sequence(d))
    assert [(r.shape, r.eps) for r in rows[:2]] == [
        (first[0].shape, first[0].eps),
        (first[1].shape, first[1].eps),
    ]


def test_resume_refuses_another_design(tmp_path):
    path = tmp_path / "results.csv"
    state = SurveyState(small_design(), "P-3", ResultsFile(path), "sim", Clock())
    state.consent(True)
    state.rate("coarse", 1)
    with pytest.raises(UsageError, match="another survey design"):
        SurveyState(small_design(order="random"), "P-3", ResultsFile(path), "sim", Clock())
    # another participant may use another design in the same file
    SurveyState(small_design(order="random"), "P-4", ResultsFile(path), "sim", Clock())
    assert design_digest(small_design()) != design_digest(small_design(order="random"))


def test_decline_writes_nothing(tmp_path):
    path = tmp_path / "results.csv"
    state = SurveyState(small_design(), "P-5", ResultsFile(path), "sim", Clock())
    state.consent(False)
    assert state.phase == DECLINED and state.finished
    assert not path.exists()


def test_a_double_click_answers_one_trial(tmp_path):
    path = tmp_path / "results.csv"
    state = SurveyState(small_design(), "P-6", ResultsFile(path), "sim", Clock())
    state.apply(Command("consent", True), lambda t: 1)
    shown = state.current.index
    assert state.apply(Command("rate", "smooth", shown), lambda t: 1) is not None
    # the same click delivered twice: it names the trial that was shown, now answered
    assert state.apply(Command("rate", "smooth", shown), lambda t: 1) is None
    assert len(csv_rows(path)) == 1
    assert state.current.index == shown + 1
    state.apply(Command("consent", True), lambda t: 1)  # a late consent click: ignored
    assert state.phase == TRIAL
    with pytest.raises(ValueError, match="rating"):
        state.apply(Command("rate", "velvety", state.current.index), lambda t: 1)
    assert len(csv_rows(path)) == 1
    state.apply(Command("stop"), lambda t: 1)
    assert state.phase == STOPPED


def test_a_torn_last_line_is_skipped_and_the_file_stays_usable(tmp_path):
    path = tmp_path / "results.csv"
    state = SurveyState(small_design(), "P-7", ResultsFile(path), "sim", Clock())
    state.consent(True)
    state.rate("coarse", 1)
    with open(path, "a") as fh:
        fh.write("P-7,abc,1,sph")  # power lost mid-write
    assert len(read_rows(path)) == 1
    results = ResultsFile(path)
    assert results.dropped_bytes == len("P-7,abc,1,sph")
    again = SurveyState(small_design(), "P-7", results, "sim", Clock())
    again.consent(True)
    again.rate("smooth", 2)
    rows = read_rows(path)
    assert [r.rating for r in rows] == ["coarse", "smooth"]


def test_bad_results_files_name_the_problem(tmp_path):
    other = tmp_path / "other.csv"
    other.write_text("a,b\n1,2\n")
    with pytest.raises(UsageError, match="missing column"):
        ResultsFile(other)
    assert other.read_text() == "a,b\n1,2\n"  # nothing was added to it
    path = tmp_path / "results.csv"
    state = SurveyState(small_design(), "P-8", ResultsFile(path), "sim", Clock())
    state.consent(True)
    state.rate("coarse", 1)
    text = path.read_text().replace("coarse", "velvety")
    path.write_text(text)
    with pytest.raises(UsageError, match=r"results.csv:2.*rating"):
        read_rows(path)
    with pytest.raises(UsageError, match="not found"):
        read_rows(tmp_path / "missing.csv")
