"""The suite's property tests do not depend on luck or on a local example database."""

from __future__ import annotations

import os

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st


@pytest.mark.skipif(
    os.environ.get("HYPOTHESIS_PROFILE", "ci") != "ci", reason="another profile was asked for"
)
def test_the_default_profile_is_derandomized_and_keeps_no_database():
    active = settings.default
    assert active.derandomize is True
    assert active.database is None
    assert active.deadline is None


def _draws() -> list[int]:
    seen: list[int] = []

    @given(st.integers(0, 2**62))
    def record(x):
        seen.append(x)

    record()
    return seen


@pytest.mark.skipif(
    os.environ.get("HYPOTHESIS_PROFILE", "ci") != "ci", reason="another profile was asked for"
)
def test_the_same_test_draws_the_same_examples_every_time():
    first, second = _draws(), _draws()
    assert len(first) >= settings.default.max_examples // 2
    assert first == second
