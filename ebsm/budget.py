"""Work budgets: how much a boundary build or a tick may cost, counted, not timed.

A scan decides how much work its boundary takes (how many rows, how many steps the fallbacks of
SPEC §2 need), so a crafted one could take seconds. Every pass over rows and every call into the
projection is paid from a :class:`Budget` before it runs; a build that would overrun raises
:class:`OverBudgetError` and its scan is refused. The units are row visits (one row of one pass),
with each call paying ``CALL_UNITS`` more for its fixed cost, so the same scan costs the same on
every machine and a test can assert the bound; ``haptic bench`` measures what a unit costs in
time.
"""

from __future__ import annotations

CALL_UNITS = 2048
"""Units one call into numpy or the projection costs beyond its row visits: about what a
Python-level call costs next to visiting a row in the compiled kernel (~5 us against ~2 ns on
the slowest machine)."""

BUILD_UNITS = 1 << 20
"""What one boundary may cost to build: about a million units, 30-60 ms on the slowest machine
(``haptic bench`` reports the worst build it finds), a fraction of ``scan_timeout``. A 1081-beam
scan takes 3 % of it (7 % squeezed between walls, where the least-violation fallback runs), a
65 536-beam one about 60 %."""


class OverBudgetError(Exception):
    """The work would overrun its budget (the boundary is not built; the scan is refused)."""


class Budget:
    """Units left to spend; :meth:`spend` raises :class:`OverBudgetError` past the limit."""

    __slots__ = ("limit", "used")

    def __init__(self, limit: int = BUILD_UNITS) -> None:
        self.limit = int(limit)
        self.used = 0

    @property
    def remaining(self) -> int:
        """Units still available (never negative)."""
        return max(0, self.limit - self.used)

    def spend(self, units: int) -> None:
        """Pay ``units``; raises :class:`OverBudgetError` when that passes the limit."""
        self.used += int(units)
        if self.used > self.limit:
            raise OverBudgetError(f"the boundary would cost more than {self.limit} units")

    def pass_over(self, rows: int) -> None:
        """Pay for one numpy pass over ``rows`` rows (its visits and its call)."""
        self.spend(rows + CALL_UNITS)
