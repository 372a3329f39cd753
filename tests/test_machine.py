"""The loop knows its machine (``haptic.machine``): the verdict on a run's first ticks, from
recorded costs (synthetic here: the verdict is arithmetic, not a timing)."""

from __future__ import annotations

import numpy as np
import pytest

from firmware_iface.realtime import TickStats
from haptic.machine import CHECK_TICKS, WARMUP_TICKS, due, machine_check

TICKS = WARMUP_TICKS + CHECK_TICKS


def stats(rate_hz: float, tick_us: float, slack_us: float | None, late_every: int = 0,
          seed: int = 0) -> TickStats:
    """A run's timing: ticks of ``tick_us`` (+-10 %), slack work of ``slack_us`` after each
    (None: never), every ``late_every``-th tick a period late."""
    rng = np.random.default_rng(seed)
    s = TickStats(1.0 / rate_hz)
    for k in range(TICKS):
        late = (1.0 / rate_hz) if late_every and k % late_every == 0 else 0.0
        s.record(k / rate_hz, late, tick_us * 1e-6 * rng.uniform(0.9, 1.1))
        if slack_us is not None:
            s.record_idle(slack_us * 1e-6)
    return s


def test_a_machine_with_room_holds_its_rate_and_says_nothing() -> None:
    check = machine_check(stats(1000.0, 200.0, 100.0), 1000.0)
    assert check.holds and check.note is None and check.holds_hz == 1000.0
    assert check.busy_share == pytest.approx(0.3, rel=0.05)
    assert check.slack_share == 1.0 and check.late_share == 0.0


def test_a_slow_machine_is_told_the_rate_it_holds() -> None:
    check = machine_check(stats(1000.0, 700.0, 400.0), 1000.0)
    assert not check.holds and check.holds_hz == 800.0  # 1.1 ms of 1.25: 88 %
    assert "cannot hold 1000 Hz" in check.note and "rate_hz = 800" in check.note


def test_late_ticks_or_no_slack_also_fail_the_rate() -> None:
    assert not machine_check(stats(1000.0, 100.0, 50.0, late_every=20), 1000.0).holds
    starved = machine_check(stats(4000.0, 200.0, None), 4000.0)
    assert not starved.holds and starved.slack_share == 0.0
    assert starved.holds_hz <= 4000.0 and 200e-6 * starved.holds_hz <= 0.9


def test_a_lower_configured_rate_is_judged_against_its_own_period() -> None:
    # 1.1 ms of work a tick cannot hold 1 kHz but holds 500 Hz
    check = machine_check(stats(500.0, 700.0, 400.0), 500.0)
    assert check.holds and check.rate_hz == 500.0 and check.holds_hz == 500.0


def test_a_short_run_is_judged_on_its_later_half() -> None:
    s = TickStats(1e-3)
    for k in range(600):
        s.record(k * 1e-3, 0.0, (5e-3 if k < 300 else 2e-4))  # slow start-up ticks
        s.record_idle(1e-4)
    assert machine_check(s, 1000.0).tick_mean_us == pytest.approx(200.0)


def test_skipped_deadlines_are_late_and_bring_the_verdict_on_time() -> None:
    # A machine that ticks only every third deadline (each tick two periods late) is judged
    # after the deadlines the check waits for, not after as many ticks, and fails on lateness.
    s = TickStats(1e-3)
    k = 0
    while not due(s):
        s.record(k * 1e-3, 2e-3, 1e-4)
        s.missed += 2
        s.record_idle(1e-4)
        k += 3
    assert s.count == pytest.approx(TICKS / 3, abs=1)
    check = machine_check(s, 1000.0)
    assert check.late_share == pytest.approx(1.0) and not check.holds
    assert "often late" in check.note
