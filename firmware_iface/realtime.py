"""Fixed-rate scheduling and its timing statistics, shared by the master's haptic loop and
the simulated devices (SPEC §8 ``loop``).

Each tick sleeps until shortly before its deadline, then spins to it, on a fixed grid of
deadlines (no drift). The garbage collector is kept out of the ticks (disabled during the run,
young generations collected only in slack time); real-time priority and CPU affinity are asked
for when configured and silently skipped where the OS refuses. A late master skips the missed
deadlines (no burst); a simulated device catches up on up to ``max_catchup`` of them, as a real
device's buffered frames would arrive.
"""

from __future__ import annotations

import contextlib
import dataclasses
import gc
import math
import os
import time
from collections.abc import Callable, Iterator

import numpy as np

GC_SLACK_S = 0.0005
GC_EVERY_TICKS = 500
IDLE_EVERY_S = 0.005
"""The longest the slack work (the link's slice) waits for slack before it runs regardless."""
AUTO_PRIORITY = 50
"""The SCHED_FIFO priority a loop configured for ``-1`` (auto) takes when the OS permits."""
FIFO_SPIN_US = 100.0
NORMAL_SPIN_US = 300.0


@dataclasses.dataclass(frozen=True)
class TimingReport:
    """Timing of a run: achieved rate, period error (start lateness) percentiles in us,
    overruns (ticks started more than one period late), tick cost percentiles in us, deadlines
    skipped, and runs of the slack work forced into a slack too short for it."""

    ticks: int
    rate_hz: float
    period_error_us: dict
    overruns: int
    tick_us: dict
    missed_ticks: int
    idle_forced: int

    def as_dict(self) -> dict:
        """JSON-ready form."""
        return dataclasses.asdict(self)


class TickStats:
    """Per-tick lateness and cost in preallocated rings; percentiles on demand."""

    def __init__(self, period_s: float, capacity: int = 600_000) -> None:
        self.period_s = period_s
        self.lateness = np.zeros(capacity)
        self.cost = np.zeros(capacity)
        self.count = 0
        self.overruns = 0
        self.missed = 0
        self.first_s: float | None = None
        self.last_s: float | None = None
        self._recent = np.zeros(64)
        self.idle_cost = np.zeros(min(capacity, 65536))
        """Durations of the slack work after ticks, s (a ring; ``idle_count`` of them)."""
        self.idle_count = 0
        self.idle_forced = 0
        """Runs of the slack work in a slack too short for it (see :func:`run_fixed_rate`)."""

    def record(self, start_s: float, lateness_s: float, cost_s: float) -> None:
        """Log one tick."""
        i = self.count % self.lateness.size
        self.lateness[i] = lateness_s
        self.cost[i] = cost_s
        self._recent[self.count % self._recent.size] = start_s
        self.count += 1
        if lateness_s > self.period_s:
            self.overruns += 1
        if self.first_s is None:
            self.first_s = start_s
        self.last_s = start_s

    def record_idle(self, cost_s: float, forced: bool = False) -> None:
        """Log one run of the slack work (``forced``: in a slack too short for it)."""
        self.idle_cost[self.idle_count % self.idle_cost.size] = cost_s
        self.idle_count += 1
        self.idle_forced += forced

    def recent_rate_hz(self) -> float:
        """Rate over the last 64 ticks (the full rate until that many have run)."""
        n = min(self.count, self._recent.size)
        if n < 2:
            return 0.0
        newest = self._recent[(self.count - 1) % self._recent.size]
        oldest = self._recent[(self.count - n) % self._recent.size]
        return (n - 1) / (newest - oldest) if newest > oldest else math.inf

    def recent_lateness_us(self, n: int = 1000) -> tuple[float, float]:
        """Period error (start lateness) p99 and max over the last ``n`` ticks, us (cheap
        enough for a 10 Hz console: ``n`` values, not the whole ring)."""
        size = self.lateness.size
        k = min(self.count, n, size)
        if k == 0:
            return 0.0, 0.0
        end = self.count % size
        start = end - k
        recent = (self.lateness[start:end] if start >= 0
                  else np.concatenate((self.lateness[start:], self.lateness[:end])))
        rank = min(k - 1, math.ceil(0.99 * k) - 1)  # the nearest-rank p99
        return float(np.partition(recent, rank)[rank]) * 1e6, float(recent.max()) * 1e6

    def report(self) -> TimingReport:
        """Percentiles over the ticks kept in the ring."""
        n = min(self.count, self.lateness.size)
        lat = self.lateness[:n] * 1e6
        cost = self.cost[:n] * 1e6

        def pct(a: np.ndarray, qs: tuple[float, ...]) -> dict:
            if a.size == 0:
                return {f"p{_name(q)}": 0.0 for q in qs} | {"max": 0.0}
            vals = np.percentile(a, qs)
            return {f"p{_name(q)}": float(v) for q, v in zip(qs, vals, strict=True)} | {
                "max": float(a.max())
            }

        span = (self.last_s - self.first_s) if self.count > 1 else 0.0
        rate = (self.count - 1) / span if span > 0 else 0.0
        return TimingReport(
            self.count,
            rate,
            pct(lat, (50, 99, 99.9)),
            self.overruns,
            pct(cost, (50, 99)),
            self.missed,
            self.idle_forced,
        )


def _name(q: float) -> str:
    return str(q).replace(".", "") if q != int(q) else str(int(q))


def effective_priority(priority: int) -> int:
    """The SCHED_FIFO priority a loop configured for ``priority`` gets here: ``-1`` (auto) is
    ``AUTO_PRIORITY`` where the OS permits it (root or CAP_SYS_NICE) and 0 (normal scheduling)
    elsewhere; 0 and 1-99 are themselves (a refused 1-99 still runs, unprioritised)."""
    if priority < 0:
        return AUTO_PRIORITY if realtime_permitted(AUTO_PRIORITY) else 0
    return priority


def spin_s(spin_us: float, fifo: bool) -> float:
    """The busy-wait before each deadline, s: ``spin_us`` when set (>= 0); auto (-1) is
    ``FIFO_SPIN_US`` under SCHED_FIFO, whose sleeps end on time (measured here: lateness p99
    1 us at 10 % CPU, where 300 us of spin costs 30 %), else ``NORMAL_SPIN_US``."""
    if spin_us >= 0.0:
        return spin_us * 1e-6
    return (FIFO_SPIN_US if fifo else NORMAL_SPIN_US) * 1e-6


@contextlib.contextmanager
def realtime(priority: int, cpu: int) -> Iterator[bool]:
    """Ask for SCHED_FIFO ``priority`` (0: don't; -1: where permitted, see
    :func:`effective_priority`) and pin to ``cpu`` (-1: don't); restores both on exit, and
    silently skips what the OS refuses. Yields whether SCHED_FIFO was taken."""
    old_policy = old_param = old_affinity = None
    priority = effective_priority(priority)
    fifo = False
    try:
        if priority > 0 and hasattr(os, "sched_setscheduler"):
            with contextlib.suppress(OSError):
                old_policy, old_param = os.sched_getscheduler(0), os.sched_getparam(0)
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
                fifo = True
        if cpu >= 0 and hasattr(os, "sched_setaffinity"):
            with contextlib.suppress(OSError):
                old_affinity = os.sched_getaffinity(0)
                os.sched_setaffinity(0, {cpu})
        yield fifo
    finally:
        if old_policy is not None and old_param is not None:
            with contextlib.suppress(OSError):
                os.sched_setscheduler(0, old_policy, old_param)
        if old_affinity is not None:
            with contextlib.suppress(OSError):
                os.sched_setaffinity(0, old_affinity)


def realtime_permitted(priority: int) -> bool:
    """True when this process may take SCHED_FIFO ``priority`` (root or CAP_SYS_NICE); the
    calling thread's policy is left as it was."""
    if priority <= 0 or not hasattr(os, "sched_setscheduler"):
        return False
    try:
        policy, param = os.sched_getscheduler(0), os.sched_getparam(0)
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except OSError:
        return False
    os.sched_setscheduler(0, policy, param)
    return True


@contextlib.contextmanager
def gc_out_of_ticks() -> Iterator[None]:
    """Disable automatic collection (and freeze what exists) for the duration of a run."""
    was = gc.isenabled()
    gc.collect()
    gc.freeze()
    gc.disable()
    try:
        yield
    finally:
        gc.unfreeze()
        if was:
            gc.enable()


def run_fixed_rate(
    tick: Callable[[float, float], None],
    rate_hz: float,
    should_stop: Callable[[], bool],
    spin_s: float = 0.0003,
    duration_s: float | None = None,
    stats: TickStats | None = None,
    max_catchup: int = 0,
    clock: Callable[[], float] = time.perf_counter,
    idle: Callable[[], None] | None = None,
    idle_slack_s: float = 0.0005,
    idle_every_s: float = IDLE_EVERY_S,
    sleep: Callable[[float], None] = time.sleep,
) -> TickStats:
    """Call ``tick(now_s, dt_s)`` at ``rate_hz`` until ``should_stop()`` or ``duration_s``.

    ``dt_s`` is one period, except after more than ``max_catchup`` missed deadlines, when the
    skipped ones are stepped over in one longer tick (a master passes 0: it never catches up,
    and its tick ignores ``dt_s``). ``idle`` (bounded background work) runs after a tick when
    at least ``idle_slack_s`` remain before the next deadline, and in any case once
    ``idle_every_s`` have passed without it (counted in ``stats.idle_forced``): a tick too slow
    to leave that slack must not starve the link, whose scans would go stale and zero the set
    point for good; it costs at most one late tick in each ``idle_every_s``.
    """
    period = 1.0 / rate_hz
    stats = stats or TickStats(period)
    start = clock()
    k = 1
    end = None if duration_s is None else start + duration_s
    slack = None if idle is None else _SlackWork(idle, idle_slack_s, idle_every_s, start)
    while not should_stop():
        deadline = start + k * period
        _wait_until(deadline, clock, sleep, spin_s)
        t0 = clock()
        if end is not None and t0 > end:
            break
        dt = period
        behind = math.floor((t0 - deadline) / period)
        if behind > max_catchup:
            skipped = behind - max_catchup
            stats.missed += skipped
            k += skipped
            if max_catchup > 0:
                dt = (skipped + 1) * period
        tick(t0, dt)
        stats.record(t0, t0 - deadline, clock() - t0)
        k += 1
        if stats.count % GC_EVERY_TICKS == 0 and start + k * period - clock() > GC_SLACK_S:
            gc.collect(0)
        if slack is not None:
            slack.run(start + k * period, clock, stats)
    return stats


def _wait_until(deadline_s: float, clock: Callable[[], float], sleep: Callable[[float], None],
                spin_s: float) -> None:
    """Sleep until ``spin_s`` before the deadline, then spin to it."""
    remaining = deadline_s - clock() - spin_s
    if remaining > 0:
        sleep(remaining)
    while clock() < deadline_s:
        pass


@dataclasses.dataclass
class _SlackWork:
    """The bounded work after ticks: it runs when ``slack_s`` remain before the next deadline,
    or regardless once ``every_s`` have passed without it (see :func:`run_fixed_rate`)."""

    work: Callable[[], None]
    slack_s: float
    every_s: float
    last_s: float

    def run(self, next_deadline_s: float, clock: Callable[[], float], stats: TickStats) -> None:
        now = clock()
        short = next_deadline_s - now <= self.slack_s
        if short and now < self.last_s + self.every_s:
            return
        self.work()
        self.last_s = now
        stats.record_idle(clock() - now, forced=short)
