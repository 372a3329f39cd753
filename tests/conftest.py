"""Shared test setup: a deterministic hypothesis profile loaded by default.

``derandomize=True`` seeds every property test from a hash of the test itself and
``database=None`` keeps earlier runs from changing what is tried. Tests that need more or
fewer examples say so with their own ``@settings``.

Hypothesis (>= 6.131) also mixes constants found in the project's own modules into what it
draws, and which modules are loaded depends on which tests run (and their constants on every
edit anywhere in the project). For the tests of the pure-math core listed in
``_CORE_TEST_MODULES`` that pool is emptied, so that their examples depend on the test alone:
``pytest tests/test_guarantees.py`` and ``pytest tests`` try exactly the same inputs.
"""

from __future__ import annotations

from collections.abc import Iterator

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

_CORE_TEST_MODULES = frozenset(
    {"test_energy", "test_boundary", "test_projection", "test_modulation", "test_guarantees"}
)


@pytest.fixture(autouse=True)
def _examples_independent_of_project_constants(
    request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch
) -> Iterator[None]:
    """Empty hypothesis' pool of project constants while a core test runs (see above)."""
    name = request.module.__name__.rsplit(".", 1)[-1]
    try:
        from hypothesis.internal.conjecture import providers
        from hypothesis.internal.constants_ast import Constants

        cache = providers.CONSTANTS_CACHE.cache
        empty = Constants()
    except (ImportError, AttributeError):  # another hypothesis version: nothing to pin
        yield
        return
    if name not in _CORE_TEST_MODULES:
        yield
        return
    cache.clear()  # drop pools built with the project's constants
    monkeypatch.setattr(providers, "_get_local_constants", lambda: empty)
    yield
    cache.clear()  # and let the other tests rebuild theirs
