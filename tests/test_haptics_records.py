"""The typed records of the haptic process boundary (operator_client.records)."""

from __future__ import annotations

import csv

import numpy as np
import pytest

from operator_client.metrics import TickLog, save_run, summarize
from operator_client.records import (
    MESSAGE_DTYPE,
    STATE_DTYPE,
    STATE_FIELDS,
    STATE_WIDTH,
    TEXT_BYTES,
    Command,
    Done,
    Event,
    done_message,
    material_message,
    message,
    message_text,
    read_done,
    read_material,
    state_matrix,
    state_records,
)
from operator_client.world import Material


def test_state_record_is_a_row_of_named_floats():
    assert STATE_WIDTH == 19 and STATE_DTYPE.itemsize == 8 * STATE_WIDTH
    rows = np.arange(3 * STATE_WIDTH, dtype=np.float64).reshape(3, STATE_WIDTH)
    recs = state_records(rows)
    assert recs.shape == (3,)
    for i, name in enumerate(STATE_FIELDS):
        np.testing.assert_array_equal(recs[name], rows[:, i])
    np.testing.assert_array_equal(state_matrix(recs), rows)
    assert state_records(recs) is recs or np.shares_memory(state_records(recs), recs)
    with pytest.raises(ValueError, match="multiple of 19"):
        state_records(np.zeros(18))


def test_summaries_read_the_fields_by_name(tmp_path):
    recs = np.zeros(4, STATE_DTYPE)
    recs["lateness_us"] = [1.0, 2.0, 150.0, 3.0]
    recs["fx"], recs["fy"], recs["fz"] = 3.0, 4.0, [0.0, 12.0, 0.0, 0.0]
    recs["contacts"] = [0, 1, 1, 0]
    recs["missed"] = [0, 0, 2, 2]
    recs["flags"] = [0, 16, 16, 0]
    log = TickLog(capacity=2)  # grows
    log.extend(recs[:1])
    log.extend(state_matrix(recs[1:]))  # plain float rows are records too
    s = summarize(log.rows, 1000.0)
    assert s["ticks"] == 4 and s["late_over_100us"] == 1 and s["missed_deadlines"] == 2
    assert s["force_max_n"] == pytest.approx(13.0)  # |(3, 4, 12)|
    assert s["contact_fraction"] == 0.5 and s["ticks_estop"] == 2
    paths = save_run(tmp_path, log.rows, s, {"title": "t"})
    with paths["csv"].open() as fh:
        table = list(csv.reader(fh))
    assert tuple(table[0]) == STATE_FIELDS
    assert [float(v) for v in table[3]] == state_matrix(recs)[2].tolist()


def test_message_layout_and_text():
    assert MESSAGE_DTYPE.fields["kind"][1] == 0 and MESSAGE_DTYPE.fields["object"][1] == 4
    # the payloads overlay one another (a union) and end before the text
    payloads = ("pose", "material", "done")
    assert {MESSAGE_DTYPE.fields[p][1] for p in payloads} == {8}
    end = max(8 + MESSAGE_DTYPE.fields[p][0].itemsize for p in payloads)
    assert MESSAGE_DTYPE.fields["text"][1] == end == 8 + 7 * 8
    rec = message(Event.ERROR, 3, "é" * 60)  # 120 bytes of UTF-8: cut on a character
    assert int(rec["kind"]) == Event.ERROR and int(rec["object"]) == 3
    assert message_text(rec) == "é" * (TEXT_BYTES // 2)
    assert message_text(message(Command.STOP)) == "" and int(message(Command.STOP)["object"]) == -1


def test_done_and_material_payloads_round_trip():
    done = Done(ticks=123_456_789_012, missed=7, ring_dropped=2)
    assert read_done(done_message(done)) == done
    assert int(done_message(done)["kind"]) == Event.DONE
    m = Material(900.0, 1.5, 0.5, 0.25, False)
    rec = material_message(4, m)
    assert read_material(rec) == m and int(rec["object"]) == 4
    rec["material"]["dynamic_friction"] = 0.9  # above static: not a material
    with pytest.raises(ValueError, match="dynamic_friction"):
        read_material(rec)
    rec["material"]["stiffness"] = np.nan
    with pytest.raises(ValueError, match="stiffness"):
        read_material(rec)
