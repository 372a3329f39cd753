"""The benchmark harness behind ``haptic bench`` (SPEC §8): a registry of named benchmarks
and one JSON-ready report.

A benchmark is a function ``(quick: bool) -> dict``; add one with :func:`register`. Inside a
benchmark, :func:`bench.timing.size` tells the run size (``"tiny"`` in tests, ``"quick"``,
``"full"``). The report has one key per benchmark run, ``"calibration_us"`` (SPEC §8: the
median of a fixed pure-Python workload, measured before, between and after the benchmarks; each
benchmark also carries its own), ``"per_calibration"`` (every time of every benchmark divided
by its calibration, so that figures of different machines compare) and ``"meta"``.
"""

from __future__ import annotations

import importlib
import platform
import sys
import time
from collections.abc import Callable, Iterable
from importlib.metadata import PackageNotFoundError, version
from typing import Any

import numpy as np

from bench import (
    device_bench,
    fleet_bench,
    guard_bench,
    joint_bench,
    link_bench,
    loop_bench,
    micro,
    network_bench,
    safety,
    sitl_bench,
    wait_bench,
    zwidth,
)
from bench.timing import (
    CALIBRATION_CODE,
    REFERENCE_CALIBRATION_US,
    available_cpus,
    calibration_us,
    clean,
    times_per_calibration,
    tiny_mode,
)
from haptic.errors import UserError

Benchmark = Callable[[bool], dict]
Summary = Callable[[dict], str]

BENCHMARKS: dict[str, Benchmark] = {}
SUMMARIES: dict[str, Summary] = {}
NEEDS: dict[str, tuple[str, ...]] = {}
ON_DEMAND: set[str] = set()
"""Benchmarks run only when named (``--only``): too long for ``haptic bench`` and the CI."""
EXTRA = "pip install -e '.[bench]'"


class UnknownBenchmarkError(ValueError, UserError):
    """A name in ``only`` that no benchmark has (the ``haptic`` command prints it as one line)."""


class MissingModuleError(ImportError, UserError):
    """A selected benchmark needs a module of the ``bench`` extra that is not installed."""


def register(name: str, fn: Benchmark, summary: Summary | None = None,
             needs: tuple[str, ...] = (), on_demand: bool = False) -> None:
    """Add benchmark ``name``; ``summary`` turns its result into the one line logged for it,
    ``needs`` names the optional modules (extra ``bench``) it imports, and ``on_demand`` keeps
    it out of the default selection (it runs only with ``--only name``)."""
    if name == "meta":
        raise ValueError('"meta" is reserved for the report header')
    BENCHMARKS[name] = fn
    NEEDS[name] = tuple(needs)
    if on_demand:
        ON_DEMAND.add(name)
    if summary is not None:
        SUMMARIES[name] = summary


def _boundary_line(r: dict) -> str:
    """The log line of ``boundary_us``."""
    return (f"1081 bearings p50 {r['1081']['p50']:.0f} us p99 {r['1081']['p99']:.0f} us, "
            f"{r['at_reference_us']['1081']:.0f} us at the reference machine (target "
            f"{r['target_us']:g}: {'met' if r['meets_target'] else 'MISSED'}), "
            f"65536 p50 {r['65536']['p50']:.0f} us, ratio 65536/1081 "
            f"{r['ratio_65536_to_1081']:.1f} (linear {r['ratio_if_linear']:.1f}); worst crafted "
            f"scan {r['adversarial']['worst_us'] / 1e3:.1f} ms")


def _projection_line(r: dict) -> str:
    """The log line of ``projection_us``."""
    return (f"{r['count']} problems, ours p50 {r['ours_us']['p50']:.1f} us p99 "
            f"{r['ours_us']['p99']:.1f} us, quadprog p50 {r['reference_us']['p50']:.1f} us, "
            f"speedup {r['speedup']:.2f}x (target {r['target_speedup']:g}x), "
            f"max |diff| {r['max_abs_diff']:.1e} -> {'met' if r['meets_target'] else 'MISSED'}")


def _safety_line(r: dict) -> str:
    """The log line of ``safety``."""
    parts = [
        f"{m}: min {r[m]['min_clearance_m']:.3f} m, {r[m]['collisions']} collisions, "
        f"{r[m]['violations']} violations, progress {r[m]['mean_progress']:.2f}"
        for m in safety.METHODS
    ]
    return f"{r['scenes']} scenes; " + "; ".join(parts)


def _default_line(r: dict) -> str:
    """The scalar entries of a result, for benchmarks registered without a summary."""
    items = [f"{k} {v:.4g}" if isinstance(v, float) else f"{k} {v}"
             for k, v in r.items() if isinstance(v, int | float | bool)]
    return ", ".join(items) or "done"


def _line(name: str, result: dict) -> str:
    """The log line of a result; the generic one when its summary cannot format it (a value
    came back null, say)."""
    try:
        return SUMMARIES.get(name, _default_line)(result)
    except (KeyError, TypeError, ValueError):
        return _default_line(result)


register("boundary_us", micro.boundary_us, _boundary_line)
register("projection_us", micro.projection_us, _projection_line, needs=("quadprog",))
register("safety", safety.safety, _safety_line)
register("can", device_bench.can_benchmark, device_bench.can_line)
register("device", joint_bench.device_benchmark, joint_bench.device_line)
register("tick_us", loop_bench.tick_us_benchmark, loop_bench.tick_line)
register("loop", loop_bench.loop_benchmark, loop_bench.loop_line)
register("wait", wait_bench.wait_benchmark, wait_bench.wait_line)
register("link", link_bench.link_benchmark, link_bench.link_line)
register("guard", guard_bench.guard_benchmark, guard_bench.guard_line)
register("zwidth", zwidth.zwidth_benchmark, zwidth.zwidth_line)
register("fleet", fleet_bench.fleet_benchmark, fleet_bench.fleet_line)
register("network", network_bench.network_benchmark, network_bench.network_line)
register("sitl", sitl_bench.sitl_benchmark, sitl_bench.sitl_line, on_demand=True)


def _selection(only: Iterable[str] | None) -> list[str]:
    """The benchmark names to run, in registry order (all but the on-demand ones when
    ``only`` is None); ``ValueError`` for an unknown name."""
    if only is None:
        return [n for n in BENCHMARKS if n not in ON_DEMAND]
    wanted = list(dict.fromkeys(only))
    unknown = [n for n in wanted if n not in BENCHMARKS]
    if unknown:
        raise UnknownBenchmarkError(f"unknown benchmark {', '.join(map(repr, unknown))} "
                                    f"(known: {', '.join(BENCHMARKS)})")
    return [n for n in BENCHMARKS if n in wanted]


def check_needs(names: Iterable[str]) -> None:
    """Raise :class:`MissingModuleError` naming the extra when a module that one of the
    benchmarks ``names`` needs cannot be imported (before any of them runs)."""
    for name in names:
        for module in NEEDS.get(name, ()):
            try:
                importlib.import_module(module)
            except ImportError:
                raise MissingModuleError(f"haptic bench needs {module} for {name}: "
                                         f"{EXTRA}") from None


def _version(package: str) -> str | None:
    """The installed version of ``package``, None when it is not installed."""
    try:
        return version(package)
    except PackageNotFoundError:
        return None


def _meta(quick: bool, tiny: bool) -> dict:
    """Where and how the report was made."""
    return {
        "python": platform.python_version(),
        "implementation": sys.implementation.name,
        "numpy": np.__version__,
        "quadprog": _version("quadprog"),
        "machine": platform.machine(),
        "processor": platform.processor(),
        "platform": platform.platform(),
        "cpus": available_cpus(),
        "quick": quick,
        "tiny": tiny,
    }


def run_benchmarks(
    quick: bool = False,
    only: list[str] | None = None,
    log: Callable[[str], None] | None = None,
    *,
    tiny: bool = False,
) -> dict:
    """Run the selected benchmarks (all but the on-demand ones by default) and return
    ``{name: result, "meta": ...}``.

    ``quick`` shortens every run (CI); ``tiny`` (tests) shrinks them further, to check the
    structure only. ``log`` receives one line per benchmark. Unknown names in ``only`` raise
    :class:`UnknownBenchmarkError` (a ``ValueError``) listing the known ones. The report is
    strict JSON (non-finite -> null). A missing optional module raises
    :class:`MissingModuleError` before anything runs.
    """
    names = _selection(only)
    check_needs(names)
    report: dict = {}
    walls: dict[str, float] = {}
    t_start = time.perf_counter()
    cals = [calibration_us()]
    per_cal: dict[str, Any] = {}
    with tiny_mode(tiny):
        for name in names:
            t0 = time.perf_counter()
            result = clean(BENCHMARKS[name](quick or tiny))
            walls[name] = time.perf_counter() - t0
            cals.append(calibration_us())
            # this machine's speed around this benchmark, unless it measured its own
            cal = result.setdefault("calibration_us", 0.5 * (cals[-2] + cals[-1]))
            per_cal[name] = times_per_calibration(result, cal, name.endswith("_us")) or {}
            report[name] = result
            if log is not None:
                log(f"{name}: {_line(name, result)} [{walls[name]:.1f} s, calibration "
                    f"{cal:.1f} us]")
    report["calibration_us"] = float(np.median(cals))
    report["per_calibration"] = per_cal
    report["meta"] = {**_meta(quick, tiny), "wall_s": time.perf_counter() - t_start,
                      "benchmark_wall_s": walls, "calibration_us_samples": cals,
                      "calibration": f"median of {CALIBRATION_CODE} (us) before, between and "
                                     "after the benchmarks; per_calibration divides every "
                                     "time (keys ending in _us) by the benchmark's own",
                      "reference_calibration_us": REFERENCE_CALIBRATION_US}
    return report
