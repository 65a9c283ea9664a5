"""The perceptual deadband codec against hand-computed sequences and its error bound."""

from __future__ import annotations

import math

import numpy as np
import pytest

from protocol.deadband import (
    DeadbandEncoder,
    HoldReconstructor,
    check_deadband,
    deadband_mask,
)
from protocol.errors import UsageError


def test_scalar_sequence_by_hand():
    # k = 0.1, floor 0.5:
    # 10 first -> sent; 10.9: 0.9 <= max(1.0, 0.5) no; 11.01: 1.01 > 1.0 sent;
    # 11.0: 0.01 no; 12.2: 1.19 > 1.101 sent; 0.3: 11.9 > 1.22 sent;
    # 0.5: 0.2 <= max(0.03, 0.5) no (the floor); 0.79: 0.49 no; 0.81: 0.51 > 0.5 sent
    seq = [10, 10.9, 11.01, 11.0, 12.2, 0.3, 0.5, 0.79, 0.81]
    mask = deadband_mask(np.array(seq, float)[:, None], 0.1, 0.5)
    assert mask.tolist() == [True, False, True, False, True, True, False, False, True]


def test_a_change_equal_to_the_threshold_is_not_sent():
    enc = DeadbandEncoder(0.125, 0.0)  # exact binary fractions: threshold 8 * 0.125 = 1
    assert enc.offer([8.0])
    assert enc.threshold() == 1.0
    assert not enc.offer([9.0])
    assert not enc.offer([7.0])
    assert enc.offer([9.0 + 1e-9])


def test_vector_norm_and_counters():
    enc = DeadbandEncoder(0.1, 0.0)
    assert enc.offer([3.0, 4.0, 0.0])  # |x| = 5 -> threshold 0.5
    assert not enc.offer([3.0, 4.4, 0.0])  # change 0.4
    assert not enc.offer([3.0, 4.0, 0.45])  # change 0.45
    assert enc.offer([3.0, 4.6, 0.0])  # change 0.6
    assert (enc.offered, enc.sent) == (4, 2)
    assert enc.reduction == pytest.approx(0.5)


def test_off_sends_every_change_and_nothing_else():
    mask = deadband_mask(np.array([[1.0], [1.0], [1.0 + 1e-12], [1.0 + 1e-12], [0.0]]), 0.0, 0.0)
    assert mask.tolist() == [True, False, True, False, True]


def test_reconstruction_error_is_bounded_by_the_threshold():
    rng = np.random.default_rng(5)
    walk = np.cumsum(rng.normal(0, 2e-4, size=(5000, 3)), axis=0) + [0.0, 0.0, -0.012]
    enc = DeadbandEncoder(0.1, 5e-4)
    rx = HoldReconstructor()
    assert rx.value is None
    worst = 0.0
    for x in walk:
        if enc.offer(x):
            rx.receive(x)
        held = rx.value
        bound = max(0.1 * np.linalg.norm(held), 5e-4)
        worst = max(worst, np.linalg.norm(x - held) / bound)
    assert worst <= 1.0 + 1e-12
    assert worst > 0.9  # the bound is reached, not just respected loosely
    assert rx.received == enc.sent < len(walk) // 5


@pytest.mark.parametrize(
    ("fraction", "floor"), [(-0.1, 0.0), (1.5, 0.0), (math.nan, 0.0), (0.1, -1)]
)
def test_bad_settings_are_one_line_user_errors(fraction, floor):
    with pytest.raises(UsageError, match="deadband"):
        check_deadband(fraction, floor)
    with pytest.raises(UsageError):
        DeadbandEncoder(fraction, floor)
