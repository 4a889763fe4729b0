"""The tests' waiting helpers: ``wait_until`` returns the condition's first true value and names
what it waited for on timeout; ``assert_stays`` checks a condition through a whole period and
names it at the first check it fails."""

from __future__ import annotations

import itertools

import pytest

from tests.waiting import assert_stays, wait_until


def test_wait_until_returns_the_first_true_value():
    calls = itertools.count()
    assert wait_until(lambda: [n for n in [next(calls)] if n == 3], 5, interval=0) == [3]
    assert next(calls) == 4                                 # not called again once it held


def test_wait_until_names_what_it_waited_for_and_the_last_value():
    with pytest.raises(AssertionError, match=r"the job ended: not so after 0.05 s \(last value: ''\)"):
        wait_until(lambda: "", 0.05, what="the job ended")
    state = {"n": 0}

    def never() -> int:
        state["n"] += 1
        return 0

    with pytest.raises(AssertionError, match=r"polled \d+ times: not so"):
        wait_until(never, 0.05, what=lambda: f"polled {state['n']} times")


def test_assert_stays_checks_through_the_period_and_at_its_end():
    calls = itertools.count(1)
    assert_stays(lambda: next(calls), 0.1, interval=0.01)
    assert next(calls) >= 3                                 # at the start, in between and at the end


def test_assert_stays_fails_at_the_first_check_that_does_not_hold():
    values = iter([True, True, None, True])
    with pytest.raises(AssertionError, match=r"no message arrived: stopped being so after .* of 5 s \(value: None\)"):
        assert_stays(lambda: next(values), 5, interval=0, what="no message arrived")
    assert next(values) is True                             # it stopped at the failing check
