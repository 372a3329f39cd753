"""Timing helpers shared by the benchmarks: gc-quiet timed blocks, percentiles, run sizes."""

from __future__ import annotations

import contextlib
import contextvars
import gc
import math
import os
import re
import time
from collections.abc import Callable, Iterator, Sequence
from typing import Any

import numpy as np

TINY, QUICK, FULL = "tiny", "quick", "full"
_TINY_MODE: contextvars.ContextVar[bool] = contextvars.ContextVar("bench_tiny", default=False)


def available_cpus() -> int:
    """Cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:
        return os.cpu_count() or 1


def size(quick: bool) -> str:
    """The run size a benchmark should use: ``"tiny"`` (tests), ``"quick"`` or ``"full"``."""
    if _TINY_MODE.get():
        return TINY
    return QUICK if quick else FULL


@contextlib.contextmanager
def tiny_mode(enabled: bool = True) -> Iterator[None]:
    """Within this block :func:`size` answers ``"tiny"``: the smallest runs that still check
    structure and correctness (for tests)."""
    token = _TINY_MODE.set(enabled)
    try:
        yield
    finally:
        _TINY_MODE.reset(token)


@contextlib.contextmanager
def quiet_gc() -> Iterator[None]:
    """A timed block: garbage collected before, the collector disabled inside, restored after."""
    was_enabled = gc.isenabled()
    gc.collect()
    gc.disable()
    try:
        yield
    finally:
        if was_enabled:
            gc.enable()


def time_calls_ns(fn: Callable[[], Any], repeats: int, warmup: int = 2) -> np.ndarray:
    """Durations (ns) of ``repeats`` calls of ``fn`` after ``warmup`` untimed ones, gc quiet."""
    for _ in range(warmup):
        fn()
    out = np.empty(repeats, dtype=np.int64)
    clock = time.perf_counter_ns
    with quiet_gc():
        for k in range(repeats):
            t0 = clock()
            fn()
            out[k] = clock() - t0
    return out


def time_calls_calibrated(fn: Callable[[], Any], repeats: int, warmup: int = 2
                          ) -> tuple[np.ndarray, float]:
    """Durations (ns) of ``repeats`` calls of ``fn``, each followed by a calibration sample
    (:data:`CALIBRATION_CODE` 10 times, untimed for ``fn``), and the calibration (us, median
    of those samples): measured over the same seconds as the calls, as this machine's speed
    drifts."""
    for _ in range(warmup):
        fn()
    code = compile(CALIBRATION_CODE, "<calibration>", "eval")
    out = np.empty(repeats, dtype=np.int64)
    cal = np.empty(repeats)
    clock = time.perf_counter_ns
    with quiet_gc():
        for k in range(repeats):
            t0 = clock()
            fn()
            t1 = clock()
            for _ in range(10):
                eval(code)
            out[k] = t1 - t0
            cal[k] = (clock() - t1) / 10
    return out, float(np.median(cal)) / 1e3


def percentiles_us(samples_ns: Sequence[int] | np.ndarray, qs: Sequence[float] = (50, 99)) -> dict:
    """Percentiles ``p50``, ``p99``... of durations given in ns, in microseconds."""
    a = np.asarray(samples_ns, dtype=float) / 1e3
    return {f"p{q:g}".replace(".", ""): float(np.percentile(a, q)) for q in qs}


def clean(value: Any) -> Any:
    """``value`` made strict-JSON safe: numpy scalars and arrays to Python, non-finite to None."""
    if isinstance(value, dict):
        return {str(k): clean(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [clean(v) for v in value]
    if isinstance(value, np.ndarray):
        return clean(value.tolist())
    if isinstance(value, np.bool_ | bool):
        return bool(value)
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.floating | float):
        f = float(value)
        return f if math.isfinite(f) else None
    return value


REFERENCE_CALIBRATION_US = 26.0
"""``calibration_us`` on the slowest machine the targets are set for (SPEC §8): a figure
measured here counts as ``value * REFERENCE_CALIBRATION_US / calibration_us`` there."""
CALIBRATION_CODE = "sum(range(1000))"


def calibration_us(repeats: int = 31, number: int = 50) -> float:
    """The calibration workload (SPEC §8): the median time of ``sum(range(1000))``, us (a
    fixed pure-Python loop: a figure divided by it compares across machines)."""
    code = compile(CALIBRATION_CODE, "<calibration>", "eval")
    times = []
    with quiet_gc():
        for _ in range(repeats):
            t0 = time.perf_counter_ns()
            for _ in range(number):
                eval(code)
            times.append((time.perf_counter_ns() - t0) / number)
    return float(np.median(times)) / 1e3


def at_reference_us(value_us: float, cal_us: float) -> float:
    """A time measured beside ``cal_us`` as it would be on the reference machine (SPEC §8)."""
    return value_us * REFERENCE_CALIBRATION_US / cal_us


_STAT = re.compile(r"p\d+|max|min|mean")


def times_per_calibration(result: Any, cal_us: float, timed: bool = False) -> Any:
    """The time figures of ``result`` divided by ``cal_us``, mirrored with their keys (None
    where a branch holds no time): numbers under a key ending in ``_us``, where the statistics
    (``p50``, ``p99``, ``max``...) and keys ending in ``_us`` are times and other numbers
    (counts) are not."""
    if isinstance(result, dict):
        out = {}
        for k, v in result.items():
            key = str(k)
            is_time = key.endswith("_us") or (timed and _STAT.fullmatch(key) is not None)
            if isinstance(v, dict):
                sub = times_per_calibration(v, cal_us, timed or key.endswith("_us"))
            elif is_time and isinstance(v, int | float) and not isinstance(v, bool):
                sub = float(v) / cal_us
            else:
                sub = None
            if sub is not None and sub != {}:
                out[key] = sub
        return out or None
    return None


STALL_THRESHOLDS_US = (50, 250, 1000)


def machine_stalls_per_s(seconds: float = 1.0) -> dict[str, float]:
    """How often this machine takes the CPU away: gaps between consecutive clock reads of a
    tight loop longer than 50 us, 250 us and 1 ms, per second (the calling thread's
    scheduling, so run it at the priority of what it is compared with). On a quiet machine
    these are near zero; a busy virtual machine shows gaps of milliseconds several times a
    second, which no loop running on it can avoid."""
    clock = time.perf_counter
    counts = dict.fromkeys(STALL_THRESHOLDS_US, 0)
    thresholds = [t * 1e-6 for t in STALL_THRESHOLDS_US]
    with quiet_gc():
        start = prev = clock()
        end = start + seconds
        while prev < end:
            now = clock()
            gap = now - prev
            if gap > thresholds[0]:
                for t_us, t_s in zip(STALL_THRESHOLDS_US, thresholds, strict=True):
                    if gap > t_s:
                        counts[t_us] += 1
            prev = now
    span = prev - start
    return {f"over_{t}us": counts[t] / span for t in STALL_THRESHOLDS_US}
