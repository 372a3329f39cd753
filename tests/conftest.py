"""Shared test setup: a deterministic hypothesis profile loaded by default.

``derandomize=True`` seeds every property test from a hash of the test itself and
``database=None`` keeps earlier runs from changing what is tried. Tests that need more or
fewer examples say so with their own ``@settings``.

Hypothesis (>= 6.131) also mixes constants found in the project's own modules into what it
draws, and which modules are loaded depends on which tests ran before in the same process (and
their constants on every edit anywhere in the project). That pool is emptied for every test,
so that its examples depend on the test alone: ``pytest tests/test_guarantees.py``, ``pytest
tests`` and a run on two workers (whichever files a worker was given) try the same inputs.

The files of :data:`FLIGHTS` are marked ``flight``: the README's test command runs them on one
worker after the rest has run on two (``-n 2 -m "not flight"``, then ``-m flight``).
"""

from __future__ import annotations

import pytest
from hypothesis import HealthCheck, settings

settings.register_profile(
    "ci",
    derandomize=True,
    deadline=None,
    database=None,
    max_examples=50,
    print_blob=True,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
settings.load_profile("ci")

FLIGHTS = frozenset({"test_sitl.py", "test_sitl_flight.py", "test_joint_system.py",
                     "test_system.py", "test_fleet_system.py", "test_network_system.py",
                     "test_ros2_system.py"})
"""Test files that fly a vehicle through the whole system against the clock (real firmware,
a device of parts, vehicles and masters as processes) and judge where it came to rest. Such a
flight needs the machine's cores to itself: beside a CPU burner, two test workers made three
loads on two cores, and device-of-parts flights came short of rest, PX4 left OFFBOARD."""


def pytest_configure(config: pytest.Config) -> None:
    """Empty hypothesis' pool of project constants for the whole run (see above)."""
    try:
        from hypothesis.internal.conjecture import providers
        from hypothesis.internal.constants_ast import Constants

        providers.CONSTANTS_CACHE.cache.clear()
    except (ImportError, AttributeError):  # another hypothesis version: nothing to pin
        return
    empty = Constants()
    providers._get_local_constants = lambda: empty


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """The tests of :data:`FLIGHTS` marked ``flight``."""
    for item in items:
        if item.path.name in FLIGHTS:
            item.add_marker(pytest.mark.flight)
