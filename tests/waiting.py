"""Waiting in tests for a condition, never for a fixed time.

``wait_until`` polls a condition until it holds, with a deadline; ``assert_stays`` is for the tests
whose point is that nothing happens during a period (a dropped message never arrives, a map stays
incomplete through its grace time), so the period is a named part of what they assert, not a
pause before it. Both name what they waited for in the AssertionError, with the last value seen.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import TypeVar

T = TypeVar("T")


def _describe(what: str | Callable[[], str]) -> str:
    return what() if callable(what) else what


def wait_until(predicate: Callable[[], T], timeout: float, interval: float = 0.02,
               what: str | Callable[[], str] = "the condition") -> T:
    """Call ``predicate`` every ``interval`` seconds until it returns a true value, and return that
    value. After ``timeout`` seconds: AssertionError naming ``what`` (a string, or a callable that
    describes the state at the time of failure) and the predicate's last value."""
    end = time.monotonic() + timeout
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() >= end:
            raise AssertionError(f"{_describe(what)}: not so after {timeout} s (last value: {value!r})")
        time.sleep(interval)


def assert_stays(predicate: Callable[[], object], for_seconds: float, interval: float = 0.02,
                 what: str | Callable[[], str] = "the condition") -> None:
    """Assert that ``predicate`` holds at every check, every ``interval`` seconds, for
    ``for_seconds`` seconds (it is checked at the start and at the end too): for tests that prove
    nothing happens during a period. AssertionError naming ``what`` and the value, at the first
    check it fails."""
    start = time.monotonic()
    end = start + for_seconds
    while True:
        value = predicate()
        if not value:
            raise AssertionError(f"{_describe(what)}: stopped being so after "
                                 f"{time.monotonic() - start:.2f} of {for_seconds} s (value: {value!r})")
        now = time.monotonic()
        if now >= end:
            return
        time.sleep(min(interval, end - now))
