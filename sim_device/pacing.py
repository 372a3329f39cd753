"""Real-time pacing of a simulated world (the autopilot and ROS 2 doubles): fixed steps of
simulated time, paced by the wall clock.

Each step advances simulated time by exactly ``dt_s``; a late loop runs its steps back to back
to catch up, and one more than ``max_lag_s`` behind starts its schedule again (counted), so a
starved process slows its world instead of letting it jump.
"""

from __future__ import annotations

import contextlib
import dataclasses
import itertools
import math
import signal
import threading
from collections.abc import Callable, Iterable, Iterator
from typing import Any

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


@dataclasses.dataclass
class PaceCounters:
    """Steps run, steps started more than a step late, and schedule restarts."""

    steps: int = 0
    overruns: int = 0
    reanchors: int = 0

    def summary(self, rate_hz: float, sim_time_s: float) -> dict:
        """The run summary's ``loop`` entry."""
        return {"rate_hz": rate_hz, "steps": self.steps, "sim_time_s": sim_time_s,
                "overruns": self.overruns, "reanchors": self.reanchors}


def run_paced(step: Callable[[float], None], dt_s: float, duration_s: float | None,
              stop: threading.Event, clock: Callable[[], float], max_lag_s: float,
              counters: PaceCounters) -> None:
    """Call ``step(t_s)`` at ``t_s = k * dt_s`` until ``duration_s`` of simulated time (None or
    inf: until ``stop``), each at its wall-clock deadline or as soon after as it can."""
    ticks: Iterable[int]
    if duration_s is None or not math.isfinite(duration_s):
        ticks = itertools.count()
    else:
        ticks = range(max(0, round(duration_s / dt_s)))
    t0 = clock()
    for k in ticks:
        deadline = t0 + k * dt_s
        now = clock()
        if deadline > now:
            if stop.wait(deadline - now):
                break
            now = clock()
        elif stop.is_set():
            break
        lag = now - deadline
        if lag > dt_s:
            counters.overruns += 1
        if lag > max_lag_s:
            t0 = now - k * dt_s  # too far behind to catch up: start the schedule again
            counters.reanchors += 1
        step(k * dt_s)
        counters.steps += 1


def run_ready(ready: threading.Event, on_ready: Callable[[], None] | None,
              loop: Callable[[], None]) -> None:
    """Set ``ready``, call ``on_ready`` and run ``loop``; ``ready`` is cleared however it
    ends (what a double's ``run`` does once its connection or session is open)."""
    try:
        ready.set()
        if on_ready is not None:
            on_ready()
        loop()
    finally:
        ready.clear()


@contextlib.contextmanager
def stopped_by_signals(stop: Callable[[], object],
                       signals: tuple[int, ...] = STOP_SIGNALS) -> Iterator[None]:
    """Within the block each of ``signals`` calls ``stop`` (main thread only: Python takes
    handlers nowhere else); the handlers they replaced come back after."""
    previous: dict[int, Any] = {}
    if threading.current_thread() is threading.main_thread():
        for sig in signals:
            previous[sig] = signal.signal(sig, lambda _signum, _frame: stop())
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
